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
    With ``--protocol loso`` a data directory without re-donned sessions is no error: it
    has no cross-session rows, only the new-person ones.

new-person (``--protocol loso --adapt SECONDS [--calibrate M1,M2,...]``)
    for each left-out person (at least 3 recordings), their recording is split at its
    "model trained" annotation (:data:`~export.recordings.TRAINED_ANNOTATION`; a recording
    without one at its middle, said once): the part before is their *calibration session*,
    the part after their *later held-out session*.  Every row is a model frozen into a
    bundle and run on the held-out session through the device path, scored on its valid
    targets after its first SECONDS (the same targets for every row, the non-adapting one
    included; where the device made no prediction at a target, the one it holds then).
    ``KIND+population``: trained on the other people's calibration sessions (per-subject
    z-score, re-centred per person; one other person, drawn as loso draws it, validating),
    never adapting; ``KIND+population+adapt``: the same bundle adapting on the first
    SECONDS; for each M: ``KIND+calibrated:M``, the population model fine-tuned on the first
    M minutes of the calibration session (:func:`export.train.finetune` with the
    calibration schedule :data:`export.train.CALIBRATION`, at most ``cfg.epochs`` epochs),
    and ``KIND+scratch:M``, a model of those M minutes alone; ``KIND+own``, a model of the
    whole calibration session (these adapt too); ``mean`` (the population's mean pose, the
    floor) and ``mean+own`` (the calibration session's).  No model sees any held-out
    session.  Rows under protocol ``new-person`` (subject = the left-out person), a "New
    person" section in ``report.md`` (mean ± std over people of AE, NMSE and AE over the
    ``mean`` row's, and the minutes of the person's labelled data each row used) and
    ``new_person.png`` (AE against those minutes).  One task per (person, kind), one mean
    task per person.  Refused before any training: ``--calibrate`` without ``--adapt`` or
    with ``--protocol intra`` or ``--recentre off``, an M longer than a calibration
    session or too short to train on, a held-out session with no target after SECONDS.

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

