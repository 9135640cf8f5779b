"""What the features are: sampling, filters and windowing, and the one step rule.

Owns :class:`FeatureSpec` (its filter design and its form in a bundle's ``pipeline.json``),
the band sets and the default window and hop (0.3 s and 0.1 s, the paper's), and the one
hop/step rule: windows end every ``step`` samples, a positive divisor of the hop
(:meth:`FeatureSpec.allows_step`, :meth:`FeatureSpec.allowed_steps`); a live prediction rate
also keeps at least :data:`MIN_LIVE_STEP` samples between predictions.  Also the check of
raw input for non-finite samples (:func:`first_nonfinite`, :func:`check_finite`) that the
batch and streaming forms share.  Imports only :mod:`edge.core` and :mod:`edge.errors`.
"""

from dataclasses import dataclass

import numpy as np

from edge.core.filters import check_stable, design_bandpass, design_notch
from edge.core.tangent import n_tangent
from edge.errors import InvalidSignalError

PAPER_BANDS = ((15.0, 40.0), (40.0, 80.0), (80.0, 150.0))
SIMPLIFIED_BANDS = ((5.0, 150.0),)
BAND_SETS = {"paper": PAPER_BANDS, "simplified": SIMPLIFIED_BANDS}
WINDOW_S = 0.3  # the paper's window (150 samples at 500 Hz) ...
HOP_S = 0.1  # ... and hop (50 samples), scaled to other rates

#: The fewest samples between live predictions (the daemon's ``rate_hz``, ``trr-edge replay
#: --rate``): 50 Hz at 500 Hz.  The features themselves and ``trr-export predict --step``
#: take any divisor of the hop.
MIN_LIVE_STEP = 10

#: The bad-sample indices of a chunk without one (shared: never written).
NO_BAD = np.zeros(0, dtype=np.int64)


def first_nonfinite(x, offset=0):
    """Return ``(channel, sample, value)`` of the first non-finite entry of ``x``, or None.

    Parameters
    ----------
    x : ndarray, shape (n_channels, n_times)
    offset : int
        Added to the sample index (the position of ``x`` in a longer stream).
    """
    bad = ~np.isfinite(x)
    if not bad.any():
        return None
    cols = np.flatnonzero(bad.any(axis=0))
    t = int(cols[0])
    ch = int(np.flatnonzero(bad[:, t])[0])
    return ch, t + offset, x[ch, t]


def check_finite(x, offset=0):
    """Raise :class:`InvalidSignalError` naming the first non-finite channel and sample."""
    hit = first_nonfinite(x, offset)
    if hit is not None:
        raise InvalidSignalError(*hit)


