"""Fuzzing the bundle loader with random mutations of a real bundle (> 10 000 cases).

Two properties, for every case:

1. only :class:`edge.errors.UserError` (in practice BundleError) ever escapes the loader;
2. no invalid bundle is accepted: every accepted bundle passes :func:`independently_valid`,
   a re-check written here from the definition in docs/bundle.md with other means (numpy's
   eigvalsh and roots, the ``onnx`` package, hashlib), not by calling the loader's helpers.

Most cases mutate pipeline.json at the JSON level and go through
:func:`edge.bundle.validate_pipeline` in memory (what load_bundle calls once the hashes are
verified; a sample of them also goes through ``load_bundle`` on disk, re-hashed, and must
give the same verdict); byte flips, truncations, manifest edits and symlinks run on disk.
"""

import copy
import hashlib
import json
import math
import os
import random
import shutil
import time

import numpy as np
import onnx
import pytest

from edge import bundle as eb
from edge.bundle import onnx_wire
from edge.errors import UserError

N_JSON = 7000          # JSON-level pipeline mutations (in memory; every 25th also on disk)
N_PIPE_BYTES = 1500    # byte flips / truncations of pipeline.json, re-hashed (in memory)
N_MODEL_BYTES = 1200   # byte flips / truncations of model.onnx, re-hashed (in memory)
N_DISK = 700           # on disk: byte flips/truncation of every file, manifest edits, symlinks


# --------------------------------------------------------------------------- the re-check


def _is_num(x):
    return type(x) in (int, float)


def _num_array(v, ndim):
    """A float array from nested lists of JSON numbers only (no bool/null/str), else None."""
    def leaves_ok(x, d):
        if d == 0:
            return _is_num(x)
        return type(x) is list and all(leaves_ok(y, d - 1) for y in x)
    if not leaves_ok(v, ndim):
        return None
    try:
        a = np.array(v, dtype=float)
    except (ValueError, OverflowError):
        return None
    return a if a.ndim == ndim and np.isfinite(a).all() else None


def _sos_ok(v):
    a = _num_array(v, 2)
    if a is None or a.shape[1:] != (6,) or not 1 <= len(a) <= 64:
        return False
    for sec in a:
        if sec[3] == 0 or not np.any(sec[:3]) or np.abs(sec[:3] / sec[3]).max() > 1e6:
            return False
        if np.abs(np.roots(sec[3:])).max(initial=0.0) >= 1 - 1e-6:
            return False
    return True


def _schema2_fitted_ok(version, fit, nb):
    """Schema 2 requires fitted.recentred (bool) and fitted.distance_stats (null or
    [bands][2], |mean| <= 100, 0 < std <= 100); schema 1 has neither."""
    if version == 1:
        return "recentred" not in fit and "distance_stats" not in fit
    if "distance_stats" not in fit or type(fit.get("recentred")) is not bool:
        return False
    if fit["distance_stats"] is None:
        return True
    d = _num_array(fit["distance_stats"], 2)
    return d is not None and d.shape == (nb, 2) and bool(
        np.all(np.abs(d[:, 0]) <= 100) and np.all(d[:, 1] > 0) and np.all(d[:, 1] <= 100))


