"""``trr-export train`` keeps its work: a checkpoint every improving epoch, SIGTERM handled as
Ctrl-C (exit 143), ``--resume`` that goes on exactly where the run stopped, and the labelled
minutes it used.

The signals go to a real ``trr-export train`` subprocess (``python -m export.cli`` in this
checkout), sent once its run directory holds a checkpoint (polled, no fixed sleeps); the
uninterrupted run of the same command is the reference the resumed runs must equal.
"""

import errno
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge.recordings import Recording, write_recording
from edge.synthetic import synthetic_recording
from export.cli import main as export_main
from export.train import RESUME, check_resume_state, load_resume, load_run
from export.train.data import (
    MIN_LABELLED_MINUTES,
    labelled_data,
    too_little_labelled,
    total_line,
)

ROOT = Path(__file__).resolve().parents[2]
EPOCHS = 6
POLL_S = 120.0  # how long a subprocess may take to reach a checkpoint on a busy machine


def _cli(*args):
    return [sys.executable, "-m", "export.cli", *map(str, args)]


def _run(*args):
    return subprocess.run(_cli(*args), cwd=ROOT, capture_output=True, text=True, timeout=600)


def _wait_for_checkpoint(proc, run_dir, epochs_run=1):
    """Poll until ``run_dir/run.json`` says ``epochs_run`` epochs or more are checkpointed."""
    deadline = time.monotonic() + POLL_S
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"train ended first: {proc.communicate()}"
        try:
            training = json.loads((run_dir / "run.json").read_text())["training"]
        except (OSError, ValueError):
            training = None
        if training is not None and training["epochs_run"] >= epochs_run:
            return training
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no checkpoint in {run_dir} within {POLL_S} s")


def _weights(run_dir):
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)


