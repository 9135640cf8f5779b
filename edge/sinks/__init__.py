"""Where guarded angles go: nothing, JSON lines on stdout, a hand (plug-in), an LSL outlet,
telemetry.

Each sink kind lives in its own module with its grammar, config section, check and open
(:class:`edge.endpoints.kind.Kind`): :mod:`.basic` (``none``, ``stdout``), :mod:`.lsl`
(``lsl[:NAME]``); the hands (``serial:PORT[,BAUD]``, ``leap:PORT[,BAUD]``) are the hand
bridge's, registered under the entry-point group ``trr_edge.endpoints``, so this package does
not import the hand bridge. The contract (``open()``, ``write(t, angles)`` that never blocks
the loop, ``safe_pose()``, ``close()`` that sends the safe pose first) and the one
:class:`NullSink` are :mod:`edge.endpoints.contract`'s.

- :mod:`.resilient` — :class:`ResilientSink` (a failing sink retried in the background) and
  :class:`Observers` (the ``also`` outputs beside the hand, ``docs/lsl.md``, each isolated);
- :mod:`.clock` — :class:`SampleClock`, the time of a sample index on LSL's clock;
- :mod:`.telemetry` — :class:`TelemetryWriter`.

:func:`open_sink` and :func:`open_observer` are the sink side of the registry
(:mod:`edge.endpoints.registry`) by their older names.
"""

from edge.endpoints import registry
from edge.endpoints.contract import NullSink
from edge.sinks.basic import StdoutSink
from edge.sinks.clock import SampleClock
from edge.sinks.resilient import Observers, ResilientSink
from edge.sinks.telemetry import TelemetryWriter

__all__ = ["NullSink", "Observers", "ResilientSink", "SampleClock", "StdoutSink",
           "TelemetryWriter", "open_observer", "open_sink", "plugin_sinks"]


def plugin_sinks():
    """The hand kinds installed packages register: ``{name: kind}``."""
    builtin = {k.name for k in registry.BUILTIN}
    return {n: k for n, k in registry.kinds("hand").items() if n not in builtin}


def open_sink(text, bundle=None, config=None):
    """Build (not open) the hand sink a string names (``none``, ``stdout``, ``lsl[:NAME]``,
    ``serial:PORT[,BAUD]``, ``leap:PORT[,BAUD]``, a plug-in's)."""
    endpoint = registry.parse(text, "hand")
    endpoint.kind.check(endpoint, config, bundle, "hand")
    return endpoint.kind.open(endpoint, config, bundle, "hand")


def open_observer(text, bundle=None, config=None):
    """Build (not open) one observer output of ``also``: ``lsl[:NAME]`` or ``stdout``."""
    endpoint = registry.parse(text, "observer")
    endpoint.kind.check(endpoint, config, bundle, "observer")
    return endpoint.kind.open(endpoint, config, bundle, "observer")
