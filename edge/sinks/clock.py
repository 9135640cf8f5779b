"""The time of a sample index on LSL's clock (:class:`SampleClock`), for sinks that stamp
each prediction with the time of its newest sample (the LSL outlet)."""

import time


class SampleClock:
    """The time of a sample index on LSL's clock, for the chunk being processed.

    The daemon, per chunk and only when an LSL sink is in use, calls :meth:`chunk` (four
    attribute assignments) before pushing it; a sink then asks :meth:`stamp` for the newest
    sample ``t`` of a prediction, which always lies in that chunk.  With the source's own
    per-sample stamps (an LSL inlet) the stamp is the source's; otherwise it is the chunk's
    arrival (``time.perf_counter()``, mapped to LSL's clock by :attr:`offset`, measured when
    an LSL sink opens) minus the samples that came after ``t`` in the chunk, at ``fs``.
    """

    def __init__(self, fs):
        self.fs = float(fs)
        self.start, self.n, self.arrival, self.stamps = 0, 0, None, None
        self.offset = 0.0  # LSL clock minus perf_counter

    def calibrate(self, local_clock):
        """Measure LSL's clock against ``time.perf_counter`` (the arrival clock)."""
        best = None
        for _ in range(5):  # the tightest bracket wins: the reading between is the offset
            a = time.perf_counter()
            c = local_clock()
            b = time.perf_counter()
            if best is None or b - a < best[0]:
                best = (b - a, c - (a + b) / 2)
        self.offset = best[1]

    def chunk(self, start, n, arrival, stamps=None):
        """The chunk about to be pushed: sample indices ``start .. start+n-1``."""
        self.start, self.n, self.arrival, self.stamps = start, n, arrival, stamps

    def stamp(self, t):
        """LSL time of sample index ``t``; None before the first chunk."""
        i = t - self.start
        s = self.stamps
        if s is not None and 0 <= i < len(s):
            return float(s[i])
        if self.arrival is None:
            return None
        return self.arrival + self.offset - (self.n - 1 - i) / self.fs
