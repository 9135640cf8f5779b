"""Per-sample timing, sustained temperature runs and the real daemon, as on the paper's Pi 5.

``python -m benchmarks.pi5 --bundle B --out DIR [--samples 500] [--duration SECONDS]
[--models trr,trr-simplified,mlp-tdf,crnn-raw,crnn-envelope,vemg2pose]``

For each model (the paper's rows: TRR, TRR simplified, MLP on TDF, and the raw-EMG baselines
CRNN on raw EMG, CRNN on the envelope and vemg2pose-style, :mod:`benchmarks.models`), in one
run (the raw-EMG rows have no authors' loop: it has no re-implementation of them):

1. **per sample**: ``--samples`` predictions on a synthetic recording, fed one hop (50
   samples) at a time through our path (:class:`edge.pipeline.Pipeline`, timed by its own
   :class:`edge.monitor.Monitor`) and, interleaved hop by hop, through the re-implemented
   authors' loop (:mod:`benchmarks.authors_loop`); feature and inference time per sample
   (mean, std, p50, p99) and the speed-up of ours;
2. **profile**: cProfile of our streaming features (and of the authors' loop) per step;
3. **sustained**: ``--duration`` seconds of our path at 10 Hz and as fast as possible,
   sampling CPU temperature, frequency, throttling and CPU% every second (a CSV per run and
   a temperature plot per model);

and once, for the bundle's model, 4. **daemon**: ``trr-edge run`` on the synthetic source as
a subprocess at 10 and 50 Hz: end-to-end latency from telemetry, peak RSS and CPU%.

Results go to ``DIR/results.json`` and ``DIR/report.md`` (plus CSVs and PNGs).  Without
pyriemann the authors' loop is skipped, without matplotlib the plots, without torch the rows
the bundle does not hold; the report says what was skipped.
"""

import cProfile
import csv
import importlib.util
import io
import json
import logging
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import psutil

from benchmarks import report
from benchmarks.authors_loop import BUFFER
from edge.cliutil import ArgumentParser, run, setup_logging
from edge.errors import UserError
from edge.monitor import Monitor, Stats, SystemProbe, describe_throttled

log = logging.getLogger("benchmarks.pi5")
PROG = "python -m benchmarks.pi5"
ROOT = Path(__file__).resolve().parents[1]

DAEMON_RATES = (10, 50)
MIN_DAEMON_S = 2.5  # the first prediction needs 1.2 s of signal
WARMUP = 10  # predictions of each path discarded before timing


# --------------------------------------------------------------------------- helpers


def summarize(values):
    """mean, std, p50, p99, max and n of a sequence of milliseconds (None when empty)."""
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {"mean": None, "std": None, "p50": None, "p99": None, "max": None, "n": 0}
    p50, p99 = np.percentile(v, [50, 99])
    return {"mean": float(v.mean()), "std": float(v.std()), "p50": float(p50),
            "p99": float(p99), "max": float(v.max()), "n": int(v.size)}


def make_monitor(capacity):
    """A :class:`Monitor` whose stage statistics keep ``capacity`` values (no summary line)."""
    mon = Monitor(SystemProbe(), summary_every_s=0)
    mon.features_ms, mon.inference_ms, mon.total_ms = (Stats(capacity) for _ in range(3))
    return mon


def hop_chunks(emg, hop):
    """Chunks of ``hop`` samples of a recording, cycling forever."""
    n = emg.shape[1] // hop
    i = 0
    while True:
        yield emg[:, (i % n) * hop : (i % n + 1) * hop]
        i += 1


def write_csv(path, rows):
    """Write a list of dicts (same keys) as CSV; None becomes an empty cell."""
    if not rows:
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else round(v, 4) if isinstance(v, float) else v)
                        for k, v in r.items()})


