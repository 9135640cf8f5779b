"""The daemon runs: ``trr-edge run`` as a subprocess, the sources alone, the pipeline paced.

Owns what the floor benchmark measures of the running daemon: :func:`run_daemon` (``trr-edge
run`` on one source at one rate, adapted or not, from this checkout or an older tree, with a
look at ``sys.modules`` at its first prediction: CPU %, RSS, telemetry latencies, time to the
first prediction), :func:`source_alone_cpu` and :func:`paced_pipeline_cpu` (how much of the
daemon's CPU is the source's and how much the computation's, the latter per tree in a
subprocess) and :func:`daemon_phase`, which runs them all for every source, rate and
adaptation, ours alternating with the older tree's.

The adaptation: "not adapted" is ``--adapt 0`` (the artifact gate still on, with the bundle's
statistics), "adapted" ``--adapt ADAPT_S`` with the CPU measured from a second after the
switch on (the steady state the default configuration reaches after its first minute; the
switch itself is one pause, logged by the daemon).
"""

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from benchmarks.floor.before import old_module
from benchmarks.measure import ROOT, load_average, status_mb, summarize
from edge.errors import UserError
from edge.sources.mindrove import MindroveSource
from edge.sources.recording_file import write_playback_file
from edge.sources.synthetic import SyntheticSource
from edge.synthetic import synthetic_recording

log = logging.getLogger(__name__)

#: Seconds of signal the "adapted" runs adapt on (the default 60 would make every run a
#: minute longer; the steady state after the switch does not depend on it).
ADAPT_S = 5.0
#: The adaptations of a daemon run: name -> (extra arguments, seconds to wait before the CPU
#: is measured, from the first prediction).
ADAPTATIONS = {"not adapted": (("--adapt", "0"), 0.0),
               "adapted": (("--adapt", f"{ADAPT_S:g}"), ADAPT_S + 1.0)}

#: Modules the device path must not need (and those whose absence is worth saying).
WATCHED_MODULES = ("torch", "mne", "matplotlib", "pyriemann", "sklearn", "scipy.signal",
                   "scipy.stats", "scipy.interpolate", "scipy.optimize", "h5py", "yaml")


def write_playback(path, seconds, seed):
    """A playback file of synthetic EMG, long enough for ``seconds`` of streaming: of the
    person the synthetic source streams and the demo bundle is trained on (subject 1; of
    another person an un-adapted daemon's artifact gate refuses nearly every window, and a
    daemon that makes 0.2 predictions a second measures nothing)."""
    emg, _, _ = synthetic_recording(seed=seed, subject=1, minutes=(seconds + 15.0) / 60.0)
    write_playback_file(emg, path)
    return path


#: ``trr-edge run`` with a look at ``sys.modules`` (and VmRSS) at its first prediction:
#: the daemon's own command line, one spy on the model (a Python call per prediction).
DAEMON_CODE = """
import json, sys
import edge.model

seen = {}
_predict = edge.model.Model.predict_one


def spy(self, sequence):
    if not seen:
        seen["modules"] = sorted(sys.modules)
        with open("/proc/self/status") as f:
            seen["rss_mb"] = next((int(x.split()[1]) / 1024 for x in f
                                   if x.startswith("VmRSS:")), None)
    return _predict(self, sequence)


edge.model.Model.predict_one = spy
from edge.cli import main

code = main(sys.argv[1:])
print(json.dumps(seen))
sys.exit(code)
"""


