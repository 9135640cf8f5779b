"""What the hand receives, over time, and what it should have received.

The fault tests run the real daemon (in a thread, or ``trr-edge run`` as a subprocess) and
record every call that reaches the hand: targets with their sample index and angles, and the
safe pose. The reference is an *offline guarded replay*: the same bundle, the same guard
settings and the same signal (the samples the daemon read, kept on a tape) pushed through a
fresh :class:`edge.pipeline.Pipeline` on the sample clock. A few seconds after a fault has
ended the hand's angles must equal that replay's; during the fault the hand must be safe.

Waits are derived from what the test sees (targets received), never from fixed sleeps, so the
tests hold on a busy machine.
"""

import threading
import time

import numpy as np

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon, make_guard
from edge.model import Model
from edge.pipeline import Pipeline, adapt_options
from edge.sources.synthetic import SyntheticSource
from edge.synthetic import SyntheticSubject

#: Seconds after the end of a fault from which the hand must follow the offline replay.
SETTLE_S = 3.0
#: Degrees the hand may differ from the offline guarded replay once it follows again (the
#: speed limit runs on the wall clock on the device and on the sample clock offline).
TRACK_TOL_DEG = 0.5
#: The default safe pose: the open hand.
SAFE = 180.0


class HandTape:
    """A hand stand-in that keeps everything it is sent: ``events`` of
    ``(kind, monotonic time, t, angles, newest)``, ``newest`` being the newest sample index
    the daemon had read when the call came (to tell how old the signal behind a target is)."""

    name = "hand-tape"

    def __init__(self):
        self.events = []
        self.newest = None  # callable: the daemon's newest sample index

    def open(self):
        pass

    _fail = 0

    def write(self, t, angles):
        if self._fail:
            self._fail -= 1
            self.events.append(("error", time.monotonic(), int(t), None, None))
            raise OSError("the hand's port failed (injected)")
        n = self.newest() if self.newest is not None else None
        self.events.append(("angles", time.monotonic(), int(t), np.array(angles, float), n))

    def safe_pose(self):
        self.events.append(("safe", time.monotonic(), None, None, None))

    def close(self):
        self.events.append(("close", time.monotonic(), None, None, None))

    def fail_next(self, n):
        """Make the next ``n`` writes raise ``OSError`` (a hand driver that fails)."""
        self._fail = n

    def targets(self):
        """``{t: angles}`` of every target received."""
        return {e[2]: e[3] for e in self.events if e[0] == "angles"}

    def count(self):
        return sum(1 for e in self.events if e[0] == "angles")


class FaultySynthetic(SyntheticSource):
    """The live synthetic source, keeping a tape of every sample it delivered, with faults.

    ``faults`` maps a kind to a ``(start, stop)`` range in samples delivered: ``nan`` (channel
    3 NaN), ``knock`` (every channel + 3000 µV), ``silent`` (no chunk while the tape is in
    the range: the daemon's stall; the samples come afterwards, as after a reconnect),
    ``block`` (one read that blocks ``(stop - start) / fs`` seconds once the range starts: a
    frozen loop; the backlog comes at once afterwards), ``raise`` (reads raise
    ``RuntimeError`` for ``(stop - start) / fs`` seconds: a driver's unexpected error),
    ``spike`` (every channel 1e150 µV over the range).
    """

    def __init__(self, faults=None, **kw):
        super().__init__(**kw)
        self.faults = dict(faults or {})
        self.tape = []
        self.fault_times = {}  # kind -> [monotonic start, monotonic end]
        self._silent_until = None

    @property
    def n(self):
        return sum(c.shape[1] for c in self.tape)

    def read(self):
        n = self.n
        if "silent" in self.faults:
            a, b = self.faults["silent"]
            if n >= a and self._silent_until is None:
                self._silent_until = time.monotonic() + (b - a) / self.fs
                self.fault_times["silent"] = [time.monotonic(), self._silent_until]
            if self._silent_until is not None and time.monotonic() < self._silent_until:
                time.sleep(self.chunk_s)
                return self._empty
        if "raise" in self.faults:
            a, b = self.faults["raise"]
            if n >= a and "raise" not in self.fault_times:
                self.fault_times["raise"] = [time.monotonic(), time.monotonic() + (b - a) / self.fs]
            until = self.fault_times.get("raise", [0, 0])[1]
            if time.monotonic() < until:
                time.sleep(self.chunk_s)
                raise RuntimeError("the driver failed (injected)")
        if "block" in self.faults and "block" not in self.fault_times:
            a, b = self.faults["block"]
            if n >= a:
                t0 = time.monotonic()
                time.sleep((b - a) / self.fs)
                self.fault_times["block"] = [t0, time.monotonic()]
        chunk = super().read()
        if chunk.shape[1]:
            for kind in ("nan", "knock", "spike"):
                if kind not in self.faults:
                    continue
                a, b = self.faults[kind]
                lo, hi = max(a - n, 0), min(b - n, chunk.shape[1])
                if lo < hi:
                    if kind == "nan":
                        chunk[3, lo:hi] = np.nan
                    elif kind == "spike":
                        chunk[:, lo:hi] = 1e150
                    else:
                        chunk[:, lo:hi] += 3000.0
                    times = self.fault_times.setdefault(kind, [time.monotonic(), None])
                    times[1] = time.monotonic()
            self.tape.append(chunk.copy())
        return chunk

    def samples(self):
        return np.concatenate(self.tape, axis=1)


