"""Disturbance models that augment an estimator's state, so it tracks what pushes the mirror.

A process disturbance ``w`` enters each axis through ``Bw``. A model of its structure
(tones at known frequencies, a constant bias, a band-limited term) adds states ``d`` per
axis with their own continuous dynamics, and ``w = h^T d``:

    d/dt [x]   [A   Bw h^T] [x]   [B]
         [d] = [0   A_d   ] [d] + [0] u,        y = [C 0] [x; d] + D u

with ``A_d`` block diagonal: ``[[0, w_m], [-w_m, 0]]`` for a tone at ``w_m = 2 pi f_m``
(its phase and amplitude are the two states), ``0`` for a bias (constant: a DC offset; the
estimator's process noise ``Q`` lets it drift), ``-2 pi f_c`` for a band-limited term
(low-pass noise of cut-off ``f_c``). The augmented plant is an ordinary :class:`Plant`,
so every estimator, its lifting, its image model and its start-up work on it unchanged;
the estimator's prior gives the disturbance states a standard deviation ``std`` (input
units). The estimate's disturbance part is what a controller cancels.

Tones that move. No mount's vibration sits at a frequency known to 0.1 %: with
``frequency_std`` (a fraction of each tone's frequency; default None, exact: see
:data:`DEFAULT_FREQUENCY_STD`) an estimator also estimates each tone's frequency online (per
axis), with the Gaussian prior ``f_m ~ N(f_m0, (frequency_std f_m0)^2)`` and a random walk
of ``frequency_drift f_m0`` per square root of a second (the frequency's own process noise).
The estimator's model is the plant augmented at the current estimate (:meth:`DisturbanceModel.augment` with
``frequencies``), re-lifted when it moves; :mod:`estimators.core.base` ("tones that move")
runs the phase lock (:func:`tone_phases`, :func:`phase_lock_update`, :func:`phase_diffusion`).
``frequency_std=None`` or ``0``: the frequencies are exact, the old model bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from blur_env import Plant
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import number, real_array

__all__ = ["DEFAULT_FREQUENCY_DRIFT", "DEFAULT_FREQUENCY_STD", "MAX_PHASE_CYCLES", "DisturbanceModel",
           "phase_diffusion", "phase_lock_update", "tone_phases"]

_MAX_TONES = 16
#: The default prior of each tone's frequency: None, the frequencies exact (the fixed model).
#: Tracking (``frequency_std`` > 0, e.g. 0.03 for a mount known to a few percent) is opt-in:
#: in the disturbance-aware IBE loop (``ibe_lqr_d``, seeds 0-2) it keeps exact tones where
#: the fixed model has them (1.2, 0.96, 2.18 px against 0.99, 0.95, 1.72) and moves the
#: frequencies the right way once the loop acts (12.0 -> 12.35 Hz over an episode for a
#: world at 12.36), but too slowly: on tones 2-3 % off it is no better than the fixed model
#: (12 Hz +3 %: 68-100 px against 67-90; 5 Hz +2 %: 29-102 against 48-57), both about 1-2x
#: no control (docs/estimators.md, "Tones that move"). Traced per frame
#: (tests/estimators/control/off_tone_table.py ``--trace``), the one-frame IBE fit does not
#: correct a tone's phase at all: a 12 Hz phase error from the start-up stays (-1.39 rad over
#: 10 frames, the world's 12 Hz at the model's) and one from a 3 % frequency error walks 0.9 rad per frame,
#: so the lock reads wrapped corrections and moves the frequencies the wrong way (12 -> 11.84
#: Hz for a world at 12.36). The frames hold the phases (``--information``: 3 frames bound
#: them to 0.01-0.17 rad under full cancellation, one frame not at all). The IBE's window fit
#: (``IBE(horizon >= 3)``) tracks tones off the model (12 Hz +3 %: 0.11-0.34x no control against
#: 0.87-1.43x fixed); on exact tones its estimate wanders 0.005-0.012 Hz and a window loop
#: 0.08 % off runs at 4.3 px against 0.48, so it lifts the model at an estimate only once that
#: lies a sigma off the model's (``IBE.PROFILE_SIGNIFICANCE``). ``blur-env control``'s
#: ``ibe_lqr_d`` runs it (``estimators.experiments.closed_loop.tracking_ibe``: 3 %, a window of
#: 3); the model's own default stays exact, since the moment EKF and a one-frame IBE have only
#: the phase lock (docs/control.md, "Tones off the model").
DEFAULT_FREQUENCY_STD = None
#: The default random walk of each tone's frequency, as a fraction of it per square root of
#: a second: 0.02 %/sqrt(s), about 0.07 % over a 12 s episode at one sigma (the setting the
#: phase lock was measured at; its variance is also the phase diffusion a signed frame opens).
DEFAULT_FREQUENCY_DRIFT = 2e-4
#: The largest prior standard deviation of a tone's phase step over one frame period, in
#: cycles: ``frequency_std f Ts <= 0.5``. Frames see a tone only once per frame period Ts, so
#: a frequency error ``df`` is told from ``df + k / Ts`` only while ``|df Ts| < 0.5``; a
#: prior wider than that would put its own one-sigma error beyond what the frames can tell.
MAX_PHASE_CYCLES = 0.5


@dataclass(frozen=True)
class DisturbanceModel:
    """The structure of the disturbance an estimator tracks (per axis).

    Args:
        frequencies: tones in Hz (each adds 2 states).
        bias: a constant input bias, a DC offset or a slow drift (1 state).
        cutoff: a band-limited term of this cut-off in Hz (1 state); None: none.
        std: the prior standard deviation of each disturbance state in input units (None:
            the estimator's choice: the input that moves the spot a third of its room).
        rate: how fast the disturbance states wander, in input units per second: their
            process noise per frame period Ts is ``(rate Ts)^2`` (None: the estimator's
            default, ``1e-4`` of their prior variance). A drifting bias needs it.
        frequency_std: the prior standard deviation of each tone's frequency as a fraction
            of it (e.g. 0.03 for a few percent): the estimators then track the tones'
            frequencies online. None (default, :data:`DEFAULT_FREQUENCY_STD`) or 0: the
            frequencies are exact (the fixed model). An estimator refuses a prior whose
            one-sigma phase step per frame period exceeds half a cycle
            (:data:`MAX_PHASE_CYCLES`, :meth:`check_frame_period`).
        frequency_drift: the random walk of each tone's frequency, as a fraction of it per
            square root of a second (default :data:`DEFAULT_FREQUENCY_DRIFT`): its variance
            grows by ``(frequency_drift f)^2 Ts`` per frame period. Only with
            ``frequency_std``; 0: a constant (unknown) frequency.

    Raises:
        InvalidInputError: a field of the wrong kind.
        ValueError: a negative or non-finite frequency, more than 16 tones, a cut-off or
            std not positive, or a model without any state; ``frequency_std`` or
            ``frequency_drift`` negative, non-finite or above 1 (InvalidValueError naming
            the field).
    """

    frequencies: tuple = ()
    bias: bool = False
    cutoff: float | None = None
    std: float | None = None
    rate: float | None = None
    frequency_std: float | None = DEFAULT_FREQUENCY_STD
    frequency_drift: float = DEFAULT_FREQUENCY_DRIFT

    def __post_init__(self) -> None:
        f = np.atleast_1d(real_array("DisturbanceModel.frequencies", self.frequencies, finite=False)).astype(float)
        if f.ndim != 1 or not np.all(np.isfinite(f)) or np.any(f <= 0) or len(f) > _MAX_TONES:
            raise ValueError(
                f"DisturbanceModel.frequencies must be at most {_MAX_TONES} finite frequencies > 0 Hz, "
                f"got {self.frequencies!r}"
            )
        object.__setattr__(self, "frequencies", tuple(f.tolist()))
        if not isinstance(self.bias, (bool, np.bool_)):
            raise InvalidInputError(f"DisturbanceModel.bias must be True or False, got {self.bias!r}")
        object.__setattr__(self, "bias", bool(self.bias))
        if self.cutoff is not None:
            object.__setattr__(self, "cutoff", number("DisturbanceModel.cutoff", self.cutoff, positive=True))
        if self.std is not None:
            object.__setattr__(self, "std", number("DisturbanceModel.std", self.std, positive=True, limit=1e12))
        if self.rate is not None:
            object.__setattr__(self, "rate", number("DisturbanceModel.rate", self.rate, positive=True, limit=1e12))
        if self.frequency_std is not None:
            object.__setattr__(self, "frequency_std", number(
                "DisturbanceModel.frequency_std", self.frequency_std, nonnegative=True, limit=1.0))
        object.__setattr__(self, "frequency_drift", number(
            "DisturbanceModel.frequency_drift", self.frequency_drift, nonnegative=True, limit=1.0))
        if self.n_states == 0:
            raise ValueError(
                "DisturbanceModel: give frequencies, bias=True or a cutoff (a model without states)"
            )

    @property
    def n_states(self) -> int:
        """Disturbance states per axis."""
        return 2 * len(self.frequencies) + int(self.bias) + int(self.cutoff is not None)

    @property
    def labels(self) -> list[str]:
        """One name per disturbance state, in order."""
        out = []
        for f in self.frequencies:
            out += [f"{f:g} Hz (in phase)", f"{f:g} Hz (quadrature)"]
        if self.bias:
            out.append("bias")
        if self.cutoff is not None:
            out.append(f"band-limited ({self.cutoff:g} Hz)")
        return out

    @property
    def h(self) -> np.ndarray:
        """``w = h^T d``: which disturbance states add up to the disturbance input, (m,)."""
        parts = []
        for _ in self.frequencies:
            parts += [1.0, 0.0]
        if self.bias:
            parts.append(1.0)
        if self.cutoff is not None:
            parts.append(1.0)
        return np.array(parts)

    @property
    def tracks_frequencies(self) -> bool:
        """Whether an estimator estimates the tones' frequencies (tones and a ``frequency_std`` > 0)."""
        return bool(self.frequencies) and bool(self.frequency_std)

    @property
    def frequency_prior_std(self) -> np.ndarray:
        """The prior standard deviation of each tone's frequency in Hz, ``frequency_std f_m``
        (zeros for exact frequencies), (tones,)."""
        return (self.frequency_std or 0.0) * np.asarray(self.frequencies, float)

    def check_frame_period(self, frame_period: float) -> None:
        """Refuse a frequency prior the frames cannot resolve at this frame period ``Ts``:
        ``frequency_std f_m Ts <= MAX_PHASE_CYCLES`` for every tone (:data:`MAX_PHASE_CYCLES`).

        Raises:
            InvalidValueError: a tone whose prior is too wide (field
                ``"DisturbanceModel.frequency_std"``; the message names the tone and the
                largest ``frequency_std`` it allows).
        """
        cycles = self.frequency_prior_std * frame_period
        if np.any(cycles > MAX_PHASE_CYCLES):
            m = int(np.argmax(cycles))
            f = self.frequencies[m]
            raise InvalidValueError(
                f"DisturbanceModel.frequency_std={self.frequency_std!r}: the {f:g} Hz tone's prior moves its phase "
                f"by {cycles[m]:.3g} cycles (one sigma) per {frame_period:g} s frame period, beyond the "
                f"{MAX_PHASE_CYCLES:g} the frames can tell apart (a frequency error df looks like df + k/Ts); "
                f"give at most {MAX_PHASE_CYCLES / (f * frame_period):.3g}, or a camera of a shorter frame period",
                "DisturbanceModel.frequency_std")

    def dynamics(self, frequencies=None) -> np.ndarray:
        """``A_d`` (m, m), continuous time (the module docstring), at ``frequencies`` (Hz, one
        per tone; None: the model's own)."""
        freqs = self.frequencies if frequencies is None else np.asarray(frequencies, float).reshape(-1)
        if len(freqs) != len(self.frequencies):
            raise InvalidValueError(f"DisturbanceModel.dynamics: frequencies must be {len(self.frequencies)} "
                                    f"numbers (one per tone), got {frequencies!r}", "frequencies")
        blocks = [np.array([[0.0, 2 * np.pi * f], [-2 * np.pi * f, 0.0]]) for f in freqs]
        if self.bias:
            blocks.append(np.zeros((1, 1)))
        if self.cutoff is not None:
            blocks.append(np.array([[-2 * np.pi * self.cutoff]]))
        return block_diag(*blocks)

    def tone_generator(self, m: int) -> np.ndarray:
        """``dA_d / df_m`` (states, states): how the continuous dynamics move with tone m's
        frequency (``2 pi [[0, 1], [-1, 0]]`` in its block)."""
        G = np.zeros((self.n_states, self.n_states))
        G[2 * m, 2 * m + 1], G[2 * m + 1, 2 * m] = 2 * np.pi, -2 * np.pi
        return G

    def augment(self, plant: Plant, frequencies=None) -> Plant:
        """The plant with the disturbance states appended (the module docstring), the tones
        at ``frequencies`` (Hz, one per tone; None: the model's own).

        Raises:
            InvalidInputError: ``plant`` is not a Plant.
        """
        if not isinstance(plant, Plant):
            raise InvalidInputError(f"DisturbanceModel.augment: plant must be a Plant, got {plant!r}")
        A, B, C, D, Bw = (np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D, plant.Bw))
        n, m = A.shape[0], self.n_states
        Aa = np.block([[A, Bw @ self.h[None]], [np.zeros((m, n)), self.dynamics(frequencies)]])
        zeros = np.zeros((m, 1))
        return Plant(A=Aa, B=np.vstack([B, zeros]), C=np.hstack([C, np.zeros((1, m))]), D=D,
                     Bw=np.vstack([Bw, zeros]))


