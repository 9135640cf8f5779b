"""Bundles are checked for meaning, not only for bytes (edge.bundle.load_bundle).

Every mutation below keeps the manifest consistent (the changed file is re-hashed), so only
the meaning or file checks can catch it; each asserts a BundleError naming the field.
"""

import json
import math
import os
import shutil

import numpy as np
import onnx
import pytest
from testkit import edit_pipeline, rehash

from edge import bundle as eb
from edge.bundle import BundleError, load_bundle, sha256_file
from edge.cli import main as edge_main
from edge.model import Model


@pytest.fixture
def bundle_dir(tiny_bundle, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle / "bundle", dst)
    return dst


def _set(path, value):
    """A mutation setting ``p[path...] = value``."""
    def fn(p):
        d = p
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return fn


def _delete(path):
    def fn(p):
        d = p
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]
    return fn


def _apply(*fns):
    def fn(p):
        for f in fns:
            f(p)
    return fn


def _neg_identity(p):
    p["fitted"]["reference"][0] = (-np.eye(8)).tolist()


def _asymmetric(p):
    p["fitted"]["reference"][1][0][1] += 1.0


def _identity_invsqrt(p):
    p["fitted"]["reference_invsqrt"][2] = np.eye(8).tolist()


def _unstable_sos(p):
    p["features"]["preprocess_sos"][0][3:] = [1.0, -2.5, 1.5]  # poles at 1 and 1.5


def _short_sos_row(p):
    p["features"]["band_sos"][1][0] = p["features"]["band_sos"][1][0][:5]


def _drop_band_sos(p):
    p["features"]["band_sos"].pop()


def _drop_band(p):
    p["features"]["bands"].pop()
    p["features"]["band_sos"].pop()


def _short_mean(p):
    p["fitted"]["mean"][0].pop()


def _drop_one_limit(p):
    p["joints"]["lower"].pop()


def _drop_one_joint(p):
    for k in ("names", "lower", "upper"):
        p["joints"][k].pop()


def _crossed_limits(p):
    p["joints"]["lower"][4] = p["joints"]["upper"][4] + 1.0


def _seq_len_9_everywhere(p):
    p["features"]["seq_len"] = 9
    p["model"]["input_shape"][1] = 9


def _long_context(p):
    p["features"].update(window=5000, hop=5000, seq_len=10)


def _duplicate_name(p):
    p["joints"]["names"][1] = p["joints"]["names"][0]


