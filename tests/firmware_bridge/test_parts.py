"""The hand bridge's packages in parts: the protocol, the serial hand and the LEAP hand.

Each package re-exports its parts' names so the import paths callers use keep working; the
parts import their siblings directly (never their own package's ``__init__``), import the
project's modules at the top, and log under their package's logger.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import logging
import pkgutil
from pathlib import Path

import pytest

import firmware_bridge

PACKAGES = ["firmware_bridge.protocol", "firmware_bridge.serial_hand", "firmware_bridge.leap"]
# function-local imports the parts may keep, each for start-up (optional libraries)
LOCAL_OK = {"serial", "termios", "dynamixel_sdk"}


def parts(package: str) -> list[str]:
    pkg = importlib.import_module(package)
    return [f"{package}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__)]


def source_of(module: str) -> tuple[Path, str]:
    path = Path(importlib.import_module(module).__file__)
    return path, path.read_text()


@pytest.mark.parametrize("package", PACKAGES)
def test_the_package_re_exports_every_public_name_of_its_parts(package):
    pkg = importlib.import_module(package)
    exported = set(pkg.__all__)
    for module in parts(package):
        part = importlib.import_module(module)
        for name in getattr(part, "__all__", []):
            if name in exported:
                assert getattr(pkg, name) is getattr(part, name), f"{package}.{name}"
    for name in pkg.__all__:
        assert hasattr(pkg, name), f"{package} lists {name} but has no such name"


def test_the_protocol_re_exports_every_part_name():
    for module in parts("firmware_bridge.protocol"):
        part = importlib.import_module(module)
        missing = set(part.__all__) - set(firmware_bridge.protocol.__all__)
        assert missing <= {"checked_joints", "unframe"}, (module, missing)


def test_the_names_callers_import_stay_where_they_were():
    from firmware_bridge.leap import (  # noqa: F401 - the import is the test
        ADDR_BUS_WATCHDOG,
        ADDR_GOAL_POSITION,
        ADDR_PRESENT_POSITION,
        KNOWN_MODELS,
        MODE_CURRENT_BASED_POSITION,
        LeapHandError,
        LeapHandSink,
        watchdog_units,
    )
    from firmware_bridge.protocol import (  # noqa: F401
        AnswerReader,
        FrameReader,
        Message,
        decode_frame,
        encode_answer,
        encode_frame,
        encode_frame_v2,
        host_clock_ms,
    )
    from firmware_bridge.serial_hand import SerialHandSink  # noqa: F401

    assert issubclass(LeapHandError, firmware_bridge.HandError)


@pytest.mark.parametrize("package", PACKAGES)
def test_parts_import_siblings_directly_and_the_project_at_the_top(package):
    for module in parts(package):
        path, text = source_of(module)
        tree = ast.parse(text)
        lines = text.splitlines()
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            where = f"{path.name}:{node.lineno}"
            relative = isinstance(node, ast.ImportFrom) and node.level > 0
            if relative:
                target = importlib.util.resolve_name("." * node.level + (node.module or ""),
                                                     module.rsplit(".", 1)[0])
                assert target != package, f"{where} imports its own package's __init__"
            if node in tree.body:
                continue
            # a function-local import: an optional library, with its reason beside it
            assert not relative, f"{where}: the project imported inside a function"
            names = {a.name.split(".")[0] for a in node.names} if isinstance(
                node, ast.Import) else {node.module.split(".")[0]}
            assert names <= LOCAL_OK, f"{where} imports {names} inside a function"
            assert "#" in lines[node.lineno - 1], f"{where}: a local import without its reason"


@pytest.mark.parametrize("package", ["firmware_bridge.serial_hand", "firmware_bridge.leap"])
def test_the_drivers_parts_log_under_the_drivers_logger(package):
    parent = logging.getLogger(package)
    loggers = [getattr(importlib.import_module(m), "logger", None) for m in parts(package)]
    loggers = [lg for lg in loggers if lg is not None]  # a table of constants logs nothing
    assert len(loggers) >= 2
    for logger in loggers:
        assert logger.name.startswith(package + ".") and logger.parent is parent
