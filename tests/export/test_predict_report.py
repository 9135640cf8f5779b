"""``trr-export predict`` on a recording with angles: MAE and NMSE, per joint, and a plot."""

import logging
import re

import numpy as np
import pytest

from edge.recordings import read_recording, write_recording
from edge.synthetic import JOINT_NAMES
from export.cli import main as export_main

SPAN = (30.0, 10.0)  # BAD_no_hand, seconds


@pytest.fixture(scope="module")
def bad_fif(tiny_bundle, tmp_path_factory):
    """The tiny bundle's recording with garbage angles in an annotated BAD span."""
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    a, b = int(SPAN[0] * rec.fs), int(sum(SPAN) * rec.fs)
    rec.angles[:, a:b] = 1e4
    rec.annotations.append((*SPAN, "BAD_no_hand"))
    return write_recording(rec, tmp_path_factory.mktemp("bad") / "Subject_01.fif")


def predict(tiny_bundle, fif, out, *extra):
    return export_main(["predict", "--bundle", str(tiny_bundle / "bundle"), "--input",
                        str(fif), "--out", str(out), *extra])


def independent_scores(npz, fif):
    """MAE and NMSE from the saved predictions and the FIF angles, outside SPAN."""
    with np.load(npz) as z:
        t, pred = z["t"], z["angles"].astype(float)
    rec = read_recording(fif)
    y = rec.angles[:, t].T
    keep = (t < SPAN[0] * rec.fs) | (t >= sum(SPAN) * rec.fs)
    err = pred[keep] - y[keep]
    mae = np.abs(err).mean(axis=0)
    nmse = (err ** 2).mean(axis=0) / y[keep].var(axis=0)
    return mae, nmse, int((~keep).sum())


def test_printed_mae_and_nmse_equal_an_independent_computation(tiny_bundle, bad_fif, tmp_path,
                                                               capsys):
    out = tmp_path / "pred.npz"
    assert predict(tiny_bundle, bad_fif, out) == 0
    text = capsys.readouterr().out
    m = re.search(r"MAE (\d+\.\d+) deg  NMSE (\d+\.\d+)  over (\d+) predictions; (\d+) in "
                  r"BAD_\* spans", text)
    assert m, text
    mae, nmse, n_bad = independent_scores(out, bad_fif)
    assert float(m[1]) == pytest.approx(mae.mean(), abs=0.005)
    assert float(m[2]) == pytest.approx(nmse.mean(), abs=0.0005)
    assert int(m[4]) == n_bad > 0
    assert int(m[3]) + n_bad == len(np.load(out)["t"])
    assert mae.mean() < 100  # the garbage (1e4 deg) is not in it
    assert "Index_PIP" not in text  # per joint only with -v


def test_verbose_lists_the_15_joints_in_bundle_order(tiny_bundle, bad_fif, tmp_path, capsys):
    out = tmp_path / "pred.npz"
    assert predict(tiny_bundle, bad_fif, out, "-v") == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("joint"))
    rows = [line.split() for line in lines[head + 1 : head + 16]]
    assert [r[0] for r in rows] == list(JOINT_NAMES)
    mae, nmse, _ = independent_scores(out, bad_fif)
    np.testing.assert_allclose([float(r[1]) for r in rows], mae, atol=0.005)
    np.testing.assert_allclose([float(r[2]) for r in rows], nmse, atol=0.0005)


def test_plot_is_a_png_of_sensible_size(tiny_bundle, bad_fif, tmp_path, capsys):
    import matplotlib.image

    png = tmp_path / "plots" / "pred.png"
    assert predict(tiny_bundle, bad_fif, tmp_path / "p.npz", "--plot", str(png)) == 0
    assert "plot of Index_PIP, Middle_PIP, Thumb_MCP written to" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    h, w = matplotlib.image.imread(png).shape[:2]
    assert w >= 800 and 400 <= h <= 2000
    # more joints, more panels
    png5 = tmp_path / "five.png"
    assert predict(tiny_bundle, bad_fif, tmp_path / "p5.npz", "--plot", str(png5), "--joints",
                   "Thumb_CMC,Index_MCP,Middle_DIP,Ring_PIP,Pinky_DIP") == 0
    assert matplotlib.image.imread(png5).shape[0] > h


def test_existing_plot_needs_force(tiny_bundle, bad_fif, tmp_path, capsys):
    png = tmp_path / "pred.png"
    png.write_bytes(b"mine")
    out = tmp_path / "pred.npz"
    assert predict(tiny_bundle, bad_fif, out, "--plot", str(png)) == 1
    err = capsys.readouterr().err
    assert f"--plot {png} exists; pass --force" in err and "Traceback" not in err
    assert not out.exists() and png.read_bytes() == b"mine"  # checked before the work
    assert predict(tiny_bundle, bad_fif, out, "--plot", str(png), "--force") == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("extra,msg", [
    (["--plot", "{tmp}/p.png", "--joints", "Index_PIP,Wrist"],
     "unknown joint(s) Wrist; choose from Thumb_CMC"),
    (["--joints", "Index_PIP"], "--joints chooses the joints of the plot; add --plot"),
    (["--plot", "{tmp}/p.jpg"], "the output is a .png file"),
])
def test_bad_plot_flags(tiny_bundle, bad_fif, tmp_path, capsys, extra, msg):
    extra = [a.format(tmp=tmp_path) for a in extra]
    assert predict(tiny_bundle, bad_fif, tmp_path / "pred.npz", *extra) == 1
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err
    assert not (tmp_path / "pred.npz").exists()


def test_all_bad_recording_predicts_but_is_not_scored(tiny_bundle, tmp_path, capsys, caplog):
    rec = read_recording(tiny_bundle / "data" / "Subject_01.fif")
    rec.annotations.append((0.0, rec.n_times / rec.fs, "BAD_sync"))
    fif = write_recording(rec, tmp_path / "Subject_01.fif")
    with caplog.at_level(logging.WARNING):
        assert predict(tiny_bundle, fif, tmp_path / "pred.npz") == 0
    assert "MAE" not in capsys.readouterr().out
    assert "no MAE or NMSE" in caplog.text
    assert len(np.load(tmp_path / "pred.npz")["t"]) > 0


def test_plot_leaves_out_the_recorded_values_in_bad_spans(tiny_bundle, bad_fif):
    import matplotlib.pyplot as plt

    from export.predict import prediction_figure

    rec = read_recording(bad_fif)
    t = np.arange(599, rec.n_times, 50)
    pred = np.full((len(t), 15), 150.0)
    fig = prediction_figure(rec, t, pred, JOINT_NAMES, ["Index_PIP", "Ring_DIP"])
    try:
        axes = fig.axes
        assert len(axes) == 2 and axes[1].get_ylabel() == "Ring_DIP (deg)"
        for ax in axes:
            assert ax.get_ylim()[1] < 1e3  # the 1e4 garbage in the span is not drawn
            assert len(ax.patches) == 1  # the shaded span
            x0, x1 = ax.patches[0].get_x(), ax.patches[0].get_x() + ax.patches[0].get_width()
            assert (x0, x1) == pytest.approx(SPAN[0], abs=1e-9) or \
                (x0, x1) == pytest.approx((SPAN[0], sum(SPAN)))
    finally:
        plt.close(fig)
