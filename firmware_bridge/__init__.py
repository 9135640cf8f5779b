"""Everything between the predicted joint angles and a robot hand.

- :mod:`firmware_bridge.protocol` -- framed serial protocol v1 (COBS, CRC-16/CCITT-FALSE);
- :mod:`firmware_bridge.safety` -- host-side joint and rate limits, silence timing;
- :mod:`firmware_bridge.sink` -- the :class:`HandSink` interface and :func:`parse_sink_spec`;
- :mod:`firmware_bridge.serial_hand` -- a hand speaking protocol v1 over a serial port;
- :mod:`firmware_bridge.mapping`, :mod:`firmware_bridge.leap` -- the LEAP Hand (Dynamixel);
- ``firmware/`` -- reference microcontroller firmware whose C parser is tested on the host.

Importing the package needs numpy only; pyserial and dynamixel-sdk load with their drivers.
"""

from .interface import JOINT_NAMES, N_JOINTS, HandError, HandSink, NullSink
from .sink import parse_sink_spec

__all__ = ["JOINT_NAMES", "N_JOINTS", "HandError", "HandSink", "NullSink", "parse_sink_spec"]
