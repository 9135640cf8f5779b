"""The hand-sink factory: a configuration string -> a hand driver.

Every hand driver implements :class:`firmware_bridge.interface.HandSink` (defined, with the
joint order and the shared base class, in :mod:`firmware_bridge.interface`, re-exported here).

:func:`parse_sink_spec` turns a configuration string into a sink::

    serial:/dev/ttyACM0            framed serial protocol v1 at 115200 baud
    serial:/dev/ttyACM0,1000000    ... at another baud rate
    leap:/dev/serial/by-id/usb-FTDI...   LEAP Hand (16 Dynamixel XC330) at 4,000,000 baud
    leap:/dev/ttyUSB0,1000000      ... at another baud rate
    none                           no hand (counts what it is given)

:func:`serial_factory` and :func:`leap_factory` build the same sinks from the ``PORT[,BAUD]``
part alone, with the ``factory(argument, bundle=..., config=...)`` signature of the runtime's
hand-sink factories.

The endpoint kinds ``serial`` and ``leap`` (:data:`SERIAL_KIND`, :data:`LEAP_KIND`), registered
with the runtime under the entry-point group ``trr_edge.endpoints``, own the hands' spec-string
grammar (``KIND:PORT[,BAUD]``), their config sections (``serial``, ``leap``) and their checks;
they build the sinks with the factories above.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from edge.endpoints.kind import Kind
from edge.errors import UserError
from edge.schema import PERIOD_S, Range

from .interface import (
    JOINT_NAMES,
    N_JOINTS,
    HandError,
    HandSink,
    NullSink,
    SinkBase,
    check_angles,
)

logger = logging.getLogger(__name__)

__all__ = [
    "JOINT_NAMES",
    "N_JOINTS",
    "HandError",
    "HandSink",
    "NullSink",
    "SinkBase",
    "check_angles",
    "parse_sink_spec",
    "serial_factory",
    "leap_factory",
    "SINK_SPEC_FORMS",
]

SINK_SPEC_FORMS = ("serial:PORT[,BAUD]", "leap:PORT[,BAUD]", "none")


def _spec_error(spec: str, why: str) -> ValueError:
    return ValueError(
        f"invalid hand sink {spec!r}: {why}; accepted forms: " + ", ".join(SINK_SPEC_FORMS)
    )


def _split_port_baud(spec: str, rest: str) -> tuple[str, int | None]:
    max_baud = 2**31 - 1  # the largest rate the OS's termios interface can carry
    port, baud = rest, None
    head, sep, tail = rest.rpartition(",")
    if sep:
        digits = tail.strip()
        # ASCII digits only: str.isdigit() also accepts superscripts that int() refuses
        if not (digits.isascii() and digits.isdigit()) or not 0 < int(digits) <= max_baud:
            raise _spec_error(spec, f"baud rate {tail!r} is not a positive integer "
                              f"(at most {max_baud})")
        port, baud = head, int(digits)
    port = port.strip()
    if not port:
        raise _spec_error(spec, "the port is empty")
    return port, baud


def _check_bundle_joints(bundle: Any) -> None:
    """A bundle whose joint order differs from JOINT_NAMES must not drive a hand."""
    names = getattr(bundle, "joint_names", None)
    joints = getattr(bundle, "joints", None)  # edge.bundle.Bundle
    if names is None and joints is not None:
        names = getattr(joints, "names", None)
    if names is None and isinstance(bundle, Mapping):
        names = bundle.get("joint_names")
    if names is not None and tuple(names) != JOINT_NAMES:
        raise ValueError(
            f"the bundle's joint order {list(names)} differs from the hand's {list(JOINT_NAMES)}"
        )


def _config_value(config: Any, key: str) -> Any:
    if config is None:
        return None
    if isinstance(config, Mapping):
        return config.get(key)
    return getattr(config, key, None)


def _set_stale(options: dict, config: Any) -> None:
    """The writer thread's own safe-pose timeout is the guard's (``guard.safe_after_ms``)."""
    guard = _config_value(config, "guard")
    if guard is not None:
        options.setdefault("stale_s", guard.safe_after_ms / 1000.0)


def serial_factory(argument: str, bundle: Any = None, config: Any = None) -> HandSink:
    """Plug-in factory for ``serial:PORT[,BAUD]``; ``argument`` is ``PORT[,BAUD]``.

    ``bundle`` (optional) is checked for a ``joint_names`` equal to :data:`JOINT_NAMES`.
    ``config`` (optional) may carry ``serial_options``, a dict of constructor arguments.
    """
    _check_bundle_joints(bundle)
    options = dict(_config_value(config, "serial_options") or {})
    section = _config_value(config, "serial")  # the daemon's config section
    if section is not None:
        options.setdefault("heartbeat_s", section.heartbeat_ms / 1000.0)
        options.setdefault("reopen_s", section.reopen_s)
        if "," not in argument:
            options.setdefault("baud", section.baud)
    _set_stale(options, config)
    return parse_sink_spec(f"serial:{argument}", **options)


def leap_factory(argument: str, bundle: Any = None, config: Any = None) -> HandSink:
    """Plug-in factory for ``leap:PORT[,BAUD]``; ``argument`` is ``PORT[,BAUD]``.

    ``bundle`` (optional) is checked like :func:`serial_factory`. ``config`` (optional) may
    carry ``leap_mapping`` (a dict for :meth:`LeapMapping.from_dict`) and ``leap_options``
    (a dict of constructor arguments). The sink is built, not opened (no port, no thread).

    Raises
    ------
    ValueError
        A bad argument, option or mapping.
    edge.errors.UserError
        The ``dynamixel-sdk`` package (extra ``hand``) is not installed.
    """
    _check_bundle_joints(bundle)
    options = dict(_config_value(config, "leap_options") or {})
    mapping = _config_value(config, "leap_mapping")
    section = _config_value(config, "leap")  # the daemon's config section
    if section is not None:
        options.setdefault("torque_off_on_exit", section.torque_off_on_exit)
        if "," not in argument:
            options.setdefault("baud", section.baud)
        if mapping is None and section.mapping is not None:
            mapping = section.mapping
    _set_stale(options, config)
    if mapping is not None:
        options["mapping"] = mapping
    # the drivers load only when a hand of their kind is built: the runtime imports this
    # module at every start (its endpoint kinds), with no hand or another one
    from .leap import LeapHandError

    try:
        return parse_sink_spec(f"leap:{argument}", **options)
    except LeapHandError as exc:  # the SDK is missing: the fix is an install, not a value
        raise UserError(str(exc)) from exc
    except TypeError as exc:  # e.g. a number where the mapping wants a list or a mapping
        raise ValueError(f"malformed LEAP mapping or options: {exc}") from exc


def parse_sink_spec(spec: str, **options: Any) -> HandSink:
    """Build the sink a configuration string names (the sink is not opened).

    Parameters
    ----------
    spec : str
        ``serial:PORT[,BAUD]``, ``leap:PORT[,BAUD]`` or ``none``. Only the first ``:``
        separates the kind, so ports such as ``/dev/serial/by-path/...-usb-0:1.2:1.0`` work;
        a trailing ``,DIGITS`` is the baud rate.
    **options
        Passed to the sink's constructor (e.g. ``heartbeat_s`` for serial, ``mapping`` for
        LEAP).

    Returns
    -------
    sink : HandSink

    Raises
    ------
    ValueError
        The spec has none of the accepted forms.
    """
    if not isinstance(spec, str):
        raise _spec_error(repr(spec), f"expected a string, got {type(spec).__name__}")
    text = spec.strip()
    if text.lower() == "none":
        if options:
            raise _spec_error(spec, f"'none' takes no options, got {sorted(options)}")
        return NullSink()
    kind, sep, rest = text.partition(":")
    kind = kind.strip().lower()
    if not sep:
        raise _spec_error(spec, "missing 'KIND:' prefix")
    if kind == "serial":
        port, baud = _split_port_baud(spec, rest)
        from .serial_hand import SerialHandSink  # a driver loads when built (see leap_factory)

        if baud is not None:
            options["baud"] = baud
        return SerialHandSink(port, **options)
    if kind == "leap":
        port, baud = _split_port_baud(spec, rest)
        from .leap import LeapHandSink  # a driver loads when built (see leap_factory)

        if baud is not None:
            options["baud"] = baud
        return LeapHandSink(port, **options)
    raise _spec_error(spec, f"unknown kind {kind!r}")


#: The firmware's own timeout (DESIGN.md, wire protocol v1): the heartbeat must come sooner.
SERIAL_FAILSAFE_MS = 250.0
_BAUD = Range(1, hi=2 ** 31 - 1)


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


class HandKind(Kind):
    """A hand of this package: ``KIND:PORT[,BAUD]``, built by its factory (never opened by
    ``check``)."""

    roles = ("hand",)

    def __init__(self, name, factory, summary, settings, ranges):
        self.name, self.form, self.summary = name, f"{name}:PORT[,BAUD]", summary
        self.factory, self.section, self.settings, self.ranges = factory, name, settings, ranges

    def parse(self, text, arg, sep, role):
        if not arg.strip():
            raise UserError(f"hand {self.name} needs a port: --hand {self.name}:/dev/ttyUSB0")
        _split_port_baud(text, arg)  # a ValueError: the registry says "cannot be used"
        return arg

    def check(self, endpoint, config, bundle, role):
        self.open(endpoint, config, bundle, role)  # built, never opened: no port, no thread

    def open(self, endpoint, config, bundle, role):
        return self.factory(endpoint.arg, bundle=bundle, config=config)


SERIAL_KIND = HandKind(
    "serial", serial_factory, "a hand speaking the framed serial protocol (docs/protocol.md)",
    SerialConfig, {"baud": _BAUD, "reopen_s": PERIOD_S,
                   "heartbeat_ms": Range(0, lo_open=True, hi=SERIAL_FAILSAFE_MS, hi_open=True)})
LEAP_KIND = HandKind(
    "leap", leap_factory, "a LEAP Hand (16 Dynamixel motors; needs the hand extra)",
    LeapConfig, {"baud": _BAUD})
