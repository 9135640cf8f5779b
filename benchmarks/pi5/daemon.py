"""The real daemon: ``trr-edge run`` on the synthetic source as a subprocess, at each rate.

Owns phase 4 of ``python -m benchmarks.pi5``: :func:`run_daemon` (one run: end-to-end
latency from its telemetry, RSS and peak RSS, CPU %, the CSVs and the log of the run),
:func:`synthetic_source_cpu` (the source's own share of the daemon's CPU) and
:func:`bench_daemon`, which runs both at every rate of :data:`DAEMON_RATES`.
"""

import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil

from benchmarks.measure import status_mb, summarize, write_csv
from benchmarks.report import latency_png
from edge.errors import UserError
from edge.sources.synthetic import SyntheticSource

log = logging.getLogger(__name__)

DAEMON_RATES = (10, 50)
MIN_DAEMON_S = 2.5  # the first prediction needs 1.2 s of signal


def synthetic_source_cpu(seconds=5.0):
    """CPU % of the daemon's synthetic source alone, read in real time as the daemon does.

    The source synthesises its EMG in-process (and polls for it); this is its share of the
    daemon's CPU%, which an armband would not cost.
    """
    src = SyntheticSource()
    src.start()
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        src.read()
    return 100.0 * (time.process_time() - c0) / (time.monotonic() - t0)


def run_daemon(bundle_path, rate, duration, workdir, out):
    """Run ``trr-edge run`` on the synthetic source; latency from telemetry, RSS and CPU%.

    Returns
    -------
    summary : dict
    """
    tele = Path(workdir) / f"telemetry_{rate}hz.jsonl"
    cmd = [sys.executable, "-m", "edge.cli", "run", "--bundle", str(bundle_path), "--source",
           "synthetic", "--hand", "none", "--rate", str(rate), "--duration", f"{duration:g}",
           "--telemetry", str(tele), "--summary-every", "10"]
    log.info("daemon at %d Hz for %g s: %s", rate, duration, " ".join(cmd[1:]))
    samples = []
    peak_hwm = None
    with open(out / f"daemon_{rate}hz.log", "w") as err:
        proc = psutil.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        t0 = time.monotonic()
        proc.cpu_percent(None)
        first_prediction = None
        cpu_time = None
        next_row = t0 + 1.0
        while proc.poll() is None:
            if time.monotonic() - t0 > duration + 120:
                proc.terminate()
                raise UserError(f"the daemon at {rate} Hz did not stop after {duration:g} s; "
                                f"see {out / f'daemon_{rate}hz.log'}")
            time.sleep(0.1)
            try:
                hwm = status_mb(proc.pid, "VmHWM")
                peak_hwm = hwm if hwm is not None else peak_hwm
                if time.monotonic() < next_row:
                    continue
                next_row += 1.0
                with proc.oneshot():
                    rss = proc.memory_info().rss / 2**20
                    cpu = proc.cpu_percent(None)
                    times = proc.cpu_times()
                    cpu_time = (time.monotonic() - t0, times.user + times.system)
            except psutil.NoSuchProcess:
                break
            if first_prediction is None and tele.exists() and tele.stat().st_size:
                first_prediction = time.monotonic() - t0
            samples.append({"t_s": time.monotonic() - t0, "rss_mb": rss, "cpu_percent": cpu,
                            "predicting": first_prediction is not None})
        code = proc.wait()
    if code != 0:
        raise UserError(f"the daemon at {rate} Hz exited with code {code}; see "
                        f"{out / f'daemon_{rate}hz.log'}")
    write_csv(out / f"daemon_{rate}hz.csv", samples)
    lines = tele.read_text().splitlines() if tele.exists() else []
    tel = [json.loads(x) for x in lines]
    write_csv(out / f"daemon_{rate}hz_latency.csv",
              [{"t": r["t"], "features_ms": r["features_ms"], "inference_ms": r["inference_ms"],
                "total_ms": r["total_ms"]} for r in tel])
    steady = [s["cpu_percent"] for s in samples if s["predicting"]]
    span = (tel[-1]["time"] - tel[0]["time"]) if len(tel) > 1 else None
    rss = [s["rss_mb"] for s in samples]
    return {
        "rate_hz": rate, "duration_s": duration, "predictions": len(tel),
        "predictions_per_s": (len(tel) - 1) / span if span else None,
        "total_ms": summarize([r["total_ms"] for r in tel]),
        "feature_ms": summarize([r["features_ms"] for r in tel]),
        "inference_ms": summarize([r["inference_ms"] for r in tel]),
        "peak_rss_mb": peak_hwm if peak_hwm is not None else (max(rss) if rss else None),
        "rss_mb_last": rss[-1] if rss else None,
        "cpu_percent_steady": float(np.mean(steady)) if steady else None,
        "cpu_percent_whole_run": 100.0 * cpu_time[1] / cpu_time[0] if cpu_time else None,
        "first_prediction_s": first_prediction,
        "command": " ".join(["python", *cmd[1:]]),
    }


def bench_daemon(bundle_path, seconds, work, results, plots, out):
    """The real daemon at each of :data:`DAEMON_RATES`; results go into ``results``."""
    results["daemon_synthetic_source_cpu_percent"] = synthetic_source_cpu(min(5.0, seconds))
    for rate in DAEMON_RATES:
        d = results["daemon"][f"{rate}hz"] = run_daemon(bundle_path, rate, seconds, work, out)
        log.info("daemon %d Hz: %d predictions, latency p50 %.2f ms p99 %.2f ms, peak RSS "
                 "%.0f MB, CPU %.1f%%", rate, d["predictions"], d["total_ms"]["p50"] or 0,
                 d["total_ms"]["p99"] or 0, d["peak_rss_mb"] or 0,
                 d["cpu_percent_steady"] or 0)
    if plots:
        latency_png(results["daemon"], out)
