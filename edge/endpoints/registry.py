"""The registry of endpoint kinds: name → :class:`~edge.endpoints.kind.Kind`.

The built-in kinds are listed in :data:`BUILTIN`; installed packages add kinds under the
entry-point group :data:`ENTRY_POINT_GROUP` (``trr_edge.endpoints``; the object is a
:class:`~edge.endpoints.kind.Kind` or a tuple of them), as the hand bridge does for its
``serial`` and ``leap`` hands. Hand plug-ins of the older group ``trr_edge.sinks`` (a factory
``factory(argument, bundle=..., config=...)``) are still served, as hand kinds without a config
section of their own.

Everything that reads an endpoint string asks here: the config (its sections and keys,
:func:`sections`, :func:`keyed_kinds`), the validation (:func:`parse`), the daemon (the kinds'
``open``), ``--help`` (:func:`forms`). A plug-in that fails to load is left out with a warning:
a broken extra package never stops the daemon.
"""

import dataclasses
import logging
from importlib.metadata import entry_points

from edge.endpoints.kind import ROLE_WORDS, ROLES, Endpoint, Kind
from edge.errors import UserError
from edge.sinks import basic as _basic_sinks
from edge.sinks import lsl as _lsl_sink
from edge.sources import lsl as _lsl_source
from edge.sources import mindrove as _mindrove
from edge.sources import replay as _replay
from edge.sources import synthetic as _synthetic
from edge.view import endpoint as _view

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "trr_edge.endpoints"
LEGACY_SINK_GROUP = "trr_edge.sinks"

#: The kinds of this package, in the order ``--help`` lists them. A new built-in kind: its
#: module, and one entry here.
BUILTIN = (*_synthetic.KINDS, *_mindrove.KINDS, *_replay.KINDS, *_lsl_source.KINDS,
           *_basic_sinks.KINDS, *_lsl_sink.KINDS, *_view.KINDS)

_KINDS = None  # every Kind, once loaded
_RESERVED = set()  # config names that are not the kinds' (the daemon's own keys and sections)


class LegacyHandKind(Kind):
    """A hand plug-in of the ``trr_edge.sinks`` group: ``NAME:PORT`` built by its factory."""

    roles = ("hand",)

    def __init__(self, name, entry):
        self.name, self._entry = name, entry
        self.form = f"{name}:PORT"
        self.summary = f"a hand ({entry.value})"

    def parse(self, text, arg, sep, role):
        if not arg.strip():
            raise UserError(f"hand {self.name} needs a port: --hand {self.name}:/dev/ttyUSB0")
        return arg

    def check(self, endpoint, config, bundle, role):
        self.open(endpoint, config, bundle, role)  # built, never opened: no port, no thread

    def open(self, endpoint, config, bundle, role):
        return self._entry.load()(endpoint.arg, bundle=bundle, config=config)


def _plugins():
    """The kinds installed packages register (entry points), each checked; broken ones left
    out with a warning."""
    found = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of a plug-in leaves it out
            log.warning("endpoint plug-in %s (%s) failed to load (%s: %s); it is left out (a "
                        "kind's module imports edge.endpoints and edge.schema, never "
                        "edge.config)", ep.name, ep.value, type(exc).__name__, exc)
            continue
        items = obj if isinstance(obj, (tuple, list)) else (obj,)
        for kind in items:
            if not isinstance(kind, Kind) or not kind.name or \
                    not set(kind.roles) <= set(ROLES) or not kind.roles:
                log.warning("endpoint plug-in %s (%s) is not an endpoint kind with a name and "
                            "roles of %s; it is left out", ep.name, ep.value, ", ".join(ROLES))
                continue
            found.append(kind)
    return found


def _clash(kind, table):
    """Why a plug-in's kind cannot join ``table``, or None."""
    if any(k.name == kind.name and set(k.roles) & set(kind.roles) for k in table):
        return "its name is one already registered for that role"
    if kind.section is not None:
        if not (isinstance(kind.section, str) and kind.section.isidentifier()) or \
                not dataclasses.is_dataclass(kind.settings):
            return "its config section needs a name and a dataclass of settings"
        if kind.section in _RESERVED or any(
                kind.section in (k.section, k.key) and kind.settings is not k.settings
                for k in table):
            return f"its config section {kind.section!r} is a name already in use"
    if kind.key is not None and (kind.key in _RESERVED or any(
            kind.key in (k.section, k.key) for k in table)):
        return f"its config key {kind.key!r} is a name already in use"
    return None


def reserve(names):
    """The config's own names (top-level keys and sections): no plug-in kind may take one; a
    kind already loaded that does is left out with a warning."""
    global _KINDS
    _RESERVED.update(names)
    if _KINDS is not None:
        builtin = set(map(id, BUILTIN))
        keep = []
        for kind in _KINDS:
            why = None if id(kind) in builtin else _clash(kind, keep)
            if why:
                log.warning("endpoint plug-in kind %r is left out: %s", kind.name, why)
            else:
                keep.append(kind)
        _KINDS = keep


