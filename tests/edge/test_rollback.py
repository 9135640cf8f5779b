"""A learner's swap: the adaptation goes on, the live error judges it, a worse one is rolled
back by the daemon itself, and the hand is safe through every swap.

The candidates are copies of the tiny bundle whose network alone differs (its output offset
``y_mean`` moved, the manifest re-hashed): the same pipeline.json, so the same features, as
a learner's candidate. The live error is fed through ``Daemon.live_error`` as the label
collector would; the real daemon runs in a thread on the live synthetic source, with a real
``current`` link switched by :func:`edge.bundle.deploy.deploy_bundle`.
"""

import hashlib
import json
import logging
import os
import shutil

import numpy as np
import onnx
import pytest
from handkit import (
    SETTLE_S,
    FaultySynthetic,
    HandTape,
    Running,
    around,
    assert_ramps_from_safe,
    assert_tracks,
    config,
    wait_until,
)

from edge.bundle import load_bundle
from edge.bundle.deploy import deploy_bundle, deployed_target, switch_current
from edge.daemon import Daemon, bundle_dir, model_sha
from edge.errors import UserError
from edge.learning import decisions
from edge.learning.keep import features_identity
from edge.learning.rollback import RollbackWatch
from edge.model import Model
from edge.pipeline import Pipeline, adapt_options
from edge.sources.synthetic import SyntheticSource
from edge.view.state import DaemonState

FS = 500
CONTEXT = 600  # samples behind the first prediction of a fresh pipeline (1.2 s)
N_JOINTS = 15
RATE = 10.0
PER_S = N_JOINTS * RATE  # labelled angles per labelled second


@pytest.fixture(scope="module")
def bundle(tiny_bundle):
    return tiny_bundle / "bundle"


def with_offset(src, dest, offset):
    """A copy of ``src`` whose network adds ``offset`` degrees to every angle (before the
    guard): same pipeline.json, another model.onnx, the manifest re-hashed."""
    shutil.copytree(src, dest)
    m = onnx.load(str(dest / "model.onnx"))
    init = next(i for i in m.graph.initializer if i.name == "y_mean")
    values = onnx.numpy_helper.to_array(init) + np.float32(offset)
    init.CopyFrom(onnx.numpy_helper.from_array(values.astype(np.float32), "y_mean"))
    onnx.save(m, str(dest / "model.onnx"))
    manifest = json.loads((dest / "manifest.json").read_text())
    data = (dest / "model.onnx").read_bytes()
    manifest["files"]["model.onnx"] = {"sha256": hashlib.sha256(data).hexdigest(),
                                       "bytes": len(data)}
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return dest


@pytest.fixture(scope="module")
def candidates(bundle, tmp_path_factory):
    """``{"worse": +15 deg, "same": +0.001 deg, "near": +3 deg}`` copies of the tiny bundle."""
    d = tmp_path_factory.mktemp("candidates")
    return {"worse": with_offset(bundle, d / "worse", 15.0),
            "same": with_offset(bundle, d / "same", 0.001),
            "near": with_offset(bundle, d / "near", 3.0)}


def learn_config(current, tmp_path, **keys):
    return config(current, **{"learn.keep_dir": str(tmp_path / "keep"),
                              "learn.rollback_after_s": 5.0, "learn.rollback_window_s": 10.0,
                              "learn.rollback_margin": 0.1, **keys})


def feed(d, end, err_deg, seconds, sha):
    """One labelled segment's live error, as the collector reports it."""
    n = int(seconds * PER_S)
    d.live_error(end, err_deg * n, n, sha)


# ----------------------------------------------------------------------------- the judgement


