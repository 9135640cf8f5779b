"""Freeze a training run into a bundle (ONNX model + pipeline spec + manifest).

The export is checked, not trusted: every GRU node must carry
``linear_before_reset=1`` (PyTorch's GRU; the other variant silently computes
something else), and ONNX Runtime must reproduce PyTorch on the run's real
validation sequences to 1e-4 degrees.  Either failure aborts the export.

The int8 model (``--int8``) is quantised as :data:`INT8_SCHEME` says, chosen so
that the integer kernels of every CPU the device may have compute the same products (no
saturating 16-bit sums on x86 without VNNI, see ``docs/bundle.md``); the manifest records
its difference from the float model on the validation sequences, with the platform it was
measured on (:func:`edge.model.int8_difference`).
"""

import json
import logging
import platform
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from edge import __version__
from edge.bundle import (
    INPUT_NAME,
    MODEL,
    MODEL_INT8,
    NETWORK,
    OUTPUT_NAME,
    PIPELINE,
    SCHEMA_VERSION,
    BundleError,
    int8_deltas,
    load_bundle,
    sha256_file,
    write_manifest,
)
from edge.errors import UserError
from edge.features import FeatureState
from edge.model import Model, int8_difference
from edge.rawemg import INPUTS as RAW_INPUTS
from export import nets
from export.kinds import COVARIANCE_KINDS, FEATURE_NAMES, MODEL_KINDS
from export.labels.stream import disk_full_message, is_disk_full
from export.train import CHECKPOINT, load_run

log = logging.getLogger(__name__)

PARITY_TOLERANCE_DEG = 1e-4
OPSET = 17


class ExportError(UserError):
    """The exported model is wrong; the bundle was not written."""


def export_onnx(module, seq_len, n_features, path):
    """Export a degrees-output module with a dynamic batch axis (TorchScript exporter)."""
    module.eval()
    dummy = torch.zeros(1, seq_len, n_features)
    with warnings.catch_warnings():
        # the exporter warns that a GRU with a dynamic batch may misbehave without
        # explicit initial states; the parity check runs a batch > 1 through ONNX Runtime
        warnings.filterwarnings("ignore", message=".*batch_size other than 1.*")
        # the TorchScript exporter is chosen on purpose (module docstring)
        warnings.simplefilter("ignore", DeprecationWarning)
        # the GRU's input-size checks are constants of the traced graph, as intended
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            module, (dummy,), str(path), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET, dynamo=False,
        )


#: Version of ``network.npz``'s layout (its ``network`` JSON entry says it).
NETWORK_FORMAT = 1


def save_network(module, arch, path):
    """Write ``network.npz``: the :class:`~export.nets.Degrees` module's state_dict as float32
    arrays (``net.*``, ``y_mean``, ``y_std``) and a JSON entry ``network`` with what rebuilds
    it (``format``, ``arch``, ``hparams``). Nothing is pickled."""
    arrays = {k: v.detach().cpu().numpy().astype(np.float32)
              for k, v in module.state_dict().items()}
    if "network" in arrays:
        raise ValueError("a weight named 'network' would clash with the JSON entry")
    info = {"format": NETWORK_FORMAT, "arch": arch, "hparams": module.net.hparams}
    with open(path, "wb") as f:
        np.savez(f, network=np.array(json.dumps(info)), **arrays)


def load_network(path):
    """Rebuild the degrees-output module of ``network.npz`` (eval mode): ``(module, info)``.

    Raises :class:`UserError` naming the file for one that cannot be read or rebuilt."""
    try:
        with np.load(path, allow_pickle=False) as z:
            info = json.loads(str(z["network"]))
            arrays = {k: z[k] for k in z.files if k != "network"}
        if info.get("format") != NETWORK_FORMAT:
            raise ValueError(f"format {info.get('format')!r}, this version reads "
                             f"{NETWORK_FORMAT}")
        net = nets.build(info["arch"], info["hparams"])
        module = nets.Degrees(net, arrays["y_mean"], arrays["y_std"])
        module.load_state_dict({k: torch.from_numpy(np.array(v, dtype=np.float32))
                                for k, v in arrays.items()})
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise UserError(f"{path} cannot be rebuilt into a network ({str(exc).splitlines()[0]}); "
                        "re-write the bundle with 'trr-export bundle --run RUN --out DIR'"
                        ) from exc
    return module.eval(), info


