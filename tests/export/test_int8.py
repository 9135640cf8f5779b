"""The int8 model: how it is quantised, and the per-platform differences the manifest records.

One real bundle (the session's tiny trained run, bundled with ``--quantize int8``); the
quantised graph is read back with ``onnx``, the models run in ONNX Runtime.
"""

import json
import platform
import shutil
import signal

import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import numpy_helper
from testkit import user_error

from edge.bundle import BundleError, Int8Delta, int8_deltas, load_bundle
from edge.cli import main as edge_main
from edge.errors import UserError
from edge.model import (
    INT8_EXACT_DEG,
    INT8_ISA,
    choose_int8,
    cpu_isa,
    int8_difference,
    runtime_platform,
)
from export.bundle_writer import INT8_SCHEME, quantize_int8, write_bundle

# VPMADDUBSW (x86 AVX2, AVX-512 without VNNI) adds two u8 x s8 products into int16
INT16_MAX = 32767
U8_MAX = 255


@pytest.fixture(scope="module")
def int8_bundle(tiny_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "bundle"
    lines = []
    write_bundle(tiny_bundle / "run", out, quantize="int8", progress=lines.append)
    return out, lines


@pytest.fixture
def bundle_copy(int8_bundle, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(int8_bundle[0], dst)
    return dst


def integer_weights(path):
    """The constant B inputs (weights) and their zero points of every MatMulInteger."""
    model = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    found = []
    for node in model.graph.node:
        if node.op_type == "MatMulInteger":
            w = inits[node.input[1]]
            zp = inits[node.input[3]] if len(node.input) > 3 and node.input[3] else None
            found.append((node.name, w, zp))
    return model, found


def test_int8_weights_are_7_bit_so_avx2_pair_sums_cannot_saturate(int8_bundle):
    bundle_dir, _ = int8_bundle
    model, weights = integer_weights(bundle_dir / "model.int8.onnx")
    float_model = onnx.load(str(bundle_dir / "model.onnx"))
    # every dense layer quantised (the quantiser turns a Gemm into MatMul + Add), the GRUs
    # left in float
    n_dense = sum(n.op_type in ("MatMul", "Gemm") for n in float_model.graph.node)
    assert len(weights) == n_dense == 3
    assert sum(n.op_type == "GRU" for n in model.graph.node) == 2
    for name, w, zp in weights:
        assert w.dtype == np.int8, name
        assert zp is None or not np.any(zp), name  # symmetric
        assert np.abs(w.astype(int)).max() <= 64, name
        # the 7-bit range is used, not a degenerate scale
        assert np.abs(w.astype(int)).max() >= 60, name
        # the worst pair sum of a u8 activation row with this weight column fits int16
        assert 2 * U8_MAX * np.abs(w.astype(int)).max() <= INT16_MAX, name


def test_the_check_distinguishes_full_range_weights(int8_bundle, tmp_path):
    # the former scheme (8-bit weights) fails the property the test above checks
    full = tmp_path / "full.onnx"
    quantize_int8(int8_bundle[0] / "model.onnx", full, {**INT8_SCHEME, "reduce_range": False})
    _, weights = integer_weights(full)
    assert max(np.abs(w.astype(int)).max() for _, w, _ in weights) > 64


def test_manifest_records_the_writers_platform_and_scheme(int8_bundle, tiny_bundle):
    bundle_dir, lines = int8_bundle
    m = json.loads((bundle_dir / "manifest.json").read_text())
    q = m["int8"]
    assert q["scheme"] == INT8_SCHEME
    (here,) = q["platforms"]
    assert here["machine"] == platform.machine()
    assert here["onnxruntime"] == onnxruntime.__version__
    assert here["isa"] == cpu_isa()
    assert here["n_sequences"] == q["n_sequences"] > 0
    # the keys older readers know are the writer's platform's figures
    assert here["mean_abs_diff_deg"] == q["mean_abs_diff_deg"]
    assert here["max_abs_diff_deg"] == q["max_abs_diff_deg"]
    assert 0 < q["mean_abs_diff_deg"] <= q["max_abs_diff_deg"] < 5.0
    # measured on the run's validation sequences, on this machine: recomputed the same
    bundle = load_bundle(bundle_dir)
    x = np.load(tiny_bundle / "run" / "validation.npz")["x"]
    again = int8_difference(bundle, x)
    assert again["mean_abs_diff_deg"] == pytest.approx(here["mean_abs_diff_deg"], rel=1e-9)
    assert again["max_abs_diff_deg"] == pytest.approx(here["max_abs_diff_deg"], rel=1e-9)
    (line,) = [s for s in lines if s.startswith("int8: ")]
    assert f"on {platform.machine()}" in line and "validation MAE" in line


def test_the_loader_reads_the_per_platform_deltas(bundle_copy):
    m = json.loads((bundle_copy / "manifest.json").read_text())
    arm = {"machine": "aarch64", "onnxruntime": "1.23.2", "isa": ["asimd", "asimddp"],
           "n_sequences": 289, "mean_abs_diff_deg": 0.0141, "max_abs_diff_deg": 0.0902}
    m["int8"]["platforms"].append(arm)
    (bundle_copy / "manifest.json").write_text(json.dumps(m))  # the manifest is not hashed
    bundle = load_bundle(bundle_copy)
    here, there = bundle.int8_deltas
    assert here.machine == platform.machine() and here.isa == tuple(cpu_isa())
    assert there == Int8Delta("aarch64", "1.23.2", ("asimd", "asimddp"), 289, 0.0141, 0.0902)
    assert bundle.int8_delta("aarch64") is there
    assert bundle.int8_delta("riscv64") is None
    assert "max 0.090 deg on aarch64 (asimd asimddp)" in bundle.summary()


def test_a_bundle_with_the_old_single_delta_still_loads_and_checks(bundle_copy, capsys):
    m = json.loads((bundle_copy / "manifest.json").read_text())
    old = m["int8"]
    m["int8"] = {k: old[k] for k in ("file", "n_sequences", "max_abs_diff_deg",
                                     "mean_abs_diff_deg", "float_mae_deg", "int8_mae_deg")}
    (bundle_copy / "manifest.json").write_text(json.dumps(m, indent=2))
    bundle = load_bundle(bundle_copy)
    (delta,) = bundle.int8_deltas
    assert delta.machine is None and delta.onnxruntime is None and delta.isa == ()
    assert delta.max_abs_diff_deg == old["max_abs_diff_deg"]
    assert delta.n_sequences == old["n_sequences"]
    assert edge_main(["check", "--bundle", str(bundle_copy)]) in (0, None)
    out = capsys.readouterr().out
    assert "+ int8 (|int8 - float| mean" in out and "on the workstation" in out
    # and a bundle without int8 has none
    assert int8_deltas({"files": {}}) == ()


@pytest.mark.parametrize(("edit", "key"), [
    (lambda q: q["platforms"][0].update(max_abs_diff_deg="0.1"), "platforms[0].max_abs_diff_deg"),
    (lambda q: q["platforms"][0].update(mean_abs_diff_deg=float("nan")),
     "platforms[0].mean_abs_diff_deg"),
    (lambda q: q["platforms"][0].pop("machine"), "platforms[0].machine"),
    (lambda q: q["platforms"][0].update(isa="avx2"), "platforms[0].isa"),
    (lambda q: q.update(platforms={}), "int8.platforms"),
])
def test_malformed_int8_metadata_is_a_one_line_error(bundle_copy, capsys, edit, key):
    m = json.loads((bundle_copy / "manifest.json").read_text())
    edit(m["int8"])
    # NaN is written as JSON's NaN literal, which json reads back as a float
    (bundle_copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_bundle(bundle_copy)
    user_error(edge_main, capsys, ["check", "--bundle", str(bundle_copy)], key,
               "--out DIR --int8")


def test_cpu_isa_reads_x86_flags_and_arm_features(tmp_path):
    x86 = tmp_path / "x86"
    x86.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw "
                   "avx512_vnni\nbugs\t\t: spectre_v1\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_isa(x86) == ["avx2", "avx512f", "avx512bw", "avx512_vnni"]
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp i8mm\n")
    assert cpu_isa(arm) == ["asimd", "asimddp", "i8mm"]
    assert cpu_isa(tmp_path / "missing") == []
    got = runtime_platform(arm)
    assert got == {"machine": platform.machine(), "onnxruntime": onnxruntime.__version__,
                   "isa": ["asimd", "asimddp", "i8mm"]}
    assert set(cpu_isa()) <= set(INT8_ISA)


# --------------------------------------------------------------------------- the default model

ARM = {"machine": "aarch64", "onnxruntime": "1.23.2", "isa": ["asimd", "asimddp"],
       "n_sequences": 289, "mean_abs_diff_deg": 0.0081, "max_abs_diff_deg": 0.061}


def with_platforms(bundle_dir, here_max, *others):
    """The bundle's manifest with this platform's max difference set to ``here_max`` and
    ``others`` added (the manifest itself is not hashed)."""
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["int8"]["platforms"][0]["max_abs_diff_deg"] = here_max
    m["int8"]["platforms"] += list(others)
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    return load_bundle(bundle_dir)


def test_int8_is_the_default_only_where_the_bundle_records_it_exact(bundle_copy, capsys):
    bundle = with_platforms(bundle_copy, 0.5, ARM)
    arm_here = {"machine": "aarch64", "isa": ["asimd", "asimddp"]}
    use, why = choose_int8(bundle, None, arm_here)
    assert use and why.startswith("int8 (auto: ") and "max 0.061 deg on aarch64" in why
    assert INT8_EXACT_DEG == pytest.approx(0.0879, abs=1e-4)  # one step of a 4096-step servo
    # the same machine with other integer kernels: the record does not apply
    use, why = choose_int8(bundle, None, {"machine": "aarch64", "isa": ["asimd"]})
    assert not use and "other integer kernels" in why
    # this platform: recorded beyond one servo step
    use, why = choose_int8(bundle, None)
    assert not use and "beyond one servo step" in why
    # no record at all
    use, why = choose_int8(bundle, None, {"machine": "riscv64", "isa": []})
    assert not use and "records no int8 difference on riscv64" in why
    # asked for, either way: no question
    assert choose_int8(bundle, True)[0] and not choose_int8(bundle, False, arm_here)[0]
    # check says what run takes here and on every other platform recorded
    assert edge_main(["check", "--bundle", str(bundle_copy)]) in (0, None)
    out = capsys.readouterr().out
    assert f"model here ({platform.machine()}): float (auto: " in out
    assert "model on aarch64: int8 (auto: " in out


@pytest.fixture
def own_signals():
    """The daemon run in-process installs its signal handlers: put the test's back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


def test_run_takes_the_int8_model_where_it_is_exact_and_says_so(bundle_copy, caplog,
                                                                 own_signals):
    with_platforms(bundle_copy, 0.01)  # within one servo step here
    caplog.set_level("INFO")
    args = ["run", "--bundle", str(bundle_copy), "--duration", "0.3", "--summary-every", "0.1"]
    assert edge_main(args) in (0, None)
    assert "model: int8 (auto: " in caplog.text and "| model int8" in caplog.text
    caplog.clear()
    assert edge_main([*args, "--float"]) in (0, None)
    assert "model: float (asked for)" in caplog.text and "| model float" in caplog.text
    # and the float model where the record says it is not exact
    with_platforms(bundle_copy, 0.5)
    caplog.clear()
    assert edge_main(args) in (0, None)
    assert "model: float (auto: " in caplog.text and "| model float" in caplog.text


def test_the_writer_adds_records_of_other_platforms(int8_bundle, tiny_bundle, tmp_path,
                                                    capsys):
    sha = json.loads((int8_bundle[0] / "manifest.json").read_text())["files"][
        "model.int8.onnx"]["sha256"]
    rec = tmp_path / "aarch64-int8.json"
    rec.write_text(json.dumps({**ARM, "model_sha256": sha}))
    out, lines = tmp_path / "b", []
    write_bundle(tiny_bundle / "run", out, quantize="int8", progress=lines.append,
                 int8_platforms=[rec])
    here, there = load_bundle(out).int8_deltas
    assert here.machine == platform.machine()
    assert there == Int8Delta("aarch64", "1.23.2", ("asimd", "asimddp"), 289, 0.0081, 0.061)
    assert any("on aarch64 (asimd asimddp), recorded there" in s for s in lines)
    assert choose_int8(load_bundle(out), None, {"machine": "aarch64",
                                                "isa": ["asimd", "asimddp"]})[0]
    # a record of another int8 model is refused; so are a malformed one and one without int8
    rec.write_text(json.dumps({**ARM, "model_sha256": "0" * 64}))
    with pytest.raises(UserError, match="another int8 model"):
        write_bundle(tiny_bundle / "run", tmp_path / "c", quantize="int8",
                     int8_platforms=[rec])
    rec.write_text(json.dumps({**ARM, "isa": "asimd"}))
    with pytest.raises(UserError, match="isa must be a list"):
        write_bundle(tiny_bundle / "run", tmp_path / "c", quantize="int8",
                     int8_platforms=[rec])
    with pytest.raises(UserError, match="add --int8"):
        write_bundle(tiny_bundle / "run", tmp_path / "c", int8_platforms=[rec])


def test_measure_int8_writes_the_record_the_writer_adds(int8_bundle, tiny_bundle, tmp_path,
                                                      capsys):
    rec = tmp_path / "here.json"
    args = ["measure-int8", "--bundle", str(int8_bundle[0]), "--input",
            str(tiny_bundle / "data" / "Subject_01.fif"), "--out", str(rec)]
    assert edge_main(args) in (0, None)
    assert "record written to" in capsys.readouterr().out
    got = json.loads(rec.read_text())
    assert got["machine"] == platform.machine() and got["isa"] == cpu_isa()
    assert got["n_sequences"] > 0 and 0 <= got["mean_abs_diff_deg"] <= got["max_abs_diff_deg"]
    manifest = json.loads((int8_bundle[0] / "manifest.json").read_text())
    assert got["model_sha256"] == manifest["files"]["model.int8.onnx"]["sha256"]
    # the record names the model: the writer takes it for the same run (here it is this
    # platform's own record, which the writer measures itself and leaves out)
    lines = []
    write_bundle(tiny_bundle / "run", tmp_path / "b", quantize="int8", progress=lines.append,
                 int8_platforms=[rec])
    assert any("this platform's: measured here instead" in s for s in lines)
    assert len(load_bundle(tmp_path / "b").int8_deltas) == 1
    # user errors: an existing --out, a bundle without int8
    user_error(edge_main, capsys, args, "exists; pass --force")
    user_error(edge_main, capsys, ["measure-int8", "--bundle", str(tiny_bundle / "bundle"),
                                   "--input", str(tiny_bundle / "data" / "Subject_01.fif"),
                                   "--out", str(tmp_path / "x.json")], "no quantised model")
