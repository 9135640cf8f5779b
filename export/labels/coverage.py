"""How much of each joint's range a session has seen: the recording's guidance.

Contract
--------
Each of the 15 joints (:data:`edge.joints.JOINT_NAMES` order, interior angles in degrees,
straight = 180, folded small; :mod:`export.labels.hands`) has an expected range
:data:`EXPECTED_RANGE`, cut into :data:`N_BINS` equal bins.  A bin is *visited* once
:data:`MIN_FRAMES` labelled frames have put the joint in it (so a one-frame glitch of the hand
model visits nothing); an angle beyond the range counts in the end bin it lies past.  A
joint's *coverage* is the share of its bins visited (0..1), the session's the mean over the
joints.  NaN angles (frames without a hand, a degenerate triplet) are left out, joint by joint.

The expected ranges: ``[180 - F, 180]`` with ``F`` the joint's normal active flexion, from the
American Academy of Orthopaedic Surgeons' table of normal motion (Greene & Heckman, *The
Clinical Measurement of Joint Motion*, AAOS 1994): finger MCP 90°, PIP 100°, DIP 90°; thumb
MCP 50°, IP 80°.  The thumb's CMC angle here (wrist–CMC–MCP) mixes flexion and abduction, for
which the table has no single value: 50° is used (the synthetic generator,
:mod:`edge.synthetic`, moves it by 40° ± 15 %).  Hyperextension (an interior angle past 180°
is not an interior angle) falls in the top bin.

:class:`Coverage` counts incrementally: :meth:`Coverage.update` reads only the frames a
:class:`~export.labels.stores.LabelStore` gained since its last call (a copy of those rows
under the store's own lock), so it can run often; it takes a lock of its own and can be
shared by threads.  Pure numpy; no cv2, no mediapipe.
"""

import threading

import numpy as np

from edge.joints import JOINT_NAMES

#: Normal active flexion from straight, degrees, per joint kind (see the module docstring).
FLEXION = {"Thumb_CMC": 50.0, "Thumb_MCP": 50.0, "Thumb_IP": 80.0,
           "MCP": 90.0, "PIP": 100.0, "DIP": 90.0}
N_BINS = 10
MIN_FRAMES = 3


def _expected_range():
    rows = []
    for name in JOINT_NAMES:
        flex = FLEXION.get(name, FLEXION.get(name.split("_", 1)[1]))
        rows.append((180.0 - flex, 180.0))
    return np.array(rows)


#: ``(n_joints, 2)`` lower, upper interior angle in degrees, JOINT_NAMES order.
EXPECTED_RANGE = _expected_range()


def bin_counts(angles, ranges=EXPECTED_RANGE, bins=N_BINS):
    """Frames per bin of each joint's expected range.

    Parameters
    ----------
    angles : array_like, shape (n_frames, n_joints)
        Interior angles in degrees; NaN values are left out.
    ranges : ndarray, shape (n_joints, 2)
    bins : int

    Returns
    -------
    ndarray, shape (n_joints, bins), int64
    """
    ranges = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float).reshape(-1, len(ranges))
    lo, hi = ranges[:, 0], ranges[:, 1]
    with np.errstate(invalid="ignore"):
        k = np.floor((a - lo) / (hi - lo) * bins)
    ok = np.isfinite(k)
    k = np.clip(k[ok], 0, bins - 1).astype(np.int64)
    joint = np.broadcast_to(np.arange(len(ranges)), a.shape)[ok]
    flat = np.bincount(joint * bins + k, minlength=len(ranges) * bins)
    return flat.reshape(len(ranges), bins).astype(np.int64)


def shares(counts, min_frames=MIN_FRAMES):
    """Share (0..1) of each joint's bins holding at least ``min_frames`` frames."""
    counts = np.asarray(counts)
    return (counts >= min_frames).mean(axis=1)


class Coverage:
    """The coverage of the frames a label store holds, counted as they arrive."""

    def __init__(self, ranges=EXPECTED_RANGE, bins=N_BINS, min_frames=MIN_FRAMES):
        self.ranges = np.asarray(ranges, dtype=float)
        self.bins, self.min_frames = int(bins), int(min_frames)
        self.counts = np.zeros((len(self.ranges), self.bins), dtype=np.int64)
        self.seen = 0  # frames of the store counted so far
        self._lock = threading.Lock()

    def add(self, angles):
        """Count frames of angles ``(n, n_joints)``."""
        with self._lock:
            self.counts += bin_counts(angles, self.ranges, self.bins)
        return self

    def update(self, lstore):
        """Count the frames ``lstore`` gained since the last call; returns self."""
        with self._lock:
            with lstore._lock:  # a copy of the new rows, under the labeller's own lock
                n = lstore.rows.n
                new = lstore.rows["ang"][self.seen:n].copy()
            self.seen = n
            self.counts += bin_counts(new, self.ranges, self.bins)
        return self

    def shares(self):
        """Share of each joint's bins visited, ``(n_joints,)``."""
        with self._lock:
            return shares(self.counts, self.min_frames)

    def total(self):
        """The session's coverage: the mean share over the joints."""
        return float(self.shares().mean())

    def lowest(self, k=3, names=JOINT_NAMES):
        """The ``k`` joints with the least coverage below full, ``[(name, share)]``, lowest
        first (ties in joint order)."""
        s = self.shares()
        order = np.argsort(s, kind="stable")
        return [(names[j], float(s[j])) for j in order[:k] if s[j] < 1.0]

