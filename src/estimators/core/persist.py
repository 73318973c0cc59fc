"""Save and load estimators and controllers, configuration and state, in a safe, versioned file.

A state file (docs/persist.md) is a zip archive that numpy reads as an ``.npz``: one member
``header.json`` (UTF-8 JSON) and the arrays ``a0.npy``, ``a1.npy``, ... (``.npy`` format,
never of Python objects). The header holds the format's name (``"blur-env-state"``) and
version (:data:`VERSION`), the blur-env version that wrote it, the saved object's class and
the object itself as a tree of nodes: JSON's own values for ``None``, bools, ints, strings
and finite floats, and ``{"type": ...}`` objects for everything else, an array by the
index of its member. Loading never runs code from the file (nothing is unpickled): it
rebuilds only the node types below, and objects only of the project's own classes.

What is encoded, recursively and without per-class code:

- containers: lists, tuples, dicts (any keys, in order), sets and frozensets (in their
  iteration order), deques, ``OrderedDict``; ``slice``, ``range``, complex numbers, bytes,
  non-finite floats (by their bits); the built-in value types (``float``) by name;
- numpy: arrays (a view keeps its aliasing: it is stored as its owner's memory, which is
  saved once; an array of Python objects element by element), scalars with their dtype,
  dtypes and scalar types, Generators (bit generator, its state and seed sequence) and
  ``RandomState`` (with its cached Gaussian);
- objects of a class under the ``estimators`` and ``blur_env`` packages (the allow-list)
  by their instance attributes (``__dict__`` and ``__slots__``; a dataclass must hold all
  of its fields), rebuilt without calling ``__init__``; ``functools.cached_property``
  values are left out (recomputed on first use); an enum by its name, a named tuple by
  its items; a module-level class or function of those packages by its dotted path, a
  bound method by its object and name;
- explicitly, what those objects hold of other libraries: python-control's
  ``StateSpace`` and ``TransferFunction``, Gymnasium's spaces (``Box``, ``Discrete``,
  ``MultiBinary``, ``MultiDiscrete``, ``Dict``, ``Tuple``);
- the world: a Gymnasium env that is not itself one of the project's wrappers (the
  ``TipTiltMirrorEnv``, a ``TimeLimit`` around it) is not saved. A project wrapper
  (``FastStateObservation``) keeps its own state and its env is a placeholder that
  :func:`load` fills with its ``env=`` argument; its cached ``spec`` is dropped.

Anything else (a lambda, a file, a lock, another library's object) is refused on saving
with an :class:`~blur_env.errors.InvalidInputError` naming the attribute path
(``LQRPolicy.estimator.callback``). Objects referenced twice stay one object (an
estimator shared by a policy and its wrapper), cycles included.

Loading checks the format name and version, the classes (importable under the allow-list,
``__module__`` and name as saved, a class and not anything else), every node's shape, and
refuses a bad, foreign or future file with :class:`StateFileError` naming the field (a
header key, a node's path ``root.estimator.x_post``, an archive member). Saving writes
atomically (:func:`blur_env.files.atomic_write`): a reader sees the old file or the
complete new one, and a target that is not a regular file (a directory, FIFO, device) is
refused before anything is written.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import functools
import importlib
import io
import json
import math
import os
import re
import struct
import types
import warnings
import zipfile
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.files import atomic_write, open_regular
from blur_env.version import __version__ as _BLUR_ENV_VERSION

__all__ = [
    "ALLOWED_PACKAGES",
    "FORMAT",
    "MAX_STATE_BYTES",
    "Persistent",
    "StateFileError",
    "StateVersionWarning",
    "VERSION",
    "decode",
    "dumps",
    "encode",
    "load",
    "loads",
    "save",
]

#: The format's name, the header's ``"format"``.
FORMAT = "blur-env-state"
#: The format's version, the header's ``"version"``; a reader reads files of this version or older.
VERSION = 1
#: The packages whose classes a file may name (and a load rebuilds).
ALLOWED_PACKAGES = ("estimators", "blur_env")
#: The most bytes a state file's members may hold uncompressed, together (1 GiB).
MAX_STATE_BYTES = 2**30
#: The deepest nesting of nodes saved or loaded (deeper: refused, never a RecursionError).
MAX_DEPTH = 200
_HEADER = "header.json"
_MEMBER = re.compile(r"a(0|[1-9][0-9]{0,8})\.npy\Z")
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_MODULE = re.compile(rf"{_IDENT}(\.{_IDENT})*\Z")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed: one object, one file, byte for byte
# the attributes gymnasium's Wrapper keeps that are a cache of the env's (rebuilt on use)
_WRAPPER_CACHES = ("_cached_spec",)


class StateFileError(InvalidValueError):
    """A state file (or header) that :func:`load` refuses: not a state file, foreign, of a
    future version, corrupt, or naming a class outside the allow-list. ``field`` names what
    is wrong: a header key (``"version"``), a node's path (``"root.estimator.x_post"``) or an
    archive member (``"a3.npy"``)."""


class StateVersionWarning(UserWarning):
    """A state file written by another blur-env version: its classes' attributes may differ."""


# encoding ----------------------------------------------------------------------------------------
def _allowed_module(module: str) -> bool:
    return module.split(".", 1)[0] in ALLOWED_PACKAGES


