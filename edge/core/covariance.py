"""OAS-shrunk covariance of EMG windows: batch form and streaming block sums.

Each window is mean-centred and normalised by 1/n, then shrunk towards
``trace/n * I`` with the Oracle Approximating Shrinkage coefficient exactly as
scikit-learn's ``oas`` (and so pyriemann's ``Covariances(estimator='oas')``)
computes it.

The streaming form keeps, for blocks of ``block`` samples, the sums of x and
of x xᵀ; a window's covariance is assembled from its blocks, so each new
window costs O(hop) work instead of O(window).
"""

import math

import numpy as np


def oas_shrink(emp, n_samples):
    """Shrink empirical covariances with the OAS coefficient.

    Parameters
    ----------
    emp : ndarray, shape (..., n_channels, n_channels)
        Centred empirical covariances (1/n normalisation).
    n_samples : int
        Number of samples each covariance was estimated from.

    Returns
    -------
    shrunk : ndarray, shape (..., n_channels, n_channels)
    """
    p = emp.shape[-1]
    mu = np.trace(emp, axis1=-2, axis2=-1) / p
    alpha = np.mean(emp**2, axis=(-2, -1))
    mu2 = mu**2
    num = alpha + mu2
    den = (n_samples + 1) * (alpha - mu2 / p)
    with np.errstate(divide="ignore", invalid="ignore"):
        shrinkage = np.where(den == 0, 1.0, np.minimum(num / np.where(den == 0, 1, den), 1.0))
    shrunk = (1.0 - shrinkage)[..., None, None] * emp
    diag = np.einsum("...ii->...i", shrunk)
    diag += (shrinkage * mu)[..., None]
    return shrunk


def window_covariances(x, ends, window):
    """Batch form: OAS covariance of every window ending at ``ends``.

    Parameters
    ----------
    x : ndarray, shape (..., n_channels, n_times)
    ends : ndarray of int, shape (n_windows,)
        Index of each window's last sample (inclusive); ``ends >= window - 1``.
    window : int
        Window length in samples.

    Returns
    -------
    covs : ndarray, shape (..., n_windows, n_channels, n_channels)
    """
    ends = np.asarray(ends, dtype=np.int64)
    if ends.size and (ends.min() < window - 1 or ends.max() >= x.shape[-1]):
        raise ValueError(
            f"window ends must lie in [{window - 1}, {x.shape[-1] - 1}], "
            f"got [{ends.min()}, {ends.max()}]"
        )
    views = np.lib.stride_tricks.sliding_window_view(x, window, axis=-1)
    w = views[..., ends - window + 1, :]  # (..., C, N, window)
    w = np.moveaxis(w, -2, -3)  # (..., N, C, window)
    w = w - w.mean(axis=-1, keepdims=True)
    emp = w @ np.swapaxes(w, -1, -2) / window
    return oas_shrink(emp, window)


def _oas_coefficients(traces, squares, p, n_samples, divide=1.0):
    """``(1 - shrinkage, shrinkage * mu)`` of :func:`oas_shrink`, each divided by
    ``divide``, from each matrix's trace and sum of squared entries (plain floats). The
    shrinkage is homogeneous: a matrix ``k`` times the covariance gives the same shrinkage
    and ``k`` times the shift."""
    scale, shift = [], []
    for tr, sq in zip(traces, squares, strict=True):
        mu = tr / p
        alpha = sq / (p * p)
        mu2 = mu * mu
        den = (n_samples + 1) * (alpha - mu2 / p)
        shrinkage = 1.0 if den == 0 else min((alpha + mu2) / den, 1.0)
        scale.append((1.0 - shrinkage) / divide)
        shift.append(shrinkage * mu / divide)
    return scale, shift


