"""The Dynamixel XC330 control table as the LEAP Hand driver uses it: register addresses, the
operating mode, the bus watchdog's unit, the model numbers it knows.

Dynamixel facts used here (XC330 e-Manual): the EEPROM area (operating mode) is writable only
with torque off; once the bus watchdog fires, its register reads -1 and goal values are
read-only until 98 is written with 0. Some 330-series firmware versions were reported to keep
a motor moving in velocity/current modes after the watchdog fired; check yours.

A leaf: it imports nothing of the package, and not the Dynamixel SDK.
"""

from __future__ import annotations

import math

__all__ = [
    "ADDR_MODEL_NUMBER",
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
    "WATCHDOG_UNIT_MS",
    "REGISTER_NAMES",
    "KNOWN_MODELS",
    "watchdog_units",
]

ADDR_MODEL_NUMBER = 0
ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_POSITION_D_GAIN = 80
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_BUS_WATCHDOG = 98
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
MODE_CURRENT_BASED_POSITION = 5
WATCHDOG_UNIT_MS = 20

REGISTER_NAMES = {
    ADDR_OPERATING_MODE: "operating mode (11)",
    ADDR_TORQUE_ENABLE: "torque enable (64)",
    ADDR_POSITION_D_GAIN: "position D gain (80)",
    ADDR_POSITION_I_GAIN: "position I gain (82)",
    ADDR_POSITION_P_GAIN: "position P gain (84)",
    ADDR_BUS_WATCHDOG: "bus watchdog (98)",
    ADDR_GOAL_CURRENT: "goal current (102)",
    ADDR_GOAL_POSITION: "goal position (116)",
}

# Model numbers from the ROBOTIS e-Manual control tables.
KNOWN_MODELS = {
    1190: "XL330-M077",
    1200: "XL330-M288",
    1220: "XC330-T288",
    1230: "XC330-M181",
    1240: "XC330-M288",
}


def watchdog_units(watchdog_ms: float) -> int:
    """Bus Watchdog register value for ``watchdog_ms`` (20 ms units, rounded up; 0 = off).

    Raises
    ------
    ValueError
        Outside 0 (off) or 1..2540 ms.
    """
    if not (isinstance(watchdog_ms, (int, float)) and math.isfinite(watchdog_ms)):
        raise ValueError(f"watchdog_ms={watchdog_ms!r} must be a number of milliseconds")
    if watchdog_ms == 0:
        return 0
    units = math.ceil(watchdog_ms / WATCHDOG_UNIT_MS)
    if watchdog_ms < 0 or units > 127:
        raise ValueError(
            f"watchdog_ms={watchdog_ms!r} is outside 0 (off) or 1..{127 * WATCHDOG_UNIT_MS} ms"
        )
    return units
