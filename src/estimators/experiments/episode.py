"""The paper's setup (Sec. IX-B) and one simulated episode with its truth.

The setup: the paper's mirror (``Plant.fsm()``), ``Tf = 1 ms``, ``N = 400``, ``Ne = 100``,
acquisition from ``Ta = 1 s`` (``start_step = 1000``), ``J = 30`` frames, the default
1 x 1600 row camera (read noise 5 counts, shot noise at 4 e-/count, background 100, 12-bit
ADC). Two axes use a 128 x 128 sensor with a 3 px kernel.

The excitation is ``blur_env.cli.excitation`` (1 Hz and 7 Hz sines, below and above the
mirror's 3.2 Hz resonance). The mirror starts at t = 0 in a ringing of fixed size and a
seeded direction: the env's own draw, rescaled so that its free output peaks at
``START_FRACTION`` of the room to the sensor edge over the first frame period. The
estimators' initial guess ``x_hat(0, 0)`` is what a user without a frame knows: the mirror
at rest at t = 0, moved by the known inputs up to ``Ta``; its error is the ringing, the
denominator of eq. 33.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the env)
from blur_env import Camera, GaussianKernel, Plant, SampledKernel, Timing
from blur_env.cli import excitation
from blur_env.config import config_to_dict
from blur_env.plant import discretize, matrix_powers
from blur_env.validation import real_array

from ..core.lifting import fast_trajectory, lift

__all__ = ["Episode", "SETUP_PSF_SAMPLES", "START_FRACTION", "estimator_model", "frame_periods", "paper_setup",
           "setup_dict", "simulate"]

START_FRACTION = 0.25  # the initial ringing's peak output, as a fraction of the room to the edge
PAPER_START_STEP = 1000  # Ta = 1 s at Tf = 1 ms
PAPER_FRAMES = 30  # the paper's J
#: The most samples of a sampled kernel's table that :func:`setup_dict` writes inline
#: (2^14, e.g. 128 x 128: about 350 kB of JSON); a larger table is summarized.
SETUP_PSF_SAMPLES = 2**14


def paper_setup(axes: int = 1, frames: int = PAPER_FRAMES, **overrides) -> dict:
    """The keyword arguments of ``TipTiltMirrorEnv`` for the paper's Sec. IX-B setup.

    Args:
        axes: 1 (the paper's row sensor) or 2 (a 128 x 128 sensor, kernel sigma 3 px).
        frames: J, the frames per episode.
        overrides: any env argument, replacing the setup's (e.g. ``camera=...``).

    Returns:
        A dict for ``gym.make("TipTiltMirror-v0", **kwargs)``.
    """
    kwargs: dict = {
        "plant": Plant.fsm(),
        "timing": Timing(start_step=PAPER_START_STEP),
        "camera": Camera() if axes == 1 else Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))),
        "axes": axes,
        "max_frames": frames,
    }
    kwargs.update(overrides)
    return kwargs


@dataclass(frozen=True)
class Episode:
    """One episode of the setup: J frames, the inputs of their periods and the truth.

    Attributes:
        frames: (J, H, W) counts, frame j exposing fast steps s0 + jN + i, i < Ne.
        inputs: (J, N, axes) physical inputs u of each frame period.
        states: (J N + 1, nx) the true x(j, k) from s0 on, axis-major; the last row x(J, 0).
        guess: (nx,) the estimators' initial guess x_hat(0, 0) (see the module docstring).
        seed: the episode's seed.
        terminated: whether the spot left the sensor (the episode then has fewer frames).
        env_kwargs: the env's arguments (the world: stray light included).
    """

    frames: np.ndarray
    inputs: np.ndarray
    states: np.ndarray
    guess: np.ndarray
    seed: int
    terminated: bool
    env_kwargs: dict

    @property
    def n_frames(self) -> int:
        return len(self.frames)


def _start_state(env: gym.Env, seed: int) -> np.ndarray:
    """The env's seeded draw of x(0), rescaled to a free output peak of START_FRACTION of the room."""
    base = env.unwrapped
    _, info = env.reset(seed=seed)
    x0 = np.asarray(info["state"], dtype=float)
    N, n = base.timing.frame_steps, base.n
    room = base.camera.room(base.axes)
    scaled = x0.copy()
    for a, plant in enumerate(base.plants):
        d = discretize(plant, base.timing.tf)
        xa = x0[a * n:(a + 1) * n]
        peak = float(np.max(np.abs(d.C @ matrix_powers(d.A, N) @ xa)))  # the free output C A^k x(0)
        if peak > 0:
            scaled[a * n:(a + 1) * n] = xa * (START_FRACTION * room[a] / peak)
    return scaled


START = ("paper", "env")


def simulate(env_kwargs: dict, seed: int, start: str = "paper", actions: np.ndarray | None = None) -> Episode:
    """Run one episode of ``env_kwargs`` under the documented excitation (or ``actions``) and start.

    Args:
        env_kwargs: the env's arguments (the world); ``control_steps`` must be 1 (the
            episode keeps the state of every fast step).
        seed: the episode's seed.
        start: ``"paper"``, the experiments' start (the env's seeded draw rescaled to a free
            output of a quarter of the room, :data:`START_FRACTION`), or ``"env"``, the env's
            own seeded start (``env.reset(seed=seed)``, as ``blur-env simulate`` runs it).
        actions: the env's normalized actions of fast steps 0, 1, ... (K, axes), at least
            the episode's ``start_step + J N`` of them, each in [-1, 1] (e.g. an
            identification input, :func:`estimators.sysid.identification_excitation`, over
            the env's ``action_scale``); None: ``blur_env.cli.excitation``.

    Returns:
        The :class:`Episode`; the frames whose period the episode completed (all J unless
        the spot left the sensor).

    Raises:
        InvalidInputError: ``actions`` not real numbers (field ``"simulate: actions"``).
        ValueError: no frame was delivered (the spot left the sensor first), ``control_steps``
            not 1, an unknown ``start``, ``actions`` too few, of the wrong shape, not finite or
            outside [-1, 1], or a bad argument of the env (its own message).
    """
    if start not in START:
        raise ValueError(f"simulate: start must be one of {', '.join(START)}, got {start!r}")
    env = gym.make("TipTiltMirror-v0", **env_kwargs)
    try:
        base = env.unwrapped
        if base.control_steps != 1:
            raise ValueError(f"simulate: the episode keeps every fast step's state, so control_steps must be 1, "
                             f"got {base.control_steps}")
        options = {"state": _start_state(env, seed)} if start == "paper" else None
        _, info = env.reset(seed=seed, options=options)
        tf, axes = base.timing.tf, base.axes
        total = base.timing.start_step + (base.max_frames or PAPER_FRAMES) * base.timing.frame_steps
        actions = excitation(np.arange(total), tf, axes) if actions is None else _actions(actions, total, axes)
        states, inputs, frames = [np.asarray(info["state"], float)], [], []
        terminated = False
        for k in range(total):
            obs, _, terminated, truncated, info = env.step(actions[k])
            states.append(info["state"])
            inputs.append(info["input"])
            if info["frame_ready"]:
                frames.append(np.asarray(obs["image"], dtype=float))
            if terminated or truncated:
                break
    finally:
        env.close()
    s0, N = base.timing.start_step, base.timing.frame_steps
    J = min(len(frames), max(0, (len(inputs) - s0) // N))
    if J == 0:
        raise ValueError(f"episode seed={seed}: the spot left the sensor before the first frame period ended")
    X = np.asarray(states)
    U = np.asarray(inputs, dtype=float).reshape(len(inputs), axes)
    rest = np.zeros(X.shape[1])
    guess = fast_trajectory(_lifted(base), rest, U[:s0])[-1] if s0 else rest
    return Episode(
        frames=np.asarray(frames[:J]),
        inputs=U[s0:s0 + J * N].reshape(J, N, axes),
        states=X[s0:s0 + J * N + 1],
        guess=guess,
        seed=int(seed),
        terminated=bool(terminated),
        env_kwargs=dict(env_kwargs),
    )


def frame_periods(env: gym.Env, seed: int, count: int, rng: np.random.Generator,
                  action_std: float = 0.06) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``count`` pairs ``(image, inputs)`` of an episode of ``env`` (any
    ``TipTiltMirror-v0``, wrappers included) from ``env.reset(seed=seed)``: each frame period's
    delivered image (H, W) and its N applied inputs (N, axes), under random normalized actions
    ``N(0, action_std)`` clipped to [-1, 1] drawn from ``rng`` (its own camera's frames, noise
    and stray light: what an estimator runs on, on arrays, without the env). A period without a
    frame is left out; the episode's end (the spot off the sensor) ends the list early.

    Raises:
        ValueError: ``count`` below 1 or ``action_std`` negative.
    """
    if int(count) < 1 or not action_std >= 0:
        raise ValueError(f"frame_periods: count must be >= 1 and action_std >= 0, got {count!r}, {action_std!r}")
    base = env.unwrapped
    N, axes = base.timing.frame_steps, base.axes
    env.reset(seed=seed)
    out, us, img = [], [], None
    while len(out) < count:
        a = np.clip(rng.normal(0.0, action_std, axes), -1.0, 1.0).astype(np.float32)
        obs, _, term, trunc, info = env.step(a)
        us.append(np.asarray(info["input"], dtype=float))
        if info["frame_ready"]:
            img = np.asarray(obs["image"], dtype=float)
        if len(us) == N:
            if img is not None:
                out.append((img, np.array(us)))
            us, img = [], None
        if term or trunc:
            break
    return out


def _actions(actions: np.ndarray, total: int, axes: int) -> np.ndarray:
    """``simulate``'s ``actions`` checked: (>= total, axes) finite normalized actions in [-1, 1]."""
    a = real_array("simulate: actions", actions, finite=False)  # finiteness below, without the array's repr
    if a.ndim != 2 or a.shape[1] != axes or len(a) < total:
        raise ValueError(f"simulate: actions must be ({total} or more, {axes}) normalized actions, got shape {a.shape}")
    a = a[:total]
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0):
        raise ValueError("simulate: actions must be finite and within the env's [-1, 1]")
    return a.astype(np.float32)


def _lifted(base):
    return lift([discretize(p, base.timing.tf) for p in base.plants], base.timing, base.axes)


def setup_dict(env_kwargs: dict) -> dict:
    """The setup as a hardware config (:func:`blur_env.config.config_to_dict`), or a note
    saying why it has none (an array of stray light is Python-only).

    A sampled kernel's table of more than :data:`SETUP_PSF_SAMPLES` samples is summarized
    (``camera.kernel.psf`` becomes ``{"shape": [h, w], "sha256": ...}`` of its float64
    bytes, and a ``note`` says so): the setup goes into a recording's metadata and results'
    JSON, which a table of 720 x 720 samples (11 MB of text) would swamp."""
    try:
        out = config_to_dict(**env_kwargs)
    except (ValueError, TypeError) as exc:
        return {"note": f"not expressible as a config: {exc}"}
    kernel = env_kwargs.get("camera").kernel if env_kwargs.get("camera") is not None else None
    if isinstance(kernel, SampledKernel) and kernel.psf.size > SETUP_PSF_SAMPLES:
        table = np.ascontiguousarray(kernel.psf, dtype=np.float64)
        out["camera"]["kernel"]["psf"] = {"shape": list(table.shape), "sha256": hashlib.sha256(table).hexdigest()}
        out["note"] = (f"camera.kernel.psf: the sampled kernel's {table.shape[0]} x {table.shape[1]} table is "
                       "summarized by its shape and the SHA-256 of its float64 bytes (too large to hold inline)")
    return out


def estimator_model(env_kwargs: dict, stray_light_known: bool = False) -> dict:
    """The estimators' model of the world ``env_kwargs``: plant, timing, camera, axes.

    The world's stray light is an unknown disturbance (the paper's robustness setting): it
    is left out of the camera unless ``stray_light_known``.
    """
    env = gym.make("TipTiltMirror-v0", **env_kwargs)
    base = env.unwrapped
    camera = base.camera
    if not stray_light_known and camera.stray_light is not None:
        camera = dataclasses.replace(camera, stray_light=None)
    model = {"plant": list(base.plants), "timing": base.timing, "camera": camera, "axes": base.axes}
    env.close()
    return model
