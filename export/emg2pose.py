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
"""

import logging
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.joints import JOINT_NAMES
from edge.recordings import (
    EMG2POSE_DATASET,
    EMG2POSE_GROUP,
    EMG2POSE_JOINT_NAMES,
    _import_h5py,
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
