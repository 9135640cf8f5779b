"""``trr-export``: user errors are one line naming the problem and the fix, no traceback;
outputs are checked before the work and never replaced without --force."""

import numpy as np
import pytest
from testkit import user_error

from export.cli import main as export_main
from export.recordings import read_recording, write_recording
from export.synth import make_recording


def fails(capsys, args, *words):
    """Run ``trr-export ARGS``; assert a non-zero exit and one error line with ``words``."""
    return user_error(export_main, capsys, args, *words)


@pytest.fixture(scope="module")
def short_rec(tmp_path_factory):
    """A recording of 0.6 s, shorter than one 1.2 s sequence."""
    d = tmp_path_factory.mktemp("short")
    return write_recording(make_recording(subject=1, minutes=0.01), d / "Subject_01.fif")


def pred(tiny_bundle, inp, out, *extra):
    return ["predict", "--bundle", str(tiny_bundle / "bundle"), "--input", str(inp),
            "--out", str(out), *extra]


def test_train_epochs_zero(tiny_bundle, tmp_path, capsys):
    fails(capsys, ["train", "--data", str(tiny_bundle / "data"), "--out", str(tmp_path / "r"),
                   "--epochs", "0"], "--epochs", "at least 1")


@pytest.mark.parametrize("step", ["0", "7"])
def test_predict_step_must_divide_the_hop(tiny_bundle, tmp_path, capsys, step):
    fails(capsys, pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif",
                       tmp_path / "p.npz", "--step", step),
          f"--step {step}", "divide", "use one of 50, 25, 10, 5, 2, 1")
    assert not (tmp_path / "p.npz").exists()


@pytest.mark.parametrize("content", [b"", b"hello, not a FIF file\n", "truncated"])
def test_unreadable_recording(tiny_bundle, tmp_path, capsys, content):
    bad = tmp_path / "bad.fif"
    if content == "truncated":
        content = (tiny_bundle / "data" / "Subject_01.fif").read_bytes()[:10000]
    bad.write_bytes(content)
    fails(capsys, pred(tiny_bundle, bad, tmp_path / "p.npz"), str(bad),
          "is not a readable FIF recording", "check that the file is complete")


def test_input_directory_is_not_missing(tiny_bundle, tmp_path, capsys):
    fails(capsys, pred(tiny_bundle, tiny_bundle / "data", tmp_path / "p.npz"),
          "is a directory", "a file is expected")


def test_recording_shorter_than_a_sequence(tiny_bundle, short_rec, tmp_path, capsys):
    fails(capsys, pred(tiny_bundle, short_rec, tmp_path / "p.npz"),
          "0.60 s long (300 samples)", "at least 1.20 s (600 samples")
    fails(capsys, ["train", "--data", str(short_rec.parent), "--out", str(tmp_path / "r"),
                   "--epochs", "1"], "0.6 s of recording", "at least 3.1 s")
    assert not (tmp_path / "r").exists()


def test_out_without_npz_suffix_is_refused(tiny_bundle, tmp_path, capsys):
    fails(capsys, pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif",
                       tmp_path / "pred_noext"), "pred_noext.npz")
    assert not list(tmp_path.iterdir())


def test_out_that_is_a_directory_is_refused(tiny_bundle, tmp_path, capsys):
    fails(capsys, pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif", tmp_path),
          "is a directory", "name a file")
    assert not (tmp_path / ".npz").exists()


