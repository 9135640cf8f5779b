"""A recording session (``trr-export record``): armband EMG + camera angle labels -> one FIF.

Contract
--------
:func:`record` reads EMG through the daemon's own sources (:func:`edge.sources.open_source`)
in the calling thread and camera frames (+ MediaPipe) in a thread of their own, so labelling
never holds up the EMG.  Everything is put on one clock, the host's ``time.monotonic()``:

- **EMG**: every chunk is stamped when it arrives.  The sample times are reconstructed from
  the sample count: a least-squares line ``arrival = a + b * N`` through (samples received
  so far, arrival time) of every chunk, refitted once without the chunks more than
  ``max(1 ms, 4 × 1.4826 × MAD)`` above or below it (a late chunk, e.g. a Wi-Fi burst, pulls
  no sample), with one slope ``b`` (seconds per sample, so the armband's drift against the
  host is measured) and one intercept per *segment* (a segment ends at a reconnect).  Sample
  ``g`` is at ``a + b * (g + 1)``: when it would have arrived, i.e. its sampling time plus the
  mean transport latency, a constant that the synchronisation below removes with the rest of
  the label delay.  Samples lost inside a segment (package-number jumps of the armband or
  the playback board) are inserted by linear interpolation and annotated
  ``BAD_packet_loss``; the samples missing between two segments (the time of a reconnect)
  likewise, annotated ``BAD_emg_gap``.  The SDK's time stamps and package numbers of every
  sample are kept in ``emg_clock.npz`` (NaN where a sample was inserted or the source has
  none).
- **Camera**: a device's frames carry the monotonic time of their capture; a *video file*
  is paced in real time from its own frame times, frame ``t`` at ``session start + t`` (the
  clip's t=0 is the session start), so a session from a file behaves as one from a camera.
  Every frame of a file is labelled (none is skipped); a live camera hands over the newest.
- **Angles**: :func:`~export.labels.hands.landmarks_to_angles` per frame, then resampled
  onto the EMG sample times by linear interpolation between the frames with a hand.  Where no
  hand was seen for more than :data:`MAX_GAP_S` (200 ms: between two frames with a hand, or
  from the start / to the end of the recording), the samples in between are annotated
  ``BAD_no_hand``; they hold the interpolated (or, at the ends, the nearest) angles, so the
  FIF has no NaN (synchronisation needs finite angles; training leaves BAD_* spans out).
  With no hand at all the angles are 180° (open hand) and the whole recording is BAD_no_hand.

Synchronisation (:mod:`export.labels.sync`) runs at the end on recordings of two minutes or
more; when its estimate is confident the angles in ``recording.fif`` are the shifted ones
(``BAD_sync`` where a label was held, the ``BAD_no_hand`` spans moved with the labels).  The
unshifted labels stay in ``landmarks.npz`` (per frame, on the host clock) and the report in
``session.json``; a shorter recording is written unsynchronised and the report says why.

Streamed as it arrives: the EMG loop only appends to its in-memory stores; a thread of
:class:`~export.labels.stream.SessionStream` copies what is new into ``partial/`` of the
session directory every ``stream_every_s`` (1 s), in fsync'd chunks (samples, arrival points,
SDK stamps, filled spans, labelled frames), so a crash (SIGKILL, power cut) loses at most
about a second: ``trr-export recover`` (:mod:`export.labels.recover`) writes the session from
it.  The disk never holds up the EMG: a slow one makes chunks late (the stores keep
everything), a full one ends the session (``fault``) with what was streamed kept.

Outputs in the session directory, each written under a temporary name in
``.writing-<pid>/``, fsync'd and renamed into place (``session.json`` last), so a half-written
file is never left under its final name; then ``partial/`` is removed.  A write that fails
(a full disk: the line says how much space is needed there) leaves ``partial/`` for
``trr-export recover``.  ``force`` removes the old session's files and ``partial/`` before
anything new is written.  The outputs: ``recording.fif`` (EMG-FK layout, read back by
:func:`edge.recordings.read_recording`), ``landmarks.npz`` (``t`` host seconds from the
recording start = the time of FIF sample 0, ``sample`` the FIF sample position of each
frame, ``landmarks`` (n, 21, 3) world metres NaN without a hand, ``angles`` (n, 15) NaN
without a hand, ``detected``), ``emg_clock.npz`` (``arrival_t``, ``arrival_n``,
``arrival_segment``, ``sdk_timestamp``, ``package``) and ``session.json`` (devices, clock,
packet loss, detection rate, fps, duration, the sync report, how the session ended).

Teleoperation (``hand``): each frame's angles go through an :class:`edge.guard.Guard` (limits
0–180°, the interior angles' whole range; the daemon's speed limit ``guard.max_speed_dps``;
safe pose 180°) to the hand sink, as predictions do in the daemon.  A frame without a hand
sends nothing: the hand holds its last pose, and the sink's writer thread sends the safe pose
once no target came for ``guard.safe_after_ms`` (250 ms).

Endings (:class:`SessionResult`): ``complete`` (duration reached, the video or a finite
source ended; exit 0), ``interrupted`` (SIGINT, 130), ``terminated`` (SIGTERM, 143),
``fault`` (the camera stalled or failed, no EMG for ``drop_limit_s``, the stream could not
be written, or the session ended without one EMG sample; 1).  Each one writes everything
recorded so far first.  A shorter EMG silence is handled as the daemon
does: after ``stream.stall_ms`` the source reconnects with back-off and recording goes on.
"""

