"""Where guarded angles go: nothing, JSON lines on stdout, a hand (plug-in), an LSL outlet,
telemetry.

Telemetry rows made after the adaptation's switch carry ``"adapt": "adapted"``; before it,
or with adaptation off, the key is absent (``docs/adaptation.md``).

A sink has ``open()``, ``write(t, angles)`` (never blocks the loop),
``safe_pose()`` and ``close()`` (which sends the safe pose first).  Hand sinks
(``serial:PORT[,BAUD]``, ``leap:PORT``) are plug-ins registered under the
entry-point group ``trr_edge.sinks``, so this package does not import the hand
bridge.  :class:`ResilientSink` wraps a sink so that its failures are retried in
the background while processing goes on.

Observers (``--also SINK``, config ``also: [SINK, ...]``; ``docs/lsl.md``) are outputs beside
the hand: ``lsl[:NAME]`` (:mod:`edge.sinks.lsl`, needs the ``lsl`` extra) and ``stdout``. Each
is wrapped in its own :class:`ResilientSink`, so a failing observer is retried in the
background and never reaches the hand. ``lsl[:NAME]`` may also be the hand itself
(``--hand lsl``: no hand, only the stream). :class:`SampleClock` gives LSL sinks the time of a
sample index on LSL's clock.
"""

import json
import logging
import math
import sys
import threading
import time
from importlib.metadata import entry_points

from edge.errors import UserError

log = logging.getLogger(__name__)
ENTRY_POINT_GROUP = "trr_edge.sinks"


class NullSink:
    """Drops everything (``--hand none``)."""

    name = "none"

    def open(self):
        pass

    def write(self, t, angles):
        pass

    def safe_pose(self):
        pass

    def close(self):
        pass


class StdoutSink(NullSink):
    """One JSON object per prediction on a stream: ``{"t": ..., "angles": [...]}``."""

    name = "stdout"

    def __init__(self, stream=None, decimals=2):
        self.stream = stream if stream is not None else sys.stdout
        self.decimals = decimals

    def write(self, t, angles):
        self.stream.write(json.dumps({"t": int(t), "angles": [round(float(a), self.decimals)
                                                               for a in angles]}) + "\n")
        self.stream.flush()

    def safe_pose(self):
        self.stream.write(json.dumps({"event": "safe_pose"}) + "\n")
        self.stream.flush()


class ResilientSink:
    """Keeps the loop going when a sink fails: errors are counted, the sink is
    reopened in the background with back-off, and writes are skipped meanwhile.

    Parameters
    ----------
    sink : object with open/write/safe_pose/close
    retry_min_s, retry_max_s : float
        Back-off between reopen attempts.
    """

    def __init__(self, sink, retry_min_s=0.5, retry_max_s=5.0, role="hand"):
        self.sink = sink
        self.name = getattr(sink, "name", type(sink).__name__)
        self.role = role  # "hand" or "observer": what the log lines call it
        self.retry_min_s, self.retry_max_s = retry_min_s, retry_max_s
        self.errors = 0
        self.reopens = 0
        self._ok = False
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._retry = None

    @property
    def healthy(self):
        return self._ok

    def open(self):
        try:
            self.sink.open()
            self._ok = True
        except Exception as exc:  # noqa: BLE001 - any sink failure is retried
            self._fail("open", exc)

    def _fail(self, what, exc):
        self.errors += 1
        self._ok = False
        log.warning("%s sink %s: %s failed (%s); retrying in the background", self.role,
                    self.name, what, exc)
        with self._lock:
            if self._retry is None or not self._retry.is_alive():
                self._retry = threading.Thread(target=self._reopen, name=f"sink-{self.name}",
                                               daemon=True)
                self._retry.start()

    def _reopen(self):
        delay = self.retry_min_s
        while not self._closing.wait(delay):
            try:
                try:
                    self.sink.close()
                except Exception:  # noqa: BLE001 - the sink is broken anyway
                    pass
                self.sink.open()
            except Exception as exc:  # noqa: BLE001
                log.debug("%s sink %s: reopen failed: %s", self.role, self.name, exc)
                delay = min(delay * 2, self.retry_max_s)
                continue
            self.reopens += 1
            self._ok = True
            log.info("%s sink %s reopened", self.role, self.name)
            return

    def write(self, t, angles):
        if not self._ok:
            return
        try:
            self.sink.write(t, angles)
        except Exception as exc:  # noqa: BLE001
            self._fail("write", exc)

    def safe_pose(self):
        if not self._ok:
            return
        try:
            self.sink.safe_pose()
        except Exception as exc:  # noqa: BLE001
            self._fail("safe pose", exc)

    def close(self):
        self._closing.set()
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001 - closing must finish
            log.warning("%s sink %s: close failed: %s", self.role, self.name, exc)

    def hand_state(self):
        """What a hand that answers reports (``docs/protocol.md``): the inner sink's
        ``hand_state()``, or ``{}`` for a sink that has none or fails to tell."""
        get = getattr(self.sink, "hand_state", None)
        if get is None:
            return {}
        try:
            return get() or {}
        except Exception as exc:  # noqa: BLE001 - a report never reaches the loop as an error
            log.debug("%s sink %s: hand_state failed: %s", self.role, self.name, exc)
            return {}


