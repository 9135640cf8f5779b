"""Protocol v1 messages as the host builds them: joint targets, heartbeat, safe pose.

The v1 payload, little-endian::

    byte 0       protocol version (1)
    byte 1       message type: 0x01 joint targets, 0x02 heartbeat, 0x03 go to safe pose
    bytes 2-3    sequence number, uint16, +1 per message, wraps 65535 -> 0
    byte 4       n, the number of joints (0 for heartbeat and safe pose)
    bytes 5..    n x int16 joint targets in centidegrees, in the bundle's joint order
    last 2       CRC-16/CCITT-FALSE of every byte before it, low byte first

It also holds what every encoder shares, v2's included: the checks of a message's type,
sequence number and joints (:func:`checked_joints`), and the conversion of degrees to int16
centidegrees (:func:`degrees_to_centideg`).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .constants import (
    HEADER_SIZE,
    MAX_JOINTS,
    MESSAGE_TYPES,
    MSG_ANSWER,
    MSG_JOINT_TARGETS,
    PROTOCOL_VERSION,
)
from .framing import cobs_encode, crc16_ccitt_false

__all__ = ["build_payload", "encode_frame", "checked_joints", "degrees_to_centideg"]

_INT16_MIN = -32768
_INT16_MAX = 32767


def build_payload(
    msg_type: int, seq: int, joints_centideg: Iterable[int] | np.ndarray | None = None
) -> bytes:
    """Build the raw (un-encoded) payload of a message, CRC included.

    Parameters
    ----------
    msg_type : int
        One of ``MSG_JOINT_TARGETS``, ``MSG_HEARTBEAT``, ``MSG_SAFE_POSE``.
    seq : int
        Sequence number, 0..65535.
    joints_centideg : array-like of int, shape (n,), optional
        Joint targets in centidegrees, each in -32768..32767; required (n >= 0) for joint
        targets, must be empty or None for heartbeat and safe pose.

    Returns
    -------
    payload : bytes, length 7 + 2n
    """
    joints = checked_joints(msg_type, seq, joints_centideg, MESSAGE_TYPES)
    n = int(joints.size)
    body = bytearray(HEADER_SIZE + 2 * n)
    body[0] = PROTOCOL_VERSION
    body[1] = msg_type
    body[2:4] = int(seq).to_bytes(2, "little")
    body[4] = n
    if n:
        body[HEADER_SIZE:] = joints.astype("<i2").tobytes()
    crc = crc16_ccitt_false(body)
    body += crc.to_bytes(2, "little")
    return bytes(body)


def checked_joints(
    msg_type: int,
    seq: int,
    joints_centideg: Iterable[int] | np.ndarray | None,
    types: dict[int, str],
    what: str = "joint targets",
) -> np.ndarray:
    """The checks every encoder shares; returns the joints as an integer array."""
    if msg_type not in types:
        raise ValueError(
            f"unknown message type {msg_type!r}; allowed: "
            + ", ".join(f"0x{t:02x} ({name})" for t, name in types.items())
        )
    if not isinstance(seq, (int, np.integer)) or not 0 <= int(seq) <= 0xFFFF:
        raise ValueError(f"sequence number {seq!r} is not a uint16 (0..65535)")
    if joints_centideg is None:
        joints = np.zeros(0, dtype=np.int64)
    else:
        joints = np.asarray(joints_centideg)
        if joints.ndim != 1:
            raise ValueError(f"{what} must have shape (n,), got shape {joints.shape}")
        if joints.size and not np.issubdtype(joints.dtype, np.integer):
            raise ValueError(
                f"{what} must be integer centidegrees, got dtype {joints.dtype}; "
                "convert with degrees_to_centideg()"
            )
    n = int(joints.size)
    if msg_type not in (MSG_JOINT_TARGETS, MSG_ANSWER) and n:
        raise ValueError(
            f"a {types[msg_type]} message carries no joints, got {n} joint values"
        )
    if n > MAX_JOINTS:
        raise ValueError(f"{n} joints do not fit one frame (at most {MAX_JOINTS})")
    if n:
        lo, hi = int(joints.min()), int(joints.max())
        if lo < _INT16_MIN or hi > _INT16_MAX:
            raise ValueError(
                f"{what} {lo}..{hi} centidegrees leave the int16 range "
                f"{_INT16_MIN}..{_INT16_MAX}; saturate with degrees_to_centideg()"
            )
    return joints


def encode_frame(
    msg_type: int, seq: int, joints_centideg: Iterable[int] | np.ndarray | None = None
) -> bytes:
    """Encode one message as it goes on the wire: COBS(payload) followed by 0x00.

    Parameters are those of :func:`build_payload`.

    Returns
    -------
    frame : bytes
        COBS-encoded payload and its 0x00 delimiter.
    """
    return cobs_encode(build_payload(msg_type, seq, joints_centideg)) + b"\x00"


def degrees_to_centideg(angles_deg: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Convert angles in degrees to int16 centidegrees, rounding and saturating.

    Parameters
    ----------
    angles_deg : ndarray, shape (n,)
        Angles in degrees; values beyond +-327.67 deg saturate to the int16 range.
    out : ndarray of int16, shape (n,), optional
        Preallocated output.

    Returns
    -------
    centideg : ndarray of int16, shape (n,)

    Raises
    ------
    ValueError
        If an angle is NaN (it has no meaningful centidegree value).
    """
    a = np.asarray(angles_deg, dtype=np.float64)
    if np.isnan(a).any():
        raise ValueError(f"angles contain NaN at indices {np.flatnonzero(np.isnan(a)).tolist()}")
    if out is None:
        out = np.empty(a.shape, dtype=np.int16)
    elif out.shape != a.shape or out.dtype != np.int16:
        raise ValueError(
            f"out must be int16 with shape {a.shape}, got {out.dtype} with shape {out.shape}"
        )
    scaled = np.clip(np.rint(a * 100.0), _INT16_MIN, _INT16_MAX)
    out[...] = scaled
    return out
