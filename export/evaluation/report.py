"""The tables and the report of an evaluation.

From the rows of :func:`export.evaluate.evaluate` (``(model, subject, metrics or (failed,
total))`` per model and subject): the summary over subjects (:func:`summarise`: mean and
std of the per-subject overall MAE and NMSE, only over the subjects whose every task
finished), ``results.csv`` (:func:`write_csv`), ``report.md`` (:func:`write_markdown`,
:func:`write_cross_markdown` appends the cross-session section), ``per_joint.png``
(:func:`plot_per_joint`), the new-person section (:func:`summarise_new_person`,
:func:`write_new_person_markdown`, ``new_person.png`` by :func:`plot_new_person`) and, after
Ctrl-C, ``partial_results.csv`` with the per-task metrics of the finished tasks
(:func:`write_partial`).  A (model, subject) with a failed task is
``missing`` (:data:`MISSING`), never an average over fewer folds.
"""

import csv
import functools

import numpy as np

from export.backends import (
    ADAPTED,
    CALIBRATED,
    MEAN_MODEL,
    NEW_PERSON,
    OWN,
    POPULATION,
    SCRATCH,
)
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
            fold = t.fold if t.protocol == "intra" else t.test + 1 if t.protocol in (
                "loso", NEW_PERSON) else ""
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


# --------------------------------------------------------------------------- new person


def person_minutes(name, own_minutes):
    """Minutes of the person's labelled data a new-person row used: 0 for the population
    rows and ``mean``, M for ``calibrated:M`` and ``scratch:M``, the calibration session's
    (``own_minutes``) for ``own`` and ``mean+own``."""
    for mark in (CALIBRATED, SCRATCH):
        if mark in name:
            return float(name.rsplit(mark, 1)[1])
    return own_minutes if name.endswith(OWN) else 0.0


def summarise_new_person(rows, order, own_minutes):
    """:func:`summarise` of the new-person rows, each also with ``minutes``
    (:func:`person_minutes`) and ``ae_rel``: mean and std over people of the row's AE over the
    ``mean`` row's AE of the same person (the people with both)."""
    summary = summarise(rows, order)
    floor = {subject: m["mae"].mean() for name, subject, m in rows
             if name == MEAN_MODEL and isinstance(m, dict)}
    for name in order:
        rel = np.array([m["mae"].mean() / floor[subject] for n, subject, m in rows
                        if n == name and isinstance(m, dict) and subject in floor])
        summary[name]["ae_rel"] = ((float(rel.mean()), float(rel.std())) if len(rel)
                                   else (np.nan, np.nan))
        summary[name]["minutes"] = person_minutes(name, own_minutes)
    return summary


def _cells(pair, fmt):
    return MISSING if not np.isfinite(pair[0]) else f"{pair[0]:{fmt}} ± {pair[1]:{fmt}}"


def write_new_person_markdown(path, summary, rows, order, adapt_s, descs):
    """Append the new-person section to ``report.md``."""
    calib = np.mean([d["calibration_s"] for d in descs]) / 60.0
    held = np.mean([d["heldout_s"] for d in descs]) / 60.0
    unmarked = [d["name"] for d in descs if not d["marked"]]
    split = ("at its 'model trained' annotation" if not unmarked else
             f"at its 'model trained' annotation ({', '.join(unmarked)}: none, so at the "
             "middle)")
    lines = [
        "", "## New person: a population model, adapted and calibrated, on a later session",
        "",
        f"Each person left out in turn, their recording split {split}: the part before is "
        f"their calibration session ({calib:.2f} min on average), the part after their later "
        f"held-out session ({held:.2f} min). Every row runs as the device does (bundle, "
        f"streaming pipeline) on the held-out session and is scored on its targets after the "
        f"first {adapt_s:g} s, the same targets for every row. `population`: trained on the "
        "other people's calibration sessions (one of them validating), never adapting; "
        f"`population+adapt`: adapting on the first {adapt_s:g} s; `calibrated:M`: the "
        "population model fine-tuned on the first M minutes of the person's calibration "
        "session; `scratch:M`: trained on those M minutes alone; `own`: trained on the whole "
        "calibration session (calibrated, scratch and own adapt too); `mean`: the "
        "population's mean pose (the floor); `mean+own`: the mean pose of the person's "
        "calibration session. AE / mean: the row's AE over the `mean` row's, per person. "
        "Minutes: of the person's session the row used (recorded minutes, BAD_* spans "
        "included). Mean ± std over the people.",
        "",
        "| model | minutes | AE (deg) | NMSE | AE / mean | people |",
        "|---|---|---|---|---|---|",
    ]
    for name in order:
        s = summary[name]
        covered, total = s["subjects"]
        lines.append(f"| {name} | {s['minutes']:.2f} | {_cells(s['mae'], '.2f')} | "
                     f"{_cells(s['nmse'], '.3f')} | {_cells(s['ae_rel'], '.3f')} | "
                     f"{covered} of {total} |")
    lines += ["", "| person | model | AE (deg) | NMSE |", "|---|---|---|---|"]
    lines += [f"| {subject} | {name} | {_subject_cells(m, 'task')} |"
              for name, subject, m in rows]
    with open(path, "a") as f:
        f.write("\n".join(lines) + "\n")


def _curve(ax, summary, names, **style):
    """Mean ± std AE against minutes of the rows ``names`` that have a covered person."""
    got = [(summary[n]["minutes"], *summary[n]["mae"]) for n in names
           if n in summary and np.isfinite(summary[n]["mae"][0])]
    if got:
        x, y, e = np.array(got).T
        ax.errorbar(x, y, yerr=e, capsize=3, marker="o", **style)


def plot_new_person(path, summary, kinds, adapt_s):
    """``new_person.png``: AE (deg, mean ± std over people) against minutes of the person's
    labelled data, one panel per kind: the population calibrated (the population alone,
    adapting, at 0 min), trained from scratch, and the person's own model of the whole
    calibration session; the population without adaptation and the mean pose for
    reference (Agg)."""
    import matplotlib  # heavy: only the report's figure needs matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: after the backend is chosen

    fig, axes = plt.subplots(1, max(len(kinds), 1), figsize=(6.0 * max(len(kinds), 1), 4.2),
                             squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=False):
        curve = functools.partial(_curve, ax, summary)
        cal = sorted((n for n in summary if n.startswith(kind + CALIBRATED)),
                     key=lambda n: summary[n]["minutes"])
        scratch = sorted((n for n in summary if n.startswith(kind + SCRATCH)),
                         key=lambda n: summary[n]["minutes"])
        curve([kind + POPULATION + ADAPTED, *cal], label="population + calibration",
              color="tab:blue")
        curve(scratch, label="from scratch", color="tab:orange")
        curve([kind + OWN], label="own model (whole calibration session)", color="tab:green",
              linestyle="none")
        own = summary.get(kind + OWN)
        if own and np.isfinite(own["mae"][0]):
            ax.axhline(own["mae"][0], color="tab:green", lw=0.8, ls="--")
        curve([kind + POPULATION], label="population, not adapting", color="tab:gray",
              linestyle="none", fillstyle="none")
        floor = summary.get(MEAN_MODEL)
        if floor and np.isfinite(floor["mae"][0]):
            ax.axhline(floor["mae"][0], color="0.4", lw=0.8, ls=":", label="mean pose")
        ax.set_xlabel("minutes of the person's session used (recorded with the camera)")
        ax.set_ylabel("absolute error (deg)")
        ax.set_title(f"{kind}: a new person (adapting on {adapt_s:g} s)", fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
