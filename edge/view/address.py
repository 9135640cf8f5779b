"""The view's address: ``--view [HOST:]PORT`` and the config key ``view:``.

:func:`parse_view` is the one check, used by :func:`edge.validate.validate` (so ``check``
refuses exactly what ``run`` refuses) and by the server itself. Accepted: a port number
(1-65535), ``"PORT"``, ``"HOST:PORT"`` with HOST a literal IPv4 address or ``localhost``, or
``"[IPv6]:PORT"``. No name lookups: a host name other than ``localhost`` is refused, so what
is bound is exactly what was written. Without a host the view binds to 127.0.0.1.
"""

import ipaddress

from edge.errors import UserError

DEFAULT_HOST = "127.0.0.1"

_FORMS = ("write a port (8080), 127.0.0.1:8080, 0.0.0.0:8080 to serve every network "
          "interface, or [::1]:8080")


def _port(text, where, original):
    try:
        port = int(text, 10)
    except (TypeError, ValueError):
        raise UserError(f"{where}view {original!r}: the port {text!r} is not a number; "
                        f"{_FORMS}") from None
    if not 1 <= port <= 65535:
        raise UserError(f"{where}view {original!r}: port {port} is outside 1-65535; {_FORMS}")
    return port


def parse_view(value, where=""):
    """``(host, port, explicit)`` of a view address, or None when the view is off.

    Parameters
    ----------
    value : str, int or None
    where : str
        Origin for messages (``"config x.yaml"``).

    Returns
    -------
    tuple or None
        ``explicit`` is True when the host was written (not the default).

    Raises
    ------
    UserError
        Naming the value and the forms accepted.
    """
    prefix = f"{where}: " if where else ""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise UserError(f"{prefix}view must be a port number or a \"[HOST:]PORT\" string, got "
                        f"{type(value).__name__}; {_FORMS}")
    if isinstance(value, int):
        return DEFAULT_HOST, _port(str(value), prefix, value), False
    text = value.strip()
    if not text:
        raise UserError(f"{prefix}view is empty; {_FORMS}, or null for no view")
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise UserError(f"{prefix}view {value!r}: an IPv6 address needs the form "
                            "[ADDRESS]:PORT, e.g. [::1]:8080")
        port_text = rest[1:]
    elif ":" in text:
        host, _, port_text = text.rpartition(":")
        if ":" in host:
            raise UserError(f"{prefix}view {value!r}: write an IPv6 address in brackets, "
                            "e.g. [::1]:8080")
    else:
        return DEFAULT_HOST, _port(text, prefix, value), False
    port = _port(port_text, prefix, value)
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise UserError(f"{prefix}view {value!r}: host {host!r} is not a literal IP "
                            f"address or localhost (no name lookups); {_FORMS}") from None
    return host, port, True


def is_loopback(host):
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    return ipaddress.ip_address(host).is_loopback
