"""Labels on the device (docs/learning.md, "Labels on the device"): the daemon with a real LSL
EMG stream and a real LSL angle stream on loopback, its kept segments, its live errors, the
label stream going away and coming back, the free-space floor, the delay estimate on the
running buffer, and the loop's prediction count with labels on and off."""

import json
import time
import uuid

import numpy as np
import pytest
from handkit import Started as Running
from handkit import wait_until

from edge.bundle import load_bundle
from edge.config import check_values, load_config
from edge.daemon import Daemon
from edge.errors import UserError
from edge.learning import keep
from edge.learning.labels import LabelRing, parse_labels
from edge.learning.sync import estimate_offset
from edge.model import Model
from edge.synthetic import SyntheticSubject, synthetic_recording
from edge.view.state import DaemonState

lsl = pytest.importorskip("mne_lsl.lsl")
FS = 500.0
DELAY_MS = 80.0
NAN_SPAN = (2500, 3000)  # sender samples whose labels say "no hand in view"


def unique(prefix):
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


class Hand:
    """A hand stand-in that counts the targets it gets (labels never reach it)."""

    name = "counting-hand"

    def __init__(self):
        self.targets = 0
        self.safe = 0

    def open(self):
        pass

    def write(self, t, angles):
        self.targets += 1

    def safe_pose(self):
        self.safe += 1

    def close(self):
        pass


class Sender:
    """An EMG outlet (8 channels) and, optionally, an angle outlet (15 channels) fed from one
    synthetic person: sample k of the EMG is stamped ``t0 + k/FS``; its true angles go out as
    a label stamped ``DELAY_MS`` later, one label per sample (a row of NaN over
    :data:`NAN_SPAN`)."""

    def __init__(self, labels=True):
        self.emg_name, self.ang_name = unique("emg"), unique("angles")
        self.gen = SyntheticSubject(4, 1, FS)
        self.t0 = lsl.local_clock()
        self.k = 0
        self.angles = []  # true angles (15, n) per chunk
        self.labels_on = labels
        self.emg = lsl.StreamOutlet(lsl.StreamInfo(self.emg_name, "EMG", 8, FS, "float32",
                                                   "test-emg"), chunk_size=20)
        self.ang = self.open_angles() if labels else None
        self.paused = False

    def open_angles(self):
        return lsl.StreamOutlet(lsl.StreamInfo(self.ang_name, "Angles", 15, 0.0, "float32",
                                               "test-angles"), chunk_size=20)

    def push(self, n, chunk=20, speed=2.0, until=None):
        assert self.emg.wait_for_consumers(timeout=10.0), "the daemon never connected"
        if self.ang is not None:
            assert self.ang.wait_for_consumers(timeout=10.0), "no label inlet connected"
        for _ in range(n // chunk):
            if until is not None and until():
                return
            emg, _, ang = self.gen.generate(chunk)
            ks = self.k + np.arange(chunk)
            stamps = self.t0 + ks / FS
            self.emg.push_chunk(np.ascontiguousarray(emg.T, dtype=np.float32), stamps)
            self.angles.append(ang)
            if self.ang is not None and not self.paused:
                rows = np.ascontiguousarray(ang.T, dtype=np.float32)
                rows[(ks >= NAN_SPAN[0]) & (ks < NAN_SPAN[1])] = np.nan
                self.ang.push_chunk(rows, stamps + DELAY_MS / 1000.0)
            self.k += chunk
            time.sleep(chunk / FS / speed)

    def true_angles(self):
        return np.concatenate(self.angles, axis=1)


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def config(source, keep_dir, labels=None, **learn):
    cfg = load_config(None, {"rate_hz": 10, "source": source})
    cfg.lsl.resolve_s = 0.5
    cfg.stream.reconnect_min_s = 0.05
    cfg.stream.reconnect_max_s = 0.2
    cfg.monitor.summary_every_s = 0
    cfg.adapt.seconds = 0
    cfg.labels.source = labels
    cfg.learn.keep_dir = str(keep_dir)
    cfg.learn.segment_s = 5.0
    for k, v in learn.items():
        setattr(cfg.learn, k, v)
    return cfg


# ------------------------------------------------------------------ the grammar
@pytest.mark.parametrize("text, words", [
    ("camera:-1", "index is 0 or more"), ("camera:", "camera index >= 0"),
    ("camera:no-such-clip.mp4", "existing video file"), ("lsl:", "stream's name"),
    ("lsl: x", "surrounding spaces"), ("usb:0", "not a label source")])
def test_bad_label_sources_are_one_line(text, words):
    cfg = load_config(None, {})
    cfg.labels.source = text
    with pytest.raises(UserError) as e:
        check_values(cfg, "config x.yaml")
    assert words in str(e.value) and "\n" not in str(e.value)
    assert str(e.value).startswith("config x.yaml: labels")


def test_good_label_sources(tmp_path):
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"")
    assert parse_labels("camera:0").arg == "0"
    assert parse_labels(f"camera:{clip}").arg == str(clip)
    assert parse_labels("lsl:hand").text == "lsl:hand"


