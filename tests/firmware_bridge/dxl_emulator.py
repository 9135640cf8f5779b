"""An emulated Dynamixel protocol 2.0 bus of XC330 motors on a pseudo-terminal.

A background thread reads instruction packets from the pty master, checks every packet's CRC
with the Dynamixel SDK's own routine (``Protocol2PacketHandler.updateCRC``), removes byte
stuffing and answers PING, READ and WRITE with status packets as XC330 motors do; SYNC WRITE
(broadcast id 0xFE) updates the listed motors without a reply; SYNC READ (broadcast) is
answered by each listed motor in turn. Each motor has a control table
in memory with the XC330-M288 defaults that matter here (model number 1240).

Modelled rules (XC330 e-Manual): the EEPROM area (address < 64) is writable only with torque
off (Access Error otherwise); read-only addresses reject writes; after the bus watchdog
fired (register 98 reads 0xFF, i.e. -1) goal values are read-only (Data Range Error) until 98
is written with 0. Motors listed in ``missing`` never answer.
"""

from __future__ import annotations

import os
import select
import threading
import tty
from collections.abc import Iterable

import numpy as np
from dynamixel_sdk import PacketHandler

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_STATUS = 0x55
INST_SYNC_WRITE = 0x83
INST_SYNC_READ = 0x82
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_ACCESS = 0x07

MODEL_XC330_M288 = 1240
TABLE_SIZE = 256
ADDR_TORQUE = 64
ADDR_WATCHDOG = 98
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
GOAL_RANGE = range(100, 120)  # goal PWM, current, velocity, profile, position
READ_ONLY = set(range(0, 7)) | {69, 70} | set(range(120, 148))

_crc = PacketHandler(2.0).updateCRC


def dxl_crc(data: bytes) -> int:
    """Protocol 2.0 CRC of ``data`` computed by the Dynamixel SDK."""
    return _crc(0, list(data), len(data))


def remove_stuffing(body: bytes) -> bytes:
    """Undo protocol 2.0 byte stuffing (FF FF FD FD -> FF FF FD) in instruction + params."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if (
            len(out) >= 3
            and out[-3:] == b"\xff\xff\xfd"
            and i + 1 < len(body)
            and body[i + 1] == 0xFD
        ):
            i += 1  # skip the stuffed 0xFD
        i += 1
    return bytes(out)


def add_stuffing(body: bytes) -> bytes:
    """Protocol 2.0 byte stuffing: insert 0xFD after every FF FF FD."""
    out = bytearray()
    for b in body:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A complete status packet, stuffed, with the SDK's CRC."""
    body = add_stuffing(bytes([INST_STATUS, error]) + params)
    length = len(body) + 2
    pkt = HEADER + bytes([dxl_id, length & 0xFF, length >> 8]) + body
    crc = dxl_crc(pkt)
    return pkt + bytes([crc & 0xFF, crc >> 8])


def xc330_table(dxl_id: int, model: int = MODEL_XC330_M288) -> bytearray:
    """A control table with XC330-M288 defaults (operating mode 3, torque off)."""
    t = bytearray(TABLE_SIZE)
    t[0:2] = model.to_bytes(2, "little")
    t[6] = 52  # firmware version
    t[7] = dxl_id
    t[8] = 1
    t[9] = 250
    t[11] = 3  # position control mode
    t[38:40] = (2352).to_bytes(2, "little")  # current limit
    t[48:52] = (4095).to_bytes(4, "little")  # max position limit
    t[52:56] = (0).to_bytes(4, "little")
    t[68] = 2  # status return level: all instructions
    t[80:82] = (500).to_bytes(2, "little")
    t[82:84] = (0).to_bytes(2, "little")
    t[84:86] = (1100).to_bytes(2, "little")
    t[102:104] = (2352).to_bytes(2, "little")
    t[116:120] = (2048).to_bytes(4, "little")
    t[132:136] = (2048).to_bytes(4, "little")
    return t


