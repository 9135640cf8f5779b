"""Tests for systemd/install.sh, run for real into a throwaway DESTDIR.

Each test builds a small source tree in a temporary directory from the repository's own
unit, drop-in, udev rule and installer (plus a stand-in config example, which may not exist
in the repository), and installs it with ``--no-venv`` so that nothing is pip-installed.
``PATH`` starts with a directory of recording stand-ins for useradd, systemctl, udevadm and
friends: under DESTDIR the installer must only print those commands, never run them.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
INSTALL_SH = SYSTEMD / "install.sh"
BASH = shutil.which("bash")

SYSTEM_COMMANDS = ("useradd", "usermod", "userdel", "groupadd", "systemctl", "udevadm", "chown")
EXAMPLE_CONFIG = "# stand-in for systemd/config.example.yaml\nbundle: /var/lib/trr-edge/current\n"

pytestmark = pytest.mark.skipif(BASH is None, reason="bash is not installed")


@pytest.fixture
def source(tmp_path) -> Path:
    """A minimal trr-edge source tree with the real installer and systemd files."""
    src = tmp_path / "src"
    (src / "systemd").mkdir(parents=True)
    for name in ("install.sh", "trr-edge.service", "trr-edge-realtime.conf", "99-trr-edge.rules",
                 "trr-edge-learn.service"):
        shutil.copy2(SYSTEMD / name, src / "systemd" / name)
    (src / "systemd" / "config.example.yaml").write_text(EXAMPLE_CONFIG)
    (src / "docs").mkdir()
    (src / "docs" / "deploy-pi.md").write_text("# Deploying\n")
    (src / "pyproject.toml").write_text('[project]\nname = "trr-edge"\n')
    return src


@pytest.fixture
def shims(tmp_path) -> tuple[Path, Path]:
    """A directory of stand-ins that record any call to a system-changing command."""
    bin_dir = tmp_path / "shims"
    bin_dir.mkdir()
    calls = tmp_path / "system-calls.log"
    calls.touch()
    for name in SYSTEM_COMMANDS:
        shim = bin_dir / name
        shim.write_text(f'#!/bin/sh\necho "{name} $*" >> "{calls}"\n')
        shim.chmod(0o755)
    return bin_dir, calls


@pytest.fixture
def destdir(tmp_path) -> Path:
    return tmp_path / "root"


@pytest.fixture
def run(source, shims, destdir):
    """Run the installer of the source tree; returns the CompletedProcess."""
    bin_dir, calls = shims

    def _run(*args: str, check: bool = True, script: Path | None = None, env_extra=None):
        env = {
            "PATH": f"{bin_dir}:{os.environ.get('PATH', '/usr/bin:/bin')}",
            "DESTDIR": str(destdir),
            "LC_ALL": "C",
        }
        env.update(env_extra or {})
        proc = subprocess.run(
            [BASH, str(script or source / "systemd" / "install.sh"), *args],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        if check:
            assert proc.returncode == 0, proc.stdout + proc.stderr
        assert calls.read_text() == "", "a system command ran under DESTDIR"
        return proc

    return _run


def mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under root with its type, mode, content hash and modification time."""
    state = {}
    for path in sorted(root.rglob("*")):
        st = path.lstat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
        link = os.readlink(path) if path.is_symlink() else None
        state[str(path.relative_to(root))] = (
            stat.S_IFMT(st.st_mode),
            mode(path),
            digest,
            link,
            st.st_mtime_ns,
        )
    return state


def make_bundle(destdir: Path, name: str = "trr-v1") -> Path:
    bundle = destdir / "var/lib/trr-edge/bundles" / name
    bundle.mkdir(parents=True)
    (bundle / "model.onnx").write_bytes(b"not really a model")
    (destdir / "var/lib/trr-edge/current").symlink_to(f"bundles/{name}")
    return bundle


def make_venv(destdir: Path, prefix: str = "/opt/trr-edge") -> Path:
    venv = destdir / prefix.lstrip("/") / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "pyvenv.cfg").write_text("home = /usr/bin\n")
    trr_edge = venv / "bin" / "trr-edge"
    trr_edge.write_text("#!/bin/sh\n")
    trr_edge.chmod(0o755)
    return venv


# --- install ---------------------------------------------------------------------------------


