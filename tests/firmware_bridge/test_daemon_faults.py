"""Every fault ends with the hand safe: the daemon with a real serial hand on a pty.

Each test injects one fault into a running daemon and reads what the emulated hand received
last: a source whose read blocks (the main loop is stuck), a source raising an exception of an
unexpected class, and a bug in the processing path that ends the process.
"""

import logging
import threading
import time

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon
from edge.model import Model
from edge.sources.synthetic import SyntheticSource
from firmware_bridge.protocol import MSG_HEARTBEAT, MSG_JOINT_TARGETS, MSG_SAFE_POSE
from firmware_bridge.serial_hand import SerialHandSink


class ScriptedSource(SyntheticSource):
    """The live synthetic source; after ``after_s`` of streaming, ``fault()`` runs once in a
    read (it may block, or raise)."""

    def __init__(self, after_s, fault, **kw):
        super().__init__(seed=9, **kw)
        self.after_s, self.fault = after_s, fault
        self.t_first = None
        self.fault_at = None
        self.fault_end = None

    def read(self):
        now = time.monotonic()
        self.t_first = self.t_first or now
        if self.fault_at is None and now - self.t_first >= self.after_s:
            self.fault_at = time.monotonic()
            try:
                self.fault()
            finally:
                self.fault_end = time.monotonic()
        return super().read()


class FailingModel:
    """The real model, until prediction ``n`` raises (a bug in the processing path)."""

    def __init__(self, model, n):
        self.model, self.n, self.calls = model, n, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict_one(self, seq):
        self.calls += 1
        if self.calls >= self.n:
            raise RuntimeError("injected bug")
        return self.model.predict_one(seq)


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def daemon(loaded, source, hand, model=None):
    cfg = load_config(None, {"rate_hz": 10})
    cfg.guard.max_speed_dps = None
    cfg.stream.reconnect_min_s = 0.05
    bundle, real_model = loaded
    sink = SerialHandSink(hand.slave_path, heartbeat_s=0.05, stale_s=0.25)
    return Daemon(cfg, bundle, model or real_model, source=source, sink=sink)


def arrivals(hand, kind=None):
    return [t for m, t in zip(hand.snapshot(), hand.arrivals, strict=True)
            if kind is None or m.msg_type == kind]


def test_blocked_source_read_the_writer_sends_the_safe_pose_and_stops_heartbeats(
        loaded, pty_hand_cls):
    hand = pty_hand_cls()
    src = ScriptedSource(after_s=2.2, fault=lambda: time.sleep(2.5))
    d = daemon(loaded, src, hand)
    runner = threading.Thread(target=d.run, kwargs={"duration_s": 6.0})
    runner.start()
    runner.join(20)
    assert not runner.is_alive()
    msgs = list(zip(hand.snapshot(), hand.arrivals, strict=True))
    during = [(m.msg_type, t) for m, t in msgs if src.fault_at <= t < src.fault_end]
    before = [t for m, t in msgs if t < src.fault_at and m.msg_type == MSG_JOINT_TARGETS]
    assert before, "the hand got targets before the read blocked"
    kinds = [k for k, _ in during]
    assert MSG_SAFE_POSE in kinds, "no safe pose while the main loop was blocked"
    i = kinds.index(MSG_SAFE_POSE)
    t_safe = during[i][1]
    # the safe pose follows the last targets after stale_s (0.25 s), give or take a cycle
    assert t_safe - max(before + [t for k, t in during[:i] if k == MSG_JOINT_TARGETS]) < 0.45
    # and nothing after it while blocked: no heartbeat keeps the firmware's failsafe off
    assert kinds[i + 1:] == []
    # and safe on stop (the pty's reader thread may not have read that last frame yet)
    assert hand.wait_for(lambda m: m[-1].msg_type == MSG_SAFE_POSE, 3.0)
    hand.close()


def test_unexpected_source_exception_is_a_stall_hand_safe_then_resumes(loaded, pty_hand_cls,
                                                                       caplog):
    hand = pty_hand_cls()

    def boom():
        raise RuntimeError("driver bug")

    src = ScriptedSource(after_s=2.0, fault=boom)
    d = daemon(loaded, src, hand)
    with caplog.at_level(logging.ERROR, logger="edge.daemon"):
        assert d.run(duration_s=5.5) == 0
    assert "unexpected RuntimeError" in caplog.text and "Traceback" in caplog.text
    msgs = list(zip(hand.snapshot(), hand.arrivals, strict=True))
    safe = [t for m, t in msgs if m.msg_type == MSG_SAFE_POSE and t >= src.fault_at]
    assert safe and safe[0] - src.fault_at < 0.5
    resumed = [t for m, t in msgs if m.msg_type == MSG_JOINT_TARGETS and t > safe[0]]
    assert resumed, "predictions resume after the source recovered"
    assert hand.wait_for(lambda m: m[-1].msg_type == MSG_SAFE_POSE, 3.0)  # safe on stop
    hand.close()


def test_a_bug_in_the_processing_path_sends_the_safe_pose_before_the_process_ends(
        loaded, pty_hand_cls, caplog):
    hand = pty_hand_cls()
    src = ScriptedSource(after_s=1e9, fault=lambda: None)
    d = daemon(loaded, src, hand, model=FailingModel(loaded[1], n=6))
    with caplog.at_level(logging.CRITICAL, logger="edge.daemon"), \
            pytest.raises(RuntimeError, match="injected bug"):
        d.run(duration_s=10.0)
    assert "hand to its safe pose" in caplog.text
    assert hand.wait_for(lambda m: m and m[-1].msg_type == MSG_SAFE_POSE, 3.0)
    kinds = [m.msg_type for m in hand.snapshot()]
    assert kinds.count(MSG_JOINT_TARGETS) >= 4
    assert kinds[-1] == MSG_SAFE_POSE and MSG_HEARTBEAT not in kinds[kinds.index(MSG_SAFE_POSE):]
    assert np.isfinite([m.joints_deg for m in hand.snapshot()
                        if m.msg_type == MSG_JOINT_TARGETS]).all()
    hand.close()
