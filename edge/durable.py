"""Files written so that a crash leaves the old version or the new one, never half of one.

:func:`write_durable` writes through a temporary name in the same directory, fsyncs the file,
renames it into place and fsyncs the directory; :func:`fsync_dir` is that last step alone (a
rename made durable). Used by the kept-data ring on the device, the deploy's ``current``
switch, and the workstation's session stream and training runs.
"""

import os
from pathlib import Path


def fsync_dir(path):
    """Make a rename in ``path`` durable (a no-op where directories cannot be opened or
    synced: the rename itself is still atomic)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_durable(path, write):
    """``write(file)`` to ``path`` through a temporary name, fsync'd and renamed into place;
    on any failure the temporary file is removed (a full disk gets its space back)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path