def test_install_lays_out_files_with_modes(run, source, destdir):
    proc = run("--no-venv")
    unit = destdir / "etc/systemd/system/trr-edge.service"
    rule = destdir / "etc/udev/rules.d/99-trr-edge.rules"
    config = destdir / "etc/trr-edge/config.yaml"
    doc = destdir / "opt/trr-edge/share/doc/trr-edge/deploy-pi.md"

    assert unit.read_text() == (source / "systemd/trr-edge.service").read_text()
    assert rule.read_text() == (source / "systemd/99-trr-edge.rules").read_text()
    assert config.read_text() == EXAMPLE_CONFIG
    assert doc.read_text() == "# Deploying\n"
    for path in (unit, rule, config, doc):
        assert mode(path) == 0o644, path
    assert mode(destdir / "etc/trr-edge") == 0o755
    assert mode(destdir / "var/lib/trr-edge") == 0o750  # the unit's StateDirectoryMode=
    assert mode(destdir / "var/lib/trr-edge/bundles") == 0o755
    # No real-time drop-in unless asked for, and no venv with --no-venv.
    assert not (destdir / "etc/systemd/system/trr-edge.service.d").exists()
    assert not (destdir / "opt/trr-edge/venv").exists()

    out = proc.stdout
    assert "would run: useradd --system" in out
    assert "would run: usermod --append --groups dialout,video trr-edge" in out
    assert "would run: systemctl daemon-reload" in out
    assert "would run: udevadm control --reload" in out
    assert "would run: systemctl enable trr-edge.service" in out
    # Without a bundle the service is enabled but not started.
    assert "no bundle yet" in out
    assert "would run: systemctl start" not in out and "would run: systemctl restart" not in out


def test_default_source_is_the_scripts_parent(run, destdir):
    proc = run("--no-venv")
    assert (
        "# stand-in for systemd/config.example.yaml"
        in (destdir / "etc/trr-edge/config.yaml").read_text()
    )
    assert "installing from" in proc.stdout


def test_explicit_source_dir(run, source, destdir, tmp_path):
    elsewhere = tmp_path / "elsewhere.sh"
    shutil.copy2(INSTALL_SH, elsewhere)
    run("--no-venv", "--source", str(source), script=elsewhere)
    assert (destdir / "etc/systemd/system/trr-edge.service").is_file()


def test_second_run_changes_nothing(run, destdir):
    run("--no-venv", "--realtime")
    before = snapshot(destdir)
    proc = run("--no-venv", "--realtime")
    assert snapshot(destdir) == before
    assert "installed:" not in proc.stdout
    assert "unchanged:" in proc.stdout


def test_existing_config_is_never_overwritten(run, destdir):
    run("--no-venv")
    config = destdir / "etc/trr-edge/config.yaml"
    config.write_text("hand: {port: /dev/trr-hand}\n")
    config.chmod(0o600)
    proc = run("--no-venv")
    assert config.read_text() == "hand: {port: /dev/trr-hand}\n"
    assert mode(config) == 0o600
    assert "kept:" in proc.stdout


def test_changed_unit_is_reinstalled(run, destdir):
    run("--no-venv")
    unit = destdir / "etc/systemd/system/trr-edge.service"
    original = unit.read_text()
    unit.write_text(original.replace("WatchdogSec=5s", "WatchdogSec=1min"))
    proc = run("--no-venv")
    assert unit.read_text() == original
    assert f"installed: {unit}" in proc.stdout


def test_prefix_is_written_into_the_unit(run, destdir):
    run("--no-venv", "--prefix", "/srv/trr")
    unit = (destdir / "etc/systemd/system/trr-edge.service").read_text()
    assert "ExecStart=/srv/trr/venv/bin/trr-edge run --config /etc/trr-edge/config.yaml" in unit
    assert "/opt/trr-edge" not in unit
    assert (destdir / "srv/trr/share/doc/trr-edge/deploy-pi.md").is_file()


def test_realtime_installs_the_drop_in(run, source, destdir):
    run("--no-venv", "--realtime")
    drop_in = destdir / "etc/systemd/system/trr-edge.service.d/realtime.conf"
    assert drop_in.read_text() == (source / "systemd/trr-edge-realtime.conf").read_text()
    assert mode(drop_in) == 0o644
    # A later run without --realtime leaves it alone and says so.
    proc = run("--no-venv")
    assert drop_in.is_file()
    assert "left in place" in proc.stdout


