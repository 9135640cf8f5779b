"""The live view: a read-only web page served by the daemon itself (``--view [HOST:]PORT``).

- :mod:`edge.view.address` — the one check of ``--view`` / ``view:`` (light: no server).
- :mod:`edge.view.server` — :class:`~edge.view.server.ViewServer`, the bounded, read-only HTTP
  server (``/``, ``/static/...``, ``/state.json``, ``/events``, ``/history.json``, and
  ``/frame.jpg`` for a view with camera images) in threads of its own.
- :mod:`edge.view.state` — :class:`~edge.view.state.DaemonState`, the snapshot of a running
  daemon, built in the server's threads from fields the loop sets anyway.
- :mod:`edge.endpoints.exposure` — what the daemon can be reached on: the sockets an endpoint
  opened beyond loopback (named in a warning by the LSL outlet and inlet and the MindRove
  source when they open) and the liblsl configuration in force.
- ``static/`` — the page (index.html, app.js, style.css): plain JS and SVG, nothing fetched
  from elsewhere.

The processing loop never waits for a viewer; see ``docs/view.md``.
"""


def start_view(address, daemon, where=""):
    """Serve the view of ``daemon`` on ``address`` (``"[HOST:]PORT"`` or a port); the server.

    Raises
    ------
    edge.errors.UserError
        A bad address, or one that cannot be bound (the port in use, ...).
    """
    # the server's modules (http.server, threads) load only when a view is asked for
    from edge.view.server import ViewServer
    from edge.view.state import DaemonState

    state = DaemonState(daemon)
    return ViewServer(address, state, where=where, trace=state.trace).start()
