"""Tests for firmware_bridge.protocol: CRC, COBS, frames, the stream reader, the docs vectors."""

from __future__ import annotations

import ast
import binascii
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge import protocol as P

DOCS = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

joints_st = st.lists(st.integers(-32768, 32767), min_size=0, max_size=P.MAX_JOINTS)
seq_st = st.integers(0, 0xFFFF)


def raw_frame(payload: bytes) -> bytes:
    return P.cobs_encode(payload) + b"\x00"


def with_crc(body: bytes) -> bytes:
    return body + P.crc16_ccitt_false(body).to_bytes(2, "little")


# ----------------------------------------------------------------------------- CRC


def test_crc_check_value():
    assert P.crc16_ccitt_false(b"123456789") == 0x29B1


def test_crc_empty_is_init_and_continues():
    assert P.crc16_ccitt_false(b"") == 0xFFFF
    part = P.crc16_ccitt_false(b"12345")
    assert P.crc16_ccitt_false(b"6789", part) == 0x29B1


def bitwise_crc(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


@given(st.binary(max_size=300))
def test_crc_table_matches_bitwise_definition(data):
    assert P.crc16_ccitt_false(data) == bitwise_crc(data)
    # the standard library's CRC-CCITT (poly 0x1021, not reflected) with init 0xFFFF
    assert P.crc16_ccitt_false(data) == binascii.crc_hqx(data, 0xFFFF)


# ----------------------------------------------------------------------------- COBS


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
        (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
        (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
        (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
        (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
    ],
)
def test_cobs_known_vectors(raw, encoded):
    assert P.cobs_encode(raw) == encoded
    assert P.cobs_decode(encoded) == raw


@pytest.mark.parametrize("n", [253, 254, 255, 508, 509, 600])
def test_cobs_long_nonzero_runs(n):
    raw = bytes((i % 255) + 1 for i in range(n))
    enc = P.cobs_encode(raw)
    assert 0 not in enc
    assert len(enc) == n + 1 + (n - 1) // 254
    assert P.cobs_decode(enc) == raw


@given(st.binary(max_size=1200))
def test_cobs_round_trip(data):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert P.cobs_decode(enc) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x05\x11\x22", b"\x03\x11\x00", b"\x02"])
def test_cobs_decode_rejects_bad_input(bad):
    with pytest.raises(P.CobsError):
        P.cobs_decode(bad)


# ----------------------------------------------------------------------------- frames


@settings(max_examples=200)
@given(seq_st, joints_st)
def test_joint_targets_round_trip(seq, joints):
    frame = P.encode_frame(P.MSG_JOINT_TARGETS, seq, np.array(joints, dtype=np.int64))
    assert frame.endswith(b"\x00") and 0 not in frame[:-1]
    msg = P.decode_frame(frame)
    assert msg == P.Message(P.MSG_JOINT_TARGETS, seq, tuple(joints))
    assert P.decode_frame(frame[:-1]) == msg  # without the delimiter too


@given(seq_st, st.sampled_from([P.MSG_HEARTBEAT, P.MSG_SAFE_POSE]))
def test_heartbeat_and_safe_pose_round_trip(seq, msg_type):
    msg = P.decode_frame(P.encode_frame(msg_type, seq))
    assert (msg.msg_type, msg.seq, msg.joints_centideg) == (msg_type, seq, ())


def test_payload_layout_is_little_endian():
    payload = P.build_payload(P.MSG_JOINT_TARGETS, 0x1234, [1, -2])
    assert payload[:5] == bytes([1, 1, 0x34, 0x12, 2])
    assert payload[5:9] == bytes([0x01, 0x00, 0xFE, 0xFF])
    crc = P.crc16_ccitt_false(payload[:-2])
    assert payload[-2:] == bytes([crc & 0xFF, crc >> 8])


def test_message_degrees_property():
    msg = P.decode_frame(P.encode_frame(P.MSG_JOINT_TARGETS, 1, [18000, -50]))
    np.testing.assert_allclose(msg.joints_deg, [180.0, -0.5])
    assert msg.type_name == "joint_targets"


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0x07, 0, None), "unknown message type 7"),
        ((P.MSG_JOINT_TARGETS, 65536, [1]), "uint16"),
        ((P.MSG_JOINT_TARGETS, -1, [1]), "uint16"),
        ((P.MSG_HEARTBEAT, 0, [1]), "carries no joints"),
        ((P.MSG_JOINT_TARGETS, 0, [40000]), "int16"),
        ((P.MSG_JOINT_TARGETS, 0, np.array([1.5])), "integer centidegrees"),
        ((P.MSG_JOINT_TARGETS, 0, [0] * 256), "at most 255"),
        ((P.MSG_JOINT_TARGETS, 0, [[1, 2]]), "shape"),
    ],
)
def test_encode_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        P.encode_frame(*args)


