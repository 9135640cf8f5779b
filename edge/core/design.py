"""Filter designs in second-order sections, each checked for stability when it is built.

The band-passes and notches of the feature spec (:func:`design_bandpass`, :func:`design_notch`,
designed with ``scipy.signal`` when they run) and a Butterworth design in numpy alone
(:func:`butter_sos`, for the synthetic source on the device); :func:`check_stable` refuses a
design whose poles come too close to the unit circle.
"""

import numpy as np

# A pole this close to the unit circle is treated as unstable: float64 SOS
# sections beyond it ring for minutes and amplify rounding.
_STABILITY_MARGIN = 1e-6


def check_stable(sos, name="filter"):
    """Raise ValueError unless every pole of ``sos`` lies inside the unit circle.

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
        Second-order sections ``[b0, b1, b2, a0, a1, a2]``.
    name : str
        Used in the error message.
    """
    sos = np.asarray(sos, dtype=float)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError(f"{name}: SOS must have shape (n_sections, 6), got {sos.shape}")
    if not np.all(np.isfinite(sos)):
        raise ValueError(f"{name}: SOS coefficients contain NaN or inf")
    if np.any(sos[:, 3] == 0):
        raise ValueError(f"{name}: a0 of every section must be non-zero")
    for k, sec in enumerate(sos):
        poles = np.roots(sec[3:] / sec[3])
        radius = np.max(np.abs(poles)) if poles.size else 0.0
        if radius >= 1.0 - _STABILITY_MARGIN:
            raise ValueError(
                f"{name}: section {k} has a pole at radius {radius:.9f} (>= 1): the filter "
                "is unstable; lower the order or widen the band"
            )
    return sos


def design_bandpass(low_hz, high_hz, fs, order=4):
    """Butterworth band-pass, causal, as SOS.

    Parameters
    ----------
    low_hz, high_hz : float
        Pass band edges in Hz, ``0 < low_hz < high_hz < fs / 2``.
    fs : float
        Sampling rate in Hz.
    order : int
        Butterworth order (the band-pass has ``2 * order`` poles).

    Returns
    -------
    sos : ndarray, shape (order, 6)
    """
    if not 0 < low_hz < high_hz < fs / 2:
        raise ValueError(
            f"band ({low_hz}, {high_hz}) Hz must satisfy 0 < low < high < fs/2 = {fs / 2}"
        )
    from scipy import signal  # heavy: scipy.signal only where a filter is designed

    sos = signal.butter(order, [low_hz, high_hz], btype="bandpass", fs=fs, output="sos")
    return check_stable(sos, f"band-pass {low_hz}-{high_hz} Hz")


def butter_sos(order, cutoff, fs, btype="lowpass"):
    """Digital Butterworth low-pass or band-pass as SOS, in numpy alone.

    The design of ``scipy.signal.butter(order, cutoff, btype, fs=fs, output="sos")``: the
    analog prototype's poles, scaled (low-pass) or transformed (band-pass) at pre-warped edges,
    the bilinear transform, then second-order sections from the conjugate pole pairs, those
    nearest the unit circle last, each with the remaining zeros nearest to it, the gain in the
    first.  The coefficients equal scipy's to rounding, except for odd low-pass orders, where
    the zeros are spread over the sections differently (the same filter: the tests compare
    outputs).  For code that must not import ``scipy.signal`` (the synthetic source runs
    inside the daemon).

    Parameters
    ----------
    order : int
        At least 1.
    cutoff : float or (float, float)
        Hz; a pair for ``btype="bandpass"``; ``0 < cutoff < fs / 2``.
    fs : float
    btype : {"lowpass", "bandpass"}

    Returns
    -------
    sos : ndarray, shape (n_sections, 6)
    """
    order, fs = int(order), float(fs)
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    edges = np.atleast_1d(np.asarray(cutoff, dtype=float))
    want = {"lowpass": 1, "bandpass": 2}.get(btype)
    if want is None:
        raise ValueError(f"btype must be 'lowpass' or 'bandpass', got {btype!r}")
    if edges.size != want or not np.all((edges > 0) & (edges < fs / 2)) or \
            (want == 2 and edges[0] >= edges[1]):
        raise ValueError(f"{btype} edges {edges.tolist()} Hz must be {want} increasing value(s) "
                         f"in (0, fs/2 = {fs / 2})")
    fs2 = 2.0 * fs
    warped = fs2 * np.tan(np.pi * edges / fs)  # analog edges (rad/s) after pre-warping
    proto = -np.exp(1j * np.pi * np.arange(-order + 1, order, 2) / (2 * order))
    if want == 1:
        poles, zeros, gain = proto * warped[0], np.zeros(0), warped[0] ** order
    else:
        bw, w0 = warped[1] - warped[0], np.sqrt(warped[0] * warped[1])
        lp = proto * bw / 2
        root = np.sqrt(lp**2 - w0**2)
        poles, zeros, gain = np.concatenate([lp + root, lp - root]), np.zeros(order), bw**order
    # bilinear transform; the analog zeros at infinity land at z = -1
    gain = gain * np.real(np.prod(fs2 - zeros) / np.prod(fs2 - poles))
    zd = np.concatenate([(fs2 + zeros) / (fs2 - zeros), -np.ones(poles.size - zeros.size)])
    pd = (fs2 + poles) / (fs2 - poles)
    return _zpk_to_sos(np.real(zd), pd, gain)


def _zpk_to_sos(zeros, poles, gain):
    """Second-order sections from real ``zeros`` and conjugate-symmetric ``poles``: one pole
    pair (or a lone real pole) per section, those nearest the unit circle last, each paired
    with the remaining zeros nearest to it; the gain in the first section."""
    upper = poles[poles.imag > 1e-12]
    real = np.sort(np.real(poles[np.abs(poles.imag) <= 1e-12]))
    groups = [np.array([p, np.conj(p)]) for p in upper]
    groups += [real[i : i + 2] for i in range(0, real.size, 2)]
    groups.sort(key=lambda g: -np.max(np.abs(g)))  # nearest the unit circle first
    left = list(zeros)
    sections = []
    for g in groups:
        take = min(g.size, len(left))
        chosen = sorted(left, key=lambda z: np.min(np.abs(g - z)))[:take]
        for z in chosen:
            left.remove(z)
        b = np.real(np.poly(chosen)) if chosen else np.ones(1)
        a = np.real(np.poly(g))
        sections.append(np.concatenate([np.pad(b, (0, 3 - b.size)), np.pad(a, (0, 3 - a.size))]))
    sos = np.array(sections[::-1])
    sos[0, :3] *= gain
    return sos


def design_notch(freq_hz, width_hz, fs):
    """Second-order IIR notch at ``freq_hz`` with -3 dB width ``width_hz``, as SOS.

    Returns
    -------
    sos : ndarray, shape (1, 6)
    """
    if not 0 < freq_hz < fs / 2:
        raise ValueError(f"notch at {freq_hz} Hz must lie in (0, fs/2 = {fs / 2})")
    if width_hz <= 0:
        raise ValueError(f"notch width must be positive, got {width_hz}")
    from scipy import signal  # heavy: scipy.signal only where a filter is designed

    b, a = signal.iirnotch(freq_hz, freq_hz / width_hz, fs=fs)
    return check_stable(signal.tf2sos(b, a), f"notch {freq_hz} Hz")
