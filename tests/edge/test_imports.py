"""The device runtime must not pull in the workstation's heavy libraries."""

import json
import pkgutil
import subprocess
import sys

import pytest

import edge

FORBIDDEN = ("torch", "pyriemann", "sklearn", "mne")


def test_importing_every_edge_module_imports_no_workstation_library():
    modules = sorted(m.name for m in pkgutil.walk_packages(edge.__path__, "edge."))
    assert "edge.features" in modules and "edge.core.tangent" in modules
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "", f"edge imported {out.stdout.strip()}"


def test_the_check_itself_detects_a_forbidden_import():
    code = "import sys, sklearn; print('sklearn' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "True"


# The daemon's own path: what `trr-edge run` has imported when it makes its first prediction
# (a subprocess, so that nothing this test process imported counts).
FIRST_PREDICTION = """
import json, sys
import edge.model

seen = []
_predict = edge.model.Model.predict_one


def spy(self, sequence):
    if not seen:
        seen.append(sorted(sys.modules))
    return _predict(self, sequence)


edge.model.Model.predict_one = spy
from edge.cli import main

code = main(["run", "--bundle", sys.argv[1], "--source", sys.argv[2], "--hand", "none",
             "--duration", "2"])
print(json.dumps(seen[0] if seen else None))
sys.exit(code)
"""

NEVER_ON_THE_DEVICE = ("mne", "matplotlib", "torch", "pyriemann", "sklearn")
# neither source's path needs scipy's larger packages (the synthetic generator designs its
# filters in numpy: edge.core.filters.butter_sos)
NOT_ON_THE_DEVICE_PATH = ("scipy.signal", "scipy.stats", "scipy.interpolate", "scipy.optimize")


def modules_at_first_prediction(bundle, source):
    out = subprocess.run([sys.executable, "-c", FIRST_PREDICTION, str(bundle), source],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    modules = json.loads(out.stdout.strip().splitlines()[-1])
    assert modules is not None, f"no prediction in 2 s: {out.stderr}"
    return set(modules)


@pytest.fixture(scope="module")
def playback_csv(tmp_path_factory):
    from edge.sources.recording_file import write_playback_file
    from edge.synthetic import synthetic_recording

    path = tmp_path_factory.mktemp("playback") / "session.csv"
    write_playback_file(synthetic_recording(seed=2, subject=1, minutes=0.25)[0], path)
    return path


def test_the_daemon_on_the_synthetic_source_imports_no_workstation_library(tiny_bundle):
    modules = modules_at_first_prediction(tiny_bundle / "bundle", "synthetic")
    assert "edge.daemon" in modules and "onnxruntime" in modules  # the run path was taken
    assert "edge.synthetic" in modules
    bad = modules & set(NEVER_ON_THE_DEVICE + NOT_ON_THE_DEVICE_PATH)
    assert not bad, sorted(bad)


def test_the_daemon_on_the_armband_path_imports_no_scipy_signal(tiny_bundle, playback_csv):
    modules = modules_at_first_prediction(tiny_bundle / "bundle", f"playback:{playback_csv}")
    assert "edge.sources.mindrove" in modules
    bad = modules & set(NEVER_ON_THE_DEVICE + NOT_ON_THE_DEVICE_PATH)
    assert not bad, sorted(bad)


def test_the_streaming_filters_need_no_scipy_signal():
    code = ("import sys\n"
            "import edge.pipeline\n"
            "from edge.core import filters\n"
            "print(filters.FAST_KERNEL, 'scipy.signal' in sys.modules)\n"
            "import scipy.signal._sosfilt as k\n"
            "print(k._sosfilt is filters._sosfilt_kernel)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    # the compiled kernel is loaded without scipy.signal, and scipy.signal then shares it
    assert out == ["True", "False", "True"]
