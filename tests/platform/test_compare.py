"""Tests for tests/platform/compare.py, the checks of the aarch64 script, on the host.

The emulated run itself is ``bash tests/platform/aarch64.sh`` (minutes, network); here each
check is fed inputs that pass and inputs that must fail.
"""

import importlib.util
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
_spec = importlib.util.spec_from_file_location("platform_compare", HERE / "compare.py")
compare = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(compare)


def run_cli(*args):
    return subprocess.run([sys.executable, str(HERE / "compare.py"), *args],
                          capture_output=True, text=True, timeout=60)


# --- apt sources -----------------------------------------------------------------------------


def _os_release(tmp_path, codename="bookworm"):
    path = tmp_path / "os-release"
    path.write_text(f'NAME="Debian GNU/Linux"\nVERSION_CODENAME={codename}\n')
    return path


def test_mirror_from_deb822_skips_security_and_disabled(tmp_path):
    d = tmp_path / "sources.list.d"
    d.mkdir()
    (d / "debian.sources").write_text(
        "Types: deb\nURIs: http://security.example.org/debian-security\n"
        "Suites: bookworm-security\nComponents: main\n\n"
        "Enabled: no\nTypes: deb\nURIs: http://old.example.org/debian\nSuites: bookworm\n\n"
        "Types: deb deb-src\n# a comment\nURIs: http://mirror.example.org/debian/\n"
        "Suites: bookworm bookworm-updates\nComponents: main\n")
    (d / "other.sources.disabled").write_text("Types: deb\nURIs: http://x.org\nSuites: a\n")
    got = compare.apt_mirror(tmp_path / "none.list", d, _os_release(tmp_path))
    assert got == "http://mirror.example.org/debian"


def test_mirror_from_one_line_sources_with_options(tmp_path):
    lst = tmp_path / "sources.list"
    lst.write_text("# deb http://commented.example.org/debian bookworm main\n"
                   "deb-src http://src.example.org/debian bookworm main\n"
                   "deb [arch=amd64 signed-by=/usr/share/keyrings/k.gpg] "
                   "http://ftp.example.org/debian bookworm main contrib\n")
    got = compare.apt_mirror(lst, tmp_path / "no-dir", _os_release(tmp_path))
    assert got == "http://ftp.example.org/debian"


def test_mirror_of_the_own_release_beats_a_third_party_listed_first(tmp_path):
    d = tmp_path / "sources.list.d"
    d.mkdir()
    (d / "aaa-vendor.list").write_text("deb https://vendor.example.com/apt nodistro main\n")
    (d / "debian.sources").write_text(
        "Types: deb\nURIs: http://deb.example.org/debian\nSuites: bookworm\nComponents: main\n")
    assert compare.apt_mirror(tmp_path / "none", d, _os_release(tmp_path)) == \
        "http://deb.example.org/debian"


def test_no_mirror_names_the_fix(tmp_path):
    with pytest.raises(compare.CheckFailed, match="TRR_AARCH64_MIRROR"):
        compare.apt_mirror(tmp_path / "none", tmp_path / "none.d", tmp_path / "none-release")


# --- requirements ----------------------------------------------------------------------------


def _wheel(tmp_path, requires):
    path = tmp_path / "trr_edge-0.1.0-py3-none-any.whl"
    meta = "Metadata-Version: 2.1\nName: trr-edge\nVersion: 0.1.0\n" + "".join(
        f"Requires-Dist: {r}\n" for r in requires)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("trr_edge-0.1.0.dist-info/METADATA", meta)
    return path


def test_device_requirements_are_base_hand_and_mne(tmp_path):
    wheel = _wheel(tmp_path, [
        "numpy>=1.24", "mindrove>=5.0", 'torch>=2.3; extra == "export"',
        "mne>=1.6; extra == 'export'", 'dynamixel-sdk>=3.7; extra == "hand"',
        'h5py>=3.8; extra == "emg2pose"', 'tomli>=2; python_version < "3.11"'])
    assert compare.device_requirements(wheel) == [
        "numpy>=1.24", "mindrove>=5.0", "mne>=1.6", "dynamixel-sdk>=3.7",
        'tomli>=2; python_version < "3.11"']


