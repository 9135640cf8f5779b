"""Label/EMG synchronisation (export.labels.sync, ``trr-export sync``) on synthetic recordings.

The synthetic generator stores ``angle[t] = true angle[t - d]`` for ``--offset-ms`` d (the
labels lag the EMG), and is deterministic per seed, so the estimate at offset d minus the
estimate at offset 0 must be d, and shifting the offset recording must give back the angles of
the no-offset one.
"""

import json
import logging

import numpy as np
import pytest
from testkit import user_error

from edge.errors import UserError
from export.cli import build_parser
from export.cli import main as export_main
from export.labels.sync import (
    BAD_SYNC,
    MIN_CORRELATION,
    apply_offset,
    estimate_offset,
    sync_recording,
)
from export.recordings import read_recording, write_recording
from export.synth import make_recording

MINUTES = 2.0  # the shortest the procedure accepts: four 30 s quarters


@pytest.fixture(scope="module")
def recs():
    return {off: make_recording(seed=0, subject=1, minutes=MINUTES, offset_ms=off)
            for off in (0, 100, 250, 400)}


@pytest.fixture(scope="module")
def reports(recs):
    return {off: estimate_offset(r.emg, r.angles, r.fs) for off, r in recs.items()}


def fails(capsys, args, *words):
    """Run ``trr-export ARGS``; assert a non-zero exit and one error line with ``words``."""
    return user_error(export_main, capsys, args, *words)


@pytest.mark.parametrize("offset", [100, 250, 400])
def test_known_offset_is_recovered(reports, offset):
    r, r0 = reports[offset], reports[0]
    assert r.applied and r0.applied, (r.reason, r0.reason)
    assert abs((r.offset_ms - r0.offset_ms) - offset) <= 10, (r.offset_ms, r0.offset_ms)
    assert r.shift == round(r.offset_ms * r.fs / 1000)
    assert len(r.segments) == 4
    for seg, seg0 in zip(r.segments, r0.segments, strict=True):
        assert seg.correlation >= MIN_CORRELATION
        assert abs((seg.offset_ms - seg0.offset_ms) - offset) <= 10


def test_estimated_shift_brings_angles_back(recs, reports):
    rec, rec0 = recs[250], recs[0]
    shift = reports[250].shift - reports[0].shift
    keep = slice(0, rec.n_times - shift)
    before = np.abs(rec.angles - rec0.angles)[:, keep].mean()
    synced = sync_recording(rec, shift)
    after = np.abs(synced.angles - rec0.angles)[:, keep].mean()
    assert before > 3.0  # degrees: the offset is visible
    assert after < 0.05 * before, (before, after)
    # both synchronised with their own estimates: the same labels on the EMG clock
    a = sync_recording(rec, reports[250].shift).angles
    b = sync_recording(rec0, reports[0].shift).angles
    n_ok = rec.n_times - max(reports[250].shift, 0)
    assert np.abs(a - b)[:, :n_ok].mean() < 0.05 * before


def test_apply_offset_sign_and_held_samples():
    x = np.arange(10.0)[None, :] * np.array([[1.0], [2.0]])
    out = apply_offset(x, 3)
    np.testing.assert_array_equal(out[:, :7], x[:, 3:])
    np.testing.assert_array_equal(out[:, 7:], np.repeat(x[:, -1:], 3, axis=1))
    out = apply_offset(x, -2)
    np.testing.assert_array_equal(out[:, 2:], x[:, :8])
    np.testing.assert_array_equal(out[:, :2], np.repeat(x[:, :1], 2, axis=1))
    assert np.isfinite(out).all()
    with pytest.raises(UserError, match="leaves nothing"):
        apply_offset(x, 10)


def test_sync_recording_marks_held_samples(recs):
    rec = recs[0]
    fs = rec.fs
    fwd = sync_recording(rec, 50)
    assert fwd.annotations[:-1] == rec.annotations  # the EMG-clock marks are kept
    onset, dur, desc = fwd.annotations[-1]
    assert desc == BAD_SYNC
    assert onset == pytest.approx((rec.n_times - 50) / fs) and dur == pytest.approx(50 / fs)
    back = sync_recording(rec, -20)
    assert back.annotations[-1] == (0.0, pytest.approx(20 / fs), BAD_SYNC)
    assert sync_recording(rec, 0).annotations == rec.annotations
    np.testing.assert_array_equal(fwd.emg, rec.emg)


def test_weak_correlation_applies_nothing(recs, caplog):
    other = make_recording(seed=5, subject=2, minutes=MINUTES)
    rec = recs[0]
    with caplog.at_level(logging.WARNING):
        r = estimate_offset(rec.emg, other.angles, rec.fs)
    assert not r.applied and r.status == "weak" and r.shift_to_apply == 0
    assert sum(s.confident for s in r.segments) < 2
    assert f"{r.segments[0].correlation:.3f}" in r.reason
    assert "no synchronisation shift applied" in caplog.text


