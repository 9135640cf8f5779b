"""Causal IIR filters in second-order sections, designed once, state carried.

Only SOS is used (numerically safe for narrow bands at 500 Hz); every design
is checked for stability when it is built.  The batch form filters a whole
recording from zero state; the streaming forms (:class:`SosFilter`, one cascade, and
:class:`FilterBank`, a shared cascade followed by parallel band cascades) carry the filter
state across chunks, so chunked filtering equals one-shot filtering sample for sample.

The designs are :mod:`edge.core.design`'s (re-exported here) and the compiled kernel
:mod:`edge.core.kernel`'s. Importing this module does not import ``scipy.signal`` (a few
hundred modules and tens of MB that the device does not need): the designs and the batch form
import it when they run, and the streaming forms call the compiled kernel behind ``sosfilt``,
loaded on its own.
"""

import numpy as np

from edge.core.design import (  # noqa: F401 - the designs, by their older place too
    butter_sos,
    check_stable,
    design_bandpass,
    design_notch,
)
from edge.core.kernel import FAST_KERNEL, _sosfilt_kernel  # noqa: F401 - tests patch these here


def causal_filter(sos, x):
    """Filter ``x`` along its last axis from zero state (the batch form).

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
    x : ndarray, shape (..., n_times)

    Returns
    -------
    y : ndarray, shape (..., n_times)
        A new array; ``x`` is not modified.
    """
    from scipy import signal  # heavy: scipy.signal only for the batch form

    return signal.sosfilt(sos, x, axis=-1)


class SosFilter:
    """Streaming form of :func:`causal_filter` for multichannel chunks.

    On the device chunks are small, where ``scipy.signal.sosfilt``'s Python
    wrapper costs several times the filtering itself; when scipy's compiled
    kernel is loadable and computes the ``sosfilt`` recursion (checked once at
    import), it is called directly.

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
    n_channels : int
    """

    def __init__(self, sos, n_channels):
        self.sos = np.ascontiguousarray(check_stable(sos), dtype=np.float64)
        self.n_channels = int(n_channels)
        self.fast = FAST_KERNEL
        # the kernel keeps its state as (n_channels, n_sections, 2), sosfilt as (n_sections, ...)
        shape = (self.n_channels, self.sos.shape[0], 2) if self.fast else \
            (self.sos.shape[0], self.n_channels, 2)
        self._zi = np.zeros(shape)

    def reset(self):
        """Return to zero state (as at the start of a recording)."""
        self._zi[...] = 0.0

    def process(self, x, out=None):
        """Filter one chunk and carry the state to the next.

        Parameters
        ----------
        x : ndarray, shape (n_channels, n_samples)
            Not modified.
        out : ndarray, shape (n_channels, n_samples), optional
            C-contiguous float64 array to write the result into.

        Returns
        -------
        y : ndarray, shape (n_channels, n_samples)
        """
        if x.shape[-1] == 0:
            return np.zeros_like(x, dtype=float)
        if self.fast:
            if out is None or not out.flags.c_contiguous or out.dtype != np.float64:
                out = np.array(x, dtype=np.float64, order="C")
            else:
                out[...] = x
            _sosfilt_kernel(self.sos, out, self._zi)
            return out
        from scipy import signal  # heavy: only where sosfilt's kernel is not usable

        y, zf = signal.sosfilt(self.sos, x, axis=-1, zi=self._zi)
        self._zi[...] = zf
        if out is not None:
            out[...] = y
            return out
        return y


#: An SOS section that passes its input unchanged (pads cascades to a common length).
_IDENTITY_SECTION = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])


def _run_cascade(sos, x, zi):
    """Filter the rows of ``x`` in place through ``sos``, state ``zi`` (n_rows, n_sections, 2)
    updated in place: the compiled kernel, or ``sosfilt`` where it is not usable."""
    if FAST_KERNEL:
        _sosfilt_kernel(sos, x, zi)
        return
    from scipy import signal  # heavy: only where sosfilt's kernel is not usable

    y, zf = signal.sosfilt(sos, x, axis=-1, zi=np.moveaxis(zi, 1, 0))
    x[...] = y
    zi[...] = np.moveaxis(zf, 0, 1)


def block_matrix(sos, n):
    """The cascade ``sos`` over ``n`` samples as one linear map.

    With ``s`` the state of the cascade (its sections' two delays, in the kernel's
    (n_sections, 2) order, flattened) and ``u`` a chunk of ``n`` samples, the chunk's output
    ``y`` and the state after it are ``[y, s'] = [u, s] @ M``, row vectors. Column ``j`` of
    ``M`` is the response to a unit sample (rows ``:n``) or a unit state (rows ``n:``),
    computed by the recursion itself.

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
    n : int

    Returns
    -------
    M : ndarray, shape (n + 2 * n_sections, n + 2 * n_sections)
    """
    k = 2 * sos.shape[0]
    x = np.zeros((n + k, n))
    x[:n] = np.eye(n)
    zi = np.zeros((n + k, k))
    zi[n:] = np.eye(k)
    zi = zi.reshape(n + k, sos.shape[0], 2)
    _run_cascade(np.ascontiguousarray(sos, dtype=np.float64), x, zi)
    return np.concatenate([x, zi.reshape(n + k, k)], axis=1)


