"""Calibration: an existing model (a population run) fine-tuned on one person's recordings.

:func:`finetune` starts from ``init``, a :class:`~export.train.model.Trained` or a run
directory (:func:`load_trained`), and trains it further on the person's parts with the
calibration schedule :data:`CALIBRATION`.

Contract
--------
- The feature state is the person's own: a fresh :class:`FeatureMaker` of the init's kind
  and z-score, fitted on the person's parts and re-centred on them as
  :func:`~export.train.model.train_model` does with ``recentre=True`` (a re-centred model
  speaks in tangent vectors at each person's own mean, so the init's weights apply).
- The network is a deep copy of the init's with its weights; the angle standardisation
  (``y_mean``, ``y_std``) is the init's, so the outputs mean what they meant.
- Joint limits: the union of the init's and the person's (the margin of ``train_model``).
- Validation: a contiguous block of the person's sequences, as ``train_model``'s; the
  ``BAD_*`` masking is the same.  The init's weights are epoch 0 of the loop
  (:func:`~export.train.loop.fit_network` ``keep_initial``): a calibration that does not
  improve on them on the validation block returns them unchanged (``best_epoch`` 0).
- The loop, its checkpoints, Ctrl-C/SIGTERM and resuming are ``train_model``'s.
- :func:`check_init` refuses, before any training, an init of another shape than the
  person's recordings (channels, joints, rate) or of another kind or band set than asked,
  and the kinds that cannot be fine-tuned (TDF: the run does not store its feature scale;
  raw-EMG baselines: no covariance features to re-centre), each a one-line
  :class:`~edge.errors.UserError`.

The schedule (:data:`CALIBRATION`) was chosen by ``python -m benchmarks.calibration``
(population-mode synthetic people, docs/train.md "Calibrating a population model").
"""

import copy
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.features import FeatureState
from export.kinds import FEATURE_NAMES, MODEL_KINDS
from export.train.config import TrainConfig, training_settings
from export.train.loop import seed_everything
from export.train.model import (
    Trained,
    fit_trained,
    joint_limits,
    recording_shape,
    training_sequences,
    validation_block,
)
from export.train.runs import CHECKPOINT, RUN_FILE, load_run
from export.train.sequences import FeatureMaker, split_part

LAYERS = ("all", "head")
# the parameters a "head" calibration trains (the rest frozen): the layers after the GRUs
HEAD = {"trr": ("dense_mid.", "out."), "mlp": ("body.6.", "body.8.")}


