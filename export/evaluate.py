"""The paper's evaluation protocols on recordings: intra-subject folds and LOSO, run as tasks.

intra
    per recording, ``folds`` contiguous folds over its sequences without
    shuffling; each fold's model (and its feature state) is fitted on the rest
    of the recording, with the sequences that share signal with the test fold
    left out; fold k (0-based) trains with seed ``cfg.seed + k``; the test predictions of all
    folds are concatenated.
loso
    leave one subject out; one random other subject validates; EMG z-scored
    per subject (with re-centring, the default, each subject, the tested one included,
    also takes its tangent vectors at its own Riemannian mean: transductive, EMG only).

cross-session (``--adapt SECONDS``, with either protocol)
    for each recording that has a re-donned session next to it (``Subject_XX_donned.fif``,
    :mod:`export.synth`): a model trained on the whole first-day recording is frozen into a
    bundle and run on the donned session through the device path
    (:func:`export.predict.predict_angles`), once without adaptation and once adapting on
    its first SECONDS; the rows are ``KIND``, ``KIND+adapt`` and ``mean`` under protocol
    ``cross-session``.  Only models a bundle can hold (covariance features) are run.

Tasks and backends (:mod:`export.backends`): the evaluation is a list of tasks, one per
(recording, fold, model kind), the mean predictor a cheap task kind of its own; they run in
this process, in a local process pool or on Ray (``backend``), and every finished task is
stored in ``OUT/tasks/`` at once.  The same evaluation run again reuses the stored tasks
(after Ctrl-C or a killed run it resumes; after a finished one it only rewrites the report,
which needs ``overwrite``).  A failed task leaves its (model, subject) cell ``missing`` (never
an average over fewer folds), the others are reported, and :class:`EvaluationIncomplete` is
raised after the report is written.

emg2pose (``users=N``): the first N users of the data directory's emg2pose files, one
session each, composed into one recording per user, first halves then second halves
(:mod:`export.emg2pose`); ``BAD_join`` marks the first ``context`` samples after each join.

All recordings of one evaluation share one joint set and one rate (the loso ones also one
channel count), checked with every recording's labels and length before any training; the
per-joint columns are the recordings' ``joint_names``.

Re-centring (``--recentre on``, default; :mod:`export.train`): the two training parts
around an intra fold are one recording and are re-centred together, so intra results do
not change with it; ``--recentre off`` gives the pooled training of before.

Metrics per joint: NMSE (MSE over the variance of the test angles) and mean
absolute error in degrees; "overall" averages over joints.  A mean predictor
(the training mean of each joint) is always reported as the floor.

Labels in ``BAD_*`` spans (:meth:`edge.recordings.Recording.bad_mask`, with NaN angles) are
neither trained on nor scored: the folds split the sequences whose target sample is valid,
the models are trained with the recordings' masks (:func:`export.train.train_model`), and
the metrics are over valid targets only.  A recording without any valid label is a
:class:`UserError`.
"""

import csv
import logging
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from edge.errors import UserError
from edge.features import FeatureSpec
from export.backends import (
    ADAPTED,
    MEAN_MODEL,
    STORE_DIR,
    RecordingRef,
    Run,
    Task,
    TaskResult,
    TaskStore,
    load_recordings,
    make_backend,
    run_tasks,
)
from export.recordings import list_recordings
from export.synth import donned_path, split_donned
from export.train import MODEL_KINDS, TrainConfig, train_model, valid_targets

log = logging.getLogger(__name__)
PARTIAL = "partial_results.csv"
REPORT_FILES = ("results.csv", "report.md", "per_joint.png")
"""What a finished evaluation writes; ``partial_results.csv`` and ``tasks/`` (the state of
an unfinished one) do not block a rerun, which resumes."""
CROSS = "cross-session"
MISSING = "missing"


class EvaluationIncomplete(UserError):
    """Some tasks failed; the report was written with their cells ``missing``.

    Attributes
    ----------
    summary : dict
        As :func:`evaluate` returns it.
    failed : list of (Task, TaskFailure)
    """

    def __init__(self, message, summary, failed):
        super().__init__(message)
        self.summary, self.failed = summary, failed


