"""The daemon's YAML configuration: sections of typed keys, checked strictly.

:func:`load_config` is the typed parse: the file is refused before YAML parsing when it is
larger than :data:`MAX_BYTES`, not UTF-8, nested deeper than :data:`MAX_DEPTH`, uses aliases
(``*name``, the "billion laughs" bomb) or repeats a key; an unknown key or a value of the
wrong type is an error that names the key and the expected type; NaN and infinities are
refused wherever a number is read.  It then runs the bundle-independent part of
:func:`edge.validate.validate`, the one semantic validation that ``check``, ``run``,
``replay`` and :class:`edge.daemon.Daemon` share.  The allowed range of each number is in
:data:`RANGES`.  Command-line flags override the file.  Every key is documented in
``docs/config.md``; ``systemd/config.example.yaml`` is a commented example.
"""

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from edge.errors import UserError

MAX_BYTES = 1_000_000  # a config is a page of keys; refuse anything far larger unparsed
MAX_DEPTH = 20  # nesting levels of lists and mappings (the schema itself uses 4)
SERIAL_FAILSAFE_MS = 250.0  # the firmware's own timeout (DESIGN.md, wire protocol v1)
_DAY_S = 86400.0


@dataclass
class MindroveConfig:
    ip_address: str | None = None
    ip_port: int | None = None
    timeout_s: float = 3.0
    buffer_samples: int = 5000
    package_modulo: int = 256
    poll_ms: float = 5.0


@dataclass
class SyntheticConfig:
    seed: int = 0
    subject: int = 1
    chunk_ms: float = 20.0


@dataclass
class ReplayConfig:
    realtime: bool = True
    chunk: int = 25


@dataclass
class StreamConfig:
    stall_ms: float = 200.0
    saturation_uv: float | None = 100000.0
    settle_samples: int = 100
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 5.0


@dataclass
class GuardConfig:
    smoothing: str = "none"
    min_cutoff: float = 1.0
    beta: float = 0.4
    d_cutoff: float = 1.0
    max_speed_dps: float | None = 360.0
    safe_after_ms: float = 250.0
    safe_pose: list | None = None


@dataclass
class SerialConfig:
    baud: int = 115200
    heartbeat_ms: float = 100.0
    reopen_s: float = 0.5


@dataclass
class LeapConfig:
    baud: int = 4000000
    torque_off_on_exit: bool = True
    mapping: dict | None = None


@dataclass
class MonitorConfig:
    summary_every_s: float = 10.0
    sample_every_s: float = 1.0
    sysfs_root: str = "/"


@dataclass
class AdaptConfig:
    seconds: float = 60.0
    rate: float = 0.0
    # on: measured on re-donned synthetic sessions, re-centring alone brought the error from
    # 0.93 to 0.89 of the mean pose's, re-centring + the rotation estimate to 0.46
    # (docs/evaluation/redonning.md); it keeps the identity unless a rotation is clearly closer
    rotation: bool = True


@dataclass
class PotatoConfig:
    threshold_sigma: float = 3.0


# --- LSL (docs/lsl.md): the lsl:NAME source's options
@dataclass
class LslConfig:
    resolve_s: float = 2.0  # how long a start/reconnect looks for the stream
# --- end LSL


