"""The inference phase: the device's model and ONNX Runtime variants, and the int8 cost.

Owns how a prediction is timed: :func:`session_variants` (the session options tried beside
the device's), :func:`inference_phase` (every variant in alternating blocks, the device's
model after a sleep and after our feature step interleaved with the authors' loop),
:func:`int8_cost` (degrees between the int8 and the float model on a recording) and
:func:`find_int8` (the bundle's int8 model, or one quantised here).
"""

import time
from pathlib import Path

import numpy as np

from benchmarks.floor.features import WARMUP
from benchmarks.measure import hop_chunks, load_average, summarize
from edge.bundle import INPUT_NAME, OUTPUT_NAME
from edge.features import batch_features, make_sequences
from edge.model import Model, session_options

#: The variant that is the device's own model, as the daemon runs it.
DEVICE_MODEL = "Model.predict_one (device: I/O binding)"
INFERENCE_SLEEP_S = 0.02  # before each prediction of the "after a sleep" inference (50 Hz)


def _time_call(call, clock=time.perf_counter):
    """Milliseconds of ``call()``."""
    t0 = clock()
    call()
    return 1000.0 * (clock() - t0)


def session_variants(model_path):
    """name -> (description, session options) of the ONNX Runtime variants timed."""
    import onnxruntime as ort  # heavy: loaded when the phase runs, as edge.model does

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
    import onnxruntime as ort  # heavy: loaded when the phase runs, as edge.model does

    device = Model(bundle)
    x = np.ascontiguousarray(np.random.default_rng(0).standard_normal(
        (1, bundle.spec.seq_len, bundle.spec.n_features)), dtype=np.float32)
    seq = x[0]
    calls = {DEVICE_MODEL: (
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
    conditions = {"warm (blocks)": variants[DEVICE_MODEL]}
    slept = []
    for _ in range(max(10, runs)):
        time.sleep(INFERENCE_SLEEP_S)
        slept.append(_time_call(lambda: device.predict_one(seq)))
    conditions[f"after a {INFERENCE_SLEEP_S * 1000:g} ms sleep"] = summarize(slept)
    if authors_push is not None:
        chunks = hop_chunks(emg, hop)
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
        from export.bundle_writer import quantize_int8  # optional: torch and onnx, at use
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
