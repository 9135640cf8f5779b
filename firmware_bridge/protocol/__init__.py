"""Hand wire protocol ("framed serial") v1 and v2: COBS framing, CRC-16/CCITT-FALSE, encode/decode.

A message is a payload encoded with COBS (Consistent Overhead Byte Stuffing) and followed by a
single ``0x00`` delimiter; the payload ends with its CRC. v1 carries joint targets, heartbeats
and the safe pose; v2 (version byte 2) adds the host's millisecond clock to every message, a
hello and a resync, and the hand's answer to each message. The parts:

- :mod:`.constants` -- versions, message types, results, states, header sizes, frame limits;
- :mod:`.framing` -- CRC, COBS, the frame errors, sequence numbers, the stream reader's framing;
- :mod:`.v1` -- the v1 payload and the checks every encoder shares; degrees to centidegrees;
- :mod:`.messages` -- a host message as a hand decodes it (v1 and v2) and the hand's reader;
- :mod:`.v2` -- the v2 payload, the host clock, the hand's answers and the host's answer reader.

The decoder checks, in this order: COBS, minimum length, CRC, version, type, length. The
reference firmware (``firmware/trr_proto.c``) checks in the same order, so both report the same
error for the same bytes. ``docs/protocol.md`` carries test vectors made with this package and
the rules of v2 (the window of unanswered frames, the firmware's refusal of stale frames).

Every name is re-exported here, so ``from firmware_bridge.protocol import encode_frame`` works;
the package's own modules import each other directly.
"""

from __future__ import annotations

from .constants import (
    ANSWER_HEADER_SIZE,
    CRC_SIZE,
    HEADER_SIZE,
    HEADER_SIZE_V2,
    MAX_JOINTS,
    MESSAGE_TYPES,
    MESSAGE_TYPES_V2,
    MIN_PAYLOAD_SIZE,
    MSG_ANSWER,
    MSG_HEARTBEAT,
    MSG_HELLO,
    MSG_JOINT_TARGETS,
    MSG_RESYNC,
    MSG_SAFE_POSE,
    PROTOCOL_V2,
    PROTOCOL_VERSION,
    RESULT_ACCEPTED,
    RESULT_NAMES,
    RESULT_REJECTED,
    RESULT_STALE,
    STATE_FAILSAFE,
    STATE_FAULT,
    STATE_NAMES,
    STATE_SAFE_POSE,
    STATE_TRACKING,
    max_frame_size,
    max_payload_size,
)
from .framing import (
    CobsError,
    CrcError,
    FrameError,
    FrameOverflowError,
    FrameStream,
    FrameTooShortError,
    LengthError,
    UnknownTypeError,
    VersionError,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    next_seq,
)
from .messages import FrameReader, Message, decode_frame, decode_payload
from .v1 import build_payload, degrees_to_centideg, encode_frame
from .v2 import (
    Answer,
    AnswerReader,
    build_answer,
    build_payload_v2,
    decode_answer,
    encode_answer,
    encode_frame_v2,
    host_clock_ms,
)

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
    "FrameStream",
]