class FilterBank:
    """Streaming form of a shared cascade followed by parallel cascades on its output.

    The feature filters: the preprocessing chain on every channel, then each band's
    band-pass on the preprocessed signal.  Each band's chain (the shared sections, then its
    own; all padded with pass-through sections to one length) is a linear time-invariant
    system, so a chunk of ``n`` samples maps to its output and the next state by one
    matrix (:func:`block_matrix`): every band and channel of a chunk costs **one** matrix
    product, ``[u, s_b] @ M_b`` for all bands ``b`` at once, instead of one recursion per
    cascade (scipy's kernel runs one cascade per call and is bound by the latency of its
    recursion).  The matrices are built on the first chunk of each length up to
    ``block_max`` samples (a few per stream: the chunk that completes a window has about
    ``step`` samples); longer chunks run the recursion (the compiled ``sosfilt`` kernel)
    on each band's chain.  Both carry the same state, so chunked filtering equals
    ``causal_filter(band, causal_filter(shared, x))`` sample for sample (to rounding: the
    matrix form sums in another order).

    The filters are linear, so a per band and channel factor on the output (``scale``: the
    z-score's 1/std) is applied to the input instead, in the copy every chunk needs anyway;
    the state is kept in those units.

    Parameters
    ----------
    shared_sos : ndarray, shape (n_shared, 6)
    band_sos : sequence of ndarray, each shape (n_sections_b, 6)
    n_channels : int
    block_max : int
        Longest chunk filtered by matrix products (0: always the recursion).
    scale : ndarray, shape (n_bands, n_channels), optional
        Factor of each band's output per channel (default 1).
    last_row : float
        Value of the extra last row of the output (the block sums' constant row).
    """

    #: Block matrices are kept for at most this many chunk lengths.
    CACHE = 8

    def __init__(self, shared_sos, band_sos, n_channels, block_max=64, scale=None,
                 last_row=1.0):
        self.n_channels = int(n_channels)
        shared = check_stable(shared_sos)
        bands = [check_stable(s) for s in band_sos]
        self.n_bands = len(bands)
        k = shared.shape[0] + max(b.shape[0] for b in bands)
        self.n_sections = k
        self.chains = [np.ascontiguousarray(np.vstack(
            [shared, b, np.tile(_IDENTITY_SECTION, (k - shared.shape[0] - b.shape[0], 1))]))
            for b in bands]
        self.block_max = int(block_max)
        self.fast = FAST_KERNEL
        scale = np.ones((self.n_bands, self.n_channels)) if scale is None else \
            np.array(scale, dtype=float)
        if scale.shape != (self.n_bands, self.n_channels):
            raise ValueError(f"scale must have shape {(self.n_bands, self.n_channels)}, "
                             f"got {scale.shape}")
        self.scale = np.ascontiguousarray(scale)
        self._scale = self.scale[:, :, None]  # a view: rescale() updates both
        self.last_row = float(last_row)
        # every band's chain state in the kernel's layout: (n_bands, n_channels, n_sections, 2)
        self._state = np.zeros((self.n_bands, self.n_channels, k, 2))
        self._flat_state = self._state.reshape(self.n_bands, self.n_channels, 2 * k)
        # where the current state lives: _flat_state, or the state columns of the last block
        # output (which the next chunk of the same length reads in place: no copy)
        self._live = self._flat_state
        self._blocks = {}
        self._pinned = set()  # lengths whose block survives a cache clear (bound elsewhere)
        self._outs = {}

    def reset(self):
        """Return to zero state (as at the start of a recording)."""
        self._live[...] = 0.0

    def _block(self, n):
        """``[matrices, buffers, state views, index of the next input]`` for ``n`` samples.

        Two buffers of shape (n_bands, n_channels + 1, n + 2 n_sections), ``last_row`` in
        their last row, take turns as input and output: a chunk writes its samples into the
        input's first ``n`` columns, whose last columns hold the state the previous chunk
        wrote."""
        got = self._blocks.get(n)
        if got is None:
            if len(self._blocks) >= self.CACHE:
                self._move_state(self._flat_state)
                self._blocks = {k: v for k, v in self._blocks.items() if k in self._pinned}
            g, c, k2 = self.n_bands, self.n_channels, 2 * self.n_sections
            mats = np.stack([block_matrix(chain, n) for chain in self.chains])
            bufs = [np.zeros((g, c + 1, n + k2)) for _ in range(2)]
            for buf in bufs:
                buf[:, c] = self.last_row
            got = self._blocks[n] = [mats, bufs, [buf[:, :c, n:] for buf in bufs], 0]
        return got

    def block_step(self, n):
        """The matrix form for chunks of exactly ``n`` samples, split into two steps.

        For a caller that runs one chunk length over and over (the steady state of the
        streaming features) and may refuse a chunk's output: the block of length ``n`` is
        built and pinned (it stays through cache clears), and every lookup is done here,
        once.

        Parameters
        ----------
        n : int
            Chunk length, ``0 < n <= block_max``.

        Returns
        -------
        run : callable
            ``run(x) -> (y, y_t)`` filters the chunk ``x``, shape (n_channels, n), with
            the same operations as :meth:`process`: ``y`` is its output, shape
            ``(n_bands, n_channels + 1, n)`` (the layout of :meth:`process`), ``y_t`` the
            transposed view of ``y``, both internal buffers valid until the next chunk.
            The state after the chunk is held aside: until ``commit()`` the bank's state
            is still the one the chunk came with, so a refused chunk can go through
            :meth:`process` as if ``run`` had not been called.
        commit : callable
            ``commit()`` makes the state after the last ``run`` the bank's state (call it
            once per accepted chunk, before the next chunk).
        """
        n, c = int(n), self.n_channels
        if not 0 < n <= self.block_max:
            raise ValueError(f"block_step needs 0 < n <= block_max ({self.block_max}), got {n}")
        self._pinned.add(n)  # its buffers stay: they are bound below
        block = self._block(n)
        mats, bufs, states, _ = block
        scale = self._scale
        ins = [buf[:, :c, :n] for buf in bufs]  # a chunk's samples go here ...
        rows = [buf[:, :c] for buf in bufs]  # ... next to the state the last chunk left
        outs = [buf[:, :, :n] for buf in bufs]  # the bands and the constant row
        outs_t = [o.transpose(0, 2, 1) for o in outs]
        multiply, matmul = np.multiply, np.matmul

        def run(x):
            i = block[3]
            if self._live is not states[i]:
                self._move_state(states[i])
            multiply(x, scale, out=ins[i])  # every band's input, scaled
            matmul(rows[i], mats, out=rows[1 - i])
            return outs[1 - i], outs_t[1 - i]

        def commit():
            i = block[3]
            self._live = states[1 - i]
            block[3] = 1 - i

        return run, commit

    def rescale(self, factor):
        """From now on, output ``factor`` times what it would have (per band and channel), as
        if ``scale`` had been ``scale * factor`` from the start.

        The filters are linear and their state is kept in the scaled units, so the state is
        multiplied too: the next outputs are exactly those of the re-scaled stream (to
        rounding).  The block steps already built keep working (their buffers are updated in
        place).

        Parameters
        ----------
        factor : ndarray, shape (n_bands, n_channels)
        """
        factor = np.asarray(factor, dtype=float)
        if factor.shape != self.scale.shape:
            raise ValueError(f"factor must have shape {self.scale.shape}, got {factor.shape}")
        self.scale *= factor
        self._live *= factor[:, :, None]

    def gains(self, n=None):
        """Per band, the sum of the absolute impulse response of its chain (the largest
        ``|output| / max |input|`` any input can give), or None where the response has not
        died out within ``n`` samples (default: 60 s at 500 Hz)."""
        n = 30000 if n is None else int(n)
        out = []
        for chain in self.chains:
            h = np.zeros((1, n))
            h[0, 0] = 1.0
            _run_cascade(chain, h, np.zeros((1, chain.shape[0], 2)))
            tail = np.abs(h[0, -n // 10:]).max()
            out.append(None if not tail <= 1e-12 * np.abs(h).max() else float(np.abs(h).sum()))
        return out

    def _move_state(self, dest):
        if self._live is not dest:
            dest[...] = self._live
            self._live = dest

    def _out(self, n):
        arr = self._outs.get(n)
        if arr is None:
            if len(self._outs) >= self.CACHE:
                self._outs.clear()
            arr = self._outs[n] = np.empty((self.n_bands, self.n_channels + 1, n))
            arr[:, self.n_channels] = self.last_row
        return arr

    def process(self, x):
        """Filter one chunk through every band's chain and carry the state.

        Parameters
        ----------
        x : ndarray, shape (n_channels, n_samples)
            Not modified.

        Returns
        -------
        out : ndarray, shape (n_bands, n_channels + 1, n_samples)
            Band ``b``'s output (times ``scale``) in ``out[b, :n_channels]`` and
            ``last_row`` in the last row (the layout
            :meth:`edge.core.covariance.BlockCovariance.push` takes); an internal buffer (a
            view), valid until the next call.
        """
        n = x.shape[-1]
        c = self.n_channels
        if 0 < n <= self.block_max:
            block = self._block(n)
            mats, bufs, states, i = block
            self._move_state(states[i])  # a no-op when the last chunk had this length
            inp, out = bufs[i], bufs[1 - i]
            # every band's input, scaled; the state the last chunk left is in inp already
            np.multiply(x, self._scale, out=inp[:, :c, :n])
            np.matmul(inp[:, :c], mats, out=out[:, :c])
            self._live = states[1 - i]
            block[3] = 1 - i
            return out[:, :, :n]
        self._move_state(self._flat_state)
        out = self._out(n)
        np.multiply(x, self._scale, out=out[:, :c])
        for b, chain in enumerate(self.chains):
            _run_cascade(chain, out[b, :c], self._state[b])
        return out
