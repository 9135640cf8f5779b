import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.core.filters import (
    SosFilter,
    causal_filter,
    check_stable,
    design_bandpass,
    design_notch,
)
from edge.features import FeatureSpec


def test_causal_output_before_impulse_is_exactly_zero(specs):
    spec = specs["paper"]
    x = np.zeros((8, 1000))
    x[:, 400] = 1.0
    for sos in (spec.preprocess_sos, *spec.band_sos):
        y = causal_filter(sos, x)
        assert np.all(y[:, :400] == 0.0)
        assert np.any(y[:, 400:] != 0.0)


def test_input_not_modified(specs):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((8, 500))
    before = x.copy()
    causal_filter(specs["paper"].preprocess_sos, x)
    f = SosFilter(specs["paper"].band_sos[0], 8)
    f.process(x)
    np.testing.assert_array_equal(x, before)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 500), min_size=1, max_size=12))
def test_chunked_equals_one_shot(chunks):
    sos = design_bandpass(15, 150, 500)
    rng = np.random.default_rng(len(chunks))
    x = rng.standard_normal((3, sum(chunks)))
    f = SosFilter(sos, 3)
    parts, pos = [], 0
    for n in chunks:
        parts.append(f.process(x[:, pos : pos + n]))
        pos += n
    np.testing.assert_allclose(np.concatenate(parts, axis=1), causal_filter(sos, x),
                               rtol=0, atol=1e-12)


def test_reset_restarts_from_zero_state():
    sos = design_bandpass(40, 80, 500)
    x = np.random.default_rng(2).standard_normal((2, 300))
    f = SosFilter(sos, 2)
    first = f.process(x)
    f.reset()
    np.testing.assert_array_equal(f.process(x), first)


def test_notch_removes_its_frequency():
    fs = 500
    t = np.arange(5000) / fs
    y = causal_filter(design_notch(50, 5, fs), np.sin(2 * np.pi * 50 * t))
    assert np.abs(y[-1000:]).max() < 0.01


def test_bandpass_passes_its_band():
    fs = 500
    t = np.arange(5000) / fs
    y = causal_filter(design_bandpass(40, 80, fs), np.sin(2 * np.pi * 60 * t))
    assert 0.9 < np.abs(y[-1000:]).max() < 1.1


def test_unstable_sos_rejected():
    with pytest.raises(ValueError, match="unstable"):
        check_stable(np.array([[1.0, 0, 0, 1.0, -2.0, 1.0]]))


@pytest.mark.parametrize("band", [(0, 40), (40, 30), (100, 260)])
def test_bad_band_edges_rejected(band):
    with pytest.raises(ValueError, match="band"):
        design_bandpass(*band, 500)


def test_unknown_band_set():
    with pytest.raises(ValueError, match="paper"):
        FeatureSpec.design("nope")


def test_compiled_kernel_path_equals_public_sosfilt(monkeypatch):
    import edge.core.filters as filters

    sos = design_bandpass(40, 80, 500)
    x = np.random.default_rng(3).standard_normal((4, 400))
    fast = SosFilter(sos, 4)
    monkeypatch.setattr(filters, "FAST_KERNEL", False)
    slow = SosFilter(sos, 4)
    assert not slow.fast
    for lo, hi in ((0, 7), (7, 157), (157, 400)):
        out = np.empty((4, hi - lo))
        np.testing.assert_array_equal(fast.process(x[:, lo:hi], out=out),
                                      slow.process(x[:, lo:hi]))


@pytest.mark.parametrize("fs", [500.0, 2000.0])
@pytest.mark.parametrize("order", [1, 2, 3, 4, 5])
def test_numpy_butterworth_is_scipys_design(order, fs):
    """butter_sos (numpy alone, for the synthetic source in the daemon) against
    scipy.signal.butter: the same coefficients (odd low-pass orders: the same filter, its
    zeros spread over the sections otherwise), the same output."""
    from scipy import signal

    from edge.core.filters import butter_sos

    rng = np.random.default_rng(order)
    x = rng.standard_normal(2000)
    for _ in range(10):
        cut = rng.uniform(0.3, 0.45 * fs)
        lo = rng.uniform(0.5, 0.3 * fs)
        hi = rng.uniform(1.1 * lo, 0.49 * fs)
        for ours, theirs, same_sections in (
            (butter_sos(order, cut, fs), signal.butter(order, cut, fs=fs, output="sos"),
             order % 2 == 0),
            (butter_sos(order, [lo, hi], fs, "bandpass"),
             signal.butter(order, [lo, hi], btype="bandpass", fs=fs, output="sos"), True),
        ):
            assert ours.shape == theirs.shape
            if same_sections:
                np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)
            np.testing.assert_allclose(signal.sosfilt(ours, x), signal.sosfilt(theirs, x),
                                       rtol=0, atol=1e-9)


@pytest.mark.parametrize("args", [(0, 10.0, 500.0), (2, 0.0, 500.0), (2, 250.0, 500.0),
                                  (2, [50.0, 40.0], 500.0, "bandpass"),
                                  (2, 10.0, 500.0, "bandpass"), (2, 10.0, 500.0, "highpass")])
def test_numpy_butterworth_refuses_bad_designs(args):
    from edge.core.filters import butter_sos

    with pytest.raises(ValueError):
        butter_sos(*args)
