"""Safe reading of a bundle's files: inside the directory, regular, bounded, hashed.

:func:`_open_inside` opens ``root/name`` only if it is a regular file inside the bundle
directory (no symbolic link at any component, no name leaving the directory, no FIFO), and
the open does not follow a link, so the file read is the file checked.  :func:`_read_inside`
bounds the bytes read, :func:`_hash_inside` and :func:`sha256_file` hash a file, and
:func:`parse_json` decodes a bundle's JSON document; every refusal is a
:class:`~edge.bundle.schema.BundleError` naming the file and the fix.
"""

import hashlib
import json
import os
import stat
from pathlib import PurePosixPath

from edge.bundle.schema import _REBUILD, BundleError


def sha256_file(path, chunk=1 << 20):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()



def _open_inside(root, name, where):
    """Open ``root/name`` for reading, refusing anything but a regular file inside ``root``.

    ``root`` is already resolved; a symbolic link at any component of ``name`` is refused
    (it could point anywhere), and the open itself does not follow one, so the file read is
    the file checked.
    """
    if not isinstance(name, str) or not name or "\x00" in name:
        raise BundleError(f"{where} lists a file with the invalid name {name!r}; {_REBUILD}")
    pure = PurePosixPath(name)
    if pure.is_absolute() or ".." in pure.parts or "\\" in name:
        raise BundleError(
            f"{where} names a file outside the bundle: {name!r}; a bundle lists only plain "
            f"relative names of files inside its directory, {_REBUILD}"
        )
    cur = root
    try:
        for part in pure.parts:
            cur = cur / part
            if cur.is_symlink():
                raise BundleError(
                    f"{cur} in bundle {root} is a symbolic link; a bundle holds only regular "
                    "files inside its directory: copy the bundle with 'cp -rL' or re-export it"
                )
    except OSError as exc:  # e.g. a name too long for the file system
        raise BundleError(f"cannot read {name!r} (listed in {where}): {exc.strerror}; "
                          f"{_REBUILD}") from exc
    # O_NONBLOCK: a FIFO planted in the bundle must not hang the loader before fstat refuses it
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | \
        getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(cur, flags)
    except FileNotFoundError as exc:
        raise BundleError(f"bundle {root} is missing {name} (listed in {where}); copy the "
                          "bundle again from the workstation") from exc
    except OSError as exc:
        raise BundleError(f"cannot read {name} in bundle {root}: {exc.strerror}; check the "
                          "file and its permissions, or copy the bundle again") from exc
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise BundleError(f"{name} in bundle {root} is not a regular file; a bundle holds only "
                          "regular files: copy it again from the workstation")
    return os.fdopen(fd, "rb"), st.st_size


def _read_inside(root, name, where, limit=None):
    """The bytes of a regular file inside ``root``, refusing more than ``limit`` bytes."""
    f, size = _open_inside(root, name, where)
    with f:
        if limit is not None and size > limit:
            raise BundleError(
                f"{name} in bundle {root} has {size} bytes, more than the {limit} a bundle may "
                f"hold there: it is not a file written by the bundle writer; {_REBUILD}"
            )
        data = f.read() if limit is None else f.read(limit + 1)
    if limit is not None and len(data) > limit:
        raise BundleError(f"{name} in bundle {root} grew beyond {limit} bytes while being read; "
                          "copy the bundle again")
    return data


def _hash_inside(root, name, where):
    f, _ = _open_inside(root, name, where)
    h, n = hashlib.sha256(), 0
    with f:
        while block := f.read(1 << 20):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def parse_json(data, what, where):
    """Decode ``data`` (bytes) as a UTF-8 JSON document, or raise :class:`BundleError`."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BundleError(
            f"the {what} {where} is not UTF-8 text (bad byte at offset {exc.start}): the "
            "bundle is corrupt; copy it again from the workstation"
        ) from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BundleError(
            f"the {what} {where} is not valid JSON ({exc.msg} at line {exc.lineno}): the "
            "bundle is truncated or corrupt; copy it again from the workstation"
        ) from exc
    except RecursionError as exc:
        raise BundleError(
            f"the {what} {where} nests too deeply to be a bundle file: it is corrupt or not "
            f"written by the bundle writer; {_REBUILD}"
        ) from exc
    except ValueError as exc:  # e.g. an integer literal with thousands of digits
        raise BundleError(f"the {what} {where} holds a value that cannot be read ({exc}); "
                          f"{_REBUILD}") from exc

