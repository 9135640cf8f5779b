"""The Dynamixel protocol 2.0 exchanges of a :class:`~firmware_bridge.leap.driver.LeapHandSink`:
connect, configure the 16 motors, the goal's Sync Write, the present position's Sync Read.

Startup (``open``, and every reconnect), for motor ids 0-15:

1. ping every id; a missing one is an error that names it (each exchange of the start-up is
   tried up to three times when its status packet does not come);
2. clear a bus-watchdog error left by an earlier session (98 = 0: while it is set every goal
   value is read-only), torque off, operating mode 5 (current-based position, address 11);
3. position gains P (84) = 600, scaled by 0.75 on the finger side joints 0, 4, 8; I (82) = 0;
   D (80) = 200; goal current (102) = 350 (XC330 unit: 1 mA), which caps the grip force;
4. write the safe pose as the goal position (116), torque on (64), then arm the bus watchdog
   (98, 20 ms units) so a motor stops when the host goes silent.

:class:`DynamixelBus` is a part of the sink's class, not a sink of its own: it owns the SDK's
port, Sync Write and Sync Read (``_port``, ``_sync``, ``_reader``) and uses the sink's
parameters (``port``, ``baud``, ``ids``, the gains, ``_watchdog_units``), its goal
(``_goal``, ``_goal_bytes``), ``_present_src``, its counters and the writer thread's
``_last_tx`` and ``_next_open``. The Dynamixel SDK (the optional "hand" extra) and pyserial
load when a LEAP Hand is used, not with the package.
"""

from __future__ import annotations

import logging
import math
import os
import time
from typing import Any

from ..interface import N_JOINTS, HandError
from ..mapping import LEAP_SIDE_JOINTS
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
    REGISTER_NAMES,
)

logger = logging.getLogger(__name__)

__all__ = ["LeapHandError", "DynamixelBus", "bus_errors", "load_sdk"]

_TRIES = 3  # attempts of one start-up exchange whose status packet did not come


class LeapHandError(HandError):
    """The LEAP Hand cannot be started: port missing, baud unsupported, a motor silent."""


def bus_errors() -> tuple[type[BaseException], ...]:
    """Exceptions a failing serial bus raises through pyserial and the SDK."""
    import serial  # optional: pyserial loads with the driver, not the package

    errors: list[type[BaseException]] = [serial.SerialException, OSError]
    try:
        import termios  # tcflush on a hung-up tty raises termios.error

        errors.append(termios.error)
    except ImportError:  # not POSIX
        pass
    return tuple(errors)


def load_sdk() -> Any:
    try:
        import dynamixel_sdk  # optional ("hand" extra): loads when a LEAP Hand is used
    except ImportError as exc:  # the optional "hand" extra
        raise LeapHandError(
            "the LEAP Hand needs the dynamixel-sdk package (pip install 'trr-edge[hand]')"
        ) from exc
    return dynamixel_sdk


