"""Label a video: the 15 joint angles of the hand in every frame (``trr-export label-video``).

Contract
--------
:func:`label_video` reads every frame of a video file (:class:`~export.labels.camera.Camera`:
time stamps are the file's own frame times), runs :class:`~export.labels.hands.HandTracker`
in video mode (detect, then track) on it and returns a :class:`VideoLabels`:

- ``t`` (n,) seconds, the frame times;
- ``angles`` (n, 15) degrees in the bundle's joint order, NaN in frames without a hand;
- ``detected`` (n,) bool, True where the hand model found a hand (of the wanted side);
- ``refused`` (n,) bool, True where it found only hands of the other side (given a
  :class:`~export.labels.hands.HandSide`: those frames count as without a hand).

A file whose hands are mostly (more than :data:`~export.labels.hands.REFUSED_SHARE`) of the
wrong side is refused with the message that names the fix (``--arm``, ``--mirror``).

:func:`save_labels` writes those arrays, under those names, to an ``.npz``, with ``side``: a
JSON string of the side settings and the counts (accepted, refused, none).
"""

import json
import logging
from dataclasses import dataclass

import numpy as np

from edge.cliutil import save_npz
from edge.errors import UserError
from edge.synthetic import JOINT_NAMES

from .camera import VIDEO_HINT, Camera, import_cv2
from .hands import N_LANDMARKS, REFUSED_SHARE, HandTracker, landmarks_to_angles

log = logging.getLogger(__name__)

PROGRESS_EVERY = 300  # frames between progress lines (10 s of 30 fps video)


@dataclass
class VideoLabels:
    t: np.ndarray
    angles: np.ndarray
    detected: np.ndarray
    refused: np.ndarray = None
    side: dict = None  # the side settings and counts (HandSide.as_dict + tracker counts)

    def __post_init__(self):
        if self.refused is None:
            self.refused = np.zeros(len(self.t), dtype=bool)

    @property
    def share_detected(self):
        return float(self.detected.mean()) if len(self.detected) else 0.0


def label_frames(frames, tracker, cv2, progress=None, total=None, every=PROGRESS_EVERY):
    """Angles of the hand in ``frames`` (iterable of :class:`Frame`) with ``tracker``.

    ``progress(line)``, when given, gets a line every ``every`` frames.
    """
    t, landmarks, refused, found = [], [], [], 0
    gap = np.full((N_LANDMARKS, 3), np.nan)
    counts = getattr(tracker, "counts", None)
    for frame in frames:
        rgb = cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB)
        before = counts["refused"] if counts else 0
        pts = tracker.world_landmarks(rgb)
        t.append(frame.t)
        landmarks.append(gap if pts is None else pts)
        refused.append(bool(counts) and counts["refused"] > before)
        found += pts is not None
        n = len(t)
        if progress is not None and n % every == 0:
            of = f" of {total}" if total else ""
            wrong = f", {sum(refused)} of the wrong side refused" if any(refused) else ""
            progress(f"{n}{of} frames labelled, hand in {found / n:.0%}{wrong}")
    lm = np.array(landmarks, dtype=float).reshape(-1, N_LANDMARKS, 3)
    detected = ~np.isnan(lm).any(axis=(1, 2))
    angles = landmarks_to_angles(lm)
    side = getattr(tracker, "side", None)
    doc = None if side is None else {**side.as_dict(), **tracker.refused_doc()}
    return VideoLabels(np.array(t, dtype=float), angles.reshape(-1, len(JOINT_NAMES)),
                       detected, np.array(refused, dtype=bool), doc)


def label_video(path, progress=None, min_detection_confidence=0.5,
                progress_every=PROGRESS_EVERY, side=None):
    """Label every frame of the video file ``path`` (see the module docstring).

    ``progress(line)``, when given, gets a line every ``progress_every`` frames.  ``side``
    (:class:`~export.labels.hands.HandSide`): keep only hands of that side; a file whose
    hands are (nearly) all of the other side is a :class:`UserError` naming the fix.
    """
    cv2 = import_cv2()
    last = []  # the wrong-side message: said once at the end (or as the error), not per frame
    with Camera(path) as cam, HandTracker(
            static_image_mode=False, min_detection_confidence=min_detection_confidence,
            side=side, warn=last.append) as tracker:
        labels = label_frames(cam, tracker, cv2, progress=progress, total=cam.frame_count(),
                              every=progress_every)
        refusal = tracker.last_refusal
    if len(labels.t) == 0:
        raise UserError(f"{path} has no frames that can be decoded; {VIDEO_HINT}")
    n_refused, n_found = int(labels.refused.sum()), int(labels.detected.sum())
    if n_refused and n_refused > REFUSED_SHARE * (n_refused + n_found):
        raise UserError(f"{path}: {n_refused} of {n_refused + n_found} frames with a hand "
                        f"were refused: {refusal}")
    if n_refused:
        log.warning("%s: %d frames with a hand of the wrong side refused (%s)", path,
                    n_refused, refusal)
    log.info("%s: %d frames, hand in %d", path, len(labels.t), n_found)
    return labels


def save_labels(path, labels):
    """Write ``t``, ``angles``, ``detected``, ``refused`` and ``side`` (JSON: the side
    settings and counts, ``{}`` without a side) to the .npz ``path`` (checked by the
    caller)."""
    return save_npz(path, t=labels.t, angles=labels.angles, detected=labels.detected,
                    refused=labels.refused, side=np.array(json.dumps(labels.side or {})))
