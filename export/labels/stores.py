"""A session's in-memory stores: the EMG as it arrives and the labelled frames.

Contract
--------
:class:`EmgStore` (written by the EMG loop only) and :class:`LabelStore` (written by the
labelling thread, under its lock) append to preallocated arrays that double when full; they
keep the whole session until its files are written, and
:class:`~export.labels.stream.SessionStream` copies what is new to disk meanwhile.

- **EMG**: samples lost inside a segment (package-number jumps of the armband or the
  playback board) are inserted by linear interpolation and annotated ``BAD_packet_loss``;
  :func:`assemble_emg` puts the segments on one sample grid (:mod:`export.labels.clock`),
  the samples missing between two segments (the time of a reconnect) inserted likewise and
  annotated ``BAD_emg_gap``.  The SDK's time stamps and package numbers of every sample are
  kept (NaN where a sample was inserted or the source has none).
- **Angles**: :func:`resample_angles` puts the frames' angles onto the EMG sample times by
  linear interpolation between the frames with a hand.  Where no hand was seen for more than
  :data:`MAX_GAP_S` (200 ms: between two frames with a hand, or from the start / to the end
  of the recording), the samples in between are a no-hand span (``BAD_no_hand``); they hold
  the interpolated (or, at the ends, the nearest) angles, so the FIF has no NaN
  (synchronisation needs finite angles; training leaves BAD_* spans out).  With no hand at
  all the angles are 180° (open hand) and the whole recording is one span.
"""

import logging
import threading

import numpy as np

from edge.synthetic import JOINT_NAMES

from .clock import fit_clock
from .hands import N_LANDMARKS

log = logging.getLogger(__name__)

MAX_GAP_S = 0.2
BAD_NO_HAND = "BAD_no_hand"
BAD_PACKET_LOSS = "BAD_packet_loss"
BAD_EMG_GAP = "BAD_emg_gap"
#: the open hand: the angles where no hand was ever seen, and the teleoperated hand's safe pose
SAFE_POSE_DEG = 180.0
N_JOINTS = len(JOINT_NAMES)


class _Rows:
    """Rows appended to preallocated arrays that double when full (bounded, amortised)."""

    def __init__(self, shapes, capacity=1024):
        self.n = 0
        self._shapes = shapes
        self._arrays = {k: np.full((capacity, *s), np.nan) for k, s in shapes.items()}

    def _grow(self, need):
        cap = len(next(iter(self._arrays.values())))
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for k, a in self._arrays.items():
            b = np.full((new, *a.shape[1:]), np.nan)
            b[: self.n] = a[: self.n]
            self._arrays[k] = b

    def add(self, **values):
        k0 = next(iter(values))
        m = len(values[k0])
        self._grow(self.n + m)
        for k, v in values.items():
            self._arrays[k][self.n : self.n + m] = v
        self.n += m

    def __getitem__(self, key):
        return self._arrays[key][: self.n]


class EmgStore:
    """EMG chunks as they arrive: samples, arrival points, SDK stamps, inserted spans."""

    def __init__(self, n_channels, fs, package_modulo=256, capacity=1 << 16):
        self.fs = fs
        self.n_channels = n_channels
        self.package_modulo = package_modulo
        self.samples = _Rows({"emg": (n_channels,), "sdk_t": (), "pkg": ()}, capacity)
        self.arrivals = _Rows({"n": (), "t": (), "seg": ()}, 4096)
        self.segment = 0
        self.segment_start = [0]
        self.lost_spans = []  # (start, stop) sample indices inserted for lost packets
        self.packets_lost = 0
        self._last_pkg = None
        #: samples of the reconnects' silences, counted by the session's EMG loop as it
        #: reconnects (:func:`assemble_emg` inserts them at the end)
        self.gap_samples = 0

    @property
    def n(self):
        return self.samples.n

    def seconds(self):
        """The EMG's own time so far: its samples with the silences' to be filled, / fs."""
        return (self.n + self.gap_samples) / float(self.fs)

    def new_segment(self):
        """The stream restarted (a reconnect): the next chunk does not follow the last."""
        if self.arrivals.n and self.arrivals["seg"][-1] == self.segment:
            self.segment += 1
            self.segment_start.append(self.n)
        self._last_pkg = None

    def add(self, chunk, t_arrival, timestamps=None, packages=None):
        chunk = np.asarray(chunk, dtype=float)
        m = chunk.shape[1]
        sdk_t = np.full(m, np.nan) if timestamps is None else np.asarray(timestamps, float)
        pkg = np.full(m, np.nan) if packages is None else np.asarray(packages, float)
        if packages is not None:
            p = pkg.astype(np.int64)
            seq = p if self._last_pkg is None else np.concatenate([[self._last_pkg], p])
            steps = np.mod(np.diff(seq), self.package_modulo)
            # lost before sample i of this chunk (steps[i - 1] when there was no previous)
            lost = np.where(steps == 0, 0, steps - 1)
            if self._last_pkg is None:
                lost = np.concatenate([[0], lost])
            self._last_pkg = int(p[-1])
            at = np.flatnonzero(lost)
            for i in at[::-1]:
                k = int(lost[i])
                prev = chunk[:, i - 1] if i > 0 else (self.samples["emg"][-1] if self.n
                                                      else chunk[:, 0])
                # linear interpolation across the lost samples (the EMG there is invented)
                w = np.arange(1, k + 1) / (k + 1)
                fill = prev[:, None] + (chunk[:, i] - prev)[:, None] * w
                chunk = np.concatenate([chunk[:, :i], fill, chunk[:, i:]], axis=1)
                sdk_t = np.concatenate([sdk_t[:i], np.full(k, np.nan), sdk_t[i:]])
                pkg = np.concatenate([pkg[:i], np.full(k, np.nan), pkg[i:]])
            if len(at):
                offset = 0
                for i in at:
                    start = self.n + int(i) + offset
                    self.lost_spans.append((start, start + int(lost[i])))
                    offset += int(lost[i])
                self.packets_lost += int(lost.sum())
                log.warning("%d EMG sample(s) lost (package numbers jumped); filled by "
                            "interpolation and annotated %s", int(lost.sum()), BAD_PACKET_LOSS)
        self.samples.add(emg=chunk.T, sdk_t=sdk_t, pkg=pkg)
        self.arrivals.add(n=[self.n], t=[t_arrival], seg=[self.segment])


