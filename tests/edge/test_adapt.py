"""The adaptation switch (edge.adapt): exact re-centring, chunk independence, no sequence
mixing two geometries, the off case bit for bit, drift following, rotation, config keys."""

from types import SimpleNamespace

import numpy as np
import pytest
from testkit import count_fused

from edge.adapt import MIN_WINDOWS, Adaptation
from edge.config import load_config
from edge.core.tangent import riemannian_mean
from edge.errors import UserError
from edge.features import (
    FeatureSpec,
    SequenceBuffer,
    StreamingFeatures,
    batch_features,
    filter_bands,
    fit_state,
    make_sequences,
)
from edge.pipeline import Pipeline
from edge.synthetic import synthetic_recording

FS = 500


@pytest.fixture(scope="module")
def setup():
    spec = FeatureSpec.design("paper")
    train = synthetic_recording(seed=3, subject=1, minutes=0.5)[0]
    state = fit_state(spec, [train])
    session = synthetic_recording(seed=7, subject=2, minutes=0.4)[0]  # another "session"
    return spec, state, train, session


def stream(spec, state, emg, chunks, **kw):
    """Window ends, vectors, valid flags and the switch position of a streamed recording."""
    ad = Adaptation(spec, state, kw.pop("step", spec.hop), **kw)
    sf = StreamingFeatures(spec, state, step=ad.step, invalid="skip", adaptation=ad)
    ends, vecs, valid, switch = [], [], [], None
    pos = 0
    for n in chunks:
        sf.push(emg[:, pos : pos + n])
        if sf.switch_index is not None:
            switch = len(ends) + sf.switch_index
        ends += sf.ends.tolist()
        vecs.append(sf.vectors.copy())
        valid += sf.valid.tolist()
        pos += n
        if pos >= emg.shape[1]:
            break
    return np.array(ends), np.concatenate(vecs), np.array(valid), switch, ad


def random_chunks(seed, n_total):
    rng = np.random.default_rng(seed)
    return rng.integers(1, 400, size=n_total).tolist()


def test_switch_is_exactly_the_batch_features_of_the_session_state(setup):
    spec, state, _, session = setup
    ends, vecs, _, switch, ad = stream(spec, state, session, random_chunks(0, 5000),
                                       seconds=5.0)
    assert ad.adapted and ad.status() == "adapted"
    # the first window whose last sample is at or after 5 s
    assert ends[switch] == 2499 and ends[switch - 1] < 2499
    # the session's z-score: mean and std of its band signals over its first 5 s
    banded = filter_bands(spec, session)[..., :2500]
    new = ad.adapted_state()
    assert np.allclose(new.mean, banded.mean(axis=-1), rtol=1e-9, atol=1e-9)
    assert np.allclose(new.std, banded.std(axis=-1), rtol=1e-9)
    # its references: the Riemannian mean of its windows on the hop grid before the switch,
    # each computed from scratch under the new z-score
    e_new, f_new = batch_features(spec, new, session)
    from edge.features import band_covariances

    _, covs = band_covariances(spec, new, session)
    for b in range(spec.n_bands):
        want = riemannian_mean(covs[b, :switch])
        assert np.allclose(new.reference[b], want, atol=1e-8)
    e_old, f_old = batch_features(spec, state, session)
    assert np.array_equal(ends, e_old)
    # before the switch the bundle's geometry, from the switch on the session's
    assert np.abs(vecs[:switch] - f_old[:switch]).max() < 1e-9
    assert np.abs(vecs[switch:] - f_new[switch:]).max() < 1e-9
    # the session's windows sit at its own mean after the switch: the distances shrink
    dist = np.linalg.norm(vecs.reshape(len(vecs), spec.n_bands, -1), axis=-1)
    assert dist[switch:].mean() < 0.8 * dist[:switch].mean()


