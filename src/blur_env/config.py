"""Hardware configs in TOML: one documented file describes a setup (docs/config.md).

::

    kwargs = load_config("examples/configs/paper.toml")   # the keyword arguments of TipTiltMirrorEnv
    env = gym.make("TipTiltMirror-v0", **kwargs)
    text = dumps_toml(config_to_dict(**kwargs))            # the config it ran with, as TOML

Sections ``[plant]`` (or ``[[plant.axis]]``), ``[timing]``, ``[camera]`` (with
``[camera.kernel]`` -- a Gaussian, or ``type = "sampled"``: a
:class:`~blur_env.kernel.SampledKernel` whose table is inline (``psf``) or an ``.npy``
file (``file``, relative to the config's folder) --, ``[camera.stray_light]`` / ``[[camera.stray_light]]``,
``[camera.stray_light_pattern]`` or ``[camera.stray_light_changing]``: a
:class:`~blur_env.stray.Changing` light), ``[disturbance]`` and ``[env]``, each optional; the
env's defaults fill in what is left out. TOML has no null: ``false`` stands for None where
None means "off" (``camera.gain``, ``camera.bits``, ``env.max_frames``); elsewhere None is
the default and the key is left out.

Every problem is a :class:`ConfigError` whose message names the file (or the ``source``
given) and the full key path, e.g. ``paper.toml: camera.kernel.sigma must be > 0, got -3.0``;
the error carries both as attributes (``source``, ``field``). The key path comes from the
``field`` of the part's own error (:class:`~blur_env.errors.InvalidValueError`:
``GaussianKernel.sigma`` built from ``[camera.kernel]`` is ``camera.kernel.sigma``); an error
that names no field is prefixed with the table it came from. A value of the wrong kind (a
string where a number is meant) raises a ConfigError that is also a
:class:`~blur_env.errors.InvalidInputError` (so a ``TypeError`` too), the project's rule. The
whole model is checked at load (the env is constructed once), so errors come at load, not at
run.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import numbers
import os
import re
import warnings
from collections.abc import Callable, Mapping, Sequence

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python < 3.11
    import tomli as tomllib

from .camera import Camera
from .disturbance import BandLimited, Drift, Vibration, White, make_disturbance
from .env import TipTiltMirrorEnv
from .errors import InvalidInputError, InvalidValueError, field_of
from .files import MAX_NPY_BYTES, NotRegularFileError, open_regular, read_npy
from .kernel import MAX_PSF_SAMPLES, GaussianKernel, SampledKernel, StrayLight
from .model import resolve_model
from .plant import Plant
from .stray import PATTERNS, Changing, StrayPattern
from .timing import Timing
from .validation import ModelWarning, model_context

__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_CONFIG_PIXELS",
    "MAX_DEPTH",
    "MAX_PSF_SAMPLES",
    "SCHEMA",
    "VERSION",
    "ConfigError",
    "ConfigKindError",
    "config_from_dict",
    "config_to_dict",
    "dumps_toml",
    "load_config",
]

#: The value of the optional top-level ``schema`` key.
SCHEMA = "blur-env-config"
#: The schema version this module reads and writes (the optional top-level ``version``).
VERSION = 1
#: The largest config file :func:`load_config` reads, in bytes (1 MiB: a config is a few kB).
MAX_CONFIG_BYTES = 2**20
#: The largest sensor a config may describe, in pixels (2^24: 4096 x 4096). A Camera takes
#: up to 2^26 in Python; a config is a file from anywhere, and checking it builds the env,
#: whose observation space holds ~10 bytes a pixel: at 2^26 a 70-byte file took 770 MB.
MAX_CONFIG_PIXELS = 2**24
#: The deepest nesting of tables and arrays a config may have (the deepest of the schema,
#: a kernel's 2 x 2 covariance in ``[camera.kernel]``, is 5).
MAX_DEPTH = 32

_PRESETS: dict[str, Callable[[], Plant]] = {"fsm": Plant.fsm}
_MATRICES = ("A", "B", "C", "D", "Bw")
_DISTURBANCES = {"white": White, "vibration": Vibration, "band_limited": BandLimited, "drift": Drift}
# a pattern's keys: its class's parameters, all of them and those without a default
_PATTERNS = {kind: tuple(f.name for f in dataclasses.fields(cls)) for kind, cls in PATTERNS.items()}
_PATTERN_REQUIRED = {
    kind: tuple(f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING)
    for kind, cls in PATTERNS.items()
}
_TOP = ("schema", "version", "plant", "timing", "camera", "disturbance", "env")
_CAMERA = ("shape", "read_noise", "gain", "background", "bits", "mode", "kernel", "stray_light",
           "stray_light_pattern", "stray_light_changing")
_STRAY_KEYS = ("stray_light", "stray_light_pattern", "stray_light_changing")  # one of them at most
_CHANGING = ("light", "velocity", "profile", "unit")
_GAUSSIAN = ("sigma", "peak", "center")
_KERNEL_TYPES = ("gaussian", "sampled")
# a sampled kernel's keys: its table (inline or a file) and the SampledKernel's other fields
_SAMPLED = ("type", "psf", "file", "oversampling", "flux", "center", "origin", "rtol", "width")
_TIMING = tuple(f.name for f in dataclasses.fields(Timing))
# the env's own keywords and defaults: render_mode is a run-time choice, not part of a setup
_ENV_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(TipTiltMirrorEnv.__init__).parameters.items()
    if name not in ("self", "plant", "timing", "camera", "disturbance", "render_mode")
}
_ENV = tuple(_ENV_DEFAULTS)
_KWARGS = ("plant", "timing", "camera", "disturbance", *_ENV)
# the fields of the env's own errors as key paths: its keywords, and the disturbance's section
_ENV_FIELDS = (*((k, f"env.{k}") for k in _ENV), ("disturbance", "disturbance"))
# the fields of resolve_model's errors (the parts together) as key paths
_MODEL_FIELDS = (("Camera", "camera"), ("Timing", "timing"), ("axes", "env.axes"), ("camera", "camera"),
                 ("timing", "timing"), ("plant", "plant"))


class ConfigError(InvalidValueError):
    """A config that cannot be used: unreadable, not TOML, an unknown key or a bad value.

    The message names the file (or source) and the key path. A value of the wrong kind
    raises a ConfigError that is also an :class:`~blur_env.errors.InvalidInputError`.

    Args:
        message: the whole message, ``source`` first.
        field: the key path it is about (``"camera.kernel.sigma"``), None for the file as
            a whole (unreadable, not TOML).
        source: the file (or the ``source`` given to :func:`config_from_dict`).

    Attributes:
        field: as given.
        source: as given.
    """

    def __init__(self, message: str, field: str | None = None, source: str | None = None) -> None:
        super().__init__(message, field)
        self.source = source


class ConfigKindError(ConfigError, InvalidInputError):
    """A config value of the wrong kind (a string where a number is meant, a value where a
    table is): a :class:`ConfigError`, and an InvalidInputError (so a TypeError) by the
    project's rule."""


