"""Write synthetic recordings in the EMG-FK FIF layout (see :mod:`edge.synthetic`)."""

import logging
from pathlib import Path

from edge.errors import UserError
from edge.synthetic import synthetic_recording
from export.recordings import TRAINED_ANNOTATION, Recording, write_recording

log = logging.getLogger(__name__)


def make_recording(seed=0, subject=1, minutes=2.0, fs=500.0, offset_ms=0.0):
    """One synthetic subject as a :class:`~export.recordings.Recording`.

    A "model trained" annotation marks the middle, as the dataset's marks the
    end of the first half.
    """
    emg, imu, angles = synthetic_recording(seed, subject, minutes, fs, offset_ms)
    half = emg.shape[1] / 2 / fs
    return Recording(
        emg=emg, angles=angles, fs=fs, imu=imu,
        annotations=[(half, 0.0, TRAINED_ANNOTATION)],
        name=f"Subject_{subject:02d}",
    )


def synthetic_names(subjects):
    """The file names :func:`write_synthetic` writes for ``subjects`` recordings."""
    return [f"Subject_{s:02d}.fif" for s in range(1, subjects + 1)]


def write_synthetic(out_dir, subjects=1, minutes=2.0, seed=0, offset_ms=0.0, fs=500.0,
                    progress=None, overwrite=True):
    """Write ``Subject_01.fif`` ... into ``out_dir``; returns the paths.

    These are the names of the real EMG-FK files: with ``overwrite=False`` an existing one
    is a :class:`~edge.errors.UserError` raised before anything is written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file; synthetic recordings go into a "
                        "directory: choose another --out")
    clash = [n for n in synthetic_names(subjects) if (out_dir / n).exists()]
    if clash and not overwrite:
        raise UserError(f"--out {out_dir} already holds {', '.join(clash[:4])}"
                        f"{' ...' if len(clash) > 4 else ''}; pass --force to overwrite "
                        "(real EMG-FK recordings have these names) or choose another --out")
    paths = []
    for s in range(1, subjects + 1):
        rec = make_recording(seed, s, minutes, fs, offset_ms)
        path = write_recording(rec, out_dir / f"{rec.name}.fif")
        paths.append(path)
        if progress:
            progress(f"wrote {path} ({minutes:g} min, {rec.n_times} samples)")
    return paths
