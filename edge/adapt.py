"""Unsupervised adaptation to a session and artifact gating (the Riemannian "potato").

A bundle's fitted state (z-score and per-band reference) describes its training sessions;
an armband put on again (rotated a little, new contact gains) gives covariances far from it.
:class:`Adaptation` re-centres the streaming features on the session itself, as the
training side re-centres each training recording:

1. During the first ``seconds`` of signal it accumulates, per band and channel, the sums of
   the z-scored band-filtered signal and its square (under the bundle's z-score), and the
   empirical covariance ``E`` (centred, 1/n, before OAS) of every valid window on the hop grid.
2. At the first window whose last sample is at or after ``seconds`` it switches: the new
   z-score ``m' = m + s mean(z)``, ``s' = s std(z)``; each collected ``E`` becomes
   ``D E D`` with ``D = diag(s / s') = diag(1 / std(z))`` (exactly the window's empirical
   covariance under the new z-score: windows are mean-centred, so the mean cancels), then
   OAS; the new reference is the Riemannian mean of those covariances.  From that window on
   every window is ``OAS(D E D)`` whitened by the new reference.  The streaming features
   fold the new geometry into their constants at that moment
   (:meth:`edge.features.stream.StreamingFeatures` multiplies the filters' scale and state
   and the block sums already held by ``D``, and whitens with :attr:`tangent_invsqrt`), so
   after the switch a window costs what it costs without adaptation.
3. So that no model sequence mixes two geometries, the last windows' ``E`` are kept in a ring
   and their tangent vectors are recomputed at the switch (:attr:`switch_vectors`);
   :class:`edge.pipeline.Pipeline` writes them over the cached ones before it appends the
   switch window.

The switch happens at a sample index, never at a chunk boundary, so the result does not
depend on how the stream is chunked (``trr-edge replay`` and ``trr-export predict --adapt``
agree).  Seconds count signal processed since the :class:`Adaptation` was made: a gap or
reconnect (:meth:`stream_reset`) keeps what was collected and goes on counting; a new session
is a new :class:`Adaptation` (daemon start, a reload to other features); a reload to a bundle
with the same features hands it to the new pipeline (``Pipeline.release_session``).

Options after the switch: ``rate`` > 0 moves the reference along the geodesic towards each
accepted window's covariance, ``R <- R^1/2 (R^-1/2 C R^-1/2)^rate R^1/2`` (drift following;
only windows within the gate, so a burst cannot drag it); ``rotation`` compares the cyclic
channel orders at the switch and keeps the best when it is clearly closer to the bundle's
reference (its distance under ``ROTATION_MARGIN`` times the identity's).

The potato: per window and band, ``z = (log(delta) - mean) / std`` with ``delta`` the
Riemannian distance of the window's covariance to the current reference (the norm of its
tangent vector) and ``(mean, std)`` the bundle's ``distance_stats``; a bundle without them
gets the statistics of the adaptation window's own windows at the switch
(:func:`session_log_stats`).  A window with any band's ``z`` above ``potato_sigma``, or with a
channel flat in every band (window variance under ``FLAT_VARIANCE`` of the z-score's:
shrinkage hides a flat channel from the distance), is an artifact (:meth:`is_artifact` compares
squared distances, the sums of the squared log eigenvalues the tangent map computed anyway,
with ``exp(2 (mean + sigma std))``; the variances are the window's, which the block sums
hold): invalid like a NaN
window. While adapting only the flat check gates: the bundle's statistics are distances of training
windows to their own session's mean, and before the switch the distances are to the bundle's
reference, which a new session lies far from (on a session of another synthetic subject half
of the clean windows were beyond 3 sigma). With adaptation off the gate uses the bundle's
statistics against the bundle's reference: right for the training session only.

Pure numpy; every per-window buffer is allocated once.
"""

import logging
import math
import time

import numpy as np

from edge.core.covariance import oas_shrink
from edge.core.tangent import (
    EIGEN_FLOOR,
    expm_sym,
    invsqrtm,
    logm,
    riemannian_mean,
    tangent_vectors,
    upper_coefficients,
)
from edge.features.state import FeatureState

log = logging.getLogger(__name__)

#: Convergence of the session's Riemannian mean at the switch (norm of the mean tangent step).
#: The switch runs once, inside the processing loop: 1e-7 takes 4 fixed-point iterations
#: instead of 11 at 1e-10 (600 windows x 3 bands: ~75 ms instead of ~210 ms here) for a
#: relative difference of the reference of ~1e-9, far below what the model can see.
SWITCH_TOL = 1e-7
#: At most this many of the collected windows enter the session's mean (evenly spaced).
MEAN_WINDOWS = 300

