"""Framed-serial hand driver: protocol v1 or v2 frames over a serial port (USB CDC, UART, pty).

:class:`SerialHandSink` keeps the newest request in a single slot (a bounded queue of size 1,
newest wins) and sends it from a background writer thread, so ``write`` and ``safe_pose``
never wait for the port. While fresh targets flow and nothing was sent for ``heartbeat_s``
it sends a heartbeat; once no new targets have come for ``stale_s`` (the safe-pose timeout) it
sends the safe pose itself and stops heartbeating, so the firmware's 250 ms failsafe trips
too, even when the process's main loop is stuck. When the port fails (unplugged, write
timeout) the thread closes it and tries to reopen it every ``reopen_s``; the newest request
waits in the slot and is sent first after the reconnect (targets that went stale meanwhile
become the safe pose). On ``close`` the safe pose is sent before the port is released.

The port's handling (reopen, discarding queued output so a hand never reads a queue of old
targets) is :mod:`.link`; protocol v2 (the probe at every open, the window of unanswered
frames, the hand's answers) is :mod:`.answers`. Both are parts of the one
:class:`SerialHandSink` class and run on its writer thread; this module holds the sink itself:
its parameters, the requests it serves, the frames it sends, ``hand_state`` and ``close``.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from .._slot import SAFE, TARGETS, SlotSink
from ..interface import N_JOINTS
from ..protocol.constants import MSG_HEARTBEAT, MSG_HELLO, MSG_RESYNC
from ..protocol.framing import next_seq
from ..protocol.v1 import degrees_to_centideg, encode_frame
from ..protocol.v2 import encode_frame_v2, host_clock_ms
from .answers import AnswerSession
from .link import SerialLink

logger = logging.getLogger(__name__)

__all__ = ["SerialHandSink"]


class SerialHandSink(SerialLink, AnswerSession, SlotSink):
    """Drive a hand that speaks the framed serial protocol v1.

    Parameters
    ----------
    port : str
        Serial device, e.g. ``/dev/ttyACM0`` or a stable ``/dev/serial/by-id/...`` link.
    baud : int
        Baud rate (ignored by USB CDC devices, used by UARTs).
    heartbeat_s : float
        Send a heartbeat when no frame went out for this long (0.1 s; keep it well under the
        firmware's 250 ms failsafe).
    reopen_s : float
        Interval between attempts to reopen a failed or missing port.
    write_timeout_s : float
        Longest time one frame may take to leave; a stuck port counts as a write error.
    n_joints : int
        Joints per frame (15, the bundle's joint count).
    close_timeout_s : float
        Longest time ``close`` waits for the writer thread to send the safe pose.
    stale_s : float
        Send the safe pose (and stop heartbeating) when no new targets came for this long
        (the daemon passes ``guard.safe_after_ms``; 0.25 s).
    probe_s : float
        How long a (re)open waits for the hand's answer to its v2 hello before speaking v1.
    reprobes, reprobe_s : int, float
        A v1 hand is probed again this many times, this far apart, after each (re)open.
    max_unanswered : int
        v2: frames on the way without an answer before new requests wait (the safe pose
        never waits).
    answer_timeout_s : float
        v2: the hand is "not answering" when a frame had no answer for this long.
    clock_s : float
        v2: send a hello when nothing went out for this long.
    resync_rtt_s : float
        v2: a frame refused as stale whose answer came back quicker than this triggers a
        resync of the hand's clock baseline (a frame really late takes longer than the
        firmware's 200 ms bound).
    log_every_s : float
        While the hand is not answering, repeat the warning at most this often.

    Notes
    -----
    ``open`` does not fail when the port is missing: the sink logs a warning and keeps trying,
    so a hand plugged in later is picked up. ``connected``, ``stats`` and :meth:`hand_state`
    tell the state; ``stats`` counts frames_sent (targets, heartbeats, safe poses),
    targets_sent, heartbeats_sent, safe_poses_sent, write_errors, open_errors, reopens,
    discards (times queued output was thrown away), dropped (requests superseded before
    sending), stale_safe_poses (safe poses sent because targets stopped), connected (0 or 1),
    and for v2: hellos_sent (probes and clock keep-alives), resyncs_sent, answers,
    stale_refused (frames the hand refused as too old), rejected_by_hand, answer_timeouts,
    read_errors, bad_answers (answer frames that failed a check).
    """

    _label = "serial hand sink"

    def __init__(
        self,
        port: str,
        baud: int = 115200,
        heartbeat_s: float = 0.1,
        reopen_s: float = 0.5,
        write_timeout_s: float = 0.25,
        n_joints: int = N_JOINTS,
        close_timeout_s: float = 2.0,
        stale_s: float = 0.25,
        probe_s: float = 0.1,
        reprobes: int = 5,
        reprobe_s: float = 1.0,
        max_unanswered: int = 2,
        answer_timeout_s: float = 0.5,
        clock_s: float = 0.5,
        resync_rtt_s: float = 0.1,
        log_every_s: float = 10.0,
    ) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a non-empty device path, got {port!r}")
        if not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive integer, got {baud!r}")
        for name, value in (
            ("heartbeat_s", heartbeat_s),
            ("reopen_s", reopen_s),
            ("write_timeout_s", write_timeout_s),
            ("close_timeout_s", close_timeout_s),
            ("probe_s", probe_s),
            ("reprobe_s", reprobe_s),
            ("answer_timeout_s", answer_timeout_s),
            ("clock_s", clock_s),
            ("resync_rtt_s", resync_rtt_s),
            ("log_every_s", log_every_s),
        ):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if not isinstance(n_joints, int) or not 0 < n_joints <= 255:
            raise ValueError(f"n_joints must be in 1..255, got {n_joints!r}")
        if not isinstance(reprobes, int) or reprobes < 0:
            raise ValueError(f"reprobes must be a non-negative integer, got {reprobes!r}")
        if not isinstance(max_unanswered, int) or max_unanswered < 1:
            raise ValueError(f"max_unanswered must be a positive integer, got {max_unanswered!r}")
        self.port = port
        self.baud = baud
        self.heartbeat_s = float(heartbeat_s)
        self.reopen_s = float(reopen_s)
        self.write_timeout_s = float(write_timeout_s)
        self.n_joints = n_joints
        self.close_timeout_s = float(close_timeout_s)
        self.probe_s = float(probe_s)
        self.reprobes = reprobes
        self.reprobe_s = float(reprobe_s)
        self.max_unanswered = max_unanswered
        self.answer_timeout_s = float(answer_timeout_s)
        self.clock_s = float(clock_s)
        self.resync_rtt_s = float(resync_rtt_s)
        self.log_every_s = float(log_every_s)
        super().__init__(
            n_joints,
            (
                "frames_sent",
                "targets_sent",
                "heartbeats_sent",
                "safe_poses_sent",
                "write_errors",
                "open_errors",
                "reopens",
                "discards",
                "hellos_sent",
                "resyncs_sent",
                "answers",
                "stale_refused",
                "rejected_by_hand",
                "answer_timeouts",
                "read_errors",
                "bad_answers",
            ),
            stale_s,
        )
        self._last_t: int | None = None  # guarded by _cond

        # Owned by the writer thread.
        self._seq = 0
        self._tx_angles = np.zeros(n_joints, dtype=np.float64)
        self._tx_cdeg = np.zeros(n_joints, dtype=np.int16)
        self._init_link()
        self._init_answers(n_joints)

    # ------------------------------------------------------------------ public API

    def open(self) -> None:
        """Start the writer thread; it opens the port (and keeps retrying if it cannot)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._next_open = 0.0
        self._start_writer(f"serial-hand:{self.port}")

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Queue joint targets (degrees, shape (n_joints,)); never blocks, newest wins."""
        with self._cond:  # re-entrant: _last_t changes together with the slot
            super().write(t, angles_deg)
            self._last_t = t

    def hand_state(self) -> dict[str, Any]:
        """What the hand last said about itself, as a plain dict (for a live view).

        Returns
        -------
        state : dict
            ``protocol`` (1 or 2; 1 until a hand answered the v2 hello), ``answering``
            (bool, None for a v1 hand), ``state`` (``"tracking"``, ``"safe_pose"``,
            ``"failsafe"``, ``"fault"``, None when not known), ``present_deg`` (list of
            float in the bundle's joint order, None when the hand does not report them),
            ``unanswered`` (frames on the way without an answer), ``answer_timeouts``,
            ``last_answer_age_s`` (None before the first answer), ``connected`` (bool),
            ``stale_refused`` (frames the hand refused as too old).
        """
        now = time.monotonic()
        with self._stats_lock:
            return {
                "protocol": self._hs_protocol,
                "answering": self._hs_answering,
                "state": self._hs_state,
                "present_deg": None if self._hs_present is None else list(self._hs_present),
                "unanswered": self._hs_unanswered,
                "answer_timeouts": self._stats["answer_timeouts"],
                "last_answer_age_s": (
                    None if self._hs_answer_at is None else now - self._hs_answer_at
                ),
                "connected": bool(self._stats["connected"]),
                "stale_refused": self._stats["stale_refused"],
            }

    def close(self) -> None:
        """Send the safe pose, stop the writer thread and release the port (idempotent)."""
        thread = self._stop_writer(self.close_timeout_s)
        if thread is not None and thread.is_alive():
            logger.error(
                "serial hand %s: writer thread did not stop within %.1f s",
                self.port,
                self.close_timeout_s,
            )

    # ------------------------------------------------------------------ writer thread

    @property
    def _idle_s(self) -> float:
        return self.heartbeat_s

    def _send(self, kind: int) -> bool:
        seq = self._seq
        if self._mode == 2:
            joints = None
            if kind == TARGETS:
                joints = degrees_to_centideg(self._tx_angles, out=self._tx_cdeg)
            frame = encode_frame_v2(kind, seq, host_clock_ms(), joints)
        elif kind == TARGETS:
            degrees_to_centideg(self._tx_angles, out=self._tx_cdeg)
            frame = encode_frame(TARGETS, seq, self._tx_cdeg)
        else:
            frame = encode_frame(kind, seq)
        self._seq = next_seq(seq)
        if not self._write_frame(frame):
            return False
        if self._mode == 2:
            self._unanswered[seq] = self._last_tx
            self._publish()
        with self._stats_lock:
            if kind == MSG_HELLO:
                self._stats["hellos_sent"] += 1
                return True
            if kind == MSG_RESYNC:
                self._stats["resyncs_sent"] += 1
                return True
            self._stats["frames_sent"] += 1
            if kind == TARGETS:
                self._stats["targets_sent"] += 1
            elif kind == MSG_HEARTBEAT:
                self._stats["heartbeats_sent"] += 1
            else:
                self._stats["safe_poses_sent"] += 1
        return True
    def _requeue(self, kind: int) -> None:
        # A failed targets/safe-pose frame is still the newest request unless a newer came.
        with self._cond:
            if self._kind is None:
                self._kind = kind
                if kind == TARGETS:
                    self._pending[...] = self._tx_angles

    def _take_targets(self, angles: np.ndarray) -> None:
        self._tx_angles[...] = angles

    def _serve(self, kind: int | None) -> None:
        if kind is None:
            self._send(MSG_HEARTBEAT)
        elif not self._send(kind):
            self._requeue(kind)

    def _shutdown(self) -> None:
        if self._ser is None:
            self._try_open()  # one last attempt so the safe pose can go out
        if self._ser is not None:
            # old targets queued in the OS must not reach the hand after its safe pose
            self._discard(self._ser)
            if self._send_resync() and self._send(SAFE):
                logger.info("serial hand %s: safe pose sent, closing", self.port)
            else:
                logger.error(
                    "serial hand %s: could not send the safe pose within %.2f s; the hand's "
                    "own failsafe (no valid frame for 250 ms) applies",
                    self.port,
                    self.write_timeout_s,
                )
        else:
            logger.warning(
                "serial hand %s: closing without safe pose (port unavailable); the hand's own "
                "failsafe applies",
                self.port,
            )
        self._close_port()