# the phase lock's math (pure functions; :mod:`estimators.core.base` "tones that move") ----------

def tone_phases(d: np.ndarray, P: np.ndarray, tones: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each tone's phase, squared amplitude and phase variance from its (in phase,
    quadrature) pair ``(I, Q) = A (cos phi, -sin phi)`` (the oscillator of
    :meth:`DisturbanceModel.dynamics` turns ``phi`` forward at ``2 pi f``):

        phi = -atan2(Q, I),   A^2 = I^2 + Q^2,
        var(phi) = tau^T P_pair tau / A^4,   tau = d(I, Q)/d phi = (Q, -I)

    Args:
        d: the disturbance states per axis (axes, states), the tone pairs first.
        P: their covariance per axis (axes, states, states).
        tones: how many tones (the first ``2 tones`` states).

    Returns:
        ``(phi, A^2, var(phi))``, each (axes, tones); ``var`` is inf where ``A`` is 0.
    """
    d = np.asarray(d, float)
    I, Q = d[:, 0:2 * tones:2], d[:, 1:2 * tones:2]
    k = np.arange(tones)
    Pii, Pqq, Piq = P[:, 2 * k, 2 * k], P[:, 2 * k + 1, 2 * k + 1], P[:, 2 * k, 2 * k + 1]
    a2 = I * I + Q * Q
    tangential = Q * Q * Pii - 2.0 * I * Q * Piq + I * I * Pqq
    with np.errstate(divide="ignore", invalid="ignore"):
        var = np.where(a2 > 0, np.maximum(tangential, 0.0) / np.where(a2 > 0, a2 * a2, 1.0), np.inf)
    return -np.arctan2(Q, I), a2, var


def phase_lock_update(dphi: np.ndarray, frequency: np.ndarray, model_frequency: np.ndarray, freq_var: np.ndarray,
                      phase_var: np.ndarray, period: float, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame's correction of a tone's phase read as its frequency (per tone: a scalar
    Kalman filter on the frequency whose measurement is the phase's correction). The prior
    turned the phase on by ``w f_model`` (``w = 2 pi period``), so the frame's correction
    ``dphi`` measures the frequency as ``f_model + dphi / w`` with the variance
    ``phase_var / w^2`` (``phase_var``: of the correction, the two posteriors' phases):

        nu = f_model + dphi / w - f,   S = var(f) + phase_var / w^2,   K = var(f) / S,
        f <- f + K nu,   var(f) <- (1 - K) var(f)

    A correction beyond ``gate`` sigmas (``|nu| > gate sqrt(S)``) is not the tone moving
    but the fit taking the streak's mirror image (an image is time-reversal symmetric):
    it leaves the frequency and its variance where they were.

    Returns:
        ``(frequency, var(f), accepted)`` after the frame, each shaped as ``dphi``.
    """
    w = 2.0 * np.pi * period
    nu = model_frequency + dphi / w - frequency
    S = freq_var + phase_var / (w * w)
    with np.errstate(invalid="ignore"):
        accepted = np.isfinite(nu) & np.isfinite(S) & (np.abs(nu) <= gate * np.sqrt(S))
        K = np.where(accepted, freq_var / np.where(accepted, S, 1.0), 0.0)
    return frequency + K * np.where(accepted, nu, 0.0), (1.0 - K) * freq_var, accepted


def phase_diffusion(freq_var: np.ndarray, horizon) -> np.ndarray:
    """The variance a tone's phase gains over ``horizon`` seconds from its frequency's
    uncertainty: ``(2 pi horizon)^2 var(f)`` (broadcast)."""
    w = 2.0 * np.pi * np.asarray(horizon, float)
    return w * w * freq_var