import json
import logging
import math
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import UserError
from edge.synthetic import JOINT_NAMES

from .hands import N_LANDMARKS, landmarks_to_angles
from .stream import FORMAT as STREAM_FORMAT
from .stream import (
    PARTIAL_DIR,
    SessionStream,
    disk_full_message,
    final_bytes,
    fsync_dir,
    is_disk_full,
)

log = logging.getLogger(__name__)

FS = 500.0
MAX_GAP_S = 0.2
BAD_NO_HAND = "BAD_no_hand"
BAD_PACKET_LOSS = "BAD_packet_loss"
BAD_EMG_GAP = "BAD_emg_gap"
PROGRESS_EVERY_S = 5.0
DROP_LIMIT_S = 10.0
SAFE_POSE_DEG = 180.0
LIMITS_DEG = (0.0, 180.0)
SESSION_FILES = ("recording.fif", "landmarks.npz", "emg_clock.npz", "session.json")
STAGING_PREFIX = ".writing-"
EXIT_CODES = {"complete": 0, "interrupted": 130, "terminated": 143, "fault": 1}
N_JOINTS = len(JOINT_NAMES)


# --------------------------------------------------------------------------- growable buffers


class _Rows:
    """Rows appended to preallocated arrays that double when full (bounded, amortised)."""

    def __init__(self, shapes, capacity=1024):
        self.n = 0
        self._shapes = shapes
        self._arrays = {k: np.full((capacity, *s), np.nan) for k, s in shapes.items()}

    def _grow(self, need):
        cap = len(next(iter(self._arrays.values())))
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for k, a in self._arrays.items():
            b = np.full((new, *a.shape[1:]), np.nan)
            b[: self.n] = a[: self.n]
            self._arrays[k] = b

    def add(self, **values):
        k0 = next(iter(values))
        m = len(values[k0])
        self._grow(self.n + m)
        for k, v in values.items():
            self._arrays[k][self.n : self.n + m] = v
        self.n += m

    def __getitem__(self, key):
        return self._arrays[key][: self.n]


# --------------------------------------------------------------------------- EMG


@dataclass
class ClockFit:
    """``arrival = intercepts[segment] + seconds_per_sample * N`` (see the module docstring)."""

    seconds_per_sample: float
    intercepts: list
    residual_std_ms: float
    residual_max_ms: float
    points: int
    outliers: int

    def to_dict(self, fs):
        return {"method": "least squares of chunk arrival time on samples received, shared "
                          "slope, one intercept per segment, refitted without outliers",
                "seconds_per_sample": self.seconds_per_sample,
                "rate_hz": 1.0 / self.seconds_per_sample,
                "drift_ppm": (self.seconds_per_sample * fs - 1.0) * 1e6,
                "intercepts": self.intercepts, "residual_std_ms": self.residual_std_ms,
                "residual_max_ms": self.residual_max_ms, "points": self.points,
                "outliers": self.outliers}


def fit_clock(n, t, segment, fs=FS):
    """Fit ``t = a[segment] + b * n`` (shared slope) -> ``(ClockFit, {segment: a})``.

    ``n`` is the running sample count at the end of each chunk, ``t`` its arrival time.
    """
    n, t, segment = (np.asarray(x, dtype=float) for x in (n, t, segment))
    seg_ids = np.unique(segment).astype(int)
    keep = np.ones(len(n), bool)
    b = 1.0 / fs
    for _ in range(2):
        nn, tt = np.empty(0), np.empty(0)
        for s in seg_ids:
            m = keep & (segment == s)
            if m.sum() >= 2:
                nn = np.concatenate([nn, n[m] - n[m].mean()])
                tt = np.concatenate([tt, t[m] - t[m].mean()])
        den = float(nn @ nn)
        # fewer than two chunks per segment: the nominal rate is all there is to go on
        b = float(nn @ tt / den) if den > 0 and len(nn) >= 4 else 1.0 / fs
        a = {}
        for s in seg_ids:
            m = keep & (segment == s)
            m = m if m.any() else segment == s
            a[s] = float(np.mean(t[m] - b * n[m]))
        res = t - np.array([a[int(s)] for s in segment]) - b * n
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep])))) if keep.any() else 0
        keep = np.abs(res) <= max(1e-3, 4 * 1.4826 * mad)
    used = res[keep] if keep.any() else res
    return ClockFit(b, [a[int(s)] for s in seg_ids], float(used.std() * 1e3),
                    float(np.abs(used).max() * 1e3) if len(used) else 0.0, int(len(n)),
                    int((~keep).sum())), a


