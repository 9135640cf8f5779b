"""FLOPs per prediction, this machine's single-core FLOP rate, and the floor they make.

Owns the arithmetic of the floor: :func:`feature_flops` (one new window of TRR features,
counted stage by stage for the algorithm), :func:`model_flops` over the nodes that
:func:`model_nodes` reads from ONNX Runtime's profile of one run, :func:`flop_rate` (a
single-threaded matrix product in a subprocess) and :func:`floor_estimate` (floor times and
the measured times' distance to them).  Measures nothing of the device path itself.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from edge.errors import UserError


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
    import onnxruntime as ort  # heavy: loaded when the floor is measured, as edge.model does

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
