"""`trr-export session --init RUN`: the session calibrates a population run instead of
training from scratch; the init is checked before anything is recorded and recorded in
session.json, run.json and verdict.json; without --minutes the session is short."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from testkit import user_error

from edge.errors import UserError
from export.cli import main as export_main
from export.labels.labelling import PacedAngles
from export.recordings import write_recording
from export.session import (
    INIT_MIN_LABELLED_MINUTES,
    INIT_TRAINING_MINUTES,
    SCRATCH_MINUTES,
    planned_minutes,
    run_session,
)
from export.synth import make_recording
from export.train import CALIBRATION, TrainConfig, save_run, train_model


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``pop``: a trr run of 8 channels; ``six``: one of 6 channels."""
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("inits")
    cfg = TrainConfig(epochs=1, seed=0)
    rec = make_recording(seed=0, subject=1, minutes=0.5, population=True)
    save_run(train_model("trr", [(rec.emg, rec.angles)], cfg), d / "pop", ["Subject_01"], cfg)
    save_run(train_model("trr", [(rec.emg[:6], rec.angles)], cfg), d / "six", ["Subject_01"],
             cfg)
    return d


def test_without_minutes_a_calibration_session_plans_two_minutes_of_training():
    assert planned_minutes(None, 0.2, "runs/pop") == pytest.approx(2.5)
    assert planned_minutes(None, 0.2, "runs/pop") * 0.8 == pytest.approx(INIT_TRAINING_MINUTES)
    assert planned_minutes(None, 0.2, None) == SCRATCH_MINUTES == 8.0
    assert planned_minutes(3.0, 0.2, "runs/pop") == 3.0


def test_an_init_of_another_armband_is_refused_before_anything_is_recorded(runs, tmp_path):
    lines = []
    with pytest.raises(UserError, match="6 EMG channels; these recordings have 8") as exc:
        run_session(tmp_path / "s", minutes=0.2, progress=lines.append, source="synthetic",
                    labels=PacedAngles([], np.zeros((0, 15))), install_signals=False,
                    init=runs / "six")
    assert "\n" not in str(exc.value)
    out = tmp_path / "s"
    assert not (out / "recording.fif").exists() and not (out / "partial").exists()
    assert not (out / "session.json").exists()


@pytest.mark.parametrize(("init", "extra", "words"), [
    ("missing", [], ["--init", "no such directory"]),
    ("pop", ["--bands", "simplified"], ["uses the paper bands, not simplified"]),
])
def test_session_init_errors_are_one_line_before_recording(runs, tmp_path, capsys, init, extra,
                                                           words):
    user_error(export_main, capsys, ["session", "--out", str(tmp_path / "s"), "--source",
                                     "synthetic", "--init", str(runs / init), *extra], *words)
    assert not (tmp_path / "s").exists()


def test_an_init_that_is_the_sessions_own_run_is_refused_and_kept(runs, tmp_path, capsys):
    """``session --out X --init X/run --force``: the session would clear X/run before it
    calibrates; one line, and the init stays."""
    import shutil

    out = tmp_path / "s"
    shutil.copytree(runs / "pop", out / "run")
    user_error(export_main, capsys, ["session", "--out", str(out), "--source", "synthetic",
                                     "--init", str(out / "run"), "--force"],
               "is the run this session writes")
    assert (out / "run" / "checkpoint.pt").is_file()


def test_an_init_without_its_weights_is_one_line(runs, tmp_path, capsys):
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(runs / "pop", bare)
    (bare / "checkpoint.pt").unlink()
    user_error(export_main, capsys, ["session", "--out", str(tmp_path / "s"), "--source",
                                     "synthetic", "--init", str(bare)],
               "holds no checkpoint.pt")


def test_the_training_step_calibrates_the_init_and_the_session_records_it(runs, tmp_path,
                                                                          monkeypatch):
    """The recording step as a finished one (a synthetic person's recording in OUT): the
    training step reads OUT/recording.fif like any session's."""
    import export.session

    def record(out, **options):
        assert "check_source" in options  # the init is checked against the armband
        write_recording(make_recording(seed=0, subject=4, minutes=0.5, population=True),
                        out / "recording.fif")
        return SimpleNamespace(exit_code=0, status="finished", message="", summary={})

    monkeypatch.setattr(export.session, "record", record)
    lines = []
    outcome = run_session(tmp_path / "s", minutes=0.5, epochs=2, progress=lines.append,
                          init=runs / "pop", label_delay_ms=0.0)
    text = "\n".join(lines)
    assert outcome.exit_code == 0, text
    assert f"calibrating {runs / 'pop'} (a trr run)" in text and "epoch   0/2" in text
    out = tmp_path / "s"
    session = json.loads((out / "session.json").read_text())
    run = json.loads((out / "run" / "run.json").read_text())
    verdict = json.loads((out / "verdict.json").read_text())
    for init in (session["init"], run["training"]["init"], verdict["init"]):
        assert init["run"] == str((runs / "pop").resolve()) and init["people"] == ["Subject_01"]
    pop = json.loads((runs / "pop" / "run.json").read_text())
    assert run["y_mean"] == pop["y_mean"]  # calibrated, not trained from scratch
    assert run["training"]["config"]["lr"] == CALIBRATION.lr  # the calibration schedule's
    assert (out / "bundle" / "manifest.json").is_file()
    # a calibration's labelled-minutes minimum (without --min-labelled-minutes) is its own
    assert verdict["limits"]["min_labelled_minutes"] == INIT_MIN_LABELLED_MINUTES < 2
