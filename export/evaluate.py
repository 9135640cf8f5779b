"""The paper's evaluation protocols on recordings: intra-subject folds and LOSO.

intra
    per recording, ``folds`` contiguous folds over its sequences without
    shuffling; each fold's model (and its feature state) is fitted on the rest
    of the recording, with the sequences that share signal with the test fold
    left out; the test predictions of all folds are concatenated.
loso
    leave one subject out; one random other subject validates; EMG z-scored
    per subject (with re-centring, the default, each subject, the tested one included,
    also takes its tangent vectors at its own Riemannian mean: transductive, EMG only).

cross-session (``--adapt SECONDS``, with either protocol)
    for each recording that has a re-donned session next to it (``Subject_XX_donned.fif``,
    :mod:`export.synth`): a model trained on the whole first-day recording is frozen into a
    bundle and run on the donned session through the device path
    (:func:`export.predict.predict_angles`), once without adaptation and once adapting on
    its first SECONDS; the rows are ``KIND``, ``KIND+adapt`` and ``mean`` under protocol
    ``cross-session``.  Only models a bundle can hold (covariance features) are run.

Re-centring (``--recentre on``, default; :mod:`export.train`): the two training parts
around an intra fold are one recording and are re-centred together, so intra results do
not change with it; ``--recentre off`` gives the pooled training of before.

Metrics per joint: NMSE (MSE over the variance of the test angles) and mean
absolute error in degrees; "overall" averages over joints.  A mean predictor
(the training mean of each joint) is always reported as the floor.

Labels in ``BAD_*`` spans (:meth:`edge.recordings.Recording.bad_mask`, with NaN angles) are
neither trained on nor scored: the folds split the sequences whose target sample is valid,
the models are trained with the recordings' masks (:func:`export.train.train_model`), and
the metrics are over valid targets only.  A recording without any valid label is a
:class:`UserError`.
"""

import csv
import inspect
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.synthetic import JOINT_NAMES
from export.recordings import list_recordings, read_recording
from export.synth import donned_path, split_donned
from export.train import MODEL_KINDS, FeatureMaker, TrainConfig, train_model, valid_targets

log = logging.getLogger(__name__)
MEAN_MODEL = "mean"
PARTIAL = "partial_results.csv"
REPORT_FILES = ("results.csv", "report.md", "per_joint.png", PARTIAL)


def metrics(pred, y):
    """Per-joint NMSE and MAE (degrees) of predictions ``(n, n_joints)``."""
    mse = ((pred - y) ** 2).mean(axis=0)
    var = y.var(axis=0)
    nmse = mse / np.where(var < 1e-12, 1e-12, var)
    return {"nmse": nmse, "mae": np.abs(pred - y).mean(axis=0)}


def _spec(rec):
    """The feature windows of a recording (0.3 s every 0.1 s at its rate; TRR's sequence)."""
    return FeatureMaker("trr", fs=rec.fs, n_channels=rec.emg.shape[0]).spec


def _fold_parts(emg, ang, bad, t_test, context):
    """Training segments ``(emg, angles, bad)`` around a test block of sequence ends."""
    a = int(t_test[0]) - context + 1  # first sample the test block's sequences use
    b = int(t_test[-1]) + 1
    parts = []
    if a >= context:
        parts.append((emg[:, :a], ang[:, :a], bad[:a]))
    if emg.shape[1] - b >= context:
        parts.append((emg[:, b:], ang[:, b:], bad[b:]))
    return parts


def _sequence_ends(spec, n_times):
    """Target sample of every sequence of a recording of ``n_times`` samples."""
    return spec.context - 1 + spec.hop * np.arange(max((n_times - spec.context) // spec.hop
                                                       + 1, 0))


def _valid_ends(spec, rec, bad):
    """The sequence ends of ``rec`` whose target is a valid label."""
    t = _sequence_ends(spec, rec.n_times)
    return t[valid_targets(rec.angles, t, bad)]


def _mean_targets(spec, parts):
    """The valid targets of training parts (what the mean predictor averages)."""
    ys = []
    for emg, ang, bad in parts:
        t = _sequence_ends(spec, emg.shape[1])
        ys.append(ang[:, t[valid_targets(ang, t, bad)]].T)
    return np.concatenate(ys)


