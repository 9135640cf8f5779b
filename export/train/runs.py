"""A training run on disk: the state_dict checkpoint, ``run.json``, the validation block.

:func:`save_run` writes what a bundle is made from (:mod:`export.bundle_writer`) and what
``trr-export bundle`` and the tests read back with :func:`load_run`; :func:`check_run_dir`
refuses an output before any training (a file, or an existing run without ``overwrite``).

Contract
--------
Every file is written under a temporary name, fsync'd and renamed into place
(:func:`export.labels.stream.write_durable`), ``run.json`` last: a run killed at any moment
(SIGKILL, a power cut) leaves the files of its last complete write, loadable by
:func:`load_run`.  ``training.status`` in ``run.json`` is ``"in progress"`` (a checkpoint
written during training: the best weights of the epochs finished so far), ``"interrupted"``
(Ctrl-C or SIGTERM; ``training.interrupted`` is then true) or ``"finished"``.  A run that is
not finished also holds ``resume.pt`` (:func:`save_resume`): the training loop's state to go
on from (``trr-export train --resume RUN``); it is removed once training finishes.

:class:`RunWriter` writes one training's run: a checkpoint that cannot be written (a full
disk, any OSError) is one warning and training goes on in memory, trying again at the next
improving epoch; the last save that cannot be written is a :class:`~edge.errors.UserError`
naming the fix and the checkpoint ``--resume`` goes on from.
"""

import io
import json
import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edge.errors import UserError
from edge.joints import convention_of
from edge.rawemg import ENVELOPE_HZ, ENVELOPE_ORDER
from export import nets
from export.kinds import MODEL_KINDS
from export.labels.stream import disk_full_message, is_disk_full, write_durable
from export.synth import DONNED_SUFFIX

CHECKPOINT = "checkpoint.pt"
RUN_FILE = "run.json"
VALIDATION = "validation.npz"
RESUME = "resume.pt"
RUN_FILES = (CHECKPOINT, RUN_FILE, VALIDATION, RESUME)
STATUSES = ("in progress", "interrupted", "finished")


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


def people_of(subjects):
    """The people behind training recordings: each recording's name, a re-donned session
    (``*_donned``) counted with its first session, sorted."""
    return sorted({s[: -len(DONNED_SUFFIX)] if s.endswith(DONNED_SUFFIX) else s
                   for s in subjects})


def population_of(subjects):
    """``{"people": [...], "count": N}`` for recordings of two or more people (a population
    model, which the device adapts to its wearer), else None."""
    people = people_of(subjects)
    return {"people": people, "count": len(people)} if len(people) >= 2 else None


def save_run(trained, out, subjects, cfg, extra=None, overwrite=True, validation=True):
    """Write a training run: state_dict checkpoint, JSON pipeline state, validation block.

    ``training.status`` in ``run.json`` is ``trained.history["status"]`` (``"finished"``
    when the history does not say, ``"interrupted"`` for an interrupted one), and
    ``training.interrupted`` whether training was stopped by Ctrl-C or SIGTERM (the weights
    are then the best of the finished epochs).  Each file is written atomically (the module's
    Contract); ``validation=False`` leaves an already written ``validation.npz`` as it is (it
    does not change during a training).  A finished run's ``resume.pt`` is removed.
    Recordings of two or more people make ``training.population`` (:func:`population_of`),
    which the bundle carries: the device then knows it runs a population model.
    """
    out = check_run_dir(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    maker = trained.maker
    history = trained.history
    interrupted = bool(history.get("interrupted", False))
    status = history.get("status", "interrupted" if interrupted else "finished")
    if status not in STATUSES:
        raise ValueError(f"training status {status!r} is not one of {STATUSES}")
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
            **({"population": population_of(subjects)} if population_of(subjects) else {}),
            "config": asdict(cfg),
            "status": status,
            "best_epoch": history["best_epoch"],
            "epochs_run": history["epochs_run"],
            "best_val_loss": history["best_val_loss"],
            "n_train": history["n_train"],
            "n_val": history["n_val"],
            "n_bad_left_out": history.get("n_bad", 0),
            "recentre": bool(history.get("recentre", False)),
            "augment": history.get("augment"),
            "n_parameters": nets.n_parameters(trained.net),
            "batch": history.get("batch"),
            "initial_lr": history.get("initial_lr"),
            "interrupted": interrupted,
            **(extra or {}),
        },
        "history": {k: history[k] for k in ("train_loss", "val_loss", "lr")},
    }
    write_durable(out / CHECKPOINT, lambda f: torch.save(trained.net.state_dict(), f))
    if validation or not (out / VALIDATION).is_file():
        write_durable(out / VALIDATION,
                      lambda f: np.savez(f, x=trained.x_val, y=trained.y_val_deg))
    write_durable(out / RUN_FILE, lambda f: f.write((json.dumps(run, indent=1) + "\n").encode()))
    if status == "finished":
        (out / RESUME).unlink(missing_ok=True)
    return out


