"""The daemon keeps running through faults in its inputs, and says what is wrong.

A source that fails on every read (back-off, rate-limited log), an armband that never answers
(the real MindRove SDK aimed at the loopback address, where no armband is), a telemetry file on
a full disk, and a huge finite spike with the saturation check off.
"""

import json
import logging
import subprocess
import sys
import time

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon, RateLimitedLog
from edge.model import Model
from edge.sources import SourceError
from edge.sources.synthetic import SyntheticSource


class Recorder:
    name = "recorder"

    def __init__(self):
        self.events = []

    def open(self):
        pass

    def write(self, t, angles):
        self.events.append(("angles", int(t)))

    def safe_pose(self):
        self.events.append(("safe", None))

    def close(self):
        self.events.append(("close", None))


class AlwaysFailing(SyntheticSource):
    """Starts fine, then every read fails (a driver that connects but cannot read)."""

    def __init__(self):
        super().__init__(seed=9)
        self.starts = 0
        self.reads = 0

    def start(self):
        self.starts += 1
        super().start()

    def read(self):
        self.reads += 1
        raise SourceError("read failed")


class Spiky(SyntheticSource):
    """The synthetic source with one sample of ``value`` µV on channel 3 after 2 s."""

    def __init__(self, value):
        super().__init__(seed=9)
        self.value, self.n, self.done = value, 0, False

    def read(self):
        chunk = super().read()
        self.n += chunk.shape[1]
        if not self.done and self.n >= 1000 and chunk.shape[1]:
            chunk = chunk.copy()
            chunk[3, -1] = self.value
            self.done = True
        return chunk


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def make(loaded, source, **top):
    cfg = load_config(None, {"rate_hz": 10, **top})
    cfg.stream.reconnect_min_s = 0.05
    bundle, model = loaded
    return Daemon(cfg, bundle, model, source=source, sink=Recorder())


def test_a_source_failing_on_every_read_backs_off_and_logs_rarely(loaded, caplog):
    src = AlwaysFailing()
    d = make(loaded, src)
    with caplog.at_level(logging.INFO, logger="edge.daemon"):
        assert d.run(duration_s=2.5) == 1  # a timed run that never got a sample
    stalled = [r for r in caplog.records if "stream stalled" in r.getMessage()]
    # it was 451 lines and as many reconnects in 2.5 s
    assert len(stalled) == 1, [r.getMessage() for r in stalled]
    assert 3 <= src.starts <= 8 and src.reads <= 8
    assert d.monitor.stalls == src.reads
    assert "nothing received" in stalled[0].getMessage()


def test_rate_limited_log_counts_what_it_left_out():
    now = [0.0]
    rl = RateLimitedLog(10.0, clock=lambda: now[0])
    assert rl.should_log() and rl.suffix() == ""
    for k in range(5):
        now[0] = 1.0 + k
        assert not rl.should_log()
    now[0] = 10.5
    assert rl.should_log() and rl.suffix() == " (5 more since the last message)"
    assert rl.suffix() == ""


def test_no_armband_answered_is_said_plainly_and_a_timed_run_fails(tiny_bundle, tmp_path):
    """The real SDK aimed at 127.0.0.1: the session starts (UDP) and no sample ever comes, as
    with an armband that is off or out of reach. Loopback only: nothing leaves this machine."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("mindrove:\n  ip_address: 127.0.0.1\n  timeout_s: 1\n")
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "edge.cli", "run", "--bundle", str(tiny_bundle / "bundle"),
         "--source", "mindrove", "--config", str(cfg), "--duration", "2.5"],
        capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    assert "no armband answered at 127.0.0.1" in p.stderr
    assert "Wi-Fi" in p.stderr and "Traceback" not in p.stderr
    assert time.monotonic() - t0 < 30


def test_telemetry_on_a_full_disk_is_reported_and_disabled(loaded, caplog):
    d = make(loaded, SyntheticSource(seed=9), telemetry="/dev/full")
    with caplog.at_level(logging.ERROR):
        assert d.run(duration_s=3.0) == 0
    assert d.telemetry.failed is not None
    errors = [r for r in caplog.records if "telemetry" in r.getMessage()]
    assert len(errors) == 1 and "disabled" in errors[0].getMessage()
    assert d.monitor.predictions >= 10  # and the hand kept being driven
    assert [e for e in d.sink.sink.events if e[0] == "angles"]


def test_telemetry_writes_every_field(loaded, tmp_path):
    path = tmp_path / "t.jsonl"
    d = make(loaded, SyntheticSource(seed=9), telemetry=str(path))
    d.run(duration_s=2.0)
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    assert rows and set(rows[0]) == {"t", "time", "angles", "raw", "features_ms",
                                     "inference_ms", "total_ms", "adapt"}
    # the daemon adapts by default: the training state first, and telemetry says so
    assert rows[0]["adapt"].startswith("adapting (")


@pytest.mark.parametrize("spike", [1e150, 1e300])
def test_a_huge_spike_without_saturation_check_skips_windows(loaded, spike):
    src = Spiky(spike)
    d = make(loaded, src)
    d.cfg.stream.saturation_uv = None
    d.pipeline.features.saturation = None
    assert d.run(duration_s=5.5) == 0  # was a LinAlgError
    assert src.done and d.monitor.skipped_windows > 0
    ts = [t for k, t in d.sink.sink.events if k == "angles"]
    assert ts and max(ts) > 1000 + 700  # predictions resume after the spike
    assert np.all(np.diff(ts) > 0)


def test_a_telemetry_row_is_the_json_row_of_its_values(tmp_path):
    """The writer formats rows itself (one step, no json.dumps per prediction): each parses
    as JSON with the values json.dumps of the rounded values would give."""
    from edge.sinks import TelemetryWriter

    rng = np.random.default_rng(0)
    w = TelemetryWriter(str(tmp_path / "t.jsonl"))
    cases = [(rng.uniform(-200, 200, 15), rng.uniform(-200, 200, 15), "adapting (3 s left)"),
             (np.full(20, -0.0001), np.zeros(20), None),
             (rng.uniform(0, 180, 15), np.full(15, np.nan), "adapted")]  # NaN: json's way
    for guarded, raw, adapt in cases:
        w.write(7, raw, guarded, 0.12345, 0.3, 1.23456, adapt=adapt)
    w.close()
    lines = (tmp_path / "t.jsonl").read_text().splitlines()
    assert len(lines) == len(cases)
    for line, (guarded, raw, adapt) in zip(lines, cases, strict=True):
        row = json.loads(line)
        assert row["t"] == 7 and abs(row["time"] - time.time()) < 60
        assert row["angles"] == [round(float(a), 3) for a in guarded]
        np.testing.assert_array_equal(row["raw"], [round(float(a), 3) for a in raw])
        assert (row["features_ms"], row["inference_ms"], row["total_ms"]) == \
            (0.1235, 0.3, 1.2346)
        assert row.get("adapt") == adapt
