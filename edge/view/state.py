"""Snapshots of a running daemon for the view, built in the view server's threads.

Contract: :class:`DaemonState` reads only fields the processing loop sets anyway
(``Pipeline.last_angles``, ``n_predictions``, ``last_prediction_time``, the
:class:`~edge.monitor.Monitor` counters and latency rings, ``Daemon.state``, ``Daemon.safe``);
the loop does no work at all for the view and takes no lock for it (the one lock the view
takes is a hand's own counter lock, for the few reads of ``hand_state()``, below). Values are
read without a lock, so a snapshot may mix counters of two neighbouring predictions, and the
angles (the guard's output buffer) may be caught while the guard writes the next ones; the
next snapshot, a view period later, is whole again. Nothing here is written back.

Snapshot fields (the page and ``/state.json`` read them; ``docs/view.md`` lists them):
``mode`` (``run``), ``joints``, ``hands`` (``{"model": [15 angles] or null}``),
``predictions``, ``pred_per_s``, ``latency`` (``features``/``inference``/``total``:
``p50``/``p99`` ms), ``budget_ms``, ``overruns``, ``dropped``, ``skipped_windows``,
``artifact_windows``, ``stalls``, ``reconnects``, ``sink_errors``, ``system`` (``temp_c``,
``freq_mhz``, ``throttled`` bits, ``throttling`` now, ``throttle_text``), ``cpu_percent``,
``stream`` (``streaming``, ``warming up``, ``stalled``, ``reconnecting``, ``no data``,
``stopped``), ``safe_pose``, ``stale``, ``adapt``, ``learn`` (the decisions log's counts:
``trained``, ``rejected``, ``deployed``, ``rolled_back``, ``skipped``; null before the
daemon's first summary), ``population`` (how many people a
population bundle was trained on, null for a personal one), ``rate_hz``, ``uptime_s``,
``labels`` (null without ``labels.source``; else the label collector's ``source``, ``stream``
``waiting``/``streaming``/``stopped``/``refused``, ``message``, ``labelled_share`` of the kept
windows, ``delay_ms``, ``delay``, ``kept_min``, ``keeping``, ``status``: the summary's words),
``hand`` (what the hand says about itself, :func:`hand_fields`: ``protocol``, ``answering``,
``state``, ``present_deg``, ``unanswered``, ``answer_timeouts``, ``last_answer_age_s``,
``connected``; null for a hand that tells nothing) and, when the hand reports its present
pose in the bundle's joint order, ``hands.present`` (one angle per joint, null for a joint
it does not report), drawn over the commanded hand.  :meth:`DaemonState.trace` gives the
newest angles alone, for the server's history of the traces.

The hand's report comes from ``daemon.sink.hand_state()``, called in the view's threads (the
hand copies a few fields under its own counter lock, held for those reads only); a sink
without the method, one that returns ``{}``, or one that fails gives ``hand: null``.
"""

import collections
import logging
import math
import time

import numpy as np

from edge.monitor import describe_throttled

log = logging.getLogger(__name__)

#: The fields of a hand's report the view shows (``hand_state()``, docs/protocol.md).
HAND_FIELDS = ("protocol", "answering", "state", "present_deg", "unanswered",
               "answer_timeouts", "last_answer_age_s", "connected")

#: Throttling "now" bits of ``vcgencmd get_throttled`` (under-voltage, capped, throttled, soft
#: temperature limit); the bits from 16 on say "since boot".
THROTTLE_NOW_MASK = 0xF


def latency(stats):
    """``{"p50", "p99"}`` in ms of a :class:`~edge.monitor.Stats` ring (None when empty)."""
    v = stats.values().copy()  # the loop keeps writing the ring: work on a copy
    if not v.size:
        return {"p50": None, "p99": None}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": float(p50), "p99": float(p99)}


def system_fields(system):
    bits = system.get("throttled")
    return {"temp_c": system.get("temp_c"), "freq_mhz": system.get("freq_mhz"),
            "throttled": bits,
            "throttling": None if bits is None else bool(bits & THROTTLE_NOW_MASK),
            "throttle_text": describe_throttled(bits)}


