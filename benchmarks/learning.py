"""Learning while in use, measured: a live session of a person new to the bundle, with drift.

``python -m benchmarks.learning [--minutes 15] [--people 3] [--train-minutes 5] [--epochs 20]
[--drift 0.04] [--out docs/evaluation/learning] [--work DIR]``

1. A population bundle: ``--people`` synthetic people of one population (``edge.synthetic``
   population mode), ``--train-minutes`` each, trained with ``trr-export train`` and frozen
   with ``trr-export bundle``.
2. The live session: person ``people + 1`` (new to the bundle), ``--minutes`` long, with a
   slow drift of the contact gains (electrode k's muscle signal × exp(d_k · minutes), d_k
   drawn in ±``--drift``). A streamer process pushes it in real time over LSL: the EMG at
   500 Hz with its sample stamps, and labels as a camera would deliver them: 30 frames a
   second, the true angles plus MediaPipe-like noise (:data:`LABEL_NOISE_DEG` per angle,
   :data:`OUTLIER_SHARE` of frames off by :data:`OUTLIER_DEG`), stamped :data:`STAMP_LAG_MS`
   late (a camera stack's delay, for the daemon to estimate), and gaps when the hand leaves
   the view (spans of 2-8 s, about :data:`GAP_SHARE` of the time: rows of NaN).
3. Three real daemons read the same streams, each with telemetry: **learning off** (the bundle
   as it is, ``adapt.seconds: 0``), **adaptation only** (the default daemon), **learning on**
   (the default daemon with ``labels: lsl:...``, on a deploy directory's ``current``, and a
   real ``trr-edge learn`` beside it).
4. Scored per minute from the telemetry's raw angles against the true angles (AE, degrees),
   on the same predictions' samples for all three; the learner's and the daemon's decisions
   from the decisions log.

Writes ``results.json``, ``results.csv`` (per minute), ``table.md`` and ``learning.png`` in
``--out``. Figures are reported, never asserted.
"""

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from edge.learning import decisions
from edge.synthetic import SyntheticSubject

FS = 500.0
LABEL_FPS = 30.0
LABEL_NOISE_DEG = 4.0
OUTLIER_SHARE = 0.02
OUTLIER_DEG = 20.0
STAMP_LAG_MS = 60.0
GAP_SHARE = 0.12
CONDITIONS = (("off", "learning off (the bundle as it is)"),
              ("adapt", "adaptation only (the default daemon)"),
              ("learn", "learning on (adaptation + labels + learner)"))
EMG_STREAM = "trr-bench-emg"
LABEL_STREAM = "trr-bench-labels"
BIN = Path(sys.executable).parent


def log(text):
    print(time.strftime("%H:%M:%S"), text, flush=True)


def run(cmd, **kw):
    log("$ " + " ".join(str(c) for c in cmd))
    subprocess.run([str(c) for c in cmd], check=True, **kw)


# ---------------------------------------------------------------- the session
def drift_of(seed, scale):
    return np.random.default_rng([seed, 99]).uniform(-scale, scale, 8)


def session(seed, person, minutes, drift):
    """The live session's EMG (8, n) and true angles (15, n)."""
    gen = SyntheticSubject(seed, person, FS, population=True, contact_drift=drift)
    n = int(round(minutes * 60 * FS))
    parts = [gen.generate(min(5000, n - i)) for i in range(0, n, 5000)]
    emg = np.concatenate([p[0] for p in parts], axis=1).astype(np.float32)
    angles = np.concatenate([p[2] for p in parts], axis=1).astype(np.float32)
    return emg, angles


