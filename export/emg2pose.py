"""Write recordings in the emg2pose HDF5 layout, and a small synthetic layout test file.

:func:`write_emg2pose` writes exactly the layout :func:`edge.recordings.read_recording` reads
(see :mod:`edge.recordings`): group ``emg2pose``, compound dataset ``timeseries`` with fields
``time`` (float64 unix s), ``emg`` (float32, T x channels, µV), ``joint_angles`` (float64,
T x 20, radians). The attributes ``sample_rate``, ``num_channels``, ``user``, ``session``,
``stage`` and ``side`` go on the ``emg2pose`` GROUP (the reader also accepts them on the
dataset).

:func:`synthetic_emg2pose` is a LAYOUT TEST FILE, not a model of the emg2pose data: it takes
the project's 8-channel, 15-angle generator (:mod:`edge.synthetic`), stacks the 8 channels
with a fixed second mixing of them to make 16, maps the 15 flexion angles onto the 15 ``*_FE``
joints and adds small slow abduction angles for the 5 ``*_AA`` joints, and sets a few spans of
samples to all-zero angles (the dataset's mark of an IK failure, read back as ``BAD_ik``).
h5py is needed: ``pip install 'trr-edge[emg2pose]'``.

Selecting users and composing a session (``trr-export evaluate --users N``), as the paper
does with emg2pose ("the first large session of each of the first 30 subjects; for each
session, the first halves of all recordings, followed by the second halves"):

- :func:`index_files` reads each file's attributes and sample count (not its samples);
- :func:`select_sessions` takes the first N users in sorted order of their ``user`` attribute
  and, per user, ONE session: the one with the most samples over its files (the paper's
  "first large session"; a tie goes to the first in sorted session order);
- :func:`compose_session` makes that session ONE recording: the first halves (samples
  ``[0, T // 2)``) of all its files, sorted by stage, then side, then file name, followed by
  their second halves (``[T // 2, T)``) in the same order.  At every join the labels of the
  first ``context`` samples after it are annotated ``BAD_join`` (a scored or trained sequence
  spans ``context`` samples, so none mixes two exercises); the files' own ``BAD_*`` spans
  (``BAD_ik``) move with their samples.  Where the second halves begin, a "model trained"
  annotation (:data:`~edge.recordings.TRAINED_ANNOTATION`) marks the end of the first part,
  as EMG-FK's marks the end of its first half (the new-person rows of ``evaluate`` split
  there).  The result depends only on the file list and ``context``: an evaluation task
  re-creates it from them.
"""

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.joints import JOINT_NAMES
from edge.recordings import (
    BAD_PREFIX,
    EMG2POSE_DATASET,
    EMG2POSE_GROUP,
    EMG2POSE_JOINT_NAMES,
    TRAINED_ANNOTATION,
    Recording,
    _import_h5py,
    _runs,
    _text,
    bad_mask,
    emg2pose_rate,
    is_hdf5,
    read_recording,
)
from edge.synthetic import synthetic_recording

log = logging.getLogger(__name__)

# where each of the generator's 15 flexion angles goes among the 20 emg2pose joints
_FE_INDEX = tuple(EMG2POSE_JOINT_NAMES.index(f"{n.upper()}_FE") for n in JOINT_NAMES)
_AA_INDEX = tuple(i for i, n in enumerate(EMG2POSE_JOINT_NAMES) if n.endswith("_AA"))


def write_emg2pose(path, emg, angles_rad, fs, user, session, stage, side, t0=0.0,
                   overwrite=False):
    """Write one emg2pose-layout HDF5 file.

    Parameters
    ----------
    path : str or Path
    emg : array, shape (n_channels, T)
        µV (stored float32, T x n_channels).
    angles_rad : array, shape (20, T)
        Radians, :data:`edge.recordings.EMG2POSE_JOINT_NAMES` order.
    fs : float
        Sampling rate in Hz (the dataset's is 2000).
    user, session, stage, side : str
    t0 : float
        Unix time of the first sample; ``time`` is ``t0 + arange(T) / fs``.
    overwrite : bool
        Replace an existing file (otherwise an existing file is a :class:`UserError`).

    Returns
    -------
    Path
    """
    h5py = _import_h5py()
    path = Path(path)
    emg = np.asarray(emg, np.float64)
    angles_rad = np.asarray(angles_rad, np.float64)
    n_joints = len(EMG2POSE_JOINT_NAMES)
    if emg.ndim != 2 or angles_rad.shape != (n_joints, emg.shape[-1]):
        raise UserError(f"write_emg2pose: emg {emg.shape} and angles {angles_rad.shape} must be "
                        f"(n_channels, T) and ({n_joints}, T) with the same T")
    if not (np.isfinite(fs) and fs > 0):
        raise UserError(f"write_emg2pose: fs = {fs!r}; give the sampling rate in Hz (> 0)")
    if path.exists() and not overwrite:
        raise UserError(f"{path} exists; remove it or pass overwrite=True")
    n_ch, n = emg.shape
    dtype = np.dtype([("time", "<f8"), ("emg", "<f4", (n_ch,)),
                      ("joint_angles", "<f8", (n_joints,))])
    data = np.empty(n, dtype)
    data["time"] = float(t0) + np.arange(n) / float(fs)
    data["emg"] = emg.T
    data["joint_angles"] = angles_rad.T
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        group = f.create_group(EMG2POSE_GROUP)
        group.create_dataset(EMG2POSE_DATASET, data=data)
        group.attrs["sample_rate"] = float(fs)
        group.attrs["num_channels"] = int(n_ch)
        for key, value in (("user", user), ("session", session), ("stage", stage),
                           ("side", side)):
            group.attrs[key] = str(value)
    return path


