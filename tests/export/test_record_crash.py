"""A session survives its process: ``trr-export record`` streams to ``SESSION/partial/`` as it
records, ``trr-export recover`` writes the session from it, a full disk ends the session with
one line and the data kept, and ``--force`` never mixes two sessions.

Real parts: a real ``trr-export record`` process killed with SIGKILL, the SDK's playback
board, a real small filesystem (a tmpfs mounted for the test; skipped where mounting is not
allowed), the project's recording reader.
"""

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from testkit import GIF, ROOT, SlowTracker, SlowVideo, needs_model, user_error

from edge.errors import UserError
from edge.recordings import read_recording
from edge.sources import Source
from edge.sources.recording_file import write_playback_file
from edge.sources.synthetic import SyntheticSource
from export.cli import main
from export.labels.labelling import PacedAngles
from export.labels.record import record
from export.labels.recover import recover
from export.labels.stream import CHUNK_GLOB, SessionStream

DEADLINE_S = 90.0  # what a busy machine may take to start a session (MediaPipe included)


def quiet(_line):
    pass


def synthetic_emg(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.round(rng.normal(0, 50, (8, n)), 3)


def flat_labels(seconds, fps=30):
    t = np.arange(0, seconds, 1 / fps)
    return PacedAngles(t, np.full((len(t), 15), 150.0))


def on_disk(partial):
    """(EMG samples, frames, chunks) in the chunks of ``partial`` (each one is whole)."""
    samples = frames = chunks = 0
    for p in sorted(Path(partial).glob(CHUNK_GLOB)):
        with np.load(p) as z:
            samples += len(z["emg"])
            frames += len(z["frame_t"])
        chunks += 1
    return samples, frames, chunks


def wait_for_samples(proc, partial, n, frames=1):
    """Wait until the chunks on disk hold ``n`` EMG samples and ``frames`` labelled frames
    (the hand model may take seconds to load on a busy machine); the time the last chunk
    landed."""
    deadline = time.monotonic() + DEADLINE_S
    seen = (0, 0)
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the recording ended before it was killed: {proc.stderr.read()}")
        got = on_disk(partial)[:2] if partial.is_dir() else (0, 0)
        if got != seen:
            seen, landed = got, time.monotonic()
            if got[0] >= n and got[1] >= frames:
                return landed
        time.sleep(0.02)
    pytest.fail(f"{partial}: {seen} samples and frames on disk after {DEADLINE_S:.0f} s, "
                f"{n} and {frames} awaited")


def kill_and_recover(proc, partial, landed, out, capsys):
    # killed 0.7 s after a chunk landed: most of a one-second interval not yet on disk
    while time.monotonic() < landed + 0.7:
        time.sleep(0.01)
    t_kill = time.monotonic()
    proc.kill()
    proc.wait(timeout=30)
    streamed = on_disk(partial)
    assert main(["recover", "--input", str(partial), "--out", str(out)]) == 0
    capsys.readouterr()
    doc = json.loads((out / "session.json").read_text())
    lost = t_kill - (doc["clock"]["start_monotonic"] + doc["duration_s"])
    return doc, streamed, lost


# --------------------------------------------------------------------------- SIGKILL


@needs_model
def test_sigkill_of_trr_export_record_loses_at_most_a_few_seconds(tmp_path, capsys):
    emg = synthetic_emg(6000)
    csv = tmp_path / "armband.csv"
    write_playback_file(emg, csv)
    session = tmp_path / "session"
    partial = session / "partial"
    proc = subprocess.Popen(
        [sys.executable, "-m", "export.cli", "record", "--out", str(session), "--minutes",
         "1", "--source", f"playback:{csv}", "--camera", str(GIF)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        landed = wait_for_samples(proc, partial, 1500)
        out = tmp_path / "recovered"
        doc, (samples, frames, chunks), lost = kill_and_recover(proc, partial, landed, out,
                                                                capsys)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    print(f"SIGKILL at {doc['duration_s'] + lost:.2f} s of EMG: {doc['duration_s']:.2f} s "
          f"recovered from {chunks} chunks, {lost:.2f} s lost")
    assert not (session / "session.json").exists()  # killed: the session never ended
    assert lost < 3.0
    rec = read_recording(out / "recording.fif")
    # every streamed sample, and they are the board's, sample for sample
    assert rec.n_times == samples == doc["emg"]["samples"] == doc["recovery"]["samples"]
    assert rec.n_times >= 1500
    np.testing.assert_allclose(rec.emg, emg[:, : rec.n_times], atol=1e-3)
    assert np.isfinite(rec.angles).all()
    assert doc["status"] == "interrupted" and doc["exit_code"] == 130
    assert doc["recovery"]["seconds"] == pytest.approx(rec.n_times / 500.0)
    assert doc["camera"]["frames"] == frames > 0 and doc["devices"]["camera"] == str(GIF)
    lm = np.load(out / "landmarks.npz")
    assert len(lm["t"]) == frames and lm["landmarks"].shape == (frames, 21, 3)
    clock = np.load(out / "emg_clock.npz")
    np.testing.assert_array_equal(clock["package"], np.arange(rec.n_times) % 256)
    assert partial.is_dir()  # recover only reads it


def test_sigkill_of_a_recording_process_keeps_the_streamed_seconds(tmp_path, capsys):
    """The same without the hand model: a process running :func:`record` on the synthetic
    source, killed; the recovery holds every streamed sample."""
    script = ("import sys\nimport numpy as np\nfrom export.labels.labelling import "
              "PacedAngles\nfrom export.labels.record import record\n"
              "t = np.arange(0, 60, 1 / 30)\nrecord(sys.argv[1], minutes=1, "
              "source='synthetic', labels=PacedAngles(t, np.full((len(t), 15), 150.0)))\n")
    session = tmp_path / "s"
    partial = session / "partial"
    proc = subprocess.Popen([sys.executable, "-c", script, str(session)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    try:
        landed = wait_for_samples(proc, partial, 1000)
        out = tmp_path / "r"
        doc, (samples, frames, _), lost = kill_and_recover(proc, partial, landed, out, capsys)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert lost < 3.0, lost
    rec = read_recording(out / "recording.fif")
    assert rec.n_times == samples >= 1000 and doc["camera"]["frames"] == frames
    assert doc["status"] == "interrupted" and doc["recovery"]["chunks"] >= 2


# --------------------------------------------------------------------------- the same files


class StoppingSource(Source):
    """Paced noise; silent from ``stop_at`` for ``silent_s`` (a reconnect), then again."""

    name = "stand-in"

    def __init__(self, stop_at, silent_s):
        super().__init__()
        self.stop_at, self.silent_s = stop_at, silent_s
        self.t0 = None
        self.sent = 0

    def start(self):
        if self.t0 is None:
            self.t0 = time.monotonic()

    def read(self):
        time.sleep(0.005)
        now = time.monotonic() - self.t0
        due = int(now * self.fs)
        if self.stop_at < now < self.stop_at + self.silent_s:
            self.sent = due
            return self._empty
        m, self.sent = due - self.sent, due
        return np.random.default_rng(due).normal(0, 20, (8, max(m, 0)))


@pytest.mark.parametrize("kind", ["packet loss", "reconnect"])
def test_the_recovered_session_is_the_one_a_normal_end_writes(tmp_path, monkeypatch, kind):
    """The stream kept after a normal end (its removal switched off) is recovered into the
    same recording, clock and labels, lost packets and reconnect gaps included."""
    if kind == "packet loss":
        from mindrove.data_filter import DataFilter

        csv = tmp_path / "lossy.csv"
        write_playback_file(synthetic_emg(2000, seed=3), csv)
        data = np.asarray(DataFilter.read_file(str(csv)))
        keep = np.r_[0:700, 712:2000]  # 12 samples never arrive
        DataFilter.write_file(np.ascontiguousarray(data[:, keep]), str(csv), "w")
        source = f"playback:{csv}"
    else:
        source = StoppingSource(1.0, 0.6)
    monkeypatch.setattr(SessionStream, "remove", lambda self: None)
    ended = tmp_path / "ended"
    result = record(ended, minutes=3 / 60, source=source, labels=flat_labels(60),
                    progress=quiet, install_signals=False, stream_every_s=0.3)
    assert result.status == "complete"
    out = tmp_path / "recovered"
    recover(ended / "partial", out, progress=quiet)
    a, b = read_recording(ended / "recording.fif"), read_recording(out / "recording.fif")
    np.testing.assert_array_equal(a.emg, b.emg)
    np.testing.assert_array_equal(a.angles, b.angles)
    assert a.annotations == b.annotations
    want = "BAD_packet_loss" if kind == "packet loss" else "BAD_emg_gap"
    assert any(d == want for *_, d in b.annotations)
    for name in ("emg_clock.npz", "landmarks.npz"):
        za, zb = np.load(ended / name), np.load(out / name)
        assert za.files == zb.files
        for k in za.files:
            np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{name} {k}")
    da = json.loads((ended / "session.json").read_text())
    db = json.loads((out / "session.json").read_text())
    for key in ("clock", "emg", "camera", "devices", "duration_s", "annotations"):
        assert da[key] == db[key], key
    assert db["status"] == "interrupted" and "recovered from" in db["message"]


def test_a_normal_end_removes_the_stream(tmp_path):
    out = tmp_path / "s"
    result = record(out, minutes=1.5 / 60, source="synthetic", labels=flat_labels(60),
                    progress=quiet, install_signals=False)
    assert result.status == "complete"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["recording.fif", "landmarks.npz", "emg_clock.npz", "session.json"])


# --------------------------------------------------------------------------- a full disk


def _tmpfs(where, size):
    """A real filesystem of ``size`` (tmpfs) mounted at ``where`` for a test."""
    where.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command: a small filesystem cannot be made here")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root or CAP_SYS_ADMIN): "
                    f"{proc.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    """A real 192 kB filesystem (tmpfs), mounted for the test."""
    yield from _tmpfs(tmp_path / "small", "192k")


@pytest.fixture
def disk_of_8_mb(tmp_path):
    """A real 8 MB filesystem (tmpfs), mounted for the test."""
    yield from _tmpfs(tmp_path / "disk", "8m")


@pytest.fixture
def room_claimed(monkeypatch):
    """The pre-flight's room check is told the disk is large: the disk fills during the
    session (as when another program fills it), not before."""
    import export.labels.preflight as preflight

    monkeypatch.setattr(preflight, "free_bytes", lambda path: 1 << 40)


def check_recoverable(partial, emg, tmp_path):
    samples, _, chunks = on_disk(partial)
    assert chunks >= 1 and samples > 0
    out = tmp_path / "recovered"
    recover(partial, out, progress=quiet)
    rec = read_recording(out / "recording.fif")
    assert rec.n_times == samples
    np.testing.assert_allclose(rec.emg, emg[:, :samples], atol=1e-3)


def test_a_full_disk_ends_the_session_with_one_line_and_the_stream_kept(tmp_path,
                                                                         small_disk,
                                                                         room_claimed):
    emg = synthetic_emg(15000, seed=5)
    csv = tmp_path / "armband.csv"
    write_playback_file(emg, csv)
    out = small_disk / "s"
    with pytest.raises(UserError) as exc:
        record(out, minutes=0.5, source=f"playback:{csv}", labels=flat_labels(60),
               progress=quiet, install_signals=False)
    text = str(exc.value)
    assert "\n" not in text
    assert f"the disk holding {out} is full" in text and "needed there" in text
    assert f"trr-export recover --input {out / 'partial'}" in text
    assert not (out / "session.json").exists()
    assert not any(p.name.startswith(".writing") for p in out.iterdir())
    check_recoverable(out / "partial", emg, tmp_path)


@needs_model
def test_trr_export_record_on_a_full_disk_says_so_in_one_line(tmp_path, small_disk, capsys,
                                                               room_claimed):
    emg = synthetic_emg(15000, seed=6)
    csv = tmp_path / "armband.csv"
    write_playback_file(emg, csv)
    out = small_disk / "s"
    line = user_error(main, capsys, ["record", "--out", str(out), "--minutes", "0.5",
                                     "--source", f"playback:{csv}", "--camera", str(GIF)],
                      "is full", "free", str(small_disk), "trr-export recover")
    assert "kB" in line or "MB" in line
    check_recoverable(out / "partial", emg, tmp_path)


def test_a_full_disk_at_the_start_is_one_clear_error(small_disk):
    (small_disk / "filler").write_bytes(b"\0" * (192 * 1024))  # ENOSPC before the end
    with pytest.raises(UserError, match="is full"):
        record(small_disk / "s", minutes=0.05, source="synthetic", labels=flat_labels(5),
               progress=quiet, install_signals=False)


class FillsTheDiskWhenStopped(SyntheticSource):
    """Synthetic EMG whose first stop (the EMG complete, the video's rest still to be
    labelled) comes with the disk filling up, as when another program fills it; its next
    (the session ending) with the room back, so the session's files can be written."""

    def __init__(self, disk):
        super().__init__()
        self.disk, self.stops = disk, 0

    def stop(self):
        self.stops += 1
        filler = self.disk / "filler"
        if self.stops == 1:
            with open(filler, "wb", buffering=0) as f:
                try:
                    while f.write(b"\0" * 65536):
                        pass
                except OSError:
                    pass  # full
        else:
            filler.unlink(missing_ok=True)
        super().stop()


def test_a_full_disk_while_the_video_is_labelled_after_the_emg_ends_the_session(
        tmp_path, disk_of_8_mb, room_claimed):
    video = tmp_path / "clip.avi"
    video.write_bytes(b"stand-in")  # the capture stand-in reads it
    out = disk_of_8_mb / "s"
    lines = []
    src = FillsTheDiskWhenStopped(disk_of_8_mb)
    result = record(out, minutes=3 / 60, source=src, camera=str(video),
                    capture=SlowVideo(30), tracker=SlowTracker(0.3), progress=lines.append,
                    stream_every_s=0.2, install_signals=False)
    assert any(line.startswith("labelling the last") for line in lines), lines
    assert src.stops >= 2  # the disk filled while labelling, and had room again at the end
    # the stream could not be written: the session ends then, not at the video's end
    assert result.status == "fault", result.message
    assert f"the disk holding {out} is full" in result.message
    doc = json.loads((out / "session.json").read_text())
    assert doc["status"] == "fault" and doc["camera"]["frames"] < 30
    assert doc["emg"]["samples"] == 1500


# --------------------------------------------------------------------------- --force


class SilentSource(Source):
    """A source that ends without one sample."""

    name = "silent"

    def start(self):
        pass

    def read(self):
        self.finished = True
        return self._empty


def test_force_over_a_session_with_no_new_emg_leaves_the_old_one_untouched(tmp_path):
    # a source that ends without a sample fails the pre-flight: the old session is not
    # removed (it would be, under --force, once the session begins)
    out = tmp_path / "s"
    first = record(out, minutes=1 / 60, source="synthetic", labels=flat_labels(60),
                   progress=quiet, install_signals=False)
    assert first.status == "complete" and (out / "recording.fif").exists()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(UserError, match="the EMG source silent ended before its first sample"):
        record(out, minutes=1 / 60, source=SilentSource(), labels=flat_labels(60), force=True,
               progress=quiet, install_signals=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_force_replaces_an_old_stream_and_without_force_it_is_kept(tmp_path):
    out = tmp_path / "s"
    old = out / "partial"
    old.mkdir(parents=True)
    (old / "meta.json").write_text('{"format": 1}')
    (old / "chunk-000000.npz").write_bytes(b"old")
    with pytest.raises(UserError, match="recover it first"):
        record(out, minutes=1 / 60, source="synthetic", labels=flat_labels(60),
               progress=quiet, install_signals=False)
    assert (old / "chunk-000000.npz").read_bytes() == b"old"
    result = record(out, minutes=1 / 60, source="synthetic", labels=flat_labels(60),
                    force=True, progress=quiet, install_signals=False)
    assert result.status == "complete" and not old.exists()


@needs_model
def test_the_shortest_session_holds_its_first_samples(tmp_path, capsys):
    # over an old session, a session of 60 ns: its clock starts at its first sample, so it
    # holds the first chunk, complete, and nothing of the old session is left beside it
    out = tmp_path / "s"
    record(out, minutes=1 / 60, source="synthetic", labels=flat_labels(60), progress=quiet,
           install_signals=False)
    code = main(["record", "--out", str(out), "--minutes", "1e-9", "--source", "synthetic",
                 "--camera", str(GIF), "--force"])
    lines = capsys.readouterr().out.splitlines()
    assert code == 0
    assert lines[-1].startswith("complete: 0.0 min of EMG")
    doc = json.loads((out / "session.json").read_text())
    assert doc["status"] == "complete" and 1 <= doc["emg"]["samples"] < 500
    assert read_recording(out / "recording.fif").n_times == doc["emg"]["samples"]


# --------------------------------------------------------------------------- recover errors


def test_recover_refuses_what_it_cannot_recover(tmp_path, capsys):
    plain = tmp_path / "plain"
    plain.mkdir()
    user_error(main, capsys, ["recover", "--input", str(plain), "--out", str(tmp_path / "o")],
               "not a partial session")
    user_error(main, capsys,
               ["recover", "--input", str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
               "does not exist")
    bad = tmp_path / "bad" / "partial"
    bad.mkdir(parents=True)
    (bad / "meta.json").write_text("not json")
    user_error(main, capsys, ["recover", "--input", str(bad), "--out", str(tmp_path / "o")],
               "cannot be read")
    empty = tmp_path / "empty"
    (empty / "partial").mkdir(parents=True)
    (empty / "partial" / "meta.json").write_text(json.dumps(
        {"format": 1, "fs": 500.0, "n_channels": 8}))
    user_error(main, capsys, ["recover", "--input", str(empty / "partial"), "--out",
                              str(tmp_path / "o")], "holds no EMG sample")
    user_error(main, capsys, ["recover", "--input", str(empty / "partial"), "--out",
                              str(empty / "partial" / "x")], "inside the partial session")


def test_recover_needs_force_over_a_session_and_may_write_beside_its_input(tmp_path,
                                                                           monkeypatch,
                                                                           capsys):
    monkeypatch.setattr(SessionStream, "remove", lambda self: None)
    s = tmp_path / "s"
    record(s, minutes=1 / 60, source="synthetic", labels=flat_labels(60), progress=quiet,
           install_signals=False)
    before = (s / "session.json").read_text()
    line = user_error(main, capsys, ["recover", "--input", str(s / "partial"), "--out", str(s)],
                      "--force")
    assert "session.json" in line and (s / "session.json").read_text() == before
    # the session directory itself names its partial/; with --force it is rewritten
    assert main(["recover", "--input", str(s), "--out", str(s), "--force"]) == 0
    assert "recovered" in capsys.readouterr().out
    assert json.loads((s / "session.json").read_text())["status"] == "interrupted"
    assert (s / "partial" / "meta.json").exists()


def test_recover_stops_at_a_damaged_or_missing_chunk(tmp_path, monkeypatch):
    monkeypatch.setattr(SessionStream, "remove", lambda self: None)
    s = tmp_path / "s"
    record(s, minutes=2 / 60, source="synthetic", labels=flat_labels(60), progress=quiet,
           install_signals=False, stream_every_s=0.25)
    chunks = sorted((s / "partial").glob(CHUNK_GLOB))
    assert len(chunks) >= 5
    full = read_recording(s / "recording.fif")
    with np.load(chunks[3]) as z:
        keep = int(z["sample0"])  # the samples of chunks 0-2
    chunks[3].write_bytes(chunks[3].read_bytes()[:100])  # a torn chunk
    recover(s / "partial", tmp_path / "a", progress=quiet)
    rec = read_recording(tmp_path / "a" / "recording.fif")
    assert rec.n_times == keep
    np.testing.assert_array_equal(rec.emg, full.emg[:, :keep])
    chunks[2].unlink()  # a missing chunk: what follows it is not glued on
    recover(s / "partial", tmp_path / "b", progress=quiet)
    with np.load(chunks[2].with_name(chunks[1].name)) as z:
        keep = int(z["sample0"]) + len(z["emg"])
    assert read_recording(tmp_path / "b" / "recording.fif").n_times == keep


def test_a_slow_disk_holds_up_neither_the_emg_nor_the_session(tmp_path, monkeypatch, caplog):
    """Every chunk write stalls 2.2 s (a disk that hangs): the EMG keeps arriving as fast as
    ever, every sample is in the session, and the log says the disk is slow."""
    import export.labels.stream as stream

    real = stream.write_durable

    def stalled(path, write):
        time.sleep(2.2)
        real(path, write)

    monkeypatch.setattr(stream, "write_durable", stalled)
    monkeypatch.setattr(SessionStream, "remove", lambda self: None)
    out = tmp_path / "s"
    result = record(out, minutes=3 / 60, source="synthetic", labels=flat_labels(60),
                    progress=quiet, install_signals=False, stream_every_s=0.5)
    assert result.status == "complete"
    rec = read_recording(out / "recording.fif")
    assert rec.n_times / rec.fs == pytest.approx(3.0, abs=0.3)
    gaps = np.diff(np.load(out / "emg_clock.npz")["arrival_t"])
    # the loop never waited for a 2.2 s write (the first gap is the session's start: meta.json
    # is written after the pre-flight read the first samples, before the loop)
    assert gaps[1:].max() < 1.0
    assert "the disk is slow" in caplog.text
    # what reached the disk late is whole: the stream holds the session (and the rest of
    # its last chunk, which the session's files cut at the planned samples)
    cut = json.loads((out / "session.json").read_text())["emg"]["samples_cut"]
    assert on_disk(out / "partial")[0] == rec.n_times + cut
