"""The benchmarked models (the paper's rows) and our processing path for each.

A row is TRR (3 bands), TRR simplified (1 band), the MLP on time-domain features, or one of the
raw-EMG baselines: the CRNN on raw EMG, the CRNN on the EMG envelope, vemg2pose-style
(:mod:`edge.rawemg`, :class:`export.nets.CRNNNet`, :class:`export.nets.VEMG2PoseNet`).  The
row whose kind the ``--bundle`` holds runs the bundle itself; the others are built with
random weights of the right architecture (only time is measured), exported to ONNX with
the project's exporter and run by the daemon's own :class:`edge.model.Model` (for the raw-EMG
rows with the input shape ``(context, n_channels)``).  Without torch those rows are skipped.

Our path for the CMTS rows is :class:`edge.pipeline.Pipeline`, the daemon's path.  The other
rows have no place in the daemon (a bundle holds a covariance-feature model), so they get the
same streaming treatment here: :class:`StreamingTDFPath` (the preprocessing cascade with
carried state, the z-score, the seven features of the newest window only, and the last
``seq_len`` window vectors as the model input) and :class:`StreamingRawPath` (the
preprocessing cascade with carried state, the envelope's rectification and low-pass with
carried state, the z-score, and a ring of the last ``context`` samples as the model input).
The authors' loop exists for the CMTS and TDF rows only: it has no CRNN or vemg2pose
re-implementation (:attr:`Row.has_authors_loop`).
"""

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from benchmarks.authors_loop import AuthorsLoop, AuthorsTDFLoop
from edge.bundle import Bundle
from edge.core.filters import SosFilter
from edge.features import FeatureSpec, fit_state
from edge.model import Model
from edge.pipeline import Pipeline
from edge.rawemg import INPUTS as RAW_INPUTS
from edge.rawemg import design_envelope, fit_raw_scale
from edge.tdf import TDF_NAMES, fit_tdf_scale, tdf_windows

log = logging.getLogger(__name__)

# name -> (features, band set, network); the paper's rows
ROWS = {
    "trr": ("cmts", "paper", "trr"),
    "trr-simplified": ("cmts", "simplified", "trr"),
    "mlp-tdf": ("tdf", "paper", "mlp"),
    "crnn-raw": ("raw", "paper", "crnn"),
    "crnn-envelope": ("envelope", "paper", "crnn"),
    "vemg2pose": ("raw", "paper", "vemg2pose"),
}


class SkipRow(Exception):
    """A row that cannot be run here; the message says why."""


@dataclass
class Row:
    """One benchmarked model.

    Attributes
    ----------
    name : str
        A key of :data:`ROWS`.
    features : {"cmts", "tdf", "raw", "envelope"}
    spec : edge.features.FeatureSpec
    model : edge.model.Model
    weights : str
        "bundle" (the bundle's trained model) or "random" (right architecture, random weights).
    state : edge.features.FeatureState or None
        CMTS rows: z-score and references.
    scale : ndarray, shape (2, n_channels), or None
        TDF and raw-EMG rows: mean and std of the preprocessed signal (of its envelope for
        the envelope row).
    bundle : edge.bundle.Bundle or None
        CMTS rows: what :class:`~edge.pipeline.Pipeline` runs.
    n_parameters : int or None
    """

    name: str
    features: str
    spec: FeatureSpec
    model: Model
    weights: str
    state: object = None
    scale: np.ndarray = None
    bundle: Bundle = None
    n_parameters: int = None

    @property
    def n_features(self):
        return self.model.n_features

    @property
    def has_authors_loop(self):
        """Whether the authors' loop has this row (not the raw-EMG baselines)."""
        return self.features in ("cmts", "tdf")

    def our_path(self, monitor=None):
        """Our streaming path for this row (``push(chunk)`` returns predictions made)."""
        if self.features == "cmts":
            return Pipeline(self.bundle, self.model, step=self.spec.hop, monitor=monitor)
        if self.features in RAW_INPUTS:
            return StreamingRawPath(self.spec, self.scale, self.model, self.features,
                                    monitor=monitor)
        return StreamingTDFPath(self.spec, self.scale, self.model, monitor=monitor)

    def authors_loop(self, monitor=None):
        """The authors' stateless loop on the same features and model (needs pyriemann)."""
        if not self.has_authors_loop:
            raise SkipRow(f"{self.name}: the authors' loop has no CRNN or vemg2pose "
                          "re-implementation")
        if self.features == "cmts":
            return AuthorsLoop(self.spec, self.state, self.model, monitor=monitor)
        return AuthorsTDFLoop(self.spec, self.scale, self.model, monitor=monitor)


