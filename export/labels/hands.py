"""Hand landmarks -> the bundle's 15 interior joint angles, and the MediaPipe Hands model.

Contract
--------
:func:`landmarks_to_angles` is pure numpy (no mediapipe, no cv2): landmarks ``(n, 21, 3)``
in MediaPipe's hand-landmark numbering -> angles ``(n, 15)`` in degrees, in
:data:`edge.synthetic.JOINT_NAMES` order (the bundle's joint order).  Each angle is the
*interior* angle at a landmark ``b`` between ``a - b`` and ``c - b``: ``arccos`` of the
normalised dot product, clipped to [-1, 1] first, so a straight finger is 180°, a right-angle
bend 90°, a folded finger small, and every value lies in [0, 180].  The triplets:

- thumb: CMC 0-1-2 (wrist, CMC, MCP), MCP 1-2-3, IP 2-3-4;
- fingers (index 5-8, middle 9-12, ring 13-16, pinky 17-20, MCP landmark ``m``):
  MCP palm-m-(m+1), PIP m-(m+1)-(m+2), DIP (m+1)-(m+2)-(m+3), where *palm* is the palm
  centre, the mean of the wrist (0), thumb CMC (1) and the four finger MCPs (5, 9, 13, 17).

Angles depend only on the hand's shape: a rotation, uniform scaling or translation of the
whole hand leaves them unchanged.  A frame without a hand is a gap: NaN landmarks give NaN
angles (never zeros), and so do degenerate triplets (two coincident points).

:class:`HandTracker` runs MediaPipe Hands as the authors of the paper did (``mediapipe==
0.10.14``, the legacy ``mp.solutions.hands.Hands`` with ``max_num_hands=1``,
``model_complexity=1``, detection and tracking confidence 0.5) and returns its *world*
landmarks (metres, centred on the hand), which do not depend on the camera's distance or
lens; :meth:`HandTracker.landmarks` gives the image landmarks of the same hand beside them
(``multi_hand_landmarks``: x, y normalised to the image's width and height), for drawing.
That release bundles the palm and hand models in its wheel; nothing here downloads.
mediapipe is imported only when a tracker is made; without it the tracker raises a
:class:`~edge.errors.UserError` naming the extra to install.

The armband's side (:class:`HandSide`, docs/labels.md "Which hand"): a tracker given a
``side`` looks for up to two hands and keeps the one of the wanted side; a hand of the other
side is *refused* (the frame counts as one without a hand, and :attr:`HandTracker.counts`
says how many were).  The wanted hand is the armband's (``arm``), or with ``mirror`` the other
one (the camera watches the other hand doing the same movement: the prosthesis case).  The
model's handedness label assumes a mirrored (selfie) image; frames from an ordinary camera or
file are not mirrored, so the real hand is the *opposite* of the label, unless
``camera_mirrored`` says the frames are mirrored.  Joint angles do not depend on the side
(:func:`landmarks_to_angles` gives the same angles for a hand and its mirror image), so the
other hand's angles stand for the armband side's.
"""

import logging
import time
import warnings
from dataclasses import dataclass

import numpy as np

from edge.errors import UserError
from edge.synthetic import JOINT_NAMES

from .camera import _broken, import_cv2

log = logging.getLogger(__name__)

N_LANDMARKS = 21
ARMS = ("right", "left")
REFUSED_SHARE = 0.5  # a file whose hands are more than this share of the wrong side: refused
MESSAGE_EVERY_S = 10.0  # the wrong-side message, at most once per this many seconds
PALM_CENTRE = -1  # stands for the palm centre in JOINT_TRIPLETS
PALM_LANDMARKS = (0, 1, 5, 9, 13, 17)
INSTALL_HINT = "pip install 'trr-edge[record]'"


def _joint_triplets():
    triplets = {"Thumb_CMC": (0, 1, 2), "Thumb_MCP": (1, 2, 3), "Thumb_IP": (2, 3, 4)}
    for finger, m in (("Index", 5), ("Middle", 9), ("Ring", 13), ("Pinky", 17)):
        triplets[f"{finger}_MCP"] = (PALM_CENTRE, m, m + 1)
        triplets[f"{finger}_PIP"] = (m, m + 1, m + 2)
        triplets[f"{finger}_DIP"] = (m + 1, m + 2, m + 3)
    # the one joint order of the project; a KeyError here means JOINT_NAMES changed
    return tuple(triplets[name] for name in JOINT_NAMES)