def _first_line(path, key):
    try:
        for line in Path(path).read_text().splitlines():
            if line.lower().startswith(key.lower()):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def machine_info():
    """CPU model, cores, OS, Python and library versions, load."""
    cpu = (_first_line("/proc/cpuinfo", "model name") or _first_line("/proc/cpuinfo", "Model")
           or platform.processor() or platform.machine())
    try:
        board = Path("/proc/device-tree/model").read_text().strip("\x00\n ")
    except OSError:
        board = None
    versions = {}
    for dist in ("numpy", "scipy", "onnxruntime", "pyriemann", "scikit-learn", "matplotlib",
                 "torch", "psutil"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    try:
        freq = psutil.cpu_freq()
    except (OSError, NotImplementedError):
        freq = None
    return {
        "cpu": cpu, "board": board, "arch": platform.machine(),
        "cores": os.cpu_count(), "cores_physical": psutil.cpu_count(logical=False),
        "max_freq_mhz": freq.max if freq and freq.max else None,
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "os": platform.platform(), "python": platform.python_version(),
        "onnxruntime": versions["onnxruntime"], "versions": versions,
        "is_raspberry_pi": bool(board and "raspberry pi" in board.lower()),
        "load_average_start": list(os.getloadavg()),
    }


def source_state():
    """The commit of the benchmarked code and whether ``edge/`` differs from it."""
    def git(*args):
        try:
            r = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                               timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    changed = git("status", "--porcelain", "--", "edge")
    return {"commit": commit, "edge_modified": None if changed is None else bool(changed)}


def recording_for(samples, hop, seed):
    """Synthetic EMG long enough for ``samples`` predictions after the warm-up."""
    from edge.synthetic import synthetic_recording

    n = 750 + (samples + 3 * WARMUP) * hop
    emg, _, _ = synthetic_recording(seed=seed, subject=1, minutes=max(n / 500.0 / 60.0, 0.2))
    return emg


# --------------------------------------------------------------------------- phases


def per_sample(row, emg, samples, with_authors, out):
    """Time ``samples`` predictions of our path and the authors' loop, hop by hop, interleaved.

    Returns
    -------
    ours, authors : dict
        Summaries (``feature_ms``, ``inference_ms``, ``total_ms``); ``authors`` is None
        without the authors' loop.
    """
    hop = row.spec.hop
    chunks = hop_chunks(emg, hop)
    ours = row.our_path()
    auth = row.authors_loop() if with_authors else None
    made_o = made_a = 0
    while made_o < WARMUP or (auth is not None and made_a < WARMUP):
        chunk = next(chunks)
        made_o += ours.push(chunk)
        if auth is not None:
            made_a += auth.push(chunk)
    ours.monitor = make_monitor(samples)
    if auth is not None:
        auth.monitor = make_monitor(samples)
    breakdown = []
    t_start = time.monotonic()
    while ours.monitor.predictions < samples or (auth is not None and
                                                 auth.monitor.predictions < samples):
        chunk = next(chunks)
        if ours.monitor.predictions < samples:
            ours.push(chunk)
        if auth is not None and auth.monitor.predictions < samples:
            if auth.push(chunk):
                breakdown.append({k: 1000.0 * v for k, v in auth.breakdown.items()})
        n = ours.monitor.predictions
        if n and n % 100 == 0 and (auth is None or auth.monitor.predictions == n):
            log.info("[%s] per sample: %d/%d predictions (%.0f s)", row.name, n, samples,
                     time.monotonic() - t_start)
    rows = []
    o = ours.monitor
    a = auth.monitor if auth is not None else None
    for i in range(samples):
        r = {"i": i, "ours_features_ms": o.features_ms.values()[i],
             "ours_inference_ms": o.inference_ms.values()[i],
             "ours_total_ms": o.total_ms.values()[i]}
        if a is not None:
            r.update({"authors_features_ms": a.features_ms.values()[i],
                      "authors_inference_ms": a.inference_ms.values()[i],
                      "authors_total_ms": a.total_ms.values()[i]})
            r.update({f"authors_{k}_ms": v for k, v in breakdown[i].items()})
        rows.append(r)
    write_csv(out / f"samples_{row.name}.csv", rows)

    def stats(mon):
        return {"feature_ms": summarize(mon.features_ms.values()),
                "inference_ms": summarize(mon.inference_ms.values()),
                "total_ms": summarize(mon.total_ms.values()), "overruns": mon.overruns}

    ours_s = stats(o)
    auth_s = None
    if a is not None:
        auth_s = stats(a)
        auth_s["breakdown_ms"] = {k: summarize([b[k] for b in breakdown]) for k in breakdown[0]}
    return ours_s, auth_s


def _top(profile, steps, n=12):
    """The ``n`` functions with the most own time, per step, and the profile as text."""
    st = pstats.Stats(profile)
    total = sum(v[2] for v in st.stats.values()) or 1e-12
    rows = []
    for (file, line, name), (_cc, ncalls, tottime, cumtime, _callers) in sorted(
            st.stats.items(), key=lambda kv: -kv[1][2])[:n]:
        where = name if file == "~" else f"{_short(file)}:{line}({name})"
        rows.append({"function": where, "calls_per_step": ncalls / steps,
                     "own_ms_per_step": 1000.0 * tottime / steps,
                     "cum_ms_per_step": 1000.0 * cumtime / steps,
                     "share": tottime / total})
    buf = io.StringIO()
    pstats.Stats(profile, stream=buf).strip_dirs().sort_stats("tottime").print_stats(25)
    return {"steps": steps, "ms_per_step_profiled": 1000.0 * total / steps, "top": rows}, \
        buf.getvalue()


def _short(file):
    """A source file's path relative to site-packages or the repository."""
    parts = Path(file).parts
    if "site-packages" in parts:
        return "/".join(parts[parts.index("site-packages") + 1:])
    try:
        return str(Path(file).resolve().relative_to(ROOT))
    except ValueError:
        return Path(file).name


def profile_features(row, emg, steps, with_authors, out):
    """cProfile of our streaming features (and the authors' loop's) over ``steps`` hops.

    For the CMTS rows it also times the authors' stateless step computed with our batch
    core (:func:`benchmarks.authors_loop.vectorised_step`).
    """
    from edge.features import StreamingFeatures

    result = {}
    hop = row.spec.hop
    if row.features == "cmts":
        sf = StreamingFeatures(row.spec, row.state, step=hop)
        push = sf.push
    else:
        path = row.our_path()
        path.model = _NoModel()
        push = path.push
    chunks = hop_chunks(emg, hop)
    for _ in range(row.spec.seq_len + WARMUP):
        push(next(chunks))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        push(next(chunks))
    prof.disable()
    result["ours"], text = _top(prof, steps)
    (out / f"profile_{row.name}_ours.txt").write_text(text)
    if with_authors:
        auth = row.authors_loop()
        auth.model = None
        a_steps = max(5, min(steps // 5, 50))
        recent = emg[:, :auth.buffer]
        auth.features(recent)
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(a_steps):
            auth.features(recent)
        prof.disable()
        result["authors"], text = _top(prof, a_steps)
        (out / f"profile_{row.name}_authors.txt").write_text(text)
    if row.features == "cmts":
        # the authors' stateless algorithm with our vectorised batch core instead of
        # pyriemann: what streaming saves, apart from pyriemann's per-window overhead
        from benchmarks.authors_loop import vectorised_step

        recent = emg[:, -BUFFER:]
        times = []
        for _ in range(max(5, min(steps, 200))):
            t0 = time.perf_counter()
            vectorised_step(row.spec, row.state, recent)
            times.append(1000.0 * (time.perf_counter() - t0))
        result["stateless_vectorised_ms"] = summarize(times[1:])
    return result


class _NoModel:
    """Stands in for the model when only the features are profiled."""

    def predict_one(self, seq):
        return seq[-1, :15]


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


def _proc_hwm_mb(pid):
    """Peak RSS (VmHWM) of a running process in MB, or None."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def synthetic_source_cpu(seconds=5.0):
    """CPU % of the daemon's synthetic source alone, read in real time as the daemon does.

    The source synthesises its EMG in-process (and polls for it); this is its share of the
    daemon's CPU%, which an armband would not cost.
    """
    from edge.sources.synthetic import SyntheticSource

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
                hwm = _proc_hwm_mb(proc.pid)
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


# --------------------------------------------------------------------------- driver


def parse_models(text):
    from benchmarks.models import ROWS

    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in ROWS]
    if bad or not names:
        raise ValueError(f"unknown model(s) {', '.join(bad) or repr(text)}; choose from "
                         f"{', '.join(ROWS)}")
    return list(dict.fromkeys(names))


def _models_arg(text):
    import argparse

    try:
        return parse_models(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _positive(kind):
    import argparse

    def check(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if v <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return v

    return check


def build_parser():
    from benchmarks.models import ROWS

    p = ArgumentParser(prog=PROG, description="Time the device path per sample (ours and the "
                       "authors' loop), run it sustained while sampling the CPU temperature, "
                       "and measure the daemon's latency, RSS and CPU.")
    p.add_argument("--bundle", required=True, help="bundle directory (its model is one row)")
    p.add_argument("--out", required=True, help="output directory (results.json, report.md, "
                   "CSVs, PNGs)")
    p.add_argument("--samples", type=_positive(int), default=500,
                   help="predictions timed per model (500, as in the paper)")
    p.add_argument("--duration", type=_positive(float), default=60.0,
                   help="seconds of each sustained run, and of each daemon run (60)")
    p.add_argument("--daemon-duration", type=_positive(float),
                   help=f"seconds of each daemon run (default --duration, at least "
                   f"{MIN_DAEMON_S:g})")
    p.add_argument("--models", type=_models_arg, default=",".join(ROWS),
                   help=f"comma-separated rows: {', '.join(ROWS)} (all)")
    p.add_argument("--no-daemon", action="store_true", help="skip the daemon runs")
    p.add_argument("--seed", type=int, default=0, help="synthetic recording and weights seed")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def _have(module):
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def bench_row(row, emg, args, results, with_authors, plots, out):
    """Per sample, profile and sustained runs of one model; results go into ``results``."""
    probe = SystemProbe()
    if not row.has_authors_loop:
        if with_authors:
            results["notes"].append(f"{row.name}: no authors' loop column: the authors' loop "
                                    "has no CRNN or vemg2pose re-implementation")
        with_authors = False
    log.info("[%s] per sample: %d predictions, ours%s", row.name, args.samples,
             " and the authors' loop interleaved hop by hop" if with_authors else "")
    ours, auth = per_sample(row, emg, args.samples, with_authors, out)
    results["models"][row.name] = {
        "weights": row.weights, "features": row.features, "n_features": row.n_features,
        "n_bands": row.spec.n_bands if row.features == "cmts" else None,
        "n_parameters": row.n_parameters, **ours}
    if row.weights == "random":
        fitted = {"cmts": "z-score and references", "tdf": "TDF z-score",
                  "raw": "z-score of the preprocessed EMG",
                  "envelope": "z-score of the EMG envelope"}[row.features]
        results["notes"].append(f"{row.name}: random weights of the right architecture "
                                f"({row.n_parameters} parameters; only time is measured); "
                                f"{fitted} fitted on the synthetic recording")
    if auth is not None:
        results["authors_loop"][row.name] = auth
        sp = results["speedup"][row.name] = report.speedups(ours, auth)
        log.info("[%s] features: ours %.3f ms, authors' loop %.2f ms (x%.0f); inference "
                 "%.3f ms", row.name, ours["feature_ms"]["mean"], auth["feature_ms"]["mean"],
                 sp["features"], ours["inference_ms"]["mean"])
    else:
        log.info("[%s] features %.3f ms, inference %.3f ms", row.name,
                 ours["feature_ms"]["mean"], ours["inference_ms"]["mean"])
    log.info("[%s] profile of the feature step", row.name)
    results["profile"][row.name] = profile_features(row, emg, args.samples, with_authors, out)
    runs = {}
    for key, rate in (("10hz", 10.0), ("max", None)):
        log.info("[%s] sustained %s for %g s", row.name,
                 "as fast as possible" if rate is None else "at 10 Hz", args.duration)
        summary, runs[key] = sustained(row, emg, args.duration, rate, probe)
        write_csv(out / f"sustained_{row.name}_{key}.csv", runs[key])
        results["sustained"].setdefault(row.name, {})[key] = summary
    if plots:
        report.temperature_png(runs, row.name, out / f"temperature_{row.name}.png")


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
        report.latency_png(results["daemon"], out)


def benchmark(args):
    from benchmarks.models import build_rows, bundle_kind
    from edge.bundle import load_bundle

    bundle = load_bundle(args.bundle)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    daemon_s = args.daemon_duration or args.duration
    if daemon_s < MIN_DAEMON_S and not args.no_daemon:
        log.info("daemon runs last %g s (the first prediction needs 1.2 s of signal)",
                 MIN_DAEMON_S)
        daemon_s = MIN_DAEMON_S
    skipped = {}
    with_authors = _have("pyriemann")
    if not with_authors:
        skipped["authors_loop"] = ("pyriemann is not installed (pip install 'trr-edge[bench]'): "
                                   "the authors' loop and the speed-ups are not measured")
    plots = _have("matplotlib")
    if not plots:
        skipped["plots"] = "matplotlib is not installed (pip install 'trr-edge[bench]'): no PNGs"
    if args.no_daemon:
        skipped["daemon"] = "--no-daemon"
    for why in skipped.values():
        log.warning("skipped: %s", why)
    results = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join(["python -m benchmarks.pi5", *sys.argv[1:]]),
        "machine": machine_info(),
        "source": source_state(),
        "config": {"bundle": str(args.bundle), "bundle_kind": bundle_kind(bundle),
                   "samples": args.samples, "duration_s": args.duration,
                   "daemon_duration_s": None if args.no_daemon else daemon_s,
                   "models": args.models, "seed": args.seed, "warmup_predictions": WARMUP,
                   "hop": bundle.spec.hop, "fs": bundle.spec.fs},
        "models": {}, "authors_loop": {}, "speedup": {}, "sustained": {}, "daemon": {},
        "profile": {}, "paper_pi5": report.PAPER_PI5, "skipped": skipped, "notes": [],
    }
    log.info("synthetic recording for %d predictions (seed %d)", args.samples, args.seed)
    emg = recording_for(args.samples, bundle.spec.hop, args.seed)
    with tempfile.TemporaryDirectory(prefix="trr-bench-") as work:
        rows, row_skips = build_rows(args.models, bundle, emg, work, args.seed)
        skipped.update(row_skips)
        for row in rows:
            bench_row(row, emg, args, results, with_authors, plots, out)
        if not args.no_daemon:
            bench_daemon(args.bundle, daemon_s, work, results, plots, out)
    results["machine"]["load_average_end"] = list(os.getloadavg())
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "report.md").write_text(report.markdown(results))
    log.info("wrote %s and %s", out / "results.json", out / "report.md")
    return 0


def main(argv=None):
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if not args.verbose:
        logging.getLogger("edge").setLevel(logging.WARNING)
    return run(benchmark, args, PROG)


if __name__ == "__main__":
    sys.exit(main())
