"""The command ``python -m benchmarks.floor``: its options, the order of the phases, the files.

Owns the command line (:func:`build_parser`, its refusals before anything is measured), the
run (:func:`benchmark`: the recording, the paths timed, each phase in turn, ``results.json``
with its keys and ``report.md``) and :func:`main`.  What each phase measures is its own
module's: :mod:`~benchmarks.floor.features`, :mod:`~benchmarks.floor.inference`,
:mod:`~benchmarks.floor.daemon`, :mod:`~benchmarks.floor.flops`; the older tree is
:mod:`~benchmarks.floor.before`'s, the report :mod:`~benchmarks.floor.report`'s.
"""

import argparse
import logging
import sys
import tempfile
import time

from benchmarks.authors_loop import AuthorsLoop
from benchmarks.floor.before import before_features, check_tree
from benchmarks.floor.daemon import ADAPTATIONS, daemon_phase
from benchmarks.floor.features import (
    SLEEP_S,
    features_phase,
    our_features,
    profile_phase,
    speedups,
)
from benchmarks.floor.flops import (
    feature_flops,
    floor_estimate,
    flop_rate,
    model_flops,
    model_nodes,
)
from benchmarks.floor.inference import DEVICE_MODEL, find_int8, inference_phase
from benchmarks.floor.report import markdown
from benchmarks.measure import bench_main, have_module, machine_info, source_state, write_results
from edge.bundle import load_bundle
from edge.cliutil import (
    ArgumentParser,
    int_at_least,
    output_dir,
    positive_float,
)
from edge.errors import UserError
from edge.model import Model
from edge.pipeline import step_for_rate
from edge.synthetic import synthetic_recording

log = logging.getLogger(__name__)
PROG = "python -m benchmarks.floor"
SOURCES = ("synthetic", "playback")


def _choices(allowed, kind):
    def parse(text):
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in allowed]
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"unknown {kind} {', '.join(bad) or repr(text)}; choose from "
                f"{', '.join(allowed)}")
        return list(dict.fromkeys(items))

    return parse


def _rates(text):
    try:
        rates = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rates like 10,50, got {text!r}") from None
    if not rates or any(not r > 0 for r in rates):
        raise argparse.ArgumentTypeError(f"rates must be positive, got {text!r}; use 10,20,50")
    return rates


def build_parser():
    """The command's options."""
    p = ArgumentParser(prog=PROG, description="Time the device path (features alone and "
                       "interleaved with the authors' loop, inference variants, the daemon) "
                       "and estimate its compute floor.")
    p.add_argument("--bundle", required=True, help="bundle directory")
    p.add_argument("--out", required=True, help="output directory (results.json, report.md)")
    p.add_argument("--force", action="store_true",
                   help="write into an existing non-empty --out")
    p.add_argument("--hops", type=int_at_least(1), default=200,
                   help="hops per block of the feature timing")
    p.add_argument("--rounds", type=int_at_least(1), default=5,
                   help="blocks of each path (features and inference)")
    p.add_argument("--inference-runs", type=int_at_least(1), default=50,
                   help="runs per block of each inference variant")
    p.add_argument("--sleep-hops", type=int_at_least(1), default=30,
                   help=f"hops timed after a {SLEEP_S * 1000:g} ms sleep")
    p.add_argument("--daemon-seconds", type=positive_float, default=20.0,
                   help="seconds of each daemon run (at least 2.5: the first prediction "
                   "needs 1.2 s of signal)")
    p.add_argument("--rates", type=_rates, default=[10.0, 50.0],
                   help="daemon rates in Hz, comma-separated")
    p.add_argument("--sources", type=_choices(SOURCES, "source"), default=list(SOURCES),
                   help="daemon sources, comma-separated: synthetic, playback")
    p.add_argument("--adaptations", type=_choices(tuple(ADAPTATIONS), "adaptation"),
                   default=list(ADAPTATIONS),
                   help="daemon runs per source and rate, comma-separated: 'not adapted' "
                   "(--adapt 0), 'adapted' (measured after the switch)")
    p.add_argument("--before", metavar="TREE",
                   help="a directory with an older edge/ package to time beside ours")
    p.add_argument("--no-daemon", action="store_true", help="skip the daemon runs")
    p.add_argument("--seed", type=int, default=0, help="synthetic recording seed")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def _feature_paths(bundle, model, args, before_tree, skipped):
    """The feature steps timed side by side: name -> push, name -> label, the authors' push.

    Ours, the older tree's (with ``--before``) and the authors' loop's feature step (without
    pyriemann none, and ``skipped`` says so).
    """
    hop = bundle.spec.hop
    ours = our_features(bundle, model, hop)
    paths = {"ours": ours.push}
    labels = {"ours": "ours (this tree)"}
    if before_tree:
        paths["before"] = before_features(before_tree, args.bundle, hop).push
        labels["before"] = f"before ({before_tree})"
    authors = None
    if have_module("pyriemann"):
        auth = AuthorsLoop(bundle.spec, bundle.state)
        authors = lambda chunk: auth.push(chunk)  # noqa: E731 - its feature step, no model
        paths["authors"] = authors
        labels["authors"] = "the authors' loop (re-implemented, pyriemann)"
    else:
        skipped["authors_loop"] = ("pyriemann is not installed (pip install 'trr-edge[bench]')"
                                   ": no authors' loop, nothing is interleaved with it")
    return paths, labels, authors


