"""The host-to-hand message as a hand decodes it, v1 and v2: :class:`Message`,
:func:`decode_payload`, :func:`decode_frame` and the hand's stream reader :class:`FrameReader`.

The decoder checks, in this order: COBS, minimum length, CRC, version, type, length. The
reference firmware (``firmware/trr_proto.c``) checks in the same order, so both report the same
error for the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import (
    CRC_SIZE,
    HEADER_SIZE,
    HEADER_SIZE_V2,
    MAX_JOINTS,
    MESSAGE_TYPES,
    MESSAGE_TYPES_V2,
    MIN_PAYLOAD_SIZE,
    MSG_JOINT_TARGETS,
    PROTOCOL_V2,
    PROTOCOL_VERSION,
    max_frame_size,
)
from .framing import (
    CrcError,
    FrameStream,
    FrameTooShortError,
    LengthError,
    UnknownTypeError,
    VersionError,
    crc16_ccitt_false,
    unframe,
)

__all__ = ["Message", "decode_payload", "decode_frame", "FrameReader"]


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
    return decode_payload(unframe(frame), versions)


class FrameReader(FrameStream):
    """The hand's incremental decoder: feed byte chunks of any size, get the messages they
    complete (:class:`Message` events; framing and counters those of :class:`FrameStream`).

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
    frames_ok, bad_frames, errors, seq_gaps, last_error
        The counters of :class:`~firmware_bridge.protocol.framing.FrameStream`.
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
        super().__init__(max(max_frame_size(max_joints, v) for v in versions))

    def _decode(self, raw: bytes) -> Message:
        return decode_frame(raw, self.versions)
