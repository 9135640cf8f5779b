"""Where guarded angles go: nothing, JSON lines on stdout, a hand (plug-in), an LSL outlet,
telemetry.

Each sink kind lives in its own module with its grammar, config section, check and open
(:class:`edge.endpoints.kind.Kind`): :mod:`.basic` (``none``, ``stdout``), :mod:`.lsl`
(``lsl[:NAME]``); the hands (``serial:PORT[,BAUD]``, ``leap:PORT[,BAUD]``) are the hand
bridge's, registered under the entry-point group ``trr_edge.endpoints`` (the registry loads
them; nothing in ``edge`` imports the hand bridge). The contract (``open()``,
``write(t, angles)`` that never blocks the loop, ``safe_pose()``, ``close()`` that sends the
safe pose first) and the one :class:`NullSink` are :mod:`edge.endpoints.contract`'s.

- :mod:`.resilient` — :class:`ResilientSink` (a failing sink retried in the background) and
  :class:`Observers` (the ``also`` outputs beside the hand, ``docs/lsl.md``, each isolated);
- :mod:`.clock` — :class:`SampleClock`, the time of a sample index on LSL's clock;
- :mod:`.telemetry` — :class:`TelemetryWriter`.

A sink is built from its string by :mod:`edge.endpoints.build` (``open_sink``,
``open_observer``). This ``__init__`` imports no registry: the registry imports the modules of
this package.
"""

from edge.endpoints.contract import NullSink
from edge.sinks.basic import StdoutSink
from edge.sinks.clock import SampleClock
from edge.sinks.resilient import Observers, ResilientSink
from edge.sinks.telemetry import TelemetryWriter

__all__ = ["NullSink", "Observers", "ResilientSink", "SampleClock", "StdoutSink",
           "TelemetryWriter"]