#: (a, b, c) landmark indices per joint, in JOINT_NAMES order; the angle is at b.
JOINT_TRIPLETS = _joint_triplets()


def interior_angle(a, b, c):
    """Interior angle at ``b`` between ``a - b`` and ``c - b``, degrees, along the last axis.

    NaN where any point is NaN or where ``a`` or ``c`` coincides with ``b``.
    """
    u = np.asarray(a, dtype=float) - b
    v = np.asarray(c, dtype=float) - b
    nu = np.linalg.norm(u, axis=-1)
    nv = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.sum(u * v, axis=-1) / (nu * nv)
    # clip: rounding can push a straight finger's cosine just past -1 (arccos -> NaN)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def landmarks_to_angles(landmarks):
    """The 15 interior joint angles (degrees, JOINT_NAMES order) of hand landmarks.

    Parameters
    ----------
    landmarks : array_like, shape (n, 21, 3) or (21, 3)
        MediaPipe hand landmarks, any unit; NaN for frames without a hand.

    Returns
    -------
    ndarray, shape (n, 15) (or (15,) for one hand), float64, in [0, 180] or NaN.
    """
    pts = np.asarray(landmarks, dtype=float)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    if pts.ndim != 3 or pts.shape[1:] != (N_LANDMARKS, 3):
        raise ValueError(f"landmarks must have shape (n, {N_LANDMARKS}, 3), got {pts.shape}")
    palm = pts[:, list(PALM_LANDMARKS)].mean(axis=1)
    # index -1 (PALM_CENTRE) picks the appended palm centre
    ext = np.concatenate([pts, palm[:, None]], axis=1)
    a, b, c = (np.array(ix) for ix in zip(*JOINT_TRIPLETS, strict=True))
    angles = interior_angle(ext[:, a], ext[:, b], ext[:, c])
    return angles[0] if single else angles


def _import_mediapipe():
    import_cv2()  # mediapipe imports cv2: report a missing or broken cv2 as such
    try:
        import mediapipe as mp  # heavy, optional (the record extra): only for a tracker
    except ModuleNotFoundError as exc:
        if exc.name != "mediapipe":
            raise _broken("mediapipe", exc, fix=f"reinstall the tested set: {INSTALL_HINT}"
                          ) from exc
        raise UserError("the hand model needs mediapipe, which is not installed; install "
                        f"it: {INSTALL_HINT}") from exc
    except ImportError as exc:
        raise _broken("mediapipe", exc, fix=f"reinstall the tested set: {INSTALL_HINT}"
                      ) from exc
    # mediapipe 0.10.14 calls an API that protobuf 4.25 deprecates, once per frame: harmless
    warnings.filterwarnings("ignore", message="SymbolDatabase.GetPrototype",
                            category=UserWarning)
    if not hasattr(mp, "solutions"):
        # newer releases dropped the legacy API (and fetch their models at run time)
        raise UserError(f"mediapipe {getattr(mp, '__version__', '?')} has no legacy "
                        "mp.solutions.hands; install the pinned release: "
                        f"{INSTALL_HINT}")
    return mp


def other(hand):
    """``"left"`` for ``"right"`` and the reverse."""
    return "left" if hand == "right" else "right"


@dataclass(frozen=True)
class HandSide:
    """Which hand the camera must see (see the module docstring).

    arm : ``"right"`` or ``"left"``, the armband's arm (``--arm``).
    mirror : the camera watches the other hand, whose angles stand for the armband side's
        (``--mirror``).
    camera_mirrored : the frames are mirror images (a selfie view saved mirrored), so the
        model's handedness label is the real hand (``--camera-mirrored``).
    """

    arm: str = "right"
    mirror: bool = False
    camera_mirrored: bool = False

    def __post_init__(self):
        if self.arm not in ARMS:
            raise UserError(f"--arm {self.arm!r}: give the armband's arm, right or left")

    @property
    def wanted(self):
        """The real hand the camera must see: the armband's, or with ``mirror`` the other."""
        return other(self.arm) if self.mirror else self.arm

    def real_hand(self, label):
        """The real hand (``"right"``/``"left"``) behind the model's handedness ``label``."""
        hand = str(label).strip().lower()
        if hand not in ARMS:
            return None
        return hand if self.camera_mirrored else other(hand)

    def accepts(self, label):
        return self.real_hand(label) == self.wanted

    def refusal(self, seen):
        """The one-line message for a hand ``seen`` (real side) that is not the wanted one."""
        if self.mirror:
            return (f"the camera sees a {seen} hand but with --mirror it must watch the "
                    f"{self.wanted} hand (the armband is on the {self.arm} arm): use --arm "
                    f"{other(self.arm)}, or leave out --mirror if the camera watches the "
                    "armband's hand")
        return (f"the camera sees a {seen} hand but the armband is on the {self.arm} arm: use "
                f"--arm {seen}, or --mirror if the camera watches the other hand")

    def as_dict(self):
        return {"arm": self.arm, "mirror": self.mirror, "camera_mirrored": self.camera_mirrored,
                "camera_hand": self.wanted}