def independently_valid(p, seq_len_model=10, n_features_model=108, n_joints_model=15):
    """The definition of an acceptable pipeline.json for the bundle's model."""
    if type(p) is not dict or type(p.get("schema_version")) is not int or \
            p["schema_version"] not in (1, 2):
        return False
    f, fit, j, m = (p.get(k) for k in ("features", "fitted", "joints", "model"))
    if not all(type(x) is dict for x in (f, fit, j, m)):
        return False
    fs, c, w, h, s = (f.get(k) for k in ("fs", "n_channels", "window", "hop", "seq_len"))
    if not _is_num(fs) or not math.isfinite(fs) or not 1 <= fs <= 20000:
        return False
    if not all(type(x) is int for x in (c, w, h, s)):
        return False
    if not (1 <= c <= 256 and 2 <= w <= 10 * fs and 1 <= h <= w and 1 <= s <= 512
            and w + (s - 1) * h <= 60 * fs):
        return False
    bands = _num_array(f.get("bands"), 2)
    if bands is None or bands.shape[1:] != (2,) or not 1 <= len(bands) <= 16:
        return False
    if not all(0 <= lo < hi <= fs / 2 for lo, hi in bands):
        return False
    nb = len(bands)
    if not _sos_ok(f.get("preprocess_sos")) or type(f.get("band_sos")) is not list or \
            len(f["band_sos"]) != nb or not all(_sos_ok(x) for x in f["band_sos"]):
        return False
    mean, std = _num_array(fit.get("mean"), 2), _num_array(fit.get("std"), 2)
    ref, inv = _num_array(fit.get("reference"), 3), _num_array(fit.get("reference_invsqrt"), 3)
    if any(x is None for x in (mean, std, ref, inv)):
        return False
    if mean.shape != (nb, c) or std.shape != (nb, c) or ref.shape != (nb, c, c) or \
            inv.shape != (nb, c, c) or not np.all(std > 0):
        return False
    if not np.allclose(ref, ref.transpose(0, 2, 1), rtol=0, atol=1e-9 * np.abs(ref).max()):
        return False
    if not np.all(np.linalg.eigvalsh(ref)[:, 0] > 0):
        return False
    if np.abs(inv @ ref @ inv - np.eye(c)).max() > 1e-6:
        return False
    if not _schema2_fitted_ok(p["schema_version"], fit, nb):
        return False
    names, lower, upper = j.get("names"), _num_array(j.get("lower"), 1), \
        _num_array(j.get("upper"), 1)
    if type(names) is not list or not all(type(n) is str and n for n in names) or \
            len(set(names)) != len(names) or lower is None or upper is None:
        return False
    if not len(names) == len(lower) == len(upper) == n_joints_model or np.any(lower > upper):
        return False
    if j.get("units", "degrees") != "degrees":
        return False
    n_features = nb * c * (c + 1) // 2
    shape = m.get("input_shape")
    if type(shape) is not list or len(shape) != 3 or shape[1:] != [s, n_features] or \
            not all(type(x) is int for x in shape[1:]):
        return False
    if (s, n_features) != (seq_len_model, n_features_model):
        return False
    if m.get("input", "features") != "features" or m.get("output", "angles") != "angles" or \
            type(m.get("kind", "?")) is not str:
        return False
    tr = p.get("training", {})
    if type(tr) is not dict or type(tr.get("subjects", [])) is not list or \
            not all(type(x) is str for x in tr.get("subjects", [])) or \
            not _is_num(tr.get("best_val_loss", 0.0)):
        return False
    return p.get("zscore", "pooled") in ("pooled", "per-subject")


def model_independently_valid(data):
    """The model parses with the onnx package, declares the bundle's shapes, keeps its data."""
    try:
        m = onnx.load_model_from_string(bytes(data))
    except Exception:  # noqa: BLE001 - any parse failure of onnx means "not a valid model"
        return False

    def dims(vi):
        return [d.dim_value if d.HasField("dim_value") else d.dim_param
                for d in vi.type.tensor_type.shape.dim]
    ins = {i.name: dims(i) for i in m.graph.input}
    outs = {o.name: dims(o) for o in m.graph.output}
    if ins.get("features", [None])[1:] != [10, 108] or outs.get("angles", [None])[1:] != [15]:
        return False
    tensors = list(m.graph.initializer)
    for node in m.graph.node:
        for a in node.attribute:
            tensors += [a.t] + list(a.tensors)
    return not any(t.data_location == onnx.TensorProto.EXTERNAL or len(t.external_data)
                   for t in tensors)


# --------------------------------------------------------------------------- mutations