class EmgStore:
    """EMG chunks as they arrive: samples, arrival points, SDK stamps, inserted spans."""

    def __init__(self, n_channels, fs, package_modulo=256, capacity=1 << 16):
        self.fs = fs
        self.n_channels = n_channels
        self.package_modulo = package_modulo
        self.samples = _Rows({"emg": (n_channels,), "sdk_t": (), "pkg": ()}, capacity)
        self.arrivals = _Rows({"n": (), "t": (), "seg": ()}, 4096)
        self.segment = 0
        self.segment_start = [0]
        self.lost_spans = []  # (start, stop) sample indices inserted for lost packets
        self.packets_lost = 0
        self._last_pkg = None

    @property
    def n(self):
        return self.samples.n

    def new_segment(self):
        """The stream restarted (a reconnect): the next chunk does not follow the last."""
        if self.arrivals.n and self.arrivals["seg"][-1] == self.segment:
            self.segment += 1
            self.segment_start.append(self.n)
        self._last_pkg = None

    def add(self, chunk, t_arrival, timestamps=None, packages=None):
        chunk = np.asarray(chunk, dtype=float)
        m = chunk.shape[1]
        sdk_t = np.full(m, np.nan) if timestamps is None else np.asarray(timestamps, float)
        pkg = np.full(m, np.nan) if packages is None else np.asarray(packages, float)
        if packages is not None:
            p = pkg.astype(np.int64)
            seq = p if self._last_pkg is None else np.concatenate([[self._last_pkg], p])
            steps = np.mod(np.diff(seq), self.package_modulo)
            # lost before sample i of this chunk (steps[i - 1] when there was no previous)
            lost = np.where(steps == 0, 0, steps - 1)
            if self._last_pkg is None:
                lost = np.concatenate([[0], lost])
            self._last_pkg = int(p[-1])
            at = np.flatnonzero(lost)
            for i in at[::-1]:
                k = int(lost[i])
                prev = chunk[:, i - 1] if i > 0 else (self.samples["emg"][-1] if self.n
                                                      else chunk[:, 0])
                # linear interpolation across the lost samples (the EMG there is invented)
                w = np.arange(1, k + 1) / (k + 1)
                fill = prev[:, None] + (chunk[:, i] - prev)[:, None] * w
                chunk = np.concatenate([chunk[:, :i], fill, chunk[:, i:]], axis=1)
                sdk_t = np.concatenate([sdk_t[:i], np.full(k, np.nan), sdk_t[i:]])
                pkg = np.concatenate([pkg[:i], np.full(k, np.nan), pkg[i:]])
            if len(at):
                offset = 0
                for i in at:
                    start = self.n + int(i) + offset
                    self.lost_spans.append((start, start + int(lost[i])))
                    offset += int(lost[i])
                self.packets_lost += int(lost.sum())
                log.warning("%d EMG sample(s) lost (package numbers jumped); filled by "
                            "interpolation and annotated %s", int(lost.sum()), BAD_PACKET_LOSS)
        self.samples.add(emg=chunk.T, sdk_t=sdk_t, pkg=pkg)
        self.arrivals.add(n=[self.n], t=[t_arrival], seg=[self.segment])


