import numpy as np
import pytest

from edge.guard import Guard, OneEuro


def test_clamp_to_limits():
    g = Guard(np.full(3, 90.0), np.full(3, 180.0), max_speed_dps=None)
    np.testing.assert_array_equal(g.apply(np.array([50.0, 120.0, 200.0]), 0.0),
                                  [90.0, 120.0, 180.0])


def test_speed_limit_binds_and_then_catches_up():
    g = Guard(np.zeros(2), np.full(2, 180.0), max_speed_dps=100.0, safe_pose=[0.0, 0.0])
    g.apply(np.array([0.0, 0.0]), 0.0)
    out = g.apply(np.array([90.0, 5.0]), 0.1).copy()
    np.testing.assert_allclose(out, [10.0, 5.0])
    for k in range(2, 20):
        out = g.apply(np.array([90.0, 5.0]), k * 0.1).copy()
    np.testing.assert_allclose(out, [90.0, 5.0])


def test_the_first_output_moves_from_the_safe_pose_at_the_speed_limit():
    g = Guard(np.zeros(1), np.full(1, 180.0), max_speed_dps=100.0)  # safe pose 180
    assert g.apply(np.array([0.0]), 50.0)[0] == pytest.approx(170.0)  # 100 deg/s * 0.1 s


def test_reset_puts_the_hand_at_the_safe_pose():
    g = Guard(np.zeros(1), np.full(1, 180.0), max_speed_dps=10.0)
    for k in range(200):
        g.apply(np.array([0.0]), k * 0.1)
    assert g.apply(np.array([0.0]), 20.0)[0] == 0.0
    g.reset()
    assert g.apply(np.array([0.0]), 20.1)[0] == pytest.approx(179.0)


@pytest.mark.parametrize("smoothing", [None, "one_euro"])
def test_after_a_silence_the_guard_ramps_from_the_safe_pose(smoothing):
    """A gap of the failsafe timeout or more: the hand's writer sent the safe pose by itself,
    so the next output starts there and moves at the speed limit; the hand tracks again."""
    f = OneEuro(1, 1.0, 0.4) if smoothing else None
    g = Guard(np.zeros(1), np.full(1, 180.0), max_speed_dps=100.0, smoothing=f)
    t = 0.0
    for _ in range(100):
        out = g.apply(np.array([60.0]), t)[0]
        t += 0.02
    assert out == pytest.approx(60.0, abs=0.5)
    t += 0.6  # no prediction for 0.6 s: a NaN burst, a stall, a reload
    ramp = []
    for _ in range(100):
        ramp.append(g.apply(np.array([60.0]), t)[0])
        t += 0.02
    assert g.gaps == 1
    assert ramp[0] == pytest.approx(180.0 - 100.0 * 0.1)  # one step of at most max_step_s
    steps = np.diff([180.0, *ramp])
    assert np.all(np.abs(steps) <= 100.0 * 0.1 + 1e-9)
    assert np.all(np.abs(steps[1:]) <= 100.0 * 0.02 + 1e-9)
    assert ramp[-1] == pytest.approx(60.0, abs=0.5)  # following the model again


def test_a_guard_fed_two_clocks_refuses_instead_of_holding_forever():
    """The reload bug: the safe pose recorded on the monotonic clock (hours), predictions on
    the sample clock (seconds) -- the guard used to repeat the safe pose until the sample
    clock caught up."""
    g = Guard(np.zeros(1), np.full(1, 180.0), max_speed_dps=100.0)
    g.apply(np.array([60.0]), 10.0)
    g.hold(g.safe_pose, 86_400.0)
    with pytest.raises(ValueError, match="one clock"):
        g.apply(np.array([60.0]), 10.1)


def test_safe_pose_defaults_to_open_hand_within_limits():
    g = Guard(np.array([0.0, 100.0]), np.array([170.0, 190.0]))
    np.testing.assert_array_equal(g.safe_pose, [170.0, 180.0])
    assert g.safe_due(None, 0.0)
    assert not g.safe_due(1.0, 1.2) and g.safe_due(1.0, 1.25)


def test_one_euro_smooths_noise_and_follows_a_step():
    rng = np.random.default_rng(0)
    f = OneEuro(1, min_cutoff=1.0, beta=0.0)
    t = np.arange(200) / 50.0
    noisy = 100 + rng.normal(0, 5, 200)
    out = np.array([f(np.array([x]), ti)[0] for x, ti in zip(noisy, t, strict=True)])
    assert out[50:].std() < noisy[50:].std() / 2
    f2 = OneEuro(1, min_cutoff=1.0, beta=1.0)
    vals = [f2(np.array([0.0 if ti < 1 else 90.0]), ti)[0] for ti in t]
    assert vals[-1] == pytest.approx(90.0, abs=0.5)


def test_bad_limits():
    with pytest.raises(ValueError, match="lower_deg > upper_deg"):
        Guard(np.array([10.0]), np.array([5.0]))


@pytest.mark.parametrize("kw", [{"d_cutoff": 0}, {"min_cutoff": 0}, {"min_cutoff": float("nan")},
                                {"beta": -1}, {"d_cutoff": float("inf")}])
def test_one_euro_refuses_parameters_that_divide_by_zero(kw):
    from edge.guard import OneEuro

    with pytest.raises(ValueError, match="One-Euro"):
        OneEuro(15, **kw)
