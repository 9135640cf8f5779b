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
"""

import cProfile
import importlib
import importlib.abc
import importlib.util
import json
import logging
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from benchmarks.pi5 import _have, _top, machine_info, source_state, summarize
from edge.cliutil import (
    ArgumentParser,
    int_at_least,
    output_dir,
    positive_float,
    run,
    setup_logging,
)
from edge.errors import UserError

log = logging.getLogger("benchmarks.floor")
PROG = "python -m benchmarks.floor"
ROOT = Path(__file__).resolve().parents[1]

SOURCES = ("synthetic", "playback")
SLEEP_S = 0.1  # before each hop of the "after a sleep" features (the daemon at 10 Hz)
INFERENCE_SLEEP_S = 0.02  # before each prediction of the "after a sleep" inference (50 Hz)
WARMUP = 10  # hops (or runs) of each path before timing
#: Modules the device path must not need (and those whose absence is worth saying).
WATCHED_MODULES = ("torch", "mne", "matplotlib", "pyriemann", "sklearn", "scipy.signal",
                   "scipy.stats", "scipy.interpolate", "scipy.optimize", "h5py", "yaml")


# --------------------------------------------------------------------------- the older tree


class _AliasFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports ``ALIAS.x.y`` from ``ROOT/edge/x/y.py``, its own ``edge`` imports rewritten to
    ``ALIAS``: an older ``edge`` package beside the current one in the same process."""

    def __init__(self, alias, package_dir):
        self.alias, self.root = alias, Path(package_dir)

    def find_spec(self, name, path=None, target=None):
        if name != self.alias and not name.startswith(self.alias + "."):
            return None
        base = self.root.joinpath(*name.split(".")[1:])
        if (base / "__init__.py").is_file():
            return importlib.util.spec_from_file_location(
                name, base / "__init__.py", loader=self, submodule_search_locations=[str(base)])
        if base.with_suffix(".py").is_file():
            return importlib.util.spec_from_file_location(name, base.with_suffix(".py"),
                                                          loader=self)
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        src = Path(module.__spec__.origin).read_text()
        src = re.sub(r"\b(from|import)\s+edge\b", lambda m: f"{m.group(1)} {self.alias}", src)
        exec(compile(src, module.__spec__.origin, "exec"), module.__dict__)  # noqa: S102


def check_tree(tree):
    """The ``--before`` directory as a Path, or a UserError naming what is missing."""
    tree = Path(tree)
    if not (tree / "edge" / "features.py").is_file():
        raise UserError(f"--before {tree} holds no edge/features.py: give a directory with an "
                        "older edge/ package, e.g. 'git archive COMMIT edge | tar -x -C DIR'")
    return tree


def load_before(tree, alias="edge_before"):
    """The older tree's ``edge`` package as ``alias`` (its modules importable under it)."""
    if alias not in sys.modules:
        sys.meta_path.insert(0, _AliasFinder(alias, Path(tree) / "edge"))
    return importlib.import_module(alias)


# --------------------------------------------------------------------------- the floor


def feature_flops(spec, step=None):
    """Floating-point operations of one new window of TRR features, by stage.

    Counted for the algorithm, not for how numpy happens to run it: the filters in the
    recursion's form (9 operations per second-order section, sample and channel), the block
    sums of the upper triangle of x xᵀ, OAS, the whitening (two matrix products), the
    eigendecomposition at ~9 c³ per matrix (the symmetric QR algorithm with its vectors,
    Golub & Van Loan's estimate), the logarithm (one operation per eigenvalue) and the upper
    triangle of V diag(log λ) Vᵀ.

    Parameters
    ----------
    spec : edge.features.FeatureSpec
    step : int, optional
        Samples per new window (default: the hop).

    Returns
    -------
    dict
        Stage name -> FLOPs, and ``"total"``.
    """
    step = spec.hop if step is None else int(step)
    c, b = spec.n_channels, spec.n_bands
    sections = spec.preprocess_sos.shape[0] + sum(s.shape[0] for s in spec.band_sos)
    tri = c * (c + 1) // 2
    n_blocks = spec.window // math.gcd(spec.window, step)
    out = {
        "filters": 9 * step * c * sections,
        "z-score": 2 * step * c * b,
        "block sums": step * b * (2 * tri + c),
        "window from blocks": b * ((n_blocks - 1) * (tri + c) + 4 * tri),
        "OAS": b * (3 * c * c + 2 * c + 10),
        "whitening": b * 4 * c ** 3,
        "eigendecomposition": b * 9 * c ** 3,
        "logarithm": b * 2 * c,
        "V log(λ) Vᵀ": b * (c * c + c * c * (c + 1)),
        "vector": b * tri,
    }
    out["total"] = sum(out.values())
    return out


#: ONNX operators counted one operation per output element.
ELEMENTWISE = {"Add", "Sub", "Mul", "Div", "Tanh", "Sigmoid", "Relu", "Exp", "Log", "Sqrt",
               "Neg", "Abs", "Pow", "Max", "Min", "Clip", "LeakyRelu", "Erf"}


def _numel(shape):
    return int(np.prod(shape)) if shape else 1


