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

A hand never reads a queue of old targets: output still waiting in the operating system is
discarded (``reset_output_buffer``) after a write timeout or error, on every (re)open, before
the closing safe pose, and before a frame whenever more than two frames are still queued; each
discard is followed by a lone 0x00 so the receiver drops the frame it may have been cut in.
Bytes the hand's side has already received are beyond the sender's reach: on a pseudo-terminal
(and USB CDC) they leave the output queue at once, so ``out_waiting`` stays 0 and a v1 hand
that stops reading gets everything sent meanwhile, up to the 20 KiB a pty holds (10 s of a
50 Hz stream; measured in ``docs/protocol.md``). Protocol v2 bounds their age instead.

Protocol v2 (a hand that answers, see ``docs/protocol.md``): at every (re)open the sink sends
a v2 hello and waits up to ``probe_s`` for an answer, sending nothing else meanwhile. A hand
that answers is driven in v2; one that does not is driven in v1, and is probed again every
``reprobe_s`` a few times (``reprobes``) so a board that was still booting is found; the probe
never takes a sequence number from a v1 hand. In v2 at most ``max_unanswered`` frames are
on the way unanswered; newer requests wait in the slot (newest wins, and targets still go
stale there), except the safe pose, which always goes out. When the oldest frame has had no
answer for ``answer_timeout_s`` the hand is "not answering": counted (``answer_timeouts``),
logged once and then every ``log_every_s``, and the frames on the way are given up so the
newest request can go (the hand's side refuses the old ones it may still read: each carries
the host's clock). An answer that refuses a frame as stale although it came back within
``resync_rtt_s`` means the hand's clock baseline is off (another host, a drifting clock): the
sink sends a resync. While idle the sink sends a hello every ``clock_s`` so the hand's
baseline follows the clocks' drift and :meth:`SerialHandSink.hand_state` stays current.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ._slot import SAFE, TARGETS, SlotSink
from .interface import N_JOINTS
from .protocol import (
    MSG_HEARTBEAT,
    MSG_HELLO,
    MSG_RESYNC,
    RESULT_REJECTED,
    RESULT_STALE,
    STATE_NAMES,
    AnswerReader,
    degrees_to_centideg,
    encode_frame,
    encode_frame_v2,
    host_clock_ms,
    next_seq,
)

logger = logging.getLogger(__name__)

__all__ = ["SerialHandSink"]

_PROBING = 0  # mode while the hello of this session waits for an answer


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
        self._ser: Any = None
        self._seq = 0
        self._tx_angles = np.zeros(n_joints, dtype=np.float64)
        self._tx_cdeg = np.zeros(n_joints, dtype=np.int16)
        self._opened_once = False
        self._warned_down = False
        # protocol v2 (writer thread)
        self._mode = _PROBING  # _PROBING, 1 or 2
        self._probe_until = 0.0
        self._hello_seq: int | None = None
        self._reprobes_left = 0
        self._reprobe_at = 0.0
        self._answers = AnswerReader(max_joints=n_joints)
        self._bad_answers_seen = 0
        self._unanswered: dict[int, float] = {}  # seq -> monotonic send time, oldest first
        self._resync_due = False
        self._warned_at = 0.0
        self._silent_since = 0.0
        # what hand_state() reports, guarded by _stats_lock
        self._hs_protocol = 1
        self._hs_answering: bool | None = None
        self._hs_state: str | None = None
        self._hs_present: list[float] | None = None
        self._hs_answer_at: float | None = None
        self._hs_unanswered = 0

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

    def _link_up(self) -> bool:
        return self._ser is not None

    def _try_open(self) -> bool:
        import termios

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
            try:
                ser.close()  # not yet self._ser
            except (serial.SerialException, OSError):
                pass
            self._bump("open_errors")
            return False
        try:
            ser.reset_input_buffer()  # answers of an earlier session are not this one's
        except (serial.SerialException, OSError, ValueError, termios.error) as exc:
            logger.debug("serial hand %s: discarding queued input failed: %s", self.port, exc)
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
        self._start_probe()
        return self._ser is not None  # the hello's write may have failed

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

    def _write_frame(self, frame: bytes) -> bool:
        """Write one frame (after a discard when output piles up); False after a failure,
        which closes the port for a reopen."""
        import serial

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
        return True

    # ------------------------------------------------------------------ protocol v2

    def _start_probe(self) -> None:
        """Send the v2 hello of a new session; until it is answered (or ``probe_s``
        passed) nothing else goes out."""
        self._answers.reset()
        self._unanswered.clear()
        self._resync_due = False
        self._mode = _PROBING
        self._reprobes_left = self.reprobes
        self._send_hello()
        self._probe_until = time.monotonic() + self.probe_s
        self._publish()

    def _send_hello(self) -> None:
        """A v2 hello with the next sequence number, which it does not take: a v1 hand
        rejects it (version) and sees no gap."""
        self._hello_seq = self._seq
        if self._write_frame(encode_frame_v2(MSG_HELLO, self._seq, host_clock_ms())):
            self._bump("hellos_sent")

    def _ready(self, kind: int | None) -> bool:
        if self._mode == _PROBING:
            return False
        if self._mode == 1 or kind == SAFE:
            return True
        return len(self._unanswered) < self.max_unanswered

    def _next_due(self, now: float, blocked: bool) -> float | None:
        if self._mode == _PROBING:
            return min(self._probe_until, now + 0.005)
        if self._mode == 1:
            return self._reprobe_at if self._reprobes_left else None
        due = [self._last_tx + self.clock_s]
        if self._unanswered:
            oldest = next(iter(self._unanswered.values()))
            due += [oldest + self.answer_timeout_s, now + 0.01]  # poll the answers
        return min(due)

    def _service(self) -> None:
        now = time.monotonic()
        if self._mode != 1 or self._reprobes_left:
            self._read_answers(now)
        if self._ser is None:
            return
        if self._mode == _PROBING:
            if now >= self._probe_until:
                self._mode = 1
                self._reprobe_at = now + self.reprobe_s
                logger.info("serial hand %s: no answer to the v2 hello within %.2f s; "
                            "speaking protocol v1", self.port, self.probe_s)
                self._publish()
            return
        if self._mode == 1:
            if self._reprobes_left and now >= self._reprobe_at:
                self._reprobes_left -= 1
                self._reprobe_at = now + self.reprobe_s
                self._send_hello()
            return
        if self._unanswered:
            oldest = next(iter(self._unanswered.values()))
            if now - oldest >= self.answer_timeout_s:
                self._answer_timeout(now)
        if len(self._unanswered) >= self.max_unanswered:
            return
        if self._resync_due:
            self._resync_due = False
            self._send(MSG_RESYNC)
        elif now - self._last_tx >= self.clock_s:
            self._send(MSG_HELLO)

    def _read_answers(self, now: float) -> None:
        import serial

        try:
            data = self._ser.read(4096)
        except (serial.SerialException, OSError) as exc:
            self._bump("read_errors")
            logger.debug("serial hand %s: reading answers failed: %s", self.port, exc)
            return
        if not data:
            return
        for answer in self._answers.feed(data):
            self._on_answer(answer, now)
        if self._answers.bad_frames != self._bad_answers_seen:
            self._bump("bad_answers", self._answers.bad_frames - self._bad_answers_seen)
            self._bad_answers_seen = self._answers.bad_frames

    def _on_answer(self, answer: Any, now: float) -> None:
        if self._mode != 2:
            logger.info("serial hand %s: the hand answers; speaking protocol v2", self.port)
            if self._mode == _PROBING and self._seq == self._hello_seq:
                self._seq = next_seq(self._seq)  # the hello's number is taken now
            self._mode = 2
            self._reprobes_left = 0
        sent_at = self._unanswered.get(answer.seq)
        if sent_at is not None:
            # answers come in order: frames before this one will not be answered any more
            while self._unanswered:
                seq, _ = next(iter(self._unanswered.items()))
                del self._unanswered[seq]
                if seq == answer.seq:
                    break
        self._bump("answers")
        if answer.result == RESULT_STALE:
            self._bump("stale_refused")
            if sent_at is not None and now - sent_at < self.resync_rtt_s:
                self._resync_due = True  # a prompt answer calls it stale: the baseline is off
        elif answer.result == RESULT_REJECTED:
            if self._bump_first("rejected_by_hand"):
                logger.warning("serial hand %s: the hand rejected a frame (joint count %d it "
                               "does not drive?)", self.port, self.n_joints)
        with self._stats_lock:
            was = self._hs_answering
            self._hs_answering = True
            self._hs_state = STATE_NAMES.get(answer.state, f"state {answer.state}")
            self._hs_present = answer.present_deg
            self._hs_answer_at = now
        if was is False:
            logger.info("serial hand %s: answering again after %.1f s", self.port,
                        now - self._silent_since)
        self._publish()

    def _bump_first(self, key: str) -> bool:
        with self._stats_lock:
            self._stats[key] += 1
            return self._stats[key] == 1

    def _answer_timeout(self, now: float) -> None:
        """The oldest frame had no answer for answer_timeout_s: give up the frames on the
        way so the newest request can go (the hand refuses old ones by their clock)."""
        self._unanswered.clear()
        self._bump("answer_timeouts")
        with self._stats_lock:
            was = self._hs_answering
            self._hs_answering = False
        if was is not False:
            self._silent_since = now - self.answer_timeout_s
            self._warned_at = now
            logger.warning("serial hand %s: not answering (no answer for %.2f s); at most %d "
                           "frames per %.2f s go out until it answers", self.port,
                           self.answer_timeout_s, self.max_unanswered, self.answer_timeout_s)
        elif now - self._warned_at >= self.log_every_s:
            self._warned_at = now
            logger.warning("serial hand %s: still not answering after %.0f s (%d timeouts)",
                           self.port, now - self._silent_since, self.stats["answer_timeouts"])
        self._publish()

    def _publish(self) -> None:
        with self._stats_lock:
            self._hs_protocol = 2 if self._mode == 2 else 1
            self._hs_unanswered = len(self._unanswered)
            if self._mode != 2:
                self._hs_answering = None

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