class StreamingTDFPath:
    """TDF of the newest window per hop, with carried filter state, then the model.

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    scale : ndarray, shape (2, n_channels)
    model : edge.model.Model
    monitor : edge.monitor.Monitor or None
    clock : callable
    """

    def __init__(self, spec, scale, model, monitor=None, clock=time.perf_counter):
        self.spec, self.model, self.monitor, self.clock = spec, model, monitor, clock
        c = spec.n_channels
        self._pre = SosFilter(spec.preprocess_sos, c)
        self._mean = np.asarray(scale[0], dtype=float)[:, None]
        self._std = np.asarray(scale[1], dtype=float)[:, None]
        self._tail = np.zeros((c, 0))  # the newest window - 1 z-scored samples
        self._seq = np.zeros((spec.seq_len, c * len(TDF_NAMES)))
        self.n_samples = 0
        self.n_windows = 0
        self.n_predictions = 0
        self.budget_ms = 1000.0 * spec.hop / spec.fs

    def push(self, chunk, arrival=None):
        """Process a chunk ``(n_channels, n)``; returns the number of predictions it made."""
        arrival = self.clock() if arrival is None else arrival
        w, hop = self.spec.window, self.spec.hop
        t0 = self.clock()
        z = (self._pre.process(np.asarray(chunk, dtype=float)) - self._mean) / self._std
        z = np.concatenate([self._tail, z], axis=1)
        first = self.n_samples - self._tail.shape[1]  # stream index of z[:, 0]
        self.n_samples += chunk.shape[1]
        ends = np.arange(w - 1, self.n_samples, hop)
        ends = ends[ends >= self.n_samples - chunk.shape[1]] - first
        vecs = tdf_windows(z, ends, w) if ends.size else ()
        self._tail = z[:, -(w - 1):]
        feat_ms = 1000.0 * (self.clock() - t0) / max(ends.size, 1)
        made = 0
        for v in vecs:
            self._seq[:-1] = self._seq[1:]
            self._seq[-1] = v
            self.n_windows += 1
            if self.n_windows < self.spec.seq_len:
                continue
            t1 = self.clock()
            self.model.predict_one(self._seq)
            inf_ms = 1000.0 * (self.clock() - t1)
            total_ms = 1000.0 * (self.clock() - arrival)
            made += 1
            self.n_predictions += 1
            if self.monitor is not None:
                self.monitor.record(feat_ms, inf_ms, total_ms, self.budget_ms)
        return made


class StreamingRawPath:
    """The raw-EMG rows' input per hop, with carried filter state, then the model.

    Each chunk goes through the preprocessing cascade with carried state (for the envelope
    row also rectification and the envelope low-pass with carried state), the z-score, and
    into a ring of the newest samples (time first, float32); at every sequence end
    (``context - 1 + hop * k``) the last ``context`` samples are the model input: the input of
    :func:`edge.rawemg.raw_sequences`, with O(chunk) work per chunk.  The ring is a linear
    buffer of twice the context that slides its last ``context - 1`` samples back to its
    start when full, so a sequence is always one contiguous slice.

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    scale : ndarray, shape (2, n_channels)
        :func:`edge.rawemg.fit_raw_scale` of the same ``kind``.
    model : edge.model.Model
    kind : {"raw", "envelope"}
    monitor : edge.monitor.Monitor or None
    clock : callable
    """

    def __init__(self, spec, scale, model, kind="raw", monitor=None, clock=time.perf_counter):
        if kind not in RAW_INPUTS:
            raise ValueError(f"unknown raw-EMG input {kind!r}; choose one of "
                             f"{', '.join(RAW_INPUTS)}")
        self.spec, self.model, self.monitor, self.clock = spec, model, monitor, clock
        c = spec.n_channels
        self._pre = SosFilter(spec.preprocess_sos, c)
        self._env = SosFilter(design_envelope(spec.fs), c) if kind == "envelope" else None
        self._mean = np.asarray(scale[0], dtype=float)[:, None]
        self._std = np.asarray(scale[1], dtype=float)[:, None]
        self.context = spec.context
        self._ring = np.zeros((2 * self.context, c), dtype=np.float32)
        self._fill = 0  # samples in the ring; its last one is stream sample n_samples - 1
        self.n_samples = 0
        self.n_predictions = 0
        self.budget_ms = 1000.0 * spec.hop / spec.fs

    def _append(self, z):
        """Write ``z`` (n, n_channels) after the newest samples, keeping ``context - 1``."""
        n = len(z)
        if self._fill + n > len(self._ring):
            keep = min(self._fill, self.context - 1)
            if keep + n > len(self._ring):  # a chunk longer than the ring: make room once
                grown = np.zeros((keep + n + self.context, z.shape[1]), dtype=np.float32)
                grown[:keep] = self._ring[self._fill - keep : self._fill]
                self._ring = grown
            else:
                self._ring[:keep] = self._ring[self._fill - keep : self._fill]
            self._fill = keep
        self._ring[self._fill : self._fill + n] = z
        self._fill += n

    def push(self, chunk, arrival=None):
        """Process a chunk ``(n_channels, n)``; returns the number of predictions it made."""
        arrival = self.clock() if arrival is None else arrival
        t0 = self.clock()
        x = self._pre.process(np.asarray(chunk, dtype=float))
        if self._env is not None:
            x = self._env.process(np.abs(x))
        self._append(((x - self._mean) / self._std).T)
        first = self.n_samples
        self.n_samples += x.shape[1]
        ends = np.arange(self.context - 1, self.n_samples, self.spec.hop)
        ends = ends[ends >= first]
        feat_ms = 1000.0 * (self.clock() - t0) / max(ends.size, 1)
        made = 0
        for e in ends:
            last = self._fill - self.n_samples + int(e)  # ring index of stream sample e
            t1 = self.clock()
            self.model.predict_one(self._ring[last - self.context + 1 : last + 1])
            inf_ms = 1000.0 * (self.clock() - t1)
            total_ms = 1000.0 * (self.clock() - arrival)
            made += 1
            self.n_predictions += 1
            if self.monitor is not None:
                self.monitor.record(feat_ms, inf_ms, total_ms, self.budget_ms)
        return made


