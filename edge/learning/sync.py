"""The labels' delay behind the EMG: one definition, for the device and the workstation.

The numeric core of the synchronisation (move activity of the EMG against the joints' speed,
correlated over a range of shifts, per quarter): :func:`estimate_offset`.  The daemon's label
collector (:mod:`edge.learning.collect`) runs it on its running buffer; ``trr-export sync``
(``export.labels.sync``) on a recording, and adds the shifting and the annotations.

Label/EMG synchronisation: estimate the constant delay of the angle labels and remove it.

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

import logging
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage, signal

from edge.errors import UserError

log = logging.getLogger(__name__)

BAND_HZ = (15.0, 50.0)
FILTER_ORDER = 4
SEARCH_MS = (-400.0, 1000.0)
STEP_MS = 10.0
SIGMA_MS = 40.0
N_SEGMENTS = 4
# On synthetic recordings with 30 s quarters, matched EMG/angles gave quarter peaks of 0.13-0.42
# (median 0.26) and mismatched pairs (another subject's angles, or the angles rolled by >= 10 s)
# 0.01-0.28 (median 0.06, 99th percentile 0.17-0.20).  At 0.20, with "two confident quarters
# that agree" on top, all 9 matched recordings were accepted and all 45 mismatched ones refused
# (at 0.15 one mismatched recording passed with 15 s quarters); see docs/sync.md.
MIN_CORRELATION = 0.20
# synchronised synthetic recordings put every 30 s quarter within 70 ms of the overall estimate
AGREE_MS = 100.0
# With 7.5 s quarters the quarter estimates of one synthetic recording spread over 150 ms; with
# 15 s quarters one mismatched pair in 27 passed as synchronised at 0.15; 30 s quarters (a
# recording of 2 minutes) separated all of them (docs/sync.md).
MIN_SEGMENT_S = 30.0


@dataclass
class SyncSegment:
    """One quarter's estimate (samples are indices into the recording)."""

    start: int
    stop: int
    shift: int
    offset_ms: float
    correlation: float
    confident: bool


@dataclass
class SyncReport:
    """The outcome of :func:`estimate_offset`.

    Attributes
    ----------
    shift : int
        The overall estimate in samples (positive: the labels lag the EMG), also when it is
        not applicable.
    offset_ms : float
        ``shift`` in milliseconds.
    correlation : float
        Peak of the mean correlation curve the overall estimate comes from.
    applied : bool
        Whether the estimate is trustworthy; :attr:`shift_to_apply` is 0 otherwise.
    status : str
        ``ok``, ``weak``, ``disagree`` or ``edge``.
    reason : str
        Why the estimate is not applied (empty when it is).
    segments : list of SyncSegment
    """

    fs: float
    shift: int
    offset_ms: float
    correlation: float
    applied: bool
    status: str
    reason: str
    segments: list = field(default_factory=list)
    min_correlation: float = MIN_CORRELATION
    agree_ms: float = AGREE_MS
    search_ms: tuple = SEARCH_MS
    step_ms: float = STEP_MS

    @property
    def shift_to_apply(self):
        return self.shift if self.applied else 0

    def to_dict(self):
        d = asdict(self)
        d["applied_shift"] = self.shift_to_apply
        d["applied_offset_ms"] = self.shift_to_apply * 1000.0 / self.fs
        d["filter"] = (f"Butterworth band-pass {BAND_HZ[0]:g}-{BAND_HZ[1]:g} Hz, order "
                       f"{FILTER_ORDER}, zero-phase")
        d["search_ms"] = list(self.search_ms)
        return d


def _check_finite(x, what):
    bad = ~np.isfinite(x)
    if bad.any():
        ch, t = np.argwhere(bad)[0]
        raise UserError(f"{what} channel {ch + 1} has a non-finite value at sample {t}; "
                        "interpolate or cut out the missing samples before synchronising")


def move_activity(emg, fs):
    """``a(t)``: max over channels of the absolute move command, shape (n_times,)."""
    emg = np.asarray(emg, dtype=float)
    sos = signal.butter(FILTER_ORDER, BAND_HZ, btype="bandpass", fs=fs, output="sos")
    x = signal.sosfiltfilt(sos, emg - emg.mean(axis=1, keepdims=True), axis=1)
    env = np.abs(signal.hilbert(x, axis=1))
    k = 1.0 / fs
    h0 = env[:, : max(1, int(fs))].mean(axis=1)
    # H_i = H_{i-1} + (S_i - H_{i-1}) / fs = (1 - k) H_{i-1} + k S_i, from H_{-1} = h0
    hold, _ = signal.lfilter([k], [1.0, -(1.0 - k)], env, axis=1,
                             zi=((1.0 - k) * h0)[:, None])
    prev = np.concatenate([h0[:, None], hold[:, :-1]], axis=1)
    return np.abs(env - prev).max(axis=0)


def joint_speed(angles, fs, sigma_ms=SIGMA_MS):
    """``b(t)``: max over joints of the smoothed absolute angular speed (deg/s)."""
    sigma = sigma_ms * fs / 1000.0
    smooth = ndimage.gaussian_filter1d(np.asarray(angles, dtype=float), sigma, axis=1)
    vel = ndimage.gaussian_filter1d(np.gradient(smooth, axis=1) * fs, sigma, axis=1)
    return np.abs(vel).max(axis=0)


def _pearson(x, y):
    x = x - x.mean()
    y = y - y.mean()
    den = np.sqrt((x @ x) * (y @ y))
    # a flat stretch (no motion, a dead channel) carries no timing information
    return float(x @ y / den) if den > 0 else 0.0


