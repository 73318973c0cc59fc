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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from blur_env import Plant
from blur_env.errors import InvalidInputError
from blur_env.validation import number, real_array

__all__ = ["DisturbanceModel"]

_MAX_TONES = 16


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

    Raises:
        InvalidInputError: a field of the wrong kind.
        ValueError: a negative or non-finite frequency, more than 16 tones, a cut-off or
            std not positive, or a model without any state.
    """

    frequencies: tuple = ()
    bias: bool = False
    cutoff: float | None = None
    std: float | None = None
    rate: float | None = None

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

    def dynamics(self) -> np.ndarray:
        """``A_d`` (m, m), continuous time (the module docstring)."""
        blocks = [np.array([[0.0, 2 * np.pi * f], [-2 * np.pi * f, 0.0]]) for f in self.frequencies]
        if self.bias:
            blocks.append(np.zeros((1, 1)))
        if self.cutoff is not None:
            blocks.append(np.array([[-2 * np.pi * self.cutoff]]))
        return block_diag(*blocks)

    def augment(self, plant: Plant) -> Plant:
        """The plant with the disturbance states appended (the module docstring).

        Raises:
            InvalidInputError: ``plant`` is not a Plant.
        """
        if not isinstance(plant, Plant):
            raise InvalidInputError(f"DisturbanceModel.augment: plant must be a Plant, got {plant!r}")
        A, B, C, D, Bw = (np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D, plant.Bw))
        n, m = A.shape[0], self.n_states
        Aa = np.block([[A, Bw @ self.h[None]], [np.zeros((m, n)), self.dynamics()]])
        zeros = np.zeros((m, 1))
        return Plant(A=Aa, B=np.vstack([B, zeros]), C=np.hstack([C, np.zeros((1, m))]), D=D,
                     Bw=np.vstack([Bw, zeros]))