def all_kinds():
    """Every registered kind, built-ins first, then the plug-ins; a plug-in whose name (for
    its roles), config section or key is taken is left out with a warning."""
    global _KINDS
    if _KINDS is None:
        table = list(BUILTIN)
        for kind in _plugins():
            why = _clash(kind, table)
            if why:
                log.warning("endpoint plug-in kind %r is left out: %s", kind.name, why)
                continue
            table.append(kind)
        for ep in entry_points(group=LEGACY_SINK_GROUP):
            if not any(k.name == ep.name and "hand" in k.roles for k in table):
                table.append(LegacyHandKind(ep.name, ep))
        _KINDS = table
    return list(_KINDS)


def kinds(role):
    """``{name: Kind}`` of the kinds that may serve ``role`` (sources and sinks are separate
    name spaces: ``lsl`` is a source and a sink)."""
    return {k.name: k for k in all_kinds() if role in k.roles}


def forms(role, joiner=" or "):
    """The spec strings of ``role``'s kinds as a message lists them: ``"a, b or c"``."""
    names = [k.form for k in kinds(role).values() if k.key is None]
    if role == "observer":  # few, and said by name: the LSL stream first
        names.sort()
    if len(names) < 2:
        return "".join(names)
    return ", ".join(names[:-1]) + joiner + names[-1]


def summaries():
    """One line per kind set by a spec string, ``"form (roles): summary"``, for ``--help``."""
    return [f"  {k.form} ({', '.join(ROLE_WORDS[r] for r in k.roles)}): {k.summary}"
            for k in all_kinds() if k.key is None]


def parse(text, role):
    """The :class:`Endpoint` a spec string names for ``role``, checked by its kind's grammar
    without opening anything.

    Raises
    ------
    UserError
        Not a string, an unknown kind (listing the forms of ``role``), a kind of another role,
        or the kind's own refusal of the argument.
    """
    word = ROLE_WORDS[role]
    if role == "observer":
        if not isinstance(text, str):
            raise UserError(f"also: each entry must be a string ({forms(role)}), got "
                            f"{type(text).__name__}")
    elif not isinstance(text, str):
        listed = forms(role) if role == "source" else forms(role, ", ")
        raise UserError(f"{word} must be a string ({listed}), got {type(text).__name__}")
    name, sep, arg = text.partition(":")
    kind = kinds(role).get(name)
    if kind is None or kind.key is not None:
        if role == "observer":
            raise UserError(f"also {text!r} is not an observer output; use {forms(role)} "
                            "(a hand goes in --hand / 'hand:')")
        if role == "source":
            raise UserError(f"unknown source {text!r}; use {forms(role)}")
        raise UserError(f"unknown {word} {text!r}; use one of {forms(role, ', ')}")
    return Endpoint(kind, text, _as_user_error(text, role,
                                               lambda: kind.parse(text, arg, sep, role)))


def _as_user_error(text, role, call):
    """``call()``; a kind's ``ValueError`` (a bad argument or option) becomes the one message
    ``ROLE 'TEXT' cannot be used: ...`` of every kind, built-in or plug-in."""
    try:
        return call()
    except ValueError as exc:
        raise UserError(f"{ROLE_WORDS[role]} {text!r} cannot be used: {exc}") from exc


def check(endpoint, config, bundle, role):
    """The kind's :meth:`~edge.endpoints.kind.Kind.check` of ``endpoint``; a ``ValueError``
    of the kind's becomes a :class:`UserError` naming the string."""
    _as_user_error(endpoint.text, role,
                   lambda: endpoint.kind.check(endpoint, config, bundle, role))


def open_endpoint(endpoint, config, bundle, role):
    """The kind's :meth:`~edge.endpoints.kind.Kind.open` of ``endpoint`` (built, not
    started), with the errors of :func:`check`."""
    return _as_user_error(endpoint.text, role,
                          lambda: endpoint.kind.open(endpoint, config, bundle, role))


def sections():
    """``[(section name, settings dataclass, ranges, choices)]`` of every kind's config
    section, each once, in registry order."""
    seen, out = set(), []
    for kind in all_kinds():
        if kind.section is not None and kind.section not in seen:
            seen.add(kind.section)
            out.append((kind.section, kind.settings, dict(kind.ranges), dict(kind.choices)))
    return out


def keyed_kinds():
    """The kinds selected by a top-level config key of their own (the view)."""
    return [k for k in all_kinds() if k.key is not None]


def restart_only_keys():
    """The config keys of endpoints, which a reload does not apply: an endpoint is opened once
    (its sections and keys keep their running values until a restart)."""
    out = []
    for kind in all_kinds():
        for key in (kind.section, kind.key):
            if key is not None and key not in out:
                out.append(key)
    return tuple(out)
