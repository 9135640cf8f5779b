"""The pre-flight of ``trr-export record`` (:mod:`export.labels.preflight`): each failure is one
line with the fix, exit 1, and nothing written - no ``--out`` made, an old session under
``--force`` left as it was, no ``partial/``; the checks that pass print one line each.

The camera cases use real OpenCV on files and device numbers that are not there; the source
cases the SDK's playback board on an empty file and a stand-in that never delivers.
"""

import json
import shutil
import subprocess
import time

import numpy as np
import pytest
from testkit import GIF, needs_model, user_error

import export.labels.preflight as preflight
from edge.errors import UserError
from edge.sources import Source
from edge.sources.synthetic import SyntheticSource
from export.cli import main
from export.labels.labelling import PacedAngles
from export.labels.record import planned_samples, record
from export.labels.session_writer import sync_too_short


def quiet(_line):
    pass


def flat_labels(seconds, fps=30):
    t = np.arange(0, seconds, 1 / fps)
    return PacedAngles(t, np.full((len(t), 15), 160.0))


def listing(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def fails_leaving_nothing(tmp_path, capsys, args, *words):
    """``trr-export record ARGS`` fails with one line holding ``words``; nothing under
    ``tmp_path`` changed."""
    before = listing(tmp_path)
    line = user_error(main, capsys, ["record", *args], *words)
    assert listing(tmp_path) == before
    return line


# --------------------------------------------------------------------------- the camera


def test_a_missing_video_file(tmp_path, capsys):
    out = tmp_path / "s"
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source", "synthetic",
                                             "--camera", str(tmp_path / "missing.mp4")],
                          "missing.mp4 does not exist", "give the path of a video file")
    assert not out.exists()


def test_a_file_that_is_not_a_video(tmp_path, capsys):
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video\n" * 100)
    out = tmp_path / "s"
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source", "synthetic",
                                             "--camera", str(bad)],
                          f"cannot read {bad} as a video", "OpenCV can decode")
    assert not out.exists()


@pytest.mark.parametrize("device, words", [
    ("9", ("camera 9 cannot be opened", "give another device index")),
    ("/dev/video9", ("camera /dev/video9 does not exist", "ls /dev/video*")),
])
def test_a_camera_device_that_is_not_there(tmp_path, capsys, device, words):
    if device.startswith("/dev/") and shutil.os.path.exists(device):
        pytest.skip(f"{device} exists here")
    out = tmp_path / "s"
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source", "synthetic",
                                             "--camera", device], *words)
    assert not out.exists()


def test_a_bad_camera_under_force_leaves_the_old_session(tmp_path, capsys):
    out = tmp_path / "s"
    record(out, minutes=1 / 60, source="synthetic", labels=flat_labels(5), progress=quiet,
           install_signals=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source", "synthetic",
                                             "--camera", str(tmp_path / "missing.mp4"),
                                             "--force"], "does not exist")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_loop_with_a_device_is_one_line(tmp_path, capsys):
    out = tmp_path / "s"
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source", "synthetic",
                                             "--camera", "0", "--loop"],
                          "--loop repeats a video file", "camera 0 is a device")
    assert not out.exists()


# --------------------------------------------------------------------------- the source


def test_a_playback_file_that_delivers_nothing(tmp_path, capsys):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    out = tmp_path / "s"
    line = fails_leaving_nothing(tmp_path, capsys,
                                 ["--out", str(out), "--source", f"playback:{empty}",
                                  "--camera", str(GIF)],
                                 "the EMG source playback:", "record-playback")
    assert "retrying" not in line
    assert not out.exists()


class NeverDelivers(Source):
    """Starts, then never has a sample (an armband that is not there)."""

    name = "never"
    no_data_hint = "check that the armband is on; retrying"
    starts = stops = 0

    def start(self):
        self.starts += 1

    def stop(self):
        self.stops += 1

    def read(self):
        time.sleep(0.01)
        return self._empty


def test_a_source_that_never_delivers(tmp_path):
    out = tmp_path / "s"
    src = NeverDelivers()
    lines = []
    with pytest.raises(UserError) as exc:
        record(out, minutes=1, source=src, labels=flat_labels(5), progress=lines.append,
               first_samples_s=0.3, install_signals=False)
    text = str(exc.value)
    assert "\n" not in text and "no EMG from never within 0.3 s" in text
    assert "check that the armband is on" in text and "retrying" not in text  # it exits
    assert src.starts == 1 and src.stops >= 1  # started by the check, stopped again
    assert not out.exists() and listing(tmp_path) == []
    assert not any(line.startswith("pre-flight: EMG") for line in lines)


class DeviceCapture:
    """A camera device's capture (the ``capture=`` seam, ``camera="0"``): a frame every 30 ms
    until it is released."""

    def __init__(self):
        self.opened = self.released = 0

    def __call__(self, source):
        self.opened += 1
        return self

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return True

    def grab(self):
        time.sleep(0.03)
        return True

    def retrieve(self):
        return True, np.zeros((8, 8, 3), np.uint8)

    def release(self):
        self.released += 1


class ClosingTracker:
    """The hand model's stand-in: no hand in any frame; counts its closes."""

    closed = 0

    def world_landmarks(self, rgb):
        return None

    def close(self):
        self.closed += 1