def test_learn_requirements_pin_the_hosts_torch(tmp_path):
    wheel = _wheel(tmp_path, [
        "numpy>=1.24", 'torch>=2.3; extra == "export"', 'torch>=2.3; extra == "learn"',
        'onnx<1.23,>=1.15; extra == "learn"', 'dynamixel-sdk>=3.7; extra == "hand"'])
    assert compare.learn_requirements(wheel, "2.13.0+cpu") == [
        "torch==2.13.0", "onnx<1.23,>=1.15"]
    with pytest.raises(compare.CheckFailed, match="no learn extra"):
        compare.learn_requirements(_wheel(tmp_path, ["numpy>=1.24"]), "2.13.0")


def test_torch_deps_leave_out_the_gpu_and_x86_only_packages(tmp_path):
    with pytest.raises(compare.CheckFailed, match="no torch in"):
        compare.torch_deps(tmp_path)
    info = tmp_path / "torch-2.9.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: torch\nVersion: 2.9.0\n"
        "Requires-Dist: filelock\nRequires-Dist: sympy>=1.13.3\n"
        'Requires-Dist: nvidia-cudnn-cu12==9.10.2.21; platform_system == "Linux" and '
        'platform_machine == "x86_64"\n'
        'Requires-Dist: cuda-bindings<14,>=13.0.3; platform_system == "Linux"\n'
        'Requires-Dist: triton==3.5.0; platform_system == "Linux"\n'
        'Requires-Dist: opt-einsum>=3.3; extra == "opt-einsum"\n'
        'Requires-Dist: setuptools; python_version >= "3.12"\n')
    assert compare.torch_deps(tmp_path) == [
        "filelock", "sympy>=1.13.3", 'setuptools; python_version >= "3.12"']


def test_decided_wants_trained_then_a_decision(tmp_path):
    from edge.learning import decisions

    with pytest.raises(compare.CheckFailed, match="logged nothing"):
        compare.decided(tmp_path)
    decisions.append(tmp_path, "trained", windows=100, seconds=2.0)
    decisions.append(tmp_path, "rejected", why="x", running_ae=3.0, candidate_ae=3.1)
    assert compare.decided(tmp_path).startswith("rejected: running 3.00 deg, candidate 3.10")


def test_device_requirements_of_a_bad_wheel(tmp_path):
    bad = tmp_path / "x.whl"
    bad.write_text("not a zip")
    with pytest.raises(compare.CheckFailed, match="pip wheel --no-deps"):
        compare.device_requirements(bad)
    with pytest.raises(compare.CheckFailed, match="no requirements"):
        compare.device_requirements(_wheel(tmp_path, []))


# --- angles and predictions ------------------------------------------------------------------


def _replay(path, angles, t=None):
    t = np.arange(len(angles)) * 50 + 599 if t is None else t
    np.savez(path, angles=np.asarray(angles, dtype=np.float32), t=t)
    return path


def test_angles_within_tolerance_report_the_max(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 180, size=(20, 15))
    b = a.copy()
    b[7, 3] += 2e-4
    pairs = [(_replay(tmp_path / "x.npz", a), _replay(tmp_path / "g.npz", b))]
    worst, report = compare.compare_angles(pairs, 1e-3)
    assert worst == pytest.approx(2e-4, rel=0.1)
    assert "prediction 7, joint 3" in report[0]


def test_angles_beyond_tolerance_fail_naming_the_place(tmp_path):
    a = np.full((5, 15), 90.0)
    b = a.copy()
    b[2, 11] += 0.01
    host, guest = _replay(tmp_path / "x.npz", a), _replay(tmp_path / "g.npz", b)
    with pytest.raises(compare.CheckFailed, match=r"differ by 0\.01 deg > 0\.001 deg at "
                                                  r"prediction 2 \(t 699\), joint 11"):
        compare.compare_angles([(host, guest)], 1e-3)
    proc = run_cli("angles", str(host), str(guest), "--tol", "1e-3")
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


