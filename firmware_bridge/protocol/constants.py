"""The wire constants of the hand protocol, v1 and v2: versions, message types, the answer's
results and hand states, header sizes, and the size limits of a frame.

A leaf: it imports nothing of the package. Every other part of :mod:`firmware_bridge.protocol`
and the reference firmware (``firmware/trr_proto.h``) use these numbers.
"""

from __future__ import annotations

__all__ = [
    "PROTOCOL_VERSION",
    "MSG_JOINT_TARGETS",
    "MSG_HEARTBEAT",
    "MSG_SAFE_POSE",
    "MESSAGE_TYPES",
    "HEADER_SIZE",
    "CRC_SIZE",
    "MIN_PAYLOAD_SIZE",
    "MAX_JOINTS",
    "PROTOCOL_V2",
    "MSG_HELLO",
    "MSG_RESYNC",
    "MSG_ANSWER",
    "MESSAGE_TYPES_V2",
    "HEADER_SIZE_V2",
    "ANSWER_HEADER_SIZE",
    "RESULT_ACCEPTED",
    "RESULT_STALE",
    "RESULT_REJECTED",
    "RESULT_NAMES",
    "STATE_SAFE_POSE",
    "STATE_TRACKING",
    "STATE_FAILSAFE",
    "STATE_FAULT",
    "STATE_NAMES",
    "max_payload_size",
    "max_frame_size",
]

PROTOCOL_VERSION = 1
MSG_JOINT_TARGETS = 0x01
MSG_HEARTBEAT = 0x02
MSG_SAFE_POSE = 0x03
MESSAGE_TYPES = {
    MSG_JOINT_TARGETS: "joint_targets",
    MSG_HEARTBEAT: "heartbeat",
    MSG_SAFE_POSE: "safe_pose",
}

HEADER_SIZE = 5  # version, type, seq (2), n
CRC_SIZE = 2
MIN_PAYLOAD_SIZE = HEADER_SIZE + CRC_SIZE
MAX_JOINTS = 255  # n is one byte

# Protocol v2: the host's clock in every message, two more types, and the hand's answers.
PROTOCOL_V2 = 2
MSG_HELLO = 0x04  # v2 only: probe at open and clock keep-alive; no effect on the pose
MSG_RESYNC = 0x05  # v2 only: the hand takes this message's clock as its new baseline
MSG_ANSWER = 0x81  # v2, hand to host
MESSAGE_TYPES_V2 = {**MESSAGE_TYPES, MSG_HELLO: "hello", MSG_RESYNC: "resync"}
HEADER_SIZE_V2 = 9  # version, type, seq (2), host clock (4), n
ANSWER_HEADER_SIZE = 7  # version, type, seq (2), result, state, n
RESULT_ACCEPTED = 0
RESULT_STALE = 1
RESULT_REJECTED = 2
RESULT_NAMES = {RESULT_ACCEPTED: "accepted", RESULT_STALE: "stale", RESULT_REJECTED: "rejected"}
STATE_SAFE_POSE = 0
STATE_TRACKING = 1
STATE_FAILSAFE = 2
STATE_FAULT = 3
STATE_NAMES = {
    STATE_SAFE_POSE: "safe_pose",
    STATE_TRACKING: "tracking",
    STATE_FAILSAFE: "failsafe",
    STATE_FAULT: "fault",
}


def max_payload_size(max_joints: int = MAX_JOINTS, version: int = PROTOCOL_VERSION) -> int:
    """Largest payload, in bytes, of a frame carrying at most ``max_joints`` joints."""
    header = HEADER_SIZE_V2 if version == PROTOCOL_V2 else HEADER_SIZE
    return header + 2 * max_joints + CRC_SIZE


def max_frame_size(max_joints: int = MAX_JOINTS, version: int = PROTOCOL_VERSION) -> int:
    """Largest COBS-encoded frame, without its 0x00 delimiter, for ``max_joints`` joints.

    COBS adds one code byte per started run of 254 bytes.
    """
    payload = max_payload_size(max_joints, version)
    return payload + 1 + payload // 254
