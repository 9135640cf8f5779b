"""The decisions log: one JSON object per line in ``KEEP_DIR/decisions.jsonl``.

The learner appends ``trained``, ``rejected`` (with ``why``) and ``deployed``; the daemon
appends ``rolled_back``. Every line has ``t`` (Unix time) and ``event``; the rest is the
event's own (``candidate``, ``running_ae``, ``candidate_ae``, ``why``, ``bundle``, ...). The
daemon's summary and the live view show :func:`count`.
"""

import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)

FILE = "decisions.jsonl"
EVENTS = ("trained", "rejected", "deployed", "rolled_back", "skipped")


def append(directory, event, **fields):
    """Append one decision (a single ``write`` of one line, so concurrent writers never
    interleave within a line); returns the record."""
    if event not in EVENTS:
        raise ValueError(f"unknown decision {event!r}")
    rec = {"t": round(time.time(), 3), "event": event, **fields}
    line = (json.dumps(rec, sort_keys=True) + "\n").encode()
    Path(directory).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(directory) / FILE, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)
    return rec


def read(directory):
    """Every decision recorded, oldest first (a torn or foreign line is skipped)."""
    path = Path(directory) / FILE
    out = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("event") in EVENTS:
            out.append(rec)
    return out


def count(records):
    """``{event: n}`` for every event, zero included."""
    out = dict.fromkeys(EVENTS, 0)
    for r in records:
        out[r["event"]] += 1
    return out


class Tail:
    """Reads only what was appended since the last call (the daemon's summary, every few
    seconds, without re-reading the whole file)."""

    def __init__(self, directory):
        self.path = Path(directory) / FILE
        self.offset = 0
        self.counts = dict.fromkeys(EVENTS, 0)
        self.last = None
        self.fresh = []  # the records the last poll read

    def poll(self):
        self.fresh = []
        try:
            with open(self.path, "rb") as f:
                f.seek(0, os.SEEK_END)
                size = f.tell()
                if size < self.offset:  # truncated or replaced: start over
                    self.offset = 0
                    self.counts = dict.fromkeys(EVENTS, 0)
                f.seek(self.offset)
                data = f.read(size - self.offset)
        except OSError:
            return self.counts
        cut = data.rfind(b"\n") + 1  # a line still being written waits for the next poll
        self.offset += cut
        for line in data[:cut].splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and rec.get("event") in EVENTS:
                self.counts[rec["event"]] += 1
                self.last = rec
                self.fresh.append(rec)
        return self.counts