@pytest.mark.parametrize("case", ["times", "shape", "nan", "empty"])
def test_angles_of_other_predictions_fail(tmp_path, case):
    a = np.full((5, 15), 90.0)
    b, t = a.copy(), None
    if case == "times":
        t = np.arange(5) * 50 + 600
    elif case == "shape":
        b = a[:4]
    elif case == "nan":
        b[1, 1] = np.nan
    elif case == "empty":
        a = b = np.zeros((0, 15))
    host = _replay(tmp_path / "x.npz", a)
    guest = _replay(tmp_path / "g.npz", b, t if case == "times" else None)
    with pytest.raises(compare.CheckFailed):
        compare.compare_angles([(host, guest)], 1e-3)


def test_odd_number_of_replays_is_a_one_line_error(tmp_path):
    proc = run_cli("angles", str(tmp_path / "x.npz"))
    assert proc.returncode == 1
    assert "HOST.npz GUEST.npz pairs" in proc.stderr and "Traceback" not in proc.stderr


def test_predictions_are_counted_and_a_silent_run_fails(tmp_path):
    tel = tmp_path / "t.jsonl"
    tel.write_text("".join(json.dumps({"t": 599 + 50 * i, "angles": [90.0] * 15}) + "\n"
                           for i in range(3)))
    assert compare.count_predictions(tel) == 3
    proc = run_cli("predictions", str(tel), "--at-least", "4")
    assert proc.returncode == 1 and "3 predictions, expected at least 4" in proc.stderr
    assert run_cli("predictions", str(tel)).stdout == "3 predictions\n"
    with pytest.raises(compare.CheckFailed, match="made no prediction"):
        compare.count_predictions(tmp_path / "missing.jsonl")
    tel.write_text(json.dumps({"t": 1, "angles": [float("nan")] * 15}) + "\n")
    with pytest.raises(compare.CheckFailed, match="without finite angles"):
        compare.count_predictions(tel)


# --- the guest's imports ---------------------------------------------------------------------


def _modules_on_disk(package):
    root = REPO / package
    names = set()
    for path in root.rglob("*.py"):
        parts = path.relative_to(REPO).with_suffix("").parts
        # a module counts where every directory above it is a package
        if all((REPO.joinpath(*parts[:k]) / "__init__.py").is_file()
               for k in range(1, len(parts))):
            names.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


@pytest.mark.parametrize("package", compare.PACKAGES)
def test_the_walk_finds_every_module(package):
    assert set(compare.module_names(package)) == _modules_on_disk(package)


def test_guest_check_refuses_a_host_that_is_not_aarch64():
    with pytest.raises(compare.CheckFailed, match="not aarch64"):
        compare.check_guest(machine="x86_64")


def test_guest_check_imports_everything_then_wants_the_aarch64_sdk_library():
    # on the x86 host every module imports and the sinks load, but the MindRove SDK loads its
    # x86 library: the last check must say so
    with pytest.raises(compare.CheckFailed, match="not its aarch64 library"):
        compare.check_guest(machine="aarch64")


