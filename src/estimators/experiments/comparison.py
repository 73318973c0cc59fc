"""``blur-env compare``: the paper's convergence results (Sec. IX-C, Fig. 9-11) on the same episodes.

Five estimates, from four estimator runs per episode (:mod:`.runner`):

| name        | what                                                                  |
|-------------|-----------------------------------------------------------------------|
| `mbe1`      | MBE1, a posteriori                                                    |
| `mbe2`      | MBE2 (``MomentEKF(order=2)``), a posteriori                           |
| `ibe_prior` | the default IBE, a priori: period j from the frames before j          |
| `ibe_post`  | the default IBE, a posteriori: period j with frame j                  |
| `ibe_plain` | the paper's IBE (one frame, least squares, no background), a posteriori |

For each: eq. 33's normalized errors e_i(j) per frame (the mean over seeds, and each
seed's in ``per_seed``, for the figures' spread), their steady-state mean over frames
3 .. J - 1 (the mean and standard deviation over seeds), the cost per frame
``||Y_j - C_hat(x(j, 0))||^2`` and the wall time per update. ``config["states"]`` says what
each state is (:func:`.metrics.state_names`: on the paper's mirror e1 is the rate's error,
e2 the output's).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

import blur_env

from .episode import START_FRACTION, Episode, estimator_model, paper_setup, setup_dict, simulate
from .metrics import state_names, steady_frames, steady_state
from .runner import ESTIMATORS, check_names, evaluate

__all__ = ["COMPARED", "Comparison", "compare", "compare_table", "describe_config"]

# name -> (the run it comes from, which estimate)
COMPARED: dict[str, tuple[str, str]] = {
    "mbe1": ("mbe1", "post"),
    "mbe2": ("mbe2", "post"),
    "ibe_prior": ("ibe", "prior"),
    "ibe_post": ("ibe", "post"),
    "ibe_plain": ("ibe_plain", "post"),
}
LABELS = {
    "mbe1": "MBE1", "mbe2": "MBE2", "ibe_prior": "IBE a priori", "ibe_post": "IBE a posteriori",
    "ibe_plain": "IBE plain (paper)",
}
EXCITATION = (
    "a(k) = 0.3 sin(2 pi 1 Hz t) + 0.2 sin(2 pi 7 Hz t), t = k Tf (second axis: cosines), "
    "normalized actions (blur_env.cli.excitation)"
)


@dataclass
class Comparison:
    """What :func:`compare` found.

    Attributes:
        results: the JSON layout of ``results.json``.
        episodes: the episodes, one per seed.
        runs: per seed, :func:`.runner.evaluate`'s output (for the figures).
    """

    results: dict
    episodes: list[Episode]
    runs: list[dict]


def describe_config(env_kwargs: dict, seeds: Sequence[int], extra: dict | None = None) -> dict:
    """The JSON ``config`` block: the setup as a hardware config, the seeds, the protocol."""
    out = {
        "blur_env_version": blur_env.__version__,
        "setup": setup_dict(env_kwargs),
        "seeds": [int(s) for s in seeds],
        "excitation": EXCITATION,
        "start": (
            f"x(0): the env's seeded draw scaled to a free output peak of {START_FRACTION} of the room "
            "to the sensor edge; initial guess x_hat(0, 0): at rest at t = 0, moved by the known inputs"
        ),
        "estimators": {k: v.description for k, v in ESTIMATORS.items()},
    }
    out.update(extra or {})
    return out


def compare(
    env_kwargs: dict | None = None,
    seeds: int | Sequence[int] = 5,
    estimators: Iterable[str] = tuple(COMPARED),
    progress: bool = False,
) -> Comparison:
    """Run the comparison.

    Args:
        env_kwargs: the world (default :func:`.episode.paper_setup`).
        seeds: a number of seeds (0, 1, ...) or the seeds themselves.
        estimators: names of :data:`COMPARED`.
        progress: show a progress bar (tqdm, on stderr).

    Returns:
        A :class:`Comparison`.

    Raises:
        ValueError: an unknown estimator name, no seed, or a negative seed.
    """
    env_kwargs = paper_setup() if env_kwargs is None else env_kwargs
    names = check_names(estimators, COMPARED)
    seed_list = list(range(int(seeds))) if np.isscalar(seeds) else [int(s) for s in seeds]
    if not seed_list or min(seed_list) < 0:
        raise ValueError(f"seeds: need at least one seed, all >= 0, got {seeds!r}")
    runs_needed = [r for r in ESTIMATORS if any(COMPARED[n][0] == r for n in names)]
    episodes, runs = [], []
    for s in tqdm(seed_list, desc="compare", unit="seed", disable=not progress, leave=False):
        ep = simulate(env_kwargs, s)
        episodes.append(ep)
        runs.append(evaluate(ep, runs_needed))
    J = min(ep.n_frames for ep in episodes)
    table: dict = {}
    for name in names:
        run, kind = COMPARED[name]
        e = np.array([r[run][kind]["e"][:, :J] for r in runs])  # (seeds, n, J)
        cost = np.array([r[run][kind]["cost"][:J] for r in runs])  # (seeds, J)
        ss = steady_state(e)  # (seeds, n)
        entry = {
            "label": LABELS[name],
            "steady_state": {f"e{i + 1}": float(np.mean(ss[:, i])) for i in range(e.shape[1])},
            "steady_state_std": {f"e{i + 1}": float(np.std(ss[:, i])) for i in range(e.shape[1])},
            "per_frame": {f"e{i + 1}": np.mean(e[:, i], axis=0).tolist() for i in range(e.shape[1])},
            "seconds_per_update": float(np.mean([r[run]["seconds_per_update"] for r in runs])),
        }
        entry["per_frame"]["cost"] = np.nanmean(cost, axis=0).tolist()
        entry["steady_state"]["cost"] = float(np.nanmean(steady_state(cost)))
        entry["per_seed"] = _per_seed(e, cost)
        table[name] = entry
    config = describe_config(env_kwargs, seed_list, {
        "frames": J, "steady_state_frames": list(steady_frames(J)),
        "terminated_seeds": [ep.seed for ep in episodes if ep.terminated],
        "states": state_names(estimator_model(env_kwargs)["plant"]),
    })
    return Comparison({"config": config, "estimators": table}, episodes, runs)


def _per_seed(e: np.ndarray, cost: np.ndarray) -> dict:
    """Each seed's per-frame values, ``{"e1": [[e1(0) .. e1(J-1)] per seed], ..., "cost": ...}``
    (strict JSON: a cost without a valid pixel, NaN, becomes null)."""
    out = {f"e{i + 1}": e[:, i].tolist() for i in range(e.shape[1])}
    out["cost"] = [[float(c) if np.isfinite(c) else None for c in row] for row in cost]
    return out


def compare_table(results: dict, per_frame: bool = True) -> str:
    """The printed tables: the steady state per estimator, then e1 and e2 per frame."""
    est = results["estimators"]
    names = list(est)
    states = [k for k in next(iter(est.values()))["steady_state"] if k != "cost"]
    seeds = len(results["config"]["seeds"])
    first, last = results["config"]["steady_state_frames"]
    head = f"{'estimator':20s}" + "".join(f"{s + ' ss':>18s}" for s in states) + f"{'cost ss':>12s}{'ms/update':>11s}"
    lines = [f"eq. 33 normalized errors, steady state = mean over frames {first} .. {last} "
             f"(mean +- std over {seeds} seeds)", head]
    for n in names:
        row = est[n]
        cells = "".join(
            f"{row['steady_state'][s]:>10.4f} +-{row['steady_state_std'][s]:<6.4f}" for s in states
        )
        lines.append(f"{row['label']:20s}{cells}{row['steady_state']['cost']:>12.4g}"
                     f"{1e3 * row['seconds_per_update']:>11.2f}")
    if per_frame:
        lines.append("")
        lines.append("per frame (mean over seeds): " + ", ".join(states) + " and the cost")
        lines.append(f"{'j':>3s}" + "".join(f"{n:>{11 * (len(states) + 1)}s}" for n in names))
        J = len(est[names[0]]["per_frame"][states[0]])
        for j in range(J):
            cells = ""
            for n in names:
                pf = est[n]["per_frame"]
                cells += "".join(f"{pf[s][j]:>11.4f}" for s in states) + f"{pf['cost'][j]:>11.3g}"
            lines.append(f"{j:>3d}{cells}")
    return "\n".join(lines)
