"""Train TRR (and the baselines) on features from the one batch feature core.

The recipe of the paper: Huber loss (delta 1) on standardised angles, Adam
(lr 2e-4, clip-norm 1), batch 256 (512 for the MLPs), early stopping with
patience 20 restoring the best weights, learning rate halved after 5 epochs
without improvement (down to 1e-6), validation on a contiguous random block
of 10 % of the training sequences.  Deterministic for a seed.

Labels: a training part is ``(emg, angles)`` or ``(emg, angles, bad)`` with ``bad`` the
boolean mask over samples of :meth:`edge.recordings.Recording.bad_mask` (``BAD_*``
annotations).  A sequence whose target sample (the last sample of its newest window) is bad
or has a NaN angle is left out of training, validation, the angle standardisation and the
joint limits.  Sequences whose older windows overlap a bad span are kept: the spans mark
labels that are not valid, the EMG there is, and the model only ever learns the label at the
target sample.  The feature state (z-score, references) is fitted on all the EMG.

Re-centring (``recentre=True``, the default; ``trr-export train --recentre off`` for the old
behaviour): each training recording is z-scored with its own statistics and its windows'
tangent vectors are taken at its own Riemannian mean (:func:`edge.features.fit_recentred`),
so every recording's mean maps to the identity and a re-donned armband (rotated ring, new
contact gains) lands in the same tangent space once the device has re-centred on it.  Parts
of one recording share one re-centring (``groups``).  The state a bundle stores is the pooled
state of all the training EMG (the own state for one recording) with ``recentred=True`` and
the artifact-potato statistics of the training windows.  TDF models have no reference:
re-centring does not apply to them.

Augmentation (``augment="rotate"``, off by default): every training sequence is added again
with each window's covariance conjugated by the cyclic channel permutations of +1 and -1
electrode, ``P C P^T`` (tangent vectors at the same reference), the same label.  The copies
join the training set only, never the validation block.

Raw-EMG baselines (``crnn-raw``, ``crnn-envelope``, ``vemg2pose``): the input of a sequence is
the last ``spec.context`` samples (1.2 s) of the z-scored, causally preprocessed EMG (or of its
envelope) up to the target sample, shape ``(context, n_channels)``, from
:mod:`edge.rawemg`; the ends, the labels, the masking, the loss, the validation block and early
stopping are the covariance kinds' (the same ends for the same recording and rate, so every
kind is scored on the same targets).  The z-score is fitted on all the training EMG (per
subject with ``zscore="per-subject"``); re-centring and the rotation augmentation do not apply.
They run on the workstation only: a bundle holds covariance-feature models.  Batch size and
learning rate default per architecture (:data:`ARCH_DEFAULTS`: the paper's 512 and 2e-4 for
the CRNN, 64 and 1e-3 for vemg2pose); a ``TrainConfig`` that sets them wins.  Their sequences
take 600 x context x channels x 4 bytes per minute of recording (11.5 MB at 500 Hz x 8 ch,
92 MB at 2 kHz x 16 ch); prediction builds them batch by batch.
"""

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from edge.errors import UserError
from edge.features import (
    FeatureSpec,
    FeatureState,
    band_covariances,
    batch_features,
    covariances_to_features,
    fit_recentred,
    fit_state,
    fit_zscore,
    make_sequences,
    rotate_covariances,
)
from edge.joints import convention_of, physical_limits
from edge.rawemg import ENVELOPE_HZ, ENVELOPE_ORDER, fit_raw_scale, raw_windows, sequence_ends
from edge.rawemg import INPUTS as RAW_INPUTS
from edge.rawemg import standardised as raw_standardised
from edge.synthetic import JOINT_NAMES
from edge.tdf import fit_tdf_scale, tdf_features
from export import nets
from export.kinds import COVARIANCE_KINDS, FEATURE_NAMES, MODEL_KINDS  # noqa: F401 - re-exported

log = logging.getLogger(__name__)

