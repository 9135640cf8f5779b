"""Tests for firmware_bridge.safety.JointGuard."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from firmware_bridge.safety import JointGuard

N = 15


def make_guard(speed=100.0, silence_s=0.25):
    return JointGuard(
        lower_deg=np.full(N, 60.0),
        upper_deg=np.full(N, 185.0),
        max_speed_dps=speed,
        safe_pose_deg=np.full(N, 175.0),
        silence_s=silence_s,
    )


def test_first_output_moves_from_the_safe_pose():
    g = make_guard(speed=100.0)
    req = np.linspace(0.0, 250.0, N)
    out = g.apply(req, 10.0)
    # the safe pose (175) moved towards the clamped request by at most 100 deg/s * 0.1 s
    np.testing.assert_allclose(out, np.clip(np.clip(req, 60.0, 185.0), 165.0, 185.0))


def settle(g, pose, until=0.0, dt=0.1, steps=200):
    """Bring the guard to ``pose`` at its speed limit, the last output at ``until``."""
    for k in range(steps, -1, -1):
        out = g.apply(np.full(N, pose), until - k * dt)
    assert np.allclose(out, pose)


def test_rate_limit_relative_to_last_output():
    g = make_guard(speed=100.0)
    settle(g, 100.0)
    np.testing.assert_allclose(g.apply(np.full(N, 180.0), 0.1), 110.0)  # 10 deg allowed
    np.testing.assert_allclose(g.apply(np.full(N, 60.0), 0.2), 100.0)  # 10 deg, downwards
    np.testing.assert_allclose(g.apply(np.full(N, 95.0), 0.3), 95.0)  # within reach


def test_per_joint_speed_and_non_monotonic_time():
    speed = np.arange(1, N + 1, dtype=float) * 10.0
    g = make_guard(speed=speed)
    settle(g, 100.0, until=1.0, steps=1000)
    out = g.apply(np.full(N, 185.0), 1.1).copy()
    np.testing.assert_allclose(out, np.minimum(100.0 + speed * 0.1, 185.0))
    np.testing.assert_allclose(g.apply(np.full(N, 60.0), 1.1), out)  # same time: no motion
    np.testing.assert_allclose(g.apply(np.full(N, 60.0), 1.0), out)  # time went backwards


def test_nonfinite_inputs_hold_previous_output():
    g = make_guard(speed=np.inf)
    first = np.full(N, 120.0)
    first[0] = np.nan  # before any output: the safe pose value
    out = g.apply(first, 0.0).copy()
    assert out[0] == 175.0 and np.all(out[1:] == 120.0)
    req = np.full(N, 121.0)
    req[3] = np.inf
    req[4] = -np.inf
    out = g.apply(req, 0.1)
    assert out[3] == 120.0 and out[4] == 120.0 and out[5] == 121.0
    assert g.nonfinite_count == 3


def test_out_parameter_and_input_untouched():
    g = make_guard()
    req = np.full(N, 500.0)
    buf = np.empty(N)
    assert g.apply(req, 0.0, out=buf) is buf
    assert np.all(req == 500.0)
    assert g.apply(req, 0.1) is g.apply(req, 0.2)  # the guard's own buffer, reused


@settings(max_examples=100)
@given(
    arrays(np.float64, (20, N), elements=st.floats(-1e4, 1e4)),
    st.lists(st.floats(0.0, 0.5), min_size=20, max_size=20),
)
def test_property_outputs_within_limits_and_speed(requests, dts):
    """Each output is within the limits and within the speed limit of where the hand is: the
    previous output, or the safe pose first and after a silence of 0.25 s or more."""
    g = make_guard(speed=50.0)
    t = 0.0
    prev = None
    for req, dt in zip(requests, dts, strict=True):
        t += dt
        out = g.apply(req, t).copy()
        assert np.all(out >= 60.0) and np.all(out <= 185.0)
        origin = g.safe_pose_deg if prev is None or dt >= 0.25 else prev
        assert np.all(np.abs(out - origin) <= 50.0 * min(dt if prev is not None else 0.1,
                                                          0.1) + 1e-9)
        prev = out


def test_silence_and_safe_pose_due():
    g = make_guard(silence_s=0.25)
    assert g.silent(0.0)  # nothing received yet
    g.apply(np.full(N, 100.0), 10.0)
    assert not g.silent(10.2)
    assert g.time_to_silence(10.2) == pytest.approx(0.05)
    assert not g.safe_pose_due(10.2)
    assert g.silent(10.25)
    assert g.safe_pose_due(10.3)
    assert not g.safe_pose_due(10.4)  # once per silence
    assert g.in_safe_pose
    # resuming moves away from the safe pose at the speed limit, one step of at most 0.1 s
    np.testing.assert_allclose(g.apply(np.full(N, 100.0), 10.5), 175.0 - 100.0 * 0.1)
    assert not g.in_safe_pose
    assert not g.safe_pose_due(10.6)
    assert g.safe_pose_due(10.8)


def test_reset_forgets_history():
    g = make_guard(speed=1.0)
    g.apply(np.full(N, 100.0), 0.0)
    g.reset()  # the hand is taken to be at the safe pose again
    np.testing.assert_allclose(g.apply(np.full(N, 180.0), 0.1), 175.0 + 1.0 * 0.1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lower_deg": np.full(N, 200.0)}, "lower_deg > upper_deg at joints"),
        ({"upper_deg": np.full(N - 1, 200.0)}, "expected 15"),
        ({"max_speed_dps": 0.0}, "max_speed_dps must be > 0"),
        ({"max_speed_dps": np.nan}, "max_speed_dps must be > 0"),
        ({"safe_pose_deg": np.full(N, 10.0)}, "outside the joint limits"),
        ({"silence_s": 0.0}, "silence_s"),
        ({"lower_deg": np.full(N, np.nan)}, "finite"),
    ],
)
def test_constructor_errors_name_the_problem(kwargs, match):
    args = {
        "lower_deg": np.full(N, 60.0),
        "upper_deg": np.full(N, 185.0),
        "max_speed_dps": 100.0,
        "safe_pose_deg": np.full(N, 175.0),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        JointGuard(**args)


def test_apply_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"shape \(15,\)"):
        make_guard().apply(np.zeros(14), 0.0)
