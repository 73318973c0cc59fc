"""Crafted files for the tests of what a hostile recording or config cannot do.

Zip archives are written byte by byte (:func:`zip_bytes`), so that a test can make one that
no honest writer would: a member whose declared size lies, a duplicate member, an unusual
compression method, a bomb that inflates to a GiB from a few hundred kB. Nothing here
touches a real device: special files are made in the test's own temporary directory.
"""

from __future__ import annotations

import functools
import io
import json
import os
import socket
import stat
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np

#: The hand-written model of docs/recording.md: the paper's setup, explicit.
MODEL = {
    "plant": {"preset": "fsm"},
    "timing": {"tf": 1e-3, "frame_steps": 400, "exposure_steps": 100},
    "camera": {"shape": [1, 1600], "kernel": {"sigma": 15.0, "peak": 30000.0, "center": [800.0, 0.0]}},
    "env": {"axes": 1},
}

STORED, DEFLATED, BZIP2, LZMA = 0, 8, 12, 14


def npy_bytes(arr: np.ndarray) -> bytes:
    """``arr`` as the bytes of an .npy file (``np.save``)."""
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def npy_header(shape: tuple, descr: str = "<f8") -> bytes:
    """An .npy header (format 1.0) declaring ``shape`` of ``descr``, without data."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue()


def member(name: str, data: bytes, method: int = STORED, **lies) -> dict:
    """A zip member of ``data``: stored, or deflated (raw deflate); ``lies`` override what the
    directory declares (``file_size``, ``compress_size``, ``crc``, ``flags``, ``method``)."""
    payload = data
    if method == DEFLATED:
        c = zlib.compressobj(6, zlib.DEFLATED, -15)
        payload = c.compress(data) + c.flush()
    m = {"name": name, "method": method, "payload": payload, "crc": zlib.crc32(data), "file_size": len(data),
         "compress_size": len(payload), "flags": 0}
    m.update(lies)
    return m


def zeros_member(name: str, shape: tuple, descr: str = "<f8", nbytes: int | None = None, **lies) -> dict:
    """A deflated member of ``shape`` zeros (or, if given, ``nbytes`` of zeros after the header
    of ``shape``), made without ever holding the zeros: the deflate stream of one 16 MiB
    block of zeros after a full flush repeats exactly, so a GiB costs a fraction of a second
    and about a MB."""
    head = npy_header(shape, descr)
    nbytes = int(np.prod(shape)) * np.dtype(descr).itemsize if nbytes is None else nbytes
    block = 1 << 24
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    parts = [c.compress(head) + c.flush(zlib.Z_FULL_FLUSH)]
    full, rest = divmod(nbytes, block)
    crc = zlib.crc32(head)
    if full:
        segment, zero_crc = _zero_segment()
        parts.append(segment * full)
        crc = _crc32_combine(crc, _blocks_crc(zero_crc, block, full), full * block)
    if rest:
        parts.append(c.compress(bytes(rest)))
        crc = zlib.crc32(bytes(rest), crc)
    parts.append(c.flush())
    payload = b"".join(parts)
    m = {"name": name, "method": DEFLATED, "payload": payload, "crc": crc, "file_size": len(head) + nbytes,
         "compress_size": len(payload), "flags": 0}
    m.update(lies)
    return m


@functools.lru_cache(maxsize=1)
def _zero_segment() -> tuple[bytes, int]:
    """The raw deflate stream of 16 MiB of zeros between two full flushes, and their CRC."""
    zero = bytes(1 << 24)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    c.compress(b"x")
    c.flush(zlib.Z_FULL_FLUSH)  # a fresh state, as after any full flush
    return c.compress(zero) + c.flush(zlib.Z_FULL_FLUSH), zlib.crc32(zero)


def _blocks_crc(crc: int, size: int, count: int) -> int:
    """CRC-32 of ``count`` copies of a block of ``size`` bytes whose CRC is ``crc``, by doubling."""
    out, power, power_size = None, crc, size
    while count:
        if count & 1:
            out = power if out is None else _crc32_combine(out, power, power_size)
        count >>= 1
        if count:
            power, power_size = _crc32_combine(power, power, power_size), 2 * power_size
    return out


def _crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """CRC-32 of A + B from those of A and B (zlib's crc32_combine, GF(2) matrix squaring)."""

    def times(mat, vec):
        out, i = 0, 0
        while vec:
            if vec & 1:
                out ^= mat[i]
            vec >>= 1
            i += 1
        return out

    def square(mat):
        return [times(mat, mat[n]) for n in range(32)]

    odd = [0xEDB88320] + [1 << n for n in range(31)]  # the operator for one zero bit
    even = square(odd)  # two zero bits
    odd = square(even)  # four
    while True:
        even = square(odd)
        if len2 & 1:
            crc1 = times(even, crc1)
        len2 >>= 1
        if not len2:
            break
        odd = square(even)
        if len2 & 1:
            crc1 = times(odd, crc1)
        len2 >>= 1
        if not len2:
            break
    return crc1 ^ crc2


def zip_bytes(members: list[dict], comment: bytes = b"") -> bytes:
    """A zip archive of ``members`` (:func:`member`), exactly as declared, lies included."""
    body, central = io.BytesIO(), io.BytesIO()
    for m in members:
        offset = body.tell()
        name = m["name"].encode("utf-8")
        fixed = (m["method"], 0, 0, m["crc"], m["compress_size"], m["file_size"], len(name))
        body.write(struct.pack("<4s2H", b"PK\x03\x04", 20, m["flags"]) + struct.pack("<3H3L2H", *fixed, 0) + name)
        body.write(m["payload"])
        central.write(struct.pack("<4s4H", b"PK\x01\x02", 20, 20, m["flags"], m["method"])
                      + struct.pack("<2H3L5H2L", 0, 0, m["crc"], m["compress_size"], m["file_size"], len(name),
                                    0, 0, 0, 0, 0, offset) + name)
    directory = central.getvalue()
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(members), len(members), len(directory), body.tell(),
                      len(comment))
    return body.getvalue() + directory + end + comment