def model_flops(nodes):
    """Floating-point operations of one model run, by operator type.

    Parameters
    ----------
    nodes : list of dict
        ``{"op": type, "inputs": [shape, ...], "outputs": [shape, ...]}`` of every node run
        (the data inputs only, as ONNX Runtime's profile lists them: weights are left out).

    Returns
    -------
    dict
        Operator type -> FLOPs, and ``"total"``. MatMul and Gemm: 2 K per output element (K
        the first input's last dimension; Gemm adds one per output for its bias); GRU: per
        step and batch row, 2 x 3H (I + H) for the products and 16 H for the gates (H from
        the output, I from the input); :data:`ELEMENTWISE` operators one per output element;
        the rest (shapes, transposes, gathers) none.
    """
    out = {}
    for node in nodes:
        op, ins, outs = node["op"], node["inputs"], node["outputs"]
        if op in ("MatMul", "Gemm"):
            k = ins[0][-1]
            n = _numel(outs[0])
            f = 2 * k * n + (n if op == "Gemm" else 0)
        elif op == "GRU":
            steps, batch, i = ins[0][0], ins[0][1], ins[0][2]
            h = outs[0][-1]
            f = steps * batch * (2 * 3 * h * (i + h) + 16 * h)
        elif op in ELEMENTWISE:
            f = _numel(outs[0])
        else:
            f = 0
        out[op] = out.get(op, 0) + f
    out["total"] = sum(out.values())
    return out


def model_nodes(model_path, seq_len, n_features, workdir):
    """The nodes of one run of ``model_path`` with their data shapes, from ONNX Runtime's
    profile (no graph library needed); see :func:`model_flops`."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.enable_profiling = True
    opts.profile_file_prefix = str(Path(workdir) / "ort_profile")
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.log_severity_level = 3
    sess = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    sess.run(None, {name: np.zeros((1, seq_len, n_features), dtype=np.float32)})
    events = json.loads(Path(sess.end_profiling()).read_text())
    nodes = []
    for e in events:
        args = e.get("args", {})
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        shapes = [[list(d.values())[0] for d in args.get(k, [])]
                  for k in ("input_type_shape", "output_type_shape")]
        nodes.append({"op": args.get("op_name"), "inputs": shapes[0], "outputs": shapes[1]})
    return nodes


FLOP_RATE_CODE = """
import json, time
import numpy as np
out = {}
for name, dtype in (("float64", np.float64), ("float32", np.float32)):
    a = np.random.default_rng(0).standard_normal((512, 512)).astype(dtype)
    b = np.random.default_rng(1).standard_normal((512, 512)).astype(dtype)
    a @ b
    best = float("inf")
    for _ in range(7):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    out[name] = 2 * 512 ** 3 / best / 1e9
print(json.dumps(out))
"""


def flop_rate():
    """Single-core GFLOP/s of a 512 x 512 matrix product in float64 and float32 (best of 7),
    measured in a subprocess with every BLAS thread count set to 1."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1", BLIS_NUM_THREADS="1", VECLIB_MAXIMUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", FLOP_RATE_CODE], env=env,
                          capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        raise UserError(f"the FLOP-rate subprocess failed: {done.stderr.strip()[-300:]}")
    return json.loads(done.stdout)


def floor_estimate(feature, model, rates, measured):
    """Floor times (FLOPs / single-core rate) and the measured times' distance to them.

    Parameters
    ----------
    feature, model : dict
        :func:`feature_flops` and :func:`model_flops`.
    rates : dict
        :func:`flop_rate`: GFLOP/s for ``float64`` (features) and ``float32`` (the model).
    measured : dict
        ``features_ms`` and ``inference_ms`` (p50) measured here; None where not measured.
    """
    f_ms = feature["total"] / (rates["float64"] * 1e6)
    m_ms = model["total"] / (rates["float32"] * 1e6)
    out = {"features_floor_ms": f_ms, "inference_floor_ms": m_ms, "floor_ms": f_ms + m_ms}
    for key, floor in (("features", f_ms), ("inference", m_ms)):
        got = measured.get(f"{key}_ms")
        out[f"{key}_measured_ms"] = got
        out[f"{key}_times_floor"] = None if got is None else got / floor
    if None not in (measured.get("features_ms"), measured.get("inference_ms")):
        total = measured["features_ms"] + measured["inference_ms"]
        out["measured_ms"] = total
        out["times_floor"] = total / out["floor_ms"]
    return out


# --------------------------------------------------------------------------- features


def load_average():
    return [round(v, 2) for v in os.getloadavg()]


def our_features(bundle, model, hop):
    """The daemon's streaming features (its stream options, no adaptation)."""
    from edge.config import Config
    from edge.pipeline import Pipeline

    cfg = Config()
    return Pipeline(bundle, model, step=hop, saturation=cfg.stream.saturation_uv,
                    settle=cfg.stream.settle_samples).features


def hops_of(emg, hop):
    n = emg.shape[1] // hop
    i = 0
    while True:
        yield emg[:, (i % n) * hop : (i % n + 1) * hop]
        i += 1


def _timed(push, chunk, clock=time.perf_counter):
    """Milliseconds of ``push(chunk)``."""
    t0 = clock()
    push(chunk)
    return 1000.0 * (clock() - t0)


def _time_call(call, clock=time.perf_counter):
    """Milliseconds of ``call()``."""
    t0 = clock()
    call()
    return 1000.0 * (clock() - t0)