def test_out_in_a_missing_directory_is_created(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "new" / "sub" / "p.npz"
    assert export_main(pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif", out)) == 0
    assert f"written to {out}" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["angles"].shape[1] == 15


def test_out_below_a_file_is_refused(tiny_bundle, tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    fails(capsys, pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif",
                       tmp_path / "f" / "p.npz"), "is a file, not a directory")


def test_predict_keeps_an_existing_out_without_force(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "p.npz"
    out.write_bytes(b"precious")
    args = pred(tiny_bundle, tiny_bundle / "data" / "Subject_01.fif", out)
    fails(capsys, args, "exists", "--force")
    assert out.read_bytes() == b"precious"
    assert export_main([*args, "--force"]) == 0
    with np.load(out) as z:
        assert len(z["t"]) > 0


def test_train_out_is_checked_before_training(tiny_bundle, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    line = fails(capsys, ["train", "--data", str(tiny_bundle / "data"), "--out", str(f),
                          "--epochs", "1"], "is a file", "directory")
    # nothing was trained: the check comes before reading or training
    assert "epoch" not in capsys.readouterr().out and "epoch" not in line
    run = tiny_bundle / "run"
    before = (run / "run.json").read_text()
    fails(capsys, ["train", "--data", str(tiny_bundle / "data"), "--out", str(run),
                   "--epochs", "1"], "already holds a run", "--force")
    assert (run / "run.json").read_text() == before


def test_bundle_out_file_and_existing_bundle(tiny_bundle, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    fails(capsys, ["bundle", "--run", str(tiny_bundle / "run"), "--out", str(f)], "is a file",
          "a bundle is a directory")
    manifest = (tiny_bundle / "bundle" / "manifest.json").read_text()
    fails(capsys, ["bundle", "--run", str(tiny_bundle / "run"), "--out",
                   str(tiny_bundle / "bundle")],
          "already holds a bundle", "--force")
    assert (tiny_bundle / "bundle" / "manifest.json").read_text() == manifest


def test_synth_out_file_and_existing_recordings(tmp_path, capsys):
    f = tmp_path / "file.fif"
    f.write_text("x")
    fails(capsys, ["synth", "--out", str(f), "--minutes", "0.02"], "is a file")
    d = tmp_path / "data"
    assert export_main(["synth", "--out", str(d), "--minutes", "0.02", "--seed", "1"]) == 0
    first = read_recording(d / "Subject_01.fif").emg
    fails(capsys, ["synth", "--out", str(d), "--minutes", "0.02", "--seed", "2"],
          "Subject_01.fif", "--force")
    np.testing.assert_array_equal(read_recording(d / "Subject_01.fif").emg, first)
    assert export_main(["synth", "--out", str(d), "--minutes", "0.02", "--seed", "2",
                        "--force"]) == 0
    assert not np.array_equal(read_recording(d / "Subject_01.fif").emg, first)


def test_synth_count_and_the_old_subjects_flag(tmp_path, capsys):
    assert export_main(["synth", "--out", str(tmp_path), "--count", "2", "--minutes",
                        "0.02"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Subject_01.fif", "Subject_02.fif"]
    fails(capsys, ["synth", "--out", str(tmp_path / "x"), "--subjects", "2"], "--count N")


def test_evaluate_folds_and_existing_report(tiny_bundle, tmp_path, capsys):
    fails(capsys, ["evaluate", "--data", str(tiny_bundle / "data"), "--protocol", "intra",
                   "--folds", "1", "--out", str(tmp_path / "e")], "--folds", "at least 2")
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "report.md").write_text("old")
    fails(capsys, ["evaluate", "--data", str(tiny_bundle / "data"), "--protocol", "intra",
                   "--folds", "2", "--epochs", "1", "--models", "trr", "--out",
                   str(tmp_path / "e")], "report.md", "--force")
    assert (tmp_path / "e" / "report.md").read_text() == "old"


def test_demo_refuses_leftovers_without_force(tmp_path, capsys, monkeypatch):
    import export.demo

    ran = []
    monkeypatch.setattr(export.demo, "run_demo", lambda *a: ran.append(a) or 0)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "Subject_01.fif").write_text("someone's recording")
    fails(capsys, ["demo", "--dir", str(tmp_path)], "Subject_01.fif", "--force")
    assert not ran
    assert export_main(["demo", "--dir", str(tmp_path), "--force"]) == 0
    assert len(ran) == 1


def test_demo_reuses_an_existing_bundle(tiny_bundle, capsys, monkeypatch):
    import export.demo

    ran = []
    monkeypatch.setattr(export.demo, "run_demo", lambda *a: ran.append(a) or 0)
    # tiny_bundle holds data/Subject_01.fif, run/ and bundle/: a finished demo directory
    assert export_main(["demo", "--dir", str(tiny_bundle)]) == 0
    assert len(ran) == 1