BAD = [
    ("ref-not-spd", _neg_identity, r"fitted\.reference\[0\] is not positive definite"),
    ("ref-asymmetric", _asymmetric, r"fitted\.reference\[1\] is not symmetric"),
    ("invsqrt-inconsistent", _identity_invsqrt,
     r"fitted\.reference_invsqrt\[2\] is not the inverse square root"),
    ("ref-nan", _set(("fitted", "reference", 0, 0, 0), math.nan),
     r"fitted\.reference\[0, 0, 0\] = nan must be finite"),
    ("mean-inf", _set(("fitted", "mean", 1, 2), math.inf), r"fitted\.mean\[1, 2\] = inf"),
    ("std-zero", _set(("fitted", "std", 0, 3), 0.0), r"fitted\.std\[0\]\[3\] = 0 must be positive"),
    ("std-negative", _set(("fitted", "std", 2, 0), -1.0), r"fitted\.std\[2\]\[0\] = -1"),
    ("std-string", _set(("fitted", "std", 0, 0), "1.0"),
     r"fitted\.std\[0\]\[0\] must be a number, got the string '1\.0'"),
    ("std-bool", _set(("fitted", "std", 0, 0), True), r"fitted\.std\[0\]\[0\].*a boolean"),
    ("lower-null", _set(("joints", "lower", 0), None), r"joints\.lower\[0\] must be a number, "
     "got null"),
    ("lower-inf", _set(("joints", "lower", 3), -math.inf), r"joints\.lower\[3\] = -inf"),
    ("limits-crossed", _crossed_limits, r"joints\.lower\[4\] = .* exceeds joints\.upper\[4\]"),
    ("limits-length", _drop_one_limit, r"joints\.lower has 14 entries, expected 15"),
    ("joints-vs-model", _drop_one_joint,
     r"model \(model\.onnx\) output 'angles' has shape \['batch', 15\], joints\.names lists 14"),
    ("joint-duplicate", _duplicate_name, r"joints\.names lists a joint twice"),
    ("units", _set(("joints", "units"), "radians"), r"joints\.units = 'radians'"),
    ("window-float", _set(("features", "window"), 1e9),
     r"features\.window must be an integer, got the number 1000000000\.0"),
    ("window-huge", _set(("features", "window"), 10**9),
     r"features\.window = 1000000000 is out of range: it must lie in 2\.\.5000"),
    ("hop-huge", _set(("features", "hop"), 10**9), r"features\.hop = 1000000000 is out of range"),
    ("hop-over-window", _set(("features", "hop"), 151), r"features\.hop = 151 .* 1\.\.150"),
    ("seq-len-huge", _set(("features", "seq_len"), 10**6), r"features\.seq_len = 1000000"),
    ("seq-len-zero", _set(("features", "seq_len"), 0), r"features\.seq_len = 0"),
    ("context", _long_context, r"features\.seq_len and features\.hop make a context of 50000"),
    ("seq-len-vs-input-shape", _set(("features", "seq_len"), 9), r"model\.input_shape = "
     r"\['batch', 10, 108\] disagrees with the features: expected \['batch', 9, 108\]"),
    ("seq-len-vs-onnx", _seq_len_9_everywhere,
     r"model \(model\.onnx\) input 'features' has shape \['batch', 10, 108\]"),
    ("fs-string", _set(("features", "fs"), "500"),
     r"features\.fs must be a number, got the string '500'"),
    ("fs-nan", _set(("features", "fs"), math.nan), r"features\.fs = nan must be finite"),
    ("fs-negative", _set(("features", "fs"), -500.0), r"features\.fs = -500 is out of range"),
    ("channels-zero", _set(("features", "n_channels"), 0), r"features\.n_channels = 0"),
    ("channels-huge", _set(("features", "n_channels"), 10000),
     r"features\.n_channels = 10000 is out of range: it must lie in 1\.\.256"),
    ("channels-float", _set(("features", "n_channels"), 8.0),
     r"features\.n_channels must be an integer"),
    ("sos-unstable", _unstable_sos, r"features\.preprocess_sos\[0\] has a pole at radius "
     r"1\.5.*unstable"),
    ("sos-nan", _set(("features", "band_sos", 0, 1, 2), math.nan),
     r"features\.band_sos\[0\]\[1, 2\] = nan"),
    ("sos-shape", _short_sos_row, r"features\.band_sos\[1\]\[0\] has 5 entries, expected 6"),
    ("sos-a0-zero", _set(("features", "band_sos", 2, 0, 3), 0.0),
     r"features\.band_sos\[2\]\[0\] has a0 = 0"),
    ("sos-huge-gain", _set(("features", "preprocess_sos", 1, 0), 1e300),
     r"features\.preprocess_sos\[1\] has numerator coefficients"),
    ("band-sos-count", _drop_band_sos, r"features\.band_sos must be a list of one SOS cascade "
     r"per band \(3 in features\.bands\)"),
    ("bands-vs-state", _drop_band, r"fitted\.mean has 3 entries, expected 2"),
    ("band-above-nyquist", _set(("features", "bands", 2), [80.0, 300.0]),
     r"features\.bands\[2\] = \[80, 300\] Hz must satisfy"),
    ("mean-shape", _short_mean, r"fitted\.mean\[0\] has 7 entries, expected 8"),
    ("hop-missing", _delete(("features", "hop")), r"features\.hop is missing"),
    ("fitted-missing", _delete(("fitted",)), r"pipeline\.json: fitted is missing"),
    ("names-missing", _delete(("joints", "names")), r"joints\.names is missing"),
    ("features-string", _set(("features",), "x"),
     r"features must be a JSON object, got the string 'x'"),
    ("reference-scalar", _set(("fitted", "reference"), 1.0),
     r"fitted\.reference must be a list \(3-dimensional\), got the number 1\.0"),
    ("val-loss-string", _set(("training", "best_val_loss"), "low"),
     r"training\.best_val_loss must be a number"),
    ("subjects-number", _set(("training", "subjects"), 3), r"training\.subjects must be a list"),
    ("schema-bool", _set(("schema_version",), True), r"schema version True"),
    ("zscore", _set(("zscore",), "global"), r"zscore = 'global' must be one of"),
]


