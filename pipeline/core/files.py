"""Atomic file writes: a reader sees the old file or the whole new one, never a partial one."""

from __future__ import annotations

import contextlib
import glob
import os
import secrets
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write; on success it replaces ``path`` durably.

    The temporary file (``.<name>.<random>.tmp`` in the same directory, so the rename stays on
    one file system) is not created: the block creates it with the usual permissions. When the
    block succeeds the file is fsynced, renamed onto ``path`` with ``os.replace`` and the
    directory fsynced, so a crash leaves the old file or the new one. When the block raises,
    ``path`` is untouched and the temporary file is removed, as is anything the writer left
    under the temporary name plus a suffix (SQLite's ``-journal``, ``-wal``, ``-shm``).

    Raises:
        FileExistsError: ``path`` exists and is not a regular file (a device such as
            ``/dev/full``, a directory, a FIFO, a symbolic link): it is never replaced.
    """
    target = Path(path)
    if target.is_symlink() or (target.exists() and not target.is_file()):
        raise FileExistsError(f"{target} exists and is not a regular file: refusing to replace it")
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
    try:
        yield tmp
        _fsync(tmp, os.O_RDONLY)
        os.replace(tmp, target)
        _fsync(target.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    finally:
        for leftover in (tmp, *map(Path, glob.glob(glob.escape(str(tmp)) + "-*"))):
            leftover.unlink(missing_ok=True)


def _fsync(path: Path, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
