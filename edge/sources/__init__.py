"""EMG sources: the armband (MindRove SDK, live or playback file), a replayed recording,
and the live synthetic generator.  All deliver chunks of shape ``(8, n)`` in µV.

A source string selects one: ``synthetic``, ``mindrove``, ``playback:FILE.csv``,
``replay:REC.fif`` (or ``.csv``), ``lsl:NAME`` (a Lab Streaming Layer stream,
:mod:`edge.sources.lsl`).  :func:`parse_source` checks a string without opening
anything (``trr-edge check`` uses it); :func:`open_source` builds the source from it.
"""

import logging
import os

import numpy as np

from edge.errors import UserError

log = logging.getLogger(__name__)


class SourceError(Exception):
    """The source failed (disconnected, SDK error); the daemon reconnects."""


class Source:
    """Base class: a stream of EMG chunks.

    Attributes
    ----------
    fs : float
    n_channels : int
    paced : bool
        True when chunks arrive in real time (a device, or a paced replay).
    finished : bool
        True once a finite source has delivered everything.
    dropped : int
        Samples known to be lost (package-number gaps).
    """

    fs = 500.0
    n_channels = 8
    paced = True
    name = "source"
    #: What to check when the source never delivers a sample (said in the log).
    no_data_hint = "check that the source is connected and streaming"

    def __init__(self):
        self.finished = False
        self.dropped = 0
        self._gap = False
        self._empty = np.zeros((self.n_channels, 0))

    def start(self):
        """Connect and start streaming."""

    def stop(self):
        """Stop streaming and release the device; idempotent."""

    def read(self):
        """The samples that arrived since the last call, shape (n_channels, n).

        Waits briefly (a few ms) when nothing is there, so a caller's loop does not
        spin; returns an empty chunk rather than blocking for long.
        """
        raise NotImplementedError

    def take_gap(self):
        """True once after samples were lost: the next chunk does not follow the last one."""
        gap, self._gap = self._gap, False
        return gap

    def reconnect(self):
        self.stop()
        self.start()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()


REPLAY_SUFFIXES = (".fif", ".h5", ".hdf5", ".csv", ".tsv", ".txt")  # what replay.read_emg reads
SOURCE_FORMS = "synthetic, mindrove, playback:FILE.csv, replay:REC.fif or lsl:NAME"


def parse_source(text):
    """Split and check a source string without opening anything; ``(kind, argument)``.

    The one parser of source strings: :func:`open_source` calls it, and so does
    :func:`edge.validate.validate` for ``trr-edge check``.  It checks the kind, that
    ``playback:`` and ``replay:`` name an existing file (of a replayable type) and that the
    other kinds take no argument.

    Raises
    ------
    UserError
    """
    if not isinstance(text, str):
        raise UserError(f"source must be a string ({SOURCE_FORMS}), got {type(text).__name__}")
    kind, sep, arg = text.partition(":")
    if kind in ("synthetic", "mindrove"):
        if sep:
            fix = " (a file is streamed with playback:FILE.csv)" if kind == "mindrove" else ""
            raise UserError(f"source {text!r}: {kind} takes no argument; write '{kind}'{fix}")
        return kind, ""
    if kind == "playback":
        if not arg:
            raise UserError("playback needs a file: --source playback:FILE.csv")
        if not os.path.isfile(arg):
            raise UserError(f"playback file {arg} does not exist; write one with "
                            "'trr-edge record-playback REC.fif OUT.csv'")
        return kind, arg
    if kind == "replay":
        if not arg:
            raise UserError("replay needs a recording: --source replay:REC.fif")
        if not os.path.isfile(arg):
            raise UserError(f"recording {arg} does not exist; give an existing .fif recording "
                            "or SDK .csv file: --source replay:REC.fif")
        if os.path.splitext(arg)[1].lower() not in REPLAY_SUFFIXES:
            raise UserError(f"cannot replay {arg}: use a .fif or emg2pose .hdf5 recording or an "
                            "SDK .csv file")
        return kind, arg
    # --- lsl:NAME (edge/sources/lsl.py): parsed without the network; needs the lsl extra
    if kind == "lsl":
        from edge.sources.lsl import check_name

        return kind, check_name(text, arg)
    # --- end lsl
    raise UserError(f"unknown source {text!r}; use {SOURCE_FORMS}")


#: ``(fs, n_channels)`` of the source kinds whose stream shape is fixed: the synthetic source
#: and the armband's Wi-Fi board (live or its playback board); a replayed file is read when
#: it is opened.
FIXED_SHAPES = {"synthetic": (Source.fs, Source.n_channels),
                "mindrove": (500.0, 8), "playback": (500.0, 8)}


def source_shape(text):
    """``(fs, n_channels)`` the source ``text`` will give, or None when only opening it tells
    (a ``replay:`` file); checks the string like :func:`parse_source`."""
    return FIXED_SHAPES.get(parse_source(text)[0])


def open_source(text, config=None):
    """Build a source from its string (``synthetic``, ``mindrove``, ``playback:F``, ``replay:F``).

    Parameters
    ----------
    text : str
    config : edge.config.Config, optional
        Source options (board parameters, synthetic seed, replay pacing).
    """
    from edge.config import Config

    cfg = config or Config()
    kind, arg = parse_source(text)
    if kind == "synthetic":
        from edge.sources.synthetic import SyntheticSource

        s = cfg.synthetic
        return SyntheticSource(seed=s.seed, subject=s.subject, chunk_ms=s.chunk_ms)
    if kind in ("mindrove", "playback"):
        from edge.sources.mindrove import MindroveSource

        m = cfg.mindrove
        return MindroveSource(playback_file=arg or None, ip_address=m.ip_address,
                              ip_port=m.ip_port, timeout_s=m.timeout_s,
                              buffer_samples=m.buffer_samples,
                              package_modulo=m.package_modulo, poll_ms=m.poll_ms)
    # --- lsl:NAME: resolved when started (docs/lsl.md)
    if kind == "lsl":
        from edge.sources.lsl import LslSource

        return LslSource(arg, resolve_s=cfg.lsl.resolve_s)
    # --- end lsl
    from edge.sources.replay import ReplaySource

    return ReplaySource(arg, realtime=cfg.replay.realtime, chunk=cfg.replay.chunk)
