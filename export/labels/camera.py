"""Camera and video frames for labelling, each with a time stamp in seconds.

Contract
--------
:class:`Camera` reads BGR uint8 frames through OpenCV from a *device* (an int index such as
``0``, or a string of digits) or a *video file* (any other string or path).  Lifecycle:
``open()`` -> ``read()`` ... -> ``close()``; it is also a context manager, and ``close`` is
safe to call twice.  :meth:`Camera.read` returns a :class:`Frame` or None at the end of a file.

Time stamps (``Frame.t``, seconds):

- device: the host's monotonic clock (``time.monotonic()``) taken right after the frame is
  grabbed, before it is decoded, so stamps share a clock with anything else stamped on this
  host (the armband's samples);
- video file: the file's own time of the frame, OpenCV's ``CAP_PROP_POS_MSEC`` read right after
  the frame (the presentation time of that frame, 0 for the first; it follows variable frame
  rates); where the backend reports no usable time (negative, non-finite, or not increasing),
  ``index / fps``.  With ``loop`` a file starts again at its end and its times go on: the
  second pass's frame ``t`` is ``duration + t`` (``duration`` = the last frame's time + one
  frame period), so a short clip can stand in for a camera in a long session.

A device that stops delivering frames is reported, not hung on: frames are grabbed on a
background thread, and :meth:`Camera.read` raises :class:`CameraError` when none arrives
within ``timeout`` seconds.  Frames are handed over newest-only (a slow reader skips frames
instead of working through a queue of old ones); ``Frame.index`` counts grabbed frames, so a
gap in it shows a skip.

cv2 is imported when a camera is opened; without it :class:`~edge.errors.UserError` names the
extra to install.
"""

import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import UserError

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'trr-edge[record]'"
VIDEO_HINT = "check that it is a complete video file OpenCV can decode (e.g. .mp4, .avi, .gif)"


class CameraError(UserError):
    """The camera or video cannot be opened, or stopped delivering frames."""


@dataclass(frozen=True)
class Frame:
    """One frame: ``image`` BGR uint8 (h, w, 3), ``t`` seconds, ``index`` from 0."""

    image: np.ndarray
    t: float
    index: int


def import_cv2():
    """cv2, else a UserError: not installed (the extra) or installed but not loadable."""
    try:
        import cv2  # heavy, optional (the record extra): only when a camera is opened
    except ModuleNotFoundError as exc:
        if exc.name != "cv2":
            raise _broken("OpenCV (cv2)", exc) from exc
        raise UserError("reading a camera or video needs OpenCV (cv2), which is not "
                        f"installed; install it: {INSTALL_HINT}") from exc
    except ImportError as exc:
        raise _broken("OpenCV (cv2)", exc) from exc
    return cv2


def _broken(what, exc, fix=None):
    # the GUI build of cv2 that mediapipe pulls in links libGL; a bare server may lack it
    fix = fix or ("install the missing system library (Debian/Ubuntu: apt-get install libgl1 "
                  "libglib2.0-0), or replace cv2 by its headless build: pip install "
                  "--force-reinstall --no-deps opencv-python-headless")
    return UserError(f"{what} is installed but cannot be imported ({exc}); {fix}")


def _device_index(source):
    if isinstance(source, bool):
        raise TypeError("a camera source is a device index or a video file, not a bool")
    if isinstance(source, int):
        return source
    if isinstance(source, str) and source.isdigit():
        return int(source)
    if Path(source).is_char_device():  # /dev/video0: OpenCV opens it by path
        return str(source)
    if str(source).startswith("/dev/"):  # a device node that is not there
        raise CameraError(f"camera {source} does not exist; check that the camera is "
                          "connected (ls /dev/video*), or give another device or a video file")
    return None


