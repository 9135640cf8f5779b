"""An emulated protocol-v1 (default) or v2 hand on a pseudo-terminal, for the serial sink tests.

The sink opens ``slave_path`` (or a symlink to it) with pyserial; a thread reads the master
side and decodes frames with :class:`firmware_bridge.protocol.FrameReader`.

With ``protocol=2`` the hand behaves as the reference firmware does (``firmware/trr_servo.c``):
it accepts v1 and v2 frames, answers every v2 frame on the pty, refuses v2 targets and
heartbeats that arrive more than 200 ms later than its clock baseline allows (the same rule,
:class:`StaleGate`), goes to its failsafe after 250 ms without a valid fresh frame, and records
the targets it acts on with their age (the host and the hand share ``time.monotonic``).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

from firmware_bridge.protocol import (
    MSG_HEARTBEAT,
    MSG_HELLO,
    MSG_JOINT_TARGETS,
    MSG_RESYNC,
    MSG_SAFE_POSE,
    PROTOCOL_V2,
    RESULT_ACCEPTED,
    RESULT_REJECTED,
    RESULT_STALE,
    STATE_FAILSAFE,
    STATE_SAFE_POSE,
    STATE_TRACKING,
    FrameReader,
    Message,
    encode_answer,
    host_clock_ms,
)

STALE_MS = 200  # TRR_STALE_MS
DRIFT_PERIOD_MS = 100  # TRR_DRIFT_PERIOD_MS
DRIFT_MAX_MS = 50  # TRR_DRIFT_MAX_MS
FAILSAFE_S = 0.25  # TRR_FAILSAFE_MS


class StaleGate:
    """The reference firmware's freshness rule (``trr_servo_fresh``), in Python."""

    def __init__(self) -> None:
        self.have = False
        self.base = 0
        self.base_at = 0

    def fresh(self, host_ms: int, now_ms: int, resync: bool = False) -> bool:
        """Whether a v2 message with host clock ``host_ms`` received at ``now_ms`` is fresh."""
        d = (now_ms - host_ms) & 0xFFFFFFFF
        if not self.have or resync:
            self.have, self.base, self.base_at = True, d, now_ms
            return True
        excess = _int32(d - self.base)
        if excess <= 0:
            self.base, self.base_at = d, now_ms
            return True
        steps = ((now_ms - self.base_at) & 0xFFFFFFFF) // DRIFT_PERIOD_MS
        if steps:
            rise = min(steps, DRIFT_MAX_MS, excess)
            self.base = (self.base + rise) & 0xFFFFFFFF
            self.base_at = (self.base_at + steps * DRIFT_PERIOD_MS) & 0xFFFFFFFF
            excess -= rise
        return excess <= STALE_MS


def _int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v & 0x80000000 else v