def synthetic_signal(n, seed=9, subject=1, fs=500.0):
    """The first ``n`` samples the live synthetic source delivers with this seed."""
    emg, _, _ = SyntheticSubject(seed, subject, fs).generate(n)
    return emg


def config(bundle_dir, **keys):
    """The daemon's config for the tests: defaults, no adaptation, no artifact gate (both can
    be turned back on with ``keys``, e.g. ``{"potato.threshold_sigma": 3.0}``)."""
    cfg = load_config(None, {"bundle": str(bundle_dir)})
    cfg.adapt.seconds = 0.0
    cfg.potato.threshold_sigma = 0.0
    for key, value in keys.items():
        part, _, leaf = key.rpartition(".")
        setattr(getattr(cfg, part) if part else cfg, leaf, value)
    return cfg


def offline_guarded(bundle_dir, cfg, emg, step, chunk=10):
    """``{t: guarded angles}`` of an offline replay of ``emg`` (sample clock, fresh
    pipeline and guard with ``cfg``'s settings), as the device would have sent them."""
    bundle = load_bundle(bundle_dir)
    out = {}
    pipe = Pipeline(bundle, Model(bundle), step, make_guard(bundle, cfg),
                    saturation=cfg.stream.saturation_uv, settle=cfg.stream.settle_samples,
                    on_prediction=lambda t, _raw, g: out.__setitem__(int(t), g.copy()),
                    **adapt_options(cfg))
    for i in range(0, emg.shape[1], chunk):
        pipe.push(emg[:, i:i + chunk])
    return out


class Started:
    """A daemon already made, run in a thread, stopped (and joined) on exit."""

    def __init__(self, daemon, duration_s=None):
        self.daemon = daemon
        self.thread = threading.Thread(target=daemon.run, kwargs={"duration_s": duration_s},
                                       daemon=True)

    def __enter__(self):
        self.thread.start()
        return self.daemon

    def __exit__(self, *exc):
        self.daemon.request_stop()
        self.thread.join(20)
        assert not self.thread.is_alive(), "the daemon did not stop"


class Running(Started):
    """The daemon of ``cfg`` on ``source`` and ``hand``, in a thread, stopped on exit."""

    def __init__(self, cfg, source, hand, duration_s=120.0, model=None):
        bundle = load_bundle(cfg.bundle)
        model = Model(bundle) if model is None else model(bundle)
        super().__init__(Daemon(cfg, bundle, model, source=source, sink=hand), duration_s)
        hand.newest = lambda: self.daemon.pipeline.n_samples


def wait_until(predicate, timeout=120.0, what="the condition"):
    """Poll ``predicate`` until it holds; fail naming ``what`` after ``timeout`` seconds (a
    bound for a stuck test, far beyond what a busy machine needs)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    assert predicate(), f"timed out after {timeout:.0f} s waiting for {what}"


def compare_after(received, want, from_t):
    """Targets the hand received at sample ``t >= from_t`` against the offline ones:
    ``(n compared, n equal within TRACK_TOL_DEG, max |diff|)``."""
    ts = sorted(t for t in received if t >= from_t)
    assert ts, f"the hand received no target from sample {from_t} on"
    missing = [t for t in ts if t not in want]
    assert not missing, f"targets at samples the offline replay has none for: {missing[:5]}"
    diffs = np.array([np.abs(received[t] - want[t]).max() for t in ts])
    return len(ts), int((diffs <= TRACK_TOL_DEG).sum()), float(diffs.max())


def first_after(hand, t_fault_end):
    """The first target event whose arrival follows the monotonic time ``t_fault_end``."""
    return next(e for e in hand.events if e[0] == "angles" and e[1] >= t_fault_end)


def around(hand, at, what):
    """The hand's events (no close) and the targets either side of sample ``at``: asserts a
    safe pose came between the last target before it and the first at or after it (the
    fault's span), and returns ``(events, first target after)``."""
    ev = [e for e in hand.events if e[0] != "close"]
    last = max(i for i, e in enumerate(ev) if e[0] == "angles" and e[2] < at)
    nxt = next(i for i, e in enumerate(ev) if e[0] == "angles" and e[2] >= at)
    assert any(e[0] == "safe" for e in ev[last:nxt]), f"no safe pose {what}"
    return ev, ev[nxt]


def assert_ramps_from_safe(first, cfg):
    """The first target after a gap is within one speed-limit step of the safe pose."""
    step = cfg.guard.max_speed_dps * 0.1  # guard max_step_s
    assert np.abs(first[3] - np.clip(SAFE, 0, 180)).max() <= step + 1e-6, first[3]


def assert_tracks(hand, cfg, bundle, emg, step, from_t, start=0, to_t=None):
    """From sample ``from_t`` on (up to ``to_t``, excluded, when given), the hand's targets
    equal the offline guarded replay of ``emg[:, start:]`` (a pipeline started at sample
    ``start``)."""
    want = {t + start: v for t, v in offline_guarded(bundle, cfg, emg[:, start:], step).items()}
    received = hand.targets()
    if to_t is not None:
        received = {t: v for t, v in received.items() if t < to_t}
    n, equal, worst = compare_after(received, want, from_t)
    print(f"after the fault: {equal} of {n} targets equal the offline guarded replay "
          f"(max |diff| {worst:.4f} deg)")
    assert equal == n, f"{n - equal} of {n} targets after the fault differ from the offline " \
                       f"guarded replay (max {worst:.3f} deg)"
    return n
