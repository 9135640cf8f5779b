"""The training loop: seeding, the contiguous validation block, :func:`fit_network`.

Huber loss on standardised angles, Adam with gradient clipping, the learning rate reduced on
a validation plateau, early stopping that restores the best weights (the settings of a
:class:`~export.train.config.TrainConfig`).  Deterministic for a seed: the weights are seeded
by :func:`seed_everything`, the batch order by a generator seeded from the configuration.
Ctrl-C after the first finished epoch keeps the best weights (:class:`TrainingInterrupted`);
so does SIGTERM inside :func:`sigterm_as_interrupt` (the exception says which signal); a NaN
or infinite train loss is a :class:`~edge.errors.UserError`.  Once the loop has ended
(finished, or stopped with a state to keep) a SIGTERM is held, not raised
(:func:`hold_sigterm`): the caller saves the run whole, then sees it in the block's
:class:`SigtermGuard`, so a :class:`TrainingTerminated` always means that no epoch finished.

Contract
--------
Checkpoints: ``on_improved(history, state)`` is called after every epoch whose validation
loss improved, in the training thread, with ``net`` holding that epoch's (the best) weights;
what it writes is the caller's (``trr-export train`` writes the run, :mod:`export.train.runs`).
Resuming: ``state`` (and :attr:`TrainingInterrupted.state`, the state at the end of the last
finished epoch) is everything the loop needs to go on exactly where it stopped: the epoch,
the current and the best weights, the optimizer's and the scheduler's state, the best/stale
counters, the history, the batch-order generator's and torch's RNG state.  ``fit_network(...,
resume=state)`` on the same data and settings then gives the same weights, epoch for epoch,
as a run that was never stopped.
"""

import copy
import math
import signal
import threading
import time
from contextlib import contextmanager

import numpy as np
import torch

from edge.errors import UserError


def seed_everything(seed):
    """Seed torch (weights, dropout); data order uses generators seeded explicitly."""
    torch.manual_seed(seed)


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
    """Ctrl-C (or SIGTERM in :func:`sigterm_as_interrupt`) after at least one finished epoch.

    Attributes
    ----------
    history : dict
        As :func:`fit_network` returns it, with ``interrupted=True``; the network holds the
        best weights so far.
    state : dict
        The loop's state at the end of the last finished epoch, to resume from
        (:func:`fit_network`'s ``resume``).
    signal : {"SIGINT", "SIGTERM"}
        What stopped it (``trr-export train`` exits 130 for SIGINT, 143 for SIGTERM).
    trained : Trained or None
        Set by :func:`train_model`: the model as far as it got, ready for :func:`save_run`.
    """

    def __init__(self, history, state=None, signal="SIGINT"):
        super().__init__(f"training interrupted after {history['epochs_run']} epoch(s)")
        self.history = history
        self.state = state
        self.signal = signal
        self.trained = None


class TrainingTerminated(KeyboardInterrupt):
    """SIGTERM inside :func:`sigterm_as_interrupt`: handled as Ctrl-C, told apart for the exit
    code (143)."""


class SigtermGuard:
    """What :func:`sigterm_as_interrupt` yields: whether a SIGTERM came, and whether it was
    held back because training had ended (:func:`hold_sigterm`)."""

    def __init__(self):
        self.received = False  # a SIGTERM came inside the block
        self.held = False  # it came after hold(): not raised; the caller ends once it has saved
        self._holding = False

    def hold(self):
        """From now on a SIGTERM is recorded in :attr:`held`, not raised."""
        self._holding = True

    def _handle(self, signum, frame):
        if self.received:
            return  # a second SIGTERM: the first one's saving must not be cut short
        self.received = True
        if self._holding:
            self.held = True
            return
        raise TrainingTerminated("stopped by SIGTERM")


_GUARDS = []  # the open sigterm_as_interrupt blocks of the main thread, the innermost last


@contextmanager
def sigterm_as_interrupt():
    """Within the block, the first SIGTERM raises :class:`TrainingTerminated` in the main
    thread until :func:`hold_sigterm` (training's loop has ended: what is left is saving it);
    after that it is only recorded.  Later SIGTERMs are ignored, so that saving the run is
    not cut short.  Yields a :class:`SigtermGuard` (its ``held`` says that a SIGTERM waits
    for the caller: stop once the run is saved); the previous handler is restored on exit.
    Outside the main thread the block runs unchanged."""
    guard = SigtermGuard()
    if threading.current_thread() is not threading.main_thread():
        yield guard
        return
    old = signal.signal(signal.SIGTERM, guard._handle)
    _GUARDS.append(guard)
    try:
        yield guard
    finally:
        _GUARDS.remove(guard)
        signal.signal(signal.SIGTERM, old)


def hold_sigterm():
    """Training's loop has ended (finished, or stopped with a state to save): a SIGTERM in the
    innermost :func:`sigterm_as_interrupt` block is from now on recorded, not raised, so that
    it cannot cut the saving of the run short or be taken for one before the first epoch.
    Does nothing outside such a block or outside the main thread."""
    if _GUARDS and threading.current_thread() is threading.main_thread():
        _GUARDS[-1].hold()


def check_resume_state(net, state):
    """Raise :class:`UserError` when ``state`` (a resume state) holds weights of another
    network than ``net`` (another kind, or data of another shape)."""
    have = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state["net"].items()}
    if have != got:
        diff = sorted(set(have.items()) ^ set(got.items()))
        raise UserError(
            f"the run to resume holds the weights of another network ({len(got)} tensors, "
            f"{diff[0][0]} of shape {got.get(diff[0][0], 'none')} where this training builds "
            f"{have.get(diff[0][0], 'none')}): resume it on its own data and kind, or train "
            "a new run with --out")