def test_decode_errors_per_problem():
    good = P.build_payload(P.MSG_JOINT_TARGETS, 5, [100, 200, 300])

    with pytest.raises(P.CobsError):
        P.decode_frame(b"\x09\x01\x02")
    with pytest.raises(P.FrameTooShortError):
        P.decode_frame(raw_frame(good[:6]))
    with pytest.raises(P.CrcError):
        bad = bytearray(good)
        bad[6] ^= 0x40
        P.decode_frame(raw_frame(bytes(bad)))
    with pytest.raises(P.CrcError):
        bad = bytearray(good)
        bad[-1] ^= 0x01
        P.decode_frame(raw_frame(bytes(bad)))
    with pytest.raises(P.VersionError, match="version 2"):
        P.decode_frame(raw_frame(with_crc(bytes([2]) + good[1:-2])))
    with pytest.raises(P.UnknownTypeError, match="0x09"):
        P.decode_frame(raw_frame(with_crc(bytes([1, 9]) + good[2:-2])))
    with pytest.raises(P.LengthError, match="n=4"):
        P.decode_frame(raw_frame(with_crc(good[:4] + bytes([4]) + good[5:-2])))
    with pytest.raises(P.LengthError, match="must have n=0"):
        body = bytes([1, P.MSG_HEARTBEAT, 0, 0, 1, 0x10, 0x00])
        P.decode_frame(raw_frame(with_crc(body)))
    for cls in (P.CobsError, P.FrameTooShortError, P.CrcError, P.VersionError, P.LengthError):
        assert issubclass(cls, P.FrameError) and issubclass(cls, ValueError)


def test_truncated_frames_fail():
    frame = P.encode_frame(P.MSG_JOINT_TARGETS, 9, list(range(15)))
    for cut in range(1, len(frame) - 1):
        with pytest.raises(P.FrameError):
            P.decode_frame(frame[:cut])


@settings(max_examples=300)
@given(seq_st, joints_st, st.data())
def test_single_byte_corruption_is_detected(seq, joints, data):
    frame = bytearray(P.encode_frame(P.MSG_JOINT_TARGETS, seq, joints)[:-1])
    i = data.draw(st.integers(0, len(frame) - 1))
    frame[i] ^= data.draw(st.integers(1, 255))
    if 0 in frame:
        return  # a new delimiter: the stream reader splits there (tested below)
    with pytest.raises(P.FrameError):
        P.decode_frame(bytes(frame))


def test_frame_with_zero_bytes_in_payload():
    joints = [0, 256, -256, 0]
    payload = P.build_payload(P.MSG_JOINT_TARGETS, 0x0100, joints)
    assert payload.count(0) >= 5
    frame = P.encode_frame(P.MSG_JOINT_TARGETS, 0x0100, joints)
    assert 0 not in frame[:-1]
    assert P.decode_frame(frame).joints_centideg == tuple(joints)


def test_next_seq_wraps():
    assert P.next_seq(0) == 1
    assert P.next_seq(0xFFFF) == 0


