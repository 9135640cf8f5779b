"""Helpers shared by test modules: the check of a command-line user error, and the shared
real-hand images with the marker for the tests that need the hand model.

``tests/conftest.py`` appends this directory to ``sys.path``, so test modules import it as
``from testkit import ...`` (the project runs pytest with ``--import-mode=importlib``).
"""

import importlib.util
from pathlib import Path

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
