"""Protocol v2 on the writer thread of a
:class:`~firmware_bridge.serial_hand.driver.SerialHandSink`: the probe, the window of
unanswered frames, the hand's answers, and what :meth:`hand_state` reports of them.

At every (re)open the sink sends a v2 hello and waits up to ``probe_s`` for an answer, sending
nothing else meanwhile. A hand that answers is driven in v2; one that does not is driven in v1,
and is probed again every ``reprobe_s`` a few times (``reprobes``) so a board that was still
booting is found; the probe never takes a sequence number from a v1 hand. In v2 at most
``max_unanswered`` frames are on the way unanswered; newer requests wait in the slot (newest
wins, and targets still go stale there), except the safe pose, which always goes out. When the
oldest frame has had no answer for ``answer_timeout_s`` the hand is "not answering": counted
(``answer_timeouts``), logged once and then every ``log_every_s``, and the frames on the way
are given up so the newest request can go (the hand's side refuses the old ones it may still
read: each carries the host's clock). An answer that refuses a frame as stale although it came
back within ``resync_rtt_s`` means the hand's clock baseline is off (another host, a drifting
clock): the sink sends a resync. While idle the sink sends a hello every ``clock_s`` so the
hand's baseline follows the clocks' drift and ``hand_state`` stays current.

:class:`AnswerSession` is a part of the sink's class, not a sink of its own: it owns the mode
(probing, 1 or 2), the probe's timers, the answer reader, the unanswered frames and the
``_hs_*`` fields ``hand_state`` reads (under ``_stats_lock``); it uses the sink's parameters,
its sequence number ``_seq``, ``_send`` and the port (:mod:`.link`).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from .._slot import SAFE
from ..protocol.constants import MSG_HELLO, MSG_RESYNC, RESULT_REJECTED, RESULT_STALE, STATE_NAMES
from ..protocol.framing import next_seq
from ..protocol.v2 import AnswerReader, encode_frame_v2, host_clock_ms

logger = logging.getLogger(__name__)

__all__ = ["AnswerSession"]

_PROBING = 0  # mode while the hello of this session waits for an answer


class AnswerSession:
    """The protocol v2 half of the serial hand sink's writer thread (see the module docstring)."""

    def _init_answers(self, n_joints: int) -> None:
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
        import serial  # optional: pyserial loads with the driver, not the package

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