# reading ---------------------------------------------------------------------------------


def load_config(path: str | os.PathLike) -> dict:
    """Read a TOML config and return the keyword arguments of ``TipTiltMirrorEnv``.

    Args:
        path: the ``.toml`` file (docs/config.md describes its keys).

    Returns:
        As :func:`config_from_dict`: ``gym.make("TipTiltMirror-v0", **load_config(path))``.

    Raises:
        ConfigError: the file is missing or unreadable, not a regular file (a FIFO, a
            device, a directory: refused before it is opened for reading), larger than
            :data:`MAX_CONFIG_BYTES`, not UTF-8 TOML (the message names the line and
            column), nested deeper than :data:`MAX_DEPTH` levels, or holds an unknown key
            or a bad value (the key path).
    """
    if not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError(f"load_config: path must be a str or a path, got {path!r}")
    src = os.fspath(path)
    try:
        data = tomllib.loads(_read_config(src).decode("utf-8"))
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read the config: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:  # its message names the line and column
        raise ConfigError(f"{src}: not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses into nested arrays and inline tables
        raise ConfigError(
            f"{src}: not a usable config: arrays or inline tables nested too deeply for the TOML reader "
            f"(a config nests at most {MAX_DEPTH} levels)"
        ) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return config_from_dict(data, src, folder=os.path.dirname(src) or os.curdir)


def _read_config(src: str) -> bytes:
    """The bytes of the config file ``src``, which must be a regular file (following symlinks;
    :func:`blur_env.files.open_regular`: a FIFO would block the read forever) of at most
    :data:`MAX_CONFIG_BYTES`.

    Raises:
        OSError: the file cannot be read (its strerror is the reason).
        ConfigError: it is not a regular file or too large.
    """
    try:
        f = open_regular(src)
    except NotRegularFileError as exc:
        raise ConfigError(f"{src}: not a config: {exc.reason()}") from None
    with f:
        data = f.read(MAX_CONFIG_BYTES + 1)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{src}: not a config: more than MAX_CONFIG_BYTES = {MAX_CONFIG_BYTES} bytes "
                          "(a config is a few kB of TOML)")
    return data