BAD_VALUES = [math.nan, math.inf, -math.inf, 0, 0.0, -1, -1.0, 1e308, 1e-320, 10**20, 2**63,
              "1", "", None, True, False, [], {}, [1.0], 0.5]


def _paths(obj, prefix=()):
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def mutate_json(p, paths, rng):
    """One random JSON-level mutation of ``p`` (in place); returns a description."""
    path = paths[rng.randrange(len(paths))]
    while not path:
        path = paths[rng.randrange(len(paths))]
    try:
        parent, key = _get(p, path[:-1]), path[-1]
        if not isinstance(parent, (dict, list)):
            raise TypeError(key)
        value = parent[key]
    except (KeyError, IndexError, TypeError):
        return "stale path"  # an earlier mutation of this case removed or replaced it
    op = rng.random()
    if op < 0.45 or not isinstance(value, (list, dict)):
        if _is_num(value) and rng.random() < 0.4:
            new = rng.choice([-value, value * 1e9, value + 1e-3, value * (1 + 1e-12), -0.0])
        elif rng.random() < 0.1:
            new = copy.deepcopy(_get(p, paths[rng.randrange(len(paths))][:1]) or 0)
        else:
            new = rng.choice(BAD_VALUES)
        if op > 0.9 and isinstance(parent, (list, dict)):
            if isinstance(parent, dict):
                del parent[key]
                return f"delete {path}"
            del parent[key]
            return f"delete element {path}"
        parent[key] = copy.deepcopy(new)
        return f"set {path} = {new!r}"
    if isinstance(value, dict):
        if value and rng.random() < 0.7:
            k = rng.choice(list(value))
            del value[k]
            return f"delete {path + (k,)}"
        value[rng.choice(["extra", "fs", "hop"])] = rng.choice(BAD_VALUES)
        return f"add key in {path}"
    r = rng.random()
    if r < 0.4 and value:
        del value[rng.randrange(len(value)):]
        return f"truncate {path}"
    if r < 0.8 and value:
        value.append(copy.deepcopy(value[-1]))
        return f"extend {path}"
    if value:
        i, k = rng.randrange(len(value)), rng.randrange(len(value))
        value[i], value[k] = value[k], value[i]
        return f"swap in {path}"
    value.append(0.0)
    return f"append to {path}"


def flip_or_truncate(data, rng):
    data = bytearray(data)
    r = rng.random()
    if r < 0.25 or not data:
        return bytes(data[: rng.randrange(len(data) + 1)]), "truncate"
    for _ in range(rng.choice([1, 1, 1, 2, 8])):
        i = rng.randrange(len(data))
        data[i] = rng.randrange(256) if r < 0.6 else data[i] ^ (1 << rng.randrange(8))
    return bytes(data), "flip"


# --------------------------------------------------------------------------- harness


@pytest.fixture(scope="module")
def base(tiny_bundle):
    src = tiny_bundle / "bundle"
    raw = {n: (src / n).read_bytes() for n in ("pipeline.json", "manifest.json", "model.onnx")}
    pipeline = json.loads(raw["pipeline.json"])
    models = {"model.onnx": eb.inspect_onnx(raw["model.onnx"])}
    return src, raw, pipeline, models


class Outcome:
    def __init__(self):
        self.accepted = self.refused = 0
        self.escaped = []    # (case, exception) that is not a UserError
        self.wrong = []      # accepted but invalid
        self.mismatch = []   # in memory and on disk disagree

    def check(self):
        assert not self.escaped, f"{len(self.escaped)} escapes, first: {self.escaped[:3]}"
        assert not self.wrong, f"{len(self.wrong)} invalid bundles accepted: {self.wrong[:3]}"
        assert not self.mismatch, f"{len(self.mismatch)} disagreements: {self.mismatch[:3]}"


