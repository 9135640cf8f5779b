"""Bundle schema 2 (fitted.recentred, fitted.distance_stats) and schema-1 bundles."""

import json
import shutil

import numpy as np
import pytest
from testkit import edit_pipeline

from edge.bundle import SCHEMA_VERSION, SUPPORTED_SCHEMAS, BundleError, load_bundle
from edge.cli import main as edge_main
from export.predict import predict_angles
from export.recordings import read_recording


@pytest.fixture
def bundle_dir(tiny_bundle, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle / "bundle", dst)
    return dst


def to_schema1(p):
    """pipeline.json as a schema-1 bundle had it: no recentred, no distance_stats."""
    p["schema_version"] = 1
    del p["fitted"]["recentred"]
    del p["fitted"]["distance_stats"]


def test_new_bundles_are_schema2_with_the_new_keys(tiny_bundle):
    assert SCHEMA_VERSION == 2 and SUPPORTED_SCHEMAS == (1, 2)
    p = json.loads((tiny_bundle / "bundle" / "pipeline.json").read_text())
    assert p["schema_version"] == 2
    assert p["fitted"]["recentred"] is True
    stats = np.asarray(p["fitted"]["distance_stats"])
    assert stats.shape == (3, 2) and np.all(stats[:, 1] > 0)
    b = load_bundle(tiny_bundle / "bundle")
    assert b.state.recentred and np.array_equal(b.state.distance_stats, stats)


def test_schema1_bundle_loads_and_runs_as_before(tiny_bundle, bundle_dir):
    edit_pipeline(bundle_dir, to_schema1)
    old = load_bundle(bundle_dir)
    assert old.state.recentred is False and old.state.distance_stats is None
    assert edge_main(["check", "--bundle", str(bundle_dir)]) == 0
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    t1, a1 = predict_angles(old, rec)
    t2, a2 = predict_angles(load_bundle(tiny_bundle / "bundle"), rec)
    assert np.array_equal(t1, t2) and np.array_equal(a1, a2)


def _set_fitted(key, value):
    def fn(p):
        p["fitted"][key] = value
    return fn


def _drop_fitted(key):
    def fn(p):
        del p["fitted"][key]
    return fn


def _stats(value):
    def fn(p):
        s = p["fitted"]["distance_stats"]
        s[1] = list(value)
    return fn


def _schema1_with(key):
    def fn(p):
        p["schema_version"] = 1
        p["fitted"].pop("recentred" if key == "distance_stats" else "distance_stats")
    return fn


BAD = [
    ("recentred-string", _set_fitted("recentred", "yes"),
     r"fitted\.recentred must be true or false, got the string 'yes'"),
    ("recentred-int", _set_fitted("recentred", 1),
     r"fitted\.recentred must be true or false, got the integer 1"),
    ("recentred-null", _set_fitted("recentred", None),
     r"fitted\.recentred must be true or false, got null"),
    ("recentred-missing", _drop_fitted("recentred"), r"fitted\.recentred is missing"),
    ("stats-missing", _drop_fitted("distance_stats"), r"fitted\.distance_stats is missing"),
    ("stats-not-list", _set_fitted("distance_stats", 1.5),
     r"fitted\.distance_stats must be a list"),
    ("stats-short", _set_fitted("distance_stats", [[0.0, 1.0]]),
     r"fitted\.distance_stats has 1 entries, expected 3"),
    ("stats-three", _stats([0.0, 1.0, 2.0]), r"fitted\.distance_stats\[1\] has 3 entries"),
    ("stats-zero-std", _stats([0.0, 0.0]), r"fitted\.distance_stats\[1\]\[1\] = 0 is out"),
    ("stats-negative-std", _stats([0.0, -1.0]), r"fitted\.distance_stats\[1\]\[1\] = -1"),
    ("stats-huge-mean", _stats([1e9, 1.0]), r"fitted\.distance_stats\[1\]\[0\] = 1e\+09"),
    ("stats-bool", _stats([True, 1.0]), r"fitted\.distance_stats\[1\]\[0\] must be a number"),
    ("schema1-recentred", _schema1_with("recentred"),
     r"fitted\.recentred is a schema-2 key in a schema_version 1 pipeline"),
    ("schema1-stats", _schema1_with("distance_stats"),
     r"fitted\.distance_stats is a schema-2 key"),
]


@pytest.mark.parametrize("mutate,msg", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_schema2_keys_refused_naming_them(bundle_dir, mutate, msg):
    edit_pipeline(bundle_dir, mutate)
    with pytest.raises(BundleError, match=msg) as info:
        load_bundle(bundle_dir)
    assert "re-export" in str(info.value)  # the fix


def test_null_distance_stats_accepted(bundle_dir):
    edit_pipeline(bundle_dir, _set_fitted("distance_stats", None))
    b = load_bundle(bundle_dir)
    assert b.state.distance_stats is None and b.state.recentred


def test_check_refuses_bad_key_in_one_line(bundle_dir, capsys):
    edit_pipeline(bundle_dir, _set_fitted("recentred", "yes"))
    assert edge_main(["check", "--bundle", str(bundle_dir)]) == 1
    err = capsys.readouterr().err.strip()
    assert "fitted.recentred" in err and "\n" not in err and "Traceback" not in err


def test_run_from_before_schema2_bundles_as_not_recentred(tiny_bundle, tmp_path):
    from export.bundle_writer import write_bundle

    run = tmp_path / "run"
    shutil.copytree(tiny_bundle / "run", run)
    doc = json.loads((run / "run.json").read_text())
    for key in ("recentred", "distance_stats"):
        del doc["fitted"][key]
    (run / "run.json").write_text(json.dumps(doc))
    b = load_bundle(write_bundle(run, tmp_path / "bundle"))
    assert b.pipeline["schema_version"] == 2
    assert b.pipeline["fitted"]["recentred"] is False
    assert b.pipeline["fitted"]["distance_stats"] is None
