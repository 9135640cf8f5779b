"""The restructured streaming kernels against the batch form and against each other.

The filter bank's matrix form (one product per chunk for every band), the block sums with
their constant row, the tangent map with its buffers and the steady-state path of
StreamingFeatures each compute what the batch functions compute; these tests pin that down
beyond the end-to-end parity of test_features.py.
"""

import numpy as np
import pytest
from testkit import count_fused

from edge.core.covariance import BlockCovariance, oas_shrink, window_covariances
from edge.core.filters import FilterBank, SosFilter, block_matrix, causal_filter
from edge.core.tangent import TangentMap, invsqrtm, riemannian_mean, tangent_vectors
from edge.features import StreamingFeatures, batch_features, fit_state


def bands_of(spec, x):
    pre = causal_filter(spec.preprocess_sos, x)
    return np.stack([causal_filter(s, pre) for s in spec.band_sos])


def run_bank(bank, x, lengths):
    out, pos, k = [], 0, 0
    while pos < x.shape[1]:
        n = lengths[k % len(lengths)]
        out.append(bank.process(x[:, pos : pos + n])[:, : x.shape[0]].copy())
        pos += n
        k += 1
    return np.concatenate(out, axis=-1)


@pytest.mark.parametrize("lengths", [[50], [10], [7, 50, 1, 64, 65, 300, 10], [400]])
def test_filter_bank_equals_preprocessing_then_bands(specs, lengths):
    spec = specs["paper"]
    x = 30.0 * np.random.default_rng(len(lengths)).standard_normal((8, 6000))
    got = run_bank(FilterBank(spec.preprocess_sos, spec.band_sos, 8), x, lengths)
    np.testing.assert_allclose(got, bands_of(spec, x), rtol=0, atol=1e-10)


def test_filter_bank_recursion_is_the_public_filter_bit_for_bit(specs):
    spec = specs["paper"]
    x = np.random.default_rng(1).standard_normal((8, 900))
    bank = FilterBank(spec.preprocess_sos, spec.band_sos, 8, block_max=0)
    np.testing.assert_array_equal(run_bank(bank, x, [300]), bands_of(spec, x))


def test_filter_bank_scale_and_reset(specs):
    spec = specs["simplified"]
    rng = np.random.default_rng(2)
    x = rng.standard_normal((8, 1000))
    scale = rng.uniform(0.5, 2.0, (1, 8))
    bank = FilterBank(spec.preprocess_sos, spec.band_sos, 8, scale=scale, last_row=0.25)
    first = bank.process(x[:, :50]).copy()
    assert np.all(first[:, 8] == 0.25)
    bank.process(x[:, 50:120])
    bank.reset()
    np.testing.assert_allclose(bank.process(x[:, :50]), first, rtol=0, atol=1e-12)
    np.testing.assert_allclose(first[:, :8], scale[:, :, None] * bands_of(spec, x[:, :50]),
                               rtol=0, atol=1e-12)


def test_block_matrix_maps_input_and_state_like_the_recursion(specs):
    sos = specs["paper"].band_sos[1]
    rng = np.random.default_rng(3)
    u, state = rng.standard_normal((5, 37)), rng.standard_normal((5, sos.shape[0], 2))
    f = SosFilter(sos, 5)
    f._zi[...] = state if f.fast else np.moveaxis(state, 0, 1)
    want = f.process(u)
    want_state = f._zi if f.fast else np.moveaxis(f._zi, 0, 1)
    got = np.concatenate([u, state.reshape(5, -1)], axis=1) @ block_matrix(sos, 37)
    np.testing.assert_allclose(got[:, :37], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 37:], want_state.reshape(5, -1), rtol=0, atol=1e-12)


def test_filter_bank_keeps_the_state_across_lengths_and_cache_clears(specs):
    spec = specs["paper"]
    x = np.random.default_rng(4).standard_normal((8, 3000))
    bank = FilterBank(spec.preprocess_sos, spec.band_sos, 8)
    bank.CACHE = 2  # every third new length clears the cache
    bank._pinned.add(50)
    lengths = [50, 3, 50, 4, 5, 50, 6, 7, 8, 50, 100]
    np.testing.assert_allclose(run_bank(bank, x, lengths), bands_of(spec, x), rtol=0, atol=1e-10)
    assert 50 in bank._blocks


def test_gains_bound_the_output(specs):
    spec = specs["paper"]
    bank = FilterBank(spec.preprocess_sos, spec.band_sos, 8)
    gains = bank.gains()
    x = np.sign(np.random.default_rng(5).standard_normal((8, 4000)))  # |x| <= 1
    peak = np.abs(run_bank(bank, x, [50])).max(axis=(1, 2))
    assert np.all(peak <= np.array(gains)) and np.all(np.array(gains) > 1.0)


@pytest.mark.parametrize("step", [50, 10, 25])
def test_block_covariance_takes_augmented_chunks(step):
    rng = np.random.default_rng(step)
    x = rng.standard_normal((3, 8, 1500)) * np.arange(1, 9)[:, None]
    a, b = BlockCovariance(3, 8, 150, step), BlockCovariance(3, 8, 150, step)
    got_a, got_b = {}, {}
    for i in range(0, 1500, step):
        seg = x[..., i : i + step]
        a.push(seg, lambda end, c: got_a.__setitem__(end, c.copy()))
        aug = b.work(step)
        aug[:, :8] = seg
        b.push(aug, lambda end, c: got_b.__setitem__(end, (c.copy(), b.empirical.copy())))
    ends = np.arange(149, 1500, step)
    want = window_covariances(x, ends, 150)
    assert sorted(got_a) == sorted(got_b) == list(ends)
    np.testing.assert_allclose(np.stack([got_a[e] for e in ends], axis=1), want,
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.stack([got_b[e][0] for e in ends], axis=1), want,
                               rtol=0, atol=1e-12)
    last = x[..., -150:] - x[..., -150:].mean(axis=-1, keepdims=True)
    np.testing.assert_allclose(got_b[ends[-1]][1], last @ np.swapaxes(last, -1, -2) / 150,
                               rtol=0, atol=1e-12)
    assert np.all(b.work(step)[:, 8] == 1 / np.sqrt(150))


