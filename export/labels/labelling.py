"""A session's label sources and the thread that runs them: camera frames -> angles.

Contract
--------
A label source has ``kind`` and ``frames(start, stop)``, which yields :class:`LabelFrame`
(host monotonic time, landmarks, angles, image, the landmarks in the image) until ``stop`` is
set or it ends.

- :class:`CameraLabels`: a device's frames carry the monotonic time of their capture; a
  *video file* is paced in real time from its own frame times, frame ``t`` at ``session
  start + t`` (the clip's t=0 is the session start), so a session from a file behaves as one
  from a camera.  Every frame of a file is labelled (none is skipped); a live camera hands
  over the newest.  Angles per frame: :func:`~export.labels.hands.landmarks_to_angles`.
- :class:`PacedAngles`: angles from elsewhere, paced the same way (tests, other labellers).

:class:`LabelThread` runs a source's frames into a
:class:`~export.labels.stores.LabelStore`, the teleoperated hand
(:class:`~export.labels.teleop.Teleop`) and the preview, so labelling never holds up the
EMG; it reports its end (``done``, ``ended``, ``error``) to the session.  The preview gets
each frame's image and image landmarks; it keeps the newest for the live view
(:class:`~export.labels.preview.Preview`), which reads them in its own threads.
"""

import logging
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

    ``tracker`` has ``world_landmarks(rgb) -> (21, 3) or None`` and ``close()``, and may have
    ``landmarks(rgb) -> (world, image)`` (:meth:`~export.labels.hands.HandTracker.landmarks`:
    the image landmarks too, for the live view); default a
    :class:`~export.labels.hands.HandTracker` in video mode, made in the labelling thread.
    """

    def __init__(self, camera, tracker=None):
        self.camera = camera
        self.tracker = tracker
        self.kind = "file" if camera.is_file else "device"

    def frames(self, start, stop):
        tracker = self.tracker if self.tracker is not None else HandTracker(
            static_image_mode=False)
        try:
            with self.camera as cam:
                while not stop.is_set():
                    frame = cam.read()
                    if frame is None:
                        return
                    if cam.is_file:
                        t = start + frame.t
                        # real-time pacing: the clip's t=0 is the session start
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
    time: frame ``i`` is delivered at ``session start + t[i]``; NaN angles are frames
    without a hand.  For tests and for labels that do not come from this camera."""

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
        self.stop_event = threading.Event()
        self.done = threading.Event()
        self.error = None
        self.ended = False

    def run(self):
        try:
            for f in self.labels.frames(self.start_t, self.stop_event):
                lm = np.full((N_LANDMARKS, 3), np.nan) if f.landmarks is None else f.landmarks
                self.store.add(f.t, lm, f.angles)
                if self.teleop is not None:
                    self.teleop.update(f.t, f.angles)
                if self.preview is not None:
                    self.preview.show(f.image, bool(np.isfinite(f.angles).all()), f.points)
            self.ended = not self.stop_event.is_set()
        except Exception as exc:  # noqa: BLE001 - reported by the session, which ends
            self.error = exc
            if not isinstance(exc, UserError):
                log.error("labelling failed", exc_info=True)
        finally:
            self.done.set()
