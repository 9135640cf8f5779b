"""Judging a swap by its live error, for the daemon to roll a worse model back.

The label collector reports each kept segment's live error through
:meth:`edge.daemon.Daemon.live_error`: ``(end, err_sum, n, model_sha256)``, the sum of
|prediction - label| over ``n`` labelled angles of windows up to sample ``end``, made by that
model. :class:`RollbackWatch` keeps those entries (appended under a lock from the collector's
thread) and judges the newest swap that changed the model, in the daemon's loop thread:

- **labelled signal**: an entry of ``n`` labelled angles stands for
  ``n / (n_joints * rate_hz)`` seconds (one prediction labels ``n_joints`` angles, there are
  ``rate_hz`` predictions a second);
- **before**: the entries of the model that ran before the swap, ending at or before the swap
  sample, newest first until they hold ``rollback_window_s`` seconds (whole entries: the
  last one may take it a little past); their error is n-weighted, ``sum(err_sum) / sum(n)``
  degrees. Entries of that model that arrive after the swap (a segment still being written
  at the swap) count too;
- **after**: the entries of the new model (its sha256) ending after the swap; the swap is
  judged once they hold ``rollback_after_s`` seconds, n-weighted the same way;
- **verdict**: ``after > before * (1 + rollback_margin)``: ``rolled_back``, else ``kept``.
  Without any labelled signal before the swap, or with less than ``rollback_after_s`` of it
  (the evidence after must not outweigh the evidence before), the swap is ``not judged``.

A swap replaces the watch of the one before (not judged: superseded); a rollback itself is
not watched (it returns to a model that ran). Pure Python; no numpy, no I/O.
"""

import collections
import threading
from dataclasses import dataclass

#: Entries kept (each ~30 s of signal: hours of them).
MAX_ENTRIES = 4096


@dataclass(frozen=True)
class Verdict:
    """What :meth:`RollbackWatch.poll` decided about a swap.

    ``decision``: ``rolled_back``, ``kept`` or ``not judged``; ``before`` / ``after``: the
    n-weighted mean live errors (degrees, None when there was none); ``before_s`` /
    ``after_s``: the labelled seconds behind them; ``old_sha`` / ``new_sha``: the models;
    ``sample``: the swap; ``why``: one line for the log."""

    decision: str
    before: float | None
    after: float | None
    before_s: float
    after_s: float
    old_sha: str
    new_sha: str
    sample: int
    why: str


@dataclass
class _Swap:
    old_sha: str
    new_sha: str
    sample: int


class RollbackWatch:
    """The live-error entries and the swap being judged (see the module docstring).

    Parameters
    ----------
    after_s, window_s : float
        ``learn.rollback_after_s`` and ``learn.rollback_window_s`` (labelled seconds).
    margin : float
        ``learn.rollback_margin``.
    n_joints : int
    rate_hz : float
        Predictions per second (the running config's ``rate_hz``).
    """

    def __init__(self, after_s, window_s, margin, n_joints, rate_hz):
        self.configure(after_s, window_s, margin, n_joints, rate_hz)
        self._lock = threading.Lock()
        self._entries = collections.deque(maxlen=MAX_ENTRIES)
        self._added = 0  # entries ever added, to poll only when there is something new
        self._seen = 0
        self.pending = None

    def configure(self, after_s, window_s, margin, n_joints, rate_hz):
        """New settings (a reload may change them and the rate)."""
        self.after_s, self.window_s = float(after_s), float(window_s)
        self.margin = float(margin)
        self.angles_per_s = float(n_joints) * float(rate_hz)

    def seconds(self, n):
        """Labelled seconds of ``n`` labelled angles."""
        return n / self.angles_per_s

    # ------------------------------------------------------------------ the collector's side
    def add(self, end, err_sum, n, model_sha256):
        """One segment's live error (any thread)."""
        with self._lock:
            self._entries.append((int(end), float(err_sum), int(n), str(model_sha256)))
            self._added += 1

    def entries(self):
        with self._lock:
            return list(self._entries)

    # ------------------------------------------------------------------ the loop's side
    def swapped(self, old_sha, new_sha, sample):
        """A swap from ``old_sha`` to ``new_sha`` at ``sample``: watch it. Returns
        ``(now, superseded)``: the Verdict on this swap when it cannot be judged at all (no
        labelled signal before it) or None, and the Verdict on the swap it supersedes (the
        one still watched) or None."""
        superseded = None
        if self.pending is not None:
            p = self.pending
            superseded = self._verdict("not judged", p, None, 0.0, None, 0.0,
                                       "superseded by another swap before enough labelled "
                                       "signal of it")
        self.pending = None
        if not any(e[3] == old_sha and e[0] <= sample for e in self.entries()):
            return self._verdict("not judged", _Swap(old_sha, new_sha, sample), None, 0.0,
                                 None, 0.0, "no labelled signal before the swap (no labels, "
                                 "or none reported yet)"), superseded
        self.pending = _Swap(old_sha, new_sha, sample)
        self._seen = -1  # look at once
        return None, superseded

    def cancel(self):
        """Forget the swap being judged (the daemon swapped back by other means)."""
        self.pending = None

    def poll(self):
        """The verdict on the watched swap once it has enough labelled signal after it; None
        while waiting (cheap when no entry arrived since the last call)."""
        p = self.pending
        if p is None or self._added == self._seen:
            return None
        self._seen = self._added
        entries = self.entries()
        after_err = after_n = 0.0
        for end, err, n, sha in entries:
            if sha == p.new_sha and end > p.sample:
                after_err += err
                after_n += n
        after_s = self.seconds(after_n)
        if after_s < self.after_s or after_n <= 0:
            return None
        self.pending = None
        after = after_err / after_n
        before_err = before_n = 0.0
        window_n = self.window_s * self.angles_per_s
        for _end, err, n, _sha in sorted((e for e in entries if e[3] == p.old_sha
                                        and e[0] <= p.sample), reverse=True):
            if before_n >= window_n:
                break
            before_err += err
            before_n += n
        before_s = self.seconds(before_n)
        before = before_err / before_n if before_n > 0 else None
        if before is None or before_s < self.after_s:
            return self._verdict("not judged", p, before, before_s, after, after_s,
                                 f"only {before_s:.0f} s of labelled signal before the swap "
                                 f"(needs {self.after_s:.0f} s)")
        limit = before * (1.0 + self.margin)
        if after > limit:
            return self._verdict("rolled_back", p, before, before_s, after, after_s,
                                 f"live error {after:.2f} deg after the swap > {before:.2f} "
                                 f"deg before x {1 + self.margin:g}")
        return self._verdict("kept", p, before, before_s, after, after_s,
                             f"live error {after:.2f} deg after the swap <= {before:.2f} deg "
                             f"before x {1 + self.margin:g}")

    @staticmethod
    def _verdict(decision, p, before, before_s, after, after_s, why):
        return Verdict(decision, before, after, before_s, after_s, p.old_sha, p.new_sha,
                       p.sample, why)