def _class_path(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _cached_names(cls: type) -> set[str]:
    """The names of ``cls``'s ``functools.cached_property`` attributes (left out of a save)."""
    return {name for klass in cls.__mro__ for name, value in vars(klass).items()
            if isinstance(value, functools.cached_property)}


def _slot_names(cls: type) -> list[str]:
    """The instance slots of ``cls`` and its bases (names as stored: private ones mangled)."""
    names = []
    for klass in cls.__mro__:
        slots = vars(klass).get("__slots__", ())
        for s in (slots,) if isinstance(slots, str) else slots:
            if s in ("__dict__", "__weakref__"):
                continue
            if s.startswith("__") and not s.endswith("__"):
                s = f"_{klass.__name__.lstrip('_')}{s}"
            names.append(s)
    return names


def _float(x: float):
    """A float as JSON holds it: itself when finite, else a node with its bits (a NaN's
    payload and sign too) and, for the reader, its ``repr``."""
    if math.isfinite(x):
        return x
    return {"type": "float", "value": repr(x), "bits": struct.pack("<d", x).hex()}


class _Encoder:
    """One save's walk over the object graph: the nodes, the arrays and the objects seen."""

    def __init__(self) -> None:
        self.arrays: list[np.ndarray] = []
        self.memo: dict[int, tuple[int, Any]] = {}  # id(obj) -> (node id, obj: kept alive)
        self.next_id = 0

    def fail(self, path: str, what: str) -> None:
        raise InvalidInputError(f"{path}: {what}; a state file holds the project's objects, numpy arrays, "
                                "scalars and containers only (docs/persist.md)", path)

    def remember(self, obj: Any) -> dict:
        node_id = self.next_id
        self.next_id += 1
        self.memo[id(obj)] = (node_id, obj)
        return {"id": node_id}

    def encode(self, obj: Any, path: str, depth: int = 0):
        if depth > MAX_DEPTH:
            self.fail(path, f"nested more than {MAX_DEPTH} levels deep")
        t = type(obj)
        if obj is None or t in (bool, int, str):
            return obj
        if t is float:
            return _float(obj)
        seen = self.memo.get(id(obj))
        if seen is not None:
            return {"type": "ref", "id": seen[0]}
        for test, method in self._DISPATCH:
            if test(obj):
                return method(self, obj, path, depth + 1)
        self.fail(path, f"an object of class {_class_path(t)} cannot be saved")

    # containers
    def _sequence(self, obj, path, depth):
        kind = {list: "list", tuple: "tuple", set: "set", frozenset: "frozenset"}[type(obj)]
        node = {"type": kind}
        if kind != "tuple":
            node.update(self.remember(obj))
        # a set's items in its own iteration order, which a set rebuilt from them keeps
        node["items"] = [self.encode(v, f"{path}[{i}]", depth) for i, v in enumerate(obj)]
        return node

    def _dict(self, obj, path, depth):
        node = {"type": "ordered_dict" if type(obj) is collections.OrderedDict else "dict", **self.remember(obj)}
        node["items"] = [[self.encode(k, f"{path}.<key {k!r}>", depth), self.encode(v, f"{path}[{k!r}]", depth)]
                         for k, v in obj.items()]
        return node

    def _deque(self, obj, path, depth):
        node = {"type": "deque", **self.remember(obj), "maxlen": obj.maxlen}
        node["items"] = [self.encode(v, f"{path}[{i}]", depth) for i, v in enumerate(obj)]
        return node

    def _simple(self, obj, path, depth):
        if isinstance(obj, slice):
            return {"type": "slice", "items": [self.encode(v, path, depth) for v in (obj.start, obj.stop, obj.step)]}
        if isinstance(obj, range):
            return {"type": "range", "items": [obj.start, obj.stop, obj.step]}
        if isinstance(obj, complex):
            return {"type": "complex", "items": [_float(obj.real), _float(obj.imag)]}
        if isinstance(obj, float):  # a float subclass of the allow-list is an object; others refused
            self.fail(path, f"a float of class {_class_path(type(obj))} cannot be saved")
        return {"type": "bytes", "array": self._store(np.frombuffer(bytes(obj), np.uint8).copy())}

    # numpy
    def _store(self, arr: np.ndarray) -> int:
        self.arrays.append(arr)
        return len(self.arrays) - 1

    def _ndarray(self, arr, path, depth):
        if type(arr) is not np.ndarray:
            self.fail(path, f"an array of class {_class_path(type(arr))} (only plain numpy arrays) cannot be saved")
        if arr.dtype.hasobject:
            if arr.dtype != np.dtype(object):
                self.fail(path, f"a structured array of dtype {arr.dtype} holding Python objects cannot be saved")
            # element by element, each by its own node (a filter's placeholder of Nones)
            node = {"type": "object_array", **self.remember(arr), "shape": list(arr.shape)}
            node["items"] = [self.encode(v, f"{path}.flat[{i}]", depth) for i, v in enumerate(arr.ravel().tolist())]
            return node
        owner = arr
        while isinstance(owner.base, np.ndarray):
            owner = owner.base
        whole = owner.flags.c_contiguous or owner.flags.f_contiguous
        if owner is arr or not whole:  # an owner of its memory (or a view whose owner cannot be shared)
            node = {"type": "ndarray", **self.remember(arr), "array": self._store(arr)}
            if not arr.flags.writeable:
                node["writeable"] = False
            return node
        of = self.encode(owner, f"{path}.base", depth)
        offset = arr.__array_interface__["data"][0] - owner.__array_interface__["data"][0]
        node = {"type": "view", **self.remember(arr), "of": of, "offset": int(offset), "dtype": arr.dtype.str,
                "shape": list(arr.shape), "strides": list(arr.strides)}
        if arr.dtype.fields is not None or arr.dtype.subdtype is not None:
            node["dtype"] = {"descr": self.encode(arr.dtype.descr, path, depth)}
        if not arr.flags.writeable:
            node["writeable"] = False
        return node

    def _scalar(self, obj, path, depth):
        dtype = obj.dtype
        if dtype.kind == "b":
            return {"type": "scalar", "dtype": dtype.str, "value": bool(obj)}
        if dtype.kind in "iu":
            return {"type": "scalar", "dtype": dtype.str, "value": int(obj)}
        if dtype.kind == "f" and dtype.itemsize <= 8 and np.isfinite(obj):
            return {"type": "scalar", "dtype": dtype.str, "value": float(obj)}
        if dtype.hasobject:
            self.fail(path, "a numpy object scalar cannot be saved")
        return {"type": "scalar", "dtype": dtype.str, "array": self._store(np.array(obj))}

    def _dtype(self, obj, path, depth):
        if obj.fields is not None or obj.hasobject:
            return {"type": "dtype", "descr": self.encode(obj.descr, path, depth)}
        return {"type": "dtype", "str": obj.str}

    def _generator(self, obj, path, depth):
        bits = obj.bit_generator if isinstance(obj, np.random.Generator) else obj._bit_generator
        name = type(bits).__name__
        if getattr(np.random, name, None) is not type(bits):
            self.fail(path, f"a random generator on the bit generator {_class_path(type(bits))} cannot be saved")
        # a RandomState's state holds its cached Gaussian too (get_state), a Generator's is its bits'
        state = bits.state if isinstance(obj, np.random.Generator) else obj.get_state(legacy=False)
        node = {"type": "generator" if isinstance(obj, np.random.Generator) else "random_state",
                **self.remember(obj), "bit_generator": name, "state": self.encode(state, f"{path}.state", depth)}
        seq = getattr(bits, "seed_seq", None)
        if type(seq) is np.random.SeedSequence:
            node["seed_seq"] = self._seed_sequence(seq, f"{path}.bit_generator.seed_seq", depth)
        return node

    def _seed_sequence(self, seq, path, depth):
        return {"type": "seed_sequence", "entropy": self.encode(seq.entropy, path, depth),
                "spawn_key": list(seq.spawn_key), "pool_size": seq.pool_size,
                "n_children_spawned": seq.n_children_spawned}

    # the project's objects
    def _object(self, obj, path, depth):
        cls = type(obj)
        if not _allowed_module(cls.__module__) or "<locals>" in cls.__qualname__:
            self.fail(path, f"an object of class {_class_path(cls)} cannot be saved (only classes of the "
                            f"{' and '.join(ALLOWED_PACKAGES)} packages, defined at a module's top level)")
        if isinstance(obj, enum.Enum):
            return {"type": "enum", "class": _class_path(cls), "name": obj.name}
        if isinstance(obj, tuple):  # a named tuple
            if not hasattr(cls, "_fields"):
                self.fail(path, f"a tuple of class {_class_path(cls)} cannot be saved")
            return {"type": "namedtuple", "class": _class_path(cls),
                    "items": [self.encode(v, f"{path}.{f}", depth) for f, v in zip(cls._fields, obj)]}
        if isinstance(obj, (list, dict, set, int, float, str, bytes, np.ndarray)):
            self.fail(path, f"an object of class {_class_path(cls)} (a subclass of a built-in type) cannot be saved")
        gym = _gymnasium()
        node = {"type": "object", "class": _class_path(cls), **self.remember(obj)}
        attrs = dict(vars(obj)) if hasattr(obj, "__dict__") else {}
        for name in _slot_names(cls):
            if hasattr(obj, name):
                attrs[name] = getattr(obj, name)
        for name in _cached_names(cls):
            attrs.pop(name, None)
        if gym is not None and isinstance(obj, _wrapper_classes(gym)):
            for name in _WRAPPER_CACHES:
                attrs.pop(name, None)
            node["type"] = "wrapper"
        short = path if path != "root" else cls.__name__
        state = {}
        for name, value in attrs.items():
            if not isinstance(name, str) or not re.fullmatch(_IDENT, name) or name.startswith("__"):
                self.fail(path, f"an attribute named {name!r:.80} (not a plain attribute name) cannot be saved")
            state[name] = self.encode(value, f"{short}.{name}", depth)
        node["state"] = state
        return node

    def _reference(self, obj, path, depth):
        """A module-level class or function of the allow-list, by its dotted path; a built-in
        value type (``float``) or numpy scalar type (``np.float32``) by its name or dtype."""
        if obj in _BUILTIN_TYPES.values():
            return {"type": "class", "path": f"builtins:{obj.__name__}"}
        if isinstance(obj, type) and issubclass(obj, np.generic) and not np.dtype(obj).hasobject:
            return {"type": "scalar_type", "dtype": np.dtype(obj).str}
        module, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", "")
        if not (isinstance(module, str) and _allowed_module(module)) or "<" in qual:
            self.fail(path, f"the {'class' if isinstance(obj, type) else 'function'} {module}:{qual} cannot be "
                            f"saved (only module-level ones of the {' and '.join(ALLOWED_PACKAGES)} packages)")
        try:
            found = _lookup(module, qual)
        except (ImportError, AttributeError):
            found = None
        if found is not obj:
            self.fail(path, f"{module}:{qual} is not reachable by its name, so cannot be saved")
        return {"type": "class" if isinstance(obj, type) else "function", "path": f"{module}:{qual}"}

    def _method(self, obj, path, depth):
        return {"type": "method", "self": self.encode(obj.__self__, f"{path}.__self__", depth),
                "name": obj.__func__.__name__}

    # other libraries' objects the project's hold
    def _env(self, obj, path, depth):
        base = getattr(obj, "unwrapped", obj)
        return {"type": "env", "class": _class_path(type(base))}

    def _space(self, obj, path, depth):
        name = type(obj).__name__
        node = {"type": "space", "space": name, **self.remember(obj)}
        if name == "Box":
            node.update(low=self.encode(obj.low, f"{path}.low", depth),
                        high=self.encode(obj.high, f"{path}.high", depth))
        elif name == "Discrete":
            node.update(n=int(obj.n), start=int(obj.start))
        elif name in ("MultiBinary", "MultiDiscrete"):
            node.update(n=self.encode(obj.n if name == "MultiBinary" else obj.nvec, f"{path}.n", depth))
            if name == "MultiDiscrete":
                node["start"] = self.encode(obj.start, f"{path}.start", depth)
        elif name == "Dict":
            node["spaces"] = self.encode(dict(obj.spaces), f"{path}.spaces", depth)
        elif name == "Tuple":
            node["spaces"] = self.encode(list(obj.spaces), f"{path}.spaces", depth)
        node["dtype"] = None if obj.dtype is None else self.encode(np.dtype(obj.dtype), path, depth)
        rng = obj._np_random
        node["np_random"] = None if rng is None else self.encode(rng, f"{path}.np_random", depth)
        return node

    def _lti(self, obj, path, depth):
        node = {"type": "lti", "system": type(obj).__name__, **self.remember(obj),
                "dt": self.encode(obj.dt, f"{path}.dt", depth), "name": obj.name,
                "inputs": list(obj.input_labels), "outputs": list(obj.output_labels)}
        if type(obj).__name__ == "StateSpace":
            node["matrices"] = self.encode([np.array(m) for m in (obj.A, obj.B, obj.C, obj.D)], f"{path}.ABCD", depth)
            node["states"] = list(obj.state_labels)
        else:
            node["num"] = self.encode([[np.array(p) for p in row] for row in obj.num_array], f"{path}.num", depth)
            node["den"] = self.encode([[np.array(p) for p in row] for row in obj.den_array], f"{path}.den", depth)
        return node

    _DISPATCH: tuple = ()


#: The built-in types a file may name (as ``"builtins:float"``): value types, never callables
#: with effects.
_BUILTIN_TYPES = {t.__name__: t for t in (bool, int, float, complex, str, bytes, list, tuple, dict, set, frozenset,
                                          slice, range, type(None))}


def _gymnasium():
    try:
        import gymnasium
    except ImportError:  # pragma: no cover - a core dependency of blur_env
        return None
    return gymnasium


def _wrapper_classes(gym) -> tuple[type, ...]:
    return (gym.Wrapper, gym.vector.VectorWrapper)


def _is_env(obj) -> bool:
    """A Gymnasium env or vector env that is not one of the project's wrappers: the world,
    never saved."""
    gym = _gymnasium()
    if gym is None or not isinstance(obj, (gym.Env, gym.vector.VectorEnv)):
        return False
    return not (isinstance(obj, _wrapper_classes(gym)) and _allowed_module(type(obj).__module__))


def _is_space(obj) -> bool:
    return type(obj).__module__.startswith("gymnasium.spaces") and type(obj).__name__ in (
        "Box", "Discrete", "MultiBinary", "MultiDiscrete", "Dict", "Tuple")


def _is_lti(obj) -> bool:
    return type(obj).__module__.split(".", 1)[0] == "control" and type(obj).__name__ in (
        "StateSpace", "TransferFunction")


_Encoder._DISPATCH = (
    (lambda o: type(o) in (list, tuple, set, frozenset), _Encoder._sequence),
    (lambda o: type(o) in (dict, collections.OrderedDict), _Encoder._dict),
    (lambda o: type(o) is collections.deque, _Encoder._deque),
    (lambda o: type(o) in (slice, range, complex, bytes, bytearray), _Encoder._simple),
    (lambda o: isinstance(o, np.ndarray), _Encoder._ndarray),
    (lambda o: isinstance(o, np.generic), _Encoder._scalar),
    (lambda o: isinstance(o, np.dtype), _Encoder._dtype),
    (lambda o: type(o) in (np.random.Generator, np.random.RandomState), _Encoder._generator),
    (lambda o: type(o) is np.random.SeedSequence, lambda self, o, p, d: self._seed_sequence(o, p, d)),
    (lambda o: isinstance(o, (type, types.FunctionType)), _Encoder._reference),
    (lambda o: isinstance(o, types.MethodType), _Encoder._method),
    (_is_env, _Encoder._env),
    (_is_space, _Encoder._space),
    (_is_lti, _Encoder._lti),
    (lambda o: True, _Encoder._object),
)


def encode(obj: Any) -> tuple[dict, list[np.ndarray]]:
    """``obj``'s header and arrays, the content of its state file (the module docstring).

    Args:
        obj: an estimator, a controller, a wrapper, or any value of the encoded kinds.

    Returns:
        ``(header, arrays)``: the header (a JSON-able dict with ``format``, ``version``,
        ``blur_env``, ``class`` and ``root``) and the arrays its nodes index.

    Raises:
        InvalidInputError: something in ``obj`` cannot be saved; ``field`` (and the message)
            names its attribute path.
    """
    if _is_env(obj):
        raise InvalidInputError("root: an env is not saved (it is the world the loop runs in); save the policy, "
                                "the estimator or the project's wrapper of the env", "root")
    enc = _Encoder()
    try:
        root = enc.encode(obj, "root")
    except RecursionError:  # pragma: no cover - MAX_DEPTH is met first under Python's default limit
        raise InvalidInputError(f"root: nested too deeply to be saved (more than {MAX_DEPTH} levels)",
                                "root") from None
    header = {"format": FORMAT, "version": VERSION, "blur_env": _BLUR_ENV_VERSION,
              "class": _class_path(type(obj)), "arrays": len(enc.arrays),
              "root": root}
    return header, enc.arrays


def _member(write: Callable[[io.BufferedIOBase], None]) -> bytes:
    buf = io.BytesIO()
    write(buf)
    return buf.getvalue()


def dumps(obj: Any) -> bytes:
    """``obj``'s state file as bytes (what :func:`save` writes).

    Raises:
        InvalidInputError: as :func:`encode`.
    """
    header, arrays = encode(obj)
    text = json.dumps(header, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr(zipfile.ZipInfo(_HEADER, _ZIP_TIME), text.encode("utf-8"), zipfile.ZIP_DEFLATED)
        for i, arr in enumerate(arrays):
            data = _member(lambda f, a=arr: np.lib.format.write_array(f, a, allow_pickle=False))
            z.writestr(zipfile.ZipInfo(f"a{i}.npy", _ZIP_TIME), data, zipfile.ZIP_DEFLATED)
    return buf.getvalue()


def save(obj: Any, path: str | os.PathLike) -> None:
    """Save ``obj`` (an estimator, a controller, a wrapper, or a tuple/dict of them sharing
    parts) to the state file ``path`` (docs/persist.md), atomically.

    Args:
        obj: what to save, mid-run included: :func:`load` gives an object that goes on bit
            for bit as ``obj`` would.
        path: the file (``.npz`` by convention); replaced atomically when it exists.

    Raises:
        InvalidInputError: something in ``obj`` cannot be saved (``field``: its attribute path).
        OSError: ``path`` cannot be written, or exists and is not a regular file (nothing is
            then written).
    """
    data = dumps(obj)
    atomic_write(path, lambda f: f.write(data))


# decoding ----------------------------------------------------------------------------------------
def _bad(field: str, what: str) -> StateFileError:
    return StateFileError(f"{field}: {what}", field)


def _lookup(module: str, qual: str):
    """The attribute ``qual`` (dotted) of the module ``module``, imported."""
    found = importlib.import_module(module)
    for part in qual.split("."):
        found = getattr(found, part)
    return found


def _resolve(path: Any, field: str, kind: str = "class"):
    """The class (or function) a file names as ``"module:qualname"``, under the allow-list."""
    if not isinstance(path, str) or path.count(":") != 1:
        raise _bad(field, f"a {kind} path must be 'module:name', got {path!r}")
    module, qual = path.split(":")
    if not (_MODULE.match(module) and _MODULE.match(qual)) or "__" in path:
        # no dunder part: importing a package's __main__ would run its command
        raise _bad(field, f"{path!r:.120} is not a {kind} path")
    if not _allowed_module(module):
        raise _bad(field, f"{path!r} is outside the packages a state file may name "
                          f"({', '.join(ALLOWED_PACKAGES)}): refused")
    try:
        found = _lookup(module, qual)
    except (ImportError, AttributeError) as exc:
        raise _bad(field, f"{path!r} does not exist in this blur-env ({type(exc).__name__}: {exc})") from None
    ok = isinstance(found, type) if kind == "class" else isinstance(found, types.FunctionType)
    if not ok or getattr(found, "__module__", None) != module or getattr(found, "__qualname__", None) != qual:
        raise _bad(field, f"{path!r} is not a {kind} defined under that name: refused")
    return found


class _Decoder:
    """One load's rebuild of the nodes."""

    def __init__(self, arrays: Callable[[int, str], np.ndarray], count: int, env) -> None:
        self.array, self.count, self.env = arrays, count, env
        self.memo: dict[int, Any] = {}
        self.read_only: list[np.ndarray] = []

    def keep(self, node: dict, obj, field: str):
        node_id = node.get("id")
        if type(node_id) is not int or node_id in self.memo:
            raise _bad(f"{field}.id", f"a node id must be a new integer, got {node_id!r}")
        self.memo[node_id] = obj
        return obj

    def get(self, node: dict, key: str, field: str, types_=None):
        if key not in node:
            raise _bad(f"{field}.{key}", f"missing in a {node.get('type')!r} node")
        value = node[key]
        if types_ is not None and not isinstance(value, types_) or isinstance(value, bool) and types_ is int:
            raise _bad(f"{field}.{key}", f"must be {getattr(types_, '__name__', types_)}, got {value!r}")
        return value

    def decode(self, node, field: str, depth: int = 0):
        if depth > MAX_DEPTH:
            raise _bad(field, f"nested more than {MAX_DEPTH} levels deep")
        if node is None or type(node) in (bool, int, str, float):
            return node
        if type(node) is not dict:
            raise _bad(field, f"a node must be a JSON value or an object with a 'type', got {node!r:.80}")
        kind = node.get("type")
        method = self._TYPES.get(kind) if isinstance(kind, str) else None
        if method is None:
            raise _bad(f"{field}.type", f"unknown node type {kind!r:.80}")
        try:
            return method(self, node, field, depth + 1)
        except StateFileError:
            raise
        except (TypeError, ValueError, KeyError, IndexError, OverflowError, AttributeError) as exc:
            raise _bad(field, f"a bad {kind!r} node ({type(exc).__name__}: {exc})") from None

    def items(self, node, field, depth) -> list:
        items = self.get(node, "items", field, list)
        return [self.decode(v, f"{field}[{i}]", depth) for i, v in enumerate(items)]

    def _ref(self, node, field, depth):
        node_id = self.get(node, "id", field, int)
        if node_id not in self.memo:
            raise _bad(f"{field}.id", f"a reference to node {node_id}, which comes later or does not exist")
        return self.memo[node_id]

    def _float(self, node, field, depth):
        bits = self.get(node, "bits", field, str)
        if not re.fullmatch(r"[0-9a-f]{16}", bits):
            raise _bad(f"{field}.bits", f"must be 16 hex digits (a little-endian float64), got {bits!r:.80}")
        return struct.unpack("<d", bytes.fromhex(bits))[0]

    def _list(self, node, field, depth):
        out = self.keep(node, [], field)
        out.extend(self.items(node, field, depth))
        return out

    def _tuple(self, node, field, depth):
        return tuple(self.items(node, field, depth))

    def _set(self, node, field, depth):
        if node["type"] == "frozenset":
            return self.keep(node, frozenset(self.items(node, field, depth)), field)
        out = self.keep(node, set(), field)
        out.update(self.items(node, field, depth))
        return out

    def _dict(self, node, field, depth):
        out = self.keep(node, {} if node["type"] == "dict" else collections.OrderedDict(), field)
        for i, pair in enumerate(self.get(node, "items", field, list)):
            if not (isinstance(pair, list) and len(pair) == 2):
                raise _bad(f"{field}.items[{i}]", f"a dict item must be [key, value], got {pair!r:.80}")
            key = self.decode(pair[0], f"{field}.<key {i}>", depth)
            out[key] = self.decode(pair[1], f"{field}[{key!r}]", depth)
        return out

    def _deque(self, node, field, depth):
        maxlen = node.get("maxlen")
        if maxlen is not None and (type(maxlen) is not int or maxlen < 0):
            raise _bad(f"{field}.maxlen", f"must be None or an integer >= 0, got {maxlen!r}")
        out = self.keep(node, collections.deque(maxlen=maxlen), field)
        out.extend(self.items(node, field, depth))
        return out

    def _simple(self, node, field, depth):
        kind = node["type"]
        if kind == "bytes":
            return self.stored(node, field).astype(np.uint8).tobytes()
        items = self.items(node, field, depth)
        if kind == "complex":
            return complex(*items)
        return (slice if kind == "slice" else range)(*items)

    def stored(self, node, field) -> np.ndarray:
        index = self.get(node, "array", field, int)
        if not 0 <= index < self.count:
            raise _bad(f"{field}.array", f"array {index} is not in the file (it holds {self.count})")
        arr = self.array(index, field)
        if type(arr) is not np.ndarray or arr.dtype.hasobject:
            raise _bad(f"{field}.array", f"array {index} is not a numeric numpy array")
        # an array of its own memory, writable (a reader's may be a read-only view of a buffer)
        return arr if arr.base is None and arr.flags.writeable else np.array(arr, copy=True, order="K")

    def _ndarray(self, node, field, depth):
        arr = self.keep(node, self.stored(node, field), field)
        if node.get("writeable", True) is False:
            self.read_only.append(arr)
        return arr

    def _object_array(self, node, field, depth):
        shape = tuple(self.get(node, "shape", field, list))
        if not all(type(n) is int and n >= 0 for n in shape) or math.prod(shape) != len(node.get("items", ())):
            raise _bad(f"{field}.shape", f"{shape} does not hold the node's {len(node.get('items', ()))} items")
        arr = self.keep(node, np.empty(shape, dtype=object), field)
        items = self.items(node, field, depth)
        arr.ravel()[:] = items if items else arr.ravel()
        return arr

    def _view(self, node, field, depth):
        owner = self.decode(self.get(node, "of", field), f"{field}.of", depth)
        if type(owner) is not np.ndarray:
            raise _bad(f"{field}.of", "a view's base must be an array")
        raw = self.get(node, "dtype", field)
        dtype = np.dtype(raw if isinstance(raw, str) else _descr(self.decode(raw["descr"], field, depth)))
        if dtype.hasobject:
            raise _bad(f"{field}.dtype", "an object dtype is refused")
        shape = tuple(self.get(node, "shape", field, list))
        strides = tuple(self.get(node, "strides", field, list))
        offset = self.get(node, "offset", field, int)
        try:
            arr = np.ndarray(shape, dtype, buffer=owner, offset=offset, strides=strides)
        except (TypeError, ValueError) as exc:
            raise _bad(field, f"a view outside its base ({exc})") from None
        if node.get("writeable", True) is False:
            self.read_only.append(arr)
        return self.keep(node, arr, field)

    def _scalar(self, node, field, depth):
        dtype = np.dtype(self.get(node, "dtype", field, str))
        if dtype.hasobject:
            raise _bad(f"{field}.dtype", "an object dtype is refused")
        if "array" in node:
            return self.stored(node, field).astype(dtype)[()]
        value = self.decode(self.get(node, "value", field), f"{field}.value", depth)
        if type(value) not in (bool, int, float):
            raise _bad(f"{field}.value", f"a scalar's value must be a number, got {value!r:.80}")
        return np.array(value, dtype=dtype)[()]

    def _dtype(self, node, field, depth):
        if "str" in node:
            out = np.dtype(self.get(node, "str", field, str))
        else:
            out = np.dtype(_descr(self.decode(self.get(node, "descr", field), field, depth)))
        if out.hasobject:
            raise _bad(field, "an object dtype is refused")
        return out

    def _generator(self, node, field, depth):
        name = self.get(node, "bit_generator", field, str)
        cls = getattr(np.random, name, None)
        if not (isinstance(cls, type) and issubclass(cls, np.random.BitGenerator)):
            raise _bad(f"{field}.bit_generator", f"{name!r} is not one of numpy's bit generators")
        seq = node.get("seed_seq")
        bits = cls(None if seq is None else self.decode(seq, f"{field}.seed_seq", depth))
        state = self.decode(self.get(node, "state", field), f"{field}.state", depth)
        if node["type"] == "generator":
            bits.state = state
            return self.keep(node, np.random.Generator(bits), field)
        out = np.random.RandomState(bits)
        out.set_state(state)
        return self.keep(node, out, field)

    def _seed_sequence(self, node, field, depth):
        entropy = self.decode(self.get(node, "entropy", field), f"{field}.entropy", depth)
        return np.random.SeedSequence(entropy, spawn_key=tuple(self.get(node, "spawn_key", field, list)),
                                      pool_size=self.get(node, "pool_size", field, int),
                                      n_children_spawned=self.get(node, "n_children_spawned", field, int))

    def _reference(self, node, field, depth):
        kind, path = node["type"], self.get(node, "path", field, str)
        if kind == "class" and path.startswith("builtins:"):
            if path[len("builtins:"):] not in _BUILTIN_TYPES:
                raise _bad(f"{field}.path", f"{path!r:.80} is not one of the built-in types a file may name")
            return _BUILTIN_TYPES[path[len("builtins:"):]]
        return _resolve(path, f"{field}.path", kind)

    def _scalar_type(self, node, field, depth):
        dtype = np.dtype(self.get(node, "dtype", field, str))
        if dtype.hasobject:
            raise _bad(f"{field}.dtype", "an object dtype is refused")
        return dtype.type

    def _method(self, node, field, depth):
        owner = self.decode(self.get(node, "self", field), f"{field}.self", depth)
        name = self.get(node, "name", field, str)
        if not re.fullmatch(_IDENT, name) or name.startswith("__"):
            raise _bad(f"{field}.name", f"{name!r:.80} is not a method's name")
        method = getattr(owner, name, None)
        if not isinstance(method, types.MethodType) or method.__self__ is not owner:
            raise _bad(f"{field}.name", f"{name!r} is not a method of {type(owner).__name__}")
        return method

    def _enum(self, node, field, depth):
        cls = _resolve(self.get(node, "class", field, str), f"{field}.class")
        if not issubclass(cls, enum.Enum):
            raise _bad(f"{field}.class", f"{cls.__qualname__} is not an enum")
        name = self.get(node, "name", field, str)
        if name not in cls.__members__:
            raise _bad(f"{field}.name", f"{cls.__qualname__} has no member {name!r}")
        return cls[name]

    def _namedtuple(self, node, field, depth):
        cls = _resolve(self.get(node, "class", field, str), f"{field}.class")
        if not (issubclass(cls, tuple) and hasattr(cls, "_make")):
            raise _bad(f"{field}.class", f"{cls.__qualname__} is not a named tuple")
        return cls._make(self.items(node, field, depth))

    def _object(self, node, field, depth):
        cls = _resolve(self.get(node, "class", field, str), f"{field}.class")
        if issubclass(cls, (tuple, list, dict, set, int, float, str, bytes, np.ndarray, enum.Enum, BaseException)):
            raise _bad(f"{field}.class", f"{cls.__qualname__} is not rebuilt from attributes")
        gym = _gymnasium()
        is_wrapper = gym is not None and issubclass(cls, _wrapper_classes(gym))
        if is_wrapper != (node["type"] == "wrapper"):
            raise _bad(f"{field}.type", f"{cls.__qualname__} is {'' if is_wrapper else 'not '}a gymnasium wrapper")
        obj = self.keep(node, cls.__new__(cls), field)
        state = self.get(node, "state", field, dict)
        slots = set(_slot_names(cls))
        for name in state:  # an attribute, never a dunder (``__class__`` would change the class)
            if not re.fullmatch(_IDENT, name) or name.startswith("__") or (
                    name not in slots and not hasattr(obj, "__dict__")):
                raise _bad(f"{field}.{name:.80}", f"{name!r:.80} is not an attribute a {cls.__qualname__} can hold")
        values = {name: self.decode(v, f"{field}.{name}", depth) for name, v in state.items()}
        if dataclasses.is_dataclass(cls):
            missing = [f.name for f in dataclasses.fields(cls) if f.name not in values]
            if missing:
                raise _bad(f"{field}.{missing[0]}", f"the file's {cls.__qualname__} lacks its field {missing[0]!r} "
                                                    "(saved by another version of the class?)")
        for name, value in values.items():
            if name in slots or not hasattr(obj, "__dict__"):
                object.__setattr__(obj, name, value)
            else:
                obj.__dict__[name] = value
        if is_wrapper and issubclass(cls, gym.Wrapper):
            for name in _WRAPPER_CACHES:
                obj.__dict__.setdefault(name, None)
        return obj

    def _env(self, node, field, depth):
        gym = _gymnasium()
        if self.env is None or not isinstance(self.env, (gym.Env, gym.vector.VectorEnv)):
            raise _bad(field, "the file holds a wrapper of an env, which is not saved: load(path, env=...) "
                              "with the env it is to wrap")
        cls = self.get(node, "class", field, str)
        base = getattr(self.env, "unwrapped", self.env)
        if _class_path(type(base)) != cls:
            raise _bad(f"{field}.class", f"the saved wrapper wrapped a {cls}, env= is a {_class_path(type(base))}")
        return self.env

    def _space(self, node, field, depth):
        from gymnasium import spaces

        name = self.get(node, "space", field, str)
        dtype = self.decode(node.get("dtype"), f"{field}.dtype", depth)
        if name == "Box":
            low = self.decode(self.get(node, "low", field), f"{field}.low", depth)
            high = self.decode(self.get(node, "high", field), f"{field}.high", depth)
            space = spaces.Box(low, high, shape=np.shape(low), dtype=dtype)
        elif name == "Discrete":
            space = spaces.Discrete(self.get(node, "n", field, int), start=self.get(node, "start", field, int))
        elif name == "MultiBinary":
            space = spaces.MultiBinary(self.decode(self.get(node, "n", field), f"{field}.n", depth))
        elif name == "MultiDiscrete":
            space = spaces.MultiDiscrete(self.decode(self.get(node, "n", field), f"{field}.n", depth), dtype=dtype,
                                         start=self.decode(self.get(node, "start", field), f"{field}.start", depth))
        elif name in ("Dict", "Tuple"):
            parts = self.decode(self.get(node, "spaces", field), f"{field}.spaces", depth)
            space = spaces.Dict(parts) if name == "Dict" else spaces.Tuple(parts)
        else:
            raise _bad(f"{field}.space", f"unknown space {name!r}")
        self.keep(node, space, field)
        rng = node.get("np_random")
        space._np_random = None if rng is None else self.decode(rng, f"{field}.np_random", depth)
        return space

    def _lti(self, node, field, depth):
        import control

        kind = self.get(node, "system", field, str)
        dt = self.decode(self.get(node, "dt", field), f"{field}.dt", depth)
        labels = dict(name=self.get(node, "name", field, str), inputs=self.get(node, "inputs", field, list),
                      outputs=self.get(node, "outputs", field, list))
        if kind == "StateSpace":
            mats = self.decode(self.get(node, "matrices", field), f"{field}.matrices", depth)
            system = control.ss(*mats, dt, states=self.get(node, "states", field, list), **labels)
        elif kind == "TransferFunction":
            num = self.decode(self.get(node, "num", field), f"{field}.num", depth)
            den = self.decode(self.get(node, "den", field), f"{field}.den", depth)
            system = control.tf(num, den, dt, **labels)
        else:
            raise _bad(f"{field}.system", f"unknown system {kind!r}")
        return self.keep(node, system, field)

    _TYPES: dict = {}


def _descr(descr):
    """A structured dtype's ``descr`` (lists from JSON) as numpy takes it (tuples)."""
    if isinstance(descr, str):
        return descr
    return [tuple(_descr(x) if isinstance(x, list) else x for x in item) for item in descr]


_Decoder._TYPES = {
    "ref": _Decoder._ref, "float": _Decoder._float, "list": _Decoder._list, "tuple": _Decoder._tuple,
    "set": _Decoder._set, "frozenset": _Decoder._set, "dict": _Decoder._dict, "ordered_dict": _Decoder._dict,
    "deque": _Decoder._deque, "slice": _Decoder._simple, "range": _Decoder._simple, "complex": _Decoder._simple,
    "bytes": _Decoder._simple, "ndarray": _Decoder._ndarray, "object_array": _Decoder._object_array,
    "view": _Decoder._view, "scalar": _Decoder._scalar,
    "dtype": _Decoder._dtype, "generator": _Decoder._generator, "random_state": _Decoder._generator,
    "seed_sequence": _Decoder._seed_sequence, "class": _Decoder._reference, "function": _Decoder._reference,
    "scalar_type": _Decoder._scalar_type,
    "method": _Decoder._method, "enum": _Decoder._enum, "namedtuple": _Decoder._namedtuple,
    "object": _Decoder._object, "wrapper": _Decoder._object, "env": _Decoder._env, "space": _Decoder._space,
    "lti": _Decoder._lti,
}


def _check_header(header) -> None:
    """The header's own keys checked (format, version, blur-env version, class)."""
    if not isinstance(header, dict):
        raise _bad("header", "the header must be a JSON object")
    if header.get("format") != FORMAT:
        raise _bad("format", f"not a blur-env state file: format {header.get('format')!r:.80}, expected {FORMAT!r}")
    version = header.get("version")
    if type(version) is not int or version < 1:
        raise _bad("version", f"the format version must be an integer >= 1, got {version!r:.80}")
    if version > VERSION:
        raise _bad("version", f"the file is of format version {version}, newer than this blur-env reads "
                              f"({VERSION}): upgrade blur-env")
    for key in ("blur_env", "class"):
        if not isinstance(header.get(key), str):
            raise _bad(key, f"must be a string, got {header.get(key)!r:.80}")
    if type(header.get("arrays")) is not int or header["arrays"] < 0:
        raise _bad("arrays", f"must be an integer >= 0, got {header.get('arrays')!r:.80}")
    if "root" not in header:
        raise _bad("root", "missing")
    if header["blur_env"] != _BLUR_ENV_VERSION:
        warnings.warn(f"the state file was written by blur-env {header['blur_env']}, this is {_BLUR_ENV_VERSION}: "
                      "its classes' attributes may differ", StateVersionWarning, stacklevel=4)


def decode(header: dict, arrays: list[np.ndarray] | Callable[[int, str], np.ndarray], *, env=None) -> Any:
    """Rebuild the object of ``header`` (:func:`encode`'s) and its ``arrays``.

    Args:
        header: the header, checked (format, version, every node).
        arrays: the arrays its nodes index, or a function ``(index, field) -> array``.
        env: the env a saved wrapper is to wrap (required when the file holds one).

    Returns:
        The object.

    Raises:
        StateFileError: a bad, foreign or future header, or a node that cannot be rebuilt
            (``field`` names it).
    """
    _check_header(header)
    if not callable(arrays):
        stored = list(arrays)

        def arrays(index: int, field: str, stored=stored) -> np.ndarray:
            return stored[index]
    dec = _Decoder(arrays, header["arrays"], env)
    try:
        obj = dec.decode(header["root"], "root")
    except RecursionError:  # pragma: no cover - MAX_DEPTH is met first under Python's default limit
        raise _bad("root", f"nested too deeply (more than {MAX_DEPTH} levels)") from None
    for arr in dec.read_only:
        arr.flags.writeable = False
    if _class_path(type(obj)) != header["class"]:
        raise _bad("class", f"the header names {header['class']!r:.80}, the object it holds is a "
                            f"{_class_path(type(obj))}")
    return obj


def _read_archive(f, max_bytes: int, env, shown: str) -> Any:
    try:
        z = zipfile.ZipFile(f)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise _bad("file", f"{shown} is not a blur-env state file (not a zip/npz archive: {exc})") from None
    with z:
        infos = {i.filename: i for i in z.infolist()}
        if _HEADER not in infos:
            raise _bad(_HEADER, f"{shown} has no {_HEADER}: not a blur-env state file")
        for name in infos:
            if name != _HEADER and not _MEMBER.match(name):
                raise _bad(name, f"{shown}: an unexpected archive member {name!r}")
        total = sum(i.file_size for i in infos.values())
        if total > max_bytes:
            raise _bad("file", f"{shown}: its members hold {total} bytes, more than max_bytes = {max_bytes}")
        try:
            header = json.loads(z.read(_HEADER).decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError, zipfile.BadZipFile, OSError) as exc:
            raise _bad(_HEADER, f"{shown}: {_HEADER} is not readable JSON ({type(exc).__name__}: {exc})") from None
        _check_header(header)
        count = header["arrays"]
        if set(infos) != {_HEADER} | {f"a{i}.npy" for i in range(count)}:
            raise _bad("arrays", f"{shown}: the header lists {count} arrays, the archive holds {len(infos) - 1} "
                                 "(or others)")

        def array(index: int, field: str) -> np.ndarray:
            name = f"a{index}.npy"
            try:
                with z.open(name) as member:
                    return np.lib.format.read_array(member, allow_pickle=False, max_header_size=10_000)
            except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
                raise _bad(name, f"{shown}: {name} (for {field}) is not a numeric .npy array "
                                 f"({type(exc).__name__}: {exc})") from None

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StateVersionWarning)  # _check_header warned once above
            return decode(header, array, env=env)


def loads(data: bytes, *, env=None, expect: type | None = None, max_bytes: int = MAX_STATE_BYTES) -> Any:
    """The object of a state file's bytes (:func:`dumps`'s); see :func:`load`."""
    obj = _read_archive(io.BytesIO(data), max_bytes, env, "the data")
    return _expected(obj, expect)


def _expected(obj, expect):
    if expect is not None and not isinstance(obj, expect):
        raise _bad("class", f"the file holds an object of class {_class_path(type(obj))}, not of "
                            f"{_class_path(expect)} or a subclass")
    return obj


def load(path: str | os.PathLike, *, env=None, expect: type | None = None, max_bytes: int = MAX_STATE_BYTES) -> Any:
    """The object saved in the state file ``path`` (:func:`save`), as it was.

    Args:
        path: the state file.
        env: the env a saved wrapper (``FastStateObservation``) is to wrap: the world is not
            saved, so the caller hands over the env the loop goes on in.
        expect: the class the object must be an instance of (None: any).
        max_bytes: the most bytes the file's members may hold uncompressed.

    Returns:
        The object, going on bit for bit as the saved one would.

    Raises:
        NotRegularFileError: ``path`` is a directory, FIFO, socket or device (an OSError,
            nothing is read).
        OSError: ``path`` cannot be opened.
        StateFileError: not a state file, a foreign or future one, a corrupt one, a class
            outside the allow-list, a wrapper without ``env=``, or not an ``expect``
            (``field`` names what).
    """
    shown = repr(os.fspath(path))
    with open_regular(path) as f:
        obj = _read_archive(f, max_bytes, env, shown)
    return _expected(obj, expect)


_P = TypeVar("_P", bound="Persistent")


class Persistent:
    """The ``save``/``load`` methods of the classes a user saves (``Estimator``, ``Policy``):
    ``obj.save(path)`` is :func:`save`, ``Cls.load(path)`` is :func:`load` with
    ``expect=Cls``."""

    def save(self, path: str | os.PathLike) -> None:
        """Save this object, its configuration and state (mid-run included), to the state
        file ``path``: :func:`estimators.core.persist.save` (docs/persist.md).

        Args:
            path: the state file (written atomically).

        Raises:
            InvalidInputError: something in the object cannot be saved (``field``: its
                attribute path).
            OSError: ``path`` cannot be written, or exists and is not a regular file.
        """
        save(self, path)

    @classmethod
    def load(cls: type[_P], path: str | os.PathLike, **kwargs) -> _P:
        """The object saved in ``path`` (:func:`estimators.core.persist.load`, ``kwargs``
        its options such as ``env=``), going on bit for bit as the saved one would.

        Args:
            path: the state file.
            **kwargs: :func:`load`'s options (``env``, ``max_bytes``).

        Returns:
            The saved object, an instance of ``cls``.

        Raises:
            StateFileError: not a state file of a ``cls`` (``field`` names what is wrong).
        """
        return load(path, expect=cls, **kwargs)
