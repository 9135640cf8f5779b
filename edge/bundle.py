"""The bundle: the only contract between the workstation and the device.

A bundle is a directory::

    model.onnx        input "features" float32 [batch, seq_len, F] -> "angles" float32
                      [batch, n_joints] in degrees
    model.int8.onnx   optional dynamically quantised model
    pipeline.json     schema version, feature spec (every SOS coefficient), fitted state
                      (z-score, references and their inverse square roots; schema 2 adds
                      whether training was re-centred and the log-distance statistics of
                      the artifact potato), joints (names, units, limits), training summary
    manifest.json     sha256 of every other file, package versions that made it

:func:`load_bundle` (used by ``trr-edge check``, ``run`` and ``replay`` alike) accepts a
bundle only if both its bytes and its meaning are sound, and raises :class:`BundleError`
(a :class:`~edge.errors.UserError`) naming the file, the key and the fix otherwise:

- bytes: every file it uses is a regular file inside the directory (no symbolic links, no
  manifest name leaving the directory), listed in the manifest with its size and sha256;
  the JSON files are UTF-8, bounded in size and nesting; an ONNX model's external tensor
  data, if any, lives in listed files inside the directory.  The ONNX files are inspected
  with a small protobuf wire-format reader (:func:`inspect_onnx`), so the device needs no
  ``onnx`` package; the bytes hashed are the bytes parsed.
- meaning (:func:`validate_pipeline`): every number of ``pipeline.json`` has the right type,
  is finite and within the bounds of ``docs/bundle.md`` (the ``MAX_*`` constants below);
  filters are stable; references are symmetric positive definite with consistent inverse
  square roots; z-score deviations are positive; joint limits are ordered; and the shapes
  agree with each other and with the models' declared input and output.

The manifest's ``int8`` entry (present with a quantised model) records how much the int8
model differs from the float one, per platform (:func:`int8_deltas`, :class:`Int8Delta`):
the integer kernels differ between instruction sets.  A manifest of an older writer, with
one difference measured on the workstation, still loads (as one delta of an unknown
platform).

No pickle is ever loaded.  See ``docs/bundle.md``.
"""

import hashlib
import json
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from edge.core.tangent import n_tangent
from edge.errors import UserError
from edge.features import FeatureSpec, FeatureState
from edge.joints import CONVENTIONS, convention_of, physical_limits

SCHEMA_VERSION = 2
SUPPORTED_SCHEMAS = (1, 2)
#: Keys of ``fitted`` that schema 2 adds (required there; a schema-1 pipeline has none).
SCHEMA2_FITTED = ("recentred", "distance_stats")
MANIFEST = "manifest.json"
PIPELINE = "pipeline.json"
MODEL = "model.onnx"
MODEL_INT8 = "model.int8.onnx"
INPUT_NAME = "features"
OUTPUT_NAME = "angles"

# Bounds of a bundle the device will run (docs/bundle.md lists them).  They are far above
# anything trained here and low enough that a corrupt value cannot exhaust a Pi's memory.
MAX_MANIFEST_BYTES = 1 << 20
MAX_PIPELINE_BYTES = 64 << 20
MAX_FS_HZ = 20_000.0
MAX_CHANNELS = 256
MAX_WINDOW_S = 10.0
MAX_SEQ_LEN = 512
MAX_CONTEXT_S = 60.0
MAX_BANDS = 16
MAX_SOS_SECTIONS = 64
MAX_SOS_GAIN = 1e6
MIN_STD = 1e-12
MAX_JOINTS = 256
MAX_REFERENCE_CONDITION = 1e12
# fitted.distance_stats: [mean, std] of log Riemannian distances; e^100 is no distance
MAX_LOG_DISTANCE = 100.0
SYMMETRY_RTOL = 1e-9
INVSQRT_TOL = 1e-6
# same margin as edge.core.filters.check_stable: poles this close to the circle ring for minutes
STABILITY_MARGIN = 1e-6
ZSCORE_MODES = ("pooled", "per-subject")
_HASHED_IN_MEMORY = (PIPELINE, MODEL, MODEL_INT8)
_MAX_ONNX_DEPTH = 64
_HEX = frozenset("0123456789abcdef")
_REBUILD = "re-export it with 'trr-export bundle RUN --out DIR'"
_REBUILD_INT8 = "re-export it with 'trr-export bundle RUN --out DIR --quantize int8'"


class BundleError(UserError):
    """A bundle that cannot be used; the message names the problem."""


def sha256_file(path, chunk=1 << 20):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


@dataclass
class Joints:
    """Joint names (bundle order), units and limits."""

    names: tuple
    lower: np.ndarray
    upper: np.ndarray
    units: str = "degrees"
    convention: str = None  # a key of edge.joints.CONVENTIONS, or None (no physical range)

    def to_dict(self):
        d = {"names": list(self.names), "units": self.units,
             "lower": [float(v) for v in self.lower], "upper": [float(v) for v in self.upper]}
        if self.convention is not None:
            d["convention"] = self.convention
        return d

    @classmethod
    def from_dict(cls, d):
        return cls(tuple(d["names"]), np.asarray(d["lower"], float),
                   np.asarray(d["upper"], float), d.get("units", "degrees"),
                   d.get("convention"))


