"""A recording session streamed to disk as it is recorded: the ``partial/`` directory.

Contract
--------
:class:`SessionStream` copies what the session's stores (:class:`~export.labels.stores.EmgStore`,
:class:`~export.labels.stores.LabelStore`) received since the last copy into one *chunk*
file every ``every_s`` seconds (1 s), in a thread of its own: the EMG loop never waits for
the disk; it only appends to its in-memory stores, as before, and a slow disk makes the
chunks late, never shorter (the stores keep everything until the session's files are
written).  A chunk is written under a temporary name, fsync'd, renamed to
``chunk-NNNNNN.npz`` and the directory fsync'd, so a chunk on disk is whole: a crash (a
SIGKILL, a power cut) loses at most the last ``every_s`` seconds plus the chunk being
written.

``partial/`` holds:

- ``meta.json``, written first: format, sampling rate, channels, the planned length, the
  devices, the source, the hand's guard settings;
- ``chunk-NNNNNN.npz``, consecutive from 0, each with the rows that follow the previous
  chunk's: ``sample0`` (index of its first EMG sample), ``emg`` (m, channels) µV, ``sdk_t``
  and ``package`` (m,) (NaN where a sample was filled in), the arrival points ``arrival_n``,
  ``arrival_t``, ``arrival_segment`` (each chunk ends on an arrival point: its samples are the
  ones the point counts), ``lost`` (k, 2) sample spans filled for lost packets,
  ``segment_start`` (the samples at which new segments started), the labelled frames
  ``frame0``, ``frame_t``, ``landmarks`` (f, 21, 3), ``angles`` (f, 15), and the counters
  so far ``targets`` (hand targets sent) and ``source_dropped`` (the source's own), and the
  session's start ``start_monotonic``, ``start_unix`` (the same in every chunk).

:func:`read_chunks` reads the chunks back, consecutive and whole (``trr-export recover``,
:func:`export.labels.recover.read_partial`).  A write that fails (a full disk) sets
:attr:`SessionStream.error` and stops the thread; the chunks already written stay readable.
"""

import errno
import json
import logging
import shutil
import threading
import time
import zipfile
from pathlib import Path

import numpy as np

from edge.durable import fsync_dir, write_durable  # noqa: F401 - re-exported
from edge.errors import UserError

log = logging.getLogger(__name__)

FORMAT = 1
META = "meta.json"
CHUNK_GLOB = "chunk-*.npz"
PARTIAL_DIR = "partial"
CHUNK_KEYS = frozenset({"sample0", "emg", "sdk_t", "package", "arrival_n", "arrival_t",
                        "arrival_segment", "lost", "segment_start", "frame0", "frame_t",
                        "landmarks", "angles", "start_monotonic", "start_unix"})
SLOW_WRITE_S = 2.0
#: bytes per EMG sample of a session's final files beyond the EMG channels' float32:
#: 15 angles (float32) in the FIF, the SDK stamp and package number (float64) in the clock
FINAL_BYTES_PER_SAMPLE_EXTRA = 15 * 4 + 2 * 8


def chunk_name(i):
    return f"chunk-{i:06d}.npz"


def is_disk_full(exc):
    """Whether an OSError (anywhere in the exception's chain) says the disk or quota is full."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def megabytes(n):
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n / 1e3:.0f} kB"


def nearest_existing(path):
    """``path`` made absolute, or its nearest parent that exists (what a directory that is
    still to be made would be created in)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def free_bytes(path):
    """Free bytes on the filesystem holding ``path`` (its nearest existing parent)."""
    try:
        return shutil.disk_usage(nearest_existing(path)).free
    except OSError:
        return 0


def final_bytes(n_samples, n_channels, n_frames):
    """About what a session's final files take for ``n_samples`` EMG samples and
    ``n_frames`` camera frames (the FIF in float32, the npz files in float64), + 64 kB."""
    per_sample = n_channels * 4 + FINAL_BYTES_PER_SAMPLE_EXTRA
    per_frame = (21 * 3 + 15 + 3) * 8
    return int(n_samples * per_sample + n_frames * per_frame + 65536)


