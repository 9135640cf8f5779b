"""After a fault, the hand follows the model again: tested by what the hand receives.

Each test runs the real daemon on the live synthetic source, injects one fault and records
every call that reaches the hand (:class:`handkit.HandTape`). It asserts both sides of
invariant 10:

- *safe during*: the safe pose arrives once predictions stop, and no target made from the
  fault's signal (or from a backlog older than the staleness bound) reaches the hand;
- *tracking after*: from a few seconds after the fault, every target equals an offline guarded
  replay of the same signal (same bundle, same guard settings) within a tolerance, and the
  first target after the fault moves from the safe pose at the speed limit.

Before the guard ran on one clock, the reload, NaN, artifact and stall rows held the safe
pose for as long as the sample clock lagged the monotonic one (tens of minutes).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from handkit import (
    SAFE,
    SETTLE_S,
    FaultySynthetic,
    HandTape,
    Running,
    around,
    assert_ramps_from_safe,
    assert_tracks,
    compare_after,
    config,
    first_after,
    offline_guarded,
    synthetic_signal,
    wait_until,
)

from edge.bundle.deploy import deploy_bundle
from edge.model import Model

FS = 500
CONTEXT = 600  # samples behind the first prediction of a fresh pipeline (1.2 s)


@pytest.fixture(scope="module")
def bundle(tiny_bundle):
    return tiny_bundle / "bundle"


@pytest.mark.parametrize("rate", [10, 50])
def test_a_nan_burst_safe_during_then_the_model_again(bundle, rate):
    """0.6 s of NaN on one channel: the safe pose within the timeout, no target while the
    windows hold NaN, then a ramp from the safe pose and the offline angles again."""
    step = FS // rate
    start, stop = 3000, 3300  # 6.0-6.6 s
    cfg = config(bundle, rate_hz=float(rate))
    src, hand = FaultySynthetic({"nan": (start, stop)}, seed=9), HandTape()
    with Running(cfg, src, hand):
        wait_until(lambda: any(e[0] == "angles" and e[2] >= stop + SETTLE_S * FS + 1000
                               for e in hand.events), what="targets well after the burst")
    ev, first = around(hand, start, "during the burst")
    assert sum(1 for e in ev if e[0] == "angles" and e[2] < start) >= 10
    # no window holding NaN made a target: the next one comes from a full sequence after it
    assert first[2] >= stop + 149, first[2]
    assert_ramps_from_safe(first, cfg)
    n = assert_tracks(hand, cfg, bundle, src.samples(), step, stop + int(SETTLE_S * FS))
    assert n >= 10


def test_artifact_windows_safe_during_then_the_model_again(bundle):
    """A 0.6 s cable knock (3 mV on every channel) refused by the artifact gate."""
    start, stop = 3000, 3300
    cfg = config(bundle, **{"potato.threshold_sigma": 3.0})
    src, hand = FaultySynthetic({"knock": (start, stop)}, seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: any(e[0] == "angles" and e[2] >= stop + SETTLE_S * FS + 1000
                               for e in hand.events), what="targets well after the knock")
    assert d.monitor.artifact_windows >= 3
    _, first = around(hand, start, "during the knock")
    assert first[2] >= stop, first[2]
    assert_ramps_from_safe(first, cfg)
    assert_tracks(hand, cfg, bundle, src.samples(), 50, stop + int(SETTLE_S * FS))


@pytest.mark.parametrize("fault", ["silent", "raise"])
def test_a_source_fault_safe_during_then_warm_up_then_the_model_again(bundle, fault):
    """The source silent for 0.6 s (a stall), or its reads raising RuntimeError for 0.6 s (a
    driver's bug, handled as a stall): safe pose, reconnect, 1.2 s of fresh signal, then the
    angles of a pipeline started at the reconnect."""
    start, stop = 3000, 3300
    cfg = config(bundle)
    src, hand = FaultySynthetic({fault: (start, stop)}, seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() and max(hand.targets()) >= start + 4000,
                   what="targets well after the fault")
    assert d.monitor.stalls >= 1
    restart = d.pipeline.base  # the filters and windows restarted here
    assert start <= restart <= start + 100
    _, first = around(hand, restart, "during the fault")
    assert first[2] >= restart + CONTEXT - 1  # warm-up: a full sequence of fresh signal
    assert_ramps_from_safe(first, cfg)
    assert_tracks(hand, cfg, bundle, src.samples(), 50, restart + int(SETTLE_S * FS),
                  start=restart)


@pytest.mark.parametrize("rate", [10, 50])
def test_a_frozen_loop_sends_no_backlog_and_follows_again(bundle, rate):
    """One read blocks 2 s (the loop frozen; the hand's writer would go safe by itself): the
    2 s of signal that come at once afterwards update the windows but make no target, the
    first target ramps from the safe pose in wall time, then the offline angles again."""
    step = FS // rate
    start, stop = 3000, 4000
    cfg = config(bundle, rate_hz=float(rate))
    src, hand = FaultySynthetic({"block": (start, stop)}, seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() and max(hand.targets()) >= stop + SETTLE_S * FS + 500,
                   what="targets well after the frozen loop")
    t_end = src.fault_times["block"][1]
    stale = d.monitor.stale_predictions
    # the backlog's windows, but for those within the bound of its newest sample
    assert stale >= (stop - start - cfg.guard.safe_after_ms / 1000.0 * FS) // step - 5, stale
    # no target made from signal older than the bound when it was sent
    ages = [(e[4] - e[2]) / FS for e in hand.events if e[0] == "angles"]
    print(f"frozen loop at {rate} Hz: {stale} stale predictions not sent; oldest signal "
          f"behind a target {max(ages):.3f} s")
    assert max(ages) <= cfg.guard.safe_after_ms / 1000.0, max(ages)
    first = first_after(hand, t_end)
    assert_ramps_from_safe(first, cfg)
    # the speed limit runs on wall time: the first 0.1 s after the freeze moves at most 36 deg
    early = [e for e in hand.events if e[0] == "angles" and t_end <= e[1] <= first[1] + 0.1]
    for e in early:
        assert np.abs(e[3] - SAFE).max() <= cfg.guard.max_speed_dps * (e[1] - first[1] + 0.1) \
            + cfg.guard.max_speed_dps * 0.1 + 1e-6
    assert_tracks(hand, cfg, bundle, src.samples(), step, stop + int(SETTLE_S * FS))


class FreezesOnce(Model):
    """The model, but the process freezes for 0.6 s inside its 200th answer (a SIGSTOP or a
    swap storm while it computes)."""

    calls, frozen_at = 0, None

    def predict_one(self, seq):
        out = super().predict_one(seq)
        FreezesOnce.calls += 1
        if FreezesOnce.calls == 200:
            FreezesOnce.frozen_at = time.monotonic()
            time.sleep(0.6)
        return out


def test_a_loop_frozen_while_the_model_computes_does_not_send_that_answer(bundle):
    """The answer computed across a 0.6 s freeze is as old as its chunk when it comes back:
    it never reaches the hand; the hand goes safe, ramps from the safe pose, and then gets
    the offline angles again."""
    FreezesOnce.calls, FreezesOnce.frozen_at = 0, None
    cfg = config(bundle)
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand, model=FreezesOnce) as d:
        wait_until(lambda: FreezesOnce.frozen_at is not None, what="the freeze")
        n_at = src.n
        wait_until(lambda: max(hand.targets()) >= n_at + SETTLE_S * FS + 500,
                   what="targets well after the freeze")
    assert d.monitor.stale_predictions >= 1
    before = [e for e in hand.events if e[0] == "angles" and e[1] < FreezesOnce.frozen_at]
    first = first_after(hand, FreezesOnce.frozen_at)
    gap_s = (first[2] - before[-1][2]) / FS
    print(f"frozen inside the model: {d.monitor.stale_predictions} stale predictions not "
          f"sent; the first target after the freeze is {gap_s:.3f} s of signal after the last "
          f"before it")
    # the answer computed across the freeze (one step after the last target) is not sent
    assert gap_s >= 0.6 - cfg.guard.safe_after_ms / 1000.0, gap_s
    assert_ramps_from_safe(first, cfg)
    assert_tracks(hand, cfg, bundle, src.samples(), 50, n_at + int(SETTLE_S * FS))


def test_a_huge_spike_without_the_saturation_check_then_the_model_again(bundle):
    """1e150 µV on every channel for 20 ms with ``stream.saturation_uv: null``: the windows
    that overflow are skipped, the hand goes safe, then follows the offline replay."""
    start, stop = 3000, 3010
    cfg = config(bundle, **{"stream.saturation_uv": None})
    src, hand = FaultySynthetic({"spike": (start, stop)}, seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() and max(hand.targets()) >= stop + 4000,
                   what="targets well after the spike")
    assert d.monitor.skipped_windows > 0
    ev, first = around(hand, start, "over the skipped windows")
    assert all(np.isfinite(e[3]).all() for e in ev if e[0] == "angles")
    assert_tracks(hand, cfg, bundle, src.samples(), 50, stop + int(SETTLE_S * FS) + 1000)


def test_a_failing_hand_driver_is_reopened_and_then_follows_the_model(bundle):
    """Three writes raise OSError: the sink is reopened in the background, and the targets
    that reach the hand afterwards are the offline replay's."""
    cfg = config(bundle)
    cfg.stream.reconnect_min_s = 0.05
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 10, what="targets before the failure")
        hand.fail_next(3)
        wait_until(lambda: sum(e[0] == "error" for e in hand.events) == 3 and
                   d.sink.reopens >= 1, what="the three failures and the reopen")
        n_at = src.n
        wait_until(lambda: max(hand.targets()) >= n_at + SETTLE_S * FS + 500,
                   what="targets after the reopen")
    assert d.sink.errors >= 3
    assert_tracks(hand, cfg, bundle, src.samples(), 50, n_at + int(SETTLE_S * FS))


# ----------------------------------------------------------------------------- reloads


def test_after_a_reload_the_hand_follows_the_new_pipeline(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="first")
    cfg = config(dev / "current")
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 10, what="targets before the reload")
        deploy_bundle(bundle, dev, name="second")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the reload")
        swap = d.reloads[0]["sample"]
        wait_until(lambda: max(hand.targets()) >= swap + CONTEXT + SETTLE_S * FS + 500,
                   what="targets well after the reload")
    assert d.reloads[0]["ok"], d.reloads
    ev, first = around(hand, swap, "between the models")
    assert first[2] >= swap + CONTEXT - 1
    assert_ramps_from_safe(first, cfg)
    after = [e for e in ev if e[0] == "angles" and e[2] >= swap]
    held = sum(1 for e in after if np.all(e[3] == SAFE))
    assert held == 0, f"{held} of {len(after)} targets after the reload were the safe pose"
    assert_tracks(hand, cfg, bundle, src.samples(), 50, swap + CONTEXT + int(SETTLE_S * FS),
                  start=swap)


