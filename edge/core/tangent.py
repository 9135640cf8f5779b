"""The tangent-space map of SPD matrices at a reference (the Riemannian metric).

A covariance C is whitened by the reference R, ``M = R^-1/2 C R^-1/2``, mapped
with the matrix logarithm and vectorised as its upper triangle (row-major
``np.triu_indices``) with weight 1 on the diagonal and √2 off it, so the
Euclidean norm of the vector equals the Frobenius norm of ``logm(M)``.  This
is pyriemann's ``TangentSpace(metric='riemann')``.

The reference is the Riemannian (affine-invariant) mean of the training
covariances.  A missing reference is an error, never a silent identity.

:func:`tangent_vectors` is the batch form; :class:`TangentMap` maps one window's stack of
band covariances with preallocated buffers and one eigendecomposition call for all bands
(the streaming form), computing the same arithmetic.
"""

import math
from functools import lru_cache

import numpy as np

# Eigenvalues of a whitened matrix are floored here before the logarithm so an
# all-constant window (a zero covariance) still gives a finite vector.  No
# covariance of real, z-scored EMG comes near it.
EIGEN_FLOOR = 1e-12


def _eigh_gufunc():
    """numpy's eigendecomposition kernel without the ``numpy.linalg.eigh`` wrapper (its
    checks and error-state setup cost about half as much as an 8x8 decomposition), or None.

    Used only if it returns exactly what ``numpy.linalg.eigh`` returns (checked once here);
    where the decomposition fails it gives NaN instead of raising, which the callers check.
    """
    try:
        # numpy's private module: it may be missing or change, and then eigh is used
        from numpy.linalg import _umath_linalg

        kernel = _umath_linalg.eigh_lo
        rng = np.random.default_rng(0)
        a = rng.standard_normal((3, 8, 20))
        mats = a @ np.swapaxes(a, -1, -2)
        vals, vecs = np.linalg.eigh(mats)
        got_vals, got_vecs = kernel(mats, signature="d->dd")
        if np.array_equal(vals, got_vals) and np.array_equal(vecs, got_vecs):
            return kernel
    except Exception:  # noqa: BLE001 - any failure means: use numpy.linalg.eigh
        pass
    return None


_EIGH = _eigh_gufunc()


def _eig_fn(mats, fn):
    vals, vecs = np.linalg.eigh(mats)
    return (vecs * fn(vals)[..., None, :]) @ np.swapaxes(vecs, -1, -2)


def sqrtm(mats):
    """Square root of SPD matrices, shape (..., n, n)."""
    return _eig_fn(mats, np.sqrt)


def invsqrtm(mats):
    """Inverse square root of SPD matrices, shape (..., n, n)."""
    return _eig_fn(mats, lambda v: 1.0 / np.sqrt(v))


def logm(mats):
    """Matrix logarithm of SPD matrices with eigenvalues floored at ``EIGEN_FLOOR``."""
    return _eig_fn(mats, lambda v: np.log(np.maximum(v, EIGEN_FLOOR)))


def expm_sym(mats):
    """Matrix exponential of symmetric matrices, shape (..., n, n)."""
    return _eig_fn(mats, np.exp)


def n_tangent(n_channels):
    """Length of the tangent vector of an ``n_channels`` square matrix."""
    return n_channels * (n_channels + 1) // 2


@lru_cache(maxsize=8)
def upper_coefficients(n_channels):
    """Indices and weights of the vectorised upper triangle.

    Returns
    -------
    rows, cols : ndarray of int, shape (n_channels * (n_channels + 1) / 2,)
    weights : ndarray, same shape; 1 on the diagonal, √2 elsewhere
    """
    rows, cols = np.triu_indices(n_channels)
    weights = np.where(rows == cols, 1.0, np.sqrt(2.0))
    for a in (rows, cols, weights):
        a.flags.writeable = False  # cached and shared
    return rows, cols, weights


def tangent_vectors(covs, ref_invsqrt):
    """Map SPD matrices to tangent vectors at the reference.

    Parameters
    ----------
    covs : ndarray, shape (..., n, n)
    ref_invsqrt : ndarray, shape (n, n) or broadcastable to ``covs``
        ``R^-1/2`` of the reference matrix.

    Returns
    -------
    vectors : ndarray, shape (..., n * (n + 1) / 2)
    """
    rows, cols, weights = upper_coefficients(covs.shape[-1])
    white = ref_invsqrt @ covs @ ref_invsqrt
    return logm(white)[..., rows, cols] * weights


def riemannian_mean(covs, tol=1e-10, max_iter=100):
    """Affine-invariant Riemannian mean of SPD matrices (fixed-point iteration).

    Parameters
    ----------
    covs : ndarray, shape (n_matrices, n, n)
    tol : float
        Stop when the Frobenius norm of the mean tangent step falls below it.
    max_iter : int

    Returns
    -------
    mean : ndarray, shape (n, n)
    """
    covs = np.asarray(covs, dtype=float)
    if covs.ndim != 3 or covs.shape[0] == 0:
        raise ValueError(f"need a stack of matrices (n_matrices, n, n), got {covs.shape}")
    mean = covs.mean(axis=0)
    step = 1.0
    for _ in range(max_iter):
        half = sqrtm(mean)
        ihalf = invsqrtm(mean)
        tan = logm(ihalf @ covs @ ihalf).mean(axis=0)
        crit = np.linalg.norm(tan)
        mean = half @ expm_sym(step * tan) @ half
        if crit < tol:
            break
    return (mean + mean.T) / 2