def metrics(pred, y):
    """Per-joint NMSE and MAE (degrees) of predictions ``(n, n_joints)``."""
    mse = ((pred - y) ** 2).mean(axis=0)
    var = y.var(axis=0)
    nmse = mse / np.where(var < 1e-12, 1e-12, var)
    return {"nmse": nmse, "mae": np.abs(pred - y).mean(axis=0)}


def _spec_at(fs, n_channels):
    """TRR's feature windows (0.3 s every 0.1 s) and sequence at a rate: the protocols'."""
    return FeatureSpec.design("paper", fs=fs, n_channels=n_channels)


def _spec(rec):
    return _spec_at(rec.fs, rec.emg.shape[0])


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


def _valid_ends(spec, rec, bad):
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
    spec = _spec(rec)
    if folds < 2:
        raise UserError(f"--folds {folds}: the intra protocol needs at least 2 folds (each "
                        "fold's model trains on the others)")
    bad = rec.require_labels(what="evaluation")
    # the folds split the sequences that can be scored (target outside the BAD_* spans)
    t_all = _valid_ends(spec, rec, bad)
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
    spec = _spec(rec)
    parts = [(r.emg, r.angles, r.require_labels(what="evaluation")) for r in recs]
    t = _valid_ends(spec, rec, parts[i][2])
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


def _bundled(trained, name, cfg, work):
    """Freeze a trained model into a bundle under ``work``; the loaded bundle."""
    from edge.bundle import load_bundle
    from export.bundle_writer import write_bundle
    from export.train import save_run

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
    from export.predict import predict_angles

    spec = _spec(rec)
    bad = rec.require_labels(what="evaluation")
    t = _valid_ends(spec, donned, donned.require_labels(what="evaluation"))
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
            bundle = _bundled(trained, f"{rec.name}-{kind}", cfg, work)
            for name, seconds in ((kind, 0.0), (kind + ADAPTED, adapt_s)):
                ends, p = predict_angles(bundle, donned, adapt_s=seconds)
                preds[name] = p[np.searchsorted(ends, t)]
    return y, preds


