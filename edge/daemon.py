"""The trr-edge daemon loop: source → pipeline → hand, supervised.

Faults in the inputs never end the loop:

- no samples for ``stream.stall_ms`` (200 ms): the hand goes to its safe pose, the status
  says so, the source reconnects with back-off and the filters and windows restart;
- a package-number gap: the filters and windows restart (1.2 s without predictions);
- NaN, inf or saturated samples: the windows they touch are skipped and counted;
- a source that fails again right after reconnecting: the reconnects back off
  (``stream.reconnect_min_s`` doubling up to ``reconnect_max_s``) and the log says so once,
  then at most every ``LOG_REPEAT_S``;
- a source that never delivers a sample (no armband answered): said plainly, retried; a run
  with ``duration_s`` that got no sample at all exits 1;
- an exception of an unexpected class from the source: logged with its traceback, handled as
  a stall;
- a window whose numbers overflow: skipped and counted like a NaN window;
- a window the artifact gate refuses (``potato.threshold_sigma``: a lifted electrode, a cable
  knock): skipped like a NaN window, counted as ``artifact windows``; the guard holds and the
  hand goes safe if they persist;
- a failing hand sink: retried in the background (:class:`edge.sinks.ResilientSink`);
- a failing observer (``also``: an LSL outlet, stdout): retried in the background by its own
  wrapper (:class:`edge.sinks.Observers`); the hand never sees it;
- a failing telemetry file (full disk): reported once, telemetry off;
- no prediction for ``guard.safe_after_ms``: safe pose (and the hand sinks' writer threads
  send it by themselves when targets stop, even while this loop is blocked);
- SIGTERM or SIGINT: safe pose, ``STOPPING=1``, exit 0 within a second.

Reload (SIGHUP, ``systemctl reload trr-edge``, :meth:`Daemon.request_reload`): the signal
handler only sets a flag; the loop, at the top of its next cycle, sends ``RELOADING=1``, puts
the hand in its safe pose, re-reads the config (``Daemon.config_loader``: ``trr-edge run``
re-reads its file with the start's command-line flags applied again) and the bundle it names,
and checks both with the one validation ``check`` uses (:func:`edge.validate.validate`, then
the source's rate and channels). If anything is refused, the old bundle, model and config keep
running, and the log and ``STATUS=`` say why. Otherwise the new bundle's model, guard and a new
pipeline replace the old ones: new filters, windows, sequences and guard history, so the first
prediction of the new model comes from a full sequence of signal read after the swap and no
sequence mixes the two. Either way ``READY=1`` ends the reload. A reload may change the bundle,
``int8``, ``guard`` (but ``guard.safe_after_ms``), ``rate_hz``, ``telemetry``,
``stream``, ``adapt`` and ``potato`` (a reload to a bundle with the running one's features
and the same ``adapt``/``potato`` settings and rate carries the session's adaptation into the
new pipeline; any other reload is a new session: the adaptation starts over);
the keys in :data:`RESTART_ONLY` (the source, the hand and their options, the
hand's own safe-pose timeout, the monitor, the log level) keep their running values, with a
warning that they need ``systemctl restart trr-edge``. The load runs in the loop thread
(~0.1-1 s): the hand sits in its safe pose meanwhile and its writer thread stays alive.

Swaps and rollback (docs/learning.md): the bundle that ran before a reload that changed the
model is kept in memory; :meth:`Daemon.live_error` entries judge the swap
(:class:`edge.learning.rollback.RollbackWatch`, at the top of a loop cycle), and a swap that
made the live error worse is rolled back as a reload does, the config's ``current`` link
re-pointed at the previous bundle (in memory only when the config names no such link).

Any other exception (a bug) still sends the safe pose first, then ends the process with its
traceback and a non-zero status, for the service manager to restart it.

``WATCHDOG=1`` goes out only after a loop cycle completes, so a hung loop is restarted by
systemd.
"""

import copy
import logging
import os
import signal
import threading
import time

import numpy as np

from edge.bundle import load_bundle
from edge.bundle.deploy import BUNDLES, deployed_target, switch_current
from edge.endpoints import registry
from edge.endpoints.contract import SourceError
from edge.errors import UserError
from edge.guard import Guard, OneEuro
from edge.learning import decisions
from edge.learning.collect import Collector
from edge.learning.keep import features_identity
from edge.learning.labels import parse_labels
from edge.learning.rollback import RollbackWatch
from edge.model import Model
from edge.monitor import Monitor, SystemProbe
from edge.notify import Notifier
from edge.pipeline import Pipeline, adapt_options, step_for_rate
from edge.sinks.clock import SampleClock
from edge.sinks.resilient import Observers, ResilientSink
from edge.sinks.telemetry import TelemetryWriter
from edge.validate import check_guard, validate

