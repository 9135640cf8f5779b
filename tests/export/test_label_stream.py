"""``trr-export label-video --camera FILE --lsl NAME``: camera labels streamed live over LSL.

A short lossless video made from the shared real-hand GIF is streamed by the command in a
subprocess (real MediaPipe, real liblsl); an inlet in the test receives its rows: 15 joint
channels, whole rows of angles where a hand was found and of NaN where not, stamps on this
machine's LSL clock, one frame period apart.  The same run, under ``-X importtime``, shows that
this path imports neither torch nor pyriemann, and mne and matplotlib only beneath mne-lsl and
mediapipe (their own dependencies).  SIGTERM stops it with exit 0 and a summary.
"""

import os
import re
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from testkit import GIF, needs_model, user_error

from edge.synthetic import JOINT_NAMES
from export.cli import main as export_main

lsl = pytest.importorskip("mne_lsl.lsl")
FPS = 30.0


@pytest.fixture(scope="module")
def hand_video(tmp_path_factory):
    """The GIF's 80 frames as a lossless 30 fps video (FFV1; width cut to 158, even)."""
    cv2 = pytest.importorskip("cv2")
    path = tmp_path_factory.mktemp("video") / "hand.avi"
    cap = cv2.VideoCapture(str(GIF))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(img[:, :158]))
    cap.release()
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), FPS, (w, h))
    assert out.isOpened()
    for img in frames:
        out.write(img)
    out.release()
    return path


def _inlet(name, proc):
    found = []
    deadline = time.monotonic() + 60  # the streamer loads the hand model first
    while not found and time.monotonic() < deadline and proc.poll() is None:
        found = lsl.resolve_streams(timeout=1.0, name=name)
    assert found, f"stream {name} did not appear (the streamer's exit: {proc.poll()})"
    inlet = lsl.StreamInlet(found[0])
    inlet.open_stream(timeout=5.0)
    return inlet, inlet.get_sinfo(timeout=5.0)


def _ancestors(lines, i):
    """Names of the modules that imported ``lines[i]``'s (``-X importtime`` is post-order:
    a module's importer is the next line with less indentation)."""
    out, depth = [], lines[i][0]
    for d, name in lines[i + 1:]:
        if d < depth:
            out.append(name)
            depth = d
    return out


def _imports(stderr):
    lines = []
    for line in stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+\d+ \|( *)(\S+)", line)
        if m:
            lines.append((len(m.group(1)), m.group(2)))
    return lines


@needs_model
def test_the_stream_carries_the_angles_on_the_lsl_clock(hand_video, tmp_path):
    name = f"trr-labels-test-{uuid.uuid4().hex[:8]}"
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    # files, not pipes: -X importtime writes more than a pipe holds, and nobody reads it yet
    out_path, err_path = tmp_path / "stdout", tmp_path / "stderr"
    with open(out_path, "w") as out_f, open(err_path, "w") as err_f:
        proc = subprocess.Popen(
            [sys.executable, "-X", "importtime", "-m", "export.cli", "label-video", "--camera",
             str(hand_video), "--lsl", name, "--loop"], stdout=out_f, stderr=err_f, env=env)
    try:
        inlet, info = _inlet(name, proc)
        rows, stamps = [], []
        # a pass of the video (2.7 s) and 30 rows at least: a loaded machine labels slowly
        t_min, t_max = time.monotonic() + 3.0, time.monotonic() + 60.0
        while time.monotonic() < t_max and (time.monotonic() < t_min
                                            or sum(map(len, stamps)) < 30):
            d, t = inlet.pull_chunk(timeout=0.1)
            if len(t):
                rows.append(np.array(d))
                stamps.append(np.array(t))
        now = lsl.local_clock()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out, err = out_path.read_text(), err_path.read_text()
    assert proc.returncode == 0, err[-2000:]
    assert "stopped" in out and "frames in" in out and "hand in" in out

    assert info.name == name and info.stype == "Angles" and info.n_channels == 15
    assert info.get_channel_names() == list(JOINT_NAMES)
    assert info.sfreq == FPS
    x, ts = np.concatenate(rows), np.concatenate(stamps)
    assert x.shape[1] == 15 and len(x) >= 30
    finite, gap = np.isfinite(x).all(axis=1), np.isnan(x).all(axis=1)
    assert (finite | gap).all()  # a row is a hand or no hand, never half of one
    assert (x[finite] >= 0).all() and (x[finite] <= 180).all()
    # the GIF has a hand in 30 of its 80 frames (NOTICE.md): both kinds of row come
    assert finite.any() and gap.any(), finite.mean()
    # the frame's time on this machine's LSL clock: whole frame periods apart (a frame the
    # labelling was too slow for is skipped, as a camera drops it), and up to now
    periods = np.diff(ts) * FPS
    assert (periods > 0.5).all()
    np.testing.assert_allclose(periods, np.round(periods), atol=0.05)
    assert now - 1.0 < ts[-1] <= now + 0.1

    lines = _imports(err)
    names = [n for _, n in lines]
    assert "mediapipe" in names and "mne_lsl" in names
    for i, (_, mod) in enumerate(lines):
        top = mod.split(".")[0]
        assert top not in ("torch", "pyriemann"), f"{mod} imported by {_ancestors(lines, i)}"
        if top in ("mne", "matplotlib"):
            owner = "mne_lsl" if top == "mne" else "mediapipe"
            assert any(a.split(".")[0] == owner for a in _ancestors(lines, i)), (
                f"{mod} imported by {_ancestors(lines, i)}, not beneath {owner}")
    # and nothing of the training side
    assert not any(n.split(".")[0] == "export" and n.split(".")[1:2] in (["train"], ["model"])
                   for n in names)


