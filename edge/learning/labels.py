"""Where the daemon's labels come from: ``labels.source`` (``--labels camera:N|lsl:NAME``).

- ``lsl:NAME``: an LSL stream of 15 float channels (the joint angles, degrees, in the bundle's
  joint order; a row of NaN: no hand in view), found by name and pulled in a thread of its
  own (:class:`LslLabels`): the control loop never waits for it. Its stamps are mapped to this
  machine's LSL clock (the inlet's time correction). When it goes away (no sample for
  :data:`SILENT_S`, or the inlet fails) it is re-resolved, with back-off; a stream with another
  channel count is refused with a status line and looked for again later, never a crash.
- ``camera:N`` (an index >= 0) or ``camera:PATH`` (a video file): the daemon runs
  ``trr-export label-video --camera N --lsl <private name> [--mirror] [--arm SIDE]``
  (:class:`CameraLabels`), restarts it with back-off when it exits, logs its stderr lines, ends
  it with the daemon, and reads its stream as ``lsl:`` above. Without ``trr-export`` (the
  workstation package with the ``record`` and ``lsl`` extras) the status says so.

:func:`parse_labels` is the grammar, used by ``check`` and ``run`` alike (no stream opened).
"""

import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import UserError

log = logging.getLogger(__name__)

N_ANGLES = 15
#: No label for this long: the stream is "stopped" (the status says so) and re-resolved.
SILENT_S = 2.0
#: How long one look for the stream takes (the reader's own thread waits, nobody else).
RESOLVE_S = 1.0
MISSING_EXPORT = ("labels {spec}: the camera needs trr-export label-video, not found next to "
                  "{python} or on PATH; install the workstation package with the record and "
                  "lsl extras (pip install 'trr-edge[record,lsl]'), or send the angles on an "
                  "LSL stream and use --labels lsl:NAME")


@dataclass(frozen=True)
class LabelSpec:
    """A parsed ``labels.source``: ``kind`` ``lsl`` (``arg`` the stream's name) or ``camera``
    (``arg`` the camera's index as text, or a video file's path)."""

    kind: str
    arg: str

    @property
    def text(self):
        return f"{self.kind}:{self.arg}"


def parse_labels(text, where=""):
    """The :class:`LabelSpec` of ``text`` (None for None); :class:`UserError` in one line."""
    if text is None:
        return None
    prefix = f"{where}: " if where else ""
    kind, sep, arg = str(text).partition(":")
    if kind == "lsl" and sep:
        if not arg.strip() or arg != arg.strip():
            raise UserError(f"{prefix}labels {text!r}: give the LSL stream's name without "
                            "surrounding spaces: --labels lsl:NAME (e.g. lsl:hand-angles)")
        from edge.sources.lsl import lsl_available  # light: looks the package up, imports none

        if not lsl_available():
            raise UserError(f"{prefix}labels {text!r} needs the lsl extra (mne-lsl): pip "
                            "install 'trr-edge[lsl]'")
        return LabelSpec("lsl", arg)
    if kind == "camera" and sep:
        if arg.isdigit():
            return LabelSpec("camera", str(int(arg)))
        if arg.lstrip("-").isdigit():
            raise UserError(f"{prefix}labels {text!r}: a camera index is 0 or more "
                            "(--labels camera:0 for the first camera)")
        if arg and Path(arg).is_file():
            return LabelSpec("camera", arg)
        raise UserError(f"{prefix}labels {text!r}: camera: needs a camera index >= 0 or an "
                        "existing video file (--labels camera:0, --labels camera:clip.mp4)")
    raise UserError(f"{prefix}labels {text!r} is not a label source; use camera:N (a camera "
                    "index or a video file) or lsl:NAME (an LSL stream of 15 angles)")


def find_export_command():
    """``trr-export`` next to this Python or on PATH; None when absent."""
    here = Path(sys.executable).parent / "trr-export"
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    return shutil.which("trr-export")


