"""The product's joint order: the 15 finger joint angles every bundle, hand and label uses;
the emg2pose dataset's 20; and the angle conventions with their physical ranges.

Interior angles in degrees (a straight finger is about 180 deg), thumb first, each finger from
the palm out. One definition, imported everywhere (features and models are agnostic of it; the
bundle stores its own joint names, and a hand refuses a bundle whose order differs).
"""

import numpy as np

JOINT_NAMES = (
    "Thumb_CMC", "Thumb_MCP", "Thumb_IP",
    "Index_MCP", "Index_PIP", "Index_DIP",
    "Middle_MCP", "Middle_PIP", "Middle_DIP",
    "Ring_MCP", "Ring_PIP", "Ring_DIP",
    "Pinky_MCP", "Pinky_PIP", "Pinky_DIP",
)
N_JOINTS = len(JOINT_NAMES)

#: emg2pose's 20 joints (flexion/extension ``_FE`` and abduction ``_AA``; 0 = neutral).
EMG2POSE_JOINT_NAMES = (
    "THUMB_CMC_FE", "THUMB_CMC_AA", "THUMB_MCP_FE", "THUMB_IP_FE",
    *(f"{finger}_{joint}" for finger in ("INDEX", "MIDDLE", "RING", "PINKY")
      for joint in ("MCP_AA", "MCP_FE", "PIP_FE", "DIP_FE")),
)

#: Angle conventions a bundle can declare (``joints.convention``) and the physical range of
#: every joint in it, degrees: an interior angle lies in 0..180 (180 = straight), so a joint
#: limit of the training range +- 5 deg is clamped into it.  emg2pose's joint angles are
#: signed deviations from a neutral pose with no common physical range: no clamp.
CONVENTIONS = {"interior": (0.0, 180.0), "emg2pose": None}


def convention_of(names):
    """The convention of a joint set by its names (EMG-FK: interior, emg2pose), or None."""
    names = tuple(names)
    if names == JOINT_NAMES:
        return "interior"
    if names == EMG2POSE_JOINT_NAMES:
        return "emg2pose"
    return None


def physical_limits(lower, upper, convention):
    """``(lower, upper)`` clamped into the convention's physical range (unchanged without
    one).

    Parameters
    ----------
    lower, upper : ndarray, shape (n_joints,)
        Degrees.
    convention : str or None
        A key of :data:`CONVENTIONS`.

    Returns
    -------
    lower, upper : ndarray, shape (n_joints,)
        New arrays.
    """
    span = CONVENTIONS.get(convention) if convention else None
    lower, upper = np.array(lower, float), np.array(upper, float)
    if span is None:
        return lower, upper
    return np.clip(lower, *span), np.clip(upper, *span)