#: Fewest collected windows the switch needs; with fewer it waits for more.
MIN_WINDOWS = 20
#: A rotation is taken only when its distance to the bundle's reference is below this
#: fraction of the unrotated one.
ROTATION_MARGIN = 0.8
#: With the potato off, drift following still accepts only windows within this many sigma.
DRIFT_GATE_SIGMA = 3.0
#: Adaptation-window windows this many robust deviations out are left out of the gate's
#: own statistics.
GROSS_OUTLIER_SIGMA = 6.0
#: A channel whose window variance is below this fraction of its z-score's variance in every
#: band is flat (a lifted electrode reading nothing): an artifact whatever the distance says.
#: OAS shrinkage hides a flat channel from the distance (z under 2.1 on synthetic EMG); rest
#: EMG stays above 1e-2.
FLAT_VARIANCE = 1e-4
#: 1.4826 MAD estimates the standard deviation of normally distributed log distances.
_MAD_TO_STD = 1.4826


def session_log_stats(distances):
    """Per band ``[mean, std]`` of log distances, gross outliers left out, shape
    ``(n_bands, 2)``.

    The windows beyond ``GROSS_OUTLIER_SIGMA`` robust deviations (1.4826 MAD around the
    median) are dropped first, so that a cable knock during the adaptation window does not
    widen the gate; the rest give the mean and standard deviation (the median and MAD
    alone under-estimate the spread of movement: 13 % false alarms against under 1 % on a
    synthetic subject after 30 s).

    Parameters
    ----------
    distances : ndarray, shape (n_windows, n_bands)
    """
    logs = np.log(np.maximum(np.asarray(distances, dtype=float), EIGEN_FLOOR))
    med = np.median(logs, axis=0)
    mad = _MAD_TO_STD * np.median(np.abs(logs - med), axis=0)
    out = np.empty((logs.shape[1], 2))
    for b in range(logs.shape[1]):
        x = logs[:, b]
        x = x[np.abs(x - med[b]) <= GROSS_OUTLIER_SIGMA * max(mad[b], 1e-6)]
        out[b] = x.mean(), max(x.std(), 1e-6)
    return out


def riemann_distance(a, b):
    """Affine-invariant distance between SPD matrices (broadcast), ``||logm(a^-1/2 b a^-1/2)||``."""
    ia = invsqrtm(a)
    return np.linalg.norm(logm(ia @ b @ ia), axis=(-2, -1))


