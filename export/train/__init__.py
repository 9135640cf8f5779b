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

The parts (each imports its siblings directly; this package re-exports their names, so
``from export.train import train_model`` keeps working):

:mod:`export.train.config`
    :class:`TrainConfig`, the per-architecture defaults, the augmentations (no torch);
:mod:`export.train.sequences`
    :class:`FeatureMaker` (fitting the feature state) and the labelled sequences;
:mod:`export.train.loop`
    the training loop, :func:`fit_network`, and the validation block;
:mod:`export.train.model`
    :func:`train_model` and its result, :class:`Trained`;
:mod:`export.train.finetune`
    calibration: :func:`finetune` of an existing run on a person's recordings, the schedule
    :data:`CALIBRATION`, :func:`check_init`, :func:`load_trained`;
:mod:`export.train.runs`
    a run on disk: :func:`save_run`, :func:`load_run`, :func:`check_run_dir`, the resume
    state (:func:`save_resume`, :func:`load_resume`);
:mod:`export.train.data`
    the labelled minutes of the recordings trained on and their record for resuming (no
    torch).

Checkpoints and resuming (``trr-export train``): every epoch that improves the validation loss
writes the run (``training.status`` ``"in progress"``) and the loop's resume state
(``resume.pt``), atomically (:class:`RunWriter`: a checkpoint that cannot be written is a
warning, training goes on in memory; the last save that cannot be written is a
:class:`~edge.errors.UserError`); Ctrl-C and SIGTERM (:func:`sigterm_as_interrupt`) keep the
best weights, marked ``"interrupted"``, and a SIGTERM after the loop has ended waits until the
run is saved; ``train_model(..., resume=state)`` goes on after the state's
epoch exactly as if training had never stopped (:mod:`export.train.loop`).
"""

from export.kinds import COVARIANCE_KINDS, FEATURE_NAMES, MODEL_KINDS
from export.train.config import (
    ARCH_DEFAULTS,
    AUGMENTS,
    TrainConfig,
    augment_refusal,
    training_settings,
)
from export.train.data import MIN_LABELLED_MINUTES
from export.train.finetune import (
    CALIBRATION,
    LAYERS,
    Calibration,
    check_init,
    check_init_unchanged,
    finetune,
    init_info,
    init_record,
    load_trained,
    read_init,
)
from export.train.loop import (
    SigtermGuard,
    TrainingInterrupted,
    TrainingTerminated,
    check_resume_state,
    contiguous_validation,
    fit_network,
    hold_sigterm,
    seed_everything,
    sigterm_as_interrupt,
)
from export.train.model import (
    LIMIT_MARGIN_DEG,
    MIN_SEQUENCES,
    PREDICT_BATCH,
    Trained,
    build_net,
    recording_shape,
    train_model,
)
from export.train.runs import (
    CHECKPOINT,
    RESUME,
    RUN_FILE,
    RUN_FILES,
    STATUSES,
    VALIDATION,
    RunWriter,
    check_run_dir,
    clear_run,
    load_resume,
    load_run,
    people_of,
    population_of,
    raw_input_dict,
    run_bytes,
    save_resume,
    save_run,
)
from export.train.sequences import (
    ROTATION_SHIFTS,
    FeatureMaker,
    Sequences,
    labelled_sequences,
    rotated_training_sequences,
    split_part,
    valid_targets,
)

__all__ = [
    "ARCH_DEFAULTS", "AUGMENTS", "CALIBRATION", "CHECKPOINT", "COVARIANCE_KINDS",
    "FEATURE_NAMES", "LAYERS", "LIMIT_MARGIN_DEG", "MIN_LABELLED_MINUTES", "MIN_SEQUENCES",
    "MODEL_KINDS", "PREDICT_BATCH", "RESUME", "ROTATION_SHIFTS", "RUN_FILE", "RUN_FILES",
    "STATUSES", "VALIDATION", "Calibration", "FeatureMaker", "RunWriter", "Sequences",
    "SigtermGuard", "TrainConfig", "Trained", "TrainingInterrupted", "TrainingTerminated",
    "augment_refusal", "build_net", "check_init", "check_init_unchanged", "check_resume_state",
    "check_run_dir", "clear_run", "contiguous_validation", "finetune", "fit_network",
    "hold_sigterm", "init_info", "init_record", "labelled_sequences", "load_resume", "load_run",
    "load_trained", "people_of", "population_of", "raw_input_dict", "read_init", "recording_shape",
    "rotated_training_sequences", "run_bytes", "save_resume", "save_run", "seed_everything",
    "sigterm_as_interrupt", "split_part", "train_model", "training_settings", "valid_targets",
]