def test_guest_check_names_each_module_that_fails_to_import(tmp_path, monkeypatch):
    pkg = tmp_path / "brokenpkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "good.py").write_text("X = 1\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "bad.py").write_text("import no_such_module_anywhere\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(compare.CheckFailed) as err:
        compare.check_guest(packages=("brokenpkg",), machine="aarch64")
    assert "1 of 4 modules fail to import" in str(err.value)
    assert "brokenpkg.sub.bad (ModuleNotFoundError: No module named " in str(err.value)


# --- int8 ------------------------------------------------------------------------------------


def _int8_replays(tmp_path, arm_shift=0.02, across_shift=0.0):
    """x86 float/int8 and aarch64 float/int8 replays: the int8 ones off by ``arm_shift`` at
    one angle, both aarch64 ones off the x86 ones by ``across_shift`` elsewhere."""
    rng = np.random.default_rng(1)
    f = rng.uniform(0, 180, size=(30, 15))
    q = f + rng.uniform(-0.01, 0.01, size=f.shape)
    q[4, 2] += arm_shift
    arm_f, arm_q = f + 1e-6, q.copy()
    arm_f[9, 7] += across_shift
    arm_q[9, 7] += across_shift
    return [_replay(tmp_path / n, a) for n, a in
            (("x86-f.npz", f), ("x86-q.npz", q), ("arm-f.npz", arm_f), ("arm-q.npz", arm_q))]


def test_int8_figures_per_platform_and_across(tmp_path):
    files = _int8_replays(tmp_path, arm_shift=0.2, across_shift=0.05)
    got = compare.compare_int8(*files, bound=0.5)
    assert got["aarch64"]["n"] == 30
    assert got["aarch64"]["max"] == pytest.approx(0.2, abs=0.011)
    assert got["x86_64"]["max"] == pytest.approx(0.2, abs=0.011)
    assert got["across"]["max"] == pytest.approx(0.05, rel=1e-4)
    assert 0 < got["across"]["mean"] < got["across"]["max"]


@pytest.mark.parametrize(("arm_shift", "across_shift", "what"), [
    (0.8, 0.0, "from its float replay by up to 0.8"),
    (0.0, 0.9, "from the x86 int8 replay by up to 0.9"),
])
def test_int8_beyond_the_bound_fails(tmp_path, arm_shift, across_shift, what):
    files = _int8_replays(tmp_path, arm_shift, across_shift)
    with pytest.raises(compare.CheckFailed, match=what):
        compare.compare_int8(*files, bound=0.5)
    proc = run_cli("int8", *map(str, files), "--bound", "0.5")
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "more than the 0.5 deg allowed" in proc.stderr


def test_int8_cli_reports_records_and_reads_the_bundle(tmp_path):
    from edge.bundle import int8_deltas

    files = _int8_replays(tmp_path)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "manifest.json").write_text(json.dumps({"files": {}, "int8": {
        "file": "model.int8.onnx", "n_sequences": 119, "max_abs_diff_deg": 0.55,
        "mean_abs_diff_deg": 0.087}}))  # the old single delta
    plat = tmp_path / "platform.json"
    plat.write_text(json.dumps({"machine": "aarch64", "onnxruntime": "1.23.2",
                                "isa": ["asimd", "asimddp"]}))
    record, note = tmp_path / "record.json", tmp_path / "note"
    proc = run_cli("int8", *map(str, files), "--bundle", str(tmp_path / "b"),
                   "--platform", str(plat), "--record", str(record), "--note", str(note))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("aarch64 (asimd asimddp, ONNX Runtime 1.23.2) int8 vs float: "
                               "30 predictions, |diff| mean")
    assert lines[1].startswith("x86_64 int8 vs float: |diff| mean")
    assert lines[2].startswith("aarch64 int8 vs x86_64 int8: |diff| mean 0 max 0 deg")
    assert lines[3] == ("bundle records |int8 - float| mean 0.087 max 0.550 deg on the "
                        "workstation (119 validation sequences, ONNX Runtime ?)")
    # the record is an entry the loader reads as a platform's delta
    (delta,) = int8_deltas({"int8": {"platforms": [json.loads(record.read_text())]}})
    assert delta.machine == "aarch64" and delta.n_sequences == 30
    assert delta.max_abs_diff_deg == pytest.approx(0.02, abs=0.011)
    assert "on aarch64" in note.read_text()
    # a bundle without int8 figures is named
    (tmp_path / "b" / "manifest.json").write_text(json.dumps({"files": {}}))
    proc = run_cli("int8", *map(str, files), "--bundle", str(tmp_path / "b"))
    assert proc.returncode == 1 and "records no int8 difference" in proc.stderr