class Adaptation:
    """Adaptation and artifact gating of one stream (see the module docstring).

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    state : edge.features.FeatureState
        The bundle's state; ``distance_stats`` is read when present.
    step : int
        Samples between window ends.
    seconds : float
        Signal collected before the switch; 0: no adaptation.
    rate : float
        Geodesic step of the reference towards each accepted window after the switch; 0: off.
    rotation : bool
        Estimate an electrode rotation at the switch.
    potato_sigma : float
        Artifact threshold in standard deviations of the log distance; 0: no gating.
    """

    def __init__(self, spec, state, step, seconds=0.0, rate=0.0, rotation=False,
                 potato_sigma=0.0, clock=time.perf_counter):
        self.spec, self.state = spec, state
        self.step = int(step)
        self.seconds, self.rate = float(seconds), float(rate)
        self.rotation, self.potato_sigma = bool(rotation), float(potato_sigma)
        self.clock = clock
        b, c = spec.n_bands, spec.n_channels
        self.enabled = self.seconds > 0
        self.target = int(math.ceil(self.seconds * spec.fs))  # samples before the switch
        stats = getattr(state, "distance_stats", None)
        self.stats = None if stats is None else np.asarray(stats, dtype=float).copy()
        self.stats_source = "bundle" if self.stats is not None else None
        # the current geometry: scale d (per band and channel), channel order, reference
        self.scale = np.ones((b, c))
        self.perm = None
        self.shift = 0
        self.reference = np.array(state.reference, dtype=float)
        self.invsqrt = np.array(state.reference_invsqrt, dtype=float)
        #: ``invsqrt`` in the device's channel order (what the features whiten with: a
        #: rotation is undone by the tangent map's output order), updated in place
        self.tangent_invsqrt = self.invsqrt.copy()
        # the gate's per-window buffers and limits
        self._flat_limit = FLAT_VARIANCE * spec.window  # on window x variance
        self._channel_max = np.zeros(c)
        self._sq = np.zeros((b, c))
        self._d2 = np.zeros(b)
        self._ones_c = np.ones(c)
        self._potato_limit2 = self._drift_limit2 = None
        self._set_stats(self.stats)
        self.adapted = False
        self.offset = 0  # samples of the stream before its last reset
        self.samples = 0  # samples processed in all
        # accumulation (allocated once)
        n_collect = self.target // spec.hop + 2 if self.enabled else 0
        self._collected = np.zeros((n_collect, b, c, c))
        self.n_collected = 0
        self._zsum = np.zeros((b, c))
        self._zsq = np.zeros((b, c))
        self._zn = 0
        size = (spec.seq_len - 1) * (spec.hop // self.step) + 1
        self._ring = np.zeros((size if self.enabled else 0, b, c, c))
        self._ring_ends = np.full(size if self.enabled else 0, -1, dtype=np.int64)
        self._ring_head = 0
        self._seg_sum = np.zeros((b, c))
        self._seg_sq = np.zeros((b, c))
        self._rows, self._cols, w = upper_coefficients(c)
        self._inv_weights = 1.0 / w
        self._lmat = np.zeros((b, c, c))
        self._zmean = np.zeros((b, c))
        # results of the switch
        self.switch_vectors = None  # (ends, vectors, valid) of the windows kept in the ring
        self.switch_ms = None
        self.switch_sample = None
        self.n_artifacts = 0
        self.n_drift_updates = 0

    # ------------------------------------------------------------------ state
    @property
    def active(self):
        """Whether anything is to be done per window (adaptation or gating)."""
        return self.enabled or self.potato_sigma > 0

    @property
    def collecting(self):
        return self.enabled and not self.adapted

    def status(self):
        """``off``, ``adapting (N s left)`` or ``adapted`` (what the summary and telemetry say)."""
        if not self.enabled:
            return "off"
        if self.adapted:
            return "adapted"
        left = max(self.target - self.samples, 0) / self.spec.fs
        return f"adapting ({math.ceil(left)} s left)"

    def _set_stats(self, stats):
        """The gate's squared-distance limits per band from ``[mean, std]`` of the log
        distances: ``z > sigma`` exactly when ``max(d, EIGEN_FLOOR) > exp(mean + sigma
        std)``, so when ``d**2`` exceeds the square of that (every window where the limit
        lies below the floor: -1)."""
        self.stats = stats
        if stats is None:
            self._potato_limit2 = self._drift_limit2 = None
            return

        def limit2(sigma):
            t = np.exp(stats[:, 0] + sigma * stats[:, 1])
            return np.where(t >= EIGEN_FLOOR, t * t, -1.0)

        self._potato_limit2 = limit2(self.potato_sigma)
        self._drift_limit2 = limit2(DRIFT_GATE_SIGMA)

    def session_scaling(self):
        """``(inv_std, offset)`` of the session's z-score, shape ``(n_bands, n_channels)``
        each: the features' filters scale by ``inv_std`` and the z-scored value is the
        filter output minus ``offset`` (what :class:`edge.features.stream.StreamingFeatures`
        folds in at the switch, and at the start of a stream handed an adapted session)."""
        session = self.adapted_state()
        inv_std = 1.0 / session.std
        return inv_std, session.mean * inv_std

    def adapted_state(self):
        """The session's state (z-score and reference) as a FeatureState, or None before the
        switch; in the device's channel order, without the rotation."""
        if not self.adapted:
            return None
        mean = np.asarray(self.state.mean) + np.asarray(self.state.std) * self._zmean
        std = np.asarray(self.state.std) / self.scale
        return FeatureState(mean, std, self._device_order(self.reference),
                            self.tangent_invsqrt.copy())

    def stream_reset(self, processed):
        """The stream restarts (gap, stall, reconnect): keep what was collected, forget the
        windows of the ring (the sequences restart too)."""
        self.offset += int(processed)
        self._ring_ends[:] = -1

    # ------------------------------------------------------------------ per chunk
    def accumulate(self, z, start, bad=None):
        """Add a chunk of z-scored band signals to the running sums (before the switch).

        Parameters
        ----------
        z : ndarray, shape (n_bands, n_channels, n)
            Under the bundle's z-score.
        start : int
            Stream index (since the last reset) of the chunk's first sample.
        bad : ndarray of int, optional
            Stream indices (since the last reset) of bad samples, left out.
        """
        if not self.collecting:
            return
        n = z.shape[-1]
        keep = min(n, self.target - (self.offset + start))  # samples before the target only
        if keep <= 0:
            return
        seg = z[..., :keep]
        if bad is not None and bad.size:
            rel = bad - start
            rel = rel[(rel >= 0) & (rel < keep)]
            if rel.size:
                mask = np.ones(keep, dtype=bool)
                mask[rel] = False
                seg = seg[..., mask]
        np.add.reduce(seg, axis=-1, out=self._seg_sum)
        np.einsum("bct,bct->bc", seg, seg, out=self._seg_sq)
        self._zsum += self._seg_sum
        self._zsq += self._seg_sq
        self._zn += seg.shape[-1]

    # ------------------------------------------------------------------ per window
    def before_window(self, end):
        """Switch when this window (last sample ``end`` since the reset) is the first at or
        after the target. Returns True when it switched."""
        if not self.collecting or self.offset + end + 1 < self.target:
            return False
        if self.n_collected < MIN_WINDOWS or self._zn < self.spec.window:
            if self.offset + end + 1 - self.target < self.step:
                log.warning("adaptation: only %d clean windows in %.0f s; collecting until "
                            "there are %d", self.n_collected, self.seconds, MIN_WINDOWS)
            return False
        self._switch(end)
        return True

    def is_artifact(self, centred_diagonal, log_eigenvalues):
        """True when a channel is flat in every band, or the window's distance is beyond the
        potato's threshold in any band.

        Parameters
        ----------
        centred_diagonal : ndarray, shape (n_bands, n_channels)
            ``window`` times the window's variances in the current geometry
            (:attr:`edge.core.covariance.BlockCovariance.centred_diagonal`).
        log_eigenvalues : ndarray, same shape
            Of the window's whitened covariances
            (:attr:`edge.core.tangent.TangentMap.log_eigenvalues`).
        """
        if self.potato_sigma <= 0:
            return False
        np.maximum.reduce(centred_diagonal, axis=0, out=self._channel_max)
        if np.minimum.reduce(self._channel_max) < self._flat_limit:
            return True
        if self._potato_limit2 is None or self.collecting:
            return False
        return self._beyond(log_eigenvalues, self._potato_limit2)

    def _beyond(self, log_eigenvalues, limit2):
        """Whether any band's squared distance (its squared log eigenvalues summed) exceeds
        ``limit2``; no allocation."""
        sq, d2 = self._sq, self._d2
        np.multiply(log_eigenvalues, log_eigenvalues, out=sq)
        np.matmul(sq, self._ones_c, out=d2)
        np.subtract(d2, limit2, out=d2)
        return np.maximum.reduce(d2) > 0

    def collect(self, end, emp, valid):
        """Keep a window for the switch (while collecting).

        Parameters
        ----------
        end : int
            Last sample since the reset.
        emp : ndarray, shape (n_bands, n_channels, n_channels)
            Its empirical covariance under the bundle's z-score.
        valid : bool
            False for bad, numerically failed and artifact windows.
        """
        h = self._ring_head
        self._ring[h] = emp
        self._ring_ends[h] = end
        self._ring_head = (h + 1) % len(self._ring)
        if valid and (end - self.spec.window + 1) % self.spec.hop == 0 \
                and self.n_collected < len(self._collected):
            self._collected[self.n_collected] = emp
            self.n_collected += 1

    @property
    def following(self):
        """Whether accepted windows move the reference (after the switch, ``rate`` > 0)."""
        return self.adapted and self.rate > 0

    def follow(self, vector, log_eigenvalues):
        """Follow drift with an accepted window (when :attr:`following`); with the potato
        off only windows within ``DRIFT_GATE_SIGMA``."""
        if self.potato_sigma <= 0 and self._drift_limit2 is not None and \
                self._beyond(log_eigenvalues, self._drift_limit2):
            return
        self._drift(vector)

    def _drift(self, vector):
        """``R <- R^1/2 expm(rate logm(R^-1/2 C R^-1/2)) R^1/2``: the tangent vector already
        holds the logarithm (its upper triangle, off-diagonals weighted by sqrt(2))."""
        b = self.spec.n_bands
        lm = self._lmat
        v = vector.reshape(b, -1) * self._inv_weights
        lm[:, self._rows, self._cols] = v
        lm[:, self._cols, self._rows] = v
        step = expm_sym(self.rate * lm)
        vals, vecs = np.linalg.eigh(self.reference)
        half = (vecs * np.sqrt(vals)[:, None, :]) @ np.swapaxes(vecs, -1, -2)
        ref = half @ step @ half
        ref = (ref + np.swapaxes(ref, -1, -2)) / 2
        self.reference = ref
        self.invsqrt = invsqrtm(ref)
        self._device_order_invsqrt()
        self.n_drift_updates += 1

    def _device_order(self, mats):
        """Per-band matrices of the current channel order in the device's (the rotation
        undone)."""
        if self.perm is None:
            return mats
        back = np.argsort(self.perm)
        return mats[:, back][:, :, back]

    def _device_order_invsqrt(self):
        self.tangent_invsqrt[...] = self._device_order(self.invsqrt)

    # ------------------------------------------------------------------ the switch
    def _switch(self, end):
        t0 = self.clock()
        b = self.spec.n_bands
        zmean = self._zsum / self._zn
        zstd = np.sqrt(np.maximum(self._zsq / self._zn - zmean ** 2, 0.0))
        # a channel flat through the whole adaptation window keeps the bundle's z-score
        zstd = np.where(zstd < 1e-12, 1.0, zstd)
        self._zmean = zmean
        scale = 1.0 / zstd
        outer = scale[:, :, None] * scale[:, None, :]
        emp = self._collected[: self.n_collected] * outer  # (n, b, c, c)
        covs = oas_shrink(emp, self.spec.window)
        # every k-th window for the mean: ~300 windows estimate it as well as 600 and halve
        # the pause of the processing loop at the switch
        sub = covs[:: max(1, math.ceil(len(covs) / MEAN_WINDOWS))]
        ref = np.stack([riemannian_mean(sub[:, k], tol=SWITCH_TOL) for k in range(b)])
        perm, shift = None, 0
        if self.rotation:
            perm, shift = self._rotation(ref)
            if perm is not None:
                ref = ref[:, perm][:, :, perm]
                covs = covs[:, :, perm][:, :, :, perm]
        inv = invsqrtm(ref)
        if self.stats is None:
            dist = np.linalg.norm(logm(inv[None] @ covs @ inv[None]), axis=(-2, -1))
            self._set_stats(session_log_stats(dist))
            self.stats_source = "session"
        self.scale, self.perm, self.shift = scale, perm, shift
        self.reference, self.invsqrt = ref, inv
        self._device_order_invsqrt()
        self.adapted = True
        # the windows a sequence may still hold, recomputed in the new geometry
        keep = self._ring_ends >= 0
        ends = self._ring_ends[keep]
        ring = self._ring[keep] * outer
        ring = oas_shrink(ring, self.spec.window)
        if perm is not None:
            ring = ring[:, :, perm][:, :, :, perm]
        with np.errstate(all="ignore"):
            vecs = tangent_vectors(ring, inv[None]).reshape(len(ends), -1)
        ok = np.isfinite(vecs).all(axis=1)
        self.switch_vectors = (ends, np.where(ok[:, None], vecs, 0.0), ok)
        self.switch_sample = self.offset + end
        self.switch_ms = 1000.0 * (self.clock() - t0)
        self._collected = self._collected[:0]  # the memory is not needed any more
        log.info("adapted to the session after %.1f s of signal: %d windows, new z-score and "
                 "references in %.1f ms%s; potato statistics from the %s", self._zn /
                 self.spec.fs, self.n_collected, self.switch_ms,
                 f", electrode rotation {shift:+d}" if perm is not None else
                 (", no electrode rotation" if self.rotation else ""), self.stats_source)

    def _rotation(self, ref):
        """The cyclic channel order that brings the session's references closest to the
        bundle's, or ``(None, 0)`` when none beats the identity by ``ROTATION_MARGIN``."""
        c = self.spec.n_channels
        train = np.asarray(self.state.reference)
        dist = []
        for k in range(c):
            p = np.roll(np.arange(c), k)
            dist.append(riemann_distance(train, ref[:, p][:, :, p]).sum())
        best = int(np.argmin(dist))
        log.info("adaptation: distance to the bundle's references per rotation %s",
                 ", ".join(f"{(k + c // 2) % c - c // 2:+d}: {d:.2f}"
                           for k, d in enumerate(dist)))
        if best == 0 or dist[best] >= ROTATION_MARGIN * dist[0]:
            return None, 0
        shift = (best + c // 2) % c - c // 2
        return np.roll(np.arange(c), best), shift