class DxlBusEmulator:
    """XC330 motors answering on a pty; use ``port`` as the serial device.

    Parameters
    ----------
    ids : iterable of int
        Motor ids on the bus.
    missing : iterable of int
        Ids that never answer (unpowered or miswired motors).
    tables : dict of int to bytearray, optional
        Control tables to start from (e.g. those of a bus that was "unplugged").

    Attributes
    ----------
    packets : list of tuple (id, instruction, params)
        Every instruction packet that passed the CRC check, in arrival order.
    raw_packets : list of bytes
        The same packets as received (header, stuffing and CRC included).
    crc_errors : int
        Packets whose CRC did not match the SDK's CRC.
    goal_history : list of ndarray, shape (len(ids),)
        Goal positions after every SYNC WRITE to address 116.
    """

    def __init__(
        self,
        ids: Iterable[int] = range(16),
        missing: Iterable[int] = (),
        tables: dict[int, bytearray] | None = None,
    ) -> None:
        self.ids = tuple(ids)
        self.missing = set(missing)
        self.tables = tables if tables is not None else {i: xc330_table(i) for i in self.ids}
        self.packets: list[tuple[int, int, bytes]] = []
        self.raw_packets: list[bytes] = []
        self.crc_errors = 0
        self.goal_history: list[np.ndarray] = []
        self._lock = threading.RLock()  # predicates of wait_for read the tables
        self._changed = threading.Condition(self._lock)
        self.master, self.slave = os.openpty()
        self._fds = (self.master, self.slave)
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._buf = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dxl-emulator", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- inspection

    def value(self, dxl_id: int, addr: int, size: int) -> int:
        """Unsigned little-endian value of a control-table entry."""
        with self._lock:
            return int.from_bytes(self.tables[dxl_id][addr : addr + size], "little")

    def goals(self) -> np.ndarray:
        """Current goal positions of all motors, ndarray of int64, shape (len(ids),)."""
        return np.array([self.value(i, ADDR_GOAL_POSITION, 4) for i in self.ids])

    def writes_to(self, addr: int) -> list[tuple[int, bytes]]:
        """(id, data) of every WRITE and SYNC WRITE entry that started at ``addr``."""
        out = []
        with self._lock:
            for dxl_id, inst, params in self.packets:
                if inst == INST_WRITE and int.from_bytes(params[0:2], "little") == addr:
                    out.append((dxl_id, params[2:]))
                elif inst == INST_SYNC_WRITE and int.from_bytes(params[0:2], "little") == addr:
                    size = int.from_bytes(params[2:4], "little")
                    body = params[4:]
                    for k in range(0, len(body), size + 1):
                        out.append((body[k], body[k + 1 : k + 1 + size]))
        return out

    def wait_for(self, predicate, timeout: float = 5.0) -> bool:
        """Wait until ``predicate()`` is true (checked after every packet) or the timeout."""
        with self._changed:
            return self._changed.wait_for(predicate, timeout)

    def trip_watchdog(self) -> None:
        """Make every armed watchdog fire, as if the host had gone silent."""
        with self._lock:
            for t in self.tables.values():
                if 0 < t[ADDR_WATCHDOG] < 0x80:
                    t[ADDR_WATCHDOG] = 0xFF

    def unplug(self) -> None:
        """Stop answering and close the pty (the U2D2 disappears)."""
        self._stop.set()
        self._thread.join(2.0)
        # Close once: a second close could hit a reused descriptor number.
        fds, self._fds = self._fds, ()
        for fd in fds:
            os.close(fd)

    close = unplug

    # ---------------------------------------------------------------- bus

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.02)
                if not ready:
                    continue
                data = os.read(self.master, 4096)
            except OSError:
                return
            self._buf += data
            self._parse()

    def _parse(self) -> None:
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                del buf[: max(0, len(buf) - 3)]
                return
            del buf[:start]
            if len(buf) < 7:
                return
            length = int.from_bytes(buf[5:7], "little")
            total = 7 + length
            if len(buf) < total:
                return
            pkt = bytes(buf[:total])
            crc = int.from_bytes(pkt[-2:], "little")
            if dxl_crc(pkt[:-2]) != crc:
                with self._changed:
                    self.crc_errors += 1
                    self._changed.notify_all()
                del buf[:1]
                continue
            del buf[:total]
            with self._lock:
                self.raw_packets.append(pkt)
            body = remove_stuffing(pkt[7:-2])
            self._handle(pkt[4], body[0], body[1:])

    def _reply(self, dxl_id: int, error: int, params: bytes = b"") -> None:
        os.write(self.master, status_packet(dxl_id, error, params))

    def _write_table(self, dxl_id: int, addr: int, data: bytes) -> int:
        """Apply a write as the motor would; returns the status error byte."""
        t = self.tables[dxl_id]
        end = addr + len(data)
        if end > TABLE_SIZE or any(a in READ_ONLY for a in range(addr, end)):
            return ERR_ACCESS
        if addr < ADDR_TORQUE and t[ADDR_TORQUE]:
            return ERR_ACCESS  # EEPROM is locked while the torque is on
        if t[ADDR_WATCHDOG] == 0xFF and any(a in GOAL_RANGE for a in range(addr, end)):
            return ERR_DATA_RANGE  # goal values are read-only after a watchdog error
        t[addr:end] = data
        if t[ADDR_TORQUE]:
            t[ADDR_PRESENT_POSITION : ADDR_PRESENT_POSITION + 4] = t[116:120]
        return 0

    def _handle(self, dxl_id: int, inst: int, params: bytes) -> None:
        with self._changed:
            self.packets.append((dxl_id, inst, params))
            if inst == INST_SYNC_WRITE and dxl_id == BROADCAST_ID:
                addr = int.from_bytes(params[0:2], "little")
                size = int.from_bytes(params[2:4], "little")
                body = params[4:]
                for k in range(0, len(body), size + 1):
                    target = body[k]
                    if target in self.tables and target not in self.missing:
                        self._write_table(target, addr, body[k + 1 : k + 1 + size])
                if addr == ADDR_GOAL_POSITION and size == 4:
                    self.goal_history.append(
                        np.array(
                            [int.from_bytes(self.tables[i][116:120], "little") for i in self.ids]
                        )
                    )
                self._changed.notify_all()
                return
            if inst == INST_SYNC_READ and dxl_id == BROADCAST_ID:
                addr = int.from_bytes(params[0:2], "little")
                size = int.from_bytes(params[2:4], "little")
                replies = [
                    (i, bytes(self.tables[i][addr : addr + size]))
                    for i in params[4:]
                    if i in self.tables and i not in self.missing and addr + size <= TABLE_SIZE
                ]
                self._changed.notify_all()
                for i, data in replies:
                    self._reply(i, 0, data)
                return
            self._changed.notify_all()
            if dxl_id not in self.tables or dxl_id in self.missing:
                return
            t = self.tables[dxl_id]
            if inst == INST_PING:
                reply = (0, bytes(t[0:2]) + bytes([t[6]]))
            elif inst == INST_READ:
                addr = int.from_bytes(params[0:2], "little")
                size = int.from_bytes(params[2:4], "little")
                if addr + size > TABLE_SIZE:
                    reply = (ERR_ACCESS, b"")
                else:
                    reply = (0, bytes(t[addr : addr + size]))
            elif inst == INST_WRITE:
                addr = int.from_bytes(params[0:2], "little")
                reply = (self._write_table(dxl_id, addr, params[2:]), b"")
            else:
                reply = (ERR_INSTRUCTION, b"")
        self._reply(dxl_id, *reply)