@dataclass(frozen=True)
class Int8Delta:
    """The int8 model's difference from the float model, measured on one platform.

    Attributes
    ----------
    machine : str or None
        ``platform.machine()`` where it was measured; None for a bundle written before the
        platform was recorded (the workstation that wrote it).
    onnxruntime : str or None
        The ONNX Runtime version that ran both models.
    isa : tuple of str
        The CPU features that pick ONNX Runtime's integer kernels
        (:data:`edge.model.INT8_ISA`).
    n_sequences : int or None
    mean_abs_diff_deg, max_abs_diff_deg : float
        Mean and max |int8 - float| over every angle, degrees.
    """

    machine: str
    onnxruntime: str
    isa: tuple
    n_sequences: int
    mean_abs_diff_deg: float
    max_abs_diff_deg: float

    def describe(self):
        where = self.machine or "the workstation"
        if self.isa:
            where += f" ({' '.join(self.isa)})"
        return (f"|int8 - float| mean {self.mean_abs_diff_deg:.3f} max "
                f"{self.max_abs_diff_deg:.3f} deg on {where}")


def _int8_number(entry, key, where):
    v = entry.get(key)
    if type(v) not in (int, float) or not math.isfinite(v) or v < 0:
        raise BundleError(f"{where}.{key} must be a non-negative number of degrees, got "
                          f"{_kind(v)}; {_REBUILD_INT8}")
    return float(v)


def _int8_delta(entry, where, old=False):
    if not isinstance(entry, dict):
        raise BundleError(f"{where} must be an object, got {_kind(entry)}; {_REBUILD_INT8}")
    texts = {}
    for key in ("machine", "onnxruntime"):
        v = entry.get(key)
        if not old and (not isinstance(v, str) or not v):
            raise BundleError(f"{where}.{key} must be a non-empty string, got {_kind(v)}; "
                              f"{_REBUILD_INT8}")
        texts[key] = v if isinstance(v, str) and v else None
    isa = entry.get("isa", [])
    if type(isa) is not list or not all(isinstance(f, str) for f in isa):
        raise BundleError(f"{where}.isa must be a list of CPU feature names, got {_kind(isa)}; "
                          f"{_REBUILD_INT8}")
    n = entry.get("n_sequences")
    if n is not None and (type(n) is not int or n < 0):
        raise BundleError(f"{where}.n_sequences must be a non-negative integer, got {_kind(n)}; "
                          f"{_REBUILD_INT8}")
    return Int8Delta(texts["machine"], texts["onnxruntime"], tuple(isa), n,
                     _int8_number(entry, "mean_abs_diff_deg", where),
                     _int8_number(entry, "max_abs_diff_deg", where))


def int8_deltas(manifest, where=MANIFEST):
    """The int8 model's differences from the float model recorded in a manifest, per platform.

    ``int8.platforms`` lists one entry per platform it was measured on (the bundle writer's
    first).  A manifest written before platforms were recorded has only the writer's
    ``int8.mean_abs_diff_deg`` and ``max_abs_diff_deg``: they become one delta whose
    ``machine`` is None.  No ``int8`` entry: an empty tuple.

    Raises
    ------
    BundleError
        An ``int8`` entry that is not of that form (the message names the key).
    """
    if not isinstance(manifest, dict) or manifest.get("int8") is None:
        return ()
    q = manifest["int8"]
    if not isinstance(q, dict):
        raise BundleError(f"{where}: int8 must be an object, got {_kind(q)}; {_REBUILD_INT8}")
    if "platforms" in q:
        entries = q["platforms"]
        if type(entries) is not list:
            raise BundleError(f"{where}: int8.platforms must be a list, got {_kind(entries)}; "
                              f"{_REBUILD_INT8}")
        return tuple(_int8_delta(e, f"{where}: int8.platforms[{i}]")
                     for i, e in enumerate(entries))
    if "mean_abs_diff_deg" not in q and "max_abs_diff_deg" not in q:
        return ()
    return (_int8_delta(q, f"{where}: int8", old=True),)


@dataclass
class Bundle:
    """A verified bundle, ready for the device."""

    path: Path
    spec: FeatureSpec
    state: FeatureState
    joints: Joints
    model_path: Path
    pipeline: dict
    manifest: dict
    int8_path: Path = field(default=None)
    #: The int8 model's differences from the float one, per platform (:func:`int8_deltas`).
    int8_deltas: tuple = ()

    @property
    def n_joints(self):
        return len(self.joints.names)

    def int8_delta(self, machine):
        """The recorded :class:`Int8Delta` of ``machine`` (``platform.machine()``), or None."""
        for d in self.int8_deltas:
            if d.machine == machine:
                return d
        return None

    def model_file(self, quantized=False):
        if quantized:
            if self.int8_path is None:
                raise BundleError(
                    f"bundle {self.path} has no quantised model; rebuild it with "
                    "'trr-export bundle RUN --quantize int8' or run the float model"
                )
            return self.int8_path
        return self.model_path

    def check_source(self, fs, n_channels):
        """Refuse a source whose sampling rate or channel count differs from the training data."""
        if int(n_channels) != self.spec.n_channels:
            raise BundleError(
                f"bundle {self.path} expects {self.spec.n_channels} EMG channels, the source "
                f"gives {n_channels}; use the armband and channel set the model was trained on"
            )
        if not math.isclose(float(fs), self.spec.fs, rel_tol=1e-6):
            raise BundleError(
                f"bundle {self.path} expects {self.spec.fs:g} Hz, the source gives {fs:g} Hz; "
                "set the source's sampling rate or retrain at this rate"
            )

    def summary(self):
        tr = self.pipeline.get("training", {})
        q = " + int8" if self.int8_path else ""
        if self.int8_path and self.int8_deltas:
            q += f" ({'; '.join(d.describe() for d in self.int8_deltas)})"
        return (
            f"bundle {self.path}: schema {self.pipeline['schema_version']}, model "
            f"{self.pipeline.get('model', {}).get('kind', '?')}{q}, "
            f"{self.spec.n_channels} ch @ {self.spec.fs:g} Hz, "
            f"{self.spec.n_bands} band(s), window {self.spec.window}, hop {self.spec.hop}, "
            f"{self.spec.seq_len} windows -> {self.n_joints} joints; "
            f"trained on {', '.join(tr.get('subjects', [])) or '?'} "
            f"(val loss {tr.get('best_val_loss', float('nan')):.4f})"
        )