# per architecture: batch size when TrainConfig.batch is 0, learning rate when TrainConfig.lr is
# left at its default (the paper's settings for each model)
ARCH_DEFAULTS = {
    "trr": {"batch": 256},
    "mlp": {"batch": 512},
    "crnn": {"batch": 512},
    "vemg2pose": {"batch": 64, "lr": 1e-3},
}
PREDICT_BATCH = 2048  # sequences per forward pass at prediction
CHECKPOINT = "checkpoint.pt"
RUN_FILE = "run.json"
VALIDATION = "validation.npz"
LIMIT_MARGIN_DEG = 5.0
MIN_SEQUENCES = 20
RUN_FILES = (CHECKPOINT, RUN_FILE, VALIDATION)
AUGMENTS = (None, "rotate")
ROTATION_SHIFTS = (1, -1)  # electrodes; the emg2pose augmentation's +-1


@dataclass
class TrainConfig:
    """Training hyper-parameters (the paper's by default)."""

    epochs: int = 200
    batch: int = 0  # 0: per architecture (ARCH_DEFAULTS: 256 for TRR, 512 for the MLPs ...)
    lr: float = 2e-4  # vemg2pose: 1e-3 while this is left at 2e-4 (ARCH_DEFAULTS)
    clip_norm: float = 1.0
    huber_delta: float = 1.0
    patience: int = 20
    lr_patience: int = 5
    lr_factor: float = 0.5
    min_lr: float = 1e-6
    val_fraction: float = 0.1
    seed: int = 0


def training_settings(kind, cfg):
    """``(batch, lr)`` for ``kind``: ``cfg``'s, or the architecture's defaults where ``cfg``
    leaves them (batch 0, lr at the :class:`TrainConfig` default)."""
    defaults = ARCH_DEFAULTS[MODEL_KINDS[kind]["arch"]]
    lr = defaults.get("lr", cfg.lr) if cfg.lr == TrainConfig.lr else cfg.lr
    return cfg.batch or defaults["batch"], lr


def augment_refusal(kind):
    """The :class:`UserError` for ``--augment rotate`` with a kind it does not apply to."""
    return UserError(f"--augment rotate needs covariance features; {kind} uses "
                     f"{FEATURE_NAMES[MODEL_KINDS[kind]['features']]}: train one of "
                     f"{', '.join(COVARIANCE_KINDS)}, or leave --augment out")


def seed_everything(seed):
    """Seed torch (weights, dropout); data order uses generators seeded explicitly."""
    torch.manual_seed(seed)


# --------------------------------------------------------------------------- features