def test_the_switch_does_not_depend_on_the_chunking(setup):
    spec, state, _, session = setup
    a = stream(spec, state, session, random_chunks(1, 5000), seconds=4.0, step=25)
    b = stream(spec, state, session, [session.shape[1]], seconds=4.0, step=25)
    assert a[3] == b[3]
    assert np.array_equal(a[0], b[0])
    assert np.abs(a[1] - b[1]).max() < 1e-10


def test_off_is_bit_for_bit_the_features_without_it(setup):
    spec, state, _, session = setup
    chunks = random_chunks(2, 5000)
    ends, vecs, valid, switch, ad = stream(spec, state, session, chunks)  # off, gate off
    assert not ad.active and switch is None and ad.status() == "off"
    sf = StreamingFeatures(spec, state, invalid="skip")
    ref_v, pos = [], 0
    for n in chunks:
        sf.push(session[:, pos : pos + n])
        ref_v.append(sf.vectors.copy())
        pos += n
        if pos >= session.shape[1]:
            break
    assert np.array_equal(vecs, np.concatenate(ref_v))  # exactly, not approximately


class RecordingModel:
    """Records every input sequence; predicts zeros."""

    def __init__(self, n_joints=15):
        self.seqs = []
        self.n_joints = n_joints

    def predict_one(self, seq):
        self.seqs.append(np.array(seq, dtype=float))
        return np.zeros(self.n_joints, dtype=np.float32)


@pytest.mark.parametrize("step", [50, 10])
def test_no_sequence_mixes_two_geometries_and_none_is_lost(setup, step):
    spec, state, _, session = setup
    bundle = SimpleNamespace(spec=spec, state=state)
    model = RecordingModel()
    ts = []
    pipe = Pipeline(bundle, model, step, adapt_s=4.0,
                    on_prediction=lambda t, raw, g: ts.append(t))
    for i in range(0, session.shape[1], 23):
        pipe.push(session[:, i : i + 23])
    ts = np.array(ts)
    assert pipe.adaptation.adapted
    assert np.all(np.diff(ts) == step)  # no gap at the switch
    e_old, f_old = batch_features(spec, state, session, step=step)
    e_new, f_new = batch_features(spec, pipe.adaptation.adapted_state(), session, step=step)
    t_old, s_old = make_sequences(spec, e_old, f_old, step=step)
    _, s_new = make_sequences(spec, e_new, f_new, step=step)
    assert np.array_equal(t_old, ts)
    seqs = np.stack(model.seqs)
    switch = pipe.adaptation.switch_sample
    before, after = ts < switch, ts >= switch
    assert before.any() and after.any()
    # float32 model input: every sequence entirely in one geometry
    assert np.abs(seqs[before] - s_old[before]).max() < 1e-5
    assert np.abs(seqs[after] - s_new[after]).max() < 1e-5
    # ... and the first one after the switch is not also close to the old geometry
    assert np.abs(seqs[after][0] - s_old[after][0]).max() > 1e-2


def test_sequence_buffer_replace_touches_only_the_named_windows(specs):
    spec = specs["simplified"]
    buf = SequenceBuffer(spec)
    for k in range(12):
        buf.append(149 + 50 * k, np.full(spec.n_features, k), valid=k != 5)
    ends = np.array([149 + 50 * 11, 149 + 50 * 5, 149 + 50 * 7, 12345])
    buf.replace(ends, np.full((4, spec.n_features), -1.0), np.array([True, True, False, True]))
    out = np.zeros((spec.seq_len, spec.n_features))
    buf.sequence(out)
    got = out[:, 0].tolist()  # windows 2..11
    assert got == [2, 3, 4, -1, 6, -1, 8, 9, 10, -1]
    assert not buf.ready()  # window 5 stays invalid, window 7 became invalid


