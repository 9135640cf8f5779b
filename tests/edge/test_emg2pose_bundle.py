"""A 16-channel, 20-joint bundle at 2 kHz, trained on an emg2pose-layout file, runs through
every device path: the workstation's predict, ``trr-edge replay`` and ``trr-edge run`` give the
same angles, and ``check`` refuses what ``run`` refuses (a source of another channel count, a
hand of another joint order)."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("h5py")
pytest.importorskip("torch")

from edge.bundle import load_bundle  # noqa: E402
from edge.endpoints.build import fixed_shapes  # noqa: E402
from edge.recordings import EMG2POSE_JOINT_NAMES, read_recording  # noqa: E402
from export.bundle_writer import write_bundle  # noqa: E402
from export.emg2pose import synthetic_emg2pose  # noqa: E402
from export.train import TrainConfig, save_run, train_model  # noqa: E402


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2p16")
    path = synthetic_emg2pose(d / "user0.hdf5", seed=3, seconds=20.0,
                              ik_fail=((4000, 6000), (30000, 30400)))
    rec = read_recording(path)
    cfg = TrainConfig(epochs=1, seed=0)
    trained = train_model("trr", [(rec.emg, rec.angles, rec.bad_mask())], cfg, fs=rec.fs,
                          joint_names=rec.joint_names)
    run = save_run(trained, d / "run", [rec.name], cfg)
    bundle = write_bundle(run, d / "bundle")
    return d, path, bundle


def cli(*args):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=300)


def test_the_bundle_is_16_channels_20_joints_at_the_file_rate(made):
    _, _, bundle_dir = made
    bundle = load_bundle(bundle_dir)
    assert (bundle.spec.n_channels, bundle.spec.fs) == (16, 2000.0)
    # the paper's 0.3 s windows every 0.1 s, at 2 kHz
    assert (bundle.spec.window, bundle.spec.hop) == (600, 200)
    assert tuple(bundle.joints.names) == EMG2POSE_JOINT_NAMES
    assert bundle.n_joints == 20
    assert "16 ch @ 2000 Hz" in bundle.summary() and "20 joints" in bundle.summary()


def test_replay_equals_predict(made, tmp_path):
    d, path, bundle = made
    p = cli("export.cli", "predict", "--bundle", str(bundle), "--input", str(path), "--out",
            str(tmp_path / "predict.npz"))
    assert p.returncode == 0, p.stderr
    assert "in BAD_* spans" in p.stdout  # the IK failures are not scored
    r = cli("edge.cli", "replay", "--bundle", str(bundle), "--input", str(path), "--out",
            str(tmp_path / "replay.npz"))
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "predict.npz") as a, np.load(tmp_path / "replay.npz") as b:
        assert a["angles"].shape == (len(a["t"]), 20) and len(a["t"]) > 150
        np.testing.assert_array_equal(a["t"], b["t"])
        np.testing.assert_allclose(a["angles"], b["angles"], rtol=0, atol=1e-4)


def test_the_daemon_runs_it_on_the_file(made):
    _, path, bundle = made
    r = cli("edge.cli", "run", "--bundle", str(bundle), "--source", f"replay:{path}",
            "--hand", "stdout", "--duration", "3")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{\"t\"")]
    assert len(lines) >= 10
    assert all(len(x["angles"]) == 20 and np.isfinite(x["angles"]).all() for x in lines)


def test_check_refuses_the_armband_as_run_does(made, tmp_path):
    _, _, bundle = made
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"bundle: {bundle}\nsource: synthetic\n")
    want = "expects 16 EMG channels, the source gives 8"
    c = cli("edge.cli", "check", "--config", str(cfg))
    r = cli("edge.cli", "run", "--config", str(cfg), "--duration", "1")
    for p in (c, r):
        assert p.returncode == 1 and want in p.stderr and "Traceback" not in p.stderr


def test_check_refuses_a_hand_of_another_joint_order(made, tmp_path):
    _, _, bundle = made
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"bundle: {bundle}\nsource: replay:{made[1]}\nhand: serial:/dev/null\n")
    c = cli("edge.cli", "check", "--config", str(cfg))
    assert c.returncode == 1 and "joint order" in c.stderr and "Traceback" not in c.stderr


def test_the_fixed_source_shapes_are_the_sdks():
    sdk = pytest.importorskip("mindrove.board_shim")
    board = int(sdk.BoardIds.MINDROVE_WIFI_BOARD)
    shape = (float(sdk.BoardShim.get_sampling_rate(board)),
             len(sdk.BoardShim.get_emg_channels(board)))
    assert fixed_shapes()["mindrove"] == shape == fixed_shapes()["playback"]