def save_resume(out, state):
    """Write the training loop's resume state (:mod:`export.train.loop`) to ``out/resume.pt``,
    atomically."""
    buf = io.BytesIO()  # serialised first: the temporary file is then written in one go
    torch.save(state, buf)
    Path(out).mkdir(parents=True, exist_ok=True)
    write_durable(Path(out) / RESUME, lambda f: f.write(buf.getbuffer()))


def load_resume(run_dir):
    """The resume state in ``run_dir/resume.pt``, or None when there is none."""
    path = Path(run_dir) / RESUME
    if not path.is_file():
        return None
    return torch.load(path, weights_only=True)


def clear_run(out):
    """Remove a run's files from ``out`` (``--force`` before a new training: no file of the
    old run is left beside the new one's first checkpoint)."""
    for name in RUN_FILES:
        (Path(out) / name).unlink(missing_ok=True)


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


def run_bytes(trained):
    """About what a checkpoint of ``trained`` takes on disk: the weights in ``checkpoint.pt``,
    four times them in ``resume.pt`` (current and best weights, Adam's two moments), the
    validation block and 64 kB for ``run.json``."""
    weights = sum(v.numel() * v.element_size() for v in trained.net.state_dict().values())
    return 5 * weights + trained.x_val.nbytes + trained.y_val_deg.nbytes + (1 << 16)


class RunWriter:
    """One training's run in ``out``: the checkpoint of every improving epoch, then the last
    save.

    :meth:`checkpoint` is ``train_model``'s ``on_checkpoint``: ``resume.pt``, then the run
    (``run.json`` last).  An OSError there (a full disk, a read-only filesystem, a directory
    where a file goes) is logged once, one line saying where, why and what to free, and
    training goes on in memory: each later improving epoch tries again (the first that
    succeeds says so) and :meth:`save` tries at the end.  Training is not stopped for it: the
    run on disk stays the last one written either way, and the space may be freed before the
    end.  :meth:`save` writes the finished run (or, with the loop's ``state``, the interrupted
    one); an OSError there is a :class:`UserError` naming the fix and the epoch that
    ``trr-export train --resume`` would go on from.

    ``resumable`` is the epoch of the resume state already in ``out`` (a resumed run), None
    for a new run.
    """

    def __init__(self, out, subjects, cfg, extra=None, resumable=None, progress=None):
        self.out, self.subjects, self.cfg, self.extra = Path(out), subjects, cfg, extra
        self.resumable = resumable  # the epoch of the resume.pt in out
        self.progress = progress
        self.failing = False  # the last checkpoint was not written
        self.warned = False
        self._validation = resumable is not None  # validation.npz is in out

    def _write(self, trained, state):
        if state is not None:
            save_resume(self.out, {**state, "kind": trained.kind})
            if self.resumable is not None:  # a run.json is in out: --resume takes this state
                self.resumable = state["epoch"]
        save_run(trained, self.out, self.subjects, self.cfg, extra=self.extra, overwrite=True,
                 validation=not self._validation)
        self._validation = True
        if state is not None:
            self.resumable = state["epoch"]

    def _problem(self, exc, trained, then):
        if is_disk_full(exc):
            return disk_full_message(self.out, run_bytes(trained), then)
        where = exc.filename or self.out
        return (f"cannot write {where} ({exc.strerror or exc}): make {self.out} writable "
                f"(move away what is in the way), then {then}")

    def _on_disk(self):
        return (f"{self.out} holds the checkpoint of epoch {self.resumable}"
                if self.resumable is not None else f"no complete checkpoint is in {self.out}")

    def checkpoint(self, trained, state):
        """Write an improving epoch's run and resume state; an OSError is a warning (once)."""
        try:
            self._write(trained, state)
        except OSError as exc:
            if not self.warned:
                self.warned = True
                logging.getLogger(__name__).warning(
                    "checkpoint of epoch %d not written: %s", state["epoch"], self._problem(
                        exc, trained, "the next improving epoch writes it (training goes on "
                        f"in memory; {self._on_disk()} until then)"))
            self.failing = True
            return
        if self.failing and self.progress is not None:
            self.progress(f"checkpoint of epoch {state['epoch']} written: {self.out} is up to "
                          "date again")
        self.failing = False

    def save(self, trained, state=None):
        """The last save: the finished run, or the interrupted one with the loop's ``state``.

        Raises
        ------
        UserError
            It could not be written (its weights are lost with the process).
        """
        try:
            self._write(trained, state)
        except OSError as exc:
            what = "finished" if state is None else "interrupted"
            then = (f"go on from the checkpoint of epoch {self.resumable} with: trr-export "
                    f"train --resume {self.out}" if self.resumable is not None else
                    f"train again with --out {self.out} --force (no complete checkpoint was "
                    "written)")
            raise UserError(f"the {what} run was not written: "
                            f"{self._problem(exc, trained, then)}") from exc
        return self.out
