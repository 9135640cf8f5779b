"""The kept data: a bounded ring of segment files that the daemon writes and the learner reads.

One segment holds ``learn.segment_s`` seconds of the windows the model was served, in the
daemon's sample count (monotonic across restarts of the filters and across reloads), and the
labels that arrived over the same span::

    KEEP_DIR/seg-000001.npz, seg-000002.npz, ...   one segment each, written atomically
    KEEP_DIR/decisions.jsonl                         edge.learning.decisions

Arrays of a segment (``np.load(..., allow_pickle=False)``; nothing is pickled):

``end`` int64 (n,)
    Each window's end sample.
``x`` float32 (n, F)
    The window's vector as the model's sequence buffer holds it (after the adaptation's switch,
    in the session's geometry).
``valid`` bool (n,)
    False for a window skipped (NaN, saturated, refused by the artifact gate).
``adapted`` bool (n,)
    The window was computed in the session's geometry.
``pred`` float32 (n, J)
    The model's raw angles (degrees) for a sequence ending at the window; NaN where none was
    made.
``label_t`` float64 (m,)
    Each label's time as a (fractional) sample of the same count, before the delay is removed.
``label_y`` float32 (m, J)
    The labels (degrees); a row of NaN: no hand in view at that time.
``meta`` str
    JSON: ``fs``, ``hop``, ``seq_len``, ``joints``, ``model_sha256`` (the model that made
    ``pred``), ``features_sha256`` (:func:`features_identity`: what ``x`` means), ``delay_ms``
    (the labels' delay, removed by :func:`labels_at`), ``created`` (Unix time).

A sequence for a target window ending at ``e`` is the windows ending at
``e - (seq_len-1)·hop, ..., e``, all present and valid (:func:`sequences`).
"""

import hashlib
import json
import logging
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.durable import write_durable
from edge.errors import UserError

log = logging.getLogger(__name__)

#: The running daemon's pid, bundle and model, for the learner's reload (``DAEMON_FILE`` in the
#: keep directory, JSON ``{"pid", "bundle", "model_sha256"}``; removed when the daemon stops).
DAEMON_FILE = "daemon.json"
PATTERN = re.compile(r"^seg-(\d{6,})\.npz$")
ARRAYS = ("end", "x", "valid", "adapted", "pred", "label_t", "label_y")


class KeepError(UserError):
    """A kept segment that cannot be read (named, with what is wrong)."""


def segment_name(i):
    return f"seg-{i:06d}.npz"


@dataclass
class Segment:
    """One kept segment (the module's docstring names every array)."""

    end: np.ndarray
    x: np.ndarray
    valid: np.ndarray
    adapted: np.ndarray
    pred: np.ndarray
    label_t: np.ndarray
    label_y: np.ndarray
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_windows(self):
        return int(self.end.shape[0])


#: pipeline.json's records that say how a bundle came to be, not what its windows mean.
HISTORY_KEYS = ("training", "created")


def features_identity(bundle):
    """What the kept vectors mean: the sha256 of the bundle's pipeline.json (filters, bands,
    windows, fitted state, joints) without its history (:data:`HISTORY_KEYS`). A learned
    candidate, which changes only the network and adds to the training record, keeps it."""
    doc = {k: v for k, v in bundle.pipeline.items() if k not in HISTORY_KEYS}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def write_segment(path, seg):
    """Write ``seg`` to ``path`` atomically (:func:`edge.durable.write_durable`)."""
    arrays = {k: np.asarray(getattr(seg, k)) for k in ARRAYS}
    return write_durable(path, lambda f: np.savez(f, meta=np.array(json.dumps(seg.meta)),
                                                  **arrays))


def read_segment(path):
    """The segment in ``path``; :class:`KeepError` naming the file when it cannot be read."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ARRAYS}
            meta = json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise KeepError(f"kept segment {path} cannot be read ({exc}); delete it (the learner "
                        "skips it meanwhile)") from exc
    n = arrays["end"].shape[0]
    for k in ("x", "valid", "adapted", "pred"):
        if arrays[k].shape[0] != n:
            raise KeepError(f"kept segment {path}: {k} has {arrays[k].shape[0]} rows for {n} "
                            "windows; delete it")
    if arrays["label_t"].shape[0] != arrays["label_y"].shape[0]:
        raise KeepError(f"kept segment {path}: label_t and label_y differ in length; delete it")
    return Segment(**arrays, meta=meta, path=path)


def list_segments(directory):
    """The segment files of ``directory``, oldest first (by their number)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), d / n) for n in os.listdir(d) if (m := PATTERN.match(n))]
    return [p for _, p in sorted(found)]


def read_segments(directory, skip_bad=True):
    """Every readable segment of ``directory``, oldest first; a bad one is logged and skipped
    (``skip_bad``) or raised."""
    out = []
    for p in list_segments(directory):
        try:
            out.append(read_segment(p))
        except KeepError as exc:
            if not skip_bad:
                raise
            log.warning("%s", exc)
    return out


def labels_at(seg, fs, delay_ms=None, max_gap_ms=150.0):
    """The label at each window's end ``(n, J)``, NaN where there is none.

    A label taken at sample ``t`` shows the hand at ``t - delay``; the target of a window is
    the labels linearly interpolated at its end, when both neighbours are labels of a hand in
    view and within ``max_gap_ms`` of it.
    """
    delay_ms = seg.meta.get("delay_ms", 0.0) if delay_ms is None else delay_ms
    return labels_between(seg.label_t - (delay_ms or 0.0) * fs / 1000.0, seg.label_y,
                          seg.end, max_gap_ms * fs / 1000.0)


