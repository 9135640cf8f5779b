"""The evaluation protocols on recordings: what one task of :mod:`export.evaluate` computes.

:func:`intra_fold` (fold k of a recording's contiguous folds over its valid sequence ends,
trained on the rest with the test block's overlap left out), :func:`leave_one_subject_out`
(trained on the other subjects, one of them validating, per-subject z-score) and
:func:`cross_session` (trained on the first session, frozen into a bundle, run on the
re-donned session through the device path without and with adaptation).  Each returns the
valid test targets and the predictions of every model kind and of the mean predictor
(:data:`~export.backends.MEAN_MODEL`).  The rules (labels in ``BAD_*`` spans, seeds,
re-centring) are described in :mod:`export.evaluate`.
"""

import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from edge.bundle import load_bundle
from edge.errors import UserError
from edge.features import FeatureSpec
from export.backends import ADAPTED, MEAN_MODEL, TaskResult, load_recordings
from export.bundle_writer import write_bundle
from export.predict import predict_angles
from export.train import TrainConfig, save_run, train_model, valid_targets


def spec_at(fs, n_channels):
    """TRR's feature windows (0.3 s every 0.1 s) and sequence at a rate: the protocols'."""
    return FeatureSpec.design("paper", fs=fs, n_channels=n_channels)


def spec_of(rec):
    """The protocols' feature spec at the rate and channel count of ``rec``."""
    return spec_at(rec.fs, rec.emg.shape[0])


def _fold_parts(emg, ang, bad, t_test, context):
    """Training segments ``(emg, angles, bad)`` around a test block of sequence ends."""
    a = int(t_test[0]) - context + 1  # first sample the test block's sequences use
    b = int(t_test[-1]) + 1
    parts = []
    if a >= context:
        parts.append((emg[:, :a], ang[:, :a], bad[:a]))
    if emg.shape[1] - b >= context:
        parts.append((emg[:, b:], ang[:, b:], bad[b:]))
    return parts


def _sequence_ends(spec, n_times):
    """Target sample of every sequence of a recording of ``n_times`` samples."""
    return spec.context - 1 + spec.hop * np.arange(max((n_times - spec.context) // spec.hop
                                                       + 1, 0))


def valid_ends(spec, rec, bad):
    """The sequence ends of ``rec`` whose target is a valid label."""
    t = _sequence_ends(spec, rec.n_times)
    return t[valid_targets(rec.angles, t, bad)]


def _mean_targets(spec, parts):
    """The valid targets of training parts (what the mean predictor averages)."""
    ys = []
    for emg, ang, bad in parts:
        t = _sequence_ends(spec, emg.shape[1])
        ys.append(ang[:, t[valid_targets(ang, t, bad)]].T)
    return np.concatenate(ys)


def intra_blocks(rec, folds):
    """``(spec, bad mask, test blocks)`` of the intra protocol on ``rec``: the valid sequence
    ends split into ``folds`` contiguous blocks.

    Raises
    ------
    UserError
        Fewer than 2 folds, no valid label, or a recording too short for ``folds``.
    """
    spec = spec_of(rec)
    if folds < 2:
        raise UserError(f"--folds {folds}: the intra protocol needs at least 2 folds (each "
                        "fold's model trains on the others)")
    bad = rec.require_labels(what="evaluation")
    # the folds split the sequences that can be scored (target outside the BAD_* spans)
    t_all = valid_ends(spec, rec, bad)
    if len(t_all) < 2 * folds:
        need = (spec.context + (2 * folds - 1) * spec.hop) / spec.fs
        labelled = f" ({len(t_all)} sequences with a valid label)" if bad.any() else ""
        raise UserError(f"{rec.name} is {rec.n_times / rec.fs:.1f} s long{labelled}; {folds} "
                        f"folds need at least {need:.1f} s of labelled recording: use fewer "
                        "--folds or a longer recording")
    return spec, bad, np.array_split(t_all, folds)


def intra_fold(rec, kind, k, folds, cfg, recentre=True):
    """Test targets and predictions of intra fold ``k`` (0-based) for one model kind.

    ``kind`` :data:`MEAN_MODEL` is the training mean of each joint.  The model trains with
    seed ``cfg.seed + k``.

    Returns
    -------
    y, pred : ndarray, shape (n, n_joints)
    """
    spec, bad, blocks = intra_blocks(rec, folds)
    t_test = blocks[k]
    parts = _fold_parts(rec.emg, rec.angles, bad, t_test, spec.context)
    y = rec.angles[:, t_test].T
    if kind == MEAN_MODEL:
        return y, np.broadcast_to(_mean_targets(spec, parts).mean(axis=0), y.shape)
    # the parts around the test fold are one recording: re-centred together
    trained = train_model(kind, parts, replace(cfg, seed=cfg.seed + k), recentre=recentre,
                          groups=[rec.name] * len(parts), fs=rec.fs,
                          joint_names=rec.joint_names)
    ends, p = trained.predict(rec.emg)
    idx = np.searchsorted(ends, t_test)
    if not np.array_equal(ends[np.minimum(idx, len(ends) - 1)], t_test):
        raise RuntimeError(f"{rec.name} fold {k + 1}: the model's sequences miss test targets")
    return y, p[idx]


