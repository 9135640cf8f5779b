"""Evaluation tasks: small picklable descriptions of the units of an evaluation, and the
wrapper that runs one wherever it is sent.

A task is one (tested recording, fold, model kind):

intra
    ``(recording, fold k of folds, kind)``: the model trained on the recording around test
    fold k (seed ``cfg.seed + k - 1``, the seed of fold k since the first evaluation);
loso
    ``(left-out subject i, kind)``: trained on the others, one of them validating, chosen with
    ``cfg.seed + i`` (:func:`export.evaluate.leave_one_subject_out`);
cross-session
    ``(recording + its re-donned session, kind)``: one bundle, run on the donned session
    without and with adaptation; the result holds both ``KIND`` and ``KIND+adapt``;
new-person
    ``(left-out person i, kind)``: the population model trained on the others' calibration
    sessions and every row of person i that starts from it (:func:`new_person_outputs`:
    ``KIND+population``, ``KIND+population+adapt``, ``KIND+calibrated:M`` and
    ``KIND+scratch:M`` for each M of ``calibrate``, ``KIND+own``); its mean task holds
    ``mean`` and ``mean+own``.

The mean predictor (the training mean of each joint) is a task kind of its own, ``mean``: one
cheap task per (subject, fold), stored and reported like the others, so a failed model task
never takes the floor with it.

What a task *does* is not this module's: the caller hands the backends its work function
(``work(task) -> TaskResult``, a module-level function so that it pickles by reference;
the evaluation's is :func:`export.evaluate.run_task`), and :func:`call_task` runs it where
the task was sent.  This module imports nothing of the domain that uses it.

A task names its data by path (:class:`RecordingRef`: the files, their sha256 and the rule
that makes one recording of them) and the work function reads them itself
(:func:`load_recordings`).  On a cluster the data directory must therefore be at the SAME
PATH on every node; a task whose files are missing or whose bytes differ from the sha256 the
driver took fails with a message saying so (it is never run on other data).  The work
function seeds itself from the task's description, so its numbers do not depend on where it
runs: the same task gives the same arrays in the driver, in a local worker process or on a
Ray node.

:attr:`Task.key` is the sha256 of everything the result depends on: the data files' content
hashes (in order) and composition rule, the protocol, tested index, fold and folds, the kind,
every :class:`~export.train.TrainConfig` field, ``recentre``, ``adapt_s`` (cross-session
and new-person; None elsewhere), ``calibrate`` (new-person only: absent from the other
protocols' keys, which are therefore what they were) and the project version.  Paths and
names are not in it: a moved data directory keeps its stored results.  The version is
``edge.__version__``: after changing the training code without a new version, evaluate into a
fresh ``--out`` (or delete its ``tasks/``).
"""

import hashlib
import json
import logging
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge import __version__
from edge.errors import UserError
from edge.recordings import read_recording
from export.emg2pose import COMPOSE_RULE, compose_session

log = logging.getLogger(__name__)

MEAN_MODEL = "mean"
ADAPTED = "+adapt"
NEW_PERSON = "new-person"
POPULATION = "+population"
CALIBRATED = "+calibrated:"
SCRATCH = "+scratch:"
OWN = "+own"
PROTOCOLS = ("intra", "loso", "cross-session", NEW_PERSON)
FILE_RULE = "file"
"""A recording that is one file, read as it is."""

_CHUNK = 1 << 20
_HASHES = {}  # (resolved path, size, mtime_ns) -> sha256: each file's bytes hashed once


def file_sha256(path):
    """sha256 of a file's bytes, hashed once per process (cached by path, size and mtime)."""
    path = Path(path)
    st = path.stat()
    k = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if k not in _HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        _HASHES[k] = h.hexdigest()
    return _HASHES[k]


@dataclass(frozen=True)
class RecordingRef:
    """How a task gets one recording: files, their content hashes, and the rule.

    ``rule`` is :data:`FILE_RULE` (one file, :func:`edge.recordings.read_recording`) or
    :data:`export.emg2pose.COMPOSE_RULE` (a session's files composed, halves first, with
    ``BAD_join`` over ``context`` samples after each join; :func:`export.emg2pose.compose_session`).
    """

    name: str
    files: tuple
    sha256: tuple
    rule: str = FILE_RULE
    context: int = 0

    @classmethod
    def of(cls, name, files, rule=FILE_RULE, context=0):
        files = tuple(str(Path(f).resolve()) for f in files)
        return cls(name, files, tuple(file_sha256(f) for f in files), rule, int(context))

    def identity(self):
        """What the recording's content depends on (the key's part; no paths, no name)."""
        return {"sha256": list(self.sha256), "rule": self.rule, "context": self.context}

    def check(self):
        """Raise :class:`UserError` unless every file is there with the bytes it had."""
        for path, digest in zip(self.files, self.sha256, strict=True):
            if not Path(path).is_file():
                raise UserError(f"{path} does not exist here; on a cluster the data directory "
                                "must be at the same path on every node")
            if file_sha256(path) != digest:
                raise UserError(f"{path} is not the file the evaluation started with (its "
                                "sha256 differs): it changed, or this node has another copy; "
                                "give every node the same data and rerun")

    def load(self):
        """The recording (files checked against their hashes first)."""
        self.check()
        if self.rule == FILE_RULE:
            (path,) = self.files
            rec = read_recording(path)
        else:
            if self.rule != COMPOSE_RULE:
                raise ValueError(f"unknown recording rule {self.rule!r}")
            rec = compose_session(self.files, self.context, name=self.name)
        rec.name = self.name
        for a in (rec.emg, rec.angles):  # shared between the tasks of a worker: never edited
            a.setflags(write=False)
        return rec


