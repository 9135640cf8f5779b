"""Camera labels: landmarks -> 15 interior angles (known geometry), the camera's stamps and
timeout (a stand-in capture), the real hand model on real frames, and ``label-video``.

The real-model tests read the shared test images (``<repository>/../shared/testdata/mediapipe``,
their NOTICE.md gives the detection counts) and skip only when mediapipe is not installed.
"""

import importlib.util
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from testkit import CROPS, GIF, ROOT, needs_model, user_error

from edge.errors import UserError
from edge.synthetic import JOINT_NAMES
from export.cli import main as export_main
from export.labels.camera import Camera, CameraError
from export.labels.hands import JOINT_TRIPLETS, N_LANDMARKS, interior_angle, landmarks_to_angles

# --------------------------------------------------------------------------- known geometry


def _rotate(v, axis, degrees):
    """Rodrigues: ``v`` rotated about the unit ``axis``."""
    th = np.radians(degrees)
    return (v * np.cos(th) + np.cross(axis, v) * np.sin(th)
            + axis * np.dot(axis, v) * (1 - np.cos(th)))


def _chain(prev, base, angles, lengths):
    """Points after ``base`` such that the interior angle at base, then at each new point,
    is ``angles[i]`` (a bend of 180 - angle in the plane of the chain and the palm normal)."""
    d = (base - prev) / np.linalg.norm(base - prev)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    pts, p = [], base
    for a, length in zip(angles, lengths, strict=True):
        d = _rotate(d, axis, 180.0 - a)
        p = p + length * d
        pts.append(p)
    return pts


def make_hand(angles):
    """21 landmarks (metres) of a hand whose 15 interior angles are ``angles`` (JOINT_NAMES)."""
    angles = dict(zip(JOINT_NAMES, angles, strict=True))
    lm = np.zeros((N_LANDMARKS, 3))
    lm[1] = (0.025, 0.02, 0.0)  # thumb CMC
    for m, x in ((5, 0.03), (9, 0.01), (13, -0.01), (17, -0.03)):
        lm[m] = (x, 0.09 - abs(x) * 0.3, 0.0)
    palm = lm[[0, 1, 5, 9, 13, 17]].mean(axis=0)
    lm[2:5] = _chain(lm[0], lm[1], [angles[f"Thumb_{j}"] for j in ("CMC", "MCP", "IP")],
                     (0.04, 0.03, 0.025))
    for finger, m in (("Index", 5), ("Middle", 9), ("Ring", 13), ("Pinky", 17)):
        lm[m + 1:m + 4] = _chain(palm, lm[m], [angles[f"{finger}_{j}"]
                                               for j in ("MCP", "PIP", "DIP")],
                                 (0.045, 0.025, 0.02))
    return lm


def test_a_straight_hand_is_180_everywhere():
    got = landmarks_to_angles(make_hand(np.full(15, 180.0)))
    np.testing.assert_allclose(got, 180.0, atol=1e-6)


@pytest.mark.parametrize("joint", JOINT_NAMES)
def test_a_right_angle_bend_is_90_at_that_joint_only(joint):
    want = np.full(15, 180.0)
    want[JOINT_NAMES.index(joint)] = 90.0
    np.testing.assert_allclose(landmarks_to_angles(make_hand(want)), want, atol=1e-6)


def test_a_folded_finger_is_small():
    want = np.full(15, 180.0)
    for j in ("Index_MCP", "Index_PIP", "Index_DIP"):
        want[JOINT_NAMES.index(j)] = 15.0
    got = landmarks_to_angles(make_hand(want))
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[JOINT_NAMES.index("Index_PIP")] < 20


