"""Atomic file writes that cannot hurt, and the manifest that marks a complete run.

Atomic: a reader sees the old file or the complete new one, never a part. The new content
goes to a temporary file in the target's own directory (a rename is only atomic within one
file system), is flushed and fsynced, gets the permissions a plain ``open()`` would give
(``0o666 & ~umask``; a temporary file is private, 0600) and is then renamed over the target
with :func:`os.replace`. A symlink is followed: the file it points to is replaced, the link
stays. On any failure the temporary file is removed and the target is untouched; an
``OSError`` names the target, never the temporary file.

Cannot hurt: a target that exists and is not a regular file -- a directory, a FIFO, a
socket, a device node, also through a symlink (a link to ``/dev/full``) -- is refused with
an ``OSError`` naming it, before anything is written: a rename would replace the node with
a regular file.

Temporaries: ``.<name>.<pid>-<random>.tmp`` beside the target, ``pid`` the writer's process
id. A process killed with ``kill -9`` leaves its temporary behind; the next write of the
same target removes it: a temporary whose process is gone, or whose process id now
belongs to a process started after the temporary was last written (a reused id), or one
of the older naming ``.<name>.<random>.tmp`` (no process id) older than
``TEMPORARY_MAX_AGE``. A live process's temporary is never removed.

Manifest: a command that writes a directory of results writes ``manifest.json`` into it
last (:func:`write_manifest`) and removes an older one first (:func:`start_results`), so
that a directory without a manifest, or whose files differ from it, is a cut run. It holds
``schema`` ("blur-env-manifest"), ``version`` (1), ``blur_env`` (the package version),
``command`` (the command line, a list), ``created`` (UTC, ISO 8601) and ``files``: one
``{"path", "bytes", "sha256"}`` per file written, ``path`` relative to the directory with
``/`` separators. :func:`read_manifest` checks a directory against its manifest.
"""

from __future__ import annotations

import datetime
import errno
import hashlib
import json
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Iterable
from typing import BinaryIO

import numpy as np

from .errors import InvalidInputError, InvalidValueError

__all__ = [
    "MANIFEST",
    "MAX_NPY_BYTES",
    "TEMPORARY_MAX_AGE",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "commit_temporary",
    "NotRegularFileError",
    "existing_kind",
    "file_kind",
    "new_temporary",
    "open_regular",
    "read_manifest",
    "read_npy",
    "remove_stale_temporaries",
    "resolved",
    "start_results",
    "write_manifest",
]

MANIFEST = "manifest.json"
#: The largest ``.npy`` file :func:`read_npy` reads by default, in bytes (32 MiB: a sampled
#: PSF of 2048 x 2048 float64 samples; a measured PSF is far smaller).
MAX_NPY_BYTES = 2**25
_MAX_NPY_HEADER = 10_000  # an npy header's text: numpy's own default limit
TEMPORARY_MAX_AGE = 86400.0  # s: a temporary without a process id is stale after a day
_RANDOM = r"[a-z0-9_]{8}"  # tempfile's random part: 8 of these characters
# a file name may hold any character but "/" and NUL: newlines too (DOTALL, \Z)
_OURS = re.compile(rf"\.(?P<target>.+)\.(?P<pid>[0-9]+)-{_RANDOM}\.tmp\Z", re.DOTALL)
_OLDER = re.compile(rf"\.(?P<target>.+)\.{_RANDOM}\.tmp\Z", re.DOTALL)
_IMPORTED = time.time()  # every temporary this process writes is newer than this
_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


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


def resolved(path: str | os.PathLike) -> str:
    """The file a write to ``path`` replaces: its absolute path, every symlink resolved."""
    return os.path.realpath(os.path.abspath(os.fspath(path)))


def file_kind(mode: int) -> str | None:
    """What a file of ``st_mode`` ``mode`` is, when not a regular file: "a directory",
    "a FIFO", "a socket", "a character device", "a block device" (or "not a regular
    file"); None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    return next((kind for test, kind in _KINDS if test(mode)), "not a regular file")


def existing_kind(path: str | os.PathLike) -> str | None:
    """What ``path`` is when a write must not replace it, symlinks followed (see
    :func:`file_kind`); None when it is a regular file or does not exist (a dangling link
    included).

    Checking never opens the path: opening a FIFO would block.
    """
    try:
        mode = os.stat(resolved(path)).st_mode
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # a write would replace the looping link itself
            return "a symbolic link loop"
        return None  # absent, or a component is not a directory: the write fails on its own
    except ValueError:  # a NUL in the name: the write fails on its own
        return None
    return file_kind(mode)


class NotRegularFileError(OSError):
    """:func:`open_regular`'s refusal of a path that is not a regular file; ``kind`` says
    what it is (:func:`file_kind`), ``replaced`` whether it was swapped in while opened."""

    def __init__(self, path: str, kind: str, replaced: bool = False):
        when = " (it was replaced while being opened)" if replaced else ""
        super().__init__(errno.EINVAL, f"is {kind}, not a regular file{when}", path)
        self.kind, self.replaced = kind, replaced

    def reason(self) -> str:
        """``"KIND, not a regular file (...)"``: what a loader's message says."""
        why = "it was replaced while being opened" if self.replaced else (
            "nothing is read from a FIFO, socket, device or directory")
        return f"{self.kind}, not a regular file ({why})"