class DynamixelBus:
    """The bus half of the LEAP Hand sink (see the module docstring)."""

    def _connect(self) -> Any:
        if not os.path.exists(self.port):
            raise LeapHandError(
                f"LEAP hand port {self.port} does not exist; is the U2D2 plugged in? "
                "(stable names are under /dev/serial/by-id/)"
            )
        port = self._sdk.PortHandler(self.port)
        try:
            ok = port.setBaudRate(self.baud)  # opens the port
        except bus_errors() as exc:
            raise LeapHandError(f"cannot open LEAP hand port {self.port}: {exc}") from exc
        if not ok:
            raise LeapHandError(f"cannot open LEAP hand port {self.port} at {self.baud} baud")
        return port

    def _drop_link(self) -> None:
        self._close_port()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        self._sync = None
        self._reader = None
        self._set_connected(False)
        if port is None or not port.is_open:
            return
        try:
            port.closePort()
        except bus_errors() as exc:
            logger.debug("LEAP hand %s: close failed: %s", self.port, exc)

    def _check(self, dxl_id: int, what: str, result: int, error: int) -> None:
        if result != self._sdk.COMM_SUCCESS:
            raise LeapHandError(
                f"LEAP motor {dxl_id}: {what} failed on {self.port}: "
                f"{self._packet.getTxRxResult(result)}"
            )
        if error:
            raise LeapHandError(
                f"LEAP motor {dxl_id}: {what} rejected: {self._packet.getRxPacketError(error)}"
            )

    def _txrx(self, call: Any, *args: Any) -> Any:
        """One request/status exchange, tried up to ``_TRIES`` times when the status packet
        did not come (or came corrupt): every request used here (ping, register read or
        write) is idempotent, and a status lost once must not abort the start-up."""
        out = call(self._port, *args)
        for _ in range(_TRIES - 1):
            result = out[-2]
            if result not in (self._sdk.COMM_RX_TIMEOUT, self._sdk.COMM_RX_CORRUPT):
                break
            self._port.clearPort()  # drop a late or partial status before asking again
            out = call(self._port, *args)
        return out

    def _write_reg(self, dxl_id: int, addr: int, size: int, value: int) -> None:
        p = self._packet
        call = {1: p.write1ByteTxRx, 2: p.write2ByteTxRx}.get(size, p.write4ByteTxRx)
        result, error = self._txrx(call, dxl_id, addr, value)
        self._check(dxl_id, f"write {value} to {REGISTER_NAMES.get(addr, addr)}", result, error)

    def _read_reg(self, dxl_id: int, addr: int) -> int:
        value, result, error = self._txrx(self._packet.read1ByteTxRx, dxl_id, addr)
        self._check(dxl_id, f"read {REGISTER_NAMES.get(addr, addr)}", result, error)
        return int(value)

    def _configure(self, first: bool) -> None:
        """Ping and set up every motor; raises LeapHandError naming the motors at fault."""
        sdk = self._sdk
        missing = []
        for dxl_id in self.ids:
            model, result, error = self._txrx(self._packet.ping, dxl_id)
            if result != sdk.COMM_SUCCESS:
                missing.append(dxl_id)
            elif model not in KNOWN_MODELS:
                logger.warning("LEAP motor %d: unexpected model number %d", dxl_id, model)
            else:
                logger.debug("LEAP motor %d: %s", dxl_id, KNOWN_MODELS[model])
        if missing:
            raise LeapHandError(
                f"LEAP motors {missing} did not answer a ping on {self.port} at {self.baud} "
                f"baud (expected ids {list(self.ids)}); check power, cabling, ids and baud rate"
            )
        for dxl_id in self.ids:
            # A watchdog error from an earlier session makes every goal value read-only.
            self._write_reg(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
            # EEPROM (operating mode) needs torque off; after a reconnect skip that if the
            # motor kept its mode, so the hand does not go limp.
            if first or self._read_reg(dxl_id, ADDR_OPERATING_MODE) != MODE_CURRENT_BASED_POSITION:
                self._write_reg(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
                self._write_reg(dxl_id, ADDR_OPERATING_MODE, 1, MODE_CURRENT_BASED_POSITION)
        for j, dxl_id in enumerate(self.ids):
            p = self.p_gain
            if j in LEAP_SIDE_JOINTS:
                p = int(round(p * self.side_gain_scale))
            self._write_reg(dxl_id, ADDR_POSITION_P_GAIN, 2, p)
            self._write_reg(dxl_id, ADDR_POSITION_I_GAIN, 2, self.i_gain)
            self._write_reg(dxl_id, ADDR_POSITION_D_GAIN, 2, self.d_gain)
            self._write_reg(dxl_id, ADDR_GOAL_CURRENT, 2, self.current_ma)
            self._write_reg(dxl_id, ADDR_GOAL_POSITION, 4, int(self._goal[j]))
        for dxl_id in self.ids:
            self._write_reg(dxl_id, ADDR_TORQUE_ENABLE, 1, 1)
        self._sync = sdk.GroupSyncWrite(self._port, self._packet, ADDR_GOAL_POSITION, 4)
        for j, dxl_id in enumerate(self.ids):
            self._sync.addParam(dxl_id, self._goal_bytes[j])
        self._reader = sdk.GroupSyncRead(self._port, self._packet, ADDR_PRESENT_POSITION, 4)
        for dxl_id in self.ids:
            self._reader.addParam(dxl_id)
        if self._watchdog_units:
            for dxl_id in self.ids:
                self._write_reg(dxl_id, ADDR_BUS_WATCHDOG, 1, self._watchdog_units)
        self._set_connected(True)

    def _sync_write_goal(self) -> bool:
        for j, dxl_id in enumerate(self.ids):
            v = int(self._goal[j])
            b = self._goal_bytes[j]
            b[0], b[1], b[2], b[3] = v & 0xFF, (v >> 8) & 0xFF, (v >> 16) & 0xFF, (v >> 24) & 0xFF
            self._sync.changeParam(dxl_id, b)
        try:
            result = self._sync.txPacket()
            ok = result == self._sdk.COMM_SUCCESS
            failure = None if ok else self._packet.getTxRxResult(result)
        except bus_errors() as exc:
            failure = str(exc)
        if failure is None:
            self._last_tx = time.monotonic()
            return True
        self._port.is_using = False  # the SDK leaves its busy flag set when the write raised
        self._bump("write_errors")
        logger.warning(
            "LEAP hand %s: sync write failed (%s); reconnecting every %.2f s",
            self.port,
            failure,
            self.reopen_s,
        )
        self._close_port()
        self._next_open = time.monotonic() + self.reopen_s
        return False

    def _sync_write_byte(self, addr: int, value: int, what: str) -> None:
        sync = self._sdk.GroupSyncWrite(self._port, self._packet, addr, 1)
        for dxl_id in self.ids:
            sync.addParam(dxl_id, [value & 0xFF])
        try:
            result = sync.txPacket()
        except bus_errors() as exc:
            logger.warning("LEAP hand %s: %s failed: %s", self.port, what, exc)
            return
        if result != self._sdk.COMM_SUCCESS:
            logger.warning(
                "LEAP hand %s: %s failed: %s", self.port, what, self._packet.getTxRxResult(result)
            )

    def _read_present(self) -> list[float | None] | None:
        """One Sync Read of the present position, in the bundle's joint order and degrees;
        None when it failed (logged at debug level: the writes tell whether the bus is up)."""
        reader = self._reader
        try:
            result = reader.txRxPacket()
        except bus_errors() as exc:
            self._port.is_using = False  # the SDK leaves its busy flag set when a read raised
            logger.debug("LEAP hand %s: present position read failed: %s", self.port, exc)
            return None
        if result != self._sdk.COMM_SUCCESS:
            logger.debug("LEAP hand %s: present position read failed: %s", self.port,
                         self._packet.getTxRxResult(result))
            return None
        ids = self.ids
        if not all(reader.isAvailable(i, ADDR_PRESENT_POSITION, 4) for i in ids):
            return None
        out: list[float | None] = [None] * N_JOINTS
        for src, j, scale, offset in self._present_src:
            counts = reader.getData(ids[j], ADDR_PRESENT_POSITION, 4)
            if counts >= 1 << 31:  # a signed 32-bit register
                counts -= 1 << 32
            flexion = counts * (2.0 * math.pi / 4096.0) - math.pi
            out[src] = math.degrees((flexion - offset) / scale)
        return out