def plugin_sinks():
    """Hand sinks registered by installed packages: ``{name: entry point}``."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def open_sink(text, bundle=None, config=None):
    """Build a sink from its string (``none``, ``stdout``, ``lsl[:NAME]``, ``serial:PORT[,BAUD]``,
    ``leap:PORT``).

    The sink is built, not opened: ``trr-edge check`` calls this too (through
    :func:`edge.validate.validate`) and discards the result, so a factory must check its
    argument and options without touching hardware; ``open()`` is where a port opens.
    Plug-in factories are called as ``factory(argument, bundle=..., config=...)``; a
    ``ValueError`` from one is a bad hand string or option and becomes a :class:`UserError`.
    """
    if not isinstance(text, str):
        raise UserError(f"hand must be a string (none, stdout, lsl[:NAME], serial:PORT[,BAUD], "
                        f"leap:PORT), got {type(text).__name__}")
    kind, sep, arg = text.partition(":")
    if kind in ("none", "stdout"):
        if sep:
            raise UserError(f"hand {text!r}: {kind} takes no argument; write '{kind}'")
        return NullSink() if kind == "none" else StdoutSink()
    if kind == "lsl":
        from edge.sinks.lsl import LslOutlet

        return LslOutlet.from_text(text, arg, sep, bundle=bundle, config=config)
    plugins = plugin_sinks()
    if kind in plugins:
        if not arg.strip():
            raise UserError(f"hand {kind} needs a port: --hand {kind}:/dev/ttyUSB0")
        try:
            return plugins[kind].load()(arg, bundle=bundle, config=config)
        except ValueError as exc:
            raise UserError(f"hand {text!r} cannot be used: {exc}") from exc
    known = ", ".join(["none", "stdout", "lsl[:NAME]", *(f"{k}:PORT" for k in sorted(plugins))])
    raise UserError(f"unknown hand {text!r}; use one of {known}")


OBSERVER_FORMS = "lsl[:NAME] or stdout"


def open_observer(text, bundle=None, config=None):
    """Build (not open) one observer output of ``also``: ``lsl[:NAME]`` or ``stdout``.

    Built the same way for ``check`` and ``run`` (:func:`edge.validate.validate`), so both
    refuse the same strings; a hand (``serial:``, ``leap:``) belongs in ``hand``.
    """
    if not isinstance(text, str):
        raise UserError(f"also: each entry must be a string ({OBSERVER_FORMS}), got "
                        f"{type(text).__name__}")
    kind = text.partition(":")[0]
    if kind not in ("lsl", "stdout"):
        raise UserError(f"also {text!r} is not an observer output; use {OBSERVER_FORMS} "
                        "(a hand goes in --hand / 'hand:')")
    return open_sink(text, bundle, config)


class Observers:
    """The ``also`` outputs, each isolated in a :class:`ResilientSink` (role "observer").

    Called as the pipeline's ``on_prediction(t, raw, guarded)``: each observer gets the
    guarded angles the hand got; a failure is counted, logged and retried in the background
    by its own wrapper, so it never reaches the hand or stops the loop.
    """

    def __init__(self, sinks, retry_min_s=0.5, retry_max_s=5.0):
        self.sinks = [ResilientSink(s, retry_min_s, retry_max_s, role="observer")
                      for s in sinks]

    def __bool__(self):
        return bool(self.sinks)

    def __call__(self, t, raw, guarded):
        for s in self.sinks:
            s.write(t, guarded)

    @property
    def errors(self):
        return sum(s.errors for s in self.sinks)

    def inner(self):
        """The wrapped sinks themselves."""
        return [s.sink for s in self.sinks]

    def open(self):
        for s in self.sinks:
            s.open()

    def close(self):
        for s in self.sinks:
            s.close()


class SampleClock:
    """The time of a sample index on LSL's clock, for the chunk being processed.

    The daemon, per chunk and only when an LSL sink is in use, calls :meth:`chunk` (four
    attribute assignments) before pushing it; a sink then asks :meth:`stamp` for the newest
    sample ``t`` of a prediction, which always lies in that chunk.  With the source's own
    per-sample stamps (an LSL inlet) the stamp is the source's; otherwise it is the chunk's
    arrival (``time.perf_counter()``, mapped to LSL's clock by :attr:`offset`, measured when
    an LSL sink opens) minus the samples that came after ``t`` in the chunk, at ``fs``.
    """

    def __init__(self, fs):
        self.fs = float(fs)
        self.start, self.n, self.arrival, self.stamps = 0, 0, None, None
        self.offset = 0.0  # LSL clock minus perf_counter

    def calibrate(self, local_clock):
        """Measure LSL's clock against ``time.perf_counter`` (the arrival clock)."""
        best = None
        for _ in range(5):  # the tightest bracket wins: the reading between is the offset
            a = time.perf_counter()
            c = local_clock()
            b = time.perf_counter()
            if best is None or b - a < best[0]:
                best = (b - a, c - (a + b) / 2)
        self.offset = best[1]

    def chunk(self, start, n, arrival, stamps=None):
        """The chunk about to be pushed: sample indices ``start .. start+n-1``."""
        self.start, self.n, self.arrival, self.stamps = start, n, arrival, stamps

    def stamp(self, t):
        """LSL time of sample index ``t``; None before the first chunk."""
        i = t - self.start
        s = self.stamps
        if s is not None and 0 <= i < len(s):
            return float(s[i])
        if self.arrival is None:
            return None
        return self.arrival + self.offset - (self.n - 1 - i) / self.fs