@pytest.mark.parametrize("mutate,msg", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_pipeline_refused_naming_the_field(bundle_dir, mutate, msg):
    edit_pipeline(bundle_dir, mutate)
    with pytest.raises(BundleError, match=msg) as info:
        load_bundle(bundle_dir)
    assert "pipeline.json" in str(info.value) or "schema version" in str(info.value)


def test_good_bundle_loads_with_its_meaning(tiny_bundle):
    b = load_bundle(tiny_bundle / "bundle")
    assert b.spec.n_features == 108 and b.n_joints == 15 and b.spec.seq_len == 10
    assert np.all(b.state.std > 0) and b.state.reference.shape == (3, 8, 8)
    assert "15 joints" in b.summary()


def test_document_not_an_object(bundle_dir):
    (bundle_dir / "pipeline.json").write_text("[1, 2]")
    rehash(bundle_dir, "pipeline.json")
    with pytest.raises(BundleError, match="the document must be a JSON object, got a list"):
        load_bundle(bundle_dir)


@pytest.mark.parametrize("name", ["window-huge", "hop-huge", "ref-not-spd", "std-string",
                                  "joints-vs-model"])
def test_check_command_refuses_in_one_line(bundle_dir, capsys, name):
    mutate, msg = next(b[1:] for b in BAD if b[0] == name)
    edit_pipeline(bundle_dir, mutate)
    assert edge_main(["check", "--bundle", str(bundle_dir)]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert err.startswith("trr-edge: error: ") and "\n" not in err
    assert "Traceback" not in cap.err and cap.out == ""
    assert __import__("re").search(msg, err)


# --------------------------------------------------------------------------- files


def test_symlinked_pipeline_pointing_outside_refused(bundle_dir, tmp_path):
    outside = tmp_path / "elsewhere.json"
    shutil.move(bundle_dir / "pipeline.json", outside)
    (bundle_dir / "pipeline.json").symlink_to(outside)  # same bytes: the hash would pass
    with pytest.raises(BundleError, match=r"pipeline\.json in bundle .* is a symbolic link"):
        load_bundle(bundle_dir)


def test_symlinked_manifest_refused(bundle_dir, tmp_path):
    outside = tmp_path / "m.json"
    shutil.move(bundle_dir / "manifest.json", outside)
    (bundle_dir / "manifest.json").symlink_to(outside)
    with pytest.raises(BundleError, match=r"manifest\.json in bundle .* is a symbolic link"):
        load_bundle(bundle_dir)


def test_symlinked_model_refused(bundle_dir, tmp_path):
    outside = tmp_path / "m.onnx"
    shutil.move(bundle_dir / "model.onnx", outside)
    (bundle_dir / "model.onnx").symlink_to(outside)
    with pytest.raises(BundleError, match=r"model\.onnx in bundle .* is a symbolic link"):
        load_bundle(bundle_dir)


def test_symlinked_directory_component_refused(bundle_dir, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("x")
    (bundle_dir / "sub").symlink_to(tmp_path / "out")
    rehash(bundle_dir, "sub/notes.txt")
    with pytest.raises(BundleError, match=r"sub in bundle .* is a symbolic link"):
        load_bundle(bundle_dir)


def test_bundle_directory_itself_may_be_a_link(bundle_dir, tmp_path):
    (tmp_path / "current").symlink_to(bundle_dir)
    b = load_bundle(tmp_path / "current")
    assert b.model_path == bundle_dir.resolve() / "model.onnx"


@pytest.mark.parametrize("name", ["../outside.txt", "ABSOLUTE"])
def test_manifest_name_outside_the_bundle_refused(bundle_dir, tmp_path, name):
    target = tmp_path / "outside.txt"
    target.write_text("secret")
    name = str(target) if name == "ABSOLUTE" else name
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["files"][name] = {"sha256": sha256_file(target), "bytes": target.stat().st_size}
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"names a file outside the bundle: '.*outside\.txt'"):
        load_bundle(bundle_dir)


def test_directory_listed_as_file_refused(bundle_dir):
    (bundle_dir / "d").mkdir()
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["files"]["d"] = {"sha256": "0" * 64, "bytes": 4096}
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"d in bundle .* is not a regular file"):
        load_bundle(bundle_dir)


@pytest.mark.parametrize("entry,msg", [
    ({"sha256": 5, "bytes": 10}, r"files\.pipeline\.json\.sha256 must be 64 lowercase hex"),
    ({"sha256": "A" * 64, "bytes": 10}, r"files\.pipeline\.json\.sha256 must be 64 lowercase"),
    ({"sha256": "0" * 64, "bytes": "10"}, r"files\.pipeline\.json\.bytes must be a non-negative"),
    ({"sha256": "0" * 64, "bytes": -1}, r"files\.pipeline\.json\.bytes must be a non-negative"),
    ("abc", r"the entry of 'pipeline\.json' must be an object"),
])
def test_manifest_entry_types_refused(bundle_dir, entry, msg):
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["files"]["pipeline.json"] = entry
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=msg):
        load_bundle(bundle_dir)


