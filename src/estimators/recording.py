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
kind raises one that is also an :class:`~blur_env.errors.InvalidInputError`.
"""

from __future__ import annotations

import dataclasses
import json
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
from blur_env.files import atomic_write
from blur_env.model import resolve_model
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import is_real

__all__ = ["SCHEMA", "VERSION", "Recording", "RecordingError", "RecordingKindError"]

#: The ``schema`` entry of every recording file.
SCHEMA = "blur-env-recording"
#: The format version this module writes and reads.
VERSION = 1

_REQUIRED = ("schema", "version", "frames", "inputs", "model", "metadata")
_OPTIONAL = ("states", "stray_light_image")
# the parts of a config that make up a recording's model: the rest (disturbance, reward,
# episode length) describes a simulation, which belongs in the metadata
_MODEL_KEYS = ("schema", "version", "plant", "timing", "camera", "env")
# what reading a damaged archive raises: zip directory and CRC checks, decompression, the
# npy header's parser (it tokenizes and literal-evaluates the header text)
_DECODE_ERRORS = (
    OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, zlib.error, struct.error,
    tokenize.TokenError, SyntaxError, NotImplementedError, MemoryError, OverflowError,
)


class RecordingError(ValueError):
    """A recording that is inconsistent, or a file that is no readable recording; the
    message names the file (on load) and the field."""


class RecordingKindError(RecordingError, InvalidInputError):
    """A recording field of the wrong kind (complex frames, a plant that is no Plant): a
    :class:`RecordingError`, and an InvalidInputError (so a TypeError) by the project's rule."""


