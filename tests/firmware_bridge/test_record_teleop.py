"""Teleoperation while recording: ``record(hand="serial:PTY")`` drives an emulated protocol-v1
hand with the camera's angles through the guard (limits 0-180 deg, the daemon's 360 deg/s),
holds through a short loss of the hand, goes safe on a longer one and ends in the safe pose.

The camera is a label stand-in (:class:`export.labels.labelling.PacedAngles`), so the test needs
no hand model; the hand is a real pseudo-terminal decoded frame by frame.
"""

import json

import numpy as np
from testkit import SlowTracker, SlowVideo

from edge.guard import Guard
from export.labels.labelling import PacedAngles
from export.labels.record import record
from firmware_bridge.protocol import MSG_HEARTBEAT, MSG_JOINT_TARGETS, MSG_SAFE_POSE

FPS = 30.0
PIP = 4  # Index_PIP in the bundle's joint order


def camera_angles():
    n = 66
    a = np.tile(np.linspace(120, 150, n)[:, None], (1, 15))
    a[15:30] = 40.0  # the hand closes at once: far faster than 360 deg/s
    a[15:30, PIP] = 200.0  # and one value beyond the joint's range
    a[30:46] = np.nan  # no hand for 0.53 s
    a[46:] = 90.0
    return np.arange(n) / FPS, a


def test_the_hand_follows_the_guarded_camera_angles(tmp_path, pty_hand_cls):
    hand = pty_hand_cls()
    t, angles = camera_angles()
    out = tmp_path / "s"
    result = record(out, minutes=2.6 / 60, source="synthetic", labels=PacedAngles(t, angles),
                    hand=f"serial:{hand.slave_path}", progress=lambda line: None,
                    install_signals=False)
    assert result.status == "complete"
    assert hand.wait_for(lambda ms: ms and ms[-1].msg_type == MSG_SAFE_POSE, timeout=3)
    msgs = hand.snapshot()

    # what the guard makes of the camera's angles, frame by frame (times of landmarks.npz)
    lm = np.load(out / "landmarks.npz")
    guard = Guard(np.zeros(15), np.full(15, 180.0), 360.0, np.full(15, 180.0), 0.25)
    want = []
    for ti, ai in zip(lm["t"], lm["angles"], strict=True):
        if np.isfinite(ai).all():
            want.append(guard.apply(ai, ti).copy())
        else:
            guard.safe_pose_due(ti)
    want = np.array(want)
    assert len(want) == 50

    targets = [m for m in msgs if m.msg_type == MSG_JOINT_TARGETS]
    got = np.array([m.joints_centideg for m in targets]) / 100.0
    assert len(got) >= 25
    # every target the hand decoded is a guarded camera pose, in order (newest wins: a
    # superseded one may be skipped, none is reordered or invented); matched in order, as
    # both ramps from the safe pose (at the start and after the gap) pass the same poses
    idx, k = [], 0
    for g in got:
        d = np.abs(want[k:] - g).max(axis=1)
        k += int(np.argmin(d))
        assert np.abs(want[k] - g).max() <= 0.006, (len(idx), g)
        idx.append(k)
    assert got.max() <= 180.0 and got.min() >= 0.0
    # the jump at frame 15 reaches the hand rate-limited: 12 deg per 1/30 s at most
    assert np.abs(np.diff(want[10:20], axis=0)).max() <= 360.0 / FPS + 1e-6
    # the camera's 200 deg reaches the hand as the joint limit, 180 deg
    assert got[:, PIP].max() == 180.0
    # a safe pose while the hand was out of view, then targets again, and safe at the end
    kinds = [m.msg_type for m in msgs]
    first_after = next(i for i, g in enumerate(idx) if g >= 30)
    k_after = msgs.index(targets[first_after])
    k_before = msgs.index(targets[first_after - 1])
    assert MSG_SAFE_POSE in kinds[k_before:k_after]
    assert kinds[-1] == MSG_SAFE_POSE


def test_video_labelled_after_the_emg_is_not_replayed_on_the_hand(tmp_path, pty_hand_cls):
    """A video labelled slower than real time is labelled to its end after the EMG is
    complete; those frames are the past: the hand gets the safe pose, not their targets."""
    hand = pty_hand_cls()
    video = tmp_path / "clip.avi"
    video.write_bytes(b"stand-in")  # the capture stand-in reads it
    out = tmp_path / "s"
    result = record(out, minutes=3 / 60, source="synthetic", camera=str(video),
                    capture=SlowVideo(60), tracker=SlowTracker(),
                    hand=f"serial:{hand.slave_path}", progress=lambda line: None,
                    install_signals=False)
    assert result.status == "complete"
    assert hand.wait_for(lambda ms: ms and ms[-1].msg_type == MSG_SAFE_POSE, timeout=3)
    doc = json.loads((out / "session.json").read_text())
    labelled = doc["labelling"]["frames_labelled"]
    assert doc["labelling"]["labelled_after_recording_s"] > 0.5
    # only the frames labelled while the EMG ran went to the hand (about 20 of 30)
    sent = doc["hand"]["targets"]
    assert 5 <= sent <= labelled - 5, (sent, labelled)
    msgs = hand.snapshot()
    targets = [m for m in msgs if m.msg_type == MSG_JOINT_TARGETS]
    assert 0 < len(targets) <= sent
    last = msgs.index(targets[-1])
    after = [m.msg_type for m in msgs[last + 1:]]
    # after the last target: the safe pose (and the link's heartbeats), nothing else
    assert MSG_SAFE_POSE in after and set(after) <= {MSG_SAFE_POSE, MSG_HEARTBEAT}, after
