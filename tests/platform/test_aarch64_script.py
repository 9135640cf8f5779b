"""Tests for tests/platform/aarch64.sh that run in a second, without the network.

The script's real run (minutes: a Debian arm64 root under emulation) is its own CI step;
here: it is strict and shellcheck-clean, it refuses bad settings before touching anything,
and a download that fails stops it loudly with the step, the network hint and the log tail.
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent / "aarch64.sh"
BASH = shutil.which("bash")

pytestmark = pytest.mark.skipif(BASH is None, reason="bash is not installed")


def run_script(tmp_path, env_extra, path_prefix=None):
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "LC_ALL": "C",
           "TRR_AARCH64_WORK": str(tmp_path / "work"),
           "TRR_AARCH64_PYTHON": sys.executable}
    if path_prefix is not None:
        env["PATH"] = f"{path_prefix}{os.pathsep}{env['PATH']}"
    env.update(env_extra)
    return subprocess.run([BASH, str(SCRIPT)], env=env, capture_output=True, text=True,
                          timeout=60)


def test_script_is_executable_and_strict():
    assert os.access(SCRIPT, os.X_OK)
    text = SCRIPT.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "\nset -euo pipefail\n" in text
    subprocess.run([BASH, "-n", str(SCRIPT)], check=True)


def test_shellcheck_clean():
    shellcheck = shutil.which("shellcheck")
    if shellcheck is None:
        pytest.skip("shellcheck is not installed")
    proc = subprocess.run([shellcheck, str(SCRIPT)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout


@pytest.mark.parametrize(("env", "message"), [
    ({"TRR_AARCH64_SUITE": "buster"},
     "TRR_AARCH64_SUITE='buster' is not supported: use bookworm (Raspberry Pi OS 12) or trixie"),
    ({"TRR_AARCH64_RUN_S": "1"}, "TRR_AARCH64_RUN_S='1' must be a whole number of seconds"),
    ({"TRR_AARCH64_PYTHON": "/nonexistent/python"},
     "no Python at /nonexistent/python: set up the project's virtualenv first"),
])
def test_bad_settings_are_refused_before_any_work(tmp_path, env, message):
    proc = run_script(tmp_path, env)
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"aarch64: error: {message}")
    assert proc.stderr.count("\n") == 1
    assert not (tmp_path / "work").exists()


def test_a_failed_download_fails_loudly(tmp_path):
    bin_dir = Path(sys.executable).parent
    if not ((bin_dir / "trr-export").exists() and (bin_dir / "trr-edge").exists()):
        pytest.skip("the project's console scripts are not beside this Python")
    for tool in ("dpkg-deb", "tar", "wget", "perl"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")
    # an apt-get that cannot reach its mirror (and whose update fails the same way)
    fake = tmp_path / "fake-bin"
    fake.mkdir()
    (fake / "apt-get").write_text(
        "#!/bin/sh\necho \"E: Failed to fetch http://mirror.invalid/debian: Temporary failure "
        "resolving 'mirror.invalid' ($1)\" >&2\nexit 100\n")
    (fake / "apt-get").chmod(0o755)
    proc = run_script(tmp_path, {}, path_prefix=fake)
    assert proc.returncode == 1
    assert "emulator and debootstrap (apt-get download)  FAILED" in proc.stdout
    # exit 100 is apt-get's own (as root the script tried apt-get update too)
    assert re.search(r"aarch64: FAILED at step 1, emulator and debootstrap \(apt-get download\) "
                     r"\(exit (100|1)\): could not download or unpack qemu-user-static and "
                     r"debootstrap: check the network", proc.stderr), proc.stderr
    assert "Temporary failure resolving 'mirror.invalid' (download)" in proc.stderr  # log tail
    assert "aarch64: OK" not in proc.stdout
    # nothing half-made is left to be taken for a cache next time
    assert not (tmp_path / "work" / "tools").exists()
