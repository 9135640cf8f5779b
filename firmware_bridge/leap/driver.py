"""LEAP Hand driver: 16 Dynamixel XC330 motors over protocol 2.0 (``dynamixel-sdk``).

``open`` connects and configures the motors (:mod:`.bus` lists the start-up steps).

Goal positions then go out as one Sync Write (address 116, 4 bytes per motor) from a
background thread: ``write`` only stores the newest request (newest wins) and never blocks.
The thread re-sends the last goal every ``refresh_s`` (a quarter of the watchdog period) so
the watchdog only fires when this process really stops. When no new targets came for
``stale_s`` (the safe-pose timeout) the thread itself makes the safe pose the goal, whatever
the main loop does, and from then on refreshes that goal. After a bus error (U2D2 unplugged) it
reconnects every ``reopen_s`` and configures the motors again (torque stays on when the motors
kept their operating mode). ``close`` sends the safe pose, waits ``close_settle_s`` for the hand
to open, then turns the torque off (``torque_off_on_exit``) or disarms the watchdog so the
motors keep holding the safe pose.

Every ``present_s`` the thread also reads the motors' present position (address 132, one
Sync Read) and maps it back to the bundle's joint angles through the mapping, for
:meth:`LeapHandSink.hand_state`; a read that fails is counted, never a reason to reconnect.

The Dynamixel exchanges are :mod:`.bus`, the control table :mod:`.registers`; both are parts
of this sink, which holds its parameters, the requests it serves and ``hand_state``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .._slot import SAFE, TARGETS, SlotSink
from ..interface import N_JOINTS
from ..mapping import N_LEAP_JOINTS, LeapMapping
from .bus import DynamixelBus, LeapHandError, bus_errors, load_sdk
from .registers import ADDR_BUS_WATCHDOG, ADDR_TORQUE_ENABLE, WATCHDOG_UNIT_MS, watchdog_units

logger = logging.getLogger(__name__)

__all__ = ["LeapHandSink"]


class LeapHandSink(DynamixelBus, SlotSink):
    """Drive a LEAP Hand from the 15 human joint angles.

    Parameters
    ----------
    port : str
        U2D2 serial device; prefer the stable ``/dev/serial/by-id/usb-FTDI_...`` link.
    baud : int
        Bus baud rate, 4,000,000 on a LEAP Hand; one of the rates the Dynamixel SDK accepts.
    mapping : LeapMapping or mapping, optional
        Human-to-LEAP mapping, or a dict for :meth:`LeapMapping.from_dict`; the authors'
        mapping by default. Its safe pose is the pose ``safe_pose`` and ``close`` go to.
    torque_off_on_exit : bool
        Turn the torque off after the closing safe pose (the hand goes limp) instead of
        holding the safe pose.
    watchdog_ms : float
        Bus watchdog period (20 ms units, up to 2540 ms; 0 disables it).
    current_ma : int
        Goal current in mA (XC330: 1 mA per unit), the force limit in mode 5.
    p_gain, i_gain, d_gain : int
        Position PID gains; ``p_gain`` is multiplied by ``side_gain_scale`` on joints 0, 4, 8.
    side_gain_scale : float
    refresh_s : float, optional
        Re-send the last goal after this long without a new one (a quarter of the watchdog by
        default, 0.1 s without a watchdog).
    reopen_s : float
        Interval between reconnect attempts after a bus error.
    close_settle_s : float
        Time between the closing safe pose and the torque off.
    ids : sequence of int
        Motor ids in LEAP joint order (0..15).
    stale_s : float
        Make the safe pose the goal when no new targets came for this long (0.25 s; the
        daemon passes ``guard.safe_after_ms``).
    present_s : float
        Read the present position this often (one Sync Read of the 16 motors); 0 never.

    Notes
    -----
    ``stats`` counts frames_sent (sync writes), targets_sent, refreshes_sent, safe_poses_sent,
    write_errors, reopens, dropped, stale_safe_poses, connected (0 or 1), present_reads and
    present_read_errors (Sync Reads of the present position that failed).
    """

    _label = "LEAP hand"

    def __init__(
        self,
        port: str,
        baud: int = 4_000_000,
        mapping: LeapMapping | Mapping[str, Any] | None = None,
        torque_off_on_exit: bool = True,
        watchdog_ms: float = 200,
        current_ma: int = 350,
        p_gain: int = 600,
        i_gain: int = 0,
        d_gain: int = 200,
        side_gain_scale: float = 0.75,
        refresh_s: float | None = None,
        reopen_s: float = 0.5,
        close_settle_s: float = 0.3,
        ids: Sequence[int] = tuple(range(N_LEAP_JOINTS)),
        stale_s: float = 0.25,
        present_s: float = 0.2,
    ) -> None:
        sdk = load_sdk()
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a non-empty device path, got {port!r}")
        if not isinstance(baud, int) or sdk.PortHandler(port).getCFlagBaud(baud) <= 0:
            raise ValueError(
                f"baud={baud!r} is not a rate the Dynamixel SDK supports: 9600, 19200, 38400, "
                "57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, "
                "2000000, 2500000, 3000000, 3500000, 4000000"
            )
        if mapping is None:
            mapping = LeapMapping.authors_default()
        elif not isinstance(mapping, LeapMapping):
            mapping = LeapMapping.from_dict(mapping)
        ids = tuple(int(i) for i in ids)
        if len(ids) != N_LEAP_JOINTS or len(set(ids)) != N_LEAP_JOINTS:
            raise ValueError(f"ids must be {N_LEAP_JOINTS} distinct motor ids, got {ids}")
        if any(not 0 <= i <= 252 for i in ids):
            raise ValueError(f"motor ids must be in 0..252, got {ids}")
        for name, value, hi in (
            ("current_ma", current_ma, 2352),
            ("p_gain", p_gain, 16383),
            ("i_gain", i_gain, 16383),
            ("d_gain", d_gain, 16383),
        ):
            if not isinstance(value, int) or not 0 <= value <= hi:
                raise ValueError(f"{name}={value!r} must be an integer in 0..{hi}")
        if not 0 < side_gain_scale <= 1:
            raise ValueError(f"side_gain_scale={side_gain_scale!r} must be in (0, 1]")
        self._watchdog_units = watchdog_units(watchdog_ms)
        if refresh_s is None:
            refresh_s = self._watchdog_units * WATCHDOG_UNIT_MS / 4000.0 or 0.1
        for name, value in (("refresh_s", refresh_s), ("reopen_s", reopen_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive number of seconds")
        if self._watchdog_units and refresh_s * 1000 >= self._watchdog_units * WATCHDOG_UNIT_MS:
            raise ValueError(
                f"refresh_s={refresh_s} must be shorter than the watchdog "
                f"({self._watchdog_units * WATCHDOG_UNIT_MS} ms)"
            )
        if not (math.isfinite(close_settle_s) and close_settle_s >= 0):
            raise ValueError(f"close_settle_s={close_settle_s!r} must be >= 0 seconds")
        if not (isinstance(present_s, (int, float)) and math.isfinite(present_s)
                and present_s >= 0):
            raise ValueError(f"present_s={present_s!r} must be >= 0 seconds (0: never read)")

        self.port = port
        self.baud = baud
        self.mapping = mapping
        self.torque_off_on_exit = bool(torque_off_on_exit)
        self.current_ma = current_ma
        self.p_gain = p_gain
        self.i_gain = i_gain
        self.d_gain = d_gain
        self.side_gain_scale = float(side_gain_scale)
        self.refresh_s = float(refresh_s)
        self.reopen_s = float(reopen_s)
        self.close_settle_s = float(close_settle_s)
        self.ids = ids
        self.present_s = float(present_s)

        self._sdk = sdk
        self._packet = sdk.PacketHandler(2.0)
        self._port: Any = None
        self._sync: Any = None
        self._safe_counts = mapping.safe_pose_counts()
        self._goal = self._safe_counts.copy()  # owned by the writer thread after open()
        self._goal_bytes = [[0, 0, 0, 0] for _ in range(N_LEAP_JOINTS)]
        super().__init__(
            N_JOINTS,
            (
                "frames_sent",
                "targets_sent",
                "refreshes_sent",
                "safe_poses_sent",
                "write_errors",
                "reopens",
                "present_reads",
                "present_read_errors",
            ),
            stale_s,
        )
        self._reader: Any = None  # GroupSyncRead of the present position (writer thread)
        self._next_read = 0.0
        # the human joint each LEAP joint reports (the first LEAP joint driven by it)
        self._present_src: list[tuple[int, int, float, float]] = []
        for j, jm in enumerate(mapping.joints):
            if jm.source is not None and jm.scale != 0 and all(
                    jm.source != src for src, *_ in self._present_src):
                self._present_src.append((jm.source, j, jm.scale, jm.offset_rad))
        # what hand_state() reports, guarded by _stats_lock
        self._hs_present: list[float | None] | None = None
        self._hs_read_at: float | None = None
        self._hs_read_ok: bool | None = None

    # ------------------------------------------------------------------ public API

    def open(self) -> None:
        """Connect, configure the 16 motors and start streaming.

        Raises
        ------
        LeapHandError
            The port is missing or cannot be opened, or motors do not answer (ids named), or
            a motor rejects a setting.
        """
        if self._thread is not None:
            return
        self._port = self._connect()
        try:
            self._configure(first=True)
        except bus_errors() as exc:
            self._close_port()
            raise LeapHandError(f"LEAP hand {self.port}: bus failed during startup: {exc}") from exc
        except BaseException:
            self._close_port()
            raise
        self._last_tx = time.monotonic()
        self._start_writer(f"leap:{self.port}")
        logger.info("LEAP hand on %s at %d baud: torque on, streaming", self.port, self.baud)

    def close(self) -> None:
        """Safe pose, optional torque off, release the port. Idempotent."""
        thread = self._stop_writer(5.0)
        if thread is None:
            return
        if thread.is_alive():
            logger.error("LEAP hand %s: writer thread did not stop; port left as is", self.port)
            return
        if self._port is not None:
            if self.close_settle_s:
                time.sleep(self.close_settle_s)
            if self.torque_off_on_exit:
                self._sync_write_byte(ADDR_TORQUE_ENABLE, 0, "torque off")
            elif self._watchdog_units:
                self._sync_write_byte(ADDR_BUS_WATCHDOG, 0, "watchdog off")
        self._close_port()

    def hand_state(self) -> dict[str, Any]:
        """What the motors last said, as a plain dict (for a live view).

        Returns
        -------
        state : dict
            ``protocol`` (``"dynamixel"``), ``answering`` (whether the last read of the
            present position succeeded; None before the first, or with ``present_s=0``),
            ``state`` (``"tracking"`` while fresh targets are the goal, ``"safe_pose"``
            otherwise, None while disconnected), ``present_deg`` (the present position in
            the bundle's joint order and degrees through the mapping; an entry is None for a
            joint the mapping drives no motor with, e.g. the pinky), ``unanswered`` (0),
            ``answer_timeouts`` (failed reads), ``last_answer_age_s`` (since the last
            successful read, None before it), ``connected`` (bool).
        """
        now = time.monotonic()
        with self._stats_lock:
            connected = bool(self._stats["connected"])
            return {
                "protocol": "dynamixel",
                "answering": self._hs_read_ok,
                "state": None if not connected else ("tracking" if self._fresh else "safe_pose"),
                "present_deg": None if self._hs_present is None else list(self._hs_present),
                "unanswered": 0,
                "answer_timeouts": self._stats["present_read_errors"],
                "last_answer_age_s": None if self._hs_read_at is None else now - self._hs_read_at,
                "connected": connected,
            }

    @property
    def goal_counts(self) -> np.ndarray:
        """A copy of the last goal positions sent, ndarray of int64, shape (16,)."""
        return self._goal.copy()


    # ------------------------------------------------------------------ writer thread

    @property
    def _idle_s(self) -> float:
        return self.refresh_s

    # The refresh re-sends the current goal, which after stale targets is the safe pose: it
    # keeps the motors moving to it under the bus watchdog.
    _idle_when_safe = True

    def _link_up(self) -> bool:
        return self._port is not None

    def _try_open(self) -> bool:
        try:
            self._port = self._connect()
            self._configure(first=False)
        except (LeapHandError, *bus_errors()) as exc:
            logger.debug("LEAP hand %s: reconnect failed: %s", self.port, exc)
            self._close_port()
            return False
        self._bump("reopens")
        logger.info("LEAP hand %s: reconnected and configured", self.port)
        return True

    def _next_due(self, now: float, blocked: bool) -> float | None:
        return self._next_read if self.present_s else None

    def _service(self) -> None:
        now = time.monotonic()
        if not self.present_s or now < self._next_read or self._reader is None:
            return
        self._next_read = now + self.present_s
        present = self._read_present()
        with self._stats_lock:
            self._hs_read_ok = present is not None
            if present is None:
                self._stats["present_read_errors"] += 1
                return
            self._stats["present_reads"] += 1
            self._hs_present = present
            self._hs_read_at = time.monotonic()
    def _take_targets(self, angles: np.ndarray) -> None:
        self.mapping.to_counts(angles, out=self._goal)

    def _serve(self, kind: int | None) -> None:
        if kind == SAFE:
            self._goal[...] = self._safe_counts
        if self._sync_write_goal():
            key = {None: "refreshes_sent", TARGETS: "targets_sent", SAFE: "safe_poses_sent"}
            with self._stats_lock:
                self._stats["frames_sent"] += 1
                self._stats[key[kind]] += 1
        # On a failure self._goal keeps the request; the reconnect writes it first.

    def _shutdown(self) -> None:
        if self._port is not None:
            self._goal[...] = self._safe_counts
            if self._sync_write_goal():
                self._bump("frames_sent")
                self._bump("safe_poses_sent")
