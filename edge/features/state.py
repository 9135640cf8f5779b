"""What was learned from training data, and how it is learned.

Owns :class:`FeatureState` (the z-score, the per-band references and their inverse square
roots, the re-centring flag and the log-distance statistics of the artifact gate, with its
form in a bundle's ``pipeline.json``) and its fitting: :func:`fit_zscore`,
:func:`fit_state`, :func:`fit_recentred`, and the distance statistics
(:func:`tangent_distances`, :func:`log_distance_stats`).  Fitting runs the batch form
(:mod:`edge.features.batch`), so training sees what the device computes.
"""

from dataclasses import dataclass, field

import numpy as np

from edge.core.tangent import invsqrtm, riemannian_mean
from edge.features.batch import batch_features, batched_covariances, filter_bands, window_ends

# Below this standard deviation a channel counts as flat: its z-score divides by 1.
_FLAT_STD = 1e-12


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
        covs.append(batched_covariances(z, ends, spec.window))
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

