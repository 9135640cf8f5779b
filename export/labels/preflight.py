"""The checks a recording session passes before anything is written: the pre-flight.

Contract
--------
:func:`preflight` is called by :func:`export.labels.record.record` (and so by ``trr-export
session``) after the output directory's own check and before the session writes anything.
In order:

1. **output**: a probe file is written, fsync'd and removed in ``out`` or, when it does not
   exist yet, in its nearest existing parent (a read-only or full filesystem fails here);
2. **camera**: it opens and delivers a frame (a video file: its first frame decodes; a
   device: a frame within its first timeout);
3. **hand model**: the tracker is made (MediaPipe Hands unless one is given) and run on that
   frame;
4. **disk room**: the free space holding ``out`` (:func:`free_bytes`, a module name tests
   may replace) covers the planned minutes: the stream (``partial/``) and the final files
   together (:func:`~export.labels.stream.stream_bytes`,
   :func:`~export.labels.stream.final_bytes`), times :data:`MARGIN`;
5. **EMG**: the source starts and delivers samples within ``timeout_s``.

A ``labels=`` session (labels from elsewhere) has no camera and no model to check.  Each
check that passes prints one line (``pre-flight: camera ok (...)``); the first that fails
raises :class:`~edge.errors.UserError` with one line naming the fix, after closing what the
checks opened: nothing is left behind (no ``out`` made, no old session removed).

What was opened is handed to the session (:class:`Checked`): the source keeps streaming and
the samples the check read are the session's first (the session's clock starts at its first
sample, :attr:`Checked.origin`); a device camera stays open (reopening a webcam is slow) and
the model stays loaded.  A video file is closed again, so the session reads it from its start.
"""

import errno
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import UserError

from .camera import VIDEO_HINT, Camera
from .hands import HandTracker
from .labelling import CameraLabels
from .stream import final_bytes, free_bytes, megabytes, nearest_existing, stream_bytes

log = logging.getLogger(__name__)

#: Disk room asked for beyond the estimate of a session's stream and files.
MARGIN = 1.25
#: Camera frames per second assumed for the disk estimate when a camera does not say.
ASSUMED_FPS = 30.0
#: The armband's hint says "retrying" where the daemon retries; a session that ends does not.
_RETRYING = "; retrying"

__all__ = ["Checked", "exit_hint", "free_bytes", "preflight"]


def exit_hint(src):
    """The source's hint for a source that delivers nothing, for a program that then ends."""
    return str(getattr(src, "no_data_hint", "")).removesuffix(_RETRYING)


@dataclass
class Checked:
    """What the pre-flight check opened, for the session.

    ``labels`` the label source (a :class:`~export.labels.labelling.CameraLabels` with the
    model made, or the one given), ``first`` the EMG chunks read as ``(chunk, t_arrival,
    timestamps, packages)``, ``origin`` the host time of the first sample (the session's
    clock starts there), ``video_s`` a video file's length from its header (None when
    unknown, looped or not a file).
    """

    source: object
    labels: object
    first: list = field(default_factory=list)
    origin: float = math.nan
    video_s: float = None
    lines: list = field(default_factory=list)

    def close(self):
        """Release what the checks opened (the session did not start)."""
        try:
            self.source.stop()
        except Exception as exc:  # noqa: BLE001 - closing must finish
            log.debug("stopping the EMG source: %s", exc)
        if isinstance(self.labels, CameraLabels):
            self.labels.camera.close()
            if self.labels.tracker is not None:
                self.labels.tracker.close()


def preflight(out, seconds, src, source_text, camera="0", labels=None, tracker=None,
              capture=None, loop=False, camera_timeout_s=2.0, timeout_s=5.0, progress=print,
              side=None):
    """Check the output, camera, hand model, disk room and EMG source (see the module
    docstring) -> :class:`Checked`; raises :class:`UserError` with nothing left open."""
    out = Path(out)
    checked = Checked(src, labels)
    say = progress
    try:
        where = _check_writable(out)
        say(f"pre-flight: output ok ({where} is writable)")
        rate = ASSUMED_FPS
        if labels is None:
            cam = Camera(camera, timeout=camera_timeout_s, capture=capture, loop=loop)
            checked.labels = CameraLabels(cam, None, side=side)
            frame, line = _check_camera(cam)
            checked.video_s = _video_seconds(cam) if cam.is_file and not loop else None
            if cam.is_file:
                rate = cam.fps if cam.fps > 0 else rate
                cam.close()  # the session reads the file from its start
            say(f"pre-flight: camera ok ({line})")
            checked.labels.tracker, line = _check_model(tracker, frame, side)
            say(f"pre-flight: hand model ok ({line})")
        planned = seconds if checked.video_s is None else min(seconds, checked.video_s)
        say(f"pre-flight: disk ok ({_check_room(out, planned, src, rate)})")
        line = _check_source(checked, source_text, timeout_s)
        say(f"pre-flight: EMG ok ({line})")
    except BaseException:
        checked.close()
        raise
    return checked


# --------------------------------------------------------------------------- the checks