def test_a_gap_keeps_what_was_collected(setup):
    spec, state, _, session = setup
    ad = Adaptation(spec, state, spec.hop, seconds=4.0)
    sf = StreamingFeatures(spec, state, invalid="skip", adaptation=ad)
    sf.push(session[:, :1500])
    n = ad.n_collected
    assert n > 0 and ad.status() == "adapting (1 s left)"
    sf.reset()  # a reconnect
    sf.push(session[:, 3000:3400])
    assert not ad.adapted and ad.n_collected > n
    sf.push(session[:, 3400:3700])
    assert ad.adapted  # 1500 + 400 + 300 >= 2000 samples of signal in all


def test_too_few_clean_windows_postpone_the_switch(setup, caplog):
    spec, state, _, session = setup
    bad = session.copy()
    bad[:, : 2500 - 10 * spec.hop] = np.nan  # only ~10 clean windows before 5 s
    ad = Adaptation(spec, state, spec.hop, seconds=5.0)
    sf = StreamingFeatures(spec, state, invalid="skip", adaptation=ad)
    sf.push(bad[:, :2600])
    assert not ad.adapted and ad.n_collected < MIN_WINDOWS
    assert "collecting until" in caplog.text
    sf.push(bad[:, 2600:5000])
    assert ad.adapted and ad.n_collected >= MIN_WINDOWS


def test_drift_following_tracks_a_slow_change_and_stays_spd(setup):
    spec, state, _, session = setup
    drifting = session.copy()
    n = drifting.shape[1]
    gain = np.linspace(1.0, 2.0, n)  # channel 0's contact improves over the session
    drifting[0] *= gain
    args = dict(seconds=3.0, potato_sigma=0.0)
    still = stream(spec, state, drifting, [n], rate=0.0, **args)[4]
    moving = stream(spec, state, drifting, [n], rate=0.02, **args)[4]
    assert moving.n_drift_updates > 0 and still.n_drift_updates == 0
    for ref in moving.reference:
        assert np.all(np.linalg.eigvalsh(ref) > 0)
    # the reference of the last seconds, computed from scratch
    from edge.features import band_covariances

    _, covs = band_covariances(spec, still.adapted_state(), drifting)
    from edge.adapt import riemann_distance

    late = np.stack([riemannian_mean(covs[b, -50:]) for b in range(spec.n_bands)])
    assert riemann_distance(moving.reference, late).sum() < \
        0.7 * riemann_distance(still.reference, late).sum()


def test_drift_is_not_dragged_by_an_artifact_burst(setup):
    spec, state, _, session = setup
    burst = session.copy()
    burst[:, 6000:7500] *= 30.0  # 3 s of a bad contact on every channel
    args = dict(seconds=3.0, rate=0.05)
    gated = stream(spec, state, burst, [burst.shape[1]], potato_sigma=3.0, **args)[4]
    clean = stream(spec, state, session, [session.shape[1]], potato_sigma=3.0, **args)[4]
    from edge.adapt import riemann_distance

    assert gated.n_artifacts > 20
    assert riemann_distance(gated.reference, clean.reference).max() < 0.5


def test_rotation_is_found_and_undone(setup):
    spec, state, train, _ = setup
    rolled = np.roll(train, 1, axis=0)  # the ring rotated by one electrode
    plain = stream(spec, state, train, [train.shape[1]], seconds=5.0)
    rot = stream(spec, state, rolled, [rolled.shape[1]], seconds=5.0, rotation=True)
    assert rot[4].shift == -1 and rot[4].perm is not None
    assert np.abs(rot[1][rot[3]:] - plain[1][plain[3]:]).max() < 1e-6
    # the unrotated recording keeps the identity
    same = stream(spec, state, train, [train.shape[1]], seconds=5.0, rotation=True)[4]
    assert same.perm is None and same.shift == 0


