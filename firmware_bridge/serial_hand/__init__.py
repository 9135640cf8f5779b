"""Framed-serial hand driver: protocol v1 or v2 frames over a serial port (USB CDC, UART, pty).

:class:`SerialHandSink` keeps the newest request in one slot and sends it from a writer thread
(heartbeats while fresh targets flow, the safe pose by itself when they stop); see its parts:

- :mod:`.driver` -- the sink: parameters, requests, frames, ``hand_state``, ``close``;
- :mod:`.link` -- the port on the writer thread: reopen, write, discard queued output;
- :mod:`.answers` -- protocol v2: the probe, the unanswered frames, the hand's answers.

The parts log under ``firmware_bridge.serial_hand``; pyserial loads with the driver.
"""

from .driver import SerialHandSink

__all__ = ["SerialHandSink"]
