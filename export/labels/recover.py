"""``trr-export recover``: a complete session from the ``partial/`` data of one that did not end.

Contract
--------
A session that was killed (SIGKILL, a power cut, a full disk) leaves what it streamed in
``SESSION/partial/`` (:mod:`export.labels.stream`).  :func:`recover` reads its chunks back
into the session's stores and writes the same files a normal end writes
(:func:`export.labels.session_writer.write_session`: ``recording.fif``, ``landmarks.npz``,
``emg_clock.npz``, ``session.json``, synchronised on the same terms), with ``"status":
"interrupted"`` and a ``recovery`` section in ``session.json`` (where from, the chunks, the
EMG samples and seconds, the frames recovered).  A stream that holds more than the planned
EMG (``seconds`` of its ``meta.json``) is cut there, as a normal end cuts it (a session whose
video, without a length in its header, ended earlier is cut at the video's end only by the
session itself).  The partial directory is only read: remove
it once the recovered session is checked.
"""

import logging
from pathlib import Path

import numpy as np

from edge.cliutil import output_dir
from edge.errors import UserError

from .session_writer import SESSION_FILES, planned_samples, write_session
from .stores import EmgStore, LabelStore
from .stream import PARTIAL_DIR, is_partial, read_chunks, read_meta

log = logging.getLogger(__name__)


def partial_dir(path):
    """The partial directory named by ``path`` (or the ``partial/`` of a session directory)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} does not exist: give the {PARTIAL_DIR}/ directory of a "
                        "session that did not end (SESSION/partial)")
    if not path.is_dir():
        raise UserError(f"{path} is a file: give the {PARTIAL_DIR}/ directory of a session "
                        "that did not end (SESSION/partial)")
    if is_partial(path):
        return path
    if is_partial(path / PARTIAL_DIR):
        return path / PARTIAL_DIR
    if (path / "session.json").is_file():
        raise UserError(f"{path} is a session that ended and holds no {PARTIAL_DIR}/: there "
                        "is nothing to recover")
    raise UserError(f"{path} is not a partial session (no meta.json): give the "
                    f"{PARTIAL_DIR}/ directory a session streamed to (SESSION/partial)")


def read_partial(directory):
    """``(meta, EmgStore, LabelStore, chunks read, counters)`` of a partial directory; the
    counters are the last chunk's ``targets``, ``source_dropped``, ``start_monotonic`` and
    ``start_unix``."""
    meta = read_meta(directory)
    chunks = read_chunks(directory)
    store = EmgStore(int(meta["n_channels"]), float(meta["fs"]),
                     int(meta.get("package_modulo", 256)),
                     capacity=max(1, sum(len(c["emg"]) for c in chunks)))
    lstore = LabelStore(capacity=max(1, sum(len(c["frame_t"]) for c in chunks)))
    for c in chunks:
        if len(c["emg"]):
            store.samples.add(emg=c["emg"], sdk_t=c["sdk_t"], pkg=c["package"])
        if len(c["arrival_n"]):
            store.arrivals.add(n=c["arrival_n"], t=c["arrival_t"], seg=c["arrival_segment"])
        store.lost_spans += [(int(a), int(b)) for a, b in c["lost"]]
        store.segment_start += [int(g) for g in c["segment_start"]]
        if len(c["frame_t"]):
            lstore.rows.add(t=c["frame_t"], lm=c["landmarks"], ang=c["angles"])
    store.packets_lost = int(sum(b - a for a, b in store.lost_spans))
    store.segment = len(store.segment_start) - 1
    lstore.detected = int(np.isfinite(lstore.rows["ang"]).all(axis=1).sum())
    last = chunks[-1] if chunks else {}
    counters = {k: int(last[k]) if k in last else 0 for k in ("targets", "source_dropped")}
    counters.update({k: float(last[k]) if k in last else np.nan
                     for k in ("start_monotonic", "start_unix")})
    return meta, store, lstore, len(chunks), counters


def recover(partial, out, force=False, progress=print):
    """Write the session streamed to ``partial`` into ``out``; returns its ``session.json``.

    Raises
    ------
    UserError
        ``partial`` is not a partial session or holds no EMG, ``out`` holds a session and
        ``force`` is not given, or the files cannot be written.
    """
    partial = partial_dir(partial)
    out_path = Path(out)
    if out_path.resolve() == partial.resolve() or partial.resolve() in out_path.resolve(
            ).parents:
        raise UserError(f"--out {out} is inside the partial session {partial}; write the "
                        f"recovered session elsewhere, e.g. --out {partial.parent}")
    out_path = output_dir(out_path, force, SESSION_FILES)
    meta, store, lstore, n_chunks, counters = read_partial(partial)
    if store.n == 0:
        raise UserError(f"{partial} holds no EMG sample ({n_chunks} chunk(s) on disk): the "
                        "session ended before its first second reached the disk; there is "
                        "nothing to recover")
    fs = float(meta["fs"])
    seconds = store.n / fs
    progress(f"{partial}: {n_chunks} chunk(s), {store.n} EMG samples ({seconds:.1f} s), "
             f"{lstore.n} camera frames")
    out_path.mkdir(parents=True, exist_ok=True)
    (out_path / "session.json").unlink(missing_ok=True)  # --force: the old one is no more
    info = dict(meta, source_dropped=counters["source_dropped"],
                start_monotonic=counters["start_monotonic"], start_unix=counters["start_unix"],
                targets=counters["targets"] if meta.get("hand") is not None else None)
    recovery = {"from": str(partial), "chunks": n_chunks, "samples": int(store.n),
                "seconds": seconds, "frames": int(lstore.n),
                "planned_seconds": meta.get("seconds")}
    message = (f"recovered from {partial}: the session did not end; {seconds:.1f} s of EMG "
               "reached the disk")
    # a stream beyond the planned length (the EMG was complete) is cut there, as the
    # session's own end cuts it
    planned = planned_samples(float(meta["seconds"]) / 60.0, fs) if meta.get("seconds") else None
    return write_session(out_path, store, lstore, info, "interrupted", message, progress,
                         # the side the camera watched (the counts are the start's)
                         extra={"recovery": recovery,
                                **({"side": meta["side"]} if meta.get("side") else {})},
                         then="run 'trr-export recover' again (or choose another --out)",
                         n_samples=planned)
