"""Sources and sinks from their spec strings: the registry's kinds, parsed, checked, built.

The functions by which the rest of the project (``trr-export record``, the tests) names an
endpoint by its string; the daemon itself opens what :func:`edge.validate.validate` parsed.
Each builds, never starts or opens: a source is started and a sink opened by its user.
"""

from edge.endpoints.kind import Endpoint
from edge.endpoints.registry import check, kinds, open_endpoint, parse


def parse_source(text):
    """Split and check a source string without opening anything; ``(kind, argument)``.

    Raises
    ------
    UserError
    """
    endpoint = parse(text, "source")
    return endpoint.name, endpoint.arg if endpoint.arg is not None else ""


def source_shape(text):
    """``(fs, n_channels)`` the source ``text`` will give, or None when only opening it tells
    (a ``replay:`` file, an LSL stream); checks the string like :func:`parse_source`."""
    endpoint = parse(text, "source")
    return endpoint.kind.shape(endpoint)


def open_source(text, config=None):
    """Build (not start) the source a string names, with the options of ``config``."""
    endpoint = parse(text, "source")
    check(endpoint, config, None, "source")
    return open_endpoint(endpoint, config, None, "source")


def open_sink(text, bundle=None, config=None):
    """Build (not open) the hand sink a string names (``none``, ``stdout``, ``lsl[:NAME]``,
    ``serial:PORT[,BAUD]``, ``leap:PORT[,BAUD]``, a plug-in's)."""
    endpoint = parse(text, "hand")
    check(endpoint, config, bundle, "hand")
    return open_endpoint(endpoint, config, bundle, "hand")


def open_observer(text, bundle=None, config=None):
    """Build (not open) one observer output of ``also``: ``lsl[:NAME]`` or ``stdout``."""
    endpoint = parse(text, "observer")
    check(endpoint, config, bundle, "observer")
    return open_endpoint(endpoint, config, bundle, "observer")


def fixed_shapes():
    """``{kind: (fs, n_channels)}`` of the source kinds whose stream shape is fixed."""
    out = {}
    for name, kind in kinds("source").items():
        shape = kind.shape(Endpoint(kind, name))
        if shape is not None:
            out[name] = shape
    return out
