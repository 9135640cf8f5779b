"""The daemon's YAML configuration: its own sections, and every endpoint kind's, checked strictly.

The machinery (typed keys, ranges, the safe YAML read) is :mod:`edge.schema`; the sections of
the endpoints (``synthetic``, ``mindrove``, ``replay``, ``lsl``, ``serial``, ``leap``, a plug-in's,
and the view's key ``view``) come from the endpoint registry (:mod:`edge.endpoints.registry`),
each declared by its kind's own module: this module assembles :class:`Config` from them and
knows none of them by name.

:func:`load_config` is the typed parse: the file is refused before YAML parsing when it is
larger than :data:`MAX_BYTES`, not UTF-8, nested deeper than :data:`MAX_DEPTH`, uses aliases
(``*name``, the "billion laughs" bomb) or repeats a key; an unknown key or a value of the
wrong type is an error that names the key and the expected type; NaN and infinities are
refused wherever a number is read. Then :func:`check_config`: every key's range and choice
(:data:`RANGES`, :data:`CHOICES`), the keys that go together, and every endpoint string parsed by
its kind (nothing opened): the bundle-independent part of :func:`edge.validate.validate`, the
one validation that ``check``, ``run``, ``replay`` and :class:`edge.daemon.Daemon` share.
Command-line flags override the file. Every key is documented in ``docs/config.md``;
``systemd/config.example.yaml`` is a commented example.

The key ``quantized`` of older configs is read as ``int8`` for one release, with a warning.
"""

import dataclasses
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from edge.endpoints import registry
from edge.errors import UserError
from edge.learning.labels import parse_labels
from edge.schema import (
    DAY_S,
    MAX_BYTES,
    MAX_DEPTH,
    PERIOD_MS,
    PERIOD_S,
    POSITIVE,
    Range,
    build,
    check_keys,
    coerce,
    iter_values,
    parse_config_bytes,
    read_config_bytes,
    where_prefix,
)

__all__ = ["CHOICES", "Config", "MAX_BYTES", "MAX_DEPTH", "RANGES", "check_config",
           "check_values", "iter_values", "load_config", "parse_config_bytes"]

log = logging.getLogger(__name__)

#: Old key → the key it is read as (one release), said once per load.
DEPRECATED_KEYS = {"quantized": "int8"}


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


@dataclass
class LabelsConfig:
    """Labels while the daemon runs (``--labels``; docs/learning.md)."""

    source: str | None = None  # camera:N | lsl:NAME; null: no labels
    mirror: bool = False  # the camera sees the other hand (the one without the armband)
    arm: str = "right"  # the armband's side
    delay_ms: float | None = None  # the labels' delay; null: estimated on the running buffer
    max_gap_ms: float = 150.0  # a window further than this from a label has none


@dataclass
class LearnConfig:
    """What the daemon keeps for learning and how the learner and the rollback decide."""

    keep_dir: str = "/var/lib/trr-edge/keep"  # the ring of kept segments, the decisions log
    keep_minutes: float = 30.0  # the ring keeps the newest this many minutes of windows
    min_free_mb: float = 200.0  # below this much free space nothing more is kept
    segment_s: float = 30.0  # seconds of windows per kept file
    every_labelled_s: float = 180.0  # the learner trains after this much new labelled signal
    holdout_s: float = 60.0  # the newest labelled signal, held out to compare the models
    epochs: int = 15  # at most, per candidate
    lr: float = 3e-4
    margin_deg: float = 0.2  # a candidate must beat the running model by this (mean AE, deg)
    rollback_after_s: float = 60.0  # labelled signal after a swap before it is judged
    rollback_window_s: float = 120.0  # labelled signal before a swap it is judged against
    rollback_margin: float = 0.1  # roll back when the live error grew by more than this share


#: The daemon's own top-level keys: ``(name, annotation, default)``.
TOP_LEVEL = (("bundle", str | None, None), ("source", str, "synthetic"),
             ("hand", str, "none"), ("rate_hz", float, 10.0), ("telemetry", str | None, None),
             ("duration_s", float | None, None), ("int8", bool | None, None),
             ("log_level", str, "info"),
             ("also", list | None, None))  # observer outputs beside the hand (docs/lsl.md)
#: The daemon's own sections.
SECTIONS = (("stream", StreamConfig), ("guard", GuardConfig), ("monitor", MonitorConfig),
            ("adapt", AdaptConfig), ("potato", PotatoConfig), ("labels", LabelsConfig),
            ("learn", LearnConfig))


