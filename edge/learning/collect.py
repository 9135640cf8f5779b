"""The label collector: the daemon's windows, predictions and labels, kept for the learner.

Made by the daemon when ``labels.source`` is set (a daemon-level object: it survives reloads).
The processing loop only copies into preallocated rings (:meth:`Collector.on_chunk`: the raw
EMG and one clock anchor per chunk; :meth:`Collector.on_window`; :meth:`Collector.on_prediction`)
and never waits: the labels are read by their own thread (:mod:`edge.learning.labels`), and
everything costly happens in the collector's thread, :data:`TICK_S` apart:

- the labels' LSL stamps are mapped to the daemon's sample count (the monotonic
  ``Pipeline.n_samples``) through the anchors, each the LSL time of a chunk's newest sample
  from the daemon's :class:`edge.sinks.clock.SampleClock` (the source's own stamps for an LSL
  EMG stream, else the arrival time on LSL's clock; the smallest offset of the neighbouring
  chunks is taken, as arrivals are only ever late);
- every ``learn.segment_s`` of windows is written as one kept segment
  (:class:`edge.learning.keep.KeepRing`), once the labels have passed its newest window by the
  delay and ``labels.max_gap_ms`` (or :data:`HOLD_S` have passed without labels), so every
  window's label neighbourhood is in its segment; labels within :data:`LABEL_MARGIN_MS` of
  the windows' span are included (neighbouring segments share some);
- after each segment, :meth:`edge.daemon.Daemon.live_error` gets the sum of
  |prediction - label| over the labelled angles of its windows (when there is at least one);
- the delay (``labels.delay_ms``; null: estimated by :func:`edge.learning.sync.estimate_offset`
  on the last :data:`EMG_S` s of raw EMG and the labels resampled to the EMG rate, first after
  :data:`DELAY_FIRST_S` s of labelled signal, then every :data:`DELAY_EVERY_S` s), measured
  from the model's own timing: the method's lag on the labels minus its lag on the model's
  predictions over the same buffer (the muscles lead the joints by some tens of ms, and a
  model is trained to that lead; what is left is the labels' own delay);
- ``keep_dir/daemon.json`` (:data:`edge.learning.keep.DAEMON_FILE`): pid, bundle, model sha256,
  written at start and after each reload, removed at stop.
"""

import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter1d

from edge.errors import UserError
from edge.joints import JOINT_NAMES
from edge.learning import keep
from edge.learning.labels import LabelRing, open_labels

log = logging.getLogger(__name__)

TICK_S = 0.25
#: Seconds of raw EMG kept for the delay estimate.
EMG_S = 150.0
#: Labelled signal before the first delay estimate, and between two (seconds).
DELAY_FIRST_S = 60.0
DELAY_EVERY_S = 180.0
#: A window older than this (seconds) is written even when no label has passed it.
HOLD_S = 3.0
#: Labels this far (ms) around a segment's windows (beyond the delay range) go with it.
LABEL_MARGIN_MS = 1000.0
#: Seconds between the newest kept window of an earlier run and this run's first on disk.
RUN_GAP_S = 60.0
#: Chunks remembered for the clock mapping.
ANCHORS = 4096


class WindowRing:
    """One bundle's windows as the pipeline made them (preallocated; one writer, the loop)."""

    def __init__(self, bundle, capacity):
        spec = bundle.spec
        self.cap = int(capacity)
        self.end = np.full(self.cap, -1, np.int64)
        self.x = np.zeros((self.cap, spec.n_features), np.float32)
        self.valid = np.zeros(self.cap, bool)
        self.adapted = np.zeros(self.cap, bool)
        self.pred = np.full((self.cap, bundle.n_joints), np.nan, np.float32)
        self.count = 0
        self.bundle = bundle
        self.model_sha256 = bundle.manifest["files"]["model.onnx"]["sha256"]
        self.features_sha256 = keep.features_identity(bundle)
        self.written = 0  # windows 0 .. written-1 are in segments (or lost)
        self.meta = {"fs": float(spec.fs), "hop": int(spec.hop), "seq_len": int(spec.seq_len),
                     "joints": list(bundle.joints.names), "model_sha256": self.model_sha256,
                     "features_sha256": self.features_sha256}

    def take(self, lo, hi):
        idx = np.arange(lo, hi) % self.cap
        return (self.end[idx].copy(), self.x[idx].copy(), self.valid[idx].copy(),
                self.adapted[idx].copy(), self.pred[idx].copy())


