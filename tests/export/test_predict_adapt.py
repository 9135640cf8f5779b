"""`trr-export predict --adapt` runs the device's path: it equals `trr-edge replay --adapt`;
without the flags both give the angles of before the adaptation existed, bit for bit."""

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.features import SequenceBuffer, StreamingFeatures
from edge.model import Model
from edge.recordings import read_recording


def replay(tiny_bundle, out, *flags):
    from edge.cli import main

    assert main(["replay", "--bundle", str(tiny_bundle / "bundle"), "--input",
                 str(tiny_bundle / "data" / "Subject_01.fif"), "--out", str(out), *flags]) == 0
    with np.load(out) as z:
        return z["t"], z["angles"]


def predict(tiny_bundle, out, *flags):
    from export.cli import main

    assert main(["predict", "--bundle", str(tiny_bundle / "bundle"), "--input",
                 str(tiny_bundle / "data" / "Subject_01.fif"), "--out", str(out), *flags]) == 0
    with np.load(out) as z:
        return z["t"], z["angles"]


def test_replay_off_is_bit_for_bit_the_path_without_adaptation(tiny_bundle, tmp_path):
    """The device loop as it was before the adaptation (features, sequences, model), written
    out here without any of its hooks, against replay without the flags and with them at 0."""
    bundle = load_bundle(tiny_bundle / "bundle")
    model = Model(bundle)
    emg = read_recording(tiny_bundle / "data" / "Subject_01.fif").emg
    sf = StreamingFeatures(bundle.spec, bundle.state, invalid="skip", saturation=100000.0,
                           settle=100)
    buf = SequenceBuffer(bundle.spec)
    seq = np.zeros((bundle.spec.seq_len, bundle.spec.n_features), dtype=np.float32)
    ts, raws = [], []
    for i in range(0, emg.shape[1], 25):
        for k in range(sf.push(emg[:, i : i + 25])):
            buf.append(int(sf.ends[k]), sf.vectors[k], bool(sf.valid[k]))
            if sf.valid[k] and buf.ready():
                ts.append(buf.sequence(seq))
                raws.append(model.predict_one(seq).copy())
    t0, a0 = replay(tiny_bundle, tmp_path / "plain.npz")
    t1, a1 = replay(tiny_bundle, tmp_path / "zero.npz", "--adapt", "0", "--potato", "0")
    assert np.array_equal(t0, np.array(ts)) and np.array_equal(a0, np.stack(raws))
    assert np.array_equal(t0, t1) and np.array_equal(a0, a1)
    assert a0.dtype == a1.dtype


@pytest.mark.parametrize("flags", [("--adapt", "5"), ("--adapt", "5", "--potato", "3"),
                                   ("--potato", "3")])
def test_predict_with_adaptation_equals_replay_with_it(tiny_bundle, tmp_path, flags, capsys):
    tr, ar = replay(tiny_bundle, tmp_path / "r.npz", *flags)
    tp, ap = predict(tiny_bundle, tmp_path / "p.npz", *flags)
    assert np.array_equal(tr, tp)
    assert np.abs(ar - ap).max() <= 0.01
    if "--adapt" in flags:
        assert "adapted at sample 2499" in capsys.readouterr().out
        t0, a0 = predict(tiny_bundle, tmp_path / "off.npz")
        after = np.isin(t0, tp[tp >= 2499 + 500])
        assert np.abs(a0[after] - ap[np.isin(tp, t0[after])]).max() > 0.01  # it did change


def test_predict_adapt_flags_are_checked(tiny_bundle, tmp_path, capsys):
    from export.cli import main

    base = ["predict", "--bundle", str(tiny_bundle / "bundle"), "--input",
            str(tiny_bundle / "data" / "Subject_01.fif"), "--out", str(tmp_path / "p.npz")]
    assert main([*base, "--potato", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "--potato 0.5" in err and "2.5 to 3" in err and "Traceback" not in err
    assert main([*base, "--adapt", "4000"]) == 1
    assert "--adapt 4000: must be >= 0 and <= 3600" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main([*base, "--adapt", "-2"])
    assert exc.value.code == 2