def stream_bytes(n_samples, n_channels, n_frames):
    """About what ``partial/`` takes for ``n_samples`` EMG samples and ``n_frames`` frames
    (float64: the channels, SDK stamp and package number; a frame's time, landmarks, angles)."""
    return int(n_samples * (n_channels + 2) * 8 + n_frames * (1 + 21 * 3 + 15) * 8)


def disk_full_message(where, need, then):
    """One line: the disk holding ``where`` is full, how much it needs, what to do ``then``."""
    return (f"the disk holding {where} is full ({megabytes(free_bytes(where))} free, about "
            f"{megabytes(need)} needed there); free that space, then {then}")


class SessionStream(threading.Thread):
    """Copies a session's stores into ``directory`` every ``every_s`` seconds (see the module
    docstring).  :meth:`open` writes ``meta.json`` (a full disk: :class:`UserError`),
    :meth:`begin` starts the thread with the session's start (written in every chunk: it is
    taken once ``meta.json`` is on disk, however slow the disk), :meth:`close` writes the last
    chunk and stops it."""

    def __init__(self, directory, meta, store, lstore, teleop=None, every_s=1.0,
                 source=None):
        super().__init__(name="record-stream", daemon=True)
        self.directory = Path(directory)
        self.source = source
        self.meta = meta
        self.store, self.lstore, self.teleop = store, lstore, teleop
        self.every_s = float(every_s)
        self.error = None
        self.chunks = 0
        self.samples = 0  # EMG samples on disk
        self.frames = 0  # labelled frames on disk
        self._arrivals = 0
        self._lost = 0
        self._segments = 1  # segment 0 starts at sample 0: not written
        self._halt = threading.Event()
        self._write_lock = threading.Lock()
        self._clock = (np.nan, np.nan)

    def open(self):
        try:
            self.directory.mkdir(parents=True, exist_ok=False)
        except FileExistsError as exc:
            raise UserError(f"{self.directory} exists: another session is recording into "
                            f"{self.directory.parent}, or one did not end (recover it with "
                            "'trr-export recover'); choose another --out") from exc
        except OSError as exc:
            raise self._cannot_write(exc) from exc
        try:
            write_durable(self.directory / META,
                          lambda f: f.write((json.dumps(self.meta, indent=2) + "\n").encode()))
        except BaseException as exc:  # a full disk, or Ctrl-C: no half-made partial/ stays
            shutil.rmtree(self.directory, ignore_errors=True)  # made just now, by this session
            if isinstance(exc, OSError):
                raise self._cannot_write(exc) from exc
            raise
        fsync_dir(self.directory.parent)
        return self

    def begin(self, start_monotonic, start_unix):
        self._clock = (float(start_monotonic), float(start_unix))
        self.start()

    def _cannot_write(self, exc):
        if is_disk_full(exc):
            return UserError(disk_full_message(self.directory.parent, 1 << 20, "record again"))
        return UserError(f"cannot write {self.directory}: {exc.strerror or exc}; choose "
                         "another --out")

    def run(self):
        while not self._halt.wait(self.every_s):
            if not self.flush():
                return

    def close(self):
        """Stop the thread and write what is left (unless a write failed already)."""
        self._halt.set()
        if self.is_alive():
            self.join()
        self.flush()

    def remove(self):
        shutil.rmtree(self.directory, ignore_errors=True)

    def flush(self):
        """Write the rows received since the last chunk; False once a write has failed."""
        with self._write_lock:
            if self.error is not None:
                return False
            try:
                t = time.monotonic()
                self._write_chunk()
                took = time.monotonic() - t
                if took > SLOW_WRITE_S:
                    log.warning("the disk is slow: a %.1f s chunk of the session took %.1f s "
                                "to write (nothing is lost: the session is held in memory too)",
                                self.every_s, took)
            except OSError as exc:
                self.error = exc
                # the session ends on it and says so in one line
                log.debug("cannot stream the session to %s: %s", self.directory, exc)
                return False
            return True

    def _write_chunk(self):
        store, lstore = self.store, self.lstore
        # the arrival points first: the samples they count were added before them
        a = store.arrivals.n
        if a > self._arrivals:
            arr = {k: store.arrivals[k][self._arrivals : a].copy() for k in ("n", "t", "seg")}
            s = int(arr["n"][-1])
        else:
            arr = {k: np.empty(0) for k in ("n", "t", "seg")}
            s = self.samples
        lost = [sp for sp in store.lost_spans[self._lost :] if sp[1] <= s]
        segs = [g for g in store.segment_start[self._segments :] if g <= s]
        with lstore._lock:  # a copy of the new rows, under the labeller's own lock
            f = lstore.rows.n
            frames = {k: lstore.rows[k][self.frames : f].copy() for k in ("t", "lm", "ang")}
        if s == self.samples and f == self.frames and not len(arr["n"]):
            return
        chunk = {
            "sample0": np.int64(self.samples),
            "emg": store.samples["emg"][self.samples : s].copy(),
            "sdk_t": store.samples["sdk_t"][self.samples : s].copy(),
            "package": store.samples["pkg"][self.samples : s].copy(),
            "arrival_n": arr["n"], "arrival_t": arr["t"], "arrival_segment": arr["seg"],
            "lost": np.asarray(lost, dtype=np.int64).reshape(-1, 2),
            "segment_start": np.asarray(segs, dtype=np.int64),
            "frame0": np.int64(self.frames), "frame_t": frames["t"],
            "landmarks": frames["lm"], "angles": frames["ang"],
            "targets": np.int64(self.teleop.targets if self.teleop is not None else 0),
            "source_dropped": np.int64(getattr(self.source, "dropped", 0) or 0),
            "start_monotonic": np.float64(self._clock[0]),
            "start_unix": np.float64(self._clock[1]),
        }
        write_durable(self.directory / chunk_name(self.chunks),
                      lambda fh: np.savez(fh, **chunk))
        self.chunks += 1
        self.samples, self.frames, self._arrivals = s, f, a
        self._lost += len(lost)
        self._segments += len(segs)


