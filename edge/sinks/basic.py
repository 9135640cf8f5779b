"""The sinks that need nothing, with their endpoint kinds (:data:`KINDS`): ``none`` (checks,
counts and drops everything: :class:`~edge.endpoints.contract.NullSink`) and ``stdout`` (one
JSON object per prediction).
"""

import json
import sys

from edge.endpoints.contract import BaseSink, NullSink
from edge.endpoints.kind import Kind


class StdoutSink(BaseSink):
    """One JSON object per prediction on a stream: ``{"t": ..., "angles": [...]}``."""

    name = "stdout"

    def __init__(self, stream=None, decimals=2):
        self.stream = stream if stream is not None else sys.stdout
        self.decimals = decimals

    def open(self):
        pass

    def write(self, t, angles):
        self.stream.write(json.dumps({"t": int(t), "angles": [round(float(a), self.decimals)
                                                               for a in angles]}) + "\n")
        self.stream.flush()

    def safe_pose(self):
        self.stream.write(json.dumps({"event": "safe_pose"}) + "\n")
        self.stream.flush()

    def close(self):
        pass  # the stream is the caller's


class NoneKind(Kind):
    name = form = "none"
    roles = ("hand",)
    summary = "no hand: the angles are checked, counted and dropped"

    def open(self, endpoint, config, bundle, role):
        return NullSink(bundle.n_joints if bundle is not None else None)


class StdoutKind(Kind):
    name = form = "stdout"
    roles = ("hand", "observer")
    summary = 'one JSON line per prediction on stdout: {"t": ..., "angles": [...]}'

    def open(self, endpoint, config, bundle, role):
        return StdoutSink()


KINDS = (NoneKind(), StdoutKind())