# --------------------------------------------------------------------------- files


def _open_inside(root, name, where):
    """Open ``root/name`` for reading, refusing anything but a regular file inside ``root``.

    ``root`` is already resolved; a symbolic link at any component of ``name`` is refused
    (it could point anywhere), and the open itself does not follow one, so the file read is
    the file checked.
    """
    if not isinstance(name, str) or not name or "\x00" in name:
        raise BundleError(f"{where} lists a file with the invalid name {name!r}; {_REBUILD}")
    pure = PurePosixPath(name)
    if pure.is_absolute() or ".." in pure.parts or "\\" in name:
        raise BundleError(
            f"{where} names a file outside the bundle: {name!r}; a bundle lists only plain "
            f"relative names of files inside its directory, {_REBUILD}"
        )
    cur = root
    try:
        for part in pure.parts:
            cur = cur / part
            if cur.is_symlink():
                raise BundleError(
                    f"{cur} in bundle {root} is a symbolic link; a bundle holds only regular "
                    "files inside its directory: copy the bundle with 'cp -rL' or re-export it"
                )
    except OSError as exc:  # e.g. a name too long for the file system
        raise BundleError(f"cannot read {name!r} (listed in {where}): {exc.strerror}; "
                          f"{_REBUILD}") from exc
    # O_NONBLOCK: a FIFO planted in the bundle must not hang the loader before fstat refuses it
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | \
        getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(cur, flags)
    except FileNotFoundError as exc:
        raise BundleError(f"bundle {root} is missing {name} (listed in {where}); copy the "
                          "bundle again from the workstation") from exc
    except OSError as exc:
        raise BundleError(f"cannot read {name} in bundle {root}: {exc.strerror}; check the "
                          "file and its permissions, or copy the bundle again") from exc
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise BundleError(f"{name} in bundle {root} is not a regular file; a bundle holds only "
                          "regular files: copy it again from the workstation")
    return os.fdopen(fd, "rb"), st.st_size


def _read_inside(root, name, where, limit=None):
    """The bytes of a regular file inside ``root``, refusing more than ``limit`` bytes."""
    f, size = _open_inside(root, name, where)
    with f:
        if limit is not None and size > limit:
            raise BundleError(
                f"{name} in bundle {root} has {size} bytes, more than the {limit} a bundle may "
                f"hold there: it is not a file written by the bundle writer; {_REBUILD}"
            )
        data = f.read() if limit is None else f.read(limit + 1)
    if limit is not None and len(data) > limit:
        raise BundleError(f"{name} in bundle {root} grew beyond {limit} bytes while being read; "
                          "copy the bundle again")
    return data


