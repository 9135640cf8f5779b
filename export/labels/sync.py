"""Label/EMG synchronisation: estimate the constant delay of the angle labels and remove it.

Camera angle labels reach the recording later than the EMG that caused the motion, by a fixed
but unknown system latency.  The procedure (the authors' method, written anew here):

1. EMG: Butterworth band-pass 15–50 Hz, order 4, applied **zero-phase** (forward and
   backward; this is offline, and a causal filter's group delay would bias the estimate),
   then the Hilbert envelope ``S`` per channel.
2. Move and hold commands: ``M_i = S_i − H_{i−1}``, ``H_i = H_{i−1} + M_i / fs`` (a leaky
   integrator with a one-second time constant; ``H_{−1}`` is the mean envelope of the first
   second, so the move command does not start with a step). ``a(t) = max over channels |M|``.
3. Angles: Gaussian-smoothed (sigma 40 ms, 20 samples at 500 Hz), differentiated (central
   differences, deg/s), smoothed again with the same sigma; ``b(t) = max over joints |v|``.
4. Per quarter of the recording: the shift ``s`` in −400 … +1000 ms (−200 … +500 samples at
   500 Hz) in steps of 10 ms (5 samples) that maximises the Pearson correlation of ``a(t)``
   (over the quarter) and ``b(t + s)`` (``b`` may reach past the quarter's end; ``a`` and
   ``b`` are computed once over the whole recording, no filter restarts at the borders).
5. The overall shift is the peak of the mean correlation curve of the confident quarters.

Sign convention: a positive shift means the labels lag the EMG (they were recorded late);
:func:`apply_offset` moves them back with ``label[t] <- label[t + shift]``.  The ``shift``
samples that would come from beyond the end (or, for a negative shift, before the start) hold
the nearest label and :func:`sync_recording` marks them with a ``BAD_sync`` annotation.

No guessing: a quarter is confident when its peak correlation reaches ``min_correlation``
(:data:`MIN_CORRELATION`, chosen from the peaks of matched and mismatched EMG/angle pairs,
see ``docs/sync.md``).  The report is not applicable (``applied`` False, ``status`` and ``reason``
say why, the shift to apply is 0) when fewer than two quarters are confident ("weak"), when a
confident quarter's shift is more than ``agree_ms`` from the overall shift ("disagree"), or
when the overall peak lies on the edge of the search range ("edge": the true delay may lie
outside it).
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
