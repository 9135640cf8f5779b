"""Reload on SIGHUP: a new bundle swapped in behind the safe pose, a bad one refused.

Two real bundles (the session's tiny one and a second trained with another seed), a real
``current`` link switched by :func:`edge.bundle.deploy.deploy_bundle`, the daemon in a thread
(with a recording sink and telemetry) or ``trr-edge run`` as a subprocess (``--hand stdout``,
SIGHUP).
The angles after a swap are compared with an offline run of the new bundle over the samples
the daemon read after the swap, so a prediction that mixed windows of both sides, or came
from the old model, would not match.
"""

import importlib.util
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.bundle.deploy import deploy_bundle
from edge.config import load_config
from edge.daemon import Daemon, bundle_identity
from edge.model import Model
from edge.notify import Notifier
from edge.pipeline import Pipeline
from edge.sources.synthetic import SyntheticSource

CONTEXT = 600  # samples in one sequence of the tiny bundles (1.2 s at 500 Hz)


@pytest.fixture(scope="module")
def bundles(tiny_bundle, tmp_path_factory):
    """``{"a": path, "b": path}``: two real bundles whose models differ."""
    from export.bundle_writer import write_bundle
    from export.recordings import read_recording
    from export.train import TrainConfig, save_run, train_model

    d = tmp_path_factory.mktemp("second")
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    cfg = TrainConfig(epochs=1, seed=7)
    # 40 s of the same recording, another seed: a different model in well under a second
    trained = train_model("trr", [(rec.emg[:, :20000], rec.angles[:, :20000])], cfg)
    save_run(trained, d / "run", [rec.name], cfg)
    write_bundle(d / "run", d / "bundle_b")
    return {"a": tiny_bundle / "bundle", "b": d / "bundle_b"}


class RecordingSink:
    """A hand stand-in: what the daemon sent, in order."""

    name = "recorder"

    def __init__(self):
        self.events = []  # (kind, monotonic time, t)

    def open(self):
        pass

    def write(self, t, angles):
        self.events.append(("angles", time.monotonic(), int(t)))

    def safe_pose(self):
        self.events.append(("safe", time.monotonic(), None))

    def close(self):
        self.events.append(("close", time.monotonic(), None))


