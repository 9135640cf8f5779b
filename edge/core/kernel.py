"""The compiled kernel behind ``scipy.signal.sosfilt``, loaded without ``scipy.signal``.

:data:`FAST_KERNEL` says whether the kernel was found and computes what the numpy reference
recursion computes (:func:`_reference_sosfilt`); the streaming filters of
:mod:`edge.core.filters` call it in place when it does.
"""

import importlib.machinery
import importlib.util
import os
import sys

import numpy as np


def _load_kernel():
    """scipy's compiled ``_sosfilt(sos, x, zi)`` (in place, ``zi`` as (n_signals, n_sections,
    2)), or None.

    Importing ``scipy.signal._sosfilt`` the usual way runs ``scipy.signal/__init__`` first,
    which imports all of ``scipy.signal`` (with ``scipy.stats``, ``interpolate``,
    ``optimize``...); the extension module itself needs only numpy, so it is loaded from its
    file under its own name (and shared with ``scipy.signal`` if that is imported later).
    """
    name = "scipy.signal._sosfilt"
    try:
        module = sys.modules.get(name)
        if module is None:
            spec = importlib.util.find_spec("scipy")
            if spec is None or not spec.submodule_search_locations:
                return None
            folder = os.path.join(next(iter(spec.submodule_search_locations)), "signal")
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = os.path.join(folder, "_sosfilt" + suffix)
                if os.path.isfile(path):
                    break
            else:
                return None
            loader = importlib.machinery.ExtensionFileLoader(name, path)
            module = importlib.util.module_from_spec(
                importlib.util.spec_from_file_location(name, path, loader=loader))
            loader.exec_module(module)
            sys.modules[name] = module
        return module._sosfilt
    except Exception:  # noqa: BLE001 - any failure means: use the public function
        return None


_sosfilt_kernel = _load_kernel()


def _reference_sosfilt(sos, x, zi):
    """The recursion of ``sosfilt`` (transposed direct form II, a0 = 1) in numpy, vectorised
    over signals: what the compiled kernel must compute. ``x`` and ``zi`` are updated in
    place (``zi`` as (n_signals, n_sections, 2))."""
    for n in range(x.shape[1]):
        cur = x[:, n].copy()
        for s, (b0, b1, b2, _a0, a1, a2) in enumerate(sos):
            new = b0 * cur + zi[:, s, 0]
            zi[:, s, 0] = b1 * cur - a1 * new + zi[:, s, 1]
            zi[:, s, 1] = b2 * cur - a2 * new
            cur = new
        x[:, n] = cur


def _kernel_is_sosfilt():
    """Use the compiled kernel only if it computes the ``sosfilt`` recursion (state layout,
    in place) here; checked against :func:`_reference_sosfilt` without importing
    ``scipy.signal`` (the tests also check it bit for bit against ``sosfilt`` itself)."""
    if _sosfilt_kernel is None:
        return False
    try:
        # a 15-150 Hz band-pass at 500 Hz (order 2), rounded: no design (scipy.signal) needed
        sos = np.array([[0.33068255, 0.6613651, 0.33068255, 1.0, 0.30916771, 0.2275924],
                        [1.0, -2.0, 1.0, 1.0, -1.73526003, 0.77072873]])
        x = np.random.default_rng(0).standard_normal((3, 24))
        zi = np.random.default_rng(1).standard_normal((3, sos.shape[0], 2))
        want, want_zi = x.copy(), zi.copy()
        _reference_sosfilt(sos, want, want_zi)
        got, got_zi = x.copy(), zi.copy()
        _sosfilt_kernel(sos, got, got_zi)
        return bool(np.allclose(got, want, rtol=1e-12, atol=1e-12) and
                    np.allclose(got_zi, want_zi, rtol=1e-12, atol=1e-12))
    except Exception:  # noqa: BLE001 - any failure means: use the public function
        return False


FAST_KERNEL = _kernel_is_sosfilt()
