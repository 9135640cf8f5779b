"""A recording session (``trr-export record``): armband EMG + camera angle labels -> one FIF.

Contract
--------
Before anything is written the session passes its pre-flight (:mod:`export.labels.preflight`):
the output is writable, the camera delivers a frame, the hand model runs on it, the disk has
room for the planned minutes and the source delivers samples; a failure is one line with the
fix and leaves nothing behind.  What the checks opened (the streaming source, a device camera,
the model) the session goes on with.

:func:`record` reads EMG through the daemon's own sources (:func:`edge.endpoints.build.open_source`)
in the calling thread and camera frames (+ MediaPipe) in a thread of their own
(:mod:`export.labels.labelling`), so labelling never holds up the EMG.  Everything is put on
one clock, the host's ``time.monotonic()``: each EMG chunk is stamped when it arrives and its
samples' times are fitted from the sample count (:mod:`export.labels.clock`); a camera frame
carries the time of its capture, a video file's frame ``t`` is labelled at the first EMG
sample's time + ``t`` (the session's clock starts at its first sample).

Length: ``minutes`` of EMG, counted in samples at the source's rate from the first one (the
samples filled in for lost packets and reconnects count), so a session of ``minutes`` holds
that many minutes whatever the source's start-up took (two minutes synchronise).  The EMG
is cut at that count when written (the last chunk read goes beyond it; ``session.json``'s
``emg.samples_cut`` says by how much).  A video file shorter than that ends the session with
it, unless ``loop`` plays it again (its times going on): the EMG ends at the video's end,
also when its header gives no length and the end is found only by labelling (the EMG
beyond is cut: it would hold no label).  A video labelled slower than real time falls
behind, never skips a frame: when the EMG is complete the rest of the video up to the EMG's
end is labelled (a progress line says how much; the live view's stage says so), so no tail
of the recording is lost to the model's speed; ``session.json`` says how far behind it fell
(``labelling.max_lag_s``).  Elapsed and time left (the progress line, the live view) are the
EMG's own time, its samples / fs, by which the session ends.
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

Endings (:class:`SessionResult`): ``complete`` (the minutes of EMG are in, the video or a
finite source ended; exit 0), ``interrupted`` (SIGINT, 130), ``terminated`` (SIGTERM, 143),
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

from .coverage import Coverage
from .labelling import CameraLabels, LabelThread
from .preflight import exit_hint, preflight
from .preview import Preview, RecordView
from .session_writer import (
    EXIT_CODES,
    check_session_dir,
    planned_samples,
    remove_old_session,
    session_info,
    write_session,
)
from .stores import EmgStore, LabelStore
from .stream import FORMAT as STREAM_FORMAT
from .stream import (
    PARTIAL_DIR,
    SessionStream,
    disk_full_message,
    final_bytes,
    is_disk_full,
    stream_bytes,
)
from .teleop import open_teleop

log = logging.getLogger(__name__)

PROGRESS_EVERY_S = 5.0
DROP_LIMIT_S = 10.0
#: Seconds the source has, in the pre-flight, to deliver its first samples.
FIRST_SAMPLES_S = 5.0
#: Labelling more than this far behind when the EMG is complete is said in a progress line.
BEHIND_SAID_S = 1.0
#: The live view's stage while a video is labelled after the EMG is complete.
LABELLING_STAGE = "labelling the rest of the video"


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
           camera_timeout_s=2.0, install_signals=True, view=None, stream_every_s=1.0,
           loop=False, first_samples_s=FIRST_SAMPLES_S, check_source=None, side=None):
    """Record a session into the directory ``out`` (see the module docstring).

    Parameters
    ----------
    minutes : float
        Minutes of EMG to record, counted from the first sample.
    source : str or edge.sources.Source
        A source string (``mindrove``, ``playback:FILE.csv``, ``synthetic``, ``replay:F``) or
        a source object.
    camera : int, str or Path
        A camera device (``0``) or a video file; ignored when ``labels`` is given.
    loop : bool
        A video file shorter than the session starts again (its times going on); refused for
        a device.
    labels : object with ``frames(start, stop)``, optional
        Another label source, e.g. :class:`~export.labels.labelling.PacedAngles` (tests,
        labels from elsewhere); its times are relative to the first EMG sample.
    tracker, capture : optional
        Stand-ins for the hand model and OpenCV's capture (see
        :class:`~export.labels.labelling.CameraLabels`).
    drop_limit_s : float
        EMG silence that ends the session (a shorter one is reconnected through).
    first_samples_s : float
        Seconds the source has, in the pre-flight, to deliver its first samples.
    view : str, int or None
        ``"[HOST:]PORT"``: serve the live view (:mod:`edge.view`) of the session: the camera's
        image with the hand's landmarks, its hand, the counters and the joints' coverage
        (:class:`~export.labels.preview.RecordView`; this session runs no model).
    stream_every_s : float
        How often what was recorded is written to ``out/partial/`` (see
        :mod:`export.labels.stream`): at most this much (and the chunk being written) is lost
        to a crash.
    check_source : callable, optional
        ``check_source(source)`` once the pre-flight passed, before anything is recorded: the
        caller's own check of the armband (``session --init``: the init run's channels and
        rate); a :class:`UserError` there ends the session as a failed pre-flight check does.
    side : HandSide, optional
        The hand the camera must see (``--arm``, ``--mirror``, ``--camera-mirrored``:
        :class:`~export.labels.hands.HandSide`; the command line always gives one): a hand of
        the other side counts as no hand.  Written to ``session.json`` as ``side`` with the
        counts of frames accepted, refused and without a hand (None: any hand is taken).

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
    teleop, sink = open_teleop(hand, cfg)
    checked = preflight(out, seconds, src, source_text, camera, labels, tracker, capture,
                        loop=loop, camera_timeout_s=camera_timeout_s,
                        timeout_s=first_samples_s, progress=progress, side=side)
    labels = checked.labels
    pv = server = rv = stream = None
    try:
        if check_source is not None:
            check_source(src)
        # what opens from here to the session's start is closed again by anything that ends
        # it (a user error, Ctrl-C, a bug): the source, the camera and the model with
        # checked.close(), and no partial/ is left to refuse the next try
        target = seconds
        if checked.video_s is not None and checked.video_s < seconds:
            target = checked.video_s
            progress(f"the video is {target:.1f} s long: the session records {target:.1f} s "
                     "of EMG (--loop plays it again)")
        pv = Preview(preview, progress)
        store = EmgStore(src.n_channels, src.fs, getattr(src, "package_modulo", 256),
                         capacity=int((seconds + 30) * src.fs))
        lstore = LabelStore()
        info = session_info(src, source_text, labels, camera, hand, cfg)
        # --- live view: built in the view's threads from the stores; the EMG loop does nothing
        if view is not None:
            rv = RecordView(store, lstore, source_text, teleop, target, pv)
            server = ViewServer(view, rv, where="--view", trace=rv.trace,
                                image=rv.image if isinstance(labels, CameraLabels) else None
                                ).start()
        # --- end live view
        if force:
            remove_old_session(out)  # before anything new is written: never two sessions mixed
        info["seconds"] = target
        info["side"] = _side_doc(side, labels)
        stream = SessionStream(Path(out) / PARTIAL_DIR, {"format": STREAM_FORMAT, **info},
                               store, lstore, teleop, stream_every_s, src).open()
        start_mono, start_unix = time.monotonic(), time.time()
        info.update(start_monotonic=start_mono, start_unix=start_unix)
        for chunk, t_arr, ts, pk in checked.first:  # the pre-flight's samples are the first
            store.add(chunk, t_arr, ts, pk)
        stream.begin(start_mono, start_unix)
    except BaseException:
        checked.close()
        if pv is not None:
            pv.close()
        if server is not None:  # live view
            server.close()
        if stream is not None:  # the session did not begin: its partial/ goes
            if stream.is_alive():
                stream.close()
            stream.remove()
        raise
    signals = _Signals(install_signals)
    status, message = "complete", ""
    lt = None
    n_keep = None  # the planned samples, once the EMG loop knows them: the EMG is cut there
    try:
        if sink is not None:
            sink.open()
        lt = LabelThread(labels, lstore, checked.origin, teleop, pv)
        lt.start()
        status, message, until, n_keep = _emg_loop(
            src, store, lstore, lt, signals, cfg, start_mono, target, drop_limit_s, progress,
            progress_every_s, stream, checked.origin, target < seconds)
        if until is not None:
            status, message = _finish_labels(lt, src, until, signals, status, message,
                                             progress, progress_every_s, stream, rv)
            n_keep, message = _video_end(lt, checked.origin, src.fs, n_keep, status, message)
    except Exception as exc:
        # a bug or a user error mid-session: keep what was recorded, then report it
        status, message = "fault", f"{exc}"
        if not isinstance(exc, UserError):
            log.error("recording failed", exc_info=True)
        if lt is None:
            checked.close()
            _close(src, lt, sink, pv, signals)
            stream.close()
            stream.remove()  # the session did not begin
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
                                    f"({message or 'the session ended'}); {exit_hint(src)}")
    info["source_dropped"] = int(getattr(src, "dropped", 0))
    info["targets"] = teleop.targets if teleop is not None else None
    info["labelling"] = _labelling_doc(lt, labels)
    info["side"] = _side_doc(side, labels)
    partial = Path(out) / PARTIAL_DIR
    then = (f"run 'trr-export recover --input {partial} --out DIR' to write the session from what "
            "reached the disk")
    summary = write_session(out, store, lstore, info, status, message, progress, then=then,
                            n_samples=n_keep, extra={"side": info["side"]})
    stream.remove()  # the session's files hold everything it streamed
    return SessionResult(status, message, out, summary)


