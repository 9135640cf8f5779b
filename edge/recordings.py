"""Recordings: read EMG-FK FIF and emg2pose HDF5 files into one :class:`Recording`; write FIF.

:func:`read_recording` picks the reader by the file's CONTENT, not its name: a file that
carries the HDF5 signature (``b"\\x89HDF\\r\\n\\x1a\\n"`` at offset 0, 512, 1024, ...) is
read as emg2pose; any other file is read as FIF, and a file that is neither gets a
:class:`UserError` naming both accepted formats.

EMG-FK FIF
----------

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

emg2pose HDF5
-------------
One file per hand per stage, read by :func:`_read_emg2pose` (h5py is imported only then:
``pip install 'trr-edge[emg2pose]'``). Group ``emg2pose``, compound dataset ``timeseries``
with fields ``time`` (float64 unix seconds), ``emg`` (float32, T x channels, high-passed, µV)
and ``joint_angles`` (float64, T x 20, radians, :data:`EMG2POSE_JOINT_NAMES` order).
Attributes ``sample_rate``, ``num_channels``, ``user``, ``session``, ``stage``, ``side`` are
looked up on the dataset first and then on the group (the project's writer,
:func:`export.emg2pose.write_emg2pose`, puts them on the group). The reader returns EMG
``(channels, T)`` in µV, angles ``(20, T)`` in DEGREES, and one ``BAD_ik`` annotation per run
of IK-failure samples (all 20 angles within :data:`IK_FAIL_RAD` of zero).
"""

import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.cliutil import input_file
from edge.errors import UserError
from edge.joints import EMG2POSE_JOINT_NAMES
from edge.synthetic import ANGLE_NAMES, EMG_NAMES, IMU_NAMES, JOINT_NAMES

log = logging.getLogger(__name__)

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
EMG2POSE_GROUP = "emg2pose"
EMG2POSE_DATASET = "timeseries"
EMG2POSE_META = ("user", "session", "stage", "side")
IK_FAIL_RAD = 1e-6
"""A sample is an IK failure when every joint angle is within this many radians of zero."""
IK_ANNOTATION = "BAD_ik"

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

    Channel and joint counts follow the file: an EMG-FK FIF recording has 8 EMG channels and
    15 angles, an emg2pose one 16 channels and 20 angles (:data:`EMG2POSE_JOINT_NAMES`).
    Code that needs a given count checks it (a bundle refuses a source with another channel
    count, :meth:`edge.bundle.Bundle.check_source`).

    Attributes
    ----------
    emg : ndarray, shape (n_channels, n_times)
        µV.
    angles : ndarray, shape (n_joints, n_times)
        Degrees.
    fs : float
    joint_names : tuple of str
    annotations : list of (onset_s, duration_s, description)
    imu : ndarray, shape (n_imu, n_times) or None
    name : str
    meta : dict
        What the file says about the session (emg2pose: ``user``, ``session``, ``stage``,
        ``side``, ``start_time`` in unix seconds); empty for FIF.
    """

    emg: np.ndarray
    angles: np.ndarray
    fs: float
    joint_names: tuple = JOINT_NAMES
    annotations: list = field(default_factory=list)
    imu: np.ndarray = None
    imu_names: tuple = IMU_NAMES
    name: str = ""
    meta: dict = field(default_factory=dict)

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
            "'trr-edge record-playback --input REC.fif --out OUT.csv' and use the CSV instead"
        ) from exc
    mne.set_log_level("ERROR")
    return mne


def check_recording_path(path):
    """Raise :class:`UserError` unless ``path`` is an existing file (saying what it is)."""
    path = input_file(path, flag="recording")
    if not path.is_file():
        raise UserError(f"recording {path} is not a regular file; give a .fif or SDK .csv file")
    return path


def _not_fif(path, exc):
    size = path.stat().st_size if path.exists() else 0
    what = "it is empty" if size == 0 else f"{type(exc).__name__}: {exc}"
    # one line naming both formats: the file may be either, mis-named or cut short
    return UserError(f"{path} is not a readable FIF recording ({what}) and not an emg2pose "
                     "HDF5 file (no HDF5 signature); the accepted formats are EMG-FK FIF and "
                     "emg2pose HDF5: check that the file is complete (an interrupted copy "
                     "truncates it) or write it again")


def is_hdf5(path):
    """True when the file carries the HDF5 signature where HDF5 allows it (offset 0, 512, 1024,
    2048, ...: a user block before the superblock moves it)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        offset = 0
        while offset + len(HDF5_SIGNATURE) <= size:
            f.seek(offset)
            if f.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                return True
            offset = 512 if offset == 0 else offset * 2
    return False


def _import_h5py():
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise UserError("reading emg2pose HDF5 recordings needs h5py: "
                        "pip install 'trr-edge[emg2pose]'") from exc
    return h5py


def _text(value):
    """An HDF5 attribute as plain Python (bytes and numpy scalars are common)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _runs(mask):
    """``(start, stop)`` sample bounds of each run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def emg2pose_rate(path, attrs, time_s=None):
    """The sampling rate of an emg2pose file: its ``sample_rate`` attribute or, in older files
    without it, the rate its ``time`` stamps say (``time_s``: at least two of them).

    Raises
    ------
    UserError
        No usable rate.
    """
    fs = attrs.get("sample_rate")
    if fs is None and time_s is not None and len(time_s) > 1:
        fs = 1.0 / float(np.median(np.diff(time_s)))
    try:
        fs = float(fs)
    except (TypeError, ValueError):
        fs = float("nan")
    if not (np.isfinite(fs) and fs > 0):
        raise UserError(f"{path}: no usable sampling rate (attribute sample_rate = "
                        f"{attrs.get('sample_rate')!r}); set sample_rate (Hz) on the "
                        f"'{EMG2POSE_GROUP}' group")
    return fs


