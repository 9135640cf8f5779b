"""The raw-EMG inputs of the workstation baselines (edge/rawemg.py) against independent code."""

import numpy as np
import pytest
from scipy import signal

from edge.errors import InvalidSignalError, UserError
from edge.features import FeatureSpec, batch_features, fit_state, make_sequences
from edge.rawemg import (
    ENVELOPE_HZ,
    design_envelope,
    fit_raw_scale,
    raw_sequences,
    raw_windows,
    sequence_ends,
    standardised,
)
from edge.synthetic import synthetic_recording
from edge.tdf import fit_tdf_scale


@pytest.fixture(scope="module")
def emg():
    return synthetic_recording(seed=11, subject=1, minutes=0.2)[0]


@pytest.fixture(scope="module")
def spec():
    return FeatureSpec.design("paper")


def independent(spec, emg, envelope):
    """The whole signal through scipy.signal.sosfilt, z-scored on itself."""
    x = signal.sosfilt(spec.preprocess_sos, emg, axis=-1)
    if envelope:
        sos = signal.butter(2, 10.0, btype="lowpass", fs=spec.fs, output="sos")
        x = signal.sosfilt(sos, np.abs(x), axis=-1)
    return (x - x.mean(axis=1, keepdims=True)) / x.std(axis=1, keepdims=True)


@pytest.mark.parametrize("kind", ["raw", "envelope"])
def test_sequences_are_the_last_context_samples_of_the_filtered_z_scored_signal(
        spec, emg, kind):
    scale = fit_raw_scale(spec, [emg], kind)
    ends, x = raw_sequences(spec, scale, emg, kind)
    want = independent(spec, emg, kind == "envelope")
    assert x.dtype == np.float32 and x.shape == (len(ends), spec.context, spec.n_channels)
    for i in (0, 7, len(ends) - 1):
        e = ends[i]
        np.testing.assert_allclose(x[i], want[:, e - spec.context + 1 : e + 1].T, atol=2e-5,
                                   rtol=1e-5)
    # ends of the covariance features for the same recording: context - 1 + hop * k
    cov_ends, _ = make_sequences(spec, *batch_features(spec, fit_state(spec, [emg]), emg))
    np.testing.assert_array_equal(ends, cov_ends)
    assert ends[0] == spec.context - 1 == 599 and set(np.diff(ends)) == {spec.hop}


def test_the_envelope_is_smooth_and_the_raw_signal_is_not(spec, emg):
    raw = standardised(spec, fit_raw_scale(spec, [emg], "raw"), emg, "raw")
    env = standardised(spec, fit_raw_scale(spec, [emg], "envelope"), emg, "envelope")
    # unit variance both; sample-to-sample change far smaller for the 10 Hz envelope
    np.testing.assert_allclose(env.std(axis=0), 1.0, atol=1e-4)
    assert np.abs(np.diff(env, axis=0)).mean() < 0.1 * np.abs(np.diff(raw, axis=0)).mean()


def test_envelope_filter_is_a_10_hz_second_order_butterworth():
    sos = design_envelope(500.0)
    w, h = signal.sosfreqz(sos, worN=[0.0, ENVELOPE_HZ, 100.0], fs=500.0)
    gain = np.abs(h)
    assert gain[0] == pytest.approx(1.0, abs=1e-9)
    assert gain[1] == pytest.approx(1 / np.sqrt(2), abs=1e-6)  # -3 dB at the cutoff
    # second order: |H| = 1 / sqrt(1 + r^4) with r the prewarped frequency ratio
    r = np.tan(np.pi * 100.0 / 500.0) / np.tan(np.pi * ENVELOPE_HZ / 500.0)
    assert gain[2] == pytest.approx(1 / np.sqrt(1 + r**4), rel=1e-6)
    with pytest.raises(ValueError, match="cutoff"):
        design_envelope(15.0)


def test_raw_scale_is_the_tdf_scale_and_a_flat_channel_divides_by_one(spec, emg):
    np.testing.assert_array_equal(fit_raw_scale(spec, [emg], "raw"), fit_tdf_scale(spec, [emg]))
    flat = emg.copy()
    flat[3] = 0.0
    scale = fit_raw_scale(spec, [flat, flat], "envelope")
    assert scale.shape == (2, 8) and scale[1, 3] == 1.0 and scale[0, 3] == 0.0
    assert np.all(np.isfinite(standardised(spec, scale, flat, "envelope")))


def test_windows_are_one_contiguous_copy(spec, emg):
    z = standardised(spec, fit_raw_scale(spec, [emg], "raw"), emg, "raw")
    ends = sequence_ends(spec, len(z))
    x = raw_windows(z, ends[2:5], spec.context)
    assert x.flags.c_contiguous and not np.shares_memory(x, z)
    np.testing.assert_array_equal(x[1], z[ends[3] - spec.context + 1 : ends[3] + 1])
    assert raw_windows(z, ends[:0], spec.context).shape == (0, spec.context, 8)
    with pytest.raises(ValueError, match="sequence ends"):
        raw_windows(z, [spec.context - 2], spec.context)


def test_sixteen_channels_at_2_khz():
    spec = FeatureSpec.design("paper", fs=2000.0, n_channels=16)
    rng = np.random.default_rng(0)
    emg = rng.standard_normal((16, 8000)) * 30.0
    ends, x = raw_sequences(spec, fit_raw_scale(spec, [emg], "envelope"), emg, "envelope")
    assert spec.context == 2400 and spec.hop == 200
    assert x.shape == (len(ends), 2400, 16) and ends[0] == 2399 and ends[-1] <= 7999
    assert len(ends) == (8000 - 2400) // 200 + 1


def test_bad_input(spec, emg):
    scale = fit_raw_scale(spec, [emg], "raw")
    with pytest.raises(ValueError, match=r"shape \(8, n_times\)"):
        raw_sequences(spec, scale, emg.T, "raw")
    with pytest.raises(ValueError, match="raw, envelope"):
        raw_sequences(spec, scale, emg, "rms")
    with pytest.raises(ValueError, match=r"scale must have shape \(2, 8\)"):
        raw_sequences(spec, scale[:, :4], emg, "raw")
    bad = emg.copy()
    bad[2, 100] = np.nan
    with pytest.raises(InvalidSignalError, match="channel 3") as err:
        raw_sequences(spec, scale, bad, "envelope")
    assert isinstance(err.value, UserError)