# ------------------------------------------------------------------ kept segments
def test_kept_segments_hold_the_labels_at_the_right_samples(loaded, tmp_path):
    bundle, model = loaded
    s = Sender()
    d = Daemon(config(f"lsl:{s.emg_name}", tmp_path, f"lsl:{s.ang_name}"), bundle, model,
               sink=Hand())
    with Running(d):
        s.push(int(12 * FS))
        wait_until(lambda: d.samples_received >= s.k - 200, what="the samples")
        daemon_file = json.loads((tmp_path / keep.DAEMON_FILE).read_text())
        time.sleep(0.5)
        status = d.monitor.labels_status()
    assert daemon_file["model_sha256"] == bundle.manifest["files"]["model.onnx"]["sha256"]
    assert not (tmp_path / keep.DAEMON_FILE).exists()  # removed at stop
    segs = keep.read_segments(tmp_path, skip_bad=False)
    assert len(segs) >= 2, [x.n_windows for x in segs]
    k_first = int(round((d.source.first_stamp - s.t0) * FS))  # daemon sample 0 = sender's
    true = s.true_angles()
    ends = np.concatenate([x.end for x in segs])
    assert (np.diff(ends) == d.step).all()  # no window twice, none lost between segments
    labelled = in_nan = compared = 0
    for seg in segs:
        assert seg.meta["model_sha256"] == daemon_file["model_sha256"]
        assert seg.meta["features_sha256"] == keep.features_identity(bundle)
        y = keep.labels_at(seg, FS, delay_ms=DELAY_MS)
        k = seg.end + k_first
        nan = (k >= NAN_SPAN[0] - 80) & (k < NAN_SPAN[1] + 80)
        have = np.isfinite(y).all(axis=1)
        assert not have[(k >= NAN_SPAN[0]) & (k < NAN_SPAN[1])].any()  # no hand, no label
        ok = have & ~nan & (k < true.shape[1])
        assert np.abs(y[ok] - true[:, k[ok]].T).max() < 0.05  # the angle of that very sample
        compared += int(ok.sum())
        labelled += int(have.sum())
        in_nan += int(nan.sum())
        # the model's raw angles are kept for every window that made a prediction
        assert np.isfinite(seg.pred[seg.valid & (seg.end >= seg.end[0] + 1000)]).all()
    assert compared > 0.6 * len(ends)
    assert in_nan > 0
    # one live error per segment with labels, in degrees per labelled angle
    with_labels = [int(x.end[-1]) for x in segs
                   if np.isfinite(keep.labels_at(x, FS)).all(axis=1).any()]
    assert [e[0] for e in d.live_errors] == with_labels
    for _, err, n, sha in d.live_errors:
        assert n > 0 and 0 < err / n < 90 and sha == daemon_file["model_sha256"]
    assert status.startswith(f"labels lsl:{s.ang_name} ") and "% of windows" in status
    assert "delay not estimated yet" in status and "kept " in status