def assemble_emg(store):
    """The EMG on one sample grid: ``(emg, sample_times, fit, spans, sdk_t, pkg)``.

    Between segments the samples missing for the time of the reconnect are inserted by
    linear interpolation; ``spans`` lists ``(start, stop, description)`` of inserted samples.
    """
    emg = store.samples["emg"].T.copy()
    sdk_t, pkg = store.samples["sdk_t"].copy(), store.samples["pkg"].copy()
    fit, a = fit_clock(store.arrivals["n"], store.arrivals["t"], store.arrivals["seg"],
                       store.fs)
    b = fit.seconds_per_sample
    spans = [(s, e, BAD_PACKET_LOSS) for s, e in store.lost_spans]
    seg_ids = sorted(a)
    inserted = 0
    for s_prev, s in zip(seg_ids[:-1], seg_ids[1:], strict=True):
        # the same sample index is a_s - a_prev later in segment s: that many samples' time
        missing = int(round((a[s] - a[s_prev]) / b))
        if missing <= 0:
            continue
        at = store.segment_start[s] + inserted
        prev = emg[:, at - 1] if at > 0 else emg[:, at]
        nxt = emg[:, at] if at < emg.shape[1] else prev
        w = np.arange(1, missing + 1) / (missing + 1)
        fill = prev[:, None] + (nxt - prev)[:, None] * w
        emg = np.concatenate([emg[:, :at], fill, emg[:, at:]], axis=1)
        sdk_t = np.concatenate([sdk_t[:at], np.full(missing, np.nan), sdk_t[at:]])
        pkg = np.concatenate([pkg[:at], np.full(missing, np.nan), pkg[at:]])
        spans = [(x + missing if x >= at else x, y + missing if x >= at else y, d)
                 for x, y, d in spans]
        spans.append((at, at + missing, BAD_EMG_GAP))
        inserted += missing
    first = a[seg_ids[0]]
    times = first + b * (np.arange(emg.shape[1]) + 1)
    return emg, times, fit, sorted(spans), sdk_t, pkg


# --------------------------------------------------------------------------- labels


def resample_angles(frame_t, angles, detected, sample_t, max_gap_s=MAX_GAP_S):
    """Angles ``(15, n)`` at ``sample_t`` and the no-hand spans ``[(start, stop)]`` (samples).

    Linear interpolation between the frames with a hand (held at the ends); a stretch of more
    than ``max_gap_s`` without a hand (between two detections, or from the first / to the
    last sample) is a span: the samples strictly between the two detections (1 µs of
    tolerance for the rounding of frame times).
    """
    n = len(sample_t)
    # "more than 200 ms": a gap of exactly 200 ms (one lost frame at 10 fps) is short, also
    # when the frame times' rounding makes it 200.0000001 ms
    max_gap_s = max_gap_s + 1e-6
    det = np.flatnonzero(detected)
    if len(det) == 0:
        return np.full((N_JOINTS, n), SAFE_POSE_DEG), [(0, n)] if n else []
    td, ad = frame_t[det], angles[det]
    out = np.vstack([np.interp(sample_t, td, ad[:, j]) for j in range(N_JOINTS)])
    edges = []
    if n and td[0] - sample_t[0] > max_gap_s:
        edges.append((0, int(np.searchsorted(sample_t, td[0], "left"))))
    big = np.flatnonzero(np.diff(td) > max_gap_s)
    for k in big:
        edges.append((int(np.searchsorted(sample_t, td[k], "right")),
                      int(np.searchsorted(sample_t, td[k + 1], "left"))))
    if n and sample_t[-1] - td[-1] > max_gap_s:
        edges.append((int(np.searchsorted(sample_t, td[-1], "right")), n))
    return out, [(s, e) for s, e in edges if e > s]


class LabelStore:
    """Frames as they are labelled: host time, landmarks (NaN without a hand), angles."""

    def __init__(self, capacity=4096):
        self.rows = _Rows({"t": (), "lm": (N_LANDMARKS, 3), "ang": (N_JOINTS,)}, capacity)
        self.detected = 0
        self._lock = threading.Lock()

    def add(self, t, landmarks, angles):
        with self._lock:
            self.rows.add(t=[t], lm=[landmarks], ang=[angles])
            self.detected += bool(np.isfinite(angles).all())

    def snapshot(self):
        with self._lock:
            return (self.rows["t"].copy(), self.rows["lm"].copy(), self.rows["ang"].copy())

    @property
    def n(self):
        return self.rows.n


@dataclass
class LabelFrame:
    """One labelled frame: host monotonic time, landmarks (21, 3) or None, angles (15,)."""

    t: float
    landmarks: object
    angles: np.ndarray
    image: object = None


class CameraLabels:
    """Frames of a :class:`~export.labels.camera.Camera` through a hand tracker.

    ``tracker`` has ``world_landmarks(rgb) -> (21, 3) or None`` and ``close()``; default a
    :class:`~export.labels.hands.HandTracker` in video mode, made in the labelling thread.
    """

    def __init__(self, camera, tracker=None):
        self.camera = camera
        self.tracker = tracker
        self.kind = "file" if camera.is_file else "device"

    def frames(self, start, stop):
        from .hands import HandTracker

        tracker = self.tracker if self.tracker is not None else HandTracker(
            static_image_mode=False)
        try:
            with self.camera as cam:
                while not stop.is_set():
                    frame = cam.read()
                    if frame is None:
                        return
                    if cam.is_file:
                        t = start + frame.t
                        # real-time pacing: the clip's t=0 is the session start
                        if stop.wait(max(0.0, t - time.monotonic())):
                            return
                    else:
                        t = frame.t
                    rgb = np.ascontiguousarray(frame.image[..., ::-1])
                    lm = tracker.world_landmarks(rgb)
                    ang = (np.full(N_JOINTS, np.nan) if lm is None
                           else landmarks_to_angles(lm))
                    yield LabelFrame(t, lm, ang, frame.image)
        finally:
            tracker.close()