def test_max_sizes():
    assert P.max_payload_size(15) == 37
    assert P.max_frame_size(15) == 38
    assert P.max_frame_size(255) == 517 + 1 + 2


# ----------------------------------------------------------------------------- degrees


def test_degrees_to_centideg_rounds_and_saturates():
    out = P.degrees_to_centideg(np.array([180.0, 0.004, -0.006, 400.0, -400.0, np.inf]))
    assert out.dtype == np.int16
    assert out.tolist() == [18000, 0, -1, 32767, -32768, 32767]


def test_degrees_to_centideg_uses_out_and_rejects_nan():
    buf = np.zeros(2, dtype=np.int16)
    res = P.degrees_to_centideg(np.array([1.0, 2.0]), out=buf)
    assert res is buf and buf.tolist() == [100, 200]
    with pytest.raises(ValueError, match=r"NaN at indices \[1\]"):
        P.degrees_to_centideg(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="int16"):
        P.degrees_to_centideg(np.array([1.0]), out=np.zeros(1, dtype=np.int32))


# ----------------------------------------------------------------------------- reader


def stream_of(messages):
    return b"".join(P.encode_frame(t, s, j) for t, s, j in messages)


@settings(max_examples=100)
@given(
    st.lists(st.tuples(seq_st, joints_st), min_size=1, max_size=8),
    st.lists(st.integers(1, 40), min_size=1, max_size=50),
)
def test_reader_any_chunking_equals_one_shot(items, cuts):
    data = stream_of([(P.MSG_JOINT_TARGETS, s, j) for s, j in items])
    one = P.FrameReader().feed(data)
    reader = P.FrameReader()
    got = []
    pos = 0
    i = 0
    while pos < len(data):
        c = cuts[i % len(cuts)]
        got += reader.feed(data[pos : pos + c])
        pos += c
        i += 1
    assert got == one
    assert [(m.seq, m.joints_centideg) for m in got] == [(s, tuple(j)) for s, j in items]


def test_reader_counts_bad_frames_and_resyncs():
    good1 = P.encode_frame(P.MSG_JOINT_TARGETS, 1, [1, 2, 3])
    corrupted = bytearray(P.encode_frame(P.MSG_JOINT_TARGETS, 2, [4, 5, 6]))
    corrupted[3] ^= 0x10
    truncated = P.encode_frame(P.MSG_HEARTBEAT, 3)[:4] + b"\x00"
    good2 = P.encode_frame(P.MSG_SAFE_POSE, 4)
    reader = P.FrameReader()
    msgs = reader.feed(b"\x00\x00" + good1 + bytes(corrupted) + truncated + b"\xaa\xbb" + good2)
    assert [m.seq for m in msgs] == [1]  # good2 was glued to junk: one bad frame
    msgs = reader.feed(good2)
    assert [m.msg_type for m in msgs] == [P.MSG_SAFE_POSE]
    assert reader.frames_ok == 2
    assert reader.bad_frames == 3
    assert sum(reader.errors.values()) == 3
    assert isinstance(reader.last_error, P.FrameError)
    assert reader.seq_gaps == 1  # 1 -> 4


def test_reader_overflow_then_recovers():
    reader = P.FrameReader(max_joints=15)
    junk = b"\x01" * (reader.max_frame_size + 10)
    good = P.encode_frame(P.MSG_HEARTBEAT, 7)
    assert reader.feed(junk[:100]) == []
    assert reader.feed(junk[100:] + b"\x00" + good)[0].seq == 7
    assert reader.errors == {"overflow": 1}


def test_reader_accepts_largest_frame_of_its_size():
    reader = P.FrameReader(max_joints=16)
    frame = P.encode_frame(P.MSG_JOINT_TARGETS, 0, [0x0101] * 16)
    assert len(frame) - 1 == reader.max_frame_size
    assert len(reader.feed(frame)) == 1
    too_big = P.encode_frame(P.MSG_JOINT_TARGETS, 1, [0x0101] * 17)
    assert reader.feed(too_big) == []
    assert reader.errors == {"overflow": 1}


