"""The live view as an endpoint kind: the config key ``view`` / ``--view [HOST:]PORT``.

A service beside the loop (role ``"service"``): its grammar is :func:`edge.view.address.parse_view`
(nothing bound by ``check``; the port is bound by ``run``), and the daemon starts it with
:func:`edge.view.start_view` and stops it at shutdown. A reload keeps it (the port is bound
once).
"""

from edge.endpoints.kind import Endpoint, Kind
from edge.view import start_view
from edge.view.address import parse_view


class ViewKind(Kind):
    name, form = "view", "[HOST:]PORT"
    roles = ("service",)
    summary = "a read-only live view of the hand and the device (docs/view.md)"
    key, key_type = "view", int | str | None  # "[HOST:]PORT" or a port; null: off

    def parse_value(self, value, where=""):
        if parse_view(value, where) is None:
            return None
        return Endpoint(self, str(value), value)

    def start(self, endpoint, daemon, where=""):
        return start_view(endpoint.arg, daemon, where)


KINDS = (ViewKind(),)