class BlockCovariance:
    """Streaming OAS covariances from block sums of x and x xᵀ.

    Windows of ``window`` samples end every ``step`` samples; the first ends
    at sample ``window - 1`` (zero-based, counted from the last reset).

    Each block's sums come from one matrix product of the block with a constant row
    ``u = 1/sqrt(window)`` appended: ``[x; u] [x; u]ᵀ = [[Σ x xᵀ, u Σx], [u Σxᵀ, ·]]`` for
    all groups at once; summed over a window's blocks, ``v = u Σx`` gives the centred
    product as ``Σ x xᵀ - v vᵀ`` (window times the empirical covariance) with no division.
    :meth:`work` hands out arrays laid out so (constant row set) for callers to write their
    samples into.  Per window: one sum of the blocks' products, one outer product, one
    subtraction, then OAS, whose trace and sum of squares come from one more product; OAS
    is homogeneous, so the division by the window length folds into its two coefficients.

    Parameters
    ----------
    n_groups : int
        Independent signal groups processed together (one per band).
    n_channels : int
    window : int
        Window length in samples.
    step : int
        Samples between consecutive window ends.
    """

    #: :meth:`work` keeps an array for at most this many chunk lengths.
    WORK_CACHE = 16

    def __init__(self, n_groups, n_channels, window, step):
        if window <= 0 or step <= 0:
            raise ValueError(f"window and step must be positive, got {window}, {step}")
        self.n_groups, self.n_channels = int(n_groups), int(n_channels)
        self.window, self.step = int(window), int(step)
        self.block = math.gcd(self.window, self.step)
        self.n_blocks = self.window // self.block
        #: The constant last row of the augmented signal.
        self.unit = 1.0 / math.sqrt(self.window)
        g, c = self.n_groups, self.n_channels
        a = c + 1
        self._ring = np.zeros((self.n_blocks, g, a, a))  # one augmented product per block
        self._ring_flat = self._ring.reshape(self.n_blocks, g * a * a)
        self._ones = np.ones((1, self.n_blocks))
        self._cur = np.zeros((g, a, a))  # the block being filled
        self._tmp = np.zeros((g, a, a))
        self._tot = np.zeros((g, a, a))
        self._outer = np.zeros((g, c, c))
        # the centred product (window x empirical covariance) lives in column 0 of
        # _stats_in, next to the flattened identity in column 1, so that one product gives
        # every group's sum of squares and trace
        self._stats_in = np.zeros((g, c * c, 2))
        self._stats_in[:, :, 1] = np.eye(c).reshape(-1)
        self._centred = self._stats_in[:, :, 0].reshape(g, c, c)
        self._diag_centred = self._stats_in[:, :: c + 1, 0]
        self._stats = np.zeros((g, 1, 2))
        self._scale = np.zeros((g, 1, 1))
        self._shift = np.zeros((g, 1))
        self._emp = np.zeros((g, c, c))
        self._emp_end = None
        self._covs = np.zeros((g, c, c))
        self._covs_diag = self._covs.reshape(g, c * c)[:, :: c + 1]
        self._work = {}
        #: ``window_covariance() -> covs``: the OAS covariance of the window that ended at
        #: the last sample pushed, shape ``(n_groups, n_channels, n_channels)``, an internal
        #: buffer valid until the next push (a closure over the buffers: the steady state
        #: runs it every step, so its lookups are done once). Only right after a window
        #: ended (:meth:`push` calls it then; after :meth:`push_block`, when
        #: :meth:`next_block_ends_window` said so).
        self.window_covariance = self._make_window()
        self.reset()

    def reset(self):
        """Forget all samples."""
        self.n_seen = 0  # samples since reset
        self._fill = 0  # samples in the current block
        self._head = 0  # next block slot
        self._cur[...] = 0.0
        self._emp_end = None

    def work(self, n):
        """A C-contiguous ``(n_groups, n_channels + 1, n)`` array with :attr:`unit` in its
        last row: write a chunk into ``[:, :n_channels]`` and pass the array to :meth:`push`.

        Reused for the next chunk of the same length (so valid until then).
        """
        arr = self._work.get(n)
        if arr is None:
            if len(self._work) >= self.WORK_CACHE:
                self._work.clear()
            arr = np.empty((self.n_groups, self.n_channels + 1, n))
            arr[:, self.n_channels] = self.unit
            self._work[n] = arr
        return arr

    def samples_to_next_end(self):
        """Number of samples still to push before the next window ends."""
        first_end = self.window - 1
        if self.n_seen <= first_end:
            return first_end - self.n_seen + 1
        since = (self.n_seen - 1 - first_end) % self.step
        return self.step - since

    def next_block_ends_window(self):
        """True when the sums stand at a block boundary and the next ``block`` samples
        complete a window (the usual chunk of the steady state, for :meth:`push_block`)."""
        return self._fill == 0 and self.samples_to_next_end() == self.block

    def push_block(self, x, x_t):
        """Accumulate exactly one block at a block boundary; no callback.

        The fast form of :meth:`push` for a chunk of ``block`` samples when no block is
        being filled (:meth:`next_block_ends_window` tells the caller whether a window ends
        with it; :attr:`window_covariance` then gives its covariance).

        Parameters
        ----------
        x : ndarray, shape (n_groups, n_channels + 1, block)
            Laid out as for :meth:`push`, :attr:`unit` in the last row.
        x_t : ndarray, shape (n_groups, block, n_channels + 1)
            ``x.transpose(0, 2, 1)`` (a view the caller keeps).

        Returns
        -------
        end : int
            Index of the block's last sample (since reset).
        """
        h = self._head
        np.matmul(x, x_t, out=self._ring[h])
        self._head = (h + 1) % self.n_blocks
        self.n_seen += self.block
        return self.n_seen - 1

    def push(self, x, on_window):
        """Accumulate a chunk and call ``on_window(end, covs)`` for every window it completes.

        Parameters
        ----------
        x : ndarray, shape (n_groups, n_channels, n_samples)
            Or, shape ``(n_groups, n_channels + 1, n_samples)``, with :attr:`unit` in the
            last row (an array from :meth:`work`, or a view laid out alike).
        on_window : callable
            Called as ``on_window(end, covs)`` with ``end`` the window's last sample
            index (since reset) and ``covs`` an internal buffer of shape
            ``(n_groups, n_channels, n_channels)`` valid only during the call; the
            same window's empirical covariance (before shrinkage) is :attr:`empirical`.
        """
        n = x.shape[-1]
        if x.shape[-2] == self.n_channels:
            aug = self.work(n)
            aug[:, : self.n_channels] = x
            x = aug
        block, window, step = self.block, self.window, self.step
        if n == block and self._fill == 0:  # the usual chunk: exactly one block
            np.matmul(x, x.transpose(0, 2, 1), out=self._ring[self._head])
            self._head = (self._head + 1) % self.n_blocks
            self.n_seen += n
            end = self.n_seen - 1
            if end >= window - 1 and (end - window + 1) % step == 0:
                on_window(end, self.window_covariance())
            return
        pos = 0
        while pos < n:
            take = min(block - self._fill, n - pos)
            seg = x[..., pos : pos + take]
            segt = seg.transpose(0, 2, 1)
            if take == block:  # a whole block at once: its product goes straight to its slot
                np.matmul(seg, segt, out=self._ring[self._head])
            else:
                np.matmul(seg, segt, out=self._tmp)
                self._cur += self._tmp
            self._fill += take
            pos += take
            self.n_seen += take
            if self._fill == block:
                if take != block:
                    self._ring[self._head] = self._cur
                    self._cur[...] = 0.0
                self._head = (self._head + 1) % self.n_blocks
                self._fill = 0
                end = self.n_seen - 1
                if end >= window - 1 and (end - window + 1) % step == 0:
                    on_window(end, self.window_covariance())

    def rescale(self, factor):
        """Multiply every group's signal by ``factor`` (per group and channel) in the sums
        already held, as if the samples pushed so far had been ``factor`` times larger: the
        next windows' covariances are then those of the re-scaled stream (to rounding).

        Parameters
        ----------
        factor : ndarray, shape (n_groups, n_channels)
        """
        factor = np.asarray(factor, dtype=float)
        if factor.shape != (self.n_groups, self.n_channels):
            raise ValueError(f"factor must have shape {(self.n_groups, self.n_channels)}, "
                             f"got {factor.shape}")
        aug = np.ones((self.n_groups, self.n_channels + 1))
        aug[:, : self.n_channels] = factor
        outer = aug[:, :, None] * aug[:, None, :]  # [x; u] [x; u]ᵀ with x scaled
        self._ring *= outer
        self._cur *= outer
        self._emp_end = None

    @property
    def centred_diagonal(self):
        """The last window's ``window`` times its empirical variances, shape ``(n_groups,
        n_channels)``: a view of an internal buffer, valid as :attr:`empirical` is (no
        division, no copy: what a per-window check of flat channels needs)."""
        return self._diag_centred

    @property
    def empirical(self):
        """The last window's centred empirical covariance (1/n, before OAS), shape
        ``(n_groups, n_channels, n_channels)``: an internal buffer, valid only during the
        ``on_window`` call (the adaptation re-scales it to another z-score exactly);
        computed when first asked for."""
        if self._emp_end != self.n_seen:
            np.divide(self._centred, self.window, out=self._emp)
            self._emp_end = self.n_seen
        return self._emp

    def _make_window(self):
        """The window's OAS covariance from the ring: a closure over the buffers (the steady
        state runs it every step, so its lookups are done once)."""
        c, g, window = self.n_channels, self.n_groups, self.window
        matmul, subtract, multiply, add = np.matmul, np.subtract, np.multiply, np.add
        ones, ring_flat = self._ones, self._ring_flat
        tot = self._tot
        tot_flat = tot.reshape(1, -1)
        v = tot[:, :c, c : c + 1]
        vt = v.transpose(0, 2, 1)
        sxx = tot[:, :c, :c]
        outer, centred = self._outer, self._centred
        stats_in, stats = self._stats_in, self._stats
        stats_row = stats_in[:, :, 0][:, None, :]
        stats_flat = stats.reshape(g, 2)
        scale, shift = self._scale.reshape(g), self._shift.reshape(g)
        covs, diag = self._covs, self._covs_diag
        scale3, shift2 = self._scale, self._shift

        def window_cov():
            # the blocks' products summed (a product with ones: the ring is small)
            matmul(ones, ring_flat, out=tot_flat)
            matmul(v, vt, out=outer)
            subtract(sxx, outer, out=centred)
            # [Σ centred², trace(centred)] of every group, then OAS of centred / window
            matmul(stats_row, stats_in, out=stats)
            squares, traces = stats_flat.T.tolist()
            # OAS of centred / window: the division goes into the two coefficients
            scale[:], shift[:] = _oas_coefficients(traces, squares, c, window, window)
            multiply(centred, scale3, out=covs)
            add(diag, shift2, out=diag)
            return covs

        return window_cov