def hand_fields(sink, n_joints=None):
    """What the hand says about itself (``sink.hand_state()``), for the snapshot; or None.

    Parameters
    ----------
    sink : object
        The daemon's hand (an :class:`edge.sinks.ResilientSink`, which forwards the inner
        sink's ``hand_state()`` or gives ``{}``), or any object with or without the method.
    n_joints : int, optional
        The bundle's joint count: a ``present_deg`` of another length is left out.

    Returns
    -------
    dict or None
        The :data:`HAND_FIELDS` (missing ones None); None when the hand tells nothing.
    """
    get = getattr(sink, "hand_state", None)
    if get is None:
        return None
    try:
        state = get()
    except Exception as exc:  # noqa: BLE001 - a hand's report never breaks the view
        log.debug("view: hand_state failed: %s", exc)
        return None
    if not state:
        return None
    out = {k: state.get(k) for k in HAND_FIELDS}
    present, age = out["present_deg"], out["last_answer_age_s"]
    try:
        present = None if present is None else [
            None if a is None or not math.isfinite(float(a)) else float(a) for a in present]
    except (TypeError, ValueError):
        present = None
    if present is not None and n_joints is not None and len(present) != n_joints:
        present = None
    out["present_deg"] = present
    try:
        out["last_answer_age_s"] = None if age is None else float(age)
    except (TypeError, ValueError):
        out["last_answer_age_s"] = None
    return out


def labels_fields(collector):
    """The label collector's state for the snapshot (its counters, read without a lock), or
    None without labels."""
    if collector is None:
        return None
    try:
        return collector.state()
    except Exception as exc:  # noqa: BLE001 - the labels' report never breaks the view
        log.debug("view: labels state failed: %s", exc)
        return None


class RateMeter:
    """Events per second over the last ``window_s``, from (time, count) readings."""

    def __init__(self, window_s=2.0):
        self.window_s = window_s
        self._points = collections.deque(maxlen=256)

    def rate(self, now, count):
        pts = self._points
        pts.append((now, count))
        while len(pts) > 2 and now - pts[0][0] > self.window_s:
            pts.popleft()
        t0, c0 = pts[0]
        return (count - c0) / (now - t0) if now - t0 > 0.2 else None


class DaemonState:
    """``snapshot()`` of an :class:`edge.daemon.Daemon` (see the module docstring)."""

    def __init__(self, daemon, clock=time.perf_counter):
        self.daemon = daemon
        self.clock = clock
        self._rate = RateMeter()
        self._t0 = time.monotonic()

    def stream_state(self, now):
        d = self.daemon
        p = d.pipeline
        if d.state in ("stopping", "stopped"):
            return "stopped"
        if d.samples_received == 0:
            return "no data"
        if d.state == "reconnecting":
            return "reconnecting"
        last = p.last_prediction_time
        if last is None:
            return "warming up"
        # stale: more than the stall time, and more than three prediction periods, without one
        if now - last > max(d.stall_s, 3.0 * p.budget_ms / 1000.0):
            return "stalled"
        return "streaming"

    def trace(self):
        """The newest angles (a list) or None: what the view's history keeps (a copy of the
        guard's output, read without a lock like the snapshot's)."""
        angles = self.daemon.pipeline.last_angles
        return None if angles is None else [float(a) for a in angles]

    def __call__(self):
        d = self.daemon
        p, m = d.pipeline, d.monitor
        now = self.clock()
        angles = p.last_angles
        stream = self.stream_state(now)
        joints = list(d.bundle.joints.names)
        hand = hand_fields(getattr(d, "sink", None), len(joints))
        hands = {"model": None if angles is None else [float(a) for a in angles]}
        if hand is not None and hand["present_deg"] is not None:
            hands["present"] = hand["present_deg"]
        return {
            "mode": "run",
            "joints": joints,
            "hands": hands,
            "hand": hand,
            "predictions": int(m.predictions),
            "pred_per_s": self._rate.rate(time.monotonic(), int(m.predictions)),
            "latency": {"features": latency(m.features_ms), "inference": latency(m.inference_ms),
                        "total": latency(m.total_ms)},
            "budget_ms": float(p.budget_ms),
            "overruns": int(m.overruns),
            "dropped": int(m.dropped_samples),
            "skipped_windows": int(m.skipped_windows),
            "artifact_windows": int(m.artifact_windows),
            "stalls": int(m.stalls),
            "reconnects": int(m.reconnects),
            "sink_errors": int(getattr(d.sink, "errors", m.sink_errors)),
            "system": system_fields(m.system),
            "cpu_percent": float(m.cpu_percent),
            "stream": stream,
            "safe_pose": bool(d.safe),
            "stale": stream != "streaming",
            "adapt": p.adapt_state(),
            # the decisions log's counts as of the daemon's last summary (it polls the log)
            "learn": getattr(d, "learn_counts", None),
            "population": len(d.bundle.population) if d.bundle.population else None,
            "rate_hz": float(d.cfg.rate_hz),
            "source": d.source.name,
            "labels": labels_fields(getattr(d, "collector", None)),
            "uptime_s": time.monotonic() - self._t0,
        }