class FeatureMaker:
    """Fits the feature state on training EMG and turns recordings into sequences.

    Parameters
    ----------
    kind : str
        A key of :data:`MODEL_KINDS`.
    zscore : {"pooled", "per-subject"}
        Which statistics a recording that was not trained on is featurised with: the
        stored (pooled) state, or its own (the paper's cross-subject setting: its own
        z-score, and with ``recentre`` also its own reference, i.e. re-centring over the
        whole recording; without ``recentre`` the training references).  Without
        ``recentre`` it also chooses how the references are fitted (see
        :func:`edge.features.fit_state`).
    recentre : bool
        Re-centre every training recording (group) on its own state (module docstring).
        Ignored by TDF and raw-EMG models.
    fs : float
        Sampling rate of the recordings (windows of 0.3 s every 0.1 s at any rate).
    n_channels : int
        EMG channels of the recordings.
    """

    def __init__(self, kind, zscore="pooled", recentre=True, fs=500.0, n_channels=8):
        if kind not in MODEL_KINDS:
            raise ValueError(f"unknown model {kind!r}; choose from {', '.join(MODEL_KINDS)}")
        if zscore not in ("pooled", "per-subject"):
            raise ValueError(f"zscore must be 'pooled' or 'per-subject', got {zscore!r}")
        self.kind, self.zscore = kind, zscore
        self.info = MODEL_KINDS[kind]
        self.recentre = bool(recentre) and self.info["features"] == "cmts"
        self.spec = FeatureSpec.design(self.info["bands"], fs=fs, n_channels=n_channels)
        self.state = None
        self.tdf_scale = None
        self.raw_scale = None  # raw-EMG kinds: (2, n_channels) mean and std of their input
        self.train_states = None  # with recentre: the own state of each training recording

    def fit(self, emgs, groups=None):
        """Fit on training EMG; ``groups`` labels the recording each one comes from (parts
        with the same label are re-centred together; default: each its own)."""
        if self.info["features"] == "tdf":
            self.tdf_scale = fit_tdf_scale(self.spec, emgs)
        elif self.info["features"] in RAW_INPUTS:
            self.raw_scale = fit_raw_scale(self.spec, emgs, self.info["features"])
        elif self.recentre:
            self.state, self.train_states = fit_recentred(
                self.spec, emgs, groups, per_recording_zscore=self.zscore == "per-subject")
        else:
            self.state = fit_state(self.spec, emgs,
                                   per_recording_zscore=self.zscore == "per-subject")
        return self

    def _own(self, emg):
        """The fitted state to use for one recording that was not trained on."""
        if self.raw_scale is not None:
            return self.raw_scale if self.zscore == "pooled" else fit_raw_scale(
                self.spec, [emg], self.info["features"])
        if self.zscore == "pooled":
            return self.state if self.tdf_scale is None else self.tdf_scale
        if self.tdf_scale is not None:
            return fit_tdf_scale(self.spec, [emg])
        if self.recentre:  # its own z-score and own reference: re-centred on itself
            return fit_state(self.spec, [emg])
        # the recording's own z-score (unsupervised: EMG only), the training references
        mean, std = fit_zscore(self.spec, [emg])
        return FeatureState(mean, std, self.state.reference, self.state.reference_invsqrt)

    def training_state(self, i):
        """The state of training recording ``i`` (its own with ``recentre``)."""
        if self.raw_scale is not None:
            return self.raw_scale
        if self.train_states is not None:
            return self.train_states[i]
        return self.state if self.tdf_scale is None else self.tdf_scale

    def sequences(self, emg, state=None):
        """Sequences of a whole recording, with ``state`` (default: see ``zscore``).

        Returns
        -------
        ends : ndarray, shape (n_sequences,)
        x : ndarray, shape (n_sequences, seq_len, n_features), float32
            Raw-EMG kinds: ``(n_sequences, context, n_channels)``.
        """
        if self.info["features"] in RAW_INPUTS:
            z, ends = self.raw_signal(emg, state)
            return ends, raw_windows(z, ends, self.spec.context)
        state = self._own(emg) if state is None else state
        if self.info["features"] == "tdf":
            ends, f = tdf_features(self.spec, state, emg)
        else:
            ends, f = batch_features(self.spec, state, emg)
        ends, x = make_sequences(self.spec, ends, f)
        return ends, x.astype(np.float32)

    def raw_signal(self, emg, state=None):
        """Raw-EMG kinds: the z-scored input signal of a recording and its sequence ends.

        Returns
        -------
        z : ndarray, shape (n_times, n_channels), float32
        ends : ndarray, shape (n_sequences,)
        """
        state = self._own(emg) if state is None else state
        z = raw_standardised(self.spec, state, emg, self.info["features"])
        return z, sequence_ends(self.spec, len(z))

    def rotated_sequences(self, emg, state, shift):
        """Sequences of a recording whose windows' covariances are rotated by ``shift``
        electrodes (``P C P^T``, :func:`edge.features.rotate_covariances`), tangent vectors
        at ``state``'s reference; the same ends as :meth:`sequences`."""
        if self.info["features"] != "cmts":
            raise augment_refusal(self.kind)
        ends, covs = band_covariances(self.spec, state, emg)
        f = covariances_to_features(rotate_covariances(covs, shift), state)
        ends, x = make_sequences(self.spec, ends, f)
        return ends, x.astype(np.float32)


# --------------------------------------------------------------------------- training


