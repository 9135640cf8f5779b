"""`trr-export session`: record -> train -> bundle -> check -> held-out error -> deploy.

End to end on synthetic input, in real time: a synthetic recording's EMG is streamed by the
daemon's replay source at 500 Hz and its angles are fed as the camera's labels, paced by the
same clock (as in the record tests). About 40 s of wall time for the recording.
"""

import json
import os
import signal
from types import SimpleNamespace

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.cli import main as edge_main
from edge.errors import UserError
from export.cli import main as export_main
from export.labels.camera import CameraError
from export.labels.labelling import LabelFrame, PacedAngles
from export.predict import predict_angles
from export.recordings import read_recording, write_recording
from export.session import run_session
from export.synth import make_recording

FS = 500.0


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("session")
    rec = make_recording(seed=2, minutes=0.75)
    fif = tmp / "armband.fif"
    write_recording(rec, fif)
    idx = np.arange(0, rec.n_times, 10)  # 50 fps of labels
    labels = PacedAngles(idx / FS, rec.angles[:, idx].T)
    lines = []
    # What lets this short session pass the deployment checks, each given openly: the labels
    # are the EMG recording's own angles, paced by the same clock, so their delay is known
    # (0 ms; 36 s are too short to estimate it); 36 s hold 0.45 min of training data, under
    # the 2 minutes a person's session needs; 100 epochs (early stopping ends them sooner)
    # beat the mean pose by the margin on so little data (3 epochs left a held-out NMSE of
    # 1.28, refused).
    outcome = run_session(tmp / "s", minutes=0.6, holdout=0.25, epochs=100,
                          deploy=tmp / "device", progress=lines.append, source=f"replay:{fif}",
                          labels=labels, install_signals=False, label_delay_ms=0.0,
                          min_labelled_minutes=0.3)
    return outcome, lines, tmp


def test_session_end_to_end_reports_the_heldout_error_and_deploys(session):
    outcome, lines, tmp = session
    out = tmp / "s"
    assert outcome.exit_code == 0
    text = "\n".join(lines)
    for step in ("[1/6] recording", "[2/6] training", "[3/6] freezing", "[4/6] checking",
                 "[5/6] held-out error", "[6/6] deployment checks"):
        assert step in text
    # every deployment check passed, and the verdict file says so
    verdict = json.loads((out / "verdict.json").read_text())
    assert verdict["passed"] and verdict["failed"] == [] and verdict["exit_code"] == 0
    assert verdict["deployed"] == str(outcome.deployed.bundle_dir)
    assert outcome.heldout.mean_nmse <= verdict["limits"]["max_nmse"] == 0.8
    assert "all 4 checks passed:" in text and "label delay given: +0 ms" in text
    # the bundle passes the device's own check
    assert edge_main(["check", "--bundle", str(out / "bundle")]) == 0
    # the held-out error is the bundle's error on the last quarter, computed independently
    rec = read_recording(out / "recording.fif")
    bundle = load_bundle(out / "bundle")
    cut = int(round(rec.n_times * 0.75))
    t, pred = predict_angles(bundle, rec)
    keep = (t - bundle.spec.context + 1 >= cut) & ~rec.bad_mask()[t]
    mae = np.abs(pred[keep] - rec.angles[:, t[keep]].T).mean()
    assert outcome.heldout is not None
    assert outcome.heldout.mean_mae == pytest.approx(mae, abs=1e-4)
    assert f"MAE {mae:.2f} deg" in text and "held-out (last" in text
    # training used only the first part
    run = json.loads((out / "run" / "run.json").read_text())
    assert run["training"]["heldout_from_sample"] == cut
    # deployed: a new directory and the current link pointing at it
    current = tmp / "device" / "current"
    assert current.is_symlink()
    assert (current / "manifest.json").read_bytes() == (out / "bundle" / "manifest.json") \
        .read_bytes()
    assert "systemctl reload trr-edge" in text


def test_an_existing_session_is_refused_before_recording(session):
    _, _, tmp = session
    with pytest.raises(UserError, match="--force"):
        run_session(tmp / "s", minutes=0.1, progress=quiet, source="synthetic",
                    labels=PacedAngles([], np.zeros((0, 15))), install_signals=False)


class FailingLabels:
    """A camera that gives a few frames, then fails."""

    kind = "labels"

    def frames(self, start, stop):
        for i in range(5):
            if stop.wait(0.05):
                return
            yield LabelFrame(start + 0.05 * (i + 1), None, np.full(15, 170.0))
        raise CameraError("camera 0 delivered no frame for 2.0 s")


