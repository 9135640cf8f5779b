"""EMG-FK recordings: read and write the MNE FIF layout of the published dataset.

mne is imported only when a FIF file is actually read or written, so the device
runtime imports this module without it (``trr-edge replay`` of a ``.fif`` needs
``pip install mne``; the SDK's CSV format needs nothing more).

One file per subject (``Subject_01.fif`` ...), 500 Hz, channels ``EMG 1`` ...
``EMG 8`` (type emg; the values are µV numbers that MNE labels as volts, read
back as stored, never rescaled), ``Angle 1`` ... ``Angle 15`` (type misc,
degrees, interior joint angles in :data:`edge.synthetic.JOINT_NAMES` order),
plus gyroscope and accelerometer channels.

Annotations whose description starts with ``BAD_`` (MNE's convention: ``BAD_no_hand`` where
the camera saw no hand, ``BAD_sync`` where synchronisation held a label, ...) mark spans whose
*labels* are not valid; the EMG there is. :meth:`Recording.bad_mask` is the one place that
turns them (and NaN angles) into a mask over samples; training, evaluation and prediction
scoring leave out every sequence whose target sample is bad (see :func:`bad_mask`).
"""

import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.synthetic import ANGLE_NAMES, EMG_NAMES, IMU_NAMES, JOINT_NAMES

log = logging.getLogger(__name__)

TRAINED_ANNOTATION = "model trained"
BAD_PREFIX = "BAD_"


def bad_mask(annotations, n_times, fs, prefix=BAD_PREFIX):
    """Boolean mask over samples: True inside an annotation whose description starts with
    ``prefix``.

    A span covers samples ``round(onset * fs)`` up to, not including,
    ``round((onset + duration) * fs)`` (the samples an annotation written with those sample
    bounds names), and at least its onset sample (a zero-duration BAD mark still marks one);
    the parts outside the recording are ignored.

    Parameters
    ----------
    annotations : iterable of (onset_s, duration_s, description)
        Onsets in seconds from the recording's first sample.
    n_times : int
    fs : float
    prefix : str

    Returns
    -------
    ndarray of bool, shape (n_times,)
    """
    mask = np.zeros(int(n_times), bool)
    for onset, duration, desc in annotations:
        if not str(desc).startswith(prefix):
            continue
        start = int(round(float(onset) * fs))
        stop = max(int(round((float(onset) + float(duration)) * fs)), start + 1)
        mask[max(start, 0) : max(min(stop, n_times), 0)] = True
    return mask


@dataclass
class Recording:
    """One subject's recording.

    Attributes
    ----------
    emg : ndarray, shape (8, n_times)
        µV.
    angles : ndarray, shape (15, n_times)
        Degrees.
    fs : float
    joint_names : tuple of str
    annotations : list of (onset_s, duration_s, description)
    imu : ndarray, shape (n_imu, n_times) or None
    name : str
    """

    emg: np.ndarray
    angles: np.ndarray
    fs: float
    joint_names: tuple = JOINT_NAMES
    annotations: list = field(default_factory=list)
    imu: np.ndarray = None
    imu_names: tuple = IMU_NAMES
    name: str = ""

    @property
    def n_times(self):
        return self.emg.shape[1]

    def annotation_sample(self, description=TRAINED_ANNOTATION):
        """Sample index of the first annotation with this description, or None."""
        for onset, _, desc in self.annotations:
            if desc == description:
                return int(round(onset * self.fs))
        return None

    def bad_mask(self, prefix=BAD_PREFIX):
        """Samples without a valid label: in a ``BAD_*`` span (:func:`bad_mask`) or with any
        angle NaN or infinite.

        Returns
        -------
        ndarray of bool, shape (n_times,)
        """
        mask = bad_mask(self.annotations, self.n_times, self.fs, prefix)
        if self.angles is not None:
            mask |= ~np.isfinite(self.angles).all(axis=0)
        return mask

    def require_labels(self, mask=None, what="training"):
        """Raise :class:`UserError` when no sample has a valid label; returns the mask.

        Parameters
        ----------
        mask : ndarray of bool, optional
            :meth:`bad_mask` of this recording (computed when not given).
        what : str
            What needs the labels, for the message (``"training"``, ``"evaluation"`` ...).
        """
        mask = self.bad_mask() if mask is None else mask
        if mask.all():
            spans = sorted({d for _, _, d in self.annotations if str(d).startswith(BAD_PREFIX)})
            why = (f"every sample lies in a span annotated {', '.join(spans)} or has a NaN "
                   "angle" if spans else "its angles are all NaN")
            raise UserError(
                f"{self.name or 'the recording'} has no valid labels for {what}: {why}. "
                f"Leave it out (e.g. --subjects without it) or record/label it again so that "
                f"part of it lies outside the {BAD_PREFIX}* spans")
        return mask


