"""The one validation of a daemon configuration: what ``check`` accepts, ``run`` can run.

:func:`validate` is called by ``trr-edge check``, ``run`` and ``replay`` once the bundle is
loaded, and by :class:`edge.daemon.Daemon` itself, so a config built in code is held to the same
rules; :func:`edge.config.load_config` runs its bundle-independent part
(:func:`edge.config.check_config`). It raises :class:`edge.errors.UserError` with a message
that starts with where the config came from, names the key or string at fault and says what
to write instead; it returns the :class:`edge.config.Endpoints` the config names, parsed by
their kinds, which the daemon then opens (nothing is parsed twice).

What it checks:

- every key's type, choice and range (:func:`edge.config.check_values`,
  :data:`edge.config.RANGES`), NaN and infinities nowhere; the telemetry file's directory;
- every endpoint string by its kind's grammar (:func:`edge.endpoints.registry.parse`): the
  source, the hand, each ``also`` entry (an observer), and the kinds selected by a key of
  their own (the live view's address; its port is bound only by ``run``);
- with a bundle: the rate against the bundle's hop (:func:`edge.pipeline.step_for_rate`),
  ``int8`` against its files, ``guard.safe_pose`` against its joint count, the source's
  sampling rate and channel count where the source kind fixes them (synthetic, the armband,
  its playback board: 8 channels at 500 Hz; a replayed file is checked when run opens it);
- each kind's own check (:meth:`edge.endpoints.kind.Kind.check`), with the bundle when
  there is one: a hand plug-in's options and mapping, its joint order; no port is opened and
  no thread is started.

Nothing here connects to the armband, reads a recording or opens a port.
"""

from edge.config import again, check_config
from edge.errors import UserError
from edge.pipeline import step_for_rate


def check_guard(guard, n_joints, where="config"):
    """``guard.safe_pose`` against the bundle's joint count (used by ``make_guard`` too)."""
    if guard.safe_pose is not None and len(guard.safe_pose) != n_joints:
        raise UserError(f"{where}: guard.safe_pose has {len(guard.safe_pose)} angles, the "
                        f"bundle has {n_joints} joints; give {n_joints} angles (degrees, in "
                        "the bundle's joint order) or null for the open hand")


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

    Returns
    -------
    edge.config.Endpoints

    Raises
    ------
    UserError
    """
    where = where or getattr(cfg, "where", None) or "config"
    found = check_config(cfg, where, source=source, hand=hand, bundle=bundle)
    if bundle is None:
        return found
    try:
        step_for_rate(bundle.spec, cfg.rate_hz)
        if cfg.int8:
            bundle.model_file(quantized=True)
        check_guard(cfg.guard, bundle.n_joints, where)
        if found.source is not None:
            shape = found.source.kind.shape(found.source)
            if shape is not None:  # what run's open would meet at once
                bundle.check_source(*shape)
    except UserError as exc:
        raise again(where, exc) from exc
    return found
