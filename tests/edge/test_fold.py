"""What the adaptation's switch folds into the feature constants (edge.core), against
independent references: a filter bank re-scaled in mid-stream is scipy's ``sosfilt`` of the
re-scaled signal, block sums re-scaled in mid-stream give the batch covariances of the
re-scaled signal, and a tangent map re-ordered for an electrode rotation gives pyriemann's
vectors of the rotated covariances, its log eigenvalues pyriemann's distances."""

import numpy as np
from pyriemann.geometry.distance import distance_riemann
from pyriemann.tangentspace import TangentSpace
from scipy import signal

from edge.core.covariance import BlockCovariance, window_covariances
from edge.core.filters import FilterBank
from edge.core.tangent import TangentMap, invsqrtm, riemannian_mean
from edge.features import FeatureSpec


def spd(n_mats, n, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n_mats, n, 3 * n))
    return a @ np.swapaxes(a, -1, -2) / (3 * n) + 0.1 * np.eye(n)


def test_a_filter_bank_rescaled_midstream_is_the_rescaled_stream():
    spec = FeatureSpec.design("paper")
    b, c = spec.n_bands, spec.n_channels
    rng = np.random.default_rng(1)
    x = 50.0 * rng.standard_normal((c, 3000))
    scale = rng.uniform(0.5, 2.0, (b, c))
    factor = rng.uniform(0.2, 5.0, (b, c))
    bank = FilterBank(spec.preprocess_sos, spec.band_sos, c, scale=scale)
    pos, outs = 0, []
    # short chunks (the matrix form), a long one (the recursion), then the re-scale
    for n in (10, 10, 37, 400, 10, 3, 530):
        bank.process(x[:, pos : pos + n])
        pos += n
    bank.rescale(factor)
    for n in (10, 10, 700, 10, 25):
        outs.append(bank.process(x[:, pos : pos + n])[:, :c].copy())
        pos += n
    got = np.concatenate(outs, axis=-1)
    pre = signal.sosfilt(spec.preprocess_sos, x[:, :pos], axis=-1)
    for k, sos in enumerate(spec.band_sos):
        want = signal.sosfilt(sos, pre, axis=-1)[:, 1000:pos] * (scale[k] * factor[k])[:, None]
        np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-9 * np.abs(want).max())
    np.testing.assert_array_equal(bank.scale, scale * factor)


def test_block_sums_rescaled_midstream_give_the_rescaled_windows():
    rng = np.random.default_rng(2)
    g, c, window, step = 3, 4, 150, 25
    x = rng.standard_normal((g, c, 1200))
    factor = rng.uniform(0.3, 3.0, (g, c))
    bc = BlockCovariance(g, c, window, step)
    got = {}

    def keep(end, covs):
        got[end] = covs.copy()

    scaled = x * factor[:, :, None]
    bc.push(x[..., :610], keep)  # a partly filled block at the re-scale
    bc.rescale(factor)  # the sums held; the samples after it come re-scaled
    got.clear()
    bc.push(scaled[..., 610:], keep)
    ends = np.array(sorted(got))
    assert ends.min() - window + 1 < 610  # windows that straddle the re-scale are checked
    want = window_covariances(scaled, ends, window)
    np.testing.assert_allclose(np.stack([got[e] for e in ends], axis=1), want, rtol=0,
                               atol=1e-12)


def test_a_reordered_tangent_map_gives_the_rotated_vectors_and_distances():
    g, c = 3, 8
    covs = np.stack([spd(40, c, seed=k) for k in range(g)])  # (g, n, c, c)
    ref = np.stack([riemannian_mean(covs[k]) for k in range(g)])
    perm = np.roll(np.arange(c), 3)
    tm = TangentMap(g, c)
    tm.reorder(perm)
    rotated = covs[:, :, perm][:, :, :, perm]
    ref_rot = ref[:, perm][:, :, perm]
    out = np.zeros((g, c * (c + 1) // 2))
    for k in range(g):
        ts = TangentSpace(metric="riemann").fit(rotated[k])
        ts.reference_ = ref_rot[k]
        want = ts.transform(rotated[k])
        for i in range(covs.shape[1]):
            # the caller's order: unrotated covariances and reference
            assert tm.apply(covs[:, i], invsqrtm(ref), out)
            np.testing.assert_allclose(out[k], want[i], atol=1e-10)
            d2 = (tm.log_eigenvalues[k] ** 2).sum()
            assert np.isclose(np.sqrt(d2), distance_riemann(rotated[k, i], ref_rot[k]),
                              rtol=1e-10)
    tm.reorder(None)  # back to the identity
    assert tm.apply(covs[:, 0], invsqrtm(ref), out)
    ts = TangentSpace(metric="riemann").fit(covs[0])
    ts.reference_ = ref[0]
    np.testing.assert_allclose(out[0], ts.transform(covs[0, :1])[0], atol=1e-10)