class LabelRing:
    """The labels as they arrive: LSL stamps and rows, a preallocated ring.

    One writer (the reader thread), readers take :meth:`since` copies. ``count`` only grows.
    """

    def __init__(self, capacity=16384, n=N_ANGLES):
        self.cap = int(capacity)
        self.stamps = np.zeros(self.cap, np.float64)
        self.rows = np.full((self.cap, n), np.nan, np.float32)
        self.count = 0

    def append(self, stamps, rows):
        k = len(stamps)
        if k > self.cap:
            stamps, rows, k = stamps[-self.cap:], rows[-self.cap:], self.cap
        i = self.count % self.cap
        first = min(k, self.cap - i)
        self.stamps[i:i + first] = stamps[:first]
        self.rows[i:i + first] = rows[:first]
        if first < k:
            self.stamps[:k - first] = stamps[first:]
            self.rows[:k - first] = rows[first:]
        self.count += k

    def since(self, start):
        """Copies of the labels ``start .. count-1`` still in the ring, and the new count."""
        end = self.count
        start = max(start, end - self.cap + 64)  # the oldest slots may be overwritten meanwhile
        if start >= end:
            return np.zeros(0), np.zeros((0, self.rows.shape[1]), np.float32), end
        idx = np.arange(start, end) % self.cap
        return self.stamps[idx].copy(), self.rows[idx].copy(), end


class LslLabels:
    """Reads an LSL stream of angles in its own thread into a :class:`LabelRing`.

    Attributes
    ----------
    state : str
        ``waiting`` (never seen), ``streaming``, ``stopped`` (silent or gone), ``refused``.
    message : str
        What the state means (the status line's words).
    """

    def __init__(self, stream_name, ring=None, label="", silent_s=SILENT_S,
                 resolve_s=RESOLVE_S):
        self.stream_name = stream_name
        self.label = label or f"lsl:{stream_name}"
        self.ring = ring if ring is not None else LabelRing()
        self.silent_s, self.resolve_s = float(silent_s), float(resolve_s)
        self.state, self.message = "waiting", f"waiting for LSL stream {stream_name!r}"
        self.last_label = None  # time.monotonic() of the newest label
        self.appeared = 0  # times the stream (re)appeared
        self._stop = threading.Event()
        self._thread = None
        self.lsl = None

    def start(self):
        self._thread = threading.Thread(target=self._run, name="labels-lsl", daemon=True)
        self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    def _set(self, state, message, level=logging.INFO):
        if state != self.state or message != self.message:
            log.log(level, "labels %s: %s", self.label, message)
        self.state, self.message = state, message

    def _run(self):
        try:
            from edge.sources.lsl import import_lsl  # mne-lsl imports mne: only when used

            self.lsl = import_lsl()
        except UserError as exc:
            self._set("refused", str(exc), logging.ERROR)
            return
        delay = 0.5
        while not self._stop.is_set():
            inlet = self._open()
            if inlet is None:
                if self._stop.wait(delay):
                    return
                delay = min(delay * 2, 2.0)
                continue
            delay = 0.5
            try:
                self._pull(inlet)
            finally:
                try:
                    inlet.close_stream()
                except Exception as exc:  # noqa: BLE001 - the stream is gone anyway
                    log.debug("closing the label inlet: %s", exc)

    def _open(self):
        lsl = self.lsl
        try:
            found = lsl.resolve_streams(timeout=self.resolve_s, name=self.stream_name)
        except Exception as exc:  # noqa: BLE001 - liblsl's errors: look again later
            log.debug("label stream discovery: %s", exc)
            return None
        if not found:
            if self.state == "streaming":
                self._set("stopped", "label stream gone; looking for it again",
                          logging.WARNING)
            return None
        sinfo = found[0]
        if sinfo.n_channels != N_ANGLES or isinstance(sinfo.dtype, str) or sinfo.dtype is str:
            self._set("refused", f"LSL stream {self.stream_name!r} has {sinfo.n_channels} "
                      f"channels of {sinfo.dtype}; labels need {N_ANGLES} float angles "
                      "(degrees, the bundle's joint order)", logging.ERROR)
            return None
        try:
            inlet = lsl.StreamInlet(sinfo, max_buffered=30, recover=False,
                                    processing_flags=("clocksync",))
            inlet.open_stream(timeout=self.resolve_s)
        except Exception as exc:  # noqa: BLE001
            log.debug("label inlet: %s", exc)
            return None
        return inlet

    def _pull(self, inlet):
        quiet_since = time.monotonic()
        while not self._stop.is_set():
            try:
                data, ts = inlet.pull_chunk(timeout=0.1)
            except Exception as exc:  # noqa: BLE001 - a lost stream (liblsl's own errors)
                self._set("stopped", f"label stream lost ({exc}); looking for it again",
                          logging.WARNING)
                return
            now = time.monotonic()
            if len(ts):
                rows = np.array(data, dtype=np.float32).reshape(len(ts), -1)
                self.ring.append(np.array(ts, dtype=np.float64), rows)  # copies: buffers reused
                self.last_label = quiet_since = now
                if self.state != "streaming":
                    self.appeared += 1
                    self._set("streaming", "label stream streaming")
            elif now - quiet_since > self.silent_s:
                self._set("stopped", f"no label for {now - quiet_since:.1f} s; looking for "
                          "the stream again", logging.WARNING)
                return