def camera_labels(angles, seed):
    """Frame times (s from the first sample), labels (frames, 15) with noise and gaps."""
    rng = np.random.default_rng([seed, 98])
    n = angles.shape[1]
    times = np.arange(0.0, n / FS, 1.0 / LABEL_FPS)
    idx = np.minimum(np.round(times * FS).astype(int), n - 1)
    y = angles[:, idx].T + rng.normal(0, LABEL_NOISE_DEG, (len(times), 15))
    out = rng.random(len(times)) < OUTLIER_SHARE
    y[out] += rng.choice([-1, 1], (out.sum(), 15)) * OUTLIER_DEG
    # the hand leaves the view: spans of 2-8 s, starting so that about GAP_SHARE is lost
    t, total = 0.0, n / FS
    while t < total:
        t += rng.exponential(5.0 / GAP_SHARE)
        length = rng.uniform(2.0, 8.0)
        y[(times >= t) & (times < t + length)] = np.nan
        t += length
    return times, y.astype(np.float32)


def stream(work, wait_s):
    """The streamer process: EMG and labels over LSL in real time."""
    from mne_lsl import lsl

    emg = np.load(work / "emg.npy", mmap_mode="r")
    times = np.load(work / "label_times.npy")
    labels = np.load(work / "labels.npy")
    info = lsl.StreamInfo(EMG_STREAM, "EMG", 8, FS, "float32", "bench-emg")
    info.set_channel_units("microvolts")
    emg_out = lsl.StreamOutlet(info, chunk_size=25)
    linfo = lsl.StreamInfo(LABEL_STREAM, "Angles", 15, 0.0, "float32", "bench-labels")
    lab_out = lsl.StreamOutlet(linfo)
    log(f"streamer: outlets open; waiting {wait_s:.0f} s for the daemons to connect")
    time.sleep(wait_s)
    n = emg.shape[1]
    t0 = lsl.local_clock()
    (work / "t0.json").write_text(json.dumps({"t0": t0}))
    k, j, chunk = 0, 0, 25
    lag = STAMP_LAG_MS / 1000.0
    delivery = 0.1  # a frame is delivered this long after its capture
    next_progress = 60.0
    while k < n:
        now = lsl.local_clock() - t0
        due = min(n, int(now * FS) + 1)
        while k + chunk <= due:
            emg_out.push_chunk(np.ascontiguousarray(emg[:, k:k + chunk].T),
                               t0 + (k + np.arange(chunk)) / FS)
            k += chunk
        while j < len(times) and times[j] + delivery <= now:
            lab_out.push_sample(labels[j], t0 + times[j] + lag)
            j += 1
        if now >= next_progress:
            log(f"streamer: {now / 60:.0f} of {n / FS / 60:.0f} min streamed")
            next_progress += 60.0
        time.sleep(0.01)
    log("streamer: done")


# ---------------------------------------------------------------- set-up
def make_bundle(work, args):
    people = work / "people"
    run([BIN / "trr-export", "synth", "--out", people, "--count", args.people,
         "--minutes", args.train_minutes, "--seed", args.seed, "--population"])
    run([BIN / "trr-export", "train", "--data", people, "--out", work / "run",
         "--epochs", args.epochs, "--seed", args.seed])
    run([BIN / "trr-export", "bundle", "--run", work / "run", "--out", work / "bundle"])


def config(work, name, bundle, extra=None):
    cfg = {"bundle": str(bundle), "source": f"lsl:{EMG_STREAM}", "hand": "none",
           "rate_hz": 10, "telemetry": str(work / f"{name}.jsonl"),
           "monitor": {"summary_every_s": 30},
           "lsl": {"resolve_s": 2.0},
           # the inlets open while the streamer waits: no stall (and no new inlet) before
           # its first sample, so sample 0 of every daemon is sample 0 of the session
           "stream": {"stall_ms": 60000}}
    cfg.update(extra or {})
    path = work / f"{name}.yaml"
    path.write_text(json.dumps(cfg, indent=1))  # JSON is YAML
    return path


def start(cmd, logfile):
    log("& " + " ".join(str(c) for c in cmd) + f" > {logfile.name}")
    return subprocess.Popen([str(c) for c in cmd], stdout=logfile, stderr=subprocess.STDOUT,
                            start_new_session=True)