def test_reader_sequence_wrap_is_not_a_gap():
    reader = P.FrameReader()
    data = stream_of([(P.MSG_HEARTBEAT, s, None) for s in (65534, 65535, 0, 1)])
    assert [m.seq for m in reader.feed(data)] == [65534, 65535, 0, 1]
    assert reader.seq_gaps == 0


def test_reader_reset_drops_partial_frame():
    reader = P.FrameReader()
    frame = P.encode_frame(P.MSG_HEARTBEAT, 1)
    reader.feed(frame[:3])
    reader.reset()
    assert [m.seq for m in reader.feed(frame)] == [1]
    assert reader.bad_frames == 0


def test_reader_rejects_bad_max_joints():
    with pytest.raises(ValueError, match="max_joints"):
        P.FrameReader(max_joints=300)


def test_frame_stream_frames_any_payload_for_its_subclass():
    """The framing both readers share (resync at 0x00, overflow, seq gaps) decodes whatever
    its subclass's ``_decode`` says; the base alone decodes nothing."""

    class Seq:
        def __init__(self, seq: int) -> None:
            self.seq = seq

    class SeqStream(P.FrameStream):
        def _decode(self, raw: bytes) -> Seq:
            payload = P.framing.unframe(raw)
            if len(payload) != 2:
                raise P.LengthError(f"{len(payload)} bytes")
            return Seq(int.from_bytes(payload, "little"))

    stream = SeqStream(max_frame_size=8)
    frames = [P.cobs_encode(s.to_bytes(2, "little")) + b"\x00" for s in (5, 6, 8)]
    got = stream.feed_events(b"\x00" + frames[0] + b"\x02\x07\x00" + frames[1] + b"\x01" * 9
                             + b"\x00" + frames[2])
    assert [type(e).__name__ for e in got] == ["Seq", "LengthError", "Seq",
                                                "FrameOverflowError", "Seq"]
    assert [e.seq for e in got if isinstance(e, Seq)] == [5, 6, 8]
    assert (stream.frames_ok, stream.bad_frames, stream.seq_gaps) == (3, 2, 1)
    assert stream.errors == {"length": 1, "overflow": 1}
    assert isinstance(P.FrameReader(), P.FrameStream) and isinstance(P.AnswerReader(),
                                                                      P.FrameStream)
    with pytest.raises(NotImplementedError, match="subclass"):
        P.FrameStream(max_frame_size=8).feed(frames[0])


# ----------------------------------------------------------------------------- docs


def test_docs_test_vectors_match_the_encoder():
    """Every ``encode_frame(...)`` example in docs/protocol.md has the hex the encoder gives."""
    text = DOCS.read_text(encoding="utf-8")
    pattern = re.compile(r"`(encode_frame\([^`]*\))`\s*\n+```text\n([0-9a-f ]+)\n```")
    found = pattern.findall(text)
    assert len(found) >= 4, "docs/protocol.md lost its test vectors"
    for call, hexstr in found:
        args = ast.literal_eval("(" + call[len("encode_frame(") : -1] + ",)")
        assert P.encode_frame(*args).hex(" ") == hexstr.strip(), call


def test_docs_v2_test_vectors_match_the_encoders():
    text = DOCS.read_text(encoding="utf-8")
    pattern = re.compile(
        r"`((encode_frame_v2|encode_answer)\([^`]*\))`\s*\n+```text\n([0-9a-f ]+)\n```")
    found = pattern.findall(text)
    assert len(found) >= 6, "docs/protocol.md lost its v2 test vectors"
    for call, name, hexstr in found:
        args = ast.literal_eval("(" + call[len(name) + 1 : -1] + ",)")
        assert getattr(P, name)(*args).hex(" ") == hexstr.strip(), call


# ----------------------------------------------------------------------------- v2


