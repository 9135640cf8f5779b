"""The angles as a Lab Streaming Layer stream: ``--hand lsl[:NAME]`` or ``--also lsl[:NAME]``.

The stream (docs/lsl.md): name NAME (default :data:`DEFAULT_NAME`), type ``Angles``, one
float32 channel per joint of the bundle labelled with its joint name, unit ``degrees``,
nominal rate = the daemon's prediction rate (``rate_hz``), source id stable per device
(:func:`source_id`: the machine id, else the host name, with the stream name), so a
receiver (LabRecorder) picks the stream up again after a restart.

Each sample's timestamp is the time of the newest EMG sample the prediction used, on LSL's
clock: from the source's own stamps when it has them (an LSL inlet), else from the chunk's
arrival and the sample's place in it (:class:`edge.sinks.SampleClock`, bound by the daemon);
never the time of the push. ``safe_pose()`` writes nothing: the stream carries predictions
only, and a pause in it is how a receiver sees that the hand went safe.

Built without the network (``check``); the outlet is created by ``open()``. mne-lsl is
imported on ``open()`` only.

Exposure: liblsl binds the outlet's data port (TCP) and time port (UDP), from ``[ports]
BasePort`` (16572) up, to every address whatever its configuration, and answers discovery on
UDP ``MulticastPort`` (16571, on ``[multicast] ListenAddress``, every address by default), for
IPv4 and IPv6. ``open()`` logs one warning naming the sockets the outlet opened beyond
loopback (:class:`edge.endpoints.exposure.Opened`) and how to restrict them
(:func:`exposure_message`; ``docs/deploy-pi.md``, "Network ports").

The endpoint kind ``lsl[:NAME]`` (:data:`KINDS`) serves as the hand or as an observer.
"""

import hashlib
import logging
import socket

import numpy as np

from edge.endpoints.contract import BaseSink
from edge.endpoints.exposure import Opened, lsl_config_path
from edge.endpoints.kind import Kind
from edge.errors import UserError
from edge.sources.lsl import import_lsl, require_lsl

log = logging.getLogger(__name__)

DEFAULT_NAME = "trr-edge-angles"
STREAM_TYPE = "Angles"
UNIT = "degrees"


def device_id():
    """This machine's id (``/etc/machine-id``), else its host name."""
    for path in ("/etc/machine-id", "/var/lib/dbus/machine-id"):
        try:
            with open(path) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text:
            return text
    return socket.gethostname()


def exposure_message(stream_name, exposed, config_path=None):
    """The start-up warning for an outlet whose sockets ``exposed`` reach beyond loopback.

    Parameters
    ----------
    stream_name : str
    exposed : list of str or None
        The sockets (``"TCP 0.0.0.0:16572"``), None when they could not be listed.
    config_path : str, optional
        The liblsl configuration file in force (None: liblsl's defaults).
    """
    where = (", ".join(exposed) if exposed is not None else
             "liblsl's ports (by default TCP and UDP from 16572 up, UDP 16571 for discovery)")
    config = f"liblsl configuration: {config_path}" if config_path else \
        "liblsl configuration: its defaults (no lsl_api.cfg)"
    return (f"LSL outlet {stream_name!r} listens beyond this machine on {where}: anyone who can "
            "reach this device can find the stream and read the angles. liblsl binds its data "
            "and time ports to every address whatever its configuration: restrict them with "
            "IPAddressAllow= in the service unit (or a firewall); restrict discovery in "
            "lsl_api.cfg (LSLAPICFG) with [multicast] ResolveScope = machine and ListenAddress "
            f"= 127.0.0.1, and drop the IPv6 sockets with [ports] IPv6 = disable ({config}; "
            "docs/deploy-pi.md, 'Network ports')")


def source_id(name, device=None):
    """A source id that is the same on every start of this device for this stream name."""
    device = device_id() if device is None else device
    digest = hashlib.sha256(f"{device}\0{name}".encode()).hexdigest()[:16]
    return f"trr-edge-{digest}"