def _real(name: str, value) -> np.ndarray:
    """``value`` as a new float64 array; complex, bool, string or ragged values are refused."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise RecordingKindError(f"{name} must hold real numbers, got dtype {value.dtype} of shape {value.shape}")
        return np.array(value, dtype=np.float64)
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
        return json.loads(json.dumps(dict(value), default=plain, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"metadata must be JSON-able (strict JSON: no NaN or inf): {exc}") from None


def _axes(n: int) -> str:
    return f"{n} axis" if n == 1 else f"{n} axes"


def _first_bad(bad: np.ndarray, values: np.ndarray) -> str:
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return f"{int(bad.sum())} value(s), the first {values[idx]!r} at index {idx}"


@dataclass(frozen=True, eq=False)
class Recording:
    """J camera frames, the physical inputs of their frame periods and the model to assume.

    Args:
        frames: (J, H, W) counts, one frame per period j (frame j exposes the fast steps
            ``s0 + jN + i``, ``i < Ne``). NaN pixels are left out by the estimators; an
            all-NaN frame is a missed one. Stored as a read-only float64 copy.
        inputs: (J, N, axes) the physical inputs u(k) of each frame period, fast steps
            ``s0 + jN + i``, ``i < N`` (the env's ``info["input"]``), finite.
        timing: the :class:`~blur_env.timing.Timing` (N, Ne, tf, s0, read-out delay).
        camera: the camera model the estimators should assume (its ``shape`` is the frames').
        plants: one :class:`~blur_env.plant.Plant` per axis, all of the same order n.
        states: optional truth, (J N + 1, axes n): the true states x(j, k) at fast steps
            ``s0 + jN + k``, axis-major, the last row x(J, 0); finite.
        metadata: a JSON object (source, seed, the config a simulation ran with, ...),
            kept as its JSON round trip (tuples become lists).

    Raises:
        RecordingKindError: a field of the wrong kind (also an InvalidInputError).
        RecordingError: the fields do not fit together (shapes, counts, the model), or a
            value is out of range (infinite frames, non-finite inputs or states).
    """

    frames: np.ndarray
    inputs: np.ndarray
    timing: Timing
    camera: Camera
    plants: tuple[Plant, ...]
    states: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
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
        frames = self._frames(self.frames)
        inputs = self._inputs(inputs=self.inputs, n_frames=len(frames))
        axes = inputs.shape[2]
        plants = tuple(plants)
        if len(plants) != axes:
            raise RecordingError(f"plants has {len(plants)} plant(s) but inputs has {_axes(axes)}")
        try:
            resolve_model(list(plants), self.timing, self.camera, axes)
        except ValueError as exc:  # a row sensor for two axes, mixed orders, too bright a frame
            raise (RecordingKindError if isinstance(exc, TypeError) else RecordingError)(f"model: {exc}") from None
        states = None if self.states is None else self._states(self.states, len(frames), axes * plants[0].n)
        for arr in (frames, inputs, states):
            if arr is not None:
                arr.setflags(write=False)
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "inputs", inputs)
        object.__setattr__(self, "plants", plants)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "metadata", _json_metadata(self.metadata))

    def _frames(self, value) -> np.ndarray:
        frames = _real("frames", value)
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
        return frames

    def _inputs(self, inputs, n_frames: int) -> np.ndarray:
        U = _real("inputs", inputs)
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
        return U

    def _states(self, value, n_frames: int, nx: int) -> np.ndarray:
        X = _real("states", value)
        N = self.timing.frame_steps
        want = (n_frames * N + 1, nx)
        if X.shape != want:
            raise RecordingError(
                f"states must be (J N + 1, axes n) = {want} (x(j, k) for every fast step of the J = {n_frames} "
                f"periods, and x(J, 0)), got shape {X.shape}"
            )
        if not np.isfinite(X).all():
            raise RecordingError(f"states must be finite: not finite are {_first_bad(~np.isfinite(X), X)}")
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
        camera is stored as ``stray_light_image`` (TOML has no form for it).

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
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Recording:
        """Read a recording written by :meth:`save` (or by any tool following docs/recording.md).

        Integer and float arrays of any width are read as float64; ``allow_pickle`` is never
        on, so a file cannot run code.

        Returns:
            The validated Recording.

        Raises:
            RecordingError: the file is missing or unreadable, no zip archive, truncated or
                corrupted, of another schema or version, lacks a field or has an unknown
                one, or holds values that do not fit together; the message names the file
                and the field. RecordingKindError (also an InvalidInputError): a field of
                the wrong kind (complex frames, a number where a string is meant).
        """
        if not isinstance(path, (str, os.PathLike)):
            raise InvalidInputError(f"Recording.load: path must be a str or a path, got {path!r}")
        src = os.fspath(path)
        fields = _read_archive(src)
        try:
            return _from_fields(fields)
        except RecordingError as exc:
            raise type(exc)(f"{src}: {exc}") from None


def _read_archive(src: str) -> dict[str, np.ndarray]:
    """Every array of the archive, decoded; the schema and version are checked first (they
    decide what the rest means), then the field names."""
    try:
        archive = np.load(src, allow_pickle=False)
    except OSError as exc:
        raise RecordingError(f"{src}: cannot read the recording: {exc.strerror or exc}") from None
    except _DECODE_ERRORS as exc:  # random bytes: numpy refuses to unpickle them
        raise RecordingError(
            f"{src}: not a readable .npz archive (truncated, corrupted or another format): {_reason(exc)}"
        ) from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise RecordingError(f"{src}: not a recording: a single .npy array, not an .npz archive")
    with archive:
        names = list(archive.files)
        out: dict[str, np.ndarray] = {}
        try:
            for key in ("schema", "version"):
                if key in names:
                    out[key] = _member(archive, key)
            _check_header(out)
            _check_keys(dict.fromkeys(names))
            for key in names:
                if key not in out:
                    out[key] = _member(archive, key)
        except RecordingError as exc:
            raise type(exc)(f"{src}: {exc}") from None
    return out


def _reason(exc: BaseException) -> str:
    """numpy's message, less its advice to load pickles: a recording never holds one."""
    text = str(exc)
    if "allow_pickle" in text:
        return "it holds a Python pickle, which a recording never does (and blur-env never loads)"
    return text


def _member(archive, key: str) -> np.ndarray:
    try:
        value = archive[key]
    except _DECODE_ERRORS as exc:  # a truncated member, a bad CRC, a broken npy header
        raise RecordingError(f"field {key!r} is corrupted or truncated: {_reason(exc)}") from None
    if not isinstance(value, np.ndarray):  # a zip member that is no .npy array: numpy hands out its bytes
        raise RecordingKindError(f"field {key!r} is not a NumPy .npy array")
    return value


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


def _json(key: str, text: str):
    try:
        return json.loads(text)
    except ValueError as exc:  # JSONDecodeError
        raise RecordingError(f"field {key!r} is not valid JSON: {exc}") from None


def _model(text: str) -> dict:
    """The model's config (JSON in the TOML schema) as the env's keyword arguments."""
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
    try:
        return config_from_dict(model, "model")
    except ConfigError as exc:
        raise (RecordingKindError if isinstance(exc, ConfigKindError) else RecordingError)(str(exc)) from None


def _from_fields(out: dict) -> Recording:
    cfg = _model(_string("model", out["model"]))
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
    return Recording(
        frames=out["frames"], inputs=out["inputs"], timing=cfg["timing"], camera=camera, plants=plants,
        states=out.get("states"), metadata=metadata,
    )