def intra_subject(rec, kinds, folds, cfg, progress=None, done=None, recentre=True):
    """Concatenated test predictions of every fold for each model kind.

    ``done``, a list, receives ``(fold, kind, y, pred)`` as each fold's model finishes (what
    an interrupted evaluation keeps).

    Returns
    -------
    y : ndarray, shape (n, n_joints)
    preds : dict of kind -> ndarray, shape (n, n_joints)
    """
    say = progress or (lambda _m: None)
    spec = _spec(rec)
    if folds < 2:
        raise UserError(f"--folds {folds}: the intra protocol needs at least 2 folds (each "
                        "fold's model trains on the others)")
    bad = rec.require_labels(what="evaluation")
    # the folds split the sequences that can be scored (target outside the BAD_* spans)
    t_all = _valid_ends(spec, rec, bad)
    if len(t_all) < 2 * folds:
        need = (spec.context + (2 * folds - 1) * spec.hop) / spec.fs
        labelled = f" ({len(t_all)} sequences with a valid label)" if bad.any() else ""
        raise UserError(f"{rec.name} is {rec.n_times / rec.fs:.1f} s long{labelled}; {folds} "
                        f"folds need at least {need:.1f} s of labelled recording: use fewer "
                        "--folds or a longer recording")
    preds = {k: [] for k in (*kinds, MEAN_MODEL)}
    ys = []
    for k, t_test in enumerate(np.array_split(t_all, folds)):
        parts = _fold_parts(rec.emg, rec.angles, bad, t_test, spec.context)
        y = rec.angles[:, t_test].T
        ys.append(y)
        train_y = _mean_targets(spec, parts)
        preds[MEAN_MODEL].append(np.broadcast_to(train_y.mean(axis=0), y.shape))
        for kind in kinds:
            # the parts around the test fold are one recording: re-centred together
            trained = train_model(kind, parts, replace(cfg, seed=cfg.seed + k),
                                  recentre=recentre, groups=[rec.name] * len(parts),
                                  fs=rec.fs, joint_names=rec.joint_names)
            ends, p = trained.predict(rec.emg)
            idx = np.searchsorted(ends, t_test)
            assert np.array_equal(ends[idx], t_test)
            preds[kind].append(p[idx])
            if done is not None:
                done.append((k + 1, kind, y, p[idx]))
            say(f"{rec.name} fold {k + 1}/{folds} {kind}: best epoch "
                f"{trained.history['best_epoch']}, fold MAE "
                f"{np.abs(p[idx] - y).mean():.2f} deg")
    return np.concatenate(ys), {k: np.concatenate(v) for k, v in preds.items()}


def leave_one_subject_out(recs, i, kinds, cfg, progress=None, done=None, recentre=True):
    """Predictions on subject ``i`` of models trained on the others (per-subject z-score).

    ``done``, a list, receives ``(i + 1, kind, y, pred)`` as each model finishes.
    """
    say = progress or (lambda _m: None)
    rng = np.random.default_rng(cfg.seed + i)
    others = [j for j in range(len(recs)) if j != i]
    if len(others) < 2:
        raise UserError("loso needs at least 3 recordings (train, validation, test)")
    val = int(rng.choice(others))
    train = [j for j in others if j != val]
    rec = recs[i]
    spec = _spec(rec)
    parts = [(r.emg, r.angles, r.require_labels(what="evaluation")) for r in recs]
    t = _valid_ends(spec, rec, parts[i][2])
    if not len(t):
        raise UserError(f"{rec.name}: no sequence has a valid target (every one ends in a "
                        "BAD_* span or on a NaN angle), so it cannot be scored: leave it out "
                        "with --subjects")
    y = rec.angles[:, t].T
    train_y = _mean_targets(spec, [parts[j] for j in train])
    preds = {MEAN_MODEL: np.broadcast_to(train_y.mean(axis=0), y.shape)}
    for kind in kinds:
        trained = train_model(kind, [parts[j] for j in train], cfg, val_parts=[parts[val]],
                              zscore="per-subject", recentre=recentre, fs=rec.fs,
                              joint_names=rec.joint_names)
        ends, p = trained.predict(rec.emg)
        preds[kind] = p[np.searchsorted(ends, t)]
        if done is not None:
            done.append((i + 1, kind, y, preds[kind]))
        say(f"loso {rec.name} (validation {recs[val].name}) {kind}: MAE "
            f"{np.abs(preds[kind] - y).mean():.2f} deg")
    return y, preds


