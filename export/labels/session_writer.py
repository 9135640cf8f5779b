"""A session's directory: checked before, cleared with ``force``, and written at the end.

Contract
--------
:func:`write_session` writes a session's files from its stores (the end of
:func:`export.labels.record.record`, and :func:`export.labels.recover.recover`), each under
a temporary name in ``.writing-<pid>/``, fsync'd and renamed into place (``session.json``
last), so a half-written file is never left under its final name.  A write that fails (a
full disk: the line says how much space is needed there) leaves nothing under the final
names and says what to do.

Synchronisation (:mod:`export.labels.sync`) runs here on recordings of two minutes or more;
when its estimate is confident the angles in ``recording.fif`` are the shifted ones
(``BAD_sync`` where a label was held, the ``BAD_no_hand`` spans moved with the labels).  The
unshifted labels stay in ``landmarks.npz`` (per frame, on the host clock) and the report in
``session.json``; a shorter recording is written unsynchronised and the report says why.

The outputs: ``recording.fif`` (EMG-FK layout, read back by
:func:`edge.recordings.read_recording`), ``landmarks.npz`` (``t`` host seconds from the
recording start = the time of FIF sample 0, ``sample`` the FIF sample position of each
frame, ``landmarks`` (n, 21, 3) world metres NaN without a hand, ``angles`` (n, 15) NaN
without a hand, ``detected``), ``emg_clock.npz`` (``arrival_t``, ``arrival_n``,
``arrival_segment``, ``sdk_timestamp``, ``package``) and ``session.json`` (devices, clock,
packet loss, detection rate, fps, duration, ``hand_seen_s`` (the duration less the no-hand
spans), how the labelling kept up (``labelling``, from the session), the sync report, how the
session ended).  The last progress line says the minutes of EMG and those with the hand seen.
:func:`sync_too_short` is the length rule of synchronisation, :func:`planned_samples` the
length of a session in samples: the EMG is cut there (the last chunk read goes beyond it).

:func:`check_session_dir` refuses a directory that holds a session (or the ``partial/``
data of one that did not end) without ``force``; :func:`remove_old_session` removes them
with ``force`` before anything new is written.  :func:`session_info` is what the files say
of a session besides the data.
"""

import json
import math
import os
import shutil
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from edge.cliutil import output_dir
from edge.errors import UserError
from edge.recordings import Recording, write_recording

from .stores import (
    BAD_EMG_GAP,
    BAD_NO_HAND,
    BAD_PACKET_LOSS,
    assemble_emg,
    resample_angles,
)
from .stream import PARTIAL_DIR, disk_full_message, final_bytes, fsync_dir, is_disk_full
from .sync import MIN_SEGMENT_S, N_SEGMENTS, estimate_offset, sync_recording
from .teleop import guard_settings

SESSION_FILES = ("recording.fif", "landmarks.npz", "emg_clock.npz", "session.json")
STAGING_PREFIX = ".writing-"
EXIT_CODES = {"complete": 0, "interrupted": 130, "terminated": 143, "fault": 1}


def check_session_dir(out, force):
    """The session directory, checked before anything starts (no file replaced without
    ``force``; the streamed data of an interrupted session neither)."""
    out = output_dir(out, force, SESSION_FILES)
    partial = out / PARTIAL_DIR
    if not force and partial.exists():
        raise UserError(f"--out {out} holds {PARTIAL_DIR}/, the data of a session that did not "
                        f"end: recover it first ('trr-export recover --input {partial} --out "
                        "DIR'), or pass --force to replace it, or choose another --out")
    return out


def remove_old_session(out):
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


def session_info(src, source_text, labels, camera, hand, cfg):
    """What a session's files say of it besides the data: rate, channels, devices, hand."""
    doc = {"fs": float(src.fs), "n_channels": int(src.n_channels),
           "package_modulo": int(getattr(src, "package_modulo", 256)),
           "source": source_text,
           "devices": _devices(src, source_text, labels, camera, hand),
           "hand": None}
    if hand and hand != "none":
        doc["hand"] = guard_settings(cfg)
    return doc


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


def _version(dist):
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def planned_samples(minutes, fs):
    """The EMG samples a session of ``minutes`` records at ``fs`` (its end is counted in
    samples from the first one)."""
    return int(math.ceil(float(minutes) * 60.0 * float(fs) - 1e-9))


def sync_too_short(n_samples, fs):
    """Why a recording of ``n_samples`` at ``fs`` is too short to synchronise, or None."""
    need = N_SEGMENTS * MIN_SEGMENT_S
    if n_samples >= need * fs:
        return None
    return (f"the recording is {n_samples / fs:.1f} s long; synchronisation needs {need:g} s "
            "or more: record longer, or run 'trr-export sync' on a longer recording")


def write_session(out, store, lstore, info, status, message, progress, extra=None,
                  then="run the command again", n_samples=None):
    """Write a session's files into ``out`` from its stores (the end of
    :func:`export.labels.record.record`, and :func:`export.labels.recover.recover`) -> the
    ``session.json`` document.

    ``info`` is :func:`session_info` with ``start_monotonic``, ``start_unix`` and, known at
    the end, ``source_dropped`` and ``targets``; ``extra`` is added to ``session.json``.
    ``n_samples``: the session's planned length in samples (the reconnects' filled samples
    counted); the EMG beyond it (the rest of the last chunk) is cut, with its arrival points
    and filled spans, and ``emg.samples_cut`` says how many samples went.  A failed write
    leaves nothing under the final names and raises :class:`UserError` (a full disk: how
    much space is needed), which ends with what to do ``then``.
    """
    staging = Path(out) / f"{STAGING_PREFIX}{os.getpid()}"
    try:
        return _write_session(out, staging, store, lstore, info, status, message, progress,
                              extra, n_samples)
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if is_disk_full(exc):
            need = final_bytes(store.n, store.n_channels, lstore.n)
            raise UserError(disk_full_message(out, need, then)) from exc
        raise UserError(f"cannot write the session to {out}: {exc.strerror or exc}; make it "
                        f"writable, then {then}") from exc


