"""The recording's guidance: the joints' coverage, the view's history and camera image, the
terminal's progress line, ``session --view``, and the recording page in headless Chromium
during a real ``record`` session (the shared real-hand GIF as the camera, real MediaPipe)."""

import base64
import json
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from viewkit import CHROMIUM, chromium, free_port, get_json, png_size, wait_for

from edge.joints import JOINT_NAMES
from export.labels.coverage import (
    EXPECTED_RANGE,
    MIN_FRAMES,
    N_BINS,
    Coverage,
    bin_counts,
    shares,
)
from export.labels.stores import EmgStore, LabelStore

GIF = Path(__file__).resolve().parents[2] / ".." / "shared" / "testdata" / "mediapipe" / \
    "hand_detection_android_gpu_small.gif"


@pytest.fixture
def server():
    """``server(snapshot=..., **kw)``: started view servers on a free loopback port, closed
    after the test."""
    from edge.view.server import ViewServer

    started = []

    def make(snapshot=dict, **kw):
        v = ViewServer(("127.0.0.1", 0), snapshot, **kw).start()
        started.append(v)
        return v

    yield make
    for v in started:
        v.close()


def fetch(url, timeout=3.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


# ----------------------------------------------------------------------------- coverage



def gif_frames(cv2):
    """The shared real-hand GIF's frames, BGR as OpenCV reads them."""
    cap = cv2.VideoCapture(str(GIF))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames

def test_expected_ranges_are_interior_angles_up_to_straight():
    assert EXPECTED_RANGE.shape == (15, 2)
    assert (EXPECTED_RANGE[:, 1] == 180).all() and (EXPECTED_RANGE[:, 0] >= 0).all()
    # AAOS normal flexion: finger PIP 100, MCP and DIP 90; thumb MCP 50, IP 80
    r = dict(zip(JOINT_NAMES, EXPECTED_RANGE[:, 0], strict=True))
    assert r["Index_PIP"] == 80 and r["Pinky_MCP"] == 90 and r["Ring_DIP"] == 90
    assert r["Thumb_MCP"] == 130 and r["Thumb_IP"] == 100


def test_known_angles_give_known_shares():
    ranges = np.array([[80.0, 180.0], [90.0, 180.0]])  # bins of 10 and 9 degrees
    a = np.array([[80.0, 90.0], [85.0, 180.0], [179.0, 135.0], [180.0, 135.5]] * 3)
    counts = bin_counts(a, ranges)
    # joint 0: 80 and 85 in bin 0, 179 and 180 (the upper edge) in bin 9
    assert counts[0].tolist() == [6, 0, 0, 0, 0, 0, 0, 0, 0, 6]
    # joint 1: 90 -> bin 0, 180 -> bin 9, 135 and 135.5 -> bin 5
    assert counts[1].tolist() == [3, 0, 0, 0, 0, 6, 0, 0, 0, 3]
    assert shares(counts, min_frames=3).tolist() == [0.2, 0.3]
    assert shares(counts, min_frames=4).tolist() == [0.2, 0.1]


def test_nan_frames_are_left_out_and_a_glitch_visits_nothing():
    a = np.full((40, 15), 150.0)
    a[::2] = np.nan  # frames without a hand
    a[1, 4] = np.nan  # one degenerate joint in a frame with a hand
    a[3, 0] = 131.0  # one frame far off: fewer than MIN_FRAMES
    counts = bin_counts(a)
    assert counts.sum(axis=1)[0] == 20 and counts.sum(axis=1)[4] == 19
    s = shares(counts)
    assert s[0] == 1 / N_BINS  # 150 visited; the single 131 is not
    assert MIN_FRAMES > 1 and s.tolist() == [1 / N_BINS] * 15


def test_beyond_the_range_counts_in_the_end_bin():
    a = np.full((MIN_FRAMES, 15), 20.0)  # folded further than the expected range
    assert (bin_counts(a)[:, 0] == MIN_FRAMES).all()


def test_counting_as_frames_arrive_equals_counting_once():
    rng = np.random.default_rng(4)
    ang = rng.uniform(125, 180, (500, 15))  # the upper part of every range
    ang[rng.random(500) < 0.2] = np.nan
    store = LabelStore(capacity=16)  # grows while counted
    cov = Coverage()
    for i, a in enumerate(ang):
        store.add(i / 30, np.zeros((21, 3)), a)
        if i % 37 == 0:
            cov.update(store)
    cov.update(store)
    once = Coverage().add(ang)
    assert cov.seen == 500 and (cov.counts == once.counts).all()
    assert cov.counts.sum() == np.isfinite(ang).sum()
    low = cov.lowest(3)
    assert len(low) == 3 and [s for _, s in low] == sorted(cov.shares())[:3] and low[0][1] < 1


# ----------------------------------------------------------------------------- progress


def test_the_progress_line_names_the_joints_to_move_more():
    from export.labels.record import _progress_line

    store, lstore = EmgStore(8, 500.0), LabelStore()
    line = _progress_line(5.0, 480.0, store, lstore)
    assert line.startswith("    5 s of 480 s (475 s left): hand in - of frames, EMG 0 samples")
    assert line.endswith("; coverage -")
    a = np.full(15, 180.0)
    for i, v in enumerate(np.linspace(90, 180, 60)):
        a[3:] = v  # the fingers sweep their range, the thumb stays straight
        lstore.add(i / 10, np.zeros((21, 3)), a.copy())
    line = _progress_line(6.0, 480.0, store, lstore)
    assert "hand in 100% of frames" in line and "camera 10.0 fps" in line
    head, tail = line.split("; coverage ")
    assert head.endswith("fps")
    # the three thumb joints saw one bin; the others most of theirs
    assert tail.endswith("move more: Thumb_CMC 10%, Thumb_MCP 10%, Thumb_IP 10%"), tail


# ----------------------------------------------------------------------------- server


def test_history_returns_the_past_samples(server):
    n = {"k": 0}

    def trace():
        n["k"] += 1
        return [float(n["k"])] * 15 if n["k"] % 4 else None  # every fourth: no angles

    v = server(snapshot=lambda: {"mode": "record"}, rate_hz=20, trace=trace)
    time.sleep(1.0)
    h = json.loads(fetch(v.url + "history.json")[2])
    got = [a[0] for a in h["angles"]]
    assert len(got) >= 8 and h["rate_hz"] == 20 and h["span_s"] == 30
    assert got == sorted(got) and all(k % 4 for k in got)  # oldest first, gaps left out
    assert len(h["age_s"]) == len(got) and h["age_s"] == sorted(h["age_s"], reverse=True)
    assert h["age_s"][0] > 0.5  # samples from before the request: the page's past


def test_history_is_a_bounded_ring(server):
    v = server(snapshot=dict, rate_hz=50, trace=lambda: [1.0] * 15, history_s=0.2)
    time.sleep(0.6)
    h = json.loads(fetch(v.url + "history.json")[2])
    assert len(h["angles"]) == 10 == v.history.maxlen


def test_without_a_trace_the_history_is_empty(server):
    v = server()
    assert json.loads(fetch(v.url + "history.json")[2])["angles"] == []


def test_the_frame_is_the_one_the_snapshot_names(server):
    k = {"tag": 0}

    def image():
        k["tag"] += 1
        t = k["tag"]
        return t, f"jpeg {t}".encode(), {"points": [[0.5, 0.25]] * 21, "size": [40, 30]}

    v = server(snapshot=lambda: {"mode": "record"}, rate_hz=50, image=image, image_hz=5)
    snaps = [json.loads(fetch(v.url + "state.json")[2]) for _ in range(3)]
    tag = snaps[-1]["frame"]["tag"]
    assert snaps[-1]["frame"]["size"] == [40, 30] and len(snaps[-1]["frame"]["points"]) == 21
    code, ctype, body = fetch(v.url + f"frame.jpg?f={tag}")
    assert (code, ctype, body) == (200, "image/jpeg", f"jpeg {tag}".encode())
    for _ in range(2):  # two newer images are taken; the one named is still kept
        time.sleep(0.3)
        fetch(v.url + "state.json")
    assert k["tag"] == tag + 2 and fetch(v.url + f"frame.jpg?f={tag}")[2] == body
    time.sleep(0.3)
    newest = json.loads(fetch(v.url + "state.json")[2])["frame"]["tag"]
    assert newest == tag + 3
    # no longer kept: no image at all, never another one under the named image's points
    with pytest.raises(urllib.error.HTTPError) as e:
        fetch(v.url + f"frame.jpg?f={tag}")
    assert e.value.code == 404
    assert fetch(v.url + "frame.jpg")[2] == b"jpeg %d" % newest  # no tag: the newest
    # a few images a second at most, however often snapshots are built
    assert k["tag"] <= 5 * 1.5


def test_no_frame_endpoint_without_an_image(server):
    v = server(snapshot=lambda: {"mode": "run"})
    with pytest.raises(urllib.error.HTTPError) as e:
        fetch(v.url + "frame.jpg")
    assert e.value.code == 404
    assert "frame" not in json.loads(fetch(v.url + "state.json")[2])


def test_record_view_encodes_the_newest_camera_frame():
    cv2 = pytest.importorskip("cv2")
    from export.labels.preview import Preview, RecordView

    pv = Preview(False, print)
    store, lstore = EmgStore(8, 500.0), LabelStore()
    rv = RecordView(store, lstore, "synthetic", seconds=60.0, preview=pv)
    assert rv.image() is None  # no frame yet
    img = np.zeros((480, 960, 3), np.uint8)
    img[:, :480] = (0, 0, 255)
    pts = np.tile([0.25, 0.5], (21, 1))
    pv.show(img, True, pts)
    tag, jpeg, meta = rv.image()
    assert rv.image()[1] is jpeg  # the same frame is not encoded again
    out = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert out.shape == (320, 640, 3) and meta["size"] == [640, 320]  # scaled to 640 wide
    assert out[160, 100, 2] > 200 and out[160, 500, 2] < 50
    assert meta["points"] == pts.tolist()
    pv.show(img, False, None)
    assert rv.image()[0] == tag + 1 and rv.image()[2]["points"] is None
    s = rv()
    assert s["mode"] == "record" and s["left_s"] <= 60 and s["frames"] == 0
    assert s["hand_share"] is None and len(s["coverage"]["share"]) == 15


def test_the_views_time_is_the_emgs_and_it_says_when_labelling_goes_on():
    from export.labels.preview import RecordView
    from export.labels.record import LABELLING_STAGE

    store, lstore = EmgStore(8, 500.0), LabelStore()
    rv = RecordView(store, lstore, "synthetic", seconds=60.0)
    s = rv()
    assert s["elapsed_s"] == 0.0 and s["left_s"] == 60.0 and s["stage"] == "recording"
    store.add(np.zeros((8, 5000)), time.monotonic())  # 10 s of samples, at once
    store.gap_samples = 2500  # and 5 s of a reconnect's silence, to be filled
    s = rv()
    # the session ends by samples: its elapsed and left are theirs, not the wall clock's
    assert s["elapsed_s"] == pytest.approx(15.0) and s["left_s"] == pytest.approx(45.0)
    store.add(np.zeros((8, 25000)), time.monotonic())
    rv.stage = LABELLING_STAGE  # the EMG is complete, the video's rest is labelled
    s = rv()
    assert s["elapsed_s"] == 60.0 and s["left_s"] == 0.0
    assert s["stage"] == "labelling the rest of the video"


# ----------------------------------------------------------------------------- session


def test_session_takes_view_and_refuses_a_bad_one_before_recording(tmp_path, capsys):
    from export.cli import build_parser
    from export.cli import main as export_main

    args = build_parser().parse_args(["session", "--out", "s", "--view", "8080"])
    assert args.view == "8080"
    rc = export_main(["session", "--out", str(tmp_path / "s"), "--source", "synthetic",
                      "--minutes", "0.05", "--view", "host:80"])
    err = capsys.readouterr().err
    # the address reached record(), which refuses it before any device or file is opened
    assert rc == 1 and "--view: view 'host:80': host 'host' is not a literal IP" in err
    assert not (tmp_path / "s" / "recording.fif").exists()


# ----------------------------------------------------------------------------- browser


def looping_video(path, loops=2):
    """The shared GIF played forward and back ``loops`` times, each frame twice, as an MP4
    at 10 fps (the hand moves at half its speed: a frame with a hand stays a while)."""
    cv2 = pytest.importorskip("cv2")
    frames = gif_frames(cv2)
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for _ in range(loops):
        for f in frames + frames[::-1]:
            out.write(f)
            out.write(f)
    out.release()
    return path


READ_RECORD = """JSON.stringify({
  messages: +document.body.dataset.messages,
  mode: document.body.dataset.mode,
  history: document.body.dataset.history,
  text: document.body.innerText,
  points: +document.getElementById('landmarks').dataset.points,
  tag: document.getElementById('landmarks').dataset.tag,
  angles: document.getElementById('hand-camera').dataset.angles,
  circles: document.querySelectorAll('#landmarks circle').length,
  bones: document.querySelectorAll('#landmarks line').length,
  frameShown: !document.getElementById('frame').hidden,
  frameWidth: document.getElementById('frame').naturalWidth,
  bars: [...document.querySelectorAll('#coverage .cov-row')].map(r => +r.dataset.share),
  barJoints: [...document.querySelectorAll('#coverage .cov-row')].map(r => r.dataset.joint),
  total: document.getElementById('coverage-total').textContent,
  hint: document.getElementById('coverage-hint').textContent,
  emg: +document.getElementById('emg-samples').dataset.value,
  found: document.getElementById('hand-found').textContent,
  time: document.getElementById('rec-time').textContent,
  traces: document.querySelectorAll('#traces polyline').length,
  traceLabel: (() => { const t = [...document.querySelectorAll('#traces text')]
    .find(n => n.textContent === '180°'); const b = t.getBBox(); return b.y; })(),
})"""

MODEL_WORDS = ("prediction", "the hand follows the model", "latency", "overruns", "inference")


def record_in_browser(tmp, seconds=22.0, screenshot=None, width=1280, height=1320):
    """A real ``trr-export record --view`` session on the looped GIF and Chromium on its
    page: the first read with landmarks, a later read, and a screenshot."""
    video = looping_video(tmp / "hand.mp4")
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    rec = subprocess.Popen([sys.executable, "-m", "export.cli", "record", "--out",
                            str(tmp / "session"), "--minutes", f"{seconds / 60}", "--source",
                            "synthetic", "--camera", str(video), "--view",
                            f"127.0.0.1:{port}"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, env=env, cwd=Path(__file__).parents[2])
    out = []
    reader = threading.Thread(target=lambda: out.extend(rec.stdout), daemon=True)
    reader.start()
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_for(lambda: get_json(url + "state.json")["frames_with_hand"] > 10, 60,
                 "the session's first frames with a hand")
        with chromium(url, tmp, width, height) as dt:
            def read(check):
                text = dt.evaluate(READ_RECORD)
                got = json.loads(text) if text else None
                return got if got and got["messages"] >= 2 and check(got) else None

            dt.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                    deviceScaleFactor=1, mobile=False)

            def drawn(g):  # a frame with its landmarks, and the hand drawn from its angles
                return g["points"] == 21 and g["angles"] != ""

            for _ in range(10):  # a screenshot taken while landmarks stayed drawn
                first = wait_for(lambda: read(drawn), 20, "a camera frame with its landmarks")
                shot = base64.b64decode(dt.call("Page.captureScreenshot",
                                                format="png")["data"])
                after = read(lambda g: True)
                if after and drawn(after):
                    break
            time.sleep(2.0)
            second = read(lambda g: True)
        if screenshot is not None:
            Path(screenshot).write_bytes(shot)
        rec.wait(timeout=seconds + 60)
        reader.join(timeout=5)
        return first, second, shot, b"".join(out).decode(errors="replace"), rec.returncode
    finally:
        if rec.poll() is None:
            rec.terminate()
            rec.wait(timeout=20)


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason="needs headless Chromium at /usr/bin/chromium "
                    "(Debian: apt-get install chromium)")