log = logging.getLogger(__name__)

#: While a fault repeats, its log line is repeated at most this often (seconds).
LOG_REPEAT_S = 10.0

#: Config keys a reload does not apply: the source, the hand and the observers (and every
#: endpoint kind's section and key: the view binds its port once) are opened once, the hand's
#: writer thread has its own copy of ``guard.safe_after_ms``, the monitor and the log level are
#: set at start, and so are the label collector's source and ring (``labels``, the ``learn``
#: keys of the kept data). They keep their running values until a restart.
RESTART_ONLY = ("source", "hand", "also", "guard.safe_after_ms", "monitor", "log_level",
                "duration_s", "labels", "learn.keep_dir", "learn.keep_minutes",
                "learn.min_free_mb", "learn.segment_s",  # the label collector's, set at start
                *registry.restart_only_keys())


def _get(cfg, key):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _set(cfg, key, value):
    *parents, last = key.split(".")
    for part in parents:
        cfg = getattr(cfg, part)
    setattr(cfg, last, value)


def model_sha(bundle):
    """The sha256 of a bundle's model (what the live-error entries name)."""
    return bundle.manifest["files"]["model.onnx"]["sha256"]


def bundle_identity(bundle):
    """What names a bundle in the log: its directory (resolved) and its model's sha256."""
    return f"{bundle.model_path.parent} (model sha256 {model_sha(bundle)[:12]})"


def bundle_dir(bundle):
    """A bundle's directory, every link resolved (what a rollback points ``current`` at)."""
    return os.path.realpath(bundle.model_path.parent)


def _decision_line(rec):
    """A log line for a decision the learner (or another process) recorded."""
    event = rec.get("event")
    cand = rec.get("candidate") or rec.get("bundle") or "?"
    why = f": {rec['why']}" if rec.get("why") else ""
    errs = ""
    if rec.get("running_ae") is not None and rec.get("candidate_ae") is not None:
        errs = f" (running {rec['running_ae']} deg, candidate {rec['candidate_ae']} deg)"
    if event == "rolled_back":
        return f"rollback recorded: {cand}{why}{errs}"
    return f"learner: candidate {cand} {event}{why}{errs}"


def make_guard(bundle, cfg):
    g = cfg.guard
    smoothing = None
    if g.smoothing == "one_euro":
        smoothing = OneEuro(bundle.n_joints, g.min_cutoff, g.beta, g.d_cutoff)
    safe = None
    if g.safe_pose is not None:
        check_guard(g, bundle.n_joints, getattr(cfg, "where", "config"))
        safe = np.asarray(g.safe_pose, dtype=float)
    return Guard(bundle.joints.lower, bundle.joints.upper, g.max_speed_dps, safe,
                 g.safe_after_ms / 1000.0, smoothing)