def _die_with_parent():
    """In the child, before exec: a SIGTERM when the daemon dies (Linux), so the camera never
    outlives it, even after a SIGKILL."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class CameraLabels(LslLabels):
    """``camera:N``: ``trr-export label-video`` supervised, its stream read as ``lsl:``."""

    def __init__(self, spec, mirror=False, arm="right", ring=None, command=None, **kw):
        name = f"trr-edge-labels-{os.getpid()}"
        super().__init__(name, ring, label=spec.text, **kw)
        self.spec, self.mirror, self.arm = spec, bool(mirror), arm
        self.command = command if command is not None else find_export_command()
        self.child = None
        self.restarts = 0
        self._sup = None

    def argv(self):
        out = [self.command, "label-video", "--camera", self.spec.arg, "--lsl",
               self.stream_name, "--arm", self.arm]
        return out + (["--mirror"] if self.mirror else [])

    def start(self):
        if self.command is None:
            self._set("refused", MISSING_EXPORT.format(spec=self.spec.text,
                                                       python=sys.executable), logging.ERROR)
            return
        self._sup = threading.Thread(target=self._supervise, name="labels-camera", daemon=True)
        self._sup.start()
        super().start()

    def _supervise(self):
        delay = 1.0
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.child = subprocess.Popen(self.argv(), stdin=subprocess.DEVNULL,
                                              stdout=subprocess.DEVNULL,
                                              stderr=subprocess.PIPE, text=True,
                                              preexec_fn=_die_with_parent)
            except OSError as exc:
                self._set("refused", f"cannot start {self.command}: {exc}", logging.ERROR)
                return
            log.info("labels %s: started %s (pid %d)", self.label, " ".join(self.argv()),
                     self.child.pid)
            for line in self.child.stderr:  # ends when the child does
                line = line.rstrip()
                if line:
                    log.info("labels %s: %s", self.label, line)
            code = self.child.wait()
            if self._stop.is_set():
                return
            if time.monotonic() - started > 30.0:
                delay = 1.0  # it ran a while: a fresh fault, not the same one again
            log.warning("labels %s: label-video exited with %d; restarting in %.0f s",
                        self.label, code, delay)
            if self._stop.wait(delay):
                return
            self.restarts += 1
            delay = min(delay * 2, 30.0)

    def stop(self):
        self._stop.set()
        child = self.child
        if child is not None and child.poll() is None:
            child.terminate()
            try:
                child.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(timeout=3.0)
        if self._sup is not None:
            self._sup.join(timeout=3.0)
        super().stop()


def open_labels(spec, cfg_labels, ring=None):
    """The reader for a :class:`LabelSpec` (not started)."""
    if spec.kind == "lsl":
        return LslLabels(spec.arg, ring)
    return CameraLabels(spec, cfg_labels.mirror, cfg_labels.arm, ring)