def assemble_emg(store):
    """The EMG on one sample grid: ``(emg, sample_times, fit, spans, sdk_t, pkg)``.

    Between segments the samples missing for the time of the reconnect are inserted by
    linear interpolation; ``spans`` lists ``(start, stop, description)`` of inserted samples.
    """
    emg = store.samples["emg"].T.copy()
    sdk_t, pkg = store.samples["sdk_t"].copy(), store.samples["pkg"].copy()
    fit, a = fit_clock(store.arrivals["n"], store.arrivals["t"], store.arrivals["seg"],
                       store.fs)
    b = fit.seconds_per_sample
    spans = [(s, e, BAD_PACKET_LOSS) for s, e in store.lost_spans]
    seg_ids = sorted(a)
    inserted = 0
    for s_prev, s in zip(seg_ids[:-1], seg_ids[1:], strict=True):
        # the same sample index is a_s - a_prev later in segment s: that many samples' time
        missing = int(round((a[s] - a[s_prev]) / b))
        if missing <= 0:
            continue
        at = store.segment_start[s] + inserted
        prev = emg[:, at - 1] if at > 0 else emg[:, at]
        nxt = emg[:, at] if at < emg.shape[1] else prev
        w = np.arange(1, missing + 1) / (missing + 1)
        fill = prev[:, None] + (nxt - prev)[:, None] * w
        emg = np.concatenate([emg[:, :at], fill, emg[:, at:]], axis=1)
        sdk_t = np.concatenate([sdk_t[:at], np.full(missing, np.nan), sdk_t[at:]])
        pkg = np.concatenate([pkg[:at], np.full(missing, np.nan), pkg[at:]])
        spans = [(x + missing if x >= at else x, y + missing if x >= at else y, d)
                 for x, y, d in spans]
        spans.append((at, at + missing, BAD_EMG_GAP))
        inserted += missing
    first = a[seg_ids[0]]
    times = first + b * (np.arange(emg.shape[1]) + 1)
    return emg, times, fit, sorted(spans), sdk_t, pkg


def resample_angles(frame_t, angles, detected, sample_t, max_gap_s=MAX_GAP_S):
    """Angles ``(15, n)`` at ``sample_t`` and the no-hand spans ``[(start, stop)]`` (samples).

    Linear interpolation between the frames with a hand (held at the ends); a stretch of more
    than ``max_gap_s`` without a hand (between two detections, or from the first / to the
    last sample) is a span: the samples strictly between the two detections (1 µs of
    tolerance for the rounding of frame times).
    """
    n = len(sample_t)
    # "more than 200 ms": a gap of exactly 200 ms (one lost frame at 10 fps) is short, also
    # when the frame times' rounding makes it 200.0000001 ms
    max_gap_s = max_gap_s + 1e-6
    det = np.flatnonzero(detected)
    if len(det) == 0:
        return np.full((N_JOINTS, n), SAFE_POSE_DEG), [(0, n)] if n else []
    td, ad = frame_t[det], angles[det]
    out = np.vstack([np.interp(sample_t, td, ad[:, j]) for j in range(N_JOINTS)])
    edges = []
    if n and td[0] - sample_t[0] > max_gap_s:
        edges.append((0, int(np.searchsorted(sample_t, td[0], "left"))))
    big = np.flatnonzero(np.diff(td) > max_gap_s)
    for k in big:
        edges.append((int(np.searchsorted(sample_t, td[k], "right")),
                      int(np.searchsorted(sample_t, td[k + 1], "left"))))
    if n and sample_t[-1] - td[-1] > max_gap_s:
        edges.append((int(np.searchsorted(sample_t, td[-1], "right")), n))
    return out, [(s, e) for s, e in edges if e > s]


class LabelStore:
    """Frames as they are labelled: host time, landmarks (NaN without a hand), angles."""

    def __init__(self, capacity=4096):
        self.rows = _Rows({"t": (), "lm": (N_LANDMARKS, 3), "ang": (N_JOINTS,)}, capacity)
        self.detected = 0
        self._lock = threading.Lock()

    def add(self, t, landmarks, angles):
        with self._lock:
            self.rows.add(t=[t], lm=[landmarks], ang=[angles])
            self.detected += bool(np.isfinite(angles).all())

    def snapshot(self):
        with self._lock:
            return (self.rows["t"].copy(), self.rows["lm"].copy(), self.rows["ang"].copy())

    @property
    def n(self):
        return self.rows.n
