"""The product's joint order: the 15 finger joint angles every bundle, hand and label uses.

Interior angles in degrees (a straight finger is about 180 deg), thumb first, each finger from
the palm out. One definition, imported everywhere (features and models are agnostic of it; the
bundle stores its own joint names, and a hand refuses a bundle whose order differs).
"""

JOINT_NAMES = (
    "Thumb_CMC", "Thumb_MCP", "Thumb_IP",
    "Index_MCP", "Index_PIP", "Index_DIP",
    "Middle_MCP", "Middle_PIP", "Middle_DIP",
    "Ring_MCP", "Ring_PIP", "Ring_DIP",
    "Pinky_MCP", "Pinky_PIP", "Pinky_DIP",
)
N_JOINTS = len(JOINT_NAMES)
