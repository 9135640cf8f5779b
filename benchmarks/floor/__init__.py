"""The device path against its compute floor: features, inference, the daemon (issue 14 §3).

``python -m benchmarks.floor --bundle B --out DIR [--force] [--hops 200] [--rounds 5]
[--inference-runs 50] [--daemon-seconds 20] [--rates 10,50] [--sources synthetic,playback]
[--before TREE] [--no-daemon] [--seed 0]``

What it measures, all in one run on one machine (the load average is recorded with every
phase, the machine is usually shared):

1. **features** -- the TRR streaming feature step of the daemon's processing path
   (:class:`edge.pipeline.Pipeline`'s :class:`~edge.features.StreamingFeatures`, with the
   daemon's stream options and no adaptation, as ``benchmarks.pi5`` and ``replay`` run it),
   one hop per push, time of ``push`` per window, three ways:

   - *alone*: blocks of ``--hops`` hops of our path, then blocks of the authors' loop
     (:class:`benchmarks.authors_loop.AuthorsLoop`, its feature step), ``--rounds`` times;
   - *interleaved*: one hop of ours, one step of the authors' loop, hop by hop (as
     ``benchmarks.pi5`` does; between two of our hops the authors' loop evicts our working
     set from the caches);
   - *after a sleep*: 100 ms of sleep before each hop, as the daemon meets every hop at 10 Hz.

   With ``--before TREE`` (a directory holding an older ``edge/``, e.g. from ``git archive
   COMMIT edge | tar -x -C TREE``) the older feature step runs beside ours in every block and
   every interleaving, imported from TREE under another package name;
2. **profile** -- cProfile of our step: what remains, per function;
3. **inference** -- the device's :class:`edge.model.Model` and ONNX Runtime variants
   (optimisation levels, threads, spinning, parallel execution, denormals as zero, a fixed
   batch of one, ``run_with_ort_values``, the int8 model), in alternating blocks, each
   variant's p50; the device's model also after a 20 ms sleep and after our feature step
   interleaved with the authors' loop; the degrees the int8 model costs against the float
   model on a synthetic recording;
4. **daemon** -- ``trr-edge run`` as a subprocess (``edge.cli.main(["run", ..., "--hand",
   "none", "--telemetry", FILE])`` with a look at ``sys.modules`` at the first prediction) on
   the synthetic and the playback source (a playback file of synthetic EMG
   written by :func:`edge.sources.recording_file.write_playback_file`, what ``trr-edge
   record-playback`` calls) at each rate: CPU % once predictions flow, current and peak RSS,
   hop → write latency (telemetry ``total_ms``), time from process start to the first
   prediction and its overhead beyond the signal the first window sequence needs; with
   ``--before`` the older tree's daemon alternates with ours; then each source alone (the
   SDK's playback board also started and never read: its own thread) and the pipeline
   alone paced as the daemon is (:func:`paced_pipeline_cpu`), which say how much of the
   daemon's CPU is the source's and how much the computation's after each wake-up;
5. **floor** -- FLOPs per prediction (features by stage, the model from its ONNX Runtime
   profile), the single-core FLOP rate of this machine (a single-threaded numpy matrix
   product in a subprocess), the floor time and our distance to it.

Everything goes to ``DIR/results.json`` and ``DIR/report.md``; an existing non-empty DIR
is refused without ``--force``.  Without pyriemann the authors' loop is skipped, without an
int8 model (and without the export tools to make one) the int8 rows; the report says so.

The parts, one module each: :mod:`~benchmarks.floor.features` (phases 1 and 2),
:mod:`~benchmarks.floor.inference` (3), :mod:`~benchmarks.floor.daemon` (4),
:mod:`~benchmarks.floor.flops` (5), :mod:`~benchmarks.floor.before` (the older tree under an
alias), :mod:`~benchmarks.floor.report` (``report.md``) and :mod:`~benchmarks.floor.cli` (the
command and the order of the phases).  This package re-exports their public names.
"""

from benchmarks.floor.before import before_features, check_tree, load_before
from benchmarks.floor.cli import benchmark, build_parser, main
from benchmarks.floor.daemon import paced_pipeline_cpu, run_daemon, source_alone_cpu
from benchmarks.floor.features import features_phase, profile_phase
from benchmarks.floor.flops import feature_flops, floor_estimate, flop_rate, model_flops
from benchmarks.floor.inference import inference_phase, int8_cost, session_variants
from benchmarks.floor.report import markdown

__all__ = [
    "before_features", "benchmark", "build_parser", "check_tree", "feature_flops", "features_phase",
    "floor_estimate", "flop_rate", "inference_phase", "int8_cost", "load_before", "main",
    "markdown", "model_flops", "paced_pipeline_cpu", "profile_phase", "run_daemon",
    "session_variants", "source_alone_cpu",
]