def synthetic_emg2pose_arrays(seed=0, seconds=3.0, fs=2000.0, ik_fail=((100, 140), (900, 905))):
    """The arrays of :func:`synthetic_emg2pose`: ``(emg (16, T) µV, angles (20, T) rad)``.

    ``ik_fail``: ``(start, stop)`` sample spans whose 20 angles are set to exactly zero.
    """
    emg8, _, interior = synthetic_recording(seed, 1, seconds / 60.0, fs)
    rng = np.random.default_rng(seed + 7919)
    # a second, fixed mixing of the same 8 sources: 16 channels that are not copies
    mixing = np.eye(8) * 0.5 + rng.normal(0.0, 0.3, (8, 8))
    emg = np.vstack([emg8, mixing @ emg8])
    n = emg.shape[1]
    angles = np.zeros((len(EMG2POSE_JOINT_NAMES), n))
    # the generator's angles are interior (180 = straight); emg2pose's are flexion
    angles[list(_FE_INDEX)] = np.radians(180.0 - interior)
    t = np.arange(n) / fs
    phase = rng.uniform(0, 2 * np.pi, len(_AA_INDEX))
    angles[list(_AA_INDEX)] = np.radians(5.0) * np.sin(2 * np.pi * 0.3 * t + phase[:, None])
    for start, stop in ik_fail:
        if not 0 <= start < stop <= n:
            raise UserError(f"ik_fail span ({start}, {stop}) is outside the {n} samples")
        angles[:, start:stop] = 0.0
    return emg, angles


def synthetic_emg2pose(path, seed=0, seconds=3.0, fs=2000.0, ik_fail=((100, 140), (900, 905)),
                       overwrite=False):
    """Write a small synthetic emg2pose-layout test file (see the module docstring).

    Returns
    -------
    Path
    """
    emg, angles = synthetic_emg2pose_arrays(seed, seconds, fs, ik_fail)
    return write_emg2pose(path, emg, angles, fs, user=f"synthetic{seed:02d}",
                          session="synthetic_session", stage="synthetic_stage", side="right",
                          t0=1.7e9, overwrite=overwrite)


# --------------------------------------------------------------------------- selection

JOIN_ANNOTATION = "BAD_join"
COMPOSE_RULE = "emg2pose-session-halves"
"""The name of :func:`compose_session`'s rule (evaluation tasks and their keys carry it)."""


@dataclass(frozen=True)
class Emg2poseFile:
    """What :func:`index_files` reads of one emg2pose file (attributes and sizes only)."""

    path: Path
    user: str
    session: str
    stage: str
    side: str
    n_samples: int
    fs: float
    n_channels: int


def index_files(paths):
    """The user, session, stage, side and sample count of each emg2pose file in ``paths``.

    Files without the HDF5 signature (FIF recordings beside them) are left out; the samples
    are not read.

    Returns
    -------
    list of Emg2poseFile

    Raises
    ------
    UserError
        An HDF5 file h5py cannot open, without the emg2pose dataset, or without a ``user`` or
        ``session`` attribute (the selection needs them).
    """
    h5py = _import_h5py()
    out = []
    for path in map(Path, paths):
        if not is_hdf5(path):
            continue
        try:
            with h5py.File(path, "r") as f:
                group = f.get(EMG2POSE_GROUP)
                ds = group.get(EMG2POSE_DATASET) if isinstance(group, h5py.Group) else None
                if not isinstance(ds, h5py.Dataset):
                    raise UserError(f"{path} is an HDF5 file but not an emg2pose recording (no "
                                    f"'{EMG2POSE_GROUP}/{EMG2POSE_DATASET}'); move it out of "
                                    "the data directory")
                attrs = {k: _text(v) for k, v in group.attrs.items()}
                attrs.update({k: _text(v) for k, v in ds.attrs.items()})  # as the reader
                n = int(ds.shape[0]) if ds.shape else 0
                # as the reader: the attribute, else the clock of the first samples
                stamps = ds[: min(n, 64)]["time"] if "sample_rate" not in attrs else None
                n_ch = ds.dtype["emg"].shape[0] if "emg" in (ds.dtype.names or ()) else 0
        except OSError as exc:
            raise UserError(f"{path} is an HDF5 file h5py cannot open ({exc}); check that the "
                            "file is complete or write it again") from exc
        fs = emg2pose_rate(path, attrs, stamps)
        missing = [k for k in ("user", "session") if k not in attrs]
        if missing:
            raise UserError(f"{path} has no {' or '.join(missing)} attribute, which --users "
                            "selects by; set it on the 'emg2pose' group, or name recordings "
                            "with --subjects instead")
        out.append(Emg2poseFile(path, str(attrs["user"]), str(attrs["session"]),
                                str(attrs.get("stage", "")), str(attrs.get("side", "")), n,
                                fs, int(n_ch)))
    return out


