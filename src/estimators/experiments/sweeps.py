"""``blur-env sweep``: steady-state errors over a parameter, on many seeds, in parallel.

| sweep           | value                     | the world (the paper's setup, plus)                        |
|-----------------|---------------------------|------------------------------------------------------------|
| `stray-far`     | peak d (counts per frame) | ``StrayLight(d, (0, 0), sigma 90)`` beside the streak      |
|                 |                           | (Fig. 12-14)                                               |
| `stray-overlap` | sigma_d (px), or ``blob`` | ``StrayLight(500, (0, 0), sigma_d)`` from the sensor edge  |
|                 |                           | over the streak (Fig. 15-17); ``blob``:                    |
|                 |                           | ``StrayLight(333, (850, 0), 200)`` on the streak's path    |
| `noise`         | read noise (counts)       | the camera's read noise; shot noise at its gain kept       |
| `mismatch`      | a world (``omega+5%``)    | the plant or the spot off the estimators' model (below)    |
| `stray-motion`  | ``clean`` or a change     | stray light that changes while the camera runs (below):    |
|                 | (``drift:50``,            | a drifting reflection, far light switching on and off,     |
|                 | ``switch:3``, ``ramp:12``)| edge light brightening                                     |

Each (value, seed) is one task: one episode (:func:`.episode.simulate`) and every
estimator on it (:func:`.runner.evaluate`); tasks run on joblib (this machine's cores) or
on a Dask cluster (``scheduler``). A task depends only on its arguments, so the results
are the same whichever backend runs them (the timings aside).

The noise sweep also gives each estimator's RMS error of x(j, 0) per state over the
steady-state frames (``rmse_i``), the Cramer-Rao bound of one frame at the truth
(:func:`estimators.cramer_rao_bound`, the camera's read, shot and quantization noise; the
bound of any unbiased estimator that sees only that frame; ``crlb_i`` the root of its mean)
and ``efficiency_i = sqrt(mean_j err_i(j)^2 / bound_i(j))``, the error in units of each
frame's own bound: about 1 for an efficient frame-only estimator (``ibe_frame``), below 1
for one that carries a prior across frames (``ibe``). The per-frame ratio matters: on a
frame where the spot turns round, one frame barely fixes the velocity and its bound is
tens of times the others'.

The ``mismatch`` sweep moves the world off the estimators' model instead: every estimator
gets the nominal model (the exact world's, ``env_kwargs``) while the world is one of
:data:`MISMATCH_WORLDS` (:func:`mismatch_world`): the mirror's natural frequency -5, -2, +2,
+5 %, its damping ratio +20 % (the plant in the nominal's own state coordinates, its DC gain
kept: :class:`estimators.sysid.model.AxisModel`), the spot's flux x0.9, x1.1 (the same shape)
or its width x0.9, x1.1 (the PSF stretched about its centre, ``Kernel.scaled``, at the same
flux), and ``exact``. Its estimators (:data:`MISMATCH_ESTIMATORS`): the default IBE, which
calibrates the spot's brightness and width itself (``ibe``), the IBE with the kernel held
(``ibe_fixed``: ``nuisance=None``), the IBE on a model identified from the run's first
frames (``ibe_id``: :func:`estimators.identify` on a Recording of the first
:func:`mismatch_frames` frames with the nominal model, then the default IBE with
``identification.model_kwargs()`` from a cold start on the frames after them), MBE2 and
MBE1. All are scored on the same frames, after the identification's and the identified
IBE's start-up (``steady_state_frames`` in the config): eq. 33's ``e_i`` (normalized by the
common initial guess's error), the RMS error of x_i(j, 0) pooled over the seeds
(``rmse_i``) and its ratio to the default IBE's in the exact world (``exact_ratio_i``).

The ``stray-motion`` sweep puts stray light that changes while the camera runs into the
world (a :class:`blur_env.Changing` light, per frame j: constant over each exposure), the
estimators told nothing of it (:func:`.episode.estimator_model` leaves the world's light
out). Three families (:data:`MOTION_FAMILIES`, :func:`motion_light`), each value
``FAMILY:PARAMETER``, and ``clean`` (no stray light, the reference):

- ``drift:v``: a reflection, ``StrayLight(500, sigma 150)`` (a third of the default
  camera's streak, about 1500 counts at its peak over frames 6 .. 29), whose centre moves
  ``v`` px per frame along x, ``eta_x(j) = eta_x0 + v (j - j_mid)``: it passes the spot's
  rest centre ``eta_x0`` (``kernel.center``) at ``j_mid``, the middle of the scored frames,
  so it crosses the streak's path while they are scored (``v = 0``: it stands there);
- ``switch:h``: ``StrayLight(1500, (0, 0), sigma 90)`` at the sensor's corner, far from the
  path (as bright as the streak), on for frames ``0 .. h - 1``, off for the next ``h``, and
  so on (``Switching(period=2 h, on=h)``);
- ``ramp:T``: ``StrayLight(500, (0, 0), sigma 600)`` from the sensor's edge over the path,
  dark until frame 6, then brightening linearly to its peak at frame ``6 + T``
  (``Linear(duration=T, start=6)``) and staying there.

Every estimator is scored on frames :data:`MOTION_FROM` (6) .. J - 1 (after every start-up):
eq. 33's ``e_i``, the RMS error of x_i(j, 0) pooled over the seeds (``rmse_i``) and its
ratio to the same estimator's in the clean scene of the same seeds (``clean_ratio_i``; the
figure draws it against each family's parameter with the 2x line, :data:`MOTION_TARGET`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from blur_env import Camera, Changing, Linear, StrayLight, Switching
from blur_env.model import resolve_model

from ..core.lifting import fast_trajectory, lift
from ..core.streak import cramer_rao_bound
from ..recording.archive import Recording
from ..sysid import identify
from ..sysid.model import AxisModel
from .comparison import describe_config
from .episode import PAPER_FRAMES, Episode, estimator_model, paper_setup, simulate
from .metrics import STEADY_FROM, normalized_errors, period_trajectories, state_names, steady_frames, steady_state
from .parallel import run_tasks
from .runner import ESTIMATORS, check_names, evaluate

__all__ = [
    "CSV_COLUMNS", "IDENTIFY_FRAMES", "MISMATCH_ESTIMATORS", "MISMATCH_WORLDS", "MOTION_FAMILIES", "MOTION_FROM",
    "MOTION_TARGET", "SWEEPS", "SWEEP_ESTIMATORS", "SWEEP_ONLY", "Sweep", "SweepResult", "check_sweep",
    "mismatch_frames", "mismatch_world", "motion_case", "motion_light", "stray_motion_world", "sweep", "sweep_table",
]

SWEEP_ESTIMATORS = ("mbe1", "mbe2", "ibe", "ibe_plain", "ibe_frame", "ibe_fixed", "ibe_id")
#: Estimators a sweep runs beyond :data:`.runner.ESTIMATORS`: a runner estimator on the
#: model with these keywords added (name -> (runner name, keywords, description)).
VARIANTS = {
    "ibe_fixed": ("ibe", {"nuisance": None},
                  "IBE with the kernel held (nuisance=None): no self-calibration of the spot's brightness and width"),
}
#: The estimators only one sweep runs (name -> the sweep): ``ibe_id`` needs the mismatch
#: sweep's split of the episode into identification and scored frames.
SWEEP_ONLY = {"ibe_id": "mismatch"}
IDENTIFIED_DESCRIPTION = ("IBE (default) on the model estimators.identify finds from the episode's first frames "
                          "(started from the nominal model), cold start on the frames after them")
MISMATCH_ESTIMATORS = ("ibe", "ibe_fixed", "ibe_id", "mbe2", "mbe1")
DEFAULT_ESTIMATORS = {"noise": SWEEP_ESTIMATORS[:5], "mismatch": MISMATCH_ESTIMATORS}
BASIC_ESTIMATORS = SWEEP_ESTIMATORS[:4]  # the others' default: all but ibe_frame (and the variants)
CSV_COLUMNS = ("sweep", "estimator", "value", "seeds", "e1_mean", "e1_std", "e2_mean", "e2_std", "seconds_per_update")
NOISE_COLUMNS = ("rmse1", "rmse2", "crlb1", "crlb2", "efficiency1", "efficiency2")
QUICK_FRAMES = 12


def _far(camera, d):
    light = StrayLight(peak=float(d), center=(0.0, 0.0), sigma=90.0) if d else None
    return dataclasses.replace(camera, stray_light=light)


def _overlap(camera, v):
    if v == "blob":
        return dataclasses.replace(camera, stray_light=StrayLight(peak=333.0, center=(850.0, 0.0), sigma=200.0))
    light = StrayLight(peak=500.0, center=(0.0, 0.0), sigma=float(v)) if v else None
    return dataclasses.replace(camera, stray_light=light)


def _noise(camera, v):
    return dataclasses.replace(camera, read_noise=float(v))


#: The mismatch sweep's worlds: name -> (the quantity off the nominal, its factor).
MISMATCH_WORLDS: dict[str, tuple[str, float]] = {
    "exact": ("exact", 1.0),
    "omega-5%": ("natural_frequency", 0.95),
    "omega-2%": ("natural_frequency", 0.98),
    "omega+2%": ("natural_frequency", 1.02),
    "omega+5%": ("natural_frequency", 1.05),
    "zeta+20%": ("damping", 1.2),
    "flux-10%": ("flux", 0.9),
    "flux+10%": ("flux", 1.1),
    "width-10%": ("width", 0.9),
    "width+10%": ("width", 1.1),
}
_PLANT_PARAMETER = {"natural_frequency": 0, "damping": 1}  # their index in AxisModel's theta
_WHAT = {"natural_frequency": ("the mirror's natural frequency", ""), "damping": ("the mirror's damping ratio", ""),
         "flux": ("the spot's flux", ", its shape kept"), "width": ("the spot's width", ", its flux kept")}
#: The most frames :func:`mismatch_frames` gives the identification.
IDENTIFY_FRAMES = 20


def mismatch_world(env_kwargs: dict, case: str) -> dict:
    """The world ``case`` of :data:`MISMATCH_WORLDS`: the nominal world ``env_kwargs`` with one
    quantity off by its factor ``c``.

    - ``natural_frequency``, ``damping``: every axis's plant, in the nominal's own state
      coordinates with its DC gain and output matrix kept
      (:meth:`estimators.sysid.model.AxisModel.plant` of ``(c omega, zeta, gain)`` or
      ``(omega, c zeta, gain)``), so that a state means the same in the world as in the model;
    - ``flux``: the camera's kernel ``kernel.scaled(flux=c)``, ``Psi' = c Psi`` (the same shape);
    - ``width``: ``kernel.scaled(flux=1 / c^2, width=c)``,
      ``Psi'(eta) = Psi(eta0 + (eta - eta0) / c) / c^2``: the PSF stretched by ``c`` about its
      centre at the same flux (``kernel.flux`` unchanged, its standard deviations times ``c``);
    - ``exact``: the nominal world itself.

    Args:
        env_kwargs: the nominal world (the env's arguments).
        case: a key of :data:`MISMATCH_WORLDS`.

    Returns:
        The world's env arguments (a new dict; ``env_kwargs`` is not changed).

    Raises:
        ValueError: an unknown case, or (from :class:`~estimators.sysid.model.AxisModel`) a
            plant that is not a resonant second-order axis.
    """
    if case not in MISMATCH_WORLDS:
        raise ValueError(f"mismatch: unknown world {case!r}; known: {', '.join(MISMATCH_WORLDS)}")
    what, c = MISMATCH_WORLDS[case]
    plants, _, camera, _ = resolve_model(env_kwargs.get("plant"), env_kwargs.get("timing"),
                                         env_kwargs.get("camera"), env_kwargs.get("axes", 1))
    world = dict(env_kwargs)
    if what in _PLANT_PARAMETER:
        moved = []
        for a, plant in enumerate(plants):
            model = AxisModel.from_plant(plant, f"plant[{a}]")
            theta = model.theta0.copy()
            theta[_PLANT_PARAMETER[what]] *= c
            moved.append(model.plant(theta))
        world["plant"] = moved
    elif what == "flux":
        world["camera"] = dataclasses.replace(camera, kernel=camera.kernel.scaled(flux=c))
    elif what == "width":
        world["camera"] = dataclasses.replace(camera, kernel=camera.kernel.scaled(flux=1.0 / (c * c), width=c))
    return world


def mismatch_frames(J: int) -> tuple[int, int]:
    """The mismatch sweep's split of J frames: ``(n, first)``, the identification's frames
    ``0 .. n - 1`` (``n = min(IDENTIFY_FRAMES, J // 2)``) and the first scored frame
    ``first = min(n + STEADY_FROM, J - 1)`` (the identified IBE's start-up left out, as the
    others' sweeps leave out frames 0 .. 2); every estimator is scored on ``first .. J - 1``.

    Raises:
        ValueError: fewer than 4 frames (the identification needs 2, and a frame after them).
    """
    if J < 4:
        raise ValueError(f"max_frames: the mismatch sweep identifies a model from the first half of each episode "
                         f"and scores the rest, which needs at least 4 frames, got {J}")
    n = min(IDENTIFY_FRAMES, J // 2)
    return n, min(n + STEADY_FROM, J - 1)


#: The stray-motion sweep's first scored frame: every estimator's start-up is over, and the
#: changing light is scored on what follows.
MOTION_FROM = 6
#: The error ratio to the clean scene that the figure marks (the default IBE's target).
MOTION_TARGET = 2.0
#: The stray-motion sweep's families: name -> (the light, its parameter), for tables and figures.
MOTION_FAMILIES: dict[str, tuple[str, str]] = {
    "drift": ("a reflection drifting across the streak's path (peak 500, sigma 150 px)", "speed v (px/frame)"),
    "switch": ("light far from the path switching on and off (peak 1500 at (0, 0), sigma 90 px)",
               "frames between switches h (on h, off h)"),
    "ramp": ("light brightening from the sensor's edge over the path (peak 500 at (0, 0), sigma 600 px)",
             "ramp time T (frames from frame 6 to the peak)"),
}
REFLECTION = (500.0, 150.0)  # peak (a third of the streak's ~1500 counts), sigma (px)
FAR_LIGHT = (1500.0, 90.0)  # at the sensor's corner (0, 0): the stray-far sweep's light at its brightest
EDGE_LIGHT = (500.0, 600.0)  # at (0, 0): the stray-overlap sweep's light at sigma_d = 600, over the path


def motion_case(value: str) -> tuple[str, float | None]:
    """A stray-motion value as ``(family, parameter)``: ``"clean"`` -> ``("clean", None)``,
    ``"drift:50"`` -> ``("drift", 50.0)``.

    Raises:
        ValueError: (naming ``values``) not ``clean`` nor ``FAMILY:NUMBER`` with a family of
            :data:`MOTION_FAMILIES`; a speed that is negative or not finite, a switching
            interval that is not a whole number of frames >= 1, a ramp time not > 0.
    """
    text = str(value).strip()
    if text == "clean":
        return "clean", None
    family, sep, number = text.partition(":")
    if not sep or family not in MOTION_FAMILIES:
        raise ValueError(f"values: unknown stray-motion case {value!r}; give clean or FAMILY:NUMBER, FAMILY one of "
                         f"{', '.join(MOTION_FAMILIES)} (e.g. drift:50, switch:3, ramp:12)")
    try:
        p = float(number)
    except ValueError:
        raise ValueError(f"values: {value!r}: the {family} parameter must be a number, got {number!r}") from None
    if not np.isfinite(p):
        raise ValueError(f"values: {value!r}: the {family} parameter must be finite")
    if family == "drift" and p < 0:
        raise ValueError(f"values: {value!r}: the drift speed must be >= 0 px/frame (it moves towards +x)")
    if family == "switch" and (p < 1 or p != int(p)):
        raise ValueError(f"values: {value!r}: the frames between switches must be a whole number >= 1")
    if family == "ramp" and p <= 0:
        raise ValueError(f"values: {value!r}: the ramp time must be > 0 frames")
    return family, p


def motion_light(camera: Camera, value: str, frames: int) -> Changing | None:
    """The stray light of a stray-motion value on ``camera`` for an episode of ``frames`` frames.

    - ``drift:v``: ``Changing(StrayLight(500, (x0 - v j_mid, y0), 150), velocity=(v, 0))``,
      ``(x0, y0)`` the kernel's rest centre and ``j_mid = (MOTION_FROM + frames - 1) / 2``:
      the centre at frame j is ``(x0 + v (j - j_mid), y0)``;
    - ``switch:h``: ``Changing(StrayLight(1500, (0, 0), 90), profile=Switching(2 h, on=h))``:
      on at frames j with ``j mod 2h < h``;
    - ``ramp:T``: ``Changing(StrayLight(500, (0, 0), 600), profile=Linear(T, start=6))``:
      ``g(j) = clip((j - 6) / T, 0, 1)``;
    - ``clean``: None.

    Every one in frame units (the light constant over an exposure, changed between frames).

    Returns:
        A :class:`blur_env.Changing`, or None for ``clean``.

    Raises:
        ValueError: a value :func:`motion_case` refuses.
    """
    family, p = motion_case(value)
    if family == "clean":
        return None
    if family == "drift":
        x0, y0 = (float(c) for c in camera.kernel.center)
        mid = (MOTION_FROM + frames - 1) / 2
        light = StrayLight(peak=REFLECTION[0], center=(x0 - p * mid, y0), sigma=REFLECTION[1])
        return Changing(light, velocity=(p, 0.0), unit="frame")
    if family == "switch":
        light = StrayLight(peak=FAR_LIGHT[0], center=(0.0, 0.0), sigma=FAR_LIGHT[1])
        return Changing(light, profile=Switching(period=2.0 * p, on=p), unit="frame")
    light = StrayLight(peak=EDGE_LIGHT[0], center=(0.0, 0.0), sigma=EDGE_LIGHT[1])
    return Changing(light, profile=Linear(duration=p, start=float(MOTION_FROM)), unit="frame")


def stray_motion_world(env_kwargs: dict, value: str) -> dict:
    """The world of a stray-motion value: ``env_kwargs`` with its camera's stray light
    replaced by :func:`motion_light` (a new dict; ``env_kwargs`` is not changed).

    Raises:
        ValueError: a value :func:`motion_case` refuses.
    """
    camera = env_kwargs.get("camera") or Camera()
    frames = int(env_kwargs.get("max_frames") or PAPER_FRAMES)
    return {**env_kwargs, "camera": dataclasses.replace(camera, stray_light=motion_light(camera, value, frames))}


def _motion_description(value, env_kwargs: dict) -> str:
    """What the light of a stray-motion value is, in words (config.json's ``lights``)."""
    family, p = motion_case(value)
    if family == "clean":
        return "no stray light: the reference of every clean_ratio"
    if family == "drift":
        frames = int(env_kwargs.get("max_frames") or PAPER_FRAMES)
        return (f"{MOTION_FAMILIES[family][0]}: its centre moves {p:g} px/frame along x, over the spot's rest centre "
                f"at frame {(MOTION_FROM + frames - 1) / 2:g}")
    if family == "switch":
        return f"{MOTION_FAMILIES[family][0]}: on {p:g} frames, off {p:g} frames, on from frame 0"
    return f"{MOTION_FAMILIES[family][0]}: dark until frame {MOTION_FROM}, at its peak from frame {MOTION_FROM + p:g}"


def _motion_light_config(value, env_kwargs: dict) -> dict:
    """config.json's ``lights[value]``: the light in words and as a config's
    ``[camera.stray_light_changing]`` table (:meth:`blur_env.Changing.to_dict`; None: clean)."""
    light = stray_motion_world(env_kwargs, value)["camera"].stray_light
    return {"description": _motion_description(value, env_kwargs),
            "stray_light_changing": None if light is None else light.to_dict()}


def motion_frames(J: int) -> int:
    """The stray-motion sweep's first scored frame, :data:`MOTION_FROM`, checked against J.

    Raises:
        ValueError: (naming ``max_frames``) J <= MOTION_FROM: no frame to score.
    """
    if J <= MOTION_FROM:
        raise ValueError(f"max_frames: the stray-motion sweep scores frames {MOTION_FROM} .. J - 1, which needs at "
                         f"least {MOTION_FROM + 1} frames, got {J}")
    return MOTION_FROM


@dataclass(frozen=True)
class Sweep:
    """One sweep: its values (``quick``: the small grid), what a value changes (``camera``:
    the camera of a value; ``world``: instead, the world's env arguments of a value), the
    axis label, and what each non-numeric value (a case, such as ``blob``) is, for the
    figure's legend."""

    values: tuple
    quick: tuple
    camera: Callable | None
    label: str
    cases: tuple[tuple[str, str], ...] = ()
    world: Callable | None = None


SWEEPS: dict[str, Sweep] = {
    "stray-far": Sweep((0, 5, 10, 15, 25, 50, 150, 500, 1500), (0, 50, 1500), _far, "stray-light peak d (counts)"),
    "stray-overlap": Sweep((0, 100, 350, 600, 850, "blob"), (0, 350, "blob"), _overlap, "stray-light sigma_d (px)",
                           (("blob", "peak 333 at (850, 0) px, sigma 200 px: on the streak's path"),)),
    "noise": Sweep((1, 2, 5, 10, 20), (2, 20), _noise, "read noise (counts)"),
    "mismatch": Sweep(tuple(MISMATCH_WORLDS), ("exact", "omega+5%", "flux+10%", "width-10%"), None,
                      "the world (the estimators' model: the exact one)",
                      tuple((k, f"{_WHAT[w][0]} x{c:g}{_WHAT[w][1]}" if w in _WHAT else "the estimators' model")
                            for k, (w, c) in MISMATCH_WORLDS.items()), mismatch_world),
    "stray-motion": Sweep(
        ("clean", "drift:0", "drift:10", "drift:25", "drift:50", "drift:100", "switch:1", "switch:2", "switch:3",
         "switch:6", "switch:12", "ramp:3", "ramp:6", "ramp:12", "ramp:24"),
        ("clean", "drift:50", "switch:3", "ramp:12"), None,
        "the stray light's change: drift speed (px/frame), frames between switches, ramp time (frames)",
        (("clean", "no stray light: the reference of every ratio"),), stray_motion_world),
}
#: The first scored frame of the sweeps that do not score from :data:`.metrics.STEADY_FROM`.
SCORED_FROM = {"stray-motion": MOTION_FROM}


@dataclass
class SweepResult:
    """``rows``: one dict per (value, estimator) with :data:`CSV_COLUMNS` (and, for the noise
    sweep, ``rmse_i``, ``crlb_i``); ``config``: the JSON of the configuration."""

    name: str
    rows: list[dict]
    config: dict

    def csv(self) -> str:
        """The rows as CSV text (``results.csv``)."""
        extra = sorted({k for r in self.rows for k in r} - set(CSV_COLUMNS), key=_column_order)
        cols = list(CSV_COLUMNS) + extra
        lines = [",".join(cols)]
        for r in self.rows:
            lines.append(",".join(_cell(r.get(c, "")) for c in cols))
        return "\n".join(lines) + "\n"


def _column_order(c: str):
    return (c.rstrip("0123456789"), int(c[len(c.rstrip("0123456789")):] or 0))


def _cell(v) -> str:
    if isinstance(v, float):
        return repr(v) if np.isfinite(v) else ""
    return str(v)


def _world(name: str, value, env_kwargs: dict) -> dict:
    from blur_env import Camera

    spec = SWEEPS[name]
    if spec.world is not None:
        return spec.world(env_kwargs, value)
    camera = env_kwargs.get("camera") or Camera()
    return {**env_kwargs, "camera": spec.camera(camera, value)}


def _evaluate(episode: Episode, names: Sequence[str], model: dict) -> dict:
    """:func:`.runner.evaluate` of ``names``, the :data:`VARIANTS` among them on their own
    model; in the order of ``names``."""
    plain = [n for n in names if n in ESTIMATORS]
    runs = evaluate(episode, plain, model) if plain else {}
    for n in names:
        if n in VARIANTS:
            base, extra, _ = VARIANTS[n]
            runs[n] = evaluate(episode, [base], {**model, **extra})[base]
    return {n: runs[n] for n in names}


def run_task(name: str, value, seed: int, env_kwargs: dict, estimators: Sequence[str]) -> dict:
    """One (value, seed): the episode and every estimator's steady-state figures.

    Returns:
        ``{estimator: {"e": (n,) steady-state eq. 33 errors, "seconds": s, and for the
        noise, mismatch and stray-motion sweeps "sq_err": (n,) summed squared errors of
        x(j, 0) over the steady (scored) frames, "count": frames times axes; for the noise sweep "crlb": (n,)
        summed bound diagonals; for ``ibe_id`` "identify_seconds"}}``.
    """
    if name == "mismatch":
        return _mismatch_task(value, seed, env_kwargs, estimators)
    world = _world(name, value, env_kwargs)
    episode = simulate(world, seed)
    model = estimator_model(world)
    runs = _evaluate(episode, estimators, model)
    out = {}
    N, J = episode.inputs.shape[1], episode.n_frames
    first, last = steady_frames(J, SCORED_FROM.get(name, STEADY_FROM))
    steady = range(first, last + 1)
    truth = episode.states[::N][:J]
    bound = None
    if name == "noise":
        lifted = lift(model["plant"], model["timing"], model["axes"])
        bound = np.array([
            np.diag(cramer_rao_bound(lifted, model["camera"], truth[j], episode.inputs[j])) for j in steady
        ])
    n = len(truth[0]) // model["axes"]
    for est, r in runs.items():
        row = {"e": steady_state(r["post"]["e"], first), "seconds": r["seconds_per_update"]}
        if name in ("noise", "stray-motion"):
            err = (r["post"]["starts"][list(steady)] - truth[list(steady)]) ** 2
            row["sq_err"] = err.reshape(len(err), -1, n).sum(axis=(0, 1))
            row["count"] = len(err) * model["axes"]
        if bound is not None:
            row["crlb"] = bound.reshape(len(bound), -1, n).sum(axis=(0, 1))
            row["sq_ratio"] = (err / bound).reshape(len(err), -1, n).sum(axis=(0, 1))
        out[est] = row
    return out


def _identified(episode: Episode, model: dict, n: int, lifted) -> dict:
    """``ibe_id``: :func:`estimators.identify` on a Recording of the first ``n`` frames with
    the nominal ``model``, then the default IBE on the identified model from a cold start on
    frames ``n ..``; its run (:func:`.runner.evaluate`'s entry, its arrays padded with NaN
    over frames ``0 .. n - 1``) and ``identify_seconds``."""
    N, axes = episode.inputs.shape[1], model["axes"]
    rec = Recording(frames=episode.frames[:n], inputs=episode.inputs[:n], timing=model["timing"],
                    camera=model["camera"], plants=tuple(model["plant"]))
    t0 = time.perf_counter()
    identification = identify(rec)
    seconds = time.perf_counter() - t0
    # the rest as an episode of its own; its guess (used by evaluate's own e, not scored
    # here) is the common guess moved by the known inputs, what a user without frames knows
    guess = fast_trajectory(lifted, episode.guess, episode.inputs[:n].reshape(-1, axes))[-1]
    rest = dataclasses.replace(episode, frames=episode.frames[n:], inputs=episode.inputs[n:],
                               states=episode.states[n * N:], guess=guess)
    run = evaluate(rest, ["ibe"], identification.model_kwargs())["ibe"]
    post = run["post"]
    pad = np.full((n, post["starts"].shape[1]), np.nan)
    post = {**post, "starts": np.concatenate([pad, post["starts"]]),
            "trajectory": np.concatenate([np.repeat(pad, N, axis=0), post["trajectory"]])}
    return {**run, "post": post, "identify_seconds": seconds}


def _mismatch_task(value, seed: int, env_kwargs: dict, estimators: Sequence[str]) -> dict:
    """One (world, seed) of the mismatch sweep: the episode in the world ``value``, every
    estimator on the nominal model (``env_kwargs``'s), scored on the frames
    :func:`mismatch_frames` gives (see :func:`run_task` for the result)."""
    episode = simulate(mismatch_world(env_kwargs, value), seed)
    model = estimator_model(env_kwargs)
    J, N = episode.n_frames, episode.inputs.shape[1]
    n_id, first = mismatch_frames(J)
    lifted = lift(model["plant"], model["timing"], model["axes"])
    runs = _evaluate(episode, [e for e in estimators if e != "ibe_id"], model)
    if "ibe_id" in estimators:
        runs["ibe_id"] = _identified(episode, model, n_id, lifted)
    truth = episode.states[::N][:J]
    guess = period_trajectories(lifted, episode.guess[None], episode.inputs[:1])
    n = lifted.n
    out = {}
    for est in estimators:
        r = runs[est]
        e = normalized_errors(episode.states, r["post"]["trajectory"], guess, N, n)[:, first:]
        err = (r["post"]["starts"][first:J] - truth[first:]) ** 2
        out[est] = {"e": np.mean(e, axis=1), "seconds": r["seconds_per_update"],
                    "sq_err": err.reshape(len(err), -1, n).sum(axis=(0, 1)), "count": len(err) * model["axes"]}
        if "identify_seconds" in r:
            out[est]["identify_seconds"] = r["identify_seconds"]
    return out


def check_sweep(name: str, env_kwargs: dict, estimators: Iterable[str] | None = None) -> list[str]:
    """The sweep's estimators (None: its default ones), checked against the sweep and its
    world before anything runs.

    Returns:
        The estimators' names, in order, without repeats.

    Raises:
        ValueError: an unknown sweep or estimator, an estimator another sweep only runs
            (``ibe_id``), a world the mismatch sweep cannot move (fewer than 4 frames,
            a plant that is not a resonant second-order axis), or fewer than 7 frames for
            the stray-motion sweep (it scores frames 6 .. J - 1).
    """
    if name not in SWEEPS:
        raise ValueError(f"sweep: unknown sweep {name!r}; known: {', '.join(SWEEPS)}")
    if estimators is None:
        estimators = DEFAULT_ESTIMATORS.get(name, BASIC_ESTIMATORS)
    names = check_names(estimators, SWEEP_ESTIMATORS)
    for n in names:
        if SWEEP_ONLY.get(n, name) != name:
            raise ValueError(f"estimators: {n} runs in the {SWEEP_ONLY[n]} sweep only, not in {name}")
    if name == "mismatch":
        mismatch_frames(int(env_kwargs.get("max_frames") or PAPER_FRAMES))
        mismatch_world(env_kwargs, "omega+5%")  # a plant it cannot move is refused here, not in a worker
    if name == "stray-motion":
        motion_frames(int(env_kwargs.get("max_frames") or PAPER_FRAMES))
        for family in ("drift:50", "switch:3", "ramp:12"):  # a camera that refuses the light, here
            stray_motion_world(env_kwargs, family)
    return names


def _pooled_rmse(row: dict, per_seed: list, est: str) -> None:
    """``rmse_i`` of x_i(j, 0) over the scored frames of every seed, into ``row``."""
    count = sum(r[est]["count"] for r in per_seed)
    sq = np.sum([r[est]["sq_err"] for r in per_seed], axis=0)
    for k in range(len(sq)):
        row[f"rmse{k + 1}"] = float(np.sqrt(sq[k] / count))


def _exact_ratios(rows: list[dict]) -> None:
    """``exact_ratio_i``: each row's ``rmse_i`` over the default IBE's in the exact world
    (when both are in the sweep)."""
    ref = next((r for r in rows if r["value"] == "exact" and r["estimator"] == "ibe"), None)
    if ref is None:
        return
    for r in rows:
        k = 1
        while f"rmse{k}" in r:
            r[f"exact_ratio{k}"] = r[f"rmse{k}"] / ref[f"rmse{k}"] if ref[f"rmse{k}"] > 0 else float("nan")
            k += 1


def _clean_ratios(rows: list[dict]) -> None:
    """The stray-motion sweep's rows completed: ``family``, ``parameter`` (the value's, not
    for ``clean``) and ``clean_ratio_i``, each row's ``rmse_i`` over the same estimator's in
    the clean scene (the same seeds)."""
    clean = {r["estimator"]: r for r in rows if str(r["value"]) == "clean"}
    for r in rows:
        family, p = motion_case(r["value"])
        r["family"] = family
        if p is not None:
            r["parameter"] = p
        ref = clean[r["estimator"]]
        k = 1
        while f"rmse{k}" in r:
            r[f"clean_ratio{k}"] = r[f"rmse{k}"] / ref[f"rmse{k}"] if ref[f"rmse{k}"] > 0 else float("nan")
            k += 1


def _value_row(name: str, value, est: str, per_seed: list[dict]) -> dict:
    """The row of one (value, estimator) from its tasks' results (one per seed)."""
    e = np.array([r[est]["e"] for r in per_seed])  # (seeds, n)
    row: dict = {"sweep": name, "estimator": est, "value": value, "seeds": len(per_seed)}
    for k in range(e.shape[1]):
        row[f"e{k + 1}_mean"] = float(np.mean(e[:, k]))
        row[f"e{k + 1}_std"] = float(np.std(e[:, k]))
    row["seconds_per_update"] = float(np.mean([r[est]["seconds"] for r in per_seed]))
    if "sq_err" in per_seed[0][est]:
        _pooled_rmse(row, per_seed, est)
    if name == "noise":
        count = sum(r[est]["count"] for r in per_seed)
        bound = np.sum([r[est]["crlb"] for r in per_seed], axis=0)
        ratio = np.sum([r[est]["sq_ratio"] for r in per_seed], axis=0)
        for k in range(len(bound)):
            row[f"crlb{k + 1}"] = float(np.sqrt(bound[k] / count))
            row[f"efficiency{k + 1}"] = float(np.sqrt(ratio[k] / count))
    if "identify_seconds" in per_seed[0][est]:
        row["identify_seconds"] = float(np.mean([r[est]["identify_seconds"] for r in per_seed]))
    return row


def _sweep_config(name: str, grid: list, names: list[str], env_kwargs: dict) -> dict:
    """What config.json says of the mismatch and the stray-motion sweeps beyond the others."""
    extra: dict = {}
    J = env_kwargs.get("max_frames") or PAPER_FRAMES
    if name == "mismatch":
        n_id, first = mismatch_frames(J)
        cases = dict(SWEEPS[name].cases)
        extra["steady_state_frames"] = [first, J - 1]
        extra["identify_frames"] = n_id if "ibe_id" in names else None
        extra["worlds"] = {v: cases[v] for v in grid if v in cases}
        extra["model"] = "every estimator gets the nominal model: the exact world's"
    if name == "stray-motion":
        extra["families"] = {f: {"light": light, "parameter": what} for f, (light, what) in MOTION_FAMILIES.items()}
        extra["lights"] = {v: _motion_light_config(v, env_kwargs) for v in grid}
        extra["model"] = "every estimator gets the world without its stray light: it is told nothing of it"
        extra["reference"] = ("clean_ratio_i: rmse_i over the same estimator's rmse_i in the clean scene "
                              "(no stray light, the same seeds)")
        extra["target_ratio"] = MOTION_TARGET
    return extra


def sweep(
    name: str,
    env_kwargs: dict | None = None,
    seeds: int | Sequence[int] = 10,
    *,
    quick: bool = False,
    values: Iterable | None = None,
    estimators: Iterable[str] | None = None,
    n_jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
) -> SweepResult:
    """Run a sweep.

    Args:
        name: a key of :data:`SWEEPS`.
        env_kwargs: the base world (default :func:`.episode.paper_setup`; ``quick``: 12 frames).
        seeds: a number of seeds (0, 1, ...) or the seeds.
        quick: the sweep's small grid.
        values: the values to sweep instead of the sweep's grid.
        estimators: names of :data:`SWEEP_ESTIMATORS`: :data:`.runner.ESTIMATORS`, ``ibe_fixed``
            (the IBE with ``nuisance=None``) and, in the mismatch sweep only, ``ibe_id``
            (None: ``mbe1``, ``mbe2``, ``ibe``, ``ibe_plain``; for the noise sweep
            ``ibe_frame`` too; for the mismatch sweep :data:`MISMATCH_ESTIMATORS`).
        n_jobs: joblib workers (None: every core; 1: run here, in order).
        scheduler: the address of a Dask scheduler (``tcp://host:8786``); runs there instead.
        progress: a progress bar on stderr.

    Returns:
        A :class:`SweepResult`.

    Raises:
        ValueError: an unknown sweep or estimator, an estimator the sweep does not run, no
            seed or a negative one, a world the mismatch sweep cannot use
            (:func:`check_sweep`), or for the stray-motion sweep a value :func:`motion_case`
            refuses (its grid gets ``clean``, the reference of the ratios, first if missing).
    """
    if name not in SWEEPS:
        raise ValueError(f"sweep: unknown sweep {name!r}; known: {', '.join(SWEEPS)}")
    spec = SWEEPS[name]
    if env_kwargs is None:
        env_kwargs = paper_setup(frames=QUICK_FRAMES) if quick else paper_setup()
    names = check_sweep(name, env_kwargs, estimators)
    seed_list = list(range(int(seeds))) if np.isscalar(seeds) else [int(s) for s in seeds]
    if not seed_list or min(seed_list) < 0:
        raise ValueError(f"seeds: need at least one seed, all >= 0, got {seeds!r}")
    grid = list(values) if values is not None else list(spec.quick if quick else spec.values)
    if name == "stray-motion":
        grid = [str(v).strip() for v in grid]
        for v in grid:
            motion_case(v)
        if "clean" not in grid:  # the reference of every ratio runs on the same seeds
            grid.insert(0, "clean")
    tasks = [(name, v, s, env_kwargs, names) for v in grid for s in seed_list]
    results = run_tasks(run_task, tasks, n_jobs, scheduler, progress, desc="sweep")
    rows = []
    for i, v in enumerate(grid):
        per_seed = results[i * len(seed_list):(i + 1) * len(seed_list)]
        rows.extend(_value_row(name, v, est, per_seed) for est in names)
    if name == "mismatch":
        _exact_ratios(rows)
    if name == "stray-motion":
        _clean_ratios(rows)
    J = env_kwargs.get("max_frames") or PAPER_FRAMES
    extra = {
        "sweep": name, "values": [str(v) for v in grid], "value": spec.label, "quick": bool(quick),
        "backend": "dask" if scheduler else ("serial" if n_jobs == 1 else "joblib"),
        "steady_state_frames": list(steady_frames(J, SCORED_FROM.get(name, STEADY_FROM))),
        "states": state_names(estimator_model(env_kwargs)["plant"]),
        **_sweep_config(name, grid, names, env_kwargs),
    }
    config = describe_config(env_kwargs, seed_list, extra)
    descriptions = {**config["estimators"], **{k: v[2] for k, v in VARIANTS.items()}, "ibe_id": IDENTIFIED_DESCRIPTION}
    config["estimators"] = {k: v for k, v in descriptions.items() if k in names}
    return SweepResult(name, rows, config)


def sweep_table(result: SweepResult) -> str:
    """The printed table: steady-state e1, e2 (mean +- std over seeds) per value and estimator;
    for the noise sweep the RMS errors, bounds and efficiencies, for the mismatch sweep the
    RMS errors and their ratios to the default IBE's in the exact world, for the
    stray-motion sweep the RMS errors and their ratios to the same estimator's in the clean
    scene."""
    rows = result.rows
    states = sorted({k[:-5] for r in rows for k in r if k.endswith("_mean")}, key=_column_order)
    noise = any("crlb1" in r for r in rows)
    ratio, over, w, note = next(
        ((key, over, w, note) for key, over, w, note in (
            ("exact_ratio", "ibe", 8, "x_i/ibe: rmse_i over the default IBE's in the exact world"),
            ("clean_ratio", "clean", 10, "x_i/clean: rmse_i over the same estimator's in the clean scene (no stray "
                                         "light, the same seeds)"))
         if any(f"{key}1" in r for r in rows)), (None, "", 0, ""))
    rmse = any("rmse1" in r for r in rows) and not noise
    width = max(8, *(len(str(r["value"])) for r in rows))
    head = f"{'value':>{width}s} {'estimator':10s}" + "".join(f"{s + ' mean +- std':>22s}" for s in states)
    if noise:
        head += "".join(f"{f'rmse{k + 1}':>10s}{f'crlb{k + 1}':>10s}{f'eff{k + 1}':>7s}" for k in range(len(states)))
    if rmse:
        head += "".join(f"{f'rmse{k + 1}':>10s}" + (f"{f'x{k + 1}/{over}':>{w}s}" if ratio else "")
                        for k in range(len(states)))
    head += f"{'ms/update':>11s}"
    first, last = result.config["steady_state_frames"]
    lines = [f"sweep {result.name}: {result.config['value']}, {rows[0]['seeds']} seeds, "
             f"steady state = frames {first} .. {last}", head]
    if ratio:
        lines.insert(1, note)
    for r in rows:
        line = f"{r['value']!s:>{width}s} {r['estimator']:10s}" + "".join(
            f"{r[s + '_mean']:>12.4f} +-{r[s + '_std']:<8.4f}" for s in states
        )
        if noise:
            line += "".join(
                f"{r[f'rmse{k + 1}']:>10.3g}{r[f'crlb{k + 1}']:>10.3g}{r[f'efficiency{k + 1}']:>7.2f}"
                for k in range(len(states))
            )
        if rmse:
            line += "".join(f"{r[f'rmse{k + 1}']:>10.3g}" + (f"{r[f'{ratio}{k + 1}']:>{w}.3g}" if ratio else "")
                            for k in range(len(states)))
        lines.append(line + f"{1e3 * r['seconds_per_update']:>11.2f}")
    return "\n".join(lines)
