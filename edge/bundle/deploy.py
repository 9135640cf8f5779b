"""Put a bundle in place on the device, next to the running one, and switch to it atomically.

Layout of the device's bundle directory ``DIR`` (``/var/lib/trr-edge`` on a Pi)::

    DIR/bundles/NAME/     one directory per deployed bundle, never replaced
    DIR/current           relative symlink -> bundles/NAME, the one the config names

:func:`deploy_bundle` is the contract (``trr-edge deploy`` and the workstation's session
command call it):

1. the source bundle is verified with :func:`edge.bundle.load_bundle` (bytes and meaning);
2. it is copied (regular files and directories; symbolic links are skipped) to a temporary
   directory ``DIR/bundles/.NAME.tmp-*``, on the same file system, and the copy is verified
   again: what is switched to is what was checked, not what was meant to be copied;
3. the temporary directory is renamed to ``DIR/bundles/NAME``; an existing ``NAME`` is an
   error (a deployed bundle is never overwritten);
4. a link ``DIR/current.tmp`` -> ``bundles/NAME`` is made and renamed onto ``DIR/current``
   (``os.replace``): a reader of ``current`` sees the old bundle or the new one, never a
   missing or half-written one.

On any failure nothing is switched and no temporary file or directory is left behind; a
failure after step 3 leaves the new, complete bundle directory (harmless, unused). The
running daemon is not told: ``systemctl reload trr-edge`` (``trr-edge deploy --reload``) makes
it load ``current`` again. Old bundles are kept for a roll-back; prune them by hand
(``docs/deploy-pi.md``, "Deploying a new bundle").
"""

import logging
import os
import shutil
import stat
import time
from dataclasses import dataclass
from pathlib import Path

from edge.bundle.load import load_bundle
from edge.durable import fsync_dir
from edge.errors import UserError

log = logging.getLogger(__name__)

BUNDLES = "bundles"
CURRENT = "current"
_NAME_MAX = 200  # leaves room for the temporary prefix and suffix within 255 bytes


@dataclass(frozen=True)
class Deployed:
    """What :func:`deploy_bundle` did.

    Attributes
    ----------
    bundle_dir : Path
        The new bundle, ``DIR/bundles/NAME``.
    current : Path
        ``DIR/current``, now pointing at it.
    target : str
        The link's text, ``bundles/NAME``.
    previous : str or None
        What ``current`` pointed at before (None on the first deploy).
    """

    bundle_dir: Path
    current: Path
    target: str
    previous: str | None


