"""The serial port of a :class:`~firmware_bridge.serial_hand.driver.SerialHandSink`, on its
writer thread: open (and reopen), write a frame, discard queued output, close.

A hand never reads a queue of old targets: output still waiting in the operating system is
discarded (``reset_output_buffer``) after a write timeout or error, on every (re)open, before
the closing safe pose, and before a frame whenever more than two frames are still queued; each
discard is followed by a lone 0x00 so the receiver drops the frame it may have been cut in.
Bytes the hand's side has already received are beyond the sender's reach: on a pseudo-terminal
(and USB CDC) they leave the output queue at once, so ``out_waiting`` stays 0 and a v1 hand
that stops reading gets everything sent meanwhile, up to the 20 KiB a pty holds (10 s of a
50 Hz stream; measured in ``docs/protocol.md``). Protocol v2 bounds their age instead.

:class:`SerialLink` is a part of the sink's class, not a sink of its own: it owns ``_ser``
(the open port or None), ``_opened_once`` and ``_warned_down``, and uses the sink's ``port``,
``baud``, ``write_timeout_s``, ``reopen_s``, its counters (``_bump``, ``_set_connected``), the
writer thread's ``_last_tx`` and ``_next_open``, and the v2 probe that starts every session
(``_start_probe``, :mod:`.answers`). pyserial is imported where it is used, so the package
imports without it.
"""

from __future__ import annotations

import logging
import time
from typing import Any

logger = logging.getLogger(__name__)

__all__ = ["SerialLink"]


def _open_serial(port: str, baud: int, write_timeout_s: float) -> Any:
    import serial  # optional: pyserial loads with the driver, not the package

    return serial.Serial(
        port=port,
        baudrate=baud,
        timeout=0,
        write_timeout=write_timeout_s,
        exclusive=True,
    )


class SerialLink:
    """The port half of the serial hand sink's writer thread (see the module docstring)."""

    def _init_link(self) -> None:
        # Owned by the writer thread.
        self._ser: Any = None
        self._opened_once = False
        self._warned_down = False

    def _link_up(self) -> bool:
        return self._ser is not None

    def _try_open(self) -> bool:
        import termios  # POSIX only, like the ports this driver opens

        import serial  # optional: pyserial loads with the driver, not the package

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
        import termios  # POSIX only, like the ports this driver opens

        import serial  # optional: pyserial loads with the driver, not the package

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
        import serial  # optional: pyserial loads with the driver, not the package

        ser, self._ser = self._ser, None
        self._set_connected(False)
        if ser is None:
            return
        try:
            ser.close()
        except (serial.SerialException, OSError) as exc:
            logger.debug("serial hand %s: close failed: %s", self.port, exc)

    def _write_frame(self, frame: bytes) -> bool:
        """Write one frame (after a discard when output piles up); False after a failure,
        which closes the port for a reopen."""
        import serial  # optional: pyserial loads with the driver, not the package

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

    def _send_resync(self) -> bool:
        """A lone 0x00 after a discard: the receiver drops the frame it may be inside."""
        import serial  # optional: pyserial loads with the driver, not the package

        if self._ser is None:
            return False
        try:
            self._ser.write(b"\x00")
        except (serial.SerialException, OSError):
            self._close_port()
            return False
        return True
