"""The task store: finished evaluation tasks under the report directory, ``OUT/tasks/``.

``OUT/tasks/<key>.npz`` holds one finished task (:class:`~export.backends.tasks.Task`,
``key`` its :attr:`~export.backends.tasks.Task.key`): arrays ``y`` and ``pred_0``, ``pred_1``
... (the task's outputs, in order), and ``task`` (JSON: the task's description with its key,
paths and names), ``names`` (JSON list of the outputs) and ``seconds``.  Each file is
written atomically: a temporary file in the same directory, flushed and fsynced, then
``os.replace`` (and the directory fsynced), so a killed run leaves either the whole entry or
none.  An entry that cannot be read, or that holds another task or arrays of the wrong
shape, is logged and computed again, never trusted and never fatal.

``OUT/tasks/<key>.failed.json`` records a failed task (description, error, traceback).  It is
not a finished task: a rerun runs it again, and its success removes the record.
"""

import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from export.backends.tasks import TaskResult

log = logging.getLogger(__name__)

STORE_DIR = "tasks"


def _fsync_dir(path):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # a platform without directory handles: the replace is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # as above; the data file itself was fsynced
    finally:
        os.close(fd)


def atomic_write(path, write):
    """Write ``path`` through ``write(file object)`` into a temporary file beside it, fsync,
    then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


class TaskStore:
    """Finished and failed tasks in one directory (module docstring)."""

    def __init__(self, root):
        self.root = Path(root)

    def path(self, key):
        return self.root / f"{key}.npz"

    def failure_path(self, key):
        return self.root / f"{key}.failed.json"

    def remove_leftovers(self):
        """Delete temporary files a killed run left behind (never a finished entry)."""
        if self.root.is_dir():
            for tmp in self.root.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)

    def load(self, task):
        """The stored result of ``task``, or None (not stored, or unreadable: logged)."""
        path = self.path(task.key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                stored = json.loads(str(z["task"]))
                names = json.loads(str(z["names"]))
                y = z["y"]
                preds = {n: z[f"pred_{i}"] for i, n in enumerate(names)}
                seconds = float(z["seconds"])
            if stored.get("key") != task.key or tuple(names) != task.outputs:
                raise ValueError(f"it holds another task ({stored.get('key')})")
            if y.ndim != 2 or any(p.shape != y.shape for p in preds.values()):
                raise ValueError(f"its arrays do not match (y {y.shape})")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("stored task %s (%s) cannot be used (%s): it runs again", path.name,
                        task.label, exc)
            return None
        return TaskResult(y, preds, seconds)

    def save(self, task, result):
        """Store a finished task atomically; clears a failure record of it."""
        arrays = {"y": result.y, "task": np.array(json.dumps(task.describe())),
                  "names": np.array(json.dumps(list(task.outputs))),
                  "seconds": np.array(result.seconds)}
        for i, name in enumerate(task.outputs):
            arrays[f"pred_{i}"] = result.preds[name]
        atomic_write(self.path(task.key), lambda f: np.savez(f, **arrays))
        self.failure_path(task.key).unlink(missing_ok=True)

    def save_failure(self, task, failure):
        """Record a failed task (it stays not done)."""
        doc = {"task": task.describe(), "error": failure.error,
               "traceback": failure.traceback}
        atomic_write(self.failure_path(task.key),
                     lambda f: f.write((json.dumps(doc, indent=1) + "\n").encode()))
