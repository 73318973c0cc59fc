"""The identified plant's parametrization and the exact sensitivities of its lifted matrices.

One axis is a second-order SISO plant written in the nominal plant's own state coordinates.
With ``T`` the nominal's map to the observable canonical form (``z = T x``, ``T = O_c^-1 O``
from the observability matrices ``O = [C; C A]`` of the nominal and ``O_c = [C_c; C_c A_c]``
of the canonical form), the plant of the parameters ``theta = (omega, zeta, gain)`` is::

    A_c = [[0, -omega^2], [1, -2 zeta omega]]        C_c = [0, 1]
    B_c = gain omega^2 B_c,nom / b0,nom               (b0,nom = B_c,nom[0], the numerator's constant)
    A = T^-1 A_c T      B = T^-1 B_c      C = C_c T = C_nom      D = D_nom

(computed as the nominal's matrices plus the change, ``A = A_nom + T^-1 (A_c - A_c,nom) T`` and
``B = B_nom gain omega^2 / (gain_nom omega_nom^2)``, so that the nominal's parameters give its
matrices bit for bit).

``omega`` is the natural frequency (rad/s), ``zeta`` the damping ratio and ``gain`` the DC gain
``y / u`` (pixels per unit input, ``D - C A^-1 B`` without feedthrough); a zero of the nominal
(``B_c,nom[1] != 0``) keeps its place relative to the DC gain. At the nominal's own parameters
the plant is the nominal, and the state coordinates never change: a state estimate on
the identified model means what it means on the nominal (and, when the world has the nominal's
structure, on the truth).

Sensitivities. The zero-order hold ``[Ad, Bd] = expm([[A, B], [0, 0]] Tf)[:n]`` is
differentiated by Van Loan's block exponential::

    expm([[M, dM], [0, M]] Tf) = [[E, dE], [0, E]]     M = [[A, B], [0, 0]],  E = expm(M Tf)

and the lifted matrices (``As = Ad^N``, ``Bs``, ``O[i] = C Ad^i``, the Toeplitz ``Gc``) by
lifting the augmented plant ``[x; s]`` with ``s = dx / dtheta_p``::

    [x; s](k+1) = [[Ad, 0], [dAd, Ad]] [x; s](k) + [Bd; dBd] u(k)       y_p = [0, C] [x; s]

whose own lifted matrices (:func:`estimators.core.lifting.lift`) hold the derivatives in their
lower-left blocks: ``d As / d theta_p``, ``d O / d theta_p``, ``d Bs / d theta_p`` and
``d Gc / d theta_p``, exact (no finite difference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import DiscretePlant, Plant, discretize
from blur_env.timing import Timing

from ..core.lifting import Lifted, lift

__all__ = ["PLANT_PARAMETERS", "AxisModel", "AxisSensitivity", "axis_sensitivity"]

#: The parameters of one axis, in their order in the parameter vector.
PLANT_PARAMETERS = ("natural_frequency", "damping", "gain")


@dataclass(frozen=True, eq=False)
class AxisModel:
    """The parametrization of one axis around its nominal plant (the module's equations).

    Build it with :meth:`from_plant`; :meth:`plant` gives the :class:`~blur_env.plant.Plant`
    of a parameter vector and :meth:`derivatives` the continuous ``dA, dB`` per parameter.

    Attributes:
        nominal: the nominal plant.
        T: (2, 2) the nominal's map to the canonical coordinates, ``z = T x``.
        b_shape: (2,) the canonical input vector per unit ``gain omega^2``.
        theta0: (3,) the nominal's ``(omega, zeta, gain)``.
    """

    nominal: Plant
    T: np.ndarray
    T_inv: np.ndarray
    b_shape: np.ndarray
    theta0: np.ndarray
    same_bw: bool

    @classmethod
    def from_plant(cls, plant: Plant, owner: str = "plant") -> AxisModel:
        """The parametrization around ``plant``.

        Raises:
            InvalidInputError: ``plant`` is not a Plant.
            InvalidValueError: it is not second order, not observable from its output, its
                characteristic polynomial has no positive natural frequency
                (``det A <= 0``), or its DC numerator is zero (``b0 = 0``: no DC gain to
                scale).
        """
        if not isinstance(plant, Plant):
            raise InvalidInputError(f"{owner} must be a blur_env.Plant, got {plant!r}", owner)
        if plant.n != 2:
            raise InvalidValueError(
                f"{owner}: plant='second_order' identifies second-order plants, got order {plant.n}", owner
            )
        A, B, C = plant.A, plant.B[:, 0], plant.C[0]
        a0, a1 = float(np.linalg.det(A)), float(-np.trace(A))  # s^2 + a1 s + a0
        if not a0 > 0:
            raise InvalidValueError(
                f"{owner}: the characteristic polynomial s^2 + {a1:g} s + {a0:g} has no positive natural "
                f"frequency (det A = {a0:g} <= 0): not a resonant mirror axis", owner,
            )
        O = np.vstack([C, C @ A])
        Oc = np.array([[0.0, 1.0], [1.0, -a1]])
        if abs(np.linalg.det(O)) <= 1e-12 * max(float(np.abs(O).max()) ** 2, 1e-300):
            raise InvalidValueError(f"{owner}: the plant is not observable from its output (C = {C.tolist()})", owner)
        T = np.linalg.solve(Oc, O)
        b = T @ B  # the nominal's canonical input
        if b[0] == 0.0:
            raise InvalidValueError(f"{owner}: the plant's DC numerator is zero (no DC gain to identify)", owner)
        omega = float(np.sqrt(a0))
        zeta = a1 / (2.0 * omega)
        gain = float(b[0] / a0)  # y/u at s = 0 without feedthrough: b0 / a0
        T_inv = np.linalg.inv(T)
        out = cls(
            nominal=plant, T=T, T_inv=T_inv, b_shape=b / b[0], theta0=np.array([omega, zeta, gain]),
            same_bw=bool(np.array_equal(plant.Bw, plant.B)),
        )
        for arr in (out.T, out.T_inv, out.b_shape, out.theta0):
            arr.setflags(write=False)
        return out

    def matrices(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """The continuous ``(A, B)`` of ``theta = (omega, zeta, gain)`` in the nominal's coordinates."""
        w, z, g = (float(v) for v in theta)
        w0, z0, g0 = (float(v) for v in self.theta0)
        # the nominal plus the change, so that the nominal's parameters give its matrices exactly
        dAc = np.array([[0.0, w0 * w0 - w * w], [0.0, 2.0 * (z0 * w0 - z * w)]])
        A = self.nominal.A + self.T_inv @ dAc @ self.T
        return A, self.nominal.B * ((g * w * w) / (g0 * w0 * w0))

    def derivatives(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """``dA`` (3, 2, 2) and ``dB`` (3, 2, 1): the continuous matrices' derivatives by
        ``omega``, ``zeta`` and ``gain``."""
        w, z, g = (float(v) for v in theta)
        dAc = np.zeros((3, 2, 2))
        dAc[0] = [[0.0, -2.0 * w], [0.0, -2.0 * z]]
        dAc[1] = [[0.0, 0.0], [0.0, -2.0 * w]]
        dBc = np.zeros((3, 2))
        dBc[0] = 2.0 * g * w * self.b_shape
        dBc[2] = w * w * self.b_shape
        dA = self.T_inv @ dAc @ self.T
        dB = np.einsum("ij,pj->pi", self.T_inv, dBc)[:, :, None]
        return dA, dB

    def plant(self, theta) -> Plant:
        """The :class:`~blur_env.plant.Plant` of ``theta`` (``C``, ``D`` the nominal's; ``Bw``
        the new ``B`` where the nominal's was its ``B``, else the nominal's)."""
        A, B = self.matrices(theta)
        Bw = None if self.same_bw else self.nominal.Bw
        return Plant(A=A, B=B, C=self.nominal.C, D=self.nominal.D, Bw=Bw)


def _zoh_derivatives(A, B, dA, dB, tf: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``Ad, Bd`` and their derivatives ``dAd`` (P, n, n), ``dBd`` (P, n, 1) by Van Loan."""
    n = A.shape[0]
    m = n + 1
    M = np.zeros((m, m))
    M[:n, :n], M[:n, n:] = A, B
    big = np.zeros((len(dA), 2 * m, 2 * m))
    big[:, :m, :m] = M
    big[:, m:, m:] = M
    big[:, :m, m:][:, :n, :n] = dA
    big[:, :m, m:][:, :n, n:] = dB
    E = np.stack([expm(b * tf) for b in big])  # one 6 x 6 exponential per parameter
    return E[0, :n, :n], E[0, :n, n:m], E[:, :n, m : m + n], E[:, :n, m + n :]


@dataclass(frozen=True, eq=False)
class AxisSensitivity:
    """One axis's lifted matrices at ``theta`` and their derivatives by the axis's parameters.

    Attributes:
        lifted: the axis's :class:`~estimators.core.lifting.Lifted` (one axis).
        dAs: (P, n, n) d As / d theta_p.
        dBs: (P, n, N) d Bs / d theta_p.
        dO: (P, Ne, n) d (C Ad^i) / d theta_p.
        dGc: (P, Ne, Ne) d Gc / d theta_p (the exposure's Toeplitz input block).
    """

    lifted: Lifted
    dAs: np.ndarray
    dBs: np.ndarray
    dO: np.ndarray
    dGc: np.ndarray


def axis_sensitivity(model: AxisModel, theta, timing: Timing) -> AxisSensitivity:
    """The lifted matrices of ``model.plant(theta)`` over ``timing`` and their exact derivatives.

    Returns:
        The :class:`AxisSensitivity` (see the module's equations: the augmented plant
        ``[[Ad, 0], [dAd, Ad]]``, lifted once per parameter).

    Raises:
        ValueError: the plant of ``theta`` does not discretize (it overflows at ``tf``).
    """
    A, B = model.matrices(theta)
    dA, dB = model.derivatives(theta)
    tf = timing.tf
    Ad, Bd, dAd, dBd = _zoh_derivatives(A, B, dA, dB, tf)
    n = A.shape[0]
    plant = model.plant(theta)
    disc = discretize(plant, tf)
    lifted = lift(disc, timing, 1)
    C, D = plant.C, plant.D
    zero = np.zeros((1, n))
    parts = []
    for p in range(len(dA)):
        Aa = np.block([[Ad, np.zeros((n, n))], [dAd[p], Ad]])
        Ba = np.vstack([Bd, dBd[p]])
        aug = DiscretePlant(A=Aa, B=Ba, C=np.hstack([zero, C]), D=np.zeros_like(D), Bw=Ba, tf=tf)
        parts.append(lift(aug, timing, 1))
    return AxisSensitivity(
        lifted=lifted,
        dAs=np.stack([q.As[n:, :n] for q in parts]),
        dBs=np.stack([q.Bs[n:, :] for q in parts]),
        dO=np.stack([q.O[0][:, :n] for q in parts]),
        dGc=np.stack([q.Gc[0] for q in parts]),
    )