def features_phase(paths, emg, hop, hops, rounds, sleep_hops):
    """Time every path alone (blocks), interleaved with the authors' loop, and after a sleep.

    Parameters
    ----------
    paths : dict
        name -> ``push(chunk)``; ``"authors"`` (if present) is the authors' loop.
    """
    # every path reads the recording as one continuous stream of its own
    chunks = {k: hops_of(emg, hop) for k in paths}
    for _ in range(WARMUP + 15):  # past the first window sequence
        for name, push in paths.items():
            push(next(chunks[name]))
    out = {"alone": {}, "interleaved": {}, "after_sleep": {}}
    load = {"alone": load_average()}
    alone = {k: [] for k in paths}
    for _ in range(rounds):
        for name, push in paths.items():
            for _ in range(hops):
                alone[name].append(_timed(push, next(chunks[name])))
    out["alone"] = {k: summarize(v) for k, v in alone.items()}
    load["interleaved"] = load_average()
    auth = paths.get("authors")
    ours = {k: v for k, v in paths.items() if k != "authors"}
    inter = {k: [] for k in paths}
    for _ in range(hops * rounds // max(1, len(ours)) if auth else hops * rounds):
        for name, push in ours.items():
            if auth is not None:
                inter["authors"].append(_timed(auth, next(chunks["authors"])))
            inter[name].append(_timed(push, next(chunks[name])))
    out["interleaved"] = {k: summarize(v) for k, v in inter.items() if v}
    load["after_sleep"] = load_average()
    slept = {k: [] for k in ours}
    for _ in range(sleep_hops):
        for name, push in ours.items():
            time.sleep(SLEEP_S)
            slept[name].append(_timed(push, next(chunks[name])))
    out["after_sleep"] = {k: summarize(v) for k, v in slept.items()}
    load["end"] = load_average()
    out["load_average"] = load
    return out


def profile_phase(push, emg, hop, steps):
    """cProfile of ``push`` over ``steps`` hops: own time per function and step."""
    chunks = hops_of(emg, hop)
    for _ in range(WARMUP + 15):
        push(next(chunks))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        push(next(chunks))
    prof.disable()
    summary, text = _top(prof, steps)
    return summary, text


# --------------------------------------------------------------------------- inference


def session_variants(model_path):
    """name -> (description, session options) of the ONNX Runtime variants timed."""
    import onnxruntime as ort

    from edge.model import session_options

    level = ort.GraphOptimizationLevel

    def opts(threads=1, spin=False, mode=None, graph=None, daz=False, batch1=False):
        if spin:  # the device's options with spinning (set once: ORT warns on a second set)
            o = ort.SessionOptions()
            o.intra_op_num_threads, o.inter_op_num_threads = threads, 1
            o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            o.graph_optimization_level = level.ORT_ENABLE_ALL
            o.add_session_config_entry("session.intra_op.allow_spinning", "1")
            o.log_severity_level = 3
        else:
            o = session_options(threads)
        if mode is not None:
            o.execution_mode = mode
        if graph is not None:
            o.graph_optimization_level = graph
        if daz:
            o.add_session_config_entry("session.set_denormal_as_zero", "1")
        if batch1:
            o.add_free_dimension_override_by_name("batch", 1)
        return o

    return {
        "run, all optimisations, 1 thread": ("session.run, the device's options (before: the "
                                             "device ran this)", opts()),
        "run, no optimisation": ("ORT_DISABLE_ALL", opts(graph=level.ORT_DISABLE_ALL)),
        "run, basic": ("ORT_ENABLE_BASIC", opts(graph=level.ORT_ENABLE_BASIC)),
        "run, extended": ("ORT_ENABLE_EXTENDED", opts(graph=level.ORT_ENABLE_EXTENDED)),
        "run, 2 threads": ("intra-op threads 2, no spinning", opts(threads=2)),
        "run, 2 threads spinning": ("intra-op threads 2, allow_spinning 1",
                                    opts(threads=2, spin=True)),
        "run, parallel": ("ORT_PARALLEL execution", opts(mode=ort.ExecutionMode.ORT_PARALLEL)),
        "run, denormals as zero": ("session.set_denormal_as_zero 1", opts(daz=True)),
        "run, batch fixed to 1": ("free dimension 'batch' overridden to 1", opts(batch1=True)),
    }


def inference_phase(bundle, runs, rounds, int8_path, emg, features_push, authors_push, hop):
    """p50 of every variant in alternating blocks of ``runs``; the device's model after a
    sleep and interleaved; the int8 model's cost in degrees."""
    import onnxruntime as ort

    from edge.bundle import INPUT_NAME, OUTPUT_NAME
    from edge.model import Model, session_options

    device = Model(bundle)
    x = np.ascontiguousarray(np.random.default_rng(0).standard_normal(
        (1, bundle.spec.seq_len, bundle.spec.n_features)), dtype=np.float32)
    seq = x[0]
    calls = {"Model.predict_one (device: I/O binding)": (
        "edge.model.Model as the daemon runs it", lambda: device.predict_one(seq))}
    for name, (what, opts) in session_variants(bundle.model_path).items():
        s = ort.InferenceSession(str(bundle.model_path), opts, providers=["CPUExecutionProvider"])
        calls[name] = (what, (lambda s=s: s.run([OUTPUT_NAME], {INPUT_NAME: x})))
    base = ort.InferenceSession(str(bundle.model_path), session_options(1),
                                providers=["CPUExecutionProvider"])
    xv = ort.OrtValue.ortvalue_from_numpy(x)
    run_opts = ort.RunOptions()
    calls["run_with_ort_values"] = (
        "the device's options, input as an OrtValue made once",
        lambda: base._sess.run_with_ort_values({INPUT_NAME: xv._ortvalue}, [OUTPUT_NAME],
                                               run_opts))
    int8 = None
    if int8_path is not None:
        q = ort.InferenceSession(str(int8_path), session_options(1),
                                 providers=["CPUExecutionProvider"])
        calls["int8 model"] = (f"{Path(int8_path).name}, the device's options",
                               lambda: q.run([OUTPUT_NAME], {INPUT_NAME: x}))
        int8 = int8_cost(bundle, q, emg, hop)
    for _, call in calls.values():
        for _ in range(WARMUP):
            call()
    times = {k: [] for k in calls}
    load = load_average()
    for _ in range(rounds):
        for name, (_, call) in calls.items():
            for _ in range(runs):
                times[name].append(_time_call(call))
    variants = {k: {"what": calls[k][0], **summarize(v)} for k, v in times.items()}
    conditions = {"warm (blocks)": variants["Model.predict_one (device: I/O binding)"]}
    slept = []
    for _ in range(max(10, runs)):
        time.sleep(INFERENCE_SLEEP_S)
        slept.append(_time_call(lambda: device.predict_one(seq)))
    conditions[f"after a {INFERENCE_SLEEP_S * 1000:g} ms sleep"] = summarize(slept)
    if authors_push is not None:
        chunks = hops_of(emg, hop)
        inter = []
        for _ in range(max(10, runs)):
            chunk = next(chunks)
            authors_push(chunk)
            features_push(chunk)
            inter.append(_time_call(lambda: device.predict_one(seq)))
        conditions["after our features, interleaved with the authors' loop"] = \
            summarize(inter)
    return {"variants": variants, "conditions": conditions, "int8": int8,
            "load_average": [load, load_average()]}


def int8_cost(bundle, int8_session, emg, hop):
    """Degrees between the int8 and the float model on every sequence of ``emg``."""
    from edge.bundle import INPUT_NAME, OUTPUT_NAME
    from edge.features import batch_features, make_sequences
    from edge.model import Model

    ends, feats = batch_features(bundle.spec, bundle.state, emg)
    _, seqs = make_sequences(bundle.spec, ends, feats)
    seqs = seqs.astype(np.float32)
    ref = Model(bundle).predict_batched(seqs)
    got = np.concatenate([int8_session.run([OUTPUT_NAME], {INPUT_NAME: seqs[i : i + 512]})[0]
                          for i in range(0, len(seqs), 512)])
    d = np.abs(got - ref)
    return {"sequences": int(len(seqs)), "mean_abs_deg": float(d.mean()),
            "p99_abs_deg": float(np.percentile(d, 99)), "max_abs_deg": float(d.max())}


def find_int8(bundle, workdir, notes):
    """The bundle's int8 model, or one made here with the project's quantiser, or None."""
    if bundle.int8_path is not None:
        return bundle.int8_path
    try:
        from export.bundle_writer import quantize_int8
    except ImportError:
        notes.append("int8: the bundle has no int8 model and the export tools (onnx, "
                     "onnxruntime.quantization) are not installed: not measured")
        return None
    dst = Path(workdir) / "model.int8.onnx"
    try:
        quantize_int8(bundle.model_path, dst)
    except Exception as exc:  # noqa: BLE001 - the benchmark goes on without the row
        notes.append(f"int8: quantising the model failed ({exc}): not measured")
        return None
    notes.append("int8: the bundle has none; quantised here with "
                 "export.bundle_writer.quantize_int8 (what 'trr-export bundle --quantize "
                 "int8' writes)")
    return dst


# --------------------------------------------------------------------------- daemon


def write_playback(path, seconds, seed):
    """A playback file of synthetic EMG, long enough for ``seconds`` of streaming."""
    from edge.sources.recording_file import write_playback_file
    from edge.synthetic import synthetic_recording

    emg, _, _ = synthetic_recording(seed=seed, subject=2, minutes=(seconds + 15.0) / 60.0)
    write_playback_file(emg, path)
    return path


def _status_mb(pid, key):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


#: ``trr-edge run`` with a look at ``sys.modules`` (and VmRSS) at its first prediction:
#: the daemon's own command line, one spy on the model (a Python call per prediction).
DAEMON_CODE = """
import json, sys
import edge.model

seen = {}
_predict = edge.model.Model.predict_one


def spy(self, sequence):
    if not seen:
        seen["modules"] = sorted(sys.modules)
        with open("/proc/self/status") as f:
            seen["rss_mb"] = next((int(x.split()[1]) / 1024 for x in f
                                   if x.startswith("VmRSS:")), None)
    return _predict(self, sequence)


edge.model.Model.predict_one = spy
from edge.cli import main

code = main(sys.argv[1:])
print(json.dumps(seen))
sys.exit(code)
"""


def run_daemon(bundle_path, source, rate, seconds, workdir, tree=None):
    """``trr-edge run`` in a subprocess (from ``tree``, default this checkout).

    Returns
    -------
    dict
        CPU % from the first prediction on, current RSS (median VmRSS then) and peak
        (VmHWM), telemetry latencies, time to the first prediction, and what was imported
        at the first prediction.
    """
    tree = ROOT if tree is None else Path(tree)
    tele = Path(workdir) / f"telemetry_{os.getpid()}_{time.monotonic_ns()}.jsonl"
    argv = ["run", "--bundle", str(bundle_path), "--source", source, "--hand", "none",
            "--rate", f"{rate:g}", "--duration", f"{seconds:g}", "--telemetry", str(tele)]
    cmd = [sys.executable, "-c", DAEMON_CODE, *argv]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(tree), *filter(None, [os.environ.get("PYTHONPATH")])]))
    load0 = load_average()
    with tempfile.TemporaryFile() as out_f, tempfile.TemporaryFile() as err_f:
        proc = psutil.Popen(cmd, cwd=tree, env=env, stdout=out_f, stderr=err_f)
        started = proc.create_time()  # cached now: it is unknown once the process has gone
        t_first = cpu_first = cpu_last = None
        rss, hwm = [], None
        deadline = time.monotonic() + seconds + 120
        while proc.poll() is None:
            if time.monotonic() > deadline:
                proc.kill()
                raise UserError(f"the daemon ({source}, {rate:g} Hz) did not stop after "
                                f"{seconds:g} s; run it by hand: python -m edge.cli "
                                f"{' '.join(argv)}")
            time.sleep(0.1)
            try:
                times = proc.cpu_times()
                now = time.monotonic()
                if t_first is None and tele.exists() and tele.stat().st_size:
                    t_first, cpu_first = now, times.user + times.system
                if t_first is not None:
                    cpu_last = (now, times.user + times.system)
                    value = _status_mb(proc.pid, "VmRSS")
                    if value is not None:
                        rss.append(value)
                    hwm = _status_mb(proc.pid, "VmHWM") or hwm
            except psutil.NoSuchProcess:
                break
        out_f.seek(0)
        err_f.seek(0)
        out = out_f.read().decode(errors="replace").strip().splitlines()
        err = err_f.read().decode(errors="replace")
    if proc.wait() != 0:
        raise UserError(f"the daemon ({source}, {rate:g} Hz) exited with code "
                        f"{proc.returncode}: {err.strip()[-500:]}")
    rows = [json.loads(x) for x in tele.read_text().splitlines()] if tele.exists() else []
    tele.unlink(missing_ok=True)
    seen = json.loads(out[-1]) if out else {}
    if not rows or "modules" not in seen:
        raise UserError(f"the daemon ({source}, {rate:g} Hz) made no prediction in "
                        f"{seconds:g} s: {err.strip()[-500:]}")
    steady = None
    if cpu_last is not None and cpu_last[0] > t_first:
        steady = 100.0 * (cpu_last[1] - cpu_first) / (cpu_last[0] - t_first)
    mods = seen["modules"]
    return {
        "source": source.split(":")[0], "rate_hz": rate, "seconds": seconds,
        "predictions": len(rows), "cpu_percent": steady,
        "rss_mb": float(np.median(rss)) if rss else None, "peak_rss_mb": hwm,
        "total_ms": summarize([r["total_ms"] for r in rows]),
        "features_ms": summarize([r["features_ms"] for r in rows]),
        "inference_ms": summarize([r["inference_ms"] for r in rows]),
        "first_prediction_s": rows[0]["time"] - started,
        "at_first_prediction": {"modules": len(mods), "rss_mb": seen.get("rss_mb"),
                                "watched_present": [m for m in WATCHED_MODULES if m in mods]},
        "load_average": [load0, load_average()],
        "command": "python -m edge.cli " + " ".join(argv),
    }


