"""Framing of the hand protocol, common to v1 and v2 and to both directions: CRC-16/CCITT-FALSE,
COBS, the errors a received frame can raise, sequence numbers, and the stream reader that cuts
a byte stream into frames at each 0x00 delimiter.

Each frame on the wire is a payload encoded with COBS (Consistent Overhead Byte Stuffing) and
followed by a single ``0x00``; the payload ends with the CRC of every byte before it, low byte
first. What the payload holds is the business of :mod:`.v1`, :mod:`.v2` and :mod:`.messages`;
this module imports nothing of the package.
"""

from __future__ import annotations

import logging
from typing import Any

logger = logging.getLogger(__name__)

__all__ = [
    "FrameError",
    "CobsError",
    "FrameTooShortError",
    "VersionError",
    "UnknownTypeError",
    "LengthError",
    "CrcError",
    "FrameOverflowError",
    "crc16_ccitt_false",
    "cobs_encode",
    "cobs_decode",
    "unframe",
    "next_seq",
    "FrameStream",
]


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


def unframe(frame: bytes | bytearray | memoryview) -> bytes:
    """The COBS-decoded payload of one frame, with or without its trailing 0x00 delimiter."""
    data = bytes(frame)
    if data.endswith(b"\x00"):
        data = data[:-1]
    return cobs_decode(data)


def next_seq(seq: int) -> int:
    """The sequence number after ``seq`` (uint16, 65535 wraps to 0)."""
    return (seq + 1) & 0xFFFF


class FrameStream:
    """Cut a byte stream into frames at each 0x00 and decode them; count what fails.

    Frames end at 0x00. An empty frame (two delimiters in a row) is ignored, so a sender may
    send a lone 0x00 to flush a half-received frame. A bad frame is counted and skipped; the
    reader resynchronises at the next 0x00. Bytes beyond ``max_frame_size`` without a delimiter
    are dropped and the frame counted as an overflow when its delimiter arrives.

    A subclass supplies ``_decode(raw)``: the message of one frame (without its delimiter),
    an object with a ``seq`` attribute, or a :class:`FrameError`.

    Parameters
    ----------
    max_frame_size : int
        Largest COBS-encoded frame to accept, without its delimiter.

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

    def __init__(self, max_frame_size: int) -> None:
        self.max_frame_size = max_frame_size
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
        raise NotImplementedError("a FrameStream subclass decodes its frames")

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
