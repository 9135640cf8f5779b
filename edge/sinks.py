"""Where guarded angles go: nothing, JSON lines on stdout, a hand (plug-in), telemetry.

Telemetry rows made after the adaptation's switch carry ``"adapt": "adapted"``; before it,
or with adaptation off, the key is absent (``docs/adaptation.md``).

A sink has ``open()``, ``write(t, angles)`` (never blocks the loop),
``safe_pose()`` and ``close()`` (which sends the safe pose first).  Hand sinks
(``serial:PORT[,BAUD]``, ``leap:PORT``) are plug-ins registered under the
entry-point group ``trr_edge.sinks``, so this package does not import the hand
bridge.  :class:`ResilientSink` wraps a sink so that its failures are retried in
the background while processing goes on.
"""

import json
import logging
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

    def __init__(self, sink, retry_min_s=0.5, retry_max_s=5.0):
        self.sink = sink
        self.name = getattr(sink, "name", type(sink).__name__)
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
        log.warning("hand sink %s: %s failed (%s); retrying in the background", self.name,
                    what, exc)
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
                log.debug("hand sink %s: reopen failed: %s", self.name, exc)
                delay = min(delay * 2, self.retry_max_s)
                continue
            self.reopens += 1
            self._ok = True
            log.info("hand sink %s reopened", self.name)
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
            log.warning("hand sink %s: close failed: %s", self.name, exc)


def plugin_sinks():
    """Hand sinks registered by installed packages: ``{name: entry point}``."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def open_sink(text, bundle=None, config=None):
    """Build a sink from its string (``none``, ``stdout``, ``serial:PORT[,BAUD]``, ``leap:PORT``).

    The sink is built, not opened: ``trr-edge check`` calls this too (through
    :func:`edge.validate.validate`) and discards the result, so a factory must check its
    argument and options without touching hardware; ``open()`` is where a port opens.
    Plug-in factories are called as ``factory(argument, bundle=..., config=...)``; a
    ``ValueError`` from one is a bad hand string or option and becomes a :class:`UserError`.
    """
    if not isinstance(text, str):
        raise UserError(f"hand must be a string (none, stdout, serial:PORT[,BAUD], "
                        f"leap:PORT), got {type(text).__name__}")
    kind, sep, arg = text.partition(":")
    if kind in ("none", "stdout"):
        if sep:
            raise UserError(f"hand {text!r}: {kind} takes no argument; write '{kind}'")
        return NullSink() if kind == "none" else StdoutSink()
    plugins = plugin_sinks()
    if kind in plugins:
        if not arg.strip():
            raise UserError(f"hand {kind} needs a port: --hand {kind}:/dev/ttyUSB0")
        try:
            return plugins[kind].load()(arg, bundle=bundle, config=config)
        except ValueError as exc:
            raise UserError(f"hand {text!r} cannot be used: {exc}") from exc
    known = ", ".join(["none", "stdout", *(f"{k}:PORT" for k in sorted(plugins))])
    raise UserError(f"unknown hand {text!r}; use one of {known}")


class TelemetryWriter:
    """Per prediction, a JSON line: sample index, angles and each stage's time (ms).

    A failing file (full disk, removed mount) is reported once and the writer disables
    itself: telemetry is never a reason for the daemon to stop.
    """

    def __init__(self, path):
        self.path = path
        self.failed = None  # the error that disabled the writer
        try:
            self._f = open(path, "a", buffering=1)  # noqa: SIM115 - kept open for the run
        except OSError as exc:
            raise UserError(f"cannot write telemetry to {path}: {exc.strerror}") from exc

    def write(self, t, raw, guarded, features_ms, inference_ms, total_ms, adapt=None):
        """One row; ``adapt`` (the adaptation's state) is left out when None."""
        if self.failed is not None:
            return
        row = {
            "t": int(t), "time": round(time.time(), 4),
            "angles": [round(float(a), 3) for a in guarded],
            "raw": [round(float(a), 3) for a in raw],
            "features_ms": round(features_ms, 4), "inference_ms": round(inference_ms, 4),
            "total_ms": round(total_ms, 4),
        }
        if adapt is not None:
            row["adapt"] = adapt
        try:
            self._f.write(json.dumps(row) + "\n")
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
