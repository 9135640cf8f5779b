"""Shared fixtures: feature specs, fitted states and synthetic EMG."""

import logging
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge.features import FeatureSpec, fit_state
from edge.synthetic import synthetic_recording

# shared test helpers (testkit.py) import as plain modules under --import-mode=importlib
sys.path.append(str(Path(__file__).resolve().parent))  # last: it shadows nothing


@pytest.fixture(scope="session")
def specs():
    return {name: FeatureSpec.design(name) for name in ("paper", "simplified")}


@pytest.fixture(scope="session")
def synth_subject():
    """Two minutes of one synthetic subject: (emg, imu, angles)."""
    return synthetic_recording(seed=3, subject=1, minutes=2.0)


@pytest.fixture(scope="session")
def fitted(specs, synth_subject):
    emg = synth_subject[0]
    return {name: fit_state(spec, [emg[:, :30000]]) for name, spec in specs.items()}


def make_emg(n_times, seed=0, n_channels=8):
    """Correlated random EMG-like signal (µV), channels first."""
    rng = np.random.default_rng(seed)
    mix = rng.standard_normal((n_channels, n_channels))
    return 20.0 * mix @ rng.standard_normal((n_channels, n_times)) + 5.0


def pyriemann_mean():
    """pyriemann's Riemannian mean (its module moved in 0.12)."""
    try:
        from pyriemann.geometry.mean import mean_riemann
    except ImportError:
        from pyriemann.utils.mean import mean_riemann
    return mean_riemann


@pytest.fixture(scope="session")
def emg_factory():
    """``emg_factory(n_times, seed=0)``: correlated random EMG-like signal (µV)."""
    return make_emg


@pytest.fixture(scope="session")
def mean_riemann():
    return pyriemann_mean()


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """A real bundle trained for one epoch on 1.5 minutes of synthetic data.

    Returns the working directory: ``data/Subject_01.fif``, ``run/``, ``bundle/``.
    """
    from export.bundle_writer import write_bundle
    from export.recordings import read_recording
    from export.synth import write_synthetic
    from export.train import TrainConfig, save_run, train_model

    d = tmp_path_factory.mktemp("tiny")
    (path,) = write_synthetic(d / "data", subjects=1, minutes=1.5, seed=9)
    rec = read_recording(path)
    cfg = TrainConfig(epochs=1, seed=0)
    trained = train_model("trr", [(rec.emg, rec.angles)], cfg)
    save_run(trained, d / "run", [rec.name], cfg)
    write_bundle(d / "run", d / "bundle")
    return d


@pytest.fixture
def notify_socket(tmp_path):
    """A datagram socket standing in for systemd's: ``(path, received)``, ``received`` a
    list of ``(time.monotonic() at arrival, message)``."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.05)
    received = []  # (monotonic time, message)
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            received.append((time.monotonic(), data.decode()))

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    yield path, received
    stop.set()
    t.join(1)
    sock.close()


@pytest.fixture(autouse=True)
def _edge_log_level():
    """Commands run in-process (the benchmarks quiet the ``edge`` logger) must not change the
    log level the next test sees."""
    logger = logging.getLogger("edge")
    level = logger.level
    yield
    logger.setLevel(level)


#: Seconds the test process may take to end after the last test: past them, every thread's
#: stack is printed and the process exits with the suite's status (CI must never wait on a
#: leftover thread or pool for its whole time limit).
EXIT_GRACE_S = 120.0


def pytest_sessionfinish(session, exitstatus):
    """Name what could keep the process from ending (non-daemon threads, child processes),
    and bound the time it may take."""
    import faulthandler
    import os

    threads = [t.name for t in threading.enumerate()
               if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    children = _children()
    out = sys.__stderr__
    if threads or children:
        print(f"\nleft running after the tests: threads {threads or 'none'}, "
              f"child processes {children or 'none'}", file=out, flush=True)

    def bounded():
        time.sleep(EXIT_GRACE_S)
        print(f"\nthe test process did not end {EXIT_GRACE_S:.0f} s after the last test; "
              "its threads:", file=out, flush=True)
        faulthandler.dump_traceback(file=out, all_threads=True)
        print(f"child processes still running: {_children() or 'none'}", file=out, flush=True)
        os._exit(int(exitstatus))

    threading.Thread(target=bounded, name="exit-guard", daemon=True).start()


def _children():
    """This process's running descendants, as 'PID command' strings."""
    import psutil

    found = []
    try:
        for p in psutil.Process().children(recursive=True):
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    found.append(f"{p.pid} {' '.join(p.cmdline()[:4])}")
            except psutil.Error:
                pass
    except psutil.Error:
        pass
    return found
