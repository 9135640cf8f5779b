import subprocess
import sys
import warnings

import mne
import numpy as np
import pytest

from edge.errors import UserError
from export.recordings import list_recordings, read_recording, write_recording
from export.synth import make_recording


def test_roundtrip(tmp_path):
    rec = make_recording(seed=1, subject=3, minutes=0.2)
    path = write_recording(rec, tmp_path / "Subject_03.fif")
    back = read_recording(path)
    assert back.fs == 500.0 and back.name == "Subject_03"
    # FIF stores float32: the µV numbers come back as stored, not rescaled
    np.testing.assert_allclose(back.emg, rec.emg, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(back.angles, rec.angles, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(back.imu, rec.imu, rtol=1e-6, atol=1e-5)
    assert back.joint_names[0] == "Thumb_CMC" and len(back.joint_names) == 15
    assert back.annotations == [(pytest.approx(rec.n_times / 2 / 500), 0.0, "model trained")]
    assert back.annotation_sample() == rec.n_times // 2


def test_plain_mne_reads_synthetic_layout(tmp_path):
    path = write_recording(make_recording(minutes=0.1), tmp_path / "Subject_01.fif")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw = mne.io.read_raw_fif(path, verbose="ERROR")
    assert raw.ch_names[:8] == [f"EMG {i}" for i in range(1, 9)]
    assert raw.get_channel_types(picks=["EMG 1", "Angle 15", "Gyro X"]) == ["emg", "misc", "misc"]
    assert len(raw.ch_names) == 29
    assert raw.info["sfreq"] == 500.0


def test_missing_channels_listed(tmp_path):
    info = mne.create_info(["EEG 1", "EEG 2"], 500.0, "eeg")
    raw = mne.io.RawArray(np.zeros((2, 100)), info, verbose="ERROR")
    path = tmp_path / "other_raw.fif"
    raw.save(path, verbose="ERROR")
    with pytest.raises(UserError, match=r"lacks EMG 1.*It has 2 channels: EEG 1, EEG 2"):
        read_recording(path)


def test_not_a_fif_file(tmp_path):
    bad = tmp_path / "Subject_01.fif"
    bad.write_bytes(b"not a fif")
    with pytest.raises(UserError, match="is not a readable FIF recording"):
        read_recording(bad)
    with pytest.raises(UserError, match="does not exist"):
        read_recording(tmp_path / "nope.fif")


def test_list_recordings(tmp_path):
    with pytest.raises(UserError, match=r"no recordings \(.fif, .hdf5, .h5\)"):
        list_recordings(tmp_path)
    (tmp_path / "notes.txt").write_text("not a recording")
    (tmp_path / "dir.fif").mkdir()
    for s in (1, 2):
        write_recording(make_recording(subject=s, minutes=0.05), tmp_path / f"Subject_0{s}.fif")
    assert [p.stem for p in list_recordings(tmp_path)] == ["Subject_01", "Subject_02"]
    assert [p.stem for p in list_recordings(tmp_path, ["Subject_02"])] == ["Subject_02"]
    with pytest.raises(UserError, match="Subject_09.*available: Subject_01, Subject_02"):
        list_recordings(tmp_path, ["Subject_09"])


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "export.cli", *args], capture_output=True,
                          text=True)


def test_synth_cli_is_deterministic(tmp_path):
    for d in ("a", "b"):
        r = run_cli("synth", "--out", str(tmp_path / d), "--count", "2", "--minutes", "0.1",
                    "--seed", "7", "--offset-ms", "40")
        assert r.returncode == 0, r.stderr
        assert "wrote" in r.stdout
    for s in ("Subject_01", "Subject_02"):
        a = read_recording(tmp_path / "a" / f"{s}.fif")
        b = read_recording(tmp_path / "b" / f"{s}.fif")
        np.testing.assert_array_equal(a.emg, b.emg)
        np.testing.assert_array_equal(a.angles, b.angles)
    other = run_cli("synth", "--out", str(tmp_path / "c"), "--minutes", "0.1", "--seed", "8")
    assert other.returncode == 0
    c = read_recording(tmp_path / "c" / "Subject_01.fif")
    assert not np.array_equal(c.emg, read_recording(tmp_path / "a" / "Subject_01.fif").emg)


@pytest.mark.parametrize("args,msg", [
    (["--count", "0"], "argument --count: must be at least 1, got 0"),
    (["--minutes", "-1"], "argument --minutes: must be greater than 0"),
    (["--count", "two"], "argument --count: expected a whole number, got 'two'"),
    (["--subjects", "2"], "is now --count N"),
])
def test_synth_cli_bad_flags(tmp_path, args, msg):
    r = run_cli("synth", "--out", str(tmp_path), *args)
    assert r.returncode != 0
    assert msg in r.stderr and "Traceback" not in r.stderr
