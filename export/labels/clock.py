"""The EMG clock: sample times from the arrival times of the chunks.

Contract
--------
Every EMG chunk is stamped with the host's ``time.monotonic()`` when it arrives.  The sample
times are reconstructed from the sample count: a least-squares line ``arrival = a + b * N``
through (samples received so far, arrival time) of every chunk, refitted once without the
chunks more than ``max(1 ms, 4 × 1.4826 × MAD)`` above or below it (a late chunk, e.g. a
Wi-Fi burst, pulls no sample), with one slope ``b`` (seconds per sample, so the armband's
drift against the host is measured) and one intercept per *segment* (a segment ends at a
reconnect).  Sample ``g`` is at ``a + b * (g + 1)``: when it would have arrived, i.e. its
sampling time plus the mean transport latency, a constant that the synchronisation
(:mod:`export.labels.sync`) removes with the rest of the label delay.

Pure numpy, no state: :func:`fit_clock` is given the arrival points of
:class:`~export.labels.stores.EmgStore`.
"""

from dataclasses import dataclass

import numpy as np

FS = 500.0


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
