"""The systemd notification protocol (sd_notify) and the service watchdog, in plain Python.

Under ``Type=notify`` systemd passes the address of an AF_UNIX datagram socket in
``$NOTIFY_SOCKET``; a service reports its state by sending ``KEY=VALUE`` lines to it:
``READY=1`` once it can do its work, ``STATUS=...`` for ``systemctl status``, ``WATCHDOG=1`` to
prove it is alive, ``RELOADING=1`` (with ``MONOTONIC_USEC=``) when it starts a reload and
``READY=1`` again when the reload is over, ``STOPPING=1`` when it begins to shut down. With
``WatchdogSec=`` set, systemd also passes ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``) and kills
the service when no ``WATCHDOG=1`` arrives within that time.

The daemon's processing loop owns a :class:`Notifier` and calls
:meth:`Notifier.watchdog_ping` after every healthy cycle; the notifier turns those calls into
one datagram every ``WATCHDOG_USEC / 2``. The pings are deliberately sent from the loop and
never from a side timer: a timer thread keeps pinging while the loop is stuck, which defeats
the watchdog.

Outside systemd (a terminal, the tests, the benchmarks) ``$NOTIFY_SOCKET`` is unset and every
call is a cheap no-op. Nothing here raises on a socket error: the service must keep driving
the hand even if systemd's socket misbehaves, so a failure is logged once and reported as a
``False`` return value.

This module uses the standard library only and imports nothing else of the package.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["Notifier", "sd_notify"]

logger = logging.getLogger(__name__)

# One warning per process for the module-level sd_notify(); Notifier keeps its own flag.
_sd_notify_warned = False


def _socket_address(value: str | None) -> str | None:
    """Turn the value of ``$NOTIFY_SOCKET`` into an address for ``socket.sendto``.

    Parameters
    ----------
    value : str or None
        The environment value: an absolute path, or ``@name`` for Linux's abstract namespace.

    Returns
    -------
    str or None
        The address (abstract names start with a NUL byte), or None when unset or empty.

    Raises
    ------
    ValueError
        If the value is neither an absolute path nor an abstract name.
    """
    if not value:
        return None
    if value.startswith("@"):
        if len(value) < 2:
            raise ValueError(f"NOTIFY_SOCKET={value!r}: an abstract socket name needs a name")
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    raise ValueError(
        f"NOTIFY_SOCKET={value!r}: expected an absolute path or '@name' (abstract namespace)"
    )


def _new_socket() -> socket.socket:
    # Non-blocking: when systemd's receive queue is full, dropping one message is better than
    # stalling the processing loop (and the hand) inside sendto().
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setblocking(False)
    return sock


def sd_notify(message: str, env: Mapping[str, str] | None = None) -> bool:
    """Send one notification datagram to systemd.

    Parameters
    ----------
    message : str
        One or more ``KEY=VALUE`` lines separated by ``\\n``, e.g. ``"READY=1"`` or
        ``"READY=1\\nSTATUS=running"``.
    env : mapping of str to str, optional
        Where to read ``NOTIFY_SOCKET`` from; ``os.environ`` when omitted.

    Returns
    -------
    bool
        True when the datagram was sent. False when ``NOTIFY_SOCKET`` is unset or empty (not
        running under systemd, silently), or when sending failed (logged once per process).

    Notes
    -----
    Opens a socket per call; for repeated messages use a :class:`Notifier`, which keeps one.
    """
    global _sd_notify_warned
    environ = os.environ if env is None else env
    try:
        address = _socket_address(environ.get("NOTIFY_SOCKET"))
        if address is None:
            return False
        with _new_socket() as sock:
            sock.sendto(message.encode("utf-8", "replace"), address)
        return True
    except (OSError, ValueError) as exc:
        if not _sd_notify_warned:
            _sd_notify_warned = True
            logger.warning("cannot notify systemd (%s); further failures are not logged", exc)
        return False


class Notifier:
    """State reports and rate-limited watchdog pings for one service process.

    Reads ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` once, at construction, and
    keeps one socket open. Every method returns whether a datagram was sent and none raises
    on a socket error.

    Parameters
    ----------
    env : mapping of str to str, optional
        The environment to read; ``os.environ`` when omitted.
    clock : callable returning float, optional
        Monotonic time in seconds, ``time.monotonic`` by default; injectable for tests.

    Examples
    --------
    >>> notifier = Notifier(env={})  # outside systemd: everything is a no-op
    >>> notifier.ready(), notifier.watchdog_ping(), notifier.watchdog_period()
    (False, False, None)
    """

    def __init__(
        self,
        env: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        environ = os.environ if env is None else env
        self._clock = clock
        self._sock: socket.socket | None = None
        self._warned = False
        self._closed = False
        try:
            self._address = _socket_address(environ.get("NOTIFY_SOCKET"))
        except ValueError as exc:
            self._address = None
            self._warn(exc)
        self._interval = self._watchdog_interval(environ) if self._address else None
        # The first ping after start-up is sent at once; then one per interval.
        self._next_ping = float("-inf")

    @staticmethod
    def _watchdog_interval(environ: Mapping[str, str]) -> float | None:
        """Seconds between pings (half the watchdog timeout), or None when not ours to ping."""
        usec_text = environ.get("WATCHDOG_USEC")
        if not usec_text:
            return None
        try:
            usec = int(usec_text)
        except ValueError:
            logger.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec_text)
            return None
        if usec <= 0:
            return None
        pid_text = environ.get("WATCHDOG_PID")
        if pid_text:
            # systemd sets WATCHDOG_PID to the main process; a child that inherited the
            # environment must not ping on the parent's behalf.
            try:
                pid = int(pid_text)
            except ValueError:
                logger.warning("ignoring the watchdog: WATCHDOG_PID=%r is not a pid", pid_text)
                return None
            if pid != os.getpid():
                return None
        return usec / 2e6

    @property
    def enabled(self) -> bool:
        """Whether a notify socket is configured (running under systemd ``Type=notify``)."""
        return self._address is not None and not self._closed

    def watchdog_period(self) -> float | None:
        """Seconds between two ``WATCHDOG=1`` datagrams, half of ``WATCHDOG_USEC``.

        Returns
        -------
        float or None
            The ping interval, or None when the watchdog is off for this process (no notify
            socket, ``WATCHDOG_USEC`` unset or 0, or ``WATCHDOG_PID`` names another process).
            A processing cycle that blocks longer than twice this value gets the service
            killed.
        """
        return self._interval

    def _warn(self, exc: Exception) -> None:
        if not self._warned:
            self._warned = True
            logger.warning("cannot notify systemd (%s); further failures are not logged", exc)
        else:
            logger.debug("cannot notify systemd: %s", exc)

    def send(self, message: str) -> bool:
        """Send ``message`` (``KEY=VALUE`` lines) as one datagram.

        Parameters
        ----------
        message : str
            The notification, e.g. ``"READY=1"``.

        Returns
        -------
        bool
            True when sent; False when not under systemd, after :meth:`close`, or on a socket
            error (logged once per notifier).
        """
        if self._address is None or self._closed:
            return False
        try:
            if self._sock is None:
                self._sock = _new_socket()
            self._sock.sendto(message.encode("utf-8", "replace"), self._address)
        except OSError as exc:
            self._warn(exc)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Report that start-up is complete (``READY=1``), optionally with a status line.

        Parameters
        ----------
        status : str, optional
            Sent as ``STATUS=`` in the same datagram.

        Returns
        -------
        bool
            Whether the datagram was sent.
        """
        return self.send(_with_status("READY=1", status))

    def status(self, text: str) -> bool:
        """Set the free-form status shown by ``systemctl status`` (``STATUS=``).

        Parameters
        ----------
        text : str
            The status; line breaks are replaced by spaces, since each line of a
            notification is read as a separate ``KEY=VALUE`` assignment.

        Returns
        -------
        bool
            Whether the datagram was sent.
        """
        return self.send("STATUS=" + _one_line(text))

    def stopping(self) -> bool:
        """Report that the service is shutting down (``STOPPING=1``).

        Returns
        -------
        bool
            Whether the datagram was sent.
        """
        return self.send("STOPPING=1")

    def reloading(self, status: str | None = None) -> bool:
        """Report that the service is reloading its configuration (``RELOADING=1``).

        Sent with ``MONOTONIC_USEC=`` (the ``CLOCK_MONOTONIC`` time of the request, which
        systemd asks for with ``RELOADING=1``) and optionally a status line. End the reload
        with :meth:`ready`, whether it succeeded or was refused: ``READY=1`` tells systemd the
        service is running again.

        Parameters
        ----------
        status : str, optional
            Sent as ``STATUS=`` in the same datagram.

        Returns
        -------
        bool
            Whether the datagram was sent.
        """
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        message = f"RELOADING=1\nMONOTONIC_USEC={usec}"
        return self.send(_with_status(message, status))

    def watchdog_ping(self) -> bool:
        """Tell the watchdog the loop is healthy; call after every good processing cycle.

        Cheap enough to call at any rate: between two due pings it is one clock read and
        a comparison. A datagram is sent at the first call and then at most once per
        :meth:`watchdog_period`. When a send fails it is retried at the next call.

        Returns
        -------
        bool
            True when a ``WATCHDOG=1`` datagram was sent by this call.
        """
        if self._interval is None:
            return False
        now = self._clock()
        if now < self._next_ping:
            return False
        if self.send("WATCHDOG=1"):
            self._next_ping = now + self._interval
            return True
        return False

    def close(self) -> None:
        """Close the socket; later calls send nothing. Safe to call more than once."""
        self._closed = True
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    # A newline would start a new assignment (e.g. a status ending in "\nREADY=1").
    return " ".join(text.splitlines())


def _with_status(message: str, status: str | None) -> str:
    """``message``, with ``STATUS=status`` in the same datagram when a status is given."""
    return message if status is None else message + "\nSTATUS=" + _one_line(status)