def test_the_live_mode_refusals(tmp_path, capsys, monkeypatch, hand_video):
    fails = user_error
    fails(export_main, capsys, ["label-video", "--camera", "0"], "--lsl")
    fails(export_main, capsys, ["label-video", "--lsl", "x"], "--camera")
    fails(export_main, capsys, ["label-video", "--camera", str(hand_video), "--lsl", "x",
                                "--out", str(tmp_path / "a.npz")], "one or the other")
    fails(export_main, capsys, ["label-video", "--camera", "0", "--lsl", "x", "--loop"],
          "--loop", "video file")
    fails(export_main, capsys, ["label-video", "--input", str(hand_video)], "--out")
    fails(export_main, capsys, ["label-video"], "--input", "--camera")
    monkeypatch.setitem(sys.modules, "mne_lsl", None)
    fails(export_main, capsys, ["label-video", "--camera", str(hand_video), "--lsl"],
          "needs the lsl extra", "pip install 'trr-edge[lsl]'")


@needs_model
def test_a_file_without_loop_ends_the_stream_at_its_end(hand_video, capsys):
    name = f"trr-labels-test-{uuid.uuid4().hex[:8]}"
    assert export_main(["label-video", "--camera", str(hand_video), "--lsl", name,
                        "--arm", "left"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("streaming the angles of the left hand")
    assert lines[-1].endswith("; end of file")
    # every frame of the video is streamed or skipped (late), none lost; at --arm left the
    # GIF's right hand is refused, with the fix said once (at most every 10 s)
    m = re.match(r"(\d+) frames in .* hand in (\d+)%, (\d+) refused \(wrong side\)"
                 r"(?:, (\d+) skipped \(late\))?", lines[-1])
    assert m, lines[-1]
    frames, refused, skipped = int(m[1]), int(m[3]), int(m[4] or 0)
    assert frames + skipped == 80 and refused > 0
    assert sum("--arm right" in line for line in lines) == 1


@needs_model
def test_the_daemons_camera_labels_come_from_label_video_and_are_kept(hand_video, tiny_bundle,
                                                                      tmp_path):
    """``labels: camera:FILE`` end to end: the daemon runs the real ``trr-export label-video
    --camera FILE --lsl NAME`` as its child (restarted when the file ends), reads its stream,
    and keeps segments whose labels are the hand's angles (whole rows of numbers, rows of NaN
    where the hand was not found); the hand gets its targets meanwhile and the child ends
    with the daemon."""
    from handkit import HandTape, Running

    from edge.config import load_config
    from edge.learning import keep

    cfg = load_config(None, {"rate_hz": 10, "source": "synthetic",
                             "bundle": str(tiny_bundle / "bundle")})
    cfg.monitor.summary_every_s = 0
    cfg.adapt.seconds = 0
    cfg.labels.source = f"camera:{hand_video}"
    cfg.learn.keep_dir = str(tmp_path / "keep")
    cfg.learn.segment_s = 5.0
    hand = HandTape()
    found = []
    with Running(cfg, None, hand) as daemon:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not found:
            time.sleep(0.5)
            found = [s for s in keep.read_segments(tmp_path / "keep")
                     if np.isfinite(s.label_y).all(axis=1).any()]
        status = daemon.collector.status()
        child = daemon.collector.reader.child
    assert found, f"no kept segment with camera labels; labels: {status}"
    y = found[0].label_y
    assert (np.isfinite(y).all(axis=1) | np.isnan(y).all(axis=1)).all()  # a hand or none
    good = y[np.isfinite(y).all(axis=1)]
    assert ((good >= 0) & (good <= 180)).all()
    assert hand.count() > 0
    assert child is not None and child.poll() is not None  # ended with the daemon
