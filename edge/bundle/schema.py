"""The bundle's fixed names, bounds and error: what every other part of the package shares.

The file names and the model's input and output names are the layout of ``docs/bundle.md``;
the ``MAX_*`` bounds are the limits that document lists (a corrupt value must not exhaust a
Pi's memory).  :class:`BundleError` is the one error the package raises for a bundle that
cannot be used; ``_kind`` and ``_short`` describe a JSON value in its messages.  A leaf: it
imports nothing of the package.
"""

from edge.errors import UserError

SCHEMA_VERSION = 2
SUPPORTED_SCHEMAS = (1, 2)
#: Keys of ``fitted`` that schema 2 adds (required there; a schema-1 pipeline has none).
SCHEMA2_FITTED = ("recentred", "distance_stats")
MANIFEST = "manifest.json"
PIPELINE = "pipeline.json"
MODEL = "model.onnx"
MODEL_INT8 = "model.int8.onnx"
#: Optional: the network's weights (float32 arrays, no pickle) for the learner to fine-tune;
#: the device runs only the ONNX model and never reads it.
NETWORK = "network.npz"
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
_REBUILD = "re-export it with 'trr-export bundle --run RUN --out DIR'"
_REBUILD_INT8 = "re-export it with 'trr-export bundle --run RUN --out DIR --int8'"


class BundleError(UserError):
    """A bundle that cannot be used; the message names the problem."""



def _short(v):
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _kind(v):
    if v is None:
        return "null"
    return {bool: "a boolean", str: f"the string {_short(v)}", list: "a list",
            dict: "an object", int: f"the integer {_short(v)}",
            float: f"the number {_short(v)}"}.get(type(v), type(v).__name__)

