"""LEAP Hand driver: 16 Dynamixel XC330 motors over protocol 2.0 (``dynamixel-sdk``).

:class:`LeapHandSink` streams goal positions from a writer thread (newest wins, the safe pose
by itself when targets stop, the bus watchdog armed), and reads the present position back for
``hand_state``. Its parts:

- :mod:`.driver` -- the sink: parameters, requests, ``hand_state``, ``close``;
- :mod:`.bus` -- the Dynamixel exchanges: start-up, Sync Write of the goal, Sync Read;
- :mod:`.registers` -- the XC330 control table: addresses, modes, models, the watchdog unit.

The parts log under ``firmware_bridge.leap``; the Dynamixel SDK loads with the sink.
"""

from .bus import LeapHandError
from .driver import LeapHandSink
from .registers import (
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_CURRENT,
    ADDR_GOAL_POSITION,
    ADDR_OPERATING_MODE,
    ADDR_POSITION_D_GAIN,
    ADDR_POSITION_I_GAIN,
    ADDR_POSITION_P_GAIN,
    ADDR_PRESENT_POSITION,
    ADDR_TORQUE_ENABLE,
    KNOWN_MODELS,
    MODE_CURRENT_BASED_POSITION,
    watchdog_units,
)

__all__ = [
    "LeapHandSink",
    "LeapHandError",
    "ADDR_OPERATING_MODE",
    "ADDR_TORQUE_ENABLE",
    "ADDR_POSITION_D_GAIN",
    "ADDR_POSITION_I_GAIN",
    "ADDR_POSITION_P_GAIN",
    "ADDR_BUS_WATCHDOG",
    "ADDR_GOAL_CURRENT",
    "ADDR_GOAL_POSITION",
    "ADDR_PRESENT_POSITION",
    "MODE_CURRENT_BASED_POSITION",
    "KNOWN_MODELS",
    "watchdog_units",
]