def test_config_keys_defaults_and_ranges(tmp_path):
    cfg = load_config(None)
    assert (cfg.adapt.seconds, cfg.adapt.rate, cfg.adapt.rotation) == (60.0, 0.0, True)
    assert cfg.potato.threshold_sigma == 3.0
    for text, what in (("adapt:\n  seconds: -1\n", "adapt.seconds"),
                       ("adapt:\n  rate: 2\n", "adapt.rate"),
                       ("adapt:\n  rotation: 1\n", "adapt.rotation"),
                       ("potato:\n  threshold_sigma: 0.5\n", "potato.threshold_sigma"),
                       ("potato:\n  sigma: 3\n", "potato.sigma")):
        p = tmp_path / "c.yaml"
        p.write_text(text)
        with pytest.raises(UserError, match=what.replace(".", r"\.")):
            load_config(p)
    p.write_text("adapt:\n  seconds: 0\n  rate: 0.01\npotato:\n  threshold_sigma: 0\n")
    cfg = load_config(p)
    assert cfg.adapt.seconds == 0 and cfg.potato.threshold_sigma == 0


@pytest.mark.parametrize("step", [50, 10])
def test_the_fused_steady_state_step_adapts_as_the_general_path(setup, step):
    """The device's one-step chunks take the fused step (StreamingFeatures._fast) with an
    adaptation too: the same windows, flags, switch and adaptation state, bit for bit, as
    the general path, through collection, the switch (with a rotation), drift following
    and the artifact gate."""
    spec, state, train, _ = setup
    emg = np.roll(train, 1, axis=0)  # the ring rotated by one electrode
    emg[:, 9000:10000] *= 30.0  # an artifact burst after the switch
    emg[3, 11000:11004] = np.nan  # bad samples: those chunks take the general path
    out = []
    for fused in (True, False):
        ad = Adaptation(spec, state, step, seconds=4.0, rate=0.05, rotation=True,
                        potato_sigma=3.0)
        sf = StreamingFeatures(spec, state, step=step, invalid="skip", adaptation=ad)
        assert sf._fast is not None
        if fused:
            calls = count_fused(sf)
        else:
            calls, sf._fast = [], None
        rows, switch = [], None
        for i in range(0, emg.shape[1], step):
            sf.push(emg[:, i : i + step])
            if sf.switch_index is not None:
                switch = len(rows) + sf.switch_index
            rows += [(e, v.copy(), ok, art) for e, v, ok, art in
                     zip(sf.ends, sf.vectors, sf.valid, sf.artifact, strict=True)]
        out.append((rows, switch, ad, sum(calls)))
    (fused, s1, ad1, n_fused), (general, s2, ad2, _) = out
    assert n_fused > 0.9 * len(general)  # nearly every window took the fused step
    assert s1 == s2 is not None and ad1.shift == ad2.shift == -1
    assert len(fused) == len(general)
    for a, b in zip(fused, general, strict=True):
        assert a[0] == b[0] and a[2] == b[2] and a[3] == b[3]
        np.testing.assert_array_equal(a[1], b[1])
    assert ad1.n_artifacts == ad2.n_artifacts > 0
    np.testing.assert_array_equal(ad1.reference, ad2.reference)


def test_a_session_handed_over_adapted_is_folded_in_from_its_first_window(setup):
    """A reload to a bundle with the same features hands the adapted session to a new
    StreamingFeatures (Pipeline.release_session): it starts in the session's geometry,
    its windows the batch features under the session's state."""
    spec, state, _, session = setup
    ad = Adaptation(spec, state, spec.hop, seconds=5.0)
    first = StreamingFeatures(spec, state, invalid="skip", adaptation=ad)
    first.push(session[:, :3000])
    assert ad.adapted
    first.reset()  # what release_session does: the stream ends here for it
    second = StreamingFeatures(spec, state, invalid="skip", adaptation=ad)
    rest = session[:, 3000:]
    vecs = []
    for i in range(0, rest.shape[1], 173):
        second.push(rest[:, i : i + 173])
        vecs.append(second.vectors.copy())
    vecs = np.concatenate(vecs)
    _, want = batch_features(spec, ad.adapted_state(), rest)
    assert len(vecs) == len(want) > 50
    assert np.abs(vecs - want).max() < 1e-9