def config_from_dict(
    data: Mapping, source: str = "<dict>", *, check_env: bool = True, folder: str | os.PathLike | None = os.curdir
) -> dict:
    """Check a parsed config (as ``tomllib`` gives it) and build the env's keyword arguments.

    Args:
        data: the config as nested mappings and lists (the TOML document).
        source: what messages name as the origin (a file name).
        check_env: construct the env once, so that a config that loads also runs (its
            action scale, disturbance responses and reward settings); False checks the
            model's parts and their fit only (what a recording's model, which runs no env,
            needs).
        folder: where a relative ``camera.kernel.file`` lies (:func:`load_config` passes
            the config's own folder; default the working directory); None refuses any
            file reference (a config that came from another file, as a recording's model,
            must not make the reader open files it names).

    Returns:
        Every keyword of ``TipTiltMirrorEnv`` but ``render_mode``: ``plant`` (a Plant, or a
        list of them from ``[[plant.axis]]``; default ``Plant.fsm()``), ``timing`` (Timing),
        ``camera`` (Camera), ``axes``, ``disturbance`` (None or White/Vibration/BandLimited),
        ``max_frames``, ``reference``, ``reward_scale``, ``reward_width``, ``action_penalty``,
        ``action_scale`` and ``init_spread`` (the env's defaults where the config is silent).

    Raises:
        ConfigError: tables or arrays nested deeper than :data:`MAX_DEPTH` levels, an
            unknown key, a value of the wrong kind (then also an InvalidInputError) or out
            of range, another schema or version, or a model the env rejects; the message
            names ``source`` and the key path.

    Warns:
        ModelWarning: a plant that is legal but useless (``C = 0``, ``B = 0``, unstable),
            the message naming ``source`` and the key path (``plant.C``).
    """
    if not isinstance(source, str):
        raise InvalidInputError(f"config_from_dict: source must be a str, got {source!r}")
    if folder is not None and not isinstance(folder, (str, os.PathLike)):
        raise InvalidInputError(f"config_from_dict: folder must be a str, a path or None, got {folder!r}")
    top = _table(source, data, "")
    _check_depth(source, top)
    _known(source, top, "", _TOP)
    _header(source, top)
    plant = _plant(source, top["plant"]) if "plant" in top else Plant.fsm()
    timing = _timing(source, top["timing"]) if "timing" in top else Timing()
    camera = _camera(source, top["camera"], folder) if "camera" in top else Camera()
    disturbance = _disturbance(source, top["disturbance"]) if "disturbance" in top else None
    env = _env(source, top.get("env", {}))
    kwargs = {"plant": plant, "timing": timing, "camera": camera, **env, "disturbance": disturbance}
    _check_model(source, kwargs, check_env)
    order = ("plant", "timing", "camera", "axes", "disturbance", *(k for k in _ENV if k != "axes"))
    return {k: kwargs[k] for k in order}


def _check_depth(source: str, top: Mapping) -> None:
    """Tables and arrays nest at most :data:`MAX_DEPTH` levels: the checks below recurse
    into values (a matrix's rows), which a hostile nesting would exhaust (RecursionError)."""
    stack: list = [(top, "", None, 1)]  # (value, its parent's path, its key or index, depth)
    while stack:
        value, parent, key, depth = stack.pop()
        if not isinstance(value, (Mapping, list, tuple)):
            continue
        path = parent if key is None else f"{parent}[{key}]" if isinstance(key, int) else _join(parent, str(key))
        if depth > MAX_DEPTH:
            raise _fail(source, f"{path} is nested deeper than {MAX_DEPTH} levels (tables and arrays; "
                        "a config needs at most 5)", field=path)
        items = value.items() if isinstance(value, Mapping) else enumerate(value)
        stack.extend((v, path, k, depth + 1) for k, v in items)


def _fail(source: str, message: str, kind: bool = False, field: str | None = None) -> ConfigError:
    """The error ``source: message`` about the key path ``field``; a ConfigKindError for a
    value of the wrong ``kind``."""
    return (ConfigKindError if kind else ConfigError)(f"{source}: {message}", field, source)


def _table(source: str, value, path: str) -> Mapping:
    if not isinstance(value, Mapping):
        what = f"{path} must be a table [{path}]" if path else "the config must be a table of sections"
        raise _fail(source, f"{what}, got {_show(value)}", kind=True, field=path or None)
    return value


def _show(value) -> str:
    """A TOML-ish rendering of a value for messages: true/false, not True/False."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _known(source: str, table: Mapping, path: str, known: Sequence[str]) -> None:
    for key in table:
        if key not in known:
            where = f"in [{path}]" if path else "at the top level"
            raise _fail(source, f"unknown key '{_join(path, str(key))}'; known {where}: {', '.join(known)}",
                        field=_join(path, str(key)))


def _header(source: str, top: Mapping) -> None:
    if "schema" in top and top["schema"] != SCHEMA:
        kind = not isinstance(top["schema"], str)
        raise _fail(source, f"schema must be {SCHEMA!r}, got {_show(top['schema'])}", kind=kind, field="schema")
    if "version" in top:
        v = top["version"]
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise _fail(source, f"version must be an integer ({VERSION}), got {_show(v)}", kind=True, field="version")
        if v != VERSION:
            raise _fail(source, f"version {v} is not supported: this blur-env reads config version {VERSION}",
                        field="version")


def _build(source: str, where: str, owners: Sequence[tuple[str, str]], make: Callable, *args, **kwargs):
    """``make(*args, **kwargs)``, its errors re-raised as ConfigError naming ``source`` and the
    key path (:func:`_error`). A :class:`~blur_env.validation.ModelWarning` of the part names
    ``source`` and the key path too: its field is mapped by :func:`_key_path`, as the errors'
    are."""
    try:
        with model_context(source, functools.partial(_key_path, owners=owners)):
            return make(*args, **kwargs)
    except (ValueError, TypeError) as exc:
        raise _error(source, exc, owners, where) from None


def _error(source: str, exc: BaseException, owners: Sequence[tuple[str, str]], where: str | None) -> ConfigError:
    """The ConfigError of a part's error ``exc``: its ``field`` (``GaussianKernel.sigma``) as
    the key path (``camera.kernel.sigma``) by the first ``(owner, key path)`` of ``owners``
    that the field starts with; an error naming no field of the part is prefixed with
    ``where`` (the table it came from; None: it names the parts itself)."""
    field = field_of(exc)
    path = _key_path(field, owners) if field is not None else None
    if path is not None and isinstance(exc, InvalidValueError):
        message = exc.relabel(path)
    else:
        message = str(exc) if where is None else f"{where}: {exc}"
    return _fail(source, message, kind=isinstance(exc, TypeError), field=path or where)


def _key_path(field: str, owners: Sequence[tuple[str, str]]) -> str | None:
    """``field`` as a key path: ``Camera.kernel.sigma`` with the owner ``("Camera", "camera")``
    is ``camera.kernel.sigma``, ``Camera.stray_light[1].peak`` is ``camera.stray_light[1].peak``;
    None if no owner's name is the field or the start of its dotted (or indexed) name."""
    for owner, path in owners:
        rest = field[len(owner):]
        if field.startswith(owner) and (not rest or rest[0] in ".["):
            return path + rest
    return None


