"""The recording code's parts: each imports without the record extra, none imports its
session, no import circle between them (function-local imports counted), and the small
pieces the session is made of (the hand's teleoperation, the clock fit)."""

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np

from edge.config import Config
from export.labels.clock import fit_clock
from export.labels.stores import SAFE_POSE_DEG
from export.labels.teleop import LIMITS_DEG, guard_settings, open_teleop

ROOT = Path(__file__).resolve().parents[2]
LABELS = ROOT / "export" / "labels"
PARTS = ("clock", "stores", "labelling", "teleop", "preview", "session_writer", "stream",
         "recover", "record")


def _imports(path):
    """The ``export.labels`` modules ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                found.add(node.module)
            elif node.module and node.module.startswith("export.labels."):
                found.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[2] for a in node.names
                      if a.name.startswith("export.labels.")}
    return found


def test_the_parts_import_no_circle_and_only_record_imports_the_session():
    graph = {p.stem: _imports(p) for p in LABELS.glob("*.py") if p.stem != "__init__"}
    assert not [m for m, deps in graph.items() if "record" in deps]

    def visit(m, path):
        assert m not in path, " -> ".join([*path, m])
        for d in graph.get(m, ()):
            visit(d, [*path, m])

    for m in graph:
        visit(m, [])


def test_every_part_imports_without_the_record_extra():
    code = ("import sys\nsys.modules['mediapipe'] = None\nsys.modules['cv2'] = None\n"
            + "".join(f"import export.labels.{p}\n" for p in PARTS)
            + "print([m for m in ('torch', 'mne', 'h5py', 'ray') if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_no_hand_means_no_teleoperation():
    assert open_teleop("none", Config()) == (None, None)
    assert open_teleop("", Config()) == (None, None)


def test_the_guard_settings_a_session_records():
    cfg = Config()
    assert guard_settings(cfg) == {"limits_deg": list(LIMITS_DEG),
                                   "max_speed_dps": cfg.guard.max_speed_dps,
                                   "safe_pose_deg": SAFE_POSE_DEG}


def test_the_clock_fit_recovers_drift_and_a_reconnect():
    b = 1.0 / 500.0 * (1 + 50e-6)  # 50 ppm slow
    n = np.arange(1, 41) * 25.0
    seg = (n > 500).astype(int)
    t = np.where(seg == 0, 3.0, 3.5) + b * n
    fit, a = fit_clock(n, t, seg)
    assert np.isclose(fit.seconds_per_sample, b, rtol=1e-9)
    assert np.allclose([a[0], a[1]], [3.0, 3.5])
    assert fit.outliers == 0 and fit.points == 40
    assert np.isclose(fit.to_dict(500.0)["drift_ppm"], 50.0, atol=1e-3)