def benchmark(args):
    """One run of every phase; writes ``results.json``, ``report.md`` and the profile."""
    out = output_dir(args.out, args.force, any_content=True)
    before_tree = check_tree(args.before) if args.before else None
    bundle = load_bundle(args.bundle)
    for rate in args.rates:
        step_for_rate(bundle.spec, rate)  # a UserError naming the rates that are possible
    if not args.no_daemon and args.daemon_seconds < 2.5:
        raise UserError(f"--daemon-seconds {args.daemon_seconds:g} is too short: the first "
                        "prediction needs 1.2 s of signal; use 2.5 or more (or --no-daemon)")
    out.mkdir(parents=True, exist_ok=True)
    hop = bundle.spec.hop
    skipped, notes = {}, []
    results = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join([PROG, *sys.argv[1:]]),
        "machine": machine_info(), "source": source_state(),
        "config": {"bundle": str(args.bundle), "hops": args.hops, "rounds": args.rounds,
                   "inference_runs": args.inference_runs, "sleep_hops": args.sleep_hops,
                   "daemon_seconds": None if args.no_daemon else args.daemon_seconds,
                   "rates": args.rates, "sources": args.sources, "seed": args.seed,
                   "adaptations": args.adaptations,
                   "before": str(before_tree) if before_tree else None, "hop": hop},
        "skipped": skipped, "notes": notes,
    }
    n = (args.hops * args.rounds * 3 + args.sleep_hops + 200) * hop
    emg, _, _ = synthetic_recording(seed=args.seed, subject=1,
                                    minutes=max(n / bundle.spec.fs / 60.0, 0.3))
    model = Model(bundle)
    paths, labels, authors = _feature_paths(bundle, model, args, before_tree, skipped)
    log.info("features: %d rounds of %d hops per path", args.rounds, args.hops)
    feat = features_phase(paths, emg, hop, args.hops, args.rounds, args.sleep_hops)
    feat["labels"] = labels
    feat["configuration"] = (
        f"{bundle.spec.n_bands} bands, {bundle.spec.n_channels} channels, window "
        f"{bundle.spec.window}, hop {hop}; the daemon's stream options (saturation, settle), "
        "no adaptation")
    feat["speedups"] = speedups(feat)
    results["features"] = feat
    log.info("profile of our step")
    results["profile"], text = profile_phase(paths["ours"], emg, hop, max(50, args.hops))
    (out / "profile_features.txt").write_text(text)
    with tempfile.TemporaryDirectory(prefix="trr-floor-") as work:
        int8 = find_int8(bundle, work, notes)
        log.info("inference: the device's model and the variants")
        results["inference"] = inference_phase(
            bundle, args.inference_runs, args.rounds, int8, emg[:, : 60 * int(bundle.spec.fs)],
            our_features(bundle, model, hop).push, authors, hop)
        if not args.no_daemon:
            results["daemon"] = daemon_phase(bundle, args.bundle, args, work, before_tree)
        else:
            skipped["daemon"] = "--no-daemon"
        log.info("floor")
        nodes = model_nodes(bundle.model_path, bundle.spec.seq_len, bundle.spec.n_features,
                            work)
    rates = flop_rate()
    fl = {"features": feature_flops(bundle.spec, hop), "model": model_flops(nodes),
          "rates": rates}
    measured = {"features_ms": feat["alone"]["ours"]["p50"],
                "inference_ms": results["inference"]["variants"][DEVICE_MODEL]["p50"]}
    fl["estimate"] = floor_estimate(fl["features"], fl["model"], rates, measured)
    results["floor"] = fl
    write_results(out, results, markdown)
    return 0


def main(argv=None):
    """Run the command; the exit code (1 and one line for a user error)."""
    return bench_main(build_parser, benchmark, PROG, argv)
