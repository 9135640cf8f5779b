"""The batch form of the features: a whole recording in, every window's vector out.

Owns the causal filtering of a recording (:func:`filter_bands`), the window grid
(:func:`window_ends`), the per-band OAS covariances (:func:`band_covariances`,
:func:`batched_covariances`), their tangent vectors (:func:`covariances_to_features`,
:func:`batch_features`) and the ring rotation of covariances used for augmentation
(:func:`rotate_covariances`).  Training and ``trr-export predict`` use these; the streaming
form (:mod:`edge.features.stream`) is tested equal to them.
"""

import numpy as np

from edge.core.covariance import window_covariances
from edge.core.filters import causal_filter
from edge.core.tangent import tangent_vectors
from edge.features.spec import check_finite


def filter_bands(spec, emg):
    """Causal preprocessing then band filters over a whole recording.

    Parameters
    ----------
    spec : FeatureSpec
    emg : ndarray, shape (n_channels, n_times)

    Returns
    -------
    banded : ndarray, shape (n_bands, n_channels, n_times)
    """
    emg = np.asarray(emg, dtype=float)
    if emg.ndim != 2 or emg.shape[0] != spec.n_channels:
        raise ValueError(
            f"EMG must have shape ({spec.n_channels}, n_times), got {emg.shape}; "
            "pass channels first"
        )
    check_finite(emg)
    pre = causal_filter(spec.preprocess_sos, emg)
    return np.stack([causal_filter(sos, pre) for sos in spec.band_sos])


def window_ends(spec, n_times, step=None):
    """Last-sample index of every window on the ``step`` grid of a recording.

    The first window ends at ``window - 1``; ends advance by ``step`` (default hop).
    """
    step = spec.check_step(step)
    return np.arange(spec.window - 1, n_times, step, dtype=np.int64)


def _zscore(banded, state):
    return (banded - state.mean[:, :, None]) / state.std[:, :, None]


def batched_covariances(z, ends, window, batch=2048):
    """:func:`~edge.core.covariance.window_covariances` of z-scored bands in batches of
    ``batch`` windows (bounded memory on long recordings).

    Parameters
    ----------
    z : ndarray, shape (n_bands, n_channels, n_times)
    ends : ndarray of int, shape (n_windows,)
    window : int

    Returns
    -------
    covs : ndarray, shape (n_bands, n_windows, n_channels, n_channels)
    """
    out = np.empty((z.shape[0], len(ends), z.shape[1], z.shape[1]))
    for i in range(0, len(ends), batch):
        out[:, i : i + batch] = window_covariances(z, ends[i : i + batch], window)
    return out


def covariances_to_features(covs, state):
    """Tangent vectors of per-band covariances, bands concatenated.

    Parameters
    ----------
    covs : ndarray, shape (n_bands, n_windows, n_channels, n_channels)
    state : FeatureState

    Returns
    -------
    features : ndarray, shape (n_windows, n_bands * n_tangent)
    """
    vecs = tangent_vectors(covs, state.reference_invsqrt[:, None])  # (n_bands, n_windows, T)
    return np.moveaxis(vecs, 0, 1).reshape(covs.shape[1], -1)


def band_covariances(spec, state, emg, step=None):
    """Per-band OAS covariances of every window (batch form).

    Returns
    -------
    ends : ndarray, shape (n_windows,)
    covs : ndarray, shape (n_bands, n_windows, n_channels, n_channels)
    """
    state.check_against(spec)
    z = _zscore(filter_bands(spec, emg), state)
    ends = window_ends(spec, z.shape[-1], step)
    return ends, batched_covariances(z, ends, spec.window)


def batch_features(spec, state, emg, step=None):
    """The feature vector of every window of a recording.

    Parameters
    ----------
    spec : FeatureSpec
    state : FeatureState
    emg : ndarray, shape (n_channels, n_times)
        Raw EMG (µV), channels first.
    step : int, optional
        Samples between window ends; a divisor of the hop (default: the hop).

    Returns
    -------
    ends : ndarray of int, shape (n_windows,)
        Last sample of each window.
    features : ndarray, shape (n_windows, n_features)
    """
    ends, covs = band_covariances(spec, state, emg, step)
    return ends, covariances_to_features(covs, state)


def rotate_covariances(covs, shift):
    """Covariances of the electrode ring rotated by ``shift`` electrodes: ``P C P^T``.

    ``P`` is the cyclic channel permutation of ``np.roll(x, shift, axis=0)``: rolling the
    raw channels by ``shift`` gives exactly these covariances, since every filter is per
    channel and identical (with the z-score rolled alike).

    Parameters
    ----------
    covs : ndarray, shape (..., n_channels, n_channels)
    shift : int

    Returns
    -------
    ndarray, same shape
    """
    c = covs.shape[-1]
    perm = np.roll(np.arange(c), shift)
    return covs[..., perm, :][..., :, perm]
