"""The endpoint contract: what the daemon needs from a source and from a sink.

A **source** is a :class:`Source`: it delivers chunks of EMG, shape ``(n_channels, n)`` in µV,
and says what it can do through attributes every source has (the defaults here), so the daemon
asks them directly:

- ``paced`` — chunks arrive in real time (a device, a paced replay);
- ``expect(fs, n_channels, check)`` — told what the bundle expects; a source whose stream
  shape is known only once it runs (an LSL inlet) checks it then;
- ``takes_wanted`` / ``wanted`` — a source that polls only as often as the next window needs
  (the armband) is told, before each read, how many samples that is;
- ``stamps`` — per-sample times of the last chunk on the stream's own clock, or None.

A **sink** has ``open()``, ``write(t, angles)`` (never blocks the loop), ``safe_pose()`` and
``close()`` (which sends the safe pose first): the :class:`Sink` protocol. What a sink may
offer beyond that has a default in :class:`BaseSink`: ``hand_state()`` (what a hand that
answers last said, ``{}`` otherwise), ``needs_sample_clock`` / ``use_clock(clock)`` (a sink
that stamps each prediction with its newest sample's time). A sink of another class (a test's
stand-in, a plug-in) gets the same defaults from the daemon's wrapper
(:class:`edge.sinks.resilient.ResilientSink`), so the daemon itself never probes for them.

:class:`NullSink` is the one sink that drops everything (``--hand none``): it checks and
counts what it is given, like every sink of the hand bridge.
"""

import threading
from typing import Protocol, runtime_checkable

import numpy as np

from edge.joints import N_JOINTS


class SourceError(Exception):
    """The source failed (disconnected, SDK error); the daemon reconnects."""


class Source:
    """Base class: a stream of EMG chunks.

    Attributes
    ----------
    fs : float
    n_channels : int
    paced : bool
        True when chunks arrive in real time (a device, or a paced replay).
    finished : bool
        True once a finite source has delivered everything.
    dropped : int
        Samples known to be lost (package-number gaps).
    takes_wanted : bool
        True when the source reads :attr:`wanted` before each read (the armband).
    wanted : int or None
        Samples the next window needs; set by the daemon when :attr:`takes_wanted`.
    stamps : ndarray or None
        Per-sample times of the last chunk on the stream's clock (an LSL inlet), else None.
    """

    fs = 500.0
    n_channels = 8
    paced = True
    name = "source"
    takes_wanted = False
    wanted = None
    stamps = None
    #: What to check when the source never delivers a sample (said in the log).
    no_data_hint = "check that the source is connected and streaming"

    def __init__(self):
        self.finished = False
        self.dropped = 0
        self._gap = False
        self._empty = np.zeros((self.n_channels, 0))

    def start(self):
        """Connect and start streaming."""

    def stop(self):
        """Stop streaming and release the device; idempotent."""

    def read(self):
        """The samples that arrived since the last call, shape (n_channels, n).

        Waits briefly (a few ms) when nothing is there, so a caller's loop does not
        spin; returns an empty chunk rather than blocking for long.
        """
        raise NotImplementedError

    def expect(self, fs, n_channels, check=None):
        """What the bundle expects; ``check(fs, n_channels)`` raises with the bundle's words.

        The daemon checks :attr:`fs` and :attr:`n_channels` itself right after this; a source
        that learns its shape only when it runs keeps ``check`` for then.
        """

    def take_gap(self):
        """True once after samples were lost: the next chunk does not follow the last one."""
        gap, self._gap = self._gap, False
        return gap

    def reconnect(self):
        self.stop()
        self.start()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()


@runtime_checkable
class Sink(Protocol):
    """What the processing loop needs from any sink (a hand, an observer)."""

    def open(self) -> None:
        """Connect; a failure raises and is retried by the daemon's wrapper."""

    def write(self, t: int, angles: np.ndarray) -> None:
        """Queue guarded joint targets (degrees, the bundle's joint order); never blocks."""

    def safe_pose(self) -> None:
        """Request the safe pose; never blocks."""

    def close(self) -> None:
        """Send the safe pose, then release what was opened; safe to call twice."""


class BaseSink:
    """The defaults of the optional parts of the sink contract, for sinks to inherit (the four
    methods of :class:`Sink` are each sink's own)."""

    #: True for a sink that wants :class:`edge.sinks.clock.SampleClock` (LSL stamps).
    needs_sample_clock = False

    # open, write, safe_pose and close have no default: a hand that does not say how it goes
    # to its safe pose must fail loudly, not do nothing

    def hand_state(self):
        """What the hand last said about itself (``docs/protocol.md``); ``{}``: nothing."""
        return {}

    def use_clock(self, clock):
        """Take the daemon's sample clock (only called when :attr:`needs_sample_clock`)."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


def check_angles(angles_deg, n_joints=N_JOINTS):
    """Validate the ``angles`` argument of ``Sink.write``.

    Returns
    -------
    angles : ndarray, shape (n_joints,)
        The input as an array (no copy when it already is one).

    Raises
    ------
    ValueError
        Wrong shape or a non-finite value (the guard upstream must have removed those).
    """
    a = np.asarray(angles_deg)
    if a.shape != (n_joints,):
        raise ValueError(f"angles_deg must have shape ({n_joints},), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise ValueError(f"angles_deg must be finite; non-finite at joints {bad}")
    return a


class CountingSink(BaseSink):
    """A sink with counters under a lock (:attr:`stats` returns a copy).

    Parameters
    ----------
    counters : tuple of str
    """

    def __init__(self, counters):
        self._stats_lock = threading.Lock()
        self._stats = dict.fromkeys(counters, 0)  # guarded by _stats_lock

    @property
    def stats(self):
        """A copy of the counters."""
        with self._stats_lock:
            return dict(self._stats)

    def _bump(self, key, n=1):
        with self._stats_lock:
            self._stats[key] += n


class NullSink(CountingSink):
    """A sink with no hardware (``--hand none``): checks and counts what it is given.

    Parameters
    ----------
    n_joints : int, optional
        The angles each write must hold (``--hand none`` gives the bundle's joint count);
        None: as many as the first write holds.

    Attributes
    ----------
    last_angles_deg : ndarray, shape (n_joints,) or None
        The newest angles written.
    """

    name = "none"

    def __init__(self, n_joints=None):
        super().__init__(("frames_sent", "targets_sent", "safe_poses_sent", "write_errors",
                          "reopens"))
        self.n_joints = None if n_joints is None else int(n_joints)
        self.last_angles_deg = None  # guarded by _stats_lock
        self._open = False

    def open(self):
        """Start accepting writes."""
        self._open = True

    def write(self, t, angles):
        """Record ``angles`` after :func:`check_angles`."""
        if self.n_joints is None:
            self.n_joints = int(np.size(angles))
        a = check_angles(angles, self.n_joints)
        with self._stats_lock:
            if self.last_angles_deg is None:
                self.last_angles_deg = np.empty(self.n_joints, dtype=np.float64)
            self.last_angles_deg[...] = a
            self._stats["frames_sent"] += 1
            self._stats["targets_sent"] += 1

    def safe_pose(self):
        """Count a safe-pose request."""
        with self._stats_lock:
            self._stats["frames_sent"] += 1
            self._stats["safe_poses_sent"] += 1

    def close(self):
        """Count the closing safe pose once."""
        if self._open:
            self._open = False
            self.safe_pose()