def tree_env(tree):
    """The environment of a subprocess whose ``edge`` is ``tree``'s (this checkout's
    ``benchmarks`` behind it)."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(tree), str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))


def run_daemon(bundle_path, source, rate, seconds, workdir, tree=None, extra=(), settle=0.0):
    """``trr-edge run`` in a subprocess (from ``tree``, default this checkout), with ``extra``
    arguments (e.g. ``--adapt 5``).

    Returns
    -------
    dict
        CPU % from ``settle`` seconds after the first prediction on (past an adaptation's
        switch, for instance), current RSS (median VmRSS then) and peak
        (VmHWM), telemetry latencies, time to the first prediction, and what was imported
        at the first prediction.
    """
    tree = ROOT if tree is None else Path(tree)
    tele = Path(workdir) / f"telemetry_{os.getpid()}_{time.monotonic_ns()}.jsonl"
    argv = ["run", "--bundle", str(bundle_path), "--source", source, "--hand", "none",
            "--rate", f"{rate:g}", "--duration", f"{seconds:g}", "--telemetry", str(tele),
            *extra]
    cmd = [sys.executable, "-c", DAEMON_CODE, *argv]
    env = tree_env(tree)
    load0 = load_average()
    with tempfile.TemporaryFile() as out_f, tempfile.TemporaryFile() as err_f:
        proc = psutil.Popen(cmd, cwd=tree, env=env, stdout=out_f, stderr=err_f)
        started = proc.create_time()  # cached now: it is unknown once the process has gone
        t_first = t_measure = cpu_first = cpu_last = None
        rss, hwm = [], None
        deadline = time.monotonic() + seconds + 120
        while proc.poll() is None:
            if time.monotonic() > deadline:
                proc.kill()
                raise UserError(f"the daemon ({source}, {rate:g} Hz) did not stop after "
                                f"{seconds:g} s; run it by hand: python -m edge.cli "
                                f"{' '.join(argv)}")
            time.sleep(0.1)
            try:
                times = proc.cpu_times()
                now = time.monotonic()
                if t_first is None and tele.exists() and tele.stat().st_size:
                    t_first = now
                if t_first is not None and cpu_first is None and now >= t_first + settle:
                    t_measure, cpu_first = now, times.user + times.system
                if cpu_first is not None:
                    cpu_last = (now, times.user + times.system)
                    value = status_mb(proc.pid, "VmRSS")
                    if value is not None:
                        rss.append(value)
                    hwm = status_mb(proc.pid, "VmHWM") or hwm
            except psutil.NoSuchProcess:
                break
        out_f.seek(0)
        err_f.seek(0)
        out = out_f.read().decode(errors="replace").strip().splitlines()
        err = err_f.read().decode(errors="replace")
    if proc.wait() != 0:
        raise UserError(f"the daemon ({source}, {rate:g} Hz) exited with code "
                        f"{proc.returncode}: {err.strip()[-500:]}")
    rows = [json.loads(x) for x in tele.read_text().splitlines()] if tele.exists() else []
    tele.unlink(missing_ok=True)
    seen = json.loads(out[-1]) if out else {}
    if not rows or "modules" not in seen:
        raise UserError(f"the daemon ({source}, {rate:g} Hz) made no prediction in "
                        f"{seconds:g} s: {err.strip()[-500:]}")
    steady = None
    if cpu_last is not None and cpu_last[0] > t_measure:
        steady = 100.0 * (cpu_last[1] - cpu_first) / (cpu_last[0] - t_measure)
    mods = seen["modules"]
    return {
        "source": source.split(":")[0], "rate_hz": rate, "seconds": seconds,
        "arguments": list(extra), "settle_s": settle,
        "predictions": len(rows), "cpu_percent": steady,
        "rss_mb": float(np.median(rss)) if rss else None, "peak_rss_mb": hwm,
        "total_ms": summarize([r["total_ms"] for r in rows]),
        "features_ms": summarize([r["features_ms"] for r in rows]),
        "inference_ms": summarize([r["inference_ms"] for r in rows]),
        "first_prediction_s": rows[0]["time"] - started,
        "at_first_prediction": {"modules": len(mods), "rss_mb": seen.get("rss_mb"),
                                "watched_present": [m for m in WATCHED_MODULES if m in mods]},
        "load_average": [load0, load_average()],
        "command": "python -m edge.cli " + " ".join(argv),
    }


def source_alone_cpu(make, seconds=3.0, read=True):
    """CPU % of a source read in real time, as the daemon does, with nothing else (``read``
    False: started and never read, what its own threads cost)."""
    src = make()
    src.start()
    try:
        t0, c0 = time.monotonic(), time.process_time()
        while time.monotonic() - t0 < seconds:
            if read:
                src.read()
            else:
                time.sleep(0.02)
        return 100.0 * (time.process_time() - c0) / (time.monotonic() - t0)
    finally:
        src.stop()


#: The pipeline alone, paced, in a subprocess whose ``edge`` is a given tree's: argv is
#: BUNDLE RATE SECONDS ADAPT_S SEED, the result one JSON line.
PACED_CODE = """
import json, sys, time
from benchmarks.measure import hop_chunks
from edge.bundle import load_bundle
from edge.config import Config
from edge.daemon import make_guard
from edge.model import Model
from edge.pipeline import Pipeline, adapt_options, step_for_rate
from edge.synthetic import synthetic_recording

bundle_path, rate, seconds, adapt_s, seed = sys.argv[1:6]
rate, seconds, adapt_s = float(rate), float(seconds), float(adapt_s)
bundle = load_bundle(bundle_path)
cfg = Config()
cfg.adapt.seconds = adapt_s
step = step_for_rate(bundle.spec, rate)
pipe = Pipeline(bundle, Model(bundle), step, make_guard(bundle, cfg),
                saturation=cfg.stream.saturation_uv, settle=cfg.stream.settle_samples,
                **adapt_options(cfg))
