"""``trr-export record``: a session from real parts (the SDK's playback board, the real hand
model on the shared GIF), the EMG clock, packet loss, the label resampling, sync on a
recorded session, and every way a session ends (SIGINT, a stalled camera, an armband that
drops for good or for a moment).

The tests that need the hand model skip only when mediapipe is not installed; the others use
stand-ins for the labels (:class:`export.labels.labelling.PacedAngles`) or the hand model.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from testkit import GIF, ROOT, SlowTracker, SlowVideo, needs_model

from edge.errors import UserError
from edge.recordings import bad_mask, read_recording
from edge.sources import Source
from edge.sources.recording_file import write_playback_file
from edge.sources.synthetic import SyntheticSource
from export.labels.clock import fit_clock
from export.labels.labelling import PacedAngles
from export.labels.record import record
from export.labels.stores import BAD_EMG_GAP, BAD_NO_HAND, BAD_PACKET_LOSS, resample_angles


def quiet(_line):
    pass


def expected_no_hand(sample, detected, n, gap_s, seconds_per_sample):
    """The samples without a hand for more than ``gap_s``, from the frames alone."""
    gap_s += 1e-6  # the frame times' rounding: exactly 200 ms is not more than 200 ms
    mask = np.zeros(n, bool)
    p = sample[detected]
    if len(p) == 0:
        mask[:] = True
        return mask
    g = np.arange(n)
    if p[0] * seconds_per_sample > gap_s:
        mask |= g < p[0]
    for a, b in zip(p[:-1], p[1:], strict=True):
        if (b - a) * seconds_per_sample > gap_s:
            mask |= (g > a) & (g < b)
    if (n - 1 - p[-1]) * seconds_per_sample > gap_s:
        mask |= g > p[-1]
    return mask


def synthetic_emg(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.round(rng.normal(0, 50, (8, n)), 3)


# --------------------------------------------------------------------------- real parts


@needs_model
def test_a_session_from_the_gif_and_the_playback_board(tmp_path):
    emg = synthetic_emg(6000)
    csv = tmp_path / "armband.csv"
    write_playback_file(emg, csv)
    out = tmp_path / "session"
    result = record(out, minutes=0.5, source=f"playback:{csv}", camera=str(GIF),
                    progress=quiet, install_signals=False)
    assert result.status == "complete" and result.exit_code == 0
    assert "video ended" in result.message
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["recording.fif", "landmarks.npz", "emg_clock.npz", "session.json"])

    rec = read_recording(out / "recording.fif")
    assert rec.fs == 500.0 and rec.emg.shape[0] == 8 and rec.angles.shape[0] == 15
    assert np.isfinite(rec.angles).all() and np.isfinite(rec.emg).all()
    # the GIF lasts 8 s: the session ends with it; the EMG is the board's, sample for sample
    assert 7.0 < rec.n_times / rec.fs < 9.0
    np.testing.assert_allclose(rec.emg, emg[:, : rec.n_times], atol=1e-3)

    doc = json.loads((out / "session.json").read_text())
    lm = np.load(out / "landmarks.npz")
    assert lm["landmarks"].shape == (80, 21, 3) and lm["angles"].shape == (80, 15)
    det = lm["detected"]
    assert 25 <= det.sum() <= 35  # NOTICE.md: 30 of 80 frames with this model
    assert np.isnan(lm["landmarks"][~det]).all() and np.isfinite(lm["landmarks"][det]).all()
    assert np.all((lm["angles"][det] >= 0) & (lm["angles"][det] <= 180))
    # frames paced from the file's own times (10 fps), t relative to FIF sample 0
    np.testing.assert_allclose(np.diff(lm["t"]), 0.1, atol=1e-6)
    assert abs(lm["t"][0]) < 0.1

    b = doc["clock"]["emg_fit"]["seconds_per_sample"]
    want = expected_no_hand(lm["sample"], det, rec.n_times, 0.2, b)
    got = bad_mask([a for a in rec.annotations if a[2] == BAD_NO_HAND], rec.n_times, rec.fs)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)
    # one lost frame at 10 fps (200 ms between detections) is interpolated, not a span
    gaps = np.diff(lm["t"][det])
    assert np.any(np.isclose(gaps, 0.2)) and np.any(gaps > 0.25)
    for _, d, _ in (a for a in rec.annotations if a[2] == BAD_NO_HAND):
        assert d > 0.2
    # where a hand was seen, the FIF holds that frame's angles (at the nearest sample)
    k = np.flatnonzero(det)
    k = k[(lm["sample"][k] > 0) & (lm["sample"][k] < rec.n_times - 1)]
    at = np.round(lm["sample"][k]).astype(int)
    assert np.abs(rec.angles[:, at].T - lm["angles"][k]).max() < 3.0

    assert doc["status"] == "complete" and doc["exit_code"] == 0
    dev = doc["devices"]
    assert dev["source"] == f"playback:{csv}" and dev["camera"] == str(GIF)
    assert dev["mediapipe"] and dev["mindrove_sdk"]
    assert doc["camera"]["frames"] == 80
    assert doc["camera"]["detection_rate"] == pytest.approx(det.mean())
    assert doc["camera"]["fps"] == pytest.approx(10.0, rel=0.01)
    assert doc["emg"]["packets_lost"] == 0 and doc["emg"]["samples"] == rec.n_times
    assert doc["duration_s"] == pytest.approx(rec.n_times / 500.0)
    assert doc["sync"]["status"] == "skipped" and "120 s" in doc["sync"]["reason"]
    fit = doc["clock"]["emg_fit"]
    assert fit["points"] > 100 and fit["residual_std_ms"] < 10
    assert doc["clock"]["start_unix"] == pytest.approx(time.time(), abs=60)
    clock = np.load(out / "emg_clock.npz")
    np.testing.assert_array_equal(clock["package"], np.arange(rec.n_times) % 256)
    assert np.isfinite(clock["sdk_timestamp"]).all()
    assert not any(p.name.startswith((".writing", "partial")) for p in out.iterdir())


def test_lost_packets_are_counted_filled_and_annotated(tmp_path):
    emg = synthetic_emg(3000, seed=1)
    csv = tmp_path / "lossy.csv"
    write_playback_file(emg, csv)
    from mindrove.data_filter import DataFilter

    data = np.asarray(DataFilter.read_file(str(csv)))
    keep = np.r_[0:1000, 1010:3000]  # 10 samples never arrive: the package numbers jump
    DataFilter.write_file(np.ascontiguousarray(data[:, keep]), str(csv), "w")
    t = np.arange(0, 6, 0.05)
    out = tmp_path / "s"
    result = record(out, minutes=4 / 60, source=f"playback:{csv}",
                    labels=PacedAngles(t, np.full((len(t), 15), 150.0)), progress=quiet,
                    install_signals=False)
    assert result.status == "complete"
    rec = read_recording(out / "recording.fif")
    doc = json.loads((out / "session.json").read_text())
    assert doc["emg"]["packets_lost"] == 10 and doc["emg"]["samples_filled_packet_loss"] == 10
    spans = [a for a in rec.annotations if a[2] == BAD_PACKET_LOSS]
    assert len(spans) == 1
    assert round(spans[0][0] * 500) == 1000 and round(spans[0][1] * 500) == 10
    # the samples keep their places: after the gap the EMG is the original's again
    np.testing.assert_allclose(rec.emg[:, :1000], emg[:, :1000], atol=1e-3)
    np.testing.assert_allclose(rec.emg[:, 1010:rec.n_times], emg[:, 1010:rec.n_times],
                               atol=1e-3)
    filled = rec.emg[:, 1000:1010]
    lo, hi = np.minimum(emg[:, 999], emg[:, 1010]), np.maximum(emg[:, 999], emg[:, 1010])
    assert np.all((filled >= lo[:, None] - 1e-3) & (filled <= hi[:, None] + 1e-3))
    clock = np.load(out / "emg_clock.npz")
    assert np.isnan(clock["package"][1000:1010]).all()
    assert clock["package"][1010] == 1010 % 256


# --------------------------------------------------------------------------- pure parts


def test_the_clock_fit_recovers_rate_and_offset_through_jitter_and_a_late_burst():
    rng = np.random.default_rng(0)
    true_b, a0 = 1 / 497.0, 100.0
    n = np.cumsum(rng.integers(2, 8, 2000)).astype(float)
    t = a0 + true_b * n + rng.uniform(0, 0.002, len(n))  # arrival jitter, 0-2 ms
    t[500:520] += 0.3  # a Wi-Fi burst: those chunks arrive 300 ms late
    seg = np.zeros(len(n))
    seg[1000:] = 1
    t[1000:] += 0.8  # a reconnect: the second segment starts later
    fit, a = fit_clock(n, t, seg, 500.0)
    assert fit.seconds_per_sample == pytest.approx(true_b, rel=1e-5)
    assert fit.outliers >= 20
    assert a[0] == pytest.approx(a0 + 0.001, abs=5e-4)
    assert a[1] - a[0] == pytest.approx(0.8, abs=5e-4)
    assert fit.residual_std_ms < 1.0


def test_gaps_up_to_200_ms_are_interpolated_longer_ones_are_spans():
    fs = 500.0
    frame_t = np.arange(0, 4, 0.05)
    angles = np.tile(np.linspace(100, 170, len(frame_t))[:, None], (1, 15))
    det = np.ones(len(frame_t), bool)
    det[:5] = False  # no hand before 0.25 s: more than 200 ms from the start
    det[20:22] = False  # 1.00-1.05 s missing: detections 0.95 and 1.10 s, 150 ms apart
    det[40:50] = False  # 2.00-2.45 s missing: 1.95 -> 2.50, 0.55 s without a hand
    det[-6:] = False  # the last hand at 3.65 s, the last sample at 3.998 s
    angles[~det] = np.nan
    sample_t = np.arange(int(4 * fs)) / fs
    out, spans = resample_angles(frame_t, angles, det, sample_t)
    assert np.isfinite(out).all()
    assert spans == [(0, 125), (976, 1250), (1826, 2000)]
    assert out[0, 0] == angles[5, 0] and out[0, -1] == angles[-7, 0]  # held at the ends
    # inside the short gap the angles are the line between its two detections
    i = int(1.05 * fs)
    want = np.interp(1.05, [0.95, 1.10], [angles[19, 0], angles[22, 0]])
    assert out[0, i] == pytest.approx(want)


# --------------------------------------------------------------------------- sync


def test_a_recorded_session_recovers_a_known_label_delay(tmp_path):
    """~2 min in real time: the EMG of a synthetic recording with its labels 250 ms late is
    replayed at 500 Hz by the daemon's replay source and its angles are fed as camera labels
    (50 fps), both paced by the monotonic clock; sync must find the generator's own
    zero-offset estimate + 250 ms."""
    from export.labels.sync import estimate_offset
    from export.recordings import write_recording
    from export.synth import make_recording

    fs = 500.0
    delayed = make_recording(seed=0, minutes=2.2, offset_ms=250.0)
    fif = tmp_path / "delayed.fif"
    write_recording(delayed, fif)
    idx = np.arange(0, delayed.n_times, 10)
    labels = PacedAngles(idx / fs, delayed.angles[:, idx].T)
    out = tmp_path / "s"
    result = record(out, minutes=2.05, source=f"replay:{fif}", labels=labels,
                    progress=quiet, install_signals=False)
    assert result.status == "complete"
    doc = json.loads((out / "session.json").read_text())
    rec = read_recording(out / "recording.fif")
    base = make_recording(seed=0, minutes=2.2, offset_ms=0.0)
    baseline = estimate_offset(base.emg[:, : rec.n_times], base.angles[:, : rec.n_times], fs)
    assert doc["sync"]["applied"], doc["sync"]["reason"]
    assert abs(doc["sync"]["offset_ms"] - (baseline.offset_ms + 250.0)) <= 10.0
    assert any(a[2] == "BAD_sync" for a in rec.annotations)
    shift = doc["sync"]["applied_shift"]
    # the FIF holds the shifted labels: they line up with the undelayed ones again
    n = rec.n_times - shift - 50
    err = np.abs(rec.angles[:, 50:n] - base.angles[:, 50:n]).mean()
    assert err < 2.0


# --------------------------------------------------------------------------- faults


class FakeTracker:
    """Every frame shows the same hand."""

    def __init__(self):
        rng = np.random.default_rng(0)
        self.hand = rng.normal(0, 0.05, (21, 3))

    def world_landmarks(self, rgb):
        return self.hand

    def close(self):
        pass


class StallingCamera:
    """A capture that delivers ``n`` frames and then blocks in grab (a stalled camera)."""

    def __init__(self, n):
        self.n, self.i = n, 0

    def __call__(self, source):
        return self

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return True

    def grab(self):
        if self.i >= self.n:
            time.sleep(3600)
        self.i += 1
        time.sleep(0.03)
        return True

    def retrieve(self):
        return True, np.zeros((8, 8, 3), np.uint8)

    def release(self):
        pass


def test_a_camera_that_stalls_ends_the_session_with_the_data_written(tmp_path):
    out = tmp_path / "s"
    # 31 frames: the pre-flight check takes the first, the session labels 30
    result = record(out, minutes=1, source="synthetic", camera=0, tracker=FakeTracker(),
                    capture=StallingCamera(31), camera_timeout_s=0.3, progress=quiet,
                    install_signals=False)
    assert result.status == "fault" and result.exit_code == 1
    assert "camera 0 delivered no frame" in result.message
    rec = read_recording(out / "recording.fif")
    assert 1.0 < rec.n_times / rec.fs < 10.0
    doc = json.loads((out / "session.json").read_text())
    # a frame grabbed between the pre-flight and the session's start is not labelled (a
    # camera hands over its newest frame)
    assert doc["status"] == "fault" and 25 <= doc["camera"]["frames"] <= 30
    assert doc["camera"]["detection_rate"] == 1.0
    # the time after the last frame has no hand: BAD_no_hand up to the end
    last = [a for a in rec.annotations if a[2] == BAD_NO_HAND][-1]
    assert last[0] + last[1] == pytest.approx(rec.n_times / rec.fs)


class StoppingSource(Source):
    """Paced noise for ``seconds``, then nothing; ``resume_after`` seconds later (if given)
    it delivers again, from where real time has got to (samples in between are lost)."""

    name = "stand-in"

    def __init__(self, seconds, resume_after=None):
        super().__init__()
        self.seconds, self.resume_after = seconds, resume_after
        self.t0 = None
        self.sent = 0
        self.starts = 0

    def start(self):
        self.starts += 1
        if self.t0 is None:
            self.t0 = time.monotonic()

    def read(self):
        time.sleep(0.005)
        now = time.monotonic() - self.t0
        silent = now > self.seconds and (self.resume_after is None
                                         or now < self.seconds + self.resume_after)
        due = int(now * self.fs)
        if silent:
            self.sent = due
            return self._empty
        m, self.sent = due - self.sent, due
        return np.random.default_rng(due).normal(0, 20, (8, max(m, 0)))


def _flat_labels(seconds):
    t = np.arange(0, seconds, 1 / 30)
    return PacedAngles(t, np.full((len(t), 15), 160.0))


def test_an_armband_that_drops_for_good_ends_the_session(tmp_path):
    out = tmp_path / "s"
    src = StoppingSource(1.0)
    result = record(out, minutes=1, source=src, labels=_flat_labels(60), drop_limit_s=1.0,
                    progress=quiet, install_signals=False)
    assert result.status == "fault" and result.exit_code == 1
    assert "no EMG for" in result.message and "armband dropped" in result.message
    assert src.starts >= 2  # it reconnected first, as the daemon does
    rec = read_recording(out / "recording.fif")
    assert rec.n_times / rec.fs == pytest.approx(1.0, abs=0.1)
    assert json.loads((out / "session.json").read_text())["status"] == "fault"


def test_a_short_drop_is_reconnected_through_and_marked(tmp_path):
    out = tmp_path / "s"
    src = StoppingSource(1.0, resume_after=0.6)
    result = record(out, minutes=2.5 / 60, source=src, labels=_flat_labels(60),
                    progress=quiet, install_signals=False)
    assert result.status == "complete" and result.exit_code == 0
    rec = read_recording(out / "recording.fif")
    doc = json.loads((out / "session.json").read_text())
    gaps = [a for a in rec.annotations if a[2] == BAD_EMG_GAP]
    assert len(gaps) == 1 and doc["emg"]["reconnects"] == 1
    # the silence lasted 0.6 s: its samples are filled in, so the total keeps real time
    assert gaps[0][0] == pytest.approx(1.0, abs=0.05)
    assert gaps[0][1] == pytest.approx(0.6, abs=0.05)
    assert rec.n_times / rec.fs == pytest.approx(2.5, abs=0.1)


def test_an_existing_session_is_not_replaced_without_force(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "session.json").write_text("{}")
    with pytest.raises(UserError, match="--force"):
        record(out, minutes=0.1, source="synthetic", labels=_flat_labels(1), progress=quiet)
    assert (out / "session.json").read_text() == "{}"


def test_sigterm_ends_the_session_with_everything_written(tmp_path):
    import threading

    out = tmp_path / "s"
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        result = record(out, minutes=1, source="synthetic", labels=_flat_labels(60),
                        progress=quiet)
    finally:
        timer.cancel()
    assert result.status == "terminated" and result.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is restored
    rec = read_recording(out / "recording.fif")
    assert rec.n_times / rec.fs == pytest.approx(1.5, abs=0.3)
    assert json.loads((out / "session.json").read_text())["status"] == "terminated"


@needs_model
def test_sigint_ends_a_running_session_with_everything_written(tmp_path):
    out = tmp_path / "s"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "export.cli", "record", "--out", str(out), "--minutes", "1",
         "--source", "synthetic", "--camera", str(GIF)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        line = ""
        while "left" not in line:  # the first progress line (5 s recorded), after the
            line = proc.stdout.readline()  # pre-flight's lines
            assert line, "the session ended before its first progress line"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert "interrupted: stopped by SIGINT; the session so far is in" in err
    assert "Traceback" not in err
    rec = read_recording(out / "recording.fif")
    assert 4.5 < rec.n_times / rec.fs < 8.0
    doc = json.loads((out / "session.json").read_text())
    assert doc["status"] == "interrupted" and doc["exit_code"] == 130
    assert doc["camera"]["frames"] >= 45
    assert not any(p.name.startswith((".writing", "partial")) for p in out.iterdir())



# --------------------------------------------------------------------------- the session's length


def test_minutes_are_counted_in_samples_from_the_first_one(tmp_path):
    out = tmp_path / "s"
    # 2.01 s: 1005 samples at 500 Hz, not a whole number of the source's 10-sample chunks
    result = record(out, minutes=2.01 / 60, source="synthetic", labels=_flat_labels(60),
                    progress=quiet, install_signals=False)
    assert result.status == "complete" and "minutes recorded" in result.message
    rec = read_recording(out / "recording.fif")
    # the 1005 samples exactly: the rest of the last chunk read is cut
    assert rec.n_times == 1005
    doc = json.loads((out / "session.json").read_text())
    assert doc["emg"]["samples"] == 1005 and 0 < doc["emg"]["samples_cut"] < 50
    clock = np.load(out / "emg_clock.npz")
    assert len(clock["sdk_timestamp"]) == len(clock["package"]) == 1005
    # the arrival points count what is kept: the last one is the cut's
    assert clock["arrival_n"][-1] == 1005 and (np.diff(clock["arrival_n"]) > 0).all()


class FastSource(SyntheticSource):
    """Synthetic EMG delivered at twice real time: its samples run ahead of the wall clock."""

    def __init__(self):
        super().__init__(clock=lambda: 2.0 * time.monotonic())


def test_elapsed_and_left_are_the_emgs_own_time(tmp_path):
    out = tmp_path / "s"
    lines = []
    result = record(out, minutes=4 / 60, source=FastSource(), labels=_flat_labels(60),
                    progress=lines.append, progress_every_s=0.25, install_signals=False)
    assert result.status == "complete"
    rows = [line for line in lines if " left): " in line]
    assert len(rows) >= 3, lines
    for line in rows:
        elapsed = float(line.split(" s of ")[0])
        samples = int(line.split("EMG ")[1].split(" samples")[0])
        left = float(line.split("(")[1].split(" s left")[0])
        # the session ends by samples: its time is theirs (here twice the wall clock's)
        assert abs(elapsed - samples / 500.0) <= 0.51, line
        assert abs(left - (4.0 - samples / 500.0)) <= 0.51, line
    assert read_recording(out / "recording.fif").n_times == 2000


# --------------------------------------------------------------------------- video files


def test_a_video_labelled_slower_than_real_time_is_labelled_to_the_end(tmp_path):
    video = tmp_path / "clip.avi"
    video.write_bytes(b"stand-in")  # the capture stand-in reads it
    out = tmp_path / "s"
    lines = []
    result = record(out, minutes=3 / 60, source="synthetic", camera=str(video),
                    capture=SlowVideo(60), tracker=SlowTracker(), progress=lines.append,
                    install_signals=False)
    assert result.status == "complete" and result.exit_code == 0
    assert any(line.startswith("labelling the last") for line in lines), lines
    rec = read_recording(out / "recording.fif")
    lm = np.load(out / "landmarks.npz")
    doc = json.loads((out / "session.json").read_text())
    # every frame inside the 3 s of EMG is labelled, at its own time (10 fps), none skipped
    assert doc["camera"]["frames"] in (30, 31) and lm["detected"].all()
    np.testing.assert_allclose(np.diff(lm["t"]), 0.1, atol=1e-6)
    assert lm["t"][-1] > rec.n_times / rec.fs - 0.2
    # so no tail of the recording is without a hand
    assert not [a for a in rec.annotations if a[2] == BAD_NO_HAND]
    assert doc["hand_seen_s"] == pytest.approx(doc["duration_s"])
    lab = doc["labelling"]
    assert lab["video_fps"] == 10.0 and lab["frames_labelled"] == doc["camera"]["frames"]
    assert lab["labelled_fps"] < 8.0 and lab["max_lag_s"] > 0.5
    assert lab["labelled_after_recording_s"] > 0.5
    assert lines[-1] == "complete: 0.1 min of EMG, 0.1 min with the hand seen"


class HeaderlessVideo(SlowVideo):
    """A video file whose header gives no frame count (as some containers): its length is
    known only when its end is read."""

    def get(self, prop):
        return 0.0 if prop == 7 else super().get(prop)


class SlowerTracker(FakeTracker):
    """A hand in every frame, found at about 3.3 frames/s: a third of the 10 fps video."""

    def world_landmarks(self, rgb):
        time.sleep(0.3)
        return self.hand


@pytest.mark.parametrize("tracker, minutes", [
    (SlowTracker, 6 / 60),    # the labels reach the video's end while the EMG goes on
    (SlowerTracker, 3 / 60),  # the EMG's minutes are in first: the rest is labelled after
], ids=["video-ends-during-emg", "video-ends-while-labelling-after"])
def test_a_video_without_a_length_ends_the_emg_at_its_end(tmp_path, tracker, minutes):
    video = tmp_path / "clip.avi"
    video.write_bytes(b"stand-in")
    out = tmp_path / "s"
    lines = []
    result = record(out, minutes=minutes, source="synthetic", camera=str(video),
                    capture=HeaderlessVideo(20), tracker=tracker(), progress=lines.append,
                    install_signals=False)
    assert result.status == "complete", result.message
    # the video is 2 s long (20 frames at 10 fps): so is the recording, and the message
    assert result.message == "the video ended after 2.0 s"
    rec = read_recording(out / "recording.fif")
    assert rec.n_times == 1000
    doc = json.loads((out / "session.json").read_text())
    assert doc["camera"]["frames"] == 20 and doc["emg"]["samples_cut"] > 0
    # every frame labelled, none skipped, and no unlabelled tail after the video's end
    assert not [a for a in rec.annotations if a[2] == BAD_NO_HAND]
    assert doc["hand_seen_s"] == pytest.approx(2.0)


def test_a_looped_video_goes_on_with_its_times(tmp_path):
    from export.labels.camera import Camera

    video = tmp_path / "clip.avi"
    video.write_bytes(b"stand-in")
    cap = SlowVideo(5)
    with Camera(video, capture=cap, loop=True) as cam:
        t = [cam.read().t for _ in range(12)]
        assert cam.passes == 2 and cap.opened == 3
    np.testing.assert_allclose(t, np.arange(12) / 10.0, atol=1e-9)
    with Camera(video, capture=SlowVideo(5)) as cam:  # without loop the file ends
        assert len(list(cam)) == 5


@needs_model
def test_a_looped_gif_labels_the_whole_session(tmp_path):
    out = tmp_path / "s"
    result = record(out, minutes=10 / 60, source="synthetic", camera=str(GIF), loop=True,
                    progress=quiet, install_signals=False)
    assert result.status == "complete" and "minutes recorded" in result.message
    rec = read_recording(out / "recording.fif")
    lm = np.load(out / "landmarks.npz")
    doc = json.loads((out / "session.json").read_text())
    assert rec.n_times >= 5000
    # the GIF lasts 8 s: its second pass's frames follow the first's, 0.1 s apart
    assert doc["camera"]["frames"] in (100, 101) and doc["labelling"]["video_passes"] == 2
    np.testing.assert_allclose(np.diff(lm["t"]), 0.1, atol=1e-6)
    # the second pass sees what the first saw: the hand in the same frames
    det = lm["detected"]
    assert det[:20].any() and (det[80:100] == det[:20]).mean() > 0.8
