"""Tests for firmware_bridge.sink: the HandSink interface, NullSink, parse_sink_spec."""

from __future__ import annotations

import numpy as np
import pytest

import firmware_bridge
from firmware_bridge.leap import LeapHandSink
from firmware_bridge.mapping import LeapMapping
from firmware_bridge.serial_hand import SerialHandSink
from firmware_bridge.sink import (
    JOINT_NAMES,
    HandSink,
    NullSink,
    check_angles,
    leap_factory,
    parse_sink_spec,
    serial_factory,
)


def test_package_exports():
    if getattr(firmware_bridge, "__file__", None) is None:
        pytest.skip(
            "firmware_bridge was imported as a namespace package: the editable install "
            "predates firmware_bridge/__init__.py; re-run `pip install -e .`"
        )
    assert firmware_bridge.parse_sink_spec is parse_sink_spec
    assert firmware_bridge.JOINT_NAMES == JOINT_NAMES


def test_joint_names_order():
    assert len(JOINT_NAMES) == 15
    assert JOINT_NAMES[:3] == ("Thumb_CMC", "Thumb_MCP", "Thumb_IP")
    assert JOINT_NAMES[-1] == "Pinky_DIP"


def test_sinks_satisfy_the_protocol():
    assert isinstance(NullSink(), HandSink)
    assert isinstance(SerialHandSink("/dev/null-hand"), HandSink)
    assert isinstance(LeapHandSink("/dev/null-hand"), HandSink)


def test_null_sink_counts_and_validates():
    with NullSink() as sink:
        sink.write(0, np.full(15, 170.0))
        sink.safe_pose()
        with pytest.raises(ValueError, match=r"shape \(15,\)"):
            sink.write(1, np.zeros(3))
        bad = np.full(15, 170.0)
        bad[2] = np.nan
        with pytest.raises(ValueError, match=r"non-finite at joints \[2\]"):
            sink.write(2, bad)
    sink.close()  # idempotent
    stats = sink.stats
    assert stats["frames_sent"] == 3 and stats["safe_poses_sent"] == 2
    assert stats["write_errors"] == 0 and stats["reopens"] == 0
    np.testing.assert_array_equal(sink.last_angles_deg, 170.0)


def test_check_angles_passes_arrays_through():
    a = np.zeros(15)
    assert check_angles(a) is a


@pytest.mark.parametrize(
    ("spec", "port", "baud"),
    [
        ("serial:/dev/ttyACM0", "/dev/ttyACM0", 115200),
        ("serial:/dev/ttyACM0,1000000", "/dev/ttyACM0", 1000000),
        ("SERIAL:/dev/ttyUSB1, 57600", "/dev/ttyUSB1", 57600),
        (
            "serial:/dev/serial/by-path/platform-xhci-hcd.0-usb-0:1.2:1.0",
            "/dev/serial/by-path/platform-xhci-hcd.0-usb-0:1.2:1.0",
            115200,
        ),
    ],
)
def test_parse_serial_specs(spec, port, baud):
    sink = parse_sink_spec(spec)
    assert isinstance(sink, SerialHandSink)
    assert (sink.port, sink.baud) == (port, baud)


def test_parse_passes_options_and_leap():
    sink = parse_sink_spec("serial:/dev/ttyACM0", heartbeat_s=0.05)
    assert sink.heartbeat_s == 0.05
    leap = parse_sink_spec("leap:/dev/serial/by-id/usb-FTDI_USB__-__Serial_Converter-if00-port0")
    assert isinstance(leap, LeapHandSink) and leap.baud == 4_000_000
    assert parse_sink_spec("leap:/dev/ttyUSB0,1000000").baud == 1_000_000
    assert isinstance(parse_sink_spec(" none "), NullSink)


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("usb:/dev/ttyACM0", "unknown kind 'usb'"),
        ("/dev/ttyACM0", "missing 'KIND:' prefix"),
        ("serial:", "the port is empty"),
        ("serial:/dev/ttyACM0,fast", "baud rate 'fast'"),
        ("serial:,115200", "the port is empty"),
        ("", "missing 'KIND:' prefix"),
    ],
)
def test_parse_errors_name_spec_and_forms(spec, why):
    with pytest.raises(ValueError) as info:
        parse_sink_spec(spec)
    msg = str(info.value)
    assert repr(spec) in msg and why in msg
    assert "serial:PORT[,BAUD]" in msg and "leap:PORT[,BAUD]" in msg and "none" in msg


def test_parse_rejects_non_string_and_none_options():
    with pytest.raises(ValueError, match="expected a string"):
        parse_sink_spec(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="takes no options"):
        parse_sink_spec("none", heartbeat_s=1)


def test_plugin_factories():
    sink = serial_factory("/dev/ttyACM0,57600", bundle=None, config=None)
    assert isinstance(sink, SerialHandSink) and sink.baud == 57600
    sink = serial_factory("/dev/ttyACM0", config={"serial_options": {"heartbeat_s": 0.05}})
    assert sink.heartbeat_s == 0.05

    class Config:
        leap_mapping = {"safe_pose_rad": {"index_pip": 0.1}}
        leap_options = {"watchdog_ms": 100}

    class Bundle:
        joint_names = list(JOINT_NAMES)

    leap = leap_factory("/dev/ttyUSB0", bundle=Bundle(), config=Config())
    assert isinstance(leap, LeapHandSink) and isinstance(leap.mapping, LeapMapping)
    assert leap.mapping.safe_pose_flex_rad[2] == 0.1
    assert leap.refresh_s == pytest.approx(0.025)


def test_factories_refuse_a_bundle_with_another_joint_order():
    swapped = list(JOINT_NAMES)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    with pytest.raises(ValueError, match="joint order"):
        serial_factory("/dev/ttyACM0", bundle={"joint_names": swapped})
    with pytest.raises(ValueError, match="joint order"):
        leap_factory("/dev/ttyUSB0", bundle={"joint_names": swapped[:14]})


def test_a_sink_without_hardware_has_an_empty_hand_state():
    from firmware_bridge.interface import NullSink

    assert NullSink().hand_state() == {}