def test_the_watch_judges_by_the_labelled_seconds_either_side():
    w = RollbackWatch(after_s=5, window_s=10, margin=0.1, n_joints=N_JOINTS, rate_hz=RATE)
    assert w.seconds(PER_S * 30) == 30
    # old model: an early bad stretch outside the window, then 10 s of 2 deg
    w.add(1000, 9.0 * PER_S * 20, int(PER_S * 20), "a")
    w.add(2000, 2.0 * PER_S * 10, int(PER_S * 10), "a")
    now, superseded = w.swapped("a", "b", 3000)
    assert now is None and superseded is None
    assert w.poll() is None  # nothing after the swap yet
    w.add(4000, 2.3 * PER_S * 3, int(PER_S * 3), "b")
    assert w.poll() is None  # 3 s < 5 s
    w.add(5000, 2.3 * PER_S * 3, int(PER_S * 3), "b")
    v = w.poll()
    assert v.decision == "rolled_back", v  # 2.3 > 2.0 x 1.1; the 9 deg stretch not counted
    assert v.before == pytest.approx(2.0) and v.after == pytest.approx(2.3)
    assert v.before_s == pytest.approx(10) and v.after_s == pytest.approx(6)
    assert w.pending is None and w.poll() is None

    w.swapped("b", "c", 6000)
    w.add(5900, 2.0 * PER_S * 10, int(PER_S * 10), "b")  # the old model's, reported late
    w.add(7000, 2.1 * PER_S * 6, int(PER_S * 6), "c")
    v = w.poll()
    assert v.decision == "kept", v
    assert v.before == pytest.approx(2.0)  # the late "b" entry is what it is judged against


def test_the_watch_does_not_judge_without_enough_before():
    w = RollbackWatch(after_s=5, window_s=10, margin=0.1, n_joints=N_JOINTS, rate_hz=RATE)
    now, _ = w.swapped("a", "b", 3000)
    assert now.decision == "not judged" and "no labelled signal" in now.why
    assert w.pending is None
    w.add(2000, 2.0 * PER_S * 2, int(PER_S * 2), "a")  # 2 s before: less than after_s
    now, _ = w.swapped("a", "b", 3000)
    assert now is None
    w.add(4000, 9.0 * PER_S * 6, int(PER_S * 6), "b")
    v = w.poll()
    assert v.decision == "not judged" and "only 2 s" in v.why, v
    w.add(4100, 2.0 * PER_S * 8, int(PER_S * 8), "a")
    w.swapped("a", "b", 5000)
    _, superseded = w.swapped("b", "c", 6000)
    assert superseded.decision == "not judged" and "superseded" in superseded.why


