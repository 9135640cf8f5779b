"""The evaluation protocols on recordings: what one task of :mod:`export.evaluate` computes.

:func:`intra_fold` (fold k of a recording's contiguous folds over its valid sequence ends,
trained on the rest with the test block's overlap left out), :func:`leave_one_subject_out`
(trained on the other subjects, one of them validating, per-subject z-score) and
:func:`cross_session` (trained on the first session, frozen into a bundle, run on the
re-donned session through the device path without and with adaptation) and
:func:`new_person` (a population model of the other people, run on a person's later session
without and with adaptation, calibrated on their first minutes, against models of those
minutes alone and of their whole first session).  Each returns the
valid test targets and the predictions of every model kind and of the mean predictor
(:data:`~export.backends.MEAN_MODEL`).  The rules (labels in ``BAD_*`` spans, seeds,
re-centring) are described in :mod:`export.evaluate`.
"""

import contextlib
import itertools
import logging
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from edge.bundle import load_bundle
from edge.errors import UserError
from edge.features import FeatureSpec
from edge.recordings import Recording
from export.backends import (
    ADAPTED,
    CALIBRATED,
    MEAN_MODEL,
    NEW_PERSON,
    OWN,
    POPULATION,
    SCRATCH,
    TaskResult,
    load_recordings,
    minutes_text,
)
from export.bundle_writer import write_bundle
from export.predict import predict_angles
from export.train import (
    CALIBRATION,
    TrainConfig,
    finetune,
    people_of,
    save_run,
    train_model,
    valid_targets,
)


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
    train, val = left_out_people(recs, i, cfg.seed, "loso needs at least 3 recordings of "
                                 "other people (train, validation, test)")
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


def split_session(rec, bad=None):
    """A person's recording as their two sessions: ``(calibration, held-out, marked)``.

    The parts ``(emg, angles, bad)`` before and after its "model trained" annotation
    (:data:`~export.recordings.TRAINED_ANNOTATION`: EMG-FK's end of the first half, the
    synthetic files' middle); without one inside the recording, at its middle (``marked``
    False).  ``bad``: :meth:`~edge.recordings.Recording.bad_mask` of ``rec`` when known.
    """
    bad = rec.require_labels(what="evaluation") if bad is None else bad
    at = rec.annotation_sample()
    marked = at is not None and 0 < at < rec.n_times
    if not marked:
        at = rec.n_times // 2
    return ((rec.emg[:, :at], rec.angles[:, :at], bad[:at]),
            (rec.emg[:, at:], rec.angles[:, at:], bad[at:]), marked)


def first_minutes(part, minutes, fs):
    """The first ``minutes`` of a part ``(emg, angles, bad)``."""
    n = int(round(minutes * 60.0 * fs))
    return tuple(a[..., :n] for a in part)


def scored_targets(spec, part, fs, adapt_s):
    """The targets a new-person row is scored on: the held-out part's valid sequence ends at
    or after its first ``adapt_s`` seconds (the same for every row, adapted or not)."""
    emg, ang, bad = part
    t = _sequence_ends(spec, emg.shape[1])
    t = t[valid_targets(ang, t, bad)]
    return t[t >= int(round(adapt_s * fs))]


def _at_targets(ends, p, t):
    """The prediction the device holds at each target: its latest at or before it (the one
    made at the target itself whenever the device made it)."""
    idx = np.searchsorted(ends, t, side="right") - 1
    if not len(idx) or idx[0] < 0:
        raise RuntimeError("the device path made no prediction before the first scored target")
    return p[idx]


def population_model(recs, i, kind, cfg, recentre=True, splits=None):
    """The population model of left-out person ``i``: trained on the other people's
    calibration sessions (:func:`split_session`), per-subject z-score, re-centred per
    person with ``recentre``, one other person (drawn with ``cfg.seed + i``, as
    :func:`leave_one_subject_out`) validating.

    Returns
    -------
    trained : Trained
    train : list of int
        The people it trained on (the validating one left out).
    """
    splits = splits or [split_session(r) for r in recs]
    train, val = left_out_people(recs, i, cfg.seed)
    rec = recs[i]
    trained = train_model(kind, [splits[j][0] for j in train], cfg,
                          val_parts=[splits[val][0]], zscore="per-subject", recentre=recentre,
                          fs=rec.fs, joint_names=rec.joint_names)
    return trained, train


def left_out_people(recs, i, seed, what="the new-person rows need at least 3 recordings "
                    "of other people (population, validation, the new person)"):
    """``(training recordings, validating recording)`` when recording ``i``'s person is left
    out: every other person's recordings but one drawn (seed ``seed + i``) to validate.  A
    re-donned session (``*_donned``) is its first session's person: left out with it, never
    trained on in its place, and not trained on while its person validates.  Fewer than 2
    other people: :class:`UserError` ``what``."""
    def same(a, b):
        """One recording, or a session and its re-donned one (names alone do not make two
        recordings one person: the API may be handed several of one name)."""
        x, y = recs[a].name or "", recs[b].name or ""
        return a == b or (x != y and people_of([x]) == people_of([y]))

    rng = np.random.default_rng(seed + i)
    others = [j for j in range(len(recs)) if not same(i, j)]
    if not any(not same(j, k) for j in others for k in others):  # fewer than 2 people
        raise UserError(what)
    val = int(rng.choice(others))
    # the validating person's other sessions are not trained on either
    return [j for j in others if not same(j, val)], val


