"""The one hop/step rule (FeatureSpec.allows_step / allowed_steps) and its three callers:
the features' own check (FeatureSpec.check_step), the live rate (edge.pipeline.step_for_rate,
``trr-edge replay --rate`` and the daemon's ``rate_hz``) and ``trr-export predict --step``
(export.predict.check_step) accept exactly what the rule accepts."""

import numpy as np
import pytest

from edge.errors import UserError
from edge.features import MIN_LIVE_STEP, FeatureSpec, SequenceBuffer, window_ends
from edge.pipeline import step_for_rate
from export.predict import check_step as predict_check_step

HOPS = (50, 200, 12, 7, 1)


@pytest.fixture(scope="module", params=HOPS)
def spec(request):
    return FeatureSpec.design("simplified", fs=500.0, window=150, hop=request.param)


def test_the_rule_is_the_positive_divisors_of_the_hop_above_a_floor(spec):
    for minimum in (1, MIN_LIVE_STEP):
        want = [d for d in range(spec.hop, 0, -1) if spec.hop % d == 0 and d >= minimum]
        assert spec.allowed_steps(minimum) == want
        for step in range(-2, spec.hop + 3):
            assert spec.allows_step(step, minimum) == (step in want)


def test_the_defaults_at_500_hz():
    spec = FeatureSpec.design("simplified")
    assert spec.allowed_steps() == [50, 25, 10, 5, 2, 1]
    assert spec.allowed_steps(MIN_LIVE_STEP) == [50, 25, 10]


def test_the_features_accept_exactly_the_rule(spec):
    assert spec.check_step(None) == spec.hop
    for step in range(-2, spec.hop + 3):
        if spec.allows_step(step):
            assert spec.check_step(step) == step
            assert SequenceBuffer(spec, step).step == step
            assert window_ends(spec, 400, step)[:2].tolist() == [149, 149 + step]
        else:
            with pytest.raises(ValueError, match="positive divisor of the hop"):
                spec.check_step(step)
            with pytest.raises(ValueError, match="positive divisor of the hop"):
                window_ends(spec, 400, step)


def test_predict_step_accepts_exactly_the_rule(spec):
    predict_check_step(spec, None)
    listed = ", ".join(str(d) for d in spec.allowed_steps())
    for step in range(-2, spec.hop + 3):
        if spec.allows_step(step):
            predict_check_step(spec, step)
        else:
            with pytest.raises(UserError, match=f"use one of {listed}$"):
                predict_check_step(spec, step)


def test_a_live_rate_accepts_exactly_the_rule_with_its_floor(spec):
    rates = ", ".join(f"{spec.fs / d:g}" for d in spec.allowed_steps(MIN_LIVE_STEP))
    for step in range(1, spec.hop + 3):
        rate = spec.fs / step
        if spec.allows_step(step, MIN_LIVE_STEP):
            assert step_for_rate(spec, rate) == step
        else:
            with pytest.raises(UserError, match=f"use one of {rates} Hz"):
                step_for_rate(spec, rate)


@pytest.mark.parametrize("rate", [7.0, 12.5, 33.0, float(np.pi)])
def test_a_rate_that_is_no_whole_number_of_samples_is_refused(rate):
    with pytest.raises(UserError, match="10, 20, 50 Hz"):
        step_for_rate(FeatureSpec.design("simplified"), rate)


def test_the_live_floor_is_the_one_difference_between_the_callers():
    # offline a prediction every 5 samples is fine; live, 100 Hz (every 5 samples) is not
    spec = FeatureSpec.design("simplified")
    predict_check_step(spec, 5)
    assert spec.check_step(5) == 5
    with pytest.raises(UserError, match="rate 100 Hz is not available"):
        step_for_rate(spec, 100.0)
