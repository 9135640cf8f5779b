"""Putting the armband on again, measured: TRR on same-day and re-donned synthetic sessions.

``python -m benchmarks.redonning [--subjects 3] [--minutes 6] [--epochs 40] [--adapt 60]
[--out docs/evaluation/redonning]`` — for each synthetic subject, its first-day recording and
its re-donned session (``edge.synthetic``: same anatomy, the ring rotated by about one
electrode, new contact gains, new motion), all through the device path (a bundle, the
streaming pipeline of ``export.predict.predict_angles``):

- same day, held out: trained on the first 80 % of day 1, scored on the last 20 %;
- re-donned: trained on the whole of day 1, scored on the donned session after its first
  ``--adapt`` seconds (the same samples for every row), without adaptation, re-centred
  (``adapt_s``), re-centred + the rotation estimate, and the same three with a model trained
  with ``--augment rotate``;
- the mean pose of day 1 as the reference predictor (AE ratio = AE / AE of the mean).

Writes ``results.json`` and ``report.md``; figures are reported, never asserted.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from edge.recordings import Recording
from edge.synthetic import synthetic_recording
from export.evaluate import _bundled, metrics
from export.predict import predict_angles
from export.train import TrainConfig, train_model

ROWS = [
    ("same day, held out", "plain", None),
    ("same day, held out, augmented", "aug", None),
    ("re-donned, no adaptation", "plain", "none"),
    ("re-donned, re-centred", "plain", "recentre"),
    ("re-donned, re-centred + rotation", "plain", "rotation"),
    ("re-donned, augmented, no adaptation", "aug", "none"),
    ("re-donned, augmented + re-centred", "aug", "recentre"),
    ("re-donned, augmented + re-centred + rotation", "aug", "rotation"),
    ("re-donned, mean pose of day 1", "mean", "none"),
]


def _rec(seed, subject, minutes, donned):
    emg, imu, angles = synthetic_recording(seed=seed, subject=subject, minutes=minutes,
                                           donned=donned)
    return Recording(emg=emg, angles=angles, fs=500.0, imu=imu,
                     name=f"S{subject}{'-donned' if donned else ''}")


def _ae_nmse(pred, y):
    m = metrics(pred, y)
    return float(m["mae"].mean()), float(m["nmse"].mean())


def _score(bundle, rec, adapt_s, rotation, first):
    t, pred = predict_angles(bundle, rec, adapt_s=adapt_s, adapt_rotation=rotation)
    keep = t >= first
    y = rec.angles[:, t[keep]].T
    return _ae_nmse(pred[keep], y), y


def run(subjects=3, minutes=6.0, epochs=40, adapt=60.0, seed=0, progress=print):
    cfg = TrainConfig(epochs=epochs, seed=seed)
    out = {name: [] for name, _, _ in ROWS}
    switch_s = []
    with tempfile.TemporaryDirectory(prefix="trr-redon-") as work:
        for s in range(1, subjects + 1):
            t0 = time.monotonic()
            day1 = _rec(seed + s, s, minutes, False)
            donned = _rec(seed + s, s, minutes, True)
            cut = int(day1.n_times * 0.8)
            first = int(adapt * donned.fs)
            part = (day1.emg, day1.angles)
            models = {
                "plain": _bundled(train_model("trr", [part], cfg), f"s{s}-plain", cfg, work),
                "aug": _bundled(train_model("trr", [part], cfg, augment="rotate"),
                                f"s{s}-aug", cfg, work),
            }
            head = [(day1.emg[:, :cut], day1.angles[:, :cut])]
            for name, augment in (("same day, held out", None),
                                  ("same day, held out, augmented", "rotate")):
                held = _bundled(train_model("trr", head, cfg, augment=augment),
                                f"s{s}-held-{augment}", cfg, work)
                t, pred = predict_angles(held, day1)
                keep = t - held.spec.context + 1 >= cut
                out[name].append(_ae_nmse(pred[keep], day1.angles[:, t[keep]].T))
            y = None
            for name, model, how in ROWS[2:]:
                if model == "mean":
                    mean = day1.angles.mean(axis=1)
                    out[name].append(_ae_nmse(np.broadcast_to(mean, y.shape), y))
                    continue
                adapt_s = 0.0 if how == "none" else adapt
                res, y = _score(models[model], donned, adapt_s, how == "rotation", first)
                out[name].append(res)
            progress(f"subject {s}: " + "; ".join(f"{k} {v[-1][0]:.2f}" for k, v in out.items())
                     + f" ({time.monotonic() - t0:.0f} s)")
    return out, switch_s


def _summary(out):
    mean_ae = np.array([r[0] for r in out["re-donned, mean pose of day 1"]])
    rows = []
    for name, _, _ in ROWS:
        ae = np.array([r[0] for r in out[name]])
        nmse = np.array([r[1] for r in out[name]])
        ratio = ae / mean_ae if "same day" not in name else None
        rows.append({"condition": name, "ae_deg": [float(v) for v in ae],
                     "nmse": [float(v) for v in nmse],
                     "ae_ratio_to_mean": None if ratio is None else [float(v) for v in ratio]})
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.redonning", description=__doc__)
    p.add_argument("--subjects", type=int, default=3)
    p.add_argument("--minutes", type=float, default=6.0)
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--adapt", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/evaluation/redonning")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    out, _ = run(a.subjects, a.minutes, a.epochs, a.adapt, a.seed)
    rows = _summary(out)
    dest = Path(a.out)
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "results.json").write_text(json.dumps(
        {"subjects": a.subjects, "minutes": a.minutes, "epochs": a.epochs, "adapt_s": a.adapt,
         "seed": a.seed, "rows": rows, "seconds": round(time.monotonic() - t0)}, indent=1))
    lines = ["| condition | AE (deg) | NMSE | AE / mean pose |", "|---|---|---|---|"]
    for r in rows:
        ae, nmse = np.array(r["ae_deg"]), np.array(r["nmse"])
        ratio = "" if r["ae_ratio_to_mean"] is None else \
            f"{np.mean(r['ae_ratio_to_mean']):.2f} ± {np.std(r['ae_ratio_to_mean']):.2f}"
        lines.append(f"| {r['condition']} | {ae.mean():.2f} ± {ae.std():.2f} | "
                     f"{nmse.mean():.3f} ± {nmse.std():.3f} | {ratio} |")
    (dest / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
