"""Protocol v2 as the host builds it, and the hand's answers.

A v2 payload (version byte 2) puts the host's millisecond clock (uint32, bytes 4-7) before n,
and adds two message types without joints: 0x04 hello (probe and clock) and 0x05 resync. The
hand answers every v2 message with an answer payload (type 0x81)::

    byte 0 version (2), byte 1 type 0x81, bytes 2-3 the sequence number answered,
    byte 4 result (0 accepted, 1 refused as stale, 2 rejected), byte 5 the hand's state
    (0 safe pose, 1 tracking, 2 failsafe tripped, 3 fault), byte 6 n present joints (0 when
    unknown), then n x int16 present angles in centidegrees, then the CRC.

``docs/protocol.md`` carries the rules of v2: the window of unanswered frames, the firmware's
refusal of stale frames. A v2 hand decodes host messages with :mod:`.messages`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .constants import (
    ANSWER_HEADER_SIZE,
    CRC_SIZE,
    HEADER_SIZE,
    HEADER_SIZE_V2,
    MAX_JOINTS,
    MESSAGE_TYPES_V2,
    MIN_PAYLOAD_SIZE,
    MSG_ANSWER,
    PROTOCOL_V2,
    RESULT_NAMES,
    STATE_NAMES,
    max_frame_size,
)
from .framing import (
    CrcError,
    FrameTooShortError,
    LengthError,
    UnknownTypeError,
    VersionError,
    cobs_encode,
    crc16_ccitt_false,
    unframe,
)
from .messages import FrameReader
from .v1 import checked_joints

__all__ = [
    "host_clock_ms",
    "build_payload_v2",
    "encode_frame_v2",
    "Answer",
    "build_answer",
    "encode_answer",
    "decode_answer",
    "AnswerReader",
]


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
    joints = checked_joints(msg_type, seq, joints_centideg, MESSAGE_TYPES_V2)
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
    present = checked_joints(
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
        return decode_answer(unframe(raw))