def split_part(part):
    """``(emg, angles, bad or None)`` of a training part given with or without its mask."""
    if len(part) == 3:
        return part
    emg, ang = part
    return emg, ang, None


def valid_targets(angles, ends, bad=None):
    """True for each sequence end whose label is valid: finite angles, not in ``bad``."""
    ok = np.isfinite(angles[:, ends]).all(axis=0)
    if bad is not None:
        ok &= ~np.asarray(bad, bool)[ends]
    return ok


@dataclass
class Sequences:
    """The labelled sequences of a list of parts (only those with a valid target)."""

    x: np.ndarray  # (n, seq_len, n_features), float32
    y: np.ndarray  # (n, n_joints), degrees
    part: np.ndarray  # (n,) index of the part each sequence comes from
    ends: np.ndarray  # (n,) target sample of each sequence in its part
    n_left_out: int  # sequences without a valid target


def labelled_sequences(maker, parts, training=False):
    """Sequences and targets of ``parts`` for a fitted :class:`FeatureMaker`, without the
    sequences whose target is bad (see the module docstring).

    ``training``: the parts are the maker's training recordings, in fit order (each is then
    featurised with its own state when re-centred).
    """
    xs, ys, which, kept, left_out = [], [], [], [], 0
    for i, part in enumerate(parts):
        emg, ang, bad = split_part(part)
        ends, x = maker.sequences(emg, maker.training_state(i) if training else None)
        ok = valid_targets(ang, ends, bad)
        left_out += int((~ok).sum())
        # no copy when every target is valid: raw-EMG sequences are large (module docstring)
        xs.append(x if ok.all() else x[ok])
        ys.append(ang[:, ends[ok]].T)
        which.append(np.full(int(ok.sum()), i))
        kept.append(ends[ok])
    return Sequences(xs[0] if len(xs) == 1 else np.concatenate(xs), np.concatenate(ys),
                     np.concatenate(which), np.concatenate(kept), left_out)


def rotated_training_sequences(maker, parts, seqs, shifts=ROTATION_SHIFTS):
    """For each shift, the rotated copy of every sequence of ``seqs`` (the
    :func:`labelled_sequences` of the training ``parts``), in the same order.

    Returns
    -------
    list of ndarray, each shape like ``seqs.x``
    """
    out = []
    for shift in shifts:
        xs = []
        for i, part in enumerate(parts):
            emg = split_part(part)[0]
            ends, x = maker.rotated_sequences(emg, maker.training_state(i), shift)
            xs.append(x[np.isin(ends, seqs.ends[seqs.part == i])])
        out.append(np.concatenate(xs))
    return out


