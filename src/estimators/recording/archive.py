"""Recordings: camera frames, the inputs applied and the model to assume, in one ``.npz`` file.

Bring your own camera logs: put the frames, the per-step inputs and the model into a
:class:`Recording`, save it, and run any estimator on it later::

    rec = Recording(frames=frames, inputs=inputs, timing=Timing(), camera=Camera(), plants=(Plant.fsm(),))
    rec.save("run1.npz")
    rec = Recording.load("run1.npz")
    result = IBE(**rec.model_kwargs()).run(rec.frames, rec.inputs)

The file is a NumPy ``.npz`` archive with a versioned schema (docs/recording.md): readable
with ``np.load(path, allow_pickle=False)`` alone, its model in the TOML config's schema
(:mod:`blur_env.config`) as JSON. Every problem with a recording -- in memory or on disk --
raises :class:`RecordingError` naming the file (on load) and the field; a value of the wrong
kind raises one that is also an :class:`~blur_env.errors.InvalidInputError`. A hostile file
cannot hang the reader, exhaust its memory or run code (docs/recording.md, "Files that
cannot hurt": regular files only, sizes checked before and while inflating, no duplicate
members or JSON keys, bounded JSON).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from blur_env.camera import Camera
from blur_env.config import ConfigError, ConfigKindError, config_from_dict, config_to_dict
from blur_env.errors import InvalidInputError
from blur_env.files import NotRegularFileError, atomic_write, open_regular
from blur_env.kernel import MAX_PSF_SAMPLES, SampledKernel
from blur_env.model import resolve_model
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import integer, is_real, model_context

from ..core.base import MAX_INPUT, check_estimable

__all__ = [
    "MAX_JSON_CHARS", "MAX_JSON_DEPTH", "MAX_RECORDING_BYTES", "MAX_STATE", "SCHEMA", "VERSION", "Recording",
    "RecordingError", "RecordingKindError",
]

#: The ``schema`` entry of every recording file.
SCHEMA = "blur-env-recording"
#: The format version this module writes and reads.
VERSION = 1
#: The most data :meth:`Recording.load` reads by default: the arrays' bytes as float64 (and
#: any other member's as stored), 128 MiB, checked on the zip directory's declared sizes
#: and the npy headers before anything is inflated, and enforced while inflating. The
#: Recording keeps the arrays the loader read (no second copy), so a hostile file at the
#: limit peaks near it plus the interpreter (224 MB measured), well under 500 MB; an honest
#: recording is far smaller (the paper's 30 frames of 1600 pixels: 0.4 MB; 1000 frames of
#: 128 x 128: 131 MB, to split, or to load with a larger ``max_bytes``).
MAX_RECORDING_BYTES = 2**27
#: The longest JSON text of the ``model`` and ``metadata`` fields, in characters (1 Mi).
MAX_JSON_CHARS = 2**20
#: The deepest nesting of JSON arrays and objects in ``model`` and ``metadata`` (a config
#: nests 5 levels; json itself would raise RecursionError near 1000).
MAX_JSON_DEPTH = 64
#: The largest magnitude of a true state: the env's own bound (|x_i(0)| <= 1e100); the
#: error metrics square differences of states, which must stay finite.
MAX_STATE = 1e100

_REQUIRED = ("schema", "version", "frames", "inputs", "model", "metadata")
_OPTIONAL = ("states", "stray_light_image", "kernel_psf")
# the parts of a config that make up a recording's model: the rest (disturbance, reward,
# episode length) describes a simulation, which belongs in the metadata
_MODEL_KEYS = ("schema", "version", "plant", "timing", "camera", "env")
# what reading a damaged archive raises: zip directory and CRC checks, decompression, the
# npy header's parser (it tokenizes and literal-evaluates the header text)
_DECODE_ERRORS = (
    OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, zlib.error, struct.error,
    tokenize.TokenError, SyntaxError, NotImplementedError, MemoryError, OverflowError, RecursionError,
)
_MAX_MEMBERS = 16  # a recording has 9 fields at most
_MAX_DIRECTORY_BYTES = 2**16  # its zip directory: 16 entries of short names take ~1 kB
_MAX_JSON_BYTES = 4 * MAX_JSON_CHARS  # a 0-d unicode array stores 4 bytes a character
_DEFLATE_RATIO = 1032  # deflate's largest expansion (258-byte matches of 2 bits each)
_CHUNK = 2**20  # bytes read from a member at a time
_MAX_HEADER_TEXT = 10_000  # an npy header's text (numpy's own default limit)
_MAX_HEADER = _MAX_HEADER_TEXT + 12  # ... with the magic, version and length before it


class RecordingError(ValueError):
    """A recording that is inconsistent, or a file that is no readable recording; the
    message names the file (on load) and the field."""


class RecordingKindError(RecordingError, InvalidInputError):
    """A recording field of the wrong kind (complex frames, a plant that is no Plant): a
    :class:`RecordingError`, and an InvalidInputError (so a TypeError) by the project's rule."""


