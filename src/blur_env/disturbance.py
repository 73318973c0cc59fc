"""Process disturbances w(k), entering the plant through Bw.

Each disturbance is a small frozen dataclass with pure functions:
``init(rng, axes, tf) -> state`` draws what is random per episode (phases,
filter state) and ``sample(state, rng, steps) -> (w, state)`` returns the next
``steps`` values, shape (steps, axes), in input units; ``sample_many(states, rngs, steps)``
is ``sample`` of many episodes at once, each from its own generator, shape (n, steps, axes)
(the deterministic ones, which draw nothing after ``init``, compute them in one go). Both
envs draw one block, a frame period, at a time, when the last one is :func:`used_up`: the
single env from its own ``np_random``, the batched env every due episode from its own
stream in one ``sample_many`` call. ``bound`` is what ``|w(k)|`` stays below
(the env checks that the plant's response to it keeps the outputs, and the reward, finite).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .validation import number, real_array

__all__ = ["White", "Vibration", "SweptVibration", "BandLimited", "Drift", "Disturbance", "make_disturbance", "used_up"]

_LIMIT = 1e100  # largest std, amplitude or frequency: far beyond any mirror, still finite when squared
_GAUSS_SIGMAS = 10.0  # a normal draw beyond 10 std has probability 1.5e-23: the bound of |w|


def used_up(position, steps: int):
    """Whether a block of ``steps`` values read up to ``position`` is used up, so that the next
    ``w(k)`` starts a new block, drawn first (:meth:`~White.sample_many`): the one rule both
    envs draw by. A new episode starts at ``position = steps``, so its first step draws.

    Args:
        position: the next row of the block to read, an int (one env) or an int array (a
            batch, element by element).
        steps: the block's length (a frame period's fast steps).

    Returns:
        A bool, or a bool array of ``position``'s shape.
    """
    return position >= steps


def _check_many(states: list, rngs) -> None:
    if len(rngs) != len(states):
        raise InvalidValueError(f"sample_many: one generator per episode, got {len(rngs)} for {len(states)} episodes",
                                "rngs")


class _Sampler:
    """What every disturbance class has: :meth:`sample_many` by :meth:`sample`, episode by
    episode (a disturbance that draws nothing after ``init`` does it in one go instead)."""

    def sample_many(self, states: list, rngs, steps: int):
        """:meth:`sample` of many episodes at once, each from its own generator.

        Args:
            states: one episode's state (of ``init`` or ``sample``) per episode, at least one.
            rngs: one ``numpy.random.Generator`` per episode, drawn from in the episodes' order.
            steps: how many values each episode's block holds.

        Returns:
            ``(w, states)``: the blocks, (n, steps, axes), and the episodes' new states (the
            given ones are not changed).

        Raises:
            InvalidValueError: not one generator per episode.
        """
        _check_many(states, rngs)
        drawn = [self.sample(state, rng, steps) for state, rng in zip(states, rngs)]
        return np.stack([w for w, _ in drawn]), [state for _, state in drawn]


@dataclass(frozen=True)
class White(_Sampler):
    """White Gaussian disturbance, ``w(k) ~ N(0, std^2)`` per axis."""

    std: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "std", number("White.std", self.std, nonnegative=True, limit=_LIMIT))

    @property
    def bound(self) -> float:
        """What ``|w(k)|`` stays below: 10 standard deviations."""
        return _GAUSS_SIGMAS * self.std

    def init(self, rng: np.random.Generator, axes: int, tf: float):
        return axes

    def sample(self, state, rng: np.random.Generator, steps: int):
        return rng.normal(0.0, self.std, size=(steps, state)), state


@dataclass(frozen=True)
class Vibration(_Sampler):
    """Sum of sinusoids ``w(k) = sum_m a_m sin(2 pi f_m k Tf + phi_m)``, phases drawn per episode and axis.

    Args:
        frequencies: f_m in Hz (may lie above the camera's Nyquist rate 1 / (2 Ts)).
        amplitudes: a_m in input units (one per frequency).
    """

    frequencies: tuple = (5.0,)
    amplitudes: tuple = (20.0,)

    def __post_init__(self) -> None:
        f = np.atleast_1d(real_array("Vibration.frequencies", self.frequencies, finite=False))
        a = np.atleast_1d(real_array("Vibration.amplitudes", self.amplitudes, finite=False))
        if f.ndim != 1:
            raise InvalidValueError(
                f"Vibration.frequencies must be a number or a 1-D sequence, got {self.frequencies!r}",
                "Vibration.frequencies",
            )
        if a.shape != f.shape:
            raise InvalidValueError(
                f"Vibration.amplitudes must match frequencies: got {a.shape} and {f.shape}",
                "Vibration.amplitudes",
            )
        if not (np.all(np.isfinite(f)) and np.all(f >= 0) and np.all(f <= _LIMIT)):
            raise InvalidValueError(
                f"Vibration.frequencies must be finite, >= 0 and <= {_LIMIT:g}, got {f.tolist()}",
                "Vibration.frequencies",
            )
        if not (np.all(np.isfinite(a)) and np.all(np.abs(a) <= _LIMIT)):
            raise InvalidValueError(
                f"Vibration.amplitudes must be finite and at most {_LIMIT:g} in magnitude, got {a.tolist()}",
                "Vibration.amplitudes",
            )
        object.__setattr__(self, "frequencies", tuple(f.tolist()))
        object.__setattr__(self, "amplitudes", tuple(a.tolist()))

    @property
    def bound(self) -> float:
        """What ``|w(k)|`` stays below: the sum of the amplitudes' magnitudes."""
        return float(sum(abs(a) for a in self.amplitudes))

    def init(self, rng: np.random.Generator, axes: int, tf: float):
        phases = rng.uniform(0.0, 2 * np.pi, size=(len(self.frequencies), axes))
        return {"k": 0, "phases": phases, "tf": tf}

    def sample(self, state, rng: np.random.Generator, steps: int):
        w, (state,) = self.sample_many([state], [rng], steps)
        return w[0], state

    def sample_many(self, states: list, rngs, steps: int):
        """:meth:`sample` of many episodes at once, (n, steps, axes), in one go: it draws
        nothing (``rngs``, one per episode, is not drawn from)."""
        _check_many(states, rngs)
        k = np.array([s["k"] for s in states])[:, None] + np.arange(steps)  # (n, steps)
        omega = 2 * np.pi * np.asarray(self.frequencies) * np.array([s["tf"] for s in states])[:, None]  # (n, m)
        phases = np.stack([s["phases"] for s in states])  # (n, m, axes)
        arg = omega[:, None, :, None] * k[:, :, None, None] + phases[:, None]
        w = np.einsum("m,nkma->nka", np.asarray(self.amplitudes), np.sin(arg))
        return w, [{**s, "k": s["k"] + steps} for s in states]


@dataclass(frozen=True)
class SweptVibration(Vibration):
    """Tones whose frequencies move linearly in time (a mount's vibration drifting as it warms):

        w(k) = sum_m a_m sin(2 pi (f_m t + s_m t^2 / 2) + phi_m),   t = k Tf,

    the instantaneous frequency of tone m ``f_m + s_m t`` (``s_m = 0``: a :class:`Vibration`'s
    tone, the same values to rounding).

    Args:
        frequencies: f_m in Hz at the episode's start.
        amplitudes: a_m in input units (one per frequency).
        sweeps: s_m in Hz per second (one per frequency, either sign).

    Raises:
        InvalidValueError: a field of :class:`Vibration` out of range, or ``sweeps`` not one
            finite number per frequency (field ``"SweptVibration.sweeps"``).
    """

    sweeps: tuple = (0.0,)

    def __post_init__(self) -> None:
        super().__post_init__()
        s = np.atleast_1d(real_array("SweptVibration.sweeps", self.sweeps, finite=False))
        if s.shape != (len(self.frequencies),) or not np.all(np.isfinite(s)) or np.any(np.abs(s) > _LIMIT):
            raise InvalidValueError(
                f"SweptVibration.sweeps must be one finite number (Hz/s, at most {_LIMIT:g} in magnitude) per "
                f"frequency ({len(self.frequencies)}), got {self.sweeps!r}", "SweptVibration.sweeps",
            )
        object.__setattr__(self, "sweeps", tuple(s.tolist()))

    def sample_many(self, states: list, rngs, steps: int):
        """:meth:`sample` of many episodes at once, (n, steps, axes), in one go: it draws
        nothing (``rngs``, one per episode, is not drawn from)."""
        _check_many(states, rngs)
        k = np.array([s["k"] for s in states])[:, None] + np.arange(steps)  # (n, steps)
        t = k * np.array([s["tf"] for s in states])[:, None]  # (n, steps) in s
        f, sw = np.asarray(self.frequencies), np.asarray(self.sweeps)
        cycles = t[:, :, None] * f + 0.5 * t[:, :, None] ** 2 * sw  # (n, steps, m)
        phases = np.stack([s["phases"] for s in states])  # (n, m, axes)
        arg = 2 * np.pi * cycles[..., None] + phases[:, None]
        w = np.einsum("m,nkma->nka", np.asarray(self.amplitudes), np.sin(arg))
        return w, [{**s, "k": s["k"] + steps} for s in states]


@dataclass(frozen=True)
class BandLimited(_Sampler):
    """First-order low-pass filtered white noise with stationary standard deviation ``std``.

    ``w(k+1) = alpha w(k) + sqrt(1 - alpha^2) std e(k)``, ``alpha = exp(-2 pi f_c Tf)``,
    started from its stationary distribution.
    """

    std: float = 1.0
    cutoff: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "std", number("BandLimited.std", self.std, nonnegative=True, limit=_LIMIT))
        object.__setattr__(
            self, "cutoff", number("BandLimited.cutoff", self.cutoff, positive=True, limit=_LIMIT)
        )

    @property
    def bound(self) -> float:
        """What ``|w(k)|`` stays below: 10 stationary standard deviations."""
        return _GAUSS_SIGMAS * self.std

    def init(self, rng: np.random.Generator, axes: int, tf: float):
        alpha = float(np.exp(-2 * np.pi * self.cutoff * tf))
        return {"alpha": alpha, "w": rng.normal(0.0, self.std, size=axes)}

    def sample(self, state, rng: np.random.Generator, steps: int):
        a = state["alpha"]
        e = rng.normal(0.0, self.std * np.sqrt(1 - a * a), size=(steps, state["w"].shape[0]))
        from scipy.signal import lfilter  # here, not at import: scipy.signal costs 0.75 s of start-up

        # w(k) = a w(k-1) + e(k), with w(-1) the carried state
        w, _ = lfilter([1.0], [1.0, -a], e, axis=0, zi=(a * state["w"])[None, :])
        return w, {**state, "w": w[-1].copy()}


