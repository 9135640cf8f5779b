"""The one TRR feature definition, in a batch form and a streaming form.

Definition (causal everywhere, so training sees what the device computes):

1. preprocessing: Butterworth band-pass 15–150 Hz and notches at 50, 100 and
   150 Hz (width 5 Hz), causal SOS;
2. band filters: Butterworth band-passes, by default (15, 40), (40, 80),
   (80, 150) Hz ("paper"), or one band (5, 150) Hz ("simplified");
3. per band and channel, z-score with the training mean and standard deviation;
4. per band, the OAS covariance of each ``window``-sample window (150 = 300 ms)
   ending every ``step`` samples (a multiple of which is the hop, 50 = 100 ms);
5. per band, the tangent vector at the band's reference matrix (the Riemannian
   mean of the training covariances); bands concatenated in band order
   (8 channels: 36 values per band, 108 for three bands);
6. sequences of ``seq_len`` (10) window vectors ``hop`` samples apart, oldest
   first, labelled with the newest window's last sample.

:func:`batch_features` computes every window of a whole recording;
:class:`StreamingFeatures` takes chunks of any size, carries filter state and
block sums, and produces each new window's vector with O(hop) work.
:func:`fit_state` learns the z-score and the references from training data.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from edge.core.covariance import BlockCovariance, window_covariances
from edge.core.filters import (
    FilterBank,
    causal_filter,
    check_stable,
    design_bandpass,
    design_notch,
)
from edge.core.tangent import TangentMap, invsqrtm, n_tangent, riemannian_mean, tangent_vectors
from edge.errors import InvalidSignalError

PAPER_BANDS = ((15.0, 40.0), (40.0, 80.0), (80.0, 150.0))
SIMPLIFIED_BANDS = ((5.0, 150.0),)
BAND_SETS = {"paper": PAPER_BANDS, "simplified": SIMPLIFIED_BANDS}
WINDOW_S = 0.3  # the paper's window (150 samples at 500 Hz) ...
HOP_S = 0.1  # ... and hop (50 samples), scaled to other rates

# Below this standard deviation a channel counts as flat: its z-score divides by 1.
_FLAT_STD = 1e-12
_NO_BAD = np.zeros(0, dtype=np.int64)


def first_nonfinite(x, offset=0):
    """Return ``(channel, sample, value)`` of the first non-finite entry of ``x``, or None.

    Parameters
    ----------
    x : ndarray, shape (n_channels, n_times)
    offset : int
        Added to the sample index (the position of ``x`` in a longer stream).
    """
    bad = ~np.isfinite(x)
    if not bad.any():
        return None
    cols = np.flatnonzero(bad.any(axis=0))
    t = int(cols[0])
    ch = int(np.flatnonzero(bad[:, t])[0])
    return ch, t + offset, x[ch, t]


def check_finite(x, offset=0):
    """Raise :class:`InvalidSignalError` naming the first non-finite channel and sample."""
    hit = first_nonfinite(x, offset)
    if hit is not None:
        raise InvalidSignalError(*hit)


@dataclass
class FeatureSpec:
    """What the features are: sampling, filters, windowing.

    Attributes
    ----------
    fs : float
        Sampling rate in Hz.
    n_channels : int
    window : int
        Window length in samples.
    hop : int
        Samples between the windows of one sequence.
    seq_len : int
        Windows per sequence.
    bands : tuple of (float, float)
        Band edges in Hz, in feature order.
    preprocess_sos : ndarray, shape (n_sections, 6)
        The preprocessing chain (band-pass and notches) as one SOS cascade.
    band_sos : tuple of ndarray, each shape (n_sections, 6)
    """

    fs: float
    n_channels: int
    window: int
    hop: int
    seq_len: int
    bands: tuple
    preprocess_sos: np.ndarray
    band_sos: tuple

    def __post_init__(self):
        self.bands = tuple((float(lo), float(hi)) for lo, hi in self.bands)
        self.preprocess_sos = check_stable(self.preprocess_sos, "preprocessing")
        self.band_sos = tuple(
            check_stable(s, f"band {b[0]:g}-{b[1]:g} Hz")
            for s, b in zip(self.band_sos, self.bands, strict=True)
        )
        for name in ("window", "hop", "seq_len", "n_channels"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")

    @classmethod
    def design(
        cls,
        bands="paper",
        fs=500.0,
        n_channels=8,
        window=None,
        hop=None,
        seq_len=10,
        preprocess_band=(15.0, 150.0),
        notches=(50.0, 100.0, 150.0),
        notch_width=5.0,
        order=4,
    ):
        """Design the filters of the TRR features.

        Parameters
        ----------
        bands : {"paper", "simplified"} or sequence of (low, high)
        fs : float
        n_channels, seq_len : int
        window, hop : int, optional
            In samples; default 0.3 s and 0.1 s at ``fs`` (150 and 50 at 500 Hz, the paper's;
            600 and 200 at emg2pose's 2 kHz).
        preprocess_band : (float, float)
            Band-pass applied before the band filters.
        notches : sequence of float
            Powerline notch frequencies in Hz.
        notch_width : float
        order : int
            Butterworth order of every band-pass.
        """
        if isinstance(bands, str):
            if bands not in BAND_SETS:
                raise ValueError(f"unknown band set {bands!r}; choose one of {sorted(BAND_SETS)}")
            bands = BAND_SETS[bands]
        window = round(WINDOW_S * fs) if window is None else window
        hop = round(HOP_S * fs) if hop is None else hop
        pre = [design_bandpass(*preprocess_band, fs, order)]
        pre += [design_notch(f, notch_width, fs) for f in notches]
        return cls(
            fs=float(fs),
            n_channels=int(n_channels),
            window=int(window),
            hop=int(hop),
            seq_len=int(seq_len),
            bands=tuple(bands),
            preprocess_sos=np.vstack(pre),
            band_sos=tuple(design_bandpass(lo, hi, fs, order) for lo, hi in bands),
        )

    @property
    def n_bands(self):
        return len(self.bands)

    @property
    def n_features(self):
        """Length of one window's feature vector."""
        return self.n_bands * n_tangent(self.n_channels)

    @property
    def context(self):
        """Samples of signal one sequence spans (1.2 s at the defaults)."""
        return self.window + (self.seq_len - 1) * self.hop

    def check_step(self, step):
        """Return ``step`` (default: hop) after checking that it divides the hop."""
        step = self.hop if step is None else int(step)
        if step <= 0 or self.hop % step:
            raise ValueError(f"step {step} must be a positive divisor of the hop ({self.hop})")
        return step

    def to_dict(self):
        return {
            "fs": self.fs,
            "n_channels": self.n_channels,
            "window": self.window,
            "hop": self.hop,
            "seq_len": self.seq_len,
            "bands": [list(b) for b in self.bands],
            "preprocess_sos": self.preprocess_sos.tolist(),
            "band_sos": [s.tolist() for s in self.band_sos],
        }

    @classmethod
    def from_dict(cls, d):
        return cls(
            fs=float(d["fs"]),
            n_channels=int(d["n_channels"]),
            window=int(d["window"]),
            hop=int(d["hop"]),
            seq_len=int(d["seq_len"]),
            bands=tuple(tuple(b) for b in d["bands"]),
            preprocess_sos=np.asarray(d["preprocess_sos"], dtype=float),
            band_sos=tuple(np.asarray(s, dtype=float) for s in d["band_sos"]),
        )


@dataclass
class FeatureState:
    """What was learned from training data.

    Attributes
    ----------
    mean, std : ndarray, shape (n_bands, n_channels)
        z-score of each band-filtered channel.
    reference : ndarray, shape (n_bands, n_channels, n_channels)
        Riemannian mean of the training covariances of each band.
    reference_invsqrt : ndarray, shape (n_bands, n_channels, n_channels)
        Its inverse square root (stored so the device never recomputes it).
    recentred : bool
        True when the model was trained on per-recording re-centred features (each
        training recording z-scored with its own statistics, its tangent vectors taken at
        its own Riemannian mean); False for the pooled state of older bundles.
    distance_stats : ndarray, shape (n_bands, 2), or None
        Per band, the mean and standard deviation of ``log(delta)`` over the training
        windows, ``delta`` the Riemannian distance of a window's OAS covariance to the
        reference its tangent vector was taken at (the artifact "potato"); None when
        unknown (older bundles).
    """

    mean: np.ndarray
    std: np.ndarray
    reference: np.ndarray
    reference_invsqrt: np.ndarray = field(default=None)
    recentred: bool = False
    distance_stats: np.ndarray = field(default=None)

    def __post_init__(self):
        self.mean = np.asarray(self.mean, dtype=float)
        self.std = np.asarray(self.std, dtype=float)
        self.reference = np.asarray(self.reference, dtype=float)
        if self.reference_invsqrt is None:
            self.reference_invsqrt = invsqrtm(self.reference)
        self.reference_invsqrt = np.asarray(self.reference_invsqrt, dtype=float)
        b, c = self.mean.shape
        for name, shape in (
            ("std", (b, c)),
            ("reference", (b, c, c)),
            ("reference_invsqrt", (b, c, c)),
        ):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")
        if not np.all(self.std > 0):
            raise ValueError("every z-score standard deviation must be positive")
        self.recentred = bool(self.recentred)
        if self.distance_stats is not None:
            self.distance_stats = np.asarray(self.distance_stats, dtype=float)
            if self.distance_stats.shape != (b, 2):
                raise ValueError(f"distance_stats must have shape {(b, 2)}, got "
                                 f"{self.distance_stats.shape}")
            if not (np.isfinite(self.distance_stats).all()
                    and np.all(self.distance_stats[:, 1] > 0)):
                raise ValueError("distance_stats must be finite with positive deviations")

    def check_against(self, spec):
        if self.mean.shape != (spec.n_bands, spec.n_channels):
            raise ValueError(
                f"fitted state is for {self.mean.shape[0]} bands x {self.mean.shape[1]} "
                f"channels, the spec has {spec.n_bands} x {spec.n_channels}"
            )

    def to_dict(self):
        d = {k: getattr(self, k).tolist() for k in
             ("mean", "std", "reference", "reference_invsqrt")}
        d["recentred"] = self.recentred
        d["distance_stats"] = (None if self.distance_stats is None
                               else self.distance_stats.tolist())
        return d

    @classmethod
    def from_dict(cls, d):
        """The inverse of :meth:`to_dict`; a schema-1 ``fitted`` (no ``recentred`` or
        ``distance_stats``) gives ``recentred=False`` and ``distance_stats=None``."""
        stats = d.get("distance_stats")
        return cls(**{k: np.asarray(d[k], dtype=float) for k in
                      ("mean", "std", "reference", "reference_invsqrt")},
                   recentred=bool(d.get("recentred", False)),
                   distance_stats=None if stats is None else np.asarray(stats, dtype=float))


# --------------------------------------------------------------------------- batch form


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


def _batched_covariances(z, ends, window, batch=2048):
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
    return ends, _batched_covariances(z, ends, spec.window)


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


def make_sequences(spec, ends, features, step=None):
    """Stack window vectors into sequences of ``seq_len`` windows ``hop`` apart.

    Parameters
    ----------
    ends : ndarray, shape (n_windows,)
        Window ends on the ``step`` grid, as from :func:`batch_features`.
    features : ndarray, shape (n_windows, n_features)

    Returns
    -------
    seq_ends : ndarray, shape (n_sequences,)
        Last sample of each sequence's newest window.
    sequences : ndarray, shape (n_sequences, seq_len, n_features)
        Oldest window first.
    """
    step = spec.check_step(step)
    ratio = spec.hop // step
    span = (spec.seq_len - 1) * ratio
    n = len(ends) - span
    if n <= 0:
        return ends[:0], np.empty((0, spec.seq_len, features.shape[-1]))
    idx = np.arange(span, len(ends))[:, None] - ratio * np.arange(spec.seq_len - 1, -1, -1)
    return ends[span:], features[idx]


def _zscore_stats(banded):
    """Mean and std (flat channels: 1) per band and channel of band-filtered signals."""
    allb = np.concatenate(banded, axis=-1) if len(banded) > 1 else banded[0]
    std = allb.std(axis=-1)
    return allb.mean(axis=-1), np.where(std < _FLAT_STD, 1.0, std)


def fit_zscore(spec, recordings):
    """The z-score of training recordings alone: ``(mean, std)``, each (n_bands, n_channels)."""
    return _zscore_stats([filter_bands(spec, emg) for emg in recordings])


def fit_state(spec, recordings, step=None, per_recording_zscore=False):
    """Learn the z-score and the per-band references from training recordings.

    Parameters
    ----------
    spec : FeatureSpec
    recordings : sequence of ndarray, each shape (n_channels, n_times)
        Raw training EMG; several recordings are pooled.
    step : int, optional
        Grid of the windows the references are averaged over (default: hop).
    per_recording_zscore : bool
        z-score each recording with its own statistics before its covariances enter
        the references (the cross-subject setting); the returned z-score is still
        the pooled one.

    Returns
    -------
    FeatureState
    """
    banded = [filter_bands(spec, emg) for emg in recordings]
    if not banded:
        raise ValueError("fit_state needs at least one recording")
    mean, std = _zscore_stats(banded)
    covs = []
    for b in banded:
        m, sd = _zscore_stats([b]) if per_recording_zscore else (mean, std)
        z = (b - m[:, :, None]) / sd[:, :, None]
        ends = window_ends(spec, z.shape[-1], step)
        covs.append(_batched_covariances(z, ends, spec.window))
    covs = np.concatenate(covs, axis=1)
    if covs.shape[1] == 0:
        raise ValueError(f"training recordings are shorter than one window ({spec.window} samples)")
    reference = np.stack([riemannian_mean(covs[b]) for b in range(spec.n_bands)])
    return FeatureState(mean, std, reference)


#: Floor of a band's log-distance deviation in ``distance_stats`` (a state fitted on a
#: handful of identical windows would otherwise divide by zero in the potato's z-score).
MIN_LOG_DISTANCE_STD = 1e-6


def tangent_distances(spec, features):
    """Riemannian distance of each window's covariance to the reference, per band.

    The tangent vector's Euclidean norm (off-diagonal entries weighted by sqrt(2)) is
    ``||logm(R^-1/2 C R^-1/2)||_F``, the affine-invariant distance of C to R, so it costs
    nothing once the features exist.

    Parameters
    ----------
    features : ndarray, shape (n_windows, n_bands * n_tangent)

    Returns
    -------
    distances : ndarray, shape (n_windows, n_bands)
    """
    features = np.asarray(features, dtype=float)
    return np.linalg.norm(features.reshape(len(features), spec.n_bands, -1), axis=-1)


def log_distance_stats(distances):
    """``distance_stats`` of :class:`FeatureState`: per band ``[mean, std]`` of log distance.

    Parameters
    ----------
    distances : ndarray, shape (n_windows, n_bands)

    Returns
    -------
    ndarray, shape (n_bands, 2)
    """
    d = np.asarray(distances, dtype=float)
    if d.ndim != 2 or len(d) == 0:
        raise ValueError(f"distances must have shape (n_windows >= 1, n_bands), got {d.shape}")
    logs = np.log(np.maximum(d, np.finfo(float).tiny))
    return np.stack([logs.mean(axis=0), np.maximum(logs.std(axis=0), MIN_LOG_DISTANCE_STD)],
                    axis=1)


def fit_recentred(spec, recordings, groups=None, step=None, per_recording_zscore=False):
    """Re-centred training states: one state per recording and the state a bundle stores.

    Each group of recordings (by default each recording alone) gets its own state: its own
    z-score and its own Riemannian-mean reference (:func:`fit_state` of the group), so its
    windows' tangent vectors are taken at its own mean and every group's mean maps to the
    identity (re-centring).  Parts of one recording (the folds of an evaluation) share a
    group so that they are re-centred together.

    The stored state (what the device uses until it has adapted, or always when adaptation
    is off) is :func:`fit_state` of all the recordings pooled: the training data taken as
    one session.  It is self-consistent (its reference is the Riemannian mean of the
    covariances under its own z-score), it is the own state when there is one group, and it
    is what bundles stored before re-centring.  It carries ``recentred=True`` and the
    ``distance_stats`` of the training windows, each window's distance taken to its own
    group's reference (the reference its tangent vector was taken at).

    Parameters
    ----------
    spec : FeatureSpec
    recordings : sequence of ndarray, each shape (n_channels, n_times)
    groups : sequence of hashable, optional
        One label per recording; recordings with equal labels are re-centred together.
    step : int, optional
        Window grid of the references and distance statistics (default: hop).
    per_recording_zscore : bool
        Passed to :func:`fit_state` for the stored state.

    Returns
    -------
    stored : FeatureState
    own : list of FeatureState
        The state of each recording (of its group), in input order.
    """
    recordings = list(recordings)
    if not recordings:
        raise ValueError("fit_recentred needs at least one recording")
    groups = list(range(len(recordings))) if groups is None else list(groups)
    if len(groups) != len(recordings):
        raise ValueError(f"{len(groups)} group labels for {len(recordings)} recordings")
    order = list(dict.fromkeys(groups))
    by_group = {g: fit_state(spec, [r for r, k in zip(recordings, groups, strict=True)
                                    if k == g], step) for g in order}
    own = [by_group[g] for g in groups]
    distances = np.concatenate([tangent_distances(spec, batch_features(spec, s, r, step)[1])
                                for r, s in zip(recordings, own, strict=True)])
    base = by_group[order[0]] if len(order) == 1 else \
        fit_state(spec, recordings, step, per_recording_zscore)
    stored = FeatureState(base.mean, base.std, base.reference, base.reference_invsqrt,
                          recentred=True, distance_stats=log_distance_stats(distances))
    return stored, own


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


# --------------------------------------------------------------------------- streaming form


def _finite_sum(a):
    """True when the entries of ``a`` sum to a finite number: here, when they are all finite
    (the streaming covariances of skip mode are bounded by ``Z_LIMIT``, so their sum cannot
    overflow; NaN and inf propagate)."""
    return math.isfinite(np.add.reduce(a, axis=None))


#: Filtered, z-scored values beyond this many standard deviations are not EMG (the daemon's
#: "skip" mode treats them as bad samples); real signals stay orders of magnitude below.
Z_LIMIT = 1e12


class StreamingFeatures:
    """Streaming form of :func:`batch_features`: chunks in, window vectors out.

    Parameters
    ----------
    spec : FeatureSpec
    state : FeatureState
    step : int, optional
        Samples between window ends (a divisor of the hop; default the hop).
    invalid : {"raise", "skip"}
        What a non-finite (or saturated) sample does: raise
        :class:`~edge.errors.InvalidSignalError`, or mark every window that
        overlaps it, or the ``settle`` samples after it, as invalid.  In "skip"
        mode a bad sample enters the filters as 0 so their state stays finite, and a
        window whose numbers overflow (a huge finite spike with no saturation limit) is
        skipped too and counted in ``n_numeric_failures``.
    saturation : float, optional
        Samples with ``abs(x) >= saturation`` count as bad too.
    settle : int
        Samples after a bad one during which the filters are still ringing.
    adaptation : edge.adapt.Adaptation, optional
        Re-centring on the session and artifact gating (``invalid="skip"`` only). Without
        it, or with it inactive (no adaptation, no gating), the windows are computed exactly
        as before it existed.

    Notes
    -----
    After :meth:`push` returns ``k``, the new windows are ``ends[:k]``,
    ``vectors[:k]``, ``valid[:k]`` and ``artifact[:k]`` (views into buffers reused by the
    next push). When the adaptation switched to the session's geometry in this push,
    ``switch_index`` is the index of the first window computed in it (else None).
    Sample indices count from construction or the last :meth:`reset`.

    Per window the work is one call per stage for all bands: one matrix product filters
    every band and channel of the chunk (:class:`~edge.core.filters.FilterBank`), one more
    per block gives every band's sums of x and x xᵀ
    (:class:`~edge.core.covariance.BlockCovariance`), the z-score enters as a scaling of the
    window's covariance (a window is mean-centred, so subtracting the training mean from
    every sample changes nothing), and one eigendecomposition call maps the window's band
    covariances (:class:`~edge.core.tangent.TangentMap`); every buffer is allocated once
    (per chunk length).  The z-scored samples themselves are computed only where they are
    looked at: while the adaptation collects its statistics, and to locate an absurd value.
    """

    #: Raw work arrays are kept for at most this many chunk lengths.
    WORK_CACHE = 16

    def __init__(self, spec, state, step=None, invalid="raise", saturation=None, settle=100,
                 adaptation=None):
        if invalid not in ("raise", "skip"):
            raise ValueError(f"invalid must be 'raise' or 'skip', got {invalid!r}")
        state.check_against(spec)
        self.spec, self.state = spec, state
        self.step = spec.check_step(step)
        self.invalid = invalid
        self._saturation = None if saturation is None else float(saturation)
        self.settle = int(settle)
        c = spec.n_channels
        self._cov = BlockCovariance(spec.n_bands, c, spec.window, self.step)
        # the filters output the bands already divided by the z-score's std (its mean
        # cancels in every window's covariance), with the block sums' constant row below
        inv_std = 1.0 / state.std
        self._filters = FilterBank(spec.preprocess_sos, spec.band_sos, c, scale=inv_std,
                                   last_row=self._cov.unit)
        self._tangent = TangentMap(spec.n_bands, c)
        self._offset = (state.mean * inv_std)[:, :, None]  # z = output - offset
        # every output within +-this is within Z_LIMIT standard deviations
        self._y_bound = Z_LIMIT - float(np.abs(self._offset).max())
        self._inv_std = inv_std
        self._grow(max(4, spec.hop // self.step + 1))
        self._pend = np.zeros((c, 2 * spec.window))
        self._raw = {}
        if adaptation is not None and adaptation.active and invalid != "skip":
            raise ValueError("adaptation and artifact gating need invalid='skip'")
        self.adaptation = adaptation if adaptation is not None and adaptation.active else None
        self.switch_index = None
        self._limits()
        self.reset()

    @property
    def saturation(self):
        """Samples with ``abs(x) >= saturation`` are bad (None: only non-finite ones)."""
        return self._saturation

    @saturation.setter
    def saturation(self, value):
        # the overflow check and the steady-state path depend on it: set them up again
        self._saturation = None if value is None else float(value)
        self._limits()

    def _limits(self):
        """Decide whether the overflow check can be left out, and build the steady state."""
        # With a saturation limit every sample entering the filters is below it, so no output
        # can exceed saturation x the chain's gain x 1/std: when that is far inside the bound,
        # no value can be absurd and the check is left out (the filters start from zero state
        # and restart only through that check).
        gains = self._filters.gains() if self._saturation is not None else [None]
        self._bounded = None not in gains and 2.0 * self._saturation * max(
            g * float(self._inv_std[b].max()) for b, g in enumerate(gains)) <= self._y_bound
        self._fast = self._make_fast()

    def _grow(self, capacity):
        self.capacity = capacity
        self._ends = np.zeros(capacity, dtype=np.int64)
        self._vectors = np.zeros((capacity, self.spec.n_features))
        self._valid = np.zeros(capacity, dtype=bool)
        self._artifact = np.zeros(capacity, dtype=bool)

    def reset(self):
        """Start over: zero filter state, empty windows, sample count 0 (an adaptation keeps
        what it collected: :meth:`edge.adapt.Adaptation.stream_reset`)."""
        if self.adaptation is not None:
            self.adaptation.stream_reset(getattr(self, "_processed", 0))
        self._filters.reset()
        self._cov.reset()
        self.n_samples = 0  # samples pushed since the reset
        self._processed = 0  # of which filtered and windowed
        self._pend_n = 0
        self.last_bad = -(10**12)
        self.n_bad_samples = 0
        self.n_numeric_failures = 0  # windows skipped because their numbers overflowed
        self._chunk_bad = _NO_BAD
        self._count = 0

    @property
    def ends(self):
        return self._ends[: self._count]

    @property
    def vectors(self):
        return self._vectors[: self._count]

    @property
    def valid(self):
        return self._valid[: self._count]

    @property
    def artifact(self):
        """Of the new windows, those the artifact gate refused (they are invalid too)."""
        return self._artifact[: self._count]

    def samples_to_next_window(self):
        """Samples still to push before the next window completes (at least 1)."""
        return max(1, self._cov.samples_to_next_end() - self._pend_n)

    def _raw_work(self, n):
        """A C-contiguous (n_channels, n) work array: the filters run in place on it."""
        arr = self._raw.get(n)
        if arr is None:
            if len(self._raw) >= self.WORK_CACHE:
                self._raw.clear()
            arr = self._raw[n] = np.empty((self.spec.n_channels, n))
        return arr

    def _clean(self, x):
        """``x`` with its bad samples set to 0 (a copy; ``x`` itself when it has none).

        In raise mode a bad sample raises :class:`InvalidSignalError` instead."""
        flat = x.reshape(-1)
        with np.errstate(over="ignore"):  # a huge sample overflows: inf, the slow check
            squares = flat @ flat  # one product: below sat² no sample reaches sat; NaN fails
        sat = self.saturation
        if math.isfinite(squares) if sat is None else squares < sat * sat:
            self._chunk_bad = _NO_BAD
            return x
        bad = ~np.isfinite(x)
        if sat is not None:
            with np.errstate(invalid="ignore"):
                bad |= np.abs(x) >= sat
        if not bad.any():
            self._chunk_bad = _NO_BAD
            return x
        if self.invalid == "raise":
            t, ch = np.argwhere(bad.T)[0]
            raise InvalidSignalError(ch, t + self._processed, x[ch, t])
        self._chunk_bad = np.flatnonzero(bad.any(axis=0)) + self._processed
        self.n_bad_samples += int(self._chunk_bad.size)
        return np.where(bad, 0.0, x)

    def _stash(self, x):
        n = x.shape[1]
        if self._pend_n + n > self._pend.shape[1]:
            grown = np.zeros((self.spec.n_channels, 2 * (self._pend_n + n)))
            grown[:, : self._pend_n] = self._pend[:, : self._pend_n]
            self._pend = grown
        self._pend[:, self._pend_n : self._pend_n + n] = x
        self._pend_n += n

    def _fast_split(self, x, pend):
        """The fused step on the stashed samples and the first of ``x`` that make up one
        step (a source's chunks are rarely exactly a step: a sleep overshoots, packets
        bunch), the rest of ``x`` stashed for the next window; False, having changed
        nothing, where the fused step does not apply."""
        if not pend and x.shape[1] == self.step:
            return self._fast(x)
        k = self.step - pend
        if k <= 0:  # before the first window the stash holds more than a step
            return False
        buf = self._raw_work(self.step)
        buf[:, :pend] = self._pend[:, :pend]
        buf[:, pend:] = x[:, :k]
        if not self._fast(buf):
            return False
        self._pend_n = 0
        if k < x.shape[1]:
            self._stash(x[:, k:])
        return True

    def push(self, x):
        """Feed a chunk of raw EMG.

        Samples that complete no window are only stored: filtering and windowing run
        when a window's last sample arrives, which costs no latency and spares the
        per-call overhead of tiny chunks (the armband delivers a few samples at a time).

        Parameters
        ----------
        x : ndarray, shape (n_channels, n_samples)
            Not modified.

        Returns
        -------
        k : int
            Number of windows this chunk completed.
        """
        x = np.asarray(x, dtype=float)
        c = self.spec.n_channels
        if x.ndim != 2 or x.shape[0] != c:
            raise ValueError(
                f"chunk must have shape ({c}, n_samples), got {x.shape}"
            )
        n = x.shape[1]
        self._count = 0
        self.switch_index = None
        if n == 0:
            return 0
        if self.invalid == "raise" and self.saturation is None:
            check_finite(x, self.n_samples)
        self.n_samples += n
        pend = self._pend_n
        if self._fast is not None and self.step <= pend + n < 2 * self.step:
            if self._fast_split(x, pend):
                return 1
        if pend + n < self._cov.samples_to_next_end():
            self._stash(x)
            return 0
        m = pend + n
        upto = m
        if self._fast is not None:
            # whole steps only, up to the last window this completes: the rest waits (raw,
            # in the stash), so no partial block keeps the next window from the fused step
            first = self._cov.samples_to_next_end()
            upto = first + (m - first) // self.step * self.step
        needed = m // self.step + 2
        if needed > self.capacity:
            self._grow(needed)
        if pend:
            raw = self._raw_work(m)
            raw[:, :pend] = self._pend[:, :pend]
            raw[:, pend:] = x
            self._pend_n = 0
            x = raw
        tail = None
        if upto < m:
            x, tail = x[:, :upto], x[:, upto:]
        x = self._clean(x)
        # the bands over their std, the block sums' constant row below them
        y = self._filters.process(x)
        skip = self.invalid == "skip"
        if skip and not self._bounded:
            self._contain_overflow(y)
        ad = self.adaptation
        if ad is not None:
            if ad.collecting:
                ad.accumulate(self._zscored(y), self._processed, self._chunk_bad)
            self._cov.push(y, self._on_window)
        elif skip:
            # a window whose numbers overflow is skipped, not fatal: no warnings either
            with np.errstate(all="ignore"):
                self._cov.push(y, self._on_window)
        else:
            self._cov.push(y, self._on_window)
        if self._chunk_bad.size:
            self.last_bad = int(self._chunk_bad[-1])
        self._processed += upto
        if ad is not None:
            ad.samples = ad.offset + self._processed
        if tail is not None:
            self._stash(tail)
        return self._count

    def _make_fast(self):
        """The steady state as one function, or None where it does not apply.

        On the device every chunk that completes a window holds exactly ``step`` samples
        (the stash gathers them), which is one block of the sums, and each such chunk
        completes one window.  ``fast(x)`` does what :meth:`push` does for such a chunk
        with every lookup done once, here: the filter bank's matrix step
        (:meth:`~edge.core.filters.FilterBank.process` for ``step`` samples), the block's
        product into the ring (:meth:`~edge.core.covariance.BlockCovariance.push`), the
        window's covariance and its tangent vector, the same operations on the same buffers
        (so the same numbers, bit for bit).  It returns False, having changed nothing, when
        the chunk does not complete a window by itself (before the first window, or after a
        partial block), has a bad sample or an absurd filtered value, for the general path to
        handle it.  It applies when the step is a whole block and the filter bank's matrix
        form takes it; with an adaptation it calls the adaptation's per-chunk and per-window
        steps where the general path does (:meth:`_adapted_window`, so the same numbers and
        the same switch).
        """
        cov, bank, spec = self._cov, self._filters, self.spec
        n = self.step
        if cov.block != n or not 0 < n <= bank.block_max:
            return None
        ad = self.adaptation
        adapted_window, zscored = self._adapted_window, self._zscored
        filter_block, commit = bank.block_step(n)
        ends_window, push_block = cov.next_block_ends_window, cov.push_block
        window_cov = cov.window_covariance
        tangent = self._tangent.apply
        row = [None, None]  # self._vectors and its first row as (n_bands, n_tangent)
        invsqrt = self.state.reference_invsqrt
        first_end, settle = spec.window - 1, self.settle
        skip = self.invalid == "skip"
        check = skip and not self._bounded  # the overflow check of _contain_overflow
        bound = self._y_bound
        sat2 = None if self.saturation is None else self.saturation ** 2
        errstate, isfinite = np.errstate, math.isfinite
        low, high = np.minimum.reduce, np.maximum.reduce

        def fast(x):
            if not ends_window():
                return False
            vectors = self._vectors
            if vectors is not row[0]:  # (re)allocated by _grow
                row[0], row[1] = vectors, vectors[0].reshape(spec.n_bands, -1)
            # no floating-point warnings: an overflow here sends the chunk to the general
            # path, and a window whose numbers overflow is skipped (raise mode: raises)
            with errstate(all="ignore"):
                flat = x.reshape(-1)
                squares = flat @ flat  # as in _clean: below sat² no sample reaches sat
                if not (isfinite(squares) if sat2 is None else squares < sat2):
                    return False
                y, y_t = filter_block(x)
                if check and not (-bound <= low(y, axis=None) and high(y, axis=None) <= bound):
                    return False  # not committed: the state the chunk came with stays
                commit()
                self._chunk_bad = _NO_BAD
                end = push_block(y, y_t)
                self._ends[0] = end
                self._valid[0] = end - first_end > self.last_bad + settle
                self._count = 1
                if ad is not None:  # in the general path's order
                    if ad.collecting:
                        ad.accumulate(zscored(y), self._processed, _NO_BAD)
                    adapted_window(0, end, window_cov())  # the gate and switch included
                    self._processed += n
                    ad.samples = ad.offset + self._processed
                    return True
                self._processed += n
                ok = tangent(window_cov(), invsqrt, row[1])
            if not ok:
                if not skip:  # numpy's eigh raises this where the kernel gives NaN
                    raise np.linalg.LinAlgError("Eigenvalues did not converge")
                self._numeric_failure(0)
            return True

        return fast

    def _zscored(self, y):
        """The z-scored bands of a filter output ``y`` (rows ``:n_channels``), a new array."""
        return y[:, : self.spec.n_channels] - self._offset

    def _contain_overflow(self, y):
        """Samples whose filtered, z-scored value is absurd (beyond ``Z_LIMIT`` standard
        deviations, or overflowed: a finite input near the float limit with the saturation
        check off) are bad samples like NaN ones, and the filters restart from zero state:
        their ringing after such a sample would poison the windows for minutes. One absurd
        sample costs some windows, never the stream.

        ``y`` is the filter output (bands over their std in rows ``:n_channels``, the
        constant row, which passes the test, last); an absurd value is replaced by the
        band's training mean (z-score 0) in place."""
        lo, hi = np.minimum.reduce(y, axis=None), np.maximum.reduce(y, axis=None)
        if -self._y_bound <= lo and hi <= self._y_bound:  # NaN fails it
            return
        with np.errstate(invalid="ignore", over="ignore"):
            bad = ~(np.abs(self._zscored(y)) <= Z_LIMIT)
        if not bad.any():
            return
        cols = np.flatnonzero(bad.any(axis=(0, 1))) + self._processed
        self._chunk_bad = np.union1d(self._chunk_bad, cols)
        self.n_bad_samples += int(cols.size)
        self._filters.reset()
        np.copyto(y[:, : self.spec.n_channels], np.broadcast_to(self._offset, bad.shape),
                  where=bad)

    def _on_window(self, end, covs):
        i = self._count
        self._ends[i] = end
        # the newest bad sample at or before this window's end taints it when it lies
        # inside the window or within the filters' settling time before it
        bad = self._chunk_bad
        if bad.size:
            k = np.searchsorted(bad, end, side="right")
            latest_bad = bad[k - 1] if k else self.last_bad
        else:
            latest_bad = self.last_bad
        self._valid[i] = end - self.spec.window + 1 > latest_bad + self.settle
        self._count += 1
        if self.adaptation is not None:
            self._adapted_window(i, end, covs)
        elif self.invalid == "skip":
            # a huge but finite window (a spike with the saturation check off) overflows
            # the covariance or its eigendecomposition: that window is skipped, not fatal
            if not self._finite_tangent(i, None, covs, self.state.reference_invsqrt):
                self._numeric_failure(i)
        else:
            with np.errstate(invalid="ignore"):
                ok = self._tangent.apply(covs, self.state.reference_invsqrt, self._vectors[i])
            if not ok:  # numpy's eigh raises this where the kernel gives NaN
                raise np.linalg.LinAlgError("Eigenvalues did not converge")

    def _finite_tangent(self, i, check, covs, invsqrt):
        """Write window ``i``'s tangent vector; False when its numbers overflowed (``check``,
        the covariance it came from, not finite, the eigendecomposition failing, or a
        non-finite vector). The caller has silenced floating-point warnings.

        ``check`` None: ``covs`` is checked through the vector alone (a non-finite entry
        propagates through the whitening into the decomposition, which then gives NaN or
        raises)."""
        if check is not None and not _finite_sum(check):
            return False
        try:
            return self._tangent.apply(covs, invsqrt, self._vectors[i])
        except np.linalg.LinAlgError:
            return False

    def _numeric_failure(self, i):
        self._vectors[i] = 0.0
        self._valid[i] = False
        self.n_numeric_failures += 1

    def _adapted_window(self, i, end, covs):
        """:meth:`_on_window` with an adaptation: the switch, the window in the current
        geometry, the artifact gate, then the adaptation's bookkeeping (skip mode)."""
        ad = self.adaptation
        emp = self._cov.empirical
        if ad.before_window(end):
            self.switch_index = i
        self._artifact[i] = False
        with np.errstate(all="ignore"):
            if _finite_sum(emp):
                covs = ad.covariances(covs, emp)
            ok = self._finite_tangent(i, emp, covs, ad.invsqrt)
        v = self._vectors[i]
        if not ok:
            self._numeric_failure(i)
            ad.after_window(end, emp, covs, v, False)
            return
        if self._valid[i] and ad.is_artifact(v, emp):
            self._valid[i] = False
            self._artifact[i] = True
            ad.n_artifacts += 1
        ad.after_window(end, emp, covs, v, bool(self._valid[i]))


class SequenceBuffer:
    """The last windows of a stream, assembled into model input sequences.

    Parameters
    ----------
    spec : FeatureSpec
    step : int
        Samples between consecutive windows pushed in.
    """

    def __init__(self, spec, step=None):
        self.spec = spec
        self.step = spec.check_step(step)
        self.ratio = spec.hop // self.step
        self.size = (spec.seq_len - 1) * self.ratio + 1
        self._vecs = np.zeros((self.size, spec.n_features))
        self._valid = np.zeros(self.size, dtype=bool)
        self._ends = np.zeros(self.size, dtype=np.int64)
        # for each slot of the newest window, the slots of its sequence, oldest first
        back = self.ratio * np.arange(spec.seq_len - 1, -1, -1)
        self._takes = np.mod(np.arange(self.size)[:, None] - back, self.size)
        self.reset()

    def reset(self):
        self._head = 0
        self._n = 0
        self._valid[:] = False

    def append(self, end, vector, valid=True):
        """Add the newest window."""
        self._vecs[self._head] = vector
        self._valid[self._head] = valid
        self._ends[self._head] = end
        self._head = (self._head + 1) % self.size
        self._n += 1

    def replace(self, ends, vectors, valid):
        """Overwrite the cached vectors of the windows ending at ``ends`` (the adaptation's
        switch: the windows a coming sequence holds, recomputed in the new geometry).

        A window that was invalid stays invalid; one whose recomputation failed
        (``valid`` False) becomes invalid.  Windows not among ``ends`` are untouched.
        """
        held = min(self._n, self.size)
        slots = (self._head - 1 - np.arange(held)) % self.size
        for k, end in enumerate(np.asarray(ends).tolist()):
            for j in slots[self._ends[slots] == end]:
                self._vecs[j] = vectors[k]
                self._valid[j] = self._valid[j] and bool(valid[k])

    def ready(self):
        """True when the newest ``seq_len`` hop-spaced windows exist and are all valid."""
        if self._n < self.size:
            return False
        return bool(self._valid[self._takes[(self._head - 1) % self.size]].all())

    def sequence(self, out):
        """Write the newest sequence, oldest window first, into ``out`` (seq_len, n_features).

        Returns
        -------
        end : int
            Last sample of the newest window.
        """
        newest = (self._head - 1) % self.size
        np.take(self._vecs, self._takes[newest], axis=0, out=out)
        return int(self._ends[newest])
