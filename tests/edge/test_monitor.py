import os
import re
import stat

import numpy as np
import pytest

from edge.monitor import Monitor, Stats, SystemProbe, describe_throttled, peak_rss_mb


@pytest.fixture
def fake_pi(tmp_path):
    """A fake sysfs tree laid out as on a Raspberry Pi 5, and a fake vcgencmd."""
    z = tmp_path / "sys/class/thermal/thermal_zone0"
    z.mkdir(parents=True)
    (z / "type").write_text("cpu-thermal\n")
    (z / "temp").write_text("54321\n")
    f = tmp_path / "sys/devices/system/cpu/cpu0/cpufreq"
    f.mkdir(parents=True)
    (f / "scaling_cur_freq").write_text("2400000\n")
    c = tmp_path / "sys/class/thermal/cooling_device0"
    c.mkdir(parents=True)
    (c / "cur_state").write_text("2\n")
    vc = tmp_path / "vcgencmd"
    vc.write_text("#!/bin/sh\necho throttled=0x50005\n")
    vc.chmod(vc.stat().st_mode | stat.S_IEXEC)
    return tmp_path


def test_probe_reads_a_pi(fake_pi):
    p = SystemProbe(fake_pi, vcgencmd=str(fake_pi / "vcgencmd"))
    s = p.sample()
    assert s == {"temp_c": 54.321, "freq_mhz": 2400.0, "throttled": 0x50005, "fan": 2}
    text = describe_throttled(s["throttled"])
    assert "now: under-voltage, throttled" in text
    assert "since boot: under-voltage, throttled" in text


def test_probe_where_nothing_exists(tmp_path):
    p = SystemProbe(tmp_path / "none", vcgencmd=None)
    assert p.sample() == {"temp_c": None, "freq_mhz": None, "throttled": None, "fan": None}
    assert describe_throttled(None) == "unavailable"


def test_probe_survives_garbage_and_a_failing_vcgencmd(fake_pi):
    (fake_pi / "sys/class/thermal/thermal_zone0/temp").write_text("hot\n")
    bad = fake_pi / "vcgencmd"
    bad.write_text("#!/bin/sh\necho 'VCHI initialization failed' >&2\nexit 255\n")
    p = SystemProbe(fake_pi, vcgencmd=str(bad))
    assert p.temperature_c() is None and p.throttled() is None
    assert SystemProbe(fake_pi, vcgencmd=str(fake_pi / "missing")).throttled() is None


def test_summary_line_from_fake_pi(fake_pi):
    now = [0.0]
    m = Monitor(SystemProbe(fake_pi, vcgencmd=str(fake_pi / "vcgencmd")),
                sample_every_s=1.0, summary_every_s=10.0, clock=lambda: now[0])
    for i in range(100):
        m.record(0.5, 0.3, 1.0 + i / 100, budget_ms=1.5)
    assert m.tick(0.0) is None
    now[0] = 10.0
    line = m.tick(10.0)
    assert line.startswith("10.0 pred/s")
    assert "54.3 C" in line and "2400 MHz" in line and "under-voltage" in line
    assert "overruns 49" in line and "p50 1.50 ms" in line
    assert len(m.temperature) == 2


def test_stats_percentiles_match_numpy():
    rng = np.random.default_rng(0)
    v = rng.exponential(size=1000)
    s = Stats(capacity=500)
    for x in v:
        s.add(x)
    got = s.summary()
    assert got["n"] == 1000
    assert got["p99"] == pytest.approx(np.percentile(v[-500:], 99))
    assert Stats().summary()["p50"] is None


def test_peak_rss_is_this_process():
    assert 10 < peak_rss_mb() < 8000
    assert os.path.exists("/proc/self/status")


