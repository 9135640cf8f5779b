"""The learner (``trr-edge learn``): weights in the bundle, a round on kept data, the decision.

Real parts: a real tiny bundle, real kept segments made from its own features and model, the
real deploy, ONNX Runtime, and a real child process as the daemon that records SIGHUP.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.bundle import load_bundle
from edge.bundle.deploy import deploy_bundle
from edge.features import batch_features
from edge.learning import decisions
from edge.learning.keep import DAEMON_FILE, Segment, features_identity, write_segment
from edge.model import Model
from edge.recordings import read_recording
from export.bundle_writer import load_network
from export.learn import Learner, learn

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def window_data(workdir):
    """The tiny bundle's window vectors of its recording and the running model's angles."""
    bundle = load_bundle(workdir / "bundle")
    rec = read_recording(next((workdir / "data").glob("*.fif")))
    ends, feats = batch_features(bundle.spec, bundle.state, rec.emg)
    spec = bundle.spec
    ends = np.asarray(ends, np.int64)
    x = np.asarray(feats, np.float32)
    pred = np.full((len(ends), bundle.n_joints), np.nan, np.float32)
    k = spec.seq_len
    seqs = np.stack([x[i - k + 1:i + 1] for i in range(k - 1, len(ends))])
    pred[k - 1:] = Model(bundle).predict_batched(seqs)
    return bundle, ends, x, pred


def keep(keep_dir, bundle, ends, x, pred, labels, n_segments=3, bad=False):
    """Kept segments of these windows with labels ``labels`` at every window end."""
    keep_dir.mkdir(parents=True, exist_ok=True)
    meta = {"fs": bundle.spec.fs, "hop": bundle.spec.hop, "seq_len": bundle.spec.seq_len,
            "joints": list(bundle.joints.names), "features_sha256": features_identity(bundle),
            "model_sha256": bundle.manifest["files"]["model.onnx"]["sha256"], "delay_ms": 0.0,
            "created": time.time()}
    for i, part in enumerate(np.array_split(np.arange(len(ends)), n_segments)):
        seg = Segment(end=ends[part], x=x[part], valid=np.ones(len(part), bool),
                      adapted=np.zeros(len(part), bool), pred=pred[part],
                      label_t=ends[part].astype(np.float64), label_y=labels[part], meta=meta)
        write_segment(keep_dir / f"seg-{i + 1:06d}.npz", seg)
    if bad:
        (keep_dir / f"seg-{n_segments + 1:06d}.npz").write_bytes(b"not a segment")


def device(tmp_path, workdir, **learn_keys):
    dev = tmp_path / "dev"
    deploy_bundle(workdir / "bundle", dev, name="first")
    cfg = {"bundle": str(dev / "current"),
           "learn": {"keep_dir": str(tmp_path / "keep"), "every_labelled_s": 30,
                     "holdout_s": 15, "epochs": 3, "lr": 3e-3, "margin_deg": 0.2,
                     **learn_keys}}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return dev, path


class FakeDaemon:
    """A real child process that writes one line per SIGHUP it receives."""

    def __init__(self, keep_dir, tmp_path):
        self.log = tmp_path / "hups.txt"
        code = ("import signal, sys, time\n"
                f"log = open({str(self.log)!r}, 'a', buffering=1)\n"
                "signal.signal(signal.SIGHUP, lambda *a: log.write('hup\\n'))\n"
                "print('ready', flush=True)\n"
                "while True: time.sleep(0.05)\n")
        self.proc = subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"
        keep_dir.mkdir(parents=True, exist_ok=True)
        (keep_dir / DAEMON_FILE).write_text(json.dumps({"pid": self.proc.pid}))

    def hups(self):
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            if self.log.exists() and self.log.read_text():
                break
            time.sleep(0.05)
        return self.log.read_text().count("hup") if self.log.exists() else 0

    def stop(self):
        self.proc.kill()
        self.proc.wait()


@pytest.fixture(scope="module")
def windows(tiny_bundle):
    return window_data(tiny_bundle)


def test_network_npz_rebuilds_the_onnx_model(tiny_bundle):
    """golden: the network rebuilt from network.npz gives the bundle's ONNX outputs."""
    bundle = load_bundle(tiny_bundle / "bundle")
    assert bundle.network_path is not None and "network.npz" in bundle.manifest["files"]
    with np.load(bundle.network_path, allow_pickle=False) as z:
        assert all(z[k].dtype == np.float32 for k in z.files if k != "network")
    module, info = load_network(bundle.network_path)
    assert info["arch"] == "trr"
    x = np.random.default_rng(1).normal(size=(64, bundle.spec.seq_len,
                                              bundle.spec.n_features)).astype(np.float32)
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    got = Model(bundle).predict_batched(x)
    assert np.max(np.abs(got - want)) < 1e-4


