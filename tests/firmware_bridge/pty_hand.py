"""An emulated protocol-v1 hand on a pseudo-terminal, for the serial sink tests.

The sink opens ``slave_path`` (or a symlink to it) with pyserial; a thread reads the master
side and decodes frames with :class:`firmware_bridge.protocol.FrameReader`.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

from firmware_bridge.protocol import FrameReader, Message


class PtyHand:
    """A pty whose far end decodes protocol v1 frames.

    Parameters
    ----------
    reading : bool
        Start reading at once; with False the pty fills up until :meth:`start_reading`.

    Attributes
    ----------
    messages : list of Message
        Every decoded message, in arrival order.
    reader : FrameReader
    """

    def __init__(self, reading: bool = True) -> None:
        self.master, self.slave = os.openpty()
        self._fds = (self.master, self.slave)
        tty.setraw(self.slave)
        self.slave_path = os.ttyname(self.slave)
        self.reader = FrameReader()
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
                self._cond.notify_all()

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