def _hash_inside(root, name, where):
    f, _ = _open_inside(root, name, where)
    h, n = hashlib.sha256(), 0
    with f:
        while block := f.read(1 << 20):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def parse_json(data, what, where):
    """Decode ``data`` (bytes) as a UTF-8 JSON document, or raise :class:`BundleError`."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BundleError(
            f"the {what} {where} is not UTF-8 text (bad byte at offset {exc.start}): the "
            "bundle is corrupt; copy it again from the workstation"
        ) from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BundleError(
            f"the {what} {where} is not valid JSON ({exc.msg} at line {exc.lineno}): the "
            "bundle is truncated or corrupt; copy it again from the workstation"
        ) from exc
    except RecursionError as exc:
        raise BundleError(
            f"the {what} {where} nests too deeply to be a bundle file: it is corrupt or not "
            f"written by the bundle writer; {_REBUILD}"
        ) from exc
    except ValueError as exc:  # e.g. an integer literal with thousands of digits
        raise BundleError(f"the {what} {where} holds a value that cannot be read ({exc}); "
                          f"{_REBUILD}") from exc


# --------------------------------------------------------------------------- manifest


def _verify(path):
    """Check the manifest and every file it lists; return ``(root, manifest, blobs)``.

    ``blobs`` maps pipeline.json and the model files to the bytes that were hashed, so what
    is parsed later is exactly what was verified.
    """
    path = Path(path)
    try:
        is_dir = path.is_dir()
    except OSError:  # a path the file system cannot even look up (too long, ...)
        is_dir = False
    if not is_dir:
        raise BundleError(f"bundle {path} is not a directory; pass the bundle directory "
                          "written by 'trr-export bundle'")
    # the bundle directory itself may be a symlink (the 'current' link of docs/deploy-pi.md)
    root = Path(os.path.realpath(path))
    mpath = path / MANIFEST
    if not (root / MANIFEST).exists() and not (root / MANIFEST).is_symlink():
        raise BundleError(f"bundle {path} has no {MANIFEST}; it is incomplete or not a bundle")
    manifest = parse_json(_read_inside(root, MANIFEST, f"bundle {path}", MAX_MANIFEST_BYTES),
                          "manifest", mpath)
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or not files:
        raise BundleError(f"{mpath} lists no files; rebuild the bundle")
    for required in (PIPELINE, MODEL):
        if required not in files:
            raise BundleError(f"{mpath} does not list {required}; rebuild the bundle")
    blobs = {}
    for name, entry in files.items():
        if not isinstance(entry, dict):
            raise BundleError(f"{mpath}: the entry of {name!r} must be an object with "
                              f"'sha256' and 'bytes'; {_REBUILD}")
        want, size = entry.get("sha256"), entry.get("bytes")
        if not isinstance(want, str) or len(want) != 64 or not set(want) <= _HEX:
            raise BundleError(f"{mpath}: files.{name}.sha256 must be 64 lowercase hex digits, "
                              f"got {_short(want)}; {_REBUILD}")
        if size is not None and (type(size) is not int or size < 0):
            raise BundleError(f"{mpath}: files.{name}.bytes must be a non-negative integer, "
                              f"got {size!r}; {_REBUILD}")
        if name in _HASHED_IN_MEMORY:
            limit = MAX_PIPELINE_BYTES if name == PIPELINE else None
            data = _read_inside(root, name, mpath, limit)
            got_size = len(data)
        else:
            data = None
            f, got_size = _open_inside(root, name, mpath)
            f.close()
        if size is not None and got_size != size:
            raise BundleError(
                f"{name} in bundle {path} has {got_size} bytes, the manifest says "
                f"{size}: the file is truncated or modified; copy the bundle again"
            )
        got = hashlib.sha256(data).hexdigest() if data is not None else \
            _hash_inside(root, name, mpath)[0]
        if got != want:
            raise BundleError(
                f"{name} in bundle {path} does not match its sha256 in the manifest: the file "
                "was modified or corrupted; copy the bundle again from the workstation"
            )
        if data is not None:
            blobs[name] = data
    return root, manifest, blobs


def verify_manifest(path):
    """Check that every file in the manifest exists with its recorded sha256.

    Returns
    -------
    manifest : dict
    """
    return _verify(path)[1]


# --------------------------------------------------------------------------- ONNX, without onnx


@dataclass
class OnnxInfo:
    """What the device needs to know of an ONNX file before ONNX Runtime opens it.

    Attributes
    ----------
    inputs, outputs : dict
        Graph input/output name -> list of dims (int, or str for a symbolic dim, or None).
    external : list of (str, dict)
        Tensors stored outside the file: (tensor name, its external_data entries); a tensor
        marked EXTERNAL without entries has an empty dict.
    """

    inputs: dict
    outputs: dict
    external: list


class _Malformed(Exception):
    pass


def _varint(buf, pos, end):
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _Malformed("bad varint")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def _fields(buf, pos, end):
    """Yield ``(field, wire_type, value)``; value is an int or a ``(start, stop)`` span."""
    while pos < end:
        key, pos = _varint(buf, pos, end)
        num, wt = key >> 3, key & 7
        if num == 0:
            raise _Malformed("field number 0")
        if wt == 0:
            value, pos = _varint(buf, pos, end)
        elif wt == 2:
            n, pos = _varint(buf, pos, end)
            if n > end - pos:
                raise _Malformed("length beyond the message")
            value, pos = (pos, pos + n), pos + n
        elif wt == 1:
            value, pos = None, pos + 8
        elif wt == 5:
            value, pos = None, pos + 4
        else:  # groups (3, 4) are not used by ONNX; anything else is not protobuf
            raise _Malformed(f"wire type {wt}")
        if pos > end:
            raise _Malformed("field beyond the message")
        yield num, wt, value


def _text(buf, span):
    try:
        return bytes(buf[span[0]:span[1]]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _Malformed("a name is not UTF-8") from exc


def _spans(buf, span, wanted):
    """Sub-message spans of the length-delimited fields numbered in ``wanted``."""
    for num, wt, value in _fields(buf, *span):
        if num in wanted:
            if wt != 2:
                raise _Malformed(f"field {num} is not a message")
            yield num, value


class _OnnxWalk:
    """Walks ModelProto along every path that can hold a TensorProto (see onnx.proto)."""

    def __init__(self, buf):
        self.buf = buf
        self.external = []

    def model(self, span):
        graphs = []
        for num, sub in _spans(self.buf, span, (7, 20, 25)):
            if num == 7:
                graphs.append(sub)
                self.graph(sub, 1)
            elif num == 20:  # TrainingInfoProto: initialization = 1, algorithm = 2
                for _, g in _spans(self.buf, sub, (1, 2)):
                    self.graph(g, 1)
            else:  # FunctionProto: node = 7, attribute_proto = 11
                for n, s in _spans(self.buf, sub, (7, 11)):
                    (self.node if n == 7 else self.attribute)(s, 1)
        if len(graphs) != 1:
            raise _Malformed(f"{len(graphs)} main graphs")
        return graphs[0]

    def graph(self, span, depth):
        if depth > _MAX_ONNX_DEPTH:
            raise _Malformed("subgraphs nest too deeply")
        for num, sub in _spans(self.buf, span, (1, 5, 15)):
            if num == 1:
                self.node(sub, depth)
            elif num == 5:
                self.tensor(sub)
            else:
                self.sparse(sub)

    def node(self, span, depth):
        for _, sub in _spans(self.buf, span, (5,)):
            self.attribute(sub, depth)

    def attribute(self, span, depth):
        for num, sub in _spans(self.buf, span, (5, 6, 10, 11, 22, 23)):
            if num in (5, 10):
                self.tensor(sub)
            elif num in (6, 11):
                self.graph(sub, depth + 1)
            else:
                self.sparse(sub)

    def sparse(self, span):
        for _, sub in _spans(self.buf, span, (1, 2)):
            self.tensor(sub)

    def tensor(self, span):
        name, location, entries = "", 0, {}
        for num, wt, value in _fields(self.buf, *span):
            if num == 8 and wt == 2:
                name = _text(self.buf, value)
            elif num == 14 and wt == 0:
                location = value
            elif num == 13 and wt == 2:
                key = val = ""
                for n, w, v in _fields(self.buf, *value):
                    if w == 2 and n in (1, 2):
                        if n == 1:
                            key = _text(self.buf, v)
                        else:
                            val = _text(self.buf, v)
                entries[key] = val
        if location != 0 or entries:
            self.external.append((name, entries))

    def value_infos(self, graph, field_no):
        """Graph inputs or outputs: name -> dims (ValueInfo.type.tensor_type.shape.dim)."""
        out = {}
        for _, vi in _spans(self.buf, graph, (field_no,)):
            name, dims = None, None
            for num, wt, value in _fields(self.buf, *vi):
                if num == 1 and wt == 2:
                    name = _text(self.buf, value)
                elif num == 2 and wt == 2:
                    dims = self.tensor_dims(value)
            if name is not None:
                out[name] = dims
        return out

    def tensor_dims(self, type_span):
        for _, tensor in _spans(self.buf, type_span, (1,)):
            for _, shape in _spans(self.buf, tensor, (2,)):
                dims = []
                for _, dim in _spans(self.buf, shape, (1,)):
                    d = None
                    for num, wt, value in _fields(self.buf, *dim):
                        if num == 1 and wt == 0:
                            d = value - (1 << 64) if value >= 1 << 63 else value
                        elif num == 2 and wt == 2:
                            d = _text(self.buf, value)
                    dims.append(d)
                return dims
        return None


def inspect_onnx(data):
    """Read an ONNX model's graph inputs, outputs and external-data tensors from its bytes.

    A protobuf wire-format walk of ``ModelProto`` along every field that can hold a
    ``TensorProto`` (initializers, sparse initializers, node attributes, subgraphs, training
    graphs, functions); raw tensor data is skipped, not decoded.

    Raises
    ------
    ValueError
        The bytes are not a well-formed ONNX protobuf.
    """
    buf = memoryview(data)
    walk = _OnnxWalk(buf)
    try:
        graph = walk.model((0, len(buf)))
        return OnnxInfo(walk.value_infos(graph, 11), walk.value_infos(graph, 12), walk.external)
    except _Malformed as exc:
        raise ValueError(f"not a well-formed ONNX model ({exc})") from exc


def _check_external(info, root, name, manifest):
    """External tensor data must be listed in the manifest (so hashed) and inside the bundle."""
    mdir = PurePosixPath(name).parent
    files = manifest["files"]
    for tensor, entries in info.external:
        loc = entries.get("location")
        if not loc:
            raise BundleError(f"{name} in bundle {root}: tensor {tensor!r} is marked as stored "
                              f"externally but names no file; {_REBUILD}")
        rel = PurePosixPath(loc)
        if rel.is_absolute() or ".." in rel.parts or "\\" in loc:
            raise BundleError(f"{name} in bundle {root}: tensor {tensor!r} keeps its data in "
                              f"{loc!r}, outside the bundle; {_REBUILD} without external data")
        listed = (mdir / rel).as_posix()
        if listed not in files:
            raise BundleError(
                f"{name} in bundle {root}: tensor {tensor!r} keeps its data in {loc!r}, which "
                f"the manifest does not list (so it is not verified); {_REBUILD} without "
                "external data or list the file in the manifest"
            )
        size = files[listed].get("bytes")
        try:
            offset = int(entries.get("offset", 0) or 0)
            length = int(entries.get("length", 0) or 0)
        except ValueError as exc:
            raise BundleError(f"{name} in bundle {root}: tensor {tensor!r} has a non-numeric "
                              f"external offset or length; {_REBUILD}") from exc
        if offset < 0 or length < 0 or (size is not None and offset + length > size):
            raise BundleError(f"{name} in bundle {root}: tensor {tensor!r} reads bytes "
                              f"{offset}..{offset + length} of {loc!r}, which has {size}; "
                              f"{_REBUILD}")


def _model_infos(root, manifest, blobs):
    infos = {}
    for name in (MODEL, MODEL_INT8):
        if name not in blobs:
            continue
        try:
            info = inspect_onnx(blobs[name])
        except ValueError as exc:
            raise BundleError(f"{name} in bundle {root} is not an ONNX model: {exc}; "
                              f"{_REBUILD}") from exc
        _check_external(info, root, name, manifest)
        infos[name] = info
    return infos


# --------------------------------------------------------------------------- pipeline.json


class _Checker:
    """Typed access to pipeline.json; every failure names the dotted key."""

    def __init__(self, where):
        self.where = where

    def fail(self, key, problem):
        raise BundleError(f"{self.where}: {key} {problem}; {_REBUILD}")

    def obj(self, d, key, prefix=""):
        if not isinstance(d, dict):
            self.fail(prefix.rstrip(".") or "the document", "must be a JSON object")
        if key not in d:
            self.fail(prefix + key, "is missing")
        return d[key]

    def sub(self, d, key, prefix=""):
        v = self.obj(d, key, prefix)
        if not isinstance(v, dict):
            self.fail(prefix + key, f"must be a JSON object, got {_kind(v)}")
        return v

    def integer(self, v, key, lo, hi):
        if type(v) is not int:
            self.fail(key, f"must be an integer, got {_kind(v)}")
        if not lo <= v <= hi:
            self.fail(key, f"= {_short(v)} is out of range: it must lie in {lo}..{hi}")
        return v

    def number(self, v, key, lo, hi, lo_open=False):
        if type(v) not in (int, float):
            self.fail(key, f"must be a number, got {_kind(v)}")
        try:
            v = float(v)
        except OverflowError:
            v = math.inf
        if not math.isfinite(v):
            self.fail(key, f"= {v} must be finite")
        if (v <= lo if lo_open else v < lo) or v > hi:
            self.fail(key, f"= {v:g} is out of range: it must lie in "
                      f"{'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return v

    def text(self, v, key):
        if not isinstance(v, str):
            self.fail(key, f"must be a string, got {_kind(v)}")
        return v

    def array(self, v, key, shape):
        """A finite float array of nested lists; ``shape`` entries None mean 'any length'.

        Leaves must be JSON numbers (bool, null and strings are refused, not converted).
        """
        dims = list(shape)
        self._walk(v, key, dims, 0)
        try:
            a = np.array(v, dtype=float)
        except (OverflowError, ValueError):
            self.fail(key, "holds a number too large for a float")
        if not np.isfinite(a).all():
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            self.fail(f"{key}{list(bad)}", f"= {a[bad]} must be finite")
        return a

    def _walk(self, v, key, dims, depth):
        if type(v) is not list:
            self.fail(key, f"must be a list ({len(dims) - depth}-dimensional), got {_kind(v)}")
        want = dims[depth]
        if want is None:
            dims[depth] = want = len(v)
        if len(v) != want:
            self.fail(key, f"has {len(v)} entries, expected {want}")
        if depth + 1 == len(dims):
            for i, x in enumerate(v):
                if type(x) is not float and type(x) is not int:
                    self.fail(f"{key}[{i}]", f"must be a number, got {_kind(x)}")
        else:
            for i, x in enumerate(v):
                self._walk(x, f"{key}[{i}]", dims, depth + 1)


def _short(v):
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _kind(v):
    if v is None:
        return "null"
    return {bool: "a boolean", str: f"the string {_short(v)}", list: "a list",
            dict: "an object", int: f"the integer {_short(v)}",
            float: f"the number {_short(v)}"}.get(type(v), type(v).__name__)


def _check_sos(c, sos, key):
    """Stable, finite, bounded second-order sections (closed-form pole radii, vectorised)."""
    a0 = sos[:, 3]
    if np.any(a0 == 0):
        c.fail(f"{key}[{int(np.flatnonzero(a0 == 0)[0])}]", "has a0 = 0 (not a filter)")
    p, q = sos[:, 4] / a0, sos[:, 5] / a0
    disc = p * p - 4.0 * q
    root = np.sqrt(np.abs(disc))
    radius = np.where(disc >= 0, (np.abs(p) + root) / 2.0, np.sqrt(np.abs(q)))
    bad = np.flatnonzero(~(radius < 1.0 - STABILITY_MARGIN))
    if bad.size:
        k = int(bad[0])
        c.fail(f"{key}[{k}]", f"has a pole at radius {radius[k]:.9f} (>= 1): the filter is "
               "unstable")
    gain = np.abs(sos[:, :3]) / np.abs(a0)[:, None]
    if np.any(gain > MAX_SOS_GAIN) or np.any(gain.max(axis=1) == 0):
        k = int(np.flatnonzero((gain > MAX_SOS_GAIN).any(axis=1) | (gain.max(axis=1) == 0))[0])
        c.fail(f"{key}[{k}]", f"has numerator coefficients that are all zero or above "
               f"{MAX_SOS_GAIN:g} times a0")


def _check_references(c, ref, inv):
    n = ref.shape[-1]
    for key, m in (("fitted.reference", ref), ("fitted.reference_invsqrt", inv)):
        asym = np.abs(m - np.swapaxes(m, -1, -2)).max(axis=(1, 2))
        scale = np.abs(m).max(axis=(1, 2))
        bad = np.flatnonzero(asym > SYMMETRY_RTOL * np.maximum(scale, 1e-300))
        if bad.size:
            c.fail(f"{key}[{int(bad[0])}]", "is not symmetric")
    try:
        eig = np.linalg.eigvalsh(ref)
    except np.linalg.LinAlgError:
        c.fail("fitted.reference", "cannot be decomposed (eigenvalues did not converge)")
    lo, hi = eig[:, 0], eig[:, -1]
    bad = np.flatnonzero(~(lo > 0) | ~(hi <= MAX_REFERENCE_CONDITION * lo))
    if bad.size:
        b = int(bad[0])
        c.fail(f"fitted.reference[{b}]", f"is not positive definite (eigenvalues "
               f"{lo[b]:.3g} .. {hi[b]:.3g}; condition at most {MAX_REFERENCE_CONDITION:g})")
    err = np.abs(inv @ ref @ inv - np.eye(n)).max(axis=(1, 2))
    bad = np.flatnonzero(~(err <= INVSQRT_TOL))
    if bad.size:
        b = int(bad[0])
        c.fail(f"fitted.reference_invsqrt[{b}]", f"is not the inverse square root of "
               f"fitted.reference[{b}] (max |W R W - I| = {err[b]:.3g} > {INVSQRT_TOL:g})")


def _check_schema2_fitted(c, fitted, version, n_bands):
    """``(recentred, distance_stats)`` of ``fitted``: required in schema 2, absent in 1."""
    if version == 1:
        extra = [k for k in SCHEMA2_FITTED if k in fitted]
        if extra:
            c.fail(f"fitted.{extra[0]}", "is a schema-2 key in a schema_version 1 pipeline")
        return False, None
    recentred = c.obj(fitted, "recentred", "fitted.")
    if type(recentred) is not bool:
        c.fail("fitted.recentred", f"must be true or false, got {_kind(recentred)}")
    stats = c.obj(fitted, "distance_stats", "fitted.")
    if stats is None:
        return recentred, None
    stats = c.array(stats, "fitted.distance_stats", (n_bands, 2))
    for b, (mean, std) in enumerate(stats):
        c.number(float(mean), f"fitted.distance_stats[{b}][0]", -MAX_LOG_DISTANCE,
                 MAX_LOG_DISTANCE)
        c.number(float(std), f"fitted.distance_stats[{b}][1]", 0.0, MAX_LOG_DISTANCE,
                 lo_open=True)
    return recentred, stats


def _check_model_io(c, info, name, seq_len, n_features, n_joints):
    x, y = info.inputs.get(INPUT_NAME), info.outputs.get(OUTPUT_NAME)
    if x is None or y is None:  # absent, or declared without a shape
        c.fail(f"model ({name})", f"must have input {INPUT_NAME!r} and output {OUTPUT_NAME!r} "
               f"with a shape; it has {sorted(info.inputs)} -> {sorted(info.outputs)}")
    if len(x) != 3 or x[1:] != [seq_len, n_features]:
        c.fail(f"model ({name}) input {INPUT_NAME!r}", f"has shape {x}, the pipeline spec "
               f"makes [batch, {seq_len}, {n_features}]")
    if len(y) != 2 or y[1] != n_joints:
        c.fail(f"model ({name}) output {OUTPUT_NAME!r}", f"has shape {y}, joints.names lists "
               f"{n_joints} joints")


def validate_pipeline(pipeline, where, models=None):
    """Check the meaning of a parsed pipeline.json; return ``(spec, state, joints)``.

    Parameters
    ----------
    pipeline : object
        The parsed JSON document (anything: it is checked).
    where : str or Path
        Named in the messages.
    models : dict of str -> OnnxInfo, optional
        The bundle's models; their declared input and output shapes must agree.

    Raises
    ------
    BundleError
        Naming the dotted key and what is wrong with it.
    """
    # overflow in a corrupt value is refused by the checks, not reported as a warning
    with np.errstate(all="ignore"):
        return _validate(pipeline, where, models)


def _validate(pipeline, where, models):
    c = _Checker(where)
    if not isinstance(pipeline, dict):
        c.fail("the document", f"must be a JSON object, got {_kind(pipeline)}")
    version = pipeline.get("schema_version")
    if type(version) is not int or version not in SUPPORTED_SCHEMAS:
        raise BundleError(
            f"bundle {Path(where).parent} has schema version {version!r}; this trr-edge reads "
            f"{', '.join(map(str, SUPPORTED_SCHEMAS))}: upgrade trr-edge or re-export the bundle"
        )
    model = c.sub(pipeline, "model")
    f = c.sub(pipeline, "features")
    fitted = c.sub(pipeline, "fitted")
    jd = c.sub(pipeline, "joints")

    fs = c.number(c.obj(f, "fs", "features."), "features.fs", 1.0, MAX_FS_HZ)
    n_ch = c.integer(c.obj(f, "n_channels", "features."), "features.n_channels", 1, MAX_CHANNELS)
    window = c.integer(c.obj(f, "window", "features."), "features.window", 2,
                   int(MAX_WINDOW_S * fs))
    hop = c.integer(c.obj(f, "hop", "features."), "features.hop", 1, window)
    seq_len = c.integer(c.obj(f, "seq_len", "features."), "features.seq_len", 1, MAX_SEQ_LEN)
    context = window + (seq_len - 1) * hop
    if context > MAX_CONTEXT_S * fs:
        c.fail("features.seq_len", f"and features.hop make a context of {context} samples "
               f"(window + (seq_len - 1) * hop), more than {MAX_CONTEXT_S:g} s at {fs:g} Hz")
    bands = c.obj(f, "bands", "features.")
    if type(bands) is not list or not 1 <= len(bands) <= MAX_BANDS:
        c.fail("features.bands", f"must be a list of 1..{MAX_BANDS} [low, high] pairs")
    n_bands = len(bands)
    band_arr = c.array(bands, "features.bands", (n_bands, 2))
    for i, (lo, hi) in enumerate(band_arr):
        if not 0 <= lo < hi <= fs / 2:
            c.fail(f"features.bands[{i}]", f"= [{lo:g}, {hi:g}] Hz must satisfy "
                   f"0 <= low < high <= fs/2 = {fs / 2:g}")
    pre = c.array(c.obj(f, "preprocess_sos", "features."), "features.preprocess_sos",
                  (None, 6))
    if not 1 <= len(pre) <= MAX_SOS_SECTIONS:
        c.fail("features.preprocess_sos", f"must have 1..{MAX_SOS_SECTIONS} sections")
    _check_sos(c, pre, "features.preprocess_sos")
    band_sos_raw = c.obj(f, "band_sos", "features.")
    if type(band_sos_raw) is not list or len(band_sos_raw) != n_bands:
        c.fail("features.band_sos", f"must be a list of one SOS cascade per band "
               f"({n_bands} in features.bands)")
    band_sos = []
    for i, s in enumerate(band_sos_raw):
        key = f"features.band_sos[{i}]"
        a = c.array(s, key, (None, 6))
        if not 1 <= len(a) <= MAX_SOS_SECTIONS:
            c.fail(key, f"must have 1..{MAX_SOS_SECTIONS} sections")
        _check_sos(c, a, key)
        band_sos.append(a)

    shapes = {"mean": (n_bands, n_ch), "std": (n_bands, n_ch),
              "reference": (n_bands, n_ch, n_ch), "reference_invsqrt": (n_bands, n_ch, n_ch)}
    arr = {k: c.array(c.obj(fitted, k, "fitted."), f"fitted.{k}", s) for k, s in shapes.items()}
    if not np.all(arr["std"] >= MIN_STD):
        b, ch = (int(i) for i in np.argwhere(~(arr["std"] >= MIN_STD))[0])
        c.fail(f"fitted.std[{b}][{ch}]", f"= {arr['std'][b, ch]:g} must be positive "
               f"(at least {MIN_STD:g})")
    _check_references(c, arr["reference"], arr["reference_invsqrt"])
    recentred, distance_stats = _check_schema2_fitted(c, fitted, version, n_bands)

    names = c.obj(jd, "names", "joints.")
    if type(names) is not list or not 1 <= len(names) <= MAX_JOINTS:
        c.fail("joints.names", f"must be a list of 1..{MAX_JOINTS} joint names")
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n:
            c.fail(f"joints.names[{i}]", f"must be a non-empty string, got {_kind(n)}")
    if len(set(names)) != len(names):
        c.fail("joints.names", "lists a joint twice")
    n_joints = len(names)
    units = jd.get("units", "degrees")
    if units != "degrees":
        c.fail("joints.units", f"= {units!r} is not supported: the device works in degrees")
    lower = c.array(c.obj(jd, "lower", "joints."), "joints.lower", (n_joints,))
    upper = c.array(c.obj(jd, "upper", "joints."), "joints.upper", (n_joints,))
    if np.any(lower > upper):
        j = int(np.flatnonzero(lower > upper)[0])
        c.fail(f"joints.lower[{j}]", f"= {lower[j]:g} exceeds joints.upper[{j}] = {upper[j]:g} "
               f"({names[j]})")
    # the angle convention (bundles before it: told by the joint names); the limits are
    # clamped into its physical range, so no frame can carry an impossible angle
    convention = jd.get("convention", convention_of(names))
    if convention is not None and (not isinstance(convention, str)
                                   or convention not in CONVENTIONS):
        c.fail("joints.convention", f"= {convention!r} is not a known convention: one of "
               f"{', '.join(CONVENTIONS)}, or leave it out")
    lower, upper = physical_limits(lower, upper, convention)
    if CONVENTIONS.get(convention) is not None and np.any(lower >= upper):
        j = int(np.flatnonzero(lower >= upper)[0])
        c.fail(f"joints.lower[{j}]", f"and joints.upper[{j}] ({names[j]}) leave no angle inside "
               f"the {convention} range {CONVENTIONS[convention]}")

    n_features = n_bands * n_tangent(n_ch)
    shape = c.obj(model, "input_shape", "model.")
    if type(shape) is not list or len(shape) != 3 or shape[1:] != [seq_len, n_features] or \
            type(shape[1]) is not int or type(shape[2]) is not int:
        c.fail("model.input_shape", f"= {shape!r} disagrees with the features: expected "
               f"['batch', {seq_len}, {n_features}] (seq_len, bands x channels(channels+1)/2)")
    for key, want in (("input", INPUT_NAME), ("output", OUTPUT_NAME)):
        if key in model and model[key] != want:
            c.fail(f"model.{key}", f"= {model[key]!r} must be {want!r}")
    c.text(model.get("kind", "?"), "model.kind")
    if "zscore" in pipeline and pipeline["zscore"] not in ZSCORE_MODES:
        c.fail("zscore", f"= {pipeline['zscore']!r} must be one of {', '.join(ZSCORE_MODES)}")
    training = pipeline.get("training", {})
    if not isinstance(training, dict):
        c.fail("training", f"must be a JSON object, got {_kind(training)}")
    subjects = training.get("subjects", [])
    if type(subjects) is not list or not all(isinstance(s, str) for s in subjects):
        c.fail("training.subjects", "must be a list of subject names")
    loss = training.get("best_val_loss", 0.0)
    if type(loss) not in (int, float):
        c.fail("training.best_val_loss", f"must be a number, got {_kind(loss)}")
    for name, info in (models or {}).items():
        _check_model_io(c, info, name, seq_len, n_features, n_joints)

    try:  # the dataclasses check again (belt and braces): any refusal is still a BundleError
        spec = FeatureSpec(fs=fs, n_channels=n_ch, window=window, hop=hop, seq_len=seq_len,
                           bands=tuple(map(tuple, band_arr.tolist())), preprocess_sos=pre,
                           band_sos=tuple(band_sos))
        state = FeatureState(**arr, recentred=recentred, distance_stats=distance_stats)
        state.check_against(spec)
    except (TypeError, ValueError) as exc:
        raise BundleError(f"{where} is inconsistent: {exc}; {_REBUILD}") from exc
    joints = Joints(tuple(names), lower, upper, units, convention)
    return spec, state, joints


def load_bundle(path):
    """Load and verify a bundle: its bytes (manifest) and its meaning (pipeline, models).

    Raises
    ------
    BundleError
        Missing, linked or outside files, a hash mismatch, an unknown schema version, or a
        pipeline spec or model that the device cannot run (the message names the key).
    """
    path = Path(path)
    root, manifest, blobs = _verify(path)
    where = path / PIPELINE
    pipeline = parse_json(blobs[PIPELINE], "pipeline spec", where)
    models = _model_infos(path, manifest, blobs)
    spec, state, joints = validate_pipeline(pipeline, where, models)
    int8 = root / MODEL_INT8 if MODEL_INT8 in manifest["files"] else None
    deltas = int8_deltas(manifest, path / MANIFEST)
    return Bundle(path=path, spec=spec, state=state, joints=joints, model_path=root / MODEL,
                  pipeline=pipeline, manifest=manifest, int8_path=int8, int8_deltas=deltas)


def write_manifest(path, versions, extra=None):
    """Hash every file of the bundle directory (but the manifest) into ``manifest.json``."""
    path = Path(path)
    files = {}
    for f in sorted(p for p in path.iterdir()
                    if p.is_file() and not p.is_symlink() and p.name != MANIFEST):
        files[f.name] = {"sha256": sha256_file(f), "bytes": f.stat().st_size}
    manifest = {"schema_version": SCHEMA_VERSION, "files": files, "versions": versions}
    if extra:
        manifest.update(extra)
    (path / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
