"""Workstation path end to end: synth -> train -> bundle -> predict, and bundle integrity."""

import json
import logging
import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from edge.bundle import BundleError, load_bundle, write_manifest
from edge.cli import main as edge_main
from edge.model import Model
from export import nets
from export.bundle_writer import ExportError, check_gru_nodes, write_bundle
from export.cli import main as export_main
from export.evaluate import metrics
from export.recordings import read_recording
from export.synth import write_synthetic
from export.train import TrainConfig, load_run, train_model


def cli(module, *args):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """One small end-to-end run through the command line (few epochs, 1.5 minutes of data)."""
    d = tmp_path_factory.mktemp("e2e")
    write_synthetic(d / "data", subjects=1, minutes=1.5, seed=5)
    r = cli("export.cli", "train", "--data", str(d / "data"), "--out", str(d / "run"),
            "--epochs", "2", "--seed", "1")
    assert r.returncode == 0, r.stderr
    assert "epoch   1/2" in r.stdout and "val" in r.stdout
    r = cli("export.cli", "bundle", "--run", str(d / "run"), "--out", str(d / "bundle"),
            "--int8")
    assert r.returncode == 0, r.stderr
    assert "linear_before_reset=1" in r.stdout and "parity" in r.stdout
    return d


def test_predict_writes_angles_and_sample_index(workdir):
    out = workdir / "pred.npz"
    r = cli("export.cli", "predict", "--bundle", str(workdir / "bundle"), "--input",
            str(workdir / "data" / "Subject_01.fif"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    with np.load(out) as z:
        angles, t = z["angles"], z["t"]
    n_times = read_recording(workdir / "data" / "Subject_01.fif").n_times
    assert angles.shape == (len(t), 15) and angles.dtype == np.float32
    assert t[0] == 599 and np.all(np.diff(t) == 50) and t[-1] <= n_times - 1
    assert np.all(np.isfinite(angles))
    # degrees, around the training range of interior angles
    assert 60 < angles.mean() < 200


def test_onnx_runtime_matches_pytorch_on_real_sequences(workdir):
    run, net, (x_val, _) = load_run(workdir / "run")
    module = nets.Degrees(net, run["y_mean"], run["y_std"]).eval()
    bundle = load_bundle(workdir / "bundle")
    model = Model(bundle)
    with torch.no_grad():
        want = module(torch.from_numpy(x_val)).numpy()
    np.testing.assert_allclose(model.predict_batched(x_val), want, rtol=0, atol=1e-4)
    np.testing.assert_allclose(model.predict_one(x_val[3]), want[3], rtol=0, atol=1e-4)
    assert bundle.manifest["parity"]["max_abs_diff_deg"] <= 1e-4


def test_int8_model_recorded_in_manifest(workdir):
    bundle = load_bundle(workdir / "bundle")
    q = bundle.manifest["int8"]
    assert q["file"] == "model.int8.onnx" and q["n_sequences"] > 0
    assert 0 <= q["mean_abs_diff_deg"] <= q["max_abs_diff_deg"] < 5.0
    # measured where it was written, and read back per platform (tests/export/test_int8.py)
    (here,) = bundle.int8_deltas
    assert here.machine == q["platforms"][0]["machine"] and here.onnxruntime
    assert here.max_abs_diff_deg == q["max_abs_diff_deg"]
    assert q["scheme"]["reduce_range"] is True
    x = np.load(workdir / "run" / "validation.npz")["x"][:16]
    a = Model(bundle, quantized=True).predict(x)
    b = Model(bundle).predict(x)
    assert np.abs(a - b).max() == pytest.approx(np.abs(a - b).max())  # finite
    assert not np.array_equal(a, b)  # really a different (quantised) model


def test_gru_check_rejects_linear_before_reset_zero(workdir, tmp_path):
    m = onnx.load(str(workdir / "bundle" / "model.onnx"))
    grus = [n for n in m.graph.node if n.op_type == "GRU"]
    assert len(grus) == 2
    assert check_gru_nodes(workdir / "bundle" / "model.onnx") == 2
    for a in grus[1].attribute:
        if a.name == "linear_before_reset":
            a.i = 0
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(ExportError, match="linear_before_reset=0"):
        check_gru_nodes(bad)


def test_pipeline_spec_contents(workdir):
    p = json.loads((workdir / "bundle" / "pipeline.json").read_text())
    assert p["schema_version"] == 2
    f = p["features"]
    assert f["fs"] == 500 and f["n_channels"] == 8 and f["window"] == 150
    assert f["hop"] == 50 and f["seq_len"] == 10 and len(f["band_sos"]) == 3
    assert np.asarray(p["fitted"]["reference_invsqrt"]).shape == (3, 8, 8)
    assert p["joints"]["names"][0] == "Thumb_CMC" and p["joints"]["units"] == "degrees"
    assert all(lo < hi for lo, hi in zip(p["joints"]["lower"], p["joints"]["upper"],
                                           strict=True))
    m = json.loads((workdir / "bundle" / "manifest.json").read_text())
    assert set(m["files"]) == {"model.onnx", "model.int8.onnx", "pipeline.json",
                           "network.npz"}
    assert {"torch", "onnxruntime", "numpy", "trr-edge"} <= set(m["versions"])


@pytest.fixture
def bundle_copy(workdir, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(workdir / "bundle", dst)
    return dst


def test_tampered_model_refused(bundle_copy):
    f = bundle_copy / "model.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="model.onnx.*does not match its sha256"):
        load_bundle(bundle_copy)


def test_truncated_model_refused(bundle_copy):
    f = bundle_copy / "model.onnx"
    f.write_bytes(f.read_bytes()[:1000])
    with pytest.raises(BundleError, match="model.onnx.*truncated"):
        load_bundle(bundle_copy)


def test_truncated_manifest_refused(bundle_copy):
    f = bundle_copy / "manifest.json"
    f.write_text(f.read_text()[:50])
    with pytest.raises(BundleError, match="not valid JSON.*truncated"):
        load_bundle(bundle_copy)


def test_missing_file_refused(bundle_copy):
    (bundle_copy / "pipeline.json").unlink()
    with pytest.raises(BundleError, match="missing pipeline.json"):
        load_bundle(bundle_copy)


def test_unknown_schema_refused(bundle_copy):
    p = json.loads((bundle_copy / "pipeline.json").read_text())
    p["schema_version"] = 99
    (bundle_copy / "pipeline.json").write_text(json.dumps(p))
    write_manifest(bundle_copy, {})  # consistent hashes: only the schema is wrong
    with pytest.raises(BundleError, match="schema version 99"):
        load_bundle(bundle_copy)


def test_source_mismatch_refused(workdir):
    b = load_bundle(workdir / "bundle")
    b.check_source(500.0, 8)
    with pytest.raises(BundleError, match="expects 8 EMG channels, the source gives 16"):
        b.check_source(500.0, 16)
    with pytest.raises(BundleError, match="expects 500 Hz, the source gives 2000 Hz"):
        b.check_source(2000.0, 8)


def test_check_command(workdir, bundle_copy, capsys):
    assert edge_main(["check", "--bundle", str(workdir / "bundle")]) == 0
    out = capsys.readouterr().out
    assert "8 ch @ 500 Hz" in out and "verified" in out
    (bundle_copy / "model.int8.onnx").write_bytes(b"junk")
    bad = cli("edge.cli", "check", "--bundle", str(bundle_copy))  # the real console path
    assert bad.returncode == 1
    assert "model.int8.onnx" in bad.stderr and "Traceback" not in bad.stderr
    assert edge_main(["check", "--bundle", str(bundle_copy / "nope")]) == 1
    assert "not a directory" in capsys.readouterr().err


def test_training_is_deterministic_for_a_seed(workdir):
    rec = read_recording(workdir / "data" / "Subject_01.fif")
    part = [(rec.emg[:, :20000], rec.angles[:, :20000])]
    cfg = TrainConfig(epochs=1, seed=3)
    a = train_model("trr-simplified", part, cfg)
    b = train_model("trr-simplified", part, cfg)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    c = train_model("trr-simplified", part, TrainConfig(epochs=1, seed=4))
    assert not torch.equal(a.net.dense_in.weight, c.net.dense_in.weight)


def test_evaluate_writes_report(workdir, tmp_path):
    r = cli("export.cli", "evaluate", "--data", str(workdir / "data"), "--protocol", "intra",
            "--folds", "2", "--epochs", "1", "--models", "trr-simplified,mlp-tdf",
            "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    report = (tmp_path / "rep" / "report.md").read_text()
    for name in ("trr-simplified", "mlp-tdf", "mean", "Index_PIP"):
        assert name in report
    rows = (tmp_path / "rep" / "results.csv").read_text().splitlines()
    assert rows[0].startswith("protocol,model,subject,metric,overall,Thumb_CMC")
    assert len(rows) == 1 + 3 * 2  # 3 models x (nmse, mae)
    assert (tmp_path / "rep" / "per_joint.png").stat().st_size > 1000


def test_metrics():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 3)) * [1, 2, 3]
    assert np.allclose(metrics(y, y)["nmse"], 0)
    assert np.allclose(metrics(np.broadcast_to(y.mean(0), y.shape), y)["nmse"], 1)
    assert np.allclose(metrics(y + 2, y)["mae"], 2)


@pytest.mark.parametrize("args,msg", [
    (["train", "--data", "{tmp}/none", "--out", "{tmp}/r"], "does not exist"),
    (["bundle", "--run", "{tmp}", "--out", "{tmp}/b"], "not a training run"),
    (["train", "--data", "{data}", "--subjects", "Subject_07", "--out", "{tmp}/r"],
     "no recording for Subject_07"),
    (["predict", "--bundle", "{tmp}", "--input", "{data}/Subject_01.fif", "--out", "{tmp}/p.npz"],
     "no manifest.json"),
])
def test_bad_cli_input(workdir, tmp_path, capsys, args, msg):
    args = [a.format(tmp=tmp_path, data=workdir / "data") for a in args]
    assert export_main(args) == 1
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err


def test_leave_one_subject_out_protocol(tmp_path):
    write_synthetic(tmp_path / "data", subjects=3, minutes=0.8, seed=2)
    out = tmp_path / "loso"
    assert export_main(["evaluate", "--data", str(tmp_path / "data"), "--protocol", "loso",
                        "--epochs", "1", "--models", "trr-simplified", "--out", str(out)]) == 0
    rows = (out / "results.csv").read_text().splitlines()[1:]
    subjects = {r.split(",")[2] for r in rows}
    assert subjects == {"Subject_01", "Subject_02", "Subject_03"}
    assert {r.split(",")[1] for r in rows} == {"trr-simplified", "mean"}
    assert "leave-one-subject-out" in (out / "report.md").read_text()


def test_a_bundle_the_disk_refuses_is_one_line_and_leaves_nothing(tiny_bundle, tmp_path,
                                                                   capsys, monkeypatch):
    import errno

    import export.bundle_writer

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export.bundle_writer, "write_manifest", full)
    out = tmp_path / "b"
    code = export_main(["bundle", "--run", str(tiny_bundle / "run"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "is full" in err and "trr-export bundle --run" in err
    assert not out.exists() and not list(tmp_path.glob(".bundle-*"))


def test_bundling_an_unfinished_run_warns(tiny_bundle, tmp_path, caplog):
    """A run still "in progress" or "interrupted" is a real model (its best epoch so far):
    ``bundle`` freezes it, and says so with the command that finishes it."""
    run = tmp_path / "run"
    shutil.copytree(tiny_bundle / "run", run)
    doc = json.loads((run / "run.json").read_text())
    doc["training"]["status"] = "interrupted"
    (run / "run.json").write_text(json.dumps(doc))
    with caplog.at_level(logging.WARNING):
        write_bundle(run, tmp_path / "bundle")
    assert f"run {run} is interrupted" in caplog.text
    assert f"trr-export train --resume {run}" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        write_bundle(tiny_bundle / "run", tmp_path / "bundle2")
    assert "is interrupted" not in caplog.text and "in progress" not in caplog.text