def open_regular(path: str | os.PathLike) -> BinaryIO:
    """``path`` opened for binary reading, once it is known to be a regular file (symlinks
    followed). A FIFO would block the open and a device could have effects, so the kind is
    checked on the path first, without opening it, then again on the descriptor, opened
    non-blocking (the path could have been swapped in between).

    Raises:
        NotRegularFileError: ``path`` is a directory, FIFO, socket or device (its ``kind``).
        OSError: ``path`` cannot be opened (missing, unreadable, a NUL in the name).
    """
    shown = os.fspath(path)
    try:
        mode = os.stat(shown).st_mode
    except ValueError as exc:  # a NUL in the name
        raise OSError(errno.EINVAL, str(exc), shown) from None
    if file_kind(mode) is not None:
        raise NotRegularFileError(shown, file_kind(mode))
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_BINARY", 0)
    fd = os.open(shown, flags)
    kind = file_kind(os.fstat(fd).st_mode)
    if kind is not None:
        os.close(fd)
        raise NotRegularFileError(shown, kind, replaced=True)
    return os.fdopen(fd, "rb")


def read_npy(path: str | os.PathLike, *, max_bytes: int = MAX_NPY_BYTES, field: str | None = None) -> np.ndarray:
    """A real numeric array from an ``.npy`` file, read so that a hostile file cannot hurt.

    The path must be a regular file (:func:`open_regular`: a FIFO, socket, device or
    directory is refused unopened) of at most ``max_bytes`` (and its header); the header
    (format 1.0, 2.0 or 3.0, at most 10 000 characters, numpy's own limit) must declare
    integers or floats -- never Python objects, so nothing is unpickled -- whose byte count
    is exactly what the file holds after it. Only then are the data read.

    Args:
        path: the ``.npy`` file.
        max_bytes: the most data bytes the array may hold.
        field: what the errors name as the field (a config's key path); None: the path.

    Returns:
        A new, writable float64 array of the declared shape.

    Raises:
        NotRegularFileError: ``path`` is no regular file (an OSError).
        OSError: ``path`` cannot be opened or read (missing, unreadable).
        InvalidInputError: the file is no ``.npy`` array, or holds another kind of data
            (objects, strings, booleans, complex numbers).
        InvalidValueError: it is larger than ``max_bytes``, or its header and its size
            disagree (a truncated or padded file).
    """
    shown = os.fspath(path)
    name = field or repr(shown)
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size > max_bytes + _MAX_NPY_HEADER + 16:
            raise InvalidValueError(f"{name}: the file is {size} bytes, more than max_bytes = {max_bytes} "
                                    "(and an npy header)", field)
        if f.read(6) != b"\x93NUMPY":
            raise InvalidInputError(f"{name}: not a NumPy .npy array file ({shown!r})", field)
        version = tuple(f.read(2))
        readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
        if version not in readers and version != (3, 0):
            raise InvalidValueError(f"{name}: an .npy array of format version {version}; this reader reads "
                                    "1.0, 2.0 and 3.0", field)
        try:  # 3.0 differs from 2.0 only in the header's encoding (UTF-8), which a numeric dtype never needs
            shape, fortran, dtype = readers.get(version, np.lib.format.read_array_header_2_0)(
                f, max_header_size=_MAX_NPY_HEADER)
        except (ValueError, SyntaxError, TypeError, EOFError, OverflowError, MemoryError) as exc:
            raise InvalidValueError(f"{name}: a broken .npy header: {exc}", field) from None
        if dtype.hasobject or dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None:
            raise InvalidInputError(f"{name}: the array must hold integers or floats, got dtype {dtype}", field)
        count = 1
        for d in shape:
            count *= int(d)
        nbytes = count * dtype.itemsize
        left = size - f.tell()
        if nbytes > max_bytes:
            raise InvalidValueError(f"{name}: the array holds {nbytes} bytes, more than max_bytes = {max_bytes}",
                                    field)
        if nbytes != left:
            raise InvalidValueError(f"{name}: its npy header declares {shape} of {dtype} ({nbytes} bytes) but the "
                                    f"file holds {left} bytes of data (truncated or padded)", field)
        data = f.read(nbytes)
    if len(data) != nbytes:  # the file shrank while being read
        raise InvalidValueError(f"{name}: the file ends after {len(data)} of {nbytes} bytes of data", field)
    flat = np.frombuffer(data, dtype=dtype, count=count)
    arr = flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)
    return np.array(arr, dtype=np.float64)