class TelemetryWriter:
    """Per prediction, a JSON line: sample index, angles and each stage's time (ms).

    A failing file (full disk, removed mount) is reported once and the writer disables
    itself: telemetry is never a reason for the daemon to stop.
    """

    def __init__(self, path):
        self.path = path
        self.failed = None  # the error that disabled the writer
        self._formats = {}  # a row's format string per joint count
        try:
            self._f = open(path, "a", buffering=1)  # noqa: SIM115 - kept open for the run
        except OSError as exc:
            raise UserError(f"cannot write telemetry to {path}: {exc.strerror}") from exc

    def write(self, t, raw, guarded, features_ms, inference_ms, total_ms, adapt=None):
        """One row; ``adapt`` (the adaptation's state) is left out when None."""
        if self.failed is not None:
            return
        guarded, raw = guarded.tolist(), raw.tolist()
        times = (features_ms, inference_ms, total_ms)
        if math.isfinite(math.fsum(guarded) + math.fsum(raw) + math.fsum(times)):
            # the row json.dumps would write, formatted in one step (3 and 4 decimals)
            fmt = self._formats.get(len(guarded))
            if fmt is None:
                three = ", ".join(["%.3f"] * len(guarded))
                fmt = self._formats[len(guarded)] = (
                    f'{{"t": %d, "time": %.4f, "angles": [{three}], "raw": [{three}], '
                    '"features_ms": %.4f, "inference_ms": %.4f, "total_ms": %.4f')
            line = fmt % (int(t), time.time(), *guarded, *raw, *times)
            line += "}\n" if adapt is None else f', "adapt": {json.dumps(adapt)}}}\n'
        else:  # NaN or inf: as json.dumps writes them
            row = {
                "t": int(t), "time": round(time.time(), 4),
                "angles": [round(a, 3) for a in guarded], "raw": [round(a, 3) for a in raw],
                "features_ms": round(features_ms, 4), "inference_ms": round(inference_ms, 4),
                "total_ms": round(total_ms, 4),
            }
            if adapt is not None:
                row["adapt"] = adapt
            line = json.dumps(row) + "\n"
        try:
            self._f.write(line)
        except OSError as exc:
            self.failed = exc
            log.error("telemetry to %s failed (%s); telemetry disabled for the rest of the "
                      "run, the hand is driven as before", self.path, exc.strerror or exc)
            self._close_quietly()

    def _close_quietly(self):
        try:
            self._f.close()
        except OSError:
            pass  # the buffered line is lost with the disk it was meant for

    def close(self):
        if self.failed is None:
            self._close_quietly()
