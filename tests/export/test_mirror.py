"""The armband's side and mirror mode (``--arm``, ``--mirror``, ``--camera-mirrored``).

The angle arithmetic is exactly side-free (a mirrored hand has the same angles); the side
rule (which real hand a handedness label is, which one is wanted); and on the shared real
images, with the real MediaPipe: a detected hand is accepted for the matching arm, its
horizontally flipped copy is refused without ``--mirror`` (the message names ``--mirror``)
and accepted with it, with about the same angles; ``label-video`` on a clip of the wrong
hand exits 1 with that message, and ``record --mirror`` writes the side into session.json.
"""

import json

import numpy as np
import pytest
from testkit import GIF, needs_model, user_error

from edge.errors import UserError
from export.cli import build_parser
from export.cli import main as export_main
from export.labels.hands import HandSide, landmarks_to_angles

FRAME = 70  # a GIF frame the model finds in static mode, handedness "Left" at 0.98


# --------------------------------------------------------------------------- no model


def test_the_angles_of_a_mirrored_hand_are_the_same():
    rng = np.random.default_rng(0)
    hands = rng.normal(0, 0.05, (50, 21, 3))
    for axis in range(3):  # a flip of any one axis is a mirror image
        flipped = hands.copy()
        flipped[..., axis] *= -1
        np.testing.assert_allclose(landmarks_to_angles(flipped), landmarks_to_angles(hands),
                                   atol=1e-9)
    # and a horizontal flip of an image: x -> 1 - x for the normalised image landmarks
    flipped = hands.copy()
    flipped[..., 0] = 1.0 - flipped[..., 0]
    np.testing.assert_allclose(landmarks_to_angles(flipped), landmarks_to_angles(hands),
                               atol=1e-9)


@pytest.mark.parametrize(("arm", "mirror", "camera_mirrored", "label", "accepted"), [
    # an ordinary (unmirrored) camera: the real hand is the opposite of the label
    ("right", False, False, "Left", True),
    ("right", False, False, "Right", False),
    ("left", False, False, "Right", True),
    ("left", False, False, "Left", False),
    # --mirror: the camera watches the other hand
    ("right", True, False, "Right", True),
    ("right", True, False, "Left", False),
    ("left", True, False, "Left", True),
    # mirrored frames: the label is the real hand
    ("right", False, True, "Right", True),
    ("right", False, True, "Left", False),
    ("right", True, True, "Left", True),
    ("right", False, False, "", False),  # no label: not a hand of the wanted side
])
def test_which_hand_is_wanted(arm, mirror, camera_mirrored, label, accepted):
    assert HandSide(arm, mirror, camera_mirrored).accepts(label) is accepted


def test_the_refusal_names_the_fix():
    msg = HandSide("right").refusal("left")
    assert "sees a left hand" in msg and "right arm" in msg
    assert "--arm left" in msg and "--mirror" in msg
    msg = HandSide("right", mirror=True).refusal("right")
    assert "--mirror" in msg and "left hand" in msg
    with pytest.raises(UserError, match="right or left"):
        HandSide("up")


def test_the_flags_exist_for_every_labelling_command(tmp_path):
    p = build_parser()
    for cmd in (["label-video", "--input", "v.mp4", "--out", "a.npz"],
                ["label-video", "--camera", "0", "--lsl"],
                ["record", "--out", "s"], ["session", "--out", "s"]):
        args = p.parse_args(cmd + ["--arm", "left", "--mirror", "--camera-mirrored"])
        assert (args.arm, args.mirror, args.camera_mirrored) == ("left", True, True)
        args = p.parse_args(cmd)
        assert (args.arm, args.mirror, args.camera_mirrored) == ("right", False, False)


# --------------------------------------------------------------------------- the real model


def _gif_frames(n=None):
    import cv2

    cap = cv2.VideoCapture(str(GIF))
    frames = []
    while n is None or len(frames) < n:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(img[:, :158]))  # even width for the video codec
    cap.release()
    return frames