def test_rolled_angles_are_weak(recs):
    rec = recs[0]
    rolled = np.roll(rec.angles, rec.n_times // 3, axis=1)
    r = estimate_offset(rec.emg, rolled, rec.fs)
    assert not r.applied and r.shift_to_apply == 0


def test_disagreeing_quarters_apply_nothing(recs):
    rec0, rec400 = recs[0], recs[400]
    half = rec0.n_times // 2
    angles = np.concatenate([rec0.angles[:, :half], rec400.angles[:, half:]], axis=1)
    r = estimate_offset(rec0.emg, angles, rec0.fs)
    assert r.status == "disagree" and not r.applied and r.shift_to_apply == 0
    assert "disagree" in r.reason
    offs = [s.offset_ms for s in r.segments]
    assert max(offs) - min(offs) > 300


def test_peak_at_search_edge_applies_nothing():
    rec = make_recording(seed=0, subject=1, minutes=MINUTES, offset_ms=1150)
    r = estimate_offset(rec.emg, rec.angles, rec.fs)
    assert r.status == "edge" and not r.applied
    assert r.offset_ms == pytest.approx(1000.0)


def test_too_short_and_bad_input():
    rec = make_recording(minutes=1.0)
    with pytest.raises(UserError, match="needs 120 s or more: record longer"):
        estimate_offset(rec.emg, rec.angles, rec.fs)
    with pytest.raises(UserError, match="same sample clock"):
        estimate_offset(rec.emg, rec.angles[:, :-1], rec.fs)
    angles = rec.angles.copy()
    angles[3, 100] = np.nan
    with pytest.raises(UserError, match="angle channel 4 has a non-finite value at sample 100"):
        estimate_offset(rec.emg, angles, rec.fs, min_segment_s=1)
    with pytest.raises(UserError, match="too low"):
        estimate_offset(rec.emg, rec.angles, 80.0, min_segment_s=1)


def test_cli_default_threshold_is_the_module_constant():
    args = build_parser().parse_args(["sync", "--input", "a.fif", "--out", "b.fif"])
    assert args.min_correlation == MIN_CORRELATION


@pytest.fixture(scope="module")
def fif(recs, tmp_path_factory):
    d = tmp_path_factory.mktemp("sync")
    return {off: write_recording(recs[off], d / f"off{off}.fif") for off in (0, 250)}


def test_cli_writes_shifted_recording_and_report(fif, tmp_path, capsys):
    out, rep = tmp_path / "out.fif", tmp_path / "sub" / "sync.json"
    assert export_main(["sync", "--input", str(fif[250]), "--out", str(out), "--report",
                        str(rep)]) == 0
    assert "labels lag the EMG by" in capsys.readouterr().out
    doc = json.loads(rep.read_text())
    assert doc["applied"] is True
    shift = round(doc["offset_ms"] * 500 / 1000)
    assert len(doc["segments"]) == 4
    assert all({"offset_ms", "correlation"} <= set(s) for s in doc["segments"])
    src, dst = read_recording(fif[250]), read_recording(out)
    np.testing.assert_array_equal(dst.angles[:, : src.n_times - shift], src.angles[:, shift:])
    np.testing.assert_array_equal(dst.emg, src.emg)
    assert dst.annotations[-1][2] == BAD_SYNC
    assert dst.annotations[-1][0] == pytest.approx((src.n_times - shift) / src.fs, abs=1e-3)
    # an existing output is not replaced without --force, the report neither
    fails(capsys, ["sync", "--input", str(fif[250]), "--out", str(out)], "exists", "--force")
    fails(capsys, ["sync", "--input", str(fif[250]), "--out", str(tmp_path / "new.fif"), "--report",
                   str(rep)], "--report", "exists", "--force")
    assert not (tmp_path / "new.fif").exists()
    assert export_main(["sync", "--input", str(fif[250]), "--out", str(out), "--report", str(rep),
                        "--force"]) == 0


def test_cli_weak_writes_unshifted(recs, tmp_path, capsys):
    mixed = recs[0].__class__(emg=recs[0].emg,
                              angles=make_recording(seed=5, subject=2, minutes=MINUTES).angles,
                              fs=recs[0].fs)
    src = write_recording(mixed, tmp_path / "mixed.fif")
    out, rep = tmp_path / "out.fif", tmp_path / "sync.json"
    assert export_main(["sync", "--input", str(src), "--out", str(out), "--report", str(rep)]) == 0
    assert "NOT synchronised (weak)" in capsys.readouterr().out
    doc = json.loads(rep.read_text())
    assert doc["applied"] is False and doc["applied_shift"] == 0 and doc["reason"]
    assert [s["correlation"] for s in doc["segments"]]
    np.testing.assert_array_equal(read_recording(out).angles, read_recording(src).angles)
    assert not any(d == BAD_SYNC for _, _, d in read_recording(out).annotations)


def test_cli_user_errors(fif, tmp_path, capsys):
    fails(capsys, ["sync", "--input", str(tmp_path / "nope.fif"), "--out", str(tmp_path / "o.fif")],
          "--input", "does not exist")
    fails(capsys, ["sync", "--input", str(fif[0]), "--out", str(fif[0]), "--force"], "is the input")
    fails(capsys, ["sync", "--input", str(fif[0]), "--out", str(tmp_path / "o.txt")],
          "the output is a .fif file")
    fails(capsys, ["sync", "--input", str(fif[0]), "--out", str(tmp_path / "o.fif"),
                   "--min-correlation", "1.5"], "--min-correlation", "(0, 1]")
    short = write_recording(make_recording(minutes=0.5), tmp_path / "short.fif")
    fails(capsys, ["sync", "--input", str(short), "--out", str(tmp_path / "o.fif")], "30.0 s long",
          "record longer")
    assert not (tmp_path / "o.fif").exists()