def contiguous_validation(n, fraction, rng, margin):
    """A contiguous random block of ``fraction * n`` items for validation.

    Items within ``margin`` of the block (they share signal with it) are left out of
    both sets.

    Returns
    -------
    train_idx, val_idx : ndarray of int
    """
    n_val = max(1, int(round(fraction * n)))
    if n_val >= n:
        raise ValueError(f"too few sequences ({n}) for a validation block")
    start = int(rng.integers(0, n - n_val + 1))
    idx = np.arange(n)
    val = idx[start : start + n_val]
    keep = (idx < start - margin) | (idx >= start + n_val + margin)
    return idx[keep], val


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training after at least one finished epoch.

    Attributes
    ----------
    history : dict
        As :func:`fit_network` returns it, with ``interrupted=True``; the network holds the
        best weights so far.
    trained : Trained or None
        Set by :func:`train_model`: the model as far as it got, ready for :func:`save_run`.
    """

    def __init__(self, history):
        super().__init__(f"training interrupted after {history['epochs_run']} epoch(s)")
        self.history = history
        self.trained = None


def fit_network(net, x_tr, y_tr, x_val, y_val, cfg, batch, progress=None):
    """Train ``net`` in place with early stopping; the best weights are restored.

    Parameters
    ----------
    x_tr, x_val : ndarray, shape (n, seq_len, n_features)
    y_tr, y_val : ndarray, shape (n, n_joints)
        Standardised targets.

    Returns
    -------
    history : dict

    Raises
    ------
    TrainingInterrupted
        On Ctrl-C after at least one finished epoch, with the best weights so far restored
        in ``net`` (a Ctrl-C during the first epoch is a plain KeyboardInterrupt).
    UserError
        An epoch's train loss is NaN or infinite (training diverged).
    """
    gen = torch.Generator().manual_seed(cfg.seed)
    xt, yt = torch.from_numpy(x_tr), torch.from_numpy(y_tr.astype(np.float32))
    xv, yv = torch.from_numpy(x_val), torch.from_numpy(y_val.astype(np.float32))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=cfg.lr_factor, patience=cfg.lr_patience, min_lr=cfg.min_lr)
    loss_fn = torch.nn.HuberLoss(delta=cfg.huber_delta)
    best, best_state, best_epoch, stale = math.inf, None, 0, 0
    history = {"train_loss": [], "val_loss": [], "lr": []}
    epoch = 0
    try:
        for epoch in range(1, cfg.epochs + 1):
            t0 = time.perf_counter()
            net.train()
            order = torch.randperm(len(xt), generator=gen)
            total = 0.0
            for i in range(0, len(order), batch):
                b = order[i : i + batch]
                opt.zero_grad()
                loss = loss_fn(net(xt[b]), yt[b])
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip_norm)
                opt.step()
                total += loss.item() * len(b)
            train_loss = total / len(xt)
            if not math.isfinite(train_loss):
                # NaN weights never recover and would be "restored" as the best ones
                raise UserError(
                    f"training diverged: the train loss of epoch {epoch} is {train_loss} "
                    "(NaN or infinite); check the recordings for huge angle or EMG values "
                    "outside BAD_* spans, or train with a lower learning rate")
            net.eval()
            with torch.no_grad():
                val_loss = sum(loss_fn(net(xv[i : i + 2048]), yv[i : i + 2048]).item()
                               * len(xv[i : i + 2048]) for i in range(0, len(xv), 2048)) / len(xv)
            sched.step(val_loss)
            lr = opt.param_groups[0]["lr"]
            history["train_loss"].append(train_loss)
            history["val_loss"].append(val_loss)
            history["lr"].append(lr)
            improved = val_loss < best - 1e-7
            if improved:
                best, best_epoch, stale = val_loss, epoch, 0
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            else:
                stale += 1
            if progress:
                progress(f"epoch {epoch:3d}/{cfg.epochs}  train {train_loss:.4f}  "
                         f"val {val_loss:.4f}  lr {lr:.1e}  {time.perf_counter() - t0:.1f}s"
                         f"{'  *' if improved else ''}")
            if stale >= cfg.patience:
                if progress:
                    progress(f"early stop: no improvement for {cfg.patience} epochs")
                break
    except KeyboardInterrupt:
        if best_state is None:
            raise  # not one finished epoch: nothing worth keeping
        net.load_state_dict(best_state)
        history.update(best_epoch=best_epoch, best_val_loss=best,
                       epochs_run=len(history["val_loss"]), interrupted=True)
        raise TrainingInterrupted(history) from None
    net.load_state_dict(best_state)
    history.update(best_epoch=best_epoch, best_val_loss=best, epochs_run=epoch,
                   interrupted=False)
    return history


@dataclass
class Trained:
    """A trained model with everything needed to run it on new recordings."""

    kind: str
    net: torch.nn.Module
    maker: FeatureMaker
    y_mean: np.ndarray
    y_std: np.ndarray
    history: dict
    x_val: np.ndarray
    y_val_deg: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    joint_names: tuple = JOINT_NAMES

    def predict(self, emg):
        """Angles (degrees) of a recording: ``(ends, angles (n, n_joints))``."""
        if self.maker.info["features"] in RAW_INPUTS:
            # windows built batch by batch: all of a recording's would hold every sample 12x
            z, ends = self.maker.raw_signal(emg)
            context = self.maker.spec.context
            parts = [self.predict_sequences(raw_windows(z, ends[i : i + PREDICT_BATCH], context))
                     for i in range(0, len(ends), PREDICT_BATCH)]
            return ends, (np.concatenate(parts) if parts else
                          np.zeros((0, len(self.y_mean)), np.float32))
        ends, x = self.maker.sequences(emg)
        return ends, self.predict_sequences(x)

    def predict_sequences(self, x):
        self.net.eval()
        out = []
        with torch.no_grad():
            for i in range(0, len(x), PREDICT_BATCH):
                out.append(self.net(torch.from_numpy(x[i : i + PREDICT_BATCH])).numpy())
        y = np.concatenate(out) if out else np.zeros((0, len(self.y_mean)), np.float32)
        return y * self.y_std + self.y_mean


def build_net(kind, n_features, n_joints, seq_len=None, fs=500.0):
    """The network of ``kind``; the raw-EMG kinds' also depend on ``seq_len`` (the context in
    samples) and the sampling rate ``fs``."""
    arch = MODEL_KINDS[kind]["arch"]
    if arch == "crnn":
        return nets.CRNNNet(n_features, n_joints, seq_len=seq_len)
    if arch == "vemg2pose":
        return nets.VEMG2PoseNet(n_features, n_joints, seq_len=seq_len, fs=fs)
    return nets.TRRNet(n_features, n_joints) if arch == "trr" else nets.MLPNet(n_features,
                                                                               n_joints)


def recording_shape(parts, fs, joint_names):
    """``(n_channels, joint names)`` of training parts, checked to agree with each other."""
    shapes = {(split_part(p)[0].shape[0], split_part(p)[1].shape[0]) for p in parts}
    if len(shapes) != 1:
        raise UserError("the training recordings differ in their EMG channel or joint counts "
                        f"({', '.join(f'{c} ch/{j} joints' for c, j in sorted(shapes))}): train "
                        "on recordings of one armband and one joint set")
    (n_ch, n_joints), = shapes
    if joint_names is None:
        joint_names = JOINT_NAMES if n_joints == len(JOINT_NAMES) else tuple(
            f"joint_{i:02d}" for i in range(n_joints))
    if len(joint_names) != n_joints:
        raise ValueError(f"{len(joint_names)} joint names for {n_joints} angles")
    if not (np.isfinite(fs) and fs > 0):
        raise UserError(f"sampling rate {fs!r} Hz: the recordings must say their rate")
    return n_ch, tuple(joint_names)


def train_model(kind, train_parts, cfg, val_parts=None, zscore="pooled", progress=None,
                recentre=True, augment=None, groups=None, fs=500.0, joint_names=None):
    """Fit features and a network.

    Parameters
    ----------
    kind : str
    train_parts : list of (emg, angles) or (emg, angles, bad)
        Training segments (each a contiguous piece of one recording); ``bad``, a boolean
        mask over the segment's samples, marks labels that are not valid (the sequences
        whose target is bad or NaN are left out).
    cfg : TrainConfig
    val_parts : list, optional
        Validation recordings, as ``train_parts``; default a contiguous random 10 % block of
        the training sequences.
    zscore : {"pooled", "per-subject"}
    recentre : bool
        Re-centre each training recording on its own state (module docstring).
    augment : {None, "rotate"}
        Add the +-1 electrode rotations of every training sequence (module docstring).
    groups : list, optional
        The recording each training part comes from (parts of one recording are re-centred
        together); default: every part is its own recording.
    fs : float
        Sampling rate of the parts (the feature windows are 0.3 s every 0.1 s at any rate).
    joint_names : sequence of str, optional
        Names of the angles (the recordings' ``joint_names``); default the EMG-FK joints for
        15 angles.

    Returns
    -------
    Trained

    Raises
    ------
    UserError
        Too few sequences with a valid label in the training parts (the message gives the
        lengths and how many were left out as bad), or none in the validation parts.
    TrainingInterrupted
        Ctrl-C after the first epoch; its ``trained`` holds the best weights so far.
    """
    if augment not in AUGMENTS:
        raise UserError(f"--augment {augment!r} is not known; choose rotate (or leave it out)")
    seed_everything(cfg.seed)
    n_ch, joint_names = recording_shape(list(train_parts) + list(val_parts or []), fs,
                                        joint_names)
    maker = FeatureMaker(kind, zscore, recentre, fs, n_ch)
    if augment == "rotate" and maker.info["features"] != "cmts":
        raise augment_refusal(kind)
    maker.fit([split_part(p)[0] for p in train_parts], groups)
    seqs = labelled_sequences(maker, train_parts, training=True)
    x_all, y_all = seqs.x, seqs.y
    spec = maker.spec
    if len(x_all) < MIN_SEQUENCES:
        seconds = sum(split_part(p)[0].shape[1] for p in train_parts) / spec.fs
        need = (spec.context + (MIN_SEQUENCES - 1) * spec.hop) / spec.fs
        bad = (f" ({seqs.n_left_out} more left out: their target sample lies in a BAD_* span "
               "or has a NaN angle)" if seqs.n_left_out else "")
        raise UserError(
            f"only {len(x_all)} training sequences with a valid label{bad} from "
            f"{seconds:.1f} s of recording in {len(train_parts)} part(s); training needs at "
            f"least {MIN_SEQUENCES} (at least {need:.1f} s of labelled recording; a sequence "
            f"spans {spec.context / spec.fs:g} s): use longer recordings"
            f"{' or fewer BAD_* spans' if seqs.n_left_out else ''}")
    if val_parts:
        val = labelled_sequences(maker, val_parts)
        if not len(val.x):
            raise UserError(
                f"the validation recording(s) have no sequence with a valid label "
                f"({val.n_left_out} left out: target in a BAD_* span or NaN): validate on "
                "another recording")
        x_tr, y_tr, x_val, y_val = x_all, y_all, val.x, val.y
    else:
        rng = np.random.default_rng(cfg.seed)
        tr, va = contiguous_validation(len(x_all), cfg.val_fraction, rng, maker.spec.seq_len)
        x_tr, y_tr, x_val, y_val = x_all[tr], y_all[tr], x_all[va], y_all[va]
    if augment == "rotate":
        # the rotated copies of the training sequences only (never of the validation block)
        keep = np.arange(len(x_all)) if val_parts else tr
        rotated = rotated_training_sequences(maker, train_parts, seqs)
        x_tr = np.concatenate([x_tr, *(r[keep] for r in rotated)])
        y_tr = np.concatenate([y_tr] * (1 + len(rotated)))
    y_mean = y_tr.mean(axis=0)
    y_std = np.where(y_tr.std(axis=0) < 1e-6, 1.0, y_tr.std(axis=0))
    net = build_net(kind, x_all.shape[-1], y_all.shape[1], seq_len=x_all.shape[1], fs=spec.fs)
    if MODEL_KINDS[kind]["arch"] == "mlp":
        last = x_tr[:, -1]
        net.inputs.mean.copy_(torch.from_numpy(last.mean(0)))
        net.inputs.std.copy_(torch.from_numpy(np.maximum(last.std(0), 1e-6)))
    batch, lr = training_settings(kind, cfg)

    def trained(history):
        history.update(n_train=len(x_tr), n_val=len(x_val), n_bad=seqs.n_left_out,
                       recentre=maker.recentre, augment=augment, batch=batch, initial_lr=lr)
        return Trained(kind, net, maker, y_mean.astype(np.float32), y_std.astype(np.float32),
                       history, x_val, y_val.astype(np.float32),
                       *physical_limits(np.floor(y_all.min(axis=0) - LIMIT_MARGIN_DEG),
                                        np.ceil(y_all.max(axis=0) + LIMIT_MARGIN_DEG),
                                        convention_of(joint_names)),
                       joint_names=joint_names)

    try:
        history = fit_network(net, x_tr, (y_tr - y_mean) / y_std, x_val,
                              (y_val - y_mean) / y_std, replace(cfg, lr=lr), batch, progress)
    except TrainingInterrupted as exc:
        exc.trained = trained(exc.history)
        raise
    return trained(history)


# --------------------------------------------------------------------------- runs on disk


def check_run_dir(out, overwrite=False):
    """Raise :class:`UserError` if ``out`` cannot take a run (call before training).

    ``out`` must not be a file; an existing run's files in it need ``overwrite``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; a run is a directory: choose another --out")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"--out {out}: {parent} is a file, not a directory")
            break
    clash = [n for n in RUN_FILES if (out / n).exists()]
    if clash and not overwrite:
        raise UserError(f"--out {out} already holds a run ({', '.join(clash)}); pass --force "
                        "to overwrite it or choose another --out")
    return out


def save_run(trained, out, subjects, cfg, extra=None, overwrite=True):
    """Write a training run: state_dict checkpoint, JSON pipeline state, validation block.

    ``training.interrupted`` in ``run.json`` says whether training was stopped by Ctrl-C
    (the weights are then the best of the finished epochs).
    """
    out = check_run_dir(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(trained.net.state_dict(), out / CHECKPOINT)
    maker = trained.maker
    run = {
        "kind": trained.kind,
        "arch": MODEL_KINDS[trained.kind]["arch"],
        "hparams": trained.net.hparams,
        "features": maker.spec.to_dict(),
        "fitted": maker.state.to_dict() if maker.state is not None else None,
        "zscore": maker.zscore,
        **({"raw_input": raw_input_dict(maker)} if maker.raw_scale is not None else {}),
        "y_mean": trained.y_mean.tolist(),
        "y_std": trained.y_std.tolist(),
        "joints": {"names": list(trained.joint_names), "units": "degrees",
                   "convention": convention_of(trained.joint_names),
                   "lower": trained.lower.tolist(), "upper": trained.upper.tolist()},
        "training": {
            "subjects": list(subjects),
            "config": asdict(cfg),
            "best_epoch": trained.history["best_epoch"],
            "epochs_run": trained.history["epochs_run"],
            "best_val_loss": trained.history["best_val_loss"],
            "n_train": trained.history["n_train"],
            "n_val": trained.history["n_val"],
            "n_bad_left_out": trained.history.get("n_bad", 0),
            "recentre": bool(trained.history.get("recentre", False)),
            "augment": trained.history.get("augment"),
            "n_parameters": nets.n_parameters(trained.net),
            "batch": trained.history.get("batch"),
            "initial_lr": trained.history.get("initial_lr"),
            "interrupted": bool(trained.history.get("interrupted", False)),
            **(extra or {}),
        },
        "history": {k: trained.history[k] for k in ("train_loss", "val_loss", "lr")},
    }
    (out / RUN_FILE).write_text(json.dumps(run, indent=1) + "\n")
    np.savez(out / VALIDATION, x=trained.x_val, y=trained.y_val_deg)
    return out


def raw_input_dict(maker):
    """What a raw-EMG run stores of its input (:mod:`edge.rawemg`): which signal, its fitted
    z-score and the envelope filter."""
    kind = maker.info["features"]
    return {"input": kind, "scale": maker.raw_scale.tolist(), "context": maker.spec.context,
            "envelope": ({"cutoff_hz": ENVELOPE_HZ, "order": ENVELOPE_ORDER}
                         if kind == "envelope" else None)}


def load_run(run_dir):
    """Rebuild the network of a run: ``(run dict, net in eval mode, (x_val, y_val))``."""
    run_dir = Path(run_dir)
    run = json.loads((run_dir / RUN_FILE).read_text())
    net = nets.build(run["arch"], run["hparams"])
    net.load_state_dict(torch.load(run_dir / CHECKPOINT, weights_only=True))
    net.eval()
    with np.load(run_dir / VALIDATION) as v:
        val = (v["x"], v["y"])
    return run, net, val