def _cut(n_keep, emg, times, spans, sdk_t, pkg, arrivals):
    """The EMG up to FIF sample ``n_keep``: the samples, their times, stamps and package
    numbers, the filled spans inside, and the arrival points of what is kept (``arrivals``
    count the samples received, the reconnects' filled ones not among them: the cut sample's
    position there is ``n_keep`` less the filled samples before it).  A chunk cut through
    keeps one point: its samples up to the cut had arrived by the chunk's arrival."""
    n_keep = max(0, min(int(n_keep), emg.shape[1]))
    gap_before = sum(max(0, min(e, n_keep) - s) for s, e, d in spans if d == BAD_EMG_GAP)
    keep_n = n_keep - gap_before  # the cut, counted in received samples
    a_n, a_t, a_seg = arrivals["n"], arrivals["t"], arrivals["seg"]
    kept = a_n <= keep_n
    a_n, a_t, a_seg = a_n[kept], a_t[kept], a_seg[kept]
    cut_through = np.flatnonzero(~kept)
    if len(cut_through) and (not len(a_n) or a_n[-1] < keep_n):
        i = cut_through[0]
        a_n = np.append(a_n, keep_n)
        a_t = np.append(a_t, arrivals["t"][i])
        a_seg = np.append(a_seg, arrivals["seg"][i])
    spans = [(s, min(e, n_keep), d) for s, e, d in spans if s < n_keep]
    return (emg[:, :n_keep], times[:n_keep], spans, sdk_t[:n_keep], pkg[:n_keep],
            {"n": a_n, "t": a_t, "seg": a_seg})


def _write_session(out, staging, store, lstore, info, status, message, progress, extra,
                   n_samples=None):
    frame_t, lm, ang = lstore.snapshot()
    detected = np.isfinite(ang).all(axis=1)
    start_mono, start_unix = info["start_monotonic"], info["start_unix"]
    doc = {"format": 1, "status": status, "exit_code": EXIT_CODES[status], "message": message,
           "devices": info["devices"]}
    staging.mkdir(parents=True, exist_ok=True)
    written = []
    if store.n:
        emg, times, fit, spans, sdk_t, pkg = assemble_emg(store)
        arrivals = {k: store.arrivals[k] for k in ("n", "t", "seg")}
        cut = 0
        if n_samples is not None and emg.shape[1] > n_samples > 0:
            cut = emg.shape[1] - int(n_samples)  # the rest of the last chunk: not planned
            emg, times, spans, sdk_t, pkg, arrivals = _cut(n_samples, emg, times, spans,
                                                           sdk_t, pkg, arrivals)
        t0 = float(times[0])  # the recording start: the time of FIF sample 0
        angles, no_hand = resample_angles(frame_t, ang, detected, times)
        n = emg.shape[1]
        fs = info["fs"]
        rec = Recording(emg=emg, angles=angles, fs=fs, name="recording")
        sync_doc = {"status": "skipped"}
        shift = 0
        too_short = sync_too_short(n, fs)
        if too_short:
            sync_doc["reason"] = too_short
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
        write_recording(rec, staging / "recording.fif")
        written.append("recording.fif")
        _savez(staging / "emg_clock.npz", arrival_t=arrivals["t"] - t0,
               arrival_n=arrivals["n"], arrival_segment=arrivals["seg"],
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
                      "source_dropped": int(info.get("source_dropped") or 0),
                      "samples_cut": cut}
        doc["duration_s"] = dur
        doc["sync"] = sync_doc
        doc["annotations"] = {d: sum(1 for *_, x in rec.annotations if x == d)
                              for d in sorted({x for *_, x in rec.annotations})}
        doc["no_hand_spans_s"] = [[round(o, 4), round(du, 4)] for o, du, d in rec.annotations
                                  if d == BAD_NO_HAND]
        # what training can use of the labels: the recording less its no-hand spans
        doc["hand_seen_s"] = max(0.0, dur - sum(du for _, du in doc["no_hand_spans_s"]))
        rel_t = frame_t - t0
        sample_pos = rel_t / b
    else:
        t0 = start_mono
        rel_t = frame_t - t0
        sample_pos = rel_t * info["fs"]
        doc["emg"] = {"samples": 0}
        doc["sync"] = {"status": "skipped", "reason": "no EMG was recorded"}
        doc["duration_s"] = 0.0
        doc["hand_seen_s"] = 0.0
    n_frames = len(frame_t)
    span = float(frame_t[-1] - frame_t[0]) if n_frames > 1 else 0.0
    doc["camera"] = {"frames": n_frames, "detected": int(detected.sum()),
                     "detection_rate": float(detected.mean()) if n_frames else 0.0,
                     "fps": (n_frames - 1) / span if span > 0 else 0.0}
    if info.get("labelling"):
        # how the labelling kept up: a video's own rate, the rate it was labelled at, how far
        # behind it fell at worst, how long it went on after the EMG
        doc["labelling"] = info["labelling"]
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
    progress(f"{doc['status']}: {doc['duration_s'] / 60:.1f} min of EMG, "
             f"{doc['hand_seen_s'] / 60:.1f} min with the hand seen")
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
