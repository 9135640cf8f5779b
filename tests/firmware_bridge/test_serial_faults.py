"""The serial hand goes safe on its own and never reads a queue of old targets.

Real pseudo-terminals: the hand's side stops reading (a hand whose firmware stalls, a USB
link that stops moving), the sink keeps getting targets, then the hand reads again.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import pytest

from firmware_bridge import protocol as P
from firmware_bridge.serial_hand import SerialHandSink

TIMEOUT = 5.0
# What a pty's far end has already taken into its line discipline before the reader stopped:
# beyond the sender's reach, like a firmware's own receive buffer.
PTY_RECEIVE_BUFFER = 4096
FRAME_BYTES = len(P.encode_frame(P.MSG_JOINT_TARGETS, 0, np.zeros(15, dtype=np.int16)))


AFTER = 20_000  # index of the first targets written after the hand resumed (< int16 range)


def value_of(i):
    """Write ``i`` carries the angle 100 + i/100 deg on every joint: its index is readable."""
    return np.full(15, 100.0 + i / 100.0)


def index_of(msg):
    return round(msg.joints_centideg[0] - 10000)


def stream_targets(sink, seconds, period=0.01, start=0):
    """Write targets every ``period`` for ``seconds``; returns {index: write time}."""
    times = {}
    i = start
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        sink.write(i, value_of(i))
        times[i] = time.monotonic()
        i += 1
        time.sleep(period)
    return times


@pytest.mark.parametrize("discard", [True, False], ids=["discard", "control-no-discard"])
def test_a_hand_that_stops_reading_gets_no_queue_of_old_targets(pty_hand_cls, monkeypatch,
                                                                 discard):
    """The hand stops reading for 3 s while targets flow at 1 kHz: the pty (~20 KB) fills,
    writes time out. Without discarding, the hand then reads ~500 frames from the start of the
    pause. With it, what reaches the hand after it resumes is at most what its side had
    already received (the pty's 4 KiB receive buffer) plus the frames written since the last
    discard (one fill + one write timeout: well under a second old). The control run without
    the discard shows the test sees the fault."""
    if not discard:
        monkeypatch.setattr(SerialHandSink, "_discard", lambda self, ser: False)
    hand = pty_hand_cls()
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.05, write_timeout_s=0.25,
                          reopen_s=0.05, stale_s=1.0)
    try:
        sink.open()
        stream_targets(sink, 0.3)
        hand.pause()
        # at least 3 s, and until the writes timed out twice (the pty filled twice): a busy
        # machine streams slower and needs longer
        t_pause, times, start = time.monotonic(), {}, 1000
        while start < AFTER - 500 and (time.monotonic() - t_pause < 3.0 or (
                sink.stats["write_errors"] < (2 if discard else 1)
                and time.monotonic() - t_pause < 60.0)):
            chunk = stream_targets(sink, 0.25, period=0.001, start=start)
            times.update(chunk)
            start = max(chunk, default=start) + 1
        hand.start_reading()
        t_resume = time.monotonic()
        times.update(stream_targets(sink, 0.6, start=AFTER))
        stats = sink.stats
    finally:
        sink.close()
    read = [m for m, t in zip(hand.snapshot(), hand.arrivals, strict=True)
            if t >= t_resume and m.msg_type == P.MSG_JOINT_TARGETS]
    old = [m for m in read if 1000 <= index_of(m) < AFTER
           and t_resume - times[index_of(m)] > 1.2]
    assert stats["write_errors"] >= 1
    if not discard:
        assert len(old) * FRAME_BYTES > 3 * PTY_RECEIVE_BUFFER  # the fault: ~500 old frames
        return
    assert stats["write_errors"] >= 2 and stats["discards"] >= 4
    assert len(old) * FRAME_BYTES <= PTY_RECEIVE_BUFFER + FRAME_BYTES, (
        f"{len(old)} target frames older than 1.2 s reached the hand after it resumed")
    assert index_of(read[-1]) >= AFTER  # and the hand follows the newest targets again
    assert hand.reader.bad_frames <= stats["discards"]  # at most the frames a discard cut


def test_close_while_the_link_is_full_discards_then_sends_the_safe_pose(pty_hand_cls, caplog):
    hand = pty_hand_cls()
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.05, write_timeout_s=0.25,
                          reopen_s=0.05, stale_s=10.0)
    sink.open()
    stream_targets(sink, 0.2)
    hand.pause()
    stream_targets(sink, 1.5, period=0.001, start=1000)  # fills the pty
    with caplog.at_level(logging.INFO, logger="firmware_bridge.serial_hand"):
        t0 = time.monotonic()
        sink.close()  # what SIGTERM does, through the daemon's shutdown
        took = time.monotonic() - t0
    hand.start_reading()
    assert hand.wait_for(lambda m: m and m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    time.sleep(0.2)
    msgs = hand.snapshot()
    assert msgs[-1].msg_type == P.MSG_SAFE_POSE
    after_pause = [m for m, t in zip(msgs, hand.arrivals, strict=True) if t > t0]
    targets = [m for m in after_pause if m.msg_type == P.MSG_JOINT_TARGETS]
    assert len(targets) * FRAME_BYTES <= PTY_RECEIVE_BUFFER + FRAME_BYTES
    assert took < 2.5  # bounded: close_timeout_s
    assert "safe pose sent" in caplog.text
    hand.close()


def test_targets_that_went_stale_behind_a_missing_port_become_the_safe_pose(tmp_path,
                                                                             pty_hand_cls):
    link = tmp_path / "hand"
    sink = SerialHandSink(str(link), heartbeat_s=0.05, reopen_s=0.05, stale_s=0.2)
    sink.open()
    try:
        sink.write(0, value_of(7))
        time.sleep(0.5)  # the port is still missing: the targets go stale in the slot
        hand = pty_hand_cls()
        os.symlink(hand.slave_path, link)  # plugged in
        assert hand.wait_for(lambda m: len(m) >= 1, TIMEOUT)
        time.sleep(0.3)
        msgs = hand.snapshot()
        assert [m.msg_type for m in msgs] == [P.MSG_SAFE_POSE]  # never the old targets
    finally:
        sink.close()
    assert sink.stats["stale_safe_poses"] == 1 and sink.stats["targets_sent"] == 0
    hand.close()


def test_the_writer_goes_safe_while_the_caller_is_blocked(pty_hand_cls):
    """Nothing calls the sink after the targets (the main loop is stuck in a read): the
    writer thread sends the safe pose after stale_s and then stays silent."""
    hand = pty_hand_cls()
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.02, stale_s=0.25)
    sink.open()
    try:
        t_last = max(stream_targets(sink, 0.3, period=0.05).values())
        assert hand.wait_for(lambda m: m and m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
        t_safe = hand.arrivals[-1]
        n = len(hand.snapshot())
        time.sleep(0.5)
        assert len(hand.snapshot()) == n  # no heartbeats keep the firmware's failsafe off
    finally:
        sink.close()
    assert 0.2 <= t_safe - t_last <= 0.6
