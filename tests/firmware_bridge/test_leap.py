"""Tests for LeapHandSink against an emulated bus of 16 XC330 motors on a pty."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk", reason="the LEAP tests need dynamixel-sdk")

from firmware_bridge.leap import (  # noqa: E402 - after the importorskip
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_CURRENT,
    ADDR_GOAL_POSITION,
    ADDR_OPERATING_MODE,
    ADDR_POSITION_D_GAIN,
    ADDR_POSITION_I_GAIN,
    ADDR_POSITION_P_GAIN,
    ADDR_TORQUE_ENABLE,
    LeapHandError,
    LeapHandSink,
    watchdog_units,
)
from firmware_bridge.mapping import LeapMapping  # noqa: E402

TIMEOUT = 5.0
SLOW = 60.0  # deadline for what takes many emulated round trips (a reconnect) on a busy machine


def hand_pose(value: float) -> np.ndarray:
    a = np.linspace(value, value + 28.0, 15)
    return a


@pytest.fixture
def bus(dxl):
    emulator = dxl.DxlBusEmulator()
    yield emulator
    emulator.close()


def make_sink(port, **kwargs):
    kwargs.setdefault("close_settle_s", 0.0)
    return LeapHandSink(port, **kwargs)


def test_startup_configures_every_motor(bus, dxl):
    sink = make_sink(bus.port, watchdog_ms=200)
    sink.open()
    try:
        for j, i in enumerate(range(16)):
            assert bus.value(i, ADDR_OPERATING_MODE, 1) == 5
            assert bus.value(i, ADDR_POSITION_P_GAIN, 2) == (450 if j in (0, 4, 8) else 600)
            assert bus.value(i, ADDR_POSITION_I_GAIN, 2) == 0
            assert bus.value(i, ADDR_POSITION_D_GAIN, 2) == 200
            assert bus.value(i, ADDR_GOAL_CURRENT, 2) == 350
            assert bus.value(i, ADDR_BUS_WATCHDOG, 1) == 10  # 200 ms in 20 ms units
            assert bus.value(i, ADDR_TORQUE_ENABLE, 1) == 1
        np.testing.assert_array_equal(bus.goals(), LeapMapping().safe_pose_counts())
        assert sink.connected
    finally:
        sink.close()
    assert bus.crc_errors == 0
    # (an exchange whose status packet came late is asked again: count motors, not packets)
    writes = [(i, params) for i, inst, params in bus.packets if inst == dxl.INST_WRITE]
    torque_on = [(k, i) for k, (i, p) in enumerate(writes)
                 if p[:2] == b"\x40\x00" and p[2] == 1]
    armed = [(k, i) for k, (i, p) in enumerate(writes) if p[:2] == b"\x62\x00" and p[2] != 0]
    mode = [(k, i) for k, (i, p) in enumerate(writes) if p[:2] == b"\x0b\x00"]
    for done in (torque_on, armed, mode):
        assert {i for _, i in done} == set(range(16))
    # the watchdog is armed only once every torque is on (it cannot fire during startup)
    assert min(armed)[0] > max(torque_on)[0]
    assert max(mode)[0] < min(torque_on)[0]


def test_every_instruction_packet_passes_the_sdk_crc(bus, dxl):
    """Every packet the sink sent carries the CRC the Dynamixel SDK's routine computes."""
    sink = make_sink(bus.port)
    with sink:
        sink.write(0, hand_pose(120.0))
        assert bus.wait_for(lambda: len(bus.goal_history) >= 2, TIMEOUT)
    assert bus.wait_for(lambda: len(bus.raw_packets) == len(bus.packets), TIMEOUT)
    assert bus.crc_errors == 0 and len(bus.raw_packets) > 16 * 8
    for pkt in bus.raw_packets:
        assert pkt[:4] == dxl.HEADER
        assert int.from_bytes(pkt[5:7], "little") == len(pkt) - 7
        assert dxl.dxl_crc(pkt[:-2]) == int.from_bytes(pkt[-2:], "little")
    syncs = [p for i, inst, p in bus.packets if inst == dxl.INST_SYNC_WRITE and i == 0xFE]
    params = syncs[0]
    assert int.from_bytes(params[0:2], "little") == ADDR_GOAL_POSITION
    assert int.from_bytes(params[2:4], "little") == 4
    assert [params[4 + 5 * k] for k in range(16)] == list(range(16))
    assert len(params) == 4 + 16 * 5


def test_streams_goal_positions_matching_the_mapping(bus, wait_until):
    mapping = LeapMapping()
    sink = make_sink(bus.port, mapping=mapping)
    with sink:
        for v in (170.0, 140.0, 110.0):
            angles = hand_pose(v)
            expected = mapping.to_counts(angles).copy()
            sink.write(0, angles)
            assert bus.wait_for(lambda e=expected: np.array_equal(bus.goals(), e), TIMEOUT)
            np.testing.assert_array_equal(sink.goal_counts, expected)
        # flexing closes: PIP goals above flat, pinky-free thumb within its clip
        assert np.all(bus.goals()[[2, 6, 10]] > 2048)
        sink.safe_pose()
        assert bus.wait_for(lambda: np.array_equal(bus.goals(), mapping.safe_pose_counts()))
        assert wait_until(lambda: sink.stats["safe_poses_sent"] == 1)
    stats = sink.stats
    assert stats["targets_sent"] >= 3 and stats["write_errors"] == 0


