"""Fixtures of the edge tests."""

import pytest
from viewkit import Snap


@pytest.fixture
def server():
    """``server(**kw)``: a started :class:`edge.view.server.ViewServer` on a free loopback
    port (``snapshot=`` a source, default :class:`viewkit.Snap`); all closed after the test."""
    from edge.view.server import ViewServer

    started = []

    def make(**kw):
        snap = kw.pop("snapshot", None) or Snap()
        v = ViewServer(("127.0.0.1", 0), snap, **kw).start()
        started.append(v)
        return v

    yield make
    for v in started:
        v.close()