@dataclass(frozen=True)
class Calibration:
    """A calibration schedule: learning rate, epochs, patience and which layers train
    (``"all"``, or ``"head"``: the layers after the recurrent ones, the rest frozen)."""

    lr: float = 3e-4
    epochs: int = 60
    patience: int = 10
    layers: str = "all"

    def __post_init__(self):
        if self.layers not in LAYERS:
            raise ValueError(f"layers must be one of {LAYERS}, got {self.layers!r}")

    def train_config(self, seed=0, epochs=None):
        """The :class:`TrainConfig` of this schedule (``epochs`` overrides its own)."""
        return TrainConfig(epochs=self.epochs if epochs is None else epochs, lr=self.lr,
                           patience=self.patience, lr_patience=max(1, self.patience // 2),
                           seed=seed)


#: The default schedule, chosen by ``python -m benchmarks.calibration --minutes 3
#: --pop-epochs 30 --targets 2 --scratch-epochs 100`` (benchmarks/results/calibration.json):
#: a population TRR on 5 population-mode synthetic people (3 min each); people 6 and 7 each
#: calibrated on the first 2 of 9 minutes, scored through the device path (bundle, 60 s of
#: adaptation) on minutes 7-9; the mean of the two:
#:
#: ===================================  ======  =====  ==========
#: row                                  AE deg  NMSE   epochs run
#: ===================================  ======  =====  ==========
#: population model, no calibration     10.54   0.377
#: all layers, lr 3e-4                   7.26   0.180  26, 60
#: all layers, lr 1e-3                   7.55   0.190  14, 33
#: all layers, lr 3e-3                   7.48   0.193  25, 21
#: head only, lr 3e-4                    8.16   0.234  22, 60
#: head only, lr 1e-3                    8.01   0.227  22, 60
#: head only, lr 3e-3                    7.93   0.225  21, 60
#: from scratch on the same 2 minutes    7.98   0.216  79, 76
#: mean pose of the 2 minutes           19.87   1.018
#: ===================================  ======  =====  ==========
#:
#: All layers at lr 3e-4 is the best row (best for person 6, within 0.02 deg of the best
#: for person 7); every all-layer calibration beats training from scratch on the same
#: session, head-only ones do not by NMSE (lr 3e-3 is 0.05 deg better by AE).  Person 7 at
#: lr 3e-4 used the 60 epochs (best epoch 53): 60 keeps a calibration near 30-50 s on one
#: core here.
CALIBRATION = Calibration(lr=3e-4, epochs=60, patience=10, layers="all")


def init_info(init):
    """What :func:`check_init` compares of an init (a :class:`Trained` or a run's
    ``run.json`` dict): ``{"kind", "n_channels", "joint_names", "fs", "bands", "recentre"}``."""
    if isinstance(init, Trained):
        spec = init.maker.spec
        return {"kind": init.kind, "n_channels": spec.n_channels,
                "joint_names": tuple(init.joint_names), "fs": spec.fs,
                "bands": MODEL_KINDS[init.kind]["bands"], "recentre": bool(init.maker.recentre)}
    return {"kind": init["kind"], "n_channels": int(init["features"]["n_channels"]),
            "joint_names": tuple(init["joints"]["names"]), "fs": float(init["features"]["fs"]),
            "bands": MODEL_KINDS.get(init["kind"], {}).get("bands"),
            "recentre": bool(init.get("training", {}).get("recentre", False))}


def check_init(info, kind=None, n_channels=None, joint_names=None, bands=None, fs=None,
               name="the init"):
    """Raise :class:`UserError` (one line, the difference and the fix) when the init
    described by ``info`` (:func:`init_info`) cannot be fine-tuned on recordings of
    ``n_channels`` channels, ``joint_names`` and rate ``fs``, or is not of ``kind`` /
    ``bands`` (the caller's wishes; None: anything).  ``name`` is how the message names the
    init (e.g. ``--init runs/pop``)."""
    scratch = "train from scratch without --init"
    got = info["kind"]
    if got not in MODEL_KINDS:
        raise UserError(f"{name} is of a model kind this version does not know ({got!r}): "
                        f"calibrate a run of one of {', '.join(MODEL_KINDS)}")
    features = MODEL_KINDS[got]["features"]
    if features != "cmts":
        why = ("its run does not store the time-domain feature scale"
               if features == "tdf" else "it has no covariance features to re-centre")
        raise UserError(f"{name} is a {got} model on {FEATURE_NAMES[features]}, which cannot "
                        f"be fine-tuned ({why}): calibrate a trr, trr-simplified or mlp-cmts "
                        f"run (or {scratch})")
    if not info.get("recentre", True):
        raise UserError(f"{name} was trained with --recentre off: a calibration re-centres on "
                        "the person, so its features would not be the ones the init learned "
                        "from; calibrate a re-centred run (the default of trr-export train)")
    if kind is not None and kind != got:
        raise UserError(f"{name} is a {got} model, not {kind}: leave out --model (the init's "
                        f"kind is used) or calibrate a {kind} run")
    if bands is not None and bands != info["bands"]:
        raise UserError(f"{name} uses the {info['bands']} bands, not {bands}: leave out "
                        f"--bands (the init's are used) or calibrate a run with {bands} bands")
    if n_channels is not None and n_channels != info["n_channels"]:
        raise UserError(f"{name} was trained on {info['n_channels']} EMG channels; these "
                        f"recordings have {n_channels}: calibrate a run of the same armband "
                        f"(or {scratch})")
    if joint_names is not None and tuple(joint_names) != info["joint_names"]:
        have, want = info["joint_names"], tuple(joint_names)
        what = (f"{len(have)} joints; these recordings have {len(want)}"
                if len(have) != len(want) else
                f"other joints ({next(a for a, b in zip(have, want, strict=True) if a != b)} "
                f"where these recordings have "
                f"{next(b for a, b in zip(have, want, strict=True) if a != b)})")
        raise UserError(f"{name} predicts {what}: calibrate a run of the same joint set "
                        f"(or {scratch})")
    if fs is not None and float(fs) != info["fs"]:
        raise UserError(f"{name} was trained at {info['fs']:g} Hz; these recordings are at "
                        f"{float(fs):g} Hz: calibrate a run of the same rate (or {scratch})")


def read_init(run_dir, name=None):
    """The ``run.json`` dict of the run in ``run_dir``; a missing directory or one that holds
    no run is a one-line :class:`UserError` (``name`` as in :func:`check_init`)."""
    run_dir = Path(run_dir)
    name = name or f"--init {run_dir}"
    if not run_dir.is_dir():
        raise UserError(f"{name}: no such directory; give the --out of a 'trr-export train' "
                        "run (e.g. a population run)")
    try:
        run = json.loads((run_dir / RUN_FILE).read_text())
        missing = [k for k in ("kind", "features", "joints", "hparams") if k not in run]
        if missing:
            raise KeyError(f"it has no {missing[0]!r}")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{name} is not a training run (no readable {RUN_FILE}: "
                        f"{getattr(exc, 'strerror', None) or exc}); give the --out of a "
                        "'trr-export train' run") from exc
    return run


def init_record(init_dir, run, layers=None):
    """What a calibrated run (and a session) records of its init: ``{"run": absolute path,
    "kind", "people": its recordings, "layers", "checkpoint_sha256"}`` (the fingerprint that
    a resumed calibration checks, :func:`check_init_unchanged`)."""
    init_dir = Path(init_dir)
    return {"run": str(init_dir.resolve()), "kind": run["kind"],
            "people": list(run.get("training", {}).get("subjects", [])),
            "layers": layers or CALIBRATION.layers,
            "checkpoint_sha256": _sha256(init_dir / CHECKPOINT)}


def check_init_unchanged(record, name):
    """Raise :class:`UserError` when the init a calibrated run ``name`` started from is no
    longer the run it recorded (:func:`init_record`): gone, or trained again."""
    init_dir = Path(record["run"])
    if not (init_dir / RUN_FILE).is_file():
        raise UserError(f"--resume {name}: it calibrates {init_dir}, which holds no run (any "
                        "more): put the init run back there, or calibrate again with --init "
                        f"RUN --out {name} --force")
    want = record.get("checkpoint_sha256")
    if want is not None and _sha256(init_dir / CHECKPOINT) != want:
        raise UserError(f"--resume {name}: its init {init_dir} was trained again since the "
                        "calibration began (its checkpoint changed); calibrate again with "
                        f"--init {init_dir} --out {name} --force")


def _sha256(path):
    if not Path(path).is_file():
        raise UserError(f"{Path(path).parent} holds no {Path(path).name} (its weights): give the "
                        "--out of a finished or checkpointed 'trr-export train' run")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_trained(run_dir):
    """A run on disk as a :class:`Trained` (its network, feature state, standardisation,
    limits and validation block), as far as prediction and fine-tuning need it.

    Raises
    ------
    UserError
        ``run_dir`` holds no run, or a TDF run (its feature scale is not stored).
    """
    run = read_init(run_dir, name=f"run {run_dir}")
    _, net, (x_val, y_val) = load_run(run_dir)
    kind, spec = run["kind"], run["features"]
    features = MODEL_KINDS[kind]["features"]
    if features == "tdf":
        raise UserError(f"run {run_dir} is a {kind} model: its run does not store the "
                        "time-domain feature scale, so it cannot be loaded to predict or "
                        "calibrate; train it again, or use a trr run")
    training = run.get("training", {})
    maker = FeatureMaker(kind, run.get("zscore", "pooled"), training.get("recentre", False),
                         float(spec["fs"]), int(spec["n_channels"]))
    if features == "cmts":
        maker.state = FeatureState.from_dict(run["fitted"])
    else:
        maker.raw_scale = np.asarray(run["raw_input"]["scale"], dtype=float)
    history = {**run.get("history", {}),
               **{k: training.get(k) for k in ("best_epoch", "epochs_run", "best_val_loss",
                                               "n_train", "n_val", "status")}}
    joints = run["joints"]
    return Trained(kind, net, maker, np.asarray(run["y_mean"], np.float32),
                   np.asarray(run["y_std"], np.float32), history, x_val,
                   np.asarray(y_val, np.float32), np.asarray(joints["lower"], float),
                   np.asarray(joints["upper"], float), joint_names=tuple(joints["names"]))


def trainable(net, arch, layers):
    """Freeze the parameters of ``net`` that ``layers`` does not train (``"head"``: all but
    :data:`HEAD`'s); returns the number of parameters that train."""
    if layers not in LAYERS:
        raise ValueError(f"layers must be one of {LAYERS}, got {layers!r}")
    if layers == "head" and arch not in HEAD:
        raise UserError(f"a {arch} network has no head to calibrate alone: calibrate all "
                        "layers")
    n = 0
    for name, p in net.named_parameters():
        p.requires_grad_(layers == "all" or name.startswith(HEAD[arch]))
        n += p.numel() if p.requires_grad else 0
    return n


def finetune(init, train_parts, cfg=None, groups=None, fs=500.0, joint_names=None,
             progress=None, on_checkpoint=None, resume=None, layers=None):
    """Fine-tune ``init`` on a person's training parts (the module's Contract).

    Parameters
    ----------
    init : Trained or path
        The starting model, or the directory of its run.
    train_parts : list of (emg, angles) or (emg, angles, bad)
        The person's training segments (as :func:`~export.train.model.train_model`'s).
    cfg : TrainConfig or Calibration, optional
        The schedule; default :data:`CALIBRATION` (a :class:`TrainConfig` trains every layer
        at its own ``lr``, unless ``layers`` says otherwise).
    groups, fs, joint_names, progress, on_checkpoint, resume
        As :func:`~export.train.model.train_model`'s.
    layers : {"all", "head"}, optional
        Which layers train; default the schedule's (``"all"`` for a TrainConfig).

    Returns
    -------
    Trained
        ``history`` also says ``layers``, ``n_trainable`` and ``initial_val_loss`` (the
        init's loss on the person's validation block).

    Raises
    ------
    UserError
        The init does not fit the recordings (:func:`check_init`), or too few labelled
        sequences (as ``train_model``).
    TrainingInterrupted
        As ``train_model``'s.
    """
    if cfg is None:
        cfg = CALIBRATION
    if isinstance(cfg, Calibration):
        layers = layers or cfg.layers
        cfg = cfg.train_config()
    layers = layers or "all"
    if not isinstance(init, Trained):
        name = f"--init {init}"
        check_init(info := init_info(read_init(init)), name=name)  # the kind, before loading
        init = load_trained(init)
    else:
        name = "the init model"
        info = init_info(init)
    seed_everything(cfg.seed)
    n_ch, joint_names = recording_shape(list(train_parts), fs, joint_names)
    check_init(info, n_channels=n_ch, joint_names=joint_names, fs=fs, name=name)
    kind = init.kind
    maker = FeatureMaker(kind, init.maker.zscore, True, fs, n_ch)
    maker.fit([split_part(p)[0] for p in train_parts], groups)
    seqs = training_sequences(maker, train_parts)
    tr, va = validation_block(len(seqs.x), cfg, maker.spec)
    data = (seqs.x[tr], seqs.y[tr], seqs.x[va], seqs.y[va])
    net = copy.deepcopy(init.net)
    n_trainable = trainable(net, MODEL_KINDS[kind]["arch"], layers)
    batch, _ = training_settings(kind, cfg)
    if progress:
        progress(f"calibrating a {kind} model ({layers} layers, {n_trainable} parameters "
                 f"train) on {len(tr)} sequences, lr {cfg.lr:g}, at most {cfg.epochs} epochs")
    try:
        return fit_trained(kind, net, maker, data, init.y_mean.astype(float),
                           init.y_std.astype(float),
                           joint_limits(seqs.y, joint_names, init.lower, init.upper),
                           joint_names, cfg, batch, progress, on_checkpoint, resume,
                           {"n_bad": seqs.n_left_out, "recentre": True, "augment": None,
                            "layers": layers, "n_trainable": n_trainable},
                           keep_initial=True)
    finally:
        for p in net.parameters():
            p.requires_grad_(True)  # a saved or further trained copy is an ordinary network