# --------------------------------------------------------------------------- JSON files


def test_non_utf8_pipeline_refused(bundle_dir):
    f = bundle_dir / "pipeline.json"
    f.write_bytes(f.read_bytes().replace(b'"trr"', b'"tr\xff"', 1))
    rehash(bundle_dir, "pipeline.json")
    with pytest.raises(BundleError, match=r"pipeline\.json is not UTF-8 text \(bad byte at "):
        load_bundle(bundle_dir)


@pytest.mark.parametrize("name", ["pipeline.json", "manifest.json"])
def test_deeply_nested_json_refused(bundle_dir, name):
    deep = "[" * 200_000 + "]" * 200_000  # well-formed, under the size limits
    (bundle_dir / name).write_text('{"schema_version": 1, "files": ' + deep + "}")
    if name == "pipeline.json":
        rehash(bundle_dir, name)
    with pytest.raises(BundleError, match=rf"{name} nests too deeply to be a bundle file"):
        load_bundle(bundle_dir)


@pytest.mark.parametrize("name,limit", [("pipeline.json", "MAX_PIPELINE_BYTES"),
                                        ("manifest.json", "MAX_MANIFEST_BYTES")])
def test_oversized_json_refused_before_reading(bundle_dir, name, limit):
    f = bundle_dir / name
    with open(f, "r+b") as fh:  # sparse: instant, and never read by the loader
        fh.truncate(getattr(eb, limit) + 1)
    if name == "pipeline.json":
        rehash(bundle_dir, name)
    with pytest.raises(BundleError, match=rf"{name} in bundle .* has {getattr(eb, limit) + 1} "
                       rf"bytes, more than the {getattr(eb, limit)}"):
        load_bundle(bundle_dir)


def test_huge_integer_literal_refused(bundle_dir):
    f = bundle_dir / "pipeline.json"
    f.write_text(f.read_text().replace('"hop": 50', '"hop": ' + "9" * 5000, 1))
    rehash(bundle_dir, "pipeline.json")
    with pytest.raises(BundleError, match=r"pipeline\.json holds a value that cannot be read"):
        load_bundle(bundle_dir)


# --------------------------------------------------------------------------- ONNX external data


def _externalise(bundle_dir, location="weights.bin"):
    m = onnx.load(str(bundle_dir / "model.onnx"))
    onnx.save_model(m, str(bundle_dir / "model.onnx"), save_as_external_data=True,
                    all_tensors_to_one_file=True, location=location, size_threshold=1024)
    rehash(bundle_dir, "model.onnx")


def test_external_data_detected_without_onnx(bundle_dir, monkeypatch):
    _externalise(bundle_dir)
    info = eb.inspect_onnx((bundle_dir / "model.onnx").read_bytes())
    assert info.external and all(e["location"] == "weights.bin" for _, e in info.external)
    monkeypatch.setitem(__import__("sys").modules, "onnx", None)  # the device has no onnx
    with pytest.raises(BundleError, match=r"model\.onnx in bundle .* keeps its data in "
                       r"'weights\.bin', which the manifest does not list"):
        load_bundle(bundle_dir)


