"""The typed-configuration machinery: sections of typed keys, ranges, and a safe YAML read.

A leaf of the package (it imports nothing of it but :mod:`edge.errors`): the daemon's own
sections (:mod:`edge.config`) and every endpoint kind's section (its module in
:mod:`edge.sources`, :mod:`edge.sinks`, or a plug-in) are plain dataclasses checked by the same
functions here.

- :class:`Range` — the interval a number must lie in, and how a message states it.
- :func:`coerce` — one value against its annotation (ints for floats, never booleans for
  numbers, no NaN or infinities).
- :func:`build` — a mapping of keys into a section dataclass, refusing unknown keys.
- :func:`iter_values` and :func:`check_keys` — every leaf key of a built config against its
  type, choices and range.
- :func:`parse_config_bytes` / :func:`read_config_bytes` — a config file's bytes into a
  mapping, refused unparsed when too large, not UTF-8, too deep, or using aliases or repeated
  keys.
"""

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass

from edge.errors import UserError

MAX_BYTES = 1_000_000  # a config is a page of keys; refuse anything far larger unparsed
MAX_DEPTH = 20  # nesting levels of lists and mappings (the schema itself uses 4)
DAY_S = 86400.0

_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               list: "a list", dict: "a mapping"}


@dataclass(frozen=True)
class Range:
    """An interval a number must lie in; ``None`` bounds are open-ended.

    ``lo_open``/``hi_open`` exclude the bound itself (``> 0`` rather than ``>= 0``).
    """

    lo: float | None = None
    lo_open: bool = False
    hi: float | None = None
    hi_open: bool = False

    def contains(self, x):
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def describe(self):
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {_number_text(self.lo)}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {_number_text(self.hi)}")
        return " and ".join(parts)


def _number_text(x):
    """A bound as written in messages and docs: whole numbers in full, others short."""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


POSITIVE = Range(0, lo_open=True)
PERIOD_S = Range(0, lo_open=True, hi=DAY_S)  # beyond a day, sleeps overflow or mean nothing
PERIOD_MS = Range(0, lo_open=True, hi=DAY_S * 1000)



def _describe(tp):
    return _TYPE_NAMES.get(tp, tp.__name__)


def where_prefix(where):
    return f"{where}: " if where else ""


def coerce(value, tp, key, where=""):
    """Check ``value`` against the annotation ``tp``; ints are accepted for floats.

    Booleans are never numbers, and NaN or an infinity is refused for every number.
    """
    optional = False
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        # --- a key of several types (view: a port number or a "[HOST:]PORT" string)
        if len(args) > 1 and value is not None:
            for a in args:
                try:
                    return coerce(value, a, key, where)
                except UserError:
                    pass
            raise UserError(f"{where_prefix(where)}config key '{key}' must be "
                            f"{' or '.join(_describe(a) for a in args)} or null, got "
                            f"{short(value)} ({type(value).__name__})")
        # --- end
        optional, tp = True, args[0]
    if value is None:
        if optional:
            return None
        raise UserError(f"{where_prefix(where)}config key '{key}' must be {_describe(tp)}, "
                        "got null")
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise UserError(f"{where_prefix(where)}config key '{key}' must be a finite number, got "
                            f"{value!r}; NaN and infinities are not allowed")
        return number
    if tp is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if tp in (str, bool, list, dict) and isinstance(value, tp):
        return value
    raise UserError(f"{where_prefix(where)}config key '{key}' must be {_describe(tp)}"
                    f"{' or null' if optional else ''}, got {short(value)} "
                    f"({type(value).__name__})")


def short(value, limit=60):
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "…"


_HINTS = {}


def _hints(cls):
    """The resolved annotations of a config section (cached: resolving them is slow)."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _name(key, limit=60):
    """A key as written in a message: a string without quotes, anything else as repr."""
    text = key if isinstance(key, str) else repr(key)
    return text if len(text) <= limit else text[:limit] + "…"


def build(cls, data, prefix, where):
    """The section ``cls`` from the mapping ``data`` (keys under ``prefix``), every value
    coerced to its annotation; an unknown key is refused, naming the valid ones."""
    if not isinstance(data, dict):
        raise UserError(f"{where}: '{prefix.rstrip('.') or 'the top level'}' must be a mapping "
                        f"of keys, got {type(data).__name__}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise UserError(
            f"{where}: unknown config key '{prefix}{_name(unknown[0])}'; valid keys"
            f"{' in ' + prefix.rstrip('.') if prefix else ''}: {', '.join(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        tp, key = hints[name], prefix + name
        if dataclasses.is_dataclass(tp):
            kwargs[name] = build(tp, value, key + ".", where)
        else:
            kwargs[name] = coerce(value, tp, key, where)
    return cls(**kwargs)


def iter_values(cfg, prefix=""):
    """``(dotted key, annotation, value, default)`` for every leaf key of a config."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            yield from iter_values(value, prefix + f.name + ".")
        else:
            default = f.default if f.default is not dataclasses.MISSING else None
            yield prefix + f.name, hints[f.name], value, default