@dataclass(frozen=True)
class Drift(_Sampler):
    """A DC offset plus a slow swing, ``w(k) = offset + amplitude sin(2 pi f k Tf + phi)``,
    the phase drawn per episode and axis: thermal drift, a misaligned mount, gravity sag.

    Args:
        offset: the constant part, in input units.
        amplitude: the swing's amplitude, in input units.
        frequency: the swing's frequency f in Hz (slow: below the camera's frame rate).
    """

    offset: float = 1.0
    amplitude: float = 1.0
    frequency: float = 0.2

    def __post_init__(self) -> None:
        for name in ("offset", "amplitude"):
            v = number(f"Drift.{name}", getattr(self, name))
            if not abs(v) <= _LIMIT:
                raise InvalidValueError(
                    f"Drift.{name} must be at most {_LIMIT:g} in magnitude, got {v!r}",
                    f"Drift.{name}",
                )
            object.__setattr__(self, name, v)
        object.__setattr__(
            self, "frequency", number("Drift.frequency", self.frequency, nonnegative=True, limit=_LIMIT)
        )

    @property
    def bound(self) -> float:
        """What ``|w(k)|`` stays below: ``|offset| + |amplitude|``."""
        return abs(self.offset) + abs(self.amplitude)

    def init(self, rng: np.random.Generator, axes: int, tf: float):
        return {"k": 0, "phases": rng.uniform(0.0, 2 * np.pi, size=axes), "tf": tf}

    def sample(self, state, rng: np.random.Generator, steps: int):
        w, (state,) = self.sample_many([state], [rng], steps)
        return w[0], state

    def sample_many(self, states: list, rngs, steps: int):
        """:meth:`sample` of many episodes at once, (n, steps, axes), in one go: it draws
        nothing (``rngs``, one per episode, is not drawn from)."""
        _check_many(states, rngs)
        k = np.array([s["k"] for s in states])[:, None] + np.arange(steps)  # (n, steps)
        rate = 2 * np.pi * self.frequency * np.array([s["tf"] for s in states])[:, None, None]
        arg = rate * k[:, :, None] + np.stack([s["phases"] for s in states])[:, None]
        return self.offset + self.amplitude * np.sin(arg), [{**s, "k": s["k"] + steps} for s in states]