def test_a_bundle_without_weights_still_loads_and_the_learner_refuses_it(tiny_bundle, tmp_path):
    import shutil

    from edge.bundle import write_manifest

    old = tmp_path / "old"
    shutil.copytree(tiny_bundle / "bundle", old)
    (old / "network.npz").unlink()
    m = json.loads((old / "manifest.json").read_text())
    write_manifest(old, m["versions"], {k: v for k, v in m.items()
                                        if k not in ("files", "schema_version", "versions")})
    assert load_bundle(old).network_path is None  # the device still runs it
    dev = tmp_path / "dev"
    deploy_bundle(old, dev, name="old")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"bundle": str(dev / "current"),
                                   "learn": {"keep_dir": str(tmp_path / "keep")}}))
    with pytest.raises(Exception) as err:
        Learner(cfg).round()
    assert "has no network weights to learn from: re-write it with trr-export bundle --run " \
        "RUN --out DIR (this version)" in str(err.value)


def test_a_worse_candidate_is_rejected(tiny_bundle, windows, tmp_path):
    """Labels = the running model's angles, + 8 deg on the held-out part only: no fine-tune
    on the rest can be better there by the margin; rejected, current unchanged, no SIGHUP."""
    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path, tiny_bundle)
    labels = pred.copy()
    n_hold = int(15 * bundle.spec.fs / bundle.spec.hop)
    labels[-n_hold - 2:] += 8.0
    keep(tmp_path / "keep", bundle, ends, x, pred, labels)
    daemon = FakeDaemon(tmp_path / "keep", tmp_path)
    try:
        before = os.readlink(dev / "current")
        rec = Learner(cfg).round()
        assert rec["event"] == "rejected"
        assert rec["running_ae"] > 7 and rec["candidate_ae"] > 7
        assert rec["running_ae"] - rec["candidate_ae"] < 0.2
        assert "not better by the margin" in rec["why"]
        assert os.readlink(dev / "current") == before
        assert sorted(p.name for p in (dev / "bundles").iterdir()) == ["first"]
        time.sleep(0.3)
        assert daemon.hups() == 0
        events = [r["event"] for r in decisions.read(tmp_path / "keep")]
        assert events == ["trained", "rejected"]
    finally:
        daemon.stop()


def test_a_better_candidate_is_deployed(tiny_bundle, windows, tmp_path):
    """Labels = the running model's angles + 5 deg on every joint: learnable; the candidate
    is deployed, current switched, it loads, the daemon gets its SIGHUP."""
    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path, tiny_bundle)
    keep(tmp_path / "keep", bundle, ends, x, pred, pred + 5.0, bad=True)
    daemon = FakeDaemon(tmp_path / "keep", tmp_path)
    try:
        rec = Learner(cfg).round()
        assert rec["event"] == "deployed", rec
        assert rec["running_ae"] - rec["candidate_ae"] >= 0.2
        target = os.readlink(dev / "current")
        assert target == f"bundles/{rec['bundle']}"
        new = load_bundle(dev / "current")
        assert new.network_path is not None
        learned = new.pipeline["training"]["learned"]
        assert learned["rounds"] == 1 and learned["parent_model_sha256"] == \
            bundle.manifest["files"]["model.onnx"]["sha256"]
        assert new.manifest["files"]["model.onnx"]["sha256"] == rec["candidate"]
        assert new.manifest["parity"]["max_abs_diff_deg"] < 1e-4
        assert daemon.hups() == 1
        assert [r["event"] for r in decisions.read(tmp_path / "keep")] == \
            ["trained", "deployed"]
        # the kept windows of the parent's features still count for the candidate
        again = Learner(cfg)
        got, why = again.data(new)
        assert why is None and got[3] == 0  # nothing new since the round
        assert again.round() is None  # waits for new labelled signal
    finally:
        daemon.stop()