def test_learn_installs_the_learner(run, destdir):
    proc = run("--no-venv", "--prefix", "/srv/trr")
    learn_unit = destdir / "etc/systemd/system/trr-edge-learn.service"
    assert not learn_unit.exists()  # only with --learn
    assert "trr-edge-learn" not in proc.stdout
    make_bundle(destdir)
    proc = run("--no-venv", "--prefix", "/srv/trr", "--learn")
    unit = learn_unit.read_text()
    assert "ExecStart=/srv/trr/venv/bin/trr-edge learn --config /etc/trr-edge/config.yaml" in unit
    assert "/opt/trr-edge" not in unit and mode(learn_unit) == 0o644
    out = proc.stdout
    assert f"would run: chown trr-edge:trr-edge {destdir}/var/lib/trr-edge/bundles" in out
    assert "would run: systemctl enable trr-edge-learn.service" in out
    assert "systemctl restart trr-edge-learn.service" in out
    # a later run without --learn leaves it, --uninstall removes it
    assert "left in place" in run("--no-venv", "--prefix", "/srv/trr").stdout
    proc = run("--uninstall", "--prefix", "/srv/trr")
    assert not learn_unit.exists()
    assert "would run: systemctl disable --now trr-edge-learn.service" in proc.stdout


def test_start_once_a_bundle_and_config_exist(run, destdir):
    run("--no-venv")
    make_bundle(destdir)
    make_venv(destdir)
    proc = run("--no-venv")
    assert "would run: systemctl start trr-edge.service" in proc.stdout
    assert "warning" not in proc.stderr


def test_changed_files_restart_a_running_service(run, destdir):
    make_bundle(destdir)
    (destdir / "etc/trr-edge").mkdir(parents=True)
    (destdir / "etc/trr-edge/config.yaml").write_text("{}\n")
    proc = run("--no-venv")
    assert "would run: systemctl restart trr-edge.service" in proc.stdout


def test_no_enable_no_start(run, destdir):
    make_bundle(destdir)
    proc = run("--no-venv", "--no-enable", "--no-start")
    assert "would run: systemctl enable" not in proc.stdout
    assert (
        "would run: systemctl start" not in proc.stdout
        and "would run: systemctl restart" not in proc.stdout
    )
    assert "--no-enable" in proc.stdout and "--no-start" in proc.stdout


def test_missing_config_example_is_reported(run, source, destdir):
    (source / "systemd/config.example.yaml").unlink()
    make_bundle(destdir)
    proc = run("--no-venv")
    assert not (destdir / "etc/trr-edge/config.yaml").exists()
    assert (destdir / "etc/trr-edge").is_dir()
    assert "config.example.yaml not found" in proc.stderr
    assert "not starting" in proc.stderr
    assert "would run: systemctl start" not in proc.stdout


# --- errors ------------------------------------------------------------------------------------


def test_missing_source_dir(run, tmp_path):
    proc = run("--no-venv", "--source", str(tmp_path / "nope"), check=False)
    assert proc.returncode == 1
    assert "does not exist" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_source_without_the_unit(run, source):
    (source / "systemd/trr-edge.service").unlink()
    proc = run("--no-venv", check=False)
    assert proc.returncode == 1
    assert "not a trr-edge source tree: systemd/trr-edge.service is missing" in proc.stderr


def test_venv_needs_a_pyproject(run, source):
    (source / "pyproject.toml").unlink()
    proc = run(check=False)
    assert proc.returncode == 1
    assert "pyproject.toml" in proc.stderr


def test_missing_python_interpreter(run, destdir):
    proc = run("--python", "/nonexistent/python3", check=False)
    assert proc.returncode == 1
    assert "'/nonexistent/python3' not found" in proc.stderr
    assert not (destdir / "opt/trr-edge/venv").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--bogus"], "unknown option '--bogus'"),
        (["--prefix"], "option --prefix needs a value"),
        (["--prefix", "relative/dir"], "--prefix must be an absolute path"),
        (["--prefix", "/opt/trr edge"], "--prefix must be an absolute path"),
        (["--prefix", "/"], "--prefix must be an absolute path"),
        (["--prefix", "/opt/../etc"], "must not be / nor contain . or .."),
    ],
)
def test_bad_options(run, args, message):
    proc = run("--no-venv", *args, check=False)
    assert proc.returncode == 1
    assert message in proc.stderr