def default_name(src, now=None):
    """``<bundle directory name>-<UTC time>``, e.g. ``trr-s01-20250101T120000Z``."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
    return f"{Path(os.path.realpath(src)).name}-{stamp}"


def _check_name(name):
    if (not isinstance(name, str) or not name or name in (".", "..") or "/" in name
            or "\0" in name or name.startswith(".") or len(name.encode()) > _NAME_MAX):
        raise UserError(f"bundle name {name!r} cannot be a directory name under {BUNDLES}/; "
                        f"use letters, digits, '-', '_' and '.', not starting with '.', at "
                        f"most {_NAME_MAX} bytes")


def _copy(src, dst):
    """Copy the bundle's regular files and directories into ``dst``, skipping symbolic links
    (a bundle never uses one: :func:`edge.bundle.load_bundle` refuses them)."""
    def links(directory, names):
        return [n for n in names if os.path.islink(os.path.join(directory, n))]

    shutil.copytree(os.path.realpath(src), dst, ignore=links)
    # bundles belong to their deployer and are only read by the service
    for root, dirs, files in os.walk(dst):
        for d in dirs:
            os.chmod(os.path.join(root, d), 0o755)
        for f in files:
            os.chmod(os.path.join(root, f), 0o644)
    os.chmod(dst, 0o755)


def _remove(path):
    try:
        if os.path.islink(path) or not os.path.isdir(path):
            os.unlink(path)
        else:
            shutil.rmtree(path)
    except FileNotFoundError:
        pass


def check_device_dir(device_dir):
    """The device's bundle directory as a Path, if a deploy can switch its ``current`` there;
    else :class:`UserError` naming the fix: ``device_dir`` is a file, its ``current`` is not a
    symbolic link, or neither it nor its nearest existing parent may be written by this user.
    What :func:`deploy_bundle` checks first, for a caller to check before long work."""
    device = Path(device_dir)
    if device.exists() and not device.is_dir():
        raise UserError(f"{device} is not a directory; give the device's bundle directory, "
                        "e.g. /var/lib/trr-edge")
    current = device / CURRENT
    if os.path.lexists(current) and not stat.S_ISLNK(os.lstat(current).st_mode):
        raise UserError(f"{current} is not a symbolic link; deploy only switches a "
                        f"'{CURRENT}' link: move it away (e.g. into {device / BUNDLES}/) and "
                        "deploy again")
    where = device
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir() or not os.access(where, os.W_OK | os.X_OK):
        raise UserError(f"cannot write {where} (for {device}): run as a user who may write "
                        "there (sudo), or give another directory")
    return device


def deploy_bundle(src_bundle_dir, device_dir, name=None, now=None):
    """Copy a verified bundle into ``device_dir/bundles/NAME`` and point ``current`` at it.

    Parameters
    ----------
    src_bundle_dir : str or Path
        A bundle directory (as written by ``trr-export bundle``); may itself be a symlink.
    device_dir : str or Path
        The device's bundle directory; created with ``bundles/`` if missing.
    name : str, optional
        Directory name under ``bundles/``; default :func:`default_name`.
    now : float, optional
        Time for the default name (seconds since the epoch); default now.

    Returns
    -------
    Deployed

    Raises
    ------
    edge.bundle.BundleError
        The source bundle (or its copy) fails :func:`edge.bundle.load_bundle`.
    edge.errors.UserError
        ``bundles/NAME`` exists already, ``current`` is not a symlink, or the directory
        cannot be written (the message names it and the fix).
    """
    src = Path(src_bundle_dir)
    load_bundle(src)  # refuse a bad bundle before anything is written
    name = default_name(src, now) if name is None else name
    _check_name(name)
    device = check_device_dir(device_dir)
    bundles = device / BUNDLES
    final = bundles / name
    current = device / CURRENT
    target = f"{BUNDLES}/{name}"
    if os.path.lexists(final):
        raise UserError(f"{final} already exists; a deployed bundle is never replaced: "
                        "choose another --name (or wait a second for a new time stamp)")
    try:
        bundles.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {bundles}: {exc.strerror or exc}; check --to and run "
                        "as a user who may write there (sudo)") from exc
    tmp = bundles / f".{name}.tmp-{os.getpid()}-{time.monotonic_ns()}"
    try:
        try:
            _copy(src, tmp)
        except OSError as exc:
            raise UserError(f"cannot copy {src} to {bundles}: "
                            f"{getattr(exc, 'strerror', None) or exc}; check the free space "
                            "and the permissions") from exc
        load_bundle(tmp)  # the copy is what will run
        if os.path.lexists(final):
            raise UserError(f"{final} appeared during the copy; a deployed bundle is never "
                            "replaced: choose another --name")
        # a directory rename onto an existing non-empty directory fails; checked just above
        os.rename(tmp, final)
    except BaseException:
        _remove(tmp)
        raise
    previous = switch_current(device, target)
    log.info("deployed %s as %s; %s -> %s (was %s)", src, final, current, target, previous)
    return Deployed(bundle_dir=final, current=current, target=target, previous=previous)


def switch_current(device_dir, target):
    """Point ``device_dir/current`` at ``target`` (``bundles/NAME``, relative to
    ``device_dir``) atomically: a link ``current.tmp`` renamed onto ``current``, then the
    directory synced. What :func:`deploy_bundle` ends with, and what the daemon's rollback
    uses to point ``current`` back at the bundle it ran before. Returns what ``current``
    pointed at before (None if it was no link).

    Raises
    ------
    edge.errors.UserError
        ``target`` is not a directory under ``bundles/``, or the link could not be switched
        (the message gives the commands to do it by hand).
    """
    device = Path(device_dir)
    current = device / CURRENT
    target = str(target)
    parts = Path(target).parts
    if len(parts) != 2 or parts[0] != BUNDLES or not (device / target).is_dir():
        raise UserError(f"{target!r} is not a deployed bundle under {device / BUNDLES}/; "
                        f"'{CURRENT}' only points at one of those")
    link_tmp = device / f"{CURRENT}.tmp"
    previous = os.readlink(current) if current.is_symlink() else None
    try:
        _remove(link_tmp)  # left over by an interrupted switch: ours to replace
        os.symlink(target, link_tmp)
        os.replace(link_tmp, current)
    except OSError as exc:
        _remove(link_tmp)
        raise UserError(f"{device / target} is in place but {current} could not be switched "
                        f"({exc.strerror or exc}); switch it by hand: ln -sfn {target} "
                        f"{link_tmp} && mv -T {link_tmp} {current}") from exc
    except BaseException:
        _remove(link_tmp)
        raise
    fsync_dir(device)
    return previous


def deployed_target(bundle_path):
    """``(device_dir, target)`` when ``bundle_path`` is a device's ``current`` link into its
    ``bundles/`` (what the config names on a deployed device), else None: then there is no
    link to re-point."""
    path = Path(bundle_path)
    if path.name != CURRENT or not path.is_symlink():
        return None
    target = os.readlink(path)
    parts = Path(target).parts
    if len(parts) != 2 or parts[0] != BUNDLES:
        return None
    return path.parent, target
