"""The raw-EMG baselines: crnn-raw, crnn-envelope, vemg2pose (training, runs, ONNX, refusals)."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch
from testkit import user_error

from edge.errors import UserError
from edge.features import FeatureSpec
from edge.model import session_options
from edge.rawemg import raw_sequences
from edge.synthetic import synthetic_recording
from export import nets
from export.bundle_writer import check_gru_nodes, export_onnx, write_bundle
from export.cli import main as export_main
from export.emg2pose import synthetic_emg2pose_arrays
from export.train import (
    ARCH_DEFAULTS,
    FeatureMaker,
    TrainConfig,
    labelled_sequences,
    load_run,
    save_run,
    train_model,
    training_settings,
)

KINDS = ("crnn-raw", "crnn-envelope", "vemg2pose")
BAD = ((3000, 3600), (9000, 9400))  # samples whose labels are not valid


@pytest.fixture(scope="module")
def part():
    emg, _, ang = synthetic_recording(seed=6, subject=1, minutes=0.5)
    bad = np.zeros(emg.shape[1], bool)
    for a, b in BAD:
        bad[a:b] = True
    return emg, ang, bad


@pytest.fixture(scope="module")
def trained(part):
    """Each new kind trained for 2 epochs on half a minute, through train_model."""
    return {k: train_model(k, [part], TrainConfig(epochs=2, seed=0)) for k in KINDS}


@pytest.mark.parametrize("kind", KINDS)
def test_training_gives_predictions_on_the_covariance_kinds_targets(trained, part, kind):
    emg, ang, bad = part
    t = trained[kind]
    ends, pred = t.predict(emg)
    trr_ends, _ = FeatureMaker("trr").fit([emg]).sequences(emg)
    np.testing.assert_array_equal(ends, trr_ends)
    assert pred.shape == (len(ends), 15) and np.all(np.isfinite(pred))
    spec = t.maker.spec
    assert t.x_val.shape[1:] == (spec.context, 8) and t.x_val.dtype == np.float32
    assert t.history["epochs_run"] == 2 and not t.maker.recentre
    # the BAD_* targets are left out, and only those
    n_bad = int(bad[ends].sum())
    assert n_bad > 0 and t.history["n_bad"] == n_bad
    seqs = labelled_sequences(t.maker, [part], training=True)
    assert len(seqs.x) == len(ends) - n_bad and not bad[seqs.ends].any()
    assert t.history["n_train"] + t.history["n_val"] < len(seqs.x)  # the validation margin


def test_per_kind_batch_and_learning_rate(trained):
    assert (trained["crnn-raw"].history["batch"], trained["crnn-raw"].history["initial_lr"]) \
        == (512, 2e-4)
    v = trained["vemg2pose"].history
    assert (v["batch"], v["initial_lr"], v["lr"][0]) == (64, 1e-3, 1e-3)
    assert ARCH_DEFAULTS["vemg2pose"] == {"batch": 64, "lr": 1e-3}
    # a configuration that sets them wins
    assert training_settings("vemg2pose", TrainConfig(lr=5e-4, batch=16)) == (16, 5e-4)
    assert training_settings("trr", TrainConfig()) == (256, 2e-4)
    assert training_settings("mlp-tdf", TrainConfig()) == (512, 2e-4)


def test_envelope_and_raw_inputs_differ(trained):
    a, b = trained["crnn-raw"].x_val, trained["crnn-envelope"].x_val
    assert a.shape == b.shape and not np.allclose(a, b, atol=0.1)


@pytest.mark.parametrize("kind", ["crnn-raw", "crnn-envelope"])
def test_per_subject_zscore_uses_the_recordings_own_statistics(part, kind):
    emg = part[0]
    pooled = FeatureMaker(kind).fit([emg])
    own = FeatureMaker(kind, zscore="per-subject").fit([emg])
    _, base = own.sequences(emg)
    _, louder_own = own.sequences(3.0 * emg)  # the filters are linear: a z-score removes gain
    _, louder_pooled = pooled.sequences(3.0 * emg)
    np.testing.assert_allclose(louder_own, base, atol=1e-4)
    assert not np.allclose(louder_pooled, base, atol=0.1)


@pytest.mark.parametrize("kind", KINDS)
def test_save_and_load_run_give_the_same_predictions(trained, part, kind, tmp_path):
    emg = part[0]
    t = trained[kind]
    save_run(t, tmp_path / "run", ["S1"], TrainConfig(epochs=2))
    run, net, (x_val, _) = load_run(tmp_path / "run")
    assert run["kind"] == kind and run["fitted"] is None
    assert run["training"]["n_parameters"] == nets.n_parameters(net)
    np.testing.assert_array_equal(x_val, t.x_val)
    raw = run["raw_input"]
    assert raw["input"] == ("envelope" if kind == "crnn-envelope" else "raw")
    assert raw["context"] == 600
    # everything needed to predict again comes from the run directory
    spec = FeatureSpec.from_dict(run["features"])
    ends, x = raw_sequences(spec, np.asarray(raw["scale"]), emg, raw["input"])
    with torch.no_grad():
        again = net(torch.from_numpy(x)).numpy() * run["y_std"] + run["y_mean"]
    want_ends, want = t.predict(emg)
    np.testing.assert_array_equal(ends, want_ends)
    np.testing.assert_allclose(again, want, atol=1e-4)


def onnx_parity(net, seq_len, n_ch, path, batch=3):
    """Max |ONNX Runtime - PyTorch| in degrees on random input, batches of 1 and ``batch``."""
    module = nets.Degrees(net, np.full(15, 120.0), np.full(15, 25.0)).eval()
    export_onnx(module, seq_len, n_ch, path)
    sess = ort.InferenceSession(str(path), session_options(1),
                                providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).standard_normal((batch, seq_len, n_ch)).astype(np.float32)
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    name = sess.get_inputs()[0].name
    assert sess.get_inputs()[0].shape[1:] == [seq_len, n_ch]
    got = sess.run(None, {name: x})[0]
    one = sess.run(None, {name: x[:1]})[0]
    return max(np.abs(got - want).max(), np.abs(one - want[:1]).max())


@pytest.mark.parametrize(("arch", "fs", "n_ch"), [("crnn", 500.0, 8), ("vemg2pose", 500.0, 8),
                                                  ("crnn", 250.0, 8),
                                                  ("vemg2pose", 2000.0, 16)])
def test_onnx_runtime_matches_pytorch(arch, fs, n_ch, tmp_path):
    seq_len = round(1.2 * fs)  # the context: 600, 300 or 2400 samples
    torch.manual_seed(0)
    net = nets.build(arch, {"n_features": n_ch, "n_joints": 15, "seq_len": seq_len,
                            **({"fs": fs} if arch == "vemg2pose" else {})})
    assert onnx_parity(net, seq_len, n_ch, tmp_path / "m.onnx") <= 1e-4
    if arch == "crnn":
        assert check_gru_nodes(tmp_path / "m.onnx") == 2
        assert net.padded == (fs == 250.0)  # 1.2 s at 250 Hz: conv output below 20 steps


def test_crnn_is_the_papers_architecture():
    net = nets.CRNNNet(8, 15, seq_len=600)
    convs = [m for m in net.convs if isinstance(m, torch.nn.Conv1d)]
    pools = [i for i, m in enumerate(net.convs) if isinstance(m, torch.nn.MaxPool1d)]
    assert [(c.out_channels, c.kernel_size) for c in convs] == [(32, (3,))] * 5
    assert len(pools) == 4 and pools[-1] < list(net.convs).index(convs[-1])
    # 600 -> 598 -> 299 -> 297 -> 148 -> 146 -> 73 -> 71 -> 35 -> 33 steps; windows of 20
    # every 6, the last ending at the newest step
    assert net.conv_len == 33 and net.n_windows == 3
    assert net.index.view(3, 20)[:, -1].tolist() == [20, 26, 32]
    assert (net.gru1.hidden_size, net.gru2.hidden_size, net.dense_in.out_features) == \
        (128, 64, 128)
    assert 200_000 < nets.n_parameters(net) < 300_000


def test_vemg2pose_strides_to_25_hz_and_has_millions_of_parameters():
    big = nets.VEMG2PoseNet(16, 20, seq_len=2400, fs=2000.0)
    small = nets.VEMG2PoseNet(8, 15, seq_len=600, fs=500.0)
    assert big.strides == (10, 8) and small.strides == (5, 4)
    assert big.n_steps == small.n_steps == 12
    assert (big.lstm.hidden_size, big.lstm.num_layers) == (512, 2)
    assert 4e6 < nets.n_parameters(small) < nets.n_parameters(big) < 8e6
    with pytest.raises(ValueError, match="leaves no feature step"):
        nets.VEMG2PoseNet(8, 15, seq_len=300, fs=500.0)


def test_sixteen_channels_at_2_khz_train():
    emg, ang = synthetic_emg2pose_arrays(seed=2, seconds=8.0)
    bad = np.all(np.abs(ang) < 1e-9, axis=0)  # the IK failures, as the reader marks them
    t = train_model("crnn-raw", [(emg, ang, bad)], TrainConfig(epochs=1, seed=0), fs=2000.0)
    assert t.x_val.shape[1:] == (2400, 16)
    ends, pred = t.predict(emg)
    assert ends[0] == 2399 and set(np.diff(ends)) == {200} and pred.shape == (len(ends), 20)
    assert t.net.hparams["seq_len"] == 2400 and t.joint_names[0] == "joint_00"


@pytest.mark.parametrize("kind", KINDS)
def test_augment_is_refused(part, kind):
    with pytest.raises(UserError, match="needs covariance features") as err:
        train_model(kind, [part], TrainConfig(epochs=1), augment="rotate")
    assert "trr, trr-simplified, mlp-cmts" in str(err.value) and kind in str(err.value)
    with pytest.raises(UserError, match="needs covariance features"):
        FeatureMaker(kind).rotated_sequences(part[0], None, 1)


def test_bundle_is_refused(trained, tmp_path, capsys):
    run = save_run(trained["vemg2pose"], tmp_path / "run", ["S1"], TrainConfig(epochs=2))
    with pytest.raises(UserError, match="workstation baseline on raw EMG windows") as err:
        write_bundle(run, tmp_path / "bundle")
    assert "trr, trr-simplified, mlp-cmts" in str(err.value)
    assert not (tmp_path / "bundle").exists()
    line = user_error(export_main, capsys,
                      ["bundle", "--run", str(run), "--out", str(tmp_path / "b")],
                      "vemg2pose", "covariance-feature models")
    assert "raw EMG windows" in line
    env = save_run(trained["crnn-envelope"], tmp_path / "env", ["S1"], TrainConfig(epochs=2))
    user_error(export_main, capsys, ["bundle", "--run", str(env), "--out", str(tmp_path / "b")],
               "crnn-envelope", "EMG envelope windows")
    assert not (tmp_path / "b").exists()
    assert json.loads((run / "run.json").read_text())["kind"] == "vemg2pose"


def test_train_command_takes_any_model_kind(tmp_path, capsys):
    from export.synth import write_synthetic

    data = tmp_path / "data"
    write_synthetic(data, subjects=1, minutes=0.3, seed=2)
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "1",
                        "--model", "crnn-envelope"]) == 0
    assert json.loads((out / "run.json").read_text())["kind"] == "crnn-envelope"
    user_error(export_main, capsys, ["train", "--data", str(data), "--out",
                                     str(tmp_path / "r2"), "--bands", "simplified", "--model",
                                     "mlp-cmts"], "--bands simplified", "leave out --bands")
