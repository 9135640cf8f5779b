"""Training one model: :func:`train_model` and what it gives, :class:`Trained`.

:func:`train_model` checks the parts agree (channels, joints, rate), fits the feature state,
builds the labelled sequences, chooses the validation block (or takes validation
recordings), adds the rotated copies of the augmentation, standardises the angles, builds the
network of the kind (:mod:`export.nets`) and runs the loop (:mod:`export.train.loop`).  The
joint limits a bundle stores come from the training angles.  :class:`Trained` predicts the
angles of new recordings with the same features.
"""

from dataclasses import dataclass, replace

import numpy as np
import torch

from edge.errors import UserError
from edge.joints import convention_of, physical_limits
from edge.rawemg import INPUTS as RAW_INPUTS
from edge.rawemg import raw_windows
from edge.synthetic import JOINT_NAMES
from export import nets
from export.kinds import MODEL_KINDS
from export.train.config import AUGMENTS, augment_refusal, training_settings
from export.train.loop import (
    TrainingInterrupted,
    contiguous_validation,
    fit_network,
    seed_everything,
)
from export.train.sequences import (
    FeatureMaker,
    labelled_sequences,
    rotated_training_sequences,
    split_part,
)

PREDICT_BATCH = 2048  # sequences per forward pass at prediction
LIMIT_MARGIN_DEG = 5.0
MIN_SEQUENCES = 20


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
                recentre=True, augment=None, groups=None, fs=500.0, joint_names=None,
                on_checkpoint=None, resume=None, stretch=False):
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
        Re-centre each training recording on its own state (:mod:`export.train`).
    augment : {None, "rotate"}
        Add the +-1 electrode rotations of every training sequence (:mod:`export.train`).
    groups : list, optional
        The recording each training part comes from (parts of one recording are re-centred
        together); default: every part is its own recording.
    fs : float
        Sampling rate of the parts (the feature windows are 0.3 s every 0.1 s at any rate).
    joint_names : sequence of str, optional
        Names of the angles (the recordings' ``joint_names``); default the EMG-FK joints for
        15 angles.
    on_checkpoint : callable, optional
        ``on_checkpoint(trained, state)`` after every epoch that improved the validation loss:
        the :class:`Trained` so far (its net holds that epoch's weights, ``history["status"]``
        is ``"in progress"``) and the loop's resume state (:mod:`export.train.loop`).
    resume : dict, optional
        A resume state of an earlier training of the same kind on the same parts and
        configuration: training goes on after its epoch, as if never stopped.
    stretch : bool
        The study option of :class:`~export.train.sequences.FeatureMaker` (per-recording
        dispersion 1 after re-centring); no bundle or device path applies it.

    Returns
    -------
    Trained

    Raises
    ------
    UserError
        Too few sequences with a valid label in the training parts (the message gives the
        lengths and how many were left out as bad), or none in the validation parts.
    TrainingInterrupted
        Ctrl-C (or SIGTERM in :func:`~export.train.loop.sigterm_as_interrupt`) after the
        first epoch; its ``trained`` holds the best weights so far, its ``state`` the resume
        state of the last finished epoch.
    """
    if augment not in AUGMENTS:
        raise UserError(f"--augment {augment!r} is not known; choose rotate (or leave it out)")
    seed_everything(cfg.seed)
    n_ch, joint_names = recording_shape(list(train_parts) + list(val_parts or []), fs,
                                        joint_names)
    maker = FeatureMaker(kind, zscore, recentre, fs, n_ch, stretch=stretch)
    if augment == "rotate" and maker.info["features"] != "cmts":
        raise augment_refusal(kind)
    maker.fit([split_part(p)[0] for p in train_parts], groups)
    seqs = training_sequences(maker, train_parts)
    x_all, y_all = seqs.x, seqs.y
    spec = maker.spec
    if val_parts:
        val = labelled_sequences(maker, val_parts)
        if not len(val.x):
            raise UserError(
                f"the validation recording(s) have no sequence with a valid label "
                f"({val.n_left_out} left out: target in a BAD_* span or NaN): validate on "
                "another recording")
        x_tr, y_tr, x_val, y_val = x_all, y_all, val.x, val.y
    else:
        tr, va = validation_block(len(x_all), cfg, maker.spec)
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
    return fit_trained(kind, net, maker, (x_tr, y_tr, x_val, y_val), y_mean, y_std,
                       joint_limits(y_all, joint_names), joint_names, replace(cfg, lr=lr),
                       batch, progress, on_checkpoint, resume,
                       {"n_bad": seqs.n_left_out, "recentre": maker.recentre,
                        "augment": augment})


def training_sequences(maker, train_parts):
    """The labelled sequences of the training parts for a fitted ``maker``
    (:func:`labelled_sequences` with ``training=True``).

    Raises
    ------
    UserError
        Fewer than :data:`MIN_SEQUENCES` have a valid label.
    """
    seqs = labelled_sequences(maker, train_parts, training=True)
    spec = maker.spec
    if len(seqs.x) < MIN_SEQUENCES:
        seconds = sum(split_part(p)[0].shape[1] for p in train_parts) / spec.fs
        need = (spec.context + (MIN_SEQUENCES - 1) * spec.hop) / spec.fs
        bad = (f" ({seqs.n_left_out} more left out: their target sample lies in a BAD_* span "
               "or has a NaN angle)" if seqs.n_left_out else "")
        raise UserError(
            f"only {len(seqs.x)} training sequences with a valid label{bad} from "
            f"{seconds:.1f} s of recording in {len(train_parts)} part(s); training needs at "
            f"least {MIN_SEQUENCES} (at least {need:.1f} s of labelled recording; a sequence "
            f"spans {spec.context / spec.fs:g} s): use longer recordings"
            f"{' or fewer BAD_* spans' if seqs.n_left_out else ''}")
    return seqs


def validation_block(n, cfg, spec):
    """``(train_idx, val_idx)``: the contiguous validation block of ``n`` training sequences
    (:func:`contiguous_validation`, seeded by ``cfg.seed``, a margin of one sequence).

    Near :data:`MIN_SEQUENCES` a block drawn in the middle can leave, with its margins on both
    sides, no training sequence at all; then the block is the last sequences (one margin
    lost), and if even that leaves none the recording is too short: a :class:`UserError`."""
    tr, va = contiguous_validation(n, cfg.val_fraction, np.random.default_rng(cfg.seed),
                                   spec.seq_len)
    if len(tr) == 0:
        n_val = len(va)
        va = np.arange(n - n_val, n)
        tr = np.arange(max(n - n_val - spec.seq_len, 0))
    if len(tr) == 0:
        raise UserError(f"{n} sequences with a valid label are too few to keep a validation "
                        f"block and training sequences {spec.seq_len} sequences apart: use a "
                        "longer recording")
    return tr, va


def joint_limits(y, joint_names, lower=None, upper=None):
    """The joint limits a bundle stores: the range of the angles ``y`` (n, n_joints), widened
    by :data:`LIMIT_MARGIN_DEG`, joined with ``lower``/``upper`` when given (a calibrated
    model keeps its init's range), clamped into the convention's physical range."""
    lo = np.floor(y.min(axis=0) - LIMIT_MARGIN_DEG)
    hi = np.ceil(y.max(axis=0) + LIMIT_MARGIN_DEG)
    if lower is not None:
        lo, hi = np.minimum(lo, lower), np.maximum(hi, upper)
    return physical_limits(lo, hi, convention_of(joint_names))


def fit_trained(kind, net, maker, data, y_mean, y_std, limits, joint_names, cfg, batch,
                progress=None, on_checkpoint=None, resume=None, facts=None, keep_initial=False):
    """Run the loop on standardised angles and wrap the result as :class:`Trained`.

    ``data`` is ``(x_tr, y_tr, x_val, y_val)`` in degrees, ``limits`` ``(lower, upper)``,
    ``cfg`` the configuration with its final learning rate, ``facts`` what the history adds
    for the run (``n_bad``, ``recentre``, ``augment``, ...); ``keep_initial`` as
    :func:`fit_network`'s.  Checkpoints, resuming and :class:`TrainingInterrupted` (its
    ``trained`` set) as :func:`train_model`'s.
    """
    x_tr, y_tr, x_val, y_val = data

    def trained(history):
        history.update(n_train=len(x_tr), n_val=len(x_val), batch=batch, initial_lr=cfg.lr,
                       **(facts or {}))
        return Trained(kind, net, maker, y_mean.astype(np.float32), y_std.astype(np.float32),
                       history, x_val, y_val.astype(np.float32), *limits,
                       joint_names=joint_names)

    def improved(history, state):
        on_checkpoint(trained(history), state)

    try:
        history = fit_network(net, x_tr, (y_tr - y_mean) / y_std, x_val,
                              (y_val - y_mean) / y_std, cfg, batch, progress,
                              on_improved=improved if on_checkpoint else None, resume=resume,
                              keep_initial=keep_initial)
    except TrainingInterrupted as exc:
        exc.trained = trained(exc.history)
        raise
    return trained(history)