def _plant(source: str, value) -> Plant | list[Plant]:
    t = _table(source, value, "plant")
    if "axis" not in t:
        return _one_plant(source, t, "plant")
    others = [k for k in t if k != "axis"]
    if others:
        raise _fail(source, f"plant.{others[0]}: with [[plant.axis]] tables every axis' preset or matrices go "
                    "inside its own table; give either [plant] keys or [[plant.axis]] tables")
    axes = t["axis"]
    if isinstance(axes, list) and not axes:
        raise _fail(source, "plant.axis must not be empty: one [[plant.axis]] table per axis")
    if not isinstance(axes, list) or not all(isinstance(a, Mapping) for a in axes):
        raise _fail(source, f"plant.axis must be an array of tables [[plant.axis]], one per axis, got "
                    f"{_show(axes)}", kind=True)
    return [_one_plant(source, a, f"plant.axis[{i}]") for i, a in enumerate(axes)]


def _one_plant(source: str, t: Mapping, path: str) -> Plant:
    _known(source, t, path, ("preset", *_MATRICES))
    given = [m for m in _MATRICES if m in t]
    if "preset" in t:
        preset = t["preset"]
        if not isinstance(preset, str):
            raise _fail(source, f"{path}.preset must be a string, one of {sorted(_PRESETS)}, got {_show(preset)}",
                        kind=True)
        if preset not in _PRESETS:
            raise _fail(source, f"{path}.preset must be one of {sorted(_PRESETS)}, got {preset!r}")
        if given:
            raise _fail(source, f"{path}: give either preset or the matrices A, B, C (D, Bw optional), not both; "
                        f"got preset = {preset!r} and {', '.join(given)}")
        return _PRESETS[preset]()
    missing = [m for m in ("A", "B", "C") if m not in t]
    if missing:
        raise _fail(source, f"{path} needs preset = 'fsm' or the matrices A, B and C (D, Bw optional); "
                    f"missing {', '.join(missing)}", field=path)
    return _build(source, path, [("Plant", path)], Plant, **{m: t[m] for m in given})


def _timing(source: str, value) -> Timing:
    t = _table(source, value, "timing")
    _known(source, t, "timing", _TIMING)
    return _build(source, "timing", [("Timing", "timing")], Timing, **t)


def _off(source: str, t: Mapping, path: str, key: str, what: str):
    """``t[key]`` with ``false`` read as None (TOML has no null); ``true`` is no value."""
    v = t[key]
    if v is False:
        return None
    if v is True:
        raise _fail(source, f"{path}.{key} must be {what}, got true", kind=True, field=f"{path}.{key}")
    return v


def _gaussian(source: str, value, path: str, cls):
    t = _table(source, value, path)
    _known(source, t, path, _GAUSSIAN)
    return _build(source, path, [(cls.__name__, path)], cls, **t)


def _kernel(source: str, value, folder: str | os.PathLike | None):
    """``[camera.kernel]``: a :class:`GaussianKernel` (``type = "gaussian"``, the default)
    or a :class:`~blur_env.kernel.SampledKernel` (``type = "sampled"``)."""
    path = "camera.kernel"
    t = _table(source, value, path)
    kind = t.get("type", "gaussian")
    if not isinstance(kind, str) or kind not in _KERNEL_TYPES:
        raise _fail(source, f"{path}.type must be one of {list(_KERNEL_TYPES)}, got {_show(kind)}",
                    kind=not isinstance(kind, str), field=f"{path}.type")
    if kind == "sampled":
        return _sampled(source, t, path, folder)
    other = [k for k in t if k in _SAMPLED and k not in ("type", *_GAUSSIAN)]
    if other:  # the likeliest slip: a sampled kernel's keys without its type
        raise _fail(source, f"{path}.{other[0]} is a key of a sampled kernel: add type = \"sampled\" to "
                    f"[{path}] (a Gaussian kernel has sigma, peak, center)", field=f"{path}.{other[0]}")
    _known(source, t, path, ("type", *_GAUSSIAN))
    fields = {k: v for k, v in t.items() if k != "type"}
    return _gaussian(source, fields, path, GaussianKernel)


