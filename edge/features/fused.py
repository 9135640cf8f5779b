"""The fused steady-state step of the streaming features.

On the device every chunk that completes a window holds exactly ``step`` samples (the
stash gathers them), which is one block of the sums, and each such chunk completes one
window.  The fused step does for such a chunk what
:meth:`~edge.features.stream.StreamingFeatures.push` does, with every lookup done once:
the filter bank's matrix step, the block's product into the ring, the window's covariance
and its tangent vector, the same operations on the same buffers in the same order (so the
same numbers, bit for bit).  It reaches :mod:`edge.core` through its public steady-state
API only: :meth:`~edge.core.filters.FilterBank.block_step`,
:meth:`~edge.core.covariance.BlockCovariance.next_block_ends_window`,
:meth:`~edge.core.covariance.BlockCovariance.push_block`,
:attr:`~edge.core.covariance.BlockCovariance.window_covariance` and
:attr:`~edge.core.tangent.TangentMap.apply`.

Owns :class:`FusedStep`, the base class of
:class:`~edge.features.stream.StreamingFeatures` that builds the step and feeds it chunks
that are not exactly a step long.
"""

import math

import numpy as np

from edge.features.spec import NO_BAD


class FusedStep:
    """The fused steady-state step of :class:`~edge.features.stream.StreamingFeatures`.

    A base class: the step works on the streaming object's own state, which
    :class:`~edge.features.stream.StreamingFeatures` sets up: ``spec``, ``state``, ``step``,
    ``settle``, ``invalid``, ``saturation``, ``adaptation``, ``last_bad``; the core objects
    ``_filters`` (a :class:`~edge.core.filters.FilterBank`), ``_cov``
    (:class:`~edge.core.covariance.BlockCovariance`) and ``_tangent``
    (:class:`~edge.core.tangent.TangentMap`); the new windows' buffers ``_ends``,
    ``_vectors``, ``_valid`` and ``_count``; ``_chunk_bad``, ``_processed``, ``_overflow``,
    the stash ``_pend``/``_pend_n`` and the methods ``_raw_work``, ``_stash``, ``_zscored``,
    ``_adapted_window``, ``_judge`` and ``_numeric_failure``.  ``_fast`` is the step (or None)
    that ``_make_fast`` built.
    """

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

    def _make_fast(self):
        """The steady state as one function, ``fast(x) -> bool``, or None where it does not
        apply.

        ``fast(x)`` takes a chunk of exactly ``step`` samples.  It returns False, having
        changed nothing, when the chunk does not complete a window by itself (before the
        first window, or after a partial block), has a bad sample or an absurd filtered
        value, for the general path to handle it.  It applies when the step is a whole block
        and the filter bank's matrix form takes it; with an adaptation it calls the
        adaptation's per-chunk and per-window steps where the general path does
        (``_adapted_window``, so the same numbers and the same switch).
        """
        cov, bank, spec = self._cov, self._filters, self.spec
        n = self.step
        if cov.block != n or not 0 < n <= bank.block_max:
            return None
        ad = self.adaptation
        adapted_window, zscored, judge = self._adapted_window, self._zscored, self._judge
        filter_block, commit = bank.block_step(n)
        ends_window, push_block = cov.next_block_ends_window, cov.push_block
        window_cov = cov.window_covariance
        tangent = self._tangent.apply
        row = [None, None]  # self._vectors and its first row as (n_bands, n_tangent)
        # with an adaptation, its reference in the device's order (updated in place)
        invsqrt = self.state.reference_invsqrt if ad is None else ad.tangent_invsqrt
        first_end, settle = spec.window - 1, self.settle
        skip = self.invalid == "skip"
        overflow = self._overflow  # (on, bound): the check of _contain_overflow, which an
        # adaptation's switch updates in place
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
                if overflow[0] and not (-overflow[1] <= low(y, axis=None)
                                        and high(y, axis=None) <= overflow[1]):
                    return False  # not committed: the state the chunk came with stays
                commit()
                self._chunk_bad = NO_BAD
                end = push_block(y, y_t)
                self._ends[0] = end
                self._valid[0] = end - first_end > self.last_bad + settle
                self._count = 1
                if ad is not None:  # in the general path's order
                    if ad.collecting:
                        ad.accumulate(zscored(y), self._processed, NO_BAD)
                        adapted_window(0, end, window_cov())  # the switch included
                    else:  # the session folded into the constants: the plain step, gated
                        judge(0, end, tangent(window_cov(), invsqrt, row[1]))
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
