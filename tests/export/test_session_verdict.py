"""`trr-export session`: no model is deployed that fails its checks.

The checks themselves on their figures (no recording), the given label delay on a small
recording, and two real sessions in real time (as in tests/export/test_session.py): one whose
labels belong to another recording (refused), one mostly without a hand deployed with
``deploy_anyway``.  The session that passes every check and deploys is the module fixture of
test_session.py.
"""

import json

import numpy as np
import pytest

from edge.errors import UserError
from edge.recordings import Recording
from export.cli import build_parser
from export.cli import main as export_main
from export.labels.labelling import PacedAngles
from export.labels.stores import BAD_NO_HAND
from export.labels.sync import BAD_SYNC
from export.predict import Score
from export.recordings import read_recording, write_recording
from export.session import (
    EXIT_REFUSED,
    MAX_NMSE,
    MIN_HELDOUT_PREDICTIONS,
    MIN_LABELLED_MINUTES,
    apply_label_delay,
    decide_deployment,
    deployment_checks,
    run_session,
)
from export.synth import make_recording

FS = 500.0
JOINTS = tuple(f"j{i}" for i in range(15))


def score(nmse, n=200):
    return Score(JOINTS, np.full(15, 12.0), np.full(15, nmse), n, 0)


OK_SYNC = {"status": "ok", "offset_ms": 120.0, "correlation": 0.31, "applied_shift": 60}
WEAK_SYNC = {"status": "weak", "offset_ms": 40.0, "correlation": 0.08,
             "reason": "only 1 of 4 quarters correlate at 0.2 or more"}


def by_name(verdict):
    return {c.name: c for c in verdict.checks}


def test_the_reported_session_fails_three_checks_with_figures_and_fixes():
    # what a person hit: NMSE 1.033, sync NOT applied (weak), the hand in 17 % of frames
    v = deployment_checks(score(1.033), WEAK_SYNC, labelled_minutes=1.1, heldout_minutes=1.6,
                          detection_rate=0.17)
    assert not v.passed
    assert [c.name for c in v.failed] == ["labelled minutes", "sync", "held-out error"]
    c = by_name(v)
    assert "NMSE 1.033" in c["held-out error"].line() and "mean pose" in c["held-out error"].line()
    assert "record again" in c["held-out error"].fix
    assert "NOT applied (weak, correlation 0.080)" in c["sync"].line()
    assert "--label-delay-ms" in c["sync"].fix and "armband" in c["sync"].fix
    line = c["labelled minutes"].line()
    assert "1.10 min" in line and "17%" in line and f"needs {MIN_LABELLED_MINUTES:g}" in line
    assert "whole hand" in line and "longer" in line
    assert c["held-out labels"].passed


def test_a_good_session_passes_and_the_margin_is_the_limit():
    v = deployment_checks(score(0.3), OK_SYNC, 6.0, 1.6)
    assert v.passed and v.failed == []
    assert "+120 ms" in by_name(v)["sync"].figure
    # at the margin it passes, just above it does not
    assert deployment_checks(score(MAX_NMSE), OK_SYNC, 6.0, 1.6).passed
    assert [c.name for c in deployment_checks(score(MAX_NMSE + 1e-3), OK_SYNC, 6.0,
                                              1.6).failed] == ["held-out error"]
    # a 2.5-minute session keeps 2 minutes for training, less the samples sync held
    assert deployment_checks(score(0.3), OK_SYNC, MIN_LABELLED_MINUTES - 0.001, 0.5).passed
    assert [c.name for c in deployment_checks(score(0.3), OK_SYNC, MIN_LABELLED_MINUTES - 0.01,
                                              0.5).failed] == ["labelled minutes"]


def test_a_given_delay_passes_the_sync_check_and_names_the_estimate_it_replaces():
    v = deployment_checks(score(0.3), WEAK_SYNC, 6.0, 1.6, label_delay_ms=80.0)
    assert v.passed
    assert "label delay given: +80 ms" in by_name(v)["sync"].figure
    assert "+40 ms (weak)" in by_name(v)["sync"].figure


