"""The actuator's limit: model-recovery anti-windup for a (disturbance-cancelling) LQR.

The env clips each normalized action to ``[-1, 1]``, so the input the mirror gets is
``sat(u) = clip(u, -u_max, u_max)`` per axis (``u_max = action_scale``). The fast-rate LQR
is a high-gain design (``rho = 1e-2``: about 2 px of error already asks for full scale),
and its clipped law ``sat(-K x)`` is not what the design assumed. Driven by a tone, the
clipped loop has two steady responses (a *jump resonance*): the linear one, and one with
the action at +-1 in phase with the tone, which it locks into after a large enough swing
(a 23 Hz tone of full-scale amplitude: 20 px on most seeds, 1.8 px on the one that stays
linear; 8 Hz: 224 px, worse than no control). By the describing function ``N(a)`` of the
saturation (its gain on a sine of amplitude ``a``), a tone of frequency ``w`` gives the
saturation's input the amplitude ``a`` solving

    a |1 + N(a) g(w)| = |1 + g(w)| |u_tone|,       g = K (e^{jw} I - A)^-1 B,

which has several solutions when ``F(a) = a |1 + N(a) g|`` is not increasing: for the
mirror's LQR at every tone from 3.2 to 51 Hz (:func:`jump_band`).

Model-recovery anti-windup (Zaccarian and Teel, *Modern Anti-windup Synthesis*, 2011,
ch. 5) keeps the linear design and adds the state ``xi`` of what the saturation has done
to the plant: with ``u_lin = -K (x - xi) - G w_hat`` (the linear law on the state the
unconstrained loop would have),

    u(k)     = sat(u_lin(k) - K_aw xi(k))
    xi(k+1)  = A_M xi(k) + B_M (u(k) - u_lin(k))

(``A_M, B_M``: the model over one action, ``M = control_steps`` fast steps held). Then
``x - xi`` follows the unconstrained closed loop exactly, and ``xi``, the part the actuator
could not deliver, is steered back to zero by ``K_aw`` inside whatever authority ``u_lin``
leaves; ``K_aw = K`` is the plain clipped law again.

``K_aw`` comes from a ladder of LQRs of the same ``Q`` with the action weight ``2^i R``
(:func:`antiwindup_ladder`): rung 0 is ``K`` itself, the last rung the first without a jump
resonance at any tone (:func:`antiwindup_gain`; for the paper's mirror ``2^17 R``), and each
rung carries the weakest tone that can lock it (:func:`jump_forcing`: 0.17 of full scale for
``K``, rising to infinity). A lock needs a *persistent* demand, so the rung follows the
demand's running median ``m`` (``|u_lin| / u_max`` per axis, high-passed at half the lowest
tone that can lock ``K``, :func:`demand_cutoff`, since a drift cannot; moved by
``LEVEL_STEP`` per action, so a start-up's or a frame correction's short spike barely moves
it): the first rung
whose weakest locking tone exceeds ``FORCING_MARGIN`` times the amplitude ``sqrt(2) m``
(:func:`antiwindup_rung`). Where the loop knows the tones it cancels (its disturbance
model's), a rung counts only the forcing at them (``antiwindup_ladder(..., tones=)``): the
jump band shrinks toward the mirror's resonance as the weight grows, so a 23 Hz tone of full
scale takes ``2^7 R`` (a clip's ``xi`` recovered in about 10 ms) where no tone at all could
lock only the last rung (85 ms: a disturbance-cancelling loop whose demand's peaks just clip
left each clip ringing, 3.7x its unsaturated error). Without a tone the anti-windup is then the high-gain clipped
law, which recovers from a large start fastest (and has no limit cycle of its own: its loop
never crosses the negative real axis); under a tone it is low-gain enough not to lock. The
stricter circle criterion (:func:`circle_margin`: for a stable plant, global stability for
every gain of the sector ``[0, 1]``) would ask for ``2^19 R``. While nothing saturates
``xi`` stays exactly zero and the law is the plain LQR's, bit for bit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import solve_discrete_are

__all__ = [
    "FORCING_MARGIN",
    "LEVEL_STEP",
    "TONE_BAND",
    "antiwindup_gain",
    "antiwindup_ladder",
    "antiwindup_rung",
    "antiwindup_step",
    "circle_margin",
    "demand_cutoff",
    "held_model",
    "jump_band",
    "jump_forcing",
    "saturation_gain",
    "tone_bands",
]

#: frequencies (rad per step) of the circle criterion's grid, log spaced up to Nyquist;
#: the poles' own angles are added (a lightly damped resonance is narrower than the grid)
_GRID = np.geomspace(1e-5, np.pi, 2048)
#: the action weight's ladder: rho_aw = rho * _LADDER_RATIO**i, i < _LADDER_STEPS (up to 1e12 rho)
_LADDER_RATIO = 2.0
_LADDER_STEPS = 41
#: a rung is used while its weakest locking forcing is this many times the demand's amplitude
FORCING_MARGIN = 2.0
#: a known tone's forcing is checked on the frequencies within this factor of it
#: (:func:`tone_bands`)
TONE_BAND = 1.25
#: the running median of |u_lin| / u_max moves this much per action toward it (a short spike
#: of the demand, a frame's correction, barely moves it; a tone of full scale in 0.07 s)
LEVEL_STEP = 0.01
#: the saturation's input amplitudes a / u_max of the jump test, 1 to 1e6
_AMPLITUDES = np.geomspace(1.0, 1e6, 240)


def saturation_gain(ratio: np.ndarray) -> np.ndarray:
    """The describing function of the unit saturation: its gain on a sine of amplitude ``r``.

    ``N(r) = 1`` for ``r <= 1``, else ``(2 / pi) (asin(1/r) + (1/r) sqrt(1 - 1/r^2))``.

    Args:
        ratio: the sine's amplitude over the limit, ``r = a / u_max`` (any shape).

    Returns:
        ``N(r)``, in ``(0, 1]``, the shape of ``ratio``.
    """
    r = np.asarray(ratio, float)
    q = 1.0 / np.maximum(r, 1.0)
    return (2.0 / np.pi) * (np.arcsin(q) + q * np.sqrt(1.0 - q * q))


def held_model(A: np.ndarray, B: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The fast model over ``steps`` steps of a held input: ``(A^M, sum_{i<M} A^i B)``.

    Args:
        A: (n, n) one fast step.
        B: (n, m) one fast step's input.
        steps: M >= 1.

    Returns:
        ``(A_M, B_M)`` with ``x(k+M) = A_M x(k) + B_M u`` for ``u`` held over the M steps.
    """
    A_M, B_M = np.eye(A.shape[0]), np.zeros_like(B, dtype=float)
    for _ in range(int(steps)):
        A_M, B_M = A @ A_M, A @ B_M + B
    return A_M, B_M


