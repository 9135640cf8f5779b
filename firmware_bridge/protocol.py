"""Hand wire protocol ("framed serial") v1 and v2: COBS framing, CRC-16/CCITT-FALSE, encode/decode.

A message is a payload encoded with COBS (Consistent Overhead Byte Stuffing) and followed by a
single ``0x00`` delimiter. The v1 payload, little-endian, is::

    byte 0       protocol version (1)
    byte 1       message type: 0x01 joint targets, 0x02 heartbeat, 0x03 go to safe pose
    bytes 2-3    sequence number, uint16, +1 per message, wraps 65535 -> 0
    byte 4       n, the number of joints (0 for heartbeat and safe pose)
    bytes 5..    n x int16 joint targets in centidegrees, in the bundle's joint order
    last 2       CRC-16/CCITT-FALSE of every byte before it, low byte first

A v2 payload (version byte 2) puts the host's millisecond clock (uint32, bytes 4-7) before n,
and adds two message types without joints: 0x04 hello (probe and clock) and 0x05 resync. The
hand answers every v2 message with an answer payload (type 0x81)::

    byte 0 version (2), byte 1 type 0x81, bytes 2-3 the sequence number answered,
    byte 4 result (0 accepted, 1 refused as stale, 2 rejected), byte 5 the hand's state
    (0 safe pose, 1 tracking, 2 failsafe tripped, 3 fault), byte 6 n present joints (0 when
    unknown), then n x int16 present angles in centidegrees, then the CRC.

The decoder checks, in this order: COBS, minimum length, CRC, version, type, length. The
reference firmware (``firmware/trr_proto.c``) checks in the same order, so both report the same
error for the same bytes. ``docs/protocol.md`` carries test vectors made with this module and
the rules of v2 (the window of unanswered frames, the firmware's refusal of stale frames).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_V2",
    "MSG_HELLO",
    "MSG_RESYNC",
    "MSG_ANSWER",
    "MESSAGE_TYPES_V2",
    "RESULT_ACCEPTED",
    "RESULT_STALE",
    "RESULT_REJECTED",
    "RESULT_NAMES",
    "STATE_SAFE_POSE",
    "STATE_TRACKING",
    "STATE_FAILSAFE",
    "STATE_FAULT",
    "STATE_NAMES",
    "HEADER_SIZE_V2",
    "ANSWER_HEADER_SIZE",
    "Answer",
    "host_clock_ms",
    "build_payload_v2",
    "encode_frame_v2",
    "build_answer",
    "encode_answer",
    "decode_answer",
    "AnswerReader",
    "MSG_JOINT_TARGETS",
    "MSG_HEARTBEAT",
    "MSG_SAFE_POSE",
    "MESSAGE_TYPES",
    "HEADER_SIZE",
    "CRC_SIZE",
    "MIN_PAYLOAD_SIZE",
    "MAX_JOINTS",
    "max_payload_size",
    "max_frame_size",
    "FrameError",
    "CobsError",
    "FrameTooShortError",
    "VersionError",
    "UnknownTypeError",
    "LengthError",
    "CrcError",
    "FrameOverflowError",
    "Message",
    "crc16_ccitt_false",
    "cobs_encode",
    "cobs_decode",
    "build_payload",
    "encode_frame",
    "decode_payload",
    "decode_frame",
    "next_seq",
    "degrees_to_centideg",
    "FrameReader",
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

_INT16_MIN = -32768
_INT16_MAX = 32767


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


# --------------------------------------------------------------------------- errors


class FrameError(ValueError):
    """A received frame is not a valid protocol message."""

    kind = "frame"


class CobsError(FrameError):
    """The bytes between two delimiters are not valid COBS."""

    kind = "cobs"


class FrameTooShortError(FrameError):
    """The decoded payload is shorter than header + CRC (7 bytes)."""

    kind = "short"


class VersionError(FrameError):
    """The payload's protocol version is not one the receiver accepts."""

    kind = "version"