def test_no_labelled_heldout_prediction_fails_two_checks():
    skipped = {"status": "skipped", "reason": "the recording is 36.0 s long; synchronisation "
               "needs 120 s or more: record longer"}
    v = deployment_checks(None, skipped, 6.0, 1.6)
    assert [c.name for c in v.failed] == ["held-out labels", "sync", "held-out error"]
    assert "0 labelled predictions" in by_name(v)["held-out labels"].figure
    assert "needs 120 s" in by_name(v)["sync"].figure
    few = deployment_checks(score(0.3, n=MIN_HELDOUT_PREDICTIONS - 1), OK_SYNC, 6.0, 1.6)
    assert [c.name for c in few.failed] == ["held-out labels"]


def test_without_deploy_the_verdict_is_printed_and_written(tmp_path):
    lines = []
    v = deployment_checks(score(1.033), WEAK_SYNC, 1.1, 1.6, 0.17)
    outcome = decide_deployment(tmp_path, v, None, progress=lines.append)
    assert outcome.exit_code == 0 and outcome.deployed is None
    assert lines[0].startswith("this model would not be deployed: 3 of 4 checks failed")
    assert len(lines) == 5 and "held-out error: FAILED" in lines[3]
    doc = json.loads((tmp_path / "verdict.json").read_text())
    assert doc["failed"] == ["labelled minutes", "sync", "held-out error"]
    assert doc["deploy"] is None and doc["deployed"] is None
    assert doc["checks"][0]["name"] == "labelled minutes" and not doc["checks"][0]["passed"]


def small_recording(n=2000, no_hand=(0.4, 0.2)):
    angles = np.tile(np.arange(n, dtype=float), (15, 1))
    return Recording(emg=np.zeros((8, n)), angles=angles, fs=FS, name="r",
                     annotations=[(no_hand[0], no_hand[1], BAD_NO_HAND)])


def test_a_given_delay_shifts_the_labels_and_their_no_hand_spans():
    rec = small_recording()
    moved, shift = apply_label_delay(rec, 100.0)  # 50 samples, nothing applied before
    assert shift == 50
    np.testing.assert_array_equal(moved.angles[:, :1950], rec.angles[:, 50:])
    assert (moved.angles[:, 1950:] == 1999).all()  # held: the last label
    ann = {d: (o, du) for o, du, d in moved.annotations}
    assert ann[BAD_NO_HAND] == pytest.approx((0.3, 0.2))  # the labels' clock moved back 0.1 s
    assert ann[BAD_SYNC] == pytest.approx((3.9, 0.1))
    assert apply_label_delay(rec, 100.0, applied_shift=50)[0] is rec  # already applied


def test_a_given_delay_replaces_an_applied_estimate():
    # the estimate (+100 ms, 50 samples) was applied; the person says +40 ms (20 samples)
    orig = small_recording()
    est = Recording(emg=orig.emg, angles=orig.angles[:, np.clip(np.arange(2000) + 50, 0, 1999)],
                    fs=FS, name="r", annotations=[(0.3, 0.2, BAD_NO_HAND),
                                                  (3.9, 0.1, BAD_SYNC)])
    moved, shift = apply_label_delay(est, 40.0, applied_shift=50)
    assert shift == 20
    np.testing.assert_array_equal(moved.angles[:, 30:1980], orig.angles[:, 50:2000])
    spans = sorted((o, du) for o, du, d in moved.annotations if d == BAD_SYNC)
    # the first 30 samples have no label of their own now, nor the last 20
    assert len(spans) == 2
    assert spans[0] == pytest.approx((0.0, 0.06)) and spans[1] == pytest.approx((3.96, 0.04))
    ann = {d: (o, du) for o, du, d in moved.annotations if d == BAD_NO_HAND}
    assert ann[BAD_NO_HAND] == pytest.approx((0.36, 0.2))


def test_the_cli_defaults_are_the_module_limits():
    a = build_parser().parse_args(["session", "--out", "s"])
    # the labelled-minutes minimum is the module's, from scratch or calibrating (run_session)
    assert a.max_nmse == MAX_NMSE and a.min_labelled_minutes is None
    assert a.label_delay_ms is None and not a.deploy_anyway