def test_a_failure_after_the_camera_and_model_opened_closes_them(tmp_path):
    out = tmp_path / "s"
    src, cap, tracker = NeverDelivers(), DeviceCapture(), ClosingTracker()
    lines = []
    with pytest.raises(UserError, match="no EMG from never within 0.3 s"):
        record(out, minutes=1, source=src, camera="0", capture=cap, tracker=tracker,
               progress=lines.append, first_samples_s=0.3, install_signals=False)
    # the camera and the model passed their checks (they were open), the EMG failed
    assert [line.split()[1] for line in lines] == ["output", "camera", "hand", "disk"]
    assert cap.opened == 1 and cap.released == 1  # the grab thread released the device
    assert tracker.closed == 1
    assert src.stops >= 1
    assert not out.exists() and listing(tmp_path) == []


class CountingSynthetic(SyntheticSource):
    stops = 0

    def stop(self):
        self.stops += 1
        super().stop()


def _raise(exc):
    def fail(*args, **kwargs):
        raise exc
    return fail


@pytest.mark.parametrize("where, exc", [
    ("Preview", RuntimeError("a bug")),
    ("remove_old_session", KeyboardInterrupt()),
    ("begin", KeyboardInterrupt()),
], ids=["a-bug-in-the-preview", "ctrl-c-in-force", "ctrl-c-as-the-stream-begins"])
def test_an_end_between_the_pre_flight_and_the_session_closes_everything(
        tmp_path, monkeypatch, where, exc):
    import export.labels.record as record_mod
    from export.labels.stream import SessionStream

    if where == "begin":
        monkeypatch.setattr(SessionStream, "begin", _raise(exc))  # partial/ is made by then
    else:
        monkeypatch.setattr(record_mod, where, _raise(exc))
    out = tmp_path / "s"
    src, cap, tracker = CountingSynthetic(), DeviceCapture(), ClosingTracker()
    with pytest.raises(type(exc)):
        record(out, minutes=1, source=src, camera="0", capture=cap, tracker=tracker,
               force=True, progress=quiet, install_signals=False)
    assert cap.released == 1 and tracker.closed == 1 and src.stops >= 1
    # no partial/ left to refuse the next try, nothing else either
    assert listing(tmp_path) in ([], ["s"])
    assert not (out / "partial").exists()


# --------------------------------------------------------------------------- the output


def test_an_output_below_a_file(tmp_path, capsys):
    f = tmp_path / "somefile"
    f.write_text("x")
    fails_leaving_nothing(tmp_path, capsys, ["--out", str(f / "x"), "--source", "synthetic",
                                             "--camera", str(GIF)], "is a file")


@pytest.fixture
def read_only_dir(tmp_path):
    """A real read-only filesystem (a tmpfs mounted ro) - chmod does not stop root."""
    where = tmp_path / "ro"
    where.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {proc.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_an_output_that_cannot_be_written(tmp_path, capsys, read_only_dir):
    out = read_only_dir / "s"
    line = fails_leaving_nothing(tmp_path, capsys, ["--out", str(out), "--source",
                                                    "synthetic", "--camera", str(GIF)],
                                 f"cannot write in {read_only_dir}", "choose another --out")
    assert "Read-only" in line
    assert not out.exists()


def test_a_disk_too_small_for_the_minutes(tmp_path, capsys, monkeypatch):
    asked = []

    def free(path):
        asked.append(path)
        return 50_000

    monkeypatch.setattr(preflight, "free_bytes", free)
    out = tmp_path / "s"
    line = user_error(main, capsys, ["record", "--out", str(out), "--source", "synthetic",
                                     "--camera", str(GIF), "--loop", "--minutes", "8"],
                      "is full for this session", "50 kB free", "fewer --minutes")
    assert asked and not out.exists() and listing(tmp_path) == []
    # 8 minutes at 500 Hz, 8 channels: the stream and the files, some 40 MB, with the margin
    need = float(line.split("about ")[1].split(" MB")[0])
    assert 40 < need < 80


# --------------------------------------------------------------------------- what passes


@needs_model
def test_the_checks_that_pass_say_so_and_the_session_goes_on(tmp_path):
    lines = []
    out = tmp_path / "s"
    result = record(out, minutes=2 / 60, source="synthetic", camera=str(GIF), loop=True,
                    progress=lines.append, install_signals=False)
    assert result.status == "complete"
    checks = [line for line in lines if line.startswith("pre-flight:")]
    assert [c.split()[1] for c in checks] == ["output", "camera", "hand", "disk", "EMG"]
    assert "GIF, 159x300, 10.0 fps, 80 frames, 8.0 s, looped" in checks[1]
    assert lines[-1].startswith("complete: 0.0 min of EMG")
    doc = json.loads((out / "session.json").read_text())
    assert doc["emg"]["samples"] >= planned_samples(2 / 60, 500.0)


def test_two_minutes_are_enough_to_synchronise():
    # the session's length is counted in samples from the first one: 2 minutes are 60000
    # samples at 500 Hz, which the sync's length rule takes; a sample less it does not
    assert planned_samples(2, 500.0) == 60000
    assert sync_too_short(planned_samples(2, 500.0), 500.0) is None
    assert "needs 120 s" in sync_too_short(planned_samples(2, 500.0) - 1, 500.0)


def test_the_armbands_hint_says_no_retrying_where_the_program_ends():
    from edge.sources.mindrove import MindroveSource

    src = MindroveSource()  # made, not started: no network is touched
    assert src.no_data_hint.endswith("; retrying")  # the daemon's words: it retries
    hint = preflight.exit_hint(src)
    assert "switched on" in hint and "retrying" not in hint
