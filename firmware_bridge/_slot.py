"""The one-slot request and the writer thread the hardware sinks share.

:class:`SlotSink` keeps the newest request in a single slot (newest wins; a request superseded
before the thread took it counts as ``dropped``): ``write`` stores joint targets, ``safe_pose``
a safe-pose request, and neither waits for the hardware. Its writer thread reopens the link
every ``reopen_s`` while it is down (the request waits in the slot meanwhile), hands each
request to the sink, and wakes the sink after ``_idle_s`` without one so it can keep the hand's
failsafe fed. ``close`` sets the stopping flag, wakes the thread and joins it; the thread then
sends the closing safe pose.

Freshness is the writer thread's business, not the caller's: when no new joint targets have
arrived for ``stale_s`` (the safe-pose timeout, 250 ms by default) the thread sends the safe
pose by itself, whatever the process's main loop is doing (blocked in a read, hung, dying).
Targets that waited longer than ``stale_s`` in the slot (behind a stuck or unplugged port) are
never sent: the safe pose goes instead. The idle message (a heartbeat) only follows fresh
targets, so a hand's own failsafe trips when the targets stop.

A sink may hold requests back (a protocol v2 hand that has not answered the frames already
sent): :meth:`SlotSink._ready` says whether a request can go now. A request that cannot waits
in the slot (newest wins) and goes stale as any other; a safe pose should always be ready.
:meth:`SlotSink._service` runs on the writer thread at every wake-up (reading the hand's
answers, the sink's own timers) and :meth:`SlotSink._next_due` says when it must run next.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod

import numpy as np

from .interface import SinkBase, check_angles
from .protocol.constants import MSG_JOINT_TARGETS, MSG_SAFE_POSE

__all__ = ["SAFE", "TARGETS", "SlotSink"]

logger = logging.getLogger(__name__)

# Request kinds in the slot: the protocol v1 message types, which the serial sink sends as is.
TARGETS = MSG_JOINT_TARGETS
SAFE = MSG_SAFE_POSE


class SlotSink(SinkBase, ABC):
    """A hand sink with a one-slot request (newest wins) and a writer thread.

    A subclass sets ``port`` and ``reopen_s``, starts the thread with :meth:`_start_writer`,
    stops it with :meth:`_stop_writer`, implements the hooks the writer thread calls and sets
    ``_last_tx`` (``time.monotonic()``) whenever something went out.

    Parameters
    ----------
    n_joints : int
        Joint angles per ``write``.
    counters : tuple of str
        The sink's ``stats`` keys; ``dropped``, ``stale_safe_poses`` (safe poses the writer
        sent because the targets stopped) and ``connected`` (0 or 1) are added.
    stale_s : float
        Targets older than this are stale: the writer thread sends the safe pose instead.
    """

    port: str
    reopen_s: float
    _label: str  # names the sink in the error of a write or safe_pose before open

    def __init__(self, n_joints: int, counters: tuple[str, ...], stale_s: float = 0.25) -> None:
        if not (isinstance(stale_s, (int, float)) and math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s must be a positive number of seconds, got {stale_s!r}")
        super().__init__((*counters, "dropped", "stale_safe_poses", "connected"))
        self.stale_s = float(stale_s)
        self._cond = threading.Condition()
        self._pending = np.zeros(n_joints, dtype=np.float64)  # guarded by _cond
        self._kind: int | None = None  # guarded by _cond
        self._stopping = False  # guarded by _cond
        self._targets_at = 0.0  # monotonic time of the newest write(), guarded by _cond
        self._thread: threading.Thread | None = None
        # Owned by the writer thread.
        self._last_tx = 0.0
        self._next_open = 0.0
        self._fresh = False  # the hand holds targets that are not yet stale

    # ------------------------------------------------------------------ public API

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Queue joint targets (degrees, shape (n_joints,)); never blocks, newest wins."""
        a = check_angles(angles_deg, len(self._pending))
        self._check_open()
        with self._cond:
            if self._kind is not None:
                self._bump("dropped")
            self._pending[...] = a
            self._kind = TARGETS
            self._targets_at = time.monotonic()
            self._cond.notify()

    def safe_pose(self) -> None:
        """Queue a go-to-safe-pose request; never blocks, a later ``write`` supersedes it."""
        self._check_open()
        with self._cond:
            if self._kind is not None:
                self._bump("dropped")
            self._kind = SAFE
            self._cond.notify()

    @property
    def connected(self) -> bool:
        """True while the link to the hand is up."""
        return bool(self.stats["connected"])

    # ------------------------------------------------------------------ for subclasses

    def _check_open(self) -> None:
        if self._thread is None:
            raise RuntimeError(f"{self._label} on {self.port} is not open; call open() first")

    def _set_connected(self, value: bool) -> None:
        with self._stats_lock:
            self._stats["connected"] = int(value)

    def _start_writer(self, name: str) -> None:
        """Empty the slot and start the writer thread."""
        with self._cond:
            self._stopping = False
            self._kind = None
        self._fresh = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _stop_writer(self, timeout: float) -> threading.Thread | None:
        """Tell the writer thread to stop and join it for up to ``timeout`` seconds.

        Returns the thread (still alive if it did not stop in time), or None when the sink
        was not open.
        """
        thread = self._thread
        if thread is None:
            return None
        with self._cond:
            self._stopping = True
            self._cond.notify()
        thread.join(timeout)
        self._thread = None
        return thread

    @property
    @abstractmethod
    def _idle_s(self) -> float:
        """After this long without sending, the writer thread calls ``_serve(None)``."""

    #: Whether the idle message also goes out while the hand is in its safe pose (a LEAP
    #: hand's refresh keeps the safe goal under its bus watchdog); a heartbeat must not.
    _idle_when_safe = False

    @abstractmethod
    def _link_up(self) -> bool:
        """True while the port is open (writer thread)."""

    def _drop_link(self) -> None:
        """Close the link after an unexpected error (writer thread); it is reopened later."""

    @abstractmethod
    def _try_open(self) -> bool:
        """(Re)open the port; False, logged, when that failed (writer thread)."""

    @abstractmethod
    def _take_targets(self, angles: np.ndarray) -> None:
        """Copy the slot's joint targets for ``_serve`` (writer thread, under ``_cond``)."""

    @abstractmethod
    def _serve(self, kind: int | None) -> None:
        """Send a TARGETS or SAFE request, or for None the idle message (writer thread)."""

    @abstractmethod
    def _shutdown(self) -> None:
        """Send the closing safe pose once the loop stopped (writer thread)."""

    def _ready(self, kind: int | None) -> bool:
        """Whether a TARGETS or SAFE request, or for None the idle message, may go now
        (writer thread, under ``_cond``). A request that may not waits in the slot."""
        return True

    def _service(self) -> None:
        """The sink's own work at every wake-up of the writer thread, link up (writer
        thread, not under ``_cond``)."""

    def _next_due(self, now: float, blocked: bool) -> float | None:
        """Monotonic time by which :meth:`_service` must run again (None: no need); with
        ``blocked`` a request is waiting for :meth:`_ready` (writer thread, under ``_cond``)."""
        return None

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        while True:
            now = time.monotonic()
            if not self._link_up() and now >= self._next_open:
                if not self._try_open():
                    self._next_open = now + self.reopen_s
            if self._link_up():
                self._service()
            with self._cond:
                if self._stopping:
                    break
                if not self._link_up():
                    # Pending requests stay in the slot until the port is back.
                    self._cond.wait(max(0.0, self._next_open - time.monotonic()))
                    continue
                now = time.monotonic()
                stale = self._stale(now)
                kind = self._kind
                if (kind == TARGETS and stale) or (kind is None and stale):
                    kind = SAFE  # targets that waited too long in the slot are never sent
                if kind is None:
                    due = (
                        (self._fresh or self._idle_when_safe)
                        and now - self._last_tx >= self._idle_s
                        and self._ready(None)
                    )
                    if not due:
                        self._cond.wait(self._wait_s(now))
                        continue
                elif not self._ready(kind):
                    self._cond.wait(self._wait_s(now, blocked=True))
                    continue
                self._kind = None
                if kind == TARGETS:
                    self._take_targets(self._pending)
            if stale and kind == SAFE:
                self._bump("stale_safe_poses")
            self._fresh = kind == TARGETS or (kind is None and self._fresh)
            try:
                self._serve(kind)
            except Exception:  # noqa: BLE001 - the thread that makes the hand safe must live
                logger.exception("%s on %s: unexpected error while sending; reopening the "
                                 "link", self._label, self.port)
                self._drop_link()
                self._next_open = time.monotonic() + self.reopen_s
        self._shutdown()

    def _stale(self, now: float) -> bool:
        """Whether the newest targets are older than ``stale_s`` (under ``_cond``).

        Only while the hand holds targets, or targets wait in the slot: once the safe pose
        went out nothing is stale any more.
        """
        holding = self._fresh or self._kind == TARGETS
        return holding and now - self._targets_at >= self.stale_s

    def _wait_s(self, now: float, blocked: bool = False) -> float | None:
        """How long the writer may sleep: until the idle message, the staleness or the sink's
        own business is due, or (None) until a request or the stop wakes it."""
        due = []
        if (self._fresh or self._idle_when_safe) and not blocked and self._ready(None):
            due.append(self._last_tx + self._idle_s)
        if self._fresh or self._kind == TARGETS:
            due.append(self._targets_at + self.stale_s)
        sink_due = self._next_due(now, blocked)
        if sink_due is not None:
            due.append(sink_due)
        return max(0.0, min(due) - now) if due else None
