"""A re-implementation of the authors' real-time loop, to time it beside ours.

What it reproduces (the published acquisition framework's prediction step, run once per hop
of 50 samples, i.e. at 10 Hz):

- the raw EMG is appended to a buffer and the **last 750 samples** (1.5 s) are taken;
- that buffer is **re-filtered from zero state** with ``scipy.signal.sosfilt`` at every step:
  the preprocessing cascade, then each band filter (nothing is carried between steps);
- per band and channel the filtered signal is scaled;
- **all 10 windows** of 150 samples (ending at the newest sample and every 50 samples before
  it, oldest first) are recomputed at every step, nothing cached: per band
  ``pyriemann.estimation.Covariances(estimator="oas").transform`` then
  ``pyriemann.tangentspace.TangentSpace(metric="riemann").transform`` with the band's
  reference (``reference_`` set to the same Riemannian mean our bundle holds, as ``fit``
  on the training covariances would have left it);
- bands are concatenated in band order and the (10, F) sequence goes to the model.

For the TDF baseline (:class:`AuthorsTDFLoop`) the same stateless pattern: the last 750
samples are preprocessed from zero state and the seven time-domain features of all 10
windows are recomputed (with :func:`edge.tdf.tdf_windows`, our TDF definition).

What it leaves out, on purpose, so that the two paths compute the same features and feed
the same model:

- **TFLite / TensorFlow**: the authors ran their (smaller, Keras) model with TFLite; here the
  same ONNX model and ONNX Runtime session settings as our path run it, so only the feature
  time differs between the two; the inference column is the same model twice;
- **filters and scaling**: the bundle's own SOS cascades (band-pass with notches, then the
  bands) and z-score (training mean and std) replace the authors' single 5-150 Hz band-pass
  without notches and their ``(x - mean) / mean(|x|)`` scaling; the cost per step is the
  same kind of work;
- **per-chunk detrend**: the authors removed each fetched chunk's own mean
  (``DataFilter.detrend``), which puts steps at chunk borders; that is left out (it would
  change the features, not their cost);
- **the acquisition itself** (the board SDK, joblib-loaded pipelines, plotting): only the
  step from "a hop of samples arrived" to "angles out" is timed.

:func:`vectorised_step` is not the authors' code: it is the same stateless step computed
with this project's vectorised batch core, timed beside the loop to tell what streaming saves
from what pyriemann's one-window-at-a-time estimation costs.
"""

import time

import numpy as np
from scipy import signal

from edge.core.covariance import window_covariances
from edge.features import covariances_to_features, filter_bands
from edge.tdf import tdf_windows

BUFFER = 750  # samples re-filtered at every step (1.5 s at 500 Hz)


def window_slices(n_times, window, hop, seq_len):
    """Start indices of the ``seq_len`` windows ending at the buffer's last sample, oldest first.

    Parameters
    ----------
    n_times : int
        Buffer length in samples.
    window, hop, seq_len : int

    Returns
    -------
    starts : ndarray of int, shape (seq_len,)
    """
    ends = n_times - 1 - hop * np.arange(seq_len - 1, -1, -1)
    starts = ends - window + 1
    if starts[0] < 0:
        raise ValueError(f"a buffer of {n_times} samples holds no {seq_len} windows of "
                         f"{window} samples {hop} apart")
    return starts


def vectorised_step(spec, state, recent):
    """The same stateless step computed with our batch core instead of pyriemann.

    Re-filters ``recent`` from zero state and recomputes all windows, as the authors' loop
    does, but with the vectorised covariance and tangent map of :mod:`edge.core`: timing it
    separates what streaming saves from what pyriemann's per-window overhead costs.

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    state : edge.features.FeatureState
    recent : ndarray, shape (n_channels, n_times)

    Returns
    -------
    sequence : ndarray, shape (seq_len, n_features)
    """
    z = (filter_bands(spec, recent) - state.mean[:, :, None]) / state.std[:, :, None]
    ends = window_slices(recent.shape[1], spec.window, spec.hop, spec.seq_len) + spec.window - 1
    return covariances_to_features(window_covariances(z, ends, spec.window), state)


