"""The paper's figures of merit: normalized state errors (eq. 33) and the cost per frame.

Notation: J frames of N fast steps, n states per axis, ``axes`` axes, states axis-major
(state i of axis a at index ``a n + i``).
"""

from __future__ import annotations

import numpy as np

from blur_env import Camera

from ..core.lifting import Lifted, fast_trajectory

__all__ = [
    "STEADY_FROM", "frame_costs", "normalized_errors", "period_trajectories", "state_names", "steady_frames",
    "steady_state",
]

STEADY_FROM = 3  # the paper's steady state: frames j = 3 .. J - 1


def period_trajectories(lifted: Lifted, starts: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Fast-rate states of every period from its start: (J N, nx) of x(j, k), k < N.

    ``starts`` (J, nx) are each period's x(j, 0) (a priori or a posteriori), ``inputs``
    (J, N, axes) the periods' inputs.
    """
    return np.concatenate([fast_trajectory(lifted, x, u)[:-1] for x, u in zip(starts, inputs)])


def normalized_errors(true: np.ndarray, estimate: np.ndarray, guess: np.ndarray, N: int, n: int) -> np.ndarray:
    """Eq. 33: ``e_i(j) = ||x_i,true(j, .) - x_i,est(j, .)|| / ||x_i,true(0, .) - x_i,guess(0, .)||``.

    The norm runs over the N fast steps of period j (and over the axes: state i of every
    axis). The denominator is the error of the common initial guess over period 0, so every
    estimator is normalized alike and e_i(0) of the guess itself is 1.

    Args:
        true: (J N, nx) the true fast-rate states (further rows are ignored).
        estimate: (J N, nx) the estimated ones, likewise.
        guess: (N, nx) the initial guess's fast-rate states over period 0 (or more rows).
        N: fast steps per frame period.
        n: states per axis.

    Returns:
        (n, J) normalized errors.

    Raises:
        ValueError: shapes that disagree, or an initial guess without error on some state
            (nothing to normalize by).
    """
    true, estimate, guess = (np.asarray(a, dtype=float) for a in (true, estimate, guess))
    rows = min(len(true), len(estimate)) // N * N
    if rows == 0 or len(guess) < N or true.shape[1] != estimate.shape[1] or true.shape[1] != guess.shape[1]:
        raise ValueError(
            f"normalized_errors: need (J N, nx) states with J >= 1, got {true.shape}, {estimate.shape}, {guess.shape}"
        )
    axes = true.shape[1] // n

    def per_state(d: np.ndarray) -> np.ndarray:  # (periods, n): the norm over steps and axes
        d = d.reshape(-1, N, axes, n)
        return np.sqrt(np.sum(d**2, axis=(1, 2)))

    denominator = per_state(true[:N] - guess[:N])[0]
    if not np.all(denominator > 0):
        raise ValueError(f"normalized_errors: eq. 33 divides by the initial guess's error over frame period 0, "
                         f"which is zero on some state ({denominator}): the episode started at the guess "
                         "(a mirror its inputs cannot move, B = 0, starts at rest)")
    return (per_state(true[:rows] - estimate[:rows]) / denominator).T


def frame_costs(
    lifted: Lifted, camera: Camera, starts: np.ndarray, frames: np.ndarray, inputs: np.ndarray
) -> np.ndarray:
    """The cost per frame of Fig. 10: ``J(j) = ||Y_j - C_hat(x(j, 0))||^2`` over the valid pixels.

    ``C_hat`` is ``camera``'s noise-free frame (background included) of the exposure that
    ``starts[j]`` and the period's inputs predict; the moment estimators do not minimize it,
    it is evaluated after their update for comparison only (as in the paper).

    Returns:
        (J,) costs in counts^2; NaN for a frame without a valid pixel.
    """
    outputs = lifted.exposure_outputs(np.asarray(starts, float), np.asarray(inputs, float))
    predicted = camera.expected(outputs, lifted.timing.tf)
    r = np.asarray(frames, float) - predicted
    valid = np.isfinite(r)
    cost = np.where(valid, r, 0.0) ** 2
    out = cost.reshape(len(cost), -1).sum(axis=1)
    out[~valid.reshape(len(cost), -1).any(axis=1)] = np.nan
    return out


def steady_frames(J: int, first: int = STEADY_FROM) -> tuple[int, int]:
    """The first and last frame :func:`steady_state` averages over J frames."""
    return (first if J > first else 0), J - 1


def steady_state(e: np.ndarray, first: int = STEADY_FROM) -> np.ndarray:
    """The steady-state mean of per-frame errors (..., J) over frames ``first .. J - 1``
    (all frames when there are no more than ``first``)."""
    e = np.asarray(e, dtype=float)
    tail = e[..., first:] if e.shape[-1] > first else e
    return np.nanmean(tail, axis=-1)


def state_names(plants) -> list[str]:
    """What each state of the plants is, for axis labels: ``e_i`` of eq. 33 is state i's error.

    A state that alone carries the output (``C`` nonzero there only) is "the output's
    state", with its gain in px; with two states, the other one is named by the output
    state's equation (the paper's mirror: ``x2`` the output's state, ``y = 900 x2``, and
    ``x1`` the rate, ``dx2/dt = x1 - 0.6 x2``). Several plants (one per axis) that disagree
    get plain ``x1 .. xn``.

    Args:
        plants: a :class:`blur_env.Plant` or a sequence of them (continuous time).

    Returns:
        One name per state.
    """
    plants = list(plants) if isinstance(plants, (list, tuple)) else [plants]
    names = [_plant_state_names(p) for p in plants]
    if any(nm != names[0] for nm in names[1:]):
        return [f"x{i + 1}" for i in range(plants[0].n)]
    return names[0]


def _term(coef: float, var: str, first: bool) -> str:
    """``coef var`` as a term of a sum (``x1``, ``- 0.6 x2``, ``+ 2 x1``)."""
    mag = "" if abs(coef) == 1 else f"{abs(coef):g} "
    if first:
        return ("-" if coef < 0 else "") + mag + var
    return ("- " if coef < 0 else "+ ") + mag + var


def _plant_state_names(plant) -> list[str]:
    A, C = np.asarray(plant.A, float), np.asarray(plant.C, float)[0]
    n = len(C)
    names = [f"x{i + 1}" for i in range(n)]
    carrying = np.flatnonzero(C)
    if len(carrying) != 1:
        return names
    k = int(carrying[0])
    names[k] = f"x{k + 1}, the output's state (y = {C[k]:g} x{k + 1} px)"
    j = 1 - k
    if n == 2 and A[k, j] != 0:
        rhs = _term(A[k, j], f"x{j + 1}", True) + ("" if A[k, k] == 0 else " " + _term(A[k, k], f"x{k + 1}", False))
        names[j] = f"x{j + 1}, the rate (dx{k + 1}/dt = {rhs})"
    return names