class PtyHand:
    """A pty whose far end decodes protocol v1 frames.

    Parameters
    ----------
    reading : bool
        Start reading at once; with False the pty fills up until :meth:`start_reading`.
    protocol : int
        1 (the default): a v1 hand, which rejects v2 frames and never answers. 2: a v2 hand
        (see the module docstring).
    n_joints : int
        v2: the joint count it drives (targets with another count are rejected).
    present : bool
        v2: report the targets it holds as its present angles in each answer.

    Attributes
    ----------
    messages : list of Message
        Every decoded message, in arrival order.
    reader : FrameReader
    acted : list of (Message, float, float or None)
        v2: every joint-targets message it acted on, its arrival time and its age in seconds
        (None for a v1 frame, which carries no clock).
    refused : list of (Message, float, float)
        v2: every message refused as stale, its arrival time and age.
    state : int
        v2: the state it answers (``STATE_SAFE_POSE``, ``STATE_TRACKING``, ``STATE_FAILSAFE``).
    answers_sent : int
    """

    def __init__(
        self,
        reading: bool = True,
        protocol: int = 1,
        n_joints: int = 15,
        present: bool = False,
    ) -> None:
        if protocol not in (1, 2):
            raise ValueError(f"protocol must be 1 or 2, got {protocol!r}")
        self.master, self.slave = os.openpty()
        self._fds = (self.master, self.slave)
        tty.setraw(self.slave)
        self.slave_path = os.ttyname(self.slave)
        self.protocol = protocol
        self.n_joints = n_joints
        self.present = present
        self.reader = FrameReader(versions=(1, 2) if protocol == 2 else (1,))
        self.gate = StaleGate()
        self.acted: list[tuple[Message, float, float | None]] = []
        self.refused: list[tuple[Message, float, float]] = []
        self.state = STATE_SAFE_POSE
        self.holding: tuple[int, ...] = ()
        self.answers_sent = 0
        self.answering = True
        self._last_valid = time.monotonic()
        self.messages: list[Message] = []
        self.arrivals: list[float] = []  # time.monotonic() at which each message was read
        self.n_bytes = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._reading = threading.Event()
        if reading:
            self._reading.set()
        self._thread = threading.Thread(target=self._run, name="pty-hand", daemon=True)
        self._thread.start()

    def start_reading(self) -> None:
        """Begin draining the pty (after a test let it fill up)."""
        self._reading.set()

    def stop_reading_for(self, seconds: float) -> threading.Timer:
        """Stop reading now and start again after ``seconds`` (a firmware that stalls)."""
        self.pause()
        timer = threading.Timer(seconds, self.start_reading)
        timer.daemon = True
        timer.start()
        return timer

    def mute(self, muted: bool = True) -> None:
        """v2: keep reading and acting but stop (or, with False, resume) answering."""
        with self._cond:
            self.answering = not muted

    def pause(self) -> None:
        """Stop draining the pty (a hand that stops reading); :meth:`start_reading` resumes."""
        self._reading.clear()
        time.sleep(0.05)  # let a read in progress finish

    def fill(self, byte: bytes = b"\x55") -> int:
        """Write ``byte`` into the sink's direction until the pty is full; returns the count.

        A sink that opens the port afterwards blocks on its first write until
        :meth:`start_reading` drains it.
        """
        fd = os.open(self.slave_path, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY)
        n = 0
        quiet = 0
        try:
            # the kernel moves pty data between its buffers asynchronously, so room can
            # reappear after a write would block: full means "still full after a pause",
            # several times in a row
            while quiet < 5:
                for block in (256, 1):
                    try:
                        while True:
                            n += os.write(fd, byte * block)
                    except BlockingIOError:
                        pass
                time.sleep(0.02)
                try:
                    n += os.write(fd, byte)
                    quiet = 0
                except BlockingIOError:
                    quiet += 1
        finally:
            os.close(fd)
        return n

    def _run(self) -> None:
        while not self._stop.is_set():
            self._tick()
            if not self._reading.wait(0.02):
                continue
            try:
                ready, _, _ = select.select([self.master], [], [], 0.02)
                if not ready:
                    continue
                data = os.read(self.master, 65536)
            except OSError:
                return
            now = time.monotonic()
            with self._cond:
                self.n_bytes += len(data)
                new = self.reader.feed(data)
                self.messages.extend(new)
                self.arrivals.extend([now] * len(new))
                answers = [self._act(m, now) for m in new] if self.protocol == 2 else []
                self._cond.notify_all()
            out = b"".join(a for a in answers if a)
            if out:
                try:
                    os.write(self.master, out)
                except OSError:
                    return

    def _tick(self) -> None:
        if self.protocol != 2:
            return
        with self._cond:
            if self.state == STATE_TRACKING and time.monotonic() - self._last_valid >= FAILSAFE_S:
                self.state = STATE_FAILSAFE
                self._cond.notify_all()

    def _act(self, m: Message, now: float) -> bytes | None:
        """What the reference firmware does with one message (v2 hand; under _cond)."""
        age = None
        result = RESULT_ACCEPTED
        if m.version == PROTOCOL_V2:
            now_ms = host_clock_ms(now)
            age = ((now_ms - m.host_ms) & 0xFFFFFFFF) / 1000.0
            fresh = self.gate.fresh(m.host_ms, now_ms, resync=m.msg_type == MSG_RESYNC)
            if m.msg_type in (MSG_HELLO, MSG_RESYNC):
                return self._answer(m, result)
            if not fresh and m.msg_type != MSG_SAFE_POSE:
                self.refused.append((m, now, age))
                return self._answer(m, RESULT_STALE)
        if m.msg_type == MSG_JOINT_TARGETS:
            if len(m.joints_centideg) != self.n_joints:
                return self._answer(m, RESULT_REJECTED)
            self._last_valid = now
            self.state = STATE_TRACKING
            self.holding = m.joints_centideg
            self.acted.append((m, now, age))
        elif m.msg_type == MSG_SAFE_POSE:
            self._last_valid = now
            self.state = STATE_SAFE_POSE
            self.holding = ()
        elif m.msg_type == MSG_HEARTBEAT:
            self._last_valid = now
        return self._answer(m, result)

    def _answer(self, m: Message, result: int) -> bytes | None:
        if m.version != PROTOCOL_V2 or not self.answering:
            return None
        self.answers_sent += 1
        present = self.holding if self.present and self.state == STATE_TRACKING else None
        return encode_answer(m.seq, result, self.state, present)

    def wait_for(self, predicate, timeout: float = 5.0) -> bool:
        """Wait until ``predicate(messages)`` is true or the timeout passes."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.messages), timeout)

    def snapshot(self) -> list[Message]:
        """A copy of the messages received so far."""
        with self._cond:
            return list(self.messages)

    def unplug(self) -> None:
        """Close both ends: the sink's next write fails as with a pulled USB cable."""
        self._stop.set()
        self._reading.set()
        self._thread.join(2.0)
        # Close once: a second close could hit a reused descriptor number.
        fds, self._fds = self._fds, ()
        for fd in fds:
            os.close(fd)

    close = unplug
