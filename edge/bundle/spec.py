"""The meaning of pipeline.json: the feature spec, fitted state and joints the device runs.

:func:`validate_pipeline` checks every number of the parsed document (type, finite, within
the bounds of ``docs/bundle.md``), that the parts agree with each other and with the models'
declared input and output, and returns ``(FeatureSpec, FeatureState, Joints)``.
:class:`Joints` holds the joint names in bundle order, their units and limits (clamped into
the physical range of their angle convention).
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.bundle.checks import (
    _check_model_io,
    _check_references,
    _check_schema2_fitted,
    _check_sos,
    _Checker,
)
from edge.bundle.schema import (
    _REBUILD,
    INPUT_NAME,
    MAX_BANDS,
    MAX_CHANNELS,
    MAX_CONTEXT_S,
    MAX_FS_HZ,
    MAX_JOINTS,
    MAX_SEQ_LEN,
    MAX_SOS_SECTIONS,
    MAX_WINDOW_S,
    MIN_STD,
    OUTPUT_NAME,
    SUPPORTED_SCHEMAS,
    ZSCORE_MODES,
    BundleError,
    _kind,
)
from edge.core.tangent import n_tangent
from edge.features import FeatureSpec, FeatureState
from edge.joints import CONVENTIONS, convention_of, physical_limits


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
    population = training.get("population")
    if population is not None and not (
            isinstance(population, dict) and type(population.get("people")) is list
            and all(isinstance(s, str) for s in population["people"])
            and population.get("count") == len(population["people"])):
        c.fail("training.population", "must be {\"people\": [names], \"count\": their number}")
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