def test_recording_page_in_chromium(tmp_path):
    pytest.importorskip("mediapipe")
    first, second, shot, log, rc = record_in_browser(tmp_path, screenshot=tmp_path / "rec.png")
    assert rc == 0, log
    assert first["mode"] == "record"
    text = first["text"].lower()
    assert not [w for w in MODEL_WORDS if w in text], first["text"]
    # the camera's image with the 21 landmarks and their 21 bones over it
    assert first["frameShown"] and first["frameWidth"] in (158, 159)  # MP4: even widths
    assert first["points"] == first["circles"] == 21 and first["bones"] == 21
    # 15 coverage bars with values, lowest first, the lowest named
    assert sorted(first["barJoints"]) == sorted(JOINT_NAMES)
    assert first["bars"] == sorted(first["bars"]) and max(first["bars"]) > 0
    assert first["hint"].startswith("move more: " + first["barJoints"][0])
    assert first["total"].endswith("% of the joints' ranges seen")
    # the traces start from the server's history, and their 180° label is inside the plot
    assert int(first["history"]) > 10 and first["traces"] >= 1
    assert first["traceLabel"] >= 0
    assert " of 22 s, " in first["time"] and " frames (" in first["found"]
    # the counters move
    assert second["messages"] > first["messages"] and second["emg"] > first["emg"] > 0
    assert "coverage " in log and "move more: " in log
    w, h = png_size(shot)
    assert (w, h) == (1280, 1320) and len(shot) > 20_000


