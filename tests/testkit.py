"""Helpers shared by test modules: the check of a command-line user error, and the shared
real-hand images with the marker for the tests that need the hand model.

``tests/conftest.py`` appends this directory to ``sys.path``, so test modules import it as
``from testkit import ...`` (the project runs pytest with ``--import-mode=importlib``).
"""

import importlib.util
import json
import time
from pathlib import Path

import numpy as np
import pytest

#: The repository's root; CI lays a read-only copy of shared/ beside the clone.
ROOT = Path(__file__).resolve().parents[1]
MEDIA = ROOT.parent / "shared" / "testdata" / "mediapipe"
GIF = MEDIA / "hand_detection_android_gpu_small.gif"
CROPS = MEDIA / "hand_crops.png"

needs_model = pytest.mark.skipif(
    importlib.util.find_spec("mediapipe") is None,
    reason="mediapipe is not installed (pip install 'trr-edge[record]')")


def user_error(main, capsys, args, *words):
    """Run ``main(args)`` (a console script's body); assert a non-zero exit (argparse's
    ``SystemExit`` included), no traceback, and exactly one ``error:`` line on stderr holding
    every one of ``words``. Returns that line."""
    try:
        code = main(args)
    except SystemExit as exc:  # argparse errors
        code = exc.code
    out = capsys.readouterr()
    assert code != 0, out
    assert "Traceback" not in out.err
    lines = [line for line in out.err.splitlines() if "error:" in line]
    assert len(lines) == 1, out.err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def rehash(bundle_dir, *names):
    """Rewrite the bundle manifest's entries of ``names`` as export/bundle_writer.py does."""
    from edge.bundle import sha256_file

    mpath = bundle_dir / "manifest.json"
    m = json.loads(mpath.read_text())
    for name in names:
        f = bundle_dir / name
        m["files"][name] = {"sha256": sha256_file(f), "bytes": f.stat().st_size}
    mpath.write_text(json.dumps(m, indent=2) + "\n")
    return m


def edit_pipeline(bundle_dir, fn):
    """Apply ``fn`` to the bundle's parsed pipeline.json, write it back and re-hash it."""
    p = json.loads((bundle_dir / "pipeline.json").read_text())
    fn(p)
    (bundle_dir / "pipeline.json").write_text(json.dumps(p, indent=1))
    rehash(bundle_dir, "pipeline.json")
    return bundle_dir


def count_fused(features):
    """Wrap a StreamingFeatures' fused steady-state step; the list returned collects what each
    call of it returned (True: that chunk went through it)."""
    calls, fused = [], features._fast

    def spy(x):
        calls.append(fused(x))
        return calls[-1]

    features._fast = spy
    return calls


class SlowVideo:
    """A video file's capture: ``n`` frames at 10 fps, each frame's time from its position."""

    def __init__(self, n):
        self.n, self.i, self.opened = n, 0, 0

    def __call__(self, source):
        self.i = 0
        self.opened += 1
        return self

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return True

    def read(self):
        if self.i >= self.n:
            return False, None
        self.i += 1
        return True, np.full((8, 8, 3), self.i % 256, np.uint8)

    def get(self, prop):
        return {0: (self.i - 1) * 100.0, 5: 10.0, 7: float(self.n)}[prop]

    def release(self):
        pass


class SlowTracker:
    """A hand in every frame (the same one), found in ``seconds`` per frame: at the default
    0.15 s about 6.7 frames/s, slower than :class:`SlowVideo`'s 10 fps."""

    def __init__(self, seconds=0.15):
        self.seconds = seconds
        self.hand = np.random.default_rng(0).normal(0, 0.05, (21, 3))

    def world_landmarks(self, rgb):
        time.sleep(self.seconds)
        return self.hand

    def close(self):
        pass
