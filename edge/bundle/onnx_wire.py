"""ONNX without onnx: a protobuf wire-format reader and the models' structure check.

:func:`inspect_onnx` walks ``ModelProto`` along every field that can hold a ``TensorProto``
and returns the graph's declared inputs and outputs and the tensors kept in external files
(:class:`OnnxInfo`), so the device needs no ``onnx`` package and the bytes hashed are the
bytes parsed.  :func:`_model_infos` inspects the bundle's models and refuses external data
that is not listed in the manifest or lies outside the bundle.
"""

from dataclasses import dataclass
from pathlib import PurePosixPath

from edge.bundle.schema import _MAX_ONNX_DEPTH, _REBUILD, MODEL, MODEL_INT8, BundleError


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

