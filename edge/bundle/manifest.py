"""The manifest: every file of the bundle with its size and sha256, and the int8 deltas.

:func:`_verify` (behind :func:`verify_manifest` and :func:`~edge.bundle.load.load_bundle`)
checks ``manifest.json`` and every file it lists and hands back the bytes of pipeline.json
and the models that were hashed, so what is parsed later is exactly what was verified.
:func:`write_manifest` is the writer's side.  The manifest's ``int8`` entry records how much
the int8 model differs from the float one, per platform (:func:`int8_deltas`,
:class:`Int8Delta`); a manifest of an older writer, with one difference measured on the
workstation, still loads (as one delta of an unknown platform).
"""

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from edge.bundle.files import _hash_inside, _open_inside, _read_inside, parse_json, sha256_file
from edge.bundle.schema import (
    _HASHED_IN_MEMORY,
    _HEX,
    _REBUILD,
    _REBUILD_INT8,
    MANIFEST,
    MAX_MANIFEST_BYTES,
    MAX_PIPELINE_BYTES,
    MODEL,
    PIPELINE,
    SCHEMA_VERSION,
    BundleError,
    _kind,
    _short,
)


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