registry.reserve([name for name, _, _ in TOP_LEVEL] + [name for name, _ in SECTIONS])


def _fields():
    out = [(name, tp, field(default=default)) for name, tp, default in TOP_LEVEL]
    out += [(k.key, k.key_type, field(default=None)) for k in registry.keyed_kinds()]
    sections = list(SECTIONS) + [(name, cls) for name, cls, _, _ in registry.sections()]
    out += [(name, cls, field(default_factory=cls)) for name, cls in sections]
    return out


#: The configuration: the daemon's keys and sections, then every endpoint kind's.
Config = dataclasses.make_dataclass("Config", _fields())
Config.__module__ = __name__
Config.__doc__ = ("The daemon's configuration (docs/config.md): top-level keys, the daemon's "
                  "sections and the endpoint kinds' sections, as registered.")

CHOICES = {"guard.smoothing": ("none", "one_euro"), "labels.arm": ("right", "left"),
           "log_level": ("debug", "info", "warning", "error")}

# The allowed values of every number of the schema (null, where a key allows it, is not
# checked against the range: it means "off" or "the default").
RANGES = {
    "rate_hz": POSITIVE,
    "duration_s": POSITIVE,
    "stream.stall_ms": PERIOD_MS,
    "stream.saturation_uv": POSITIVE,
    "stream.settle_samples": Range(0, hi=10_000_000),
    "stream.reconnect_min_s": PERIOD_S,
    "stream.reconnect_max_s": PERIOD_S,
    "guard.min_cutoff": POSITIVE,
    "guard.beta": Range(0),
    "guard.d_cutoff": POSITIVE,
    "guard.max_speed_dps": POSITIVE,
    "guard.safe_after_ms": PERIOD_MS,
    "monitor.summary_every_s": Range(0, hi=DAY_S),  # 0: no summary line
    "monitor.sample_every_s": PERIOD_S,
    "adapt.seconds": Range(0, hi=3600),  # 0: off; beyond an hour it never switches in practice
    "adapt.rate": Range(0, hi=0.5),  # geodesic step per window; 0: off
    "potato.threshold_sigma": Range(0, hi=100),  # 0: off; below 1 see check_values
    "labels.delay_ms": Range(-1000, hi=1000),
    "labels.max_gap_ms": Range(1, hi=10_000),
    "learn.keep_minutes": Range(1, hi=24 * 60),
    "learn.min_free_mb": Range(0, hi=1e6),
    "learn.segment_s": Range(5, hi=600),
    "learn.every_labelled_s": Range(10, hi=DAY_S),
    "learn.holdout_s": Range(10, hi=3600),
    "learn.epochs": Range(1, hi=1000),
    "learn.lr": Range(1e-7, hi=1.0),
    "learn.margin_deg": Range(0, hi=90),
    "learn.rollback_after_s": Range(5, hi=3600),
    "learn.rollback_window_s": Range(5, hi=3600),
    "learn.rollback_margin": Range(0, hi=10),
}
for _name, _cls, _ranges, _choices in registry.sections():
    RANGES.update({f"{_name}.{k}": r for k, r in _ranges.items()})
    CHOICES.update({f"{_name}.{k}": c for k, c in _choices.items()})


def check_values(cfg, where=""):
    """Types, choices and ranges of every key of ``cfg``, and the keys that go together.

    The part of the validation that needs neither the bundle nor the endpoint strings; run on
    the typed result of a file and again on configs built in code.

    Raises
    ------
    UserError
        Naming the key, the allowed values and the value found.
    """
    if not isinstance(cfg, Config):
        raise UserError(f"{where_prefix(where)}expected a Config (edge.config.load_config), "
                        f"got {type(cfg).__name__}")
    check_keys(cfg, RANGES, CHOICES, where)
    pose = cfg.guard.safe_pose
    if pose is not None:
        for i, v in enumerate(pose):
            coerce(v, float, f"guard.safe_pose[{i}]", where)
    parse_labels(cfg.labels.source, where)
    sigma = cfg.potato.threshold_sigma
    if 0 < sigma < 1:
        raise UserError(f"{where_prefix(where)}config key 'potato.threshold_sigma' is {sigma:g}: "
                        "a threshold under 1 standard deviation refuses most clean windows; "
                        "use 2.5 to 3 (the default 3.0), or 0 to turn the artifact gate off")
    s = cfg.stream
    if s.reconnect_min_s > s.reconnect_max_s:
        raise UserError(f"{where_prefix(where)}stream.reconnect_min_s ({s.reconnect_min_s:g}) is "
                        f"above stream.reconnect_max_s ({s.reconnect_max_s:g}); the back-off "
                        "doubles from the minimum up to the maximum, so swap them")