def _run(img, side):
    import cv2

    from export.labels.hands import HandTracker

    said = []
    with HandTracker(static_image_mode=True, side=side, warn=said.append) as tracker:
        world, _ = tracker.landmarks(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        counts = dict(tracker.counts)
    return world, counts, said


@needs_model
def test_a_flipped_hand_is_refused_without_mirror_and_the_same_hand_with_it():
    import cv2

    img = _gif_frames(FRAME + 1)[FRAME]
    flipped = cv2.flip(img, 1)

    # as it is: the model says "Left", an unmirrored camera: a right hand, the armband's
    world, counts, said = _run(img, HandSide("right"))
    assert world is not None and counts == {"accepted": 1, "refused": 0, "none": 0}
    assert not said
    # the same frame is not the hand to watch with --mirror, nor for a left armband
    for side in (HandSide("right", mirror=True), HandSide("left")):
        world_no, counts, said = _run(img, side)
        assert world_no is None and counts["refused"] == 1 and len(said) == 1

    # flipped: a left hand: refused for the right arm, the message names --mirror
    world_no, counts, said = _run(flipped, HandSide("right"))
    assert world_no is None and counts == {"accepted": 0, "refused": 1, "none": 0}
    assert len(said) == 1 and "sees a left hand" in said[0] and "--mirror" in said[0]
    # with --mirror it is the hand the camera must watch, and its angles stand for the right's
    mirrored, counts, said = _run(flipped, HandSide("right", mirror=True))
    assert mirrored is not None and counts["accepted"] == 1 and not said
    a, b = landmarks_to_angles(world), landmarks_to_angles(mirrored)
    diff = np.abs(a - b)
    # measured (mediapipe 0.10.14, this frame): mean 6.7, max 20.3 degrees. The world
    # landmarks (the labels' source) are not flip-symmetric: see docs/labels.md
    assert diff.mean() < 10.0 and diff.max() < 25.0, diff.round(1)
    # a permuted joint order or another hand would be far off
    assert np.abs(a - b[::-1]).mean() > diff.mean()


@needs_model
def test_the_image_landmarks_of_the_flipped_hand_are_its_mirror_image():
    """The model's image landmarks of the flipped copy are the mirror image of the original's
    (the same hand shape), so the world landmarks' asymmetry is that head's, not the
    frame's: angles from the image landmarks (x, y in pixels, z on the x scale) agree."""
    import cv2

    from export.labels.hands import _import_mediapipe

    mp = _import_mediapipe()  # with its known deprecation warning silenced
    img = _gif_frames(FRAME + 1)[FRAME]
    h, w = img.shape[:2]
    angles = []
    with mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=1,
                                  model_complexity=1) as hands:
        for im in (img, cv2.flip(img, 1)):
            r = hands.process(cv2.cvtColor(im, cv2.COLOR_BGR2RGB))
            pts = np.array([(p.x * w, p.y * h, p.z * w)
                            for p in r.multi_hand_landmarks[0].landmark])
            angles.append(landmarks_to_angles(pts))
    diff = np.abs(angles[0] - angles[1])
    # measured: mean 2.1, max 5.3 degrees
    assert diff.mean() < 3.0 and diff.max() < 8.0, diff.round(1)


@pytest.fixture(scope="module")
def wrong_hand_clip(tmp_path_factory):
    """The GIF's last 20 frames flipped (a left hand), 10 fps, lossless: the model finds a
    hand in 7 of them (video mode), every one "Right" (a real left hand).  (In its first 20
    frames, where the hand is small, the flipped copy's label is "Left" in 8 of 15: the
    handedness of so small a hand is a guess.)"""
    import cv2

    path = tmp_path_factory.mktemp("clip") / "left.avi"
    frames = [cv2.flip(f, 1) for f in _gif_frames()[60:]]
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (w, h))
    for f in frames:
        out.write(f)
    out.release()
    return path


@needs_model
def test_label_video_of_the_wrong_hand_exits_with_the_fix(wrong_hand_clip, tmp_path, capsys):
    out = tmp_path / "a.npz"
    line = user_error(export_main, capsys, ["label-video", "--input", str(wrong_hand_clip),
                                            "--out", str(out)],
                      "refused", "sees a left hand", "--arm left", "--mirror")
    assert "frames with a hand were refused" in line
    assert not out.exists()
    # with --mirror the clip is the other hand's: labelled, the side in the file
    assert export_main(["label-video", "--input", str(wrong_hand_clip), "--out", str(out),
                        "--mirror"]) == 0
    printed = capsys.readouterr().out
    with np.load(out) as z:
        side = json.loads(str(z["side"]))
        assert side["arm"] == "right" and side["mirror"] is True
        assert side["camera_hand"] == "left"
        assert side["accepted"] == int(z["detected"].sum()) >= 4
        assert side["refused"] == int(z["refused"].sum())
        assert side["accepted"] + side["refused"] + side["none"] == len(z["t"]) == 20
        assert not (z["detected"] & z["refused"]).any()
        assert np.isnan(z["angles"][z["refused"]]).all()
    assert "20 frames" in printed


@needs_model
def test_record_mirror_goes_to_the_labeller_and_session_json(wrong_hand_clip, tmp_path):
    out = tmp_path / "s"
    code = export_main(["record", "--out", str(out), "--minutes", "0.1", "--source",
                        "synthetic", "--camera", str(wrong_hand_clip), "--mirror"])
    assert code == 0
    doc = json.loads((out / "session.json").read_text())
    side = doc["side"]
    assert side["arm"] == "right" and side["mirror"] is True and side["camera_hand"] == "left"
    assert side["camera_mirrored"] is False
    lm = np.load(out / "landmarks.npz")
    # the pre-flight's first frame is counted too
    assert side["accepted"] >= int(lm["detected"].sum()) >= 4
    assert side["refused_sides"]["left"] == 0