# --------------------------------------------------------------------------- reading back


def is_partial(path):
    return (Path(path) / META).is_file()


def read_meta(directory):
    directory = Path(directory)
    try:
        meta = json.loads((directory / META).read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{directory / META} cannot be read ({exc}): {directory} is not a "
                        "readable partial session") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UserError(f"{directory / META} is not a partial session's description (format "
                        f"{FORMAT} expected): give the partial/ directory of a session")
    return meta


def read_chunks(directory):
    """The chunks of ``directory`` in order, as dicts; stops (with a warning) at a missing,
    unreadable or out-of-sequence one, so what is returned is consecutive."""
    directory = Path(directory)
    names = sorted(p.name for p in directory.glob(CHUNK_GLOB))
    chunks, samples, frames = [], 0, 0
    for i, name in enumerate(names):
        if name != chunk_name(i):
            log.warning("%s: chunk %s missing; the chunks after it are left out", directory,
                        chunk_name(i))
            break
        try:
            with np.load(directory / name) as z:  # no pickles: allow_pickle stays False
                c = {k: z[k] for k in z.files}
            if CHUNK_KEYS - set(c):
                raise KeyError(", ".join(sorted(CHUNK_KEYS - set(c))))
            follows = int(c["sample0"]) == samples and int(c["frame0"]) == frames
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            log.warning("%s cannot be read (%s); it and the chunks after it are left out",
                        directory / name, exc)
            break
        if not follows:
            log.warning("%s does not follow the chunk before it; it and the chunks after it "
                        "are left out", directory / name)
            break
        samples += len(c["emg"])
        frames += len(c["frame_t"])
        chunks.append(c)
    return chunks
