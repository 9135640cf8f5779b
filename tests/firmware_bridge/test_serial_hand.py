"""Tests for SerialHandSink over real pseudo-terminals with an emulated hand on the far end."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from firmware_bridge import protocol as P
from firmware_bridge.serial_hand import SerialHandSink

TIMEOUT = 5.0


def angles(value: float) -> np.ndarray:
    return np.linspace(value, value + 14.0, 15)


def cdeg(a: np.ndarray) -> tuple[int, ...]:
    return tuple(int(v) for v in P.degrees_to_centideg(a))


def of_type(msgs, msg_type):
    return [m for m in msgs if m.msg_type == msg_type]


def run_in_thread(fn, timeout=TIMEOUT) -> bool:
    """Run ``fn`` in a thread; True when it returned within ``timeout``."""
    t = threading.Thread(target=fn, daemon=True)
    t.start()
    t.join(timeout)
    return not t.is_alive()


@pytest.fixture
def hand(pty_hand_cls):
    h = pty_hand_cls()
    yield h
    h.close()


def only_probes_rejected(reader) -> bool:
    """A v1 hand rejects the sink's v2 hellos (version 2), and nothing else."""
    return reader.bad_frames == reader.errors.get("version", 0) <= 1 + 5  # open + reprobes


def test_targets_arrive_newest_wins_and_seq_is_contiguous(hand):
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.5)
    sink.open()
    try:
        sent = [angles(100.0 + i) for i in range(30)]
        for a in sent:
            sink.write(0, a)
        last = cdeg(sent[-1])
        assert hand.wait_for(lambda m: any(x.joints_centideg == last for x in m), TIMEOUT)
        assert sink.connected
    finally:
        sink.close()
    assert hand.wait_for(lambda m: m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    targets = of_type(hand.snapshot(), P.MSG_JOINT_TARGETS)
    allowed = [cdeg(a) for a in sent]
    idx = [allowed.index(m.joints_centideg) for m in targets]
    # every frame is one of the written arrays, in the order written (some may be skipped)
    assert idx == sorted(set(idx)) and idx[-1] == len(sent) - 1
    stats = sink.stats  # final once close() returned
    assert stats["targets_sent"] == len(targets)
    assert stats["targets_sent"] + stats["dropped"] == len(sent)
    assert stats["write_errors"] == 0
    assert hand.reader.seq_gaps == 0 and only_probes_rejected(hand.reader)


def test_heartbeats_only_while_targets_are_fresh(hand):
    """Heartbeats mean "fresh targets are flowing": none before the first targets, a few
    while they are fresh, then the safe pose (sent by the writer thread itself) and silence,
    so the firmware's own 250 ms failsafe trips too."""
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.02, stale_s=0.25)
    with sink:
        time.sleep(0.3)
        assert of_type(hand.snapshot(), P.MSG_HEARTBEAT) == []  # no targets yet: silence
        sink.write(1, angles(120.0))
        t_write = time.monotonic()
        assert hand.wait_for(lambda m: len(of_type(m, P.MSG_SAFE_POSE)) == 1, TIMEOUT)
        t_safe = time.monotonic()
        msgs = hand.snapshot()
        kinds = [m.msg_type for m in msgs]
        # targets, then heartbeats for stale_s, then the safe pose
        assert kinds[0] == P.MSG_JOINT_TARGETS and kinds[-1] == P.MSG_SAFE_POSE
        assert set(kinds[1:-1]) == {P.MSG_HEARTBEAT} and len(kinds) - 2 >= 5
        assert 0.2 <= t_safe - t_write <= 1.0
        time.sleep(0.4)
        assert len(hand.snapshot()) == len(msgs)  # no heartbeat after the safe pose
        assert sink.stats["stale_safe_poses"] == 1
        sink.write(2, angles(130.0))  # fresh targets again: heartbeats resume
        assert hand.wait_for(lambda m: m[-1].msg_type == P.MSG_HEARTBEAT, TIMEOUT)
    assert hand.wait_for(lambda m: m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    msgs = hand.snapshot()
    assert all(m.joints_centideg == () for m in of_type(msgs, P.MSG_HEARTBEAT))
    seqs = [m.seq for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert sink.stats["heartbeats_sent"] == len(of_type(msgs, P.MSG_HEARTBEAT))


def test_safe_pose_request_and_close(hand):
    sink = SerialHandSink(hand.slave_path, heartbeat_s=1.0)
    sink.open()
    sink.write(0, angles(150.0))
    sink.safe_pose()
    assert hand.wait_for(lambda m: len(of_type(m, P.MSG_SAFE_POSE)) >= 1, TIMEOUT)
    sink.write(1, angles(90.0))
    assert hand.wait_for(lambda m: m[-1].joints_centideg == cdeg(angles(90.0)), TIMEOUT)
    sink.close()
    sink.close()  # idempotent
    assert hand.wait_for(lambda m: m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    stats = sink.stats
    assert stats["safe_poses_sent"] == 2
    assert stats["connected"] == 0
    assert hand.wait_for(lambda m: len(m) == stats["frames_sent"], TIMEOUT)


def test_write_validates_and_requires_open(hand):
    sink = SerialHandSink(hand.slave_path)
    with pytest.raises(RuntimeError, match="not open"):
        sink.write(0, angles(100.0))
    with pytest.raises(RuntimeError, match="not open"):
        sink.safe_pose()
    with sink:
        with pytest.raises(ValueError, match=r"shape \(15,\)"):
            sink.write(0, np.zeros(16))
        bad = angles(100.0)
        bad[7] = np.nan
        with pytest.raises(ValueError, match=r"\[7\]"):
            sink.write(0, bad)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"port": ""}, "port"),
        ({"baud": 0}, "baud"),
        ({"heartbeat_s": 0}, "heartbeat_s"),
        ({"reopen_s": float("nan")}, "reopen_s"),
        ({"n_joints": 0}, "n_joints"),
    ],
)
def test_constructor_errors(kwargs, match):
    args = {"port": "/dev/ttyACM0"} | kwargs
    with pytest.raises(ValueError, match=match):
        SerialHandSink(**args)