Disturbance = White | Vibration | BandLimited | Drift


def make_disturbance(spec) -> Disturbance | None:
    """Accept None, a disturbance object or a dict ``{"kind": "white"|"vibration"|"swept_vibration"|
    "band_limited"|"drift", ...}``.

    The dict's other keys are the fields of the kind's class (``std``; ``frequencies``,
    ``amplitudes``; the same and ``sweeps``; ``std``, ``cutoff``; ``offset``, ``amplitude``,
    ``frequency``); the dict
    is not changed.

    Returns:
        The disturbance, or None.

    Raises:
        InvalidInputError: ``spec`` is none of these, or its ``kind`` is not a string.
        ValueError: an unknown ``kind`` or key, or a field out of range.
    """
    if spec is None or isinstance(spec, (White, Vibration, BandLimited, Drift)):
        return spec
    if isinstance(spec, dict):
        kinds = {"white": White, "vibration": Vibration, "swept_vibration": SweptVibration,
                 "band_limited": BandLimited, "drift": Drift}
        params = dict(spec)
        kind = params.pop("kind", None)
        if kind is not None and not isinstance(kind, str):
            raise InvalidInputError(f"disturbance kind must be one of {sorted(kinds)}, got {kind!r}", "disturbance")
        if kind not in kinds:
            raise InvalidValueError(f"disturbance kind must be one of {sorted(kinds)}, got {kind!r}", "disturbance")
        known = [f.name for f in dataclasses.fields(kinds[kind])]
        unknown = [k for k in params if k not in known]
        if unknown:
            raise InvalidValueError(
                f"disturbance {kind!r}: unknown key(s) {unknown!r}; known: {known} (and 'kind')",
                "disturbance",
            )
        return kinds[kind](**params)
    raise InvalidInputError(
        f"disturbance must be None, White, Vibration, BandLimited, Drift or a dict, got {spec!r}",
        "disturbance",
    )