def _loop_response(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(w, K (e^{jw} I - A)^-1 B)``: the loop's response (F, m, m) on the grid plus the angles
    of the poles of ``A`` and ``A - B K``."""
    poles = np.abs(np.angle(np.concatenate([np.linalg.eigvals(A), np.linalg.eigvals(A - B @ K)])))
    w = np.sort(np.concatenate([_GRID, poles[poles > 0]]))
    z = np.exp(1j * w)
    n, m = A.shape[0], B.shape[1]
    resolvent_B = np.linalg.solve(z[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (len(w), n, m)))
    return w, K @ resolvent_B


def _describing(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(w, g, F)``: the grid, each channel's own loop ``g_ii(w)`` (F, m) and
    ``F(a) = |a + a N(a) g|`` (F, amplitudes, m) with ``u_max = 1``."""
    A, B, K = (np.asarray(v, float) for v in (A, B, K))
    w, L = _loop_response(A, B, K)
    g = np.diagonal(L, axis1=1, axis2=2)  # (F, m)
    a = _AMPLITUDES[None, :, None]
    eta = (_AMPLITUDES * saturation_gain(_AMPLITUDES))[None, :, None]  # a N(a): the output's amplitude
    # |a + eta g| in real arithmetic
    F = np.sqrt(a * a + 2.0 * a * eta * g.real[:, None, :] + eta * eta * (np.abs(g) ** 2)[:, None, :])
    return w, g, F


def jump_band(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> tuple[float, float] | None:
    """The tones (rad per step) at which the clipped loop ``u = sat(-K x + forcing)`` has a
    jump resonance by the describing function (the module docstring), per input channel.

    ``F(a) = a |1 + N(a / u_max) g_ii(w)|`` (``g_ii``: channel i's own loop, the others
    held linear) must increase with ``a`` for the forced response to be unique; it does not
    depend on ``u_max``. Checked on a grid of ``w`` in ``(0, pi]`` and of ``a / u_max`` in
    ``[1, 1e6]``.

    Args:
        A: (n, n) the plant.
        B: (n, m) its input.
        K: (m, n) the feedback.

    Returns:
        ``(w_low, w_high)``: the lowest and highest tone with a jump; None where there is none.
    """
    w, _, F = _describing(A, B, K)
    falls = np.any(np.diff(F, axis=1) < 0, axis=(1, 2))
    if not falls.any():
        return None
    return float(w[falls].min()), float(w[falls].max())


def tone_bands(tones: ArrayLike) -> np.ndarray:
    """The grid's frequencies a forcing at ``tones`` (rad per step) is checked on: within a
    factor :data:`TONE_BAND` of each (the describing function is an approximation, and a
    tone's model frequency a few percent off the world's).

    Args:
        tones: the tones' frequencies ``w`` in rad per step (any shape).

    Returns:
        (bands, 2): ``[w / TONE_BAND, w * TONE_BAND]`` per tone.

    Raises:
        ValueError: a tone not in ``(0, pi]``.
    """
    w = np.atleast_1d(np.asarray(tones, float)).reshape(-1)
    if not np.all((w > 0) & (w <= np.pi)):
        raise ValueError(f"tones must be frequencies in (0, pi] rad per step, got {tones!r}")
    return np.stack([w / TONE_BAND, w * TONE_BAND], axis=1)


def jump_forcing(A: np.ndarray, B: np.ndarray, K: np.ndarray, tones: ArrayLike | None = None) -> float:
    """The weakest tone that can lock the clipped loop: the smallest forcing amplitude, over
    ``u_max``, with more than one forced response by the describing function.

    A forcing ``f`` (the amplitude of the law's unconstrained demand ``u_lin``) gives
    ``F(a) = |1 + g| f``; where ``F`` falls and rises again the levels between its valley and
    its peak have three solutions, so the weakest is ``min_w F_valley(w) / |1 + g(w)|``.

    Args:
        A: as for :func:`jump_band`.
        B: as for :func:`jump_band`.
        K: as for :func:`jump_band`.
        tones: None (every frequency), or the frequencies (rad per step) the forcing is known
            to have (the tones a disturbance-cancelling loop cancels): the minimum is then
            over :func:`tone_bands` only (a rung whose jump band misses them cannot be locked
            by them).

    Returns:
        That amplitude over ``u_max`` (inf: no jump at any forcing, or at those tones).
    """
    w, g, F = _describing(A, B, K)
    below = F < np.maximum.accumulate(F, axis=1) * (1.0 - 1e-12)  # after a fall: the valley's side
    if tones is not None:
        bands = tone_bands(tones)
        near = np.any((w[:, None] >= bands[:, 0]) & (w[:, None] <= bands[:, 1]), axis=1)
        below &= near[:, None, None]
    if not below.any():
        return float("inf")
    valley = np.where(below, F, np.inf).min(axis=1)  # (F, m)
    return float(np.min(valley / np.abs(1.0 + g)))


def circle_margin(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> float:
    """How far ``Z(z) = I + K (zI - A)^-1 B`` is from losing positive realness on the unit circle.

    ``min_w lambda_min((Z + Z^H) / 2)`` over ``z = e^{jw}``, ``0 < w <= pi`` (a log grid plus
    the angles of the poles of ``A`` and ``A - B K``). With ``A`` Schur, a positive margin is
    the circle criterion for the sector ``[0, 1]``: the loop ``x(k+1) = A x + B sat(-K x)`` is
    globally asymptotically stable for every saturation level.

    Args:
        A: (n, n) the plant.
        B: (n, m) its input.
        K: (m, n) the feedback ``u = -K x``.

    Returns:
        The margin (positive: the criterion holds; negative: by how much it fails).
    """
    A, B, K = (np.asarray(v, float) for v in (A, B, K))
    m = B.shape[1]
    Z = np.eye(m) + _loop_response(A, B, K)[1]  # (F, m, m)
    herm = 0.5 * (Z + np.conj(np.swapaxes(Z, 1, 2)))
    return float(np.min(np.linalg.eigvalsh(herm)))


def antiwindup_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float]:
    """The anti-windup loop's lowest gain: the LQR of ``(A, B, Q, c R)`` with the smallest
    ``c`` on the ladder ``1, 2, 4, ..., 2^40`` that has no jump resonance (:func:`jump_band`)
    and a stable closed loop ``A - B K_aw``, found by bisection (the band of tones with a
    jump shrinks as the weight grows).

    Where none is (a plant no gain on the ladder keeps jump-free), the ladder's last
    stabilizing gain: the lowest, without the test's assurance.

    Args:
        A: the fast model's state matrix (:func:`~estimators.control.lqr.pointing_weights`).
        B: its input matrix.
        Q: the LQR's state weight.
        R: the LQR's action weight.

    Returns:
        ``(K_aw, c)``: the gain (m, n) and the factor on ``R`` it took (1: the LQR itself).

    Raises:
        ValueError: no factor on the ladder has a stabilizing Riccati solution.
    """
    gains, _, factors = antiwindup_ladder(A, B, Q, R)
    return gains[-1], float(factors[-1])


def antiwindup_ladder(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tones: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rungs the anti-windup picks its gain from: the LQRs of ``(A, B, Q, 2^i R)`` from
    the plain LQR (``i = 0``) to :func:`antiwindup_gain`'s, each with the weakest forcing
    that can lock it (:func:`jump_forcing`; inf for the last).

    The jump band of a rung shrinks toward the mirror's resonance as its weight grows (for
    the paper's mirror the plain LQR jumps from 3.2 to 51 Hz, ``2^5 R`` to 22 Hz, ``2^10 R``
    to 9 Hz), so where the forcing's tones are known (``tones``: a disturbance-cancelling
    loop's model) a rung counts only the forcing at them: a 23 Hz tone cannot lock ``2^7 R``
    (10 ms to recover a clip's ``xi``), where the rung that no tone can lock takes 85 ms.

    Args:
        A: as for :func:`antiwindup_gain`.
        B: as for :func:`antiwindup_gain`.
        Q: as for :func:`antiwindup_gain`.
        R: as for :func:`antiwindup_gain`.
        tones: None, or the forcing's frequencies in rad per step (:func:`jump_forcing`).

    Returns:
        ``(gains, forcing, factors)``: (r, m, n), (r,) non-decreasing (over ``u_max``; inf for
        the last, and for every rung the tones cannot lock), (r,).

    Raises:
        ValueError: no factor on the ladder has a stabilizing Riccati solution, or a tone
            not in ``(0, pi]``.
    """
    gains, forcing, factors, _ = _antiwindup_ladder(_key(A, B, Q, R))
    if tones is not None:
        forcing = _tone_forcing(_key(A, B, Q, R), tuple(np.sort(tone_bands(tones)[:, 0] * TONE_BAND).tolist()))
    return gains.copy(), forcing.copy(), factors.copy()


def demand_cutoff(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    """Where the demand's level starts to count: half the lowest tone that can lock the plain
    LQR (:func:`jump_band`) of the model and weights ``(A, B, Q, R)`` (those of
    :func:`antiwindup_ladder`, whose cached design it is part of), in rad per step; 0 where
    it never jumps.

    Slower demand (a drift, a DC offset) cannot lock it, so the level the rung follows is
    the demand high-passed at this frequency (``LQRPolicy``).

    Returns:
        The cut-off in rad per step.
    """
    return _antiwindup_ladder(_key(A, B, Q, R))[3]


def _key(*arrays) -> tuple:
    return tuple((a.shape, a.tobytes()) for a in (np.ascontiguousarray(v, dtype=float) for v in arrays))


def _ladder_gain(A, B, Q, R, i: int) -> np.ndarray | None:
    """The ladder's i-th LQR, None where it does not stabilize."""
    c = _LADDER_RATIO**i
    try:
        P = solve_discrete_are(A, B, Q, c * R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    K = np.linalg.solve(c * R + B.T @ P @ B, B.T @ P @ A)
    return K if np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1 else None


@lru_cache(maxsize=64)
def _antiwindup_ladder(key: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    A, B, Q, R = (np.frombuffer(data, dtype=float).reshape(shape) for shape, data in key)

    def passes(i: int) -> bool:
        K = _ladder_gain(A, B, Q, R, i)
        return K is not None and jump_band(A, B, K) is None

    # the jump band shrinks as the action weight grows: bisect for the first rung that passes
    low, high = -1, _LADDER_STEPS - 1
    if passes(high):
        while high - low > 1:
            mid = (low + high) // 2
            low, high = (low, mid) if passes(mid) else (mid, high)
        last = high
    else:  # none passes: the lowest stabilizing gain
        last = next((i for i in range(_LADDER_STEPS - 1, -1, -1) if _ladder_gain(A, B, Q, R, i) is not None), None)
        if last is None:
            raise ValueError("antiwindup_gain: the Riccati equation has no stabilizing solution for any action weight")
    rungs = [i for i in range(last) if _ladder_gain(A, B, Q, R, i) is not None] + [last]
    gains = np.stack([_ladder_gain(A, B, Q, R, i) for i in rungs])
    band = jump_band(A, B, gains[0])
    cutoff = 0.0 if band is None else 0.5 * band[0]
    return gains, _rung_forcing(A, B, gains, None), _LADDER_RATIO ** np.array(rungs, float), cutoff


def _rung_forcing(A, B, gains: np.ndarray, tones) -> np.ndarray:
    """Each rung's :func:`jump_forcing` (at ``tones``), the last inf; a rung no safer than a
    later one counts as the later's."""
    forcing = np.array([jump_forcing(A, B, K, tones) for K in gains[:-1]] + [np.inf])
    return np.minimum.accumulate(forcing[::-1])[::-1]


@lru_cache(maxsize=64)
def _tone_forcing(key: tuple, tones: tuple) -> np.ndarray:
    A, B = (np.frombuffer(data, dtype=float).reshape(shape) for shape, data in key[:2])
    return _rung_forcing(A, B, _antiwindup_ladder(key)[0], np.array(tones))


def antiwindup_rung(forcing: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Per axis, the rung for a demand of median ``level`` (over ``u_max``): the first whose
    weakest locking forcing exceeds ``FORCING_MARGIN`` times the tone amplitude that median
    implies (a sine's median ``|u|`` is ``sin(pi / 4)`` of its amplitude).

    Args:
        forcing: (axes, r) the rungs' :func:`jump_forcing` per axis, increasing, the last inf.
        level: (axes,) the running median of ``|u_lin| / u_max``.

    Returns:
        (axes,) the rungs' indices.
    """
    return np.sum(forcing <= (FORCING_MARGIN * np.sqrt(2.0)) * level[:, None], axis=1)


def antiwindup_step(
    u_lin: np.ndarray, xi: np.ndarray, feedback: np.ndarray, A_M: np.ndarray, B_M: np.ndarray, limit: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One action of the model-recovery anti-windup (the module docstring).

    The command ``u_c = u_lin - K_aw xi``, of which the actuator applies ``sat(u_c)``
    (``|u_i| <= limit_i``: the env's clip), and ``xi' = A_M xi + B_M (sat(u_c) - u_lin)``.

    Args:
        u_lin: (m,) the linear law on the unconstrained state, ``-K (x - xi) - G w_hat``.
        xi: (n,) what the saturation has done to the plant so far.
        feedback: (m,) the anti-windup loop's ``K_aw xi``.
        A_M: the state matrix over one action (:func:`held_model`).
        B_M: the input matrix over one action.
        limit: (m,) the largest input per axis (``action_scale``).

    Returns:
        ``(u_c, xi')``: the command (unclipped, as the plain law's is) and the next ``xi``.
        With ``xi = 0``, ``u_c`` is ``u_lin`` exactly, and ``xi'`` stays zero while
        ``|u_lin| <= limit``.
    """
    resting = not xi.any()
    command = u_lin if resting else u_lin - feedback
    excess = np.minimum(np.maximum(command, -limit), limit) - u_lin  # np.clip costs more on a few numbers
    if not excess.any():
        return command, xi if resting else A_M @ xi  # nothing clipped: xi moves with the model alone
    return command, A_M @ xi + B_M @ excess
