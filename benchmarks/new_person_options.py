"""What makes a population model transfer to a new person, measured (leave one person out).

``python -m benchmarks.new_person_options [--people 6] [--minutes 10] [--epochs 30]
[--adapt 60] [--out docs/evaluation/new-person-options]`` — synthetic population people
(``edge.synthetic``, ``population=True``: one muscles' layout, personal gains, positions,
spectra, forearm size and ring placement), one recording each.  For each left-out person:
TRR models trained on the other people's first halves (before the "model trained" mark at
the middle; the first other person's first half validates, each model featurising it by the
rule it applies to a new person), scored on the left-out person's second half after its
first ``--adapt`` seconds (the same targets for every row):

- re-centred (the default): the bundle's state (no adaptation), the device's adaptation
  (``predict_angles(adapt_s=...)``, the streaming pipeline) without and with the rotation
  estimate, and its offline emulation (the half featurised with the state fitted on its own
  first ``--adapt`` seconds, :func:`edge.features.fit_state`, as the adaptation's switch
  does; it checks itself against the device row);
- the dispersion stretch (Riemannian Procrustes analysis's stretch), emulated offline only:
  a model trained with every training person's re-centred vectors scaled per band to a
  dispersion (mean squared norm) of 1 (``train_model(..., stretch=True)``), the new person's
  factor from its first ``--adapt`` seconds; and, as a test-only variant, the re-centred
  model with the new person scaled to the pooled training dispersion;
- not re-centred (pooled z-score and references), without and with the device's adaptation;
- per-person z-scores alone (``zscore="per-subject"``, no re-centring): the bundle's state,
  and the new person's own z-score from its first seconds with the training references
  (emulated: the device has no such mode);
- augmented (``--augment rotate``) with re-centring: adapted, adapted + rotation;
- the mean pose of the training people (AE ratio = AE / AE of the mean pose).

The re-centred models (with and without stretch or augmentation) are trained with
``zscore="per-subject"`` so that the validating person is re-centred on itself, as a new
person is on the device; this changes only the bundle's stored (pooled) references, so it
touches the "no adaptation" row and the rotation estimate's target, not the adapted
features.  Torch runs on one thread.  Writes ``results.json`` and ``table.md``; figures are
reported, never asserted.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from edge.features import (
    FeatureState,
    batch_features,
    fit_state,
    fit_zscore,
    make_sequences,
    tangent_distances,
)
from edge.model import Model
from edge.recordings import Recording
from edge.synthetic import synthetic_recording
from export.evaluate import _bundled, metrics
from export.predict import predict_angles
from export.train import TrainConfig, train_model

MODELS = {  # name: train_model keyword arguments
    "rc": {"zscore": "per-subject"},
    "stretch": {"zscore": "per-subject", "stretch": True},
    "norc": {"recentre": False},
    "zs": {"recentre": False, "zscore": "per-subject"},
    "aug": {"zscore": "per-subject", "augment": "rotate"},
}

ROWS = [  # (condition, model, how)
    ("re-centred, no adaptation", "rc", "none"),
    ("re-centred, adapted (device)", "rc", "adapt"),
    ("re-centred, adapted + rotation (device)", "rc", "rotation"),
    ("re-centred, adapted (offline emulation)", "rc", "emulate"),
    ("re-centred + stretch to 1 (trained so; emulated)", "stretch", "stretch"),
    ("re-centred, stretch to the training dispersion at test only (emulated)", "rc",
     "stretch-pooled"),
    ("not re-centred, no adaptation", "norc", "none"),
    ("not re-centred, adapted (device)", "norc", "adapt"),
    ("per-person z-score alone, bundle's state", "zs", "none"),
    ("per-person z-score alone, own z-score (emulated)", "zs", "own-zscore"),
    ("augmented, adapted (device)", "aug", "adapt"),
    ("augmented, adapted + rotation (device)", "aug", "rotation"),
    ("mean pose of the training people", None, "mean"),
]


def _rec(seed, person, minutes):
    emg, imu, angles = synthetic_recording(seed=seed, subject=person, minutes=minutes,
                                           population=True)
    return Recording(emg=emg, angles=angles, fs=500.0, imu=imu, name=f"P{person}")


def _half(rec, second):
    mid = rec.n_times // 2
    sl = slice(mid, None) if second else slice(0, mid)
    return Recording(emg=rec.emg[:, sl], angles=rec.angles[:, sl], fs=rec.fs,
                     imu=rec.imu[:, sl], name=f"{rec.name}-{'second' if second else 'first'}")


def _band_scaled(spec, f, scale):
    n = len(f)
    return (f.reshape(n, spec.n_bands, -1) * np.asarray(scale)[:, None]).reshape(n, -1)


def dispersion(spec, features):
    """Per band, the mean squared norm of tangent vectors (mean squared Riemannian
    distance to the reference they were taken at), shape ``(n_bands,)``."""
    return (tangent_distances(spec, features) ** 2).mean(axis=0)


def emulate(bundle, rec, first, state=None, target=None):
    """The adaptation offline: ``rec`` featurised with ``state`` (default: fitted on its own
    first ``first`` samples, as the switch fits it); with ``target`` (per band) each band's
    vectors scaled so that the windows of the first ``first`` samples have that dispersion.

    Returns ``(t, angles, scale)``."""
    spec = bundle.spec
    state = fit_state(spec, [rec.emg[:, :first]]) if state is None else state
    ends, f = batch_features(spec, state, rec.emg)
    scale = None
    if target is not None:
        scale = np.sqrt(np.asarray(target) / dispersion(spec, f[ends < first]))
        f = _band_scaled(spec, f, scale)
    t, seqs = make_sequences(spec, ends, f)
    return t, Model(bundle).predict_batched(seqs.astype(np.float32)), scale


def _predict(how, bundle, trained, test, first, adapt, train_parts):
    if how == "none":
        return predict_angles(bundle, test)
    if how in ("adapt", "rotation"):
        return predict_angles(bundle, test, adapt_s=adapt, adapt_rotation=how == "rotation")
    if how == "emulate":
        return emulate(bundle, test, first)[:2]
    if how == "stretch":
        return emulate(bundle, test, first, target=np.ones(bundle.spec.n_bands))[:2]
    if how == "stretch-pooled":
        maker = trained.maker
        pooled = np.mean(np.concatenate([
            tangent_distances(maker.spec, batch_features(maker.spec, s, p[0])[1]) ** 2
            for p, s in zip(train_parts, maker.train_states, strict=True)]), axis=0)
        return emulate(bundle, test, first, target=pooled)[:2]
    if how == "own-zscore":
        mean, std = fit_zscore(bundle.spec, [test.emg[:, :first]])
        ref = bundle.state
        return emulate(bundle, test, first, FeatureState(mean, std, ref.reference,
                                                         ref.reference_invsqrt))[:2]
    raise ValueError(how)


def _ae_nmse(pred, y):
    m = metrics(pred, y)
    return float(m["mae"].mean()), float(m["nmse"].mean())


def run(people=6, minutes=10.0, epochs=30, adapt=60.0, seed=0, progress=print):
    """Per row, per left-out person: ``(AE, NMSE, AE of the emulation's device row)``."""
    torch.set_num_threads(1)
    cfg = TrainConfig(epochs=epochs, seed=seed)
    recs = [_rec(seed, p, minutes) for p in range(1, people + 1)]
    out = {name: [] for name, _, _ in ROWS}
    agree = []
    with tempfile.TemporaryDirectory(prefix="trr-newperson-") as work:
        for k, rec in enumerate(recs):
            t0 = time.monotonic()
            others = [r for j, r in enumerate(recs) if j != k]
            firsts = [_half(r, False) for r in others]
            val, train = firsts[0], firsts[1:]
            train_parts = [(r.emg, r.angles) for r in train]
            test = _half(rec, True)
            first = int(round(adapt * test.fs))
            preds, models = {}, {}
            for m, kwargs in MODELS.items():
                trained = train_model("trr", train_parts, cfg,
                                      val_parts=[(val.emg, val.angles)], **kwargs)
                models[m] = (trained, _bundled(trained, f"p{k}-{m}", cfg, work))
            for name, m, how in ROWS:
                if how != "mean":
                    trained, bundle = models[m]
                    preds[name] = _predict(how, bundle, trained, test, first, adapt,
                                           train_parts)
            common = None
            for t, _ in preds.values():
                t = set(int(v) for v in t[t >= first])
                common = t if common is None else common & t
            keep_t = np.array(sorted(common))
            y = test.angles[:, keep_t].T
            for name, _, how in ROWS:
                if how == "mean":
                    mean = np.concatenate([r.angles for r in train], axis=1).mean(axis=1)
                    out[name].append(_ae_nmse(np.broadcast_to(mean, y.shape), y))
                    continue
                t, pred = preds[name]
                idx = np.searchsorted(t, keep_t)
                out[name].append(_ae_nmse(pred[idx], y))
            dev_t, dev = preds["re-centred, adapted (device)"]
            emu_t, emu = preds["re-centred, adapted (offline emulation)"]
            agree.append(float(np.abs(dev[np.searchsorted(dev_t, keep_t)]
                                      - emu[np.searchsorted(emu_t, keep_t)]).mean()))
            progress(f"person {k + 1} left out ({len(keep_t)} targets, "
                     f"{time.monotonic() - t0:.0f} s): "
                     + "; ".join(f"{name.split(' (')[0]} {v[-1][0]:.2f}"
                                 for name, v in out.items()))
    return out, agree


def summary(out):
    """The rows of ``results.json``: per condition the per-person AE, NMSE and AE ratio."""
    mean_ae = np.array([r[0] for r in out["mean pose of the training people"]])
    rows = []
    for name, _, _ in ROWS:
        ae = np.array([r[0] for r in out[name]])
        rows.append({"condition": name, "ae_deg": ae.tolist(),
                     "nmse": [r[1] for r in out[name]],
                     "ae_ratio_to_mean": (ae / mean_ae).tolist()})
    return rows


def table(rows):
    lines = ["| condition | AE (deg) | NMSE | AE / mean pose |", "|---|---|---|---|"]
    for r in rows:
        ae, nmse, ratio = (np.array(r[k]) for k in ("ae_deg", "nmse", "ae_ratio_to_mean"))
        lines.append(f"| {r['condition']} | {ae.mean():.2f} ± {ae.std():.2f} | "
                     f"{nmse.mean():.3f} ± {nmse.std():.3f} | "
                     f"{ratio.mean():.2f} ± {ratio.std():.2f} |")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.new_person_options",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--people", type=int, default=6, help="population people (default: 6)")
    p.add_argument("--minutes", type=float, default=10.0,
                   help="minutes per person's recording (default: 10)")
    p.add_argument("--epochs", type=int, default=30, help="most epochs (default: 30)")
    p.add_argument("--adapt", type=float, default=60.0,
                   help="seconds of the new person's adaptation (default: 60)")
    p.add_argument("--seed", type=int, default=0, help="the population's seed (default: 0)")
    p.add_argument("--out", default="docs/evaluation/new-person-options",
                   help="directory of results.json and table.md "
                        "(default: docs/evaluation/new-person-options)")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    out, agree = run(a.people, a.minutes, a.epochs, a.adapt, a.seed)
    rows = summary(out)
    dest = Path(a.out)
    dest.mkdir(parents=True, exist_ok=True)
    seconds = round(time.monotonic() - t0)
    (dest / "results.json").write_text(json.dumps(
        {"people": a.people, "minutes": a.minutes, "epochs": a.epochs, "adapt_s": a.adapt,
         "seed": a.seed, "rows": rows, "emulation_vs_device_mean_abs_deg": agree,
         "seconds": seconds}, indent=1))
    lines = table(rows)
    lines += ["", f"{a.people} people, {a.minutes:g} min each, at most {a.epochs} epochs, "
              f"{a.adapt:g} s of adaptation, seed {a.seed}; {seconds} s. Emulation against "
              f"the device, mean |difference| of the predicted angles per left-out person: "
              + ", ".join(f"{v:.3f}" for v in agree) + " deg."]
    (dest / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