def test_the_triplets_are_the_specified_ones_in_the_bundle_order():
    spec = dict(zip(JOINT_NAMES, JOINT_TRIPLETS, strict=True))
    assert spec["Thumb_CMC"] == (0, 1, 2) and spec["Thumb_IP"] == (2, 3, 4)
    assert spec["Index_MCP"][1:] == (5, 6) and spec["Index_DIP"] == (6, 7, 8)
    assert spec["Pinky_PIP"] == (17, 18, 19) and spec["Ring_MCP"][1:] == (13, 14)
    # the palm centre is the mean of 0, 1, 5, 9, 13, 17: moving landmark 9 moves every
    # finger's MCP angle, moving a fingertip (8) none of them
    base = make_hand(np.full(15, 150.0))
    moved = base.copy()
    moved[9] += (0.0, 0.0, 0.01)
    diff = landmarks_to_angles(moved) - landmarks_to_angles(base)
    mcps = [JOINT_NAMES.index(f"{f}_MCP") for f in ("Index", "Ring", "Pinky")]
    assert np.all(np.abs(diff[mcps]) > 1e-3)
    assert abs(diff[JOINT_NAMES.index("Thumb_CMC")]) < 1e-9


def test_random_poses_are_recovered_and_stay_in_range():
    rng = np.random.default_rng(4)
    want = rng.uniform(5.0, 180.0, size=(20, 15))
    hands = np.stack([make_hand(w) for w in want])
    got = landmarks_to_angles(hands)
    assert got.shape == (20, 15)
    np.testing.assert_allclose(got, want, atol=1e-6)
    junk = landmarks_to_angles(rng.standard_normal((50, 21, 3)))
    assert np.all((junk >= 0) & (junk <= 180))


def test_rotation_scaling_translation_leave_the_angles_unchanged():
    rng = np.random.default_rng(7)
    hand = make_hand(rng.uniform(30.0, 180.0, size=15))
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    moved = 3.7 * hand @ q.T + rng.uniform(-5, 5, size=3)
    assert not np.allclose(moved, hand)
    np.testing.assert_allclose(landmarks_to_angles(moved), landmarks_to_angles(hand),
                               atol=1e-7)


def test_nan_landmarks_give_nan_angles_exactly_where_used():
    good = make_hand(np.full(15, 160.0))
    tip = good.copy()
    tip[8] = np.nan  # index fingertip: only Index_DIP uses it
    wrist = good.copy()
    wrist[0] = np.nan  # in the palm centre: every finger MCP, and the thumb CMC
    got = landmarks_to_angles(np.stack([good, np.full((21, 3), np.nan), tip, wrist]))
    assert np.isfinite(got[0]).all()
    assert np.isnan(got[1]).all()
    assert np.isnan(got[2]).tolist() == [j == "Index_DIP" for j in JOINT_NAMES]
    assert np.isnan(got[3]).tolist() == [j.endswith("_MCP") and j != "Thumb_MCP"
                                         or j == "Thumb_CMC" for j in JOINT_NAMES]


def test_collinear_points_are_180_not_nan():
    # rounding pushes some normalised dot products of collinear vectors just below -1;
    # the clip before arccos keeps those straight fingers at 180 instead of NaN
    rng = np.random.default_rng(0)
    d = rng.standard_normal((2000, 3))
    b = rng.standard_normal((2000, 3))
    a = b - rng.uniform(0.01, 3, (2000, 1)) * d
    c = b + rng.uniform(0.01, 3, (2000, 1)) * d
    u, v = a - b, c - b
    raw = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    assert (raw < -1).any(), "the sample must contain a cosine past -1"
    got = interior_angle(a, b, c)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, 180.0, atol=1e-5)


def test_wrong_landmark_shape_is_refused():
    with pytest.raises(ValueError, match=r"\(n, 21, 3\)"):
        landmarks_to_angles(np.zeros((4, 20, 3)))