def correlation_curve(a, b, start, stop, shifts):
    """Pearson correlation of ``a[t]`` and ``b[t + s]`` for t in [start, stop), per shift.

    Where ``t + s`` leaves the recording, those ``t`` are left out of that shift's sum.
    """
    n = len(a)
    out = np.empty(len(shifts))
    for i, s in enumerate(shifts):
        lo, hi = max(start, -s), min(stop, n - s)
        out[i] = _pearson(a[lo:hi], b[lo + s : hi + s]) if hi - lo > 2 else 0.0
    return out


def _to_samples(ms, fs):
    return int(round(ms * fs / 1000.0))


def estimate_offset(emg, angles, fs, *, n_segments=N_SEGMENTS, search_ms=SEARCH_MS,
                    step_ms=STEP_MS, sigma_ms=SIGMA_MS, min_correlation=MIN_CORRELATION,
                    agree_ms=AGREE_MS, min_segment_s=MIN_SEGMENT_S, warn=True):
    """Estimate the labels' delay behind the EMG (see the module docstring).

    Parameters
    ----------
    emg : ndarray, shape (n_channels, n_times)
    angles : ndarray, shape (n_joints, n_times)
    fs : float
        Sampling rate of both, Hz (above twice the band's upper edge, 100 Hz).

    warn : bool
        Log a warning when the estimate is not applied (the daemon's running estimate says
        it in its own status instead).

    Returns
    -------
    SyncReport

    Raises
    ------
    UserError
        Mismatched lengths, non-finite samples, a sampling rate too low for the band, or a
        recording shorter than ``n_segments * min_segment_s`` seconds.
    """
    emg = np.atleast_2d(np.asarray(emg, dtype=float))
    angles = np.atleast_2d(np.asarray(angles, dtype=float))
    fs = float(fs)
    n = emg.shape[1]
    if angles.shape[1] != n:
        raise UserError(f"the EMG has {n} samples and the angles {angles.shape[1]}; "
                        "synchronisation needs both on the same sample clock (resample the "
                        "labels to the EMG rate first)")
    if fs <= 2 * BAND_HZ[1]:
        raise UserError(f"sampling rate {fs:g} Hz is too low for the {BAND_HZ[0]:g}-"
                        f"{BAND_HZ[1]:g} Hz EMG band; synchronisation needs more than "
                        f"{2 * BAND_HZ[1]:g} Hz (the armband records at 500 Hz)")
    need = n_segments * min_segment_s
    if n < need * fs:
        raise UserError(f"the recording is {n / fs:.1f} s long; synchronisation estimates the "
                        f"delay on each of {n_segments} quarters of at least {min_segment_s:g} "
                        f"s, so it needs {need:g} s or more: record longer")
    _check_finite(emg, "EMG")
    _check_finite(angles, "angle")
    step = max(1, _to_samples(step_ms, fs))
    lo_s, hi_s = _to_samples(search_ms[0], fs), _to_samples(search_ms[1], fs)
    shifts = np.arange(lo_s, hi_s + 1, step)
    a = move_activity(emg, fs)
    b = joint_speed(angles, fs, sigma_ms)

    bounds = np.linspace(0, n, n_segments + 1).astype(int)
    curves, segments = [], []
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        c = correlation_curve(a, b, start, stop, shifts)
        k = int(np.argmax(c))
        curves.append(c)
        segments.append(SyncSegment(int(start), int(stop), int(shifts[k]),
                                    float(shifts[k] * 1000.0 / fs), float(c[k]),
                                    bool(c[k] >= min_correlation)))
    confident = [i for i, s in enumerate(segments) if s.confident]
    # weak quarters carry no timing information; when all are weak use them all for a figure
    use = confident if confident else range(len(segments))
    mean_curve = np.mean([curves[i] for i in use], axis=0)
    k = int(np.argmax(mean_curve))
    shift = int(shifts[k])
    offset_ms = shift * 1000.0 / fs
    corrs = ", ".join(f"{s.correlation:.3f}" for s in segments)
    status, reason = "ok", ""
    if len(confident) < 2:
        status = "weak"
        reason = (f"only {len(confident)} of {len(segments)} quarters correlate at "
                  f"{min_correlation:g} or more (peak correlations {corrs}): the EMG and the "
                  "angles may not belong together, or there is too little finger motion")
    else:
        off = [segments[i] for i in confident if abs(segments[i].offset_ms - offset_ms)
               > agree_ms]
        if off:
            status = "disagree"
            reason = (f"the quarters disagree: offsets "
                      f"{', '.join(f'{s.offset_ms:+.0f}' for s in segments)} ms, more than "
                      f"{agree_ms:g} ms from the overall {offset_ms:+.0f} ms (the delay is not "
                      "constant, or the recording was interrupted)")
        elif k in (0, len(shifts) - 1):
            status = "edge"
            reason = (f"the best shift {offset_ms:+.0f} ms is the edge of the search range "
                      f"{search_ms[0]:+g} ... {search_ms[1]:+g} ms; the delay may lie outside "
                      "it")
    report = SyncReport(fs=fs, shift=shift, offset_ms=offset_ms,
                        correlation=float(mean_curve[k]), applied=status == "ok",
                        status=status, reason=reason, segments=segments,
                        min_correlation=float(min_correlation), agree_ms=float(agree_ms),
                        search_ms=tuple(search_ms), step_ms=float(step_ms))
    if not report.applied and warn:
        log.warning("no synchronisation shift applied: %s", reason)
    return report