def source_alone_cpu(make, seconds=3.0, read=True):
    """CPU % of a source read in real time, as the daemon does, with nothing else (``read``
    False: started and never read, what its own threads cost)."""
    src = make()
    src.start()
    try:
        t0, c0 = time.monotonic(), time.process_time()
        while time.monotonic() - t0 < seconds:
            if read:
                src.read()
            else:
                time.sleep(0.02)
        return 100.0 * (time.process_time() - c0) / (time.monotonic() - t0)
    finally:
        src.stop()


def paced_pipeline_cpu(bundle, model, rate, seconds, emg):
    """CPU % of the pipeline alone (features, model, guard; the daemon's default stream and
    adaptation options, no source, sink or telemetry) paced as the daemon is: sleep until
    the next step's samples are due, push them. The part of the daemon's CPU that this
    machine's cold wake-ups leave to the computation itself."""
    from edge.config import Config
    from edge.daemon import make_guard
    from edge.pipeline import Pipeline, adapt_options, step_for_rate

    cfg = Config()
    step = step_for_rate(bundle.spec, rate)
    pipe = Pipeline(bundle, model, step, make_guard(bundle, cfg),
                    saturation=cfg.stream.saturation_uv, settle=cfg.stream.settle_samples,
                    **adapt_options(cfg))
    chunks = hops_of(emg, step)
    for _ in range(bundle.spec.context // step):  # past the first window sequence
        pipe.push(next(chunks))
    made, due = 0, time.monotonic()
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        due += step / bundle.spec.fs
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        made += pipe.push(next(chunks))
    cpu = time.process_time() - c0
    return {"rate_hz": rate, "cpu_percent": 100.0 * cpu / (time.monotonic() - t0),
            "predictions": made, "ms_per_prediction": 1000.0 * cpu / max(made, 1)}


def daemon_phase(bundle, bundle_path, args, work, before_tree):
    """Every (source, rate) for our tree and, alternating, the older one."""
    playback = write_playback(Path(work) / "playback.csv", args.daemon_seconds, args.seed)
    specs = {"synthetic": "synthetic", "playback": f"playback:{playback}"}
    runs = []
    trees = [("ours", None)] + ([("before", before_tree)] if before_tree else [])
    for source in args.sources:
        for rate in args.rates:
            for label, tree in trees:
                log.info("daemon: %s, %s, %g Hz, %g s", label, source, rate,
                         args.daemon_seconds)
                r = run_daemon(bundle_path, specs[source], rate, args.daemon_seconds, work, tree)
                r["code"] = label
                r["first_prediction_overhead_s"] = \
                    r["first_prediction_s"] - bundle.spec.context / bundle.spec.fs
                runs.append(r)
    alone = {}
    if "synthetic" in args.sources:
        from edge.sources.synthetic import SyntheticSource

        alone["synthetic, ours"] = source_alone_cpu(SyntheticSource)
        if before_tree:
            old = load_before(before_tree)
            old_src = importlib.import_module(f"{old.__name__}.sources.synthetic")
            alone["synthetic, before"] = source_alone_cpu(old_src.SyntheticSource)
    if "playback" in args.sources:
        from edge.sources.mindrove import MindroveSource

        def board():
            return MindroveSource(playback_file=str(playback))

        # the SDK's playback board runs a thread of its own, which the armband's board does not
        alone["playback board, never read (the SDK's thread)"] = source_alone_cpu(board,
                                                                                  read=False)
        alone["playback, ours"] = source_alone_cpu(board)
    from edge.model import Model
    from edge.synthetic import synthetic_recording

    emg = synthetic_recording(seed=args.seed, minutes=0.5)[0]
    log.info("the pipeline alone, paced, at %s Hz", ", ".join(f"{r:g}" for r in args.rates))
    paced = [paced_pipeline_cpu(bundle, Model(bundle), rate, min(10.0, args.daemon_seconds),
                                emg) for rate in args.rates]
    return {"runs": runs, "source_alone_cpu_percent": alone, "paced_pipeline": paced,
            "context_s": bundle.spec.context / bundle.spec.fs}


# --------------------------------------------------------------------------- report


def _ms(s, key="p50"):
    return "–" if not s or s.get(key) is None else f"{s[key]:.3f}"


def _pct(v):
    return "–" if v is None else f"{v:.1f} %"


def _mb(v):
    return "–" if v is None else f"{v:.0f} MB"


def _loads(pair):
    return " → ".join(f"{p[0]:.1f}" for p in pair if p)


def markdown(res):
    m = res["machine"]
    lines = [
        "# The device path against its compute floor",
        "",
        f"`{res['command']}` on {m['cpu']} ({m['cores']} cores, {m['arch']}), "
        f"{res['created']}; commit {res['source'].get('commit') or '?'}"
        f"{' with edge/ modified' if res['source'].get('edge_modified') else ''}. Load "
        f"average (1 min) at the start {m['load_average_start'][0]:.2f}, at the end "
        f"{m['load_average_end'][0]:.2f}: the machine may be shared, and every figure below "
        "says the load it was measured at.",
        "",
    ]
    f = res.get("features")
    if f:
        la = f["load_average"]
        lines += [
            "## Features: one 50-sample hop → one window",
            "",
            f"{f['configuration']}. Time of one `push` per window, milliseconds. *Alone*: "
            f"blocks of {res['config']['hops']} hops of one path, {res['config']['rounds']} "
            "rounds; *interleaved*: a step of the authors' loop before each of our hops; "
            f"*after a sleep*: {SLEEP_S * 1000:g} ms of sleep before each hop.",
            "",
            "| path | alone p50 | alone p99 | interleaved p50 | interleaved p99 | after a sleep "
            "p50 |",
            "|---|---|---|---|---|---|",
        ]
        for name in f["alone"]:
            a, i, s = f["alone"][name], f["interleaved"].get(name), f["after_sleep"].get(name)
            lines.append(f"| {f['labels'].get(name, name)} | {_ms(a)} | {_ms(a, 'p99')} | "
                         f"{_ms(i)} | {_ms(i, 'p99')} | {_ms(s)} |")
        lines += ["", f"Load average: alone {la['alone'][0]:.1f}, interleaved "
                  f"{la['interleaved'][0]:.1f}, after a sleep {la['after_sleep'][0]:.1f}, end "
                  f"{la['end'][0]:.1f}.", ""]
        for line in f.get("speedups", []):
            lines.append(f"- {line}")
        lines.append("")
    p = res.get("profile")
    if p:
        lines += [
            "### What remains (cProfile of our step)",
            "",
            f"{p['ms_per_step_profiled']:.3f} ms per step under the profiler (its own "
            "overhead included); own time per step. numpy's compiled calls count in the "
            "Python function that makes them.",
            "",
            "| function | calls/step | own ms/step | share |",
            "|---|---|---|---|",
        ]
        for r in p["top"][:10]:
            lines.append(f"| `{r['function']}` | {r['calls_per_step']:.1f} | "
                         f"{r['own_ms_per_step']:.4f} | {100 * r['share']:.0f} % |")
        lines.append("")
    inf = res.get("inference")
    if inf:
        lines += [
            "## Inference: one (10, F) sequence",
            "",
            f"Alternating blocks of {res['config']['inference_runs']} runs per variant, "
            f"{res['config']['rounds']} rounds; load average "
            f"{_loads(inf['load_average'])}.",
            "",
            "| variant | what | p50 ms | p99 ms |",
            "|---|---|---|---|",
        ]
        for name, v in inf["variants"].items():
            lines.append(f"| {name} | {v['what']} | {_ms(v)} | {_ms(v, 'p99')} |")
        lines += ["", "The device's model under the conditions of the daemon:", "",
                  "| condition | p50 ms | p99 ms |", "|---|---|---|"]
        for name, v in inf["conditions"].items():
            lines.append(f"| {name} | {_ms(v)} | {_ms(v, 'p99')} |")
        if inf.get("int8"):
            q = inf["int8"]
            lines += ["", f"int8 against the float model on {q['sequences']} sequences of a "
                      f"synthetic recording: mean |Δ| {q['mean_abs_deg']:.3f}°, p99 "
                      f"{q['p99_abs_deg']:.3f}°, max {q['max_abs_deg']:.3f}°."]
        lines.append("")
    d = res.get("daemon")
    if d:
        lines += [
            "## The daemon",
            "",
            "`trr-edge run --hand none --telemetry FILE` (the default config: adaptation on) "
            "as a subprocess. CPU % from the first prediction on; RSS: median VmRSS then, "
            "and the peak (VmHWM); latency: telemetry `total_ms`, from the read that "
            "completes a hop to the sink write; first prediction: from the process start, and "
            f"what it takes beyond the {d['context_s']:.1f} s of signal the first sequence "
            "needs.",
            "",
            "| source | rate | code | CPU | RSS | peak RSS | latency p50 | p99 | features p50 | "
            "inference p50 | first prediction | overhead | load |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in d["runs"]:
            lines.append(
                f"| {r['source']} | {r['rate_hz']:g} Hz | {r['code']} | {_pct(r['cpu_percent'])} "
                f"| {_mb(r['rss_mb'])} | {_mb(r['peak_rss_mb'])} | {_ms(r['total_ms'])} | "
                f"{_ms(r['total_ms'], 'p99')} | {_ms(r['features_ms'])} | "
                f"{_ms(r['inference_ms'])} | {r['first_prediction_s']:.2f} s | "
                f"{r['first_prediction_overhead_s']:.2f} s | {_loads(r['load_average'])} |")
        if d.get("paced_pipeline"):
            lines += ["", "The pipeline alone, paced as the daemon is (sleep until the next "
                      "step is due, push it; features, model and guard with the default "
                      "options, no source, sink or telemetry): " + ", ".join(
                          f"{p['rate_hz']:g} Hz {p['cpu_percent']:.1f} % "
                          f"({p['ms_per_prediction']:.2f} ms of CPU per prediction)"
                          for p in d["paced_pipeline"]) + "."]
        if d.get("source_alone_cpu_percent"):
            lines += ["", "The sources alone, read in real time: " + ", ".join(
                f"{k} {v:.1f} %" for k, v in d["source_alone_cpu_percent"].items()) + "."]
        lines += ["", "Imported at the first prediction (of the heavy or workstation modules: "
                  f"{', '.join(WATCHED_MODULES)}):", "",
                  "| source | rate | code | modules | RSS then | of those, imported |",
                  "|---|---|---|---|---|---|"]
        for r in d["runs"]:
            v = r["at_first_prediction"]
            lines.append(f"| {r['source']} | {r['rate_hz']:g} Hz | {r['code']} | {v['modules']} "
                         f"| {_mb(v['rss_mb'])} | {', '.join(v['watched_present']) or 'none'} |")
        lines.append("")
    fl = res.get("floor")
    if fl:
        e = fl["estimate"]
        lines += [
            "## The compute floor",
            "",
            f"Single-core matrix product here: {fl['rates']['float64']:.1f} GFLOP/s "
            f"(float64), {fl['rates']['float32']:.1f} GFLOP/s (float32).",
            "",
            "| stage | FLOPs per prediction |",
            "|---|---|",
        ]
        for k, v in fl["features"].items():
            if k != "total":
                lines.append(f"| features: {k} | {v:,} |")
        lines.append(f"| **features** | **{fl['features']['total']:,}** |")
        for k, v in fl["model"].items():
            if k != "total" and v:
                lines.append(f"| model: {k} | {v:,} |")
        lines.append(f"| **model** | **{fl['model']['total']:,}** |")
        lines += [
            "",
            f"Floor: features {e['features_floor_ms'] * 1000:.1f} µs (float64 rate), model "
            f"{e['inference_floor_ms']:.3f} ms (float32 rate), "
            f"{e['floor_ms']:.3f} ms per prediction. Measured here (p50, alone and warm): "
            f"features {_ms({'p50': e['features_measured_ms']})} ms "
            f"(×{e['features_times_floor'] or float('nan'):.0f} the floor), inference "
            f"{_ms({'p50': e['inference_measured_ms']})} ms "
            f"(×{e['inference_times_floor'] or float('nan'):.1f})"
            + (f"; together ×{e['times_floor']:.1f}." if e.get("times_floor") else "."),
            "",
        ]
    if res["skipped"] or res["notes"]:
        lines += ["## Notes", ""]
        lines += [f"- skipped: {v}" for v in res["skipped"].values()]
        lines += [f"- {n}" for n in res["notes"]]
        lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- driver


def _choices(allowed, kind):
    import argparse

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
    import argparse

    try:
        rates = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rates like 10,50, got {text!r}") from None
    if not rates or any(not r > 0 for r in rates):
        raise argparse.ArgumentTypeError(f"rates must be positive, got {text!r}; use 10,20,50")
    return rates


def build_parser():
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
    p.add_argument("--before", metavar="TREE",
                   help="a directory with an older edge/ package to time beside ours")
    p.add_argument("--no-daemon", action="store_true", help="skip the daemon runs")
    p.add_argument("--seed", type=int, default=0, help="synthetic recording seed")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def benchmark(args):
    from edge.bundle import load_bundle
    from edge.model import Model
    from edge.pipeline import step_for_rate
    from edge.synthetic import synthetic_recording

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
                   "before": str(before_tree) if before_tree else None, "hop": hop},
        "skipped": skipped, "notes": notes,
    }
    n = (args.hops * args.rounds * 3 + args.sleep_hops + 200) * hop
    emg, _, _ = synthetic_recording(seed=args.seed, subject=1,
                                    minutes=max(n / bundle.spec.fs / 60.0, 0.3))
    model = Model(bundle)
    ours = our_features(bundle, model, hop)
    paths = {"ours": ours.push}
    labels = {"ours": "ours (this tree)"}
    if before_tree:
        old = load_before(before_tree)
        old_bundle = importlib.import_module(f"{old.__name__}.bundle").load_bundle(args.bundle)
        old_config = importlib.import_module(f"{old.__name__}.config").Config()
        old_features = importlib.import_module(f"{old.__name__}.features")
        before = old_features.StreamingFeatures(
            old_bundle.spec, old_bundle.state, step=hop, invalid="skip",
            saturation=old_config.stream.saturation_uv, settle=old_config.stream.settle_samples)
        paths["before"] = before.push
        labels["before"] = f"before ({before_tree})"
    authors = None
    if _have("pyriemann"):
        from benchmarks.authors_loop import AuthorsLoop

        auth = AuthorsLoop(bundle.spec, bundle.state)
        authors = lambda chunk: auth.push(chunk)  # noqa: E731 - its feature step, no model
        paths["authors"] = authors
        labels["authors"] = "the authors' loop (re-implemented, pyriemann)"
    else:
        skipped["authors_loop"] = ("pyriemann is not installed (pip install 'trr-edge[bench]')"
                                   ": no authors' loop, nothing is interleaved with it")
    log.info("features: %d rounds of %d hops per path", args.rounds, args.hops)
    feat = features_phase(paths, emg, hop, args.hops, args.rounds, args.sleep_hops)
    feat["labels"] = labels
    feat["configuration"] = (
        f"{bundle.spec.n_bands} bands, {bundle.spec.n_channels} channels, window "
        f"{bundle.spec.window}, hop {hop}; the daemon's stream options (saturation, settle), "
        "no adaptation")
    speed = []
    a = feat["alone"]
    if "authors" in a:
        for cond in ("alone", "interleaved"):
            s = feat[cond]
            if "authors" in s and s.get("ours"):
                speed.append(f"{cond}: the authors' loop / ours, p50: "
                             f"×{s['authors']['p50'] / s['ours']['p50']:.0f}")
    if "before" in a:
        for cond in ("alone", "interleaved", "after_sleep"):
            s = feat[cond]
            if s.get("before") and s.get("ours"):
                speed.append(f"{cond.replace('_', ' ')}: before / ours, p50: "
                             f"×{s['before']['p50'] / s['ours']['p50']:.2f}")
    feat["speedups"] = speed
    results["features"] = feat
    log.info("profile of our step")
    results["profile"], text = profile_phase(ours.push, emg, hop, max(50, args.hops))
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
                "inference_ms": results["inference"]["variants"][
                    "Model.predict_one (device: I/O binding)"]["p50"]}
    fl["estimate"] = floor_estimate(fl["features"], fl["model"], rates, measured)
    results["floor"] = fl
    results["machine"]["load_average_end"] = list(os.getloadavg())
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "report.md").write_text(markdown(results))
    log.info("wrote %s and %s", out / "results.json", out / "report.md")
    return 0


def main(argv=None):
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if not args.verbose:
        logging.getLogger("edge").setLevel(logging.WARNING)
    return run(benchmark, args, PROG)


if __name__ == "__main__":
    sys.exit(main())