def test_the_arithmetic_imports_without_mediapipe_or_cv2():
    code = (
        "import sys\n"
        "sys.modules['mediapipe'] = None\n"
        "sys.modules['cv2'] = None\n"
        "import numpy as np\n"
        "import export.labels, export.labels.camera, export.labels.video\n"
        "from export.labels import landmarks_to_angles\n"
        "print(landmarks_to_angles(np.zeros((2, 21, 3))).shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(2, 15)"


# --------------------------------------------------------------------------- camera


class FakeDevice:
    """A VideoCapture stand-in: ``n_frames`` frames ``period`` s apart, then ``after``:
    'block' (a stalled camera) or 'fail' (grab returns False)."""

    def __init__(self, n_frames, period=0.005, after="block"):
        self.n, self.period, self.after = n_frames, period, after
        self.grabbed = 0
        self.released = threading.Event()
        self.unblock = threading.Event()

    def __call__(self, source):
        self.source = source
        return self

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return True

    def grab(self):
        if self.grabbed >= self.n:
            if self.after == "fail":
                return False
            self.unblock.wait()
            return False
        time.sleep(self.period)
        self.grabbed += 1
        return True

    def retrieve(self):
        return True, np.full((4, 4, 3), self.grabbed, np.uint8)

    def release(self):
        self.released.set()


def test_device_frames_are_stamped_with_the_monotonic_clock():
    fake = FakeDevice(n_frames=1000)
    with Camera(0, timeout=1.0, capture=fake) as cam:
        stamps = []
        for _ in range(5):
            before = time.monotonic()
            f = cam.read()
            # the stamp was taken at grab time: not after the read returned, and recent
            assert before - 1.0 < f.t <= time.monotonic()
            stamps.append((f.t, f.index))
        assert fake.source == 0
    assert fake.released.wait(1.0)
    ts, ix = zip(*stamps, strict=True)
    assert all(np.diff(ts) > 0) and all(np.diff(ix) > 0)


def test_a_stalled_camera_is_reported_not_hung_on(caplog):
    fake = FakeDevice(n_frames=2, period=0.001)
    cam = Camera("0", timeout=0.2, first_timeout=1.0, capture=fake).open()
    try:
        assert cam.read() is not None
        start = time.monotonic()
        with pytest.raises(CameraError, match="delivered no frame for 0.2 s") as info:
            while True:
                cam.read()
        assert time.monotonic() - start < 1.5
        assert isinstance(info.value, UserError)
        start = time.monotonic()
        cam.close()  # the grab thread is still blocked: close must not wait for it
        assert time.monotonic() - start < 1.0
        assert "still blocked" in caplog.text
    finally:
        fake.unblock.set()
    assert fake.released.wait(1.0)  # the thread releases the device once the grab returns


def test_a_camera_reopens_cleanly_after_a_stall():
    stalled, working = FakeDevice(n_frames=1, period=0.001), FakeDevice(1000, period=0.03)
    fakes = iter([stalled, working])
    cam = Camera(0, timeout=0.2, first_timeout=0.5, capture=lambda source: next(fakes)(source))
    try:
        with cam:
            assert cam.read().index == 0
            with pytest.raises(CameraError):
                cam.read()
        with cam:  # the old thread is still blocked; the new session starts afresh
            assert cam.read().index == 0
            # the old grab now fails: that is the old session's news, not this one's
            stalled.unblock.set()
            assert stalled.released.wait(1.0)
            frames = [cam.read() for _ in range(2)]
        assert [f.index for f in frames] == sorted({f.index for f in frames})
        assert frames[0].index >= 1
    finally:
        stalled.unblock.set()


def test_a_camera_that_stops_is_reported():
    with Camera(0, timeout=1.0, capture=FakeDevice(n_frames=0, after="fail")) as cam:
        with pytest.raises(CameraError, match="stopped delivering frames"):
            cam.read()


class FakeFile:
    """A VideoCapture stand-in for a file: frames with the given CAP_PROP_POS_MSEC values."""

    def __init__(self, msec, fps):
        self.msec, self.fps, self.i = list(msec), fps, 0

    def __call__(self, source):
        return self

    def isOpened(self):  # noqa: N802
        return True

    def read(self):
        if self.i >= len(self.msec):
            return False, None
        self.i += 1
        return True, np.zeros((2, 2, 3), np.uint8)

    def get(self, prop):
        return {0: self.msec[self.i - 1] if self.i else 0.0, 5: self.fps, 7: len(self.msec)}[prop]

    def release(self):
        pass


@pytest.mark.parametrize("msec, fps, want", [
    ([0.0, 33.0, 70.0, 100.0], 30.0, [0.0, 0.033, 0.070, 0.100]),  # the file's own times
    ([-1.0] * 4, 25.0, [0.0, 0.04, 0.08, 0.12]),  # no position: index / fps
    ([0.0, 40.0, 40.0, 0.0], 25.0, [0.0, 0.04, 0.08, 0.12]),  # not increasing: index / fps
])
def test_file_stamps_are_the_files_frame_times(tmp_path, msec, fps, want):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"x")
    with Camera(video, capture=FakeFile(msec, fps)) as cam:
        frames = list(cam)
        assert cam.frame_count() == len(msec)
    np.testing.assert_allclose([f.t for f in frames], want)
    assert [f.index for f in frames] == list(range(len(msec)))