def test_idle_sink_refreshes_the_goal_for_the_watchdog(bus, wait_until):
    sink = make_sink(bus.port, watchdog_ms=100, refresh_s=0.01)
    with sink:
        sink.write(0, hand_pose(150.0))
        assert bus.wait_for(lambda: len(bus.goal_history) >= 5, TIMEOUT)
        assert wait_until(lambda: sink.stats["refreshes_sent"] >= 3)
        last = bus.goal_history[-1]
        np.testing.assert_array_equal(last, sink.goal_counts)


def test_close_sends_safe_pose_then_torque_off(bus):
    mapping = LeapMapping.from_dict({"safe_pose_rad": {"index_pip": 0.2}})
    sink = make_sink(bus.port, mapping=mapping)
    sink.open()
    sink.write(0, hand_pose(100.0))
    assert bus.wait_for(lambda: len(bus.goal_history) >= 1, TIMEOUT)
    sink.close()
    sink.close()  # idempotent
    # the emulator reads what the sink wrote before it closed the port
    assert bus.wait_for(lambda: all(bus.value(i, ADDR_TORQUE_ENABLE, 1) == 0 for i in range(16)))
    np.testing.assert_array_equal(bus.goals(), mapping.safe_pose_counts())
    assert bus.goals()[2] > 2048
    assert not sink.connected


def test_close_can_keep_holding_the_safe_pose(bus):
    sink = make_sink(bus.port, torque_off_on_exit=False)
    with sink:
        sink.write(0, hand_pose(100.0))
    assert bus.wait_for(lambda: all(bus.value(i, ADDR_BUS_WATCHDOG, 1) == 0 for i in range(16)))
    assert all(bus.value(i, ADDR_TORQUE_ENABLE, 1) == 1 for i in range(16))
    np.testing.assert_array_equal(bus.goals(), LeapMapping().safe_pose_counts())


def test_startup_recovers_a_tripped_watchdog_and_locked_eeprom(dxl):
    bus = dxl.DxlBusEmulator()
    try:
        for t in bus.tables.values():
            t[ADDR_TORQUE_ENABLE] = 1  # left on by an earlier session
            t[ADDR_BUS_WATCHDOG] = 5
        bus.trip_watchdog()
        assert bus.value(3, ADDR_BUS_WATCHDOG, 1) == 0xFF
        sink = make_sink(bus.port)
        with sink:
            assert all(bus.value(i, ADDR_OPERATING_MODE, 1) == 5 for i in range(16))
            sink.write(0, hand_pose(130.0))
            expected = LeapMapping().to_counts(hand_pose(130.0))
            assert bus.wait_for(lambda: np.array_equal(bus.goals(), expected), TIMEOUT)
    finally:
        bus.close()


def test_missing_motors_are_named(dxl):
    bus = dxl.DxlBusEmulator(missing=(3, 11))
    try:
        sink = make_sink(bus.port)
        with pytest.raises(LeapHandError, match=r"motors \[3, 11\] did not answer"):
            sink.open()
        assert not sink.connected
        with pytest.raises(RuntimeError, match="not open"):
            sink.write(0, hand_pose(100.0))
    finally:
        bus.close()


def test_missing_port_is_a_clear_error(tmp_path):
    sink = make_sink(str(tmp_path / "ttyUSB9"))
    with pytest.raises(LeapHandError, match="does not exist"):
        sink.open()


def test_reconnects_without_going_limp(tmp_path, dxl, wait_until):
    """After the U2D2 comes back the sink reconfigures the motors (torque kept on) and sends
    the newest targets first. Every wait is for an event the test can see (a write error, the
    reopen, the second bus's first goal), not for a time: the reconnect pings and configures
    16 motors, about 90 round trips through the emulator, which a busy machine makes slow."""
    link = tmp_path / "ttyLEAP"
    bus1 = dxl.DxlBusEmulator()
    os.symlink(bus1.port, link)
    # stale_s: the targets written while the bus is gone must still be fresh when the (slow)
    # reconnect is done; going safe behind a missing port is tested in test_serial_faults
    sink = make_sink(str(link), reopen_s=0.02, stale_s=120.0)
    bus2 = None
    try:
        sink.open()
        sink.write(0, hand_pose(150.0))
        assert bus1.wait_for(lambda: len(bus1.goal_history) >= 1, SLOW)
        tables = bus1.tables
        bus1.unplug()
        os.remove(link)
        assert wait_until(lambda: sink.stats["write_errors"] >= 1 and not sink.connected, SLOW)
        for i in range(50):
            sink.write(i, hand_pose(120.0 + i * 0.1))  # never blocks while the bus is gone
        bus2 = dxl.DxlBusEmulator(tables=tables)  # the motors stayed powered
        os.symlink(bus2.port, link)
        expected = LeapMapping().to_counts(hand_pose(120.0 + 49 * 0.1))
        assert wait_until(lambda: sink.stats["reopens"] >= 1, SLOW), sink.stats
        assert bus2.wait_for(lambda: len(bus2.goal_history) >= 1, SLOW)
        np.testing.assert_array_equal(bus2.goal_history[0], expected)  # the newest, first
        assert sink.stats["reopens"] == 1 and sink.connected
        torque_writes = [d for _, d in bus2.writes_to(ADDR_TORQUE_ENABLE)]
        assert b"\x00" not in torque_writes  # mode 5 was kept: no torque off on reconnect
        assert all(bus2.value(i, ADDR_BUS_WATCHDOG, 1) == 10 for i in range(16))
    finally:
        sink.close()
        bus1.close()
        if bus2 is not None:
            bus2.close()


