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


class BlockCovariance:
    """Streaming OAS covariances from block sums of x and x xᵀ.

    Windows of ``window`` samples end every ``step`` samples; the first ends
    at sample ``window - 1`` (zero-based, counted from the last reset).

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

    def __init__(self, n_groups, n_channels, window, step):
        if window <= 0 or step <= 0:
            raise ValueError(f"window and step must be positive, got {window}, {step}")
        self.n_groups, self.n_channels = int(n_groups), int(n_channels)
        self.window, self.step = int(window), int(step)
        self.block = math.gcd(self.window, self.step)
        self.n_blocks = self.window // self.block
        g, c = self.n_groups, self.n_channels
        self._sums = np.zeros((self.n_blocks, g, c))
        self._outer = np.zeros((self.n_blocks, g, c, c))
        self._cur_sum = np.zeros((g, c))
        self._cur_outer = np.zeros((g, c, c))
        self._tmp_outer = np.zeros((g, c, c))
        self._emp = np.zeros((g, c, c))
        self.reset()

    def reset(self):
        """Forget all samples."""
        self.n_seen = 0  # samples since reset
        self._fill = 0  # samples in the current block
        self._head = 0  # next block slot
        self._cur_sum[...] = 0.0
        self._cur_outer[...] = 0.0

    def samples_to_next_end(self):
        """Number of samples still to push before the next window ends."""
        first_end = self.window - 1
        if self.n_seen <= first_end:
            return first_end - self.n_seen + 1
        since = (self.n_seen - 1 - first_end) % self.step
        return self.step - since

    def push(self, x, on_window):
        """Accumulate a chunk and call ``on_window(end, covs)`` for every window it completes.

        Parameters
        ----------
        x : ndarray, shape (n_groups, n_channels, n_samples)
        on_window : callable
            Called as ``on_window(end, covs)`` with ``end`` the window's last sample
            index (since reset) and ``covs`` an internal buffer of shape
            ``(n_groups, n_channels, n_channels)`` valid only during the call; the
            same window's empirical covariance (before shrinkage) is :attr:`empirical`.
        """
        n = x.shape[-1]
        pos = 0
        while pos < n:
            take = min(self.block - self._fill, n - pos)
            seg = x[..., pos : pos + take]
            self._cur_sum += seg.sum(axis=-1)
            np.matmul(seg, np.swapaxes(seg, -1, -2), out=self._tmp_outer)
            self._cur_outer += self._tmp_outer
            self._fill += take
            pos += take
            self.n_seen += take
            if self._fill == self.block:
                self._sums[self._head] = self._cur_sum
                self._outer[self._head] = self._cur_outer
                self._head = (self._head + 1) % self.n_blocks
                self._fill = 0
                self._cur_sum[...] = 0.0
                self._cur_outer[...] = 0.0
                end = self.n_seen - 1
                if end >= self.window - 1 and (end - self.window + 1) % self.step == 0:
                    on_window(end, self._window_cov())

    @property
    def empirical(self):
        """The last window's centred empirical covariance (1/n, before OAS), shape
        ``(n_groups, n_channels, n_channels)``: an internal buffer, valid only during the
        ``on_window`` call (the adaptation re-scales it to another z-score exactly)."""
        return self._emp

    def _window_cov(self):
        s = self._sums.sum(axis=0)
        np.sum(self._outer, axis=0, out=self._emp)
        self._emp -= s[..., :, None] * s[..., None, :] / self.window
        self._emp /= self.window
        return oas_shrink(self._emp, self.window)