def test_a_noisier_candidate_is_rejected(tiny_bundle, windows, tmp_path):
    """A candidate builder that spoils the fine-tuned weights: worse on the held-out part,
    rejected with both AEs."""
    from export.learn import fine_tune

    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path, tiny_bundle)
    keep(tmp_path / "keep", bundle, ends, x, pred, pred + 5.0)

    def spoiled(*args, **kw):
        cand, info = fine_tune(*args, **kw)
        gen = torch.Generator().manual_seed(3)
        with torch.no_grad():
            for p in cand.net.parameters():
                p.add_(0.5 * torch.randn(p.shape, generator=gen))
        return cand, info

    rec = Learner(cfg, tune=spoiled).round()
    assert rec["event"] == "rejected"
    assert rec["candidate_ae"] > rec["running_ae"] > 4
    assert f"candidate {rec['candidate_ae']:.3f} deg vs running {rec['running_ae']:.3f}" \
        in rec["why"]
    assert os.readlink(dev / "current") == "bundles/first"


def test_a_rolled_back_model_is_not_deployed_again(tiny_bundle, windows, tmp_path):
    """The same data gives the same candidate; once the daemon rolled that model back, a
    learner that makes it again does not deploy it."""
    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path / "a", tiny_bundle)
    keep(tmp_path / "a" / "keep", bundle, ends, x, pred, pred + 5.0)
    first = Learner(cfg).round()
    assert first["event"] == "deployed"
    dev, cfg = device(tmp_path / "b", tiny_bundle)
    keep(tmp_path / "b" / "keep", bundle, ends, x, pred, pred + 5.0)
    # named by its bundle only: the learner finds its model in the device directory
    import shutil

    shutil.copytree(tmp_path / "a" / "dev" / "bundles" / first["bundle"],
                    dev / "bundles" / first["bundle"])
    # as the daemon writes it: the rolled-back bundle's directory, and the one it went back to
    decisions.append(tmp_path / "b" / "keep", "rolled_back",
                     candidate=str(dev / "bundles" / first["bundle"]),
                     restored=str(dev / "bundles" / "first"))
    rec = Learner(cfg).round()
    assert rec["event"] == "rejected" and "rolled back" in rec["why"]
    assert os.readlink(dev / "current") == "bundles/first"


def test_after_a_roll_back_the_candidates_windows_still_count(tiny_bundle, windows, tmp_path):
    """Windows kept while a learned candidate ran carry its features_sha256; rolled back to
    the parent, the learner still reads them (same features, other network)."""
    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path, tiny_bundle)
    keep(tmp_path / "keep", bundle, ends, x, pred, pred + 5.0)
    first = Learner(cfg).round()
    assert first["event"] == "deployed"
    cand = load_bundle(dev / "current")
    os.unlink(dev / "current")
    os.symlink("bundles/first", dev / "current")  # the daemon's roll-back
    # the candidate's windows, kept after the round (later ends)
    later = ends + int(ends.max()) + bundle.spec.hop
    keep(tmp_path / "keep2", cand, later, x, pred, pred + 5.0)
    for i, p in enumerate(sorted((tmp_path / "keep2").glob("seg-*.npz"))):
        p.rename(tmp_path / "keep" / f"seg-{i + 10:06d}.npz")
    got, why = Learner(cfg).data(load_bundle(dev / "current"))
    assert why is None and got[3] == len(got[2]) // 2  # the candidate's half is new


def test_an_int8_bundle_gets_an_int8_candidate(tiny_bundle, windows, tmp_path):
    from export.bundle_writer import write_bundle

    bundle, ends, x, pred = windows
    work = tmp_path / "work"
    work.mkdir()
    write_bundle(tiny_bundle / "run", work / "bundle", quantize="int8")
    dev, cfg = device(tmp_path, work)
    # the same run's features; the segments name this bundle's pipeline.json
    keep(tmp_path / "keep", load_bundle(work / "bundle"), ends, x, pred, pred + 5.0)
    rec = Learner(cfg).round()
    assert rec["event"] == "deployed"
    new = load_bundle(dev / "current")
    assert new.int8_path is not None
    assert new.manifest["int8"]["scheme"] == load_bundle(work / "bundle").manifest["int8"][
        "scheme"]
    q = Model(new, quantized=True).predict_batched(x[None, :10])
    f = Model(new).predict_batched(x[None, :10])
    assert np.max(np.abs(q - f)) < 2.0  # the int8 copy of the new network, not the old one
    old = Model(load_bundle(work / "bundle"), quantized=True).predict_batched(x[None, :10])
    assert np.max(np.abs(q - old)) > 1.0


