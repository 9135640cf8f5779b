"""A recording session (``trr-export record``): armband EMG + camera angle labels -> one FIF.

Contract
--------
:func:`record` reads EMG through the daemon's own sources (:func:`edge.endpoints.build.open_source`)
in the calling thread and camera frames (+ MediaPipe) in a thread of their own
(:mod:`export.labels.labelling`), so labelling never holds up the EMG.  Everything is put on
one clock, the host's ``time.monotonic()``: each EMG chunk is stamped when it arrives and its
samples' times are fitted from the sample count (:mod:`export.labels.clock`); a camera frame
carries the time of its capture, a video file's frames are paced from the session start.
The stores (:mod:`export.labels.stores`) hold both; at the end the angles are resampled onto
the EMG sample times, no-hand stretches annotated ``BAD_no_hand``, lost samples
``BAD_packet_loss`` / ``BAD_emg_gap``, and synchronisation runs on recordings of two minutes
or more (:mod:`export.labels.session_writer`).

The parts, each its own module: the clock fit (:mod:`~export.labels.clock`), the stores
(:mod:`~export.labels.stores`), the label sources and their thread
(:mod:`~export.labels.labelling`), teleoperation (:mod:`~export.labels.teleop`), the preview
and live view (:mod:`~export.labels.preview`), the stream to disk
(:mod:`~export.labels.stream`) and the session's files (:mod:`~export.labels.session_writer`).
This module owns the session: opening the devices, the EMG loop, and how a session ends.

Streamed as it arrives: the EMG loop only appends to its in-memory stores; a thread of
:class:`~export.labels.stream.SessionStream` copies what is new into ``partial/`` of the
session directory every ``stream_every_s`` (1 s), in fsync'd chunks (samples, arrival points,
SDK stamps, filled spans, labelled frames), so a crash (SIGKILL, power cut) loses at most
about a second: ``trr-export recover`` (:mod:`export.labels.recover`) writes the session from
it.  The disk never holds up the EMG: a slow one makes chunks late (the stores keep
everything), a full one ends the session (``fault``) with what was streamed kept.

The session's files (``recording.fif``, ``landmarks.npz``, ``emg_clock.npz``,
``session.json``) are written at the end, then ``partial/`` is removed.  A write that fails
(a full disk: the line says how much space is needed there) leaves ``partial/`` for
``trr-export recover``.  ``force`` removes the old session's files and ``partial/`` before
anything new is written.

Teleoperation (``hand``): each frame's angles go, guarded, to a robot hand
(:mod:`export.labels.teleop`).

Endings (:class:`SessionResult`): ``complete`` (duration reached, the video or a finite
source ended; exit 0), ``interrupted`` (SIGINT, 130), ``terminated`` (SIGTERM, 143),
``fault`` (the camera stalled or failed, no EMG for ``drop_limit_s``, the stream could not
be written, or the session ended without one EMG sample; 1).  Each one writes everything
recorded so far first.  A shorter EMG silence is handled as the daemon
does: after ``stream.stall_ms`` the source reconnects with back-off and recording goes on.
"""

import logging
import math
import signal
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

from edge.config import Config
from edge.endpoints.build import open_source, parse_source
from edge.errors import UserError
from edge.view.address import parse_view
from edge.view.server import ViewServer

from .camera import Camera
from .coverage import Coverage
from .labelling import CameraLabels, LabelThread
from .preview import Preview, RecordView
from .session_writer import (
    EXIT_CODES,
    check_session_dir,
    remove_old_session,
    session_info,
    write_session,
)
from .stores import EmgStore, LabelStore
from .stream import FORMAT as STREAM_FORMAT
from .stream import PARTIAL_DIR, SessionStream, disk_full_message, final_bytes, is_disk_full
from .teleop import open_teleop

log = logging.getLogger(__name__)

PROGRESS_EVERY_S = 5.0
DROP_LIMIT_S = 10.0


@dataclass
class SessionResult:
    status: str
    message: str
    out: Path
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self):
        return EXIT_CODES[self.status]


