"""What a session shows while it records: the camera window and the live view's snapshot.

Contract
--------
Both only read: :class:`Preview` draws the frame the labelling thread hands it (when a
display exists; cv2 is imported then), :class:`RecordView` builds the live view's
(:mod:`edge.view`) snapshot in the view's own threads from the stores, never waiting for the
EMG loop.
"""

import os
import time

import numpy as np

from edge.synthetic import JOINT_NAMES

from .camera import import_cv2


class Preview:
    """The camera image with the hand status, in a window, when a display exists."""

    def __init__(self, enabled, progress):
        self.on = False
        if not enabled:
            return
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            progress("no display: preview off")
            return
        self.cv2 = import_cv2()
        self.on = True

    def show(self, image, detected):
        if not self.on or image is None:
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
    threads: the newest camera angles (NaN: no hand, drawn as none) and the EMG counters. The
    label store's lock is taken for a copy of one row; the EMG loop is never waited for."""

    def __init__(self, store, lstore, source, teleop=None):
        self.store, self.lstore, self.source, self.teleop = store, lstore, source, teleop
        self._t0 = time.monotonic()
        self._last = (self._t0, 0)
        self._rate = None

    def __call__(self):
        with self.lstore._lock:  # a copy of the newest row, under the labeller's own lock
            n = self.lstore.rows.n
            angles = self.lstore.rows["ang"][n - 1].copy() if n else None
        hand = None if angles is None or not np.isfinite(angles).all() else angles.tolist()
        now = time.monotonic()
        t, k = self._last
        if now - t >= 1.0:
            self._rate, self._last = (n - k) / (now - t), (now, n)
        streaming = self.store.n > 0
        return {"mode": "record", "joints": list(JOINT_NAMES), "hands": {"camera": hand},
                "predictions": int(n), "pred_per_s": self._rate,
                "dropped": int(self.store.packets_lost), "source": self.source,
                "stream": "streaming" if streaming else "no data",
                "safe_pose": self.teleop is not None and hand is None,
                "stale": not streaming or hand is None,
                "frames_with_hand": int(self.lstore.detected), "emg_samples": int(self.store.n),
                "uptime_s": now - self._t0}
