"""The new-person rows (``evaluate --protocol loso --adapt S --calibrate M,...``): the rows and
their minutes, one set of held-out targets for every row, a calibration that starts from the
population's weights, the report section and its figure, resuming (in this process and in a
process pool), and the one-line errors given before any training."""

import contextlib
import io
import json
import logging
import pickle
import shutil

import numpy as np
import pytest
import torch
from testkit import user_error

from edge.errors import UserError
from edge.features import FeatureSpec
from export.backends import STORE_DIR, RecordingRef
from export.cli import main as export_main
from export.evaluate import build_tasks, evaluate
from export.evaluation.protocols import (
    calibrated_model,
    first_minutes,
    left_out_people,
    population_model,
    split_session,
)
from export.evaluation.selection import cross_pairs
from export.recordings import read_recording, write_recording
from export.synth import make_recording, write_synthetic
from export.train import Calibration, TrainConfig

ADAPT = 4.0
KIND = "trr-simplified"
PEOPLE = ("Subject_01", "Subject_02", "Subject_03")
ROWS = (f"{KIND}+population", f"{KIND}+population+adapt", f"{KIND}+calibrated:0.1",
        f"{KIND}+calibrated:0.2", f"{KIND}+scratch:0.1", f"{KIND}+scratch:0.2", f"{KIND}+own",
        "mean+own", "mean")