class ModelFile(SimpleNamespace):
    """What :class:`edge.model.Model` reads of a bundle, for a model no bundle holds."""

    def model_file(self, quantized=False):
        return self.model_path


def _export_random(arch, n_features, spec, n_joints, path, seed):
    """Export a randomly initialised network of the row's architecture to ONNX."""
    try:  # optional: torch and onnx (the export extra), only for random-weight rows
        import torch

        from export import nets
        from export.bundle_writer import check_gru_nodes, export_onnx
    except ImportError as exc:
        raise SkipRow(f"random-weight models need torch and onnx ({exc.name} is missing): "
                      "pip install 'trr-edge[export]', or pass a bundle of this kind") from exc
    torch.manual_seed(seed)
    if arch in ("crnn", "vemg2pose"):  # a step is one EMG sample; the sequence, the context
        seq_len = spec.context
        extra = {"fs": spec.fs} if arch == "vemg2pose" else {}
        net = nets.ARCHITECTURES[arch](n_features, n_joints, seq_len=seq_len, **extra)
    else:
        seq_len = spec.seq_len
        net = nets.ARCHITECTURES[arch](n_features, n_joints)
    export_onnx(net, seq_len, n_features, path)
    if arch in ("trr", "crnn"):
        check_gru_nodes(path)
    return nets.n_parameters(net)


def bundle_kind(bundle):
    return bundle.pipeline.get("model", {}).get("kind")


def build_rows(names, bundle, emg, workdir, seed=0):
    """Build the requested rows.

    Parameters
    ----------
    names : sequence of str
        Keys of :data:`ROWS`.
    bundle : edge.bundle.Bundle
        The ``--bundle``; it serves the row of its own kind.
    emg : ndarray, shape (n_channels, n_times)
        Signal the random-weight rows fit their z-score and references on.
    workdir : Path
        Where random-weight models are exported (a temporary directory).
    seed : int

    Returns
    -------
    rows : list of Row
    skipped : dict
        ``{name: reason}`` for rows that could not be built.
    """
    rows, skipped = [], {}
    kind = bundle_kind(bundle)
    for name in names:
        features, bands, arch = ROWS[name]
        try:
            if name == kind:
                rows.append(Row(name, features, bundle.spec, Model(bundle), "bundle",
                                state=bundle.state, bundle=bundle,
                                n_parameters=bundle.pipeline.get("model", {}).get(
                                    "n_parameters")))
                log.info("%s: the bundle's own model (%s)", name, bundle.path)
                continue
            spec = FeatureSpec.design(bands, fs=bundle.spec.fs,
                                      n_channels=bundle.spec.n_channels,
                                      window=bundle.spec.window, hop=bundle.spec.hop,
                                      seq_len=bundle.spec.seq_len)
            path = Path(workdir) / f"{name}.onnx"
            if features == "cmts":
                n_params = _export_random(arch, spec.n_features, spec, bundle.n_joints, path,
                                          seed)
                state = fit_state(spec, [emg])
                fake = Bundle(path=Path(workdir), spec=spec, state=state, joints=bundle.joints,
                              model_path=path, pipeline={"model": {"kind": name}}, manifest={})
                rows.append(Row(name, features, spec, Model(fake), "random", state=state,
                                bundle=fake, n_parameters=n_params))
            elif features in RAW_INPUTS:
                n_params = _export_random(arch, spec.n_channels, spec, bundle.n_joints, path,
                                          seed)
                stand_in = ModelFile(model_path=path, n_joints=bundle.n_joints,
                                     spec=SimpleNamespace(seq_len=spec.context,
                                                          n_features=spec.n_channels))
                rows.append(Row(name, features, spec, Model(stand_in), "random",
                                scale=fit_raw_scale(spec, [emg], features),
                                n_parameters=n_params))
            else:
                n_feat = spec.n_channels * len(TDF_NAMES)
                n_params = _export_random(arch, n_feat, spec, bundle.n_joints, path, seed)
                stand_in = ModelFile(model_path=path, n_joints=bundle.n_joints,
                                     spec=SimpleNamespace(seq_len=spec.seq_len,
                                                          n_features=n_feat))
                rows.append(Row(name, features, spec, Model(stand_in), "random",
                                scale=fit_tdf_scale(spec, [emg]), n_parameters=n_params))
            log.info("%s: random weights of the right architecture (%d parameters; only "
                     "time is measured)", name, n_params)
        except SkipRow as exc:
            skipped[name] = str(exc)
            log.warning("%s skipped: %s", name, exc)
    return rows, skipped