def test_block_covariance_shrinks_like_oas_shrink():
    rng = np.random.default_rng(6)
    x = rng.standard_normal((2, 5, 40)) * rng.uniform(0.1, 10, (2, 5, 1))
    bc = BlockCovariance(2, 5, 40, 20)
    got = []
    bc.push(x, lambda end, c: got.append((c.copy(), bc.empirical.copy())))
    (covs, emp), = got
    xc = x - x.mean(axis=-1, keepdims=True)
    want_emp = xc @ np.swapaxes(xc, -1, -2) / 40
    np.testing.assert_allclose(emp, want_emp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(covs, oas_shrink(want_emp, 40), rtol=0, atol=1e-12)


def test_tangent_map_is_tangent_vectors_bit_for_bit():
    rng = np.random.default_rng(7)
    a = rng.standard_normal((20, 3, 8, 30))
    covs = a @ np.swapaxes(a, -1, -2) / 30 + 0.1 * np.eye(8)
    inv = invsqrtm(np.stack([riemannian_mean(covs[:, b]) for b in range(3)]))
    tm, out = TangentMap(3, 8), np.zeros(108)
    for c in covs:
        tm(np.ascontiguousarray(c), inv, out)
        assert tm.finite
        np.testing.assert_array_equal(out, tangent_vectors(c, inv).reshape(-1))
    with np.errstate(invalid="ignore"):
        tm(np.full((3, 8, 8), np.nan), inv, out)
    assert not tm.finite


@pytest.mark.parametrize("step", [50, 10])
@pytest.mark.parametrize("invalid,saturation", [("raise", None), ("skip", 1e5), ("skip", None)])
def test_steady_state_path_equals_batch(specs, emg_factory, step, invalid, saturation):
    spec = specs["paper"]
    emg = emg_factory(4000, seed=12)
    state = fit_state(spec, [emg_factory(6000, seed=5)])
    want_ends, want = batch_features(spec, state, emg, step=step)
    sf = StreamingFeatures(spec, state, step=step, invalid=invalid, saturation=saturation)
    assert sf._fast is not None
    calls = count_fused(sf)
    ends, vecs = [], []
    for i in range(0, emg.shape[1], step):  # the armband's steady state: a step per push
        sf.push(emg[:, i : i + step])
        ends.append(sf.ends.copy())
        vecs.append(sf.vectors.copy())
    assert sum(calls) == len(want_ends) - 1  # every window but the first (150 samples)
    np.testing.assert_array_equal(np.concatenate(ends), want_ends)
    np.testing.assert_allclose(np.concatenate(vecs), want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("step", [50, 10])
def test_uneven_chunks_take_the_steady_state_path_too(specs, emg_factory, step):
    """A source's chunks are a step give or take a few samples (a sleep overshoots, packets
    bunch): the steady-state step takes one step of them and the rest waits for the next
    window; the windows are the batch form's."""
    spec = specs["paper"]
    emg = emg_factory(5000, seed=14)
    state = fit_state(spec, [emg_factory(6000, seed=5)])
    want_ends, want = batch_features(spec, state, emg, step=step)
    sf = StreamingFeatures(spec, state, step=step, invalid="skip", saturation=1e5)
    calls = count_fused(sf)
    rng = np.random.default_rng(3)
    ends, vecs, i = [], [], 0
    while i < emg.shape[1]:
        n = int(rng.integers(max(1, step - 3), step + 4))  # step - 3 .. step + 3
        sf.push(emg[:, i : i + n])
        ends.append(sf.ends.copy())
        vecs.append(sf.vectors.copy())
        i += n
    assert sum(calls) > 0.8 * len(want_ends)
    np.testing.assert_array_equal(np.concatenate(ends), want_ends)
    np.testing.assert_allclose(np.concatenate(vecs), want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("saturation", [1e5, None])
def test_steady_state_hands_bad_samples_to_the_general_path(specs, emg_factory, saturation):
    spec = specs["paper"]
    emg = emg_factory(3000, seed=13)
    emg[4, 1210:1215] = np.nan
    emg[2, 2000] = 2e5  # saturated when there is a limit
    emg[6, 2500] = 1e200  # without a limit: absurd once filtered (beyond Z_LIMIT)
    state = fit_state(spec, [emg_factory(6000, seed=5)])
    out = []
    for fast in (True, False):
        sf = StreamingFeatures(spec, state, step=50, invalid="skip", saturation=saturation)
        if not fast:
            sf._fast = None
        ends, vecs, valid = [], [], []
        for i in range(0, emg.shape[1], 50):
            sf.push(emg[:, i : i + 50])
            ends.append(sf.ends.copy())
            vecs.append(sf.vectors.copy())
            valid.append(sf.valid.copy())
        out.append((np.concatenate(ends), np.concatenate(vecs), np.concatenate(valid),
                    sf.n_bad_samples))
    (e1, v1, ok1, bad1), (e2, v2, ok2, bad2) = out
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(ok1, ok2)
    np.testing.assert_array_equal(v1, v2)
    # NaN 5; with a limit 2 saturated, without it the absurd value's chunk from it on (50)
    assert bad1 == bad2 == (5 + 2 if saturation else 5 + 50)
    assert not ok1.all() and ok1[-1]
