"""What the benchmarks share: timing summaries, chunked recordings, profiles, the machine.

Owns the small measuring tools that :mod:`benchmarks.pi5` and :mod:`benchmarks.floor` both
use, so that neither imports the other: :func:`summarize` (the summary every timing is
reported as), :func:`hop_chunks` (a recording as an endless stream of hops), the cProfile
table (:func:`profile_top`), :func:`machine_info` and :func:`source_state` (what every
``results.json`` records about where it was measured), the load average, a process's memory
from ``/proc``, CSV rows, whether an optional module is installed, and the commands' common
end (:func:`write_results`, :func:`bench_main`).  Imports nothing of the project but the
command-line plumbing (:mod:`edge.cliutil`).
"""

import csv
import importlib.util
import io
import json
import logging
import os
import platform
import pstats
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np
import psutil

from edge.cliutil import run, setup_logging

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]


def summarize(values):
    """mean, std, p50, p99, max and n of a sequence of milliseconds (None when empty)."""
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {"mean": None, "std": None, "p50": None, "p99": None, "max": None, "n": 0}
    p50, p99 = np.percentile(v, [50, 99])
    return {"mean": float(v.mean()), "std": float(v.std()), "p50": float(p50),
            "p99": float(p99), "max": float(v.max()), "n": int(v.size)}


def hop_chunks(emg, hop):
    """Chunks of ``hop`` samples of a recording, cycling forever.

    Parameters
    ----------
    emg : ndarray, shape (n_channels, n_samples)
    hop : int
    """
    n = emg.shape[1] // hop
    i = 0
    while True:
        yield emg[:, (i % n) * hop : (i % n + 1) * hop]
        i += 1


def load_average():
    """The 1, 5 and 15 minute load averages, rounded to two decimals."""
    return [round(v, 2) for v in os.getloadavg()]


def have_module(module):
    """Whether ``module`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def status_mb(pid, key):
    """A memory line of ``/proc/PID/status`` (``VmRSS``, ``VmHWM``) in MB, or None."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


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


def profile_top(profile, steps, n=12):
    """The ``n`` functions with the most own time, per step, and the profile as text.

    Parameters
    ----------
    profile : cProfile.Profile
        A profile of ``steps`` steps.
    steps : int

    Returns
    -------
    summary : dict
        ``steps``, ``ms_per_step_profiled`` and ``top`` (function, calls, own and cumulative
        milliseconds per step, share of the own time).
    text : str
        pstats' table of the 25 functions with the most own time.
    """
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


def write_results(out, results, markdown):
    """``results.json`` and ``report.md`` (from ``markdown(results)``) in ``out``, with the
    load average at the end of the run in ``results["machine"]``."""
    results["machine"]["load_average_end"] = list(os.getloadavg())
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "report.md").write_text(markdown(results))
    log.info("wrote %s and %s", out / "results.json", out / "report.md")


def bench_main(build_parser, benchmark, prog, argv=None):
    """A benchmark command: parse, log quietly unless ``-v``, run; the exit code (1 and one
    line for a user error)."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if not args.verbose:
        logging.getLogger("edge").setLevel(logging.WARNING)
    return run(benchmark, args, prog)
