"""What a session shows while it records: the camera window and the live view's snapshot.

Contract
--------
Both only read: :class:`Preview` draws the frame the labelling thread hands it (when a
display exists; cv2 is imported then) and keeps the newest frame with its image landmarks in
one slot (one reference, replaced whole: the labeller does nothing more for the view);
:class:`RecordView` builds the live view's (:mod:`edge.view`) snapshot in the view's own
threads from the stores and that slot, never waiting for the EMG loop, and encodes the
slot's image as JPEG when the view server asks (:meth:`RecordView.image`, at most the
server's ``image_hz`` times a second).

Snapshot fields (``mode: "record"``; ``docs/view.md`` lists them): ``joints``, ``hands``
(``{"camera": [15 angles] or null}``), ``frames`` (labelled), ``frames_with_hand``,
``hand_share``, ``camera_fps``, ``emg_samples``, ``packets_lost``, ``elapsed_s`` and
``left_s`` (the EMG's own time: its samples, the reconnects' filled ones counted, / fs, by
which the session ends; not the wall clock), ``seconds``, ``stage`` (``recording``, or
``labelling the rest of the video`` once the EMG is complete and a video is still being
labelled), ``coverage`` (``share`` per joint, ``total``, ``bins``,
``min_frames``, ``range`` per joint: :mod:`export.labels.coverage`), ``stream``
(``streaming`` / ``no data``), ``stale``, ``safe_pose``, ``source``, ``uptime_s``; the server
adds ``frame`` (the image it serves at ``/frame.jpg``: ``tag``, ``points``, ``size``).
"""

import os
import threading
import time

import numpy as np

from edge.synthetic import JOINT_NAMES

from .camera import import_cv2
from .coverage import Coverage

JPEG_QUALITY = 80
JPEG_MAX_WIDTH = 640  # wider frames are scaled down for the page


class Preview:
    """The camera image with the hand status, in a window, when a display exists."""

    def __init__(self, enabled, progress):
        self.on = False
        self.newest = None  # (number, BGR image, image landmarks (21, 2) or None)
        self._count = 0
        if not enabled:
            return
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            progress("no display: preview off")
            return
        self.cv2 = import_cv2()
        self.on = True

    def show(self, image, detected, points=None):
        if image is None:
            return
        self._count += 1
        self.newest = (self._count, image, points)  # one reference, replaced whole
        if not self.on:
            return
        cv2 = self.cv2
        img = image.copy()
        cv2.putText(img, "hand" if detected else "no hand", (10, 30),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 0) if detected else (0, 0, 255), 2)
        cv2.imshow("trr-export record", img)
        cv2.waitKey(1)

    def close(self):
        if self.on:
            self.cv2.destroyAllWindows()


class RecordView:
    """The live view's snapshot of a session (``record(view=...)``), built in the view's own
    threads: the newest camera angles (NaN: no hand, drawn as none), the hand's share of the
    frames, the EMG counters, the time left (by the EMG's samples), the stage (:attr:`stage`,
    set by the session) and the joints' coverage (see the module docstring). The label
    store's lock is taken for a copy of one row (and of the rows new since the last
    snapshot, for the coverage); the EMG loop is never waited for.

    Parameters
    ----------
    store, lstore : EmgStore, LabelStore
    source : str
        The EMG source's name.
    teleop : optional
        The teleoperated hand, if any.
    seconds : float, optional
        The session's planned length.
    preview : Preview, optional
        Whose :attr:`Preview.newest` frame :meth:`image` encodes.
    """

    def __init__(self, store, lstore, source, teleop=None, seconds=None, preview=None):
        self.store, self.lstore, self.source, self.teleop = store, lstore, source, teleop
        self.seconds, self.preview = seconds, preview
        self.stage = "recording"  # the session sets what comes after the EMG
        self.coverage = Coverage()
        self._t0 = time.monotonic()
        self._last = (self._t0, 0)
        self._rate = None
        self._encoded = None  # (tag, jpeg, meta) of the newest frame encoded
        self._image_lock = threading.Lock()
        self._cv2 = None

    def _newest(self):
        with self.lstore._lock:  # a copy of the newest row, under the labeller's own lock
            n = self.lstore.rows.n
            angles = self.lstore.rows["ang"][n - 1].copy() if n else None
        return n, None if angles is None or not np.isfinite(angles).all() else angles.tolist()

    def trace(self):
        """The newest camera angles (15) or None: what the view's traces keep."""
        return self._newest()[1]

    def __call__(self):
        n, hand = self._newest()
        now = time.monotonic()
        t, k = self._last
        if now - t >= 1.0:
            self._rate, self._last = (n - k) / (now - t), (now, n)
        streaming = self.store.n > 0
        cov = self.coverage.update(self.lstore)
        share = cov.shares()
        detected = int(self.lstore.detected)
        elapsed = self.store.seconds()  # the EMG's own time: the session ends by it
        if self.seconds is not None:
            elapsed = min(elapsed, self.seconds)
        left = None if self.seconds is None else max(0.0, self.seconds - elapsed)
        return {"mode": "record", "joints": list(JOINT_NAMES), "hands": {"camera": hand},
                "frames": int(n), "frames_with_hand": detected,
                "hand_share": detected / n if n else None, "camera_fps": self._rate,
                "emg_samples": int(self.store.n), "packets_lost": int(self.store.packets_lost),
                "elapsed_s": elapsed, "seconds": self.seconds, "left_s": left,
                "stage": self.stage,
                "coverage": {"share": share.tolist(), "total": float(share.mean()),
                             "bins": cov.bins, "min_frames": cov.min_frames,
                             "range": cov.ranges.tolist()},
                "source": self.source,
                "stream": "streaming" if streaming else "no data",
                "safe_pose": self.teleop is not None and hand is None,
                "stale": not streaming or hand is None,
                "uptime_s": now - self._t0}

    def image(self):
        """``(tag, jpeg bytes, {"points", "size"})`` of the newest camera frame, or None.

        Called by the view server in its own threads (at most its ``image_hz`` times a
        second); a frame already encoded is not encoded again. ``points``: the 21 image
        landmarks as ``[x, y]`` fractions of the width and height, or None without a hand;
        ``size``: ``[width, height]`` of the JPEG."""
        newest = None if self.preview is None else self.preview.newest
        if newest is None:
            return None
        tag, img, points = newest
        with self._image_lock:
            if self._encoded is not None and self._encoded[0] == tag:
                return self._encoded
            if self._cv2 is None:
                self._cv2 = import_cv2()
            cv2 = self._cv2
            h, w = img.shape[:2]
            if w > JPEG_MAX_WIDTH:
                img = cv2.resize(img, (JPEG_MAX_WIDTH, round(h * JPEG_MAX_WIDTH / w)),
                                 interpolation=cv2.INTER_AREA)
                h, w = img.shape[:2]
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                return self._encoded
            meta = {"points": None if points is None else np.asarray(points, float).tolist(),
                    "size": [int(w), int(h)]}
            self._encoded = (tag, buf.tobytes(), meta)
            return self._encoded
