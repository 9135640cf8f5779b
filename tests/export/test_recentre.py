"""Re-centred training: each recording on its own z-score and Riemannian mean
(edge.features.fit_recentred, export.train.FeatureMaker / train_model with recentre)."""

import json

import numpy as np
import pytest

from edge.features import (
    FeatureSpec,
    FeatureState,
    batch_features,
    fit_recentred,
    fit_state,
    log_distance_stats,
    tangent_distances,
)
from edge.synthetic import synthetic_recording
from export.train import FeatureMaker, TrainConfig, labelled_sequences, save_run, train_model


def _pyriemann_distance():
    """pyriemann's affine-invariant distance (its module moved in 0.12)."""
    try:
        from pyriemann.geometry.distance import distance_riemann
    except ImportError:
        from pyriemann.utils.distance import distance_riemann
    return distance_riemann


@pytest.fixture(scope="module")
def spec():
    return FeatureSpec.design("simplified")


@pytest.fixture(scope="module")
def two_sessions():
    """Two recordings of different subjects, the second with much larger contact gains."""
    a = synthetic_recording(seed=5, subject=1, minutes=0.4)
    b = synthetic_recording(seed=5, subject=2, minutes=0.4)
    gains = np.linspace(0.5, 3.0, 8)[:, None]
    return (a[0], a[2]), (gains * b[0], b[2])


def test_one_recording_recentred_state_is_the_pooled_state(spec, two_sessions):
    emg = two_sessions[0][0]
    stored, own = fit_recentred(spec, [emg])
    old = fit_state(spec, [emg])
    for k in ("mean", "std", "reference", "reference_invsqrt"):
        assert np.array_equal(getattr(stored, k), getattr(old, k)), k
        assert np.array_equal(getattr(own[0], k), getattr(old, k)), k
    assert stored.recentred and not old.recentred
    assert stored.distance_stats.shape == (1, 2)


def test_one_recording_training_features_unchanged_by_recentring(two_sessions):
    emg, ang = two_sessions[0]
    new = FeatureMaker("trr-simplified").fit([emg])
    old = FeatureMaker("trr-simplified", recentre=False).fit([emg])
    a = labelled_sequences(new, [(emg, ang)], training=True)
    b = labelled_sequences(old, [(emg, ang)], training=True)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.ends, b.ends)
    # and a recording not trained on is featurised with the same (stored) state
    assert np.array_equal(new.sequences(emg)[1], old.sequences(emg)[1])


def test_each_recording_is_centred_on_its_own_mean(spec, two_sessions):
    emgs = [s[0] for s in two_sessions]
    stored, own = fit_recentred(spec, emgs)
    for emg, state in zip(emgs, own, strict=True):
        ref = fit_state(spec, [emg])
        assert np.array_equal(state.reference, ref.reference)
        assert np.array_equal(state.mean, ref.mean) and np.array_equal(state.std, ref.std)
        # at its own Riemannian mean the tangent vectors of a recording average to ~0
        f = batch_features(spec, state, emg)[1]
        assert np.abs(f.mean(axis=0)).max() < 1e-6 * np.abs(f).max() + 1e-8
    # the pooled state does not centre the recording with the large gains
    f = batch_features(spec, stored, emgs[1])[1]
    assert np.abs(f.mean(axis=0)).max() > 0.1
    pooled = fit_state(spec, emgs)
    assert np.array_equal(stored.reference, pooled.reference)


def test_parts_of_one_group_share_one_state(spec, two_sessions):
    emg = two_sessions[0][0]
    parts = [emg[:, :6000], emg[:, 6000:]]
    stored, own = fit_recentred(spec, parts, groups=["r", "r"])
    both = fit_state(spec, parts)
    assert own[0] is own[1]
    assert np.array_equal(own[0].reference, both.reference)
    assert np.array_equal(stored.reference, both.reference)
    _, apart = fit_recentred(spec, parts)
    assert not np.allclose(apart[0].reference, apart[1].reference)


def test_distance_stats_against_pyriemann(spec, two_sessions):
    from edge.features import band_covariances

    distance_riemann = _pyriemann_distance()

    emgs = [s[0] for s in two_sessions]
    stored, own = fit_recentred(spec, emgs)
    logs = []
    for emg, state in zip(emgs, own, strict=True):
        _, covs = band_covariances(spec, state, emg)
        logs += [np.log(distance_riemann(c, state.reference[0])) for c in covs[0]]
    want = [np.mean(logs), np.std(logs)]
    assert np.allclose(stored.distance_stats[0], want, rtol=1e-6)


def test_tangent_norm_is_the_riemannian_distance(spec, two_sessions):
    from edge.features import band_covariances

    distance_riemann = _pyriemann_distance()

    emg = two_sessions[1][0][:, :3000]
    state = fit_state(spec, [two_sessions[0][0]])
    _, covs = band_covariances(spec, state, emg)
    d = tangent_distances(spec, batch_features(spec, state, emg)[1])
    want = [distance_riemann(c, state.reference[0]) for c in covs[0]]
    assert np.allclose(d[:, 0], want, rtol=1e-8)


def test_log_distance_stats_floor_and_shape():
    stats = log_distance_stats(np.full((5, 3), 2.0))
    assert stats.shape == (3, 2)
    assert np.allclose(stats[:, 0], np.log(2.0)) and np.all(stats[:, 1] > 0)
    with pytest.raises(ValueError, match="n_windows"):
        log_distance_stats(np.zeros((0, 3)))