def _side_doc(side, labels):
    """session.json's ``side``: which hand the camera watched (so a training knows the labels
    came mirrored) and, for a camera, how many frames were accepted, refused, without a hand;
    None when no side was given (any hand the model found was taken)."""
    if side is None:
        return None
    doc = side.as_dict()
    tracker = getattr(labels, "tracker", None)
    if hasattr(tracker, "refused_doc"):
        doc.update(tracker.refused_doc())
    return doc


def _labelling_doc(lt, labels):
    """How the labelling kept up, for session.json's top-level ``labelling``."""
    if lt is None:
        return {}
    doc = {"frames_labelled": lt.labelled, "max_lag_s": round(lt.max_lag_s, 3)}
    cam = getattr(labels, "camera", None)
    if cam is not None and cam.is_file:
        doc["video_fps"] = cam.fps
        doc["video_passes"] = cam.passes + 1
    if lt.first_wall is not None and lt.last_wall > lt.first_wall:
        doc["labelled_fps"] = round((lt.labelled - 1) / (lt.last_wall - lt.first_wall), 2)
    doc["labelled_after_recording_s"] = round(lt.after_s, 1)
    return doc


def _finish_labels(lt, src, until, signals, status, message, progress, every, stream=None,
                   view=None):
    """The EMG is complete: a video file is labelled up to its end (``until``); a camera or
    other labels stop now.  Returns the session's (status, message); the stream failing
    meanwhile (a full disk) ends it as in the EMG loop.  ``view``: the live view
    (:class:`~export.labels.preview.RecordView`), told the stage."""
    lt.until = until
    if getattr(lt.labels, "kind", None) != "file" or lt.done.is_set():
        return status, message
    lt.teleop_off.set()  # a teleoperated hand does not replay the video labelled from now on
    if view is not None:  # live view
        view.stage = LABELLING_STAGE
    t0 = time.monotonic()
    last = lt.last_t if lt.last_t is not None else lt.start_t
    behind = until - last
    if behind > BEHIND_SAID_S:
        try:
            src.stop()  # the EMG is complete: the armband need not stream meanwhile
        except Exception as exc:  # noqa: BLE001 - stopping must finish
            log.warning("stopping the EMG source: %s", exc)
        rate = (lt.labelled - 1) / (lt.last_wall - lt.first_wall) if (
            lt.first_wall is not None and lt.last_wall > lt.first_wall) else 0.0
        fps = getattr(lt.labels.camera, "fps", 0.0) or 0.0
        eta = f", about {behind * fps / rate:.0f} s at {rate:.1f} frames/s" if (
            rate > 0 and fps > 0) else ""
        progress(f"labelling the last {behind:.0f} s of video after the recording (the hand "
                 f"model is slower than the video here{eta})")
    next_progress = t0 + every
    while not lt.done.wait(0.05):
        if signals.received is not None:
            name = "SIGINT" if signals.received == signal.SIGINT else "SIGTERM"
            left = until - (lt.last_t if lt.last_t is not None else lt.start_t)
            lt.after_s = time.monotonic() - t0
            return (("interrupted" if name == "SIGINT" else "terminated"),
                    f"stopped by {name} with the last {left:.0f} s of video not labelled")
        if stream is not None and stream.error is not None:
            lt.after_s = time.monotonic() - t0
            return "fault", _stream_failed(stream, 0.0)
        if time.monotonic() >= next_progress:
            next_progress += every
            left = until - (lt.last_t if lt.last_t is not None else lt.start_t)
            progress(f"labelling: {max(0.0, left):.0f} s of video left")
    lt.after_s = time.monotonic() - t0
    if lt.error is not None:
        return "fault", f"{lt.error}"
    return status, message