def _assert_same_run(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    ra, rb = (json.loads((d / "run.json").read_text()) for d in (a, b))
    assert ra["history"] == rb["history"]
    for key in ("best_epoch", "epochs_run", "best_val_loss", "status"):
        assert ra["training"][key] == rb["training"][key], key


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume") / "data"
    r = _run("synth", "--out", d, "--minutes", 0.6, "--seed", 3)
    assert r.returncode == 0, r.stderr
    return d


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """The same training, never interrupted."""
    out = tmp_path_factory.mktemp("ref") / "run"
    r = _run("train", "--data", data, "--out", out, "--epochs", EPOCHS)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def terminated(data, tmp_path_factory):
    """A run stopped by SIGTERM once its first checkpoint is on disk: (run dir, result)."""
    out = tmp_path_factory.mktemp("term") / "run"
    proc = subprocess.Popen(_cli("train", "--data", data, "--out", out, "--epochs", EPOCHS),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = _wait_for_checkpoint(proc, out)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    return out, first, proc.returncode, stdout, stderr


def test_the_checkpoint_of_an_improving_epoch_says_training_is_in_progress(terminated):
    _, first, *_ = terminated
    assert first["status"] == "in progress" and first["interrupted"] is False
    assert first["best_epoch"] == first["epochs_run"] >= 1


def test_sigterm_saves_the_best_weights_marked_interrupted_exit_143(terminated, tmp_path):
    out, _, code, _, stderr = terminated
    assert code == 143, stderr
    assert "Traceback" not in stderr
    line = [s for s in stderr.splitlines() if s.startswith("trr-export: terminated")]
    assert len(line) == 1, stderr
    assert "SIGTERM" in line[0] and str(out) in line[0] and f"--resume {out}" in line[0]
    run, net, (x_val, _) = load_run(out)
    assert run["training"]["interrupted"] is True and run["training"]["status"] == "interrupted"
    assert 1 <= run["training"]["best_epoch"] <= run["training"]["epochs_run"] < EPOCHS
    assert (out / RESUME).is_file() and x_val.shape[0] > 0
    r = _run("bundle", "--run", out, "--out", tmp_path / "bundle")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "bundle" / "manifest.json").is_file()


def test_resume_after_sigterm_finishes_with_the_uninterrupted_weights(terminated, reference,
                                                                       tmp_path):
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    stopped_at = load_resume(out)["epoch"]
    r = _run("train", "--resume", out)
    assert r.returncode == 0, r.stderr
    assert f"resuming {out} after epoch {stopped_at} of {EPOCHS}" in r.stdout
    epochs = [s for s in r.stdout.splitlines() if s.startswith("epoch")]
    assert len(epochs) == EPOCHS - stopped_at  # only the epochs that were not finished
    run = json.loads((out / "run.json").read_text())
    assert run["training"]["status"] == "finished" and run["training"]["interrupted"] is False
    assert not (out / RESUME).exists()  # a finished run cannot be resumed: its state is gone
    _assert_same_run(out, reference)


def test_sigkill_mid_run_leaves_a_loadable_checkpoint_and_resume_finishes(data, reference,
                                                                          tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(_cli("train", "--data", data, "--out", out, "--epochs", EPOCHS),
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for_checkpoint(proc, out, epochs_run=2)
    proc.kill()
    assert proc.wait(timeout=60) == -signal.SIGKILL
    run, _, _ = load_run(out)
    assert run["training"]["status"] == "in progress"
    moved = tmp_path / "moved"  # the same recordings in another place are the run's data
    shutil.copytree(data, moved)
    r = _run("train", "--resume", out, "--data", moved)
    assert r.returncode == 0, r.stderr
    _assert_same_run(out, reference)


def test_resume_refuses_a_finished_run(reference, capsys):
    assert export_main(["train", "--resume", str(reference)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "finished" in err[0] and "nothing to resume" in err[0]


@pytest.mark.parametrize(("extra", "said"), [
    (["--epochs", "9"], "--epochs"),
    (["--model", "mlp-cmts"], "--model"),
    (["--seed", "5"], "--seed"),
    (["--out", "elsewhere"], "leave out --out"),
    (["--bands", "simplified"], "leave out --bands"),  # the flag given, not --model
])
def test_resume_refuses_other_settings(terminated, tmp_path, capsys, extra, said):
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    before = (out / "run.json").read_bytes()
    assert export_main(["train", "--resume", str(out), *extra]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err
    assert (out / "run.json").read_bytes() == before


def test_resume_refuses_changed_recordings(terminated, data, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    other = tmp_path / "data"
    shutil.copytree(data, other)
    assert _run("synth", "--out", other, "--minutes", 0.5, "--seed", 3,
                "--force").returncode == 0
    assert export_main(["train", "--resume", str(out), "--data", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Subject_01.fif" in err[0] and "samples" in err[0], err
    assert _run("synth", "--out", other, "--minutes", 0.6, "--seed", 4,
                "--force").returncode == 0  # same length, other samples
    assert export_main(["train", "--resume", str(out), "--data", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has changed" in err[0], err


def test_resume_without_data_when_the_recordings_moved_says_to_give_them(terminated, tmp_path,
                                                                         capsys):
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    run = json.loads((out / "run.json").read_text())
    run["training"]["data"]["dir"] = str(tmp_path / "gone")
    (out / "run.json").write_text(json.dumps(run))
    assert export_main(["train", "--resume", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gone" in err[0] and "--data DIR" in err[0], err


def test_resume_refuses_the_state_of_another_kind(terminated, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    run = json.loads((out / "run.json").read_text())
    run["kind"] = "trr-simplified"
    (out / "run.json").write_text(json.dumps(run))
    assert export_main(["train", "--resume", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "resume.pt is of a trr run" in err[0], err


def test_a_resume_state_of_another_shape_is_refused(terminated):
    from edge.errors import UserError
    from export import nets

    state = load_resume(terminated[0])
    n_features = state["net"]["inputs.mean"].shape[0]
    check_resume_state(nets.TRRNet(n_features, 15), state)  # the same network: accepted
    with pytest.raises(UserError, match="another network"):
        check_resume_state(nets.TRRNet(n_features + 1, 15), state)
    with pytest.raises(UserError, match="another network"):
        check_resume_state(nets.MLPNet(n_features, 15), state)


# --- the labelled minutes


FS = 500.0


def test_train_says_how_many_labelled_minutes_it_used_and_warns_below_the_minimum(
        tmp_path, capsys, caplog):
    emg, imu, ang = synthetic_recording(seed=5, subject=1, minutes=0.8)
    # the hand out of view for 36 of 48 s
    rec = Recording(emg=emg, angles=ang, fs=FS, imu=imu, name="Subject_01",
                    annotations=[(6.0, 36.0, "BAD_no_hand"), (24.0, 0.0, "model trained")])
    write_recording(rec, tmp_path / "data" / "Subject_01.fif")
    out = tmp_path / "run"
    args = ["train", "--data", str(tmp_path / "data"), "--out", str(out), "--epochs", "1"]
    assert export_main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ("Subject_01.fif: 0.8 min recorded, 0.2 min with valid labels used "
                        "(0.6 min without valid labels left out)")
    assert lines[1] == "total: 0.8 min recorded in 1 recording(s), 0.2 min with valid labels used"
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("only 0.2 min with valid labels" in w and "record longer" in w
               and "view" in w and "light" in w for w in warned), warned
    training = json.loads((out / "run.json").read_text())["training"]
    assert training["labelled_minutes"] == pytest.approx(12 / 60, abs=1e-3)
    (rec_entry,) = training["data"]["recordings"]
    assert rec_entry["file"] == "Subject_01.fif" and rec_entry["samples"] == 24000
    assert rec_entry["minutes_labelled"] == pytest.approx(12 / 60, abs=1e-3)


def test_the_labelled_lines_without_bad_spans_and_above_the_minimum():
    full = labelled_data("Subject_02.fif", np.zeros(int(3 * 60 * FS), bool), FS)
    assert full.line() == "Subject_02.fif: 3.0 min recorded, 3.0 min with valid labels used"
    short = labelled_data("Subject_03.fif", np.arange(int(60 * FS)) < 15 * FS, FS)
    assert short.line() == ("Subject_03.fif: 1.0 min recorded, 0.8 min with valid labels used "
                            "(0.2 min without valid labels left out)")
    assert total_line([full, short]) == ("total: 4.0 min recorded in 2 recording(s), "
                                         "3.8 min with valid labels used")
    assert too_little_labelled([full, short]) is None
    assert too_little_labelled([short]) is not None
    assert MIN_LABELLED_MINUTES == 2.0


def test_sigterm_in_process_is_restored_and_before_the_first_epoch_keeps_nothing(
        tmp_path, capsys, monkeypatch, data):
    """A SIGTERM during the first epoch (the scheduler's first step): nothing kept, 143, and
    the handler from before the command is back afterwards."""
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step

    def step(self, *a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)
    before = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "3"]) == 143
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "before the first epoch finished: nothing was kept" in err
    assert not (out / "run.json").exists()
    assert signal.getsignal(signal.SIGTERM) is before


# --- a SIGTERM once training has ended, and checkpoints that cannot be written


def _sigterm_after_the_loop(monkeypatch):
    """SIGTERM as soon as the training loop has returned (before the run's last save)."""
    import export.train.model

    real = export.train.model.fit_network

    def fit(*a, **k):
        history = real(*a, **k)
        os.kill(os.getpid(), signal.SIGTERM)  # handled here, before fit returns
        return history

    monkeypatch.setattr(export.train.model, "fit_network", fit)


def _sigterm_while_writing_the_finished_run(monkeypatch):
    """SIGTERM in the middle of the last save, just before the finished run.json is written."""
    import export.train.runs

    real = export.train.runs.write_durable

    def write_durable(path, write):
        buf = io.BytesIO()
        write(buf)
        if Path(path).name == "run.json" and b'"status": "finished"' in buf.getvalue():
            os.kill(os.getpid(), signal.SIGTERM)
        return real(path, write)

    monkeypatch.setattr(export.train.runs, "write_durable", write_durable)


@pytest.mark.parametrize("when", [_sigterm_after_the_loop, _sigterm_while_writing_the_finished_run])
def test_a_sigterm_after_training_finished_waits_for_the_save_and_says_what_was_kept(
        tmp_path, capsys, monkeypatch, data, when):
    """Training has finished: the SIGTERM must neither cut the run's last save short nor be
    reported as one before the first epoch (the run is whole: exit 0, a true line)."""
    when(monkeypatch)
    before = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "2"]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and "nothing was kept" not in err, err
    assert "SIGTERM came after training had finished" in err and str(out) in err, err
    run, _, _ = load_run(out)
    assert run["training"]["status"] == "finished" and run["training"]["epochs_run"] == 2
    assert not (out / RESUME).exists()
    assert signal.getsignal(signal.SIGTERM) is before


def _disk_full_for(monkeypatch, n):
    """The first ``n`` files written through write_durable fail with ENOSPC (-1: all)."""
    import export.train.runs

    real = export.train.runs.write_durable
    calls = [0]

    def write_durable(path, write):
        calls[0] += 1
        if n < 0 or calls[0] <= n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, write)

    monkeypatch.setattr(export.train.runs, "write_durable", write_durable)


def test_a_full_disk_at_a_checkpoint_warns_once_and_training_goes_on(tmp_path, capsys, caplog,
                                                                      monkeypatch, data):
    _disk_full_for(monkeypatch, 1)  # the first checkpoint's resume.pt
    out = tmp_path / "run"
    with caplog.at_level(logging.WARNING):
        assert export_main(["train", "--data", str(data), "--out", str(out),
                            "--epochs", "3"]) == 0
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"
              and "checkpoint" in r.getMessage()]
    assert len(warned) == 1 and "\n" not in warned[0], warned
    assert "checkpoint of epoch 1 not written" in warned[0] and "is full" in warned[0]
    assert "free that space" in warned[0] and str(out) in warned[0]
    assert "training goes on in memory" in warned[0]
    stdout = capsys.readouterr().out
    if sum(s.endswith("*") for s in stdout.splitlines()) > 1:  # a later checkpoint was written
        assert f"{out} is up to date again" in stdout
    run, _, _ = load_run(out)  # the last save wrote the whole run
    assert run["training"]["status"] == "finished"


def test_a_full_disk_at_the_end_too_is_one_line_saying_what_to_do(tmp_path, capsys,
                                                                   monkeypatch, data):
    _disk_full_for(monkeypatch, -1)
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    line = [s for s in err if "finished run was not written" in s]
    assert len(line) == 1 and "Traceback" not in "\n".join(err), err
    assert "is full" in line[0] and f"--out {out} --force" in line[0], line


def test_a_checkpoint_blocked_on_disk_keeps_training_and_the_resumed_run_still_matches(
        terminated, reference, tmp_path, capsys, caplog):
    """A real write failure: a directory where resume.pt's temporary file goes. Every
    checkpoint of the resumed training fails (one warning), the last save (which writes no
    resume.pt) succeeds, and the weights are those of the run that was never stopped."""
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    (out / ".resume.pt.tmp").mkdir()
    with caplog.at_level(logging.WARNING):
        assert export_main(["train", "--resume", str(out)]) == 0
    warned = [r.getMessage() for r in caplog.records if "not written" in r.getMessage()]
    # the epochs after the resumed one that improved (the reference's history) checkpointed
    val = json.loads((reference / "run.json").read_text())["history"]["val_loss"]
    stopped_at = load_resume(terminated[0])["epoch"]
    improved = [k + 1 for k in range(stopped_at, len(val)) if val[k] < min(val[:k]) - 1e-7]
    assert improved, "the reference run has no improving epoch after the resumed one"
    assert len(warned) == 1, warned  # once, although every one of them failed
    assert f"checkpoint of epoch {improved[0]} not written" in warned[0], warned
    assert ".resume.pt.tmp" in warned[0] and f"holds the checkpoint of epoch {stopped_at}" \
        in warned[0], warned
    _assert_same_run(out, reference)


def test_an_interrupted_save_that_fails_names_the_checkpoint_to_resume_from(
        terminated, tmp_path, capsys, monkeypatch):
    """Ctrl-C after a resumed epoch, on a disk that takes no more: the error names the
    checkpoint on disk and --resume."""
    out = tmp_path / "run"
    shutil.copytree(terminated[0], out)
    on_disk = load_resume(out)["epoch"]
    _disk_full_for(monkeypatch, -1)
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step
    calls = [0]

    def step(self, *a, **k):
        calls[0] += 1
        if calls[0] == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)
    assert export_main(["train", "--resume", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    line = [s for s in err if "interrupted run was not written" in s]
    assert len(line) == 1, err
    assert f"checkpoint of epoch {on_disk}" in line[0] and f"--resume {out}" in line[0], line