class UnknownTypeError(FrameError):
    """The payload's message type is not one of its version's types."""

    kind = "type"


class LengthError(FrameError):
    """The payload's size does not match its joint count n (or n != 0 where it must be)."""

    kind = "length"


class CrcError(FrameError):
    """The CRC in the payload does not match the CRC of the bytes before it."""

    kind = "crc"


class FrameOverflowError(FrameError):
    """More bytes arrived without a delimiter than the largest allowed frame (stream reader)."""

    kind = "overflow"


# --------------------------------------------------------------------------- message


@dataclass(frozen=True)
class Message:
    """One decoded protocol message.

    Attributes
    ----------
    msg_type : int
        0x01 joint targets, 0x02 heartbeat or 0x03 safe pose; in v2 also 0x04 hello and
        0x05 resync.
    seq : int
        Sequence number, 0..65535.
    joints_centideg : tuple of int, length n
        Joint targets in centidegrees (empty for every type but joint targets).
    version : int
        Protocol version, 1 or 2.
    host_ms : int or None
        The host's millisecond clock (uint32) when it sent the message; None in v1.
    """

    msg_type: int
    seq: int
    joints_centideg: tuple[int, ...] = ()
    version: int = PROTOCOL_VERSION
    host_ms: int | None = None

    @property
    def type_name(self) -> str:
        """Readable name of the message type, e.g. ``"heartbeat"``."""
        return MESSAGE_TYPES_V2.get(self.msg_type, f"0x{self.msg_type:02x}")

    @property
    def joints_deg(self) -> np.ndarray:
        """Joint targets in degrees, ndarray of float64, shape (n,)."""
        return np.asarray(self.joints_centideg, dtype=np.float64) / 100.0


# --------------------------------------------------------------------------- CRC


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0.

    Parameters
    ----------
    data : bytes-like
        Bytes to checksum.
    crc : int
        Running CRC to continue from (the initial value 0xFFFF by default).

    Returns
    -------
    crc : int
        16-bit CRC. ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    table = _CRC_TABLE
    for byte in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ byte) & 0xFF]
    return crc


# --------------------------------------------------------------------------- COBS


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data``; the result contains no 0x00 and no trailing delimiter.

    A run of 254 non-zero bytes is closed with code 0xFF; a new block is only started when
    more data follows (the canonical form: 254 non-zero bytes encode to 255 bytes).
    """
    src = bytes(data)
    out = bytearray()
    code_idx = 0
    out.append(0)  # placeholder for the first code byte
    code = 1
    n = len(src)
    for i, byte in enumerate(src):
        if byte == 0:
            out[code_idx] = code
            code_idx = len(out)
            out.append(0)
            code = 1
            continue
        out.append(byte)
        code += 1
        if code == 0xFF:
            out[code_idx] = code
            code = 1
            if i + 1 < n:
                code_idx = len(out)
                out.append(0)
            else:
                return bytes(out)
    out[code_idx] = code
    return bytes(out)


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS block sequence (without the 0x00 delimiter).

    Raises
    ------
    CobsError
        If ``data`` is empty, contains a 0x00 byte, or a code byte points past the end.
    """
    src = bytes(data)
    if not src:
        raise CobsError("empty COBS frame")
    out = bytearray()
    i = 0
    n = len(src)
    while i < n:
        code = src[i]
        if code == 0:
            raise CobsError(f"COBS frame contains a 0x00 byte at offset {i}")
        end = i + code
        if end > n:
            raise CobsError(
                f"COBS code 0x{code:02x} at offset {i} needs {code - 1} bytes, "
                f"only {n - i - 1} left"
            )
        block = src[i + 1 : end]
        if 0 in block:
            raise CobsError(f"COBS frame contains a 0x00 byte at offset {i + 1 + block.index(0)}")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------- frames