def test_after_a_refused_reload_the_hand_follows_the_old_model(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="first")
    bad = tmp_path / "bad"
    shutil.copytree(bundle, bad)
    with open(bad / "model.onnx", "r+b") as f:  # fails its sha256
        f.seek(100)
        f.write(b"\x00" * 8)
    cfg = config(dev / "current")
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 10, what="targets before the reload")
        (dev / "current").unlink()
        (dev / "current").symlink_to(bad)
        n_at = src.n
        d.request_reload()
        wait_until(lambda: d.reloads, what="the reload")
        wait_until(lambda: max(hand.targets()) >= n_at + SETTLE_S * FS + 500,
                   what="targets well after the refused reload")
    assert not d.reloads[0]["ok"]
    # the old pipeline ran on through the refusal: the offline replay of the whole stream
    assert_tracks(hand, cfg, bundle, src.samples(), 50, n_at + int(SETTLE_S * FS))


# ----------------------------------------------------------------------------- the command

def _run_cmd(bundle, *args):
    cmd = [sys.executable, "-m", "edge.cli", "run", "--bundle", str(bundle), "--hand", "stdout",
           "--adapt", "0", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


class Lines:
    """The JSON lines of a process's stdout, with their arrival times."""

    def __init__(self, proc):
        self.items = []
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc):
        for line in proc.stdout:
            self.items.append((time.monotonic(), json.loads(line)))

    def targets(self):
        return [(t, m["t"], np.array(m["angles"])) for t, m in self.items if "angles" in m]


