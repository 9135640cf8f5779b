"""BAD_* annotations: the labels in those spans are neither trained on nor scored."""

import numpy as np
import pytest
import torch

from edge.errors import UserError
from edge.recordings import Recording, bad_mask, read_recording, write_recording
from edge.synthetic import synthetic_recording
from export.cli import main as export_main
from export.evaluate import evaluate, intra_subject, leave_one_subject_out
from export.train import FeatureMaker, TrainConfig, labelled_sequences, train_model

FS = 500.0
SPAN = (20.0, 6.0)  # onset, duration in seconds: samples 10000 ... 12999


@pytest.fixture(scope="module")
def clean():
    """40 s of one synthetic subject: (emg, imu, angles)."""
    return synthetic_recording(seed=11, subject=2, minutes=40 / 60)


def with_garbage(clean, value, annotate=True, seed=0):
    """The recording with its angles in SPAN replaced by ``value`` (a number, NaN or
    'random'), annotated ``BAD_no_hand`` unless ``annotate`` is False."""
    emg, imu, ang = clean
    ang = ang.copy()
    a, b = int(SPAN[0] * FS), int((SPAN[0] + SPAN[1]) * FS)
    if value == "random":
        ang[:, a:b] = np.random.default_rng(seed).uniform(-1e4, 1e4, (ang.shape[0], b - a))
    else:
        ang[:, a:b] = value
    ann = [(SPAN[0], SPAN[1], "BAD_no_hand")] if annotate else []
    return Recording(emg=emg, angles=ang, fs=FS, annotations=ann + [(30.0, 0.0, "model trained")],
                     imu=imu, name="Subject_01")


def in_span(samples):
    a, b = int(SPAN[0] * FS), int((SPAN[0] + SPAN[1]) * FS)
    return (samples >= a) & (samples < b)


def test_bad_mask_covers_the_sample_bounds_of_bad_spans():
    ann = [(1.0, 0.5, "BAD_sync"), (2.0, 1.0, "model trained"), (3.0, 0.0, "BAD_ik"),
           (3.9, 5.0, "BAD_no_hand"), (-1.0, 1.002, "BAD_edge")]
    m = bad_mask(ann, 2000, 500.0)
    want = np.zeros(2000, bool)
    want[500:750] = True  # BAD_sync: 1.0 s .. 1.5 s
    want[1500] = True  # a zero-duration BAD mark marks its onset sample
    want[1950:] = True  # clipped at the end
    want[:1] = True  # clipped at the start: -1.0 s .. 0.002 s covers sample 0
    np.testing.assert_array_equal(m, want)
    assert not bad_mask(ann, 2000, 500.0, prefix="BAD_x").any()


def test_recording_bad_mask_adds_nan_angles(clean):
    rec = with_garbage(clean, np.nan, annotate=False)
    np.testing.assert_array_equal(rec.bad_mask(), in_span(np.arange(rec.n_times)))
    rec.angles[3, 5] = np.nan
    rec.annotations.append((1.0, 0.01, "BAD_sync"))
    m = rec.bad_mask()
    assert m[5] and m[500:505].all() and not m[505] and not m[6]


def test_fif_round_trip_keeps_bad_annotations(clean, tmp_path):
    rec = with_garbage(clean, 0.0)
    rec.annotations.append((33.3, 0.25, "BAD_sync"))
    back = read_recording(write_recording(rec, tmp_path / "Subject_01.fif"))
    assert [d for _, _, d in back.annotations] == [d for _, _, d in rec.annotations]
    for (o1, d1, _), (o2, d2, _) in zip(back.annotations, rec.annotations, strict=True):
        assert o1 == pytest.approx(o2, abs=1e-6) and d1 == pytest.approx(d2, abs=1e-6)
    np.testing.assert_array_equal(back.bad_mask(), rec.bad_mask())
    assert back.bad_mask().sum() == int(SPAN[1] * FS) + 125


def test_training_sequences_leave_out_targets_in_bad_spans(clean):
    rec = with_garbage(clean, 1e4)
    maker = FeatureMaker("mlp-tdf").fit([rec.emg])
    seqs = labelled_sequences(maker, [(rec.emg, rec.angles, rec.bad_mask())])
    all_ends, _ = maker.sequences(rec.emg)
    assert in_span(all_ends).sum() > 50  # the span holds many targets ...
    assert not in_span(seqs.ends).any()  # ... and none is used
    assert len(seqs.ends) + seqs.n_left_out == len(all_ends)
    assert seqs.n_left_out == in_span(all_ends).sum()
    assert np.abs(seqs.y).max() < 1e3
    # a sequence whose older windows overlap the span is kept (only the labels are bad)
    a = int(SPAN[0] * FS) + int(SPAN[1] * FS)
    assert any(a <= e < a + maker.spec.context for e in seqs.ends)