def test_feature_state_round_trip_and_schema1_dict(spec, two_sessions):
    stored, _ = fit_recentred(spec, [two_sessions[0][0]])
    back = FeatureState.from_dict(json.loads(json.dumps(stored.to_dict())))
    assert back.recentred and np.array_equal(back.distance_stats, stored.distance_stats)
    old = {k: v for k, v in stored.to_dict().items()
           if k not in ("recentred", "distance_stats")}
    s1 = FeatureState.from_dict(old)
    assert s1.recentred is False and s1.distance_stats is None
    with pytest.raises(ValueError, match="distance_stats"):
        FeatureState(stored.mean, stored.std, stored.reference,
                     distance_stats=np.array([[0.0, 0.0]]))


def test_train_model_recentre_on_and_off_recorded(two_sessions, tmp_path):
    parts = list(two_sessions)
    cfg = TrainConfig(epochs=1, seed=0)
    on = train_model("trr-simplified", parts, cfg)
    off = train_model("trr-simplified", parts, cfg, recentre=False)
    assert on.maker.state.recentred and on.maker.state.distance_stats is not None
    assert not off.maker.state.recentred and off.maker.state.distance_stats is None
    # the second recording's training features differ: its own state against the pooled one
    a = labelled_sequences(on.maker, parts, training=True)
    b = labelled_sequences(off.maker, parts, training=True)
    assert np.array_equal(a.ends, b.ends) and not np.allclose(a.x, b.x)
    run = json.loads((save_run(on, tmp_path / "run", ["a", "b"], cfg) / "run.json").read_text())
    assert run["fitted"]["recentred"] is True and run["training"]["recentre"] is True
    assert len(run["fitted"]["distance_stats"]) == 1


def test_evaluate_cross_session_column(tmp_path, capsys):
    from export.cli import main as export_main
    from export.synth import write_synthetic

    data = tmp_path / "data"
    write_synthetic(data, subjects=1, minutes=0.5, seed=4, donned=True)
    out = tmp_path / "rep"
    assert export_main(["evaluate", "--data", str(data), "--protocol", "intra", "--folds", "2",
                        "--epochs", "1", "--models", "trr-simplified", "--adapt", "6",
                        "--out", str(out)]) == 0
    rows = [r.split(",") for r in (out / "results.csv").read_text().splitlines()[1:]]
    intra = {(r[1], r[2]) for r in rows if r[0] == "intra"}
    cross = {(r[1], r[2]): float(r[4]) for r in rows if r[0] == "cross-session" and
             r[3] == "mae"}
    assert intra == {("trr-simplified", "Subject_01"), ("mean", "Subject_01")}
    assert set(cross) == {(m, "Subject_01_donned") for m in
                          ("trr-simplified", "trr-simplified+adapt", "mean")}
    # adapting changes the device's angles on the donned session
    assert cross[("trr-simplified", "Subject_01_donned")] != \
        cross[("trr-simplified+adapt", "Subject_01_donned")]
    report = (out / "report.md").read_text()
    assert "## Cross-session" in report and "first 6 s" in report
    assert "cross-session trr-simplified+adapt" in capsys.readouterr().out


def test_evaluate_adapt_needs_donned_sessions(tmp_path, capsys):
    from export.cli import main as export_main
    from export.synth import write_synthetic

    write_synthetic(tmp_path / "data", subjects=1, minutes=0.3, seed=4)
    assert export_main(["evaluate", "--data", str(tmp_path / "data"), "--protocol", "intra",
                        "--folds", "2", "--epochs", "1", "--models", "trr-simplified",
                        "--adapt", "6", "--out", str(tmp_path / "rep")]) == 1
    err = capsys.readouterr().err
    assert "--adapt needs re-donned sessions" in err and "synth --donned" in err
    assert not (tmp_path / "rep").exists()  # refused before any training


def test_stretch_gives_each_training_recording_dispersion_one_per_band(two_sessions):
    """The study option of benchmarks.new_person_options: after re-centring, each training
    recording's vectors are scaled per band to a mean squared norm of 1; without it the
    features are those of a plain re-centred maker."""
    parts = list(two_sessions)
    plain = FeatureMaker("trr").fit([p[0] for p in parts])
    stretched = FeatureMaker("trr", stretch=True).fit([p[0] for p in parts])
    spec = stretched.spec
    for i, (emg, _) in enumerate(parts):
        _, f = batch_features(spec, stretched.training_state(i), emg)
        raw = (tangent_distances(spec, f) ** 2).mean(axis=0)
        assert not np.allclose(raw, 1.0)  # the stretch has something to do
        _, x = stretched.sequences(emg, stretched.training_state(i), stretched.training_scale(i))
        _, x0 = plain.sequences(emg, plain.training_state(i))
        blocks = x0.reshape(len(x0), -1, spec.n_bands, x0.shape[-1] // spec.n_bands)
        # one factor per band, 1 / sqrt(dispersion)
        want = blocks * stretched.training_scale(i)[:, None]
        np.testing.assert_allclose(x.reshape(blocks.shape), want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stretched.training_scale(i), 1 / np.sqrt(raw), rtol=1e-12)
    # a recording not trained on gets its own factor: its own vectors' dispersion is 1
    _, x = stretched.sequences(parts[0][0], stretched.training_state(0))
    last = x[:, -1].astype(float)
    np.testing.assert_allclose((tangent_distances(spec, last) ** 2).mean(axis=0), 1.0, rtol=0.05)
    assert plain.training_scale(0) is None
    with pytest.raises(ValueError, match="recentre"):
        FeatureMaker("trr", recentre=False, stretch=True)