class _Signals:
    """SIGINT/SIGTERM set a flag (the session ends and writes); restored on exit."""

    def __init__(self, install):
        self.received = None
        self._old = {}
        if install and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        self.received = signum

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def record(out, minutes=8.0, source="mindrove", camera="0", hand="none", preview=False,
           force=False, config=None, labels=None, tracker=None, capture=None,
           progress=print, drop_limit_s=DROP_LIMIT_S, progress_every_s=PROGRESS_EVERY_S,
           camera_timeout_s=2.0, install_signals=True, view=None, stream_every_s=1.0):
    """Record a session into the directory ``out`` (see the module docstring).

    Parameters
    ----------
    source : str or edge.sources.Source
        A source string (``mindrove``, ``playback:FILE.csv``, ``synthetic``, ``replay:F``) or
        a source object.
    camera : int, str or Path
        A camera device (``0``) or a video file; ignored when ``labels`` is given.
    labels : object with ``frames(start, stop)``, optional
        Another label source, e.g. :class:`~export.labels.labelling.PacedAngles` (tests,
        labels from elsewhere).
    tracker, capture : optional
        Stand-ins for the hand model and OpenCV's capture (see
        :class:`~export.labels.labelling.CameraLabels`).
    drop_limit_s : float
        EMG silence that ends the session (a shorter one is reconnected through).
    view : str, int or None
        ``"[HOST:]PORT"``: serve the live view (:mod:`edge.view`) of the session: the camera's
        image with the hand's landmarks, its hand, the counters and the joints' coverage
        (:class:`~export.labels.preview.RecordView`; this session runs no model).
    stream_every_s : float
        How often what was recorded is written to ``out/partial/`` (see
        :mod:`export.labels.stream`): at most this much (and the chunk being written) is lost
        to a crash.

    Returns
    -------
    SessionResult
    """
    cfg = config or Config()
    out = check_session_dir(out, force)
    if view is not None:  # live view: a bad address is refused before anything opens
        parse_view(view, "--view")
    seconds = float(minutes) * 60.0
    if not (math.isfinite(seconds) and seconds > 0):
        raise UserError(f"--minutes {minutes} must be a positive number of minutes, e.g. 8")
    source_text = source if isinstance(source, str) else getattr(source, "name", "source")
    if isinstance(source, str):
        kind, _ = parse_source(source)
        if kind == "replay" and not cfg.replay.realtime:
            raise UserError("a recording session needs a source in real time; set "
                            "replay.realtime: true (the default)")
        src = open_source(source, cfg)
    else:
        src = source
    if labels is None:
        labels = CameraLabels(Camera(camera, timeout=camera_timeout_s, capture=capture),
                              tracker)
    teleop, sink = open_teleop(hand, cfg)
    pv = Preview(preview, progress)

    store = EmgStore(src.n_channels, src.fs, getattr(src, "package_modulo", 256),
                     capacity=int((seconds + 30) * src.fs))
    lstore = LabelStore()
    info = session_info(src, source_text, labels, camera, hand, cfg)
    # --- live view: built in the view's threads from the stores; the EMG loop does nothing
    server = None
    if view is not None:
        try:
            rv = RecordView(store, lstore, source_text, teleop, seconds, pv)
            server = ViewServer(view, rv, where="--view", trace=rv.trace,
                                image=rv.image if isinstance(labels, CameraLabels) else None
                                ).start()
        except UserError:
            _close(src, None, None, pv, _Signals(False))
            raise
    # --- end live view
    if force:
        remove_old_session(out)  # before anything new is written: never two sessions mixed
    info["seconds"] = seconds
    try:
        stream = SessionStream(Path(out) / PARTIAL_DIR, {"format": STREAM_FORMAT, **info},
                               store, lstore, teleop, stream_every_s, src).open()
    except UserError:
        _close(src, None, None, pv, _Signals(False))
        if server is not None:  # live view
            server.close()
        raise
    start_mono, start_unix = time.monotonic(), time.time()
    info.update(start_monotonic=start_mono, start_unix=start_unix)
    stream.begin(start_mono, start_unix)
    signals = _Signals(install_signals)
    status, message = "complete", ""
    lt = None
    try:
        if sink is not None:
            sink.open()
        try:
            src.start()
        except Exception as exc:  # noqa: BLE001 - SourceError or a driver's own error
            raise UserError(f"cannot start the EMG source {source_text}: {exc}; "
                            f"{src.no_data_hint}") from exc
        lt = LabelThread(labels, lstore, start_mono, teleop, pv)
        lt.start()
        status, message = _emg_loop(src, store, lstore, lt, signals, cfg, start_mono, seconds,
                                    drop_limit_s, progress, progress_every_s, stream)
    except Exception as exc:
        # a bug or a user error mid-session: keep what was recorded, then report it
        status, message = "fault", f"{exc}"
        if not isinstance(exc, UserError):
            log.error("recording failed", exc_info=True)
        if store.n == 0 and lt is None:
            _close(src, lt, sink, pv, signals)
            stream.close()
            stream.remove()  # nothing was recorded
            if server is not None:  # live view
                server.close()
            raise
    _close(src, lt, sink, pv, signals)
    if server is not None:  # live view
        server.close()
    stream.close()
    if status == "complete" and store.n == 0:
        # a session without EMG is no session: it must not look like one that worked
        status, message = "fault", (f"no EMG arrived from {source_text} "
                                    f"({message or 'the session ended'}); {src.no_data_hint}")
    info["source_dropped"] = int(getattr(src, "dropped", 0))
    info["targets"] = teleop.targets if teleop is not None else None
    partial = Path(out) / PARTIAL_DIR
    then = (f"run 'trr-export recover --input {partial} --out DIR' to write the session from what "
            "reached the disk")
    summary = write_session(out, store, lstore, info, status, message, progress, then=then)
    stream.remove()  # the session's files hold everything it streamed
    return SessionResult(status, message, out, summary)