class PacedAngles:
    """Angle labels from elsewhere (another labeller, a recording's angles), paced in real
    time: frame ``i`` is delivered at ``session start + t[i]``; NaN angles are frames
    without a hand.  For tests and for labels that do not come from this camera."""

    kind = "labels"

    def __init__(self, t, angles):
        self.t = np.asarray(t, dtype=float)
        self.angles = np.asarray(angles, dtype=float).reshape(len(self.t), N_JOINTS)

    def frames(self, start, stop):
        for t, ang in zip(self.t, self.angles, strict=True):
            if stop.wait(max(0.0, start + t - time.monotonic())):
                return
            yield LabelFrame(start + t, None, ang)


class Teleop:
    """Guarded camera angles to a hand sink (see the module docstring)."""

    def __init__(self, sink, guard):
        self.sink, self.guard = sink, guard
        self.targets = 0
        self.safe_poses = 0

    def update(self, t, angles):
        if np.isfinite(angles).all():
            guarded = self.guard.apply(angles, t)
            self.sink.write(self.targets, guarded)
            self.targets += 1
        elif self.guard.safe_pose_due(t):
            # the sink's writer has gone safe by itself by now; the guard starts from there
            self.safe_poses += 1


class Preview:
    """The camera image with the hand status, in a window, when a display exists."""

    def __init__(self, enabled, progress):
        self.on = False
        if not enabled:
            return
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            progress("no display: preview off")
            return
        from .camera import import_cv2

        self.cv2 = import_cv2()
        self.on = True

    def show(self, image, detected):
        if not self.on or image is None:
            return
        cv2 = self.cv2
        img = image.copy()
        cv2.putText(img, "hand" if detected else "no hand", (10, 30),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 0) if detected else (0, 0, 255), 2)
        cv2.imshow("trr-export record", img)
        cv2.waitKey(1)

    def close(self):
        if self.on:
            self.cv2.destroyAllWindows()


class LabelThread(threading.Thread):
    """Runs a label source's frames into a :class:`LabelStore` (and the hand, the preview)."""

    def __init__(self, labels, store, start_t, teleop=None, preview=None):
        super().__init__(name="record-labels", daemon=True)
        self.labels, self.store, self.start_t = labels, store, start_t
        self.teleop, self.preview = teleop, preview
        self.stop_event = threading.Event()
        self.done = threading.Event()
        self.error = None
        self.ended = False

    def run(self):
        try:
            for f in self.labels.frames(self.start_t, self.stop_event):
                lm = np.full((N_LANDMARKS, 3), np.nan) if f.landmarks is None else f.landmarks
                self.store.add(f.t, lm, f.angles)
                if self.teleop is not None:
                    self.teleop.update(f.t, f.angles)
                if self.preview is not None:
                    self.preview.show(f.image, bool(np.isfinite(f.angles).all()))
            self.ended = not self.stop_event.is_set()
        except Exception as exc:  # noqa: BLE001 - reported by the session, which ends
            self.error = exc
            if not isinstance(exc, UserError):
                log.error("labelling failed", exc_info=True)
        finally:
            self.done.set()


# --------------------------------------------------------------------------- the session


@dataclass
class SessionResult:
    status: str
    message: str
    out: Path
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self):
        return EXIT_CODES[self.status]


def _version(dist):
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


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