def _check_telemetry(path, where):
    if path is None:
        return
    if not path or "\0" in path:
        raise UserError(f"{where}: telemetry {path!r} is not a file name; give a path or null")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise UserError(f"{where}: telemetry {path} is a directory; give a file name in it")
    if not os.path.isdir(parent):
        raise UserError(f"{where}: telemetry directory {parent} does not exist; create it or "
                        "point telemetry elsewhere")


def again(where, exc):
    """The same error with the config's origin in front (once)."""
    text = str(exc)
    return UserError(text if text.startswith(f"{where}:") else f"{where}: {text}")


@dataclass
class Endpoints:
    """The endpoints a config names, each parsed by its kind (nothing opened).

    Attributes
    ----------
    source, hand : edge.endpoints.kind.Endpoint or None
        None when not checked (the caller brings its own object).
    also : list of Endpoint
        The observers.
    services : list of Endpoint
        The kinds selected by a key of their own that are on (the view).
    """

    source: object = None
    hand: object = None
    also: list = field(default_factory=list)
    services: list = field(default_factory=list)


def check_config(cfg, where=None, source=True, hand=True, bundle=None):
    """Every check of ``cfg`` that needs no bundle; the :class:`Endpoints` it names.

    :func:`check_values`, the telemetry file's directory, every endpoint string parsed by its
    kind's grammar (``source``/``hand`` False: the caller supplies its own object), and each
    kind's own check (:meth:`edge.endpoints.kind.Kind.check`: built, never opened), with
    ``bundle`` when given.

    Raises
    ------
    UserError
        Starting with where the config came from.
    """
    where = where or getattr(cfg, "where", None) or "config"
    check_values(cfg, where)
    found = Endpoints()
    try:
        if source:
            found.source = registry.parse(cfg.source, "source")
            registry.check(found.source, cfg, bundle, "source")
        _check_telemetry(cfg.telemetry, where)
        for kind in registry.keyed_kinds():
            endpoint = kind.parse_value(getattr(cfg, kind.key), where)
            if endpoint is not None:
                registry.check(endpoint, cfg, bundle, "service")
                found.services.append(endpoint)
        if hand:
            found.hand = registry.parse(cfg.hand, "hand")
            registry.check(found.hand, cfg, bundle, "hand")
        found.also = [registry.parse(text, "observer") for text in cfg.also or ()]
        for endpoint in found.also:
            registry.check(endpoint, cfg, bundle, "observer")
    except UserError as exc:
        raise again(where, exc) from exc
    return found


def _deprecated(data, where):
    for old, new in DEPRECATED_KEYS.items():
        if old in data:
            if new in data:
                raise UserError(f"{where}: config keys '{old}' and '{new}' are the same key; "
                                f"keep '{new}'")
            log.warning("%s: config key '%s' is deprecated; write '%s: %s'", where, old, new,
                        str(data[old]).lower() if isinstance(data[old], bool) else data[old])
            data[new] = data.pop(old)


def load_config(path=None, overrides=None):
    """Read a YAML config (or the defaults), apply flag overrides, check it.

    Parameters
    ----------
    path : str or Path, optional
    overrides : dict, optional
        Top-level keys from the command line; None values are ignored.

    Returns
    -------
    Config
        With ``where`` set to the origin used in messages.  Checked with
        :func:`check_config` (the bundle-independent checks); :func:`edge.validate.validate`
        adds the bundle's.
    """
    data = {}
    where = "config (defaults and flags)"
    if path is not None:
        path = Path(path)
        where = f"config {path}"
        if not path.is_file():
            raise UserError(f"config file {path} does not exist or is not a regular file; see "
                            "systemd/config.example.yaml for an example")
        data = parse_config_bytes(read_config_bytes(path, where), where)
        if not isinstance(data, dict):
            raise UserError(f"{where}: 'the top level' must be a mapping of keys, got "
                            f"{type(data).__name__}; see systemd/config.example.yaml")
        _deprecated(data, where)
    for k, v in (overrides or {}).items():
        if v is not None:
            data[k] = v
    cfg = build(Config, data, "", where)
    cfg.where = where
    check_config(cfg, where)
    return cfg
