"""The floor benchmark: an end-to-end run on tiny settings, its refusals, its arithmetic.

No wall-clock speed is asserted: the machine running the tests is not the one benchmarked.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.floor import (
    before_features,
    check_tree,
    feature_flops,
    floor_estimate,
    load_before,
    main,
    model_flops,
)
from benchmarks.floor.features import our_features
from edge.bundle import load_bundle
from edge.errors import UserError
from edge.features import FeatureSpec
from edge.model import Model
from edge.synthetic import synthetic_recording

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tiny_bundle, tmp_path_factory):
    """One small run of the whole module: every phase, one daemon run."""
    out = tmp_path_factory.mktemp("floor") / "out"
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.floor", "--bundle", str(tiny_bundle / "bundle"),
         "--out", str(out), "--hops", "3", "--rounds", "1", "--inference-runs", "2",
         "--sleep-hops", "1", "--daemon-seconds", "2.5", "--rates", "50",
         "--sources", "playback", "--adaptations", "adapted"], cwd=ROOT,
        capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return out, json.loads((out / "results.json").read_text())


def test_runs_end_to_end_and_writes_its_files(run):
    out, res = run
    assert sorted(p.name for p in out.iterdir()) == ["profile_features.txt", "report.md",
                                                     "results.json"]
    f = res["features"]
    for cond in ("alone", "interleaved", "after_sleep"):
        assert f[cond]["ours"]["n"] > 0 and f[cond]["ours"]["p50"] > 0
    assert f["alone"]["authors"]["n"] == 3 and f["interleaved"]["authors"]["n"] == 3
    assert res["profile"]["top"]
    inf = res["inference"]
    assert "Model.predict_one (device: I/O binding)" in inf["variants"]
    assert all(v["p50"] > 0 for v in inf["variants"].values())
    assert inf["int8"]["sequences"] > 0 and inf["int8"]["max_abs_deg"] >= 0
    (d,) = res["daemon"]["runs"]
    assert d["source"] == "playback" and d["rate_hz"] == 50 and d["predictions"] > 0
    # the adapted steady state: measured from a second after the switch
    assert d["adaptation"] == "adapted" and d["arguments"] == ["--adapt", "5"]
    assert d["settle_s"] == 6.0 and d["predictions"] > 50 * 6.0
    assert d["first_prediction_s"] > d["first_prediction_overhead_s"] > 0
    assert "scipy.signal" not in d["at_first_prediction"]["watched_present"]
    # what the SDK's playback board costs by itself, apart from the daemon
    assert set(res["daemon"]["source_alone_cpu_percent"]) == {
        "playback board, never read (the SDK's thread)", "playback, ours"}
    (paced,) = res["daemon"]["paced_pipeline"]
    assert paced["rate_hz"] == 50 and paced["predictions"] > 0 and paced["cpu_percent"] > 0
    assert paced["adaptation"] == "adapted" and paced["adapt"] == "adapted"
    e = res["floor"]["estimate"]
    assert e["floor_ms"] == pytest.approx(e["features_floor_ms"] + e["inference_floor_ms"])
    report = (out / "report.md").read_text()
    for heading in ("## Features", "### What remains", "## Inference", "## The daemon",
                    "## The compute floor"):
        assert heading in report
    assert "interleaved" in report and "alone" in report


def test_refuses_an_existing_output_without_force(tmp_path, tiny_bundle, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["--bundle", str(tiny_bundle / "bundle"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "keep.txt" in err and "--force" in err and "\n" == err[-1] and err.count("\n") == 1
    assert (out / "keep.txt").read_text() == "mine"


def test_a_before_tree_without_edge_is_a_clear_error(tmp_path, tiny_bundle, capsys):
    assert main(["--bundle", str(tiny_bundle / "bundle"), "--out", str(tmp_path / "o"),
                 "--before", str(tmp_path)]) == 1
    assert "edge/features.py" in capsys.readouterr().err


def test_an_older_tree_imports_under_its_own_name(tmp_path):
    pkg = tmp_path / "edge"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "errors.py").write_text("WHERE = 'old tree'\n")
    (pkg / "features.py").write_text("from edge.errors import WHERE\nimport edge.errors\n")
    old = load_before(tmp_path, alias="edge_old_tree_test")
    import importlib

    features = importlib.import_module(f"{old.__name__}.features")
    assert features.WHERE == "old tree"
    assert features.edge_old_tree_test.errors.__file__ == str(pkg / "errors.py")
    import edge.errors

    assert not hasattr(edge.errors, "WHERE")  # the current package is untouched


def test_a_tree_with_the_features_as_a_package_is_accepted(tmp_path):
    module_tree, package_tree = tmp_path / "module", tmp_path / "package"
    (module_tree / "edge").mkdir(parents=True)
    (module_tree / "edge" / "features.py").write_text("")
    (package_tree / "edge" / "features").mkdir(parents=True)
    (package_tree / "edge" / "features" / "__init__.py").write_text("")
    assert check_tree(module_tree) == module_tree
    assert check_tree(package_tree) == package_tree
    (tmp_path / "empty" / "edge" / "features").mkdir(parents=True)  # a directory, no package
    with pytest.raises(UserError, match="edge/features.py"):
        check_tree(tmp_path / "empty")


def test_an_older_tree_with_a_features_package_imports_under_its_own_name(tmp_path):
    pkg = tmp_path / "edge"
    (pkg / "features").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "core.py").write_text("WHERE = 'old core'\n")
    (pkg / "features" / "__init__.py").write_text(
        "from edge.features.stream import StreamingFeatures\nfrom .spec import HOP\n")
    (pkg / "features" / "spec.py").write_text("HOP = 50\n")
    (pkg / "features" / "stream.py").write_text(
        "from edge.core import WHERE\nfrom edge.features.spec import HOP\n\n\n"
        "class StreamingFeatures:\n    where, hop = WHERE, HOP\n")
    old = load_before(tmp_path, alias="edge_old_package_test")
    import importlib

    features = importlib.import_module(f"{old.__name__}.features")
    assert features.StreamingFeatures.where == "old core" and features.HOP == 50
    assert features.StreamingFeatures.__module__ == "edge_old_package_test.features.stream"
    assert features.__file__ == str(pkg / "features" / "__init__.py")
    import edge.features

    assert edge.features.__file__ != features.__file__  # the current package is untouched


def test_this_tree_runs_as_a_before_tree(tiny_bundle):
    # whichever layout edge/features has here, the --before path loads it and steps as ours
    bundle = load_bundle(tiny_bundle / "bundle")
    hop = bundle.spec.hop
    before = before_features(check_tree(ROOT), tiny_bundle / "bundle", hop,
                             alias="edge_this_tree_test")
    assert type(before).__module__.startswith("edge_this_tree_test.features")
    ours = our_features(bundle, Model(bundle), hop)
    emg = synthetic_recording(seed=3, subject=1, minutes=0.1)[0]
    made = [(before.push(emg[:, i : i + hop]), ours.push(emg[:, i : i + hop]))
            for i in range(0, 40 * hop, hop)]
    assert [b for b, _ in made] == [o for _, o in made] and sum(o for _, o in made) > 0


def small_spec():
    one = np.array([[1.0, 0.5, 0.25, 1.0, 0.1, 0.0]])  # one stable section
    return FeatureSpec(fs=100.0, n_channels=2, window=4, hop=2, seq_len=3, bands=((10, 20),),
                       preprocess_sos=one, band_sos=(one,))


def test_feature_flops_match_a_hand_count():
    # 2 channels, 1 band, one preprocessing and one band section, window 4, a step of 2
    # (two blocks of 2 per window); the upper triangle has 3 entries
    got = feature_flops(small_spec())
    want = {
        "filters": 9 * 2 * 2 * 2,  # 9 per section, sample and channel: 2 sections x 2 x 2
        "z-score": 2 * 2 * 2,  # subtract and divide per sample and channel
        "block sums": 2 * (2 * 3 + 2),  # per sample: 3 products+sums, 2 sums of x
        "window from blocks": 1 * (3 + 2) + 4 * 3,  # add the other block; centre 3 entries
        "OAS": 3 * 4 + 2 * 2 + 10,
        "whitening": 4 * 8,  # two 2x2 products, 2 c³ each
        "eigendecomposition": 9 * 8,
        "logarithm": 2 * 2,  # floor and log per eigenvalue
        "V log(λ) Vᵀ": 4 + 4 * 3,  # V diag: c²; 3 entries of length-2 dots: c² (c + 1)
        "vector": 3,
    }
    want["total"] = sum(want.values())
    assert got == want
    assert want["total"] == 266


def test_model_flops_match_a_hand_count():
    nodes = [
        {"op": "Sub", "inputs": [[1, 3, 4], [4]], "outputs": [[1, 3, 4]]},  # 12
        {"op": "MatMul", "inputs": [[1, 3, 4]], "outputs": [[1, 3, 5]]},  # 2 x 4 x 15
        {"op": "GRU", "inputs": [[3, 1, 5], [1, 12]], "outputs": [[3, 1, 1, 2], [1, 1, 2]]},
        {"op": "Gemm", "inputs": [[1, 2]], "outputs": [[1, 6]]},  # 2 x 2 x 6 + 6
        {"op": "Shape", "inputs": [[1, 3, 2]], "outputs": [[3]]},
    ]
    got = model_flops(nodes)
    # the GRU: 3 steps, batch 1, H = 2, I = 5: 2 x 3H (I + H) + 16 H per step
    assert got == {"Sub": 12, "MatMul": 120, "GRU": 3 * (2 * 6 * 7 + 32), "Gemm": 30,
                   "Shape": 0, "total": 12 + 120 + 348 + 30}


def test_floor_estimate_divides_by_the_rates():
    e = floor_estimate({"total": 2_000_000}, {"total": 30_000_000},
                       {"float64": 20.0, "float32": 50.0},
                       {"features_ms": 0.5, "inference_ms": 1.2})
    assert e["features_floor_ms"] == pytest.approx(0.1)  # 2e6 / 20e9 s
    assert e["inference_floor_ms"] == pytest.approx(0.6)
    assert e["features_times_floor"] == pytest.approx(5.0)
    assert e["times_floor"] == pytest.approx(1.7 / 0.7)
