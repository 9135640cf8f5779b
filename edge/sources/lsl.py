"""EMG from a Lab Streaming Layer stream: ``--source lsl:NAME`` (docs/lsl.md).

Contract:

- ``lsl:NAME`` is parsed without the network (``trr-edge check``); it needs the ``lsl`` extra
  (mne-lsl, which bundles liblsl for x86_64 and aarch64); without it the one-line
  :data:`MISSING` is a :class:`edge.errors.UserError` for ``check`` and ``run`` alike.
  Nothing of mne-lsl (or mne) is imported until a stream is resolved or an outlet opened.
- :meth:`LslSource.start` resolves the stream by name (``lsl.resolve_s``), checks its channel
  count and rate against what the bundle expects (:meth:`LslSource.expect`, called by the
  daemon; by default 8 channels at 500 Hz) and its unit (µV expected; mV, V and nV are
  converted; an unknown unit is refused), and opens an inlet whose stamps are mapped to this
  device's LSL clock (clock synchronisation on). Every failure is a
  :class:`edge.sources.SourceError`, so the daemon retries with its back-off.
- :meth:`LslSource.read` returns what arrived, in µV, shape ``(n_channels, n)``, and sets
  :attr:`LslSource.stamps` to the samples' LSL timestamps; a stream that goes silent is the
  daemon's stall (``stream.stall_ms``): it reconnects, i.e. re-resolves and opens a new inlet.
  The first chunk of a new inlet, and a jump in the stamps of more than :data:`GAP_S`, is a
  gap (:meth:`take_gap`; the samples lost between are counted in ``dropped``), so the
  pipeline restarts rather than joining two signals.
- Exposure: the inlet opens no listening port of its own (discovery answers come to a
  temporary UDP port, the samples over a TCP connection it opens), but it takes the first
  stream of that name that answers, from any host liblsl asks: with ``[multicast]
  ResolveScope`` other than ``machine`` that is every host on the network. The first
  :meth:`LslSource.start` logs one warning saying so (:func:`exposure_message`), with any
  socket the start left open beyond loopback, unless the configuration in force
  (:func:`edge.endpoints.exposure.lsl_config`) already says ``ResolveScope = machine``.
"""

import importlib.util
import logging
import sys
from dataclasses import dataclass

import numpy as np

from edge.endpoints.contract import Source, SourceError
from edge.endpoints.exposure import Opened, lsl_config
from edge.endpoints.kind import Kind, section_of
from edge.errors import UserError
from edge.schema import Range

log = logging.getLogger(__name__)

MISSING = "LSL needs mne-lsl: pip install 'trr-edge[lsl]'"
#: A jump of the stamps beyond this (seconds) between two chunks is a gap in the stream.
GAP_S = 0.1
#: Unit strings (lower case) and the factor to µV; empty/"none"/"0" (no unit given) means µV.
UNITS = {"microvolts": 1.0, "microvolt": 1.0, "uv": 1.0, "µv": 1.0, "μv": 1.0, "-6": 1.0,
         "millivolts": 1e3, "millivolt": 1e3, "mv": 1e3, "-3": 1e3,
         "volts": 1e6, "volt": 1e6, "v": 1e6,
         "nanovolts": 1e-3, "nanovolt": 1e-3, "nv": 1e-3, "-9": 1e-3,
         "": 1.0, "none": 1.0, "0": 1.0}


def lsl_available():
    """True when mne-lsl can be imported (looked up, not imported)."""
    if "mne_lsl" in sys.modules:
        return sys.modules["mne_lsl"] is not None
    try:
        return importlib.util.find_spec("mne_lsl") is not None
    except (ImportError, ValueError):
        return False


def require_lsl():
    """Raise the one-line :data:`MISSING` when mne-lsl is not installed."""
    if not lsl_available():
        raise UserError(MISSING)


def import_lsl():
    """``mne_lsl.lsl``, imported on first use (it imports mne)."""
    try:
        import mne_lsl.lsl as lsl
    except ImportError as exc:
        raise UserError(MISSING) from exc
    return lsl


