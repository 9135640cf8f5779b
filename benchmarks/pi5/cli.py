"""The command ``python -m benchmarks.pi5``: its options, one row after another, the files.

Owns the command line (:func:`build_parser`, the model rows by name), the run of one row
(:func:`bench_row`: per sample, profile, sustained) and of the whole benchmark
(:func:`benchmark`: what is skipped and why, ``results.json`` with its keys, ``report.md``)
and :func:`main`.  What each phase measures is its own module's:
:mod:`~benchmarks.pi5.per_sample`, :mod:`~benchmarks.pi5.sustained`,
:mod:`~benchmarks.pi5.daemon`; the report and the plots are :mod:`benchmarks.report`'s.
"""

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.measure import (
    bench_main,
    have_module,
    machine_info,
    source_state,
    write_csv,
    write_results,
)
from benchmarks.models import ROWS, build_rows, bundle_kind
from benchmarks.pi5.daemon import MIN_DAEMON_S, bench_daemon
from benchmarks.pi5.per_sample import WARMUP, per_sample, profile_features, recording_for
from benchmarks.pi5.sustained import sustained
from benchmarks.report import PAPER_PI5, markdown, speedups, temperature_png
from edge.bundle import load_bundle
from edge.cliutil import ArgumentParser
from edge.errors import UserError
from edge.monitor import SystemProbe

log = logging.getLogger(__name__)
PROG = "python -m benchmarks.pi5"


def parse_models(text):
    """The model rows named in ``text`` (comma-separated), in order, each once."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in ROWS]
    if bad or not names:
        raise ValueError(f"unknown model(s) {', '.join(bad) or repr(text)}; choose from "
                         f"{', '.join(ROWS)}")
    return list(dict.fromkeys(names))


def _models_arg(text):
    try:
        return parse_models(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _positive(kind):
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
    """The command's options."""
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
        sp = results["speedup"][row.name] = speedups(ours, auth)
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
        temperature_png(runs, row.name, out / f"temperature_{row.name}.png")


def benchmark(args):
    """Every row, then the daemon; writes ``results.json``, ``report.md``, CSVs and PNGs."""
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
    with_authors = have_module("pyriemann")
    if not with_authors:
        skipped["authors_loop"] = ("pyriemann is not installed (pip install 'trr-edge[bench]'): "
                                   "the authors' loop and the speed-ups are not measured")
    plots = have_module("matplotlib")
    if not plots:
        skipped["plots"] = "matplotlib is not installed (pip install 'trr-edge[bench]'): no PNGs"
    if args.no_daemon:
        skipped["daemon"] = "--no-daemon"
    for why in skipped.values():
        log.warning("skipped: %s", why)
    results = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join([PROG, *sys.argv[1:]]),
        "machine": machine_info(),
        "source": source_state(),
        "config": {"bundle": str(args.bundle), "bundle_kind": bundle_kind(bundle),
                   "samples": args.samples, "duration_s": args.duration,
                   "daemon_duration_s": None if args.no_daemon else daemon_s,
                   "models": args.models, "seed": args.seed, "warmup_predictions": WARMUP,
                   "hop": bundle.spec.hop, "fs": bundle.spec.fs},
        "models": {}, "authors_loop": {}, "speedup": {}, "sustained": {}, "daemon": {},
        "profile": {}, "paper_pi5": PAPER_PI5, "skipped": skipped, "notes": [],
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
    write_results(out, results, markdown)
    return 0


def main(argv=None):
    """Run the command; the exit code (1 and one line for a user error)."""
    return bench_main(build_parser, benchmark, PROG, argv)

