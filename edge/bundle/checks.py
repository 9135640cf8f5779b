"""The checks of single parts of pipeline.json, each failure naming the dotted key.

:class:`_Checker` gives typed access to the parsed document (objects, integers, finite
numbers in bounds, strings, finite float arrays of a shape); the functions check one part
each: second-order sections (stable, bounded), reference matrices (symmetric positive
definite, consistent inverse square roots), schema 2's fitted keys, and a model's declared
input and output shapes.  :func:`~edge.bundle.spec.validate_pipeline` puts them together.
"""

import math

import numpy as np

from edge.bundle.schema import (
    _REBUILD,
    INPUT_NAME,
    INVSQRT_TOL,
    MAX_LOG_DISTANCE,
    MAX_REFERENCE_CONDITION,
    MAX_SOS_GAIN,
    OUTPUT_NAME,
    SCHEMA2_FITTED,
    STABILITY_MARGIN,
    SYMMETRY_RTOL,
    BundleError,
    _kind,
    _short,
)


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