def _sampled(source: str, t: Mapping, path: str, folder: str | os.PathLike | None):
    """A ``type = "sampled"`` ``[camera.kernel]``: its table from ``psf`` (inline) or ``file``
    (an ``.npy`` file read by :func:`blur_env.files.read_npy`), the other keys the fields of
    :class:`~blur_env.kernel.SampledKernel`."""
    _known(source, t, path, _SAMPLED)
    given = [k for k in ("psf", "file") if k in t]
    if len(given) != 1:
        what = "both" if given else "neither"
        raise _fail(source, f"{path} of type 'sampled' needs its table as either psf (an inline array of rows) or "
                    f"file (an .npy file), got {what}", field=f"{path}.{'file' if given else 'psf'}")
    fields = {k: t[k] for k in _SAMPLED[3:] if k in t}
    owners = [("SampledKernel", path)]
    if "file" in t:
        fields["psf"] = _psf_file(source, t["file"], f"{path}.file", folder)
        owners.insert(0, ("SampledKernel.psf", f"{path}.file"))  # the table's problems are the file's
    else:
        fields["psf"] = _psf_inline(source, t["psf"], f"{path}.psf")
    try:
        return _build(source, path, owners, SampledKernel, **fields)
    except ConfigError as exc:
        if exc.field != f"{path}.file":
            raise
        # the table's problem, said of the file it came from
        raise type(exc)(f"{exc} (the table read from {t['file']!r})", exc.field, source) from None


def _psf_inline(source: str, value, key: str):
    """An inline table: an array of rows (or an array, from a recording), of a size the
    kernel can factorize (:data:`MAX_PSF_SAMPLES`); its values are the kernel's to check."""
    if isinstance(value, np.ndarray):
        size = value.size
    elif isinstance(value, list):
        size = sum(len(row) if isinstance(row, list) else 1 for row in value)
    else:
        raise _fail(source, f"{key} must be an array of rows (a 2-D table of samples), got {_show(value)}",
                    kind=True, field=key)
    if size > MAX_PSF_SAMPLES:
        raise _fail(source, f"{key} holds {size} samples, more than MAX_PSF_SAMPLES = {MAX_PSF_SAMPLES} (2048 x "
                    "2048)", field=key)
    return value


def _psf_file(source: str, value, key: str, folder: str | os.PathLike | None) -> np.ndarray:
    """The table of ``file``: a regular ``.npy`` file of integers or floats, at most
    :data:`MAX_PSF_SAMPLES` of them, relative to ``folder`` (None: no file may be named)."""
    if not isinstance(value, str) or not value:
        raise _fail(source, f"{key} must be the name of an .npy file (a non-empty string), got {_show(value)}",
                    kind=not isinstance(value, str), field=key)
    if folder is None:
        raise _fail(source, f"{key} = {value!r}: this config cannot name files (give the table inline as psf)",
                    field=key)
    full = os.path.join(os.fspath(folder), value)
    try:
        return read_npy(full, max_bytes=MAX_NPY_BYTES, field=key)
    except NotRegularFileError as exc:
        raise _fail(source, f"{key} = {value!r}: {full!r} is {exc.reason()}", field=key) from None
    except OSError as exc:
        raise _fail(source, f"{key} = {value!r}: cannot read {full!r}: {exc.strerror or exc}", field=key) from None
    except InvalidValueError as exc:  # InvalidInputError too: not an array of numbers
        raise _fail(source, f"{exc} ({full!r})", kind=isinstance(exc, TypeError), field=key) from None


def _camera(source: str, value, folder: str | os.PathLike | None = os.curdir) -> Camera:
    t = _table(source, value, "camera")
    _known(source, t, "camera", _CAMERA)
    fields = {k: t[k] for k in ("read_noise", "background", "mode") if k in t}
    if "shape" in t:
        fields["shape"] = tuple(t["shape"]) if isinstance(t["shape"], list) else t["shape"]
        _check_pixels(source, fields["shape"])
    if "gain" in t:
        what = "a number (photo-electrons per count) or false (no shot noise)"
        fields["gain"] = _off(source, t, "camera", "gain", what)
    if "bits" in t:
        fields["bits"] = _off(source, t, "camera", "bits", "an integer (ADC bits) or false (no ADC)")
    if "kernel" in t:
        fields["kernel"] = _kernel(source, t["kernel"], folder)
    given = [k for k in _STRAY_KEYS if k in t]
    if given[:2] == ["stray_light", "stray_light_pattern"]:
        raise _fail(source, "camera: give either stray_light (Gaussians) or stray_light_pattern, not both",
                    field="camera.stray_light_pattern")
    if len(given) > 1:  # a changing light holds its own light: no static one beside it
        raise _fail(source, f"camera: give {given[0]} or stray_light_changing (its light as its own "
                    "[camera.stray_light_changing.light]), not both", field="camera.stray_light_changing")
    if "stray_light" in t:
        fields["stray_light"] = _stray(source, t["stray_light"])
    if "stray_light_pattern" in t:
        fields["stray_light"] = _pattern(source, t["stray_light_pattern"])
    owners = [("Camera", "camera")]
    if "stray_light_changing" in t:
        fields["stray_light"] = _changing(source, t["stray_light_changing"])
        # the camera's checks of the Changing's light (Camera.stray_light.light.sigma) name its table
        owners.insert(0, ("Camera.stray_light", "camera.stray_light_changing"))
    return _build(source, "camera", owners, Camera, **fields)