def fields(frames=None, inputs=None, model=None, metadata: str = "{}", **extra) -> dict[str, bytes]:
    """The .npy bytes of a recording's fields: the paper's model, J = 2 frames of background."""
    frames = np.full((2, 1, 1600), 100.0) if frames is None else frames
    out = {
        "schema": npy_bytes(np.array("blur-env-recording")),
        "version": npy_bytes(np.array(1)),
        "frames": npy_bytes(frames),
        "inputs": npy_bytes(np.zeros((len(frames), 400, 1)) if inputs is None else inputs),
        "model": npy_bytes(np.array(json.dumps(MODEL) if model is None else model)),
        "metadata": npy_bytes(np.array(metadata)),
    }
    out.update({k: npy_bytes(v) for k, v in extra.items()})
    return out


def recording_bytes(members: list[dict] | None = None, **kw) -> bytes:
    """A recording archive: :func:`fields` as stored members, ``members`` added (or replacing
    those of the same name)."""
    members = members or []
    names = {m["name"] for m in members}
    base = [member(f"{k}.npy", v) for k, v in fields(**kw).items() if f"{k}.npy" not in names]
    return zip_bytes(base + members)


def special_file(kind: str, path: Path) -> Path:
    """A non-regular file at ``path`` (in a temporary directory): ``fifo``, ``socket``,
    ``device`` (a character node with /dev/null's numbers, made here, never opened),
    ``directory``, or ``fifo-link`` (a symlink to a FIFO beside it)."""
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "fifo-link":
        os.mkfifo(str(path) + ".fifo")
        os.symlink(str(path) + ".fifo", path)
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(path))
        s.close()
    elif kind == "device":
        os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 3))
    elif kind == "directory":
        os.mkdir(path)
    else:
        raise ValueError(kind)
    return path


#: Loads a file in a fresh interpreter and prints its peak memory (resident, MiB).
_LOADER = textwrap.dedent("""
    import resource, sys, warnings
    warnings.simplefilter("ignore")
    kind, path = sys.argv[1], sys.argv[2]
    if kind == "recording":
        from estimators.recording.archive import Recording as R, RecordingError as E
        load = R.load
    else:
        from blur_env.config import ConfigError as E, load_config as load
    try:
        load(path)
        outcome = "loaded"
    except E as exc:
        outcome = "refused: " + str(exc)[:300]
    print(outcome)
    try:  # the peak of this process's own memory map, which execve made new
        with open("/proc/self/status") as f:
            print(next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024)
    except (OSError, StopIteration):  # not Linux: ru_maxrss (which may count the forked parent's)
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
""")


def load_in_child(kind: str, path, timeout: float = 60.0) -> tuple[str, float]:
    """``(outcome, peak MiB)`` of loading ``path`` (``kind`` "recording" or "config") in a
    child interpreter, killed after ``timeout`` s (subprocess.TimeoutExpired): anything but
    a RecordingError or ConfigError is a traceback on stderr and a non-zero exit, which fail.

    The peak is the child's own high-water mark (``VmHWM``), the interpreter's imports
    included: not ``ru_maxrss``, which Linux carries over ``fork`` and ``execve`` from a
    large parent (an 800 MB pytest session read as an 800 MB child), nor
    ``RUSAGE_CHILDREN`` (the largest child the test process ever had).
    """
    proc = subprocess.run([sys.executable, "-c", _LOADER, kind, str(path)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    outcome, peak = proc.stdout.strip().splitlines()
    return outcome, float(peak)
