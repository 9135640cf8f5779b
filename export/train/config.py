"""Training hyper-parameters: :class:`TrainConfig`, the per-architecture defaults and the
augmentations ``train_model`` knows.

This part needs no torch.  The recipe behind these numbers is described in
:mod:`export.train`.
"""

from dataclasses import dataclass

from edge.errors import UserError
from export.kinds import COVARIANCE_KINDS, FEATURE_NAMES, MODEL_KINDS

# per architecture: batch size when TrainConfig.batch is 0, learning rate when TrainConfig.lr is
# left at its default (the paper's settings for each model)
ARCH_DEFAULTS = {
    "trr": {"batch": 256},
    "mlp": {"batch": 512},
    "crnn": {"batch": 512},
    "vemg2pose": {"batch": 64, "lr": 1e-3},
}
AUGMENTS = (None, "rotate")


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