def check_session_dir(out, force):
    """The session directory, checked before anything starts (no file replaced without
    ``force``; the streamed data of an interrupted session neither)."""
    from edge.cliutil import output_dir

    out = output_dir(out, force, SESSION_FILES)
    partial = out / PARTIAL_DIR
    if not force and partial.exists():
        raise UserError(f"--out {out} holds {PARTIAL_DIR}/, the data of a session that did not "
                        f"end: recover it first ('trr-export recover {partial} --out DIR'), or "
                        "pass --force to replace it, or choose another --out")
    return out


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
        Another label source, e.g. :class:`PacedAngles` (tests, labels from elsewhere).
    tracker, capture : optional
        Stand-ins for the hand model and OpenCV's capture (see :class:`CameraLabels`).
    drop_limit_s : float
        EMG silence that ends the session (a shorter one is reconnected through).
    view : str, int or None
        ``"[HOST:]PORT"``: serve the live view (:mod:`edge.view`) of the session: the camera's
        hand and the EMG counters (this session runs no model, so there is one hand).
    stream_every_s : float
        How often what was recorded is written to ``out/partial/`` (see
        :mod:`export.labels.stream`): at most this much (and the chunk being written) is lost
        to a crash.

    Returns
    -------
    SessionResult
    """
    from edge.config import Config
    from edge.sources import open_source, parse_source

    from .camera import Camera

    cfg = config or Config()
    out = check_session_dir(out, force)
    if view is not None:  # live view: a bad address is refused before anything opens
        from edge.view.address import parse_view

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
    teleop, sink = None, None
    if hand and hand != "none":
        from edge.guard import Guard
        from edge.sinks import ResilientSink, open_sink

        inner = open_sink(hand, bundle=None, config=cfg)
        sink = ResilientSink(inner, cfg.stream.reconnect_min_s, cfg.stream.reconnect_max_s)
        lower, upper = (np.full(N_JOINTS, v) for v in LIMITS_DEG)
        guard = Guard(lower, upper, cfg.guard.max_speed_dps, np.full(N_JOINTS, SAFE_POSE_DEG),
                      cfg.guard.safe_after_ms / 1000.0)
        teleop = Teleop(sink, guard)
    pv = Preview(preview, progress)

    store = EmgStore(src.n_channels, src.fs, getattr(src, "package_modulo", 256),
                     capacity=int((seconds + 30) * src.fs))
    lstore = LabelStore()
    info = session_info(src, source_text, labels, camera, hand, cfg)
    # --- live view: built in the view's threads from the stores; the EMG loop does nothing
    server = None
    if view is not None:
        from edge.view.server import ViewServer

        try:
            server = ViewServer(view, RecordView(store, lstore, source_text, teleop),
                                where="--view").start()
        except UserError:
            _close(src, None, None, pv, _Signals(False))
            raise
    # --- end live view
    if force:
        _remove_old_session(out)  # before anything new is written: never two sessions mixed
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
    then = (f"run 'trr-export recover {partial} --out DIR' to write the session from what "
            "reached the disk")
    summary = write_session(out, store, lstore, info, status, message, progress, then=then)
    stream.remove()  # the session's files hold everything it streamed
    return SessionResult(status, message, out, summary)


def session_info(src, source_text, labels, camera, hand, cfg):
    """What a session's files say of it besides the data: rate, channels, devices, hand."""
    doc = {"fs": float(src.fs), "n_channels": int(src.n_channels),
           "package_modulo": int(getattr(src, "package_modulo", 256)),
           "source": source_text,
           "devices": _devices(src, source_text, labels, camera, hand),
           "hand": None}
    if hand and hand != "none":
        doc["hand"] = {"limits_deg": list(LIMITS_DEG), "max_speed_dps": cfg.guard.max_speed_dps,
                       "safe_pose_deg": SAFE_POSE_DEG}
    return doc


def _remove_old_session(out):
    """``--force``: the old session's files, its streamed data and any stale temporary
    directory go before the new session writes anything."""
    out = Path(out)
    if not out.is_dir():
        return
    olds = [out / n for n in SESSION_FILES] + [out / PARTIAL_DIR]
    olds += [p for p in out.iterdir() if p.name.startswith(STAGING_PREFIX)]
    for p in olds:
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
        except OSError as exc:
            raise UserError(f"--force: cannot remove the old {p}: {exc.strerror or exc}; "
                            "remove it yourself or choose another --out") from exc
    if any((out / n).exists() for n in SESSION_FILES):
        raise UserError(f"--force: the old session in {out} could not be removed; remove it "
                        "yourself or choose another --out")


class RecordView:
    """The live view's snapshot of a session (``record(view=...)``), built in the view's own
    threads: the newest camera angles (NaN: no hand, drawn as none) and the EMG counters. The
    label store's lock is taken for a copy of one row; the EMG loop is never waited for."""

    def __init__(self, store, lstore, source, teleop=None):
        self.store, self.lstore, self.source, self.teleop = store, lstore, source, teleop
        self._t0 = time.monotonic()
        self._last = (self._t0, 0)
        self._rate = None

    def __call__(self):
        with self.lstore._lock:  # a copy of the newest row, under the labeller's own lock
            n = self.lstore.rows.n
            angles = self.lstore.rows["ang"][n - 1].copy() if n else None
        hand = None if angles is None or not np.isfinite(angles).all() else angles.tolist()
        now = time.monotonic()
        t, k = self._last
        if now - t >= 1.0:
            self._rate, self._last = (n - k) / (now - t), (now, n)
        streaming = self.store.n > 0
        return {"mode": "record", "joints": list(JOINT_NAMES), "hands": {"camera": hand},
                "predictions": int(n), "pred_per_s": self._rate,
                "dropped": int(self.store.packets_lost), "source": self.source,
                "stream": "streaming" if streaming else "no data",
                "safe_pose": self.teleop is not None and hand is None,
                "stale": not streaming or hand is None,
                "frames_with_hand": int(self.lstore.detected), "emg_samples": int(self.store.n),
                "uptime_s": now - self._t0}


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