def args(data, out, *extra):
    return ["evaluate", "--data", str(data), "--protocol", "loso", "--models", KIND,
            "--epochs", "2", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three people of one population, 0.5 min each: 0.25 min calibration, 0.25 min held out."""
    d = tmp_path_factory.mktemp("people") / "data"
    write_synthetic(d, subjects=3, minutes=0.5, seed=5, population=True)
    return d


@pytest.fixture(scope="module")
def report(data, tmp_path_factory):
    """The command end to end, in this process: the report directory and what it printed."""
    out = tmp_path_factory.mktemp("np") / "rep"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = export_main(args(data, out, "--adapt", f"{ADAPT:g}", "--calibrate", "0.2,0.1",
                                "--workers", "1"))
    assert code == 0, printed.getvalue()
    return out, printed.getvalue()


def csv_rows(out):
    lines = (out / "results.csv").read_text().splitlines()
    return [line.split(",") for line in lines[1:]]


def stored(out, protocol):
    """``{(subject, kind): (y, {name: pred})}`` of the stored tasks of ``protocol``."""
    found = {}
    for path in (out / STORE_DIR).glob("*.npz"):
        with np.load(path) as z:
            task = json.loads(str(z["task"]))
            if task["protocol"] != protocol:
                continue
            names = json.loads(str(z["names"]))
            subject = task["recordings"][task["test"]]["name"]
            found[(subject, task["kind"])] = (z["y"], {n: z[f"pred_{i}"]
                                                       for i, n in enumerate(names)})
    return found


def test_the_rows_their_people_and_the_report(report):
    out, printed = report
    rows = csv_rows(out)
    person = {(r[1], r[2]) for r in rows if r[0] == "new-person"}
    assert person == {(name, s) for name in ROWS for s in PEOPLE}
    # the loso rows are still there, as before
    assert {(r[1], r[2]) for r in rows if r[0] == "loso"} == {
        (k, s) for k in (KIND, "mean") for s in PEOPLE}
    md = (out / "report.md").read_text()
    section = md.split("## New person")[1]
    # minutes of the person's labelled data: 0, M, and the calibration session's 0.25 min
    for name, minutes in ((f"{KIND}+population", "0.00"), (f"{KIND}+calibrated:0.1", "0.10"),
                          (f"{KIND}+scratch:0.2", "0.20"), (f"{KIND}+own", "0.25"),
                          ("mean", "0.00")):
        assert f"| {name} | {minutes} |" in section, name
    assert f"after the first {ADAPT:g} s" in section
    png = (out / "new_person.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    assert f"new-person {KIND}+calibrated:0.2" in printed
    assert "[12/12] new-person Subject_03 mean: MAE mean " in printed


def test_every_row_is_scored_on_the_same_held_out_targets(data, report):
    out, _ = report
    tasks = stored(out, "new-person")
    assert len(tasks) == 2 * len(PEOPLE)
    spec = FeatureSpec.design("paper", fs=500.0, n_channels=8)
    for subject in PEOPLE:
        rec = read_recording(data / f"{subject}.fif")
        split = rec.annotation_sample()
        assert split == rec.n_times // 2
        # the held-out session's sequence ends, from its first ADAPT s on
        t = np.arange(spec.context - 1, rec.n_times - split, spec.hop)
        t = t[t >= ADAPT * rec.fs]
        expected = rec.angles[:, split + t].T
        (y_model, preds), (y_mean, means) = tasks[(subject, KIND)], tasks[(subject, "mean")]
        np.testing.assert_array_equal(y_model, expected)
        np.testing.assert_array_equal(y_mean, expected)
        assert set(preds) | set(means) == set(ROWS)
        # distinct models and paths, not one prediction under many names (a calibration
        # that does not improve on its validation block returns the population's weights:
        # adapting on the same seconds, it then predicts as population+adapt does)
        for a, b in ((f"{KIND}+population", f"{KIND}+population+adapt"),
                     (f"{KIND}+scratch:0.1", f"{KIND}+scratch:0.2"),
                     (f"{KIND}+scratch:0.2", f"{KIND}+own")):
            assert not np.allclose(preds[a], preds[b]), (a, b)
        assert not np.allclose(means["mean"], means["mean+own"])


def test_the_summary_and_a_rerun_that_reuses_every_task(data, report):
    out, _ = report
    before = (out / "results.csv").read_bytes()
    lines = []
    summary = evaluate(data, "loso", [KIND], out, cfg=TrainConfig(epochs=2), overwrite=True,
                       adapt_s=ADAPT, calibrate=[0.1, 0.2], workers=1, progress=lines.append)
    assert lines == ["12 tasks: 12 already done (reused), 0 to run"]
    assert (out / "results.csv").read_bytes() == before
    own = summary[f"new-person {KIND}+own"]
    assert own["minutes"] == pytest.approx(0.25) and own["subjects"] == (3, 3)
    assert summary[f"new-person {KIND}+calibrated:0.1"]["minutes"] == 0.1
    assert summary[f"new-person {KIND}+population+adapt"]["minutes"] == 0.0
    assert summary["new-person mean"]["ae_rel"] == (1.0, 0.0)
    rows = {(r[1], r[2]): float(r[4]) for r in csv_rows(out) if r[0] == "new-person"
            and r[3] == "mae"}
    floor = np.array([rows[("mean", s)] for s in PEOPLE])
    scratch = np.array([rows[(f"{KIND}+scratch:0.1", s)] for s in PEOPLE])
    assert summary[f"new-person {KIND}+scratch:0.1"]["ae_rel"][0] == pytest.approx(
        float(np.mean(scratch / floor)), abs=1e-4)


def test_a_removed_task_is_computed_again_to_the_same_numbers(data, report, tmp_path):
    out, _ = report
    copy = tmp_path / "rep"
    shutil.copytree(out, copy)
    tasks = build_tasks("loso", [RecordingRef.of(s, [data / f"{s}.fif"]) for s in PEOPLE],
                        [KIND], 10, TrainConfig(epochs=2), True, adapt_s=ADAPT,
                        cross_kinds=[KIND], calibrate=(0.1, 0.2))
    person = [t for t in tasks if t.protocol == "new-person" and t.kind == KIND][1]
    # what a process pool or a Ray node is sent: the task pickles with its calibrations
    back = pickle.loads(pickle.dumps(person))
    assert back == person and back.key == person.key and back.calibrate == (0.1, 0.2)
    (copy / STORE_DIR / f"{person.key}.npz").unlink()
    lines = []
    evaluate(data, "loso", [KIND], copy, cfg=TrainConfig(epochs=2), overwrite=True,
             adapt_s=ADAPT, calibrate=[0.1, 0.2], workers=1, progress=lines.append)
    assert lines[0] == ("12 tasks: 11 already done (reused), 1 to run on local (1 worker, in "
                        "this process)")
    assert lines[1].startswith("[12/12] new-person Subject_02 trr-simplified: MAE population ")
    assert (copy / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def test_calibration_starts_from_the_population_weights(data):
    torch.set_num_threads(1)
    recs = [read_recording(data / f"{s}.fif") for s in PEOPLE]
    cfg = TrainConfig(epochs=1)
    population, train = population_model(recs, 0, KIND, cfg)
    assert 0 not in train and len(train) == 1
    calib, _, marked = split_session(recs[0])
    assert marked
    part = first_minutes(calib, 0.1, recs[0].fs)
    assert part[0].shape[1] == 3000
    fit = {"fs": recs[0].fs, "joint_names": recs[0].joint_names}
    # nothing learnt (learning rate 0): the calibrated network is the population's
    still = calibrated_model(population, part, cfg, schedule=Calibration(lr=0.0, epochs=1),
                             **fit)
    weights = population.net.state_dict()
    for name, w in still.net.state_dict().items():
        assert torch.equal(w, weights[name]), name
    np.testing.assert_array_equal(still.y_mean, population.y_mean)
    # ... with the person's own feature state
    assert not np.allclose(still.maker.state.reference, population.maker.state.reference)


def test_a_recording_without_the_annotation_is_split_at_its_middle(tmp_path, capsys, caplog):
    d = tmp_path / "data"
    for s in (1, 2, 3):
        rec = make_recording(seed=5, subject=s, minutes=0.3, population=True)
        rec.annotations = []
        write_recording(rec, d / f"{rec.name}.fif")
    calib, held, marked = split_session(read_recording(d / "Subject_01.fif"))
    assert not marked and calib[0].shape[1] == held[0].shape[1] == 4500
    with caplog.at_level(logging.WARNING):
        # too long a calibration: refused after the note, before any training
        user_error(export_main, capsys, args(d, tmp_path / "rep", "--adapt", "2",
                                             "--calibrate", "0.2"),
                   "--calibrate 0.2", "0.15 min")
    notes = [r.getMessage() for r in caplog.records if "split at the middle" in r.getMessage()]
    assert len(notes) == 1 and all(s in notes[0] for s in PEOPLE)
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("extra,words", [
    (["--adapt", "4", "--calibrate", "0.5"],
     ["--calibrate 0.5", "calibration session of Subject_0", "0.25 min long"]),
    (["--adapt", "4", "--calibrate", "0.05,0.1"],
     ["--calibrate 0.05", "of Subject_01's calibration session hold 19 sequences", "at least 20"]),
    (["--calibrate", "0.1"], ["--calibrate needs --adapt"]),
    (["--adapt", "30", "--calibrate", "0.1"],
     ["--adapt 30", "held-out session of Subject_0", "no valid target after its first 30 s"]),
    (["--adapt", "4", "--calibrate", "0.1", "--recentre", "off"], ["leave out --recentre off"]),
    (["--adapt", "4", "--calibrate", "0,1"], ["--calibrate", "greater than 0"]),
])
def test_one_line_errors_before_any_training(data, tmp_path, capsys, extra, words):
    user_error(export_main, capsys, args(data, tmp_path / "rep", *extra), *words)
    assert not (tmp_path / "rep").exists()


def test_calibrate_with_intra_is_one_line(data, tmp_path, capsys):
    cmd = args(data, tmp_path / "rep", "--adapt", "4", "--calibrate", "0.1")
    cmd[cmd.index("loso")] = "intra"
    user_error(export_main, capsys, cmd, "--calibrate belongs to", "--protocol loso")
    assert not (tmp_path / "rep").exists()


def test_loso_adapt_keeps_the_cross_session_tasks_of_donned_sessions(tmp_path):
    d = tmp_path / "data"
    write_synthetic(d, subjects=3, minutes=0.2, seed=5, donned=True, population=True)
    refs = [RecordingRef.of(f"Subject_0{s}", [d / f"Subject_0{s}.fif"]) for s in (1, 2, 3)]
    pairs, kinds = cross_pairs(refs, [KIND, "mlp-tdf"], ADAPT, required=False)
    assert [(a.name, b.name) for a, b in pairs] == [
        (f"Subject_0{s}", f"Subject_0{s}_donned") for s in (1, 2, 3)]
    cfg = TrainConfig(epochs=2)
    before = build_tasks("loso", refs, [KIND], 10, cfg, True, pairs, kinds, ADAPT)
    after = build_tasks("loso", refs, [KIND], 10, cfg, True, pairs, kinds, ADAPT,
                        calibrate=(0.1,))
    assert after[:len(before)] == before
    assert [t.key for t in after[:len(before)]] == [t.key for t in before]
    assert {t.protocol for t in after[len(before):]} == {"new-person"}
    # without donned sessions loso --adapt has no cross-session tasks, and no error
    lone = [RecordingRef.of("Subject_01_donned", [d / "Subject_01_donned.fif"])]
    assert cross_pairs(lone, [KIND], ADAPT, required=False) == ([], [KIND])
    # the older protocols' task keys do not hold the calibration
    assert "calibrate" not in before[0].identity() and "calibrate" in after[-1].identity()


def test_an_emg2pose_session_is_split_where_its_second_halves_begin(tmp_path):
    pytest.importorskip("h5py")
    from export.emg2pose import compose_session, synthetic_emg2pose_arrays, write_emg2pose

    files = []
    for i, seconds in enumerate((3.0, 2.0)):
        emg, ang = synthetic_emg2pose_arrays(i, seconds, 500.0, ())
        files.append(write_emg2pose(tmp_path / f"u1_{i}.hdf5", emg, ang, 500.0, "u1", "s1",
                                    f"stage_{i}", "right"))
    rec = compose_session(files, context=100)
    calib, held, marked = split_session(rec)
    assert marked and calib[0].shape[1] == 750 + 500 and held[0].shape[1] == 750 + 500
    # the calibration session is the files' first halves, the held-out one their second
    a = read_recording(files[0])
    np.testing.assert_array_equal(calib[0][:, :750], a.emg[:, :750])
    np.testing.assert_array_equal(held[0][:, :750], a.emg[:, 750:])


def test_a_re_donned_session_is_its_persons_and_left_out_with_them():
    """``--subjects Subject_01,Subject_01_donned,...``: when Subject_01 is the new person,
    their re-donned session is neither trained on nor validating (it is the same person);
    without donned sessions the draw is the one loso always made."""
    from edge.recordings import Recording  # names are all this test needs of a recording

    def recs(names):
        return [Recording(emg=np.zeros((8, 1)), angles=np.zeros((15, 1)), fs=500.0, name=n)
                for n in names]

    with_donned = recs(["Subject_01", "Subject_01_donned", "Subject_02", "Subject_03",
                        "Subject_04"])
    for seed in range(5):
        train, val = left_out_people(with_donned, 0, seed)
        assert 1 not in train and val != 1 and sorted([*train, val]) == [2, 3, 4]
        train, val = left_out_people(with_donned, 1, seed)  # the donned session scored
        assert 0 not in train and val != 0
    plain = recs(["Subject_01", "Subject_02", "Subject_03", "Subject_04"])
    rng = np.random.default_rng(7 + 2)
    val = int(rng.choice([0, 1, 3]))
    assert left_out_people(plain, 2, 7) == ([j for j in (0, 1, 3) if j != val], val)
    for seed in range(6):  # a validating person's donned session is not trained on
        train, val = left_out_people(with_donned, 2, seed)
        if val in (0, 1):
            assert 0 not in train and 1 not in train
    with pytest.raises(UserError, match="at least 3 recordings of other people"):
        left_out_people(recs(["Subject_01", "Subject_01_donned", "Subject_02"]), 0, 0)
    with pytest.raises(UserError, match="at least 3 recordings of other people"):
        left_out_people(recs(["Subject_01", "Subject_02", "Subject_02_donned"]), 0, 0)
