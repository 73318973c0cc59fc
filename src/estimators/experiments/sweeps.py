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
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from blur_env import StrayLight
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
    "CSV_COLUMNS", "IDENTIFY_FRAMES", "MISMATCH_ESTIMATORS", "MISMATCH_WORLDS", "SWEEPS", "SWEEP_ESTIMATORS",
    "SWEEP_ONLY", "Sweep", "SweepResult", "check_sweep", "mismatch_frames", "mismatch_world", "sweep", "sweep_table",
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
}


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
        noise and mismatch sweeps "sq_err": (n,) summed squared errors of x(j, 0) over the
        steady (scored) frames, "count": frames times axes; for the noise sweep "crlb": (n,)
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
    first, last = steady_frames(J)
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
        row = {"e": steady_state(r["post"]["e"]), "seconds": r["seconds_per_update"]}
        if bound is not None:
            err = (r["post"]["starts"][list(steady)] - truth[list(steady)]) ** 2
            row["sq_err"] = err.reshape(len(err), -1, n).sum(axis=(0, 1))
            row["crlb"] = bound.reshape(len(bound), -1, n).sum(axis=(0, 1))
            row["sq_ratio"] = (err / bound).reshape(len(err), -1, n).sum(axis=(0, 1))
            row["count"] = len(err) * model["axes"]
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
            (``ibe_id``), or a world the mismatch sweep cannot move (fewer than 4 frames,
            a plant that is not a resonant second-order axis).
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
            seed or a negative one, or a world the mismatch sweep cannot use
            (:func:`check_sweep`).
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
    tasks = [(name, v, s, env_kwargs, names) for v in grid for s in seed_list]
    results = run_tasks(run_task, tasks, n_jobs, scheduler, progress, desc="sweep")
    rows = []
    for i, v in enumerate(grid):
        per_seed = results[i * len(seed_list):(i + 1) * len(seed_list)]
        for est in names:
            e = np.array([r[est]["e"] for r in per_seed])  # (seeds, n)
            row: dict = {"sweep": name, "estimator": est, "value": v, "seeds": len(seed_list)}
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
            rows.append(row)
    if name == "mismatch":
        _exact_ratios(rows)
    J = env_kwargs.get("max_frames") or PAPER_FRAMES
    extra = {
        "sweep": name, "values": [str(v) for v in grid], "value": spec.label, "quick": bool(quick),
        "backend": "dask" if scheduler else ("serial" if n_jobs == 1 else "joblib"),
        "steady_state_frames": list(steady_frames(J)),
        "states": state_names(estimator_model(env_kwargs)["plant"]),
    }
    if name == "mismatch":
        n_id, first = mismatch_frames(J)
        extra["steady_state_frames"] = [first, J - 1]
        extra["identify_frames"] = n_id if "ibe_id" in names else None
        extra["worlds"] = {v: dict(spec.cases)[v] for v in grid if v in dict(spec.cases)}
        extra["model"] = "every estimator gets the nominal model: the exact world's"
    config = describe_config(env_kwargs, seed_list, extra)
    descriptions = {**config["estimators"], **{k: v[2] for k, v in VARIANTS.items()}, "ibe_id": IDENTIFIED_DESCRIPTION}
    config["estimators"] = {k: v for k, v in descriptions.items() if k in names}
    return SweepResult(name, rows, config)


def sweep_table(result: SweepResult) -> str:
    """The printed table: steady-state e1, e2 (mean +- std over seeds) per value and estimator;
    for the noise sweep the RMS errors, bounds and efficiencies, for the mismatch sweep the
    RMS errors and their ratios to the default IBE's in the exact world."""
    rows = result.rows
    states = sorted({k[:-5] for r in rows for k in r if k.endswith("_mean")}, key=_column_order)
    noise = any("crlb1" in r for r in rows)
    ratios = any("exact_ratio1" in r for r in rows)
    rmse = any("rmse1" in r for r in rows) and not noise
    width = max(8, *(len(str(r["value"])) for r in rows))
    head = f"{'value':>{width}s} {'estimator':10s}" + "".join(f"{s + ' mean +- std':>22s}" for s in states)
    if noise:
        head += "".join(f"{f'rmse{k + 1}':>10s}{f'crlb{k + 1}':>10s}{f'eff{k + 1}':>7s}" for k in range(len(states)))
    if rmse:
        head += "".join(f"{f'rmse{k + 1}':>10s}" + (f"{f'x{k + 1}/ibe':>8s}" if ratios else "")
                        for k in range(len(states)))
    head += f"{'ms/update':>11s}"
    first, last = result.config["steady_state_frames"]
    lines = [f"sweep {result.name}: {result.config['value']}, {rows[0]['seeds']} seeds, "
             f"steady state = frames {first} .. {last}", head]
    if ratios:
        lines.insert(1, "x_i/ibe: rmse_i over the default IBE's in the exact world")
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
            line += "".join(f"{r[f'rmse{k + 1}']:>10.3g}" + (f"{r[f'exact_ratio{k + 1}']:>8.3g}" if ratios else "")
                            for k in range(len(states)))
        lines.append(line + f"{1e3 * r['seconds_per_update']:>11.2f}")
    return "\n".join(lines)