@pytest.mark.parametrize("args, words", [
    (["--deploy-anyway"], "--deploy-anyway overrides the checks of --deploy DIR"),
    (["--label-delay-ms", "nan"], "--label-delay-ms nan"),
    (["--label-delay-ms", "9000"], "--label-delay-ms 9000"),
    (["--max-nmse", "1.5"], "--max-nmse 1.5"),
])
def test_session_check_option_errors(tmp_path, capsys, args, words):
    code = export_main(["session", "--out", str(tmp_path / "s"), "--source", "synthetic",
                        *args])
    err = capsys.readouterr().err
    assert code != 0 and words in err and "Traceback" not in err
    assert not (tmp_path / "s").exists()


def paced(angles):
    idx = np.arange(0, angles.shape[1], 10)  # 50 fps of labels
    return PacedAngles(idx / FS, angles[:, idx].T)


@pytest.fixture(scope="module")
def refused(tmp_path_factory):
    """A session whose labels are another recording's angles: unrelated to the EMG.

    Given what the session that deploys (test_session.py) is given: a known delay (here
    100 ms: unrelated labels have no true one, and this one moves the labels in
    recording.fif), a minimum of labelled minutes a short session reaches, 100 epochs; only
    the labels differ, so the held-out error alone refuses it."""
    tmp = tmp_path_factory.mktemp("refused")
    rec = make_recording(seed=2, minutes=0.5)
    write_recording(rec, tmp / "armband.fif")
    other = make_recording(seed=7, minutes=0.5)
    lines = []
    outcome = run_session(tmp / "s", minutes=0.4, holdout=0.35, epochs=100,
                          deploy=tmp / "device", progress=lines.append,
                          source=f"replay:{tmp / 'armband.fif'}", labels=paced(other.angles),
                          install_signals=False, label_delay_ms=100.0, min_labelled_minutes=0.2)
    return outcome, lines, tmp


def test_a_session_with_unrelated_labels_is_not_deployed(refused):
    outcome, lines, tmp = refused
    out = tmp / "s"
    assert outcome.exit_code == EXIT_REFUSED == 1
    assert outcome.deployed is None
    text = "\n".join(lines)
    assert f"NOT deployed to {tmp / 'device'}: 1 of 4 checks failed (held-out error)" in text
    failed = [ln for ln in lines if ": FAILED, " in ln]
    assert len(failed) == 1 and failed[0].startswith("  held-out error: FAILED, NMSE ")
    assert outcome.heldout.mean_nmse > MAX_NMSE
    assert f"NMSE {outcome.heldout.mean_nmse:.3f}" in failed[0] and "record again" in failed[0]
    # nothing reached the device; the bundle is kept and the way to deploy it is given
    assert not (tmp / "device" / "current").exists()
    assert not (tmp / "device").exists() or not any((tmp / "device").iterdir())
    assert (out / "bundle" / "manifest.json").exists()
    assert (f"to deploy it anyway: trr-edge deploy --bundle {out / 'bundle'} --to "
            f"{tmp / 'device'}") in text
    doc = json.loads((out / "verdict.json").read_text())
    assert doc["failed"] == ["held-out error"]
    assert doc["exit_code"] == 1 and doc["deployed"] is None
    assert doc["deploy"] == str(tmp / "device")


def test_a_given_delay_moves_the_sessions_labels(refused):
    outcome, lines, tmp = refused
    out = tmp / "s"
    assert "label delay given: +100 ms (50 samples) applied instead of the estimate" in \
        "\n".join(lines)
    assert json.loads((out / "session.json").read_text())["label_delay"]["shift"] == 50
    rec = read_recording(out / "recording.fif")
    held = [(o, d) for o, d, desc in rec.annotations if desc == BAD_SYNC]
    assert held == [pytest.approx((rec.n_times / FS - 0.1, 0.1), abs=1e-5)]
    # recording.fif's label at sample g is the camera's at g + 50 (landmarks.npz keeps the
    # labels as the camera gave them, at their FIF sample positions)
    lm = np.load(out / "landmarks.npz")
    g = np.arange(1000, rec.n_times - 1000)
    for j in (0, 7):
        np.testing.assert_allclose(rec.angles[j, g], np.interp(g + 50, lm["sample"],
                                                                lm["angles"][:, j]), atol=1e-3)