def _progress_line(elapsed, seconds, store, lstore):
    n = lstore.n
    share = f"{lstore.detected / n:.0%}" if n else "-"
    return (f"{elapsed:5.0f} s of {seconds:.0f} s ({max(0.0, seconds - elapsed):.0f} s left): "
            f"hand in {share} of frames, EMG {store.n} samples, {store.packets_lost} lost, "
            f"camera {n / elapsed if elapsed > 0 else 0:.1f} fps")


def write_session(out, store, lstore, info, status, message, progress, extra=None,
                  then="run the command again"):
    """Write a session's files into ``out`` from its stores (the end of :func:`record`, and
    :func:`export.labels.recover.recover`) -> the ``session.json`` document.

    ``info`` is :func:`session_info` with ``start_monotonic``, ``start_unix`` and, known at
    the end, ``source_dropped`` and ``targets``; ``extra`` is added to ``session.json``.  A
    failed write leaves nothing under the final names and raises :class:`UserError` (a full
    disk: how much space is needed), which ends with what to do ``then``.
    """
    staging = Path(out) / f"{STAGING_PREFIX}{os.getpid()}"
    try:
        return _write_session(out, staging, store, lstore, info, status, message, progress,
                              extra)
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if is_disk_full(exc):
            need = final_bytes(store.n, store.n_channels, lstore.n)
            raise UserError(disk_full_message(out, need, then)) from exc
        raise UserError(f"cannot write the session to {out}: {exc.strerror or exc}; make it "
                        f"writable, then {then}") from exc