emg = synthetic_recording(seed=int(seed), minutes=max(0.5, (adapt_s + 5) / 60))[0]
chunks = hop_chunks(emg, step)
# past the first window sequence, and past the switch when adapting
warm = bundle.spec.context + (int((adapt_s + 0.5) * bundle.spec.fs) if adapt_s else 0)
for _ in range(warm // step + 1):
    pipe.push(next(chunks))
status = pipe.adapt_state()
made, due = 0, time.monotonic()
t0, c0 = time.monotonic(), time.process_time()
while time.monotonic() - t0 < seconds:
    due += step / bundle.spec.fs
    wait = due - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    made += pipe.push(next(chunks))
cpu = time.process_time() - c0
print(json.dumps({"rate_hz": rate, "cpu_percent": 100.0 * cpu / (time.monotonic() - t0),
                  "predictions": made, "ms_per_prediction": 1000.0 * cpu / max(made, 1),
                  "adapt": status}))
"""


def paced_pipeline_cpu(bundle_path, rate, seconds, adapt_s=0.0, seed=0, tree=None):
    """CPU % of the pipeline alone (features, model, guard; the daemon's default stream and
    gate options, adapted on ``adapt_s`` seconds of signal or not at all; no source, sink or
    telemetry) paced as the daemon is: sleep until the next step's samples are due, push
    them. The part of the daemon's CPU that this machine's cold wake-ups leave to the
    computation itself; from ``tree``'s ``edge`` (default this checkout), in a subprocess."""
    tree = ROOT if tree is None else Path(tree)
    env = tree_env(tree)
    cmd = [sys.executable, "-c", PACED_CODE, str(bundle_path), f"{rate:g}", f"{seconds:g}",
           f"{adapt_s:g}", str(seed)]
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True,
                          timeout=seconds + 300)
    if done.returncode != 0 or not done.stdout.strip():
        raise UserError(f"the paced pipeline ({tree}, {rate:g} Hz) failed: "
                        f"{done.stderr.strip()[-500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def daemon_phase(bundle, bundle_path, args, work, before_tree):
    """Every (source, rate, adaptation) for our tree and, alternating, the older one; the
    sources alone; the pipeline alone, paced, adapted and not, per tree."""
    playback = write_playback(Path(work) / "playback.csv", args.daemon_seconds + ADAPT_S + 1,
                              args.seed)
    specs = {"synthetic": "synthetic", "playback": f"playback:{playback}"}
    runs = []
    trees = [("ours", None)] + ([("before", before_tree)] if before_tree else [])
    for source in args.sources:
        for rate in args.rates:
            for adaptation in args.adaptations:
                extra, settle = ADAPTATIONS[adaptation]
                for label, tree in trees:
                    log.info("daemon: %s, %s, %g Hz, %s, %g s", label, source, rate,
                             adaptation, args.daemon_seconds)
                    r = run_daemon(bundle_path, specs[source], rate,
                                   args.daemon_seconds + settle, work, tree, extra, settle)
                    r["code"], r["adaptation"] = label, adaptation
                    r["first_prediction_overhead_s"] = \
                        r["first_prediction_s"] - bundle.spec.context / bundle.spec.fs
                    runs.append(r)
    alone = {}
    if "synthetic" in args.sources:
        alone["synthetic, ours"] = source_alone_cpu(SyntheticSource)
        if before_tree:
            old_src = old_module(before_tree, "sources.synthetic")
            alone["synthetic, before"] = source_alone_cpu(old_src.SyntheticSource)
    if "playback" in args.sources:
        def board():
            return MindroveSource(playback_file=str(playback))

        # the SDK's playback board runs a thread of its own, which the armband's board does not
        alone["playback board, never read (the SDK's thread)"] = source_alone_cpu(board,
                                                                                  read=False)
        alone["playback, ours"] = source_alone_cpu(board)
    log.info("the pipeline alone, paced, at %s Hz", ", ".join(f"{r:g}" for r in args.rates))
    paced = []
    for rate in args.rates:
        for adaptation in args.adaptations:
            for label, tree in trees:
                r = paced_pipeline_cpu(bundle_path, rate, min(10.0, args.daemon_seconds),
                                       ADAPT_S if adaptation == "adapted" else 0.0,
                                       args.seed, tree)
                r["code"], r["adaptation"] = label, adaptation
                paced.append(r)
    return {"runs": runs, "source_alone_cpu_percent": alone, "paced_pipeline": paced,
            "context_s": bundle.spec.context / bundle.spec.fs, "adapt_s": ADAPT_S}