def test_label_stream_that_stops_and_comes_back(loaded, tmp_path):
    bundle, model = loaded
    s = Sender()
    hand = Hand()
    d = Daemon(config(f"lsl:{s.emg_name}", tmp_path, f"lsl:{s.ang_name}"), bundle, model,
               sink=hand)
    with Running(d):
        s.push(int(3 * FS))
        wait_until(lambda: d.collector.reader.state == "streaming", what="the labels")
        s.ang = None  # the label stream goes away; the EMG goes on
        before = hand.targets
        s.push(int(6 * FS), until=lambda: d.collector.reader.state == "stopped")
        assert d.collector.reader.state == "stopped"
        assert "stopped" in d.monitor.labels_status()
        s.push(int(1 * FS))
        assert hand.targets > before  # the hand kept getting targets meanwhile
        s.ang = s.open_angles()  # back, under the same name
        s.push(int(8 * FS), until=lambda: d.collector.reader.state == "streaming")
        assert d.collector.reader.state == "streaming"
        assert d.collector.reader.appeared == 2
        assert d.state == "running"
    assert "stopped" not in d.monitor.labels_status()


def test_free_space_floor_keeps_nothing_and_the_daemon_runs_on(loaded, tmp_path):
    bundle, model = loaded
    s = Sender()
    d = Daemon(config(f"lsl:{s.emg_name}", tmp_path, f"lsl:{s.ang_name}",
                      min_free_mb=1e6), bundle, model, sink=Hand())
    with Running(d):
        s.push(int(9 * FS))
        wait_until(lambda: d.collector.keep.refused > 0, what="a refused segment")
        status = d.monitor.labels_status()
        assert d.monitor.predictions > 0 and d.state == "running"
        view = DaemonState(d)()["labels"]  # the live view's row says so too
        assert view["keeping"] is False and view["status"] == d.monitor.labels_status()
        assert view["source"] == f"lsl:{s.ang_name}" and view["stream"] == "streaming"
    assert "keeping stopped" in status and "learn.min_free_mb" in status
    assert keep.list_segments(tmp_path) == []


def test_predictions_with_labels_on_equal_those_without(loaded, tmp_path):
    """The loop never waits for labels: the same samples make the same predictions."""
    bundle, model = loaded
    counts = []
    for labels in (False, True):
        s = Sender(labels=labels)
        d = Daemon(config(f"lsl:{s.emg_name}", tmp_path / str(labels),
                          f"lsl:{s.ang_name}" if labels else None), bundle, model,
                   sink=Hand())
        with Running(d):
            s.push(int(6 * FS))
            wait_until(lambda d=d, s=s: d.samples_received >= s.k - 1, timeout=20,
                       what="every sample")
            time.sleep(0.3)
        counts.append((d.samples_received, d.monitor.predictions))
    assert counts[0][0] == counts[1][0]
    assert counts[0][1] == counts[1][1] > 0, counts