class Camera:
    """Frames from a camera device or a video file (see the module docstring).

    Parameters
    ----------
    source : int, str or Path
        A device index (``0``, ``"0"``), a device node (``/dev/video0``) or a video file.
    timeout : float
        Seconds :meth:`read` waits for a device's next frame before raising
        :class:`CameraError` (the first frame gets ``first_timeout``: devices take a while
        to start).
    first_timeout : float, optional
        Default: ``max(timeout, 5)``.
    capture : callable, optional
        ``capture(source) -> object`` with OpenCV's ``VideoCapture`` methods (``isOpened``,
        ``grab``, ``retrieve``, ``read``, ``get``, ``release``); default ``cv2.VideoCapture``.
        For tests and other backends.
    loop : bool
        A video file starts again at its end, its times going on (see the module docstring);
        refused for a device.
    """

    def __init__(self, source, timeout=2.0, first_timeout=None, capture=None, loop=False):
        self.device = _device_index(source)
        if loop and self.device is not None:
            raise UserError(f"--loop repeats a video file; camera {self.device} is a device: "
                            "leave --loop out, or give a video file as --camera")
        self.loop = bool(loop)
        self.passes = 0  # completed passes through a looped file
        self._offset = 0.0  # seconds added to this pass's frame times
        self._pass_index = 0  # frames read in this pass
        self._last_t = None  # the last frame's time in this pass (file time)
        self.source = source if self.device is None else self.device
        self.timeout = float(timeout)
        self.first_timeout = max(self.timeout, 5.0) if first_timeout is None else first_timeout
        self._capture_factory = capture
        self._cap = None
        self._index = 0
        self._last_ms = -math.inf
        self._fps = 0.0
        # device thread state
        self._thread = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._latest = None
        self._failed = None
        self._delivered = -1

    @property
    def is_file(self):
        return self.device is None

    def open(self):
        if self._cap is not None:
            return self
        if self.is_file:
            path = Path(self.source)
            if not path.is_file():
                what = "is a directory" if path.is_dir() else "does not exist"
                raise CameraError(f"video {path} {what}; give the path of a video file")
        factory, quiet = self._capture_factory, contextlib.nullcontext()
        if factory is None:
            cv2 = import_cv2()
            factory, quiet = cv2.VideoCapture, _QuietOpenCV(cv2)
        with quiet:  # a camera that is not there: our one line, not OpenCV's backends' lines
            cap = factory(str(self.source) if self.is_file else self.device)
        if not cap.isOpened():
            cap.release()
            if self.is_file:
                raise CameraError(f"cannot read {self.source} as a video; {VIDEO_HINT}")
            raise CameraError(f"camera {self.device} cannot be opened; check that it is "
                              "connected and not in use, or give another device index")
        self._cap = cap
        # a camera can be opened again after close: start from a clean state
        self._index, self._delivered, self._last_ms = 0, -1, -math.inf
        self._latest = self._failed = None
        if self.is_file:
            self._fps = float(cap.get(_prop("CAP_PROP_FPS")) or 0.0)
            self.passes, self._offset, self._pass_index, self._last_t = 0, 0.0, 0, None
        else:
            # one stop event per session: a thread left blocked by an earlier session never
            # writes into this one
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._grab_loop, args=(cap, self._stop),
                                            name="camera", daemon=True)
            self._thread.start()
        return self

    # ---------------------------------------------------------------- files

    @property
    def fps(self):
        """A video file's frame rate as its header states it (0 when unknown)."""
        return self._fps

    def _read_file(self):
        ok, image = self._cap.read()
        if (not ok or image is None) and self.loop and self._pass_index > 0:
            self._rewind()
            ok, image = self._cap.read()
        if not ok or image is None:
            return None
        ms = float(self._cap.get(_prop("CAP_PROP_POS_MSEC")))
        if math.isfinite(ms) and ms >= 0 and ms > self._last_ms:
            t = ms / 1000.0
            self._last_ms = ms
        elif self._fps > 0 and math.isfinite(self._fps):
            t = self._pass_index / self._fps
            self._last_ms = math.inf  # once the stamps fail, stay on index / fps
        else:
            raise CameraError(f"{self.source} gives no frame times (no position, no frame "
                              "rate); re-encode it, e.g. as .mp4 at a constant frame rate")
        self._last_t = t
        frame = Frame(image, self._offset + t, self._index)
        self._index += 1
        self._pass_index += 1
        return frame

    def pass_duration(self):
        """The length of one pass through the file so far: the last frame's time + one frame
        period (the header's rate, else the mean period), None before the first frame."""
        if self._last_t is None:
            return None
        if self._fps > 0 and math.isfinite(self._fps):
            period = 1.0 / self._fps
        elif self._pass_index > 1:
            period = self._last_t / (self._pass_index - 1)
        else:
            period = 0.0
        return self._last_t + period

    def played(self):
        """Seconds of a video file read so far, all passes: the end of its last frame."""
        return self._offset + (self.pass_duration() or 0.0)

    def _rewind(self):
        """The next pass of a looped file: opened again, its times after the last pass's."""
        self._offset += self.pass_duration()
        self.passes += 1
        self._cap.release()
        factory = self._capture_factory or import_cv2().VideoCapture
        self._cap = factory(str(self.source))
        self._pass_index, self._last_ms, self._last_t = 0, -math.inf, None

    # ---------------------------------------------------------------- devices

    def _grab_loop(self, cap, stop):
        try:
            while not stop.is_set():
                if not cap.grab():
                    raise CameraError(f"camera {self.device} stopped delivering frames; "
                                      "check its connection")
                # stamp at capture: grab returns when the frame is in, decoding comes after
                t = time.monotonic()
                ok, image = cap.retrieve()
                if not ok or image is None:
                    raise CameraError(f"camera {self.device} delivered an undecodable frame; "
                                      "check its connection and format")
                with self._cond:
                    if stop.is_set():
                        break
                    self._latest = Frame(image, t, self._index)
                    self._index += 1
                    self._cond.notify_all()
        except Exception as exc:  # handed to the reader, who reports it
            with self._cond:
                if not stop.is_set():
                    self._failed = exc
                    self._cond.notify_all()
        finally:
            # the thread owns the device: release it here, never under a blocked grab
            cap.release()

    def _read_device(self):
        wait = self.first_timeout if self._delivered < 0 else self.timeout
        deadline = time.monotonic() + wait
        with self._cond:
            while True:
                latest = self._latest
                if latest is not None and latest.index > self._delivered:
                    self._delivered = latest.index
                    return latest
                if self._failed is not None:
                    exc = self._failed
                    if isinstance(exc, UserError):
                        raise exc
                    raise CameraError(f"camera {self.device} failed: {exc}; check its "
                                      "connection") from exc
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CameraError(f"camera {self.device} delivered no frame for "
                                      f"{wait:g} s; check its connection, or raise the "
                                      "timeout")
                self._cond.wait(left)

    def read(self):
        """The next frame, or None at the end of a video file; raises CameraError on a stall."""
        if self._cap is None:
            raise RuntimeError("Camera is not open; call open() or use it in a with block")
        return self._read_file() if self.is_file else self._read_device()

    def __iter__(self):
        while (frame := self.read()) is not None:
            yield frame

    def frame_count(self):
        """A video file's frame count as its header states it (may be wrong), else None."""
        if self._cap is None or not self.is_file:
            return None
        n = float(self._cap.get(_prop("CAP_PROP_FRAME_COUNT")))
        return int(n) if math.isfinite(n) and n > 0 else None

    def close(self):
        cap, self._cap = self._cap, None
        if cap is None:
            return
        if self._thread is None:
            cap.release()
            return
        self._stop.set()
        self._thread.join(timeout=self.timeout)
        if self._thread.is_alive():
            log.warning("camera %s is still blocked in a read; it is released when that "
                        "read returns", self.device)
        self._thread = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()


class _QuietOpenCV:
    """OpenCV's own log silenced while a capture is opened (each backend it tries prints its
    failure to stderr); restored after."""

    def __init__(self, cv2):
        self._log = getattr(getattr(cv2, "utils", None), "logging", None)
        self._old = None

    def __enter__(self):
        if self._log is not None:
            self._old = self._log.getLogLevel()
            self._log.setLogLevel(self._log.LOG_LEVEL_SILENT)

    def __exit__(self, *exc):
        if self._log is not None and self._old is not None:
            self._log.setLogLevel(self._old)


# OpenCV's property ids, stable across releases; named here so a fake capture needs no cv2
_PROPS = {"CAP_PROP_POS_MSEC": 0, "CAP_PROP_FPS": 5, "CAP_PROP_FRAME_COUNT": 7}


def _prop(name):
    return _PROPS[name]