@dataclass
class Config:
    bundle: str | None = None
    source: str = "synthetic"
    hand: str = "none"
    rate_hz: float = 10.0
    telemetry: str | None = None
    duration_s: float | None = None
    quantized: bool = False
    log_level: str = "info"
    view: int | str | None = None  # live view: "[HOST:]PORT" or a port; null: off (edge/view)
    mindrove: MindroveConfig = field(default_factory=MindroveConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    leap: LeapConfig = field(default_factory=LeapConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    potato: PotatoConfig = field(default_factory=PotatoConfig)
    # --- LSL: observer outputs beside the hand (lsl[:NAME], stdout) and the lsl source
    also: list | None = None
    lsl: LslConfig = field(default_factory=LslConfig)
    # --- end LSL


CHOICES = {"guard.smoothing": ("none", "one_euro"),
           "log_level": ("debug", "info", "warning", "error")}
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


_POSITIVE = Range(0, lo_open=True)
_PERIOD_S = Range(0, lo_open=True, hi=_DAY_S)  # beyond a day, sleeps overflow or mean nothing
_PERIOD_MS = Range(0, lo_open=True, hi=_DAY_S * 1000)

# The allowed values of every number of the schema (null, where a key allows it, is not
# checked against the range: it means "off" or "the default").
RANGES = {
    "rate_hz": _POSITIVE,
    "duration_s": _POSITIVE,
    "mindrove.ip_port": Range(1, hi=65535),
    "mindrove.timeout_s": _PERIOD_S,
    "mindrove.buffer_samples": Range(1, hi=10_000_000),
    "mindrove.package_modulo": Range(1, hi=2 ** 32),
    "mindrove.poll_ms": Range(0, lo_open=True, hi=1000),
    "synthetic.seed": Range(0, hi=2 ** 63 - 1),
    "synthetic.subject": Range(0, hi=2 ** 63 - 1),
    "synthetic.chunk_ms": Range(0, lo_open=True, hi=1000),
    "replay.chunk": Range(1, hi=1_000_000),
    "stream.stall_ms": _PERIOD_MS,
    "stream.saturation_uv": _POSITIVE,
    "stream.settle_samples": Range(0, hi=10_000_000),
    "stream.reconnect_min_s": _PERIOD_S,
    "stream.reconnect_max_s": _PERIOD_S,
    "guard.min_cutoff": _POSITIVE,
    "guard.beta": Range(0),
    "guard.d_cutoff": _POSITIVE,
    "guard.max_speed_dps": _POSITIVE,
    "guard.safe_after_ms": _PERIOD_MS,
    "serial.baud": Range(1, hi=2 ** 31 - 1),
    "serial.heartbeat_ms": Range(0, lo_open=True, hi=SERIAL_FAILSAFE_MS, hi_open=True),
    "serial.reopen_s": _PERIOD_S,
    "leap.baud": Range(1, hi=2 ** 31 - 1),
    "monitor.summary_every_s": Range(0, hi=_DAY_S),  # 0: no summary line
    "monitor.sample_every_s": _PERIOD_S,
    "adapt.seconds": Range(0, hi=3600),  # 0: off; beyond an hour it never switches in practice
    "adapt.rate": Range(0, hi=0.5),  # geodesic step per window; 0: off
    "potato.threshold_sigma": Range(0, hi=100),  # 0: off; below 1 see check_values
    "lsl.resolve_s": Range(0, lo_open=True, hi=60),  # LSL: a start blocks the loop this long
}


def _describe(tp):
    return _TYPE_NAMES.get(tp, tp.__name__)


def _prefix(where):
    return f"{where}: " if where else ""


def _coerce(value, tp, key, where=""):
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
                    return _coerce(value, a, key, where)
                except UserError:
                    pass
            raise UserError(f"{_prefix(where)}config key '{key}' must be "
                            f"{' or '.join(_describe(a) for a in args)} or null, got "
                            f"{_short(value)} ({type(value).__name__})")
        # --- end
        optional, tp = True, args[0]
    if value is None:
        if optional:
            return None
        raise UserError(f"{_prefix(where)}config key '{key}' must be {_describe(tp)}, got null")
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise UserError(f"{_prefix(where)}config key '{key}' must be a finite number, got "
                            f"{value!r}; NaN and infinities are not allowed")
        return number
    if tp is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if tp in (str, bool, list, dict) and isinstance(value, tp):
        return value
    raise UserError(f"{_prefix(where)}config key '{key}' must be {_describe(tp)}"
                    f"{' or null' if optional else ''}, got {_short(value)} "
                    f"({type(value).__name__})")


def _short(value, limit=60):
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


def _build(cls, data, prefix, where):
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
            kwargs[name] = _build(tp, value, key + ".", where)
        else:
            kwargs[name] = _coerce(value, tp, key, where)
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


def check_values(cfg, where=""):
    """Types, choices and ranges of every key of ``cfg``, and the keys that go together.

    The part of the validation that needs neither the bundle nor the source and hand
    strings; run on the typed result of a file and again on configs built in code.

    Raises
    ------
    UserError
        Naming the key, the allowed values and the value found.
    """
    if not isinstance(cfg, Config):
        raise UserError(f"{_prefix(where)}expected a Config (edge.config.load_config), "
                        f"got {type(cfg).__name__}")
    for key, tp, value, default in iter_values(cfg):
        value = _coerce(value, tp, key, where)
        if key in CHOICES and value not in CHOICES[key]:
            raise UserError(f"{_prefix(where)}config key '{key}' must be one of "
                            f"{', '.join(CHOICES[key])}, got {_short(value)}")
        rng = RANGES.get(key)
        if rng is not None and value is not None and not rng.contains(value):
            raise UserError(f"{_prefix(where)}config key '{key}' must be {rng.describe()}, "
                            f"got {value!r}; set a value in that range or delete the key for "
                            f"the default ({'null' if default is None else repr(default)})")
    pose = cfg.guard.safe_pose
    if pose is not None:
        for i, v in enumerate(pose):
            _coerce(v, float, f"guard.safe_pose[{i}]", where)
    sigma = cfg.potato.threshold_sigma
    if 0 < sigma < 1:
        raise UserError(f"{_prefix(where)}config key 'potato.threshold_sigma' is {sigma:g}: "
                        "a threshold under 1 standard deviation refuses most clean windows; "
                        "use 2.5 to 3 (the default 3.0), or 0 to turn the artifact gate off")
    s = cfg.stream
    if s.reconnect_min_s > s.reconnect_max_s:
        raise UserError(f"{_prefix(where)}stream.reconnect_min_s ({s.reconnect_min_s:g}) is "
                        f"above stream.reconnect_max_s ({s.reconnect_max_s:g}); the back-off "
                        "doubles from the minimum up to the maximum, so swap them")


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


def _read_bytes(path, where):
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


def load_config(path=None, overrides=None):
    """Read a YAML config (or the defaults), apply flag overrides, validate.

    Parameters
    ----------
    path : str or Path, optional
    overrides : dict, optional
        Top-level keys from the command line; None values are ignored.

    Returns
    -------
    Config
        With ``where`` set to the origin used in messages.  Checked with
        :func:`edge.validate.validate` without a bundle; run it again with the bundle.
    """
    from edge.validate import validate

    data = {}
    where = "config (defaults and flags)"
    if path is not None:
        path = Path(path)
        where = f"config {path}"
        if not path.is_file():
            raise UserError(f"config file {path} does not exist or is not a regular file; see "
                            "systemd/config.example.yaml for an example")
        data = parse_config_bytes(_read_bytes(path, where), where)
        if not isinstance(data, dict):
            raise UserError(f"{where}: 'the top level' must be a mapping of keys, got "
                            f"{type(data).__name__}; see systemd/config.example.yaml")
    for k, v in (overrides or {}).items():
        if v is not None:
            data[k] = v
    cfg = _build(Config, data, "", where)
    cfg.where = where
    validate(cfg, None, where)
    return cfg
