"""Health of the loop and the board: latency per stage, overruns, CPU temperature,
frequency and throttling, and the one-line summary (``rss`` there is the current resident
set size, with the peak since start in parentheses; ``artifact windows`` counts the windows the
artifact gate refused, ``adapt`` is the adaptation's state, see ``docs/adaptation.md``).

On a Raspberry Pi the temperature comes from ``/sys/class/thermal``, the
frequency from cpufreq and the throttling flags from ``vcgencmd get_throttled``
(``/usr/bin/vcgencmd``, an absolute path);
where a file or the command is absent the value is reported as "unavailable",
never invented.  The sysfs root is a parameter so tests use a fake tree.

``cpu`` is this process's CPU use from psutil.  Where the process CPU time does not advance
at all although predictions were made over a summary window longer than
:data:`CPU_STALL_WINDOW_S` (user-mode emulation of another CPU reports 0 for it), no
process can have done that work for free, so the summary says ``cpu unavailable`` instead
of claiming 0 %.  The process is a parameter so tests use a fake one.
"""

import logging
import os
import resource
import subprocess
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

UNAVAILABLE = "unavailable"
VCGENCMD = "/usr/bin/vcgencmd"  # where Raspberry Pi OS installs it
THROTTLE_BITS = {0: "under-voltage", 1: "frequency capped", 2: "throttled",
                 3: "soft temperature limit"}
# A summary window longer than this with predictions in it but no CPU time at all means
# the CPU time is not measured (shorter windows may fall between two accounting ticks).
CPU_STALL_WINDOW_S = 1.0


class Stats:
    """The last ``capacity`` values of one measurement, with percentiles."""

    def __init__(self, capacity=4096):
        self._v = np.zeros(capacity)
        self._n = 0

    def add(self, value):
        self._v[self._n % len(self._v)] = value
        self._n += 1

    @property
    def count(self):
        return self._n

    def values(self):
        return self._v[: min(self._n, len(self._v))]

    def summary(self):
        v = self.values()
        if not v.size:
            return {"mean": None, "std": None, "p50": None, "p99": None, "max": None, "n": 0}
        p50, p99 = np.percentile(v, [50, 99])
        return {"mean": float(v.mean()), "std": float(v.std()), "p50": float(p50),
                "p99": float(p99), "max": float(v.max()), "n": int(self._n)}


class SystemProbe:
    """Reads temperature, frequency, throttling and fan state where they exist.

    Parameters
    ----------
    root : str or Path
        Filesystem root of ``sys/`` (``/`` on a device; a fake tree in tests).
    vcgencmd : str or None
        Path of ``vcgencmd``; by default :data:`VCGENCMD` when it exists (an absolute path,
        never a search of PATH: the service must not run whatever ``vcgencmd`` comes first
        there), None to skip it; tests pass a fake.
    """

    def __init__(self, root="/", vcgencmd="auto"):
        self.root = Path(root)
        if vcgencmd == "auto":
            vcgencmd = VCGENCMD if os.access(VCGENCMD, os.X_OK) else None
        self.vcgencmd = vcgencmd
        self._zone = self._find_cpu_zone()

    def _read(self, rel):
        try:
            return (self.root / rel).read_text().strip()
        except (OSError, ValueError):
            return None

    def _find_cpu_zone(self):
        base = self.root / "sys/class/thermal"
        try:
            zones = sorted(p for p in base.glob("thermal_zone*") if (p / "temp").exists())
        except OSError:
            return None
        for z in zones:
            if (self._read(z.relative_to(self.root) / "type") or "") in ("cpu-thermal",
                                                                         "cpu_thermal",
                                                                         "x86_pkg_temp"):
                return z.relative_to(self.root)
        return zones[0].relative_to(self.root) if zones else None

    def _read_int(self, rel):
        try:
            return int(self._read(rel))
        except (TypeError, ValueError):
            return None

    def temperature_c(self):
        """CPU temperature in °C, or None."""
        v = None if self._zone is None else self._read_int(self._zone / "temp")
        return None if v is None else v / 1000.0

    def frequency_mhz(self):
        v = self._read_int("sys/devices/system/cpu/cpu0/cpufreq/scaling_cur_freq")
        return None if v is None else v / 1000.0

    def fan_state(self):
        return self._read_int("sys/class/thermal/cooling_device0/cur_state")

    def throttled(self):
        """The ``vcgencmd get_throttled`` bit field, or None."""
        if not self.vcgencmd:
            return None
        try:
            out = subprocess.run([self.vcgencmd, "get_throttled"], capture_output=True,
                                 text=True, timeout=1.0)
        except (OSError, subprocess.SubprocessError):
            return None
        text = out.stdout.strip()
        if out.returncode != 0 or "=" not in text:
            return None
        try:
            return int(text.split("=", 1)[1], 16)
        except ValueError:
            return None

    def sample(self):
        return {"temp_c": self.temperature_c(), "freq_mhz": self.frequency_mhz(),
                "throttled": self.throttled(), "fan": self.fan_state()}


