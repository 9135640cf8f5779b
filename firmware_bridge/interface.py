"""What a robot-hand driver is to the processing loop: the interface every sink implements.

The loop calls ``write`` once per prediction with the 15 joint angles (degrees, interior
angles, a straight finger is about 180 deg) in :data:`JOINT_NAMES` order, already clamped and
rate-limited by the host (:class:`firmware_bridge.safety.JointGuard`). ``write`` and
``safe_pose`` never block: a sink keeps only the newest request and talks to the hardware from
its own thread.

A sink may also offer ``hand_state()``: a plain dict of what the hand last said about itself
(protocol, whether it answers, its state, its present angles), for a live view; it never
blocks. The hardware sinks fill it; :class:`SinkBase` (and so :class:`NullSink`) returns ``{}``.

This module imports no driver; the drivers (:mod:`.serial_hand`, :mod:`.leap`) import it, and
the factory that builds them from a configuration string is :mod:`.sink`, so imports flow one
way: interface <- drivers <- factory. The joint order is the product's one definition,
:data:`edge.joints.JOINT_NAMES`.
"""

from __future__ import annotations

import threading
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from edge.joints import JOINT_NAMES, N_JOINTS

__all__ = [
    "JOINT_NAMES",
    "N_JOINTS",
    "HandError",
    "HandSink",
    "NullSink",
    "SinkBase",
    "check_angles",
]


class HandError(RuntimeError):
    """A hand cannot be used (missing port, motors that do not answer, ...); the message says
    what to check."""


@runtime_checkable
class HandSink(Protocol):
    """What the processing loop needs from a hand driver.

    Lifecycle: ``open()`` once, then any number of ``write`` / ``safe_pose`` calls, then
    ``close()`` (idempotent). Sinks are also context managers in this package.
    """

    def open(self) -> None:
        """Connect to the hand and start the sink's writer thread."""
        ...

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Queue joint targets; never blocks, the newest call wins.

        Parameters
        ----------
        t : int
            The producer's timestamp of these angles (e.g. EMG sample index); for logs only.
        angles_deg : ndarray, shape (15,)
            Joint angles in degrees in :data:`JOINT_NAMES` order, already guarded.
        """
        ...

    def safe_pose(self) -> None:
        """Request the hand's safe pose (e.g. on an EMG stall); never blocks."""
        ...

    def close(self) -> None:
        """Send the safe pose, then release the hardware. Safe to call twice."""
        ...

    @property
    def stats(self) -> dict[str, int]:
        """Counters: at least ``frames_sent``, ``write_errors`` and ``reopens``."""
        ...


def check_angles(angles_deg: np.ndarray, n_joints: int = N_JOINTS) -> np.ndarray:
    """Validate the ``angles_deg`` argument of ``HandSink.write``.

    Returns
    -------
    angles : ndarray, shape (n_joints,)
        The input as an array (no copy when it already is one).

    Raises
    ------
    ValueError
        Wrong shape or a non-finite value (the guard upstream must have removed those).
    """
    a = np.asarray(angles_deg)
    if a.shape != (n_joints,):
        raise ValueError(f"angles_deg must have shape ({n_joints},), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise ValueError(f"angles_deg must be finite; non-finite at joints {bad}")
    return a


_S = TypeVar("_S", bound="SinkBase")


class SinkBase:
    """What every sink in this package shares: counters under a lock, and ``with`` support.

    A subclass provides ``open`` and ``close``; ``with sink:`` opens it and closes it again.
    """

    def __init__(self, counters: tuple[str, ...]) -> None:
        self._stats_lock = threading.Lock()
        self._stats = dict.fromkeys(counters, 0)  # guarded by _stats_lock

    @property
    def stats(self) -> dict[str, int]:
        """A copy of the counters."""
        with self._stats_lock:
            return dict(self._stats)

    def hand_state(self) -> dict[str, Any]:
        """What the hand last said about itself; nothing here (a sink with no hardware)."""
        return {}

    def _bump(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    def __enter__(self: _S) -> _S:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullSink(SinkBase):
    """A sink with no hardware: validates and counts what it is given.

    Attributes
    ----------
    last_angles_deg : ndarray, shape (15,) or None
        The newest angles written.
    """

    def __init__(self) -> None:
        super().__init__(
            ("frames_sent", "targets_sent", "safe_poses_sent", "write_errors", "reopens")
        )
        self.last_angles_deg: np.ndarray | None = None  # guarded by _stats_lock
        self._open = False

    def open(self) -> None:
        """Start accepting writes."""
        self._open = True

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Record ``angles_deg``; see :meth:`HandSink.write`."""
        a = check_angles(angles_deg)
        with self._stats_lock:
            if self.last_angles_deg is None:
                self.last_angles_deg = np.empty(N_JOINTS, dtype=np.float64)
            self.last_angles_deg[...] = a
            self._stats["frames_sent"] += 1
            self._stats["targets_sent"] += 1

    def safe_pose(self) -> None:
        """Count a safe-pose request."""
        with self._stats_lock:
            self._stats["frames_sent"] += 1
            self._stats["safe_poses_sent"] += 1

    def close(self) -> None:
        """Count the closing safe pose once."""
        if self._open:
            self._open = False
            self.safe_pose()
