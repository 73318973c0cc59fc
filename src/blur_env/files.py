"""Atomic file writes: a reader sees the old file or the complete new one, never a part.

The new content goes to a temporary file in the target's own directory (a rename is only
atomic within one file system), is flushed and fsynced, gets the permissions a plain
``open()`` would give (``0o666 & ~umask``; a temporary file is private, 0600) and is then
renamed over the target with :func:`os.replace`. A symlink is followed: the file it points
to is replaced, the link stays. On any failure the temporary file is removed and the
target is untouched; an ``OSError`` names the target, never the temporary file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from typing import BinaryIO

from .errors import InvalidInputError

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text"]


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux's /proc);
    elsewhere by setting and restoring it (a moment in which another thread's new files
    would get the wrong mode)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _target(path: str | os.PathLike) -> str:
    """The file a write to ``path`` replaces: its absolute path, every symlink resolved."""
    return os.path.realpath(os.path.abspath(os.fspath(path)))


def _fsync_directory(folder: str) -> None:
    """Make the rename itself durable; best effort (not every OS or file system lets a
    directory be opened or synced, and the data is already safe in the file)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> None:
    """Write a file atomically: ``write(f)`` fills a temporary binary file that then replaces ``path``.

    Args:
        path: the file to create or replace. A symlink is followed (its target is replaced,
            as :func:`os.path.realpath` resolves it).
        write: called once with the temporary file opened for binary writing; it writes the
            whole content (it need not flush or close).

    Raises:
        OSError: the file cannot be written (a missing or read-only directory, a full
            disk, ``path`` an existing directory); its ``filename`` is ``path``, never the
            temporary file's. The target is then unchanged.
        Exception: whatever ``write`` raises, unchanged; the target is then unchanged and
            no temporary file is left behind.
    """
    shown = os.fspath(path)
    target = _target(path)
    folder, name = os.path.split(target)
    tmp_name = None
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=f".{name}.", suffix=".tmp", delete=False) as tmp:
            tmp_name = tmp.name
            write(tmp)
            tmp.flush()
            os.fsync(tmp.fileno())  # the data is on disk before the rename makes it visible
        os.chmod(tmp_name, 0o666 & ~_umask())  # the mode open() would give, not the private 0600
        os.replace(tmp_name, target)
        tmp_name = None
    except OSError as exc:
        # name the target, not the temporary file (an error about another file is kept)
        if exc.filename is None or exc.filename in (tmp_name, target, folder) or (
            isinstance(exc.filename, str) and os.path.dirname(exc.filename) == folder
        ):
            raise OSError(exc.errno, exc.strerror or str(exc), shown) from None
        raise
    finally:
        if tmp_name is not None:
            try:
                os.unlink(tmp_name)
            except FileNotFoundError:
                pass
    _fsync_directory(folder)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`).

    Raises:
        InvalidInputError: ``data`` is not bytes-like (a str, say); nothing is written.
        OSError: as :func:`atomic_write`.
    """
    try:
        view = memoryview(data)
    except TypeError:
        raise InvalidInputError(f"atomic_write_bytes: data must be bytes-like, got {type(data).__name__}") from None
    atomic_write(path, lambda f: f.write(view))


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically, encoded (default UTF-8), newlines as given.

    Raises:
        InvalidInputError: ``text`` is not a str.
        UnicodeEncodeError: ``text`` cannot be encoded (nothing is written).
        OSError: as :func:`atomic_write`.
    """
    if not isinstance(text, str):
        raise InvalidInputError(f"atomic_write_text: text must be a str, got {type(text).__name__}")
    atomic_write_bytes(path, text.encode(encoding))
