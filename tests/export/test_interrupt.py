"""Ctrl-C: train keeps the best weights so far, evaluate keeps the finished tasks (exit 130).

The interrupt is injected deterministically: the learning-rate scheduler's step (once per
epoch, after the epoch's validation) raises KeyboardInterrupt at a chosen call.
"""

import csv
import json

import pytest
import torch

from export.cli import main as export_main
from export.synth import write_synthetic
from export.train import load_run


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("int") / "data"
    write_synthetic(d, subjects=1, minutes=0.4, seed=4)
    return d


def interrupt_at_scheduler_step(monkeypatch, n):
    """KeyboardInterrupt at the n-th ReduceLROnPlateau.step (epoch n's end)."""
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step
    calls = [0]

    def step(self, *a, **k):
        calls[0] += 1
        if calls[0] == n:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)


def test_ctrl_c_during_train_saves_the_best_epoch(data, tmp_path, capsys, monkeypatch):
    interrupt_at_scheduler_step(monkeypatch, 2)  # epoch 1 finished, epoch 2 interrupted
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "5"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "interrupted" in err and str(out) in err and "epoch 1" in err
    run = json.loads((out / "run.json").read_text())
    assert run["training"]["interrupted"] is True
    assert run["training"]["best_epoch"] == 1 and run["training"]["epochs_run"] == 1
    _, net, (x_val, _) = load_run(out)  # a complete, loadable run
    assert x_val.shape[0] > 0


def test_ctrl_c_in_the_first_epoch_keeps_nothing(data, tmp_path, capsys, monkeypatch):
    interrupt_at_scheduler_step(monkeypatch, 1)
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "5"]) == 130
    assert "Traceback" not in capsys.readouterr().err
    assert not (out / "run.json").exists()


def test_uninterrupted_run_is_marked_so(data, tmp_path):
    out = tmp_path / "run"
    assert export_main(["train", "--data", str(data), "--out", str(out), "--epochs", "1"]) == 0
    assert json.loads((out / "run.json").read_text())["training"]["interrupted"] is False


def test_ctrl_c_during_evaluate_keeps_finished_tasks_and_the_rerun_resumes(data, tmp_path, capsys,
                                                                           monkeypatch):
    # in this process (--workers 1, so the patch applies); epochs 1: each fold's training is
    # one scheduler step, the 2nd is fold 2's; fold 1's model and mean tasks have finished
    interrupt_at_scheduler_step(monkeypatch, 2)
    out = tmp_path / "rep"
    args = ["evaluate", "--data", str(data), "--protocol", "intra", "--folds", "3", "--epochs",
            "1", "--models", "trr-simplified", "--out", str(out), "--workers", "1"]
    assert export_main(args) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    partial = out / "partial_results.csv"
    assert "2 of 6 task(s) finished and stored in" in err and str(partial) in err
    assert "run the same command again to resume" in err
    with open(partial) as f:
        rows = list(csv.DictReader(f))
    assert [(r["model"], r["subject"], r["fold"], r["metric"]) for r in rows] == [
        ("trr-simplified", "Subject_01", "1", "nmse"), ("trr-simplified", "Subject_01", "1", "mae"),
        ("mean", "Subject_01", "1", "nmse"), ("mean", "Subject_01", "1", "mae")]
    assert float(rows[1]["overall"]) > 0
    assert not (out / "report.md").exists()
    assert len(list((out / "tasks").glob("*.npz"))) == 2
    monkeypatch.undo()
    # the same command again: no --force needed, the two stored tasks are reused
    assert export_main(args) == 0
    assert "6 tasks: 2 already done (reused), 4 to run" in capsys.readouterr().out
    assert (out / "report.md").exists() and not partial.exists()
