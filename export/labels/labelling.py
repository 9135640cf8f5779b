"""A session's label sources and the thread that runs them: camera frames -> angles.

Contract
--------
A label source has ``kind`` and ``frames(start, stop)``, which yields :class:`LabelFrame`
(host monotonic time, landmarks, angles, image, the landmarks in the image) until ``stop`` is
set or it ends.

- :class:`CameraLabels`: a device's frames carry the monotonic time of their capture; a
  *video file* is labelled at its own frame times, frame ``t`` at ``start + t`` (the clip's
  t=0 is ``start``, the session's first EMG sample), paced so that no frame is labelled before
  its time.  Every frame of a file is labelled (none is skipped) and keeps its time however
  slow the hand model is: a model slower than real time makes the labelling fall behind, not
  the labels wrong (the session labels the rest after the EMG ends).  A live camera hands over
  the newest frame.  Angles per frame: :func:`~export.labels.hands.landmarks_to_angles`.
- :class:`PacedAngles`: angles from elsewhere, paced the same way (tests, other labellers).

:class:`LabelThread` runs a source's frames into a
:class:`~export.labels.stores.LabelStore`, the teleoperated hand
(:class:`~export.labels.teleop.Teleop`) and the preview, so labelling never holds up the
EMG; it reports its end (``done``, ``ended``, ``error``) to the session, and how it kept up:
``labelled`` frames, ``max_lag_s`` (how far behind a frame's time its label came, at worst),
the wall time it labelled for.  ``until`` (a time on the session's clock, inf until the
session sets it) ends it at the first frame after that time.  The preview gets each frame's
image and image landmarks; it keeps the newest for the live view
(:class:`~export.labels.preview.Preview`), which reads them in its own threads.
"""

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from edge.errors import UserError

from .hands import N_LANDMARKS, HandTracker, landmarks_to_angles
from .stores import N_JOINTS

log = logging.getLogger(__name__)


@dataclass
class LabelFrame:
    """One labelled frame: host monotonic time, landmarks (21, 3) or None, angles (15,), the
    BGR image, and the landmarks in it (21, 2) normalised to its width and height, or None."""

    t: float
    landmarks: object
    angles: np.ndarray
    image: object = None
    points: object = None


class CameraLabels:
    """Frames of a :class:`~export.labels.camera.Camera` through a hand tracker.

    ``tracker`` has ``world_landmarks(rgb) -> (21, 3) or None`` and ``close()`` (closed when
    the frames end), and may have ``landmarks(rgb) -> (world, image)``
    (:meth:`~export.labels.hands.HandTracker.landmarks`: the image landmarks too, for the
    live view); default a :class:`~export.labels.hands.HandTracker` in video mode, made in
    the labelling thread (keeping the hand of ``side``, a
    :class:`~export.labels.hands.HandSide`).  The camera may be open already (the pre-flight
    check opened a device: it goes on from there).  ``video_end``: once a file has ended, the
    time of its end on the session's clock (``start`` + the seconds played, all passes).
    """

    def __init__(self, camera, tracker=None, side=None):
        self.camera = camera
        self.tracker = tracker
        self.side = side  # for a tracker made here: the hand to keep (HandSide)
        self.kind = "file" if camera.is_file else "device"
        self.video_end = None

    def frames(self, start, stop):
        tracker = self.tracker if self.tracker is not None else HandTracker(
            static_image_mode=False, side=self.side)
        try:
            with self.camera as cam:
                while not stop.is_set():
                    frame = cam.read()
                    if frame is None:
                        self.video_end = start + cam.played() if cam.is_file else None
                        return
                    if cam.is_file:
                        t = start + frame.t
                        # real-time pacing, never ahead: the clip's t=0 is the clock's origin
                        if stop.wait(max(0.0, t - time.monotonic())):
                            return
                    else:
                        t = frame.t
                    rgb = np.ascontiguousarray(frame.image[..., ::-1])
                    lm, points = _track(tracker, rgb)
                    ang = (np.full(N_JOINTS, np.nan) if lm is None
                           else landmarks_to_angles(lm))
                    yield LabelFrame(t, lm, ang, frame.image, points)
        finally:
            tracker.close()


def _track(tracker, rgb):
    """``(world, image)`` landmarks from a tracker; image None for one that gives only world."""
    both = getattr(tracker, "landmarks", None)
    if both is None:
        return tracker.world_landmarks(rgb), None
    return both(rgb)


class PacedAngles:
    """Angle labels from elsewhere (another labeller, a recording's angles), paced in real
    time: frame ``i`` is delivered at ``start + t[i]`` (a session passes its first EMG
    sample's time); NaN angles are frames without a hand.  For tests and for labels that do
    not come from this camera."""

    kind = "labels"

    def __init__(self, t, angles):
        self.t = np.asarray(t, dtype=float)
        self.angles = np.asarray(angles, dtype=float).reshape(len(self.t), N_JOINTS)

    def frames(self, start, stop):
        for t, ang in zip(self.t, self.angles, strict=True):
            if stop.wait(max(0.0, start + t - time.monotonic())):
                return
            yield LabelFrame(start + t, None, ang)


class LabelThread(threading.Thread):
    """Runs a label source's frames into a :class:`~export.labels.stores.LabelStore` (and
    the hand, the preview)."""

    def __init__(self, labels, store, start_t, teleop=None, preview=None):
        super().__init__(name="record-labels", daemon=True)
        self.labels, self.store, self.start_t = labels, store, start_t
        self.teleop, self.preview = teleop, preview
        # set when the EMG is complete: frames labelled after it are not sent to the hand
        # (they are the past); the hand gets the safe pose instead, from this thread
        self.teleop_off = threading.Event()
        self._safe_sent = False
        self.stop_event = threading.Event()
        self.done = threading.Event()
        self.error = None
        self.ended = False
        self.until = math.inf  # the session's end, once known: frames after it are not wanted
        self.labelled = 0
        self.last_t = None  # session-clock time of the last labelled frame
        self.max_lag_s = 0.0
        self.first_wall = self.last_wall = None  # monotonic times of the first, last label
        self.after_s = 0.0  # seconds the session labelled for after the EMG was complete

    def run(self):
        frames = self.labels.frames(self.start_t, self.stop_event)
        reached_until = False
        try:
            for f in frames:
                if f.t > self.until:
                    reached_until = True  # the frames after the session's end show nothing
                    break
                lm = np.full((N_LANDMARKS, 3), np.nan) if f.landmarks is None else f.landmarks
                self.store.add(f.t, lm, f.angles)
                now = time.monotonic()
                self.labelled += 1
                self.last_t = f.t
                self.max_lag_s = max(self.max_lag_s, now - f.t)
                self.first_wall = now if self.first_wall is None else self.first_wall
                self.last_wall = now
                if self.teleop is not None:
                    if not self.teleop_off.is_set():
                        self.teleop.update(f.t, f.angles)
                    elif not self._safe_sent:  # the session is over: no more past targets
                        self.teleop.sink.safe_pose()
                        self._safe_sent = True
                if self.preview is not None:
                    self.preview.show(f.image, bool(np.isfinite(f.angles).all()), f.points)
            self.ended = not (self.stop_event.is_set() or reached_until)
        except Exception as exc:  # noqa: BLE001 - reported by the session, which ends
            self.error = exc
            if not isinstance(exc, UserError):
                log.error("labelling failed", exc_info=True)
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()  # the camera and the model are released now, not when collected
            self.done.set()
