"""Checks of the systemd unit, its real-time drop-in and the udev rule.

The unit is checked with the real ``systemd-analyze``:

* ``verify`` parses it as systemd would and reports unknown directives, unparsable values
  and a missing ExecStart binary. It exits 0 on most of these (it only logs "ignoring"), so
  the test reads its output: no line may concern our unit. ExecStart points at
  /opt/trr-edge/venv, which does not exist on a build machine, so the test verifies a copy
  rendered into a temporary directory with only the binary swapped for an existing one;
  everything else, User= and Group= included, is the shipped text (verify does not look up
  users). Negative tests inject a typo, a bad value and a misplaced directive and show they
  are reported.
* ``security --offline=true`` scores the sandbox. The overall exposure must stay at or below
  2.0, and every check that does not pass must be one of the exceptions listed (with its
  reason) in ``ACCEPTED_EXPOSURE``.

The tests skip only when systemd-analyze is not installed.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "trr-edge.service"
DROP_IN = REPO / "systemd" / "trr-edge-realtime.conf"
RULES = REPO / "systemd" / "99-trr-edge.rules"

SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or (
    "/usr/bin/systemd-analyze" if Path("/usr/bin/systemd-analyze").exists() else None
)
needs_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (package systemd)"
)

EXEC_BINARY = "/opt/trr-edge/venv/bin/trr-edge"
EXEC_LINE = f"ExecStart={EXEC_BINARY} run --config /etc/trr-edge/config.yaml"

# systemd labels 1.0-4.9 "OK"; the unit scores 1.4 and 2.0 leaves room for a small deliberate
# relaxation, not for dropping a whole layer (the seccomp filter alone is worth 1.6).
EXPOSURE_THRESHOLD = 2.0

# Checks of `systemd-analyze security` that the unit fails on purpose (json_field: why).
ACCEPTED_EXPOSURE = {
    "PrivateNetwork": "the armband is reached over Wi-Fi",
    "RestrictAddressFamilies_AF_INET_INET6": "the armband's UDP/TCP stream",
    "RestrictAddressFamilies_AF_UNIX": "the sd_notify socket and the journal",
    "RestrictAddressFamilies_AF_NETLINK": "glibc getaddrinfo() enumerates interfaces",
    "IPAddressDeny": "the allow list holds the private LAN ranges the armband lives on",
    "PrivateDevices": "the hand is a serial device (/dev/ttyUSB*, /dev/ttyACM*)",
    "DeviceAllow": "serial hands and /dev/vcio (vcgencmd) are the device ACL",
    "SupplementaryGroups": "dialout for the serial hand, video for /dev/vcio",
    "PrivateUsers": "a user namespace would not map the dialout and video groups",
    "ProcSubset": "psutil reads /proc/stat and /proc/meminfo for the monitor",
    "RootDirectoryOrRootImage": "runs from a venv on the host's root file system",
}


# --- helpers -----------------------------------------------------------------------------------


def existing_executable() -> str:
    path = shutil.which("true") or "/bin/true"
    assert Path(path).is_file(), "no 'true' binary to stand in for the daemon"
    return str(Path(path).resolve())


def render_unit(directory: Path, text: str | None = None, drop_in: str | None = None) -> Path:
    """Write the unit (and optionally its drop-in) into ``directory``, ExecStart runnable."""
    text = UNIT.read_text() if text is None else text
    assert text.count(EXEC_LINE) == 1, "the unit's ExecStart= line changed: update the test"
    unit = directory / "trr-edge.service"
    unit.write_text(text.replace(EXEC_BINARY, existing_executable(), 1))
    if drop_in is not None:
        (directory / "trr-edge.service.d").mkdir()
        (directory / "trr-edge.service.d" / "realtime.conf").write_text(drop_in)
    return unit


def verify(unit: Path) -> tuple[int, list[str]]:
    """Run ``systemd-analyze verify``; return its exit code and the lines about our unit.

    verify also loads the units ours depends on (network-online.target, multi-user.target)
    from the host; lines about those belong to the host, not to this project.
    """
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = (proc.stdout + proc.stderr).splitlines()
    ours = [
        line
        for line in lines
        if str(unit.parent) in line or unit.name in line or "trr-edge" in line
    ]
    return proc.returncode, ours


def security(unit: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SYSTEMD_ANALYZE, "security", "--offline=true", *extra, str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )


def overall_exposure(unit: Path) -> tuple[float, str]:
    proc = security(unit)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    match = re.search(r"Overall exposure level for \S+: ([0-9]+\.[0-9]) (\w+)", proc.stdout)
    assert match, f"no overall exposure line in:\n{proc.stdout}"
    return float(match.group(1)), match.group(2)


def failed_checks(unit: Path) -> dict[str, str]:
    """json_field -> description of every security check that adds exposure."""
    proc = security(unit, "--json=short")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    checks = json.loads(proc.stdout)
    assert len(checks) > 50, "systemd-analyze security returned fewer checks than expected"
    return {
        c["json_field"]: c["description"]
        for c in checks
        if c["exposure"] is not None and float(c["exposure"]) > 0
    }


def directives(text: str) -> dict[str, list[str]]:
    """Every ``Key=value`` of a unit file, values in order (keys may repeat)."""
    found: dict[str, list[str]] = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not a Key=value line: {raw!r}"
        found.setdefault(key.strip(), []).append(value.strip())
    return found


# --- systemd-analyze verify ----------------------------------------------------------------


@needs_analyze
def test_unit_verifies_cleanly(tmp_path):
    code, ours = verify(render_unit(tmp_path))
    assert code == 0
    assert ours == [], "\n".join(ours)


@needs_analyze
def test_unit_with_realtime_drop_in_verifies_cleanly(tmp_path):
    code, ours = verify(render_unit(tmp_path, drop_in=DROP_IN.read_text()))
    assert code == 0
    assert ours == [], "\n".join(ours)


@needs_analyze
@pytest.mark.parametrize(
    ("replace", "by", "reported"),
    [
        ("WatchdogSec=5s", "WatchdgSec=5s", "Unknown key 'WatchdgSec'"),
        ("WatchdogSec=5s", "WatchdogSec=5 parsecs", "5 parsecs"),
        ("DeviceAllow=char-ttyUSB rw", "DeviceAllow=char-ttyUSB rwz", "rwz"),
        ("RestrictAddressFamilies=AF_UNIX", "RestrictAddressFamilies=AF_UNIXX", "AF_UNIXX"),
        ("Type=notify", "Type=notfy", "notfy"),
        ("RestartSec=2s", "RestartSec=2s\nRestart=sometimes", "sometimes"),
        # A [Service] directive that slipped into [Unit]:
        ("StartLimitBurst=5", "StartLimitBurst=5\nTimeoutStopSec=10s", "section [Unit]"),
    ],
)
def test_verify_reports_a_broken_directive(tmp_path, replace, by, reported):
    text = UNIT.read_text()
    assert replace in text
    _code, ours = verify(render_unit(tmp_path, text.replace(replace, by, 1)))
    # The condition test_unit_verifies_cleanly asserts on now fails, naming the problem.
    assert ours != []
    assert any(reported in line for line in ours), ours


@needs_analyze
def test_verify_reports_a_broken_drop_in(tmp_path):
    # Shows the drop-in beside the rendered unit is really parsed.
    broken = DROP_IN.read_text().replace("CPUSchedulingPolicy=fifo", "CPUSchedulingPolicy=fifoo")
    _code, ours = verify(render_unit(tmp_path, drop_in=broken))
    assert any("realtime.conf" in line and "fifoo" in line for line in ours), ours


@needs_analyze
def test_verify_fails_on_the_missing_daemon_binary(tmp_path):
    # Why the unit is rendered: as shipped, ExecStart names the venv made by install.sh.
    unit = tmp_path / "trr-edge.service"
    unit.write_text(UNIT.read_text().replace(EXEC_BINARY, str(tmp_path / "nope/trr-edge")))
    code, ours = verify(unit)
    assert code != 0
    assert any("is not executable" in line for line in ours), ours


# --- systemd-analyze security ----------------------------------------------------------------


@needs_analyze
def test_security_exposure_is_low(tmp_path):
    score, label = overall_exposure(render_unit(tmp_path))
    print(f"systemd-analyze security: overall exposure {score} {label}")
    assert score <= EXPOSURE_THRESHOLD, f"exposure {score} {label} > {EXPOSURE_THRESHOLD}"


@needs_analyze
def test_only_accepted_security_checks_fail(tmp_path):
    failed = failed_checks(render_unit(tmp_path))
    unexpected = {k: v for k, v in failed.items() if k not in ACCEPTED_EXPOSURE}
    assert unexpected == {}, unexpected


@needs_analyze
def test_security_check_catches_a_dropped_sandbox(tmp_path):
    weakened = "\n".join(
        line
        for line in UNIT.read_text().splitlines()
        if not line.startswith(("SystemCallFilter=", "ProtectSystem=", "NoNewPrivileges="))
    )
    unit = render_unit(tmp_path, weakened + "\n")
    failed = failed_checks(unit)
    assert {"ProtectSystem", "NoNewPrivileges", "SystemCallFilter_privileged"} <= set(failed)
    score, _label = overall_exposure(unit)
    assert score > EXPOSURE_THRESHOLD


# --- what the unit must say (REFERENCE §7) ---------------------------------------------------


def test_unit_directives_the_daemon_relies_on():
    d = directives(UNIT.read_text())
    assert d["Type"] == ["notify"]
    assert d["NotifyAccess"] == ["main"]
    assert d["ExecStart"] == [EXEC_LINE.partition("=")[2]]
    assert d["WatchdogSec"] == ["5s"]
    assert d["Restart"] == ["on-failure"]
    assert d["User"] == ["trr-edge"] and d["Group"] == ["trr-edge"]
    assert d["SupplementaryGroups"] == ["dialout video"]
    assert d["StateDirectory"] == ["trr-edge"] and d["ConfigurationDirectory"] == ["trr-edge"]
    # Serial hands need the devices: a closed policy with an ACL, never PrivateDevices=yes.
    assert d["DevicePolicy"] == ["closed"]
    assert {"char-ttyUSB rw", "char-ttyACM rw", "/dev/vcio rw"} <= set(d["DeviceAllow"])
    assert d.get("PrivateDevices", ["no"]) == ["no"]
    families = d["RestrictAddressFamilies"][0].split()
    assert {"AF_UNIX", "AF_INET"} <= set(families)
    assert d["CapabilityBoundingSet"] == [""]
    assert d["ProtectSystem"] == ["strict"]
    assert d["MemoryDenyWriteExecute"] == ["yes"]
    assert d["CPUAffinity"] == ["2 3"]
    assert "OMP_NUM_THREADS=1" in " ".join(d["Environment"]).split()
    # Real-time scheduling only comes from the optional drop-in.
    assert "CPUSchedulingPolicy" not in d


def test_drop_in_directives():
    d = directives(DROP_IN.read_text())
    assert DROP_IN.read_text().count("[Service]") == 1
    assert d["CPUSchedulingPolicy"] == ["fifo"]
    priority = int(d["CPUSchedulingPriority"][0])
    assert 1 <= priority < 50, "stay below the kernel's threaded interrupt handlers (FIFO 50)"
    assert d["LimitRTPRIO"] == [str(priority)]
    assert d["CPUSchedulingResetOnFork"] == ["no"], "ONNX Runtime threads must inherit"


# --- udev rule -------------------------------------------------------------------------------

UDEV_TOKEN = re.compile(
    r'\s*(?P<key>[A-Z_]+(?:\{[^}]+\})?)\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>[^"]*)"\s*(,|$)'
)
UDEV_MATCH_KEYS = {"ACTION", "SUBSYSTEM", "DRIVER", "KERNEL", "DRIVERS", "SUBSYSTEMS"}
UDEV_ASSIGN_KEYS = {"GROUP", "MODE", "SYMLINK", "OWNER"}


def udev_rules(text: str) -> list[list[tuple[str, str, str]]]:
    """Parse rule lines into (key, operator, value) tokens; reject anything else."""
    rules = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens, pos = [], 0
        while pos < len(line):
            match = UDEV_TOKEN.match(line, pos)
            assert match, f"99-trr-edge.rules:{number}: cannot parse at {line[pos:]!r}"
            tokens.append((match["key"], match["op"], match["value"]))
            pos = match.end()
        for key, op, _value in tokens:
            base = key.split("{")[0]
            if base in ("ATTR", "ATTRS"):
                continue
            assert base in UDEV_MATCH_KEYS | UDEV_ASSIGN_KEYS, f"line {number}: unknown key {key}"
            if base in UDEV_MATCH_KEYS:
                assert op in ("==", "!="), f"line {number}: {key} is a match key, got {op}"
            else:
                assert op in ("=", "+=", ":="), f"line {number}: {key} is assigned, got {op}"
        rules.append(tokens)
    return rules


def test_udev_rule_sets_ftdi_latency_and_stable_name():
    rules = udev_rules(RULES.read_text())
    u2d2 = [("ATTRS{idVendor}", "==", "0403"), ("ATTRS{idProduct}", "==", "6014")]

    latency = [r for r in rules if ("ATTR{latency_timer}", "=", "1") in r]
    assert len(latency) == 1
    assert ("SUBSYSTEM", "==", "usb-serial") in latency[0]
    assert all(t in latency[0] for t in u2d2)

    symlink = [r for r in rules if ("SYMLINK", "+=", "trr-hand") in r]
    assert len(symlink) == 1
    assert ("SUBSYSTEM", "==", "tty") in symlink[0]
    assert ("GROUP", "=", "dialout") in symlink[0]
    assert all(t in symlink[0] for t in u2d2)


def test_udev_parser_rejects_a_typo():
    with pytest.raises(AssertionError):
        udev_rules('SUBSYSTEM=="tty", SYMLNK+="trr-hand"\n')
    with pytest.raises(AssertionError):
        udev_rules('SUBSYSTEM="tty", SYMLINK+="trr-hand"\n')


# --- the learner's unit (trr-edge-learn.service) --------------------------------------------

LEARN_UNIT = REPO / "systemd" / "trr-edge-learn.service"
LEARN_EXEC = f"ExecStart={EXEC_BINARY} learn --config /etc/trr-edge/config.yaml"


def render_learn_unit(directory: Path, text: str | None = None) -> Path:
    """The learner's unit beside the daemon's (it names it in After= and PartOf=)."""
    render_unit(directory)
    text = LEARN_UNIT.read_text() if text is None else text
    assert text.count(LEARN_EXEC) == 1, "the learner's ExecStart= line changed: update the test"
    unit = directory / "trr-edge-learn.service"
    unit.write_text(text.replace(EXEC_BINARY, existing_executable(), 1))
    return unit


@needs_analyze
def test_learn_unit_verifies_cleanly(tmp_path):
    code, ours = verify(render_learn_unit(tmp_path))
    assert code == 0
    assert ours == [], "\n".join(ours)


@needs_analyze
@pytest.mark.parametrize(
    ("replace", "by", "reported"),
    [
        ("CPUQuota=80%", "CPUQuota=80 percent", "80 percent"),
        ("MemoryMax=1.5G", "MemoryMax=1.5Q", "1.5Q"),
        ("IOWeight=10", "IOWeigth=10", "Unknown key 'IOWeigth'"),
    ],
)
def test_learn_unit_verify_reports_a_broken_directive(tmp_path, replace, by, reported):
    text = LEARN_UNIT.read_text()
    assert replace in text
    _code, ours = verify(render_learn_unit(tmp_path, text.replace(replace, by, 1)))
    assert any(reported in line for line in ours), ours


@needs_analyze
def test_learn_unit_exposure_is_low(tmp_path):
    score, label = overall_exposure(render_learn_unit(tmp_path))
    print(f"systemd-analyze security (learner): overall exposure {score} {label}")
    assert score <= EXPOSURE_THRESHOLD, f"exposure {score} {label} > {EXPOSURE_THRESHOLD}"


def test_learn_unit_stays_off_the_daemons_cores():
    d = directives(LEARN_UNIT.read_text())
    daemon = directives(UNIT.read_text())
    assert d["ExecStart"] == [LEARN_EXEC.partition("=")[2]]
    assert d["User"] == daemon["User"] and d["Group"] == daemon["Group"]
    assert d["StateDirectory"] == daemon["StateDirectory"]
    assert not set(d["CPUAffinity"][0].split()) & set(daemon["CPUAffinity"][0].split())
    assert int(d["Nice"][0]) >= 10 and int(d["CPUWeight"][0]) < 100
    assert d["CPUQuota"] == ["80%"] and d["MemoryMax"] == ["1.5G"]
    assert int(d["IOWeight"][0]) < 100
    assert d["PartOf"] == ["trr-edge.service"] and "trr-edge.service" in d["After"][0]
    assert d["PrivateNetwork"] == ["yes"]
    assert "OMP_NUM_THREADS=1" in " ".join(d["Environment"]).split()