def run_cli(args, env_extra=None, timeout=300, cwd=ROOT):
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env_extra or {})}
    return subprocess.run([PY, "-m", "edge.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=cwd)


def entry_point_dir(tmp_path, target):
    d = tmp_path / "ep"
    # named as the project: first on the path, it hides the installed one's entry points
    info = d / "trr_edge-0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: trr-edge\nVersion: 0\n")
    (info / "entry_points.txt").write_text(f"[trr_edge.learner]\ntorch = {target}\n")
    return str(d)


def test_cli_without_the_learner_says_which_extra(tmp_path):
    """A learner that cannot be imported (torch absent: here an entry point, first on the
    path, whose module does not exist) is the one line naming the extra."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    ep = entry_point_dir(tmp_path, "no_such_learner_module:learn")
    # run outside the checkout, whose own metadata (an editable install's) would come first
    done = run_cli(["learn", "--config", str(cfg)], {"PYTHONPATH": f"{ep}:{ROOT}"},
                   cwd=tmp_path)
    assert done.returncode != 0
    assert "trr-edge learn needs the learn extra: pip install 'trr-edge[learn]'" in done.stderr
    assert "Traceback" not in done.stderr


def test_cli_bad_inputs_one_line(tiny_bundle, windows, tmp_path):
    ep = entry_point_dir(tmp_path, "export.learn:learn")
    env = {"PYTHONPATH": f"{ROOT}:{ep}"}
    # the config's bundle is a plain directory, not a `current` link
    cfg = tmp_path / "plain.yaml"
    cfg.write_text(yaml.safe_dump({"bundle": str(tiny_bundle / "bundle")}))
    done = run_cli(["learn", "--config", str(cfg), "--once"], env)
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert "is not a 'current' link" in done.stderr
    # keep dir missing: it waits and says so; SIGTERM ends it cleanly
    dev, cfg = device(tmp_path, tiny_bundle, every_labelled_s=10)
    proc = subprocess.Popen([PY, "-m", "edge.cli", "learn", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, **env})
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "waiting:" in line:
            break
    assert "does not exist yet" in lines[-1]
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=30) == 0, rest
    assert "stopped" in rest and "Traceback" not in rest
    # an empty keep dir, then a corrupt segment: named and skipped
    (tmp_path / "keep").mkdir()
    done = run_cli(["learn", "--config", str(cfg), "--once"], env)
    assert done.returncode == 0 and "no kept segments" in done.stderr
    (tmp_path / "keep" / "seg-000001.npz").write_bytes(b"garbage")
    done = run_cli(["learn", "--config", str(cfg), "--once"], env)
    assert done.returncode == 0, done.stderr
    assert "seg-000001.npz cannot be read" in done.stderr and "Traceback" not in done.stderr


def test_learn_once_deploys_without_a_daemon(tiny_bundle, windows, tmp_path, caplog):
    bundle, ends, x, pred = windows
    dev, cfg = device(tmp_path, tiny_bundle)
    keep(tmp_path / "keep", bundle, ends, x, pred, pred + 5.0)
    caplog.set_level("INFO", logger="trr-edge.learn")
    assert learn(cfg, once=True) == 0
    assert "the daemon loads" in caplog.text and "at its next start" in caplog.text
    assert [r["event"] for r in decisions.read(tmp_path / "keep")] == ["trained", "deployed"]


def test_the_learner_imports_no_workstation_extras():
    code = ("import sys, export.learn\n"
            "bad = [m for m in ('mne', 'pyriemann', 'matplotlib', 'sklearn') if m in sys.modules]"
            "\nprint(bad)\n")
    done = subprocess.run([PY, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