def check_name(text, arg):
    """The NAME of ``lsl:NAME``; refuses an empty or blank name."""
    name = arg.strip()
    if not name or name != arg:
        raise UserError(f"source {text!r}: give the LSL stream's name without surrounding "
                        "spaces: --source lsl:NAME (e.g. lsl:armband-emg)")
    require_lsl()
    return name


def unit_factor(units):
    """Factor to µV of a stream's channel units (None: not given, taken as µV)."""
    if not units:
        return 1.0
    found = {str(u).strip().lower() for u in units if u is not None}
    factors = {UNITS.get(u) for u in found}
    if None in factors or len(factors) > 1:
        raise ValueError(f"channel units {sorted(found)} are not one unit of voltage; send "
                         "microvolts (or mV, V, nV, which are converted)")
    return factors.pop() if factors else 1.0


def exposure_message(stream_name, scope, config_path, sender, exposed):
    """The start-up warning of an inlet whose discovery reaches beyond this machine."""
    listens = f"; it listens on {', '.join(exposed)}" if exposed else ""
    config = config_path or "its defaults (no lsl_api.cfg)"
    return (f"LSL inlet {stream_name!r}: liblsl looks the stream up on the network "
            f"(ResolveScope = {scope}: multicast and broadcast) and takes the first stream of "
            f"that name that answers, from any host (this one is from {sender}){listens}: "
            "anyone on the network can send the EMG that drives the hand. To take it from this "
            "machine only, set [multicast] ResolveScope = machine in lsl_api.cfg (LSLAPICFG), "
            "and [lab] KnownPeers = {HOST} for a sender on another host (liblsl configuration: "
            f"{config}; docs/deploy-pi.md, 'Network ports')")