def test_switch_current_points_back_and_refuses_what_is_not_deployed(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    deploy_bundle(bundle, dev, name="b")
    assert deployed_target(dev / "current") == (dev, "bundles/b")
    assert switch_current(dev, "bundles/a") == "bundles/b"
    assert os.readlink(dev / "current") == "bundles/a"
    assert not (dev / "current.tmp").exists()
    for bad in ("bundles/missing", "../a", "a"):
        with pytest.raises(UserError, match="not a deployed bundle"):
            switch_current(dev, bad)
    assert os.readlink(dev / "current") == "bundles/a"
    assert deployed_target(bundle) is None


# ----------------------------------------------------------------------------- the daemon


def assert_fresh(hand, cfg):
    """No target reached the hand from signal older than the staleness bound."""
    ages = [(e[4] - e[2]) / FS for e in hand.events if e[0] == "angles"]
    assert max(ages) <= cfg.guard.safe_after_ms / 1000.0, max(ages)


def assert_swap_safe(hand, cfg, at, what):
    """The safe pose between the two models, then a ramp from it, from a full new sequence."""
    ev, first = around(hand, at, what)
    assert first[2] >= at + CONTEXT - 1, (first[2], at)
    assert_ramps_from_safe(first, cfg)


def test_a_swap_that_makes_the_live_error_worse_is_rolled_back(bundle, candidates, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    cfg = learn_config(dev / "current", tmp_path)
    a_dir = os.path.realpath(dev / "bundles" / "a")
    sha_a = model_sha(load_bundle(bundle))
    sha_b = model_sha(load_bundle(candidates["worse"]))
    assert features_identity(load_bundle(bundle)) == \
        features_identity(load_bundle(candidates["worse"]))
    src, hand = FaultySynthetic(seed=9), HandTape()
    settle = CONTEXT + int(SETTLE_S * FS)
    with Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 10, what="targets before the swap")
        feed(d, d.pipeline.n_samples, 4.0, 12.0, sha_a)  # 12 s labelled at 4 deg before
        deploy_bundle(candidates["worse"], dev, name="b")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        swap = d.reloads[0]["sample"]
        assert d.previous["directory"] == a_dir
        wait_until(lambda: max(hand.targets()) >= swap + settle + 500,
                   what="targets of the new model")
        assert not d.rollbacks and not d.swaps  # nothing after the swap: not judged yet
        feed(d, swap + 1000, 8.0, 3.0, sha_b)
        feed(d, swap + 2500, 8.0, 3.0, sha_b)  # 6 s >= rollback_after_s, 8 > 4 x 1.1
        wait_until(lambda: d.rollbacks, what="the rollback")
        back = d.rollbacks[0]["sample"]
        wait_until(lambda: max(hand.targets()) >= back + settle + 500,
                   what="targets after the rollback")
        running = bundle_dir(d.bundle)
    # the link, the running bundle, the log
    assert os.readlink(dev / "current") == "bundles/a"
    assert running == a_dir
    rb = d.rollbacks[0]
    assert rb["link"] and rb["to"] == a_dir
    assert rb["from"] == os.path.realpath(dev / "bundles" / "b")
    assert rb["before"] == pytest.approx(4.0) and rb["after"] == pytest.approx(8.0)
    assert [v.decision for v in d.swaps] == ["rolled_back"]
    recs = [r for r in decisions.read(tmp_path / "keep") if r["event"] == "rolled_back"]
    assert len(recs) == 1 and recs[0]["restored"] == a_dir, recs
    assert recs[0]["candidate"] == os.path.realpath(dev / "bundles" / "b")
    assert recs[0]["model_sha256"] == load_bundle(dev / "bundles" / "b").manifest[
        "files"]["model.onnx"]["sha256"]  # what the learner refuses to deploy again
    assert recs[0]["running_ae"] == pytest.approx(4.0)
    assert recs[0]["candidate_ae"] == pytest.approx(8.0)
    # counted: the summary line and the live view
    assert "learn 0 deployed, 0 rejected, 1 rolled back" in d.monitor.summary()
    assert DaemonState(d)()["learn"]["rolled_back"] == 1
    # the hand: safe through both swaps, never stale, then each model's offline angles
    assert_fresh(hand, cfg)
    assert_swap_safe(hand, cfg, swap, "between A and the worse B")
    assert_swap_safe(hand, cfg, back, "between B and A again")
    emg = src.samples()
    assert_tracks(hand, cfg, candidates["worse"], emg, 50, swap + settle, start=swap,
                  to_t=back)
    assert_tracks(hand, cfg, bundle, emg, 50, back + settle, start=back)


def test_a_swap_that_is_not_worse_is_kept(bundle, candidates, tmp_path, caplog):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    cfg = learn_config(dev / "current", tmp_path)
    sha_a = model_sha(load_bundle(bundle))
    sha_b = model_sha(load_bundle(candidates["same"]))
    src, hand = FaultySynthetic(seed=9), HandTape()
    with caplog.at_level(logging.INFO, logger="edge.daemon"), Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 5, what="targets before the swap")
        feed(d, d.pipeline.n_samples, 4.0, 12.0, sha_a)
        deploy_bundle(candidates["same"], dev, name="b")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        swap = d.reloads[0]["sample"]
        feed(d, swap + 3000, 4.2, 6.0, sha_b)  # 4.2 <= 4 x 1.1
        wait_until(lambda: d.swaps, what="the judgement")
    assert [v.decision for v in d.swaps] == ["kept"], d.swaps
    assert not d.rollbacks
    assert os.readlink(dev / "current") == "bundles/b"
    assert model_sha(d.bundle) == sha_b
    assert "kept: live error 4.20 deg" in caplog.text
    assert decisions.read(tmp_path / "keep") == []


