"""EMG sources: the armband (MindRove SDK, live or playback file), a replayed recording,
an LSL stream and the live synthetic generator.  All deliver chunks of shape ``(8, n)`` in µV.

Each kind lives in its own module with its grammar, config section, check and open
(:class:`edge.endpoints.kind.Kind`): :mod:`.synthetic` (``synthetic``), :mod:`.mindrove`
(``mindrove``, ``playback:FILE.csv``), :mod:`.replay` (``replay:REC.fif``), :mod:`.lsl`
(``lsl:NAME``); :mod:`edge.endpoints.registry` maps names to kinds, plug-ins included, and
:mod:`edge.endpoints.build` builds a source from its string. The base class :class:`Source`
and :class:`SourceError` are the contract's (:mod:`edge.endpoints.contract`), re-exported
here.

This ``__init__`` imports only the contract: the registry imports the modules of this package.
"""

from edge.endpoints.contract import Source, SourceError

__all__ = ["Source", "SourceError"]