class LslSource(Source):
    """An EMG stream found by name on the network.

    Parameters
    ----------
    stream_name : str
    resolve_s : float
        How long :meth:`start` looks for the stream before it fails (SourceError).
    poll_ms : float
        How long :meth:`read` waits for samples when none are there.
    """

    name = "lsl"
    no_data_hint = ("check that the sending program streams under that name and that LSL "
                    "discovery works here (docs/lsl.md: the loopback configuration)")

    def __init__(self, stream_name, resolve_s=2.0, poll_ms=5.0):
        super().__init__()
        self.stream_name = stream_name
        self.name = f"lsl:{stream_name}"
        self.resolve_s = float(resolve_s)
        self.poll_s = poll_ms / 1000.0
        self.stamps = None  # LSL timestamps of the last chunk read()
        self.factor = 1.0
        self.inlets = 0  # inlets opened over the run
        self._inlet = None
        self._last_stamp = None
        self.first_stamp = None  # the stamp of the first sample this source delivered
        self._new_inlet = False
        self._check = None
        self._exposure_named = False

    def expect(self, fs, n_channels, check=None):
        """What the bundle expects; ``check(fs, n_channels)`` raises with the bundle's words."""
        self.fs, self.n_channels = float(fs), int(n_channels)
        self._empty = np.zeros((self.n_channels, 0))
        self._check = check

    def _check_shape(self, sinfo):
        fs, n = sinfo.sfreq, sinfo.n_channels
        try:
            if self._check is not None:
                self._check(fs, n)
            elif n != self.n_channels or abs(fs - self.fs) > 1e-6 * self.fs:
                raise UserError(f"expected {self.n_channels} channels at {self.fs:g} Hz, the "
                                f"stream has {n} at {fs:g} Hz")
        except UserError as exc:
            raise SourceError(f"LSL stream {self.stream_name!r} does not fit the bundle: "
                              f"{exc}") from exc
        if isinstance(sinfo.dtype, str) or sinfo.dtype is str:
            raise SourceError(f"LSL stream {self.stream_name!r} carries strings; send EMG "
                              "as numbers (float32)")

    def start(self):

        lsl = import_lsl()
        watch = None if self._exposure_named else Opened()  # the first start is named
        try:
            found = lsl.resolve_streams(timeout=self.resolve_s, name=self.stream_name)
        except Exception as exc:  # noqa: BLE001 - liblsl errors are a source failure
            raise SourceError(f"LSL discovery failed: {exc}") from exc
        if not found:
            raise SourceError(f"no LSL stream named {self.stream_name!r} on the network: "
                              f"nothing answered in {self.resolve_s:g} s; start the sender, "
                              "or check the name and the network (docs/lsl.md)")
        sinfo = found[0]
        if len(found) > 1:
            log.warning("%d LSL streams are named %r; using the one from %s (source id %s)",
                        len(found), self.stream_name, sinfo.hostname, sinfo.source_id)
        self._check_shape(sinfo)
        try:
            # recover off: a lost stream is a stall, and the reconnect re-resolves it
            inlet = lsl.StreamInlet(sinfo, max_buffered=10, recover=False,
                                    processing_flags=("clocksync",))
            inlet.open_stream(timeout=self.resolve_s)
        except Exception as exc:  # noqa: BLE001
            raise SourceError(f"LSL stream {self.stream_name!r}: cannot open an inlet "
                              f"({exc})") from exc
        try:
            # the full description (channel units) comes with the inlet, not the resolve
            self.factor = unit_factor(inlet.get_sinfo(timeout=self.resolve_s)
                                      .get_channel_units())
        except ValueError as exc:
            inlet.close_stream()
            raise SourceError(f"LSL stream {self.stream_name!r}: {exc}") from exc
        except Exception as exc:  # noqa: BLE001 - liblsl's timeout and errors
            inlet.close_stream()
            raise SourceError(f"LSL stream {self.stream_name!r}: no description ({exc})") \
                from exc
        self._inlet = inlet
        self.inlets += 1
        self._new_inlet = True
        log.info("LSL stream %r from %s: %d channels at %g Hz", self.stream_name,
                 sinfo.hostname, sinfo.n_channels, sinfo.sfreq)
        if watch is not None:  # once, not on every reconnect
            self._exposure_named = True
            path, cfg = lsl_config()
            scope = cfg.get("multicast.ResolveScope", "site")
            exposed = watch.exposed()
            if scope != "machine" or exposed:
                log.warning("%s", exposure_message(self.stream_name, scope, path,
                                                   sinfo.hostname, exposed))

    def stop(self):
        inlet, self._inlet = self._inlet, None
        if inlet is not None:
            try:
                inlet.close_stream()
            except Exception as exc:  # noqa: BLE001 - the stream is gone anyway
                log.debug("closing the LSL inlet: %s", exc)

    def read(self):
        if self._inlet is None:
            raise SourceError(f"LSL stream {self.stream_name!r} is not open")
        try:
            data, ts = self._inlet.pull_chunk(timeout=self.poll_s)
        except Exception as exc:  # noqa: BLE001 - a lost stream (liblsl's own error types)
            raise SourceError(f"LSL stream {self.stream_name!r} lost: {exc}") from exc
        if len(ts) == 0:
            return self._empty
        ts = np.array(ts, dtype=float)  # copies: mne-lsl reuses its buffers between pulls
        if self._last_stamp is not None:
            jump = ts[0] - self._last_stamp
            if self._new_inlet or jump > GAP_S:
                self._gap = True
                self.dropped += max(int(round(jump * self.fs)) - 1, 0)
        self._new_inlet = False
        if self.first_stamp is None:
            self.first_stamp = float(ts[0])
        self._last_stamp = ts[-1]
        self.stamps = ts
        chunk = np.array(data, dtype=float).T
        return chunk * self.factor if self.factor != 1.0 else chunk


@dataclass
class LslConfig:
    resolve_s: float = 2.0  # how long a start/reconnect looks for the stream


class LslSourceKind(Kind):
    name, form = "lsl", "lsl:NAME"
    roles = ("source",)
    summary = "an LSL stream of EMG found by name (needs the lsl extra; docs/lsl.md)"
    section, settings = "lsl", LslConfig
    ranges = {"resolve_s": Range(0, lo_open=True, hi=60)}  # a start blocks the loop this long

    def parse(self, text, arg, sep, role):
        return check_name(text, arg)  # parsed without the network; needs the lsl extra

    def open(self, endpoint, config, bundle, role):
        return LslSource(endpoint.arg, resolve_s=section_of(config, self).resolve_s)


KINDS = (LslSourceKind(),)