def _check_pixels(source: str, shape) -> None:
    """A config's sensor has at most MAX_CONFIG_PIXELS: the env that load checks holds about
    10 bytes a pixel in its observation space alone, so a 70-byte file must not ask for 2^26."""
    if not isinstance(shape, tuple) or not all(isinstance(v, numbers.Integral) and v > 0 for v in shape):
        return  # not a pair of sizes: Camera says so
    if math.prod(int(v) for v in shape) > MAX_CONFIG_PIXELS:
        raise _fail(source, f"camera.shape must have at most 2^24 = {MAX_CONFIG_PIXELS} pixels in a config (e.g. "
                    f"4096 x 4096), got {list(shape)!r}: the env the config is checked with would hold ~10 bytes a "
                    "pixel; build a larger sensor in Python (Camera(shape=...))")


def _stray(source: str, value):
    """``[camera.stray_light]`` (one table: a StrayLight) or ``[[camera.stray_light]]`` (a list)."""
    if isinstance(value, Mapping):
        return _gaussian(source, value, "camera.stray_light", StrayLight)
    if isinstance(value, list) and all(isinstance(v, Mapping) for v in value):
        if not value:
            raise _fail(source, "camera.stray_light must not be empty (leave it out for no stray light)",
                        field="camera.stray_light")
        return [_gaussian(source, v, f"camera.stray_light[{i}]", StrayLight) for i, v in enumerate(value)]
    raise _fail(source, "camera.stray_light must be a table [camera.stray_light] or an array of tables "
                f"[[camera.stray_light]], got {_show(value)} (array stray light is Python-only)", kind=True,
                field="camera.stray_light")


def _kind(source: str, t: Mapping, path: str, kinds: Mapping) -> str:
    """The table's required ``kind``, one of ``kinds``."""
    if "kind" not in t:
        raise _fail(source, f"{path}.kind is required, one of {sorted(kinds)}", field=f"{path}.kind")
    kind = t["kind"]
    if not isinstance(kind, str) or kind not in kinds:
        raise _fail(source, f"{path}.kind must be one of {sorted(kinds)}, got {_show(kind)}",
                    kind=not isinstance(kind, str), field=f"{path}.kind")
    return kind


def _pattern(source: str, value) -> StrayPattern:
    """``[camera.stray_light_pattern]``: a :class:`~blur_env.stray.Ramp` or
    :class:`~blur_env.stray.Ring` by its ``kind``."""
    path = "camera.stray_light_pattern"
    t = _table(source, value, path)
    kind = _kind(source, t, path, _PATTERNS)
    _known(source, t, path, ("kind", *_PATTERNS[kind]))
    missing = [k for k in _PATTERN_REQUIRED[kind] if k not in t]
    if missing:
        need = " and ".join(_PATTERN_REQUIRED[kind])
        raise _fail(source, f"{path} of kind {kind!r} needs {need}; missing {', '.join(missing)}", field=path)
    return _build(source, path, [(PATTERNS[kind].__name__, path)], StrayPattern.from_dict, t)


def _changing(source: str, value) -> Changing:
    """``[camera.stray_light_changing]``: a :class:`~blur_env.stray.Changing` (its ``light``
    a table with a ``kind`` or an array of Gaussian tables, ``velocity``, ``profile``, ``unit``)."""
    path = "camera.stray_light_changing"
    t = _table(source, value, path)
    _known(source, t, path, _CHANGING)
    if "light" not in t:
        raise _fail(source, f"{path}.light is required: [{path}.light] with a kind (gaussian, ramp, ring) or "
                    f"[[{path}.light]] Gaussians", field=f"{path}.light")
    if "profile" in t:
        _table(source, t["profile"], f"{path}.profile")
    return _build(source, path, [("Changing", path)], Changing.from_dict, t)


def _disturbance(source: str, value):
    t = _table(source, value, "disturbance")
    kind = _kind(source, t, "disturbance", _DISTURBANCES)
    cls = _DISTURBANCES[kind]
    _known(source, t, "disturbance", ("kind", *(f.name for f in dataclasses.fields(cls))))
    return _build(source, "disturbance", [(cls.__name__, "disturbance")], make_disturbance, dict(t))


def _env(source: str, value) -> dict:
    t = _table(source, value, "env")
    _known(source, t, "env", _ENV)
    out = dict(_ENV_DEFAULTS)
    out.update(t)
    if "max_frames" in t:
        out["max_frames"] = _off(source, t, "env", "max_frames", "an integer or false (no truncation)")
    return out


def _check_model(source: str, kwargs: dict, check_env: bool = True) -> None:
    """The parts together: the axes against the sensor and the plants, then (``check_env``)
    the env itself."""
    plant, axes = kwargs["plant"], kwargs["axes"]
    if isinstance(plant, list) and isinstance(axes, int) and not isinstance(axes, bool) and len(plant) != axes:
        raise _fail(source, f"plant.axis: got {len(plant)} [[plant.axis]] table(s) for env.axes = {axes}",
                    field="plant.axis")
    try:
        resolve_model(plant, kwargs["timing"], kwargs["camera"], axes)
    except ValueError as exc:  # InvalidInputError too; its message names the parts, as the sections do
        raise _error(source, exc, _MODEL_FIELDS, None) from None
    if not check_env:
        return
    try:
        TipTiltMirrorEnv(**kwargs)
    except ValueError as exc:
        raise _error(source, exc, _ENV_FIELDS, "env") from None