class LslOutlet(BaseSink):
    """An LSL outlet of the guarded angles (see the module docstring).

    Parameters
    ----------
    stream_name : str
    joint_names : sequence of str or None
        Channel labels (the bundle's joints); needed by :meth:`open`.
    rate_hz : float
        Nominal rate.
    clock : edge.sinks.SampleClock, optional
        Sample index -> LSL time; without one, the push time is used (said in the log).
    """

    needs_sample_clock = True  # stamps each sample with its newest EMG sample's time

    def __init__(self, stream_name=DEFAULT_NAME, joint_names=None, rate_hz=10.0, clock=None):
        self.stream_name = stream_name
        self.name = f"lsl:{stream_name}"
        self.joint_names = list(joint_names) if joint_names is not None else None
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self.source_id = source_id(stream_name)
        self.pushed = 0
        self.exposed = None  # the sockets the outlet opened beyond loopback (see open())
        self._exposure_named = False
        self._outlet = None
        self._local_clock = None

    @classmethod
    def from_text(cls, text, arg, sep, bundle=None, config=None):
        """``lsl`` or ``lsl:NAME``: the outlet, built (not opened)."""
        name = stream_name(text, arg, sep)
        joints = bundle.joints.names if bundle is not None else None
        rate = config.rate_hz if config is not None else 10.0
        return cls(name, joints, rate)

    def use_clock(self, clock):
        """Take stamps from the daemon's :class:`edge.sinks.SampleClock`."""
        self.clock = clock

    def open(self):
        if self._outlet is not None:
            return
        if self.joint_names is None:
            raise UserError(f"{self.name}: the outlet needs the bundle's joint names")
        lsl = import_lsl()
        info = lsl.StreamInfo(self.stream_name, STREAM_TYPE, len(self.joint_names),
                              self.rate_hz, "float32", self.source_id)
        info.set_channel_names(self.joint_names)
        info.set_channel_units(UNIT)
        info.set_channel_types("angle")
        self._local_clock = lsl.local_clock
        if self.clock is not None:
            self.clock.calibrate(lsl.local_clock)
        else:
            log.warning("%s: no sample clock; samples are stamped when pushed", self.name)
        watch = Opened()
        self._outlet = lsl.StreamOutlet(info, chunk_size=1, max_buffered=60)
        exposed = watch.exposed()
        log.info("LSL outlet %r (%d joints at %g Hz, source id %s)", self.stream_name,
                 len(self.joint_names), self.rate_hz, self.source_id)
        self.exposed = exposed
        if not self._exposure_named and (exposed is None or exposed):  # once, not per reopen
            self._exposure_named = True
            log.warning("%s", exposure_message(self.stream_name, exposed, lsl_config_path()))

    def write(self, t, angles):
        stamp = self.clock.stamp(t) if self.clock is not None else None
        if stamp is None:
            stamp = self._local_clock()
        # push_sample copies into liblsl's queue and returns: it never waits for a receiver
        self._outlet.push_sample(np.asarray(angles, dtype=np.float32), stamp)
        self.pushed += 1

    def safe_pose(self):
        pass  # nothing is written: see the module docstring

    def close(self):
        outlet, self._outlet = self._outlet, None
        del outlet  # liblsl destroys the outlet with its last reference


def stream_name(text, arg, sep):
    """The NAME of ``lsl[:NAME]`` (:data:`DEFAULT_NAME` without one); needs the lsl extra."""
    name = arg if sep else DEFAULT_NAME
    if not name.strip() or name != name.strip():
        raise UserError(f"{text!r}: give the stream a name without surrounding spaces, "
                        f"or none for {DEFAULT_NAME!r}: lsl or lsl:NAME")
    require_lsl()
    return name


class LslSinkKind(Kind):
    name, form = "lsl", "lsl[:NAME]"
    roles = ("hand", "observer")
    summary = (f"the angles as an LSL stream (NAME {DEFAULT_NAME} if not given; needs the lsl "
               "extra; docs/lsl.md)")

    def parse(self, text, arg, sep, role):
        return stream_name(text, arg, sep)

    def open(self, endpoint, config, bundle, role):
        joints = bundle.joints.names if bundle is not None else None
        rate = config.rate_hz if config is not None else 10.0
        return LslOutlet(endpoint.arg, joints, rate)


KINDS = (LslSinkKind(),)