def stop(proc, timeout=20):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# ---------------------------------------------------------------- the learner's load
def load(work, args, out):
    """The control loop's latency and CPU at 50 Hz, the learner stopped and then training
    back to back (``nice -n 15``, as its unit runs it)."""
    import psutil

    emg, angles = session(args.seed, args.people + 1, args.load_minutes, drift_of(args.seed,
                                                                                  args.drift))
    times, labels = camera_labels(angles, args.seed)
    np.save(work / "emg.npy", emg)
    np.save(work / "label_times.npy", times)
    np.save(work / "labels.npy", labels)
    device = work / "load-device"
    if device.exists():
        shutil.rmtree(device)
    run([BIN / "trr-edge", "deploy", "--bundle", work / "bundle", "--to", device,
         "--name", "start"])
    extra = {"labels": {"source": f"lsl:{LABEL_STREAM}"}, "rate_hz": 50,
             "learn": {"keep_dir": str(device / "keep"), "every_labelled_s": 10,
                       "min_free_mb": 50}}
    cfg = config(work, "load", device / "current", extra)
    (work / "load.jsonl").unlink(missing_ok=True)
    logs = {k: open(work / f"load-{k}.log", "w") for k in ("daemon", "learner", "stream")}
    daemon = start([BIN / "trr-edge", "run", "--config", cfg, "--duration",
                    args.load_minutes * 60 + args.wait + 30], logs["daemon"])
    streamer = start([sys.executable, "-m", "benchmarks.learning", "--stream", work,
                      "--wait", args.wait], logs["stream"])
    proc = psutil.Process(daemon.pid)
    t0 = time.time() + args.wait
    phases = {}
    learner = None

    def cpu():
        c = proc.cpu_times()
        return time.time(), c.user + c.system

    total = args.load_minutes * 60
    marks = {"without the learner": (60.0, total / 2 - 10, False),
             "with the learner training": (total / 2 + 20, total - 10, True)}
    for name, (a, b, learning) in marks.items():
        if learning and learner is None:
            learner = start(["nice", "-n", "15", BIN / "trr-edge", "learn", "--config", cfg],
                            logs["learner"])
            lproc = psutil.Process(learner.pid)
        time.sleep(max(0.0, t0 + a - time.time()))
        w0, c0 = cpu()
        l0 = sum(lproc.cpu_times()[:2]) if learner is not None else 0.0
        time.sleep(max(0.0, t0 + b - time.time()))
        w1, c1 = cpu()
        l1 = sum(lproc.cpu_times()[:2]) if learner is not None else 0.0
        phases[name] = {"wall": (w0, w1), "daemon_cpu_pct": 100 * (c1 - c0) / (w1 - w0),
                        "learner_cpu_pct": 100 * (l1 - l0) / (w1 - w0)}
        log(f"{name}: daemon {phases[name]['daemon_cpu_pct']:.1f} % of a core")
    streamer.wait()
    for p in (daemon, learner):
        if p is not None:
            stop(p)
    for f in logs.values():
        f.close()
    rows = [json.loads(line) for line in open(work / "load.jsonl")]
    for ph in phases.values():
        w0, w1 = ph.pop("wall")
        tot = np.array([r["total_ms"] for r in rows if w0 <= r["time"] <= w1])
        ph.update(predictions=int(tot.size), p50_ms=float(np.percentile(tot, 50)),
                  p99_ms=float(np.percentile(tot, 99)), max_ms=float(tot.max()))
    phases["decisions"] = decisions.count(decisions.read(device / "keep"))
    (out / "load.json").write_text(json.dumps(phases, indent=1))
    for k, v in phases.items():
        print(k, v)
    return phases


# ---------------------------------------------------------------- scoring
def telemetry(path):
    t, raw = [], []
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            t.append(row["t"])
            raw.append(row["raw"])
    return np.asarray(t, dtype=np.int64), np.asarray(raw, dtype=float)


