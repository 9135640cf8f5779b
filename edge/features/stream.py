"""The streaming form of the features: chunks of any size in, each new window's vector out.

Owns :class:`StreamingFeatures`: filter state and block sums carried across chunks, the
stash of samples that complete no window yet, the bad-sample policy ("raise" or "skip",
saturation, settling, absurd filtered values), the adaptation's hooks, and the general path
of every chunk; its fused steady-state step lives in :mod:`edge.features.fused`.  Each new
window costs O(step) work, and the vectors equal those of
:func:`edge.features.batch.batch_features`.
"""

import math

import numpy as np

from edge.core.covariance import BlockCovariance
from edge.core.filters import FilterBank
from edge.core.tangent import TangentMap
from edge.errors import InvalidSignalError
from edge.features.fused import FusedStep
from edge.features.spec import NO_BAD, check_finite

#: Filtered, z-scored values beyond this many standard deviations are not EMG (the daemon's
#: "skip" mode treats them as bad samples); real signals stay orders of magnitude below.
Z_LIMIT = 1e12


class StreamingFeatures(FusedStep):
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
        self._inv_std = inv_std
        self._grow(max(4, spec.hop // self.step + 1))
        self._pend = np.zeros((c, 2 * spec.window))
        self._raw = {}
        self._zbuf = {}
        self._y = None  # the filter output being windowed by the general path
        self._gains = None
        self._overflow = [False, 0.0]  # the fused step's overflow check: (on, bound)
        if adaptation is not None and adaptation.active and invalid != "skip":
            raise ValueError("adaptation and artifact gating need invalid='skip'")
        self.adaptation = adaptation if adaptation is not None and adaptation.active else None
        self.switch_index = None
        self._limits()
        if self.adaptation is not None and self.adaptation.adapted:
            self._fold_session()  # a session handed over already adapted (a reload)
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
        self._bounds()
        self._fast = self._make_fast()

    def _bounds(self):
        """Whether the overflow check can be left out, under the current z-score."""
        # every output within +-this is within Z_LIMIT standard deviations
        self._y_bound = Z_LIMIT - float(np.abs(self._offset).max())
        # With a saturation limit every sample entering the filters is below it, so no output
        # can exceed saturation x the chain's gain x 1/std: when that is far inside the bound,
        # no value can be absurd and the check is left out (the filters start from zero state
        # and restart only through that check).
        if self._saturation is not None and self._gains is None:
            self._gains = self._filters.gains()  # the chain's, whatever the scale: once
        gains = self._gains if self._saturation is not None else [None]
        self._bounded = None not in gains and 2.0 * self._saturation * max(
            g * float(self._inv_std[b].max()) for b, g in enumerate(gains)) <= self._y_bound
        self._overflow[:] = [self.invalid == "skip" and not self._bounded, self._y_bound]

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
        self._chunk_bad = NO_BAD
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
            self._chunk_bad = NO_BAD
            return x
        bad = ~np.isfinite(x)
        if sat is not None:
            with np.errstate(invalid="ignore"):
                bad |= np.abs(x) >= sat
        if not bad.any():
            self._chunk_bad = NO_BAD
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
            self._y = y  # a switch inside the chunk re-scales the rest of it
            self._cov.push(y, self._on_window)
            self._y = None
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

    def _zscored(self, y):
        """The z-scored bands of a filter output ``y`` (rows ``:n_channels``): a work array
        reused for the next chunk of the same length."""
        n = y.shape[-1]
        buf = self._zbuf.get(n)
        if buf is None:
            if len(self._zbuf) >= self.WORK_CACHE:
                self._zbuf.clear()
            buf = self._zbuf[n] = np.empty((self.spec.n_bands, self.spec.n_channels, n))
        return np.subtract(y[:, : self.spec.n_channels], self._offset, out=buf)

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
            if not self._finite_tangent(i, covs, self.state.reference_invsqrt):
                self._numeric_failure(i)
        else:
            with np.errstate(invalid="ignore"):
                ok = self._tangent.apply(covs, self.state.reference_invsqrt, self._vectors[i])
            if not ok:  # numpy's eigh raises this where the kernel gives NaN
                raise np.linalg.LinAlgError("Eigenvalues did not converge")

    def _finite_tangent(self, i, covs, invsqrt):
        """Write window ``i``'s tangent vector; False when its numbers overflowed (the
        eigendecomposition failing, or a non-finite vector: a non-finite entry of ``covs``
        propagates through the whitening into the decomposition, which then gives NaN or
        raises). The caller has silenced floating-point warnings."""
        try:
            return self._tangent.apply(covs, invsqrt, self._vectors[i])
        except np.linalg.LinAlgError:
            return False

    def _numeric_failure(self, i):
        self._vectors[i] = 0.0
        self._valid[i] = False
        self.n_numeric_failures += 1

    def _adapted_window(self, i, end, covs):
        """:meth:`_on_window` with an adaptation: the switch, the window's tangent vector,
        then :meth:`_judge` (skip mode)."""
        ad = self.adaptation
        if ad.before_window(end):
            self.switch_index = i
            self._fold_session(end)
            covs = self._cov.window_covariance()  # the same window in the session's geometry
        with np.errstate(all="ignore"):
            ok = self._finite_tangent(i, covs, ad.tangent_invsqrt)
        self._judge(i, end, ok)

    def _judge(self, i, end, ok):
        """The adaptation's part of window ``i`` once its tangent vector is written (``ok``:
        its numbers were finite): the artifact gate, from the window's variances and the
        tangent map's log eigenvalues; the window kept for the switch, or drift followed."""
        ad = self.adaptation
        self._artifact[i] = False
        if not ok:
            self._numeric_failure(i)
        elif self._valid[i] and ad.is_artifact(self._cov.centred_diagonal,
                                               self._tangent.log_eigenvalues):
            self._valid[i] = False
            self._artifact[i] = True
            ad.n_artifacts += 1
        if ad.collecting:
            ad.collect(end, self._cov.empirical, bool(self._valid[i]))
        elif ok and self._valid[i] and ad.following:
            ad.follow(self._vectors[i], self._tangent.log_eigenvalues)

    def _fold_session(self, end=None):
        """Fold the adaptation's session geometry into the constants, so that every window
        from now on comes out of the filters, the block sums and the tangent map in it: the
        filters' scale (and state) and the block sums already held are multiplied by the
        ratio of the session's z-score to the current one, the offset becomes the session's,
        the tangent map undoes the rotation in its output order, and the features whiten
        with the adaptation's ``tangent_invsqrt``.  ``end``: the switch window's last sample,
        inside the chunk the general path is windowing, whose later samples are re-scaled
        too (so the switch does not depend on the chunking)."""
        ad = self.adaptation
        c = self.spec.n_channels
        inv_std, offset = ad.session_scaling()
        factor = inv_std / self._inv_std
        self._filters.rescale(factor)
        self._cov.rescale(factor)
        if end is not None and self._y is not None:
            rest = self._y[:, :c, end - self._processed + 1 :]
            rest *= factor[:, :, None]
        self._inv_std = inv_std
        self._offset = offset[:, :, None]
        self._tangent.reorder(ad.perm)
        self._bounds()  # the fused step reads them: it stays as it is