def _write_session(out, staging, store, lstore, info, status, message, progress, extra):
    from edge.recordings import Recording

    from .sync import MIN_SEGMENT_S, N_SEGMENTS, estimate_offset, sync_recording

    frame_t, lm, ang = lstore.snapshot()
    detected = np.isfinite(ang).all(axis=1)
    start_mono, start_unix = info["start_monotonic"], info["start_unix"]
    doc = {"format": 1, "status": status, "exit_code": EXIT_CODES[status], "message": message,
           "devices": info["devices"]}
    staging.mkdir(parents=True, exist_ok=True)
    written = []
    if store.n:
        emg, times, fit, spans, sdk_t, pkg = assemble_emg(store)
        t0 = float(times[0])  # the recording start: the time of FIF sample 0
        angles, no_hand = resample_angles(frame_t, ang, detected, times)
        n = emg.shape[1]
        fs = info["fs"]
        rec = Recording(emg=emg, angles=angles, fs=fs, name="recording")
        sync_doc = {"status": "skipped"}
        need = N_SEGMENTS * MIN_SEGMENT_S
        shift = 0
        if n < need * fs:
            sync_doc["reason"] = (f"the recording is {n / fs:.1f} s long; synchronisation needs "
                                  f"{need:g} s or more: record longer, or run 'trr-export sync' "
                                  "on a longer recording")
            progress(f"sync skipped: {sync_doc['reason']}")
        elif not detected.any():
            sync_doc["reason"] = "no hand was seen: there are no labels to synchronise"
            progress(f"sync skipped: {sync_doc['reason']}")
        else:
            report = estimate_offset(emg, angles, fs)
            sync_doc = {"status": report.status, **report.to_dict()}
            shift = report.shift_to_apply
            if report.applied:
                rec = sync_recording(rec, shift)
                progress(f"sync: labels lag the EMG by {report.offset_ms:+.0f} ms (correlation "
                         f"{report.correlation:.3f}); shifted")
            else:
                progress(f"sync: NOT applied ({report.status}): {report.reason}")
        # the no-hand spans are on the labels' clock: they move with the labels
        ann = list(rec.annotations)
        for s, e in no_hand:
            s2, e2 = max(0, s - shift), min(n, e - shift)
            if e2 > s2:
                ann.append((s2 / fs, (e2 - s2) / fs, BAD_NO_HAND))
        ann += [(s / fs, (e - s) / fs, d) for s, e, d in spans]
        rec.annotations = sorted(ann)
        from edge.recordings import write_recording

        write_recording(rec, staging / "recording.fif")
        written.append("recording.fif")
        _savez(staging / "emg_clock.npz", arrival_t=store.arrivals["t"] - t0,
               arrival_n=store.arrivals["n"], arrival_segment=store.arrivals["seg"],
               sdk_timestamp=sdk_t, package=pkg)
        written.append("emg_clock.npz")
        b = fit.seconds_per_sample
        dur = n / fs
        doc["clock"] = {"start_monotonic": t0, "start_unix": start_unix + (t0 - start_mono),
                        "session_start_monotonic": start_mono, "fs": fs,
                        "emg_fit": fit.to_dict(fs), "segments": len(fit.intercepts),
                        "sample_time": "start_monotonic + g * seconds_per_sample for FIF "
                                       "sample g (arrival-based: includes the mean transport "
                                       "latency, which sync removes)"}
        doc["emg"] = {"samples": n, "received": int(n - sum(e - s for s, e, _ in spans)),
                      "packets_lost": store.packets_lost,
                      "samples_filled_packet_loss": int(sum(e - s for s, e, d in spans
                                                            if d == BAD_PACKET_LOSS)),
                      "samples_filled_reconnect": int(sum(e - s for s, e, d in spans
                                                          if d == BAD_EMG_GAP)),
                      "reconnects": len(fit.intercepts) - 1,
                      "source_dropped": int(info.get("source_dropped") or 0)}
        doc["duration_s"] = dur
        doc["sync"] = sync_doc
        doc["annotations"] = {d: sum(1 for *_, x in rec.annotations if x == d)
                              for d in sorted({x for *_, x in rec.annotations})}
        doc["no_hand_spans_s"] = [[round(o, 4), round(du, 4)] for o, du, d in rec.annotations
                                  if d == BAD_NO_HAND]
        rel_t = frame_t - t0
        sample_pos = rel_t / b
    else:
        t0 = start_mono
        rel_t = frame_t - t0
        sample_pos = rel_t * info["fs"]
        doc["emg"] = {"samples": 0}
        doc["sync"] = {"status": "skipped", "reason": "no EMG was recorded"}
        doc["duration_s"] = 0.0
    n_frames = len(frame_t)
    span = float(frame_t[-1] - frame_t[0]) if n_frames > 1 else 0.0
    doc["camera"] = {"frames": n_frames, "detected": int(detected.sum()),
                     "detection_rate": float(detected.mean()) if n_frames else 0.0,
                     "fps": (n_frames - 1) / span if span > 0 else 0.0}
    if info.get("hand") is not None:
        doc["hand"] = {"targets": info.get("targets"), **info["hand"]}
    doc.update(extra or {})
    _savez(staging / "landmarks.npz", t=rel_t, sample=sample_pos, landmarks=lm, angles=ang,
           detected=detected)
    written.append("landmarks.npz")
    (staging / "session.json").write_text(json.dumps(doc, indent=2) + "\n")
    written.append("session.json")
    for name in written:
        with open(staging / name, "rb") as f:
            os.fsync(f.fileno())
    for name in written:  # session.json last: its presence means the session is complete
        os.replace(staging / name, Path(out) / name)
    fsync_dir(out)
    shutil.rmtree(staging, ignore_errors=True)
    progress(_summary_line(doc, out))
    return doc


def _savez(path, **arrays):
    with open(path, "wb") as f:  # an OSError: write_session says what to do
        np.savez(f, **arrays)


def _summary_line(doc, out):
    cam = doc["camera"]
    emg = doc["emg"]
    return (f"session {doc['status']} ({doc['message']}): {doc['duration_s']:.1f} s, "
            f"{emg['samples']} EMG samples, {emg.get('packets_lost', 0)} lost, "
            f"{cam['frames']} frames, hand in {cam['detection_rate']:.0%}, "
            f"sync {doc['sync']['status']}; written to {out}")


def _devices(src, source_text, labels, camera, hand):
    d = {"source": source_text, "camera": str(camera) if labels.kind != "labels" else None,
         "camera_kind": labels.kind, "hand": hand or "none",
         "trr_edge": _version("trr-edge"), "mediapipe": None, "opencv": None,
         "mindrove_sdk": None}
    if labels.kind != "labels":
        d["mediapipe"] = _version("mediapipe")
        d["opencv"] = (_version("opencv-python") or _version("opencv-python-headless")
                       or _version("opencv-contrib-python"))
    if getattr(src, "name", "") in ("mindrove", "playback"):
        d["mindrove_sdk"] = _version("mindrove")
    return d