CROSS = "cross-session"
ADAPTED = "+adapt"


def _device_predict(bundle, rec, adapt_s):
    """Angles of ``rec`` through the device path, adapting on its first ``adapt_s`` s."""
    from export.predict import predict_angles

    if adapt_s and "adapt_s" not in inspect.signature(predict_angles).parameters:
        raise UserError("--adapt: this trr-export's predict has no adaptation yet; run the "
                        "evaluation without --adapt")
    return predict_angles(bundle, rec, adapt_s=adapt_s) if adapt_s else \
        predict_angles(bundle, rec)


def _bundled(trained, name, cfg, work):
    """Freeze a trained model into a bundle under ``work``; the loaded bundle."""
    from edge.bundle import load_bundle
    from export.bundle_writer import write_bundle
    from export.train import save_run

    run = save_run(trained, Path(work) / f"{name}-run", [name], cfg)
    return load_bundle(write_bundle(run, Path(work) / f"{name}-bundle"))


def cross_session(rec, donned, kinds, cfg, adapt_s, progress=None, recentre=True):
    """Scores of models trained on ``rec`` and run on its re-donned session ``donned``.

    Returns
    -------
    y : ndarray, shape (n, n_joints)
        The donned session's valid targets.
    preds : dict of str -> ndarray, shape (n, n_joints)
        ``KIND`` (no adaptation), ``KIND+adapt`` (adapting on ``adapt_s`` s) and ``mean``.
    """
    say = progress or (lambda _m: None)
    spec = _spec(rec)
    bad = rec.require_labels(what="evaluation")
    t = _valid_ends(spec, donned, donned.require_labels(what="evaluation"))
    if not len(t):
        raise UserError(f"{donned.name}: no sequence has a valid target, so it cannot be "
                        "scored: label it or leave out --adapt")
    y = donned.angles[:, t].T
    part = (rec.emg, rec.angles, bad)
    preds = {MEAN_MODEL: np.broadcast_to(_mean_targets(spec, [part]).mean(axis=0), y.shape)}
    with tempfile.TemporaryDirectory(prefix="trr-cross-") as work:
        for kind in kinds:
            trained = train_model(kind, [part], cfg, recentre=recentre, fs=rec.fs,
                                  joint_names=rec.joint_names)
            bundle = _bundled(trained, f"{rec.name}-{kind}", cfg, work)
            for name, seconds in ((kind, 0.0), (kind + ADAPTED, adapt_s)):
                ends, p = _device_predict(bundle, donned, seconds)
                preds[name] = p[np.searchsorted(ends, t)]
            say(f"{CROSS} {rec.name} -> {donned.name} {kind}: MAE "
                f"{np.abs(preds[kind] - y).mean():.2f} deg, adapting on {adapt_s:g} s "
                f"{np.abs(preds[kind + ADAPTED] - y).mean():.2f} deg")
    return y, preds