class AuthorsLoop:
    """The authors' stateless step on TRR features (CMTS with pyriemann).

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    state : edge.features.FeatureState
        z-score and per-band references (the same as our path uses).
    model : edge.model.Model or None
        Run on each step's sequence; None to compute features only.
    buffer : int
        Samples re-filtered at every step.
    monitor : edge.monitor.Monitor or None
        Receives ``record(features_ms, inference_ms, total_ms, budget_ms)`` per step.
    clock : callable
    """

    def __init__(self, spec, state, model=None, buffer=BUFFER, monitor=None,
                 clock=time.perf_counter):
        self.spec, self.model, self.monitor, self.clock = spec, model, monitor, clock
        self.buffer = int(buffer)
        self.starts = window_slices(self.buffer, spec.window, spec.hop, spec.seq_len)
        self.budget_ms = 1000.0 * spec.hop / spec.fs
        self._recent = np.zeros((spec.n_channels, 0))
        self.n_steps = 0
        self.last_sequence = None
        # seconds spent in each part of the last step's feature extraction
        self.breakdown = {}
        self._setup(state)

    def _setup(self, state):
        try:  # optional: the bench extra; only the authors' loop needs pyriemann
            from pyriemann.estimation import Covariances
            from pyriemann.tangentspace import TangentSpace
        except ImportError as exc:
            raise ImportError("the authors' loop needs pyriemann: pip install 'trr-edge[bench]'"
                              ) from exc
        self.mean = state.mean[:, :, None]
        self.std = state.std[:, :, None]
        self.covariances = [Covariances(estimator="oas") for _ in self.spec.bands]
        self.tangent = []
        for ref in state.reference:
            ts = TangentSpace(metric="riemann")
            ts.reference_ = np.array(ref)
            self.tangent.append(ts)

    def windows(self, z):
        """The ``seq_len`` windows of a filtered buffer, shape (seq_len, n_channels, window)."""
        w = self.spec.window
        return np.stack([z[:, s : s + w] for s in self.starts])

    def features(self, recent):
        """The model input of one step, recomputed from scratch.

        Parameters
        ----------
        recent : ndarray, shape (n_channels, buffer)
            The newest ``buffer`` raw samples (µV).

        Returns
        -------
        sequence : ndarray, shape (seq_len, n_features)
            Oldest window first, bands concatenated in band order per window.
        """
        c0 = self.clock()
        pre = signal.sosfilt(self.spec.preprocess_sos, recent, axis=-1)
        banded = [signal.sosfilt(sos, pre, axis=-1) for sos in self.spec.band_sos]
        c1 = self.clock()
        covs = []
        for b, x in enumerate(banded):
            z = (x - self.mean[b]) / self.std[b]
            covs.append(self.covariances[b].transform(self.windows(z)))
        c2 = self.clock()
        vecs = [ts.transform(c) for ts, c in zip(self.tangent, covs, strict=True)]
        c3 = self.clock()
        self.breakdown = {"filter": c1 - c0, "covariance": c2 - c1, "tangent": c3 - c2}
        return np.concatenate(vecs, axis=1)

    def push(self, chunk, arrival=None):
        """Take a chunk ``(n_channels, n)`` and run one step once the buffer is full.

        Returns
        -------
        made : int
            1 if a prediction was made, else 0.
        """
        arrival = self.clock() if arrival is None else arrival
        t0 = self.clock()
        self._recent = np.concatenate([self._recent, np.asarray(chunk, dtype=float)],
                                      axis=1)[:, -self.buffer:]
        if self._recent.shape[1] < self.buffer:
            return 0
        seq = self.features(self._recent)
        feat_ms = 1000.0 * (self.clock() - t0)
        self.last_sequence = seq
        inf_ms = 0.0
        if self.model is not None:
            t1 = self.clock()
            self.model.predict_one(seq)
            inf_ms = 1000.0 * (self.clock() - t1)
        total_ms = 1000.0 * (self.clock() - arrival)
        self.n_steps += 1
        if self.monitor is not None:
            self.monitor.record(feat_ms, inf_ms, total_ms, self.budget_ms)
        return 1


class AuthorsTDFLoop(AuthorsLoop):
    """The same stateless step on time-domain features (the MLP-on-TDF baseline).

    Parameters
    ----------
    spec : edge.features.FeatureSpec
        Only the preprocessing cascade and the windowing are used.
    scale : ndarray, shape (2, n_channels)
        Mean and std of the preprocessed training signal (:func:`edge.tdf.fit_tdf_scale`).
    model, buffer, monitor, clock
        As for :class:`AuthorsLoop`.
    """

    def __init__(self, spec, scale, model=None, buffer=BUFFER, monitor=None,
                 clock=time.perf_counter):
        super().__init__(spec, scale, model, buffer, monitor, clock)

    def _setup(self, scale):
        self.mean = np.asarray(scale[0], dtype=float)[:, None]
        self.std = np.asarray(scale[1], dtype=float)[:, None]
        self.ends = self.starts + self.spec.window - 1

    def features(self, recent):
        """Preprocess the buffer from zero state and recompute all windows' TDF.

        Returns
        -------
        sequence : ndarray, shape (seq_len, n_channels * 7)
        """
        c0 = self.clock()
        pre = signal.sosfilt(self.spec.preprocess_sos, recent, axis=-1)
        c1 = self.clock()
        out = tdf_windows((pre - self.mean) / self.std, self.ends, self.spec.window)
        self.breakdown = {"filter": c1 - c0, "tdf": self.clock() - c1}
        return out