def test_training_is_unaffected_by_the_labels_in_a_bad_span(clean):
    cfg = TrainConfig(epochs=1, seed=0)
    runs = []
    for rec in (with_garbage(clean, "random", seed=1), with_garbage(clean, "random", seed=2)):
        runs.append(train_model("mlp-tdf", [(rec.emg, rec.angles, rec.bad_mask())], cfg))
    # NaN angles without an annotation, the plain (emg, angles) form: the same targets
    nan = with_garbage(clean, np.nan, annotate=False)
    runs.append(train_model("mlp-tdf", [(nan.emg, nan.angles)], cfg))
    first = runs[0]
    assert first.history["n_bad"] > 50
    for other in runs[1:]:
        for k, v in first.net.state_dict().items():
            assert torch.equal(v, other.net.state_dict()[k]), k
        np.testing.assert_array_equal(first.y_mean, other.y_mean)
        np.testing.assert_array_equal(first.lower, other.lower)
        np.testing.assert_array_equal(first.y_val_deg, other.y_val_deg)
    assert np.abs(first.y_val_deg).max() < 1e3 and first.upper.max() < 1e3


def test_intra_evaluation_ignores_bad_labels(clean):
    cfg = TrainConfig(epochs=1, seed=0)
    out = [intra_subject(with_garbage(clean, "random", seed=s), ["mlp-tdf"], 2, cfg)
           for s in (1, 2)]
    (y1, p1), (y2, p2) = out
    np.testing.assert_array_equal(y1, y2)
    assert np.abs(y1).max() < 1e3
    for kind in ("mlp-tdf", "mean"):
        np.testing.assert_array_equal(p1[kind], p2[kind])
    spec = FeatureMaker("trr").spec
    n_seq = (int(40 * FS) - spec.context) // spec.hop + 1
    ends = spec.context - 1 + spec.hop * np.arange(n_seq)
    assert len(y1) == n_seq - in_span(ends).sum()


def test_loso_scores_and_averages_only_valid_labels(clean):
    recs = [with_garbage(clean, "random", seed=s) for s in (1, 2, 3)]
    y, preds = leave_one_subject_out(recs, 0, [], TrainConfig(epochs=1))
    assert np.abs(y).max() < 1e3 and np.abs(preds["mean"]).max() < 1e3
    recs[1] = with_garbage(clean, 0.0)  # another garbage in a training subject's span
    recs[2] = with_garbage(clean, 0.0)
    y2, preds2 = leave_one_subject_out(recs, 0, [], TrainConfig(epochs=1))
    np.testing.assert_array_equal(y, y2)
    np.testing.assert_allclose(preds["mean"], preds2["mean"])


def all_bad(clean):
    rec = with_garbage(clean, 0.0)
    rec.annotations = [(0.0, 40.0, "BAD_no_hand")]
    return rec


def test_all_bad_recording_is_a_user_error(clean, tmp_path, capsys):
    rec = all_bad(clean)
    with pytest.raises(UserError, match="no valid labels for training.*BAD_no_hand"):
        rec.require_labels()
    with pytest.raises(UserError, match="only 0 training sequences with a valid label"):
        train_model("mlp-tdf", [(rec.emg, rec.angles, rec.bad_mask())], TrainConfig(epochs=1))
    with pytest.raises(UserError, match="no valid labels for evaluation"):
        intra_subject(rec, [], 2, TrainConfig(epochs=1))
    write_recording(rec, tmp_path / "data" / "Subject_01.fif")
    with pytest.raises(UserError, match="Subject_01 has no valid labels for evaluation"):
        evaluate(tmp_path / "data", "intra", ["mlp-tdf"], tmp_path / "rep", folds=2)
    code = export_main(["train", "--data", str(tmp_path / "data"), "--out",
                        str(tmp_path / "run"), "--epochs", "1"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "Subject_01 has no valid labels for training" in err and "BAD_no_hand" in err
    assert "--subjects" in err  # the fix
    assert not (tmp_path / "run").exists()


def test_train_cli_reports_the_left_out_labels(clean, tmp_path, capsys):
    write_recording(with_garbage(clean, 1e4), tmp_path / "data" / "Subject_01.fif")
    assert export_main(["train", "--data", str(tmp_path / "data"), "--out",
                        str(tmp_path / "run"), "--epochs", "1", "--bands", "simplified"]) == 0
    out = capsys.readouterr().out
    assert "(0.1 min without valid labels left out)" in out
    import json

    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["training"]["n_bad_left_out"] > 50
    assert max(run["joints"]["upper"]) < 1e3  # the garbage made no joint limit
