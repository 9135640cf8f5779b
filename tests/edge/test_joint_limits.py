"""Joint limits stay inside the bundle's angle convention: interior angles are 0..180 deg, so
the training range +- 5 deg never lets the guard pass 185 (or -3)."""

import shutil

import numpy as np
import pytest
from testkit import edit_pipeline

from edge.bundle import BundleError, load_bundle
from edge.config import Config
from edge.daemon import make_guard
from edge.joints import CONVENTIONS, EMG2POSE_JOINT_NAMES, JOINT_NAMES, physical_limits


@pytest.fixture
def bundle_dir(tiny_bundle, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle / "bundle", dst)
    return dst


def widen(lo, hi, convention="keep"):
    def fn(p):
        n = len(p["joints"]["names"])
        p["joints"]["lower"] = [lo] * n
        p["joints"]["upper"] = [hi] * n
        if convention is None:
            p["joints"].pop("convention", None)
        elif convention != "keep":
            p["joints"]["convention"] = convention
    return fn


def test_interior_limits_are_clamped_to_0_180(bundle_dir):
    b = load_bundle(edit_pipeline(bundle_dir, widen(-3.0, 185.0, convention=None)))
    # a bundle without the field: its EMG-FK joint names say interior
    assert b.joints.convention == "interior"
    assert b.joints.lower.min() == 0.0 and b.joints.upper.max() == 180.0
    guard = make_guard(b, Config())
    out = guard.apply(np.full(b.n_joints, 190.0), 0.0)
    assert out.max() <= 180.0
    t = 0.0
    for _ in range(100):  # at the speed limit, down to the lower limit and no further
        t += 0.1
        out = guard.apply(np.full(b.n_joints, -20.0), t)
    assert out.min() == 0.0


def test_limits_inside_the_range_are_kept(bundle_dir):
    b = load_bundle(edit_pipeline(bundle_dir, widen(20.0, 170.0, convention="interior")))
    assert b.joints.lower.min() == 20.0 and b.joints.upper.max() == 170.0


@pytest.mark.parametrize("bad", ["degrees-ish", [1.0], 7, {"a": 1}])
def test_an_unknown_convention_is_refused(bundle_dir, bad):
    with pytest.raises(BundleError, match=r"joints.convention.*not a known convention.*interior"):
        load_bundle(edit_pipeline(bundle_dir, widen(0.0, 180.0, convention=bad)))


def test_limits_outside_the_whole_range_are_refused(bundle_dir):
    with pytest.raises(BundleError, match=r"joints.lower\[0\].*no angle inside"):
        load_bundle(edit_pipeline(bundle_dir, widen(181.0, 200.0, convention="interior")))


def test_physical_limits():
    lo, hi = physical_limits([-5.0, 10.0], [185.0, 90.0], "interior")
    np.testing.assert_array_equal(lo, [0.0, 10.0])
    np.testing.assert_array_equal(hi, [180.0, 90.0])
    # emg2pose angles are signed deviations: no physical clamp
    lo, hi = physical_limits([-40.0], [200.0], "emg2pose")
    assert (lo[0], hi[0]) == (-40.0, 200.0)
    assert CONVENTIONS["interior"] == (0.0, 180.0)
    assert len(JOINT_NAMES) == 15 and len(EMG2POSE_JOINT_NAMES) == 20


def test_a_trained_bundle_declares_interior_and_stays_inside(tiny_bundle):
    import json

    joints = json.loads((tiny_bundle / "bundle" / "pipeline.json").read_text())["joints"]
    assert joints["convention"] == "interior"
    assert min(joints["lower"]) >= 0.0 and max(joints["upper"]) <= 180.0
    run = json.loads((tiny_bundle / "run" / "run.json").read_text())["joints"]
    assert run["convention"] == "interior" and max(run["upper"]) <= 180.0
