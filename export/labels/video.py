"""Label a video: the 15 joint angles of the hand in every frame (``trr-export label-video``).

Contract
--------
:func:`label_video` reads every frame of a video file (:class:`~export.labels.camera.Camera`:
time stamps are the file's own frame times), runs :class:`~export.labels.hands.HandTracker`
in video mode (detect, then track) on it and returns a :class:`VideoLabels`:

- ``t`` (n,) seconds, the frame times;
- ``angles`` (n, 15) degrees in the bundle's joint order, NaN in frames without a hand;
- ``detected`` (n,) bool, True where the hand model found a hand.

:func:`save_labels` writes those three arrays, under those names, to an ``.npz``.
"""

import logging
from dataclasses import dataclass

import numpy as np

from edge.cliutil import save_npz
from edge.errors import UserError
from edge.synthetic import JOINT_NAMES

from .camera import VIDEO_HINT, Camera, import_cv2
from .hands import N_LANDMARKS, HandTracker, landmarks_to_angles

log = logging.getLogger(__name__)

PROGRESS_EVERY = 300  # frames between progress lines (10 s of 30 fps video)


@dataclass
class VideoLabels:
    t: np.ndarray
    angles: np.ndarray
    detected: np.ndarray

    @property
    def share_detected(self):
        return float(self.detected.mean()) if len(self.detected) else 0.0


def label_frames(frames, tracker, cv2, progress=None, total=None, every=PROGRESS_EVERY):
    """Angles of the hand in ``frames`` (iterable of :class:`Frame`) with ``tracker``.

    ``progress(line)``, when given, gets a line every ``every`` frames.
    """
    t, landmarks, found = [], [], 0
    gap = np.full((N_LANDMARKS, 3), np.nan)
    for frame in frames:
        rgb = cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB)
        pts = tracker.world_landmarks(rgb)
        t.append(frame.t)
        landmarks.append(gap if pts is None else pts)
        found += pts is not None
        n = len(t)
        if progress is not None and n % every == 0:
            of = f" of {total}" if total else ""
            progress(f"{n}{of} frames labelled, hand in {found / n:.0%}")
    lm = np.array(landmarks, dtype=float).reshape(-1, N_LANDMARKS, 3)
    detected = ~np.isnan(lm).any(axis=(1, 2))
    angles = landmarks_to_angles(lm)
    return VideoLabels(np.array(t, dtype=float), angles.reshape(-1, len(JOINT_NAMES)),
                       detected)


def label_video(path, progress=None, min_detection_confidence=0.5,
                progress_every=PROGRESS_EVERY):
    """Label every frame of the video file ``path`` (see the module docstring).

    ``progress(line)``, when given, gets a line every ``progress_every`` frames.
    """
    cv2 = import_cv2()
    with Camera(path) as cam, HandTracker(
            static_image_mode=False, min_detection_confidence=min_detection_confidence
    ) as tracker:
        labels = label_frames(cam, tracker, cv2, progress=progress, total=cam.frame_count(),
                              every=progress_every)
    if len(labels.t) == 0:
        raise UserError(f"{path} has no frames that can be decoded; {VIDEO_HINT}")
    log.info("%s: %d frames, hand in %d", path, len(labels.t), int(labels.detected.sum()))
    return labels


def save_labels(path, labels):
    """Write ``t``, ``angles`` and ``detected`` to the .npz ``path`` (checked by the caller)."""
    return save_npz(path, t=labels.t, angles=labels.angles, detected=labels.detected)