This module is the command (:func:`evaluate`: check, build the tasks, run them, report) and
the face of its parts, whose names it re-exports: the protocols
(:mod:`export.evaluation.protocols`), the choice of recordings
(:mod:`export.evaluation.selection`), the tables and the report
(:mod:`export.evaluation.report`) and the metrics (:mod:`export.metrics`).
"""

from dataclasses import asdict
from pathlib import Path

import numpy as np

from edge.errors import UserError
from export.backends import (
    MEAN_MODEL,
    NEW_PERSON,
    STORE_DIR,
    Run,
    Task,
    TaskStore,
    make_backend,
    run_tasks,
)
from export.evaluation.protocols import (
    bundled,
    cross_session,
    intra_blocks,
    intra_fold,
    intra_subject,
    leave_one_subject_out,
    run_task,
)
from export.evaluation.report import (
    MISSING,
    plot_new_person,
    plot_per_joint,
    summarise,
    summarise_new_person,
    write_cross_markdown,
    write_csv,
    write_markdown,
    write_new_person_markdown,
    write_partial,
)
from export.evaluation.selection import (
    check_people,
    check_shared,
    cross_pairs,
    describe,
    recording_refs,
)
from export.kinds import MODEL_KINDS
from export.metrics import metrics
from export.train import TrainConfig

__all__ = ["CROSS", "MISSING", "NEW_PERSON", "PARTIAL", "REPORT_FILES", "EvaluationIncomplete",
           "build_tasks", "check_report_dir", "cross_session", "evaluate", "intra_blocks",
           "intra_fold", "intra_subject", "leave_one_subject_out", "metrics", "run_task"]

_bundled = bundled  # the name benchmarks/redonning.py imports

PARTIAL = "partial_results.csv"
REPORT_FILES = ("results.csv", "report.md", "per_joint.png", "new_person.png")
"""What a finished evaluation writes; ``partial_results.csv`` and ``tasks/`` (the state of
an unfinished one) do not block a rerun, which resumes."""
CROSS = "cross-session"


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


# --------------------------------------------------------------------------- tasks


def build_tasks(protocol, refs, kinds, folds, cfg, recentre, pairs=(), cross_kinds=(),
                adapt_s=None, calibrate=None):
    """The tasks of an evaluation in report order (module docstring of
    :mod:`export.backends.tasks`); ``calibrate`` (a tuple of minutes, empty for none) adds
    the new-person tasks, one per (left-out person, kind a bundle can hold) and one mean task
    per person."""
    config = asdict(cfg)
    every = [*kinds, MEAN_MODEL]

    def task(protocol, kind, recordings, test=0, fold=0, n=0, adapt=None, minutes=()):
        return Task(protocol, kind, tuple(recordings), test, fold, n, config,
                    bool(recentre), adapt, tuple(float(m) for m in minutes))

    tasks = []
    if protocol == "intra":
        tasks += [task("intra", kind, [ref], fold=k, n=folds)
                  for ref in refs for k in range(1, folds + 1) for kind in every]
    else:
        tasks += [task("loso", kind, refs, test=i) for i in range(len(refs)) for kind in every]
    tasks += [task(CROSS, kind, pair, test=1, adapt=float(adapt_s))
              for pair in pairs for kind in [*cross_kinds, MEAN_MODEL]]
    if calibrate is not None:
        tasks += [task(NEW_PERSON, kind, refs, test=i, adapt=float(adapt_s), minutes=calibrate)
                  for i in range(len(refs)) for kind in [*cross_kinds, MEAN_MODEL]]
    return tasks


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


def _calibrations(calibrate, protocol, adapt_s, recentre):
    """The minutes of ``--calibrate`` sorted, once each; flag errors before any work."""
    if calibrate is None:
        return ()
    minutes = sorted({float(m) for m in calibrate})
    if protocol != "loso":
        raise UserError("--calibrate belongs to the new-person rows of --protocol loso "
                        "--adapt S (each left-out person calibrated): use --protocol loso, or "
                        "leave out --calibrate")
    if adapt_s is None:
        raise UserError("--calibrate needs --adapt S: the calibrated models are scored on "
                        "the person's held-out session adapting on its first S s (e.g. "
                        "--adapt 60)")
    if not minutes or not all(np.isfinite(m) and m > 0 for m in minutes):
        raise UserError(f"--calibrate {','.join(f'{m:g}' for m in minutes)}: give positive "
                        "minutes, comma-separated (e.g. --calibrate 0.5,1,2)")
    if not recentre:
        raise UserError("--calibrate re-centres the population model on each person's own "
                        "data, so the population must be re-centred too: leave out "
                        "--recentre off")
    return tuple(minutes)


def evaluate(data_dir, protocol, kinds, out_dir, folds=10, subjects=None, cfg=None,
             progress=None, overwrite=False, recentre=True, adapt_s=None, users=None,
             backend="local", workers=None, address=None, calibrate=None):
    """Run a protocol and write ``results.csv``, ``report.md`` and ``per_joint.png``.

    ``adapt_s`` (seconds, > 0) adds the cross-session rows (module docstring); the summary
    then also holds ``"cross-session KIND"`` and ``"cross-session KIND+adapt"``.  With
    ``protocol`` loso it also adds the new-person rows, with a calibration for each of
    ``calibrate`` (minutes); the summary holds them as ``"new-person ROW"`` (each also with
    ``"minutes"`` of the person's labelled data and ``"ae_rel"``, the AE over the ``mean``
    row's, mean and std over people) and ``new_person.png`` is written.  ``users``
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
    minutes = _calibrations(calibrate, protocol, adapt_s, recentre)
    people = protocol == "loso" and adapt_s is not None  # the new-person rows
    runner = make_backend(backend, workers, address)  # flags and Ray checked before the data
    refs = recording_refs(data_dir, subjects, users)
    if protocol == "loso" and len(refs) < 3:
        raise UserError(f"loso needs at least 3 recordings (train, validation, test); "
                        f"{data_dir} gives {len(refs)}")
    pairs, cross_kinds = cross_pairs(refs, kinds, adapt_s, required=protocol == "intra")
    descs = describe(refs, folds if protocol == "intra" else None,
                     adapt_s if people else None)
    donned = describe([d for _, d in pairs])
    check_shared(descs + donned, protocol)
    for d in descs + donned:
        if not d["valid"]:
            raise UserError(f"{d['name']}: no sequence has a valid target (every one ends in "
                            "a BAD_* span or on a NaN angle), so it cannot be scored: leave "
                            "it out with --subjects")
    if people:
        check_people(descs, adapt_s, minutes)
    tasks = build_tasks(protocol, refs, kinds, folds, cfg, recentre, pairs, cross_kinds,
                        adapt_s, minutes if people else None)
    store = TaskStore(out_dir / STORE_DIR)
    run = Run()
    try:
        run_tasks(run_task, tasks, store, runner, progress, run)
    except KeyboardInterrupt:
        path = out_dir / PARTIAL
        write_partial(path, tasks, run, descs[0]["joints"])
        raise KeyboardInterrupt(
            f"{len(run.results)} of {len(tasks)} task(s) finished and stored in "
            f"{store.root} (their per-fold metrics in {path}); run the same command again to "
            "resume") from None
    (out_dir / PARTIAL).unlink(missing_ok=True)
    joints = descs[0]["joints"]
    rows = _rows(tasks, run, protocol)
    order = _order(rows)
    summary = summarise(rows, order)
    write_csv(out_dir / "results.csv", rows, protocol, joints)
    write_markdown(out_dir / "report.md", summary, rows, order, protocol, folds, descs, cfg,
                    joints)
    plot_per_joint(out_dir / "per_joint.png", rows, order, protocol, joints)
    if pairs:
        cross_rows = _rows(tasks, run, CROSS)
        cross_order = _order(cross_rows)
        cross = summarise(cross_rows, cross_order)
        write_csv(out_dir / "results.csv", cross_rows, CROSS, joints, append=True)
        write_cross_markdown(out_dir / "report.md", cross, cross_rows, cross_order, adapt_s)
        summary.update({f"{CROSS} {k}": v for k, v in cross.items()})
    if people:
        person_rows = _rows(tasks, run, NEW_PERSON)
        person_order = _order(person_rows)
        own_minutes = float(np.mean([d["calibration_s"] for d in descs])) / 60.0
        new = summarise_new_person(person_rows, person_order, own_minutes)
        write_csv(out_dir / "results.csv", person_rows, NEW_PERSON, joints, append=True)
        write_new_person_markdown(out_dir / "report.md", new, person_rows, person_order,
                                  adapt_s, descs)
        plot_new_person(out_dir / "new_person.png", new, cross_kinds, adapt_s)
        summary.update({f"{NEW_PERSON} {k}": v for k, v in new.items()})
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

