"""The endpoints: what the processing path reads EMG from and sends angles to.

- :mod:`edge.endpoints.contract` — the contract every endpoint implements: the
  :class:`~edge.endpoints.contract.Source` base class, the
  :class:`~edge.endpoints.contract.Sink` protocol with its defaults
  (:class:`~edge.endpoints.contract.BaseSink`) and the one
  :class:`~edge.endpoints.contract.NullSink`.
- :mod:`edge.endpoints.kind` — :class:`~edge.endpoints.kind.Kind`, what one kind of endpoint
  owns: its spec-string grammar, its config section, its ``check`` (nothing opened) and its
  ``open``; :class:`~edge.endpoints.kind.Endpoint`, a parsed spec string.
- :mod:`edge.endpoints.registry` — the registry: name → kind, the built-in kinds and those
  installed packages register under the entry-point group ``trr_edge.endpoints``.
- :mod:`edge.endpoints.exposure` — what the daemon can be reached on (the sockets endpoints
  open beyond loopback).

The kinds themselves live one per module: sources in :mod:`edge.sources` (synthetic,
mindrove and playback, replay, lsl), sinks in :mod:`edge.sinks` (none and stdout, lsl), the
live view in :mod:`edge.view.endpoint`, the hands in :mod:`firmware_bridge.sink` (serial,
leap). Adding a kind is one new module registered in one line (:data:`BUILTIN` of
:mod:`edge.endpoints.registry`) or by an entry point; see ``docs/endpoints.md``.

This ``__init__`` imports nothing, so a kind module can import the contract without loading
the registry (which imports every kind).
"""