def check_report_dir(out_dir, overwrite=False):
    """Raise :class:`UserError` unless ``out_dir`` can take a report (call before the work)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file; a report is a directory: choose another "
                        "--out")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"--out {out_dir}: {parent} is a file, not a directory")
            break
    clash = [n for n in REPORT_FILES if (out_dir / n).exists()]
    if clash and not overwrite:
        raise UserError(f"--out {out_dir} already holds {', '.join(clash)}; pass --force to "
                        "overwrite or choose another --out")
    return out_dir


def evaluate(data_dir, protocol, kinds, out_dir, folds=10, subjects=None, cfg=None,
             progress=None, overwrite=False, recentre=True, adapt_s=None):
    """Run a protocol and write ``results.csv``, ``report.md`` and ``per_joint.png``.

    ``adapt_s`` (seconds, > 0) adds the cross-session rows (module docstring); the summary
    then also holds ``"cross-session KIND"`` and ``"cross-session KIND+adapt"``.

    The output directory is checked before any training (existing report files need
    ``overwrite``).  On Ctrl-C the finished folds (intra) or subjects (loso) are written to
    ``partial_results.csv`` and a KeyboardInterrupt saying where is raised.

    Returns
    -------
    summary : dict
        ``summary[kind] = {"nmse": (mean, std), "mae": (mean, std)}`` over subjects.
    """
    out_dir = check_report_dir(out_dir, overwrite)
    cfg = cfg or TrainConfig()
    unknown = [k for k in kinds if k not in MODEL_KINDS]
    if unknown:
        raise UserError(f"unknown model(s) {', '.join(unknown)}; choose from "
                        f"{', '.join(MODEL_KINDS)}")
    if protocol not in ("intra", "loso"):
        raise UserError(f"--protocol must be intra or loso, got {protocol!r}")
    if protocol == "intra" and folds < 2:
        raise UserError(f"--folds {folds}: the intra protocol needs at least 2 folds")
    files = split_donned(list_recordings(data_dir, subjects), subjects)
    recs = [read_recording(f) for f in files]
    for rec in recs:  # before any training: a recording without labels stops it all
        rec.require_labels(what="evaluation")
    pairs, cross_kinds = _cross_pairs(files, recs, kinds, adapt_s)
    rows = []  # (kind, subject, metrics)
    finished = []  # (subject, fold, kind, metrics) of every finished fold
    try:
        for i, rec in enumerate(recs):
            done = []
            try:
                if protocol == "intra":
                    y, preds = intra_subject(rec, kinds, folds, cfg, progress, done,
                                             recentre)
                else:
                    y, preds = leave_one_subject_out(recs, i, kinds, cfg, progress, done,
                                                     recentre)
            finally:
                finished += [(rec.name, k, kind, metrics(p, yk)) for k, kind, yk, p in done]
            for kind, p in preds.items():
                rows.append((kind, rec.name, metrics(p, y)))
        cross_rows = []
        for rec, donned in pairs:
            y, preds = cross_session(rec, donned, cross_kinds, cfg, adapt_s, progress,
                                     recentre)
            cross_rows += [(kind, donned.name, metrics(p, y)) for kind, p in preds.items()]
    except KeyboardInterrupt:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / PARTIAL
        _write_partial(path, finished, protocol)
        unit = "fold" if protocol == "intra" else "subject"
        raise KeyboardInterrupt(f"{len(finished)} finished {unit} result(s) kept in {path}"
                                if finished else f"no {unit} had finished; nothing written "
                                f"but the empty {path}") from None
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / PARTIAL).unlink(missing_ok=True)  # a stale one, replaced under overwrite
    order = [*kinds, MEAN_MODEL]
    summary = _summarise(rows, order)
    _write_csv(out_dir / "results.csv", rows, protocol)
    _write_markdown(out_dir / "report.md", summary, rows, order, protocol, folds, recs, cfg)
    _plot(out_dir / "per_joint.png", rows, order, protocol)
    if pairs:
        cross_order = [n for k in cross_kinds for n in (k, k + ADAPTED)] + [MEAN_MODEL]
        cross = _summarise(cross_rows, cross_order)
        _write_csv(out_dir / "results.csv", cross_rows, CROSS, append=True)
        _write_cross_markdown(out_dir / "report.md", cross, cross_rows, cross_order, adapt_s)
        summary.update({f"{CROSS} {k}": v for k, v in cross.items()})
    return summary


def _cross_pairs(files, recs, kinds, adapt_s):
    """``([(first session, donned session)], kinds a bundle can hold)`` for ``--adapt``;
    checked before any training."""
    if adapt_s is None:
        return [], []
    if not adapt_s > 0:
        raise UserError(f"--adapt {adapt_s:g}: the cross-session column adapts on a positive "
                        "number of seconds (e.g. --adapt 60)")
    cross_kinds = [k for k in kinds if MODEL_KINDS[k]["features"] == "cmts"]
    if not cross_kinds:
        raise UserError("--adapt: none of --models can be frozen into a bundle (time-domain "
                        "features); add trr, trr-simplified or mlp-cmts")
    pairs = []
    for f, rec in zip(files, recs, strict=True):
        d = donned_path(f)
        if d.is_file():
            pairs.append((rec, read_recording(d)))
        else:
            log.warning("%s has no re-donned session %s: no cross-session row for it", f.name,
                        d.name)
    if not pairs:
        raise UserError("--adapt needs re-donned sessions next to the recordings "
                        "(Subject_XX_donned.fif): make them with 'trr-export synth --donned' "
                        "or leave out --adapt")
    for _, donned in pairs:
        donned.require_labels(what="evaluation")
    return pairs, cross_kinds


def _write_cross_markdown(path, summary, rows, order, adapt_s):
    lines = ["", "## Cross-session: trained on the first session, run on the re-donned one",
             "", f"Device path (bundle, streaming pipeline); `+adapt`: re-centred on the first "
             f"{adapt_s:g} s of the donned session. Mean ± std over subjects.", "",
             "| model | MAE (deg) | NMSE |", "|---|---|---|"]
    for kind in order:
        s = summary[kind]
        lines.append(f"| {kind} | {s['mae'][0]:.2f} ± {s['mae'][1]:.2f} | "
                     f"{s['nmse'][0]:.3f} ± {s['nmse'][1]:.3f} |")
    lines += ["", "| session | model | MAE (deg) | NMSE |", "|---|---|---|---|"]
    for kind, subject, m in rows:
        lines.append(f"| {subject} | {kind} | {m['mae'].mean():.2f} | {m['nmse'].mean():.3f} |")
    with open(path, "a") as f:
        f.write("\n".join(lines) + "\n")


def _summarise(rows, order):
    summary = {}
    for kind in order:
        m = [r[2] for r in rows if r[0] == kind]
        nmse = np.array([x["nmse"].mean() for x in m])
        mae = np.array([x["mae"].mean() for x in m])
        summary[kind] = {
            "nmse": (float(nmse.mean()), float(nmse.std())),
            "mae": (float(mae.mean()), float(mae.std())),
            "mae_joints": np.mean([x["mae"] for x in m], axis=0),
            "nmse_joints": np.mean([x["nmse"] for x in m], axis=0),
        }
    return summary


def _write_partial(path, finished, protocol):
    """Per-fold metrics of the finished folds of an interrupted evaluation."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["protocol", "model", "subject", "fold", "metric", "overall", *JOINT_NAMES])
        for subject, fold, kind, m in finished:
            for name in ("nmse", "mae"):
                w.writerow([protocol, kind, subject, fold, name, f"{m[name].mean():.5f}",
                            *(f"{v:.5f}" for v in m[name])])


