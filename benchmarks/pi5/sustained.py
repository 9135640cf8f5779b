"""The sustained runs: our path for a while, paced or flat out, sampling the board each second.

Owns phase 3 of ``python -m benchmarks.pi5``: :func:`sustained` runs one row's path for
``--duration`` seconds at 10 Hz or as fast as possible and samples CPU temperature,
frequency, throttling and CPU % every second (the rows of the per-run CSV and of the
temperature plot), then summarises them.
"""

import logging
import time

import numpy as np
import psutil

from benchmarks.measure import hop_chunks
from benchmarks.pi5.per_sample import make_monitor
from edge.monitor import Stats, describe_throttled

log = logging.getLogger(__name__)


def sustained(row, emg, duration, rate, probe):
    """Our path for ``duration`` s at ``rate`` Hz (None: as fast as possible), sampled each second.

    Returns
    -------
    summary : dict
    samples : list of dict
        One per second: temperature, frequency, throttling, CPU%, predictions.
    """
    label = "max" if rate is None else f"{rate:g} Hz"
    capacity = int(duration * (5000 if rate is None else rate * 2)) + 100
    mon = make_monitor(capacity)
    path = row.our_path(monitor=mon)
    chunks = hop_chunks(emg, row.spec.hop)
    proc = psutil.Process()
    period = None if rate is None else 1.0 / rate
    while mon.predictions < 1:  # fill the first sequence before the clock starts
        path.push(next(chunks))
    mon.features_ms, mon.inference_ms, mon.total_ms = (Stats(capacity) for _ in range(3))
    mon.predictions = mon.overruns = 0
    proc.cpu_percent(None)
    psutil.cpu_percent(None)
    cpu0 = sum(proc.cpu_times()[:2])
    t0 = time.perf_counter()
    next_push, next_row, next_log = t0, t0 + 1.0, t0 + 10.0
    samples, seen = [], 0
    while True:
        now = time.perf_counter()
        if now - t0 >= duration:
            break
        if period is not None and now < next_push:
            time.sleep(max(0.0, min(next_push, next_row) - now))
        else:
            if period is not None:
                next_push += period
            path.push(next(chunks))
        now = time.perf_counter()
        if now >= next_row:
            next_row += 1.0
            sysinfo = probe.sample()
            n = mon.predictions
            recent = mon.total_ms.values()[seen:n] if n <= capacity else []
            samples.append({
                "t_s": now - t0, "temp_c": sysinfo["temp_c"], "freq_mhz": sysinfo["freq_mhz"],
                "throttled": None if sysinfo["throttled"] is None
                else f"0x{sysinfo['throttled']:x}",
                "fan": sysinfo["fan"], "cpu_percent": proc.cpu_percent(None),
                "cpu_percent_system": psutil.cpu_percent(None), "predictions": n - seen,
                "total_ms_mean": float(np.mean(recent)) if len(recent) else None})
            seen = n
        if now >= next_log:
            next_log += 10.0
            log.info("[%s] sustained %s: %.0f/%g s, %d predictions", row.name, label, now - t0,
                     duration, mon.predictions)
    elapsed = time.perf_counter() - t0
    cpu_run = 100.0 * (sum(proc.cpu_times()[:2]) - cpu0) / elapsed
    temps = [s["temp_c"] for s in samples if s["temp_c"] is not None]
    freqs = [s["freq_mhz"] for s in samples if s["freq_mhz"] is not None]
    throttled = sorted({s["throttled"] for s in samples if s["throttled"] is not None})
    summary = {
        "rate_hz": rate, "duration_s": elapsed, "predictions": mon.predictions,
        "predictions_per_s": mon.predictions / elapsed if elapsed else None,
        "feature_ms": mon.features_ms.summary(), "inference_ms": mon.inference_ms.summary(),
        "total_ms": mon.total_ms.summary(), "overruns": mon.overruns,
        "cpu_percent_mean": cpu_run,
        "samples": len(samples), "temperature_available": bool(temps),
        "temp_c_start": temps[0] if temps else None, "temp_c_end": temps[-1] if temps else None,
        "temp_c_max": max(temps) if temps else None,
        "freq_mhz_min": min(freqs) if freqs else None,
        "freq_mhz_max": max(freqs) if freqs else None,
        "throttled_seen": [describe_throttled(int(t, 16)) for t in throttled],
    }
    return summary, samples


