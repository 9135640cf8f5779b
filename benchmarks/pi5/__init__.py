"""Per-sample timing, sustained temperature runs and the real daemon, as on the paper's Pi 5.

``python -m benchmarks.pi5 --bundle B --out DIR [--samples 500] [--duration SECONDS]
[--models trr,trr-simplified,mlp-tdf,crnn-raw,crnn-envelope,vemg2pose]``

For each model (the paper's rows: TRR, TRR simplified, MLP on TDF, and the raw-EMG baselines
CRNN on raw EMG, CRNN on the envelope and vemg2pose-style, :mod:`benchmarks.models`), in one
run (the raw-EMG rows have no authors' loop: it has no re-implementation of them):

1. **per sample**: ``--samples`` predictions on a synthetic recording, fed one hop (50
   samples) at a time through our path (:class:`edge.pipeline.Pipeline`, timed by its own
   :class:`edge.monitor.Monitor`) and, interleaved hop by hop, through the re-implemented
   authors' loop (:mod:`benchmarks.authors_loop`); feature and inference time per sample
   (mean, std, p50, p99) and the speed-up of ours;
2. **profile**: cProfile of our streaming features (and of the authors' loop) per step;
3. **sustained**: ``--duration`` seconds of our path at 10 Hz and as fast as possible,
   sampling CPU temperature, frequency, throttling and CPU% every second (a CSV per run and
   a temperature plot per model);

and once, for the bundle's model, 4. **daemon**: ``trr-edge run`` on the synthetic source as
a subprocess at 10 and 50 Hz: end-to-end latency from telemetry, peak RSS and CPU%.

Results go to ``DIR/results.json`` and ``DIR/report.md`` (plus CSVs and PNGs).  Without
pyriemann the authors' loop is skipped, without matplotlib the plots, without torch the rows
the bundle does not hold; the report says what was skipped.

The parts, one module each: :mod:`~benchmarks.pi5.per_sample` (phases 1 and 2),
:mod:`~benchmarks.pi5.sustained` (3), :mod:`~benchmarks.pi5.daemon` (4) and
:mod:`~benchmarks.pi5.cli` (the command, one row after another); the measuring tools shared
with :mod:`benchmarks.floor` are :mod:`benchmarks.measure`'s.  This package re-exports the
parts' public names.
"""

from benchmarks.pi5.cli import bench_row, benchmark, build_parser, main, parse_models
from benchmarks.pi5.daemon import DAEMON_RATES, bench_daemon, run_daemon, synthetic_source_cpu
from benchmarks.pi5.per_sample import (
    WARMUP,
    make_monitor,
    per_sample,
    profile_features,
    recording_for,
)
from benchmarks.pi5.sustained import sustained

__all__ = [
    "DAEMON_RATES", "WARMUP", "bench_daemon", "bench_row", "benchmark", "build_parser", "main",
    "make_monitor", "parse_models", "per_sample", "profile_features", "recording_for",
    "run_daemon", "sustained", "synthetic_source_cpu",
]
