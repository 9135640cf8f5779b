"""The tables and the report of an evaluation.

From the rows of :func:`export.evaluate.evaluate` (``(model, subject, metrics or (failed,
total))`` per model and subject): the summary over subjects (:func:`summarise`: mean and
std of the per-subject overall MAE and NMSE, only over the subjects whose every task
finished), ``results.csv`` (:func:`write_csv`), ``report.md`` (:func:`write_markdown`,
:func:`write_cross_markdown` appends the cross-session section), ``per_joint.png``
(:func:`plot_per_joint`) and, after Ctrl-C, ``partial_results.csv`` with the per-task metrics
of the finished tasks (:func:`write_partial`).  A (model, subject) with a failed task is
``missing`` (:data:`MISSING`), never an average over fewer folds.
"""

import csv

import numpy as np

from export.metrics import metrics

MISSING = "missing"


def summarise(rows, order):
    """Per model in ``order``: mean and std over subjects of the overall NMSE and MAE, the
    per-joint means, and ``subjects`` ``(covered, total)``; NaN (None per joint) when no
    subject is covered."""
    summary = {}
    for kind in order:
        ours = [r[2] for r in rows if r[0] == kind]
        m = [x for x in ours if isinstance(x, dict)]
        nmse = np.array([x["nmse"].mean() for x in m])
        mae = np.array([x["mae"].mean() for x in m])
        summary[kind] = {
            "nmse": (float(nmse.mean()), float(nmse.std())) if m else (np.nan, np.nan),
            "mae": (float(mae.mean()), float(mae.std())) if m else (np.nan, np.nan),
            "mae_joints": np.mean([x["mae"] for x in m], axis=0) if m else None,
            "nmse_joints": np.mean([x["nmse"] for x in m], axis=0) if m else None,
            "subjects": (len(m), len(ours)),
        }
    return summary


def _summary_cells(s):
    covered, total = s["subjects"]
    if not covered:
        return f"{MISSING} | {MISSING} | 0 of {total}"
    return (f"{s['mae'][0]:.2f} ± {s['mae'][1]:.2f} | {s['nmse'][0]:.3f} ± "
            f"{s['nmse'][1]:.3f} | {covered} of {total}")


def _subject_cells(m, unit):
    if isinstance(m, dict):
        return f"{m['mae'].mean():.2f} | {m['nmse'].mean():.3f}"
    failed, total = m
    return f"{MISSING} ({failed} of {total} {unit}{'s' if total > 1 else ''} failed) | {MISSING}"


def write_partial(path, tasks, run, joints):
    """Per-task metrics of the finished tasks of an interrupted evaluation."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["protocol", "model", "subject", "fold", "metric", "overall", *joints])
        for t in tasks:
            result = run.results.get(t.key)
            if result is None:
                continue
            fold = t.fold if t.protocol == "intra" else t.test + 1 if t.protocol == "loso" \
                else ""
            for name in t.outputs:
                m = metrics(result.preds[name], result.y)
                for metric in ("nmse", "mae"):
                    w.writerow([t.protocol, name, t.subject, fold, metric,
                                f"{m[metric].mean():.5f}", *(f"{v:.5f}" for v in m[metric])])


def write_csv(path, rows, protocol, joints, append=False):
    """``results.csv``: one line per (model, subject, metric), overall and per joint;
    ``append`` adds rows (the cross-session ones) without the header."""
    with open(path, "a" if append else "w", newline="") as f:
        w = csv.writer(f)
        if not append:
            w.writerow(["protocol", "model", "subject", "metric", "overall", *joints])
        for kind, subject, m in rows:
            for name in ("nmse", "mae"):
                if isinstance(m, dict):
                    cells = [f"{m[name].mean():.5f}", *(f"{v:.5f}" for v in m[name])]
                else:
                    cells = [MISSING] * (1 + len(joints))
                w.writerow([protocol, kind, subject, name, *cells])


def write_markdown(path, summary, rows, order, protocol, folds, descs, cfg, joints):
    """``report.md``: the summary table, the per-joint MAE and the per-subject rows."""
    proto = f"intra-subject, {folds} contiguous folds" if protocol == "intra" else \
        "leave-one-subject-out, per-subject z-score"
    unit = "fold" if protocol == "intra" else "task"
    lines = [
        f"# Evaluation: {proto}",
        "",
        f"{len(descs)} recording(s): {', '.join(d['name'] for d in descs)}; at most "
        f"{cfg.epochs} epochs, seed {cfg.seed}. Mean ± std over the subjects whose every "
        "fold finished (the subjects column).",
        "",
        "| model | MAE (deg) | NMSE | subjects |",
        "|---|---|---|---|",
    ]
    lines += [f"| {kind} | {_summary_cells(summary[kind])} |" for kind in order]
    lines += ["", "## Per joint, MAE (deg)", "",
              "| joint | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
    for j, name in enumerate(joints):
        cells = [f"{summary[k]['mae_joints'][j]:.2f}" if summary[k]["mae_joints"] is not None
                 else MISSING for k in order]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Per subject", "", "| subject | model | MAE (deg) | NMSE |",
              "|---|---|---|---|"]
    lines += [f"| {subject} | {kind} | {_subject_cells(m, unit)} |" for kind, subject, m in rows]
    path.write_text("\n".join(lines) + "\n")


def write_cross_markdown(path, summary, rows, order, adapt_s):
    """Append the cross-session section to ``report.md``."""
    lines = ["", "## Cross-session: trained on the first session, run on the re-donned one",
             "", f"Device path (bundle, streaming pipeline); `+adapt`: re-centred on the first "
             f"{adapt_s:g} s of the donned session. Mean ± std over subjects.", "",
             "| model | MAE (deg) | NMSE | subjects |", "|---|---|---|---|"]
    lines += [f"| {kind} | {_summary_cells(summary[kind])} |" for kind in order]
    lines += ["", "| session | model | MAE (deg) | NMSE |", "|---|---|---|---|"]
    lines += [f"| {subject} | {kind} | {_subject_cells(m, 'task')} |"
              for kind, subject, m in rows]
    with open(path, "a") as f:
        f.write("\n".join(lines) + "\n")


def plot_per_joint(path, rows, order, protocol, joints):
    """``per_joint.png``: the per-joint MAE of every model with a covered subject (Agg)."""
    import matplotlib  # heavy: only the report's figure needs matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: after the backend is chosen

    shown = [k for k in order if any(r[0] == k and isinstance(r[2], dict) for r in rows)]
    fig, ax = plt.subplots(figsize=(max(11, 0.6 * len(joints)), 4))
    width = 0.8 / max(len(shown), 1)
    x = np.arange(len(joints))
    for i, kind in enumerate(shown):
        mae = np.mean([r[2]["mae"] for r in rows if r[0] == kind and isinstance(r[2], dict)],
                      axis=0)
        ax.bar(x + (i - (len(shown) - 1) / 2) * width, mae, width, label=kind)
    ax.set_xticks(x, joints, rotation=45, ha="right")
    ax.set_ylabel("mean absolute error (deg)")
    ax.set_title(f"Per-joint error ({protocol})")
    if shown:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