class Collector:
    """See the module docstring. ``daemon`` gives the bundle, the sample clock, ``cfg.labels``
    and ``cfg.learn`` and takes :meth:`~edge.daemon.Daemon.live_error`.

    Attributes
    ----------
    delay_ms : float or None
        The delay in use (fixed, or the latest estimate; None before one).
    delay_note : str
        Why there is no estimate (yet), or how the last one went.
    windows_kept, windows_labelled : int
        Windows written to segments, and those of them with a label.
    """

    def __init__(self, daemon, spec, reader=None):
        self.daemon, self.spec = daemon, spec
        cfg = daemon.cfg
        self.labels_cfg, self.learn_cfg = cfg.labels, cfg.learn
        bundle = daemon.bundle
        if tuple(bundle.joints.names) != tuple(JOINT_NAMES):
            raise UserError(f"labels {spec.text}: the bundle's joints "
                            f"({len(bundle.joints.names)}: {', '.join(bundle.joints.names[:3])}, "
                            "...) are not the 15 the camera labels give, in their order "
                            "(edge.joints); learning while in use needs a 15-angle bundle, or "
                            "run without labels.source")
        self.fs = float(bundle.spec.fs)
        self.n_channels = int(bundle.spec.n_channels)
        self.labels = LabelRing()
        self.reader = reader if reader is not None else open_labels(spec, cfg.labels,
                                                                    self.labels)
        learn = cfg.learn
        try:
            self.keep = keep.KeepRing(learn.keep_dir, learn.keep_minutes, learn.min_free_mb,
                                      self.fs)
        except OSError as exc:
            raise UserError(f"learn.keep_dir {learn.keep_dir}: cannot be used for the kept "
                            f"data ({exc.strerror or exc}); create it writable for the "
                            "daemon's user or point learn.keep_dir elsewhere") from exc
        self.segment_samples = learn.segment_s * self.fs
        self.run_offset = self._run_offset()
        self.delay_fixed = cfg.labels.delay_ms is not None
        self.delay_ms = cfg.labels.delay_ms
        self.delay_note = "fixed" if self.delay_fixed else "not estimated yet"
        self.delay_first_s, self.delay_every_s = DELAY_FIRST_S, DELAY_EVERY_S
        self.delay_ref_ms = None  # the same method's lag on the model's own predictions
        self._next_estimate = None  # labelled seconds at which the next estimate runs
        self.gap = cfg.labels.max_gap_ms * self.fs / 1000.0
        # the loop's rings
        self.windows = self._ring(bundle)
        self._retired = []
        self.emg = np.zeros((self.n_channels, int(EMG_S * self.fs)), np.float32)
        self.emg_end = 0  # sample after the newest in the EMG ring
        self.emg_start = None  # the first sample written
        self.anchor_sample = np.zeros(ANCHORS, np.float64)
        self.anchor_stamp = np.zeros(ANCHORS, np.float64)
        self.anchor_count = 0
        # the collector thread's own: the labels on the sample count, oldest first
        self.label_t = np.zeros(0, np.float64)
        self.label_y = np.zeros((0, bundle.n_joints), np.float32)
        self._labels_read = 0
        self.labelled_s = 0.0  # seconds of signal with a label (the delay estimate's clock)
        self.windows_kept = self.windows_labelled = 0
        self._spans = []  # seconds of windows per segment written (the kept minutes)
        self._stop = threading.Event()
        self._thread = None
        self._lock = threading.Lock()  # one writer of segments: the thread, or stop()

    def _run_offset(self):
        """Where this run's sample count starts on disk: a minute after the newest kept
        window of an earlier run (0 for an empty ring)."""
        for path in reversed(keep.list_segments(self.keep.dir)):
            try:
                with np.load(path, allow_pickle=False) as z:
                    if z["end"].shape[0]:
                        return int(z["end"][-1]) + int(RUN_GAP_S * self.fs)
            except (OSError, ValueError, KeyError, EOFError):
                continue
        return 0

    def _ring(self, bundle):
        step = self.daemon.step
        per_s = self.fs / step
        # a segment and its hold-back, and at least the EMG buffer's span: the delay's
        # reference is the model's predictions over that buffer
        span = max(self.learn_cfg.segment_s + 2 * HOLD_S + 30.0, EMG_S)
        return WindowRing(bundle, int(span * per_s))

    # ------------------------------------------------------------------ the loop's side
    def on_chunk(self, start, chunk):
        """The chunk about to be pushed (samples ``start ..``): raw EMG and a clock anchor."""
        n = chunk.shape[1]
        if not n or chunk.shape[0] != self.n_channels:
            return
        cap = self.emg.shape[1]
        if n > cap:
            chunk, start, n = chunk[:, -cap:], start + n - cap, cap
        i = start % cap
        first = min(n, cap - i)
        self.emg[:, i:i + first] = chunk[:, :first]
        if first < n:
            self.emg[:, :n - first] = chunk[:, first:]
        if self.emg_start is None:
            self.emg_start = start
        self.emg_end = start + n
        clock = self.daemon.sample_clock
        stamp = clock.stamp(start + n - 1) if clock is not None else None
        if stamp is not None:
            j = self.anchor_count % ANCHORS
            self.anchor_sample[j] = start + n - 1
            self.anchor_stamp[j] = stamp
            self.anchor_count += 1

    def on_window(self, end, vector, valid, adapted):
        ring = self.windows
        j = ring.count % ring.cap
        ring.end[j] = end
        ring.x[j] = vector
        ring.valid[j] = valid
        ring.adapted[j] = adapted
        ring.pred[j] = np.nan
        ring.count += 1

    def on_prediction(self, t, raw, guarded):
        ring = self.windows
        j = (ring.count - 1) % ring.cap
        if ring.end[j] == t:
            ring.pred[j] = raw

    # ------------------------------------------------------------------ control
    def start(self):
        clock = self.daemon.sample_clock
        if clock is not None and self.spec.kind in ("lsl", "camera"):
            try:  # arrival times on LSL's clock, for a source without stamps of its own
                from edge.sources.lsl import import_lsl  # mne-lsl imports mne: only when used

                clock.calibrate(import_lsl().local_clock)
            except UserError as exc:
                log.error("labels %s: %s", self.spec.text, exc)
        self.write_daemon_file()
        self.reader.start()
        self._thread = threading.Thread(target=self._run, name="labels-collect", daemon=True)
        self._thread.start()
        log.info("labels %s: keeping %g s segments in %s (the newest %g min)", self.spec.text,
                 self.learn_cfg.segment_s, self.keep.dir, self.learn_cfg.keep_minutes)

    def stop(self):
        """Stop reading, write what is left (its labels as they are), remove the daemon file."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.reader.stop()
        try:
            with self._lock:
                self._read_labels()
                for ring in [*self._retired, self.windows]:
                    self._write(ring, final=True)
                self._retired = []
        except Exception:  # noqa: BLE001 - stopping must go on; the segments written stay
            log.exception("labels: writing the last segment failed")
        (self.keep.dir / keep.DAEMON_FILE).unlink(missing_ok=True)

    def reloaded(self):
        """After a successful reload (the loop's thread, before the next chunk): the new
        bundle's windows go to a ring of their own, the old one is written out."""
        old = self.windows
        self.windows = self._ring(self.daemon.bundle)
        with self._lock:
            self._retired.append(old)
        self.write_daemon_file()

    def write_daemon_file(self):
        b = self.daemon.bundle
        data = {"pid": os.getpid(), "bundle": str(Path(b.model_path).parent),
                "model_sha256": b.manifest["files"]["model.onnx"]["sha256"]}
        path = self.keep.dir / keep.DAEMON_FILE
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            tmp.write_text(json.dumps(data))
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("labels: cannot write %s (%s); the learner cannot ask for a reload",
                        path, exc)

    # ------------------------------------------------------------------ the thread
    def _run(self):
        while not self._stop.wait(TICK_S):
            try:
                with self._lock:
                    self._read_labels()
                    for ring in list(self._retired):
                        if self._write(ring, final=self._done(ring)):
                            self._retired.remove(ring)
                    self._write(self.windows)
                self._maybe_estimate()
            except Exception:  # noqa: BLE001 - the collector never ends the daemon
                log.exception("labels: the collector failed; trying again")
                self._stop.wait(1.0)

    def to_samples(self, stamps):
        """LSL stamps → (fractional) samples of the daemon's count; None without anchors."""
        n = min(self.anchor_count, ANCHORS - 64)
        if n < 1:
            return None
        idx = np.arange(self.anchor_count - n, self.anchor_count) % ANCHORS
        a_s, a_t = self.anchor_sample[idx], self.anchor_stamp[idx]
        off = minimum_filter1d(a_t - a_s / self.fs, 17, mode="nearest")
        j = np.clip(np.searchsorted(a_t, stamps), 0, n - 1)
        return (stamps - off[j]) * self.fs

    def _read_labels(self):
        stamps, rows, self._labels_read = self.labels.since(self._labels_read)
        if len(stamps):
            t = self.to_samples(stamps)
            if t is None:
                return  # no EMG yet: a label of nothing
            if rows.shape[1] != self.label_y.shape[1]:
                return
            # the labels stay in time order: after a stall the sample count stood still while
            # the clock went on, and labels mapped across it could come out of order
            last = self.label_t[-1] if len(self.label_t) else -np.inf
            order = t > np.maximum.accumulate(np.r_[last, t[:-1]])
            if not order.all():
                t, rows = t[order], rows[order]
                if not len(t):
                    return
            ok = np.isfinite(rows).all(axis=1)
            if len(self.label_t):  # the span from the last label before these counts too
                t = np.r_[self.label_t[-1], t]
                ok = np.r_[bool(np.isfinite(self.label_y[-1]).all()), ok]
            d = np.diff(t)
            self.labelled_s += float(d[ok[1:] & ok[:-1] & (d <= self.gap)].sum()) / self.fs
            self.label_t = np.concatenate([self.label_t, t[len(t) - len(rows):]])
            self.label_y = np.concatenate([self.label_y, rows])
        keep_from = self.emg_end - (EMG_S + 2 * self.learn_cfg.segment_s + 30.0) * self.fs
        if len(self.label_t) and self.label_t[0] < keep_from:
            k = int(np.searchsorted(self.label_t, keep_from))
            self.label_t, self.label_y = self.label_t[k:], self.label_y[k:]

    def _delay_samples(self):
        return (self.delay_ms or 0.0) * self.fs / 1000.0

    def _label_cut(self, ring):
        """Windows ending at or before this sample have all their labels; None: no label."""
        if not len(self.label_t):
            return None
        return self.label_t[-1] - max(self._delay_samples(), 0.0) - self.gap

    def _done(self, ring):
        """A retired ring is complete: the labels passed its newest window, or time did."""
        c = ring.count
        if c == 0 or self._passed(ring):
            return True
        cut = self._label_cut(ring)
        return cut is not None and cut >= ring.end[(c - 1) % ring.cap]

    def _passed(self, ring):
        """The newest EMG is :data:`HOLD_S` past the ring's newest window."""
        c = ring.count
        return c == 0 or self.emg_end - ring.end[(c - 1) % ring.cap] > HOLD_S * self.fs

    def _write(self, ring, final=False):
        """Write the ring's complete segments (``final``: everything it holds). Returns True
        when nothing of it is left."""
        while True:
            count = ring.count - (0 if final else 1)  # the newest may still get its prediction
            lo = max(ring.written, count - ring.cap + 8)
            if lo > ring.written:
                log.warning("labels: %d windows were not kept (the collector fell behind)",
                            lo - ring.written)
                ring.written = lo
            if count <= lo:
                return True
            ends = ring.end[np.arange(lo, count) % ring.cap]
            first = ends[0]
            limit = first + self.segment_samples
            cut = self._label_cut(ring)
            hold = self.emg_end - HOLD_S * self.fs
            ready_to = max(cut if cut is not None else -np.inf, hold)
            if not final:
                if ends[-1] < limit or ready_to < limit:
                    return False
            k = int(np.searchsorted(ends, limit)) if not final else len(ends)
            if k == 0:
                return True
            self._segment(ring, lo, lo + k)
            ring.written = lo + k

    def _segment(self, ring, lo, hi):
        end, x, valid, adapted, pred = ring.take(lo, hi)
        margin = (LABEL_MARGIN_MS + self.labels_cfg.max_gap_ms) * self.fs / 1000.0
        a = int(np.searchsorted(self.label_t, end[0] - margin))
        b = int(np.searchsorted(self.label_t, end[-1] + margin, side="right"))
        meta = dict(ring.meta, delay_ms=float(self.delay_ms or 0.0), created=time.time(),
                    delay_source=("fixed" if self.delay_fixed else
                                  "estimated" if self.delay_ms is not None else "none"),
                    labels=self.spec.text)
        # on disk the sample count goes on from the ring's newest (a restarted daemon counts
        # from 0 again): later segments end later, and no sequence joins two runs
        seg = keep.Segment(end=end + self.run_offset, x=x, valid=valid, adapted=adapted,
                           pred=pred, label_t=self.label_t[a:b] + self.run_offset,
                           label_y=self.label_y[a:b].copy(), meta=meta)
        y = keep.labels_at(seg, self.fs, max_gap_ms=self.labels_cfg.max_gap_ms)
        self.windows_kept += len(end)
        self.windows_labelled += int(np.isfinite(y).all(axis=1).sum())
        if self.keep.add(seg) is not None:
            self._spans.append(len(end) * self.daemon.step / self.fs)
        both = np.isfinite(y) & np.isfinite(pred)
        n = int(both.sum())
        if n:
            err = float(np.abs(pred[both] - y[both]).sum())
            self.daemon.live_error(int(end[-1]), err, n, ring.model_sha256)

    # ------------------------------------------------------------------ the delay
    def _maybe_estimate(self):
        if self.delay_fixed:
            return
        if self._next_estimate is None:
            self._next_estimate = self.delay_first_s
        if self.labelled_s < self._next_estimate:
            return
        self._next_estimate = self.labelled_s + self.delay_every_s
        self.estimate_delay()

    def estimate_delay(self):
        """Estimate the delay on the running buffer now (the collector's thread; a test may
        call it). Returns the report, or None when the buffer is too short."""
        cap = self.emg.shape[1]
        hi = self.emg_end
        lo = max(hi - cap, self.emg_start or 0)
        n = hi - lo
        n_seg = min(4, int(n / self.fs // 30.0))
        if n_seg < 2 or len(self.label_t) < 2:
            self.delay_note = "not estimated yet (too little labelled signal)"
            return None
        emg = self.emg[:, np.arange(lo, hi) % cap].astype(float)
        emg[~np.isfinite(emg)] = 0.0
        grid = np.arange(lo, hi, dtype=float)
        y = keep.labels_between(self.label_t, self.label_y, grid, self.gap).astype(float)
        ok = np.isfinite(y).all(axis=1)
        if ok.mean() < 0.5:
            self.delay_note = "not estimated yet (a hand in view for under half the buffer)"
            return None
        # no hand in view: the last pose held (no speed, so no timing information there)
        first = int(np.argmax(ok))
        y[:first] = y[first]
        idx = np.where(ok, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        y = y[idx]
        # scipy.signal (and what it imports) only once a delay is estimated: the daemon's
        # cold start stays without it
        from edge.learning.sync import estimate_offset

        report = estimate_offset(emg, y.T, self.fs, n_segments=n_seg, min_segment_s=30.0,
                                 warn=False)
        if report.applied:
            old = self.delay_ms
            # the method's lag on the model's own predictions is the timing the model was
            # trained to (the muscles lead the joints): the labels' delay is measured from it
            ref = self._prediction_lag(emg, lo, hi, n_seg)
            self.delay_ms = float(report.offset_ms) - (ref or 0.0)
            self.delay_ref_ms = ref
            self.delay_note = "estimated" if ref is not None else \
                "estimated (not referenced to the model's own timing)"
            if old is None or abs(old - self.delay_ms) >= 5.0:
                log.info("labels %s: delay %s%.0f ms (correlation %.2f over %.0f s)",
                         self.spec.text, "" if old is None else f"{old:.0f} -> ",
                         self.delay_ms, report.correlation, n / self.fs)
        else:
            self.delay_note = f"estimate not applied ({report.status})"
            log.info("labels %s: delay estimate not applied: %s", self.spec.text,
                     report.reason)
        return report

    def _prediction_lag(self, emg, lo, hi, n_seg):
        """The sync method's lag between the EMG and the model's own predictions over the
        same buffer (ms), or None when there are too few or they are too flat to tell."""
        ring = self.windows
        end, pred = ring.end.copy(), ring.pred.copy()
        ok = (end >= lo) & (end < hi) & np.isfinite(pred).all(axis=1)
        if ok.sum() < 100:
            return None
        order = np.argsort(end[ok])
        t, y = end[ok][order].astype(float), pred[ok][order]
        grid = np.arange(lo, hi, dtype=float)
        g = keep.labels_between(t, y, grid, 4.0 * ring.bundle.spec.hop).astype(float)
        have = np.isfinite(g).all(axis=1)
        if have.mean() < 0.5:
            return None
        first = int(np.argmax(have))
        g[:first] = g[first]
        idx = np.where(have, np.arange(len(grid)), 0)
        np.maximum.accumulate(idx, out=idx)
        from edge.learning.sync import estimate_offset  # scipy.signal: as estimate_delay

        rep = estimate_offset(emg, g[idx].T, self.fs, n_segments=n_seg, min_segment_s=30.0,
                              warn=False)
        return float(rep.offset_ms) if rep.applied else None

    # ------------------------------------------------------------------ status
    def kept_minutes(self):
        spans = self._spans[self.keep.pruned:] if self.keep.pruned < len(self._spans) else []
        return sum(spans) / 60.0

    def status(self):
        """``labels lsl:NAME 84% of windows, delay 78 ms, kept 12.5 min`` (the summary)."""
        r = self.reader
        state = "" if r.state == "streaming" else f" {r.state} ({r.message})"
        share = (f"{100.0 * self.windows_labelled / self.windows_kept:.0f}% of windows"
                 if self.windows_kept else "- of windows")
        if self.delay_ms is None:
            delay = f"delay {self.delay_note}"
        else:
            delay = f"delay {self.delay_ms:.0f} ms" + (" (fixed)" if self.delay_fixed else "")
        kept = self.keep.stopped or f"kept {self.kept_minutes():.1f} min"
        return f"labels {self.spec.text}{state} {share}, {delay}, {kept}"

    def state(self):
        """The live view's fields."""
        return {"source": self.spec.text, "stream": self.reader.state,
                "message": self.reader.message,
                "labelled_share": (self.windows_labelled / self.windows_kept
                                   if self.windows_kept else None),
                "delay_ms": self.delay_ms, "delay": self.delay_note,
                "kept_min": self.kept_minutes(), "keeping": self.keep.stopped is None,
                "status": self.status()}