def per_minute(t, raw, angles, minutes):
    ok = t < angles.shape[1]
    t, raw = t[ok], raw[ok]
    err = np.abs(raw - angles[:, t].T).mean(axis=1)
    minute = (t / FS / 60).astype(int)
    return [float(err[minute == m].mean()) if (minute == m).any() else float("nan")
            for m in range(int(minutes))], err, t


def swaps_of(log_text):
    """Minutes of the session at which the learning daemon swapped models (its log)."""
    import re

    return [int(m.group(1)) / FS / 60.0
            for m in re.finditer(r"(?:reloaded|rolled back) in \d+ ms from sample (\d+)",
                                 log_text)]


def plot(rows, path, swaps=()):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for key, label in CONDITIONS:
        ax.plot(np.arange(1, len(rows[key]) + 1), rows[key], marker="o", label=label)
    for i, m in enumerate(swaps):
        ax.axvline(m + 0.5, color="tab:green", alpha=0.25, lw=1,
                   label="a learned model deployed" if i == 0 else None)
    ax.set_xlabel("minute of the session")
    ax.set_ylabel("mean absolute error (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.learning", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=15.0, help="length of the live session")
    p.add_argument("--people", type=int, default=3, help="people the bundle is trained on")
    p.add_argument("--train-minutes", type=float, default=5.0, help="minutes per person")
    p.add_argument("--epochs", type=int, default=20, help="epochs of the bundle's training")
    p.add_argument("--drift", type=float, default=0.04,
                   help="contact-gain drift, log-gain per minute, drawn in ±this per electrode")
    p.add_argument("--every", type=float, default=120.0,
                   help="learn.every_labelled_s of the learner")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/evaluation/learning", help="report directory")
    p.add_argument("--work", help="working directory (default: a temporary one, removed)")
    p.add_argument("--load", action="store_true",
                   help="instead: the control loop's latency and CPU at 50 Hz without and with "
                        "the learner training (writes load.json)")
    p.add_argument("--load-minutes", type=float, default=6.0, help="length of the --load run")
    p.add_argument("--stream", metavar="WORK", help=argparse.SUPPRESS)
    p.add_argument("--wait", type=float, default=20.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.stream:
        return stream(Path(args.stream), args.wait)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = None
    if args.work:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    else:
        work = Path(tmp := tempfile.mkdtemp(prefix="trr-learning-"))
    t_start = time.time()
    try:
        if not (work / "bundle").exists():
            make_bundle(work, args)
        if args.load:
            load(work, args, out)
            return 0
        person = args.people + 1
        drift = drift_of(args.seed, args.drift)
        emg, angles = session(args.seed, person, args.minutes, drift)
        times, labels = camera_labels(angles, args.seed)
        np.save(work / "emg.npy", emg)
        np.save(work / "label_times.npy", times)
        np.save(work / "labels.npy", labels)
        device = work / "device"
        if device.exists():
            shutil.rmtree(device)
        run([BIN / "trr-edge", "deploy", "--bundle", work / "bundle", "--to", device,
             "--name", "start"])
        learn_extra = {"labels": {"source": f"lsl:{LABEL_STREAM}"},
                       "learn": {"keep_dir": str(device / "keep"),
                                 "every_labelled_s": args.every, "min_free_mb": 50}}
        cfgs = {"off": config(work, "off", work / "bundle", {"adapt": {"seconds": 0}}),
                "adapt": config(work, "adapt", work / "bundle"),
                "learn": config(work, "learn", device / "current", learn_extra)}
        for key in cfgs:
            (work / f"{key}.jsonl").unlink(missing_ok=True)
        duration = args.minutes * 60 + args.wait + 30
        procs = {}
        logs = {}
        for key, path in cfgs.items():
            logs[key] = open(work / f"{key}.log", "w")
            procs[key] = start([BIN / "trr-edge", "run", "--config", path,
                                "--duration", duration], logs[key])
        logs["learner"] = open(work / "learner.log", "w")
        procs["learner"] = start([BIN / "trr-edge", "learn", "--config", cfgs["learn"]],
                                 logs["learner"])
        logs["stream"] = open(work / "stream.log", "w")
        streamer = start([sys.executable, "-m", "benchmarks.learning", "--stream", work,
                          "--wait", args.wait], logs["stream"])
        log(f"session of {args.minutes:g} min streaming; logs in {work}")
        streamer.wait()
        time.sleep(5)
        for proc in procs.values():
            stop(proc)
        for f in logs.values():
            f.close()
        # scored per second of the session (a swap restarts the windows at another phase,
        # so the three daemons' predictions do not share samples): the seconds where all
        # three made predictions, each second's mean error, then means over those seconds
        per_s = {}
        for key, _ in CONDITIONS:
            t, raw = telemetry(work / f"{key}.jsonl")
            _, err, ts = per_minute(t, raw, angles, args.minutes)
            sec = ts // int(FS)
            per_s[key] = {int(k): float(err[sec == k].mean()) for k in np.unique(sec)}
        common = sorted(set.intersection(*(set(v) for v in per_s.values())))
        rows = {k: [float(np.mean([per_s[k][c] for c in common if c // 60 == m]))
                    if any(c // 60 == m for c in common) else float("nan")
                    for m in range(int(args.minutes))] for k, _ in CONDITIONS}
        last5 = [c for c in common if c >= (args.minutes - 5) * 60]
        totals = {}
        for key, _ in CONDITIONS:  # every daemon read the session from its first sample on
            text = (work / f"{key}.log").read_text()
            lines = [ln for ln in text.splitlines() if "run total:" in ln]
            totals[key] = lines[-1].split("run total:", 1)[1].strip() if lines else None
            recs = decisions.read(device / "keep")
        counts = decisions.count(recs)
        result = {
            "minutes": args.minutes, "people": args.people, "train_minutes": args.train_minutes,
            "epochs": args.epochs, "drift": drift.tolist(), "every_labelled_s": args.every,
            "label_noise_deg": LABEL_NOISE_DEG, "stamp_lag_ms": STAMP_LAG_MS,
            "gap_share": GAP_SHARE, "labelled_share": float(np.isfinite(labels[:, 0]).mean()),
            "per_minute": rows,
            "common_seconds": len(common),
            "mean_common": {k: float(np.mean([per_s[k][c] for c in common]))
                            for k, _ in CONDITIONS},
            "last5_common": {k: float(np.mean([per_s[k][c] for c in last5]))
                             for k, _ in CONDITIONS},
            "decisions": counts, "decision_log": recs, "run_totals": totals,
            "swaps_min": swaps_of((work / "learn.log").read_text()),
            "wall_s": round(time.time() - t_start, 1),
        }
        (out / "results.json").write_text(json.dumps(result, indent=1))
        with open(out / "results.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["minute"] + [k for k, _ in CONDITIONS])
            for m in range(int(args.minutes)):
                w.writerow([m + 1] + [f"{rows[k][m]:.3f}" for k, _ in CONDITIONS])
        lines = ["| minute | " + " | ".join(label for _, label in CONDITIONS) + " |",
                 "|---|" + "---|" * len(CONDITIONS)]
        for m in range(int(args.minutes)):
            lines.append(f"| {m + 1} | " + " | ".join(f"{rows[k][m]:.2f}"
                                                      for k, _ in CONDITIONS) + " |")
        lines.append("| whole session (the same seconds) | " + " | ".join(
            f"{result['mean_common'][k]:.2f}" for k, _ in CONDITIONS) + " |")
        lines.append("| last 5 min | " + " | ".join(
            f"{result['last5_common'][k]:.2f}" for k, _ in CONDITIONS) + " |")
        lines.append("")
        lines.append("decisions: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
        (out / "table.md").write_text("\n".join(lines) + "\n")
        plot(rows, out / "learning.png", result["swaps_min"])
        print("\n".join(lines))
        log(f"wrote {out}/results.json, results.csv, table.md, learning.png")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
