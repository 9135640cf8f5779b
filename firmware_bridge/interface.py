"""What a robot-hand driver is to the processing loop: the interface every sink implements.

The loop calls ``write`` once per prediction with the 15 joint angles (degrees, interior
angles, a straight finger is about 180 deg) in :data:`JOINT_NAMES` order, already clamped and
rate-limited by the host (:class:`firmware_bridge.safety.JointGuard`). ``write`` and
``safe_pose`` never block: a sink keeps only the newest request and talks to the hardware from
its own thread.

A sink may also offer ``hand_state()``: a plain dict of what the hand last said about itself
(protocol, whether it answers, its state, its present angles), for a live view; it never
blocks. The hardware sinks fill it; :class:`SinkBase` (and :class:`NullSink`) return ``{}``.

The contract itself is the runtime's (:mod:`edge.endpoints.contract`): :class:`HandSink` is its
``Sink`` protocol with counters, and :class:`NullSink` and :func:`check_angles` are the
runtime's own, re-exported here.

This module imports no driver; the drivers (:mod:`.serial_hand`, :mod:`.leap`) import it, and
the factory that builds them from a configuration string is :mod:`.sink`, so imports flow one
way: interface <- drivers <- factory. The joint order is the product's one definition,
:data:`edge.joints.JOINT_NAMES`.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from edge.endpoints.contract import CountingSink, NullSink, Sink, check_angles
from edge.joints import JOINT_NAMES, N_JOINTS

__all__ = [
    "JOINT_NAMES",
    "N_JOINTS",
    "HandError",
    "HandSink",
    "NullSink",
    "SinkBase",
    "check_angles",
]


class HandError(RuntimeError):
    """A hand cannot be used (missing port, motors that do not answer, ...); the message says
    what to check."""


@runtime_checkable
class HandSink(Sink, Protocol):
    """What the processing loop needs from a hand driver: the runtime's sink contract
    (:class:`edge.endpoints.contract.Sink`) and counters.

    Lifecycle: ``open()`` once, then any number of ``write`` / ``safe_pose`` calls, then
    ``close()`` (idempotent). Sinks are also context managers in this package.
    """

    @property
    def stats(self) -> dict[str, int]:
        """Counters: at least ``frames_sent``, ``write_errors`` and ``reopens``."""
        ...


class SinkBase(CountingSink):
    """What every sink in this package shares: counters under a lock, ``hand_state()``
    (``{}`` here: a sink with no hardware) and ``with`` support (the runtime's
    :class:`edge.endpoints.contract.CountingSink`).

    A subclass provides ``open`` and ``close``; ``with sink:`` opens it and closes it again.
    """

    def hand_state(self) -> dict[str, Any]:
        """What the hand last said about itself; nothing here (a sink with no hardware)."""
        return {}