class Daemon:
    """Runs the processing loop until stopped.

    Parameters
    ----------
    cfg : edge.config.Config
    bundle : edge.bundle.Bundle
    model : edge.model.Model
    source : edge.sources.Source, optional
        Default: from ``cfg.source``.
    sink : sink, optional
        Default: from ``cfg.hand``.
    notifier : edge.notify.Notifier, optional

    Attributes
    ----------
    config_loader : callable or None
        Returns the config a reload applies (``trr-edge run``: its file re-read, with the
        command-line flags of the start). None: the running config again, so a reload re-reads
        the bundle directory it names (e.g. a ``current`` link that was re-pointed).
    reloads : list of dict
        One entry per reload: ``ok``, ``started`` (``time.monotonic()``), ``seconds``,
        ``sample`` (sample index of the swap, the first sample the new pipeline sees; None when
        refused), ``bundle`` (the one running afterwards), ``carried`` (the adaptation went on
        into the new pipeline), ``message``.
    previous : dict or None
        What ran before the last reload that changed the model: ``cfg``, ``bundle``,
        ``model``, ``directory`` (resolved); what a rollback returns to.
    rollbacks : list of dict
        One entry per rollback the daemon did itself: ``started``, ``seconds``, ``sample``,
        ``from`` / ``to`` (bundle directories), ``before`` / ``after`` (mean live error,
        degrees), ``before_s`` / ``after_s`` (labelled seconds), ``link`` (``current`` was
        re-pointed; False: in memory only), ``message``.
    swaps : list of Verdict
        The judgement of each swap (:class:`edge.learning.rollback.Verdict`: kept, rolled
        back, not judged).
    learn_counts : dict or None
        The decisions log's counts (``edge.learning.decisions.count``) with ``rolled_back``
        at least the daemon's own, as of the last summary; None before.
    """

    def __init__(self, cfg, bundle, model, source=None, sink=None, notifier=None):
        # as `check` does; what it parsed is what is opened here
        found = validate(cfg, bundle, source=source is None, hand=sink is None)
        self.cfg, self.bundle, self.model = cfg, bundle, model
        self.source = source if source is not None else \
            registry.open_endpoint(found.source, cfg, bundle, "source")
        # a source that learns its shape when it runs (LSL) checks it then
        self.source.expect(bundle.spec.fs, bundle.spec.n_channels, bundle.check_source)
        bundle.check_source(self.source.fs, self.source.n_channels)
        self.step = step_for_rate(bundle.spec, cfg.rate_hz)
        inner = sink if sink is not None else \
            registry.open_endpoint(found.hand, cfg, bundle, "hand")
        retry = cfg.stream.reconnect_min_s, cfg.stream.reconnect_max_s
        self.sink = ResilientSink(inner, *retry)
        # observers beside the hand (also: docs/lsl.md), each isolated from it
        self.observers = Observers([registry.open_endpoint(e, cfg, bundle, "observer")
                                    for e in found.also], *retry)
        # sinks that stamp each prediction with its newest sample's time (LSL) share a clock
        self.sample_clock = None
        for s in [self.sink, *self.observers.sinks]:
            if s.needs_sample_clock:
                self.sample_clock = self.sample_clock or SampleClock(bundle.spec.fs)
                s.use_clock(self.sample_clock)
        self._observe = self.observers if self.observers else None
        # labels while in use (labels.source; docs/learning.md): the collector maps their LSL
        # stamps to the sample count through the same clock, and keeps windows and labels
        self.collector = None
        labels = parse_labels(cfg.labels.source, getattr(cfg, "where", ""))
        if labels is not None:
            self.sample_clock = self.sample_clock or SampleClock(bundle.spec.fs)
            self.collector = Collector(self, labels)
        self.guard = make_guard(bundle, cfg)
        self.notifier = notifier if notifier is not None else Notifier()
        self.monitor = Monitor(SystemProbe(cfg.monitor.sysfs_root),
                               cfg.monitor.sample_every_s, cfg.monitor.summary_every_s)
        self.telemetry = TelemetryWriter(cfg.telemetry) if cfg.telemetry else None
        self.pipeline = self._make_pipeline(cfg, bundle, model, self.step, self.guard,
                                            self.telemetry)
        self.monitor.hand_state = self.sink.hand_state  # ResilientSink: {} for a v1 hand
        if self.collector is not None:
            self.monitor.labels_status = self.collector.status
        # a source that takes the ``wanted`` hint (the armband's) is told the samples the next
        # window needs before each read, and polls accordingly
        self._wants = self.source.takes_wanted
        self.stop_event = threading.Event()
        self.reload_event = threading.Event()
        self.config_loader = None
        self.reloads = []
        self.live_errors = []  # (end, err_sum, n, model sha256) per kept segment (live_error)
        # the swaps and the rollback (docs/learning.md, "Swaps and rollback")
        self.previous = None
        self.rollbacks = []
        self.swaps = []
        self.watch = RollbackWatch(cfg.learn.rollback_after_s, cfg.learn.rollback_window_s,
                                   cfg.learn.rollback_margin, bundle.n_joints, cfg.rate_hz)
        self._decisions = self._tail(cfg.learn.keep_dir)
        self.learn_counts = None
        self.monitor.learn_status = self._learn_text  # polled at summary time only
        # what validate() checks on a reload: as here, only what the daemon opened itself
        self._checks = {"source": source is None, "hand": sink is None}
        self.stall_s = cfg.stream.stall_ms / 1000.0
        self.ready = False
        self.safe = True  # the hand is in (or was sent to) the safe pose
        self.state = "starting"
        self.samples_received = 0  # over the whole run, every reconnect included
        self.stalls_in_a_row = 0  # stalls since the source last delivered samples
        self._stall_log = RateLimitedLog(LOG_REPEAT_S)
        self._t_start = None
        # services beside the loop (the live view), from their own threads: the loop does
        # nothing for them
        self.services = [e.kind.start(e, self, getattr(cfg, "where", ""))
                         for e in found.services]
        self.view = next((s for e, s in zip(found.services, self.services, strict=True)
                          if e.name == "view"), None)

    # ------------------------------------------------------------------ learning
    def live_error(self, end, err_sum, n, model_sha256):
        """The live error of one kept segment (called by the label collector's thread):
        ``err_sum`` the sum of |prediction - label| (degrees) over ``n`` labelled angles of
        windows up to sample ``end``, made by the model ``model_sha256``. What judges a swap
        (the rollback): only appended here, judged by the loop at the top of a cycle."""
        self.live_errors.append((int(end), float(err_sum), int(n), model_sha256))
        self.watch.add(end, err_sum, n, model_sha256)

    @staticmethod
    def _tail(keep_dir):
        """The decisions log's reader, past what it held already (counted, not logged)."""
        tail = decisions.Tail(keep_dir)
        try:
            tail.poll()
        except Exception:  # noqa: BLE001 - a foreign file must not stop the start
            log.warning("decisions log in %s unreadable", keep_dir, exc_info=True)
        return tail

    def _learn_text(self):
        """The summary's ``learn`` part (the loop thread, at summary time): the decisions
        log's counts since the start of the log, each new decision logged once."""
        try:
            counts = dict(self._decisions.poll())
            fresh = self._decisions.fresh
        except Exception:  # noqa: BLE001 - a foreign file must not end the loop
            log.warning("decisions log %s unreadable", self._decisions.path, exc_info=True)
            counts, fresh = dict(decisions.count([])), []
        for rec in fresh:
            if rec.get("pid") != os.getpid():  # the daemon logged its own when it made them
                log.info("%s", _decision_line(rec))
        counts["rolled_back"] = max(counts["rolled_back"], len(self.rollbacks))
        self.learn_counts = counts
        if not any(counts.values()):
            return None
        return (f"{counts['deployed']} deployed, {counts['rejected']} rejected, "
                f"{counts['rolled_back']} rolled back")

    def _learning_reloaded(self):
        """After a successful reload: the collector keeps the new bundle's windows apart and
        rewrites the daemon file."""
        if self.collector is not None:
            self.collector.reloaded()

    # ------------------------------------------------------------------ control
    def request_stop(self, *_):
        self.stop_event.set()

    def request_reload(self, *_):
        """Ask the loop to reload config and bundle (the SIGHUP handler: only sets a flag)."""
        self.reload_event.set()

    def install_signals(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self.request_stop)
        signal.signal(signal.SIGHUP, self.request_reload)

    def _sleep(self, seconds):
        """Sleep in slices so a stop request is honoured within ~50 ms."""
        return self.stop_event.wait(seconds)

    def _status(self, text):
        log.info(text)
        self.notifier.status(text)

    def _make_pipeline(self, cfg, bundle, model, step, guard, telemetry, adaptation=None):
        """The pipeline for ``bundle``: on a live (paced) source its guard runs on the
        monotonic clock and predictions from signal older than ``guard.safe_after_ms`` are not
        sent; a fast replay keeps the sample clock (its time runs faster than the wall's).
        ``adaptation``: a session's, carried over (:meth:`_carry`)."""
        live = bool(self.source.paced)
        on_prediction, on_window = self._observe, None  # LSL / --also
        if self.collector is not None:  # the label collector keeps windows and predictions
            on_window = self.collector.on_window
            on_prediction = self.collector.on_prediction if on_prediction is None else \
                Both(on_prediction, self.collector.on_prediction)
        return Pipeline(bundle, model, step, guard, self.sink, telemetry, self.monitor,
                        cfg.stream.saturation_uv, cfg.stream.settle_samples,
                        **adapt_options(cfg), on_prediction=on_prediction,
                        guard_clock=time.monotonic if live else None,
                        stale_s=guard.safe_after_s if live else None, adaptation=adaptation,
                        on_window=on_window)

    def _go_safe(self, why):
        if not self.safe:
            self.sink.safe_pose()
            self.pipeline.hold_safe()
            self.safe = True
            log.warning("hand to safe pose: %s", why)

    # ------------------------------------------------------------------ connection
    def _connect(self, first=False):
        """(Re)start the source with back-off until it streams or a stop is requested."""
        delay = self.cfg.stream.reconnect_min_s
        while not self.stop_event.is_set():
            try:
                if first:
                    self.source.start()
                else:
                    self.source.reconnect()
                    self.monitor.reconnects += 1
                return True
            except Exception as exc:  # noqa: BLE001 - SourceError, or a driver's own error
                if not isinstance(exc, SourceError):
                    log.error("source %s: unexpected %s while starting", self.source.name,
                              type(exc).__name__, exc_info=True)
                self._status(f"source {self.source.name} unavailable ({exc}); retrying in "
                             f"{delay:.1f} s")
                # a reconnect attempt is a completed, healthy cycle of the loop
                self.notifier.watchdog_ping()
                if self._sleep(delay):
                    return False
                delay = min(delay * 2, self.cfg.stream.reconnect_max_s)
        return False

    # ------------------------------------------------------------------ loop
    def run(self, duration_s=None):
        """Process until stopped (or ``duration_s`` elapsed, or a fast replay ends).

        Returns the exit status: 0, or 1 when a timed run received no sample at all. Every
        way out, an unexpected exception included, goes through :meth:`_shutdown` (the safe
        pose) first.
        """
        try:
            self._loop(duration_s)
        except BaseException as exc:
            if not isinstance(exc, KeyboardInterrupt):
                log.critical("unexpected %s in the processing loop: %s; hand to its safe pose, "
                             "exiting for the service manager to restart the daemon",
                             type(exc).__name__, exc)
            self._shutdown()
            raise
        status = 0
        if duration_s is not None and self.samples_received == 0 and \
                not self.stop_event.is_set():
            log.error("no EMG sample arrived in %.0f s: %s", duration_s,
                      self.source.no_data_hint)
            status = 1
        self._shutdown()
        return status

    def _loop(self, duration_s):
        self.sink.open()
        self.observers.open()  # LSL / --also: a failing open is retried in the background
        if self.collector is not None:
            self.collector.start()  # its own threads: the loop only fills its rings
        self._t_start = t_start = time.monotonic()
        if not self._connect(first=True):
            return
        last_data = time.monotonic()
        summary_due = False
        while not self.stop_event.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t_start >= duration_s:
                break
            if self.reload_event.is_set() or self._judge():
                if self.reload_event.is_set():
                    self._reload()
                # the load took a while: that is not a stall of the source
                last_data = time.monotonic()
                self.notifier.watchdog_ping()
                continue
            if self._wants:  # the source polls only as often as the next window needs
                self.source.wanted = self.pipeline.samples_wanted()
            try:
                chunk = self.source.read()
            except Exception as exc:  # noqa: BLE001 - SourceError, or a driver's own error
                if not isinstance(exc, SourceError):
                    log.error("source %s: unexpected %s while reading; handled as a stall",
                              self.source.name, type(exc).__name__, exc_info=True)
                self._stalled(f"source error: {exc}")
                last_data = time.monotonic()
                continue
            now = time.monotonic()
            if chunk.shape[1]:
                if not self.ready:
                    self.ready = True
                    self.state = "running"
                    self.notifier.ready(f"streaming from {self.source.name}; warming up")
                    log.info("source %s streaming; first prediction after %.1f s of signal",
                             self.source.name, self.bundle.spec.context / self.bundle.spec.fs)
                if self.stalls_in_a_row:
                    self._stall_log.resolved(f"stream back after {self.stalls_in_a_row} "
                                             "stall(s)")
                    self.stalls_in_a_row = 0
                self.samples_received += chunk.shape[1]
                if self.source.take_gap():
                    self.monitor.dropped_samples = self.source.dropped
                    self.pipeline.reset()
                    log.warning("samples lost: filters restarted")
                arrival = time.perf_counter()
                if self.sample_clock is not None:  # LSL: where this chunk's samples sit in time
                    self.sample_clock.chunk(self.pipeline.n_samples, chunk.shape[1], arrival,
                                            self.source.stamps)
                if self.collector is not None:  # raw EMG and a clock anchor: two copies
                    self.collector.on_chunk(self.pipeline.n_samples, chunk)
                if self.pipeline.push(chunk, arrival):
                    self.safe = False
                last_data = now
            elif self.source.finished and not self.source.paced:
                break
            elif now - last_data > self.stall_s and not self.source.finished:
                self._stalled(f"no EMG for {1000 * (now - last_data):.0f} ms")
                last_data = time.monotonic()
                continue
            last = self.pipeline.last_prediction_time
            if not self.safe and last is not None and \
                    time.perf_counter() - last >= self.guard.safe_after_s:
                self._go_safe(f"no prediction for {self.guard.safe_after_s * 1000:.0f} ms")
            line = self.monitor.tick(now)
            if line:
                summary_due = True
                self.monitor.sink_errors = self.sink.errors
                self._status(line)
            self.notifier.watchdog_ping()
        if summary_due or self.monitor.predictions:
            self._status("run total: " + self.monitor.summary(whole_run=True))

    # ------------------------------------------------------------------ reload
    def _reload(self):
        """Swap to the config and bundle on disk, or keep the running ones if they are refused.

        Returns True when the new ones run.
        """
        self.reload_event.clear()  # a SIGHUP during the reload asks for one more
        t0 = time.monotonic()
        old = bundle_identity(self.bundle)
        self.notifier.reloading(f"reloading config and bundle (running {old})")
        # the hand waits in its safe pose: no prediction is made while the new model loads
        self.safe = False
        self._go_safe("reloading config and bundle")
        try:
            new = self._prepare_reload()
        except Exception as exc:  # noqa: BLE001 - a reload must never end the daemon
            if not isinstance(exc, UserError):
                log.error("reload: unexpected %s", type(exc).__name__, exc_info=True)
            seconds = time.monotonic() - t0
            text = (f"reload refused, still running {old}: {exc}")
            log.error("%s", text)
            self.reloads.append({"ok": False, "started": t0, "seconds": seconds, "sample": None,
                                 "bundle": old, "message": str(exc)})
            self.notifier.ready(text)
            return False
        old_sha = model_sha(self.bundle)
        # a swap of the network alone (a learner's candidate: the same features) is judged by
        # its live error; a bundle with other features (an operator's new model) is not: its
        # adaptation starts over, so its first minute is not comparable with the last one
        same = features_identity(new[1]) == features_identity(self.bundle)
        sample, carried = self._commit_reload(new)
        seconds = time.monotonic() - t0
        ident = bundle_identity(self.bundle)
        text = (f"reloaded in {seconds * 1000:.0f} ms from sample {sample}: now running {ident}; "
                f"{self.cfg.rate_hz:g} Hz; first prediction after "
                f"{self.bundle.spec.context / self.bundle.spec.fs:.1f} s of new signal; "
                + ("the session's adaptation goes on" if carried else
                   "the adaptation starts over" if self.pipeline.adaptation.enabled else
                   "no adaptation"))
        log.info("%s", text)
        self._learning_reloaded()
        self.reloads.append({"ok": True, "started": t0, "seconds": seconds, "sample": sample,
                             "bundle": ident, "carried": carried, "message": text})
        self.notifier.ready(text)
        if model_sha(self.bundle) != old_sha and not same:
            log.info("swap at sample %d not judged by its live error: the new bundle's "
                     "features differ (not a learned candidate of the running one)", sample)
            self.watch.swapped(old_sha, model_sha(self.bundle), sample)
            self.watch.cancel()
        elif model_sha(self.bundle) != old_sha:
            now, superseded = self.watch.swapped(old_sha, model_sha(self.bundle), sample)
            for verdict in (superseded, now):
                if verdict is not None:
                    self.swaps.append(verdict)
                    log.info("swap at sample %d not judged: %s", verdict.sample, verdict.why)
            if now is None:
                log.info("swap at sample %d: judged after %.0f s of labelled signal of the new "
                         "model against up to %.0f s before it", sample, self.watch.after_s,
                         self.watch.window_s)
        return True

    def _prepare_reload(self):
        """Read and check everything a swap needs; change nothing that is running."""
        cfg = self.config_loader() if self.config_loader is not None \
            else copy.deepcopy(self.cfg)
        where = getattr(cfg, "where", "config")
        for key in RESTART_ONLY:
            running = _get(self.cfg, key)
            if _get(cfg, key) != running:
                log.warning("%s: %s changed; the running value is kept until a restart "
                            "(systemctl restart trr-edge)", where, key)
                _set(cfg, key, copy.deepcopy(running))
        if not cfg.bundle:
            raise UserError(f"{where}: no bundle; set 'bundle:' in the config or pass --bundle")
        bundle = load_bundle(cfg.bundle)
        validate(cfg, bundle, **self._checks)  # as `check` does
        bundle.check_source(self.source.fs, self.source.n_channels)
        model = Model.chosen(bundle, cfg.int8)
        log.info("%s: model %s", where, model.choice)
        step = step_for_rate(bundle.spec, cfg.rate_hz)
        guard = make_guard(bundle, cfg)
        telemetry = self.telemetry
        if cfg.telemetry != self.cfg.telemetry:
            telemetry = TelemetryWriter(cfg.telemetry) if cfg.telemetry else None
        return cfg, bundle, model, step, guard, telemetry

    def _carry(self, cfg, bundle, step):
        """The running session's adaptation when the new bundle reads the signal as the
        running one does (the same pipeline.json: filters, bands, fitted state) with the same
        ``adapt``/``potato`` settings and step: a learner's swap, which changes only the
        network. None: the new pipeline starts over."""
        if features_identity(bundle) != features_identity(self.bundle) or \
                adapt_options(cfg) != adapt_options(self.cfg) or step != self.step:
            return None
        return self.pipeline.release_session()

    def _commit_reload(self, new):
        """Run the prepared config and bundle from the next chunk on; returns that sample and
        whether the session's adaptation was carried into the new pipeline."""
        cfg, bundle, model, step, guard, telemetry = new
        if telemetry is not self.telemetry and self.telemetry is not None:
            self.telemetry.close()
        sample = self.pipeline.n_samples  # sample indices stay monotonic across the swap
        adaptation = self._carry(cfg, bundle, step)
        if model_sha(bundle) != model_sha(self.bundle):  # kept for a rollback
            self.previous = {"cfg": self.cfg, "bundle": self.bundle, "model": self.model,
                             "directory": bundle_dir(self.bundle)}
        self.cfg, self.bundle, self.model, self.step = cfg, bundle, model, step
        self.guard, self.telemetry = guard, telemetry
        self.pipeline = self._make_pipeline(cfg, bundle, model, step, guard, telemetry,
                                            adaptation)
        self.pipeline.base = sample
        self.stall_s = cfg.stream.stall_ms / 1000.0
        self.sink.retry_min_s = cfg.stream.reconnect_min_s
        self.sink.retry_max_s = cfg.stream.reconnect_max_s
        lc = cfg.learn
        self.watch.configure(lc.rollback_after_s, lc.rollback_window_s, lc.rollback_margin,
                             bundle.n_joints, cfg.rate_hz)
        if str(self._decisions.path.parent) != str(lc.keep_dir):
            self._decisions = self._tail(lc.keep_dir)
        self.pipeline.hold_safe()  # the new guard starts where the hand is: the safe pose
        return sample, adaptation is not None

    # ------------------------------------------------------------------ rollback
    def _judge(self):
        """At the top of a cycle: the verdict on the watched swap once enough labelled
        signal of the new model came in. Returns True when it rolled back (a swap happened)."""
        verdict = self.watch.poll()
        if verdict is None:
            return False
        self.swaps.append(verdict)
        if verdict.decision == "kept":
            log.info("swap at sample %d kept: %s (%.0f s labelled after, %.0f s before)",
                     verdict.sample, verdict.why, verdict.after_s, verdict.before_s)
            return False
        if verdict.decision != "rolled_back":
            log.info("swap at sample %d not judged: %s", verdict.sample, verdict.why)
            return False
        prev = self.previous
        if prev is None or model_sha(prev["bundle"]) != verdict.old_sha or \
                model_sha(self.bundle) != verdict.new_sha:
            log.warning("swap at sample %d would be rolled back (%s) but the models changed "
                        "meanwhile; nothing done", verdict.sample, verdict.why)
            return False
        self._roll_back(verdict)
        return True

    def _point_current_back(self, directory):
        """Re-point the config's ``current`` link at ``directory``; True when done, False when
        the bundle is not a deployed ``current`` link there (then only in memory)."""
        found = deployed_target(self.cfg.bundle)
        if found is None:
            log.warning("rollback in memory only: the config's bundle %s is not a device's "
                        "'current' link; a reload or restart loads it again", self.cfg.bundle)
            return False
        device, _ = found
        name = os.path.basename(directory)
        if os.path.realpath(os.path.join(device, BUNDLES, name)) != directory:
            log.warning("rollback in memory only: %s is not under %s; a reload or restart "
                        "loads %s again", directory, os.path.join(device, BUNDLES),
                        self.cfg.bundle)
            return False
        try:
            switch_current(device, f"{BUNDLES}/{name}")
        except UserError as exc:
            log.error("rollback in memory only: %s", exc)
            return False
        return True

    def _roll_back(self, verdict):
        """Swap back to the previous bundle as a reload does (safe pose, RELOADING/READY, a
        new pipeline with the adaptation carried), its ``current`` link re-pointed first."""
        t0 = time.monotonic()
        prev = self.previous
        worse = bundle_identity(self.bundle)
        worse_dir, worse_sha = bundle_dir(self.bundle), model_sha(self.bundle)
        self.notifier.reloading(f"rolling back {worse}: {verdict.why}")
        self.safe = False
        self._go_safe("rolling back to the previous bundle")
        link = self._point_current_back(prev["directory"])
        # the running config (the operator's reloads since the swap included), the previous
        # bundle: only the model goes back
        cfg = copy.deepcopy(self.cfg)
        cfg.bundle, cfg.int8 = prev["cfg"].bundle, prev["cfg"].int8
        bundle, model = prev["bundle"], prev["model"]
        step = step_for_rate(bundle.spec, cfg.rate_hz)
        sample, carried = self._commit_reload((cfg, bundle, model, step,
                                               make_guard(bundle, cfg), self.telemetry))
        self._learning_reloaded()  # the collector keeps the two bundles' windows apart
        seconds = time.monotonic() - t0
        text = (f"rolled back in {seconds * 1000:.0f} ms from sample {sample}: now running "
                f"{bundle_identity(self.bundle)} again ({verdict.why}; "
                f"{verdict.after_s:.0f} s labelled after the swap, {verdict.before_s:.0f} s "
                f"before); {'current re-pointed' if link else 'in memory only'}; "
                + ("the session's adaptation goes on" if carried else
                   "the adaptation starts over" if self.pipeline.adaptation.enabled else
                   "no adaptation"))
        log.warning("%s", text)
        entry = {"started": t0, "seconds": seconds, "sample": sample, "from": worse_dir,
                 "to": prev["directory"], "before": verdict.before, "after": verdict.after,
                 "before_s": verdict.before_s, "after_s": verdict.after_s, "link": link,
                 "message": text}
        self.rollbacks.append(entry)
        try:
            decisions.append(self.cfg.learn.keep_dir, "rolled_back",
                             model_sha256=worse_sha, candidate=worse_dir,
                             restored=prev["directory"], running_ae=round(verdict.before, 4),
                             candidate_ae=round(verdict.after, 4),
                             before_s=round(verdict.before_s, 1),
                             after_s=round(verdict.after_s, 1), why=verdict.why, link=link,
                             pid=os.getpid())
        except OSError as exc:
            log.error("rollback not recorded in %s: %s", self.cfg.learn.keep_dir, exc)
        self.notifier.ready(text)

    def _stalled(self, why):
        self.monitor.stalls += 1
        self.stalls_in_a_row += 1
        self._go_safe(why)
        self.state = "reconnecting"
        if self.samples_received == 0:
            waited = time.monotonic() - self._t_start
            why = f"{why}; nothing received in {waited:.0f} s: {self.source.no_data_hint}"
        text = f"stream stalled ({why}): hand in safe pose, reconnecting"
        if self._stall_log.should_log():
            self._status(text + self._stall_log.suffix())
        else:
            self.notifier.status(text)
        self.pipeline.reset()
        # a source that fails again at once must not spin: back off before reconnecting
        if self.stalls_in_a_row > 1:
            r = self.cfg.stream
            delay = min(r.reconnect_min_s * 2 ** (self.stalls_in_a_row - 2), r.reconnect_max_s)
            self.notifier.watchdog_ping()
            if self._sleep(delay):
                return
        if self._connect():
            self.state = "running"
            log.debug("source %s reconnected; warming up", self.source.name)

    def _shutdown(self):
        if self.state == "stopped":
            return
        self.state = "stopping"
        self.notifier.stopping()
        try:
            self.sink.safe_pose()
            self.sink.close()
        finally:
            self.observers.close()  # LSL / --also
            self.state = "stopped"
            try:
                self.source.stop()
            finally:
                if self.telemetry is not None:
                    self.telemetry.close()
        if self.collector is not None:
            self.collector.stop()  # the last segment, and the daemon file removed
        for service in self.services:  # the live view: last, so it shows "stopped" meanwhile
            service.close()
        log.info("stopped: %d predictions", self.monitor.predictions)


class Both:
    """Two ``on_prediction`` callbacks in order (the observers, then the label collector)."""

    def __init__(self, first, second):
        self.first, self.second = first, second

    def __call__(self, t, raw, guarded):
        self.first(t, raw, guarded)
        self.second(t, raw, guarded)


class RateLimitedLog:
    """Decides when a repeating fault is worth another log line: the first time, then at
    most every ``every_s`` seconds, saying how many were not logged in between."""

    def __init__(self, every_s, clock=time.monotonic):
        self.every_s, self.clock = float(every_s), clock
        self._last = None
        self._quiet = 0

    def should_log(self):
        now = self.clock()
        if self._last is None or now - self._last >= self.every_s:
            self._last = now
            return True
        self._quiet += 1
        return False

    def suffix(self):
        """Text for the line being logged: how many repeats were left out before it."""
        n, self._quiet = self._quiet, 0
        return f" ({n} more since the last message)" if n else ""

    def resolved(self, text):
        """The fault is over: log ``text`` and start afresh."""
        log.info("%s%s", text, self.suffix())
        self._last = None