def _close(src, lt, sink, pv, signals):
    if lt is not None:
        lt.stop_event.set()
        lt.join(timeout=5.0)
    try:
        src.stop()
    except Exception as exc:  # noqa: BLE001 - stopping must finish
        log.warning("stopping the EMG source: %s", exc)
    if sink is not None:
        sink.close()  # sends the safe pose
    pv.close()
    signals.restore()


def _emg_loop(src, store, lstore, lt, signals, cfg, start, seconds, drop_limit_s, progress,
              every, stream):
    stall_s = cfg.stream.stall_ms / 1000.0
    delay = cfg.stream.reconnect_min_s
    last_data = time.monotonic()
    next_reconnect = last_data + stall_s
    next_progress = start + every
    reconnects = 0
    while True:
        if signals.received is not None:
            name = "SIGINT" if signals.received == signal.SIGINT else "SIGTERM"
            return ("interrupted" if name == "SIGINT" else "terminated"), f"stopped by {name}"
        if stream.error is not None:
            return "fault", _stream_failed(stream, store, lstore, seconds, start)
        if lt.done.is_set():
            if lt.error is not None:
                return "fault", f"{lt.error}"
            return "complete", (f"the video ended after {time.monotonic() - start:.1f} s"
                                if lt.ended else "the labels ended")
        now = time.monotonic()
        if now - start >= seconds:
            return "complete", f"{seconds / 60:g} minutes recorded"
        err = None
        try:
            chunk = src.read()
        except Exception as exc:  # noqa: BLE001 - SourceError, or a driver's own error
            chunk, err = None, exc
        t_arr = time.monotonic()
        if chunk is not None and chunk.shape[1]:
            pk = getattr(src, "last_packages", None)
            ts = getattr(src, "last_timestamps", None)
            src.take_gap()  # the gap is placed from the package numbers themselves
            store.add(chunk, t_arr, ts, pk)
            last_data, delay = t_arr, cfg.stream.reconnect_min_s
            next_reconnect = t_arr + stall_s
        elif src.finished:
            return "complete", "the EMG source ended"
        elif t_arr - last_data > drop_limit_s:
            why = f" ({err})" if err is not None else ""
            return "fault", (f"no EMG for {t_arr - last_data:.1f} s{why}: the armband dropped; "
                             f"{src.no_data_hint}")
        elif t_arr >= next_reconnect:
            # as the daemon: a silent source reconnects, with back-off
            log.warning("no EMG for %.0f ms%s: reconnecting", 1000 * (t_arr - last_data),
                        f" ({err})" if err else "")
            try:
                src.reconnect()
                reconnects += 1
            except Exception as exc:  # noqa: BLE001 - retried after the back-off
                log.warning("reconnect failed: %s", exc)
            store.new_segment()
            next_reconnect = time.monotonic() + delay
            delay = min(delay * 2, cfg.stream.reconnect_max_s)
        if err is not None:
            time.sleep(0.01)  # a failing read must not spin
        if t_arr >= next_progress:
            next_progress += every
            progress(_progress_line(t_arr - start, seconds, store, lstore))


def _stream_failed(stream, store, lstore, seconds, start):
    exc = stream.error
    partial = stream.directory
    if not is_disk_full(exc):
        return f"cannot stream the session to {partial}: {exc.strerror or exc}"
    # what the whole session would still need: the rest of its stream and its final files
    left = max(0.0, seconds - (time.monotonic() - start))
    fs, ch = store.fs, store.n_channels
    frame_rate = lstore.n / max(1e-3, time.monotonic() - start)
    need = (final_bytes(int(fs * seconds), ch, int(frame_rate * seconds))
            + int(left * fs * (ch + 2) * 8 + left * frame_rate * 82 * 8))
    # the session's files are written next; if they do not fit either, that line says so
    return disk_full_message(partial.parent, need, "record again")


_COVERAGE = weakref.WeakKeyDictionary()  # label store -> its Coverage, for the progress line


def _progress_line(elapsed, seconds, store, lstore):
    n = lstore.n
    share = f"{lstore.detected / n:.0%}" if n else "-"
    line = (f"{elapsed:5.0f} s of {seconds:.0f} s ({max(0.0, seconds - elapsed):.0f} s left): "
            f"hand in {share} of frames, EMG {store.n} samples, {store.packets_lost} lost, "
            f"camera {n / elapsed if elapsed > 0 else 0:.1f} fps")
    if not lstore.detected:
        return line + "; coverage -"
    # counted as the frames arrive: each line reads only the frames new since the last
    cov = _COVERAGE.setdefault(lstore, Coverage()).update(lstore)
    low = ", ".join(f"{name} {s:.0%}" for name, s in cov.lowest(3))
    return line + f"; coverage {cov.total():.0%}" + (f", move more: {low}" if low else "")