def check_keys(cfg, ranges, choices, where=""):
    """Every leaf key of ``cfg`` against its type, ``choices[key]`` and ``ranges[key]``.

    Raises
    ------
    UserError
        Naming the key, the allowed values and the value found.
    """
    for key, tp, value, default in iter_values(cfg):
        value = coerce(value, tp, key, where)
        if key in choices and value not in choices[key]:
            raise UserError(f"{where_prefix(where)}config key '{key}' must be one of "
                            f"{', '.join(choices[key])}, got {short(value)}")
        rng = ranges.get(key)
        if rng is not None and value is not None and not rng.contains(value):
            raise UserError(f"{where_prefix(where)}config key '{key}' must be {rng.describe()}, "
                            f"got {value!r}; set a value in that range or delete the key for "
                            f"the default ({'null' if default is None else repr(default)})")



def _scan(text, where, loader_cls):
    """Refuse aliases, repeated keys, several documents and deep nesting from the event
    stream, before anything is built (the composer and constructor recurse, and an alias
    bomb expands only when built or walked)."""
    import yaml

    loader = loader_cls(text)
    stack = []  # per open collection: None for a list, [expecting_key, keys seen] for a mapping
    documents = 0

    def value_done():
        if stack and stack[-1] is not None:
            stack[-1][0] = True

    try:
        while loader.check_event():
            ev = loader.get_event()
            if isinstance(ev, yaml.AliasEvent):
                raise UserError(f"{where}: YAML aliases (*{ev.anchor}) are not allowed in a "
                                "config; write the value out where it is used")
            if isinstance(ev, yaml.DocumentStartEvent):
                documents += 1
                if documents > 1:
                    raise UserError(f"{where} holds more than one YAML document (---); keep "
                                    "one mapping of keys")
            elif isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                if stack and stack[-1] is not None and stack[-1][0]:
                    raise UserError(f"{where}: a list or mapping is used as a key; keys are "
                                    "plain names")
                if len(stack) >= MAX_DEPTH:
                    raise UserError(f"{where} nests lists or mappings deeper than {MAX_DEPTH} "
                                    "levels; a config needs at most 4")
                stack.append([True, set()] if isinstance(ev, yaml.MappingStartEvent) else None)
            elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                stack.pop()
                value_done()
            elif isinstance(ev, yaml.ScalarEvent):
                top = stack[-1] if stack else None
                if top is not None and top[0]:
                    if ev.value in top[1] and ev.value != "<<":
                        raise UserError(f"{where}: config key '{_name(ev.value)}' "
                                        "appears twice in one mapping; keep one")
                    top[1].add(ev.value)
                    top[0] = False
                else:
                    value_done()
    except yaml.YAMLError as exc:
        raise UserError(f"{where} is not valid YAML: {exc}") from exc
    finally:
        loader.dispose()


def parse_config_bytes(raw, where="config"):
    """The mapping of a config file's bytes, refused unparsed when too large, not UTF-8,
    too deep, or using aliases; ``{}`` for an empty file.

    Raises
    ------
    UserError
    """
    import yaml

    if len(raw) > MAX_BYTES:
        raise UserError(f"{where} is larger than 1 MB (more than {MAX_BYTES} bytes read); a "
                        "config is a short YAML mapping, see systemd/config.example.yaml")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{where} is not UTF-8 text (byte {exc.start}: "
                        f"{raw[exc.start:exc.start + 1]!r}); save it as UTF-8") from exc
    loader_cls = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    _scan(text, where, loader_cls)
    try:
        data = yaml.load(text, Loader=loader_cls)  # noqa: S506 - a safe loader
    except yaml.YAMLError as exc:
        raise UserError(f"{where} is not valid YAML: {exc}") from exc
    except RecursionError as exc:  # kept as a backstop: _scan bounds the depth
        raise UserError(f"{where} nests too deeply") from exc
    return {} if data is None else data


def read_config_bytes(path, where):
    try:
        with open(path, "rb") as f:
            # the size first: a huge file is refused without reading it
            size = os.fstat(f.fileno()).st_size
            if size > MAX_BYTES:
                raise UserError(f"{where} is larger than 1 MB ({size} bytes, the limit is "
                                f"{MAX_BYTES}); a config is a short YAML mapping, see "
                                "systemd/config.example.yaml")
            return f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise UserError(f"cannot read {where}: {exc.strerror or exc}; check the path and its "
                        "permissions") from exc