def test_unplug_and_replug_through_a_symlink(tmp_path, pty_hand_cls, wait_until):
    link = tmp_path / "ttyHAND"
    hand1 = pty_hand_cls()
    os.symlink(hand1.slave_path, link)
    sink = SerialHandSink(str(link), heartbeat_s=0.02, reopen_s=0.02)
    hand2 = None
    try:
        sink.open()
        sink.write(0, angles(100.0))
        assert hand1.wait_for(lambda m: len(of_type(m, P.MSG_JOINT_TARGETS)) == 1, TIMEOUT)

        hand1.unplug()
        os.remove(link)  # the device node goes away with the cable
        assert wait_until(lambda: sink.stats["write_errors"] >= 1 and not sink.connected)

        def many_writes():
            for i in range(200):
                sink.write(i, angles(110.0 + i * 0.01))

        assert run_in_thread(many_writes), "write() blocked while the port was gone"
        assert wait_until(lambda: sink.stats["open_errors"] >= 2)  # it keeps trying

        hand2 = pty_hand_cls()
        os.symlink(hand2.slave_path, link)
        newest = cdeg(angles(110.0 + 199 * 0.01))
        assert hand2.wait_for(lambda m: any(x.joints_centideg == newest for x in m), TIMEOUT), (
            "the newest targets were not sent after the reconnect"
        )
        assert sink.stats["reopens"] == 1 and sink.connected
        sink.write(1, angles(60.0))
        assert hand2.wait_for(lambda m: m[-1].joints_centideg == cdeg(angles(60.0)), TIMEOUT)
    finally:
        sink.close()
        hand1.close()
    assert hand2.wait_for(lambda m: m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    assert only_probes_rejected(hand2.reader)  # the 0x00 sent on reopen is an empty frame
    hand2.close()


def test_write_does_not_block_while_the_port_is_stuck(pty_hand_cls, wait_until):
    """The pty fills up after the sink opened (a hand that stopped reading), so the writer
    thread is stuck in a write. (Filled before the open, the sink would discard the queue.)"""
    stuck = pty_hand_cls(reading=False)
    # stale_s: long enough that the targets waiting behind the stuck port stay fresh
    sink = SerialHandSink(stuck.slave_path, heartbeat_s=0.05, write_timeout_s=30.0,
                          stale_s=60.0)
    try:
        sink.open()
        assert wait_until(lambda: sink.connected)
        assert stuck.fill(b"\x00") > 0  # empty frames: the stuck frame is not merged with junk

        def many_writes():
            for i in range(100):
                sink.write(i, angles(100.0 + i))

        assert run_in_thread(many_writes), "write() blocked behind a stuck port"
        stats = sink.stats
        assert stats["frames_sent"] == 0
        # one slot, newest wins: the writer took at most the request it is stuck sending
        assert stats["dropped"] in (98, 99)
        stuck.start_reading()
        newest = cdeg(angles(199.0))
        assert stuck.wait_for(lambda m: any(x.joints_centideg == newest for x in m), TIMEOUT)
        targets = of_type(stuck.snapshot(), P.MSG_JOINT_TARGETS)
        assert len(targets) == 100 - stats["dropped"]
        assert targets[-1].joints_centideg == newest
        assert only_probes_rejected(stuck.reader)
    finally:
        stuck.start_reading()
        sink.close()
        stuck.close()


def test_missing_port_does_not_raise(wait_until):
    sink = SerialHandSink("/dev/does-not-exist-hand", reopen_s=0.02)
    sink.open()
    sink.write(0, angles(100.0))
    sink.safe_pose()
    assert wait_until(lambda: sink.stats["open_errors"] >= 2)
    sink.close()
    stats = sink.stats
    assert stats["frames_sent"] == 0 and stats["connected"] == 0
