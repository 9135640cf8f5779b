"""The live synthetic source: the generator of :mod:`edge.synthetic`, paced at 500 Hz.

The daemon's built-in default, so ``trr-edge run`` works with no hardware.  Delivery is
paced as before (a chunk every ``chunk_ms``, once it is due); the samples are synthesised
ahead, :data:`GENERATE_S` at a time while the source would wait anyway: a call of the
generator costs about the same for 10 samples as for 250, so the source's own CPU drops
from a few percent of a core to a fraction of one.  The generator is chunk-invariant, so
the stream is sample for sample what it was.

The endpoint kind ``synthetic`` (:data:`KINDS`): no argument; config section ``synthetic``
(``seed``, ``subject``, ``chunk_ms``).
"""

import time
from dataclasses import dataclass

import numpy as np

from edge.endpoints.contract import Source
from edge.endpoints.kind import Kind, section_of
from edge.schema import Range
from edge.synthetic import SyntheticSubject

#: Seconds of signal synthesised per call of the generator.
GENERATE_S = 0.5


class SyntheticSource(Source):
    """Synthetic EMG in real time, delivered in chunks of ``chunk_ms``.

    Parameters
    ----------
    seed, subject : int
        As for :class:`edge.synthetic.SyntheticSubject`.
    population : bool
        A person of the seed's population (:class:`edge.synthetic.SyntheticSubject`).
    chunk_ms : float
        Delivery period (the armband's packets are a few ms apart).
    clock : callable
        Monotonic clock in seconds (tests may inject one).
    """

    name = "synthetic"

    def __init__(self, seed=0, subject=1, chunk_ms=20.0, clock=time.monotonic,
                 population=False):
        super().__init__()
        self.seed, self.subject, self.population = seed, subject, bool(population)
        self.chunk_s = chunk_ms / 1000.0
        self.clock = clock
        self._gen = None
        self._sent = 0  # samples delivered
        self._ahead = self._empty  # synthesised, not yet delivered

    def start(self):
        if self._gen is None:
            self._gen = SyntheticSubject(self.seed, self.subject, self.fs,
                                         population=self.population)
        self._t0 = self.clock() - self._sent / self.fs

    def _top_up(self, n):
        """Synthesise ahead until at least ``n`` samples wait to be delivered."""
        if self._ahead.shape[1] < n:
            more = max(n - self._ahead.shape[1], int(round(GENERATE_S * self.fs)))
            emg, _, _ = self._gen.generate(more)
            self._ahead = np.concatenate([self._ahead, emg], axis=1)

    def read(self):
        chunk = max(1, int(round(self.chunk_s * self.fs)))
        wait = (self._sent + chunk) / self.fs - (self.clock() - self._t0)
        if wait > 0:
            self._top_up(chunk)  # in the time this read waits anyway
            wait = (self._sent + chunk) / self.fs - (self.clock() - self._t0)
            if wait > 0:
                time.sleep(wait)  # until a whole chunk is due, as an armband packet would be
        due = int((self.clock() - self._t0) * self.fs) - self._sent
        if due <= 0:
            return self._empty
        self._top_up(due)
        emg, self._ahead = self._ahead[:, :due].copy(), self._ahead[:, due:]
        self._sent += due
        return emg


@dataclass
class SyntheticConfig:
    seed: int = 0
    subject: int = 1
    chunk_ms: float = 20.0
    population: bool = False


class SyntheticKind(Kind):
    name = form = "synthetic"
    roles = ("source",)
    summary = "the built-in synthetic EMG generator, paced at 500 Hz (no hardware)"
    section, settings = "synthetic", SyntheticConfig
    ranges = {"seed": Range(0, hi=2 ** 63 - 1), "subject": Range(0, hi=2 ** 63 - 1),
              "chunk_ms": Range(0, lo_open=True, hi=1000)}

    def shape(self, endpoint):
        return SyntheticSource.fs, SyntheticSource.n_channels

    def open(self, endpoint, config, bundle, role):
        s = section_of(config, self)
        return SyntheticSource(seed=s.seed, subject=s.subject, chunk_ms=s.chunk_ms,
                               population=s.population)


KINDS = (SyntheticKind(),)
