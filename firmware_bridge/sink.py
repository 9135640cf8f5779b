"""The interface between the processing loop and a robot hand, and the sink factory.

Every hand driver implements :class:`HandSink`. The loop calls ``write`` once per prediction
with the 15 joint angles (degrees, interior angles, a straight finger is about 180 deg) in
:data:`JOINT_NAMES` order, already clamped and rate-limited by the host
(:class:`firmware_bridge.safety.JointGuard`). ``write`` and ``safe_pose`` never block: a sink
keeps only the newest request and talks to the hardware from its own thread.

:func:`parse_sink_spec` turns a configuration string into a sink::

    serial:/dev/ttyACM0            framed serial protocol v1 at 115200 baud
    serial:/dev/ttyACM0,1000000    ... at another baud rate
    leap:/dev/serial/by-id/usb-FTDI...   LEAP Hand (16 Dynamixel XC330) at 4,000,000 baud
    leap:/dev/ttyUSB0,1000000      ... at another baud rate
    none                           no hand (counts what it is given)

:func:`serial_factory` and :func:`leap_factory` build the same sinks from the ``PORT[,BAUD]``
part alone, with the ``factory(argument, bundle=..., config=...)`` signature of the runtime's
hand-sink plug-ins (entry-point group ``trr_edge.sinks``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "JOINT_NAMES",
    "N_JOINTS",
    "HandError",
    "HandSink",
    "NullSink",
    "check_angles",
    "parse_sink_spec",
    "serial_factory",
    "leap_factory",
    "SINK_SPEC_FORMS",
]

JOINT_NAMES: tuple[str, ...] = (
    "Thumb_CMC",
    "Thumb_MCP",
    "Thumb_IP",
    "Index_MCP",
    "Index_PIP",
    "Index_DIP",
    "Middle_MCP",
    "Middle_PIP",
    "Middle_DIP",
    "Ring_MCP",
    "Ring_PIP",
    "Ring_DIP",
    "Pinky_MCP",
    "Pinky_PIP",
    "Pinky_DIP",
)
N_JOINTS = len(JOINT_NAMES)

SINK_SPEC_FORMS = ("serial:PORT[,BAUD]", "leap:PORT[,BAUD]", "none")


class HandError(RuntimeError):
    """A hand cannot be used (missing port, motors that do not answer, ...); the message says
    what to check."""


@runtime_checkable
class HandSink(Protocol):
    """What the processing loop needs from a hand driver.

    Lifecycle: ``open()`` once, then any number of ``write`` / ``safe_pose`` calls, then
    ``close()`` (idempotent). Sinks are also context managers in this package.
    """

    def open(self) -> None:
        """Connect to the hand and start the sink's writer thread."""
        ...

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Queue joint targets; never blocks, the newest call wins.

        Parameters
        ----------
        t : int
            The producer's timestamp of these angles (e.g. EMG sample index); for logs only.
        angles_deg : ndarray, shape (15,)
            Joint angles in degrees in :data:`JOINT_NAMES` order, already guarded.
        """
        ...

    def safe_pose(self) -> None:
        """Request the hand's safe pose (e.g. on an EMG stall); never blocks."""
        ...

    def close(self) -> None:
        """Send the safe pose, then release the hardware. Safe to call twice."""
        ...

    @property
    def stats(self) -> dict[str, int]:
        """Counters: at least ``frames_sent``, ``write_errors`` and ``reopens``."""
        ...


def check_angles(angles_deg: np.ndarray, n_joints: int = N_JOINTS) -> np.ndarray:
    """Validate the ``angles_deg`` argument of ``HandSink.write``.

    Returns
    -------
    angles : ndarray, shape (n_joints,)
        The input as an array (no copy when it already is one).

    Raises
    ------
    ValueError
        Wrong shape or a non-finite value (the guard upstream must have removed those).
    """
    a = np.asarray(angles_deg)
    if a.shape != (n_joints,):
        raise ValueError(f"angles_deg must have shape ({n_joints},), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise ValueError(f"angles_deg must be finite; non-finite at joints {bad}")
    return a


_S = TypeVar("_S", bound="SinkBase")


class SinkBase:
    """What every sink in this package shares: counters under a lock, and ``with`` support.

    A subclass provides ``open`` and ``close``; ``with sink:`` opens it and closes it again.
    """

    def __init__(self, counters: tuple[str, ...]) -> None:
        self._stats_lock = threading.Lock()
        self._stats = dict.fromkeys(counters, 0)  # guarded by _stats_lock

    @property
    def stats(self) -> dict[str, int]:
        """A copy of the counters."""
        with self._stats_lock:
            return dict(self._stats)

    def _bump(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    def __enter__(self: _S) -> _S:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullSink(SinkBase):
    """A sink with no hardware: validates and counts what it is given.

    Attributes
    ----------
    last_angles_deg : ndarray, shape (15,) or None
        The newest angles written.
    """

    def __init__(self) -> None:
        super().__init__(
            ("frames_sent", "targets_sent", "safe_poses_sent", "write_errors", "reopens")
        )
        self.last_angles_deg: np.ndarray | None = None  # guarded by _stats_lock
        self._open = False

    def open(self) -> None:
        """Start accepting writes."""
        self._open = True

    def write(self, t: int, angles_deg: np.ndarray) -> None:
        """Record ``angles_deg``; see :meth:`HandSink.write`."""
        a = check_angles(angles_deg)
        with self._stats_lock:
            if self.last_angles_deg is None:
                self.last_angles_deg = np.empty(N_JOINTS, dtype=np.float64)
            self.last_angles_deg[...] = a
            self._stats["frames_sent"] += 1
            self._stats["targets_sent"] += 1

    def safe_pose(self) -> None:
        """Count a safe-pose request."""
        with self._stats_lock:
            self._stats["frames_sent"] += 1
            self._stats["safe_poses_sent"] += 1

    def close(self) -> None:
        """Count the closing safe pose once."""
        if self._open:
            self._open = False
            self.safe_pose()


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
    from .leap import LeapHandError

    try:
        return parse_sink_spec(f"leap:{argument}", **options)
    except LeapHandError as exc:  # the SDK is missing: the fix is an install, not a value
        from edge.errors import UserError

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
        from .serial_hand import SerialHandSink

        if baud is not None:
            options["baud"] = baud
        return SerialHandSink(port, **options)
    if kind == "leap":
        port, baud = _split_port_baud(spec, rest)
        from .leap import LeapHandSink

        if baud is not None:
            options["baud"] = baud
        return LeapHandSink(port, **options)
    raise _spec_error(spec, f"unknown kind {kind!r}")
