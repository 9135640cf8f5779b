"""Evaluation tasks on this machine: in-process (one worker) or a pool of worker processes.

``--backend local --workers N`` (default ``os.cpu_count()``, at most the number of tasks to
run).  N = 1 runs the tasks one after the other in this process; N > 1 a
``concurrent.futures.ProcessPoolExecutor`` whose workers are started with "spawn" (a fork
after torch has started its threads can deadlock).  Outcomes are yielded as tasks finish.

The workers ignore Ctrl-C: the terminal's SIGINT reaches the whole process group, and only
this process decides; on Ctrl-C (or any exit before the end) the workers are terminated, so
what they were running is lost and everything finished is already stored.  A worker whose
parent died (the run was killed) exits within a second instead of finishing its task.
"""

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from export.backends.tasks import TaskFailure, call_task


def _watch_parent(parent):
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(1)  # orphaned: nobody will store what this worker computes


def _init_worker(parent):
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _outcome(future):
    try:
        return future.result()
    except BrokenProcessPool as exc:
        return TaskFailure(f"a worker process died before the task finished (killed, or out "
                           f"of memory?): {exc}; rerun to retry it")
    except Exception as exc:  # the task could not be sent or its result not received
        return TaskFailure(f"{type(exc).__name__}: {exc}")


def _terminate(pool):
    # no public way to stop running workers before Python 3.14's terminate_workers(); taken
    # before shutdown(), which forgets them
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.join(5)


class LocalBackend:
    """Runs tasks here: ``workers`` 1 in-process, more in a spawn process pool."""

    name = "local"

    def __init__(self, workers=None):
        self.requested = workers

    def sized(self, n_tasks):
        """The worker count for ``n_tasks`` tasks (at least 1)."""
        return max(1, min(self.requested or os.cpu_count() or 1, n_tasks))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def where(self, n_tasks):
        n = self.sized(n_tasks)
        return f"local ({n} worker{'s' if n > 1 else ', in this process'})"

    def run(self, work, tasks):
        """Yield ``(task, TaskResult or TaskFailure)`` of ``work(task)`` as each task finishes."""
        workers = self.sized(len(tasks))
        if workers == 1:
            for task in tasks:
                yield task, call_task(work, task)
            return
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=(os.getpid(),))
        finished = False
        try:
            futures = {pool.submit(call_task, work, t): t for t in tasks}
            for future in as_completed(futures):
                yield futures[future], _outcome(future)
            finished = True
        finally:
            if finished:
                pool.shutdown(wait=True)
            else:
                _terminate(pool)