def test_vcgencmd_is_an_absolute_path_not_a_path_search(tmp_path, monkeypatch):
    import edge.monitor

    # a vcgencmd first on PATH must not be run by the default probe
    trap = tmp_path / "vcgencmd"
    trap.write_text("#!/bin/sh\necho throttled=0x1\n")
    trap.chmod(trap.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setattr(edge.monitor, "VCGENCMD", str(tmp_path / "absent" / "vcgencmd"))
    assert SystemProbe(tmp_path).vcgencmd is None
    assert SystemProbe(tmp_path).throttled() is None
    # the absolute default is used when it exists; an explicit path still overrides it
    monkeypatch.setattr(edge.monitor, "VCGENCMD", str(trap))
    assert SystemProbe(tmp_path).vcgencmd == str(trap)
    assert os.path.isabs(edge.monitor.VCGENCMD)


def test_summary_reports_current_and_peak_rss(fake_pi):
    from edge.monitor import rss_mb

    now = rss_mb()
    assert 10 < now <= peak_rss_mb() + 1
    big = np.ones(60 * 2**20 // 8)  # ~60 MB, touched: resident now
    grown = rss_mb()
    assert grown > now + 40
    del big
    m = Monitor(SystemProbe(fake_pi, vcgencmd=None), summary_every_s=0)
    line = m.summary(0.0)
    cur, peak = re.search(r"rss (\d+) MB \(peak (\d+) MB\)", line).groups()
    assert int(peak) >= int(grown) - 1
    assert int(cur) <= int(peak)


class FakeProcess:
    """Stands in for psutil.Process: CPU time and percentage set by the test."""

    def __init__(self, percent=0.0):
        self.cpu_s = 0.0
        self.percent = percent

    def cpu_percent(self, interval=None):
        return self.percent

    def cpu_times(self):
        from types import SimpleNamespace

        return SimpleNamespace(user=self.cpu_s * 0.75, system=self.cpu_s * 0.25)


def _monitor_with(proc, now):
    return Monitor(SystemProbe("/nonexistent", vcgencmd=None), sample_every_s=1.0,
                   summary_every_s=10.0, clock=lambda: now[0], process=proc)


def _predict(m, n):
    for _ in range(n):
        m.record(0.5, 0.3, 1.0, budget_ms=100.0)


def test_cpu_time_that_never_advances_is_unavailable_not_zero():
    # as under user-mode emulation: predictions for 10 s, the process CPU time stays 0
    now, proc = [0.0], FakeProcess(percent=0.0)
    m = _monitor_with(proc, now)
    m.tick(0.0)
    _predict(m, 100)
    now[0] = 10.0
    line = m.tick(10.0)
    assert "| cpu unavailable |" in line
    assert "cpu 0%" not in line
    assert "| cpu unavailable |" in m.summary(10.0, whole_run=True)


def test_cpu_time_that_advances_is_reported_as_measured():
    now, proc = [0.0], FakeProcess(percent=23.0)
    m = _monitor_with(proc, now)
    m.tick(0.0)
    _predict(m, 100)
    proc.cpu_s = 2.3
    now[0] = 10.0
    assert "| cpu 23% |" in m.tick(10.0)
    # the next window: CPU time stalls while predictions go on -> not a measurement
    _predict(m, 100)
    now[0] = 20.0
    assert "| cpu unavailable |" in m.tick(20.0)
    # over the whole run the CPU time did advance: measured
    assert "| cpu 23% |" in m.summary(20.0, whole_run=True)


@pytest.mark.parametrize(("seconds", "predictions"), [(0.5, 5), (10.0, 0)])
def test_zero_cpu_is_believed_for_short_or_idle_windows(seconds, predictions):
    # a window shorter than a second may fall between accounting ticks, and an idle process
    # may well use no CPU: there 0 % is a measurement
    now, proc = [0.0], FakeProcess(percent=0.0)
    m = _monitor_with(proc, now)
    m.tick(0.0)
    _predict(m, predictions)
    now[0] = seconds
    assert "| cpu 0% |" in m.summary(seconds)


@pytest.mark.parametrize(("state", "text"), [
    ({}, None),  # a v1 hand: nothing to say
    ({"answering": None}, None),
    ({"answering": True, "answer_timeouts": 0}, "| hand answering"),
    ({"answering": False, "answer_timeouts": 3}, "| hand not answering (3 timeouts)"),
])
def test_the_summary_says_whether_a_hand_that_answers_does(state, text):
    m = Monitor(SystemProbe("/nonexistent", vcgencmd=None), summary_every_s=0)
    m.hand_state = lambda: state
    line = m.summary()
    if text is None:
        assert "hand" not in line
    else:
        assert line.endswith(text)


def test_a_failing_hand_report_never_breaks_the_summary():
    m = Monitor(SystemProbe("/nonexistent", vcgencmd=None), summary_every_s=0)

    def broken():
        raise OSError("port gone")

    m.hand_state = broken
    assert "hand" not in m.summary()
