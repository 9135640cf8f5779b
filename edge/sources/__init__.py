"""EMG sources: the armband (MindRove SDK, live or playback file), a replayed recording,
an LSL stream and the live synthetic generator.  All deliver chunks of shape ``(8, n)`` in µV.

Each kind lives in its own module with its grammar, config section, check and open
(:class:`edge.endpoints.kind.Kind`): :mod:`.synthetic` (``synthetic``), :mod:`.mindrove`
(``mindrove``, ``playback:FILE.csv``), :mod:`.replay` (``replay:REC.fif``), :mod:`.lsl`
(``lsl:NAME``); :mod:`edge.endpoints.registry` maps names to kinds, plug-ins included. The
base class :class:`Source` and :class:`SourceError` are the contract's
(:mod:`edge.endpoints.contract`).

The functions here are the source side of the registry by their older names:
:func:`parse_source` checks a string without opening anything (``trr-edge check``),
:func:`open_source` builds the source from it, :func:`source_shape` says the stream's shape
where the kind fixes it.
"""

from edge.endpoints import registry
from edge.endpoints.contract import Source, SourceError

__all__ = ["FIXED_SHAPES", "Source", "SourceError", "open_source", "parse_source",
           "source_shape"]


def parse_source(text):
    """Split and check a source string without opening anything; ``(kind, argument)``.

    Raises
    ------
    UserError
    """
    endpoint = registry.parse(text, "source")
    return endpoint.name, endpoint.arg if endpoint.arg is not None else ""


def source_shape(text):
    """``(fs, n_channels)`` the source ``text`` will give, or None when only opening it tells
    (a ``replay:`` file, an LSL stream); checks the string like :func:`parse_source`."""
    endpoint = registry.parse(text, "source")
    return endpoint.kind.shape(endpoint)


def open_source(text, config=None):
    """Build (not start) the source a string names, with the options of ``config``."""
    endpoint = registry.parse(text, "source")
    return endpoint.kind.open(endpoint, config, None, "source")


def __getattr__(name):
    if name == "FIXED_SHAPES":  # {kind: (fs, n_channels)} of the kinds that fix their shape
        return {n: k.shape(None) for n, k in registry.kinds("source").items()
                if k.shape(None) is not None}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
