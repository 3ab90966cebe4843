"""Writes that a power cut cannot leave half done: a temporary file, fsync, rename, fsync the folder.

After a cut the file holds either its old content or its new content, never a mix or nothing:
the rename is atomic on one file system, and the two fsyncs order the data before the name
(ext4 with ``data=ordered`` would mostly do this by itself; FAT on ``/boot/firmware`` and
overlays do not).
"""

from __future__ import annotations

import os
import tempfile


def write_atomic(path: str | os.PathLike, data: bytes | str, *, mode: int = 0o644) -> None:
    """Replace `path` with `data` atomically and durably.

    Raises
    ------
    OSError
        The folder is not writable or the disk is full; `path` is then unchanged.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_folder(folder)


def fsync_folder(folder: str) -> None:
    """Make a rename in `folder` durable (a no-op where folders cannot be opened, e.g. some FUSE)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