@dataclass
class FeatureSpec:
    """What the features are: sampling, filters, windowing.

    Attributes
    ----------
    fs : float
        Sampling rate in Hz.
    n_channels : int
    window : int
        Window length in samples.
    hop : int
        Samples between the windows of one sequence.
    seq_len : int
        Windows per sequence.
    bands : tuple of (float, float)
        Band edges in Hz, in feature order.
    preprocess_sos : ndarray, shape (n_sections, 6)
        The preprocessing chain (band-pass and notches) as one SOS cascade.
    band_sos : tuple of ndarray, each shape (n_sections, 6)
    """

    fs: float
    n_channels: int
    window: int
    hop: int
    seq_len: int
    bands: tuple
    preprocess_sos: np.ndarray
    band_sos: tuple

    def __post_init__(self):
        self.bands = tuple((float(lo), float(hi)) for lo, hi in self.bands)
        self.preprocess_sos = check_stable(self.preprocess_sos, "preprocessing")
        self.band_sos = tuple(
            check_stable(s, f"band {b[0]:g}-{b[1]:g} Hz")
            for s, b in zip(self.band_sos, self.bands, strict=True)
        )
        for name in ("window", "hop", "seq_len", "n_channels"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")

    @classmethod
    def design(
        cls,
        bands="paper",
        fs=500.0,
        n_channels=8,
        window=None,
        hop=None,
        seq_len=10,
        preprocess_band=(15.0, 150.0),
        notches=(50.0, 100.0, 150.0),
        notch_width=5.0,
        order=4,
    ):
        """Design the filters of the TRR features.

        Parameters
        ----------
        bands : {"paper", "simplified"} or sequence of (low, high)
        fs : float
        n_channels, seq_len : int
        window, hop : int, optional
            In samples; default 0.3 s and 0.1 s at ``fs`` (150 and 50 at 500 Hz, the paper's;
            600 and 200 at emg2pose's 2 kHz).
        preprocess_band : (float, float)
            Band-pass applied before the band filters.
        notches : sequence of float
            Powerline notch frequencies in Hz.
        notch_width : float
        order : int
            Butterworth order of every band-pass.
        """
        if isinstance(bands, str):
            if bands not in BAND_SETS:
                raise ValueError(f"unknown band set {bands!r}; choose one of {sorted(BAND_SETS)}")
            bands = BAND_SETS[bands]
        window = round(WINDOW_S * fs) if window is None else window
        hop = round(HOP_S * fs) if hop is None else hop
        pre = [design_bandpass(*preprocess_band, fs, order)]
        pre += [design_notch(f, notch_width, fs) for f in notches]
        return cls(
            fs=float(fs),
            n_channels=int(n_channels),
            window=int(window),
            hop=int(hop),
            seq_len=int(seq_len),
            bands=tuple(bands),
            preprocess_sos=np.vstack(pre),
            band_sos=tuple(design_bandpass(lo, hi, fs, order) for lo, hi in bands),
        )

    @property
    def n_bands(self):
        return len(self.bands)

    @property
    def n_features(self):
        """Length of one window's feature vector."""
        return self.n_bands * n_tangent(self.n_channels)

    @property
    def context(self):
        """Samples of signal one sequence spans (1.2 s at the defaults)."""
        return self.window + (self.seq_len - 1) * self.hop

    def allows_step(self, step, minimum=1):
        """The one step rule: True when ``step`` samples between window ends is a positive
        divisor of the hop and at least ``minimum`` samples.

        Parameters
        ----------
        step : int
        minimum : int
            Fewest samples per step: 1 for the features themselves and ``trr-export
            predict --step``, :data:`MIN_LIVE_STEP` for a live prediction rate
            (:func:`edge.pipeline.step_for_rate`).
        """
        return step > 0 and step >= minimum and self.hop % step == 0

    def allowed_steps(self, minimum=1):
        """Every step :meth:`allows_step` accepts, largest first (for error messages).

        Returns
        -------
        list of int
        """
        return [d for d in range(self.hop, 0, -1) if self.allows_step(d, minimum)]

    def check_step(self, step):
        """Return ``step`` (default: hop) after checking that it divides the hop
        (:meth:`allows_step`)."""
        step = self.hop if step is None else int(step)
        if not self.allows_step(step):
            raise ValueError(f"step {step} must be a positive divisor of the hop ({self.hop})")
        return step

    def to_dict(self):
        return {
            "fs": self.fs,
            "n_channels": self.n_channels,
            "window": self.window,
            "hop": self.hop,
            "seq_len": self.seq_len,
            "bands": [list(b) for b in self.bands],
            "preprocess_sos": self.preprocess_sos.tolist(),
            "band_sos": [s.tolist() for s in self.band_sos],
        }

    @classmethod
    def from_dict(cls, d):
        return cls(
            fs=float(d["fs"]),
            n_channels=int(d["n_channels"]),
            window=int(d["window"]),
            hop=int(d["hop"]),
            seq_len=int(d["seq_len"]),
            bands=tuple(tuple(b) for b in d["bands"]),
            preprocess_sos=np.asarray(d["preprocess_sos"], dtype=float),
            band_sos=tuple(np.asarray(s, dtype=float) for s in d["band_sos"]),
        )