def _verdict(fn, case, out):
    """Run ``fn``; return (accepted, result or message); record escapes."""
    try:
        return True, fn()
    except UserError as exc:
        return False, str(exc)
    except Exception as exc:  # noqa: BLE001 - the property under test: nothing else escapes
        out.escaped.append((case, repr(exc)))
        return None, None


def rehash_manifest(d, manifest, names):
    m = copy.deepcopy(manifest)
    for n in names:
        data = (d / n).read_bytes()
        m["files"][n] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (d / "manifest.json").write_text(json.dumps(m, indent=2))


def test_fuzz_pipeline_json_in_memory_and_on_disk(base, tmp_path):
    src, raw, pipeline, models = base
    rng = random.Random(20240601)
    paths = _paths(pipeline)
    work = tmp_path / "b"
    shutil.copytree(src, work)
    manifest = json.loads(raw["manifest.json"])
    where = work / "pipeline.json"
    out = Outcome()
    t0 = time.perf_counter()
    for i in range(N_JSON):
        p = json.loads(raw["pipeline.json"])
        desc = [mutate_json(p, paths, rng) for _ in range(rng.choice([1, 1, 1, 2, 3]))]
        ok, _ = _verdict(lambda p=p: eb.validate_pipeline(p, where, models), desc, out)
        if ok:
            out.accepted += 1
            if not independently_valid(p):
                out.wrong.append(desc)
        elif ok is False:
            out.refused += 1
        if i % 25 == 0:  # the same case through the whole loader, re-hashed on disk
            where.write_text(json.dumps(p, indent=1))
            rehash_manifest(work, manifest, ["pipeline.json"])
            disk_ok, res = _verdict(lambda: eb.load_bundle(work), desc, out)
            if disk_ok is not None and disk_ok != ok:
                out.mismatch.append((desc, res))
            if disk_ok:
                res.summary()  # the summary line `check` prints cannot fail either
    out.check()
    # the mutations are not all trivially refused, nor all accepted
    assert out.accepted > 100 and out.refused > N_JSON // 2, (out.accepted, out.refused)
    assert time.perf_counter() - t0 < 40


def test_fuzz_file_bytes_in_memory(base, tmp_path):
    """Byte flips and truncations of pipeline.json and model.onnx, as if re-hashed."""
    src, raw, pipeline, models = base
    rng = random.Random(7)
    manifest = json.loads(raw["manifest.json"])
    where = tmp_path / "pipeline.json"
    out = Outcome()
    for _ in range(N_PIPE_BYTES):
        data, how = flip_or_truncate(raw["pipeline.json"], rng)

        def load(data=data):
            return eb.validate_pipeline(eb.parse_json(data, "pipeline spec", where), where,
                                        models)
        ok, _ = _verdict(load, ("pipeline", how), out)
        out.refused += ok is False
        if ok:
            out.accepted += 1
            if not independently_valid(json.loads(data)):
                out.wrong.append(("pipeline", how, data[:80]))
    for _ in range(N_MODEL_BYTES):
        data, how = flip_or_truncate(raw["model.onnx"], rng)

        def load(data=data):
            infos = onnx_wire._model_infos(tmp_path, manifest, {"model.onnx": data})
            return eb.validate_pipeline(pipeline, where, infos)
        ok, _ = _verdict(load, ("model", how), out)
        out.refused += ok is False
        if ok:
            out.accepted += 1
            if not model_independently_valid(data):
                out.wrong.append(("model", how))
    out.check()
    assert out.refused > (N_PIPE_BYTES + N_MODEL_BYTES) // 3, (out.accepted, out.refused)


def _reset(work, src, raw):
    for entry in os.listdir(work):
        f = work / entry
        if entry not in raw or f.is_symlink() or not f.is_file():
            if f.is_dir() and not f.is_symlink():
                shutil.rmtree(f)
            else:
                f.unlink()
    for name, data in raw.items():
        f = work / name
        if not f.exists() or f.stat().st_size != len(data) or f.read_bytes() != data:
            f.write_bytes(data)


