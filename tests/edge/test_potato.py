"""The artifact gate (edge.adapt, the Riemannian potato): a lifted electrode and a cable knock
are refused, ordinary movement is not; the rates are measured on synthetic sessions.

Run with ``-s`` to see the measured rates (docs/adaptation.md quotes them)."""

from types import SimpleNamespace

import numpy as np
import pytest

from edge.adapt import Adaptation, session_log_stats
from edge.features import FeatureSpec, StreamingFeatures, batch_features, fit_state
from edge.pipeline import Pipeline
from edge.synthetic import synthetic_recording

TRAIN = 30000  # the first minute trains, the rest is the clean "session"
SUBJECTS = (1, 2, 3)


def log_distance_stats(spec, state, emg):
    _, f = batch_features(spec, state, emg)
    d = np.log(np.linalg.norm(f.reshape(len(f), spec.n_bands, -1), axis=-1))
    return np.stack([d.mean(axis=0), d.std(axis=0)], axis=1)


@pytest.fixture(scope="module")
def sessions():
    """Per subject: a state with the training windows' distance statistics (what a bundle
    stores), one without, and three minutes of clean signal after the training minute."""
    spec = FeatureSpec.design("paper")
    out = []
    for subject in SUBJECTS:
        full = synthetic_recording(seed=subject, subject=subject, minutes=4.0)[0]
        train = full[:, :TRAIN]
        with_stats = fit_state(spec, [train])
        with_stats.distance_stats = log_distance_stats(spec, with_stats, train)
        out.append((with_stats, fit_state(spec, [train]), full[:, TRAIN:]))
    return spec, out


def gate(spec, state, emg, **kw):
    """Ends, artifact flags and the adaptation of a streamed recording."""
    ad = Adaptation(spec, state, spec.hop, **kw)
    sf = StreamingFeatures(spec, state, invalid="skip", saturation=100000.0, adaptation=ad)
    ends, art = [], []
    for i in range(0, emg.shape[1], 250):
        sf.push(emg[:, i : i + 250])
        ends += sf.ends.tolist()
        art += sf.artifact.tolist()
    return np.array(ends), np.array(art), ad


def overlapping(ends, window, lo, hi):
    """Windows that hold a sample of [lo, hi)."""
    return (ends >= lo) & (ends - window + 1 < hi)


@pytest.mark.parametrize("stats", ["bundle", "session"])
def test_clean_movement_is_rarely_refused(sessions, stats):
    spec, per_subject = sessions
    rates = []
    for with_stats, without, clean in per_subject:
        state = with_stats if stats == "bundle" else without
        ends, art, ad = gate(spec, state, clean, seconds=60.0, potato_sigma=3.0)
        assert ad.stats_source == stats
        after = ends >= ad.switch_sample
        assert not art[~after].any()  # no gate while adapting
        rates.append(art[after].mean())
    print(f"\nfalse alarms at 3 sigma, {stats} statistics, per subject: "
          + ", ".join(f"{100 * r:.2f} %" for r in rates))
    assert max(rates) < 0.02


def test_the_gate_without_adaptation_uses_the_bundle_statistics(sessions):
    spec, per_subject = sessions
    with_stats, without, clean = per_subject[0]
    _, art, ad = gate(spec, with_stats, clean, potato_sigma=3.0)
    assert ad.status() == "off" and art.mean() < 0.02
    # a bundle without statistics: no gate at all without adaptation
    _, art, _ = gate(spec, without, clean, potato_sigma=3.0)
    assert not art.any()


def artifacts(clean, fs=500):
    """Artifacts injected after the adaptation minute: name -> (signal, [lo, hi), delay).

    ``delay``: samples after the onset before the band filters have rung out (a flat channel
    is flat in the filtered signal only ~400 ms after it goes flat: the 15-40 Hz band rings)."""
    rng = np.random.default_rng(0)
    out = {}
    lo = 70 * fs
    flat = clean.copy()
    flat[2, lo : lo + 2 * fs] = 0.0  # a lifted electrode reading nothing for 2 s
    out["electrode lifted (flat)"] = (flat, (lo, lo + 2 * fs), 200)
    noisy = clean.copy()
    noisy[5, lo : lo + fs] += 20 * clean[5].std() * rng.standard_normal(fs)  # open contact
    out["electrode lifted (noise)"] = (noisy, (lo, lo + fs), 0)
    knock = clean.copy()
    n = fs // 20  # 50 ms
    knock[:, lo : lo + n] += 3000.0 * np.sin(np.arange(n) * 0.9)[None] * \
        rng.uniform(0.5, 1.5, (knock.shape[0], 1))
    out["cable knock"] = (knock, (lo, lo + n), 0)
    return out


