"""The training loop: seeding, the contiguous validation block, :func:`fit_network`.

Huber loss on standardised angles, Adam with gradient clipping, the learning rate reduced on
a validation plateau, early stopping that restores the best weights (the settings of a
:class:`~export.train.config.TrainConfig`).  Deterministic for a seed: the weights are seeded
by :func:`seed_everything`, the batch order by a generator seeded from the configuration.
Ctrl-C after the first finished epoch keeps the best weights (:class:`TrainingInterrupted`);
a NaN or infinite train loss is a :class:`~edge.errors.UserError`.
"""

import math
import time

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
