"""Framed-serial hand driver: protocol v1 frames over a serial port (USB CDC, UART, pty).

:class:`SerialHandSink` keeps the newest request in a single slot (a bounded queue of size 1,
newest wins) and sends it from a background writer thread, so ``write`` and ``safe_pose``
never wait for the port. While fresh targets flow and nothing was sent for ``heartbeat_s``
it sends a heartbeat; once no new targets have come for ``stale_s`` (the safe-pose timeout) it
sends the safe pose itself and stops heartbeating, so the firmware's 250 ms failsafe trips
too, even when the process's main loop is stuck. When the port fails (unplugged, write
timeout) the thread closes it and tries to reopen it every ``reopen_s``; the newest request
waits in the slot and is sent first after the reconnect (targets that went stale meanwhile
become the safe pose). On ``close`` the safe pose is sent before the port is released.

A hand never reads a queue of old targets: output still waiting in the operating system is
discarded (``reset_output_buffer``) after a write timeout or error, on every (re)open, before
the closing safe pose, and before a frame whenever more than two frames are still queued; each
discard is followed by a lone 0x00 so the receiver drops the frame it may have been cut in.
Bytes the hand's side has already received (its own receive buffer; 4 KiB on a
pseudo-terminal) are beyond the sender's reach.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ._slot import SAFE, TARGETS, SlotSink
from .interface import N_JOINTS
from .protocol import MSG_HEARTBEAT, degrees_to_centideg, encode_frame, next_seq

logger = logging.getLogger(__name__)

__all__ = ["SerialHandSink"]


def _open_serial(port: str, baud: int, write_timeout_s: float) -> Any:
    import serial  # pyserial; imported here so the package imports without it

    return serial.Serial(
        port=port,
        baudrate=baud,
        timeout=0,
        write_timeout=write_timeout_s,
        exclusive=True,
    )


class SerialHandSink(SlotSink):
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

    Notes
    -----
    ``open`` does not fail when the port is missing: the sink logs a warning and keeps trying,
    so a hand plugged in later is picked up. ``connected`` and ``stats`` tell the state;
    ``stats`` counts frames_sent, targets_sent, heartbeats_sent, safe_poses_sent, write_errors,
    open_errors, reopens, discards (times queued output was thrown away), dropped (requests
    superseded before sending), stale_safe_poses (safe poses sent because targets stopped),
    connected (0 or 1).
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
        ):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if not isinstance(n_joints, int) or not 0 < n_joints <= 255:
            raise ValueError(f"n_joints must be in 1..255, got {n_joints!r}")
        self.port = port
        self.baud = baud
        self.heartbeat_s = float(heartbeat_s)
        self.reopen_s = float(reopen_s)
        self.write_timeout_s = float(write_timeout_s)
        self.n_joints = n_joints
        self.close_timeout_s = float(close_timeout_s)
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
            ),
            stale_s,
        )
        self._last_t: int | None = None  # guarded by _cond

        # Owned by the writer thread.
        self._ser: Any = None
        self._seq = 0
        self._tx_angles = np.zeros(n_joints, dtype=np.float64)
        self._tx_cdeg = np.zeros(n_joints, dtype=np.int16)
        self._opened_once = False
        self._warned_down = False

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

    def _link_up(self) -> bool:
        return self._ser is not None

    def _try_open(self) -> bool:
        import serial

        try:
            ser = _open_serial(self.port, self.baud, self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._bump("open_errors")
            if not self._warned_down:
                logger.warning(
                    "serial hand %s: cannot open (%s); retrying every %.2f s",
                    self.port,
                    exc,
                    self.reopen_s,
                )
                self._warned_down = True
            else:
                logger.debug("serial hand %s: reopen failed: %s", self.port, exc)
            return False
        self._discard(ser)  # nothing queued before this session may reach the hand
        try:
            ser.write(b"\x00")  # receiver drops any partial frame
        except (serial.SerialException, OSError) as exc:
            logger.debug("serial hand %s: flush byte failed: %s", self.port, exc)
            self._close_port()
            self._bump("open_errors")
            return False
        self._ser = ser
        self._warned_down = False
        self._last_tx = time.monotonic()
        if self._opened_once:
            self._bump("reopens")
            logger.info("serial hand %s: reconnected", self.port)
        else:
            logger.info("serial hand %s: open at %d baud", self.port, self.baud)
        self._opened_once = True
        self._set_connected(True)
        return True

    def _discard(self, ser: Any) -> bool:
        """Throw away output the OS still holds for the port; False if the port refused."""
        import termios

        import serial

        try:
            ser.reset_output_buffer()
        except (serial.SerialException, OSError, ValueError, termios.error) as exc:
            logger.debug("serial hand %s: discarding queued output failed: %s", self.port, exc)
            return False
        self._bump("discards")
        return True

    def _backlog(self) -> int:
        """Bytes the OS still holds for the port (0 where the driver cannot tell)."""
        try:
            return int(self._ser.out_waiting or 0)
        except Exception:  # noqa: BLE001 - a driver without TIOCOUTQ: no backlog known
            return 0

    def _drop_link(self) -> None:
        self._close_port()

    def _close_port(self) -> None:
        import serial

        ser, self._ser = self._ser, None
        self._set_connected(False)
        if ser is None:
            return
        try:
            ser.close()
        except (serial.SerialException, OSError) as exc:
            logger.debug("serial hand %s: close failed: %s", self.port, exc)

    def _send(self, kind: int) -> bool:
        import serial

        if kind == TARGETS:
            degrees_to_centideg(self._tx_angles, out=self._tx_cdeg)
            frame = encode_frame(TARGETS, self._seq, self._tx_cdeg)
        else:
            frame = encode_frame(kind, self._seq)
        self._seq = next_seq(self._seq)
        if self._backlog() > 2 * len(frame) and self._discard(self._ser):
            frame = b"\x00" + frame  # the frame being sent may have been cut: resynchronise
        try:
            written = self._ser.write(frame)
            if written is not None and written != len(frame):
                raise serial.SerialException(f"short write: {written} of {len(frame)} bytes")
        except (serial.SerialException, OSError) as exc:
            self._bump("write_errors")
            logger.warning(
                "serial hand %s: write failed (%s); reopening every %.2f s",
                self.port,
                exc,
                self.reopen_s,
            )
            self._warned_down = True
            self._discard(self._ser)  # what is queued is old by the time the port moves again
            self._close_port()
            self._next_open = time.monotonic() + self.reopen_s
            return False
        self._last_tx = time.monotonic()
        with self._stats_lock:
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

    def _send_resync(self) -> bool:
        """A lone 0x00 after a discard: the receiver drops the frame it may be inside."""
        import serial

        if self._ser is None:
            return False
        try:
            self._ser.write(b"\x00")
        except (serial.SerialException, OSError):
            self._close_port()
            return False
        return True
