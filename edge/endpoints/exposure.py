"""What the daemon can be reached on from the network, named at start-up.

The view warns for its own host when it is not loopback (:mod:`edge.view.server`). Two other
endpoints open sockets through libraries that bind every address whatever they are given:
liblsl (the LSL outlet's data and time ports, :mod:`edge.sinks.lsl`; the inlet's discovery,
:mod:`edge.sources.lsl`) and the MindRove SDK (UDP 4210 while the armband streams,
:mod:`edge.sources.mindrove`). Each of them logs one warning when it opens, naming the
sockets it opened and how to restrict them (``docs/deploy-pi.md``, "Network ports").

:class:`Opened` finds those sockets: this process's listening TCP and unconnected UDP sockets
(psutil, read from ``/proc``) before and after the call that opens them; only the ones not on
a loopback address are named. Nothing here changes a socket, and a failure to list them
(another platform, no permission) gives None, so the caller names the library's documented
defaults instead. :func:`lsl_config` reads the liblsl configuration file liblsl itself would
load, so the warnings can say which of its settings are in force.
"""

import configparser
import ipaddress
import logging
import os
import socket

log = logging.getLogger(__name__)

#: Where the deployment guide says how to restrict each port.
DOC = "docs/deploy-pi.md, 'Network ports'"


def bound_sockets():
    """This process's listening TCP and unconnected UDP sockets, ``{(proto, ip, port)}``.

    Returns None when they cannot be listed.
    """
    try:
        import psutil

        conns = psutil.Process().net_connections(kind="inet")
    except Exception as exc:  # noqa: BLE001 - psutil's AccessDenied, no /proc, ...
        log.debug("cannot list this process's sockets: %s", exc)
        return None
    out = set()
    for c in conns:
        if not c.laddr:
            continue
        if c.type == socket.SOCK_STREAM:
            if c.status != psutil.CONN_LISTEN:
                continue
            proto = "TCP"
        elif c.type == socket.SOCK_DGRAM:
            if c.raddr:  # a connected UDP socket takes datagrams from its peer only
                continue
            proto = "UDP"
        else:
            continue
        out.add((proto, c.laddr.ip, c.laddr.port))
    return out


def _beyond_loopback(ip):
    try:
        return not ipaddress.ip_address(ip.split("%", 1)[0]).is_loopback
    except ValueError:
        return True


def describe(proto, ip, port):
    """``"UDP 0.0.0.0:4210"``, ``"TCP [::]:16573"``."""
    host = f"[{ip}]" if ":" in ip else ip
    return f"{proto} {host}:{port}"


class Opened:
    """The sockets opened between construction and :meth:`exposed` (see the module docstring).

    Examples
    --------
    >>> watch = Opened()
    >>> # ... open the outlet ...
    >>> watch.exposed()  # doctest: +SKIP
    ['TCP 0.0.0.0:16572', 'UDP 0.0.0.0:16571', 'UDP 0.0.0.0:16572']
    """

    def __init__(self):
        self.before = bound_sockets()

    def exposed(self):
        """The new sockets not on a loopback address, described; None when unknown."""
        after = bound_sockets()
        if self.before is None or after is None:
            return None
        new = sorted(after - self.before, key=lambda s: (s[0], s[2], s[1]))
        return [describe(*s) for s in new if _beyond_loopback(s[1])]


def lsl_config_path(environ=None):
    """The liblsl configuration file liblsl loads, or None (its defaults).

    liblsl takes the first readable of: ``$LSLAPICFG``, ``lsl_api.cfg`` in the working
    directory, ``~/lsl_api/lsl_api.cfg``, ``/etc/lsl_api/lsl_api.cfg``.
    """
    environ = os.environ if environ is None else environ
    candidates = [environ.get("LSLAPICFG"), "lsl_api.cfg",
                  os.path.expanduser("~/lsl_api/lsl_api.cfg"), "/etc/lsl_api/lsl_api.cfg"]
    for path in candidates:
        if path and os.path.isfile(path) and os.access(path, os.R_OK):
            return path
    return None


def lsl_config(environ=None):
    """``(path or None, {"section.Key": value})`` of the liblsl configuration in force.

    Only what the file sets is returned (liblsl's defaults apply to the rest); an unreadable
    or malformed file gives an empty dict (liblsl falls back to its defaults as well).
    """
    path = lsl_config_path(environ)
    if path is None:
        return None, {}
    parser = configparser.ConfigParser(interpolation=None, strict=False,
                                       comment_prefixes=(";", "#"))
    parser.optionxform = str  # liblsl's keys are case-sensitive: keep them as written
    try:
        parser.read(path)
    except (configparser.Error, OSError, UnicodeDecodeError) as exc:
        log.debug("reading %s: %s", path, exc)
        return path, {}
    return path, {f"{section}.{key}": value.strip().strip('"')
                  for section in parser.sections() for key, value in parser[section].items()}
