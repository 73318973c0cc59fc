"""``blur-env sweep``: steady-state errors over a parameter, on many seeds, in parallel.

| sweep           | value                     | the world (the paper's setup, plus)                        |
|-----------------|---------------------------|------------------------------------------------------------|
| `stray-far`     | peak d (counts per frame) | ``StrayLight(d, (0, 0), sigma 90)`` beside the streak      |
|                 |                           | (Fig. 12-14)                                               |
| `stray-overlap` | sigma_d (px), or ``blob`` | ``StrayLight(500, (0, 0), sigma_d)`` from the sensor edge  |
|                 |                           | over the streak (Fig. 15-17); ``blob``:                    |
|                 |                           | ``StrayLight(333, (850, 0), 200)`` on the streak's path    |
| `noise`         | read noise (counts)       | the camera's read noise; shot noise at its gain kept       |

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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from blur_env import StrayLight

from ..core.lifting import lift
from ..core.streak import cramer_rao_bound
from .comparison import describe_config
from .episode import estimator_model, paper_setup, simulate
from .metrics import state_names, steady_frames, steady_state
from .parallel import run_tasks
from .runner import check_names, evaluate

__all__ = ["SWEEPS", "SWEEP_ESTIMATORS", "Sweep", "SweepResult", "sweep", "sweep_table", "CSV_COLUMNS"]

SWEEP_ESTIMATORS = ("mbe1", "mbe2", "ibe", "ibe_plain", "ibe_frame")
DEFAULT_ESTIMATORS = {"noise": SWEEP_ESTIMATORS}  # the others: all but ibe_frame
BASIC_ESTIMATORS = SWEEP_ESTIMATORS[:4]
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


@dataclass(frozen=True)
class Sweep:
    """One sweep: its values (``quick``: the small grid), what a value changes, the axis label,
    and what each non-numeric value (a case, such as ``blob``) is, for the figure's legend."""

    values: tuple
    quick: tuple
    camera: Callable
    label: str
    cases: tuple[tuple[str, str], ...] = ()


SWEEPS: dict[str, Sweep] = {
    "stray-far": Sweep((0, 5, 10, 15, 25, 50, 150, 500, 1500), (0, 50, 1500), _far, "stray-light peak d (counts)"),
    "stray-overlap": Sweep((0, 100, 350, 600, 850, "blob"), (0, 350, "blob"), _overlap, "stray-light sigma_d (px)",
                           (("blob", "peak 333 at (850, 0) px, sigma 200 px: on the streak's path"),)),
    "noise": Sweep((1, 2, 5, 10, 20), (2, 20), _noise, "read noise (counts)"),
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

    camera = env_kwargs.get("camera") or Camera()
    return {**env_kwargs, "camera": SWEEPS[name].camera(camera, value)}


def run_task(name: str, value, seed: int, env_kwargs: dict, estimators: Sequence[str]) -> dict:
    """One (value, seed): the episode and every estimator's steady-state figures.

    Returns:
        ``{estimator: {"e": (n,) steady-state eq. 33 errors, "seconds": s, and for the
        noise sweep "sq_err": (n,) summed squared errors of x(j, 0) over the steady frames,
        "crlb": (n,) summed bound diagonals, "count": frames}}``.
    """
    world = _world(name, value, env_kwargs)
    episode = simulate(world, seed)
    model = estimator_model(world)
    runs = evaluate(episode, estimators, model)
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
        estimators: names of :data:`.runner.ESTIMATORS` (None: ``mbe1``, ``mbe2``, ``ibe``,
            ``ibe_plain``, and for the noise sweep ``ibe_frame`` too).
        n_jobs: joblib workers (None: every core; 1: run here, in order).
        scheduler: the address of a Dask scheduler (``tcp://host:8786``); runs there instead.
        progress: a progress bar on stderr.

    Returns:
        A :class:`SweepResult`.

    Raises:
        ValueError: an unknown sweep or estimator, no seed or a negative one.
    """
    if name not in SWEEPS:
        raise ValueError(f"sweep: unknown sweep {name!r}; known: {', '.join(SWEEPS)}")
    spec = SWEEPS[name]
    if estimators is None:
        estimators = DEFAULT_ESTIMATORS.get(name, BASIC_ESTIMATORS)
    names = check_names(estimators, SWEEP_ESTIMATORS)
    if env_kwargs is None:
        env_kwargs = paper_setup(frames=QUICK_FRAMES) if quick else paper_setup()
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
            if name == "noise":
                count = sum(r[est]["count"] for r in per_seed)
                sq = np.sum([r[est]["sq_err"] for r in per_seed], axis=0)
                bound = np.sum([r[est]["crlb"] for r in per_seed], axis=0)
                ratio = np.sum([r[est]["sq_ratio"] for r in per_seed], axis=0)
                for k in range(len(sq)):
                    row[f"rmse{k + 1}"] = float(np.sqrt(sq[k] / count))
                    row[f"crlb{k + 1}"] = float(np.sqrt(bound[k] / count))
                    row[f"efficiency{k + 1}"] = float(np.sqrt(ratio[k] / count))
            rows.append(row)
    config = describe_config(env_kwargs, seed_list, {
        "sweep": name, "values": [str(v) for v in grid], "value": spec.label, "quick": bool(quick),
        "backend": "dask" if scheduler else ("serial" if n_jobs == 1 else "joblib"),
        "steady_state_frames": list(steady_frames(env_kwargs.get("max_frames") or 30)),
        "states": state_names(estimator_model(env_kwargs)["plant"]),
    })
    config["estimators"] = {k: v for k, v in config["estimators"].items() if k in names}
    return SweepResult(name, rows, config)


def sweep_table(result: SweepResult) -> str:
    """The printed table: steady-state e1, e2 (mean +- std over seeds) per value and estimator."""
    rows = result.rows
    states = sorted({k[:-5] for r in rows for k in r if k.endswith("_mean")}, key=_column_order)
    noise = any("rmse1" in r for r in rows)
    head = f"{'value':>8s} {'estimator':10s}" + "".join(f"{s + ' mean +- std':>22s}" for s in states)
    if noise:
        head += "".join(f"{f'rmse{k + 1}':>10s}{f'crlb{k + 1}':>10s}{f'eff{k + 1}':>7s}" for k in range(len(states)))
    head += f"{'ms/update':>11s}"
    first, last = result.config["steady_state_frames"]
    lines = [f"sweep {result.name}: {result.config['value']}, {rows[0]['seeds']} seeds, "
             f"steady state = frames {first} .. {last}", head]
    for r in rows:
        line = f"{r['value']!s:>8s} {r['estimator']:10s}" + "".join(
            f"{r[s + '_mean']:>12.4f} +-{r[s + '_std']:<8.4f}" for s in states
        )
        if noise:
            line += "".join(
                f"{r[f'rmse{k + 1}']:>10.3g}{r[f'crlb{k + 1}']:>10.3g}{r[f'efficiency{k + 1}']:>7.2f}"
                for k in range(len(states))
            )
        lines.append(line + f"{1e3 * r['seconds_per_update']:>11.2f}")
    return "\n".join(lines)