def _real(name: str, value, adopt: bool = False) -> np.ndarray:
    """``value`` as a new float64 array (``adopt``: a float64 array that is the loader's own
    is kept, not copied); complex, bool, string or ragged values are refused."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise RecordingKindError(f"{name} must hold real numbers, got dtype {value.dtype} of shape {value.shape}")
        return value.astype(np.float64, copy=False) if adopt else np.array(value, dtype=np.float64)
    if not is_real(value):
        raise RecordingKindError(f"{name} must be an array of real numbers, got {type(value).__name__}")
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise RecordingKindError(f"{name} must be a regular array of real numbers: {exc}") from None


def _json_metadata(value) -> dict:
    """``value`` as its JSON round trip (tuples become lists, numpy scalars numbers)."""
    if not isinstance(value, Mapping):
        raise RecordingKindError(f"metadata must be a dict (JSON object), got {type(value).__name__}")

    def plain(v):
        if isinstance(v, (np.ndarray, np.generic)):
            return v.tolist()
        raise TypeError(f"{type(v).__name__} is not JSON-able")

    try:
        text = json.dumps(dict(value), default=plain, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"metadata must be JSON-able (strict JSON: no NaN or inf): {exc}") from None
    if len(text) > MAX_JSON_CHARS:  # what load reads: a recording that saves must load
        raise RecordingError(f"metadata is {len(text)} characters as JSON, more than MAX_JSON_CHARS = "
                             f"{MAX_JSON_CHARS}, which Recording.load reads (keep large data out of metadata)")
    return json.loads(text)


def _axes(n: int) -> str:
    return f"{n} axis" if n == 1 else f"{n} axes"


def _first_bad(bad: np.ndarray, values: np.ndarray) -> str:
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return f"{int(bad.sum())} value(s), the first {values[idx].item()!r} at index {idx}"


@dataclass(frozen=True, eq=False)
class Recording:
    """J camera frames, the physical inputs of their frame periods and the model to assume.

    Args:
        frames: (J, H, W) counts, one frame per period j (frame j exposes the fast steps
            ``s0 + jN + i``, ``i < Ne``). NaN pixels are left out by the estimators; an
            all-NaN frame is a missed one. With an ADC (``camera.bits``) within
            ``0 .. 2^bits - 1``: nothing else can come from the camera. Stored as a
            read-only float64 copy.
        inputs: (J, N, axes) the physical inputs u(k) of each frame period, fast steps
            ``s0 + jN + i``, ``i < N`` (the env's ``info["input"]``), finite and at most
            ``MAX_INPUT`` = 1e100 in magnitude (the estimators' limit).
        timing: the :class:`~blur_env.timing.Timing` (N, Ne, tf, s0, read-out delay).
        camera: the camera model the estimators should assume (its ``shape`` is the frames').
        plants: one :class:`~blur_env.plant.Plant` per axis, all of the same order n.
        states: optional truth, (J N + 1, axes n): the true states x(j, k) at fast steps
            ``s0 + jN + k``, axis-major, the last row x(J, 0); finite, at most
            :data:`MAX_STATE` = 1e100 in magnitude.
        metadata: a JSON object (source, seed, the config a simulation ran with, ...),
            kept as its JSON round trip (tuples become lists).

    Raises:
        RecordingKindError: a field of the wrong kind (also an InvalidInputError).
        RecordingError: the fields do not fit together (shapes, counts, the model), a
            value is out of range (infinite frames or frames outside the ADC's range,
            non-finite inputs or states or beyond their limits), or no estimator can use
            the model (an output gain ``|C A^i|`` outside the estimators'
            ``OUTPUT_GAIN_RANGE``, e.g. ``C = 0``).
    """

    frames: np.ndarray
    inputs: np.ndarray
    timing: Timing
    camera: Camera
    plants: tuple[Plant, ...]
    states: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._validate(adopt=False)

    @classmethod
    def _adopt(cls, **fields) -> Recording:
        """A Recording of arrays that :meth:`load` made, validated as the constructor does
        but not copied (a hostile file at the size limit would otherwise need twice the
        memory)."""
        rec = object.__new__(cls)
        for name, value in fields.items():
            object.__setattr__(rec, name, value)
        rec._validate(adopt=True)
        return rec

    def _validate(self, adopt: bool) -> None:
        """Check and normalize the fields (see the class); ``adopt``: keep the loader's arrays."""
        if not isinstance(self.timing, Timing):
            raise RecordingKindError(f"timing must be a Timing, got {self.timing!r}")
        if not isinstance(self.camera, Camera):
            raise RecordingKindError(f"camera must be a Camera, got {self.camera!r}")
        plants = self.plants
        if isinstance(plants, Plant) or not (
            isinstance(plants, Sequence) and all(isinstance(p, Plant) for p in plants)
        ):
            raise RecordingKindError(
                f"plants must be a sequence of Plant, one per axis (e.g. (plant,) * axes), got {plants!r}"
            )
        frames = self._frames(self.frames, adopt)
        inputs = self._inputs(self.inputs, len(frames), adopt)
        axes = inputs.shape[2]
        plants = tuple(plants)
        if len(plants) != axes:
            raise RecordingError(f"plants has {len(plants)} plant(s) but inputs has {_axes(axes)}")
        try:
            resolve_model(list(plants), self.timing, self.camera, axes)
        except ValueError as exc:  # a row sensor for two axes, mixed orders, too bright a frame
            raise (RecordingKindError if isinstance(exc, TypeError) else RecordingError)(f"model: {exc}") from None
        try:
            check_estimable(plants, self.timing)
        except ValueError as exc:
            raise RecordingError(f"model: {exc}") from None
        states = None if self.states is None else self._states(self.states, len(frames), axes * plants[0].n, adopt)
        for arr in (frames, inputs, states):
            if arr is not None:
                arr.setflags(write=False)
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "inputs", inputs)
        object.__setattr__(self, "plants", plants)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "metadata", _json_metadata(self.metadata))

    def _frames(self, value, adopt: bool) -> np.ndarray:
        frames = _real("frames", value, adopt)
        if frames.ndim != 3:
            raise RecordingError(f"frames must be (J, H, W), got shape {frames.shape}")
        if len(frames) < 1:
            raise RecordingError("frames must hold at least one frame, got J = 0")
        if frames.shape[1:] != self.camera.shape:
            H, W = frames.shape[1:]
            raise RecordingError(f"frames are {H} x {W} pixels but camera.shape = {self.camera.shape}")
        if np.isinf(frames).any():  # NaN marks a missing pixel or frame; inf is no count
            bad = _first_bad(np.isinf(frames), frames)
            raise RecordingError(f"frames must be finite or NaN (missing): infinite are {bad}")
        if self.camera.bits is not None:  # an ADC delivers 0 .. 2^bits - 1 and nothing else
            full = self.camera.saturation
            with np.errstate(invalid="ignore"):
                out = (frames < 0) | (frames > full)
            if out.any():
                raise RecordingError(
                    f"frames must lie within the camera's ADC range 0 .. 2^bits - 1 = {full:g} (camera.bits = "
                    f"{self.camera.bits}), or be NaN: outside are {_first_bad(out, frames)}; frames that exceed "
                    "full scale cannot come from this camera (a wrong camera.bits, or scaled frames: with no ADC "
                    "say bits = None)"
                )
        return frames

    def _inputs(self, inputs, n_frames: int, adopt: bool) -> np.ndarray:
        U = _real("inputs", inputs, adopt)
        N = self.timing.frame_steps
        if U.ndim != 3:
            raise RecordingError(f"inputs must be (J, N, axes) = ({n_frames}, {N}, axes), got shape {U.shape}")
        if len(U) != n_frames:
            raise RecordingError(f"inputs has {len(U)} frame period(s) but frames has {n_frames} frame(s)")
        if U.shape[1] != N:
            raise RecordingError(f"inputs has {U.shape[1]} steps per frame but timing.frame_steps = {N}")
        if U.shape[2] not in (1, 2):
            raise RecordingError(f"inputs must have 1 or 2 axes (its last dimension), got shape {U.shape}")
        if not np.isfinite(U).all():
            raise RecordingError(f"inputs must be finite: not finite are {_first_bad(~np.isfinite(U), U)}")
        if np.abs(U).max(initial=0.0) > MAX_INPUT:  # the estimators' limit (estimators.core.base.MAX_INPUT)
            bad = _first_bad(np.abs(U) > MAX_INPUT, U)
            raise RecordingError(f"inputs must be at most {MAX_INPUT:g} in magnitude (the estimators' limit, "
                                 f"beyond which the lifted states overflow): beyond are {bad}")
        return U

    def _states(self, value, n_frames: int, nx: int, adopt: bool) -> np.ndarray:
        X = _real("states", value, adopt)
        N = self.timing.frame_steps
        want = (n_frames * N + 1, nx)
        if X.shape != want:
            raise RecordingError(
                f"states must be (J N + 1, axes n) = {want} (x(j, k) for every fast step of the J = {n_frames} "
                f"periods, and x(J, 0)), got shape {X.shape}"
            )
        if not np.isfinite(X).all():
            raise RecordingError(f"states must be finite: not finite are {_first_bad(~np.isfinite(X), X)}")
        if np.abs(X).max(initial=0.0) > MAX_STATE:  # the errors against them are squared
            bad = _first_bad(np.abs(X) > MAX_STATE, X)
            raise RecordingError(f"states must be at most {MAX_STATE:g} in magnitude (the env's bound on a state; "
                                 f"an estimate's squared error must stay finite): beyond are {bad}")
        return X

    # properties ---------------------------------------------------------------------------
    @property
    def axes(self) -> int:
        """Mirror axes (1: eta_x; 2: eta_x and eta_y)."""
        return int(self.inputs.shape[2])

    @property
    def n_frames(self) -> int:
        """J, the frames recorded."""
        return int(len(self.frames))

    @property
    def has_truth(self) -> bool:
        """Whether the true states are recorded."""
        return self.states is not None

    def model_kwargs(self) -> dict:
        """The estimators' model keywords: ``IBE(**rec.model_kwargs())``.

        Returns:
            ``{"plant": list(plants), "timing": timing, "camera": camera, "axes": axes}``.
        """
        return {"plant": list(self.plants), "timing": self.timing, "camera": self.camera, "axes": self.axes}

    def __eq__(self, other) -> bool:
        if not isinstance(other, Recording):
            return NotImplemented
        same_states = (self.states is None and other.states is None) or (
            self.states is not None and other.states is not None and np.array_equal(self.states, other.states)
        )
        return (
            np.array_equal(self.frames, other.frames, equal_nan=True)
            and np.array_equal(self.inputs, other.inputs)
            and same_states
            and self.timing == other.timing
            and self.camera == other.camera
            and self.plants == other.plants
            and self.metadata == other.metadata
        )

    __hash__ = None  # it holds arrays

    def __repr__(self) -> str:
        J, H, W = self.frames.shape
        truth = "with" if self.has_truth else "without"
        return (
            f"Recording({J} frames of {H} x {W}, N = {self.timing.frame_steps}, axes = {self.axes}, "
            f"{truth} truth, metadata keys {sorted(self.metadata)})"
        )

    # files --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the recording to ``path`` (docs/recording.md), atomically: a reader sees the
        old file or the complete new one (:func:`blur_env.files.atomic_write`).

        The name is used as given (no ``.npz`` is appended). An array stray light of the
        camera is stored as ``stray_light_image`` (TOML has no form for it), a sampled
        kernel's table as ``kernel_psf`` (its other fields in the model).

        Raises:
            RecordingError: the camera cannot be written in the config schema.
            OSError: the file cannot be written (its filename is ``path``); an existing file
                is then left as it was.
        """
        camera, stray_image = self.camera, None
        if isinstance(camera.stray_light, np.ndarray):
            stray_image = np.array(camera.stray_light)
            camera = dataclasses.replace(camera, stray_light=None)
        try:
            model = config_to_dict(plant=list(self.plants), timing=self.timing, camera=camera, axes=self.axes)
        except ValueError as exc:
            raise RecordingError(f"{os.fspath(path)}: model: {exc}") from None
        psf = None
        if isinstance(camera.kernel, SampledKernel):  # the table as an array, not as JSON text
            psf = np.array(camera.kernel.psf, dtype=np.float64)
            model["camera"]["kernel"].pop("psf")
        arrays = {
            "schema": np.array(SCHEMA),
            "version": np.array(VERSION, dtype=np.int64),
            "frames": self.frames,
            "inputs": self.inputs,
            "model": np.array(json.dumps(model)),
            "metadata": np.array(json.dumps(self.metadata)),
        }
        if self.states is not None:
            arrays["states"] = self.states
        if stray_image is not None:
            arrays["stray_light_image"] = stray_image
        if psf is not None:
            arrays["kernel_psf"] = psf
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike, *, max_bytes: int = MAX_RECORDING_BYTES) -> Recording:
        """Read a recording written by :meth:`save` (or by any tool following docs/recording.md).

        Integer and float arrays of any width are read as float64; ``allow_pickle`` is never
        on, so a file cannot run code. A hostile file cannot hang or exhaust the reader
        (docs/recording.md, "Files that cannot hurt"): anything but a regular file (a FIFO,
        a socket, a device, a directory, also behind a symlink) is refused before it is
        opened for reading; the zip directory's declared sizes are checked against
        ``max_bytes`` before anything is inflated, and enforced while inflating; duplicate
        members, duplicate JSON keys and deep JSON nesting are refused.

        Args:
            path: the ``.npz`` file.
            max_bytes: the most data the recording may hold, in bytes of its arrays as
                float64 (and of its other members as stored): :data:`MAX_RECORDING_BYTES`
                (128 MiB) by default; raise it for a longer log you trust.

        Returns:
            The validated Recording.

        Raises:
            RecordingError: the file is missing or unreadable, not a regular file, no zip
                archive, truncated or corrupted, larger than ``max_bytes``, of another
                schema or version, lacks a field or has an unknown or duplicate one, or
                holds values that do not fit together or that the estimators cannot use;
                the message names the file and the field. RecordingKindError (also an
                InvalidInputError): a field of the wrong kind (complex frames, a number
                where a string is meant).

        Warns:
            ModelWarning (:class:`blur_env.validation.ModelWarning`): the model's plant is
                legal but useless (unstable, ``B = 0``); the message names the file and the
                key. (A plant whose output never moves, ``C = 0``, is refused: the
                estimators cannot use it.)
        """
        if not isinstance(path, (str, os.PathLike)):
            raise InvalidInputError(f"Recording.load: path must be a str or a path, got {path!r}")
        max_bytes = integer("Recording.load: max_bytes", max_bytes, 1)
        src = os.fspath(path)
        try:
            with model_context(src):
                return _from_fields(_read_archive(src, max_bytes))
        except RecordingError as exc:
            raise type(exc)(f"{src}: {exc}") from None


# reading an archive ----------------------------------------------------------------------
def _open_regular(src: str, max_bytes: int):
    """``src`` opened for reading, binary, once it is known to be a regular file
    (:func:`blur_env.files.open_regular`: a FIFO would block the open) of a possible size."""
    try:
        f = open_regular(src)
    except NotRegularFileError as exc:
        raise RecordingError(f"not a recording: {exc.reason()}") from None
    except OSError as exc:
        raise RecordingError(f"cannot read the recording: {exc.strerror or exc}") from None
    try:
        _check_file_size(os.fstat(f.fileno()).st_size, max_bytes)
    except RecordingError:
        f.close()
        raise
    return f


def _check_file_size(size: int, max_bytes: int) -> None:
    # an array's bytes are at most what it costs (max_bytes), stored as is or deflated (at most
    # 0.1 % more); the rest is npy and zip headers (1 MiB allows for extra fields)
    most = max_bytes + max_bytes // 512 + _MAX_MEMBERS * _MAX_HEADER + _MAX_DIRECTORY_BYTES * 2 + 2**20
    if size > most:
        raise RecordingError(f"the file is {size} bytes, more than a recording of at most max_bytes = {max_bytes} "
                             f"bytes can be ({most}); pass a larger max_bytes to Recording.load for a log you trust")


def _read_archive(src: str, max_bytes: int) -> dict[str, np.ndarray]:
    """Every array of the archive, decoded; the schema and version are checked first (they
    decide what the rest means), then the field names, then the rest is read."""
    with _open_regular(src, max_bytes) as f:
        zf = _zip(f)
        with zf:
            members = _members(zf, max_bytes)
            budget = {"left": max_bytes, "max": max_bytes}  # what the arrays read so far leave
            out: dict[str, np.ndarray] = {}
            for key in ("schema", "version"):
                if key in members:
                    out[key] = _member(zf, key, members[key], budget)
            _check_header(out)
            _check_keys(members)
            for key, info in members.items():
                if key not in out:
                    out[key] = _member(zf, key, info, budget)
    return out


def _zip(f) -> zipfile.ZipFile:
    """The zip archive of the open file ``f``, its central directory of a possible size."""
    head = f.read(6)
    if not head:
        raise RecordingError("not a readable .npz archive (truncated, corrupted or another format): "
                             "No data left in file (an empty file)")
    if head == b"\x93NUMPY":
        raise RecordingError("not a recording: a single .npy array, not an .npz archive")
    try:
        # zipfile reads the whole central directory into ZipInfo objects: its size comes first
        end = zipfile._EndRecData(f)
        if end and end[zipfile._ECD_SIZE] > _MAX_DIRECTORY_BYTES:
            raise RecordingError(f"the zip directory is {end[zipfile._ECD_SIZE]} bytes, more than the "
                                 f"{_MAX_DIRECTORY_BYTES} a recording's at most {_MAX_MEMBERS} members take")
        f.seek(0)
        return zipfile.ZipFile(f)
    except RecordingError:
        raise
    except _DECODE_ERRORS as exc:
        raise RecordingError(
            f"not a readable .npz archive (truncated, corrupted or another format): {_reason(exc)}"
        ) from None


def _key(name: str) -> str:
    """The field a member stands for, as numpy names it (``frames.npy`` -> ``frames``)."""
    return name[:-4] if name.endswith(".npy") else name


def _members(zf: zipfile.ZipFile, max_bytes: int) -> dict[str, zipfile.ZipInfo]:
    """The members by field, each once, with sizes the limits allow; nothing inflated yet."""
    infos = zf.infolist()
    if len(infos) > _MAX_MEMBERS:
        raise RecordingError(f"the archive has {len(infos)} members; a recording has at most {_MAX_MEMBERS}")
    by_key: dict[str, list[str]] = {}
    for info in infos:
        by_key.setdefault(_key(info.filename), []).append(info.filename)
    for key, names in by_key.items():
        if len(names) > 1:  # zipfile (and np.load) would silently take the last
            shown = ", ".join(repr(n) for n in names)
            raise RecordingError(f"field {key!r} is stored {len(names)} times in the archive (members {shown}): "
                                 "a recording holds each field once")
    total = 0
    for info in infos:
        _check_member(info, max_bytes)
        total += info.file_size
    if total > max_bytes + len(infos) * _MAX_HEADER:
        raise RecordingError(f"the members would inflate to {total} bytes in all, more than max_bytes = {max_bytes} "
                             f"(and their npy headers)")
    return {_key(info.filename): info for info in infos}


def _check_member(info: zipfile.ZipInfo, max_bytes: int) -> None:
    """One member's method, flags and declared sizes, from the central directory."""
    field_ = f"field {_key(info.filename)!r}"
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise RecordingError(f"{field_} is compressed with zip method {info.compress_type}; a recording's members "
                             "are stored or deflated (what numpy writes)")
    if info.flag_bits & 0x1:
        raise RecordingError(f"{field_} is encrypted")
    if info.file_size > max_bytes + _MAX_HEADER:  # the data's bytes are at most what they cost as float64
        raise RecordingError(f"{field_} declares {info.file_size} bytes, more than max_bytes = {max_bytes}")
    limit = info.compress_size if info.compress_type == zipfile.ZIP_STORED else _DEFLATE_RATIO * info.compress_size
    if info.file_size > limit + 64:
        raise RecordingError(f"{field_} declares {info.file_size} bytes from {info.compress_size} stored ones, more "
                             f"than its method can give (deflate expands at most {_DEFLATE_RATIO}-fold)")


class _Capped(io.RawIOBase):
    """A member's stream that never yields more than ``cap`` bytes: zipfile stops at the
    declared size, and this makes sure of it whatever the decompressor does."""

    def __init__(self, raw, cap: int, key: str):
        super().__init__()
        self.raw, self.cap, self.key, self.count = raw, cap, key, 0

    def readable(self) -> bool:
        return True

    def read(self, n: int = -1) -> bytes:
        want = self.cap - self.count + 1 if n is None or n < 0 else min(n, self.cap - self.count + 1)
        data = self.raw.read(want)
        self.count += len(data)
        if self.count > self.cap:
            raise RecordingError(f"field {self.key!r} inflates beyond its declared {self.cap} bytes")
        return data


def _member(zf: zipfile.ZipFile, key: str, info: zipfile.ZipInfo, budget: dict) -> np.ndarray:
    """The array of one member: its npy header checked against the declared size and the
    budget before its data are read, through a size-capped stream."""
    try:
        with zf.open(info) as raw:
            stream = _Capped(raw, info.file_size, key)
            shape, fortran, dtype = _npy_header(stream, key)
            count = math.prod(shape)
            nbytes = count * dtype.itemsize
            if nbytes != info.file_size - stream.count:
                raise RecordingError(
                    f"field {key!r}: its npy header declares {shape} of {dtype} ({nbytes} bytes of data) but the "
                    f"member holds {info.file_size - stream.count}"
                )
            _spend(key, count, dtype, budget)
            flat = _read_data(stream, count, dtype, key)
    except RecordingError:
        raise
    except _DECODE_ERRORS as exc:  # a truncated member, a bad CRC, a broken npy header
        raise RecordingError(f"field {key!r} is corrupted or truncated: {_reason(exc)}") from None
    flat.setflags(write=False)  # the loader's own: adopted by the Recording, never written
    return flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)


