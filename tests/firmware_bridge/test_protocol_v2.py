"""Protocol v2 end to end: the serial sink and an emulated v2 hand on a real pseudo-terminal.

The hand (``pty_hand.PtyHand(protocol=2)``) behaves as the reference firmware: it answers
every v2 frame and refuses targets that arrive too late for its clock baseline. The host and
the hand share ``time.monotonic``, so the test knows each frame's true age when the hand acts
on it. Waits follow what the test measures (frames acted on, answers), with generous
deadlines, so they hold on a busy machine.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from firmware_bridge import protocol as P
from firmware_bridge.serial_hand import SerialHandSink

TIMEOUT = 10.0
RATE_HZ = 50.0


def pose(i: int) -> np.ndarray:
    return np.full(15, 90.0) + (i % 8000) / 100.0


class Streamer:
    """Writes targets at ``RATE_HZ`` from its own thread (the daemon's loop) until stopped."""

    def __init__(self, sink: SerialHandSink) -> None:
        self.sink = sink
        self.i = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Streamer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.sink.write(self.i, pose(self.i))
            self.i += 1
            nxt += 1.0 / RATE_HZ
            self._stop.wait(max(0.0, nxt - time.monotonic()))


def wait_until(predicate, timeout: float = TIMEOUT) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


@pytest.fixture
def v2_hand(pty_hand_cls):
    hand = pty_hand_cls(protocol=2, present=True)
    yield hand
    hand.close()


def open_v2(hand, **kwargs) -> SerialHandSink:
    sink = SerialHandSink(hand.slave_path, **kwargs)
    sink.open()
    assert wait_until(lambda: sink.hand_state()["protocol"] == 2), sink.hand_state()
    return sink


def test_a_v2_hand_that_stops_reading_acts_on_no_old_frame_after_it_resumes(v2_hand):
    hand = v2_hand
    sink = open_v2(hand)
    try:
        with Streamer(sink) as streamer:
            assert hand.wait_for(lambda m: len(hand.acted) >= 10, TIMEOUT)
            hand.pause()
            i_stop = streamer.i
            # a few seconds of targets the hand does not read (measured in frames written)
            assert wait_until(lambda: streamer.i - i_stop >= 3.0 * RATE_HZ, 30.0)
            during = sink.hand_state()
            n_acted = len(hand.acted)
            t_resume = time.monotonic()
            hand.start_reading()
            assert hand.wait_for(lambda m: len(hand.acted) >= n_acted + 25, TIMEOUT)
            after = sink.hand_state()
    finally:
        sink.close()
    resumed = [(m, t, age) for m, t, age in hand.acted[n_acted:] if t >= t_resume]
    old = [age for _, _, age in resumed if age > 0.5]
    assert old == [], f"{len(old)} frames older than 0.5 s reached the joints: {old}"
    # the backlog that was read after the resume was refused, not acted on
    assert any(t >= t_resume and age > 0.5 for _, t, age in hand.refused)
    assert sink.stats["stale_refused"] >= 1
    # it tracks fresh targets again within a second of reading again
    assert resumed and resumed[0][1] - t_resume < 1.0
    assert all(age is not None for _, _, age in resumed)
    # the host saw the silence and the recovery
    assert during["answering"] is False and during["answer_timeouts"] >= 1
    assert during["last_answer_age_s"] >= 0.5
    assert after["answering"] is True and after["state"] == "tracking"
    assert after["present_deg"] == pytest.approx(
        [v / 100.0 for v in hand.acted[-1][0].joints_centideg], abs=0.6)


def test_while_the_hand_does_not_read_at_most_two_frames_per_timeout_go_out(v2_hand):
    """The window: a hand that does not read gets a trickle, not the 50 Hz stream."""
    hand = v2_hand
    sink = open_v2(hand, answer_timeout_s=0.5)
    try:
        with Streamer(sink) as streamer:
            assert hand.wait_for(lambda m: len(hand.acted) >= 5, TIMEOUT)
            hand.pause()
            sent0, timeouts0, i0 = (sink.stats["frames_sent"], sink.stats["answer_timeouts"],
                                    streamer.i)
            assert wait_until(lambda: sink.stats["answer_timeouts"] - timeouts0 >= 4, 30.0)
            sent = sink.stats["frames_sent"] - sent0
            timeouts = sink.stats["answer_timeouts"] - timeouts0
            written = streamer.i - i0
            hand.start_reading()
    finally:
        sink.close()
    assert sent <= 2 * (timeouts + 1) + 1  # + the writer's stale safe pose
    assert written > 4 * sent  # the other targets waited in the slot, newest wins


def test_a_v1_hand_is_driven_in_v1_after_the_probe(pty_hand_cls):
    hand = pty_hand_cls()  # a v1 firmware: rejects the v2 hello, never answers
    sink = SerialHandSink(hand.slave_path, reprobe_s=0.2, reprobes=2)
    sink.open()
    try:
        for i in range(20):
            sink.write(i, pose(i))
            time.sleep(0.02)
        last = tuple(int(v) for v in P.degrees_to_centideg(pose(19)))
        assert hand.wait_for(lambda m: any(x.joints_centideg == last for x in m), TIMEOUT)
        assert wait_until(lambda: sink.stats["hellos_sent"] == 3)  # the probe, 2 re-probes
        state = sink.hand_state()
    finally:
        sink.close()
    assert hand.wait_for(lambda m: m[-1].msg_type == P.MSG_SAFE_POSE, TIMEOUT)
    msgs = hand.snapshot()
    assert {m.version for m in msgs} == {1}
    seqs = [m.seq for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # the probes took no number
    assert hand.reader.errors == {"version": 3}  # what a v1 firmware saw of the probes
    assert state["protocol"] == 1 and state["answering"] is None and state["state"] is None
    assert state["present_deg"] is None and state["last_answer_age_s"] is None


def test_a_v2_hand_that_was_still_booting_is_found_by_a_reprobe(v2_hand):
    hand = v2_hand
    hand.mute()  # reads but does not answer yet, as a board still starting
    sink = SerialHandSink(hand.slave_path, reprobe_s=0.2, reprobes=20)
    sink.open()
    try:
        sink.write(0, pose(0))
        assert hand.wait_for(lambda m: any(x.msg_type == P.MSG_JOINT_TARGETS for x in m))
        assert sink.hand_state()["protocol"] == 1
        hand.mute(False)
        assert wait_until(lambda: sink.hand_state()["protocol"] == 2)
        for i in range(1, 6):
            sink.write(i, pose(i))
            time.sleep(0.02)
        assert hand.wait_for(lambda m: m[-1].version == 2 and m[-1].msg_type in
                             (P.MSG_JOINT_TARGETS, P.MSG_HEARTBEAT), TIMEOUT)
    finally:
        sink.close()


def test_a_hand_that_stops_answering_is_counted_logged_once_and_shown(v2_hand, caplog):
    hand = v2_hand
    sink = open_v2(hand, answer_timeout_s=0.2, log_every_s=60.0)
    try:
        with caplog.at_level(logging.INFO, logger="firmware_bridge.serial_hand"), \
                Streamer(sink):
            assert wait_until(lambda: sink.hand_state()["state"] == "tracking")
            hand.mute()  # it still reads and acts, but says nothing
            assert wait_until(lambda: sink.stats["answer_timeouts"] >= 3)
            silent = sink.hand_state()
            hand.mute(False)
            assert wait_until(lambda: sink.hand_state()["answering"] is True)
            back = sink.hand_state()
    finally:
        sink.close()
    assert silent["answering"] is False and silent["answer_timeouts"] >= 3
    assert silent["protocol"] == 2 and silent["last_answer_age_s"] >= 0.2
    assert 0 <= silent["unanswered"] <= 2
    assert caplog.text.count("not answering") == 1  # once, then rate-limited
    assert "answering again" in caplog.text
    assert back["last_answer_age_s"] < 5.0 and back["answer_timeouts"] >= 3
    expected = {"protocol", "answering", "state", "present_deg", "unanswered",
                "answer_timeouts", "last_answer_age_s"}
    assert expected <= set(back)


def test_a_wrong_clock_baseline_is_resynchronised(v2_hand):
    """A baseline left by a host whose clock ran 5 s ahead: every frame looks stale although
    its answer comes back at once; the sink resyncs and the hand tracks again."""
    hand = v2_hand
    sink = open_v2(hand)
    try:
        sink.write(0, pose(0))
        assert hand.wait_for(lambda m: len(hand.acted) >= 1, TIMEOUT)
        with hand._cond:
            hand.gate.base = (hand.gate.base - 5000) & 0xFFFFFFFF
        n = len(hand.acted)
        with Streamer(sink):
            assert wait_until(lambda: sink.stats["resyncs_sent"] >= 1)
            assert hand.wait_for(lambda m: len(hand.acted) >= n + 5, TIMEOUT)
    finally:
        sink.close()
    assert sink.stats["stale_refused"] >= 1
    assert any(m.msg_type == P.MSG_RESYNC for m in hand.snapshot())


def test_the_safe_pose_still_goes_out_when_the_targets_stop(v2_hand):
    """In v2 too the writer sends the safe pose by itself after stale_s, and the idle
    hellos that follow do not keep the hand's failsafe off."""
    hand = v2_hand
    sink = open_v2(hand, stale_s=0.25, clock_s=0.1)
    try:
        sink.write(0, pose(0))
        assert hand.wait_for(lambda m: any(x.msg_type == P.MSG_SAFE_POSE for x in m), TIMEOUT)
        assert wait_until(lambda: sink.stats["hellos_sent"] >= 4)  # idle clock keep-alives
        assert sink.hand_state()["state"] == "safe_pose"
    finally:
        sink.close()
    assert sink.stats["stale_safe_poses"] == 1
    kinds = [m.msg_type for m in hand.snapshot()]
    after_safe = kinds[kinds.index(P.MSG_SAFE_POSE) + 1:]
    assert set(after_safe) <= {P.MSG_HELLO, P.MSG_SAFE_POSE}


def test_v1_over_a_pty_delivers_the_whole_backlog(pty_hand_cls):
    """The fault v2 fixes, measured: a v1 hand that stops reading gets every frame sent
    meanwhile (the pty holds 20 KiB toward the hand, about 10 s at 50 Hz; out_waiting stays
    0, so the host never discards), the oldest as old as the stop."""
    hand = pty_hand_cls()
    sink = SerialHandSink(hand.slave_path)
    sink.open()
    try:
        with Streamer(sink) as streamer:
            assert hand.wait_for(lambda m: len(m) >= 10, TIMEOUT)
            hand.pause()
            i0, t_stop = streamer.i, time.monotonic()
            assert wait_until(lambda: streamer.i - i0 >= 1.5 * RATE_HZ, 30.0)
            n0, b0 = len(hand.snapshot()), hand.n_bytes
            hand.start_reading()
            t_resume = time.monotonic()
            assert hand.wait_for(lambda m: len(m) > n0 + 0.8 * (streamer.i - i0), TIMEOUT)
            discards = sink.stats["discards"]
    finally:
        sink.close()
    first = hand.snapshot()[n0]
    assert first.msg_type == P.MSG_JOINT_TARGETS
    oldest_index = round((first.joints_deg[0] - 90.0) * 100.0)
    assert oldest_index <= i0 + 2  # the first frame read is one sent as the hand stopped
    assert t_resume - t_stop >= 1.2
    assert hand.n_bytes - b0 >= 39 * 0.8 * 1.5 * RATE_HZ
    assert discards == 1  # only the one at open: the host saw no backlog
