"""Sinks kept out of the loop's way: :class:`ResilientSink` retries a failing sink in the
background while processing goes on, and :class:`Observers` holds the ``also`` outputs, each
in its own wrapper, so a failing observer never reaches the hand.

:class:`ResilientSink` is also where the contract's optional parts get their defaults for a
sink of any class (``hand_state``, ``needs_sample_clock``, ``use_clock``;
:mod:`edge.endpoints.contract`), so the daemon asks them of the wrapper directly.
"""

import logging
import threading

log = logging.getLogger(__name__)


class ResilientSink:
    """Keeps the loop going when a sink fails: errors are counted, the sink is
    reopened in the background with back-off, and writes are skipped meanwhile.

    Parameters
    ----------
    sink : object with open/write/safe_pose/close
    retry_min_s, retry_max_s : float
        Back-off between reopen attempts.
    """

    def __init__(self, sink, retry_min_s=0.5, retry_max_s=5.0, role="hand"):
        self.sink = sink
        self.name = getattr(sink, "name", type(sink).__name__)
        self.role = role  # "hand" or "observer": what the log lines call it
        self.retry_min_s, self.retry_max_s = retry_min_s, retry_max_s
        self.errors = 0
        self.reopens = 0
        self._ok = False
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._retry = None

    @property
    def healthy(self):
        return self._ok

    def open(self):
        try:
            self.sink.open()
            self._ok = True
        except Exception as exc:  # noqa: BLE001 - any sink failure is retried
            self._fail("open", exc)

    def _fail(self, what, exc):
        self.errors += 1
        self._ok = False
        log.warning("%s sink %s: %s failed (%s); retrying in the background", self.role,
                    self.name, what, exc)
        with self._lock:
            if self._retry is None or not self._retry.is_alive():
                self._retry = threading.Thread(target=self._reopen, name=f"sink-{self.name}",
                                               daemon=True)
                self._retry.start()

    def _reopen(self):
        delay = self.retry_min_s
        while not self._closing.wait(delay):
            try:
                try:
                    self.sink.close()
                except Exception:  # noqa: BLE001 - the sink is broken anyway
                    pass
                self.sink.open()
            except Exception as exc:  # noqa: BLE001
                log.debug("%s sink %s: reopen failed: %s", self.role, self.name, exc)
                delay = min(delay * 2, self.retry_max_s)
                continue
            self.reopens += 1
            self._ok = True
            log.info("%s sink %s reopened", self.role, self.name)
            return

    def write(self, t, angles):
        if not self._ok:
            return
        try:
            self.sink.write(t, angles)
        except Exception as exc:  # noqa: BLE001
            self._fail("write", exc)

    def safe_pose(self):
        if not self._ok:
            return
        try:
            self.sink.safe_pose()
        except Exception as exc:  # noqa: BLE001
            self._fail("safe pose", exc)

    def close(self):
        self._closing.set()
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001 - closing must finish
            log.warning("%s sink %s: close failed: %s", self.role, self.name, exc)

    def hand_state(self):
        """What a hand that answers reports (``docs/protocol.md``): the inner sink's
        ``hand_state()``, or ``{}`` for a sink that has none or fails to tell."""
        get = getattr(self.sink, "hand_state", None)
        if get is None:
            return {}
        try:
            return get() or {}
        except Exception as exc:  # noqa: BLE001 - a report never reaches the loop as an error
            log.debug("%s sink %s: hand_state failed: %s", self.role, self.name, exc)
            return {}

    @property
    def needs_sample_clock(self):
        """True when the wrapped sink stamps predictions with the sample clock."""
        needs = getattr(self.sink, "needs_sample_clock", None)
        if needs is None:  # a sink of another class: one that takes a clock wants it
            needs = callable(getattr(self.sink, "use_clock", None))
        return bool(needs)

    def use_clock(self, clock):
        """Hand the sample clock to the wrapped sink (see :attr:`needs_sample_clock`)."""
        if self.needs_sample_clock:
            self.sink.use_clock(clock)


class Observers:
    """The ``also`` outputs, each isolated in a :class:`ResilientSink` (role "observer").

    Called as the pipeline's ``on_prediction(t, raw, guarded)``: each observer gets the
    guarded angles the hand got; a failure is counted, logged and retried in the background
    by its own wrapper, so it never reaches the hand or stops the loop.
    """

    def __init__(self, sinks, retry_min_s=0.5, retry_max_s=5.0):
        self.sinks = [ResilientSink(s, retry_min_s, retry_max_s, role="observer")
                      for s in sinks]

    def __bool__(self):
        return bool(self.sinks)

    def __call__(self, t, raw, guarded):
        for s in self.sinks:
            s.write(t, guarded)

    @property
    def errors(self):
        return sum(s.errors for s in self.sinks)

    def inner(self):
        """The wrapped sinks themselves."""
        return [s.sink for s in self.sinks]

    def open(self):
        for s in self.sinks:
            s.open()

    def close(self):
        for s in self.sinks:
            s.close()