def minutes_text(minutes):
    """How a row's name writes minutes of calibration: ``0.5``, ``2``."""
    return f"{float(minutes):g}"


def new_person_outputs(kind, calibrate=()):
    """The rows of a new-person task of ``kind`` (:data:`MEAN_MODEL`: ``mean`` and
    ``mean+own``), in report order."""
    if kind == MEAN_MODEL:
        return (MEAN_MODEL, MEAN_MODEL + OWN)
    return (kind + POPULATION, kind + POPULATION + ADAPTED,
            *(kind + CALIBRATED + minutes_text(m) for m in calibrate),
            *(kind + SCRATCH + minutes_text(m) for m in calibrate), kind + OWN)


@dataclass(frozen=True)
class Task:
    """One unit of an evaluation (module docstring).

    ``recordings`` are all the recordings the task reads, ``test`` the index of the scored
    one (intra 0; loso and new-person the left-out subject; cross-session 1, the donned
    session), ``fold`` 1 ... ``folds`` for intra (0 elsewhere).  ``config`` holds every
    TrainConfig field; ``calibrate`` the minutes of the new-person calibrations.
    """

    protocol: str
    kind: str
    recordings: tuple
    test: int
    fold: int
    folds: int
    config: dict = field(hash=False)
    recentre: bool = True
    adapt_s: float = None
    calibrate: tuple = ()
    version: str = __version__

    def identity(self):
        doc = {"protocol": self.protocol, "kind": self.kind,
               "recordings": [r.identity() for r in self.recordings], "test": self.test,
               "fold": self.fold, "folds": self.folds, "config": dict(self.config),
               "recentre": bool(self.recentre), "adapt_s": self.adapt_s,
               "version": self.version}
        if self.protocol == NEW_PERSON:  # only here: the other protocols keep their keys
            doc["calibrate"] = [float(m) for m in self.calibrate]
        return doc

    @property
    def key(self):
        doc = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()

    @property
    def subject(self):
        """The name of the scored recording."""
        return self.recordings[self.test].name

    @property
    def label(self):
        """``intra Subject_03 fold 4 trr``, ``loso Subject_02 mlp-tdf``, ..."""
        if self.protocol == "intra":
            where = f"{self.subject} fold {self.fold}"
        elif self.protocol == "cross-session":
            where = f"{self.recordings[0].name} -> {self.subject}"
        else:
            where = self.subject
        return f"{self.protocol} {where} {self.kind}"

    @property
    def outputs(self):
        """The prediction names the task's result holds."""
        if self.protocol == NEW_PERSON:
            return new_person_outputs(self.kind, self.calibrate)
        if self.protocol == "cross-session" and self.kind != MEAN_MODEL:
            return (self.kind, self.kind + ADAPTED)
        return (self.kind,)

    def describe(self):
        """The task as JSON-able data, paths and names included (stored beside the result)."""
        doc = self.identity()
        doc["key"] = self.key
        doc["recordings"] = [{"name": r.name, "files": list(r.files), **r.identity()}
                             for r in self.recordings]
        return doc


@dataclass
class TaskResult:
    """The test targets and predictions of a finished task.

    ``y`` (n, n_joints) degrees; ``preds`` maps each of :attr:`Task.outputs` to (n, n_joints);
    ``seconds`` the task's wall time where it ran.
    """

    y: np.ndarray
    preds: dict
    seconds: float


@dataclass
class TaskFailure:
    """A task that raised: the one-line message and the traceback (for the failure record)."""

    error: str
    traceback: str = ""


_LOADED = {}  # the recordings of the last task this process ran (loso reads all of them)


def load_recordings(refs):
    """The recordings of ``refs``; those of the previous task in this process are reused."""
    recs = [_LOADED.get(r) or r.load() for r in refs]
    _LOADED.clear()
    _LOADED.update(zip(refs, recs, strict=True))
    return recs


def call_task(work, task):
    """``work(task)`` with its exception turned into a :class:`TaskFailure` (what the
    backends send back: a failed task never stops the others)."""
    try:
        return work(task)
    except Exception as exc:  # any failure of one task is reported, the others go on
        text = str(exc) if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
        return TaskFailure(" ".join(text.split()), traceback.format_exc())
