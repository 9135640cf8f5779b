"""Camera labels streamed live over LSL: ``trr-export label-video --camera N|FILE --lsl [NAME]``.

Contract
--------
:func:`stream_labels` reads frames from a :class:`~export.labels.camera.Camera` (a device, or a
video file played in real time; ``loop`` repeats it), runs each through a
:class:`~export.labels.hands.HandTracker` (video mode, keeping only the hand of the
:class:`~export.labels.hands.HandSide`) and pushes the 15 angles (degrees, the bundle's joint
order :data:`edge.synthetic.JOINT_NAMES`) as one sample to an LSL outlet:

- the stream: name NAME (default :data:`DEFAULT_NAME`), type ``Angles``, 15 float32 channels
  labelled with the joint names, unit ``degrees``, nominal rate = a file's frame rate, 0
  (irregular) for a device; source id stable per machine and name;
- each sample's stamp is the frame's capture time on the LSL clock: a device's frame carries
  the host's monotonic time of its grab, mapped to ``local_clock()`` by the offset of the two
  clocks taken at the start; a file's frame is due at ``start + its file time`` and is pushed
  then, stamped with that time (so a file stands in for a camera); a frame whose time is past
  by more than a frame period when it is read is skipped (counted), as a camera drops the
  frames a slow reader misses, so the stream keeps up with the clock;
- a frame without an accepted hand (none, or only of the wrong side) is a row of NaN: the
  receiver marks that span "no hand".

It runs until Ctrl-C / SIGTERM, the end of a file (without ``loop``) or ``duration`` seconds,
printing a progress line every :data:`PROGRESS_EVERY_S` seconds (frames, share with a hand,
refused, fps) and a summary at the end.  A hand of the wrong side gets the message that names
the fix, at most every :data:`~export.labels.hands.MESSAGE_EVERY_S` seconds.

Light: this path imports cv2, mediapipe and mne-lsl (which brings mne with it), never torch,
pyriemann or the training code; without mne-lsl it is the one line :data:`MISSING`, said
before the camera opens.
"""

import importlib.util
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from edge.errors import UserError
from edge.sinks.lsl import source_id
from edge.synthetic import JOINT_NAMES

from .camera import Camera
from .hands import HandSide, HandTracker, landmarks_to_angles

log = logging.getLogger(__name__)

DEFAULT_NAME = "trr-labels"
STREAM_TYPE = "Angles"
UNIT = "degrees"
PROGRESS_EVERY_S = 5.0
MISSING = "label-video --lsl needs the lsl extra: pip install 'trr-edge[lsl]'"


def require_lsl():
    """The one line :data:`MISSING` when mne-lsl is not installed (looked up, not imported)."""
    if "mne_lsl" in sys.modules:
        ok = sys.modules["mne_lsl"] is not None
    else:
        try:
            ok = importlib.util.find_spec("mne_lsl") is not None
        except (ImportError, ValueError):
            ok = False
    if not ok:
        raise UserError(MISSING)


def _import_lsl():
    try:
        import mne_lsl.lsl as lsl  # optional (the lsl extra), imports mne: only when streaming
    except ImportError as exc:
        raise UserError(MISSING) from exc
    return lsl


@dataclass
class StreamSummary:
    frames: int = 0
    accepted: int = 0
    refused: int = 0
    skipped: int = 0  # a file's frames skipped because the labelling was behind them
    seconds: float = 0.0
    ended: str = ""  # "end of file", "duration", "stopped"

    @property
    def fps(self):
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def line(self):
        share = self.accepted / self.frames if self.frames else 0.0
        wrong = f", {self.refused} refused (wrong side)" if self.refused else ""
        late = f", {self.skipped} skipped (late)" if self.skipped else ""
        return (f"{self.frames} frames in {self.seconds:.1f} s ({self.fps:.1f} fps), hand in "
                f"{share:.0%}{wrong}{late}")