def _check_writable(out):
    where = nearest_existing(out)
    if not where.is_dir():  # a path below a file: the directory's own check says so first
        raise UserError(f"--out {out}: {where} is a file, not a directory; choose another "
                        "location")
    try:
        fd, probe = tempfile.mkstemp(prefix=".trr-probe-", dir=where)
    except OSError as exc:
        raise _unwritable(out, where, exc) from exc
    try:
        try:
            os.write(fd, b"probe\n")
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise _unwritable(out, where, exc) from exc
    finally:
        Path(probe).unlink(missing_ok=True)
    return where


def _unwritable(out, where, exc):
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return UserError(f"the disk holding {where} is full ({megabytes(free_bytes(where))} "
                         f"free); free space there or choose another --out than {out}")
    return UserError(f"--out {out}: cannot write in {where} ({exc.strerror or exc}); make it "
                     "writable or choose another --out")


def _check_camera(cam):
    t0 = time.monotonic()
    cam.open()  # CameraError: one line with the fix
    frame = cam.read()
    if frame is None:
        cam.close()
        raise UserError(f"video {cam.source} has no frame that can be decoded; {VIDEO_HINT}")
    h, w = frame.image.shape[:2]
    if not cam.is_file:
        return frame, (f"camera {cam.device}, {w}x{h}, first frame after "
                       f"{time.monotonic() - t0:.1f} s")
    kind = Path(str(cam.source)).suffix.lstrip(".").upper() or "video"
    parts = [kind, f"{w}x{h}"]
    if cam.fps > 0:
        parts.append(f"{cam.fps:.1f} fps")
    n = cam.frame_count()
    if n:
        parts.append(f"{n} frames")
    s = _video_seconds(cam)
    if s:
        parts.append(f"{s:.1f} s" + (", looped" if cam.loop else ""))
    return frame, ", ".join(parts)


def _video_seconds(cam):
    n, fps = cam.frame_count(), cam.fps
    if n and fps > 0 and math.isfinite(fps):
        return n / fps
    return None


def _check_model(tracker, frame, side=None):
    t0 = time.monotonic()
    made = tracker is None
    if made:
        # UserError: the extra to install; side: keep only the hand the camera must see
        tracker = HandTracker(static_image_mode=False, side=side)
    try:
        lm = tracker.world_landmarks(np.ascontiguousarray(frame.image[..., ::-1]))
    except Exception as exc:
        tracker.close()
        raise UserError(f"the hand model failed on the camera's first frame ({exc}); "
                        "reinstall the tested set: pip install 'trr-edge[record]'") from exc
    what = f"MediaPipe Hands, {time.monotonic() - t0:.1f} s to load and run; " if made else ""
    return tracker, what + ("a hand in the first frame" if lm is not None
                            else "no hand in the first frame")


def _check_room(out, seconds, src, frame_rate):
    n = int(math.ceil(seconds * src.fs))
    frames = int(math.ceil(seconds * frame_rate))
    ch = int(src.n_channels)
    need = int(MARGIN * (final_bytes(n, ch, frames) + stream_bytes(n, ch, frames)))
    free = free_bytes(out)
    if free < need:
        raise UserError(f"the disk holding {out} is full for this session ({megabytes(free)} "
                        f"free, about {megabytes(need)} needed for {seconds / 60:.1f} min); "
                        "free space there, record fewer --minutes or choose another --out")
    return f"{megabytes(free)} free, about {megabytes(need)} needed"


def _check_source(checked, source_text, timeout_s):
    src = checked.source
    t0 = time.monotonic()
    try:
        src.start()
    except Exception as exc:  # SourceError or a driver's own error
        raise UserError(f"cannot start the EMG source {source_text}: {exc}; "
                        f"{exit_hint(src)}") from exc
    err = None
    while True:
        try:
            chunk = src.read()
        except Exception as exc:  # noqa: BLE001 - SourceError or a driver's own: retried
            chunk, err = None, exc
            time.sleep(0.01)
        t_arr = time.monotonic()
        if chunk is not None and chunk.shape[1]:
            ts, pk = getattr(src, "last_timestamps", None), getattr(src, "last_packages", None)
            src.take_gap()  # the gap is placed from the package numbers themselves
            checked.first.append((chunk, t_arr, None if ts is None else np.array(ts),
                                  None if pk is None else np.array(pk)))
            # the chunk's samples came in over their own time: the first one before it
            checked.origin = t_arr - chunk.shape[1] / float(src.fs)
            return (f"{source_text}, {src.fs:g} Hz, {src.n_channels} channels, first samples "
                    f"after {t_arr - t0:.1f} s")
        why = f" ({err})" if err is not None else ""
        if getattr(src, "finished", False):
            raise UserError(f"the EMG source {source_text} ended before its first sample"
                            f"{why}; {exit_hint(src)}")
        if t_arr - t0 > timeout_s:
            raise UserError(f"no EMG from {source_text} within {timeout_s:g} s of its start"
                            f"{why}; {exit_hint(src)}")