def _disk_case(kind, work, outside, raw, manifest, rng):
    """Apply one on-disk mutation to ``work``; returns a description."""
    name = rng.choice(list(raw))
    if kind == "bytes":
        data, how = flip_or_truncate(raw[name], rng)
        (work / name).write_bytes(data)
        if name != "manifest.json" and rng.random() < 0.5:
            rehash_manifest(work, manifest, [name])
            how += " + rehash"
        return f"{how} {name}"
    if kind == "manifest":
        m = copy.deepcopy(manifest)
        files = m["files"]
        r = rng.random()
        target = rng.choice(["../outside.bin", str(outside / "outside.bin"), "sub/../model.onnx",
                             "./pipeline.json", "", "a\x00b", "model.onnx/", "nope.bin", ".",
                             "x" * 300, "manifest.json"])
        if r < 0.3:
            files[target] = copy.deepcopy(files["model.onnx"])
        elif r < 0.5:
            files.pop(rng.choice(list(files)))
        elif r < 0.8:
            entry = files[rng.choice(list(files))]
            entry[rng.choice(["sha256", "bytes"])] = rng.choice(BAD_VALUES + ["0" * 64])
        elif r < 0.9:
            m["files"] = rng.choice(BAD_VALUES)
        else:
            m = rng.choice(BAD_VALUES)
        (work / "manifest.json").write_text(json.dumps(m))
        return f"manifest edit {r:.2f} {target!r}"
    # symlinks
    r = rng.random()
    f = work / name
    if r < 0.4:
        (outside / name).write_bytes(raw[name])
        f.unlink()
        f.symlink_to(outside / name)
        return f"{name} -> outside copy"
    if r < 0.6:
        (work / "copy").write_bytes(raw[name])
        f.unlink()
        f.symlink_to("copy")
        return f"{name} -> inside copy"
    if r < 0.8:
        f.unlink()
        f.symlink_to(name)  # a loop
        return f"{name} -> itself"
    (work / "sub").symlink_to(outside)
    (outside / "x.bin").write_bytes(b"x")
    rehash_manifest(work, manifest, ["sub/x.bin"])
    return "directory link"


def _accepted_bundle_valid(work, raw):
    """Independent re-check of an accepted on-disk bundle."""
    m = json.loads((work / "manifest.json").read_bytes())
    for name, entry in m["files"].items():
        f = work / name
        if os.path.isabs(name) or ".." in name.split("/") or os.path.islink(f) or \
                not os.path.isfile(f):
            return False
        real = os.path.realpath(f)
        if not real.startswith(str(work.resolve()) + os.sep):
            return False
        if hashlib.sha256(f.read_bytes()).hexdigest() != entry["sha256"]:
            return False
    if not {"pipeline.json", "model.onnx"} <= set(m["files"]):
        return False
    return independently_valid(json.loads((work / "pipeline.json").read_bytes())) and \
        model_independently_valid((work / "model.onnx").read_bytes())


def test_fuzz_files_manifest_and_links_on_disk(base, tmp_path):
    src, raw, pipeline, models = base
    rng = random.Random(99)
    manifest = json.loads(raw["manifest.json"])
    work, outside = tmp_path / "b", tmp_path / "outside"
    shutil.copytree(src, work)
    outside.mkdir()
    out = Outcome()
    kinds = ["bytes"] * 5 + ["manifest"] * 3 + ["links"] * 2
    for _ in range(N_DISK):
        _reset(work, src, raw)
        desc = _disk_case(rng.choice(kinds), work, outside, raw, manifest, rng)
        ok, res = _verdict(lambda: eb.load_bundle(work), desc, out)
        if ok:
            out.accepted += 1
            res.summary()
            if not _accepted_bundle_valid(work, raw):
                out.wrong.append(desc)
        elif ok is False:
            out.refused += 1
    out.check()
    assert out.refused > N_DISK // 2