class TapedSynthetic(SyntheticSource):
    """The live synthetic source, keeping a copy of every sample it delivered."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.tape = []

    def read(self):
        chunk = super().read()
        if chunk.shape[1]:
            self.tape.append(chunk.copy())
        return chunk

    def samples(self):
        return np.concatenate(self.tape, axis=1)


def offline(bundle_dir, emg, step=50):
    """Model output per sample index ``t`` for a fresh pipeline over ``emg`` (as replay)."""
    bundle = load_bundle(bundle_dir)
    out = {}
    pipe = Pipeline(bundle, Model(bundle), step,
                    on_prediction=lambda t, raw, _g: out.__setitem__(int(t), raw.copy()))
    pipe.push(emg)
    return out


def telemetry(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def start(daemon, duration_s=30.0):
    runner = threading.Thread(target=daemon.run, kwargs={"duration_s": duration_s})
    runner.start()
    return runner


def wait_until(predicate, timeout=15.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def device_with(bundle_dir, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle_dir, dev, name="first")
    return dev


def daemon_on(current, source, sink, tele, notifier=None):
    cfg = load_config(None, {"bundle": str(current), "telemetry": str(tele)})
    cfg.guard.max_speed_dps = None
    bundle = load_bundle(cfg.bundle)
    return Daemon(cfg, bundle, Model(bundle), source=source, sink=sink, notifier=notifier)



# ----------------------------------------------------------------------------- the swap


def test_good_bundle_swapped_behind_the_safe_pose_and_new_model_from_fresh_signal(
        bundles, tmp_path, notify_socket):
    path, received = notify_socket
    dev = device_with(bundles["a"], tmp_path)
    src, sink = TapedSynthetic(seed=9), RecordingSink()
    tele_a, tele_b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    d = daemon_on(dev / "current", src, sink, tele_a, Notifier(env={"NOTIFY_SOCKET": path}))
    old_cfg = d.cfg

    def reread():  # what `trr-edge run` does: the config again; here telemetry moves
        cfg = load_config(None, {"bundle": old_cfg.bundle, "telemetry": str(tele_b)})
        cfg.guard.max_speed_dps = None
        return cfg

    d.config_loader = reread
    runner = start(d)
    try:
        assert wait_until(lambda: d.monitor.predictions >= 5)
        deploy_bundle(bundles["b"], dev, name="second")
        t_request = time.monotonic()
        d.request_reload()
        assert wait_until(lambda: d.reloads)
        assert wait_until(lambda: tele_b.exists() and len(telemetry(tele_b)) >= 10)
    finally:
        d.request_stop()
        runner.join(10)
    assert not runner.is_alive()
    (r,) = d.reloads
    assert r["ok"], r
    sha_b = bundle_identity(load_bundle(bundles["b"])).rpartition(" (")[2]
    assert r["bundle"].endswith(sha_b) and "bundles/second (" in r["bundle"]
    swap = r["sample"]

    # the hand: angles of A, then the safe pose, then angles of B only
    ev = [e for e in sink.events if e[0] != "close"]
    first_b = next(i for i, e in enumerate(ev) if e[0] == "angles" and e[2] >= swap)
    last_a = max(i for i, e in enumerate(ev) if e[0] == "angles" and e[2] < swap)
    assert last_a < first_b
    assert any(e[0] == "safe" for e in ev[last_a:first_b]), "no safe pose between the models"
    assert all(e[2] >= swap for e in ev[first_b:] if e[0] == "angles")
    # no sequence mixes windows from before and after the swap: a full one of fresh signal
    assert ev[first_b][2] >= swap + CONTEXT - 1

    # which model made which angles: offline runs over exactly the samples the daemon read
    emg = src.samples()
    want_a = offline(bundles["a"], emg[:, :swap])
    want_b = {t + swap: v for t, v in offline(bundles["b"], emg[:, swap:]).items()}
    rows_a, rows_b = telemetry(tele_a), telemetry(tele_b)
    assert rows_a and all(row["t"] < swap for row in rows_a)
    for row in rows_a:
        assert np.abs(np.array(row["raw"]) - want_a[row["t"]]).max() <= 2e-3
    assert rows_b[0]["t"] == ev[first_b][2]
    for row in rows_b:
        assert np.abs(np.array(row["raw"]) - want_b[row["t"]]).max() <= 2e-3
    # ... and A's model on the same fresh signal would have said something else
    other = offline(bundles["a"], emg[:, swap:])
    assert np.abs(np.array(rows_b[0]["raw"]) - other[rows_b[0]["t"] - swap]).max() > 0.01

    # systemd was told: RELOADING=1 (with MONOTONIC_USEC), then READY=1 with the new bundle
    msgs = [m for _, m in received]
    i = next(i for i, m in enumerate(msgs) if "RELOADING=1" in m.splitlines())
    assert any(line.startswith("MONOTONIC_USEC=") for line in msgs[i].splitlines())
    ready = [m for m in msgs[i + 1:] if "READY=1" in m.splitlines()]
    assert ready and "bundles/second" in ready[0]
    gap = ev[first_b][1] - ev[last_a][1]
    print(f"reload {r['seconds'] * 1000:.0f} ms (requested to done: "
          f"{(ev[first_b][1] - t_request):.2f} s to the first new angle); gap in predictions "
          f"across the swap {gap:.2f} s")


def test_a_second_sighup_during_a_reload_is_not_lost(bundles, tmp_path):
    dev = device_with(bundles["a"], tmp_path)
    d = daemon_on(dev / "current", SyntheticSource(seed=9), RecordingSink(),
                  tmp_path / "t.jsonl")
    loads = []

    def reread():
        loads.append(time.monotonic())
        if len(loads) == 1:
            d.request_reload()  # arrives while the first reload runs
        return load_config(None, {"bundle": str(dev / "current")})

    d.config_loader = reread
    runner = start(d)
    try:
        assert wait_until(lambda: d.ready)
        d.request_reload()
        assert wait_until(lambda: len(d.reloads) >= 2)
    finally:
        d.request_stop()
        runner.join(10)
    assert [r["ok"] for r in d.reloads] == [True, True]


# ----------------------------------------------------------------------------- refusals


def corrupt_copy(bundle_dir, dest):
    shutil.copytree(bundle_dir, dest)
    model = dest / "model.onnx"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))  # the manifest's sha256 no longer matches
    return dest


def test_bad_bundle_refused_old_model_keeps_running(bundles, tmp_path, caplog,
                                                     notify_socket):
    path, received = notify_socket
    dev = device_with(bundles["a"], tmp_path)
    corrupt_copy(bundles["b"], dev / "bundles" / "broken")
    src, sink, tele = TapedSynthetic(seed=9), RecordingSink(), tmp_path / "t.jsonl"
    d = daemon_on(dev / "current", src, sink, tele, Notifier(env={"NOTIFY_SOCKET": path}))
    runner = start(d)
    try:
        assert wait_until(lambda: d.monitor.predictions >= 3)
        os.symlink("bundles/broken", dev / "current.new")
        os.replace(dev / "current.new", dev / "current")
        with caplog.at_level(logging.INFO, logger="edge.daemon"):
            d.request_reload()
            assert wait_until(lambda: d.reloads)
            n = d.monitor.predictions
            assert wait_until(lambda: d.monitor.predictions >= n + 10)
    finally:
        d.request_stop()
        runner.join(10)
    (r,) = d.reloads
    assert not r["ok"]
    assert "model.onnx" in r["message"] and "sha256" in r["message"]
    assert r["bundle"] == bundle_identity(load_bundle(dev / "bundles" / "first"))
    refused = [rec.getMessage() for rec in caplog.records if "reload refused" in
               rec.getMessage()]
    assert refused and "sha256" in refused[0] and "bundles/first" in refused[0]
    assert any("READY=1" in m.splitlines() and "reload refused" in m for _, m in received)
    # the old model ran on, over one unbroken stream (its windows were not reset either)
    want = offline(bundles["a"], src.samples())
    rows = telemetry(tele)
    assert len(rows) >= 13
    for row in rows:
        assert np.abs(np.array(row["raw"]) - want[row["t"]]).max() <= 2e-3
    # the hand went safe for the attempt, then the old model's targets resumed
    kinds = [e[0] for e in sink.events]
    assert "safe" in kinds and "angles" in kinds[kinds.index("safe"):]


@pytest.mark.parametrize(("text", "reported"), [
    ("rate_hz: 12.5\n", "rate 12.5 Hz is not available"),
    ("guard:\n  smoothing: one_euro\n  d_cutoff: 0\n", "guard.d_cutoff"),
    ("rate_hz: [\n", "config"),
    ("guard:\n  safe_pose: [1, 2, 3]\n", "guard.safe_pose has 3 angles"),
], ids=["rate-unservable", "one-euro-zero", "not-yaml", "safe-pose-length"])
def test_bad_config_on_reload_refused_old_one_keeps_running(bundles, tmp_path, caplog, text,
                                                             reported):
    dev = device_with(bundles["a"], tmp_path)
    conf = tmp_path / "config.yaml"
    conf.write_text(f"bundle: {dev / 'current'}\n")
    cfg = load_config(conf)
    bundle = load_bundle(cfg.bundle)
    d = Daemon(cfg, bundle, Model(bundle), source=SyntheticSource(seed=9),
               sink=RecordingSink())
    d.config_loader = lambda: load_config(conf)
    runner = start(d)
    try:
        assert wait_until(lambda: d.monitor.predictions >= 2)
        conf.write_text(f"bundle: {dev / 'current'}\n{text}")
        with caplog.at_level(logging.INFO, logger="edge.daemon"):
            d.request_reload()
            assert wait_until(lambda: d.reloads)
            n = d.monitor.predictions
            assert wait_until(lambda: d.monitor.predictions >= n + 5)
    finally:
        d.request_stop()
        runner.join(10)
    (r,) = d.reloads
    assert not r["ok"] and reported in r["message"], r
    assert d.cfg is cfg and d.step == 50  # the running config is untouched
    assert any("reload refused" in rec.getMessage() and reported in rec.getMessage()
               for rec in caplog.records)


def test_restart_only_keys_are_kept_with_a_warning(bundles, tmp_path, caplog):
    dev = device_with(bundles["a"], tmp_path)
    conf = tmp_path / "config.yaml"
    conf.write_text(f"bundle: {dev / 'current'}\n")
    cfg = load_config(conf)
    bundle = load_bundle(cfg.bundle)
    d = Daemon(cfg, bundle, Model(bundle), source=SyntheticSource(seed=9),
               sink=RecordingSink())
    d.config_loader = lambda: load_config(conf)
    runner = start(d)
    try:
        assert wait_until(lambda: d.monitor.predictions >= 2)
        conf.write_text(f"bundle: {dev / 'current'}\nrate_hz: 20\nhand: stdout\n"
                        "guard:\n  safe_after_ms: 300\n  max_speed_dps: 90\n")
        with caplog.at_level(logging.WARNING, logger="edge.daemon"):
            d.request_reload()
            assert wait_until(lambda: d.reloads)
    finally:
        d.request_stop()
        runner.join(10)
    assert d.reloads[0]["ok"]
    assert d.cfg.rate_hz == 20 and d.step == 25 and d.guard.max_speed == 90
    assert d.cfg.hand == "none" and d.cfg.guard.safe_after_ms == 250  # kept
    text = " ".join(rec.getMessage() for rec in caplog.records)
    assert "hand changed" in text and "guard.safe_after_ms changed" in text
    assert "rate_hz changed" not in text


# ----------------------------------------------------------------------------- systemd


def test_notifier_reloading_message():
    sent = []
    n = Notifier(env={})
    n._address, n.send = "x", lambda m: sent.append(m) or True
    before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert n.reloading("reloading x\ny")
    lines = sent[0].split("\n")
    assert lines[0] == "RELOADING=1" and lines[2] == "STATUS=reloading x y"
    usec = int(lines[1].removeprefix("MONOTONIC_USEC="))
    assert before <= usec <= before + 1_000_000


# ----------------------------------------------------------------------------- the CLI


def test_sighup_to_trr_edge_run_swaps_and_keeps_the_start_flags(bundles, tmp_path):
    """The real command: deploy B with `trr-edge deploy`, SIGHUP, the JSON lines on stdout.

    The config file says 10 Hz, the command line --rate 20; after the reload (the file now
    also moves the telemetry) predictions still come every 25 samples."""
    dev = device_with(bundles["a"], tmp_path)
    conf = tmp_path / "config.yaml"
    tele_a, tele_b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    conf.write_text(f"bundle: {dev / 'current'}\nrate_hz: 10\ntelemetry: {tele_a}\n")
    p = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(conf),
                          "--hand", "stdout", "--rate", "20"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        first = p.stdout.readline()
        assert first.startswith('{"t": 599'), first + p.stderr.read() if p.poll() else first
        lines.append(first)
        deployed = subprocess.run([sys.executable, "-m", "edge.cli", "deploy",
                                   "--bundle", str(bundles["b"]), "--to", str(dev),
                                   "--name", "second"],
                                  capture_output=True, text=True, timeout=60)
        assert deployed.returncode == 0, deployed.stderr
        conf.write_text(f"bundle: {dev / 'current'}\nrate_hz: 10\ntelemetry: {tele_b}\n")
        p.send_signal(signal.SIGHUP)
        end = time.monotonic() + 20
        while time.monotonic() < end and not (tele_b.exists() and len(telemetry(tele_b)) >= 5):
            lines.append(p.stdout.readline())
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    events = [json.loads(x) for x in lines + out.splitlines() if x.strip()]
    swap = next(i for i, e in enumerate(events) if "event" in e)
    assert events[swap] == {"event": "safe_pose"}
    before = [e["t"] for e in events[:swap]]
    after = [e["t"] for e in events[swap:] if "t" in e]
    assert before and len(after) >= 5
    assert set(np.diff(before)) == {25} and set(np.diff(after)) == {25}  # --rate 20 kept
    assert after[0] >= before[-1] + CONTEXT  # a whole fresh sequence after the swap
    assert telemetry(tele_b)[0]["t"] == after[0]
    assert "reloaded in" in err and "bundles/second" in err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------- a real hand


def _pty_hand_cls():
    path = Path(__file__).resolve().parents[1] / "firmware_bridge" / "pty_hand.py"
    spec = importlib.util.spec_from_file_location("_reload_tests_pty_hand", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.PtyHand


def test_a_serial_hand_gets_the_safe_pose_during_the_swap(bundles, tmp_path):
    """A real serial hand on a pty; the reload is made slow (0.6 s, like a large model's
    session) so the hand is seen waiting in its safe pose: it is sent at once, not only by
    the writer's own 250 ms timeout, and no targets come until the new model has a sequence."""
    from firmware_bridge.protocol import MSG_JOINT_TARGETS, MSG_SAFE_POSE

    hand = _pty_hand_cls()()
    dev = device_with(bundles["a"], tmp_path)
    cfg = load_config(None, {"bundle": str(dev / "current"), "hand": f"serial:{hand.slave_path}"})
    bundle = load_bundle(cfg.bundle)
    d = Daemon(cfg, bundle, Model(bundle), source=SyntheticSource(seed=9))

    def slow_reread():
        time.sleep(0.6)
        return load_config(None, {"bundle": str(dev / "current"),
                                  "hand": f"serial:{hand.slave_path}"})

    d.config_loader = slow_reread
    runner = start(d)
    try:
        assert hand.wait_for(lambda ms: [m.msg_type for m in ms].count(MSG_JOINT_TARGETS) >= 3,
                             timeout=15)
        deploy_bundle(bundles["b"], dev, name="second")
        d.request_reload()
        assert wait_until(lambda: d.reloads)
        assert wait_until(lambda: d.pipeline.n_predictions >= 2)
    finally:
        d.request_stop()
        runner.join(10)
        msgs, arrivals = hand.snapshot(), list(hand.arrivals)
        hand.unplug()
    (r,) = d.reloads
    assert r["ok"]
    done = r["started"] + r["seconds"]
    kinds = [m.msg_type for m in msgs]
    i_safe = next(i for i, k in enumerate(kinds)
                  if k == MSG_SAFE_POSE and arrivals[i] >= r["started"])
    assert MSG_JOINT_TARGETS in kinds[:i_safe]
    assert arrivals[i_safe] - r["started"] < 0.12  # at once, not after the 250 ms timeout
    after = [i for i, k in enumerate(kinds) if k == MSG_JOINT_TARGETS and i > i_safe]
    # the new model's first sequence: 1.2 s of signal from after the swap (samples that
    # arrived during the load included), so not before the reload is done either
    assert after and arrivals[after[0]] >= max(done, r["started"] + 1.2 - 0.1)
    assert MSG_JOINT_TARGETS not in kinds[i_safe:after[0]]
