"""The bundle: the only contract between the workstation and the device.

A bundle is a directory::

    model.onnx        input "features" float32 [batch, seq_len, F] -> "angles" float32
                      [batch, n_joints] in degrees
    model.int8.onnx   optional dynamically quantised model
    network.npz       optional: the network's weights for the learner (never run here)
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
  is finite and within the bounds of ``docs/bundle.md`` (the ``MAX_*`` constants of
  :mod:`edge.bundle.schema`); filters are stable; references are symmetric positive
  definite with consistent inverse square roots; z-score deviations are positive; joint
  limits are ordered; and the shapes agree with each other and with the models' declared
  input and output.

The manifest's ``int8`` entry (present with a quantised model) records how much the int8
model differs from the float one, per platform (:func:`int8_deltas`, :class:`Int8Delta`):
the integer kernels differ between instruction sets.

No pickle is ever loaded.  See ``docs/bundle.md``.

The parts, each importing only the ones before it:

- :mod:`edge.bundle.schema` — file names, bounds, :class:`BundleError` (a leaf);
- :mod:`edge.bundle.files` — safe opening, bounded reading, hashing, JSON decoding;
- :mod:`edge.bundle.manifest` — the manifest's verification and writing, the int8 deltas;
- :mod:`edge.bundle.onnx_wire` — the ONNX wire reader and the models' structure check;
- :mod:`edge.bundle.checks` — typed access to pipeline.json and the checks of single parts;
- :mod:`edge.bundle.spec` — :func:`validate_pipeline` and :class:`Joints`;
- :mod:`edge.bundle.load` — :func:`load_bundle` and :class:`Bundle`;
- :mod:`edge.bundle.deploy` — the atomic deploy of ``trr-edge deploy`` (imported on use,
  not re-exported here).

This package re-exports the parts' public names, so ``from edge.bundle import X`` keeps
working.
"""

from edge.bundle.files import parse_json, sha256_file
from edge.bundle.load import Bundle, load_bundle
from edge.bundle.manifest import Int8Delta, int8_deltas, verify_manifest, write_manifest
from edge.bundle.onnx_wire import OnnxInfo, inspect_onnx
from edge.bundle.schema import (
    INPUT_NAME,
    INVSQRT_TOL,
    MANIFEST,
    MAX_BANDS,
    MAX_CHANNELS,
    MAX_CONTEXT_S,
    MAX_FS_HZ,
    MAX_JOINTS,
    MAX_LOG_DISTANCE,
    MAX_MANIFEST_BYTES,
    MAX_PIPELINE_BYTES,
    MAX_REFERENCE_CONDITION,
    MAX_SEQ_LEN,
    MAX_SOS_GAIN,
    MAX_SOS_SECTIONS,
    MAX_WINDOW_S,
    MIN_STD,
    MODEL,
    MODEL_INT8,
    NETWORK,
    OUTPUT_NAME,
    PIPELINE,
    SCHEMA2_FITTED,
    SCHEMA_VERSION,
    STABILITY_MARGIN,
    SUPPORTED_SCHEMAS,
    SYMMETRY_RTOL,
    ZSCORE_MODES,
    BundleError,
)
from edge.bundle.spec import Joints, validate_pipeline

__all__ = [
    "INPUT_NAME",
    "INVSQRT_TOL",
    "MANIFEST",
    "MAX_BANDS",
    "MAX_CHANNELS",
    "MAX_CONTEXT_S",
    "MAX_FS_HZ",
    "MAX_JOINTS",
    "MAX_LOG_DISTANCE",
    "MAX_MANIFEST_BYTES",
    "MAX_PIPELINE_BYTES",
    "MAX_REFERENCE_CONDITION",
    "MAX_SEQ_LEN",
    "MAX_SOS_GAIN",
    "MAX_SOS_SECTIONS",
    "MAX_WINDOW_S",
    "MIN_STD",
    "MODEL",
    "MODEL_INT8",
    "NETWORK",
    "OUTPUT_NAME",
    "PIPELINE",
    "SCHEMA2_FITTED",
    "SCHEMA_VERSION",
    "STABILITY_MARGIN",
    "SUPPORTED_SCHEMAS",
    "SYMMETRY_RTOL",
    "ZSCORE_MODES",
    "Bundle",
    "BundleError",
    "Int8Delta",
    "Joints",
    "OnnxInfo",
    "inspect_onnx",
    "int8_deltas",
    "load_bundle",
    "parse_json",
    "sha256_file",
    "validate_pipeline",
    "verify_manifest",
    "write_manifest",
]