# ----------------------------------------------------------------------------- landmarks


def test_the_tracker_gives_image_landmarks_beside_the_world_ones():
    cv2 = pytest.importorskip("cv2")
    pytest.importorskip("mediapipe")
    from export.labels.hands import HandTracker

    frames = [cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in gif_frames(cv2)]
    found = 0
    with HandTracker(static_image_mode=True) as tracker:
        for rgb in frames[::4]:
            world, image = tracker.landmarks(rgb)
            if world is None:
                assert image is None
                continue
            found += 1
            assert world.shape == (21, 3) and image.shape == (21, 2)
            assert np.allclose(tracker.world_landmarks(rgb), world)  # the same hand
            assert ((image > -0.2) & (image < 1.2)).all()  # normalised to the image
            assert np.ptp(image[:, 1]) > 0.05  # a hand's extent, not a point
    assert found >= 3


def test_a_tracker_without_image_landmarks_still_labels():
    from export.labels.labelling import _track

    world = np.zeros((21, 3))

    class WorldOnly:
        def world_landmarks(self, rgb):
            return world

    class Both(WorldOnly):
        def landmarks(self, rgb):
            return world, np.full((21, 2), 0.5)

    assert _track(WorldOnly(), None) == (world, None)
    got = _track(Both(), None)
    assert got[0] is world and got[1].shape == (21, 2)