@given(seq_st, st.integers(0, 0xFFFFFFFF), joints_st)
def test_v2_joint_targets_round_trip(seq, host_ms, joints):
    frame = P.encode_frame_v2(P.MSG_JOINT_TARGETS, seq, host_ms, joints)
    m = P.decode_frame(frame, versions=(1, 2))
    assert (m.version, m.msg_type, m.seq, m.host_ms) == (2, P.MSG_JOINT_TARGETS, seq, host_ms)
    assert m.joints_centideg == tuple(joints)
    assert len(P.build_payload_v2(P.MSG_JOINT_TARGETS, seq, host_ms, joints)) == 11 + 2 * len(
        joints)


def test_v2_is_refused_where_only_v1_is_accepted():
    frame = P.encode_frame_v2(P.MSG_HELLO, 3, 1000)
    with pytest.raises(P.VersionError, match="version 2"):
        P.decode_frame(frame)  # the default: a v1 hand
    assert P.decode_frame(frame, versions=(1, 2)).type_name == "hello"
    reader = P.FrameReader()
    assert reader.feed(frame + P.encode_frame(P.MSG_HEARTBEAT, 3)) == [P.Message(2, 3)]
    assert reader.errors == {"version": 1}


def test_v2_decode_errors():
    good = P.build_payload_v2(P.MSG_JOINT_TARGETS, 5, 77, [100, 200])
    with pytest.raises(P.UnknownTypeError, match="0x04 in version 1"):
        P.decode_payload(with_crc(bytes([1, 4, 0, 0, 0])), versions=(1, 2))
    with pytest.raises(P.UnknownTypeError, match="0x06"):
        P.decode_payload(with_crc(bytes([2, 6]) + good[2:-2]), versions=(1, 2))
    with pytest.raises(P.LengthError, match="shorter than a version 2 header"):
        P.decode_payload(with_crc(bytes([2, 2, 0, 0, 0, 0, 0])), versions=(1, 2))
    with pytest.raises(P.LengthError, match="n=3"):
        P.decode_payload(with_crc(good[:8] + bytes([3]) + good[9:-2]), versions=(1, 2))
    with pytest.raises(P.LengthError, match="must have n=0"):
        P.decode_payload(with_crc(bytes([2, 4, 0, 0, 1, 0, 0, 0, 1, 5, 0])), versions=(1, 2))
    with pytest.raises(ValueError, match="uint32"):
        P.encode_frame_v2(P.MSG_HELLO, 0, 2**32)
    with pytest.raises(ValueError, match="carries no joints"):
        P.encode_frame_v2(P.MSG_RESYNC, 0, 0, [1])
    with pytest.raises(ValueError, match="versions"):
        P.FrameReader(versions=(3,))


@given(seq_st, st.integers(0, 3), st.integers(0, 3),
       st.lists(st.integers(-32768, 32767), max_size=20))
def test_answers_round_trip_through_the_reader(seq, result, state, present):
    frame = P.encode_answer(seq, result, state, present)
    reader = P.AnswerReader(max_joints=20)
    (a,) = reader.feed(b"\x00" + frame[:3]) + reader.feed(frame[3:])
    assert (a.seq, a.result, a.state, a.present_centideg) == (seq, result, state, tuple(present))
    assert a.present_deg == ([v / 100.0 for v in present] or None)
    assert a.state_name == P.STATE_NAMES[state]


def test_answer_checks():
    good = P.build_answer(1, 0, 1, [5])
    with pytest.raises(P.VersionError):
        P.decode_answer(with_crc(bytes([1]) + good[1:-2]))
    with pytest.raises(P.UnknownTypeError, match="not an answer"):
        P.decode_answer(with_crc(bytes([2, 1]) + good[2:-2]))
    with pytest.raises(P.LengthError):
        P.decode_answer(with_crc(good[:6] + bytes([2]) + good[7:-2]))
    reader = P.AnswerReader()
    # a host-to-hand frame is not an answer
    assert reader.feed(P.encode_frame_v2(P.MSG_HELLO, 0, 0)) == []
    assert reader.errors == {"type": 1}
