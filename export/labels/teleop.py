"""Teleoperation during a session: each labelled frame's angles to a robot hand, guarded.

Contract
--------
Each frame's angles go through an :class:`edge.guard.Guard` (limits 0–180°, the interior
angles' whole range; the daemon's speed limit ``guard.max_speed_dps``; safe pose 180°) to
the hand sink (a :class:`edge.sinks.ResilientSink`), as predictions do in the daemon.  A
frame without a hand sends nothing: the hand holds its last pose, and the sink's writer
thread sends the safe pose once no target came for ``guard.safe_after_ms`` (250 ms).
:meth:`Teleop.update` runs in the labelling thread.
"""

import numpy as np

from edge.endpoints.build import open_sink
from edge.guard import Guard
from edge.sinks.resilient import ResilientSink

from .stores import N_JOINTS, SAFE_POSE_DEG

LIMITS_DEG = (0.0, 180.0)


class Teleop:
    """Guarded camera angles to a hand sink (see the module docstring)."""

    def __init__(self, sink, guard):
        self.sink, self.guard = sink, guard
        self.targets = 0
        self.safe_poses = 0

    def update(self, t, angles):
        if np.isfinite(angles).all():
            guarded = self.guard.apply(angles, t)
            self.sink.write(self.targets, guarded)
            self.targets += 1
        elif self.guard.safe_pose_due(t):
            # the sink's writer has gone safe by itself by now; the guard starts from there
            self.safe_poses += 1


def open_teleop(hand, cfg):
    """``(Teleop, its sink)`` for the hand string ``hand`` (``"none"``/empty: ``(None, None)``).

    The sink is made, not opened: the session opens it when it starts.
    """
    if not hand or hand == "none":
        return None, None
    inner = open_sink(hand, bundle=None, config=cfg)
    sink = ResilientSink(inner, cfg.stream.reconnect_min_s, cfg.stream.reconnect_max_s)
    lower, upper = (np.full(N_JOINTS, v) for v in LIMITS_DEG)
    guard = Guard(lower, upper, cfg.guard.max_speed_dps, np.full(N_JOINTS, SAFE_POSE_DEG),
                  cfg.guard.safe_after_ms / 1000.0)
    return Teleop(sink, guard), sink


def guard_settings(cfg):
    """The hand's guard as a session's files record it."""
    return {"limits_deg": list(LIMITS_DEG), "max_speed_dps": cfg.guard.max_speed_dps,
            "safe_pose_deg": SAFE_POSE_DEG}
