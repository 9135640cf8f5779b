"""The one validation of a daemon configuration: what ``check`` accepts, ``run`` can run.

:func:`validate` is called by :func:`edge.config.load_config` (without a bundle), by
``trr-edge check``, ``run`` and ``replay`` once the bundle is loaded, and by
:class:`edge.daemon.Daemon` itself, so a config built in code is held to the same rules.
It raises :class:`edge.errors.UserError` with a message that starts with where the config
came from, names the key or string at fault and says what to write instead; it returns
None when the config can run.

What it checks:

- every key's type, choice and range (:func:`edge.config.check_values`,
  :data:`edge.config.RANGES`), NaN and infinities nowhere;
- the source string, with the parser :func:`edge.sources.open_source` itself uses
  (:func:`edge.sources.parse_source`): a known kind, its argument, the file it names;
- the hand string, by building the sink with :func:`edge.sinks.open_sink` exactly as the
  daemon does, without opening it: the plug-in's own spec parser, options and mapping
  checks run, no port is opened and no thread is started;
- with a bundle: the source's sampling rate and channel count where the source kind fixes
  them (synthetic, the armband, its playback board: 8 channels at 500 Hz; a replayed file
  is checked when run opens it), the rate against the bundle's hop
  (:func:`edge.pipeline.step_for_rate`), ``guard.safe_pose`` against its joint count,
  ``quantized`` against its files, and the hand again with the bundle (its joint order);
- the telemetry file's directory;
- each ``also`` entry (an observer: ``lsl[:NAME]`` or ``stdout``), built with
  :func:`edge.sinks.open_observer` as the daemon builds it, never opened; ``lsl`` sources and
  sinks need the ``lsl`` extra installed (looked up, not imported);
- the live view's address (``view``, :func:`edge.view.address.parse_view`; the port itself
  is bound only by ``run``, so a port in use is found there).

Nothing here connects to the armband, reads a recording or opens a port.
"""

import os

from edge.config import check_values
from edge.errors import UserError


def _where(cfg, where):
    return where or getattr(cfg, "where", None) or "config"


def _again(where, exc):
    """The same error with the config's origin in front (once)."""
    text = str(exc)
    return UserError(text if text.startswith(f"{where}:") else f"{where}: {text}")


def check_guard(guard, n_joints, where="config"):
    """``guard.safe_pose`` against the bundle's joint count (used by ``make_guard`` too)."""
    if guard.safe_pose is not None and len(guard.safe_pose) != n_joints:
        raise UserError(f"{where}: guard.safe_pose has {len(guard.safe_pose)} angles, the "
                        f"bundle has {n_joints} joints; give {n_joints} angles (degrees, in "
                        "the bundle's joint order) or null for the open hand")


def _check_telemetry(path, where):
    if path is None:
        return
    if not path or "\0" in path:
        raise UserError(f"{where}: telemetry {path!r} is not a file name; give a path or null")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise UserError(f"{where}: telemetry {path} is a directory; give a file name in it")
    if not os.path.isdir(parent):
        raise UserError(f"{where}: telemetry directory {parent} does not exist; create it or "
                        "point telemetry elsewhere")


def validate(cfg, bundle=None, where=None, source=True, hand=True):
    """Refuse anything in ``cfg`` the daemon could not run; see the module docstring.

    Parameters
    ----------
    cfg : edge.config.Config
    bundle : edge.bundle.Bundle, optional
        Adds the checks that need the bundle.
    where : str, optional
        Origin for messages; default ``cfg.where`` (set by ``load_config``).
    source, hand : bool
        Check ``cfg.source`` / ``cfg.hand``; False when the caller supplies its own source
        or sink object (``Daemon(..., source=...)``, ``replay``).

    Raises
    ------
    UserError
    """
    from edge.sinks import open_sink
    from edge.sources import parse_source

    where = _where(cfg, where)
    check_values(cfg, where)
    if source:
        try:
            parse_source(cfg.source)
        except UserError as exc:
            raise _again(where, exc) from exc
    _check_telemetry(cfg.telemetry, where)
    # --- live view: the address `run` would bind (the port itself is only bound by run)
    from edge.view.address import parse_view

    parse_view(getattr(cfg, "view", None), where)
    # --- end live view
    if bundle is not None:
        from edge.pipeline import step_for_rate

        try:
            step_for_rate(bundle.spec, cfg.rate_hz)
            if cfg.quantized:
                bundle.model_file(quantized=True)
        except UserError as exc:
            raise _again(where, exc) from exc
        check_guard(cfg.guard, bundle.n_joints, where)
        if source:
            from edge.sources import source_shape

            shape = source_shape(cfg.source)
            try:
                if shape is not None:  # what run's open_source would meet at once
                    bundle.check_source(*shape)
            except UserError as exc:
                raise _again(where, exc) from exc
    if hand:
        try:
            open_sink(cfg.hand, bundle, cfg)  # built, never opened: no port, no thread
        except UserError as exc:
            raise _again(where, exc) from exc
    # --- also: observer outputs, built (never opened) as the daemon builds them
    from edge.sinks import open_observer

    for text in cfg.also or ():
        try:
            open_observer(text, bundle, cfg)
        except UserError as exc:
            raise _again(where, exc) from exc
    # --- end also
