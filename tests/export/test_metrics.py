"""The error metrics (export.metrics): one definition, shared by predict and the evaluation."""

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import export.metrics
from export.metrics import metrics


def test_perfect_predictions_score_zero():
    y = np.random.default_rng(0).normal(size=(50, 3)) * 20
    m = metrics(y.copy(), y)
    assert set(m) == {"nmse", "mae"}
    assert m["nmse"].shape == m["mae"].shape == (3,)
    np.testing.assert_array_equal(m["nmse"], 0.0)
    np.testing.assert_array_equal(m["mae"], 0.0)


def test_nmse_is_the_mse_over_the_variance_of_the_recorded_angles():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(200, 2)) * [10.0, 3.0]
    pred = y + rng.normal(size=y.shape)
    m = metrics(pred, y)
    np.testing.assert_allclose(m["nmse"], ((pred - y) ** 2).mean(0) / y.var(0))
    np.testing.assert_allclose(m["mae"], np.abs(pred - y).mean(0))
    # predicting the mean of each joint scores an NMSE of 1
    np.testing.assert_allclose(metrics(np.broadcast_to(y.mean(0), y.shape), y)["nmse"], 1.0)


def test_a_joint_that_never_moves_gives_a_finite_nmse():
    y = np.zeros((10, 1))
    m = metrics(np.ones((10, 1)), y)
    assert np.isfinite(m["nmse"]).all()
    assert m["nmse"][0] == pytest.approx(1e12)
    assert m["mae"][0] == 1.0


def test_predict_and_the_evaluation_use_the_one_definition():
    import export.evaluate
    import export.evaluation.report
    import export.predict

    assert export.predict.metrics is metrics
    assert export.evaluate.metrics is metrics
    assert export.evaluation.report.metrics is metrics


def test_the_metrics_module_is_a_leaf():
    tree = ast.parse(Path(export.metrics.__file__).read_text())
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    imported += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert imported == ["numpy"]


def test_predict_imports_neither_the_evaluation_nor_torch():
    code = ("import sys, export.predict; "
            "print(sorted(m for m in ('torch', 'export.evaluate', 'export.train') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stderr