def test_a_session_that_ends_early_keeps_the_recording_and_trains_nothing(tmp_path):
    lines = []
    outcome = run_session(tmp_path / "s", minutes=0.5, epochs=1, progress=lines.append,
                          source="synthetic", labels=FailingLabels(), install_signals=False)
    assert outcome.exit_code == 1
    assert (tmp_path / "s" / "recording.fif").exists()
    assert not (tmp_path / "s" / "run").exists() and not (tmp_path / "s" / "bundle").exists()
    assert "trr-export train --data" in "\n".join(lines)


@pytest.mark.parametrize("args, words", [
    (["--holdout", "0.7"], "--holdout 0.7"),
    (["--holdout", "0"], "--holdout"),
])
def test_session_flag_errors(tmp_path, capsys, args, words):
    code = None
    try:
        code = export_main(["session", "--out", str(tmp_path / "s"), "--source", "synthetic",
                            *args])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code != 0 and words in err and "Traceback" not in err
    assert not (tmp_path / "s").exists()


# --- SIGTERM during the session's training step


def _recorded(monkeypatch, minutes=0.4):
    """The recording step as a finished one (a synthetic recording in OUT): these tests are of
    the training step, which reads OUT/recording.fif like any session's."""
    import export.session

    def record(out, **_):
        write_recording(make_recording(seed=3, minutes=minutes), out / "recording.fif")
        return SimpleNamespace(exit_code=0, status="finished", message="", summary={})

    monkeypatch.setattr(export.session, "record", record)


def test_a_sigterm_after_the_session_trained_keeps_the_finished_run_and_stops(tmp_path,
                                                                               monkeypatch):
    """The SIGTERM comes once training's loop has returned: the run is saved whole (not
    "before its first epoch finished: no run kept"), and the session stops before the bundle."""
    import export.train.model

    _recorded(monkeypatch)
    real = export.train.model.fit_network

    def fit(*a, **k):
        history = real(*a, **k)
        os.kill(os.getpid(), signal.SIGTERM)  # handled here, as the loop has returned
        return history

    monkeypatch.setattr(export.train.model, "fit_network", fit)
    before = signal.getsignal(signal.SIGTERM)
    lines = []
    outcome = run_session(tmp_path / "s", minutes=0.4, epochs=2, progress=lines.append)
    text = "\n".join(lines)
    assert outcome.exit_code == 143
    assert "no run kept" not in text and "before its first epoch" not in text, text
    assert "SIGTERM came after training had finished" in text
    assert "trr-export bundle --run" in text
    run = json.loads((tmp_path / "s" / "run" / "run.json").read_text())
    assert run["training"]["status"] == "finished" and run["training"]["epochs_run"] == 2
    assert not (tmp_path / "s" / "bundle").exists()
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_sigterm_in_the_sessions_first_epoch_keeps_no_run(tmp_path, monkeypatch):
    import torch

    _recorded(monkeypatch)
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step

    def step(self, *a, **k):  # the end of the first epoch, before it counts as finished
        os.kill(os.getpid(), signal.SIGTERM)
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)
    lines = []
    outcome = run_session(tmp_path / "s", minutes=0.4, epochs=2, progress=lines.append)
    assert outcome.exit_code == 143
    assert "before its first epoch finished: no run kept" in "\n".join(lines)
    assert not (tmp_path / "s" / "run" / "run.json").exists()


def test_a_checkpoint_the_disk_refuses_warns_once_and_the_session_goes_on(tmp_path,
                                                                          monkeypatch, caplog):
    """The first two improving epochs' checkpoints hit a full disk: one warning, training goes
    on, and the finished run is saved at the end (the space came back)."""
    import errno

    import export.session

    _recorded(monkeypatch)
    real, calls = export.session.save_run, []

    def save_run(*a, **k):
        calls.append(1)
        if len(calls) <= 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)

    monkeypatch.setattr(export.session, "save_run", save_run)
    lines = []
    with caplog.at_level("WARNING", logger="export.session"):
        outcome = run_session(tmp_path / "s", minutes=0.4, epochs=3, progress=lines.append)
    warned = [r.getMessage() for r in caplog.records if "not written" in r.getMessage()]
    assert len(warned) == 1 and "No space left" in warned[0], warned
    assert len(calls) >= 3  # the later saves were tried and one went through
    run = json.loads((tmp_path / "s" / "run" / "run.json").read_text())
    assert run["training"]["status"] == "finished"
    assert (tmp_path / "s" / "bundle").is_dir() and outcome.exit_code in (0, 1)


def test_a_final_save_the_disk_refuses_is_one_line_saying_what_to_do(tmp_path, monkeypatch):
    import errno

    import export.session

    _recorded(monkeypatch)

    def save_run(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export.session, "save_run", save_run)
    with pytest.raises(UserError) as e:
        run_session(tmp_path / "s", minutes=0.4, epochs=2, progress=quiet)
    text = str(e.value)
    assert "\n" not in text and "is full" in text and "trr-export train --data" in text, text