def check_report_dir(out_dir, overwrite=False):
    """Raise :class:`UserError` unless ``out_dir`` can take a report (call before the work).

    The files of a finished report need ``overwrite``; the task store and
    ``partial_results.csv`` of an unfinished evaluation do not (the same evaluation resumes).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file; a report is a directory: choose another "
                        "--out")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"--out {out_dir}: {parent} is a file, not a directory")
            break
    clash = [n for n in REPORT_FILES if (out_dir / n).exists()]
    if clash and not overwrite:
        raise UserError(f"--out {out_dir} already holds {', '.join(clash)}; pass --force to "
                        "overwrite (the finished tasks in its tasks/ are reused) or choose "
                        "another --out")
    return out_dir


# --------------------------------------------------------------------------- the recordings


def _emg2pose_refs(files, users):
    """One composed recording per selected emg2pose user (:mod:`export.emg2pose`)."""
    from export.emg2pose import COMPOSE_RULE, index_files, select_sessions

    index = index_files(files)
    if not index:
        raise UserError("--users selects emg2pose users, but the data directory holds EMG-FK "
                        ".fif recordings only: name those with --subjects")
    if len(index) < len(files):
        log.info("--users: %d file(s) that are not emg2pose recordings left out",
                 len(files) - len(index))
    by_path = {f.path: f for f in index}
    refs = []
    for user, session, paths in select_sessions(index, users):
        first = by_path[paths[0]]
        context = _spec_at(first.fs, first.n_channels).context
        refs.append(RecordingRef.of(user, paths, COMPOSE_RULE, context))
        log.info("--users: %s, session %s: %d file(s)", user, session, len(paths))
    return refs


def _refs(data_dir, subjects, users):
    """The recordings to evaluate, as task references."""
    if users is not None:
        if subjects:
            raise UserError("--users and --subjects both choose recordings: give one (--users "
                            "for an emg2pose directory, --subjects for named files)")
        if users < 1:
            raise UserError(f"--users {users}: give at least 1")
        return _emg2pose_refs(list_recordings(data_dir), users)
    files = split_donned(list_recordings(data_dir, subjects), subjects)
    return [RecordingRef.of(f.stem, [f]) for f in files]


def _describe(refs, folds=None):
    """Read every recording once, before any training, and check what the protocols need
    (labels; with ``folds`` the intra folds' length).  Returns a light description of each:
    the tasks read the recordings again themselves, so a large evaluation does not stay in
    memory here."""
    out = []
    for ref in refs:
        rec = ref.load()
        bad = rec.require_labels(what="evaluation")
        if folds is not None:
            intra_blocks(rec, folds)
        out.append({"name": rec.name, "fs": rec.fs, "channels": rec.emg.shape[0],
                    "joints": tuple(rec.joint_names),
                    "valid": len(_valid_ends(_spec(rec), rec, bad))})
    return out


def _check_shared(descs, protocol):
    """One joint set and rate over all recordings (loso: one channel count too)."""
    keys = ["joints", "fs"] + (["channels"] if protocol == "loso" else [])
    for key in keys:
        values = {d[key] for d in descs}
        if len(values) > 1:
            listed = ", ".join(f"{d['name']}: {_show(key, d[key])}" for d in descs)
            raise UserError(f"the recordings differ in their {_WHAT[key]} ({listed}); one "
                            "evaluation needs recordings of one set-up: choose them with "
                            "--subjects (or evaluate each set in its own --out)")


_WHAT = {"joints": "joints", "fs": "sampling rate", "channels": "EMG channel count"}


def _show(key, value):
    if key == "joints":
        return f"{len(value)} joints {value[0]}..."
    return f"{value:g} Hz" if key == "fs" else f"{value} ch"


def _cross_pairs(refs, kinds, adapt_s):
    """``([(first ref, donned ref)], kinds a bundle can hold)`` for ``--adapt``; checked
    before any training."""
    if adapt_s is None:
        return [], []
    if not adapt_s > 0:
        raise UserError(f"--adapt {adapt_s:g}: the cross-session column adapts on a positive "
                        "number of seconds (e.g. --adapt 60)")
    cross_kinds = [k for k in kinds if MODEL_KINDS[k]["features"] == "cmts"]
    if not cross_kinds:
        raise UserError("--adapt: none of --models can be frozen into a bundle (time-domain "
                        "features); add trr, trr-simplified or mlp-cmts")
    pairs = []
    for ref in refs:
        d = donned_path(ref.files[0]) if len(ref.files) == 1 else None
        if d is not None and d.is_file():
            pairs.append((ref, RecordingRef.of(d.stem, [d])))
        else:
            log.warning("%s has no re-donned session%s: no cross-session row for it",
                        ref.name, f" {d.name}" if d is not None else "")
    if not pairs:
        raise UserError("--adapt needs re-donned sessions next to the recordings "
                        "(Subject_XX_donned.fif): make them with 'trr-export synth --donned' "
                        "or leave out --adapt")
    return pairs, cross_kinds


# --------------------------------------------------------------------------- tasks


def build_tasks(protocol, refs, kinds, folds, cfg, recentre, pairs=(), cross_kinds=(),
                adapt_s=None):
    """The tasks of an evaluation in report order (module docstring of
    :mod:`export.backends.tasks`)."""
    config = asdict(cfg)
    every = [*kinds, MEAN_MODEL]

    def task(protocol, kind, recordings, test=0, fold=0, n=0, adapt=None):
        return Task(protocol, kind, tuple(recordings), test, fold, n, config,
                    bool(recentre), adapt)

    tasks = []
    if protocol == "intra":
        tasks += [task("intra", kind, [ref], fold=k, n=folds)
                  for ref in refs for k in range(1, folds + 1) for kind in every]
    else:
        tasks += [task("loso", kind, refs, test=i) for i in range(len(refs)) for kind in every]
    tasks += [task(CROSS, kind, pair, test=1, adapt=float(adapt_s))
              for pair in pairs for kind in [*cross_kinds, MEAN_MODEL]]
    return tasks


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


def _rows(tasks, run, protocol):
    """``(name, subject, metrics or (failed, total))`` per model and subject, in task order.

    A (model, subject) with any failed task has no metrics: never an average over fewer
    folds.
    """
    groups = {}
    for t in tasks:
        if t.protocol == protocol:
            groups.setdefault((t.subject, t.kind), []).append(t)
    rows = []
    for (subject, _), group in groups.items():
        results = [run.results.get(t.key) for t in group]
        failed = sum(r is None for r in results)
        for name in group[0].outputs:
            if failed:
                rows.append((name, subject, (failed, len(group))))
            else:
                y = np.concatenate([r.y for r in results])
                p = np.concatenate([r.preds[name] for r in results])
                rows.append((name, subject, metrics(p, y)))
    return rows


def _order(rows):
    order = []
    for name, _, _ in rows:
        if name not in order:
            order.append(name)
    return [n for n in order if n != MEAN_MODEL] + [MEAN_MODEL]


# --------------------------------------------------------------------------- evaluate


def evaluate(data_dir, protocol, kinds, out_dir, folds=10, subjects=None, cfg=None,
             progress=None, overwrite=False, recentre=True, adapt_s=None, users=None,
             backend="local", workers=None, address=None):
    """Run a protocol and write ``results.csv``, ``report.md`` and ``per_joint.png``.

    ``adapt_s`` (seconds, > 0) adds the cross-session rows (module docstring); the summary
    then also holds ``"cross-session KIND"`` and ``"cross-session KIND+adapt"``.  ``users``
    evaluates the first N emg2pose users (module docstring).  ``backend`` ``"local"``
    (``workers`` processes; 1: this process) or ``"ray"`` (``address``: a running cluster;
    none: a local instance of ``workers`` CPUs).

    The output directory is checked before any training (existing report files need
    ``overwrite``).  Finished tasks are stored in ``out_dir/tasks`` as they finish and
    reused by the same evaluation run again.  On Ctrl-C the per-fold metrics of the finished
    tasks are written to ``partial_results.csv`` and a KeyboardInterrupt saying so is raised.

    Returns
    -------
    summary : dict
        ``summary[kind] = {"nmse": (mean, std), "mae": (mean, std), "subjects": (covered,
        total)}`` over the subjects with all their tasks done.

    Raises
    ------
    EvaluationIncomplete
        After writing the report, when tasks failed.
    """
    out_dir = check_report_dir(out_dir, overwrite)
    cfg = cfg or TrainConfig()
    unknown = [k for k in kinds if k not in MODEL_KINDS]
    if unknown or not kinds:
        raise UserError(f"--models: unknown model(s) {', '.join(unknown) or '(none given)'}; "
                        f"choose from {', '.join(MODEL_KINDS)}")
    if protocol not in ("intra", "loso"):
        raise UserError(f"--protocol must be intra or loso, got {protocol!r}")
    if protocol == "intra" and folds < 2:
        raise UserError(f"--folds {folds}: the intra protocol needs at least 2 folds")
    runner = make_backend(backend, workers, address)  # flags and Ray checked before the data
    refs = _refs(data_dir, subjects, users)
    if protocol == "loso" and len(refs) < 3:
        raise UserError(f"loso needs at least 3 recordings (train, validation, test); "
                        f"{data_dir} gives {len(refs)}")
    pairs, cross_kinds = _cross_pairs(refs, kinds, adapt_s)
    descs = _describe(refs, folds if protocol == "intra" else None)
    donned = _describe([d for _, d in pairs])
    _check_shared(descs + donned, protocol)
    for d in descs + donned:
        if not d["valid"]:
            raise UserError(f"{d['name']}: no sequence has a valid target (every one ends in "
                            "a BAD_* span or on a NaN angle), so it cannot be scored: leave "
                            "it out with --subjects")
    tasks = build_tasks(protocol, refs, kinds, folds, cfg, recentre, pairs, cross_kinds,
                        adapt_s)
    store = TaskStore(out_dir / STORE_DIR)
    run = Run()
    try:
        run_tasks(run_task, tasks, store, runner, progress, run)
    except KeyboardInterrupt:
        path = out_dir / PARTIAL
        _write_partial(path, tasks, run, descs[0]["joints"])
        raise KeyboardInterrupt(
            f"{len(run.results)} of {len(tasks)} task(s) finished and stored in "
            f"{store.root} (their per-fold metrics in {path}); run the same command again to "
            "resume") from None
    (out_dir / PARTIAL).unlink(missing_ok=True)
    joints = descs[0]["joints"]
    rows = _rows(tasks, run, protocol)
    order = _order(rows)
    summary = _summarise(rows, order)
    _write_csv(out_dir / "results.csv", rows, protocol, joints)
    _write_markdown(out_dir / "report.md", summary, rows, order, protocol, folds, descs, cfg,
                    joints)
    _plot(out_dir / "per_joint.png", rows, order, protocol, joints)
    if pairs:
        cross_rows = _rows(tasks, run, CROSS)
        cross_order = _order(cross_rows)
        cross = _summarise(cross_rows, cross_order)
        _write_csv(out_dir / "results.csv", cross_rows, CROSS, joints, append=True)
        _write_cross_markdown(out_dir / "report.md", cross, cross_rows, cross_order, adapt_s)
        summary.update({f"{CROSS} {k}": v for k, v in cross.items()})
    failed = [(t, run.failures[t.key]) for t in tasks if t.key in run.failures]
    if failed:
        names = "; ".join(t.label for t, _ in failed[:6]) + (" ..." if len(failed) > 6 else "")
        raise EvaluationIncomplete(
            f"{len(failed)} of {len(tasks)} task(s) failed ({names}; keys and errors above "
            f"and in {store.root}/*.failed.json); their cells are marked missing in "
            f"{out_dir / 'report.md'}: fix the cause and run the same command again with "
            "--force (the finished tasks are reused, only the failed ones run)",
            summary, failed)
    return summary


# --------------------------------------------------------------------------- the report


def _summarise(rows, order):
    summary = {}
    for kind in order:
        ours = [r[2] for r in rows if r[0] == kind]
        m = [x for x in ours if isinstance(x, dict)]
        nmse = np.array([x["nmse"].mean() for x in m])
        mae = np.array([x["mae"].mean() for x in m])
        summary[kind] = {
            "nmse": (float(nmse.mean()), float(nmse.std())) if m else (np.nan, np.nan),
            "mae": (float(mae.mean()), float(mae.std())) if m else (np.nan, np.nan),
            "mae_joints": np.mean([x["mae"] for x in m], axis=0) if m else None,
            "nmse_joints": np.mean([x["nmse"] for x in m], axis=0) if m else None,
            "subjects": (len(m), len(ours)),
        }
    return summary


def _summary_cells(s):
    covered, total = s["subjects"]
    if not covered:
        return f"{MISSING} | {MISSING} | 0 of {total}"
    return (f"{s['mae'][0]:.2f} ± {s['mae'][1]:.2f} | {s['nmse'][0]:.3f} ± "
            f"{s['nmse'][1]:.3f} | {covered} of {total}")


def _subject_cells(m, unit):
    if isinstance(m, dict):
        return f"{m['mae'].mean():.2f} | {m['nmse'].mean():.3f}"
    failed, total = m
    return f"{MISSING} ({failed} of {total} {unit}{'s' if total > 1 else ''} failed) | {MISSING}"


def _write_partial(path, tasks, run, joints):
    """Per-task metrics of the finished tasks of an interrupted evaluation."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["protocol", "model", "subject", "fold", "metric", "overall", *joints])
        for t in tasks:
            result = run.results.get(t.key)
            if result is None:
                continue
            fold = t.fold if t.protocol == "intra" else t.test + 1 if t.protocol == "loso" \
                else ""
            for name in t.outputs:
                m = metrics(result.preds[name], result.y)
                for metric in ("nmse", "mae"):
                    w.writerow([t.protocol, name, t.subject, fold, metric,
                                f"{m[metric].mean():.5f}", *(f"{v:.5f}" for v in m[metric])])


def _write_csv(path, rows, protocol, joints, append=False):
    with open(path, "a" if append else "w", newline="") as f:
        w = csv.writer(f)
        if not append:
            w.writerow(["protocol", "model", "subject", "metric", "overall", *joints])
        for kind, subject, m in rows:
            for name in ("nmse", "mae"):
                if isinstance(m, dict):
                    cells = [f"{m[name].mean():.5f}", *(f"{v:.5f}" for v in m[name])]
                else:
                    cells = [MISSING] * (1 + len(joints))
                w.writerow([protocol, kind, subject, name, *cells])


def _write_markdown(path, summary, rows, order, protocol, folds, descs, cfg, joints):
    proto = f"intra-subject, {folds} contiguous folds" if protocol == "intra" else \
        "leave-one-subject-out, per-subject z-score"
    unit = "fold" if protocol == "intra" else "task"
    lines = [
        f"# Evaluation: {proto}",
        "",
        f"{len(descs)} recording(s): {', '.join(d['name'] for d in descs)}; at most "
        f"{cfg.epochs} epochs, seed {cfg.seed}. Mean ± std over the subjects whose every "
        "fold finished (the subjects column).",
        "",
        "| model | MAE (deg) | NMSE | subjects |",
        "|---|---|---|---|",
    ]
    lines += [f"| {kind} | {_summary_cells(summary[kind])} |" for kind in order]
    lines += ["", "## Per joint, MAE (deg)", "",
              "| joint | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
    for j, name in enumerate(joints):
        cells = [f"{summary[k]['mae_joints'][j]:.2f}" if summary[k]["mae_joints"] is not None
                 else MISSING for k in order]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Per subject", "", "| subject | model | MAE (deg) | NMSE |",
              "|---|---|---|---|"]
    lines += [f"| {subject} | {kind} | {_subject_cells(m, unit)} |" for kind, subject, m in rows]
    path.write_text("\n".join(lines) + "\n")


def _write_cross_markdown(path, summary, rows, order, adapt_s):
    lines = ["", "## Cross-session: trained on the first session, run on the re-donned one",
             "", f"Device path (bundle, streaming pipeline); `+adapt`: re-centred on the first "
             f"{adapt_s:g} s of the donned session. Mean ± std over subjects.", "",
             "| model | MAE (deg) | NMSE | subjects |", "|---|---|---|---|"]
    lines += [f"| {kind} | {_summary_cells(summary[kind])} |" for kind in order]
    lines += ["", "| session | model | MAE (deg) | NMSE |", "|---|---|---|---|"]
    lines += [f"| {subject} | {kind} | {_subject_cells(m, 'task')} |"
              for kind, subject, m in rows]
    with open(path, "a") as f:
        f.write("\n".join(lines) + "\n")


def _plot(path, rows, order, protocol, joints):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [k for k in order if any(r[0] == k and isinstance(r[2], dict) for r in rows)]
    fig, ax = plt.subplots(figsize=(max(11, 0.6 * len(joints)), 4))
    width = 0.8 / max(len(shown), 1)
    x = np.arange(len(joints))
    for i, kind in enumerate(shown):
        mae = np.mean([r[2]["mae"] for r in rows if r[0] == kind and isinstance(r[2], dict)],
                      axis=0)
        ax.bar(x + (i - (len(shown) - 1) / 2) * width, mae, width, label=kind)
    ax.set_xticks(x, joints, rotation=45, ha="right")
    ax.set_ylabel("mean absolute error (deg)")
    ax.set_title(f"Per-joint error ({protocol})")
    if shown:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
