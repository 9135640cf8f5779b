"""One absurd sample costs some windows, never the stream: the streaming features in the
daemon's "skip" mode survive finite spikes near the float limit (no saturation check)."""

import numpy as np
import pytest

from edge.features import StreamingFeatures


@pytest.mark.parametrize("spike", [1e150, 1e300, -1e307])
def test_a_huge_finite_spike_is_skipped_windows_then_recovery(specs, fitted, emg_factory, spike):
    spec, state = specs["paper"], fitted["paper"]
    emg = emg_factory(12000, seed=4)
    emg[3, 4000] = spike
    sf = StreamingFeatures(spec, state, invalid="skip", saturation=None, settle=100)
    ends, valid, vectors = [], [], []
    for start in range(0, emg.shape[1], 125):
        k = sf.push(emg[:, start:start + 125])  # raised LinAlgError before
        ends.extend(sf.ends[:k].tolist())
        valid.extend(sf.valid[:k].tolist())
        vectors.extend(sf.vectors[:k].copy())
    ends, valid, vectors = np.array(ends), np.array(valid), np.array(vectors)
    assert np.isfinite(vectors).all()
    touched = (ends - spec.window + 1 <= 4000 + 100) & (ends >= 4000)
    assert not valid[touched].any()  # every window over the spike (and its settling) skipped
    assert valid[ends < 4000].all()  # the windows before it were fine
    assert valid[-20:].all()  # and the stream recovers
    assert sf.n_numeric_failures + sf.n_bad_samples >= 1


def test_raise_mode_is_unchanged(specs, fitted, emg_factory):
    """Outside the daemon (training, offline features) nothing is silently skipped."""
    spec, state = specs["paper"], fitted["paper"]
    emg = emg_factory(3000, seed=5)
    emg[0, 1000] = np.nan
    sf = StreamingFeatures(spec, state, invalid="raise")
    with pytest.raises(ValueError, match="channel 1"):
        sf.push(emg)
