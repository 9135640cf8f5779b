"""Camera labels: joint angles for training data from a camera or a video of the hand.

- :mod:`export.labels.camera`: frames from OpenCV with time stamps (monotonic host clock for a
  device, the file's frame times for a video);
- :mod:`export.labels.hands`: MediaPipe Hands world landmarks and the pure-numpy
  landmarks -> 15 interior angles (:func:`landmarks_to_angles`);
- :mod:`export.labels.video`: a whole video -> ``t``, ``angles``, ``detected``
  (``trr-export label-video``).

Importing this package needs neither mediapipe nor cv2 (the ``record`` extra); they are
imported when a camera is opened or a hand tracker is made.
"""

from .hands import JOINT_TRIPLETS, landmarks_to_angles

__all__ = ["JOINT_TRIPLETS", "landmarks_to_angles"]