class TangentMap:
    """Tangent vectors of one window's band covariances: the streaming form of
    :func:`tangent_vectors` for a stack of ``n_groups`` matrices, with every intermediate
    preallocated and one eigendecomposition call for the whole stack.

    Parameters
    ----------
    n_groups, n_channels : int

    Attributes
    ----------
    apply : callable
        ``apply(covs, ref_invsqrt, out) -> finite``: what :meth:`__call__` computes, as a
        closure over the buffers for a caller that maps a window every step (its lookups
        are done once); returns whether the numbers were all finite instead of setting
        :attr:`finite`.
    finite : bool
        Whether the last :meth:`__call__`'s numbers were all finite.
    """

    def __init__(self, n_groups, n_channels):
        g, c = int(n_groups), int(n_channels)
        self.n_groups, self.n_channels = g, c
        rows, cols, weights = upper_coefficients(c)
        # the weighted upper triangle of a flattened matrix as one product: a single
        # non-zero (1 or sqrt(2)) per column, so it gives exactly ``m[rows, cols] * weights``
        self._select = np.zeros((c * c, len(rows)))
        self._select[rows * c + cols, np.arange(len(rows))] = weights
        self._a = np.zeros((g, c, c))
        self._white = np.zeros((g, c, c))
        self._vals = np.zeros((g, c))
        self._vals_flat = self._vals.reshape(-1)
        self._ones = np.ones(g * c)
        self._vecs = np.zeros((g, c, c))
        # the last call's eigenvalues were finite (numpy's kernel gives NaN eigenvalues and
        # vectors together where it fails)
        self.finite = True
        self.apply = self._make_apply()

    @property
    def log_eigenvalues(self):
        """The log eigenvalues (floored at ``EIGEN_FLOOR``) of each group's whitened matrix in
        the last call, shape ``(n_groups, n_channels)``: an internal buffer, valid until the
        next call. Their squares sum to the squared norm of the group's tangent vector (its
        Riemannian distance to the reference), with no pass over the vector."""
        return self._vals

    def reorder(self, perm):
        """Give the vectors of ``covs[:, perm][:, :, perm]`` from now on (an electrode
        rotation undone) while the callers still pass ``covs`` (and the reference's inverse
        square root) in their own order: the permutation is folded into the product that
        picks the weighted upper triangle, so it costs nothing per call.

        Whitening commutes with a simultaneous permutation of rows and columns, and so does
        the logarithm: entry ``(i, j)`` of the permuted logarithm is entry
        ``(perm[i], perm[j])`` of the unpermuted one. ``perm`` None: the identity.
        """
        c = self.n_channels
        rows, cols, weights = upper_coefficients(c)
        p = np.arange(c) if perm is None else np.asarray(perm, dtype=np.int64)
        if sorted(p.tolist()) != list(range(c)):
            raise ValueError(f"perm must be a permutation of range({c}), got {perm!r}")
        self._select[...] = 0.0
        self._select[p[rows] * c + p[cols], np.arange(len(rows))] = weights

    def __call__(self, covs, ref_invsqrt, out):
        """Write the tangent vectors of ``covs`` at the reference into ``out``.

        Parameters
        ----------
        covs : ndarray, shape (n_groups, n_channels, n_channels)
        ref_invsqrt : ndarray, shape (n_groups, n_channels, n_channels)
            ``R^-1/2`` of each group's reference.
        out : ndarray, shape (n_groups * n_tangent,) or (n_groups, n_tangent)
            C-contiguous.

        Returns
        -------
        out : ndarray
            Non-finite where the decomposition failed, and then :attr:`finite` is False;
            with numpy's own ``eigh`` (no kernel here) such a failure raises ``LinAlgError``
            instead.
        """
        self.finite = self.apply(covs, ref_invsqrt, out)
        return out

    def _make_apply(self):
        """``apply(covs, ref_invsqrt, out) -> finite``: :meth:`__call__` as a closure over
        the buffers (the device runs it every window, so its lookups are done once)."""
        g, c = self.n_groups, self.n_channels
        a, white, vals, vecs = self._a, self._white, self._vals, self._vecs
        vecs_t = vecs.transpose(0, 2, 1)
        white_flat = white.reshape(g, c * c)
        vals_flat, ones, select = self._vals_flat, self._ones, self._select
        vals_col = vals[:, None, :]
        matmul, multiply, maximum, log = np.matmul, np.multiply, np.maximum, np.log
        eigh = _EIGH
        isfinite = math.isfinite

        def apply(covs, ref_invsqrt, out):
            matmul(ref_invsqrt, covs, out=a)
            matmul(a, ref_invsqrt, out=white)
            if eigh is not None:
                eigh(white, signature="d->dd", out=(vals, vecs))
                v, e = vals, vecs
            else:
                v, e = np.linalg.eigh(white)
            maximum(v, EIGEN_FLOOR, out=vals)
            log(vals, out=vals)
            # finite eigenvalues (and so vectors) give a finite vector: logs are at most ~700
            finite = isfinite(vals_flat @ ones)
            # logm = V diag(log λ) Vᵀ, of which only the weighted upper triangle is kept
            multiply(e, vals_col, out=a)
            matmul(a, vecs_t if e is vecs else e.transpose(0, 2, 1), out=white)
            matmul(white_flat, select, out=out if out.ndim == 2 else out.reshape(g, -1))
            return finite

        return apply
