"""Telemetry: one JSON line per prediction with its stages' times (:class:`TelemetryWriter`).

Telemetry rows made after the adaptation's switch carry ``"adapt": "adapted"``; before it,
or with adaptation off, the key is absent (``docs/adaptation.md``).
"""

import json
import logging
import math
import time

from edge.errors import UserError

log = logging.getLogger(__name__)


class TelemetryWriter:
    """Per prediction, a JSON line: sample index, angles and each stage's time (ms).

    A failing file (full disk, removed mount) is reported once and the writer disables
    itself: telemetry is never a reason for the daemon to stop.
    """

    def __init__(self, path):
        self.path = path
        self.failed = None  # the error that disabled the writer
        self._formats = {}  # a row's format string per joint count
        try:
            self._f = open(path, "a", buffering=1)  # noqa: SIM115 - kept open for the run
        except OSError as exc:
            raise UserError(f"cannot write telemetry to {path}: {exc.strerror}") from exc

    def write(self, t, raw, guarded, features_ms, inference_ms, total_ms, adapt=None):
        """One row; ``adapt`` (the adaptation's state) is left out when None."""
        if self.failed is not None:
            return
        guarded, raw = guarded.tolist(), raw.tolist()
        times = (features_ms, inference_ms, total_ms)
        if math.isfinite(math.fsum(guarded) + math.fsum(raw) + math.fsum(times)):
            # the row json.dumps would write, formatted in one step (3 and 4 decimals)
            fmt = self._formats.get(len(guarded))
            if fmt is None:
                three = ", ".join(["%.3f"] * len(guarded))
                fmt = self._formats[len(guarded)] = (
                    f'{{"t": %d, "time": %.4f, "angles": [{three}], "raw": [{three}], '
                    '"features_ms": %.4f, "inference_ms": %.4f, "total_ms": %.4f')
            line = fmt % (int(t), time.time(), *guarded, *raw, *times)
            line += "}\n" if adapt is None else f', "adapt": {json.dumps(adapt)}}}\n'
        else:  # NaN or inf: as json.dumps writes them
            row = {
                "t": int(t), "time": round(time.time(), 4),
                "angles": [round(a, 3) for a in guarded], "raw": [round(a, 3) for a in raw],
                "features_ms": round(features_ms, 4), "inference_ms": round(inference_ms, 4),
                "total_ms": round(total_ms, 4),
            }
            if adapt is not None:
                row["adapt"] = adapt
            line = json.dumps(row) + "\n"
        try:
            self._f.write(line)
        except OSError as exc:
            self.failed = exc
            log.error("telemetry to %s failed (%s); telemetry disabled for the rest of the "
                      "run, the hand is driven as before", self.path, exc.strerror or exc)
            self._close_quietly()

    def _close_quietly(self):
        try:
            self._f.close()
        except OSError:
            pass  # the buffered line is lost with the disk it was meant for

    def close(self):
        if self.failed is None:
            self._close_quietly()
