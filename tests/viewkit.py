"""The live view's test parts shared by its test modules: a snapshot source that counts its
calls, and (in ``tests/edge/conftest.py``) the ``server`` fixture that starts view servers on
a free loopback port and closes them after the test."""


class Snap:
    """A snapshot source counting its calls; ``pad`` characters make it that much larger, and
    a NaN checks that the server sends JSON (null) for it."""

    def __init__(self, pad=0):
        self.calls = 0
        self.pad = "x" * pad

    def __call__(self):
        self.calls += 1
        return {"n": self.calls, "pad": self.pad, "nan": float("nan")}