def check_gru_nodes(path):
    """Raise :class:`ExportError` unless every GRU node has ``linear_before_reset=1``.

    Returns
    -------
    n_gru : int
    """
    import onnx  # optional: only the writer's checks need the onnx package

    model = onnx.load(str(path))
    n = 0
    for node in model.graph.node:
        if node.op_type != "GRU":
            continue
        n += 1
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if attrs.get("linear_before_reset", 0) != 1:
            raise ExportError(
                f"GRU node {node.name!r} in {path} has linear_before_reset="
                f"{attrs.get('linear_before_reset', 0)}; PyTorch's GRU needs 1. The exporter "
                "produced a model that computes different angles; export with dynamo=False"
            )
    return n


def parity(session_model, module, x):
    """Max abs difference (degrees) between ONNX Runtime and PyTorch on ``x``."""
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    got = session_model.predict_batched(x)
    return float(np.max(np.abs(got - want)))


def package_versions():
    import onnx  # optional: only the writer's checks need the onnx package
    import onnxruntime  # light, but only the manifest's versions need it here

    return {"trr-edge": __version__, "python": platform.python_version(),
            "numpy": np.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__}


#: How ``model.int8.onnx`` is made: ONNX Runtime's dynamic quantisation of the MatMuls
#: (the dense layers: the quantiser turns each Gemm into MatMul + Add; the GRUs stay float)
#: with symmetric int8 weights of 7 bits (``reduce_range``: |w| <= 64), so that the u8 x s8
#: pair sums of x86's VPMADDUBSW (AVX2, AVX-512 without VNNI) stay within int16
#: (2 x 255 x 64 = 32640) and every platform's kernels compute the same integers.
#: docs/bundle.md gives the measurements behind the choice.  Recorded in the manifest
#: (``int8.scheme``).
INT8_SCHEME = {"weight_type": "QInt8", "reduce_range": True, "per_channel": False,
               "op_types": ["MatMul"]}


def quantize_int8(src, dst, scheme=None):
    """Write the dynamically quantised copy of the ONNX model ``src`` to ``dst``.

    Parameters
    ----------
    src, dst : path
    scheme : dict, optional
        :data:`INT8_SCHEME` unless given (``weight_type`` ``QInt8`` or ``QUInt8``,
        ``reduce_range``, ``per_channel``, ``op_types``).
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic  # heavy: int8 only

    scheme = INT8_SCHEME if scheme is None else scheme
    # the quantiser logs every tensor at INFO on the root logger
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_dynamic(str(src), str(dst), weight_type=QuantType[scheme["weight_type"]],
                         per_channel=scheme["per_channel"],
                         reduce_range=scheme["reduce_range"],
                         op_types_to_quantize=list(scheme["op_types"]),
                         extra_options={"MatMulConstBOnly": True})
    finally:
        root.setLevel(level)


def check_bundle_out(out_dir, overwrite=False):
    """Raise :class:`UserError` unless ``out_dir`` can take a bundle (before any work).

    A file, or a directory with content that is not a bundle, is always refused (replacing
    it would delete something else); an existing bundle is replaced only with ``overwrite``.
    """
    out_dir = Path(out_dir)
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"--out {out_dir}: {parent} is a file, not a directory")
            break
    if not out_dir.exists():
        return out_dir
    if not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file; a bundle is a directory: choose another "
                        "--out")
    if (out_dir / "manifest.json").is_file():
        if not overwrite:
            raise UserError(f"--out {out_dir} already holds a bundle; pass --force to replace "
                            "it or choose another --out")
    elif any(out_dir.iterdir()):
        raise UserError(f"--out {out_dir} exists and is not a bundle; choose another --out "
                        "(an empty or new directory)")
    return out_dir


def refuse_workstation_kind(run_dir):
    """Raise :class:`UserError` for a run of a raw-EMG baseline (before any other work).

    Those models take raw EMG windows (:mod:`edge.rawemg`), which the device does not compute:
    it runs covariance-feature models only.  A run.json that cannot be read is left to
    :func:`export.train.load_run`.
    """
    try:
        kind = json.loads((Path(run_dir) / "run.json").read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return
    features = MODEL_KINDS.get(kind, {}).get("features")
    if features in RAW_INPUTS:
        raise UserError(
            f"run {run_dir} is a {kind} model, a workstation baseline on "
            f"{FEATURE_NAMES[features]}; the device runs covariance-feature models only "
            f"({', '.join(COVARIANCE_KINDS)}): bundle a run of one of those (evaluate {kind} "
            "with 'trr-export evaluate')")


def read_int8_platforms(paths):
    """The ``int8.platforms`` entries measured elsewhere, from JSON files (one entry, or a
    list of them: what the emulated aarch64 check writes, ``run/aarch64-int8.json``).

    Returns
    -------
    list of dict
        Each checked as the manifest's entries are (machine, ONNX Runtime, ISA, the two
        differences); an entry may name the int8 model it was measured on
        (``model_sha256``), which the writer then compares with its own.
    """
    entries = []
    for path in paths:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"--int8-platform {path} does not exist; it is the record of the "
                            "int8 check on another platform (tests/platform/aarch64.sh writes "
                            "run/aarch64-int8.json)") from None
        except (OSError, ValueError) as exc:
            raise UserError(f"--int8-platform {path} is not a JSON record: {exc}") from exc
        for i, entry in enumerate(data if isinstance(data, list) else [data]):
            try:
                int8_deltas({"int8": {"platforms": [entry]}}, f"{path} entry {i}")
            except BundleError as exc:
                raise UserError(str(exc)) from exc
            entries.append(entry)
    return entries


def others_of(entries, here, int8_model, say):
    """The records of other platforms to add to the writer's own measurement (``here``):
    each must name no other int8 model than ``int8_model`` (``model_sha256``: the
    quantisation is deterministic, so the same run gives the same model); a record of the
    writer's own platform is left out (the writer measured it just now)."""
    out, sha = [], sha256_file(int8_model)
    for e in entries:
        if e.get("model_sha256") not in (None, sha):
            raise UserError(f"the --int8-platform record of {e['machine']} was measured on "
                            f"another int8 model (sha256 {str(e['model_sha256'])[:12]}..., this "
                            f"run's is {sha[:12]}...): measure this bundle's int8 model there")
        if e["machine"] == here["machine"] and list(e.get("isa", [])) == here["isa"]:
            say(f"int8: the record of {e['machine']} is this platform's: measured here instead")
            continue
        say("int8: |int8 - float| mean {:.3f}, max {:.3f} deg on {} ({}), recorded there".format(
            e["mean_abs_diff_deg"], e["max_abs_diff_deg"], e["machine"],
            " ".join(e.get("isa", [])) or "no ISA flags"))
        out.append(dict(e, model_sha256=sha))
    return out