# ------------------------------------------------------------------ the delay
def test_delay_is_estimated_on_the_running_buffer(loaded, tmp_path):
    """The collector's own buffers (raw EMG and clock anchors as the loop fills them, labels
    as the reader does), 2 minutes of a synthetic person whose labels lag by 80 ms, a span
    without a hand. The method measures the whole lag of the joints' speed behind the EMG's
    move activity, so the same person's labels without a delay give its baseline (what
    ``trr-export sync`` removes from the training recordings too): the estimate is 80 ms
    above that, as the export side's tests check for whole recordings."""
    bundle, model = loaded
    cfg = config("synthetic", tmp_path, "lsl:never-opened")
    d = Daemon(cfg, bundle, model, sink=Hand())
    c = d.collector
    assert c.delay_ms is None
    emg, _, angles = synthetic_recording(seed=5, minutes=2.0, offset_ms=DELAY_MS)
    n = emg.shape[1]
    stamps = 500.0 + np.arange(n) / FS
    for start in range(0, n, 50):
        stop = min(start + 50, n)
        d.sample_clock.chunk(start, stop - start, time.perf_counter(), stamps[start:stop])
        c.on_chunk(start, emg[:, start:stop])
    rows = angles.T.astype(np.float32).copy()
    rows[int(40 * FS):int(45 * FS)] = np.nan
    every = 16  # labels at ~31 Hz
    c.labels.append(stamps[::every], rows[::every])
    c._read_labels()
    assert abs(c.label_t[0]) < 1e-6  # stamps on the sample count, through the anchors
    assert abs(c.label_t[-1] - (n - 1) // every * every) < 1e-6
    report = c.estimate_delay()
    assert report is not None and report.applied, report
    e0, _, a0 = synthetic_recording(seed=5, minutes=2.0)
    base = estimate_offset(e0, a0, FS, n_segments=4, min_segment_s=30.0, warn=False)
    assert base.applied
    assert abs(c.delay_ms - base.offset_ms - DELAY_MS) <= 20.0, (c.delay_ms, base.offset_ms)
    assert f"delay {c.delay_ms:.0f} ms" in c.status()
    assert c.delay_ref_ms is None and "not referenced" in c.delay_note
    # with the model's predictions in the ring (here a model that is exactly right: the true,
    # undelayed angles at every window's end) the lag on them is the baseline, and what is
    # left is the labels' own delay
    ring = c.windows
    ends = np.arange(600, n, 50)
    ring.end[: len(ends)] = ends
    ring.pred[: len(ends)] = a0[:, ends].T
    ring.count = len(ends)
    c.estimate_delay()
    assert c.delay_ref_ms is not None and abs(c.delay_ref_ms - base.offset_ms) <= 20.0
    assert abs(c.delay_ms - DELAY_MS) <= 20.0, (c.delay_ms, c.delay_ref_ms)
    assert c.delay_note == "estimated"


def test_label_ring_wraps():
    r = LabelRing(capacity=128, n=2)
    for i in range(10):
        t = np.arange(i * 50, (i + 1) * 50, dtype=float)
        r.append(t, np.stack([t, -t], axis=1).astype(np.float32))
    t, y, count = r.since(0)
    assert count == 500 and t[-1] == 499 and (np.diff(t) == 1).all()
    assert (y[:, 0] == t).all()


# ------------------------------------------------------------------ camera:N
STAND_IN = '''#!{python}
"""A stand-in for trr-export label-video --lsl: 15 angles on the named stream for 1.5 s."""
import sys, time
import numpy as np
import mne_lsl.lsl as lsl
args = sys.argv[1:]
assert args[0] == "label-video", args
name = args[args.index("--lsl") + 1]
print("stand-in camera", args[args.index("--camera") + 1], "arm", args[args.index("--arm") + 1],
      "mirror" if "--mirror" in args else "no-mirror", file=sys.stderr, flush=True)
out = lsl.StreamOutlet(lsl.StreamInfo(name, "Angles", 15, 0.0, "float32", "stand-in"))
out.wait_for_consumers(timeout=10.0)
t_end = time.monotonic() + 1.5
while time.monotonic() < t_end:
    out.push_sample(np.full(15, 120.0, np.float32))
    time.sleep(0.02)
sys.exit(3)
'''


def test_camera_child_is_supervised_and_ends_with_the_daemon(loaded, tmp_path, caplog):
    import logging
    import sys

    from edge.learning.labels import CameraLabels

    bundle, model = loaded
    script = tmp_path / "label-video-stand-in"
    script.write_text(STAND_IN.format(python=sys.executable))
    script.chmod(0o755)
    s = Sender(labels=False)
    d = Daemon(config(f"lsl:{s.emg_name}", tmp_path / "keep", "camera:0"), bundle, model,
               sink=Hand())
    c = d.collector
    c.reader = CameraLabels(parse_labels("camera:0"), mirror=True, arm="left", ring=c.labels,
                            command=str(script))
    with caplog.at_level(logging.INFO, logger="edge.learning.labels"), Running(d):
        s.push(int(60 * FS), until=lambda: c.reader.restarts >= 1 and c.reader.appeared >= 2)
        assert c.reader.restarts >= 1 and c.reader.appeared >= 2  # it exited, came back
        assert len(c.label_t) > 0 and np.allclose(c.label_y, 120.0)
        child = c.reader.child
    assert child.poll() is not None  # ended with the daemon
    assert "stand-in camera 0 arm left mirror" in caplog.text  # its stderr, logged
    assert "label-video exited with 3; restarting" in caplog.text


def test_camera_without_the_export_command_says_what_to_install(loaded, tmp_path):
    from edge.learning.labels import CameraLabels

    bundle, model = loaded
    s = Sender(labels=False)
    d = Daemon(config(f"lsl:{s.emg_name}", tmp_path, "camera:0"), bundle, model, sink=Hand())
    c = d.collector
    c.reader = CameraLabels(parse_labels("camera:0"), ring=c.labels, command=None)
    c.reader.command = None
    with Running(d):
        s.push(int(3 * FS))
        status = d.monitor.labels_status()
        assert d.monitor.predictions > 0
    assert "refused" in status and "record and lsl extras" in status


def test_a_keep_dir_that_cannot_be_made_is_one_line(loaded, tmp_path):
    bundle, model = loaded
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(UserError) as e:
        Daemon(config("synthetic", blocker / "keep", "lsl:x"), bundle, model, sink=Hand())
    assert "learn.keep_dir" in str(e.value) and "\n" not in str(e.value)


def test_a_reload_keeps_the_new_models_windows_apart(loaded, tmp_path):
    bundle, model = loaded
    s = Sender()
    cfg = config(f"lsl:{s.emg_name}", tmp_path, f"lsl:{s.ang_name}")
    cfg.bundle = str(bundle.model_path.parent)  # a reload re-reads it
    d = Daemon(cfg, bundle, model, sink=Hand())
    with Running(d):
        s.push(int(4 * FS))
        first_file = (tmp_path / keep.DAEMON_FILE).stat().st_mtime_ns
        d.request_reload()
        s.push(int(4 * FS), until=lambda: bool(d.reloads))
        s.push(int(4 * FS))
        assert d.reloads and d.reloads[-1]["ok"]
        assert (tmp_path / keep.DAEMON_FILE).stat().st_mtime_ns > first_file  # rewritten
    swap = d.reloads[-1]["sample"]
    segs = keep.read_segments(tmp_path, skip_bad=False)
    # no segment holds windows of both sides of the swap
    assert all((x.end < swap).all() or (x.end >= swap).all() for x in segs)
    assert any((x.end < swap).all() for x in segs) and any((x.end >= swap).all() for x in segs)


def test_arrival_times_map_labels_within_a_millisecond(loaded, tmp_path):
    """A source without stamps of its own (the armband, synthetic): each chunk's arrival on
    LSL's clock is late by 0-8 ms; the smallest offset among neighbouring chunks places a
    label within a millisecond of its sample."""
    bundle, model = loaded
    d = Daemon(config("synthetic", tmp_path, "lsl:never-opened"), bundle, model, sink=Hand())
    c = d.collector
    clock = d.sample_clock
    rng = np.random.default_rng(1)
    chunk = np.zeros((8, 20))
    for start in range(0, 20 * 500, 20):
        late = rng.uniform(0.0, 0.008)
        # arrival on the perf_counter clock: the newest sample's time plus the lateness
        clock.offset = 100.0
        clock.chunk(start, 20, (start + 19) / FS + late, None)
        c.on_chunk(start, chunk)
    true = np.array([1000.5, 4321.0, 9000.25])
    got = c.to_samples(100.0 + true / FS)
    assert np.abs(got - true).max() < 0.5, got - true  # half a sample: 1 ms at 500 Hz


def test_a_restarted_daemon_keeps_counting_on_from_the_rings_newest_window(loaded, tmp_path):
    """The sample count starts at 0 in every daemon process; on disk it goes on a minute after
    the newest kept window, so the ring prunes its oldest and no sequence joins two runs."""
    bundle, model = loaded
    n, f, j = 20, bundle.spec.n_features, bundle.n_joints
    old = keep.Segment(end=np.arange(n, dtype=np.int64) * 50 + 90_000,
                       x=np.zeros((n, f), np.float32), valid=np.ones(n, bool),
                       adapted=np.ones(n, bool), pred=np.full((n, j), np.nan, np.float32),
                       label_t=np.zeros(0), label_y=np.zeros((0, j), np.float32), meta={})
    keep.write_segment(tmp_path / keep.segment_name(1), old)
    d = Daemon(config("synthetic", tmp_path, "lsl:never-opened"), bundle, model, sink=Hand())
    c = d.collector
    assert c.run_offset == 90_000 + 19 * 50 + 60 * 500
    ring = c.windows
    for k in range(3):  # this run's first windows, from sample 0 on
        c.on_window(600 + 50 * k, np.zeros(f, np.float32), True, False)
    c._segment(ring, 0, ring.count)
    segs = keep.read_segments(tmp_path)
    assert [s.path.name for s in segs] == ["seg-000001.npz", "seg-000002.npz"]
    assert segs[1].end[0] == c.run_offset + 600 > segs[0].end[-1]