# writing ---------------------------------------------------------------------------------


def config_to_dict(**env_kwargs) -> dict:
    """The config of the env's keyword arguments, in plain TOML-able types (the inverse of
    :func:`config_from_dict`).

    ``config_from_dict(config_to_dict(**kw))`` gives objects equal to ``kw``'s (Plant,
    Timing, Camera and the disturbances compare by value; arrays come back as lists).
    Keys left out, or None where None is the default, are not written; ``max_frames=None``
    (no truncation) is written ``false``, as are a Camera's ``gain=None`` and ``bits=None``.
    Plants are written as matrices (``[plant]`` for one Plant, ``[[plant.axis]]`` for a
    sequence), a Camera with every field.

    Args:
        **env_kwargs: keywords of ``TipTiltMirrorEnv`` (all but ``render_mode``).

    Returns:
        A dict of dicts, lists, numbers, strings and bools, ``schema`` and ``version`` first;
        :func:`dumps_toml` writes it.

    Raises:
        TypeError: an unknown keyword, or ``render_mode`` (a run-time choice, not a setup).
        InvalidInputError: a value of the wrong kind (a ``plant`` that is no Plant).
        ValueError: a Camera whose stray light is an (H, W) array (arrays are Python-only:
            TOML describes Gaussians and the patterns of ``[camera.stray_light_pattern]``,
            which a Camera holds as :class:`~blur_env.stray.Ramp` or
            :class:`~blur_env.stray.Ring` values); ConfigError (a ValueError) when the result
            does not load back, naming the key.
    """
    for key in env_kwargs:
        if key == "render_mode":
            raise TypeError(
                "config_to_dict: render_mode is a run-time choice, not part of a config; pass it to gym.make"
            )
        if key not in _KWARGS:
            raise TypeError(f"config_to_dict: unexpected keyword {key!r}; known: {', '.join(_KWARGS)}")
    out: dict = {"schema": SCHEMA, "version": VERSION}
    kw = env_kwargs
    if kw.get("plant") is not None:
        out["plant"] = _plant_dict(kw["plant"])
    if kw.get("timing") is not None:
        out["timing"] = _timing_dict(kw["timing"])
    if kw.get("camera") is not None:
        out["camera"] = _camera_dict(kw["camera"])
    if kw.get("disturbance") is not None:
        out["disturbance"] = _disturbance_dict(kw["disturbance"])
    env = {}
    for key in _ENV:
        if key not in kw:
            continue
        if key == "max_frames" and kw[key] is None:
            env[key] = False
        elif kw[key] is not None:
            env[key] = _plain(kw[key])
    if env:
        out["env"] = env
    with warnings.catch_warnings():  # the parts warned when they were made: not twice
        warnings.simplefilter("ignore", ModelWarning)
        config_from_dict(out, "<config_to_dict>")  # what is written must load back
    return out


def _plain(value):
    """numpy scalars and arrays, tuples: as Python numbers and (nested) lists."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _matrix(arr: np.ndarray) -> list:
    return [[float(v) for v in row] for row in np.asarray(arr, dtype=float)]


def _plant_dict(plant) -> dict:
    if isinstance(plant, Plant):
        return {m: _matrix(getattr(plant, m)) for m in _MATRICES}
    if isinstance(plant, Sequence) and plant and all(isinstance(p, Plant) for p in plant):
        return {"axis": [_plant_dict(p) for p in plant]}
    raise InvalidInputError(f"config_to_dict: plant must be a Plant or a non-empty sequence of Plants, got {plant!r}")


def _timing_dict(timing) -> dict:
    if not isinstance(timing, Timing):
        raise InvalidInputError(f"config_to_dict: timing must be a Timing, got {timing!r}")
    return {f: getattr(timing, f) for f in _TIMING}


def _gaussian_dict(g) -> dict:
    values = {
        "sigma": np.asarray(g.sigma, dtype=float).tolist(),  # as given: a scalar, a pair or a 2x2 covariance
        "peak": float(g.peak),
        "center": [float(c) for c in g.center],
    }
    return {f.name: values[f.name] for f in dataclasses.fields(g)}  # the class's own order


def _sampled_dict(k) -> dict:
    """A SampledKernel as its ``[camera.kernel]`` table: ``type = "sampled"``, then its
    fields in the class's order, the table inline (``origin`` left out when None)."""
    values = {
        "psf": _matrix(k.psf),
        "oversampling": int(k.oversampling),
        "flux": float(k.flux),
        "center": [float(c) for c in k.center],
        "origin": None if k.origin is None else [float(c) for c in k.origin],
        "rtol": float(k.rtol),
        # a scaled() copy's stretch; a table at its own scale (1, 1) leaves the key out
        "width": None if np.all(np.asarray(k.width) == 1.0) else [float(s) for s in k.width],
    }
    fields = (f.name for f in dataclasses.fields(k) if values.get(f.name) is not None)
    return {"type": "sampled", **{name: values[name] for name in fields}}