def _write_csv(path, rows, protocol, append=False):
    with open(path, "a" if append else "w", newline="") as f:
        w = csv.writer(f)
        if not append:
            w.writerow(["protocol", "model", "subject", "metric", "overall", *JOINT_NAMES])
        for kind, subject, m in rows:
            for name in ("nmse", "mae"):
                w.writerow([protocol, kind, subject, name, f"{m[name].mean():.5f}",
                            *(f"{v:.5f}" for v in m[name])])


def _write_markdown(path, summary, rows, order, protocol, folds, recs, cfg):
    proto = f"intra-subject, {folds} contiguous folds" if protocol == "intra" else \
        "leave-one-subject-out, per-subject z-score"
    lines = [
        f"# Evaluation: {proto}",
        "",
        f"{len(recs)} recording(s): {', '.join(r.name for r in recs)}; at most {cfg.epochs} "
        f"epochs, seed {cfg.seed}. Mean ± std over subjects.",
        "",
        "| model | MAE (deg) | NMSE |",
        "|---|---|---|",
    ]
    for kind in order:
        s = summary[kind]
        lines.append(f"| {kind} | {s['mae'][0]:.2f} ± {s['mae'][1]:.2f} | "
                     f"{s['nmse'][0]:.3f} ± {s['nmse'][1]:.3f} |")
    lines += ["", "## Per joint, MAE (deg)", "",
              "| joint | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
    for j, name in enumerate(JOINT_NAMES):
        lines.append(f"| {name} | " + " | ".join(f"{summary[k]['mae_joints'][j]:.2f}"
                                                 for k in order) + " |")
    lines += ["", "## Per subject", "", "| subject | model | MAE (deg) | NMSE |",
              "|---|---|---|---|"]
    for kind, subject, m in rows:
        lines.append(f"| {subject} | {kind} | {m['mae'].mean():.2f} | {m['nmse'].mean():.3f} |")
    path.write_text("\n".join(lines) + "\n")


def _plot(path, rows, order, protocol):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / len(order)
    x = np.arange(len(JOINT_NAMES))
    for i, kind in enumerate(order):
        mae = np.mean([r[2]["mae"] for r in rows if r[0] == kind], axis=0)
        ax.bar(x + (i - (len(order) - 1) / 2) * width, mae, width, label=kind)
    ax.set_xticks(x, JOINT_NAMES, rotation=45, ha="right")
    ax.set_ylabel("mean absolute error (deg)")
    ax.set_title(f"Per-joint error ({protocol})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
