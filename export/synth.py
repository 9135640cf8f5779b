"""Write synthetic recordings in the EMG-FK FIF layout (see :mod:`edge.synthetic`).

With ``donned=True`` each subject also gets its re-donned session (the armband put on again:
ring rotated by about one electrode, new contact gains, new motion), written next to it as
``Subject_XX_donned.fif``.  Training and evaluation never pick a donned session up by
accident: :func:`split_donned` leaves the ``*_donned`` files out of a directory listing
unless they are named (``--subjects Subject_01_donned``); the cross-session evaluation
(``trr-export evaluate --adapt``) pairs each first session with its donned one by name.
"""

import logging
from pathlib import Path

from edge.errors import UserError
from edge.synthetic import synthetic_recording
from export.recordings import TRAINED_ANNOTATION, Recording, write_recording

log = logging.getLogger(__name__)

DONNED_SUFFIX = "_donned"


def make_recording(seed=0, subject=1, minutes=2.0, fs=500.0, offset_ms=0.0, donned=False,
                   population=False):
    """One synthetic subject as a :class:`~export.recordings.Recording`.

    A "model trained" annotation marks the middle, as the dataset's marks the
    end of the first half.  ``donned``: the subject's re-donned session, named
    ``Subject_XX_donned``.  ``population``: a person of the seed's population
    (:mod:`edge.synthetic`), named as any subject.
    """
    emg, imu, angles = synthetic_recording(seed, subject, minutes, fs, offset_ms,
                                           donned=donned, population=population)
    half = emg.shape[1] / 2 / fs
    return Recording(
        emg=emg, angles=angles, fs=fs, imu=imu,
        annotations=[(half, 0.0, TRAINED_ANNOTATION)],
        name=f"Subject_{subject:02d}{DONNED_SUFFIX if donned else ''}",
    )


def synthetic_names(subjects, donned=False):
    """The file names :func:`write_synthetic` writes for ``subjects`` recordings."""
    names = []
    for s in range(1, subjects + 1):
        names.append(f"Subject_{s:02d}.fif")
        if donned:
            names.append(f"Subject_{s:02d}{DONNED_SUFFIX}.fif")
    return names


def is_donned(path):
    """True for a re-donned session's file (its stem ends in ``_donned``)."""
    return Path(path).stem.endswith(DONNED_SUFFIX)


def donned_path(path):
    """The re-donned session's file of a first session's file (it may not exist)."""
    path = Path(path)
    return path.with_name(f"{path.stem}{DONNED_SUFFIX}{path.suffix}")


def split_donned(files, subjects=None):
    """The files to train or evaluate on: donned sessions left out unless named.

    Parameters
    ----------
    files : list of Path
        A listing (:func:`edge.recordings.list_recordings`).
    subjects : list of str, optional
        The names the user asked for; a donned session named here is kept.

    Returns
    -------
    list of Path
    """
    if subjects:
        return list(files)
    kept = [f for f in files if not is_donned(f)]
    if len(kept) < len(files):
        log.info("left out %d re-donned session(s) (*%s.fif); name them with --subjects to "
                 "use them", len(files) - len(kept), DONNED_SUFFIX)
    if not kept:
        raise UserError("only re-donned sessions (*_donned.fif) in the data directory; name "
                        "them with --subjects to use them")
    return kept


def write_synthetic(out_dir, subjects=1, minutes=2.0, seed=0, offset_ms=0.0, fs=500.0,
                    progress=None, overwrite=True, donned=False, population=False):
    """Write ``Subject_01.fif`` ... into ``out_dir``; returns the paths.

    ``donned``: also ``Subject_01_donned.fif`` ..., each subject's re-donned session.
    ``population``: people of one population (the shared anatomy with personal variation)
    instead of unrelated anatomies.
    These are the names of the real EMG-FK files: with ``overwrite=False`` an existing one
    is a :class:`~edge.errors.UserError` raised before anything is written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file; synthetic recordings go into a "
                        "directory: choose another --out")
    clash = [n for n in synthetic_names(subjects, donned) if (out_dir / n).exists()]
    if clash and not overwrite:
        raise UserError(f"--out {out_dir} already holds {', '.join(clash[:4])}"
                        f"{' ...' if len(clash) > 4 else ''}; pass --force to overwrite "
                        "(real EMG-FK recordings have these names) or choose another --out")
    paths = []
    for s in range(1, subjects + 1):
        for d in ((False, True) if donned else (False,)):
            rec = make_recording(seed, s, minutes, fs, offset_ms, donned=d, population=population)
            path = write_recording(rec, out_dir / f"{rec.name}.fif")
            paths.append(path)
            if progress:
                progress(f"wrote {path} ({minutes:g} min, {rec.n_times} samples)")
    return paths