def test_a_lifted_electrode_and_a_cable_knock_are_refused(sessions):
    spec, per_subject = sessions
    lines = []
    for stats in ("bundle", "session"):
        for with_stats, without, clean in per_subject:
            state = with_stats if stats == "bundle" else without
            for name, (emg, (lo, hi), delay) in artifacts(clean).items():
                ends, art, ad = gate(spec, state, emg, seconds=60.0, potato_sigma=3.0)
                assert ad.switch_sample < lo
                hit = overlapping(ends, spec.window, lo + delay, hi)
                if delay:  # the windows entirely in the artifact, after the ringing
                    hit &= ends - spec.window + 1 >= lo + delay
                    hit &= ends < hi
                rate = art[hit].mean()
                touched = overlapping(ends, spec.window, lo, hi)
                lines.append(f"{name} ({stats}): {100 * rate:.0f} % of {hit.sum()} windows "
                             f"({100 * art[touched].mean():.0f} % of the {touched.sum()} "
                             "windows it touches)")
                assert rate >= 0.9, lines[-1]
                assert not art[ends >= hi + spec.window + 300].any() or \
                    art[ends >= hi + spec.window + 300].mean() < 0.05
    print("\ndetection at 3 sigma:\n" + "\n".join(lines))


def test_the_pipeline_skips_and_counts_artifact_windows(sessions):
    spec, per_subject = sessions
    with_stats, _, clean = per_subject[0]
    emg, (lo, hi), _ = artifacts(clean)["cable knock"]

    class Model:
        def predict_one(self, seq):
            return np.zeros(15, dtype=np.float32)

    from edge.monitor import Monitor, SystemProbe

    monitor = Monitor(SystemProbe(vcgencmd=None), summary_every_s=0)
    ts = []
    pipe = Pipeline(SimpleNamespace(spec=spec, state=with_stats), Model(), monitor=monitor,
                    adapt_s=60.0, potato_sigma=3.0, on_prediction=lambda t, r, g: ts.append(t))
    for i in range(0, emg.shape[1], 25):
        pipe.push(emg[:, i : i + 25])
    ts = np.array(ts)
    assert monitor.artifact_windows >= 3 and monitor.skipped_windows == 0
    # no prediction's sequence holds a refused window: none within a sequence after it
    assert not np.any((ts >= lo) & (ts - spec.context + 1 < hi))
    assert monitor.adapt_status() == "adapted"
    assert f"artifact windows {monitor.artifact_windows} | adapt adapted" in monitor.summary()


def test_session_statistics_ignore_gross_outliers():
    rng = np.random.default_rng(1)
    d = np.exp(rng.normal(1.0, 0.2, (600, 3)))
    clean = session_log_stats(d)
    d[:20] *= 50.0  # a knock in the adaptation window
    knocked = session_log_stats(d)
    assert np.allclose(clean[:, 0], 1.0, atol=0.03) and np.allclose(clean[:, 1], 0.2, atol=0.02)
    assert np.abs(knocked - clean).max() < 0.02


def test_the_gate_is_the_distance_z_score_of_the_vectors_it_lets_out(sessions):
    """The gate compares squared distances (the tangent map's log eigenvalues) with a limit
    per band: it refuses exactly the windows whose own vectors' z-score
    ``(log ||v_b|| - mean) / std`` exceeds the threshold in some band."""
    spec, per_subject = sessions
    with_stats, _, clean = per_subject[1]
    noisy = clean.copy()
    rng = np.random.default_rng(3)
    for k, lo in enumerate(range(20000, 60000, 8000)):  # open contacts, one channel at a time
        noisy[k % 8, lo : lo + 800] += 8 * clean[k % 8].std() * rng.standard_normal(800)
    ad = Adaptation(spec, with_stats, spec.hop, potato_sigma=2.5)
    sf = StreamingFeatures(spec, with_stats, invalid="skip", adaptation=ad)
    art, vecs = [], []
    for i in range(0, noisy.shape[1], 250):
        sf.push(noisy[:, i : i + 250])
        art += sf.artifact.tolist()
        vecs.append(sf.vectors.copy())
    vecs, art = np.concatenate(vecs), np.array(art)
    mean, std = with_stats.distance_stats[:, 0], with_stats.distance_stats[:, 1]
    z = (np.log(np.linalg.norm(vecs.reshape(len(vecs), spec.n_bands, -1), axis=-1))
         - mean) / std
    beyond = (z > 2.5).any(axis=1)
    assert 20 < art.sum() < 0.5 * len(art)
    clear = np.abs(z.max(axis=1) - 2.5) > 1e-9  # not on the threshold to rounding
    np.testing.assert_array_equal(art[clear], beyond[clear])