def _refuse_non_regular(path: str | os.PathLike) -> None:
    """Raise an ``OSError`` naming ``path`` when it exists and is not a regular file."""
    kind = existing_kind(path)
    if kind == "a directory":
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file", os.fspath(path))
    if kind is not None:
        raise FileExistsError(errno.EEXIST, f"exists and is {kind}, not a regular file: it is not replaced",
                              os.fspath(path))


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


def _started(pid: int) -> float | None:
    """When process ``pid`` started (s since the epoch), from Linux's /proc; None where
    that cannot be read. This process: at the latest when this module was imported."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, after the command's name
        with open("/proc/stat", encoding="ascii") as f:
            boot = next(int(line.split()[1]) for line in f if line.startswith("btime "))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return _IMPORTED if pid == os.getpid() else None


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (signal 0 checks without sending anything)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):  # none, or an id no process can have
        return False
    except OSError:  # another user's process (EPERM), or no way to tell: kept as alive
        return True
    return True


def _stale(name: str, target: str, mtime: float, now: float) -> bool:
    """Whether the file ``name`` is a temporary of ``target`` that no live writer owns."""
    ours = _OURS.match(name)  # match: anchored at the start
    if ours is not None and ours["target"] == target:
        pid = int(ours["pid"])
        if not _alive(pid):
            return True
        started = _started(pid)
        # a live process started after the temporary was last written is not its writer (a
        # reused id); 1 s of margin for coarse file-system clocks
        return started is not None and mtime < started - 1.0
    older = _OLDER.match(name)
    return older is not None and older["target"] == target and now - mtime > TEMPORARY_MAX_AGE


def remove_stale_temporaries(path: str | os.PathLike) -> list[str]:
    """Remove the temporaries that writes of ``path`` left behind when killed (see the
    module's docstring for which); called by :func:`atomic_write` before each write.

    Returns:
        The paths removed. Nothing is raised: a temporary that cannot be removed stays.
    """
    folder, name = os.path.split(resolved(path))
    removed, now = [], time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        if not (entry.name.startswith(f".{name}.") and entry.name.endswith(".tmp")):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if stat.S_ISREG(st.st_mode) and _stale(entry.name, name, st.st_mtime, now):
                os.unlink(entry.path)
                removed.append(entry.path)
        except OSError:
            continue
    return removed


def new_temporary(path: str | os.PathLike) -> str:
    """A new, empty temporary file for a write of ``path``, in its target's directory and
    named as this module names its temporaries (``.<name>.<pid>-<random>.tmp``), so that a
    later write of ``path`` removes it once this process is gone. Stale temporaries of
    ``path`` are removed first. For writers that need a path rather than a file object
    (an encoder writing a video); :func:`commit_temporary` then puts it in place.

    Returns:
        The temporary's path (private, mode 0600, until committed).

    Raises:
        OSError: ``path`` (or what a symlink ``path`` points to) exists and is not a
            regular file (``IsADirectoryError``, ``FileExistsError``), or the directory
            cannot hold a new file; its ``filename`` is ``path``.
    """
    _refuse_non_regular(path)
    folder, name = os.path.split(resolved(path))
    remove_stale_temporaries(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}.{os.getpid()}-", suffix=".tmp")
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), os.fspath(path)) from None
    os.close(fd)
    return tmp


def commit_temporary(tmp: str, path: str | os.PathLike) -> None:
    """Put the complete temporary ``tmp`` (from :func:`new_temporary`) in place of ``path``:
    the mode a plain ``open()`` would give, the node checked once more (one may have
    appeared while the content was written), an atomic rename, the directory synced.

    Raises:
        OSError: ``path`` is now not a regular file, or the rename fails; ``tmp`` is then
            left for the caller to remove.
    """
    os.chmod(tmp, 0o666 & ~_umask())  # the mode open() would give, not the private 0600
    _refuse_non_regular(path)
    os.replace(tmp, resolved(path))
    _fsync_directory(os.path.dirname(resolved(path)))


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> None:
    """Write a file atomically: ``write(f)`` fills a temporary binary file that then replaces ``path``.

    Args:
        path: the file to create or replace. A symlink is followed (its target is replaced,
            as :func:`os.path.realpath` resolves it).
        write: called once with the temporary file opened for binary writing; it writes the
            whole content (it need not flush or close).

    Raises:
        OSError: the file cannot be written (a missing or read-only directory, a full
            disk); ``path`` (or the file a symlink ``path`` points to) exists and is not a
            regular file: ``IsADirectoryError`` for a directory, ``FileExistsError`` for a
            FIFO, socket or device, raised before ``write`` is called. Its ``filename`` is
            ``path``, never the temporary file's. The target is then unchanged.
        Exception: whatever ``write`` raises, unchanged; the target is then unchanged and
            no temporary file is left behind.
    """
    shown = os.fspath(path)
    folder = os.path.dirname(resolved(path))
    tmp_name = new_temporary(path)
    try:
        with open(tmp_name, "wb") as tmp:
            write(tmp)
            tmp.flush()
            os.fsync(tmp.fileno())  # the data is on disk before the rename makes it visible
        commit_temporary(tmp_name, path)
        tmp_name = None
    except OSError as exc:
        # name the target, not the temporary file (an error about another file is kept)
        if exc.filename is None or exc.filename in (tmp_name, resolved(path), folder, shown) or (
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


# the manifest of a results directory -----------------------------------------------------------
def _version() -> str:
    """The installed package's version (its metadata), else the source's ``__version__``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("blur-env")
    except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
        from .version import __version__

        return __version__


def start_results(folder: str | os.PathLike) -> None:
    """Make ``folder`` (with its parents) for a run's results and remove its manifest, so
    that the directory reads as incomplete until :func:`write_manifest` ends the run.

    Raises:
        OSError: ``folder`` cannot be made, or its manifest cannot be removed or is not a
            regular file (named in the error).
    """
    os.makedirs(folder, exist_ok=True)
    manifest = os.path.join(os.fspath(folder), MANIFEST)
    _refuse_non_regular(manifest)
    try:
        os.unlink(manifest)  # a link is removed, never what it points to
    except FileNotFoundError:
        pass


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _entry(folder: str, full: str) -> dict:
    """The manifest entry of the file ``full`` (a path as given, not joined again), named
    relative to ``folder``."""
    name = os.path.relpath(os.path.abspath(full), os.path.abspath(folder)).replace(os.sep, "/")
    return {"path": name, "bytes": os.path.getsize(full), "sha256": _sha256(full)}


def _regular_files_under(top: str) -> list[str]:
    """The regular files under the directory ``top``, sorted; links, FIFOs, sockets and
    devices are left out (hashing a FIFO would block, a link to /dev/zero never end)."""
    found = []
    for root, _, names in os.walk(top):  # os.walk does not descend into linked directories
        for f in names:
            full = os.path.join(root, f)
            if stat.S_ISREG(os.lstat(full).st_mode):
                found.append(full)
    return sorted(found)


def _expand(folder: str, paths: Iterable[str | os.PathLike]) -> list[str]:
    """``paths`` joined onto ``folder`` (unless absolute), each directory among them replaced
    by the regular files under it."""
    files: list[str] = []
    for p in map(os.fspath, paths):
        full = p if os.path.isabs(p) else os.path.join(folder, p)
        files += _regular_files_under(full) if os.path.isdir(full) else [full]
    return files


def write_manifest(folder: str | os.PathLike, paths: Iterable[str | os.PathLike], command: Iterable[str]) -> str:
    """Write ``folder``'s ``manifest.json`` (atomically), the last file of a run.

    Args:
        folder: the results directory.
        paths: the files the run wrote, relative to ``folder`` or absolute; a directory
            stands for every file under it.
        command: the command line that made them (``["blur-env", "compare", ...]``).

    Returns:
        The manifest's path.

    Raises:
        OSError: a listed file cannot be read, or the manifest cannot be written.
    """
    folder = os.fspath(folder)
    manifest = {
        "schema": "blur-env-manifest",
        "version": 1,
        "blur_env": _version(),
        "command": [str(c) for c in command],
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "files": [_entry(folder, p) for p in _expand(folder, paths)],
    }
    path = os.path.join(folder, MANIFEST)
    atomic_write_text(path, json.dumps(manifest, indent=2) + "\n")
    return path


def read_manifest(folder: str | os.PathLike) -> dict:
    """``folder``'s manifest, checked against the files: a complete run's.

    Raises:
        ValueError: no manifest (a run cut before its end, or not a blur-env run), or a
            listed file that is missing or whose size or sha256 differs (named).
    """
    folder = os.fspath(folder)
    path = os.path.join(folder, MANIFEST)
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{folder!r} has no {MANIFEST}: an incomplete run, or none of blur-env's") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path!r} cannot be read as a manifest: {exc}") from None
    for entry in manifest.get("files", []):
        full = os.path.join(folder, *entry["path"].split("/"))
        try:
            same = _entry(folder, full) == entry
        except OSError:
            raise ValueError(f"{folder!r}: {entry['path']!r}, listed in {MANIFEST}, is missing") from None
        if not same:
            raise ValueError(f"{folder!r}: {entry['path']!r} differs from {MANIFEST} (size or sha256)")
    return manifest