def labels_between(t, y, ends, max_gap):
    """``y`` (rows at times ``t``, increasing) interpolated at ``ends``; NaN where a neighbour
    is missing, is a no-hand row or is more than ``max_gap`` away."""
    n_joints = y.shape[1] if y.ndim == 2 else 0
    out = np.full((len(ends), n_joints), np.nan, dtype=np.float32)
    if len(t) < 2 or not len(ends):
        return out
    order = np.argsort(t, kind="stable")
    t, y = np.asarray(t, float)[order], np.asarray(y, float)[order]
    j = np.searchsorted(t, ends, side="right")
    ok = (j > 0) & (j < len(t))
    j = np.clip(j, 1, len(t) - 1)
    t0, t1 = t[j - 1], t[j]
    ok &= (ends - t0 <= max_gap) & (t1 - ends <= max_gap)
    y0, y1 = y[j - 1], y[j]
    ok &= np.isfinite(y0).all(axis=1) & np.isfinite(y1).all(axis=1)
    w = np.where(t1 > t0, (ends - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)[:, None]
    vals = y0 + w * (y1 - y0)
    out[ok] = vals[ok]
    return out


def sequences(segments, seq_len, hop, targets=None):
    """Training sequences from kept segments: ``(X (k, seq_len, F), Y (k, J), ends (k,))``.

    ``targets``: one ``(n, J)`` array per segment (NaN rows: no target), e.g. from
    :func:`labels_at`; every window with a finite target whose ``seq_len`` windows (spaced
    ``hop``) are all kept and valid makes one sequence. Windows of neighbouring segments
    complete each other's sequences.
    """
    if not segments:
        return (np.zeros((0, seq_len, 0), np.float32), np.zeros((0, 0), np.float32),
                np.zeros(0, np.int64))
    ends = np.concatenate([s.end for s in segments]).astype(np.int64)
    x = np.concatenate([s.x for s in segments]).astype(np.float32)
    valid = np.concatenate([s.valid for s in segments]).astype(bool)
    if targets is None:
        targets = [np.full((s.n_windows, s.pred.shape[1]), np.nan, np.float32)
                   for s in segments]
    y = np.concatenate(targets).astype(np.float32)
    # the newest copy of a window seen twice (overlapping segments) wins
    order = np.argsort(ends, kind="stable")
    ends, x, valid, y = ends[order], x[order], valid[order], y[order]
    last = np.r_[ends[1:] != ends[:-1], True]
    ends, x, valid, y = ends[last], x[last], valid[last], y[last]
    rows = []
    have = np.isfinite(y).all(axis=1) & valid
    offsets = np.arange(-(seq_len - 1), 1) * hop
    for i in np.flatnonzero(have):
        want = ends[i] + offsets
        k = np.searchsorted(ends, want)
        if (k < len(ends)).all() and (ends[np.minimum(k, len(ends) - 1)] == want).all() \
                and valid[k].all():
            rows.append(k)
    if not rows:
        return (np.zeros((0, seq_len, x.shape[1]), np.float32),
                np.zeros((0, y.shape[1]), np.float32), np.zeros(0, np.int64))
    idx = np.asarray(rows)
    return x[idx], y[idx[:, -1]], ends[idx[:, -1]]


class KeepRing:
    """The daemon's side: appends segments, keeps the newest ``keep_minutes`` of windows, and
    stops keeping (saying so once) while free space is under ``min_free_mb``.

    Attributes
    ----------
    stopped : str or None
        Why nothing is being kept (free space), None while keeping.
    written, pruned, refused : int
        Segments written, removed as the ring's oldest, and not written for lack of space.
    """

    def __init__(self, directory, keep_minutes=30.0, min_free_mb=200.0, fs=500.0):
        self.dir = Path(directory)
        self.keep_samples = float(keep_minutes) * 60.0 * fs
        self.floor = float(min_free_mb) * 1e6
        self.stopped = None
        self.written = self.pruned = self.refused = 0
        self.dir.mkdir(parents=True, exist_ok=True)
        have = list_segments(self.dir)
        self._next = (int(PATTERN.match(have[-1].name).group(1)) + 1) if have else 1

    def free_bytes(self):
        try:
            return shutil.disk_usage(self.dir).free
        except OSError:
            return 0

    def add(self, seg):
        """Write ``seg`` as the next segment and prune; returns its path or None (not kept)."""
        free = self.free_bytes()
        if free < self.floor:
            self.refused += 1
            if self.stopped is None:
                self.stopped = (f"keeping stopped: {free / 1e6:.0f} MB free in {self.dir}, "
                                f"under learn.min_free_mb ({self.floor / 1e6:.0f} MB)")
                log.warning("%s; the learner gets no new data until space is freed", self.stopped)
            return None
        if self.stopped is not None:
            log.info("keeping again: %.0f MB free in %s", free / 1e6, self.dir)
            self.stopped = None
        try:
            path = write_segment(self.dir / segment_name(self._next), seg)
        except OSError as exc:
            self.refused += 1
            if self.stopped is None:
                self.stopped = f"keeping stopped: cannot write in {self.dir} ({exc})"
                log.warning("%s", self.stopped)
            return None
        self._next += 1
        self.written += 1
        self.prune(int(seg.end[-1]) if seg.n_windows else None)
        return path

    def prune(self, newest_end=None):
        """Remove segments that end more than ``keep_minutes`` before ``newest_end``."""
        if newest_end is None:
            return
        for p in list_segments(self.dir)[:-1]:
            try:
                with np.load(p, allow_pickle=False) as z:
                    last = int(z["end"][-1]) if z["end"].shape[0] else -1
            except (OSError, ValueError, KeyError, EOFError, IndexError):
                last = -1  # unreadable: the oldest to go
            if newest_end - last <= self.keep_samples:
                break
            p.unlink(missing_ok=True)
            self.pruned += 1


def now():
    return time.time()