@pytest.fixture
def no_gate_config(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text("potato:\n  threshold_sigma: 0\nsynthetic:\n  seed: 9\n")
    return path


def test_sigcont_after_sigstop_sends_no_backlog(bundle, no_gate_config):
    """``trr-edge run`` stopped 2 s (SIGSTOP) and continued: none of the ~100 predictions
    the 2 s backlog allows is sent; the first target after it moves from the safe pose at the
    speed limit; then the offline angles again."""
    proc = _run_cmd(bundle, "--config", str(no_gate_config), "--rate", "50")
    out = Lines(proc)
    try:
        wait_until(lambda: len(out.targets()) >= 50, what="targets before SIGSTOP")
        proc.send_signal(signal.SIGSTOP)
        time.sleep(2.0)  # the fault itself: the process frozen for 2 s
        n_stop = len(out.targets())
        t_cont = time.monotonic()
        proc.send_signal(signal.SIGCONT)
        wait_until(lambda: len(out.targets()) >= n_stop + int(SETTLE_S * 50) + 50,
                   what="targets after SIGCONT")
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err[-2000:]
    got = out.targets()
    # how old the signal behind each target was when it arrived: the synthetic source is
    # paced, so sample t exists at t0 + t / fs; t0 from the freshest target
    t0 = min(arrival - t / FS for arrival, t, _ in got)
    ages = np.array([arrival - t / FS - t0 for arrival, t, _ in got])
    n_before = sum(g[0] < t_cont for g in got)
    after = got[n_before:]
    late = ages[n_before:] > 0.5
    print(f"SIGCONT: {len(after)} targets after it, {int(late.sum())} older than 0.5 s, "
          f"oldest {ages[n_before:].max():.3f} s")
    cfg = config(bundle)
    # No process can rule out being stopped between its last look at the clock and the write
    # itself: then the one target it was writing arrives after SIGCONT. It may be the first,
    # and it is the target the hand was about to get: one speed-limited step (50 Hz) from the
    # last one before the stop. None of the backlog is sent.
    if late[0]:
        step = np.abs(after[0][2] - got[n_before - 1][2]).max()
        assert step <= cfg.guard.max_speed_dps / 50 + 0.01, step
        after, late = after[1:], late[1:]
    assert not late.any(), f"{int(late.sum())} targets older than 0.5 s reached the hand " \
                           "after SIGCONT"
    assert np.abs(after[0][2] - SAFE).max() <= cfg.guard.max_speed_dps * 0.1 + 0.01
    received = {t: a for _, t, a in got}
    emg = synthetic_signal(max(received) + 1, seed=9)
    want = offline_guarded(bundle, cfg, emg, 10)
    from_t = after[0][1] + int(SETTLE_S * FS)
    n, equal, worst = compare_after(received, want, from_t)
    print(f"after SIGCONT: {equal} of {n} targets equal the offline replay ({worst:.4f} deg)")
    assert equal == n, f"{n - equal} of {n} targets differ (max {worst:.3f} deg)"


def test_sighup_to_the_command_the_hand_follows_the_model_again(bundle, tmp_path,
                                                                 no_gate_config):
    """The reported case: ``trr-edge deploy`` then SIGHUP to ``trr-edge run --hand stdout
    --rate 10``; every target after the reload used to be the safe pose."""
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="first")
    proc = _run_cmd(dev / "current", "--config", str(no_gate_config))
    out = Lines(proc)
    try:
        wait_until(lambda: len(out.targets()) >= 10, what="targets before the reload")
        deploy_bundle(bundle, dev, name="second")
        n_hup = len(out.targets())
        proc.send_signal(signal.SIGHUP)
        wait_until(lambda: len(out.targets()) >= n_hup + 12 + int(SETTLE_S * 10),
                   what="targets after the reload")
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err[-2000:]
    assert "reloaded in" in err
    swap = int(err.split("from sample ")[1].split()[0].rstrip(":;,"))
    events = [m for _, m in out.items]
    i_safe = max(i for i, m in enumerate(events[:len(events)]) if m.get("event") == "safe_pose"
                 and i < len(events) - 1)
    after = [m for m in events[i_safe:] if "angles" in m and m["t"] >= swap]
    held = sum(1 for m in after if all(a == SAFE for a in m["angles"]))
    assert held == 0, f"{held} of {len(after)} targets after the reload were the safe pose"
    received = {m["t"]: np.array(m["angles"]) for m in after}
    emg = synthetic_signal(max(received) + 1, seed=9)
    cfg = config(bundle)
    want = {t + swap: v for t, v in offline_guarded(bundle, cfg, emg[:, swap:], 50).items()}
    n, equal, worst = compare_after(received, want, swap + CONTEXT + int(SETTLE_S * FS))
    print(f"after SIGHUP: {len(after)} targets, {held} the safe pose; {equal} of {n} equal "
          f"the offline replay ({worst:.4f} deg)")
    assert equal == n, f"{n - equal} of {n} targets differ (max {worst:.3f} deg)"
