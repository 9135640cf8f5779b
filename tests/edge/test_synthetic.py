import numpy as np
import pytest
from sklearn.linear_model import Ridge

from edge.features import FeatureSpec, batch_features, fit_state
from edge.synthetic import JOINT_NAMES, SyntheticSubject, synthetic_recording


def test_same_seed_same_data_any_chunking():
    whole = SyntheticSubject(seed=4, subject=2).generate(4000)
    gen = SyntheticSubject(seed=4, subject=2)
    parts = [gen.generate(n) for n in (1, 13, 500, 2486, 1000)]
    for w, p in zip(whole, zip(*parts, strict=True), strict=True):
        np.testing.assert_allclose(np.concatenate(p, axis=1), w, rtol=0, atol=1e-9)


def test_seeds_and_subjects_differ():
    a = SyntheticSubject(seed=0, subject=1).generate(2000)[0]
    b = SyntheticSubject(seed=1, subject=1).generate(2000)[0]
    c = SyntheticSubject(seed=0, subject=2).generate(2000)[0]
    assert not np.allclose(a, b)
    assert not np.allclose(a, c)


def test_population_people_share_the_layout_and_differ_in_their_own_ways():
    """Population mode: the muscles' angles and spectra of two people stay within their
    personal perturbations of one layout, where two default subjects do not; each person
    is still their own (other mixing, other signal), and generation stays chunk-invariant."""
    a, b = (SyntheticSubject(seed=0, subject=s, population=True) for s in (1, 2))
    u, v = (SyntheticSubject(seed=0, subject=s) for s in (1, 2))

    def apart(x, y):
        ratio = np.abs(np.log(x.centre_hz / y.centre_hz)).max()
        angle = np.abs(np.angle(np.exp(1j * (x.phi - y.phi)))).max()
        return ratio, angle

    ratio, angle = apart(a, b)
    assert ratio < np.log(1.1 * 1.05) * 2 + 1e-9 and angle < 0.12 * 6, (ratio, angle)
    ratio_u, angle_u = apart(u, v)
    assert ratio_u > 0.3 or angle_u > 1.0, (ratio_u, angle_u)
    assert not np.allclose(a.mixing, b.mixing)
    assert a.range_mcp != b.range_mcp
    whole = SyntheticSubject(seed=0, subject=2, population=True).generate(3000)
    gen = SyntheticSubject(seed=0, subject=2, population=True)
    parts = [gen.generate(n) for n in (7, 993, 2000)]
    for w, p in zip(whole, zip(*parts, strict=True), strict=True):
        np.testing.assert_allclose(np.concatenate(p, axis=1), w, rtol=0, atol=1e-9)
    assert not np.allclose(whole[0], SyntheticSubject(seed=0, subject=2).generate(3000)[0])


def test_ranges_and_shapes(synth_subject):
    emg, imu, angles = synth_subject
    assert emg.shape[0] == 8 and imu.shape[0] == 6 and angles.shape[0] == len(JOINT_NAMES)
    assert angles.max() <= 180.0 + 1e-9 and angles.min() > 60.0
    assert np.all(angles.std(axis=1) > 3.0)  # every joint moves
    assert 5.0 < np.median(np.abs(emg)) < 500.0  # µV scale
    assert np.all(np.isfinite(emg))


def test_powerline_present_in_raw_emg(synth_subject):
    emg = synth_subject[0][0, :20000]
    spec = np.abs(np.fft.rfft(emg - emg.mean()))
    freqs = np.fft.rfftfreq(emg.size, 1 / 500)
    line = spec[np.argmin(np.abs(freqs - 50))]
    assert line > 10 * np.median(spec[(freqs > 20) & (freqs < 45)])


def test_offset_delays_angles():
    lag_ms = 100
    _, _, plain = synthetic_recording(seed=2, subject=1, minutes=0.2)
    _, _, lagged = synthetic_recording(seed=2, subject=1, minutes=0.2, offset_ms=lag_ms)
    d = lag_ms * 500 // 1000
    np.testing.assert_allclose(lagged[:, d:], plain[:, :-d])


def test_negative_offset_rejected():
    with pytest.raises(ValueError, match="offset_ms"):
        SyntheticSubject(offset_ms=-5)


@pytest.mark.parametrize("bands", ["paper", "simplified"])
def test_ridge_on_features_beats_training_mean(synth_subject, bands):
    """The generator carries learnable information: fails on noise-only EMG."""
    emg, _, angles = synth_subject
    spec = FeatureSpec.design(bands)
    split = int(emg.shape[1] * 0.75)
    state = fit_state(spec, [emg[:, :split]])
    ends, x = batch_features(spec, state, emg)
    y = angles[:, ends].T
    train, test = ends < split - spec.window, ends >= split
    pred = Ridge(alpha=1.0).fit(x[train], y[train]).predict(x[test])
    mse = ((pred - y[test]) ** 2).mean(axis=0)
    mean_mse = ((y[test] - y[train].mean(axis=0)) ** 2).mean(axis=0)
    nmse = float(np.mean(mse / mean_mse))
    assert nmse < 0.75, nmse


def test_ridge_fails_when_emg_is_replaced_by_noise(synth_subject):
    """Control for the test above: the same procedure on pure noise does not learn."""
    _, _, angles = synth_subject
    emg = np.random.default_rng(0).standard_normal((8, angles.shape[1])) * 30
    spec = FeatureSpec.design("paper")
    split = int(emg.shape[1] * 0.75)
    state = fit_state(spec, [emg[:, :split]])
    ends, x = batch_features(spec, state, emg)
    y = angles[:, ends].T
    train, test = ends < split - spec.window, ends >= split
    pred = Ridge(alpha=1.0).fit(x[train], y[train]).predict(x[test])
    nmse = np.mean(((pred - y[test]) ** 2).mean(0) / ((y[test] - y[train].mean(0)) ** 2).mean(0))
    assert nmse > 0.9


def test_contact_drift_scales_each_electrodes_muscle_signal_over_the_session():
    """The drift multiplies electrode k's muscle signal by exp(d_k · minutes) (noise,
    powerline and baseline drift stay as they were); any chunking gives the same samples."""
    d = np.array([0.3, -0.3, 0.0, 0.2, -0.2, 0.1, -0.1, 0.0])
    n = 2 * 60 * 500
    quiet = []
    for drift in (None, d):
        gen = SyntheticSubject(0, 2, population=True, contact_drift=drift)
        gen.noise_uv, gen.line_uv, gen.drift_uv = 0.0, 0.0 * gen.line_uv, 0.0 * gen.drift_uv
        quiet.append(gen.generate(n)[0])
    t = np.arange(n) / 500.0 / 60.0
    np.testing.assert_allclose(quiet[1], quiet[0] * np.exp(d[:, None] * t), rtol=1e-9,
                               atol=1e-9)
    whole = SyntheticSubject(0, 2, population=True, contact_drift=d).generate(n)[0]
    again = SyntheticSubject(0, 2, population=True, contact_drift=d)
    chunks = np.concatenate([again.generate(k)[0] for k in (1, 4999, 20000, n - 25000)], axis=1)
    np.testing.assert_array_equal(chunks, whole)
    plain = SyntheticSubject(0, 2, population=True).generate(n)[0]
    assert np.abs(whole[:, -500:] - plain[:, -500:]).max() > 1.0  # it does change the signal
