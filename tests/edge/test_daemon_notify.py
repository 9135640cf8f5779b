"""The daemon speaks sd_notify to a datagram socket the test owns."""

import os
import signal
import subprocess
import sys
import threading
import time

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon
from edge.model import Model
from edge.notify import Notifier
from edge.sources.synthetic import SyntheticSource


def messages(received, prefix):
    return [(t, m) for t, m in received if any(line.startswith(prefix)
                                                for line in m.splitlines())]


def wait_for(received, prefix, timeout=2.0):
    """The messages with ``prefix`` once at least one arrived (the listener is a thread)."""
    end = time.monotonic() + timeout
    while not messages(received, prefix) and time.monotonic() < end:
        time.sleep(0.01)
    return messages(received, prefix)


class HangingSource(SyntheticSource):
    """A synthetic source whose read() can be held (the loop is then stalled)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.hold = threading.Event()
        self.held_from = self.held_to = None

    def read(self):
        if self.hold.is_set():
            self.held_from = time.monotonic()
            while self.hold.is_set():
                time.sleep(0.01)
            self.held_to = time.monotonic()
        return super().read()


def test_ready_status_watchdog_and_no_watchdog_while_stalled(tiny_bundle, notify_socket):
    path, received = notify_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid())}
    cfg = load_config(None, {})
    cfg.monitor.summary_every_s = 0.5
    bundle = load_bundle(tiny_bundle / "bundle")
    src = HangingSource(seed=9)
    d = Daemon(cfg, bundle, Model(bundle), source=src, notifier=Notifier(env=env))
    runner = threading.Thread(target=d.run, kwargs={"duration_s": 6.0})
    runner.start()
    time.sleep(3.0)
    src.hold.set()  # the loop is now stuck inside read()
    time.sleep(1.2)
    src.hold.clear()
    runner.join(10)
    stopping = wait_for(received, "STOPPING=1")
    ready = messages(received, "READY=1")
    assert len(ready) == 1
    status = messages(received, "STATUS=")
    assert any("pred/s" in m for _, m in status)
    assert stopping and stopping[-1][0] >= ready[0][0]
    pings = [t for t, _ in messages(received, "WATCHDOG=1")]
    before = [t for t in pings if t < src.held_from]
    during = [t for t in pings if src.held_from + 0.01 < t < src.held_to]
    after = [t for t in pings if t > src.held_to]
    assert during == []
    assert len(before) >= 8 and len(after) >= 4
    gaps = sorted(b - a for a, b in zip(before, before[1:], strict=False))
    # one ping per WATCHDOG_USEC/2 = 0.2 s: never faster, typically a loop cycle late, and
    # always well inside the 0.4 s watchdog timeout.  The times are the listener thread's
    # arrival stamps: on a loaded machine one ping can be stamped a few ms late and the next
    # on time (seen: a 198.6 ms gap), hence the 5 ms allowance; pings at 0.1 s still fail
    assert gaps[0] >= 0.2 - 5e-3
    assert gaps[len(gaps) // 2] < 0.2 + 0.05
    assert gaps[-1] < 0.4


def test_watchdog_pid_of_another_process_means_no_pings(tiny_bundle, notify_socket):
    path, received = notify_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000", "WATCHDOG_PID": "1"}
    bundle = load_bundle(tiny_bundle / "bundle")
    d = Daemon(load_config(None, {}), bundle, Model(bundle), source=SyntheticSource(seed=9),
               notifier=Notifier(env=env))
    d.run(duration_s=1.5)
    assert wait_for(received, "STOPPING=1")
    assert messages(received, "READY=1") and not messages(received, "WATCHDOG=1")


def test_sigterm_sends_stopping(tiny_bundle, notify_socket):
    path, received = notify_socket
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="1000000")
    p = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--bundle",
                          str(tiny_bundle / "bundle"), "--summary-every", "1"],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not messages(received, "STATUS=") or len(messages(received, "WATCHDOG=1")) < 2:
            assert time.monotonic() < deadline and p.poll() is None, p.stderr.read()
            time.sleep(0.05)
        env_pid_pings = messages(received, "WATCHDOG=1")
        assert env_pid_pings
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=5) == 0
    finally:
        if p.poll() is None:
            p.kill()
    assert wait_for(received, "STOPPING=1")
    assert messages(received, "READY=1")