def test_a_reload_without_labels_is_not_judged(bundle, candidates, tmp_path, caplog):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    cfg = learn_config(dev / "current", tmp_path)
    src, hand = FaultySynthetic(seed=9), HandTape()
    with caplog.at_level(logging.INFO, logger="edge.daemon"), Running(cfg, src, hand) as d:
        wait_until(lambda: hand.count() >= 5, what="targets before the swap")
        deploy_bundle(candidates["worse"], dev, name="b")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        sha_b = model_sha(d.bundle)
        feed(d, d.reloads[0]["sample"] + 3000, 50.0, 20.0, sha_b)  # awful, but nothing before
        wait_until(lambda: max(hand.targets()) >= d.reloads[0]["sample"] + CONTEXT + 500,
                   what="targets of the new model")
    assert [v.decision for v in d.swaps] == ["not judged"]
    assert "not judged: no labelled signal before the swap" in caplog.text
    assert not d.rollbacks and model_sha(d.bundle) == sha_b
    assert d.previous is not None  # kept all the same
    assert os.readlink(dev / "current") == "bundles/b"


# ----------------------------------------------------------------------------- the adaptation


def adapted_replay(a_dir, b_dir, cfg, emg, swap, step=50, chunk=10):
    """``{t: raw}`` after the swap of an offline replay: bundle A's pipeline up to ``swap``,
    then B's with A's session adaptation carried over."""
    a, b = load_bundle(a_dir), load_bundle(b_dir)
    pa = Pipeline(a, Model(a), step, **adapt_options(cfg))
    for i in range(0, swap, chunk):
        pa.push(emg[:, i:min(i + chunk, swap)])
    out = {}
    pb = Pipeline(b, Model(b), step, adaptation=pa.release_session(),
                  on_prediction=lambda t, raw, _g: out.__setitem__(int(t) + swap, raw.copy()))
    for i in range(swap, emg.shape[1], chunk):
        pb.push(emg[:, i:i + chunk])
    return out