def intra_subject(rec, kinds, folds, cfg, recentre=True):
    """Concatenated test predictions of every fold for each model kind, in this process
    (what the intra tasks of one recording give together).

    Returns
    -------
    y : ndarray, shape (n, n_joints)
    preds : dict of kind -> ndarray, shape (n, n_joints)
        ``kinds`` and :data:`MEAN_MODEL`.
    """
    ys, preds = None, {}
    for kind in (*kinds, MEAN_MODEL):
        out = [intra_fold(rec, kind, k, folds, cfg, recentre) for k in range(folds)]
        ys = np.concatenate([y for y, _ in out])
        preds[kind] = np.concatenate([p for _, p in out])
    return ys, preds


def leave_one_subject_out(recs, i, kinds, cfg, recentre=True):
    """Predictions on subject ``i`` of models trained on the others (per-subject z-score).

    Returns
    -------
    y : ndarray, shape (n, n_joints)
    preds : dict of kind -> ndarray
        :data:`MEAN_MODEL` and ``kinds``.
    """
    rng = np.random.default_rng(cfg.seed + i)
    others = [j for j in range(len(recs)) if j != i]
    if len(others) < 2:
        raise UserError("loso needs at least 3 recordings (train, validation, test)")
    val = int(rng.choice(others))
    train = [j for j in others if j != val]
    rec = recs[i]
    spec = spec_of(rec)
    parts = [(r.emg, r.angles, r.require_labels(what="evaluation")) for r in recs]
    t = valid_ends(spec, rec, parts[i][2])
    if not len(t):
        raise UserError(f"{rec.name}: no sequence has a valid target (every one ends in a "
                        "BAD_* span or on a NaN angle), so it cannot be scored: leave it out "
                        "with --subjects")
    y = rec.angles[:, t].T
    train_y = _mean_targets(spec, [parts[j] for j in train])
    preds = {MEAN_MODEL: np.broadcast_to(train_y.mean(axis=0), y.shape)}
    for kind in kinds:
        trained = train_model(kind, [parts[j] for j in train], cfg, val_parts=[parts[val]],
                              zscore="per-subject", recentre=recentre, fs=rec.fs,
                              joint_names=rec.joint_names)
        ends, p = trained.predict(rec.emg)
        preds[kind] = p[np.searchsorted(ends, t)]
    return y, preds


def bundled(trained, name, cfg, work):
    """Freeze a trained model into a bundle under ``work``; the loaded bundle."""
    run = save_run(trained, Path(work) / f"{name}-run", [name], cfg)
    return load_bundle(write_bundle(run, Path(work) / f"{name}-bundle"))


def cross_session(rec, donned, kinds, cfg, adapt_s, recentre=True):
    """Scores of models trained on ``rec`` and run on its re-donned session ``donned``.

    Returns
    -------
    y : ndarray, shape (n, n_joints)
        The donned session's valid targets.
    preds : dict of str -> ndarray, shape (n, n_joints)
        ``KIND`` (no adaptation), ``KIND+adapt`` (adapting on ``adapt_s`` s) and ``mean``.
    """
    spec = spec_of(rec)
    bad = rec.require_labels(what="evaluation")
    t = valid_ends(spec, donned, donned.require_labels(what="evaluation"))
    if not len(t):
        raise UserError(f"{donned.name}: no sequence has a valid target, so it cannot be "
                        "scored: label it or leave out --adapt")
    y = donned.angles[:, t].T
    part = (rec.emg, rec.angles, bad)
    preds = {MEAN_MODEL: np.broadcast_to(_mean_targets(spec, [part]).mean(axis=0), y.shape)}
    with tempfile.TemporaryDirectory(prefix="trr-cross-") as work:
        for kind in kinds:
            trained = train_model(kind, [part], cfg, recentre=recentre, fs=rec.fs,
                                  joint_names=rec.joint_names)
            bundle = bundled(trained, f"{rec.name}-{kind}", cfg, work)
            for name, seconds in ((kind, 0.0), (kind + ADAPTED, adapt_s)):
                ends, p = predict_angles(bundle, donned, adapt_s=seconds)
                preds[name] = p[np.searchsorted(ends, t)]
    return y, preds


def run_task(task):
    """Run one task: read its recordings, train and predict with the protocol's functions
    (the work the backends are handed: :func:`export.backends.run_tasks`).

    Torch runs with one thread (restored after), so the numbers do not depend on where the
    task runs.

    Returns
    -------
    TaskResult
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same numbers in-process, in a pool and on a cluster
    t0 = time.perf_counter()
    try:
        recs = load_recordings(task.recordings)
        cfg = TrainConfig(**task.config)
        kinds = [] if task.kind == MEAN_MODEL else [task.kind]
        if task.protocol == "intra":
            y, pred = intra_fold(recs[0], task.kind, task.fold - 1, task.folds, cfg,
                                 recentre=task.recentre)
            preds = {task.kind: pred}
        elif task.protocol == "loso":
            y, preds = leave_one_subject_out(recs, task.test, kinds, cfg,
                                             recentre=task.recentre)
        elif task.protocol == "cross-session":
            y, preds = cross_session(recs[0], recs[1], kinds, cfg, task.adapt_s,
                                     recentre=task.recentre)
        else:
            raise ValueError(f"unknown protocol {task.protocol!r}")
    finally:
        torch.set_num_threads(threads)
    return TaskResult(np.ascontiguousarray(y),
                      {k: np.ascontiguousarray(preds[k]) for k in task.outputs},
                      time.perf_counter() - t0)