def calibrated_model(population, part, cfg, fs, joint_names, schedule=None):
    """The population model fine-tuned on a person's first minutes ``part``
    (:func:`export.train.finetune`) with the calibration schedule ``schedule`` (default
    :data:`~export.train.CALIBRATION`), at most ``cfg.epochs`` epochs, seed ``cfg.seed``."""
    schedule = schedule or CALIBRATION
    tc = schedule.train_config(seed=cfg.seed, epochs=min(schedule.epochs, cfg.epochs))
    return finetune(population, [part], tc, fs=fs, joint_names=joint_names,
                    layers=schedule.layers)


@contextlib.contextmanager
def _quiet_adaptation():
    """The device's two log lines per adaptation left out (a new-person task adapts once
    per row; its progress line gives what counts), the level restored after."""
    logger = logging.getLogger("edge.adapt")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


def new_person(recs, i, kinds, cfg, adapt_s, calibrate=(), recentre=True, schedule=None):
    """The new-person rows of person ``i``: every model scored on their held-out session.

    Person ``i``'s recording is split into a calibration and a held-out session
    (:func:`split_session`); every model is frozen into a bundle and run on the held-out
    session through the device path (:func:`export.predict.predict_angles`), scored on its
    valid targets after the first ``adapt_s`` seconds (:func:`scored_targets`).

    Returns
    -------
    y : ndarray, shape (n, n_joints)
    preds : dict of str -> ndarray, shape (n, n_joints)
        ``mean`` (the population's mean pose) and ``mean+own`` (of the person's calibration
        session), and per kind: ``KIND+population`` (no adaptation), ``KIND+population+adapt``
        (adapting on the first ``adapt_s`` s), for each M of ``calibrate`` (minutes)
        ``KIND+calibrated:M`` (:func:`calibrated_model` on the first M minutes of the
        calibration session) and ``KIND+scratch:M`` (trained on them alone), and ``KIND+own``
        (trained on the whole calibration session); all but ``KIND+population`` adapt.
    """
    splits = [split_session(r) for r in recs]
    rec = recs[i]
    calib, held, _ = splits[i]
    spec = spec_of(rec)
    t = scored_targets(spec, held, rec.fs, adapt_s)
    if not len(t):
        raise UserError(f"{rec.name}: its held-out session has no valid target after its "
                        f"first {adapt_s:g} s: use a longer recording or a shorter --adapt")
    y = held[1][:, t].T
    train, _ = left_out_people(recs, i, cfg.seed)
    preds = {MEAN_MODEL: np.broadcast_to(
                 _mean_targets(spec, [splits[j][0] for j in train]).mean(axis=0), y.shape),
             MEAN_MODEL + OWN: np.broadcast_to(_mean_targets(spec, [calib]).mean(axis=0),
                                               y.shape)}
    heldout = Recording(emg=held[0], angles=held[1], fs=rec.fs, joint_names=rec.joint_names,
                        name=f"{rec.name} (held-out session)")
    fit = {"fs": rec.fs, "joint_names": rec.joint_names}
    made = itertools.count()
    with tempfile.TemporaryDirectory(prefix="trr-new-person-") as work, _quiet_adaptation():

        def run(trained, name, seconds=(adapt_s,)):
            """The model's predictions at the targets, adapting on each of ``seconds``."""
            bundle = bundled(trained, f"{name}-{next(made)}", cfg, work)
            return [_at_targets(*predict_angles(bundle, heldout, adapt_s=s), t)
                    for s in seconds]

        for kind in kinds:
            population, _ = population_model(recs, i, kind, cfg, recentre, splits)
            preds[kind + POPULATION], preds[kind + POPULATION + ADAPTED] = run(
                population, kind + POPULATION, (0.0, adapt_s))
            for m in calibrate:
                part = first_minutes(calib, m, rec.fs)
                (preds[kind + CALIBRATED + minutes_text(m)],) = run(
                    calibrated_model(population, part, cfg, schedule=schedule, **fit),
                    kind + "+calibrated")
                (preds[kind + SCRATCH + minutes_text(m)],) = run(
                    train_model(kind, [part], cfg, recentre=recentre, **fit), kind + "+scratch")
            (preds[kind + OWN],) = run(train_model(kind, [calib], cfg, recentre=recentre,
                                                   **fit), kind + OWN)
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
        elif task.protocol == NEW_PERSON:
            y, preds = new_person(recs, task.test, kinds, cfg, task.adapt_s, task.calibrate,
                                  recentre=task.recentre)
        else:
            raise ValueError(f"unknown protocol {task.protocol!r}")
    finally:
        torch.set_num_threads(threads)
    return TaskResult(np.ascontiguousarray(y),
                      {k: np.ascontiguousarray(preds[k]) for k in task.outputs},
                      time.perf_counter() - t0)