def _snapshot(net, opt, sched, gen, epoch, best, best_epoch, best_state, stale, history):
    """The resume state at the end of ``epoch`` (copies: training goes on in place)."""
    current = {k: v.detach().clone() for k, v in net.state_dict().items()}
    return {
        "format": 1,
        "epoch": epoch,
        "net": current,
        "best_net": None if best_epoch == epoch else best_state,
        "optimizer": copy.deepcopy(opt.state_dict()),
        "scheduler": copy.deepcopy(sched.state_dict()),
        "best": best, "best_epoch": best_epoch, "stale": stale,
        "history": {k: list(v) for k, v in history.items()},
        "generator": gen.get_state(),
        "torch_rng": torch.get_rng_state(),
    }


def _val_loss(net, loss_fn, xv, yv):
    """The mean loss of ``net`` (put in eval mode) on the validation block."""
    net.eval()
    with torch.no_grad():
        return sum(loss_fn(net(xv[i : i + 2048]), yv[i : i + 2048]).item()
                   * len(xv[i : i + 2048]) for i in range(0, len(xv), 2048)) / len(xv)


def fit_network(net, x_tr, y_tr, x_val, y_val, cfg, batch, progress=None, on_improved=None,
                resume=None, keep_initial=False):
    """Train ``net`` in place with early stopping; the best weights are restored.

    Parameters
    ----------
    x_tr, x_val : ndarray, shape (n, seq_len, n_features)
    y_tr, y_val : ndarray, shape (n, n_joints)
        Standardised targets.
    on_improved : callable, optional
        ``on_improved(history, state)`` after each epoch that improved the validation loss
        (the module's Contract); ``history`` has ``status="in progress"``.
    resume : dict, optional
        A ``state`` of an earlier call on the same data and settings: go on after its epoch.
    keep_initial : bool
        The weights ``net`` starts with are epoch 0: their validation loss is the one to beat
        and they are the best weights until an epoch beats it (fine-tuning: never worse on
        the validation block than the model it started from; ``best_epoch`` 0 when no epoch
        did).  The history then also holds ``initial_val_loss``.

    Returns
    -------
    history : dict
        ``train_loss``, ``val_loss``, ``lr`` per epoch, ``best_epoch``, ``best_val_loss``,
        ``epochs_run``, ``interrupted`` and ``status`` (``"finished"``).

    Raises
    ------
    TrainingInterrupted
        On Ctrl-C (or SIGTERM, :func:`sigterm_as_interrupt`) after at least one finished
        epoch, with the best weights so far restored in ``net`` (a Ctrl-C during the first
        epoch is a plain KeyboardInterrupt, a SIGTERM a :class:`TrainingTerminated`).
    UserError
        An epoch's train loss is NaN or infinite (training diverged), or ``resume`` holds
        another network's weights.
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
    epoch, state = 0, None
    if keep_initial and resume is None:
        best = _val_loss(net, loss_fn, xv, yv)
        best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        history["initial_val_loss"] = [best]
        if progress:
            progress(f"epoch   0/{cfg.epochs}  val {best:.4f} (the initial weights)")
    if resume is not None:
        check_resume_state(net, resume)
        net.load_state_dict(resume["net"])
        opt.load_state_dict(resume["optimizer"])
        sched.load_state_dict(resume["scheduler"])
        gen.set_state(resume["generator"])
        torch.set_rng_state(resume["torch_rng"])
        epoch, best, best_epoch, stale = (resume["epoch"], resume["best"],
                                          resume["best_epoch"], resume["stale"])
        best_state = resume["best_net"] if resume["best_net"] is not None else {
            k: v.detach().clone() for k, v in resume["net"].items()}
        history = {k: list(v) for k, v in resume["history"].items()}
        state = resume
    try:
        while epoch < cfg.epochs and stale < cfg.patience:
            epoch += 1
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
            val_loss = _val_loss(net, loss_fn, xv, yv)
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
            state = _snapshot(net, opt, sched, gen, epoch, best, best_epoch, best_state, stale,
                              history)
            if progress:
                progress(f"epoch {epoch:3d}/{cfg.epochs}  train {train_loss:.4f}  "
                         f"val {val_loss:.4f}  lr {lr:.1e}  {time.perf_counter() - t0:.1f}s"
                         f"{'  *' if improved else ''}")
            if improved and on_improved is not None:
                on_improved({**{k: list(v) for k, v in history.items()}, "best_epoch": epoch,
                             "best_val_loss": best, "epochs_run": epoch, "interrupted": False,
                             "status": "in progress"}, state)
            if stale >= cfg.patience and progress:
                progress(f"early stop: no improvement for {cfg.patience} epochs")
        hold_sigterm()  # the loop has ended: a SIGTERM from here on must not cut the save
    except KeyboardInterrupt as exc:
        if state is None:
            raise  # not one finished epoch: nothing worth keeping
        hold_sigterm()  # the state below is saved by the caller: a SIGTERM must not cut it
        # the last finished epoch's state, whatever of the next one had been done
        best, best_epoch, history = state["best"], state["best_epoch"], {
            k: list(v) for k, v in state["history"].items()}
        best_state = state["best_net"] if state["best_net"] is not None else state["net"]
        net.load_state_dict(best_state)
        history.update(best_epoch=best_epoch, best_val_loss=best,
                       epochs_run=len(history["val_loss"]), interrupted=True,
                       status="interrupted")
        raise TrainingInterrupted(
            history, state,
            "SIGTERM" if isinstance(exc, TrainingTerminated) else "SIGINT") from None
    net.load_state_dict(best_state)
    history.update(best_epoch=best_epoch, best_val_loss=best, epochs_run=epoch,
                   interrupted=False, status="finished")
    return history
