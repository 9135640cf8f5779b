"""Measure ONNX Runtime's dynamic quantisation schemes on a trained run, per platform.

The figures behind ``export.bundle_writer.INT8_SCHEME`` (the table in ``docs/bundle.md``,
"Choosing the int8 scheme"). Three commands:

- ``quantize RUN BUNDLE DIR`` (the workstation's virtualenv): writes the run's validation
  sequences and one quantised copy of the bundle's ``model.onnx`` per candidate scheme
  (:data:`CANDIDATES`) into DIR;
- ``measure DIR TAG`` (any Python with numpy and onnxruntime: the host, the emulated arm64
  root of ``aarch64.sh``, or the host's Python under ``qemu-x86_64-static -cpu Haswell`` for
  AVX2 kernels without VNNI): runs the float model and every candidate on the sequences,
  saves the angles as ``DIR/TAG-NAME.npy`` and prints mean and max |int8 - float|;
- ``table DIR TAG...``: the Markdown table of the tags measured, with max |diff| of each
  tag's int8 angles to the first tag's.
"""

import argparse
import glob
import logging
import os
import sys

import numpy as np

#: name -> keyword arguments of quantize_dynamic (weight type by name).
CANDIDATES = {
    "s8": {"weight_type": "QInt8"},
    "s8 ActivationSymmetric": {"weight_type": "QInt8",
                               "extra_options": {"ActivationSymmetric": True}},
    "s8 WeightSymmetric=False": {"weight_type": "QInt8",
                                 "extra_options": {"WeightSymmetric": False}},
    "s8 per_channel": {"weight_type": "QInt8", "per_channel": True},
    "s8 reduce_range": {"weight_type": "QInt8", "reduce_range": True},
    "s8 per_channel reduce_range": {"weight_type": "QInt8", "per_channel": True,
                                    "reduce_range": True},
    "u8": {"weight_type": "QUInt8"},
    "u8 reduce_range": {"weight_type": "QUInt8", "reduce_range": True},
}


def _file(name):
    return name.replace(" ", "_").replace("=", "-")


def quantize(run, bundle, out):
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from export.train import load_run

    os.makedirs(out, exist_ok=True)
    _, _, (x, y) = load_run(run)
    np.savez(os.path.join(out, "val.npz"), x=x, y=y)
    logging.getLogger().setLevel(logging.ERROR)  # the quantiser logs every tensor
    src = os.path.join(bundle, "model.onnx")
    for name, kw in CANDIDATES.items():
        kw = {**kw, "weight_type": QuantType[kw["weight_type"]]}
        quantize_dynamic(src, os.path.join(out, _file(name) + ".onnx"), **kw)
    with open(src, "rb") as f, open(os.path.join(out, "float.onnx"), "wb") as g:
        g.write(f.read())
    print(f"{len(CANDIDATES)} schemes and {len(x)} validation sequences in {out}")


def _predict(path, x):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    s = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    return np.concatenate([s.run(["angles"], {"features": x[i:i + 256]})[0]
                           for i in range(0, len(x), 256)]).astype(np.float64)


def measure(d, tag):
    x = np.load(os.path.join(d, "val.npz"))["x"]
    f = _predict(os.path.join(d, "float.onnx"), x)
    np.save(os.path.join(d, f"{tag}-float.npy"), f)
    for name in CANDIDATES:
        q = _predict(os.path.join(d, _file(name) + ".onnx"), x)
        np.save(os.path.join(d, f"{tag}-{_file(name)}.npy"), q)
        diff = np.abs(q - f)
        print(f"{tag} {name:30s} mean {diff.mean():.3f} max {diff.max():.3f} deg")


def table(d, tags):
    head = "| scheme | " + " | ".join(f"{t}: mean / max" for t in tags) + " | " + \
        " | ".join(f"{t} vs {tags[0]}: max" for t in tags[1:]) + " |"
    rows = [head, "|" + "---|" * (1 + 2 * len(tags) - 1)]
    for name in CANDIDATES:
        cells, ref = [], None
        for t in tags:
            q = np.load(os.path.join(d, f"{t}-{_file(name)}.npy"))
            f = np.load(os.path.join(d, f"{t}-float.npy"))
            ref = q if ref is None else ref
            diff = np.abs(q - f)
            cells.append(f"{diff.mean():.3f} / {diff.max():.3f}")
        first = np.load(os.path.join(d, f"{tags[0]}-{_file(name)}.npy"))
        across = [np.abs(np.load(os.path.join(d, f"{t}-{_file(name)}.npy")) - first).max()
                  for t in tags[1:]]
        rows.append(f"| {name} | " + " | ".join(cells) + " | " +
                    " | ".join(f"{a:.2g}" for a in across) + " |")
    print("\n".join(rows))


def main(argv=None):
    p = argparse.ArgumentParser(prog="tests/platform/int8_schemes.py",
                                description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("quantize")
    q.add_argument("run")
    q.add_argument("bundle")
    q.add_argument("dir")
    m = sub.add_parser("measure")
    m.add_argument("dir")
    m.add_argument("tag")
    t = sub.add_parser("table")
    t.add_argument("dir")
    t.add_argument("tags", nargs="+")
    a = p.parse_args(argv)
    if a.command == "quantize":
        quantize(a.run, a.bundle, a.dir)
    elif a.command == "measure":
        measure(a.dir, a.tag)
    else:
        if not all(glob.glob(os.path.join(a.dir, f"{t}-float.npy")) for t in a.tags):
            p.error(f"measure every tag first ({' '.join(a.tags)}) in {a.dir}")
        table(a.dir, a.tags)
    return 0


if __name__ == "__main__":
    sys.exit(main())