def describe_throttled(bits):
    if bits is None:
        return UNAVAILABLE
    now = [name for b, name in THROTTLE_BITS.items() if bits >> b & 1]
    since = [name for b, name in THROTTLE_BITS.items() if bits >> (b + 16) & 1]
    parts = [f"0x{bits:x}"] + (["now: " + ", ".join(now)] if now else []) + \
        (["since boot: " + ", ".join(since)] if since else [])
    return " ".join(parts)


def _status_mb(key):
    """A ``/proc/self/status`` memory line (``VmRSS``, ``VmHWM``) in MB, or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def rss_mb():
    """Current resident set size of this process in MB (``VmRSS``; psutil where no /proc)."""
    v = _status_mb("VmRSS")
    if v is None:
        import psutil

        v = psutil.Process(os.getpid()).memory_info().rss / 2**20
    return v


def peak_rss_mb():
    """Peak resident set size of this process in MB.

    ``VmHWM`` of /proc is per address space; ``ru_maxrss`` (the fallback) survives an
    exec and so reports a forking parent's peak too.
    """
    v = _status_mb("VmHWM")
    if v is not None:
        return v
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Monitor:
    """Counters and timings of the processing loop, and the periodic summary.

    Parameters
    ----------
    probe : SystemProbe or None
    sample_every_s : float
        Period of the system probe.
    summary_every_s : float
        Period of the summary line (0 disables it).
    clock : callable
    process : object or None
        What ``cpu_percent(None)`` and ``cpu_times()`` are asked of, as of
        ``psutil.Process``; by default this process (tests pass a fake).
    """

    def __init__(self, probe=None, sample_every_s=1.0, summary_every_s=10.0,
                 clock=time.monotonic, process=None):
        self.probe = probe if probe is not None else SystemProbe()
        self.sample_every_s, self.summary_every_s = sample_every_s, summary_every_s
        self.clock = clock
        self.features_ms, self.inference_ms, self.total_ms = Stats(), Stats(), Stats()
        self.predictions = 0
        self.overruns = 0
        self.skipped_windows = 0
        self.artifact_windows = 0  # refused by the artifact gate (edge.adapt)
        self.stale_predictions = 0  # from signal older than the bound: not sent (pipeline)
        self.hand_state = None  # callable giving the hand's answers, when the hand has any
        self.adapt_status = None  # callable giving the adaptation's state (the pipeline's)
        self.model_kind = None  # "int8" or "float": the model running (the pipeline's)
        # callable giving the learning's counts as text, or None when there is nothing to say
        self.learn_status = None
        self.labels_status = None  # callable giving the labels' state (the label collector's)
        self.dropped_samples = 0
        self.stalls = 0
        self.reconnects = 0
        self.sink_errors = 0
        self.system = {"temp_c": None, "freq_mhz": None, "throttled": None, "fan": None}
        self.temperature = []  # (t, temp_c) once per sample period
        if process is None:
            import psutil

            process = psutil.Process(os.getpid())
        self._proc = process
        self._proc.cpu_percent(None)
        self.cpu_percent = 0.0
        now = clock()
        self._t_start = now
        self._next_sample = now
        self._next_summary = now + summary_every_s if summary_every_s else None
        self._window_start = now
        self._window_predictions = 0
        self._cpu_start = self._window_cpu = self._cpu_seconds()

    def _cpu_seconds(self):
        """User + system CPU time of the process so far, in seconds."""
        times = self._proc.cpu_times()
        return times.user + times.system

    def _cpu_text(self, elapsed_s, predictions, cpu_s):
        """``cpu N%``, or ``cpu unavailable`` where the CPU time is evidently not measured."""
        if elapsed_s > CPU_STALL_WINDOW_S and predictions > 0 and cpu_s <= 0.0:
            return f"cpu {UNAVAILABLE}"
        return f"cpu {self.cpu_percent:.0f}%"

    def record(self, features_ms, inference_ms, total_ms, budget_ms):
        self.predictions += 1
        self.features_ms.add(features_ms)
        self.inference_ms.add(inference_ms)
        self.total_ms.add(total_ms)
        if total_ms > budget_ms:
            self.overruns += 1

    def tick(self, now=None):
        """Call from the loop; samples the system and returns a summary line when due."""
        now = self.clock() if now is None else now
        if now >= self._next_sample:
            self.system = self.probe.sample()
            self.cpu_percent = self._proc.cpu_percent(None)
            self.temperature.append((now - self._t_start, self.system["temp_c"]))
            self._next_sample = now + self.sample_every_s
        if self._next_summary is not None and now >= self._next_summary:
            self._next_summary = now + self.summary_every_s
            return self.summary(now)
        return None

    def summary(self, now=None, whole_run=False):
        """The summary line; the rate is over the last period, or the whole run."""
        now = self.clock() if now is None else now
        cpu_now = self._cpu_seconds()
        if whole_run:
            start, predictions, cpu_start = self._t_start, self.predictions, self._cpu_start
        else:
            start = self._window_start
            predictions = self.predictions - self._window_predictions
            cpu_start = self._window_cpu
        rate = predictions / max(now - start, 1e-9)
        cpu = self._cpu_text(now - start, predictions, cpu_now - cpu_start)
        self._window_start, self._window_predictions = now, self.predictions
        self._window_cpu = cpu_now
        lat = self.total_ms.summary()
        temp = self.system["temp_c"]
        freq = self.system["freq_mhz"]

        def ms(v):
            return "-" if v is None else f"{v:.2f}"

        return (
            f"{rate:.1f} pred/s | latency p50 {ms(lat['p50'])} ms p99 {ms(lat['p99'])} ms | "
            f"overruns {self.overruns} | temp "
            f"{UNAVAILABLE if temp is None else f'{temp:.1f} C'} | freq "
            f"{UNAVAILABLE if freq is None else f'{freq:.0f} MHz'} | throttled "
            f"{describe_throttled(self.system['throttled'])} | {cpu} | "
            f"rss {rss_mb():.0f} MB (peak {peak_rss_mb():.0f} MB) | dropped "
            f"{self.dropped_samples} | skipped windows {self.skipped_windows} | stalls "
            f"{self.stalls} | artifact windows {self.artifact_windows}"
            + (f" | stale {self.stale_predictions}" if self.stale_predictions else "")
            + ("" if self.model_kind is None else f" | model {self.model_kind}")
            + ("" if self.adapt_status is None else f" | adapt {self.adapt_status()}")
            + self._learn_text()
            + ("" if self.labels_status is None else f" | {self.labels_status()}")
            + self._hand_text()
        )

    def _learn_text(self):
        text = None if self.learn_status is None else self.learn_status()
        return "" if text is None else f" | learn {text}"

    def _hand_text(self):
        """`` | hand answering`` / ``not answering (N timeouts)`` for a hand that answers."""
        try:
            state = self.hand_state() if self.hand_state is not None else None
        except Exception:  # noqa: BLE001 - a summary line never fails on a hand's report
            state = None
        if not state or state.get("answering") is None:
            return ""
        if state["answering"]:
            return " | hand answering"
        return f" | hand not answering ({state.get('answer_timeouts', 0)} timeouts)"