def test_deploy_anyway_deploys_a_refused_model_with_a_warning(tmp_path):
    rec = make_recording(seed=3, minutes=0.4)
    write_recording(rec, tmp_path / "armband.fif")
    angles = rec.angles.copy()
    angles[:, int(0.3 * 60 * FS * 0.5):] = np.nan  # the hand left the view half way
    lines = []
    outcome = run_session(tmp_path / "s", minutes=0.3, holdout=0.25, epochs=3,
                          deploy=tmp_path / "device", deploy_anyway=True,
                          progress=lines.append, source=f"replay:{tmp_path / 'armband.fif'}",
                          labels=paced(angles), install_signals=False)
    assert outcome.exit_code == 0
    text = "\n".join(lines)
    assert ("warning: deploying with --deploy-anyway although 4 of 4 checks failed (labelled "
            "minutes, held-out labels, sync, held-out error)") in text
    assert "0 labelled predictions in the held-out" in text
    assert "sync: FAILED, NOT applied (skipped): the recording is 18.0 s long" in text
    assert "labelled minutes: FAILED, 0.15 min of training data" in text
    current = tmp_path / "device" / "current"
    assert current.is_symlink()
    assert (current / "manifest.json").read_bytes() == \
        (tmp_path / "s" / "bundle" / "manifest.json").read_bytes()
    doc = json.loads((tmp_path / "s" / "verdict.json").read_text())
    assert doc["deploy_anyway"] and not doc["passed"]
    assert doc["deployed"] == str(outcome.deployed.bundle_dir)


def test_a_deploy_that_fails_after_the_checks_passed_says_so_in_the_verdict(tmp_path,
                                                                           monkeypatch):
    import export.session

    def refuse(bundle, device):
        raise UserError(f"cannot create {device}/bundles: Permission denied; run as a user "
                        "who may write there (sudo)")

    monkeypatch.setattr(export.session, "deploy_bundle", refuse)
    v = deployment_checks(score(0.3), OK_SYNC, 6.0, 1.6)
    assert v.passed
    with pytest.raises(UserError, match="Permission denied"):
        decide_deployment(tmp_path, v, tmp_path / "device", progress=lambda *_: None)
    doc = json.loads((tmp_path / "verdict.json").read_text())
    assert doc["exit_code"] == 1 and doc["deployed"] is None
    assert "Permission denied" in doc["deploy_error"]


def test_a_device_directory_that_cannot_take_the_bundle_is_refused_before_recording(
        tmp_path, capsys):
    device = tmp_path / "device"
    device.mkdir()
    (device / "current").write_text("not a link\n")
    code = export_main(["session", "--out", str(tmp_path / "s"), "--source", "synthetic",
                        "--deploy", str(device)])
    err = capsys.readouterr().err
    assert code == 1 and "current is not a symbolic link" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s").exists()  # refused before anything was recorded


def test_force_removes_the_older_sessions_run_and_bundle_before_recording(tmp_path,
                                                                          monkeypatch):
    """A session run again with --force that ends early leaves no run or bundle of the older
    session beside its recording (the commands it prints would be refused)."""
    import types

    import export.session

    out = tmp_path / "s"
    (out / "run").mkdir(parents=True)
    for name in ("checkpoint.pt", "run.json", "validation.npz"):
        (out / "run" / name).write_text("old")
    (out / "bundle").mkdir()
    (out / "bundle" / "manifest.json").write_text("{}")
    monkeypatch.setattr(export.session, "record", lambda out, **_: types.SimpleNamespace(
        exit_code=130, status="interrupted", message="stopped by SIGINT", summary={}))
    outcome = run_session(out, force=True, progress=lambda *_: None)
    assert outcome.exit_code == 130
    assert not any((out / "run").iterdir()) and not (out / "bundle").exists()