def _kernel_dict(kernel) -> dict:
    if isinstance(kernel, GaussianKernel):
        return _gaussian_dict(kernel)  # no type key: the default, as before sampled kernels
    if isinstance(kernel, SampledKernel):
        return _sampled_dict(kernel)
    raise InvalidValueError(
        f"config_to_dict: camera.kernel is a {type(kernel).__name__}, which has no TOML form: a config describes "
        "a GaussianKernel or a SampledKernel (make one from your kernel's table)", "camera.kernel")


def _camera_dict(camera) -> dict:
    if not isinstance(camera, Camera):
        raise InvalidInputError(f"config_to_dict: camera must be a Camera, got {camera!r}")
    out = {
        "shape": list(camera.shape),
        "read_noise": camera.read_noise,
        "gain": False if camera.gain is None else camera.gain,
        "background": camera.background,
        "bits": False if camera.bits is None else camera.bits,
        "mode": camera.mode,
        "kernel": _kernel_dict(camera.kernel),
    }
    stray = camera.stray_light
    if isinstance(stray, StrayLight):
        out["stray_light"] = _gaussian_dict(stray)
    elif isinstance(stray, tuple):
        out["stray_light"] = [_gaussian_dict(s) for s in stray]
    elif isinstance(stray, StrayPattern):
        out["stray_light_pattern"] = stray.to_dict()
    elif isinstance(stray, Changing):
        out["stray_light_changing"] = stray.to_dict()
    elif stray is not None:
        raise InvalidValueError(
            "config_to_dict: camera.stray_light is an (H, W) array, which has no TOML form (array stray light "
            "is Python-only): describe it with StrayLight Gaussians ([[camera.stray_light]]) or a "
            "blur_env.stray.Ramp or Ring ([camera.stray_light_pattern]), or keep the array in Python (a "
            "Recording stores it as stray_light_image)",
            "camera.stray_light",
        )
    return out


def _disturbance_dict(spec) -> dict:
    d = make_disturbance(spec)
    kind = next(k for k, cls in _DISTURBANCES.items() if isinstance(d, cls))
    return {"kind": kind, **{f.name: _plain(getattr(d, f.name)) for f in dataclasses.fields(d)}}


# a tiny TOML writer for this schema --------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}
_INT64 = (-(2**63), 2**63 - 1)


def dumps_toml(data: Mapping) -> str:
    """Write a config dict as TOML: tables, arrays of tables, numbers, strings, bools and
    (nested) arrays of them; enough for :func:`config_to_dict`'s output, no more.

    Floats are written with Python's shortest round-trip ``repr`` (``tomllib`` reads back
    the same float; ``inf``, ``nan`` as TOML spells them); a table's plain keys come before
    its sub-tables, in the dict's order.

    Args:
        data: a mapping of str keys; values: mappings (tables), non-empty lists of mappings
            (arrays of tables), bools, ints (64-bit), floats, strings, lists of these.

    Returns:
        The TOML text, ending with a newline.

    Raises:
        InvalidInputError: a value TOML cannot hold here (None -- TOML has no null --, a
            date, an object; a list mixing tables and values; a key that is not a str).
        ValueError: an integer beyond 64 bits.
    """
    if not isinstance(data, Mapping):
        raise InvalidInputError(f"dumps_toml: data must be a mapping, got {data!r}")
    lines: list[str] = []
    _emit(data, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(value) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, Mapping) for v in value)


def _emit(table: Mapping, path: list[str], lines: list[str]) -> None:
    subtables = []
    for key, value in table.items():
        if not isinstance(key, str):
            raise InvalidInputError(f"dumps_toml: keys must be strings, got {key!r} in {'.'.join(path) or 'the top'}")
        if isinstance(value, Mapping) or _is_table_array(value):
            subtables.append((key, value))
        else:
            lines.append(f"{_key(key)} = {_value(value, [*path, key])}")
    for key, value in subtables:
        sub = [*path, key]
        header = ".".join(_key(k) for k in sub)
        if not isinstance(value, Mapping):  # an array of tables: one [[header]] per element
            for item in value:
                lines.extend(["", f"[[{header}]]"])
                _emit(item, sub, lines)
            continue
        if not _only_tables(value):  # a table of tables alone needs no header of its own
            lines.extend(["", f"[{header}]"])
        _emit(value, sub, lines)


def _only_tables(table: Mapping) -> bool:
    return bool(table) and all(isinstance(v, Mapping) or _is_table_array(v) for v in table.values())


def _key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _string(key)


def _string(text: str) -> str:
    out = []
    for ch in text:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(value, path: list[str]) -> str:
    where = ".".join(path)
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        if not _INT64[0] <= value <= _INT64[1]:
            raise ValueError(f"dumps_toml: {where} = {value} is beyond TOML's 64-bit integers")
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))  # shortest round trip; inf, -inf and nan are TOML's spellings too
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        if any(isinstance(v, Mapping) for v in value):
            raise InvalidInputError(f"dumps_toml: {where} mixes tables and values in one array")
        return "[" + ", ".join(_value(v, path) for v in value) + "]"
    hint = ""
    if value is None:
        hint = " (TOML has no null: leave the key out, or write false where docs/config.md says so)"
    raise InvalidInputError(f"dumps_toml: {where} = {value!r} has no TOML form{hint}")