def write_bundle(run_dir, out_dir, quantize=None, progress=None, overwrite=False,
                 int8_platforms=()):
    """Write a verified bundle from a training run.

    Parameters
    ----------
    run_dir : path
        Directory written by ``trr-export train``.
    out_dir : path
        Bundle directory to create; an existing bundle there is replaced only with
        ``overwrite`` (checked before the export starts, see :func:`check_bundle_out`).
    quantize : {None, "int8"}
    overwrite : bool
    int8_platforms : sequence of path
        Records of the int8 model's difference measured on other platforms
        (:func:`read_int8_platforms`), added to the manifest after the writer's own; with
        ``quantize="int8"`` only. The daemon runs int8 by default where such a record says
        it is exact (``edge.model.choose_int8``).

    Returns
    -------
    Path
    """
    say = progress or (lambda _m: None)
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not (run_dir / "run.json").is_file():
        raise UserError(f"{run_dir} is not a training run (no run.json); make one with "
                        "'trr-export train'")
    if quantize not in (None, "int8"):
        raise UserError(f"--quantize must be int8, got {quantize!r}")
    if int8_platforms and quantize != "int8":
        raise UserError("--int8-platform records the int8 model's difference on another "
                        "platform: add --int8 so the bundle has that model")
    elsewhere = read_int8_platforms(int8_platforms)
    refuse_workstation_kind(run_dir)
    check_bundle_out(out_dir, overwrite)
    run, net, (x_val, y_val) = load_run(run_dir)
    if run["fitted"] is None:
        raise UserError(f"run {run_dir} is a {run['kind']} model, which the device cannot run; "
                        "bundle a TRR run")
    status = run.get("training", {}).get("status", "finished")
    if status != "finished":
        # a checkpoint is a real model (the best epoch so far): bundled, but not silently
        log.warning("run %s is %s (best epoch %s of %s run): the bundle holds its best weights "
                    "so far; 'trr-export train --resume %s' finishes it", run_dir, status,
                    run["training"].get("best_epoch"), run["training"].get("epochs_run"),
                    run_dir)
    module = nets.Degrees(net, run["y_mean"], run["y_std"]).eval()
    seq_len, n_features = x_val.shape[1:]
    tmp = Path(tempfile.mkdtemp(prefix=".bundle-", dir=out_dir.parent if out_dir.parent.exists()
                                else None))
    try:
        export_onnx(module, seq_len, n_features, tmp / MODEL)
        n_gru = check_gru_nodes(tmp / MODEL)
        say(f"exported {MODEL}: {n_gru} GRU node(s), all linear_before_reset=1")
        save_network(module, run["arch"], tmp / NETWORK)  # what the device's learner tunes
        pipeline = {
            "schema_version": SCHEMA_VERSION,
            "model": {"kind": run["kind"], "file": MODEL, "input": INPUT_NAME,
                      "output": OUTPUT_NAME, "input_shape": ["batch", seq_len, n_features],
                      "output_units": "degrees", "opset": OPSET,
                      "n_parameters": nets.n_parameters(net)},
            "features": run["features"],
            # through FeatureState: a run made before schema 2 gets recentred false and
            # distance_stats null, as docs/bundle.md (migration) says
            "fitted": FeatureState.from_dict(run["fitted"]).to_dict(),
            "zscore": run["zscore"],
            "joints": run["joints"],
            "training": run["training"],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        (tmp / PIPELINE).write_text(json.dumps(pipeline, indent=1) + "\n")
        write_manifest(tmp, package_versions())  # provisional, to load through edge
        bundle = load_bundle(tmp)
        sample = x_val[: min(len(x_val), 1024)]
        diff = parity(Model(bundle), module, sample)
        if not diff <= PARITY_TOLERANCE_DEG:
            raise ExportError(
                f"ONNX Runtime and PyTorch disagree by {diff:.3g} degrees on the validation "
                f"sequences (tolerance {PARITY_TOLERANCE_DEG}); the bundle was not written"
            )
        say(f"parity ONNX Runtime vs PyTorch on {len(sample)} validation sequences: "
            f"max |diff| {diff:.2e} deg")
        extra = {"parity": {"max_abs_diff_deg": diff, "n_sequences": len(sample),
                            "tolerance_deg": PARITY_TOLERANCE_DEG}}
        if quantize == "int8":
            quantize_int8(tmp / MODEL, tmp / MODEL_INT8)
            write_manifest(tmp, package_versions())
            qbundle = load_bundle(tmp)
            here = int8_difference(qbundle, x_val)
            q_out = Model(qbundle, quantized=True).predict_batched(x_val)
            f_out = Model(qbundle).predict_batched(x_val)
            extra["int8"] = {
                "file": MODEL_INT8,
                "scheme": dict(INT8_SCHEME),
                "n_sequences": len(x_val),
                # the writer's platform, as platforms[0]; the keys older readers know
                "max_abs_diff_deg": here["max_abs_diff_deg"],
                "mean_abs_diff_deg": here["mean_abs_diff_deg"],
                "float_mae_deg": float(np.mean(np.abs(f_out - y_val))),
                "int8_mae_deg": float(np.mean(np.abs(q_out - y_val))),
                "platforms": [here, *others_of(elsewhere, here, tmp / MODEL_INT8, say)],
            }
            say("int8: |int8 - float| mean {mean_abs_diff_deg:.3f}, max {max_abs_diff_deg:.3f} "
                "deg on {machine} ({isa}), validation MAE {float_mae_deg:.2f} -> "
                "{int8_mae_deg:.2f} deg".format(**extra["int8"], machine=here["machine"],
                                                isa=" ".join(here["isa"]) or "no ISA flags"))
        write_manifest(tmp, package_versions(), extra)
        load_bundle(tmp)  # the final manifest verifies
        if out_dir.exists():
            shutil.rmtree(out_dir)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(out_dir)
    except OSError as exc:  # a full disk or a directory that cannot be written: one line
        then = f"run 'trr-export bundle --run {run_dir} --out {out_dir}' again"
        if is_disk_full(exc):
            # the float model and its int8 copy are about the checkpoint's size and a quarter
            need = 2 * (run_dir / CHECKPOINT).stat().st_size
            raise UserError(disk_full_message(out_dir.parent, need, then)) from exc
        raise UserError(f"cannot write the bundle to {out_dir} ({exc.strerror or exc}); make "
                        f"{out_dir.parent} writable, then {then}") from exc
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    say(f"bundle written to {out_dir}")
    return out_dir