def test_relative_destdir_is_refused(run):
    proc = run("--no-venv", check=False, env_extra={"DESTDIR": "relative/root"})
    assert proc.returncode == 1
    assert "DESTDIR must be an absolute path" in proc.stderr


def test_help(run):
    proc = run("--help")
    assert "--uninstall" in proc.stdout and "DESTDIR" in proc.stdout


def test_refuses_to_run_unprivileged_without_destdir(shims):
    """Without DESTDIR the installer changes the live system, so it needs root."""
    bin_dir, calls = shims
    # A copy readable by an unprivileged user (pytest's tmp_path is private to root).
    with tempfile.TemporaryDirectory(prefix="trr-install-") as scratch:
        os.chmod(scratch, 0o755)
        script = Path(scratch) / "install.sh"
        shutil.copy2(INSTALL_SH, script)
        script.chmod(0o755)
        command = [BASH, str(script), "--no-venv"]
        if os.geteuid() == 0:
            setpriv = shutil.which("setpriv")
            if setpriv is None:
                pytest.skip("running as root and setpriv is missing: cannot drop privileges")
            command = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups", *command]
        env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "LC_ALL": "C"}
        proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "must run as root" in proc.stderr
    assert calls.read_text() == ""


# --- uninstall ---------------------------------------------------------------------------------


def test_uninstall_keeps_config_and_bundles(run, destdir):
    run("--no-venv", "--realtime")
    bundle = make_bundle(destdir)
    venv = make_venv(destdir)
    config = destdir / "etc/trr-edge/config.yaml"
    config.write_text("edited: true\n")

    proc = run("--uninstall")
    for gone in (
        "etc/systemd/system/trr-edge.service",
        "etc/systemd/system/trr-edge.service.d",
        "etc/udev/rules.d/99-trr-edge.rules",
        "opt/trr-edge",
    ):
        assert not (destdir / gone).exists(), gone
    assert not venv.exists()
    assert config.read_text() == "edited: true\n"
    assert (bundle / "model.onnx").read_bytes() == b"not really a model"
    assert os.readlink(destdir / "var/lib/trr-edge/current") == "bundles/trr-v1"

    out = proc.stdout
    assert "would run: systemctl disable --now trr-edge.service" in out
    assert "would run: systemctl daemon-reload" in out
    assert "would run: userdel trr-edge" in out
    assert "kept:" in out

    # Uninstalling again is harmless.
    run("--uninstall")
    assert config.is_file() and bundle.is_dir()


def test_purge_removes_config_and_bundles(run, destdir):
    run("--no-venv")
    make_bundle(destdir)
    make_venv(destdir)
    proc = run("--purge")
    assert not (destdir / "etc/trr-edge").exists()
    assert not (destdir / "var/lib/trr-edge").exists()
    assert not (destdir / "opt/trr-edge").exists()
    # Nothing but empty directories is left behind.
    leftovers = [p for p in destdir.rglob("*") if not p.is_dir()]
    assert leftovers == []
    assert "purged:" in proc.stdout


def test_uninstall_refuses_to_delete_a_non_venv(run, destdir):
    run("--no-venv")
    impostor = destdir / "opt/trr-edge/venv"
    impostor.mkdir(parents=True)
    (impostor / "precious.txt").write_text("keep me")
    proc = run("--uninstall", check=False)
    assert proc.returncode == 1
    assert "not a virtual environment" in proc.stderr
    assert (impostor / "precious.txt").read_text() == "keep me"


def test_uninstall_uses_the_given_prefix(run, destdir):
    run("--no-venv", "--prefix", "/srv/trr")
    venv = make_venv(destdir, "/srv/trr")
    run("--uninstall", "--prefix", "/srv/trr")
    assert not venv.exists()
    assert not (destdir / "srv/trr").exists()


# --- the script itself -------------------------------------------------------------------------


def test_script_is_executable_and_strict():
    assert os.access(INSTALL_SH, os.X_OK)
    text = INSTALL_SH.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "\nset -euo pipefail\n" in text
    subprocess.run([BASH, "-n", str(INSTALL_SH)], check=True)


def test_shellcheck_clean():
    shellcheck = shutil.which("shellcheck")
    if shellcheck is None:
        pytest.skip("shellcheck is not installed")
    proc = subprocess.run([shellcheck, str(INSTALL_SH)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout
