"""The Pi 5 benchmark: a smoke run of the script, and the authors' loop against their method.

No wall-clock speed is asserted: the machine running the tests is not the one benchmarked.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import linalg, signal

from benchmarks.authors_loop import BUFFER, AuthorsLoop, AuthorsTDFLoop, vectorised_step
from benchmarks.models import StreamingRawPath, StreamingTDFPath
from benchmarks.report import NO_SENSOR, speedups, temperature_figure
from edge.bundle import load_bundle
from edge.features import FeatureSpec, StreamingFeatures, fit_state
from edge.rawemg import fit_raw_scale, raw_sequences
from edge.synthetic import synthetic_recording
from edge.tdf import fit_tdf_scale, tdf_features

ROOT = Path(__file__).resolve().parents[2]
MODELS = ("trr", "trr-simplified", "mlp-tdf")
BASELINES = ("crnn-raw", "crnn-envelope", "vemg2pose")  # no authors' loop
SUMMARY_KEYS = ("mean", "std", "p50", "p99")
PNG = b"\x89PNG\r\n\x1a\n"


def bench(*args):
    return subprocess.run([sys.executable, "-m", "benchmarks.pi5", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def smoke(tiny_bundle, tmp_path_factory):
    """One small run of the whole script on the tiny bundle (all three rows)."""
    out = tmp_path_factory.mktemp("bench") / "out"
    r = bench("--bundle", str(tiny_bundle / "bundle"), "--out", str(out), "--samples", "30",
              "--duration", "1", "--models", ",".join(MODELS))
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.fixture(scope="module")
def emg():
    return synthetic_recording(seed=4, subject=2, minutes=0.4)[0]


def check_summary(s):
    for k in SUMMARY_KEYS:
        assert isinstance(s[k], float), (k, s)
        assert s[k] >= 0
    assert s["p50"] <= s["p99"]


# --------------------------------------------------------------------------- smoke run


def test_results_json_has_every_figure(smoke):
    out, _ = smoke
    r = json.loads((out / "results.json").read_text())
    m = r["machine"]
    for k in ("cpu", "os", "python", "onnxruntime"):
        assert isinstance(m[k], str) and m[k]
    assert isinstance(m["cores"], int) and m["cores"] >= 1
    assert set(r["models"]) == set(MODELS) == set(r["authors_loop"]) == set(r["speedup"])
    for name in MODELS:
        for part in (r["models"][name], r["authors_loop"][name]):
            check_summary(part["feature_ms"])
            check_summary(part["inference_ms"])
            assert part["feature_ms"]["n"] == 30
        for k in ("features", "total"):
            assert isinstance(r["speedup"][name][k], float) and r["speedup"][name][k] > 0
        for rate in ("10hz", "max"):
            s = r["sustained"][name][rate]
            assert s["predictions"] > 0 and s["duration_s"] >= 1
            assert isinstance(s["temperature_available"], bool)
    assert r["models"]["trr"]["weights"] == "bundle"
    assert r["models"]["mlp-tdf"]["weights"] == "random"
    assert r["models"]["trr"]["n_features"] == 108
    assert r["models"]["trr-simplified"]["n_features"] == 36
    assert r["models"]["mlp-tdf"]["n_features"] == 56
    for rate in ("10hz", "50hz"):
        d = r["daemon"][rate]
        assert d["predictions"] > 0
        check_summary(d["total_ms"])
        assert d["peak_rss_mb"] > 10
        assert d["cpu_percent_steady"] is not None
    assert r["paper_pi5"]["trr"]["feature_ms"] == {"mean": 42.0, "std": 14.0}
    for name in ("trr", "trr-simplified"):
        assert r["profile"][name]["ours"]["top"][0]["own_ms_per_step"] > 0
        check_summary(r["profile"][name]["stateless_vectorised_ms"])


def test_report_and_files(smoke):
    out, r = smoke
    report = (out / "report.md").read_text()
    for text in ("TRR (3 bands)", "TRR simplified (1 band)", "MLP on TDF", "42.0 ± 14.0 ms",
                 "105 ± 23.0 ms", "random weights", "## The daemon"):
        assert text in report
    for name in MODELS:
        rows = (out / f"samples_{name}.csv").read_text().splitlines()
        assert len(rows) == 31 and rows[0].startswith("i,ours_features_ms")
        for rate in ("10hz", "max"):
            assert (out / f"sustained_{name}_{rate}.csv").read_text().startswith("t_s,temp_c")
        assert (out / f"temperature_{name}.png").read_bytes()[:8] == PNG
        assert (out / f"profile_{name}_ours.txt").stat().st_size > 0
    for rate in ("10hz", "50hz"):
        assert (out / f"daemon_{rate}.csv").exists()
        assert (out / f"daemon_{rate}_latency.csv").read_text().startswith("t,features_ms")
    assert (out / "daemon_latency.png").read_bytes()[:8] == PNG
    # progress names the model and the phase
    assert "[trr] per sample" in r.stderr and "[mlp-tdf] sustained" in r.stderr


def test_raw_emg_rows(tiny_bundle, tmp_path):
    out = tmp_path / "out"
    r = bench("--bundle", str(tiny_bundle / "bundle"), "--out", str(out), "--samples", "6",
              "--duration", "0.2", "--no-daemon", "--models", ",".join(BASELINES))
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert list(res["models"]) == list(BASELINES)
    assert not res["authors_loop"] and not res["speedup"]  # their rows have no authors' column
    for name in BASELINES:
        row = res["models"][name]
        assert row["weights"] == "random" and row["n_features"] == 8
        check_summary(row["feature_ms"])
        check_summary(row["inference_ms"])
        assert row["inference_ms"]["n"] == 6
        assert res["sustained"][name]["max"]["predictions"] > 0
        assert any(n.startswith(f"{name}: no authors' loop column") for n in res["notes"])
    assert res["models"]["crnn-raw"]["n_parameters"] < 1e6 < res["models"]["vemg2pose"][
        "n_parameters"]
    assert res["models"]["crnn-envelope"]["features"] == "envelope"
    report = (out / "report.md").read_text()
    assert "919 ± 42.0 ms" in report  # the paper's vemg2pose row on the Pi 5


def test_missing_bundle_is_one_line(tmp_path):
    r = bench("--bundle", str(tmp_path / "nope"), "--out", str(tmp_path / "out"))
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "nope" in r.stderr


def test_unknown_model_names_the_known_ones(tmp_path):
    r = bench("--bundle", str(tmp_path), "--out", str(tmp_path / "o"), "--models", "trr,cnn")
    assert r.returncode == 2
    assert "cnn" in r.stderr and "trr-simplified" in r.stderr and "Traceback" not in r.stderr
    assert all(name in r.stderr for name in BASELINES)


def test_every_row_is_benchmarked_by_default():
    from benchmarks.pi5 import build_parser

    args = build_parser().parse_args(["--bundle", "b", "--out", "o"])
    assert args.models == [*MODELS, *BASELINES]


BLOCKER = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"pyriemann", "matplotlib", "torch"}:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
from benchmarks.pi5 import main
sys.exit(main(sys.argv[1:]))
"""


def test_without_the_extras_our_path_is_still_timed(tiny_bundle, tmp_path):
    script = tmp_path / "no_extras.py"
    script.write_text(BLOCKER)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(script), "--bundle", str(tiny_bundle / "bundle"),
                        "--out", str(out), "--samples", "5", "--duration", "0.5",
                        "--no-daemon"], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert list(res["models"]) == ["trr"] and not res["authors_loop"] and not res["speedup"]
    check_summary(res["models"]["trr"]["feature_ms"])
    assert {"authors_loop", "plots", "trr-simplified", "mlp-tdf"} <= set(res["skipped"])
    report = (out / "report.md").read_text()
    assert "pyriemann is not installed" in report and "torch is missing" in report
    assert not list(out.glob("*.png"))


# --------------------------------------------------------------------------- authors' loop


def independent_cmts(spec, state, recent):
    """The authors' step written out with scipy, scikit-learn's oas and scipy.linalg."""
    from sklearn.covariance import oas

    pre = signal.sosfilt(spec.preprocess_sos, recent)
    ends = recent.shape[1] - 1 - spec.hop * np.arange(spec.seq_len - 1, -1, -1)
    rows, cols = np.triu_indices(spec.n_channels)
    weight = np.where(rows == cols, 1.0, np.sqrt(2.0))
    out = np.zeros((spec.seq_len, spec.n_features))
    for b, sos in enumerate(spec.band_sos):
        z = (signal.sosfilt(sos, pre) - state.mean[b][:, None]) / state.std[b][:, None]
        isqrt = linalg.inv(linalg.sqrtm(state.reference[b]).real)
        for i, e in enumerate(ends):
            c, _ = oas(z[:, e - spec.window + 1 : e + 1].T)
            t = linalg.logm(isqrt @ c @ isqrt).real
            out[i, b * len(rows) : (b + 1) * len(rows)] = t[rows, cols] * weight
    return out


def pyriemann_cmts(spec, state, recent):
    """The same with pyriemann's functions (not its estimator classes)."""
    from pyriemann.geometry.covariance import covariances
    from pyriemann.geometry.tangentspace import tangent_space

    pre = signal.sosfilt(spec.preprocess_sos, recent)
    ends = recent.shape[1] - 1 - spec.hop * np.arange(spec.seq_len - 1, -1, -1)
    vecs = []
    for b, sos in enumerate(spec.band_sos):
        z = (signal.sosfilt(sos, pre) - state.mean[b][:, None]) / state.std[b][:, None]
        w = np.stack([z[:, e - spec.window + 1 : e + 1] for e in ends])
        vecs.append(tangent_space(covariances(w, estimator="oas"), state.reference[b],
                                  metric="riemann"))
    return np.concatenate(vecs, axis=1)


@pytest.fixture(scope="module")
def paper(tiny_bundle):
    b = load_bundle(tiny_bundle / "bundle")
    return b.spec, b.state


@pytest.fixture(scope="module")
def simplified(emg):
    spec = FeatureSpec.design("simplified")
    return spec, fit_state(spec, [emg])


@pytest.mark.parametrize("which", ["paper", "simplified"])
def test_authors_step_is_their_method(which, paper, simplified, emg):
    spec, state = paper if which == "paper" else simplified
    recent = emg[:, 3000 : 3000 + BUFFER]
    got = AuthorsLoop(spec, state).features(recent)
    assert got.shape == (spec.seq_len, spec.n_features)
    np.testing.assert_allclose(got, pyriemann_cmts(spec, state, recent), atol=1e-10)
    np.testing.assert_allclose(got, independent_cmts(spec, state, recent), atol=1e-7)
    np.testing.assert_allclose(vectorised_step(spec, state, recent), got, atol=1e-9)


def test_authors_loop_refilters_the_last_750_samples(paper, emg):
    spec, state = paper
    loop = AuthorsLoop(spec, state)
    made = [loop.push(emg[:, i : i + 50]) for i in range(0, 1000, 50)]
    assert made == [0] * 14 + [1] * 6  # nothing before 750 samples, then one per hop
    np.testing.assert_array_equal(loop.last_sequence, loop.features(emg[:, 250:1000]))
    # the restart from zero state differs from our carried state only by the filters'
    # transient, which the 150 samples before the oldest window let decay
    sf = StreamingFeatures(spec, state)
    vecs = [sf.vectors[0].copy() for i in range(0, 1000, 50) if sf.push(emg[:, i : i + 50])]
    ours = np.array(vecs[-spec.seq_len :])
    assert 0 < np.abs(ours - loop.last_sequence).max() < 0.05 * np.abs(ours).max()


def test_authors_tdf_step_and_our_streaming_tdf(emg):
    spec = FeatureSpec.design("paper")
    scale = fit_tdf_scale(spec, [emg])
    recent = emg[:, 2000 : 2000 + BUFFER]
    got = AuthorsTDFLoop(spec, scale).features(recent)
    _, want = tdf_features(spec, scale, recent)  # zero state over exactly these samples
    np.testing.assert_allclose(got, want[-spec.seq_len :], atol=1e-12)
    # our streaming TDF (carried state, newest window per hop) equals the batch form
    model = _Recorder()
    path = StreamingTDFPath(spec, scale, model)
    for i in range(0, 4000, 50):
        path.push(emg[:, i : i + 50])
    ends, batch = tdf_features(spec, scale, emg[:, :4000])
    assert path.n_predictions == len(ends) - spec.seq_len + 1
    np.testing.assert_allclose(model.last, batch[-spec.seq_len :], atol=1e-9)


class _Recorder:
    def predict_one(self, seq):
        self.last = seq.copy()
        self.seen = [*getattr(self, "seen", []), self.last]
        return seq[-1]


@pytest.mark.parametrize("kind", ["raw", "envelope"])
def test_streaming_raw_path_equals_the_batch_form(emg, kind):
    spec = FeatureSpec.design("paper")
    scale = fit_raw_scale(spec, [emg], kind)
    model = _Recorder()
    path = StreamingRawPath(spec, scale, model, kind)
    # chunks of any size, one longer than the ring (twice the context)
    rng = np.random.default_rng(3)
    sizes = [*rng.integers(1, 120, 40), 1500, *rng.integers(1, 400, 20)]
    bounds = np.cumsum([0, *sizes])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        path.push(emg[:, a:b])
    ends, want = raw_sequences(spec, scale, emg[:, : bounds[-1]], kind)
    assert path.n_predictions == len(ends) == len(model.seen)
    np.testing.assert_allclose(np.array(model.seen), want, atol=1e-5)


# --------------------------------------------------------------------------- report parts


def test_temperature_plot_says_when_there_is_no_sensor():
    samples = [{"t_s": float(t), "temp_c": None, "cpu_percent": 5.0} for t in range(3)]
    fig = temperature_figure({"10hz": samples, "max": samples}, "trr")
    assert [t.get_text().replace("\n", " ") for t in fig.axes[0].texts] == [NO_SENSOR]
    assert not fig.axes[0].lines
    warm = [{**s, "temp_c": 50.0 + s["t_s"]} for s in samples]
    fig = temperature_figure({"10hz": warm, "max": warm}, "trr")
    assert not fig.axes[0].texts
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_ydata(), [50.0, 51.0, 52.0])


def test_speedups():
    ours = {"feature_ms": {"mean": 1.0, "p50": 0.5}, "inference_ms": {"mean": 1.0}}
    auth = {"feature_ms": {"mean": 50.0, "p50": 40.0}, "inference_ms": {"mean": 2.0}}
    assert speedups(ours, auth) == {"features": 50.0, "total": 26.0, "features_p50": 80.0}