def _read_emg2pose(path):
    """Read an emg2pose HDF5 recording (layout in the module docstring).

    Raises
    ------
    UserError
        h5py missing, the HDF5 file unreadable, no ``emg2pose`` group or ``timeseries``
        dataset, missing fields, inconsistent shapes or no usable sampling rate.
    """
    h5py = _import_h5py()
    path = Path(path)
    fix = ("give a file of the emg2pose dataset or write one with "
           "export.emg2pose.write_emg2pose")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{path} is an HDF5 file h5py cannot open ({exc}); check that the file "
                        "is complete (an interrupted copy truncates it) or write it again"
                        ) from exc
    with f:
        if EMG2POSE_GROUP not in f or not isinstance(f[EMG2POSE_GROUP], h5py.Group):
            raise UserError(f"{path} is an HDF5 file but not an emg2pose recording: it has no "
                            f"'{EMG2POSE_GROUP}' group (top level: "
                            f"{', '.join(sorted(f.keys())) or 'nothing'}); {fix}")
        group = f[EMG2POSE_GROUP]
        ds = group.get(EMG2POSE_DATASET)
        if not isinstance(ds, h5py.Dataset) or ds.dtype.names is None:
            raise UserError(f"{path}: group '{EMG2POSE_GROUP}' has no compound dataset "
                            f"'{EMG2POSE_DATASET}'; {fix}")
        missing = [n for n in ("time", "emg", "joint_angles") if n not in ds.dtype.names]
        if missing:
            raise UserError(f"{path}: '{EMG2POSE_GROUP}/{EMG2POSE_DATASET}' lacks the field(s) "
                            f"{', '.join(missing)} (it has {', '.join(ds.dtype.names)}); {fix}")
        attrs = {k: _text(v) for k, v in group.attrs.items()}
        attrs.update({k: _text(v) for k, v in ds.attrs.items()})  # the dataset's win
        try:
            data = ds[()]
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: the emg2pose samples cannot be read ({exc}); check that "
                            "the file is complete or write it again") from exc
    time_s = np.asarray(data["time"], np.float64).reshape(-1)
    emg = np.asarray(data["emg"], np.float64)
    rad = np.asarray(data["joint_angles"], np.float64)
    n = time_s.shape[0]
    if emg.ndim != 2 or emg.shape[0] != n or n == 0:
        raise UserError(f"{path}: 'emg' has shape {emg.shape} for {n} samples; an emg2pose "
                        f"file holds T x channels with T > 0; {fix}")
    if rad.shape != (n, len(EMG2POSE_JOINT_NAMES)):
        raise UserError(f"{path}: 'joint_angles' has shape {rad.shape}; emg2pose has "
                        f"{n} x {len(EMG2POSE_JOINT_NAMES)} (T x joints); {fix}")
    n_ch = attrs.get("num_channels")
    if n_ch is not None and int(n_ch) != emg.shape[1]:
        raise UserError(f"{path}: attribute num_channels = {n_ch} but 'emg' has "
                        f"{emg.shape[1]} channels; {fix}")
    fs = emg2pose_rate(path, attrs, time_s if n > 1 else None)
    ik_fail = (np.abs(rad) < IK_FAIL_RAD).all(axis=1)
    ann = [(a / fs, (b - a) / fs, IK_ANNOTATION) for a, b in _runs(ik_fail)]
    meta = {k: attrs[k] for k in EMG2POSE_META if k in attrs}
    meta["start_time"] = float(time_s[0])
    return Recording(emg=emg.T.copy(), angles=np.degrees(rad).T.copy(), fs=fs,
                     joint_names=EMG2POSE_JOINT_NAMES, annotations=ann, imu=None,
                     imu_names=(), name=path.stem, meta=meta)


def read_recording(path):
    """Read a recording, EMG-FK FIF or emg2pose HDF5, chosen by the file's content.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Recording

    Raises
    ------
    UserError
        The path is missing or a directory, the file is neither a readable FIF file nor an
        HDF5 file (empty, truncated, another format: the message names both), a FIF file lacks
        the EMG or angle channels (the message lists the channels it has), or an HDF5 file is
        not in the emg2pose layout (:func:`_read_emg2pose`).
    """
    path = Path(path)
    check_recording_path(path)
    if is_hdf5(path):
        return _read_emg2pose(path)
    mne = _import_mne()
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


RECORDING_SUFFIXES = (".fif", ".hdf5", ".h5")


def list_recordings(data_dir, subjects=None):
    """Recordings in ``data_dir`` (EMG-FK ``.fif``, emg2pose ``.hdf5``/``.h5``), sorted by
    name, optionally only the named subjects (file stems)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UserError(f"data directory {data_dir} does not exist")
    files = sorted(f for f in data_dir.iterdir()
                   if f.suffix.lower() in RECORDING_SUFFIXES and f.is_file())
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
        raise UserError(f"no recordings (.fif, .hdf5, .h5) in {data_dir}; make some with "
                        "'trr-export synth'")
    return files