def test_a_file_without_any_time_is_a_user_error(tmp_path):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"x")
    with Camera(video, capture=FakeFile([-1.0], 0.0)) as cam:
        with pytest.raises(CameraError, match="no frame times"):
            cam.read()


def test_a_missing_video_is_a_user_error(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        Camera(tmp_path / "nope.mp4").open()
    with pytest.raises(CameraError, match="is a directory"):
        Camera(tmp_path).open()


# --------------------------------------------------------------------------- the real model


@pytest.fixture(scope="module")
def gif_labels():
    from export.labels.video import label_video

    lines = []
    return label_video(GIF, progress=lines.append, progress_every=20), lines


@needs_model
def test_the_opencv_property_ids_are_opencvs():
    import cv2

    from export.labels.camera import _PROPS

    assert _PROPS == {name: getattr(cv2, name) for name in _PROPS}


@needs_model
def test_the_hand_model_labels_the_real_video(gif_labels):
    labels, lines = gif_labels
    n = len(labels.t)
    assert n == 80
    # NOTICE.md: 30 of 80 frames at min_detection_confidence 0.5
    assert 28 <= labels.detected.sum() <= 32
    np.testing.assert_allclose(labels.t, np.arange(80) / 10.0)  # 10 fps, the file's times
    assert labels.angles.shape == (80, 15) and labels.detected.dtype == bool
    hit = labels.angles[labels.detected]
    assert np.isfinite(hit).all() and (hit >= 0).all() and (hit <= 180).all()
    assert np.isnan(labels.angles[~labels.detected]).all()
    assert len(lines) == 4 and lines[0].startswith("20 of 80 frames")


@needs_model
def test_the_hand_model_on_the_real_crops():
    import cv2

    from export.labels.hands import HandTracker

    img = cv2.imread(str(CROPS))
    assert img is not None, CROPS
    h, w = img.shape[:2]
    found = []
    with HandTracker(static_image_mode=True) as tracker:
        for r in range(2):
            for c in range(4):
                tile = img[r * h // 2:(r + 1) * h // 2, c * w // 4:(c + 1) * w // 4]
                pts = tracker.world_landmarks(cv2.cvtColor(tile, cv2.COLOR_BGR2RGB))
                if pts is not None:
                    found.append(pts)
    assert 1 <= len(found) <= 2  # NOTICE.md: 1 of 8 tiles
    pts = found[0]
    assert pts.shape == (21, 3)
    # world landmarks: metres, centred on the hand
    assert np.ptp(pts, axis=0).max() < 0.3 and np.abs(pts.mean(axis=0)).max() < 0.1
    angles = landmarks_to_angles(pts)
    assert np.isfinite(angles).all() and (angles >= 0).all() and (angles <= 180).all()


# --------------------------------------------------------------------------- label-video


def fails(capsys, args, *words):
    """Run ``trr-export ARGS``; assert a non-zero exit and one error line with ``words``."""
    return user_error(export_main, capsys, args, *words)


@needs_model
def test_label_video_writes_the_npz(tmp_path, capsys):
    out = tmp_path / "sub" / "angles.npz"
    assert export_main(["label-video", "--input", str(GIF), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "80 frames" in printed and "hand in" in printed
    with np.load(out) as z:
        assert sorted(z.files) == ["angles", "detected", "refused", "side", "t"]
        # --arm right by default: the GIF's hand is a right one, a few frames say otherwise
        side = json.loads(str(z["side"]))
        assert side["arm"] == "right" and side["mirror"] is False
        assert side["refused"] == z["refused"].sum() < z["detected"].sum()
        assert z["t"].shape == (80,) and z["angles"].shape == (80, 15)
        assert z["detected"].shape == (80,) and z["detected"].dtype == bool
        assert np.isnan(z["angles"][~z["detected"]]).all()
        assert f"({z['detected'].mean():.0%})" in printed
    fails(capsys, ["label-video", "--input", str(GIF), "--out", str(out)], "exists", "--force")
    assert export_main(["label-video", "--input", str(GIF), "--out", str(out), "--force"]) == 0


def test_label_video_missing_video(tmp_path, capsys):
    fails(capsys, ["label-video", "--input", str(tmp_path / "none.mp4"), "--out",
                   str(tmp_path / "a.npz")],
          "none.mp4", "does not exist", "check the path")


def test_label_video_refuses_an_existing_out_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "a.npz"
    out.write_bytes(b"keep")
    monkeypatch.setitem(sys.modules, "cv2", None)  # the check must come before any import
    fails(capsys, ["label-video", "--input", str(GIF), "--out", str(out)], "exists", "--force")
    assert out.read_bytes() == b"keep"
    fails(capsys, ["label-video", "--input", str(GIF), "--out", str(tmp_path / "a.txt")],
          "a.txt.npz")


@pytest.mark.parametrize("missing", ["cv2", "mediapipe"])
def test_label_video_without_the_record_extra(tmp_path, capsys, monkeypatch, missing):
    # without the extra at all, cv2 (needed first) is the one named
    has_cv2 = importlib.util.find_spec("cv2") is not None
    named = "mediapipe" if missing == "mediapipe" and has_cv2 else "OpenCV (cv2)"
    monkeypatch.setitem(sys.modules, missing, None)
    fails(capsys, ["label-video", "--input", str(GIF), "--out", str(tmp_path / "a.npz")],
          f"needs {named}", "not installed", "pip install 'trr-edge[record]'")
    assert not (tmp_path / "a.npz").exists()


def test_a_broken_cv2_says_what_to_install(tmp_path, capsys, monkeypatch):
    fake = tmp_path / "site" / "cv2"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        "raise ImportError('libGL.so.1: cannot open shared object file')\n")
    monkeypatch.delitem(sys.modules, "cv2", raising=False)
    monkeypatch.syspath_prepend(str(fake.parent))
    fails(capsys, ["label-video", "--input", str(GIF), "--out", str(tmp_path / "a.npz")],
          "installed but cannot be imported", "libGL.so.1", "apt-get install libgl1",
          "opencv-python-headless")


@needs_model
def test_label_video_unreadable_video(tmp_path, capsys):
    bad = tmp_path / "bad.mp4"
    bad.write_text("not a video\n")
    fails(capsys, ["label-video", "--input", str(bad), "--out", str(tmp_path / "a.npz")],
          "bad.mp4", "cannot read", "as a video", "complete video file")
    assert not (tmp_path / "a.npz").exists()
