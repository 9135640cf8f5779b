"""Electrode-rotation augmentation at training (train_model augment="rotate")."""

import numpy as np
import pytest

from edge.errors import UserError
from edge.features import FeatureState, batch_features, make_sequences, rotate_covariances
from edge.synthetic import synthetic_recording
from export.train import (
    FeatureMaker,
    TrainConfig,
    labelled_sequences,
    rotated_training_sequences,
    train_model,
)


@pytest.fixture(scope="module")
def part():
    emg, _, ang = synthetic_recording(seed=8, subject=1, minutes=0.3)
    bad = np.zeros(emg.shape[1], bool)
    bad[3000:3600] = True  # some targets left out: the copies must follow the same mask
    return emg, ang, bad


def _rolled_raw_sequences(maker, state, emg, shift):
    """Independent: roll the raw channels (and the per-channel z-score alike)."""
    rolled = FeatureState(np.roll(state.mean, shift, axis=1), np.roll(state.std, shift, axis=1),
                          state.reference, state.reference_invsqrt)
    ends, f = batch_features(maker.spec, rolled, np.roll(emg, shift, axis=0))
    return make_sequences(maker.spec, ends, f)


def test_rotate_covariances_is_p_c_pt():
    rng = np.random.default_rng(0)
    c = rng.standard_normal((8, 8))
    p = np.roll(np.eye(8), 1, axis=0)  # p @ x == np.roll(x, 1, axis=0)
    assert np.allclose(p @ np.arange(8.0), np.roll(np.arange(8.0), 1))
    assert np.array_equal(rotate_covariances(c, 1), p @ c @ p.T)
    assert np.array_equal(rotate_covariances(rotate_covariances(c, 1), -1), c)


def test_augmented_set_is_exactly_the_rotated_recordings(part):
    emg, ang, bad = part
    maker = FeatureMaker("trr-simplified").fit([emg])
    seqs = labelled_sequences(maker, [part], training=True)
    plus, minus = rotated_training_sequences(maker, [part], seqs)
    state = maker.training_state(0)
    for got, shift in ((plus, 1), (minus, -1)):
        ends, want = _rolled_raw_sequences(maker, state, emg, shift)
        keep = np.isin(ends, seqs.ends)
        assert got.shape == seqs.x.shape
        assert np.allclose(got, want[keep].astype(np.float32), atol=1e-5)
        assert not np.allclose(got, seqs.x, atol=1e-2)  # a real change of the features


def test_train_model_adds_two_copies_of_the_training_sequences_only(part):
    cfg = TrainConfig(epochs=1, seed=0)
    plain = train_model("trr-simplified", [part], cfg)
    aug = train_model("trr-simplified", [part], cfg, augment="rotate")
    assert aug.history["n_train"] == 3 * plain.history["n_train"]
    assert aug.history["n_val"] == plain.history["n_val"]
    assert np.array_equal(aug.x_val, plain.x_val)  # no rotated copy in validation
    assert aug.history["augment"] == "rotate" and plain.history["augment"] is None


def test_augment_refused_for_time_domain_features_and_unknown_names(part):
    with pytest.raises(UserError, match="needs covariance features"):
        train_model("mlp-tdf", [part], TrainConfig(epochs=1), augment="rotate")
    with pytest.raises(UserError, match="choose rotate"):
        train_model("trr-simplified", [part], TrainConfig(epochs=1), augment="mirror")