def test_watchdog_units():
    assert watchdog_units(0) == 0
    assert watchdog_units(20) == 1
    assert watchdog_units(250) == 13
    assert watchdog_units(2540) == 127
    for bad in (-1, 2541, float("nan")):
        with pytest.raises(ValueError, match="watchdog_ms"):
            watchdog_units(bad)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"baud": 4_000_001}, "not a rate the Dynamixel SDK supports"),
        ({"watchdog_ms": 5000}, "watchdog_ms"),
        ({"watchdog_ms": 100, "refresh_s": 0.2}, "shorter than the watchdog"),
        ({"current_ma": 5000}, "current_ma"),
        ({"p_gain": -1}, "p_gain"),
        ({"side_gain_scale": 0.0}, "side_gain_scale"),
        ({"ids": range(15)}, "16 distinct"),
        ({"mapping": {"joints": {"bogus": {}}}}, "unknown LEAP joint 'bogus'"),
    ],
)
def test_constructor_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LeapHandSink("/dev/ttyUSB0", **kwargs)


def test_targets_that_stop_become_the_safe_goal_and_it_keeps_being_refreshed(bus, wait_until):
    """Nothing calls the sink after the targets (the daemon's loop is stuck): the writer
    thread makes the safe pose the goal after stale_s and keeps refreshing it under the bus
    watchdog, so the motors go there rather than freeze where the watchdog stops them."""
    import time

    safe = LeapMapping().safe_pose_counts()
    sink = make_sink(bus.port, watchdog_ms=100, refresh_s=0.02, stale_s=0.25)
    with sink:
        sink.write(0, hand_pose(150.0))
        t0 = time.monotonic()
        assert bus.wait_for(lambda: not np.array_equal(bus.goals(), safe), TIMEOUT)
        assert bus.wait_for(lambda: np.array_equal(bus.goals(), safe), TIMEOUT)
        took = time.monotonic() - t0
        n = len(bus.goal_history)
        assert wait_until(lambda: len(bus.goal_history) >= n + 3)  # refreshed
        np.testing.assert_array_equal(bus.goal_history[-1], safe)
        assert sink.stats["stale_safe_poses"] == 1
    assert 0.2 <= took <= 0.8


def test_hand_state_reports_the_present_position(bus, wait_until):
    """The present position the motors report (the emulator: the goal), mapped back to the
    bundle's joints; the pinky drives no LEAP motor, so it has no present angle."""
    sink = make_sink(bus.port, present_s=0.05)
    pose = hand_pose(130.0)
    with sink:
        sink.write(0, pose)
        assert bus.wait_for(lambda: len(bus.goal_history) >= 1, TIMEOUT)
        n = sink.stats["present_reads"]
        # two reads after the goal went out, the last one answered (a busy machine may make
        # one time out: that is counted, not an error)
        seen = []

        def answered() -> bool:
            seen[:] = [sink.hand_state()]
            return sink.stats["present_reads"] >= n + 2 and seen[0]["answering"] is True

        assert wait_until(answered, SLOW)
        state = seen[0]
    assert state["protocol"] == "dynamixel" and state["answering"] is True
    assert state["unanswered"] == 0
    assert state["answer_timeouts"] <= sink.stats["present_read_errors"]
    assert state["last_answer_age_s"] < SLOW and state["connected"] is True
    present = state["present_deg"]
    assert len(present) == 15
    mapping = LeapMapping()
    flex = mapping.flexion_rad(pose)  # what each motor was sent, clipped to its limits
    expected: list[float | None] = [None] * 15
    for i, jm in enumerate(mapping.joints):
        if jm.source is not None and expected[jm.source] is None:
            expected[jm.source] = float(np.degrees((flex[i] - jm.offset_rad) / jm.scale))
    assert [p is None for p in present] == [e is None for e in expected]
    assert present[12:] == [None, None, None]  # the pinky drives no motor
    for got, want in zip(present, expected, strict=True):
        if want is not None:
            assert got == pytest.approx(want, abs=0.1)  # one motor count is 0.088 deg
    index_pip = 4
    assert present[index_pip] == pytest.approx(pose[index_pip], abs=0.1)  # within limits
    assert sink.hand_state()["connected"] is False  # closed