def _import_mne():
    try:
        import mne
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise UserError(
            "reading or writing FIF recordings needs mne: pip install mne (or "
            "'trr-edge[export]'); on the device, convert the recording on the workstation with "
            "'trr-edge record-playback REC.fif OUT.csv' and use the CSV instead"
        ) from exc
    mne.set_log_level("ERROR")
    return mne


def check_recording_path(path):
    """Raise :class:`UserError` unless ``path`` is an existing file (saying what it is)."""
    from edge.cliutil import input_file

    path = input_file(path, flag="recording")
    if not path.is_file():
        raise UserError(f"recording {path} is not a regular file; give a .fif or SDK .csv file")
    return path


def _not_fif(path, exc):
    size = path.stat().st_size if path.exists() else 0
    what = "it is empty" if size == 0 else f"{type(exc).__name__}: {exc}"
    return UserError(f"{path} is not a readable FIF recording ({what}); check that the file "
                     "is complete (an interrupted copy truncates it) or write it again")


def read_recording(path):
    """Read an EMG-FK FIF recording.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Recording

    Raises
    ------
    UserError
        The path is missing or a directory, the file is not a readable FIF file (empty,
        truncated, another format), or it lacks the EMG or angle channels (the message
        lists the channels it has).
    """
    mne = _import_mne()
    path = Path(path)
    check_recording_path(path)
    try:
        with warnings.catch_warnings():
            # the dataset's names (Subject_01.fif) do not follow MNE's *_raw.fif convention
            warnings.simplefilter("ignore", RuntimeWarning)
            raw = mne.io.read_raw_fif(path, preload=False, verbose="ERROR")
            names = list(raw.ch_names)
    except Exception as exc:  # mne raises many types (even AttributeError) for a bad file
        raise _not_fif(path, exc) from exc
    missing = [n for n in EMG_NAMES + ANGLE_NAMES if n not in names]
    if missing:
        raise UserError(
            f"{path} is not an EMG-FK recording: it lacks {', '.join(missing[:6])}"
            f"{' ...' if len(missing) > 6 else ''} ({len(missing)} missing). "
            f"It has {len(names)} channels: {', '.join(names[:40])}"
            f"{' ...' if len(names) > 40 else ''}"
        )
    imu_names = tuple(n for n in names if re.match(r"(?i)(gyro|acc)", n))
    try:
        # the header can be intact and the data truncated: the samples are read here
        emg = raw.get_data(picks=list(EMG_NAMES))
        angles = raw.get_data(picks=list(ANGLE_NAMES))
        imu = raw.get_data(picks=list(imu_names)) if imu_names else None
    except Exception as exc:  # as above: a truncated data block fails in many ways
        raise _not_fif(path, exc) from exc
    ann = [(float(a["onset"]) - raw.first_time, float(a["duration"]), str(a["description"]))
           for a in raw.annotations]
    return Recording(
        emg=emg, angles=angles, fs=float(raw.info["sfreq"]), annotations=ann,
        imu=imu, imu_names=imu_names, name=path.stem,
    )


def write_recording(rec, path, overwrite=True):
    """Write a :class:`Recording` in the EMG-FK FIF layout (float32, as the dataset)."""
    mne = _import_mne()
    imu = rec.imu if rec.imu is not None else np.zeros((0, rec.n_times))
    imu_names = list(rec.imu_names) if rec.imu is not None else []
    names = list(EMG_NAMES) + imu_names + list(ANGLE_NAMES)
    types = ["emg"] * len(EMG_NAMES) + ["misc"] * len(imu_names) + ["misc"] * len(ANGLE_NAMES)
    info = mne.create_info(names, rec.fs, types)
    raw = mne.io.RawArray(np.vstack([rec.emg, imu, rec.angles]), info, verbose="ERROR")
    if rec.annotations:
        onsets, durs, descs = zip(*rec.annotations, strict=True)
        raw.set_annotations(mne.Annotations(onsets, durs, descs))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw.save(path, overwrite=overwrite, verbose="ERROR")
    return path


def list_recordings(data_dir, subjects=None):
    """FIF recordings in ``data_dir``, optionally only the named subjects (file stems)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UserError(f"data directory {data_dir} does not exist")
    files = sorted(data_dir.glob("*.fif"))
    if subjects:
        by_stem = {f.stem: f for f in files}
        unknown = [s for s in subjects if s not in by_stem]
        if unknown:
            raise UserError(
                f"no recording for {', '.join(unknown)} in {data_dir}; "
                f"available: {', '.join(by_stem) or 'none'}"
            )
        files = [by_stem[s] for s in subjects]
    if not files:
        raise UserError(f"no .fif recordings in {data_dir}; make some with 'trr-export synth'")
    return files
