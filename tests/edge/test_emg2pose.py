"""emg2pose HDF5 recordings: the layout round trip, BAD_ik spans over IK failures, the reader
chosen by content (not by name), and clear errors for files of neither format."""

import numpy as np
import pytest

pytest.importorskip("h5py")
import h5py  # noqa: E402
from testkit import user_error  # noqa: E402

from edge.cli import main as edge_main  # noqa: E402
from edge.errors import UserError  # noqa: E402
from edge.recordings import (  # noqa: E402
    EMG2POSE_JOINT_NAMES,
    IK_ANNOTATION,
    read_recording,
    write_recording,
)
from export.cli import main as export_main  # noqa: E402
from export.emg2pose import synthetic_emg2pose, synthetic_emg2pose_arrays  # noqa: E402
from export.synth import make_recording  # noqa: E402

SPANS = ((100, 140), (900, 905), (5990, 6000))  # the last one runs to the end


@pytest.fixture(scope="module")
def e2p(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2p")
    emg, angles = synthetic_emg2pose_arrays(seed=3, seconds=3.0, fs=2000.0, ik_fail=SPANS)
    path = synthetic_emg2pose(d / "u03_right.hdf5", seed=3, seconds=3.0, fs=2000.0,
                              ik_fail=SPANS)
    return path, emg, angles


def one_line(exc_info, *words):
    msg = str(exc_info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_round_trip(e2p):
    path, emg, angles = e2p
    rec = read_recording(path)
    assert rec.emg.shape == (16, 6000) and rec.angles.shape == (20, 6000)
    np.testing.assert_allclose(rec.emg, emg.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_allclose(rec.angles, angles * 180.0 / np.pi, rtol=1e-12)
    assert rec.fs == 2000.0
    assert rec.joint_names == EMG2POSE_JOINT_NAMES and len(rec.joint_names) == 20
    assert rec.joint_names[:4] == ("THUMB_CMC_FE", "THUMB_CMC_AA", "THUMB_MCP_FE",
                                   "THUMB_IP_FE")
    assert rec.meta == {"user": "synthetic03", "session": "synthetic_session",
                        "stage": "synthetic_stage", "side": "right", "start_time": 1.7e9}
    assert rec.name == "u03_right"
    # the second 8 channels are a mixing of the first, not copies
    assert not np.allclose(rec.emg[8:], rec.emg[:8])


def test_bad_ik_spans_exactly_over_all_zero_rows(e2p):
    path, _, angles = e2p
    rec = read_recording(path)
    bad = [(round(o * rec.fs), round((o + d) * rec.fs)) for o, d, desc in rec.annotations
           if desc == IK_ANNOTATION]
    assert bad == [tuple(s) for s in SPANS]
    expected = np.zeros(rec.n_times, bool)
    for a, b in SPANS:
        expected[a:b] = True
    np.testing.assert_array_equal(rec.bad_mask(), expected)
    # the generator itself never makes an all-zero row: the mask comes from the zeroed spans
    assert (np.abs(angles) < 1e-6).all(axis=0).sum() == expected.sum()


def test_attributes_on_the_dataset_are_read_too(tmp_path):
    path = tmp_path / "on_dataset.hdf5"
    n = 50
    data = np.zeros(n, [("time", "<f8"), ("emg", "<f4", (16,)), ("joint_angles", "<f8", (20,))])
    data["joint_angles"] = 0.1
    with h5py.File(path, "w") as f:
        ds = f.create_group("emg2pose").create_dataset("timeseries", data=data)
        ds.attrs.update({"sample_rate": 1000.0, "num_channels": 16, "user": b"u1",
                         "session": "s", "stage": "st", "side": "left"})
    rec = read_recording(path)
    assert rec.fs == 1000.0 and rec.meta["user"] == "u1" and rec.meta["side"] == "left"
    assert rec.annotations == []


def test_hdf5_named_fif_is_read_as_emg2pose(e2p, tmp_path):
    path, _, _ = e2p
    disguised = tmp_path / "Subject_99.fif"
    disguised.write_bytes(path.read_bytes())
    rec = read_recording(disguised)
    assert rec.emg.shape[0] == 16 and rec.joint_names == EMG2POSE_JOINT_NAMES


def test_fif_named_h5_is_read_as_fif(tmp_path):
    src = make_recording(subject=1, minutes=0.05)
    fif = write_recording(src, tmp_path / "Subject_01.fif")
    disguised = tmp_path / "Subject_01.h5"
    disguised.write_bytes(fif.read_bytes())
    rec = read_recording(disguised)
    assert rec.emg.shape == (8, src.n_times) and rec.angles.shape == (15, src.n_times)
    assert rec.meta == {}


def test_neither_format_names_both(tmp_path):
    bad = tmp_path / "noise.h5"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(UserError) as exc_info:
        read_recording(bad)
    one_line(exc_info, str(bad), "FIF", "emg2pose HDF5", "write it again")


def test_hdf5_without_the_group(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("something", data=np.zeros(3))
    with pytest.raises(UserError) as exc_info:
        read_recording(path)
    one_line(exc_info, str(path), "no 'emg2pose' group", "something", "write_emg2pose")


def test_hdf5_with_wrong_joint_count(tmp_path):
    path = tmp_path / "j15.h5"
    data = np.zeros(10, [("time", "<f8"), ("emg", "<f4", (16,)), ("joint_angles", "<f8", (15,))])
    with h5py.File(path, "w") as f:
        f.create_group("emg2pose").create_dataset("timeseries", data=data)
        f["emg2pose"].attrs["sample_rate"] = 2000.0
    with pytest.raises(UserError) as exc_info:
        read_recording(path)
    one_line(exc_info, "joint_angles", "(10, 15)", "20")


fails = user_error  # fails(main, capsys, args, *words)


def test_replay_refuses_16_channels_with_an_8_channel_bundle(tiny_bundle, e2p, tmp_path,
                                                             capsys):
    path, _, _ = e2p
    assert path.suffix in (".h5", ".hdf5")  # replay takes emg2pose files under their own name
    fails(edge_main, capsys, ["replay", "--bundle", str(tiny_bundle / "bundle"), "--input",
                              str(path), "--out", str(tmp_path / "p.npz")],
          "expects 8 EMG channels", "gives 16")


def test_predict_refuses_16_channels_with_an_8_channel_bundle(tiny_bundle, e2p):
    from export.predict import predict_recording

    path, _, _ = e2p
    with pytest.raises(UserError) as exc_info:
        predict_recording(tiny_bundle / "bundle", path)
    one_line(exc_info, "expects 8 EMG channels", "gives 16")


def test_predict_cli_refuses_an_emg2pose_recording_in_one_line(tiny_bundle, e2p, tmp_path,
                                                               capsys):
    path, _, _ = e2p
    fails(export_main, capsys, ["predict", "--bundle", str(tiny_bundle / "bundle"), "--input",
                                str(path), "--out", str(tmp_path / "p.npz")],
          "expects 8 EMG channels", "gives 16")
    assert not (tmp_path / "p.npz").exists()
