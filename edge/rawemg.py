"""Raw-EMG inputs of the workstation baselines: CRNN on raw EMG or its envelope, vemg2pose-style.

Batch form only.  The device has no streaming form of these inputs: the models that take them
are workstation baselines, trained and evaluated beside TRR, and a bundle holds only
covariance-feature models (trr, trr-simplified, mlp-cmts).  (``benchmarks/models.py`` times a
streaming stand-in of the same steps, tested equal to this batch form.)

Definition, for a :class:`edge.features.FeatureSpec` (whose causal preprocessing cascade,
windowing rate and context these inputs share with the covariance features):

1. the spec's causal preprocessing cascade (band-pass 15-150 Hz and notches), exactly
   :func:`edge.tdf.preprocess`;
2. ``"envelope"`` input only: full-wave rectification, then a causal Butterworth low-pass
   (order :data:`ENVELOPE_ORDER` = 2, cutoff :data:`ENVELOPE_HZ` = 10 Hz, SOS, from zero
   state like every batch filter here), which keeps the activation profile of each muscle
   and removes the carrier;
3. per channel, z-score with the mean and standard deviation of the training signal of step 1
   (``"raw"``: the statistics of :func:`edge.tdf.fit_tdf_scale`) or step 2 (``"envelope"``),
   see :func:`fit_raw_scale`;
4. one sequence per target sample ``end``: the last ``spec.context`` samples up to and
   including ``end``, oldest first, time first: shape ``(context, n_channels)``, float32.
   The ends are ``context - 1 + hop * k`` (k = 0, 1, ...), exactly the sequence ends of the
   covariance features (:func:`edge.features.make_sequences`) for the same recording and
   rate, so every model is scored on the same targets.

Memory: there are 600 sequences per minute of recording at any rate (one per 0.1 s hop), each
``context * n_channels * 4`` bytes, so a minute of recording takes
``600 * context * n_channels * 4`` bytes of sequences: 11.5 MB at 500 Hz with 8 channels
(context 600 samples), 92 MB at 2 kHz with 16 channels (context 2400) — every sample is
repeated ``context / hop`` = 12 times.  :func:`raw_sequences` builds them from one strided
view of the z-scored signal with a single gather (one copy); :func:`raw_windows` builds any
subset of them, for callers that go through a long recording in batches.
"""

import numpy as np
from scipy import signal

from edge.core.filters import causal_filter, check_stable
from edge.tdf import fit_tdf_scale, preprocess

INPUTS = ("raw", "envelope")
ENVELOPE_HZ = 10.0
ENVELOPE_ORDER = 2
_FLAT_STD = 1e-12  # below this a channel counts as flat: its z-score divides by 1


def _check_input(kind):
    if kind not in INPUTS:
        raise ValueError(f"unknown raw-EMG input {kind!r}; choose one of {', '.join(INPUTS)}")


def design_envelope(fs, cutoff_hz=ENVELOPE_HZ, order=ENVELOPE_ORDER):
    """The envelope's causal Butterworth low-pass, as SOS.

    Returns
    -------
    sos : ndarray, shape (ceil(order / 2), 6)
    """
    if not 0 < cutoff_hz < fs / 2:
        raise ValueError(f"envelope cutoff {cutoff_hz} Hz must lie in (0, fs/2 = {fs / 2})")
    sos = signal.butter(order, cutoff_hz, btype="lowpass", fs=fs, output="sos")
    return check_stable(sos, f"envelope low-pass {cutoff_hz:g} Hz")


def front_signal(spec, emg, kind):
    """Steps 1-2 over a whole recording (not z-scored).

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    emg : ndarray, shape (n_channels, n_times)
        Raw EMG, channels first.
    kind : {"raw", "envelope"}

    Returns
    -------
    x : ndarray, shape (n_channels, n_times), float64
    """
    _check_input(kind)
    emg = np.asarray(emg, dtype=float)
    if emg.ndim != 2 or emg.shape[0] != spec.n_channels:
        raise ValueError(f"EMG must have shape ({spec.n_channels}, n_times), got {emg.shape}; "
                         "pass channels first")
    pre = preprocess(spec, emg)
    if kind == "raw":
        return pre
    return causal_filter(design_envelope(spec.fs), np.abs(pre))


def fit_raw_scale(spec, recordings, kind):
    """Per-channel mean and std of the training signal of step 1 or 2, shape (2, n_channels).

    A flat channel (std below 1e-12) gets std 1.  For ``"raw"`` this is
    :func:`edge.tdf.fit_tdf_scale`.
    """
    _check_input(kind)
    if kind == "raw":
        return fit_tdf_scale(spec, recordings)
    x = np.concatenate([front_signal(spec, r, kind) for r in recordings], axis=1)
    std = x.std(axis=1)
    return np.stack([x.mean(axis=1), np.where(std < _FLAT_STD, 1.0, std)])


def standardised(spec, scale, emg, kind):
    """Steps 1-3: the z-scored signal, time first.

    Returns
    -------
    z : ndarray, shape (n_times, n_channels), float32, C-contiguous
    """
    scale = np.asarray(scale, dtype=float)
    if scale.shape != (2, spec.n_channels):
        raise ValueError(f"scale must have shape (2, {spec.n_channels}), got {scale.shape}")
    x = front_signal(spec, emg, kind)
    z = (x - scale[0][:, None]) / scale[1][:, None]
    return np.ascontiguousarray(z.T, dtype=np.float32)


def sequence_ends(spec, n_times):
    """Target sample of every sequence of a recording: ``context - 1 + hop * k``."""
    return np.arange(spec.context - 1, n_times, spec.hop, dtype=np.int64)


def raw_windows(z, ends, context):
    """The ``context`` samples up to each end, one gather from a strided view.

    Parameters
    ----------
    z : ndarray, shape (n_times, n_channels)
        As from :func:`standardised`.
    ends : ndarray of int, shape (n,)
        Each at least ``context - 1`` and below ``n_times``.
    context : int

    Returns
    -------
    x : ndarray, shape (n, context, n_channels), same dtype as ``z``, C-contiguous
    """
    ends = np.asarray(ends, dtype=np.int64)
    if not len(ends):
        return np.empty((0, context, z.shape[1]), dtype=z.dtype)
    if ends.min() < context - 1 or ends.max() >= len(z):
        raise ValueError(f"sequence ends must lie in [{context - 1}, {len(z) - 1}]")
    # (n_times - context + 1, context, n_channels), a view; the gather is the one copy (and
    # comes out C-contiguous)
    views = np.swapaxes(np.lib.stride_tricks.sliding_window_view(z, context, axis=0), 1, 2)
    return views[ends - context + 1]


def raw_sequences(spec, scale, emg, kind):
    """Every sequence of a recording (steps 1-4).

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    scale : ndarray, shape (2, n_channels)
        From :func:`fit_raw_scale` with the same ``kind``.
    emg : ndarray, shape (n_channels, n_times)
    kind : {"raw", "envelope"}

    Returns
    -------
    ends : ndarray, shape (n_sequences,)
    x : ndarray, shape (n_sequences, context, n_channels), float32
    """
    z = standardised(spec, scale, emg, kind)
    ends = sequence_ends(spec, len(z))
    return ends, raw_windows(z, ends, spec.context)