class _Stop:
    """SIGTERM (and SIGINT) set a flag the loop checks; restored on exit (main thread only)."""

    def __init__(self):
        self.event = threading.Event()
        self.signal = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        self.signal = signum
        self.event.set()

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def stream_labels(camera, name=DEFAULT_NAME, side=None, loop=False, duration=None,
                  progress=print, progress_every_s=PROGRESS_EVERY_S, tracker=None):
    """Stream the camera's angles to the LSL outlet ``name`` (see the module docstring).

    Parameters
    ----------
    camera : int, str or Path
        A device index or node, or a video file.
    side : HandSide, optional
        The hand to keep (default: the right arm's hand, as ``--arm right``).
    duration : float, optional
        Seconds to stream (default: until stopped, or a file's end).
    tracker : optional
        A stand-in for the hand model (``landmarks(rgb)``, ``counts``, ``close()``).

    Returns
    -------
    StreamSummary, and the signal that stopped it (None, SIGINT or SIGTERM).
    """
    if not name or name != name.strip():
        raise UserError(f"--lsl {name!r}: give the stream a name without surrounding spaces, "
                        f"or none for {DEFAULT_NAME!r}")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration {duration}: give a positive number of seconds")
    require_lsl()
    side = side or HandSide()
    cam = Camera(camera, loop=loop)  # refuses --loop for a device
    lsl = _import_lsl()
    stop = _Stop()
    summary = StreamSummary()
    outlet = None
    try:
        cam.open()
        if tracker is None:
            tracker = HandTracker(static_image_mode=False, side=side, warn=progress)
        rate = cam.fps if cam.is_file and cam.fps > 0 else 0.0
        info = lsl.StreamInfo(name, STREAM_TYPE, len(JOINT_NAMES), rate, "float32",
                              source_id(name))
        info.set_channel_names(list(JOINT_NAMES))
        info.set_channel_units(UNIT)
        info.set_channel_types("angle")
        outlet = lsl.StreamOutlet(info, chunk_size=1, max_buffered=60)
        kind = f"video {camera}" if cam.is_file else f"camera {cam.device}"
        pace = f"{rate:g} Hz" if rate else "irregular rate"
        progress(f"streaming the angles of the {side.wanted} hand ({kind}) as LSL stream "
                 f"{name!r} ({STREAM_TYPE}, {len(JOINT_NAMES)} channels, "
                 f"{pace}); Ctrl-C stops")
        _run(cam, tracker, outlet, lsl.local_clock, stop, summary, duration, progress,
             progress_every_s)
    finally:
        stop.restore()
        if tracker is not None:
            tracker.close()
        cam.close()
        del outlet  # liblsl destroys the outlet with its last reference
    if stop.signal is not None:
        summary.ended = "stopped"
    progress(f"{summary.line()}; {summary.ended}")
    return summary, stop.signal


def _run(cam, tracker, outlet, local_clock, stop, summary, duration, progress, every_s):
    gap = np.full(len(JOINT_NAMES), np.nan, dtype=np.float32)
    # a device's frames carry time.monotonic() at their grab; LSL's clock may differ by an
    # offset (on Linux both are CLOCK_MONOTONIC: the offset is ~0)
    offset = local_clock() - time.monotonic()
    start = local_clock()
    next_line = start + every_s
    counts = getattr(tracker, "counts", None)
    period = 1.0 / cam.fps if cam.is_file and cam.fps > 0 else 0.0
    while not stop.event.is_set():
        frame = cam.read()
        if frame is None:
            summary.ended = "end of file"
            break
        if cam.is_file:
            stamp = start + frame.t  # due then: played in real time, never ahead
            wait = stamp - local_clock()
            if wait < -period and period > 0:
                summary.skipped += 1  # the labelling is behind: a camera would drop it
                continue
            if stop.event.wait(max(0.0, wait)):
                break
        else:
            stamp = frame.t + offset
        if duration is not None and stamp - start >= duration:
            summary.ended = "duration"
            break
        before = counts["refused"] if counts else 0
        world, _ = tracker.landmarks(np.ascontiguousarray(frame.image[..., ::-1]))
        if world is None:
            row = gap
            summary.refused += bool(counts) and counts["refused"] > before
        else:
            row = landmarks_to_angles(world).astype(np.float32)
            summary.accepted += 1
        # push_sample copies into liblsl's queue and returns: it never waits for a receiver
        outlet.push_sample(row, stamp)
        summary.frames += 1
        now = local_clock()
        summary.seconds = now - start
        if now >= next_line:
            next_line = now + every_s
            progress(summary.line())
    summary.seconds = local_clock() - start

