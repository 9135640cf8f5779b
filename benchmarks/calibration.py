"""Calibrating a population model, measured: which fine-tuning schedule, and how long it takes.

``python -m benchmarks.calibration [--population 5] [--minutes 4] [--pop-epochs 40]
[--targets 2] [--target-minutes 9] [--calibration-minutes 2] [--adapt 60]
[--out benchmarks/results/calibration.json]`` — on population-mode synthetic people
(``edge.synthetic``, ``population=True``: one shared anatomy, personal perturbations):

- a population run: TRR trained on people 1..``--population`` (``--minutes`` each, re-centred
  per recording, at most ``--pop-epochs`` epochs);
- each new person (the next ``--targets`` people) records ``--target-minutes``; the first
  ``--calibration-minutes`` are the calibration session, the last third is held out;
- rows: the population model as it is; each schedule candidate of
  :func:`export.train.finetune` (layers all/head x lr 3e-4, 1e-3, 3e-3; 60 epochs, patience
  10) on the calibration session; the recipe of ``train_model`` from scratch on the same
  session; the mean pose of the calibration session;
- every row is scored through the device path: a bundle
  (:func:`export.evaluation.protocols.bundled`), ``predict_angles(bundle, held_out,
  adapt_s=--adapt)`` (the device re-centres on the first ``--adapt`` seconds of the held-out
  part), scored after those seconds.

Also the wall time of one calibration with the default schedule on the calibration session,
with one torch thread and with torch's default, and the Raspberry Pi 5 estimate from it
(:data:`PI5_RATIO`).  Writes the JSON to ``--out`` and prints the table; figures are
reported, never asserted.  Torch runs with one thread (the machine is shared) except in the
default-thread timing.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from edge.recordings import Recording
from export.evaluation.protocols import bundled
from export.metrics import metrics
from export.predict import predict_angles
from export.synth import make_recording
from export.train import TrainConfig, finetune, train_model
from export.train.finetune import CALIBRATION, Calibration

LAYERS = ("all", "head")
LRS = (3e-4, 1e-3, 3e-3)
#: Pi 5 (Cortex-A76 @ 2.4 GHz) single-core speed as a share of a current x86 desktop core:
#: an estimate (published single-thread benchmark ratios), not a measurement on a Pi.
PI5_RATIO = 0.45
DEFAULT_THREADS = torch.get_num_threads()  # torch's own choice, before run() sets one


def _part(rec, start_s=0.0, stop_s=None):
    a = int(start_s * rec.fs)
    b = rec.n_times if stop_s is None else int(stop_s * rec.fs)
    return Recording(emg=rec.emg[:, a:b], angles=rec.angles[:, a:b], fs=rec.fs,
                     imu=None if rec.imu is None else rec.imu[:, a:b],
                     joint_names=rec.joint_names, name=f"{rec.name}[{start_s:g}-{stop_s}]")


def _train_part(rec):
    return rec.emg, rec.angles, rec.bad_mask()


def _score(bundle, held, adapt_s):
    t, pred = predict_angles(bundle, held, adapt_s=adapt_s)
    keep = t >= int(adapt_s * held.fs)
    m = metrics(pred[keep], held.angles[:, t[keep]].T)
    return float(m["mae"].mean()), float(m["nmse"].mean())


def _mean_score(calib, held, adapt_s):
    y_mean = np.nanmean(calib.angles, axis=1)
    t = np.arange(int(adapt_s * held.fs), held.n_times, 50)
    y = held.angles[:, t].T
    m = metrics(np.broadcast_to(y_mean, y.shape), y)
    return float(m["mae"].mean()), float(m["nmse"].mean())


def candidates():
    """The schedules measured: layers x learning rate, 60 epochs, patience 10."""
    return [Calibration(lr=lr, epochs=60, patience=10, layers=layers)
            for layers in LAYERS for lr in LRS]


def _name(c):
    return f"calibrated, {c.layers} layers, lr {c.lr:g}"


def _timed_calibration(pop, calib_part, threads):
    before = torch.get_num_threads()
    torch.set_num_threads(threads or DEFAULT_THREADS)
    try:
        t0 = time.perf_counter()
        trained = finetune(pop, [calib_part], CALIBRATION)
        return time.perf_counter() - t0, trained.history["epochs_run"]
    finally:
        torch.set_num_threads(before)


def run(population=5, minutes=4.0, pop_epochs=40, targets=2, target_minutes=9.0,
        calibration_minutes=2.0, adapt=60.0, seed=0, scratch_epochs=200, progress=print):
    torch.set_num_threads(1)
    rows = {"population model, no calibration": [], **{_name(c): [] for c in candidates()},
            "from scratch on the calibration session": [], "mean pose of the session": []}
    epochs_run = {k: [] for k in rows}
    seconds = {k: [] for k in rows}  # wall time of each training, 1 torch thread
    t0 = time.monotonic()
    people = [make_recording(seed, s, minutes, population=True) for s in range(1, population + 1)]
    pop = train_model("trr", [_train_part(r) for r in people],
                      TrainConfig(epochs=pop_epochs, seed=seed), fs=people[0].fs,
                      joint_names=people[0].joint_names)
    pop_s = time.monotonic() - t0
    progress(f"population run: {population} people x {minutes:g} min, best epoch "
             f"{pop.history['best_epoch']} of {pop.history['epochs_run']} ({pop_s:.0f} s)")
    timing = {}
    with tempfile.TemporaryDirectory(prefix="trr-calibration-") as work:
        pop_bundle = bundled(pop, "pop", TrainConfig(epochs=pop_epochs), work)
        for i in range(targets):
            s = population + 1 + i
            rec = make_recording(seed, s, target_minutes, population=True)
            calib = _part(rec, 0.0, calibration_minutes * 60)
            held = _part(rec, target_minutes * 60 * 2 / 3, target_minutes * 60)
            cpart = _train_part(calib)
            rows["population model, no calibration"].append(_score(pop_bundle, held, adapt))
            rows["mean pose of the session"].append(_mean_score(calib, held, adapt))
            for c in candidates():
                t1 = time.perf_counter()
                trained = finetune(pop, [cpart], c)
                seconds[_name(c)].append(round(time.perf_counter() - t1, 2))
                epochs_run[_name(c)].append(trained.history["epochs_run"])
                rows[_name(c)].append(_score(bundled(trained, f"p{s}-{c.layers}-{c.lr:g}",
                                                     c.train_config(), work), held, adapt))
                progress(f"person {s}: {_name(c)}: AE {rows[_name(c)][-1][0]:.2f} deg "
                         f"(best epoch {trained.history['best_epoch']} of "
                         f"{trained.history['epochs_run']})")
            cfg = TrainConfig(epochs=scratch_epochs, seed=seed)
            t1 = time.perf_counter()
            scratch = train_model("trr", [cpart], cfg, fs=calib.fs,
                                  joint_names=calib.joint_names)
            key = "from scratch on the calibration session"
            seconds[key].append(round(time.perf_counter() - t1, 2))
            epochs_run[key].append(scratch.history["epochs_run"])
            rows[key].append(_score(bundled(scratch, f"p{s}-scratch", cfg, work), held, adapt))
            progress(f"person {s}: from scratch: AE {rows[key][-1][0]:.2f} deg "
                     f"(best epoch {scratch.history['best_epoch']} of "
                     f"{scratch.history['epochs_run']})")
            if i == 0:
                for label, threads in (("1 thread", 1), ("default threads", 0)):
                    took, n = _timed_calibration(pop, cpart, threads)
                    timing[label] = {"seconds": round(took, 2), "epochs_run": n,
                                     "threads": threads or DEFAULT_THREADS}
    table = {k: {"ae_deg": float(np.mean([v[0] for v in vals])),
                 "nmse": float(np.mean([v[1] for v in vals])),
                 "per_person_ae_deg": [round(v[0], 3) for v in vals],
                 "epochs_run": epochs_run[k] or None, "seconds_1_thread": seconds[k] or None}
             for k, vals in rows.items()}
    one = timing["1 thread"]["seconds"]
    return {
        "setup": {"population": population, "minutes": minutes, "pop_epochs": pop_epochs,
                  "targets": targets, "target_minutes": target_minutes,
                  "calibration_minutes": calibration_minutes, "adapt_s": adapt, "seed": seed,
                  "held_out": "the last third of each new person's recording",
                  "scratch_epochs": scratch_epochs, "default_schedule": vars(CALIBRATION)},
        "table": table,
        "calibration_time": {**timing, "pi5_estimate_seconds": round(one / PI5_RATIO, 1),
                             "pi5_ratio": PI5_RATIO,
                             "pi5_note": "an estimate: the 1-thread time divided by the Pi 5 "
                             "core's speed relative to this machine's core, not measured"},
        "population_run_seconds": round(pop_s, 1),
    }


def summary(res):
    """The table as text lines."""
    lines = [f"{'row':48s} {'AE deg':>7s} {'NMSE':>6s}  epochs run (seconds, 1 thread)"]
    for k, v in res["table"].items():
        ep = "" if not v["epochs_run"] else " ".join(
            f"{e} ({s:.0f} s)" for e, s in zip(v["epochs_run"], v["seconds_1_thread"],
                                               strict=True))
        lines.append(f"{k:48s} {v['ae_deg']:7.2f} {v['nmse']:6.3f}  {ep}")
    t = res["calibration_time"]
    lines.append(f"one calibration ({res['setup']['calibration_minutes']:g} min, default "
                 f"schedule): {t['1 thread']['seconds']:.1f} s with 1 thread, "
                 f"{t['default threads']['seconds']:.1f} s with "
                 f"{t['default threads']['threads']} threads; Pi 5 estimate "
                 f"{t['pi5_estimate_seconds']:.0f} s (x1/{t['pi5_ratio']})")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.calibration", description=__doc__)
    p.add_argument("--population", type=int, default=5)
    p.add_argument("--minutes", type=float, default=4.0)
    p.add_argument("--pop-epochs", type=int, default=40)
    p.add_argument("--targets", type=int, default=2)
    p.add_argument("--target-minutes", type=float, default=9.0)
    p.add_argument("--calibration-minutes", type=float, default=2.0)
    p.add_argument("--adapt", type=float, default=60.0)
    p.add_argument("--scratch-epochs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/calibration.json")
    a = p.parse_args(argv)
    res = run(a.population, a.minutes, a.pop_epochs, a.targets, a.target_minutes,
              a.calibration_minutes, a.adapt, a.seed, a.scratch_epochs)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print("\n".join(summary(res)))
    print(f"written to {a.out}")


if __name__ == "__main__":
    main()
