"""``trr-edge``: user errors are one line naming the problem and the fix, no traceback;
outputs are checked first and never replaced without --force."""

import subprocess
import sys

import numpy as np
import pytest
from testkit import user_error

from edge.cli import main as edge_main
from edge.recordings import read_recording, write_recording


def fails(capsys, args, *words):
    """Run ``trr-edge ARGS``; assert a non-zero exit and one error line with ``words``."""
    return user_error(edge_main, capsys, args, *words)


def replay_args(tiny_bundle, out, *extra, inp=None):
    inp = inp or tiny_bundle / "data" / "Subject_01.fif"
    return ["replay", "--bundle", str(tiny_bundle / "bundle"), "--input", str(inp),
            "--out", str(out), *extra]


@pytest.mark.parametrize("rate", ["0", "-5", "nan", "inf"])
def test_replay_rate_must_be_positive_and_finite(tiny_bundle, tmp_path, capsys, rate):
    line = fails(capsys, replay_args(tiny_bundle, tmp_path / "p.npz", f"--rate={rate}"),
                 "--rate")
    assert "defaults" not in line
    assert "positive" in line or "finite" in line


def test_run_rate_zero_names_the_flag(tiny_bundle, capsys):
    line = fails(capsys, ["run", "--bundle", str(tiny_bundle / "bundle"), "--rate", "0",
                          "--duration", "1"], "argument --rate", "10, 20 or 50")
    assert "defaults" not in line


@pytest.mark.parametrize("chunk", ["0", "-3"])
def test_replay_chunk_must_be_positive(tiny_bundle, tmp_path, capsys, chunk):
    # before the check this looped forever (a chunk of 0 samples never finishes)
    fails(capsys, replay_args(tiny_bundle, tmp_path / "p.npz", f"--chunk={chunk}"),
          "--chunk", "at least 1")


def test_replay_input_directory(tiny_bundle, tmp_path, capsys):
    fails(capsys, replay_args(tiny_bundle, tmp_path / "p.npz", inp=tiny_bundle / "data"),
          "is a directory", "file is expected")


def test_replay_empty_fif(tiny_bundle, tmp_path, capsys):
    bad = tmp_path / "empty.fif"
    bad.write_bytes(b"")
    fails(capsys, replay_args(tiny_bundle, tmp_path / "p.npz", inp=bad), str(bad),
          "not a readable FIF recording")


def test_replay_recording_shorter_than_a_sequence(tiny_bundle, tmp_path, capsys):
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    rec.emg, rec.angles, rec.imu = rec.emg[:, :400], rec.angles[:, :400], rec.imu[:, :400]
    rec.annotations = []
    short = write_recording(rec, tmp_path / "short.fif")
    fails(capsys, replay_args(tiny_bundle, tmp_path / "p.npz", inp=short),
          "0.80 s long (400 samples)", "at least 1.20 s")
    assert not (tmp_path / "p.npz").exists()


def test_replay_out_checks(tiny_bundle, tmp_path, capsys):
    fails(capsys, replay_args(tiny_bundle, tmp_path / "pred_noext"), "pred_noext.npz")
    fails(capsys, replay_args(tiny_bundle, tmp_path), "is a directory")
    out = tmp_path / "p.npz"
    out.write_bytes(b"keep")
    fails(capsys, replay_args(tiny_bundle, out), "exists", "--force")
    assert out.read_bytes() == b"keep"
    assert edge_main(replay_args(tiny_bundle, out, "--force")) == 0
    assert f"written to {out}" in capsys.readouterr().out


def test_replay_counts_skipped_windows_over_the_whole_run(tiny_bundle, tmp_path, capsys):
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    rec.emg = rec.emg.copy()
    rec.emg[3, 5000] = 5e5  # one saturated sample in the middle, far from the last chunk
    bad = write_recording(rec, tmp_path / "sat.fif")
    assert edge_main(replay_args(tiny_bundle, tmp_path / "p.npz", inp=bad)) == 0
    out = capsys.readouterr().out
    # the sample and the settle time after it touch several windows of 150 every 50
    skipped = int(out.split("; ")[1].split()[0])
    assert "windows skipped" in out and skipped >= 3


def test_record_playback_keeps_an_existing_output(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "s.csv"
    out.write_text("keep")
    fails(capsys, ["record-playback", "--input", str(tiny_bundle / "data" / "Subject_01.fif"),
                   "--out", str(out)],
          "exists", "--force")
    assert out.read_text() == "keep"
    fails(capsys, ["record-playback", "--input", str(tiny_bundle / "data"), "--out",
                   str(tmp_path / "t.csv")],
          "is a directory")


def test_verbose_after_the_subcommand(tiny_bundle, tmp_path):
    from edge.cli import build_parser

    args = build_parser().parse_args(["-v", "check", "-v", "--bundle", "b"])
    assert (args.verbose, args.verbose_sub) == (1, 1)
    args = build_parser().parse_args(["replay", "-vv", "--bundle", "b", "--input", "i",
                                      "--out", "o.npz"])
    assert args.verbose_sub == 2


def test_leap_hand_without_the_sdk(tiny_bundle):
    # the package is simulated missing: None in sys.modules makes its import fail
    code = ("import sys; sys.modules['dynamixel_sdk'] = None\n"
            "from edge.cli import main\n"
            f"sys.exit(main(['run', '--bundle', {str(tiny_bundle / 'bundle')!r}, "
            "'--hand', 'leap:/dev/null', '--duration', '0.5']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(lines) == 1 and "pip install 'trr-edge[hand]'" in lines[0], r.stderr


def test_a_missing_optional_package_names_its_extra(capsys):
    from edge.cliutil import run

    def needs_mne(_args):
        try:
            raise ModuleNotFoundError("No module named 'mne'", name="mne")
        except ImportError as exc:
            raise RuntimeError("reader unavailable") from exc

    assert run(needs_mne, None, "trr-edge") == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'trr-edge[export]'" in err

    def bug(_args):
        raise RuntimeError("a bug, not a user error")

    with pytest.raises(RuntimeError):
        run(bug, None, "trr-edge")


def test_npz_written_where_reported(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "deep" / "er" / "p.npz"
    assert edge_main(replay_args(tiny_bundle, out)) == 0
    assert f"written to {out}" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["angles"].shape[1] == 15
