"""Label/EMG synchronisation of a recording: estimate the constant delay of the angle labels
and remove it (``trr-export sync``).

The estimate is :func:`edge.learning.sync.estimate_offset` (its docstring gives the method:
move activity of the EMG against the joints' speed, per quarter, and when a report is not
applicable); this module adds what a recording needs.

Sign convention: a positive shift means the labels lag the EMG (they were recorded late);
:func:`apply_offset` moves them back with ``label[t] <- label[t + shift]``.  The ``shift``
samples that would come from beyond the end (or, for a negative shift, before the start) hold
the nearest label and :func:`sync_recording` marks them with a ``BAD_sync`` annotation.
"""

from dataclasses import replace

import numpy as np

from edge.errors import UserError

# the numeric core lives in edge (one definition for the device's running estimate and here)
from edge.learning.sync import (  # noqa: F401 - the module's API, as before
    AGREE_MS,
    BAND_HZ,
    FILTER_ORDER,
    MIN_CORRELATION,
    MIN_SEGMENT_S,
    N_SEGMENTS,
    SEARCH_MS,
    SIGMA_MS,
    STEP_MS,
    SyncReport,
    SyncSegment,
    correlation_curve,
    estimate_offset,
    joint_speed,
    move_activity,
)

BAD_SYNC = "BAD_sync"


def held_span(n_times, shift):
    """Sample range ``(start, stop)`` that :func:`apply_offset` fills by holding a label."""
    if shift >= 0:
        return n_times - shift, n_times
    return 0, -shift


def apply_offset(angles, shift):
    """``out[:, t] = angles[:, t + shift]``; the samples with no source hold the nearest label.

    Parameters
    ----------
    angles : ndarray, shape (n_joints, n_times)
    shift : int
        Samples; positive when the labels lag the EMG.
    """
    angles = np.asarray(angles)
    n = angles.shape[1]
    shift = int(shift)
    if abs(shift) >= n:
        raise UserError(f"a shift of {shift} samples leaves nothing of a {n}-sample "
                        "recording; check the shift")
    idx = np.clip(np.arange(n) + shift, 0, n - 1)
    return angles[:, idx]


def sync_recording(rec, shift):
    """A copy of ``rec`` with its angles shifted and the held samples marked ``BAD_sync``.

    The EMG, IMU and the existing annotations keep their times (they are on the EMG clock).
    """
    shift = int(shift)
    angles = apply_offset(rec.angles, shift)
    ann = list(rec.annotations)
    if shift:
        start, stop = held_span(rec.n_times, shift)
        ann.append((start / rec.fs, (stop - start) / rec.fs, BAD_SYNC))
    return replace(rec, angles=angles, annotations=ann)
