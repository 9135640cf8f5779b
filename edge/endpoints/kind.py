"""What one kind of endpoint owns: :class:`Kind`; and a parsed spec string: :class:`Endpoint`.

An endpoint is written as a spec string, ``KIND`` or ``KIND:ARGUMENT`` (``synthetic``,
``playback:FILE.csv``, ``serial:/dev/ttyACM0,1000000``); only the first ``:`` separates the
kind, so arguments may hold colons. A kind that is set by a config key of its own instead (the
live view: ``view: 8080``) names that key in :attr:`Kind.key`.

A kind owns, in its one module:

- its **grammar**: :meth:`Kind.parse` checks the argument without opening anything and returns
  what :meth:`Kind.open` needs;
- its **config section** (:attr:`Kind.section`, a dataclass of typed keys with defaults,
  :attr:`Kind.ranges` and :attr:`Kind.choices`): the config file accepts it, ``check`` checks it,
  ``docs/config.md`` documents the built-in ones;
- its **check** with the bundle (:meth:`Kind.check`, still nothing opened) and, for a source,
  the stream :meth:`Kind.shape` it will have when that is fixed;
- its **open**: the source or sink built from the parsed endpoint (a source is started and a
  sink opened by the daemon afterwards).

Roles: ``"source"``, ``"hand"`` (what ``--hand`` may name), ``"observer"`` (what ``--also``
may name) and ``"service"`` (something the daemon starts beside the loop, the view).
"""

from dataclasses import dataclass

from edge.errors import UserError

ROLES = ("source", "hand", "observer", "service")
#: How a message names the role of an endpoint string (an observer is an entry of ``also``).
ROLE_WORDS = {"source": "source", "hand": "hand", "observer": "also", "service": "service"}


@dataclass(frozen=True)
class Endpoint:
    """A spec string parsed by its kind: what validation checked and the daemon opens.

    Attributes
    ----------
    kind : Kind
    text : str
        As written (for messages and logs).
    arg : object
        What :meth:`Kind.parse` returned (a path, a stream name, a port and baud, ...).
    """

    kind: "Kind"
    text: str
    arg: object = None

    @property
    def name(self):
        return self.kind.name


class Kind:
    """One kind of endpoint; subclass it (or instantiate it with the attributes) per kind.

    Attributes
    ----------
    name : str
        What the spec string starts with.
    roles : tuple of str
        Of :data:`ROLES`.
    form : str
        How it is written, for messages and ``--help`` (``"playback:FILE.csv"``).
    summary : str
        One line saying what it is, for ``--help`` and the docs.
    section : str or None
        The name of its config section (``"synthetic"``); several kinds may share one
        (mindrove and playback).
    settings : type or None
        The section's dataclass (keys, types, defaults).
    ranges, choices : dict
        Allowed ranges (:class:`edge.schema.Range`) and choices per key of the section.
    key : str or None
        A top-level config key that selects this kind with its value (the view's ``view``),
        instead of a spec string; :attr:`key_type` is its annotation, None its default (off).

    An endpoint is opened once: a reload keeps the running values of its section and key
    (they need a restart).
    """

    name = ""
    roles = ()
    form = ""
    summary = ""
    section = None
    settings = None
    ranges = {}
    choices = {}
    key = None
    key_type = None

    # ------------------------------------------------------------------ grammar
    def parse(self, text, arg, sep, role):
        """Check the argument of ``text`` (``arg`` after the first ``:``; ``sep`` is ``":"``
        or ``""``) for ``role`` without opening anything; what :meth:`open` needs.

        The default: a kind that takes no argument.

        Raises
        ------
        UserError
            (A ``ValueError`` is turned into one, naming the string.)
        """
        if sep:
            raise UserError(f"{ROLE_WORDS[role]} {text!r}: {self.name} takes no argument; "
                            f"write '{self.name}'")
        return None

    def parse_value(self, value, where=""):
        """For a kind selected by its own config key (:attr:`key`): the key's value checked;
        None when the value means off."""
        raise NotImplementedError

    # ------------------------------------------------------------------ checks
    def check(self, endpoint, config, bundle, role):
        """Everything :meth:`open` would refuse, without opening it; ``bundle`` may be None.

        The default checks nothing more than the grammar did.

        Raises
        ------
        UserError
        """

    def shape(self, endpoint):
        """``(fs, n_channels)`` a source of this kind delivers, or None when only running it
        tells (a file read when opened, a network stream)."""
        return None

    # ------------------------------------------------------------------ open
    def open(self, endpoint, config, bundle, role):
        """The source or sink of ``endpoint``: built, not started or opened."""
        raise NotImplementedError

    def start(self, endpoint, daemon, where=""):
        """A service (role ``"service"``): start it beside ``daemon``'s loop; returns what
        the daemon closes (``.close()``) at shutdown."""
        raise NotImplementedError

    def __repr__(self):
        return f"<endpoint kind {self.name}>"


def section_of(config, kind):
    """The kind's config section of ``config`` (its defaults when ``config`` is None or has
    no such section, e.g. a config of an older schema built in code)."""
    if kind.section is None:
        return None
    got = getattr(config, kind.section, None) if config is not None else None
    return got if got is not None else kind.settings()