class HandTracker:
    """MediaPipe Hands on RGB frames -> world landmarks of one hand, or None.

    Use as a context manager (or call :meth:`close`): the model holds a graph and threads.

    Parameters
    ----------
    static_image_mode : bool
        True: detect the hand in every frame independently (unrelated images).  False (for
        video): detect once, then track it from frame to frame until tracking is lost.
    min_detection_confidence, min_tracking_confidence : float
        The model's thresholds (0.5, as the paper's authors used them).
    side : HandSide, optional
        Keep only a hand of this side (the model looks for two); None: the one hand the model
        finds, of either side (``max_num_hands=1``, as the paper's authors ran it).
    warn : callable, optional
        ``warn(line)`` gets the wrong-side message, at most once per :data:`MESSAGE_EVERY_S`;
        default: a warning in the log.

    ``counts``: frames ``accepted`` (a hand of the wanted side), ``refused`` (hands, none of
    that side; ``refused_sides`` counts the real sides seen) and ``none`` (no hand).
    """

    def __init__(self, static_image_mode=False, min_detection_confidence=0.5,
                 min_tracking_confidence=0.5, side=None, warn=None):
        mp = _import_mediapipe()
        self.side = side
        self.counts = {"accepted": 0, "refused": 0, "none": 0}
        self.refused_sides = {"left": 0, "right": 0}
        self.last_refusal = None  # the message for the last refused frame
        self._warn = warn or log.warning
        self._warned_at = -float("inf")
        self._hands = mp.solutions.hands.Hands(
            static_image_mode=static_image_mode, max_num_hands=1 if side is None else 2,
            model_complexity=1, min_detection_confidence=min_detection_confidence,
            min_tracking_confidence=min_tracking_confidence)

    def world_landmarks(self, rgb):
        """World landmarks ``(21, 3)`` in metres of the hand in an RGB uint8 image, or None."""
        return self.landmarks(rgb)[0]

    def landmarks(self, rgb):
        """``(world, image)`` landmarks of the hand in an RGB uint8 image, or ``(None, None)``.

        Returns
        -------
        world : ndarray, shape (21, 3), metres, centred on the hand; or None
        image : ndarray, shape (21, 2), x and y as fractions of the image's width and
            height (0..1 inside the image; a landmark the model places outside lies
            beyond); or None
        """
        if self._hands is None:
            raise RuntimeError("HandTracker is closed")
        result = self._hands.process(np.ascontiguousarray(rgb))
        hands = result.multi_hand_world_landmarks
        if not hands:
            self.counts["none"] += 1
            return None, None
        i = self._pick(result.multi_handedness or [], len(hands))
        if i is None:
            self.counts["refused"] += 1
            return None, None
        self.counts["accepted"] += 1
        world = np.array([(p.x, p.y, p.z) for p in hands[i].landmark], dtype=float)
        flat = result.multi_hand_landmarks
        image = (np.array([(p.x, p.y) for p in flat[i].landmark], dtype=float) if flat
                 else None)
        return world, image

    def _pick(self, handedness, n):
        """The index of the hand to keep, None when every hand is of the wrong side."""
        if self.side is None:
            return 0
        labels = [h.classification[0].label if h.classification else "" for h in handedness]
        labels += [""] * (n - len(labels))
        for i, label in enumerate(labels):
            if self.side.accepts(label):
                return i
        seen = next((s for s in map(self.side.real_hand, labels) if s is not None), None)
        if seen is not None:
            self.refused_sides[seen] += 1
            self.last_refusal = self.side.refusal(seen)
            now = time.monotonic()
            if now - self._warned_at >= MESSAGE_EVERY_S:
                self._warned_at = now
                self._warn(self.last_refusal)
        return None

    def refused_doc(self):
        """The counts for a labels file's or session's metadata."""
        return {**self.counts, "refused_sides": dict(self.refused_sides)}

    def close(self):
        if self._hands is not None:
            self._hands.close()
            self._hands = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
