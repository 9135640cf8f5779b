"""A training run on disk: the state_dict checkpoint, ``run.json``, the validation block.

:func:`save_run` writes what a bundle is made from (:mod:`export.bundle_writer`) and what
``trr-export bundle`` and the tests read back with :func:`load_run`; :func:`check_run_dir`
refuses an output before any training (a file, or an existing run without ``overwrite``).
"""

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edge.errors import UserError
from edge.joints import convention_of
from edge.rawemg import ENVELOPE_HZ, ENVELOPE_ORDER
from export import nets
from export.kinds import MODEL_KINDS

CHECKPOINT = "checkpoint.pt"
RUN_FILE = "run.json"
VALIDATION = "validation.npz"
RUN_FILES = (CHECKPOINT, RUN_FILE, VALIDATION)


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