def _npy_header(stream, key: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    if stream.read(6) != b"\x93NUMPY":  # a zip member that is no .npy array
        raise RecordingKindError(f"field {key!r} is not a NumPy .npy array")
    version = tuple(stream.read(2))
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in readers:
        raise RecordingError(f"field {key!r} is an .npy array of format version {version}; this reader reads 1.0 "
                             "and 2.0 (what numpy writes for a recording's arrays)")
    shape, fortran, dtype = readers[version](stream, max_header_size=_MAX_HEADER_TEXT)
    if dtype.hasobject:
        raise RecordingError(f"field {key!r} holds Python objects (a pickle), which a recording never does "
                             "(and blur-env never loads)")
    if any(d < 0 for d in shape):
        raise RecordingError(f"field {key!r}: its npy header declares a negative dimension, shape {shape}")
    return shape, fortran, dtype


def _spend(key: str, count: int, dtype: np.dtype, budget: dict) -> None:
    """Charge the array to ``budget`` (``{"left": bytes, "max": max_bytes}``) before it is
    read: numbers as the float64 copy they become, anything else as stored (at least 8
    bytes a value: an empty dtype still makes ``count`` of them); a JSON field holds at
    most MAX_JSON_CHARS characters."""
    if key in ("model", "metadata") and dtype.kind == "U" and count * dtype.itemsize > _MAX_JSON_BYTES:
        raise RecordingError(f"field {key!r} holds {count * dtype.itemsize // 4} characters, more than "
                             f"MAX_JSON_CHARS = {MAX_JSON_CHARS}")
    cost = count * max(dtype.itemsize, 8)
    if cost > budget["left"]:
        raise RecordingError(f"field {key!r} holds {count} values of {dtype} ({cost} bytes as float64), more than "
                             f"the {budget['left']} bytes that max_bytes = {budget['max']} leaves")
    budget["left"] -= cost


def _read_data(stream, count: int, dtype: np.dtype, key: str) -> np.ndarray:
    """``count`` values of ``dtype`` read in chunks into one new array (no second copy)."""
    flat = np.empty(count, dtype=dtype)
    if flat.nbytes:
        view = memoryview(flat.view(np.uint8))
        pos = 0
        while pos < flat.nbytes:
            chunk = stream.read(min(_CHUNK, flat.nbytes - pos))
            if not chunk:
                raise RecordingError(f"field {key!r} is corrupted or truncated: it ends after {pos} of "
                                     f"{flat.nbytes} bytes of data")
            view[pos : pos + len(chunk)] = chunk
            pos += len(chunk)
    if stream.read(1):  # also makes zipfile check the CRC at the member's end
        raise RecordingError(f"field {key!r} holds more bytes than its npy header declares")
    return flat


def _reason(exc: BaseException) -> str:
    """numpy's message, less its advice to load pickles: a recording never holds one."""
    text = str(exc)
    if "allow_pickle" in text:
        return "it holds a Python pickle, which a recording never does (and blur-env never loads)"
    return text


def _check_keys(out: dict) -> None:
    unknown = sorted(set(out) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise RecordingError(
            f"unknown field(s) {unknown}; a version {VERSION} recording holds {', '.join(_REQUIRED)} "
            f"and optionally {', '.join(_OPTIONAL)} (free-form extras go in metadata)"
        )
    missing = [k for k in _REQUIRED if k not in out]
    if missing:
        raise RecordingError(f"missing field(s) {', '.join(repr(k) for k in missing)}")


def _string(key: str, arr: np.ndarray) -> str:
    if arr.ndim != 0 or arr.dtype.kind != "U":
        raise RecordingKindError(
            f"field {key!r} must be a string (a 0-d unicode array), got dtype {arr.dtype} of shape {arr.shape}"
        )
    if arr.dtype.itemsize == 0:
        return ""
    # numpy turns a code point beyond U+10FFFF into a broken str (SystemError on use): check first
    codes = arr.reshape(1).view(np.dtype("u4").newbyteorder(arr.dtype.byteorder))
    if codes.size and int(codes.max()) > 0x10FFFF:
        raise RecordingError(f"field {key!r} is no unicode text: it holds the code point {int(codes.max()):#x}, "
                             "beyond U+10FFFF")
    return str(arr[()])


def _check_header(out: dict) -> None:
    if "schema" not in out:
        raise RecordingError(f"not a blur-env recording: no 'schema' field (expected {SCHEMA!r})")
    schema = _string("schema", out["schema"])
    if schema != SCHEMA:
        raise RecordingError(f"not a blur-env recording: schema {schema!r}, expected {SCHEMA!r}")
    if "version" not in out:
        raise RecordingError("missing field 'version'")
    v = out["version"]
    if v.ndim != 0 or v.dtype.kind not in "iu":
        raise RecordingKindError(f"field 'version' must be an integer, got dtype {v.dtype} of shape {v.shape}")
    version = int(v)
    if version != VERSION:
        newer = " (written by a newer blur-env)" if version > VERSION else ""
        raise RecordingError(
            f"recording version {version} is not supported{newer}: this blur-env reads version {VERSION}"
        )


def _json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in ``text``, without parsing it (json.loads
    would recurse): brackets outside strings, by vectorized running sums, linear in the
    length whatever the text (a regular expression for strings backtracks quadratically on
    runs of escaped quotes). A quote is a string's boundary unless an odd number of
    backslashes precedes it; for text that is no valid JSON the count is only a guess, and
    json.loads refuses the text anyway."""
    codes = np.frombuffer(text.encode("utf-32-le", "surrogatepass"), dtype="<u4")
    if not len(codes):
        return 0
    pos = np.arange(len(codes), dtype=np.int64)
    last_other = np.maximum.accumulate(np.where(codes == ord("\\"), -1, pos))  # the last non-backslash so far
    escapes = np.zeros(len(codes), dtype=np.int64)
    escapes[1:] = pos[:-1] - last_other[:-1]  # backslashes right before each character
    quotes = (codes == ord('"')) & (escapes % 2 == 0)
    outside = np.cumsum(quotes) % 2 == 0  # not within a string (a closing quote counts as outside)
    step = np.zeros(len(codes), dtype=np.int32)
    step[((codes == ord("[")) | (codes == ord("{"))) & outside] = 1
    step[((codes == ord("]")) | (codes == ord("}"))) & outside] = -1
    return int(np.cumsum(step).max(initial=0))


def _json(key: str, text: str):
    """``text`` parsed as strict JSON: no duplicate keys, no NaN or infinity, not too long
    or too deep; every refusal names the field."""
    if len(text) > MAX_JSON_CHARS:
        raise RecordingError(f"field {key!r} holds {len(text)} characters, more than MAX_JSON_CHARS = {MAX_JSON_CHARS}")
    if _json_depth(text) > MAX_JSON_DEPTH:
        raise RecordingError(f"field {key!r} is nested deeper than {MAX_JSON_DEPTH} levels (JSON arrays and objects; "
                             "a model nests 5)")

    def unique(pairs: list) -> dict:
        out = {}
        for k, v in pairs:
            if k in out:  # json.loads would keep the last one silently
                raise RecordingError(f"field {key!r} has the JSON key {k!r} twice in one object")
            out[k] = v
        return out

    def constant(name: str):
        raise RecordingError(f"field {key!r} holds {name}, which strict JSON has not (no NaN or infinity)")

    def finite(literal: str) -> float:
        value = float(literal)
        if not math.isfinite(value):
            raise RecordingError(f"field {key!r} holds the number {literal}, beyond the float range")
        return value

    try:
        return json.loads(text, object_pairs_hook=unique, parse_constant=constant, parse_float=finite)
    except RecordingError:
        raise
    except RecursionError:  # not reached below MAX_JSON_DEPTH; kept as the last guard
        raise RecordingError(f"field {key!r} is nested too deeply to parse") from None
    except ValueError as exc:  # JSONDecodeError, an integer of too many digits
        raise RecordingError(f"field {key!r} is not valid JSON: {exc}") from None


def _model(text: str, psf: np.ndarray | None = None) -> dict:
    """The model's config (JSON in the TOML schema) as the env's keyword arguments; ``psf``
    (the field ``kernel_psf``) is the table of a sampled ``camera.kernel``."""
    model = _json("model", text)
    if not isinstance(model, dict):
        raise RecordingKindError(f"field 'model' must be a JSON object (a config), got {type(model).__name__}")
    extra = [k for k in model if k not in _MODEL_KEYS]
    env_extra = [k for k in model.get("env", {}) if k != "axes"] if isinstance(model.get("env"), dict) else []
    if extra or env_extra:
        names = extra + [f"env.{k}" for k in env_extra]
        raise RecordingError(f"field 'model' may hold only plant, timing, camera and env.axes, got {', '.join(names)} "
                             "(a simulation's settings go in metadata)")
    missing = [k for k in ("plant", "timing", "camera") if k not in model]
    if missing:  # a recording's model is explicit: no defaults assumed for a real setup
        raise RecordingError(f"field 'model' lacks {', '.join(missing)}")
    model = _with_psf(model, psf)
    try:  # a recording runs no env, and its model names no files (folder=None)
        return config_from_dict(model, "model", check_env=False, folder=None)
    except ConfigError as exc:
        message = str(exc)
        if exc.field is not None and exc.field.startswith("camera.kernel.psf"):  # the table is the member
            message = f"field 'kernel_psf' ({exc.field}): {message.removeprefix('model: ')}"
        raise (RecordingKindError if isinstance(exc, ConfigKindError) else RecordingError)(message) from None


def _with_psf(model: dict, psf: np.ndarray | None) -> dict:
    """``model`` with the member ``kernel_psf`` as its sampled kernel's table: a sampled
    ``camera.kernel`` (``type = "sampled"``) needs the member, and holds no table (``psf``)
    or file name (``file``) itself; any other kernel has no member."""
    camera = model["camera"]
    kernel = camera.get("kernel") if isinstance(camera, dict) else None
    if not (isinstance(kernel, dict) and kernel.get("type") == "sampled"):
        if psf is not None:
            raise RecordingError("field 'kernel_psf' is given but the model's camera.kernel is no sampled kernel "
                                 "(type = 'sampled'): a Gaussian kernel has no table")
        return model
    for key in ("psf", "file"):
        if key in kernel:
            raise RecordingError(f"field 'model' holds camera.kernel.{key}: a recording stores a sampled kernel's "
                                 "table as the field 'kernel_psf', and names no files")
    if psf is None:
        raise RecordingError("field 'model' has a sampled camera.kernel (type = 'sampled') but the recording has no "
                             "field 'kernel_psf' (its table)")
    arr = _real("kernel_psf", psf, adopt=True)
    if arr.ndim != 2:
        raise RecordingError(f"field 'kernel_psf' must be a 2-D table (h, w) of samples, got shape {arr.shape}")
    if arr.size > MAX_PSF_SAMPLES:
        raise RecordingError(f"field 'kernel_psf' holds {arr.size} samples, more than MAX_PSF_SAMPLES = "
                             f"{MAX_PSF_SAMPLES} (the kernel factorizes its table once)")
    return {**model, "camera": {**camera, "kernel": {**kernel, "psf": arr}}}


def _from_fields(out: dict) -> Recording:
    for key in ("frames", "inputs", "states"):  # float64 one at a time: each original goes at once
        if key in out and out[key].dtype.kind in "fiu" and out[key].dtype != np.float64:
            out[key] = out[key].astype(np.float64)
    cfg = _model(_string("model", out["model"]), out.get("kernel_psf"))
    metadata = _json("metadata", _string("metadata", out["metadata"]))
    if not isinstance(metadata, dict):
        raise RecordingKindError(f"field 'metadata' must be a JSON object, got {type(metadata).__name__}")
    camera = cfg["camera"]
    if "stray_light_image" in out:
        if camera.stray_light is not None:
            raise RecordingError("field 'stray_light_image' and the model's camera.stray_light are both given")
        image = _real("stray_light_image", out["stray_light_image"])
        try:
            camera = dataclasses.replace(camera, stray_light=image)
        except ValueError as exc:
            raise RecordingError(f"field 'stray_light_image': {exc}") from None
    plants = cfg["plant"]
    plants = tuple(plants) if isinstance(plants, list) else (plants,) * cfg["axes"]
    axes = out["inputs"].shape[-1] if out["inputs"].ndim == 3 else None
    if axes is not None and axes != cfg["axes"]:
        raise RecordingError(f"the model's env.axes = {cfg['axes']} but inputs has {_axes(axes)}")
    return Recording._adopt(
        frames=out["frames"], inputs=out["inputs"], timing=cfg["timing"], camera=camera, plants=plants,
        states=out.get("states"), metadata=metadata,
    )
