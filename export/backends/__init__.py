"""Where the tasks of an evaluation run: this process, a local process pool, or Ray.

:func:`run_tasks` is the one driver: given the work function of the tasks (the caller's:
this package never imports the domain that uses it), it loads what the task store
(:mod:`export.backends.store`, ``OUT/tasks/``) already holds ("reused"), runs the rest on the
chosen backend (:mod:`export.backends.local`, :mod:`export.backends.ray_backend`), stores each
result the moment it arrives, and prints one progress line per finished task through
``progress``::

    40 tasks: 12 already done (reused), 28 to run on local (2 workers)
    [13/40] intra Subject_03 fold 4 trr: MAE 9.81 deg (31.2 s) — ETA 6 min

A failed task (:class:`~export.backends.tasks.TaskFailure`) is printed with its key and
error, recorded in the store as failed (not done: a rerun retries it), and the others go on.
A killed run loses at most the tasks in flight; Ctrl-C stops the workers and propagates.
"""

import contextlib
import time
from dataclasses import dataclass, field

import numpy as np

from edge.errors import UserError
from export.backends.local import LocalBackend
from export.backends.ray_backend import RayBackend
from export.backends.store import STORE_DIR, TaskStore
from export.backends.tasks import (
    ADAPTED,
    CALIBRATED,
    MEAN_MODEL,
    NEW_PERSON,
    OWN,
    POPULATION,
    SCRATCH,
    RecordingRef,
    Task,
    TaskFailure,
    TaskResult,
    file_sha256,
    load_recordings,
    minutes_text,
    new_person_outputs,
)

__all__ = ["ADAPTED", "BACKENDS", "CALIBRATED", "MEAN_MODEL", "NEW_PERSON", "OWN", "POPULATION",
           "SCRATCH", "STORE_DIR", "RecordingRef", "Run", "Task", "TaskFailure", "TaskResult",
           "TaskStore", "file_sha256", "load_recordings", "make_backend", "minutes_text",
           "new_person_outputs", "run_tasks"]

BACKENDS = ("local", "ray")


def make_backend(name, workers=None, address=None):
    """The backend object for ``--backend``; flag combinations checked (:class:`UserError`)."""
    if name not in BACKENDS:
        raise UserError(f"--backend {name!r}: choose local or ray")
    if workers is not None and workers < 1:
        raise UserError(f"--workers {workers}: give at least 1")
    if name == "local":
        if address is not None:
            raise UserError("--address is the Ray cluster to join; it needs --backend ray "
                            "(or leave out --address)")
        return LocalBackend(workers)
    if address is not None and workers is not None:
        raise UserError("--workers sizes a local Ray instance; with --address the cluster's "
                        "CPUs decide: leave out --workers")
    return RayBackend(workers, address)


@dataclass
class Run:
    """What :func:`run_tasks` did: results and failures by task key, and the counts."""

    results: dict = field(default_factory=dict)
    failures: dict = field(default_factory=dict)
    reused: int = 0
    ran: int = 0


def _eta(seconds):
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _scores(task, result):
    y = result.y
    maes = [float(np.abs(result.preds[n] - y).mean()) for n in task.outputs]
    if task.protocol == NEW_PERSON:  # many rows: each named, without the kind they share
        # (the mean task's rows keep their names: its "mean+own" is not a model's "own")
        names = [n[len(task.kind) + 1:] if n.startswith(task.kind + "+") and
                 task.kind != MEAN_MODEL else n for n in task.outputs]
        return "MAE " + ", ".join(f"{n} {m:.2f}" for n, m in zip(names, maes, strict=True)) \
            + " deg"
    text = f"MAE {maes[0]:.2f} deg"
    if len(maes) > 1:
        text += f", adapting on {task.adapt_s:g} s {maes[1]:.2f} deg"
    return text


def run_tasks(work, tasks, store, backend, progress=None, run=None):
    """Run ``work`` on the ``tasks`` that ``store`` does not hold, on ``backend``, storing
    each result as it finishes.

    Parameters
    ----------
    work : callable
        ``work(task) -> TaskResult``, a module-level function (it is pickled by reference
        to reach a worker process or a Ray node), e.g. :func:`export.evaluate.run_task`.
    tasks : list of Task
    store : TaskStore
    backend : object from :func:`make_backend`
    progress : callable, optional
        Receives the start line and one line per finished task.
    run : Run, optional
        Filled as tasks finish (what the caller keeps when Ctrl-C interrupts).

    Returns
    -------
    Run
    """
    say = progress or (lambda _m: None)
    run = Run() if run is None else run
    store.remove_leftovers()
    todo = []
    for task in tasks:
        result = store.load(task)
        if result is None:
            todo.append(task)
        else:
            run.results[task.key] = result
    run.reused = len(run.results)
    total = len(tasks)
    if not todo:
        say(f"{total} tasks: {run.reused} already done (reused), 0 to run")
        return run
    with backend, contextlib.closing(backend.run(work, todo)) as outcomes:
        say(f"{total} tasks: {run.reused} already done (reused), {len(todo)} to run on "
            f"{backend.where(len(todo))}")
        t0 = time.monotonic()
        for task, outcome in outcomes:
            run.ran += 1
            n = run.reused + run.ran
            if isinstance(outcome, TaskFailure):
                store.save_failure(task, outcome)
                run.failures[task.key] = outcome
                say(f"[{n}/{total}] FAILED {task.label} (task {task.key}): {outcome.error}")
                continue
            store.save(task, outcome)
            run.results[task.key] = outcome
            left = len(todo) - run.ran
            eta = (f" — ETA {_eta((time.monotonic() - t0) / run.ran * left)}" if left
                   else "")
            say(f"[{n}/{total}] {task.label}: {_scores(task, outcome)} "
                f"({outcome.seconds:.1f} s){eta}")
    return run