def _video_end(lt, origin, fs, n_keep, status, message):
    """A video whose length its header did not give may end before the planned EMG: the EMG
    is cut at the video's end (it would hold no label) -> (samples to keep, message)."""
    end = getattr(lt.labels, "video_end", None)
    if n_keep is None or not lt.ended or end is None:
        return n_keep, message
    n_video = planned_samples((end - origin) / 60.0, fs)
    if n_video >= n_keep:
        return n_keep, message
    if status == "complete":
        message = f"the video ended after {n_video / fs:.1f} s"
    return n_video, message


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
              every, stream, origin, video_ends=False):
    """Until ``seconds`` of EMG are in (by sample count) -> (status, message, until, need):
    ``until`` the session-clock time to label a video up to, None when the session ended
    otherwise; ``need`` the planned samples (the reconnects' filled ones counted), at which
    the EMG is cut (the last chunk goes beyond)."""
    stall_s = cfg.stream.stall_ms / 1000.0
    delay = cfg.stream.reconnect_min_s
    last_data = time.monotonic()
    next_reconnect = last_data + stall_s
    next_progress = start + every
    reconnects = 0
    fs = float(src.fs)
    need = planned_samples(seconds / 60.0, fs)
    gap_from = None  # arrival of the last chunk before a reconnect
    video_ended = False  # the label thread read the video's end
    while True:
        if signals.received is not None:
            name = "SIGINT" if signals.received == signal.SIGINT else "SIGTERM"
            return (("interrupted" if name == "SIGINT" else "terminated"),
                    f"stopped by {name}", None, need)
        if stream.error is not None:
            return "fault", _stream_failed(stream, seconds), None, need
        if lt.done.is_set() and not video_ended:
            if lt.error is not None:
                return "fault", f"{lt.error}", None, need
            end = getattr(lt.labels, "video_end", None)
            if not lt.ended or end is None:
                return "complete", "the labels ended", None, need
            # the video is over: the EMG goes on to the video's end, then the session ends
            video_ended = True
            need = min(need, planned_samples((end - origin) / 60.0, fs))
        if store.n + store.gap_samples >= need:
            done = (f"the video ended after {need / fs:.1f} s" if video_ends or video_ended
                    else f"{seconds / 60:g} minutes recorded")
            # a video is labelled up to the EMG's end (labelling may be behind)
            return "complete", done, origin + need / fs, need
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
            if gap_from is not None:
                # the samples of the silence are filled in at the end: they count now
                store.gap_samples += max(0, int(round((t_arr - chunk.shape[1] / fs - gap_from)
                                                      * fs)))
                gap_from = None
            store.add(chunk, t_arr, ts, pk)
            last_data, delay = t_arr, cfg.stream.reconnect_min_s
            next_reconnect = t_arr + stall_s
        elif src.finished:
            return "complete", "the EMG source ended", None, need
        elif t_arr - last_data > drop_limit_s:
            why = f" ({err})" if err is not None else ""
            return "fault", (f"no EMG for {t_arr - last_data:.1f} s{why}: the armband dropped; "
                             f"{exit_hint(src)}"), None, need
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
            if gap_from is None:
                gap_from = last_data
            next_reconnect = time.monotonic() + delay
            delay = min(delay * 2, cfg.stream.reconnect_max_s)
        if err is not None:
            time.sleep(0.01)  # a failing read must not spin
        if t_arr >= next_progress:
            next_progress += every
            # the EMG's own time (samples / fs), by which the session ends
            progress(_progress_line(store.seconds(), need / fs, store, lstore))


def _stream_failed(stream, seconds):
    """The line of a stream that could not be written; ``seconds`` the session's planned
    EMG (0 once it is complete: only the final files are still to come)."""
    exc = stream.error
    store, lstore = stream.store, stream.lstore
    partial = stream.directory
    if not is_disk_full(exc):
        return f"cannot stream the session to {partial}: {exc.strerror or exc}"
    # what the whole session would still need: the rest of its stream and its final files
    done = store.seconds()
    left = max(0.0, seconds - done)
    fs, ch = store.fs, store.n_channels
    frame_rate = lstore.n / max(1e-3, done)
    total = max(seconds, done)
    need = (final_bytes(int(fs * total), ch, int(frame_rate * total))
            + stream_bytes(int(left * fs), ch, int(left * frame_rate)))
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