def _piece_order(f):
    return (f.stage, f.side, f.path.name)


def select_sessions(files, n_users):
    """The first ``n_users`` users (sorted by their ``user`` attribute), one session each.

    Parameters
    ----------
    files : list of Emg2poseFile
    n_users : int

    Returns
    -------
    list of (user, session, list of Path)
        In user order; each session's files sorted by stage, then side, then file name (the
        order :func:`compose_session` concatenates them in).

    Raises
    ------
    UserError
        No emg2pose file, or fewer users than ``n_users`` (the message says how many).
    """
    users = sorted({f.user for f in files})
    if not users:
        raise UserError("--users selects emg2pose users, but the data directory holds no "
                        "emg2pose (.hdf5) file; for EMG-FK .fif recordings name them with "
                        "--subjects")
    if n_users > len(users):
        raise UserError(f"--users {n_users}: the data directory has {len(users)} emg2pose "
                        f"user(s) ({', '.join(users[:6])}{' ...' if len(users) > 6 else ''}); "
                        f"use --users {len(users)} or fewer")
    chosen = []
    for user in users[:n_users]:
        sizes = {}
        for f in files:
            if f.user == user:
                sizes[f.session] = sizes.get(f.session, 0) + f.n_samples
        # the most samples; a tie goes to the first session in sorted order
        session = min(sizes, key=lambda s: (-sizes[s], s))
        picked = sorted((f for f in files if f.user == user and f.session == session),
                        key=_piece_order)
        chosen.append((user, session, [f.path for f in picked]))
    return chosen


def _bad_runs(rec):
    """``(start, stop, description)`` sample runs of each ``BAD_*`` description of ``rec``,
    bounds as :func:`edge.recordings.bad_mask` reads them."""
    out = []
    for desc in sorted({str(d) for _, _, d in rec.annotations if str(d).startswith(BAD_PREFIX)}):
        mask = bad_mask([a for a in rec.annotations if str(a[2]) == desc], rec.n_times, rec.fs)
        out += [(a, b, desc) for a, b in _runs(mask)]
    return out


def compose_session(paths, context, name=None):
    """One recording of a session's files: first halves, then second halves (module
    docstring), with ``BAD_join`` over the first ``context`` samples after every join.

    Parameters
    ----------
    paths : list of str or Path
        The session's files in concatenation order (as :func:`select_sessions` gives them).
    context : int
        Samples a sequence spans (the feature windows' context at the files' rate).
    name : str, optional
        The recording's name (default: the files' ``user`` attribute).

    Returns
    -------
    Recording
        ``meta`` holds ``user``, ``session``, ``files`` (names) and ``rule``.

    Raises
    ------
    UserError
        No file, or files that differ in rate, channel count or joints.
    """
    recs = [read_recording(p) for p in paths]
    if not recs:
        raise UserError("compose_session: no file to compose; give the session's files")
    shapes = {(r.fs, r.emg.shape[0], tuple(r.joint_names)) for r in recs}
    if len(shapes) != 1:
        listed = ", ".join(f"{r.name}: {r.fs:g} Hz, {r.emg.shape[0]} ch" for r in recs)
        raise UserError(f"the files of one emg2pose session differ in rate, channels or joints "
                        f"({listed}); a session is composed of files of one recording set-up")
    fs = recs[0].fs
    halves = [(r, 0, r.n_times // 2) for r in recs] + [(r, r.n_times // 2, r.n_times)
                                                        for r in recs]
    halves = [(r, a, b) for r, a, b in halves if b > a]
    first = sum(1 for _, a, _ in halves if a == 0)  # the pieces of the first halves
    annotations, emg, angles, offset = [], [], [], 0
    for i, (r, a, b) in enumerate(halves):
        if i:  # a join: the sequences ending in the next `context` samples span two pieces
            annotations.append((offset / fs, context / fs, JOIN_ANNOTATION))
        if i == first and i:  # the second halves begin: EMG-FK's "end of the first half"
            annotations.append((offset / fs, 0.0, TRAINED_ANNOTATION))
        for start, stop, desc in _bad_runs(r):
            lo, hi = max(start, a), min(stop, b)
            if hi > lo:
                annotations.append(((offset + lo - a) / fs, (hi - lo) / fs, desc))
        emg.append(r.emg[:, a:b])
        angles.append(r.angles[:, a:b])
        offset += b - a
    meta = dict(recs[0].meta)
    meta.update(files=[Path(p).name for p in paths], rule=COMPOSE_RULE)
    meta.pop("start_time", None)
    meta.pop("stage", None)
    meta.pop("side", None)
    return Recording(emg=np.concatenate(emg, axis=1), angles=np.concatenate(angles, axis=1),
                     fs=fs, joint_names=recs[0].joint_names, annotations=annotations,
                     imu=None, imu_names=(), name=name or str(meta.get("user", "")),
                     meta=meta)