def telemetry_rows(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_learners_swap_keeps_the_sessions_adaptation(bundle, candidates, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    tele = tmp_path / "tele.jsonl"
    cfg = learn_config(dev / "current", tmp_path, **{"adapt.seconds": 2.0, "adapt.rate": 0.01,
                                                     "telemetry": str(tele)})
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: d.pipeline.adapt_state() == "adapted" and hand.count() >= 20,
                   what="the adaptation")
        before = d.pipeline.adaptation
        drift = before.n_drift_updates
        deploy_bundle(candidates["near"], dev, name="b")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        swap = d.reloads[0]["sample"]
        wait_until(lambda: max(hand.targets()) >= swap + CONTEXT + 1500,
                   what="targets of the new model")
    assert d.reloads[0]["carried"], d.reloads
    assert d.pipeline.adaptation is before and before.n_drift_updates > drift
    rows = [r for r in telemetry_rows(tele) if r["t"] >= swap]
    assert rows and rows[0]["t"] >= swap + CONTEXT - 1
    assert {r["adapt"] for r in rows} == {"adapted"}  # from the new model's first prediction
    want = adapted_replay(bundle, candidates["near"], cfg, src.samples(), swap)
    diffs = [np.abs(np.array(r["raw"]) - want[r["t"]]).max() for r in rows]
    print(f"{len(rows)} predictions after the swap: max |raw - offline carried| "
          f"{max(diffs):.4f} deg")
    assert max(diffs) <= 2e-3, max(diffs)


def test_a_bundle_with_other_features_starts_the_adaptation_over(bundle, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(bundle, other)
    p = json.loads((other / "pipeline.json").read_text())
    p["fitted"]["std"] = (np.asarray(p["fitted"]["std"]) * 1.05).tolist()
    (other / "pipeline.json").write_text(json.dumps(p))
    manifest = json.loads((other / "manifest.json").read_text())
    data = (other / "pipeline.json").read_bytes()
    manifest["files"]["pipeline.json"] = {"sha256": hashlib.sha256(data).hexdigest(),
                                          "bytes": len(data)}
    (other / "manifest.json").write_text(json.dumps(manifest, indent=2))
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="a")
    cfg = learn_config(dev / "current", tmp_path, **{"adapt.seconds": 2.0})
    src, hand = FaultySynthetic(seed=9), HandTape()
    with Running(cfg, src, hand) as d:
        wait_until(lambda: d.pipeline.adapt_state() == "adapted", what="the adaptation")
        deploy_bundle(other, dev, name="b")
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        state = d.pipeline.adapt_state()
    assert d.reloads[0]["ok"] and not d.reloads[0]["carried"], d.reloads
    assert state.startswith("adapting"), state
    assert "the adaptation starts over" in d.reloads[0]["message"]
    # an operator's new model (other features) is not judged by its live error: its first
    # minute is unadapted, so it is not compared with the adapted one before it
    assert d.watch.pending is None


def test_the_learners_decisions_are_logged_once_and_counted(bundle, tmp_path, caplog):
    keep = tmp_path / "keep"
    decisions.append(keep, "rejected", candidate="old-one", why="from before the start")
    cfg = learn_config(bundle, tmp_path)
    b = load_bundle(bundle)
    d = Daemon(cfg, b, Model(b), source=SyntheticSource(seed=9), sink=HandTape())
    assert d.monitor.summary().count("learn 0 deployed, 1 rejected, 0 rolled back") == 1
    for i in range(2):
        decisions.append(keep, "deployed", candidate=f"c{i}", running_ae=4.0, candidate_ae=3.5)
    for i in range(2):
        decisions.append(keep, "rejected", candidate=f"r{i}", why="not better by 0.2 deg")
    with caplog.at_level(logging.INFO, logger="edge.daemon"):
        line = d.monitor.summary()
    assert "| learn 2 deployed, 3 rejected, 0 rolled back" in line, line
    assert "learner: candidate r1 rejected: not better by 0.2 deg" in caplog.text
    assert "learner: candidate c0 deployed (running 4.0 deg, candidate 3.5 deg)" in caplog.text
    assert "old-one" not in caplog.text  # what the log held at the start is counted only
    assert DaemonState(d)()["learn"]["deployed"] == 2


def test_without_a_current_link_the_rollback_is_in_memory_only(bundle, candidates, tmp_path,
                                                               caplog):
    cfg = learn_config(bundle, tmp_path)  # the bundle directory itself, no device link
    sha_a = model_sha(load_bundle(bundle))
    src, hand = FaultySynthetic(seed=9), HandTape()
    with caplog.at_level(logging.INFO, logger="edge.daemon"), Running(cfg, src, hand) as d:
        d.config_loader = lambda: learn_config(candidates["worse"], tmp_path)
        wait_until(lambda: hand.count() >= 5, what="targets before the swap")
        feed(d, d.pipeline.n_samples, 4.0, 12.0, sha_a)
        d.request_reload()
        wait_until(lambda: d.reloads, what="the swap")
        swap = d.reloads[0]["sample"]
        feed(d, swap + 3000, 8.0, 6.0, model_sha(d.bundle))
        wait_until(lambda: d.rollbacks, what="the rollback")
        running = model_sha(d.bundle)
    assert running == sha_a
    assert not d.rollbacks[0]["link"]
    assert "rollback in memory only: the config's bundle" in caplog.text
    assert "in memory only;" in d.rollbacks[0]["message"]
    print(f"swap {d.reloads[0]['seconds'] * 1000:.0f} ms, rollback "
          f"{d.rollbacks[0]['seconds'] * 1000:.0f} ms")