def test_external_data_listed_in_manifest_accepted_and_runs(bundle_dir):
    want = Model(load_bundle(bundle_dir)).predict(np.ones((1, 10, 108), np.float32))
    _externalise(bundle_dir)
    rehash(bundle_dir, "weights.bin")
    b = load_bundle(bundle_dir)
    np.testing.assert_allclose(Model(b).predict(np.ones((1, 10, 108), np.float32)), want,
                               rtol=0, atol=1e-5)
    (bundle_dir / "weights.bin").write_bytes(b"\0" * 16)  # listed, hence verified
    with pytest.raises(BundleError, match=r"weights\.bin in bundle .* has 16 bytes"):
        load_bundle(bundle_dir)


def _set_external(bundle_dir, location=None, length=None, drop_location=False):
    m = onnx.load(str(bundle_dir / "model.onnx"), load_external_data=False)
    t = next(t for t in m.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL)
    for e in list(t.external_data):
        if e.key == "location" and location is not None:
            e.value = location
        if e.key == "length" and length is not None:
            e.value = str(length)
    if drop_location:
        keep = [e for e in t.external_data if e.key != "location"]
        del t.external_data[:]
        t.external_data.extend(keep)
    onnx.save_model(m, str(bundle_dir / "model.onnx"))
    rehash(bundle_dir, "model.onnx")


@pytest.mark.parametrize("case,msg", [
    ("parent", r"keeps its data in '\.\./weights\.bin', outside the bundle"),
    ("absolute", r"keeps its data in '/.*weights\.bin', outside the bundle"),
    ("length", r"reads bytes 0\.\.999999999 of 'weights\.bin'"),
    ("no-location", r"is marked as stored externally but names no file"),
])
def test_external_data_outside_or_unverifiable_refused(bundle_dir, tmp_path, case, msg):
    _externalise(bundle_dir)
    rehash(bundle_dir, "weights.bin")
    shutil.copy(bundle_dir / "weights.bin", tmp_path / "weights.bin")
    if case == "parent":
        _set_external(bundle_dir, location="../weights.bin")
    elif case == "absolute":
        _set_external(bundle_dir, location=str(tmp_path / "weights.bin"))
    elif case == "length":
        _set_external(bundle_dir, length=999_999_999)
    else:
        _set_external(bundle_dir, drop_location=True)
    with pytest.raises(BundleError, match=msg):
        load_bundle(bundle_dir)


def test_model_that_is_not_protobuf_refused(bundle_dir):
    (bundle_dir / "model.onnx").write_bytes(b"\x0f" * 64)
    rehash(bundle_dir, "model.onnx")
    with pytest.raises(BundleError, match=r"model\.onnx in bundle .* is not an ONNX model"):
        load_bundle(bundle_dir)


def test_inspect_onnx_reads_declared_shapes(tiny_bundle):
    info = eb.inspect_onnx((tiny_bundle / "bundle" / "model.onnx").read_bytes())
    assert info.inputs == {"features": ["batch", 10, 108]}
    assert info.outputs == {"angles": ["batch", 15]} and info.external == []


def test_fifo_listed_refused_without_hanging(bundle_dir):
    os.mkfifo(bundle_dir / "pipe")  # opening a FIFO for reading would block without O_NONBLOCK
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["files"]["pipe"] = {"sha256": "0" * 64, "bytes": 0}
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"pipe in bundle .* is not a regular file"):
        load_bundle(bundle_dir)


def test_name_too_long_for_the_file_system_refused(bundle_dir):
    m = json.loads((bundle_dir / "manifest.json").read_text())
    m["files"]["x" * 300] = {"sha256": "0" * 64, "bytes": 0}
    (bundle_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"cannot read 'x+' \(listed in .*\): File name too "):
        load_bundle(bundle_dir)
    with pytest.raises(BundleError, match="is not a directory"):
        load_bundle(bundle_dir / ("y" * 5000))