def next_seq(seq: int) -> int:
    """The sequence number after ``seq`` (uint16, 65535 wraps to 0)."""
    return (seq + 1) & 0xFFFF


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
    joints = _checked_joints(msg_type, seq, joints_centideg, MESSAGE_TYPES)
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


def _checked_joints(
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


def decode_payload(
    payload: bytes | bytearray | memoryview, versions: tuple[int, ...] = (PROTOCOL_VERSION,)
) -> Message:
    """Check and decode a raw (already COBS-decoded) host-to-hand payload.

    Parameters
    ----------
    payload : bytes-like
    versions : tuple of int
        Protocol versions to accept: ``(1,)`` (a v1 hand, the default) or ``(1, 2)``.

    Raises
    ------
    FrameTooShortError, CrcError, VersionError, UnknownTypeError, LengthError
        Checked in this order.
    """
    data = bytes(payload)
    if len(data) < MIN_PAYLOAD_SIZE:
        raise FrameTooShortError(
            f"payload of {len(data)} bytes is shorter than the minimum {MIN_PAYLOAD_SIZE} "
            "(header 5 + CRC 2)"
        )
    received = int.from_bytes(data[-CRC_SIZE:], "little")
    computed = crc16_ccitt_false(data[:-CRC_SIZE])
    if received != computed:
        raise CrcError(f"CRC mismatch: frame says 0x{received:04x}, bytes give 0x{computed:04x}")
    version = data[0]
    if version not in versions:
        raise VersionError(
            f"protocol version {version} is not supported (only "
            + " and ".join(map(str, versions))
            + ")"
        )
    types = MESSAGE_TYPES_V2 if version == PROTOCOL_V2 else MESSAGE_TYPES
    msg_type = data[1]
    if msg_type not in types:
        raise UnknownTypeError(
            f"unknown message type 0x{msg_type:02x} in version {version}; known: "
            + ", ".join(f"0x{t:02x} ({name})" for t, name in types.items())
        )
    seq = int.from_bytes(data[2:4], "little")
    header = HEADER_SIZE_V2 if version == PROTOCOL_V2 else HEADER_SIZE
    if len(data) < header + CRC_SIZE:
        raise LengthError(
            f"payload of {len(data)} bytes is shorter than a version {version} header and CRC "
            f"({header + CRC_SIZE} bytes)"
        )
    n = data[header - 1]
    expected = header + 2 * n + CRC_SIZE
    if len(data) != expected:
        raise LengthError(
            f"payload of {len(data)} bytes does not match n={n} joints ({expected} bytes expected)"
        )
    if msg_type != MSG_JOINT_TARGETS and n != 0:
        raise LengthError(f"a {types[msg_type]} message must have n=0, got n={n}")
    joints = tuple(int(v) for v in np.frombuffer(data, dtype="<i2", count=n, offset=header))
    host_ms = int.from_bytes(data[4:8], "little") if version == PROTOCOL_V2 else None
    return Message(
        msg_type=msg_type, seq=seq, joints_centideg=joints, version=version, host_ms=host_ms
    )


def decode_frame(
    frame: bytes | bytearray | memoryview, versions: tuple[int, ...] = (PROTOCOL_VERSION,)
) -> Message:
    """Decode one COBS-encoded frame, with or without its trailing 0x00 delimiter.

    ``versions`` are those of :func:`decode_payload`.

    Raises
    ------
    CobsError
        Bad COBS (including a 0x00 inside the frame).
    FrameTooShortError, CrcError, VersionError, UnknownTypeError, LengthError
        See :func:`decode_payload`.
    """
    return decode_payload(_unframe(frame), versions)


def _unframe(frame: bytes | bytearray | memoryview) -> bytes:
    data = bytes(frame)
    if data.endswith(b"\x00"):
        data = data[:-1]
    return cobs_decode(data)


# --------------------------------------------------------------------------- v2


def host_clock_ms(now_s: float | None = None) -> int:
    """The host clock a v2 message carries: ``time.monotonic()`` in ms, modulo 2**32."""
    if now_s is None:
        now_s = time.monotonic()
    return int(now_s * 1000.0) & 0xFFFFFFFF


def build_payload_v2(
    msg_type: int,
    seq: int,
    host_ms: int,
    joints_centideg: Iterable[int] | np.ndarray | None = None,
) -> bytes:
    """Build the raw payload of a v2 host-to-hand message, CRC included.

    Parameters
    ----------
    msg_type : int
        One of ``MSG_JOINT_TARGETS``, ``MSG_HEARTBEAT``, ``MSG_SAFE_POSE``, ``MSG_HELLO``,
        ``MSG_RESYNC``.
    seq : int
        Sequence number, 0..65535.
    host_ms : int
        The host's millisecond clock, 0..2**32-1 (see :func:`host_clock_ms`).
    joints_centideg : array-like of int, shape (n,), optional
        Joint targets (joint targets only), as for :func:`build_payload`.

    Returns
    -------
    payload : bytes, length 11 + 2n
    """
    joints = _checked_joints(msg_type, seq, joints_centideg, MESSAGE_TYPES_V2)
    if not isinstance(host_ms, (int, np.integer)) or not 0 <= int(host_ms) <= 0xFFFFFFFF:
        raise ValueError(f"host clock {host_ms!r} is not a uint32 number of milliseconds")
    n = int(joints.size)
    body = bytearray(HEADER_SIZE_V2 + 2 * n)
    body[0] = PROTOCOL_V2
    body[1] = msg_type
    body[2:4] = int(seq).to_bytes(2, "little")
    body[4:8] = int(host_ms).to_bytes(4, "little")
    body[8] = n
    if n:
        body[HEADER_SIZE_V2:] = joints.astype("<i2").tobytes()
    body += crc16_ccitt_false(body).to_bytes(2, "little")
    return bytes(body)


def encode_frame_v2(
    msg_type: int,
    seq: int,
    host_ms: int,
    joints_centideg: Iterable[int] | np.ndarray | None = None,
) -> bytes:
    """Encode one v2 host-to-hand message as it goes on the wire (COBS + 0x00).

    Parameters are those of :func:`build_payload_v2`.
    """
    return cobs_encode(build_payload_v2(msg_type, seq, host_ms, joints_centideg)) + b"\x00"


@dataclass(frozen=True)
class Answer:
    """The hand's answer to one v2 message (hand to host).

    Attributes
    ----------
    seq : int
        Sequence number of the message answered.
    result : int
        What the hand did with it: 0 accepted, 1 refused as stale, 2 rejected (e.g. a joint
        count it does not drive).
    state : int
        The hand's state after it: 0 safe pose, 1 tracking, 2 failsafe tripped, 3 fault.
    present_centideg : tuple of int, length n
        The hand's present joint angles in centidegrees, bundle joint order (empty when the
        hand does not know them).
    """

    seq: int
    result: int
    state: int
    present_centideg: tuple[int, ...] = ()

    @property
    def result_name(self) -> str:
        """``"accepted"``, ``"stale"``, ``"rejected"`` (or ``"result N"``)."""
        return RESULT_NAMES.get(self.result, f"result {self.result}")

    @property
    def state_name(self) -> str:
        """``"safe_pose"``, ``"tracking"``, ``"failsafe"``, ``"fault"`` (or ``"state N"``)."""
        return STATE_NAMES.get(self.state, f"state {self.state}")

    @property
    def present_deg(self) -> list[float] | None:
        """The present angles in degrees, or None when the hand sent none."""
        if not self.present_centideg:
            return None
        return [v / 100.0 for v in self.present_centideg]


def build_answer(
    seq: int,
    result: int,
    state: int,
    present_centideg: Iterable[int] | np.ndarray | None = None,
) -> bytes:
    """Build the raw payload of a hand's answer, CRC included (length 9 + 2n)."""
    present = _checked_joints(
        MSG_ANSWER, seq, present_centideg, {MSG_ANSWER: "answer"}, "present angles"
    )
    for name, value in (("result", result), ("state", state)):
        if not isinstance(value, (int, np.integer)) or not 0 <= int(value) <= 0xFF:
            raise ValueError(f"answer {name} {value!r} is not a byte (0..255)")
    n = int(present.size)
    body = bytearray(ANSWER_HEADER_SIZE + 2 * n)
    body[0] = PROTOCOL_V2
    body[1] = MSG_ANSWER
    body[2:4] = int(seq).to_bytes(2, "little")
    body[4] = int(result)
    body[5] = int(state)
    body[6] = n
    if n:
        body[ANSWER_HEADER_SIZE:] = present.astype("<i2").tobytes()
    body += crc16_ccitt_false(body).to_bytes(2, "little")
    return bytes(body)


def encode_answer(
    seq: int,
    result: int,
    state: int,
    present_centideg: Iterable[int] | np.ndarray | None = None,
) -> bytes:
    """Encode one answer as the hand sends it (COBS + 0x00); see :func:`build_answer`."""
    return cobs_encode(build_answer(seq, result, state, present_centideg)) + b"\x00"


def decode_answer(payload: bytes | bytearray | memoryview) -> Answer:
    """Check and decode a raw (already COBS-decoded) answer payload.

    Raises
    ------
    FrameTooShortError, CrcError, VersionError, UnknownTypeError, LengthError
        Checked in this order (the version must be 2, the type 0x81).
    """
    data = bytes(payload)
    if len(data) < MIN_PAYLOAD_SIZE:
        raise FrameTooShortError(
            f"payload of {len(data)} bytes is shorter than the minimum {MIN_PAYLOAD_SIZE}"
        )
    received = int.from_bytes(data[-CRC_SIZE:], "little")
    computed = crc16_ccitt_false(data[:-CRC_SIZE])
    if received != computed:
        raise CrcError(f"CRC mismatch: frame says 0x{received:04x}, bytes give 0x{computed:04x}")
    if data[0] != PROTOCOL_V2:
        raise VersionError(f"an answer must be protocol version 2, got {data[0]}")
    if data[1] != MSG_ANSWER:
        raise UnknownTypeError(f"message type 0x{data[1]:02x} is not an answer (0x81)")
    if len(data) < ANSWER_HEADER_SIZE + CRC_SIZE:
        raise LengthError(f"answer of {len(data)} bytes is shorter than its header and CRC (9)")
    n = data[6]
    expected = ANSWER_HEADER_SIZE + 2 * n + CRC_SIZE
    if len(data) != expected:
        raise LengthError(
            f"answer of {len(data)} bytes does not match n={n} joints ({expected} expected)"
        )
    present = tuple(
        int(v) for v in np.frombuffer(data, dtype="<i2", count=n, offset=ANSWER_HEADER_SIZE)
    )
    return Answer(
        seq=int.from_bytes(data[2:4], "little"),
        result=data[4],
        state=data[5],
        present_centideg=present,
    )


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


# --------------------------------------------------------------------------- stream reader


class FrameReader:
    """Incremental decoder: feed byte chunks of any size, get the messages they complete.

    Frames end at 0x00. An empty frame (two delimiters in a row) is ignored, so a sender may
    send a lone 0x00 to flush a half-received frame. A bad frame is counted and skipped; the
    reader resynchronises at the next 0x00. Bytes beyond ``max_frame_size`` without a delimiter
    are dropped and the frame counted as an overflow when its delimiter arrives.

    Parameters
    ----------
    max_joints : int
        Largest joint count to accept; sets the overflow limit (255, the protocol maximum, by
        default).
    versions : tuple of int
        Protocol versions to accept: ``(1,)`` as a v1 hand (the default), ``(1, 2)`` as a v2
        hand; the overflow limit is that of the largest version.

    Attributes
    ----------
    frames_ok : int
        Messages decoded.
    bad_frames : int
        Frames rejected, all kinds together.
    errors : dict of str to int
        Rejected frames per kind: ``cobs``, ``short``, ``crc``, ``version``, ``type``,
        ``length``, ``overflow``.
    seq_gaps : int
        Messages whose sequence number was not the previous one + 1 (mod 65536).
    last_error : FrameError or None
        The most recent rejection.
    """

    def __init__(
        self, max_joints: int = MAX_JOINTS, versions: tuple[int, ...] = (PROTOCOL_VERSION,)
    ) -> None:
        if not 0 <= max_joints <= MAX_JOINTS:
            raise ValueError(f"max_joints={max_joints!r} must be in 0..{MAX_JOINTS}")
        versions = tuple(versions)
        if not versions or not set(versions) <= {PROTOCOL_VERSION, PROTOCOL_V2}:
            raise ValueError(f"versions={versions!r} must name protocol versions 1 and/or 2")
        self.versions = versions
        self.max_frame_size = max(max_frame_size(max_joints, v) for v in versions)
        self._buf = bytearray()
        self._overflow = False
        self._last_seq: int | None = None
        self.frames_ok = 0
        self.bad_frames = 0
        self.seq_gaps = 0
        self.errors: dict[str, int] = {}
        self.last_error: FrameError | None = None

    def reset(self) -> None:
        """Drop any partial frame (e.g. after reopening a port); counters are kept."""
        self._buf.clear()
        self._overflow = False
        self._last_seq = None

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Any]:
        """Consume ``chunk`` and return the messages it completed, oldest first."""
        return [e for e in self.feed_events(chunk) if not isinstance(e, FrameError)]

    def feed_events(self, chunk: bytes | bytearray | memoryview) -> list[Any]:
        """Like :meth:`feed`, but also return each rejected frame's error, in stream order."""
        data = bytes(chunk)
        events: list[Any] = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return events
            self._append(data[start:end])
            event = self._finish_frame()
            if event is not None:
                events.append(event)
            start = end + 1

    def _append(self, part: bytes) -> None:
        if self._overflow or not part:
            return
        room = self.max_frame_size - len(self._buf)
        if len(part) > room:
            self._overflow = True
            self._buf.clear()
            return
        self._buf += part

    def _decode(self, raw: bytes) -> Any:
        return decode_frame(raw, self.versions)

    def _finish_frame(self) -> Any:
        if self._overflow:
            self._overflow = False
            return self._reject(
                FrameOverflowError(
                    f"frame longer than {self.max_frame_size} bytes without a delimiter"
                )
            )
        if not self._buf:
            return None
        raw = bytes(self._buf)
        self._buf.clear()
        try:
            message = self._decode(raw)
        except FrameError as exc:
            return self._reject(exc)
        self.frames_ok += 1
        if self._last_seq is not None and message.seq != next_seq(self._last_seq):
            self.seq_gaps += 1
        self._last_seq = message.seq
        return message

    def _reject(self, exc: FrameError) -> FrameError:
        self.bad_frames += 1
        self.errors[exc.kind] = self.errors.get(exc.kind, 0) + 1
        self.last_error = exc
        logger.debug("rejected frame: %s", exc)
        return exc


class AnswerReader(FrameReader):
    """The host's incremental decoder of a v2 hand's answers (:class:`Answer` events).

    Same framing, counters and resynchronisation as :class:`FrameReader`; ``seq_gaps`` counts
    answers whose sequence number is not the previous one + 1 (frames the hand did not answer).

    Parameters
    ----------
    max_joints : int
        Largest count of present angles to accept.
    """

    def __init__(self, max_joints: int = MAX_JOINTS) -> None:
        super().__init__(max_joints, (PROTOCOL_V2,))
        self.max_frame_size = max_frame_size(max_joints) + ANSWER_HEADER_SIZE - HEADER_SIZE

    def _decode(self, raw: bytes) -> Answer:
        return decode_answer(_unframe(raw))
