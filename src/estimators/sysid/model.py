"""The identified plant's parametrizations and the exact sensitivities of their lifted matrices.

Every parametrization (:class:`Parametrization`) writes one axis's plant in the nominal plant's
own state coordinates, as the nominal plus a change that is zero at the nominal's parameters:
the nominal's parameters give its matrices bit for bit, the state count stays the nominal's,
and ``C``, ``D`` stay the nominal's (the output ``C x`` means what it means on the nominal).
The other states are ``x = T_nom^-1 z`` of the canonical state ``z`` (``T_nom`` the nominal's
map below): they are the physical states only where ``T`` does not depend on the parameters
(the paper's mirror ``A = [[0, -omega^2], [1, -2 zeta omega]]``, ``C = [0, c]``: ``T = c I``
whatever ``omega``, ``zeta``; and ``lag=True`` on a mirror of that structure, which keeps the
actuator state). A canonical fit of a mirror behind a lag gives
the right output but not the mirror's rate nor the actuator state (the true plant is
``T_true^-1 A_c T_true``, its ``T_true`` another than ``T_nom``): use ``lag=True`` where the
states matter (docs/identify.md). Three parametrizations:

``plant="second_order"`` (:class:`AxisModel`). With ``T`` the nominal's map to the observable
canonical form (``z = T x``, ``T = O_c^-1 O`` from the observability matrices ``O = [C; C A]``
of the nominal and ``O_c = [C_c; C_c A_c]`` of the canonical form), the plant of the
parameters ``theta = (omega, zeta, gain)`` is::

    A_c = [[0, -omega^2], [1, -2 zeta omega]]        C_c = [0, 1]
    B_c = gain omega^2 B_c,nom / b0,nom               (b0,nom = B_c,nom[0], the numerator's constant)
    A = T^-1 A_c T      B = T^-1 B_c      C = C_c T = C_nom      D = D_nom

(computed as ``A = A_nom + T^-1 (A_c - A_c,nom) T`` and ``B = B_nom gain omega^2 /
(gain_nom omega_nom^2)``). ``omega`` is the natural frequency (rad/s), ``zeta`` the damping
ratio and ``gain = b0 / a0`` the DC gain without the feedthrough (``-C A^-1 B``, pixels per
unit input; the plant's DC gain is ``D`` plus it); a zero of the nominal (``B_c,nom[1] != 0``)
keeps its place relative to the DC gain.

``plant="canonical"`` (:class:`CanonicalModel`), any order ``n >= 1``: the observable
canonical form's ``2 n`` coefficients, ``theta = (a_0 .. a_{n-1}, b_0 .. b_{n-1})`` of::

    G(s) = (b_{n-1} s^{n-1} + ... + b_0) / (s^n + a_{n-1} s^{n-1} + ... + a_0)

    A_c = [[0, ..., 0, -a_0], [1, 0, ..., -a_1], ..., [0, ..., 1, -a_{n-1}]]
    B_c = [b_0, ..., b_{n-1}]^T       C_c = [0, ..., 0, 1]
    T = O_c^-1 O,  O = [C; C A; ...; C A^{n-1}]
    A = A_nom + T^-1 (A_c - A_c,nom) T      B = B_nom + T^-1 (B_c - B_c,nom)

(the nominal's ``a`` from Cayley-Hamilton on its observability matrix, ``C A^n = -a^T O``,
and ``B_c,nom = T B_nom``). Derived figures (:meth:`CanonicalModel.derived`): ``gain = b_0 /
a_0``, the DC gain without the feedthrough (``-C A^-1 B``; the plant's is ``D`` plus it), the
natural frequency and damping ratio of each complex pole pair and the rate
``-s`` of each real pole ``s``; for ``n = 2`` these are the second-order parameters.

``lag=True`` (:class:`LagModel`): the mirror behind a first-order actuator lag. The nominal
must be third order in the structure "mirror behind a lag" (states ``(x_0, x_1)`` of the
mirror, ``x_2`` the actuator)::

    A = [[A_m, c], [0, 0, -p]]      B = [0, 0, k p]^T      C = [C_m, 0]

whose lag ``k p / (s + p)`` drives the mirror ``(A_m, c, C_m)`` (second order, as
``plant="second_order"`` takes it); ``theta = (omega, zeta, gain, p)``: the mirror's
``omega``, ``zeta`` (its ``A_m``, as :class:`AxisModel`), the plant's DC gain (``c`` scaled
by ``gain omega^2 / (gain_nom omega_nom^2)``; the mirror's own DC gain when ``k = 1``, the
lag ``p / (s + p)``) and the lag's rate ``p`` (rad/s; ``B[2] = B_nom[2] p / p_nom``).

Sensitivities. The zero-order hold ``[Ad, Bd] = expm([[A, B], [0, 0]] Tf)[:n]`` is
differentiated by Van Loan's block exponential::

    expm([[M, dM], [0, M]] Tf) = [[E, dE], [0, E]]     M = [[A, B], [0, 0]],  E = expm(M Tf)

and the lifted matrices (``As = Ad^N``, ``Bs``, ``O[i] = C Ad^i``, the Toeplitz ``Gc``) by
lifting the augmented plant ``[x; s]`` with ``s = dx / dtheta_p``::

    [x; s](k+1) = [[Ad, 0], [dAd, Ad]] [x; s](k) + [Bd; dBd] u(k)       y_p = [0, C] [x; s]

whose own lifted matrices (:func:`estimators.core.lifting.lift`) hold the derivatives in their
lower-left blocks: ``d As / d theta_p``, ``d O / d theta_p``, ``d Bs / d theta_p`` and
``d Gc / d theta_p``, exact (no finite difference), for every parametrization (each gives the
continuous ``dA / d theta_p``, ``dB / d theta_p``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import DiscretePlant, Plant, discretize, is_unstable
from blur_env.timing import Timing
from blur_env.validation import number

from ..core.lifting import Lifted, lift

__all__ = ["PLANT_PARAMETERS", "LAG_PARAMETERS", "PARAMETRIZATIONS", "Parametrization", "AxisModel",
           "CanonicalModel", "LagModel", "AxisSensitivity", "axis_sensitivity", "parametrization"]

#: The parameters of one second-order axis, in their order in the parameter vector.
PLANT_PARAMETERS = ("natural_frequency", "damping", "gain")
#: The parameters of the mirror behind an actuator lag (``lag=True``).
LAG_PARAMETERS = (*PLANT_PARAMETERS, "lag_rate")
#: The plant parametrizations :func:`parametrization` builds.
PARAMETRIZATIONS = ("second_order", "canonical")

#: Poles closer than this times the largest pole's magnitude are repeated (:meth:`CanonicalModel.derived`:
#: ``np.roots`` puts a double root's two about ``sqrt(eps)`` apart, and there ``p'(s) -> 0``).
_REPEATED = 1e-6


class Parametrization(ABC):
    """One axis's plant as a function of a parameter vector, around a nominal plant.

    What :func:`~estimators.sysid.identify.identify` needs of a parametrization: the
    parameters' :attr:`names` and nominal values :attr:`theta0`, the continuous matrices
    (:meth:`matrices`) and their derivatives (:meth:`derivatives`), which parameter vectors
    the model can use (:meth:`admissible`), the parameters bounded below by 0
    (:attr:`bounded`), the scale against which a standard deviation leaves a parameter
    undetermined (:meth:`std_limits`) and the physical figures derived from the parameters
    (:meth:`derived`). Subclasses are frozen dataclasses with the fields ``nominal``
    (:class:`~blur_env.plant.Plant`), ``theta0`` and ``same_bw``.
    """

    nominal: Plant
    theta0: np.ndarray
    same_bw: bool
    #: Indices of the parameters whose admissible values are positive (natural frequency,
    #: damping ratio, lag rate): one that runs to 0 says the frames do not show it.
    bounded: tuple[int, ...] = ()
    #: The parametrization's name (the result's ``parametrization``): ``"second_order"``,
    #: ``"canonical"`` or ``"lag"``.
    kind: str = ""
    #: Indices of the damping ratios: undetermined when 0 is within one std (:meth:`std_limits`).
    ratio_index: tuple[int, ...] = ()

    @property
    @abstractmethod
    def names(self) -> tuple[str, ...]:
        """The parameters' names (without the axis), in the order of ``theta``."""

    @property
    def size(self) -> int:
        """The number of parameters."""
        return len(self.theta0)

    @abstractmethod
    def matrices(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The continuous matrices of a parameter vector, in the nominal's coordinates.

        Args:
            theta: (P,) the parameters, in the order of :attr:`names`.

        Returns:
            ``(A (n, n), B (n, 1))``: the nominal's plus the change (the module's equations).
        """

    @abstractmethod
    def derivatives(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The continuous matrices' derivatives by each parameter.

        Args:
            theta: (P,) the parameters, in the order of :attr:`names`.

        Returns:
            ``(dA (P, n, n), dB (P, n, 1))``: ``dA[p] = dA / d theta_p``, ``dB[p] = dB / d theta_p``.
        """

    def admissible(self, theta: ArrayLike) -> bool:
        """Whether the model can use ``theta``: finite, and the :attr:`bounded` parameters positive."""
        t = np.asarray(theta, dtype=float)
        return bool(np.all(np.isfinite(t)) and all(t[i] > 0 for i in self.bounded))

    def std_limits(self, theta: ArrayLike, relative: float) -> np.ndarray:
        """(P,) the standard deviations above which each parameter is undetermined:
        ``relative`` times its magnitude (:meth:`scales`), a damping ratio's
        (:attr:`ratio_index`) its own value (undetermined when 0 is within one std)."""
        limits = relative * self.scales(theta)
        t = np.asarray(theta, dtype=float)
        for i in self.ratio_index:
            limits[i] = abs(float(t[i]))
        return limits

    def limit_reason(self, index: int, relative: float) -> str:
        """Why :meth:`std_limits` gives parameter ``index`` its limit, for the problem's sentence."""
        if index in self.ratio_index:
            return "a damping ratio's own value: 0 is within one standard deviation"
        return f"{relative:g} times its magnitude"

    def scales(self, theta: ArrayLike) -> np.ndarray:
        """(P,) each parameter's magnitude, ``|theta|``."""
        return np.abs(np.asarray(theta, dtype=float))

    def derived(self, theta: ArrayLike) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """``(names, values, jacobian (k, P))``: physical figures derived from ``theta`` and
        their derivatives (for the delta method). None here: the parameters are physical."""
        return (), np.zeros(0), np.zeros((0, self.size))

    def unstable(self, theta: ArrayLike) -> bool:
        """Whether the plant of ``theta`` is unstable while the nominal is not
        (:func:`blur_env.plant.is_unstable`, the threshold :class:`~blur_env.plant.Plant` warns at)."""
        return is_unstable(self.matrices(theta)[0]) and not is_unstable(self.nominal.A)

    def plant(self, theta: ArrayLike) -> Plant:
        """The :class:`~blur_env.plant.Plant` of ``theta`` (``C``, ``D`` the nominal's; ``Bw``
        the new ``B`` where the nominal's was its ``B``, else the nominal's)."""
        A, B = self.matrices(theta)
        Bw = None if self.same_bw else self.nominal.Bw
        return Plant(A=A, B=B, C=self.nominal.C, D=self.nominal.D, Bw=Bw)


def _check_plant(plant, owner: str) -> None:
    if not isinstance(plant, Plant):
        raise InvalidInputError(f"{owner} must be a blur_env.Plant, got {plant!r}", owner)


def _observability(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``O = [C; C A; ...; C A^{n-1}]`` (n, n) of the row ``C``."""
    rows = [np.asarray(C, dtype=float)]
    for _ in range(A.shape[0] - 1):
        rows.append(rows[-1] @ A)
    return np.vstack(rows)


def _observable(O: np.ndarray, owner: str, C: np.ndarray) -> None:
    n = O.shape[0]
    norms = np.linalg.norm(O, axis=1)
    if not np.all(norms > 0):
        s = np.zeros(1)
    else:  # the rows' directions (each C A^i of its own scale, omega^i), not their sizes
        s = np.linalg.svd(O / norms[:, None], compute_uv=False)
    if not s[-1] > 1e-10 * max(s[0], 1e-300):
        raise InvalidValueError(f"{owner}: the plant is not observable from its output (C = {C.tolist()}; "
                                f"rank of the observability matrix below {n})", owner)


def _canonical_observability(a: np.ndarray) -> np.ndarray:
    """``O_c`` of the observable canonical form of the characteristic coefficients ``a``."""
    n = len(a)
    Ac = np.zeros((n, n))
    Ac[1:, :-1] = np.eye(n - 1)
    Ac[:, -1] = -a
    Cc = np.zeros(n)
    Cc[-1] = 1.0
    return _observability(Ac, Cc)


def _canonical_map(plant: Plant, owner: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, T, T^-1)``: the nominal's characteristic coefficients ``a`` (``s^n + a_{n-1}
    s^{n-1} + ... + a_0``, by Cayley-Hamilton on its observability matrix: ``C A^n = -a^T O``)
    and its map to the observable canonical coordinates, ``z = T x``, ``T = O_c^-1 O``.

    Raises:
        InvalidValueError: the plant is not observable from its output (field ``owner``).
    """
    A, C = plant.A, plant.C[0]
    O = _observability(A, C)
    _observable(O, owner, C)
    a = -np.linalg.solve(O.T, O[-1] @ A)
    T = np.linalg.solve(_canonical_observability(a), O)
    return a, T, np.linalg.inv(T)


@dataclass(frozen=True, eq=False)
class AxisModel(Parametrization):
    """The second-order parametrization ``(omega, zeta, gain)`` around its nominal plant (the
    module's equations).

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
    bounded = (0, 1)
    kind = "second_order"
    ratio_index = (1,)

    @property
    def names(self) -> tuple[str, ...]:
        return PLANT_PARAMETERS

    @classmethod
    def from_plant(cls, plant: Plant, owner: str = "plant") -> AxisModel:
        """The parametrization around ``plant``.

        Args:
            plant: the nominal plant (second order, observable from its output, resonant).
            owner: the field the errors name.

        Returns:
            The :class:`AxisModel` whose :attr:`theta0` gives ``plant`` back bit for bit.

        Raises:
            InvalidInputError: ``plant`` is not a Plant.
            InvalidValueError: it is not second order, not observable from its output, its
                characteristic polynomial has no positive natural frequency
                (``det A <= 0``), or its DC numerator is zero (``b0 = 0``: no DC gain to
                scale).
        """
        _check_plant(plant, owner)
        if plant.n != 2:
            raise InvalidValueError(
                f"{owner}: plant='second_order' identifies second-order plants, got order {plant.n} "
                f"(plant='canonical' takes any order; lag=True a third-order mirror behind a lag)", owner
            )
        a, T, T_inv = _canonical_map(plant, owner)  # the canonical form's, one algorithm for both
        a0, a1 = float(a[0]), float(a[1])  # s^2 + a1 s + a0
        if not a0 > 0:
            raise InvalidValueError(
                f"{owner}: the characteristic polynomial s^2 + {a1:g} s + {a0:g} has no positive natural "
                f"frequency (det A = {a0:g} <= 0): not a resonant mirror axis", owner,
            )
        b = T @ plant.B[:, 0]  # the nominal's canonical input
        if b[0] == 0.0:
            raise InvalidValueError(f"{owner}: the plant's DC numerator is zero (no DC gain to identify)", owner)
        omega = float(np.sqrt(a0))
        zeta = a1 / (2.0 * omega)
        gain = float(b[0] / a0)  # y/u at s = 0 without feedthrough: b0 / a0
        out = cls(
            nominal=plant, T=T, T_inv=T_inv, b_shape=b / b[0], theta0=np.array([omega, zeta, gain]),
            same_bw=bool(np.array_equal(plant.Bw, plant.B)),
        )
        for arr in (out.T, out.T_inv, out.b_shape, out.theta0):
            arr.setflags(write=False)
        return out

    def state_matrix(self, omega: float, zeta: float) -> np.ndarray:
        """The continuous ``A`` of ``(omega, zeta)`` (the nominal's plus the change)."""
        w, z = float(omega), float(zeta)
        w0, z0 = float(self.theta0[0]), float(self.theta0[1])
        dAc = np.array([[0.0, w0 * w0 - w * w], [0.0, 2.0 * (z0 * w0 - z * w)]])
        return self.nominal.A + self.T_inv @ dAc @ self.T

    def state_derivatives(self, omega: float, zeta: float) -> np.ndarray:
        """(2, 2, 2): ``dA / d omega`` and ``dA / d zeta``."""
        w, z = float(omega), float(zeta)
        dAc = np.zeros((2, 2, 2))
        dAc[0] = [[0.0, -2.0 * w], [0.0, -2.0 * z]]
        dAc[1] = [[0.0, 0.0], [0.0, -2.0 * w]]
        return self.T_inv @ dAc @ self.T

    def matrices(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The continuous ``(A, B)`` of ``theta = (omega, zeta, gain)`` in the nominal's coordinates."""
        w, z, g = (float(v) for v in theta)
        w0, g0 = float(self.theta0[0]), float(self.theta0[2])
        # the nominal plus the change, so that the nominal's parameters give its matrices exactly
        return self.state_matrix(w, z), self.nominal.B * ((g * w * w) / (g0 * w0 * w0))

    def derivatives(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``dA`` (3, 2, 2) and ``dB`` (3, 2, 1): the continuous matrices' derivatives by
        ``omega``, ``zeta`` and ``gain``."""
        w, z, g = (float(v) for v in theta)
        dA = np.zeros((3, 2, 2))
        dA[:2] = self.state_derivatives(w, z)
        dBc = np.zeros((3, 2))
        dBc[0] = 2.0 * g * w * self.b_shape
        dBc[2] = w * w * self.b_shape
        dB = np.einsum("ij,pj->pi", self.T_inv, dBc)[:, :, None]
        return dA, dB


@dataclass(frozen=True, eq=False)
class CanonicalModel(Parametrization):
    """The observable canonical form's ``2 n`` coefficients in the nominal's coordinates (the
    module's equations), any order ``n >= 1``.

    Attributes:
        nominal: the nominal plant.
        T: (n, n) the nominal's map to the canonical coordinates, ``z = T x``.
        theta0: (2 n,) the nominal's ``(a_0 .. a_{n-1}, b_0 .. b_{n-1})``.
        scale: (2 n,) each coefficient's nominal magnitude (:meth:`scales`).
        growth_limit: the largest admissible eigenvalue real part (rad/s, :meth:`admissible`).
    """

    nominal: Plant
    T: np.ndarray
    T_inv: np.ndarray
    theta0: np.ndarray
    scale: np.ndarray
    growth_limit: float
    same_bw: bool
    kind = "canonical"

    @property
    def n(self) -> int:
        """The plant's order."""
        return self.nominal.n

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f"a{k}" for k in range(self.n)) + tuple(f"b{k}" for k in range(self.n))

    @classmethod
    def from_plant(cls, plant: Plant, owner: str = "plant", frame_period: float = 1.0) -> CanonicalModel:
        """The parametrization around ``plant``.

        Args:
            plant: the nominal plant (any order, observable from its output).
            owner: the field the errors name.
            frame_period: the time (s) over which a step may let the plant grow at most
                ``e^30`` (:meth:`admissible`: a trial step beyond is refused); with every
                ``a_k = 0`` (a chain of integrators) also the time scale of the coefficients'
                natural sizes (:meth:`scales`).

        Returns:
            The :class:`CanonicalModel` whose :attr:`theta0` gives ``plant`` back bit for bit.

        Raises:
            InvalidInputError: ``plant`` is not a Plant, or ``frame_period`` not a number.
            InvalidValueError: it is not observable from its output (its ``D`` is kept, not
                identified), or ``frame_period`` is not positive and finite (field ``frame_period``).
        """
        _check_plant(plant, owner)
        frame_period = number("frame_period", frame_period, positive=True)
        n = plant.n
        a, T, T_inv = _canonical_map(plant, owner)
        b = T @ plant.B[:, 0]
        theta0 = np.concatenate([a, b])
        # the poles' geometric mean |a_0|^(1/n) (an integrator's: the bound max |a_k|^(1/(n-k)))
        r = abs(float(a[0])) ** (1.0 / n) if a[0] != 0 else max(abs(float(a[k])) ** (1.0 / (n - k)) for k in range(n))
        if not r > 1e-300:  # every a_k = 0 (a double integrator): the frame rate is the only time scale
            r = 1.0 / frame_period
        a_scale = np.array([math.comb(n, k) * r ** (n - k) for k in range(n)])  # (s + r)^n's coefficients
        m = max(max(abs(float(b[k])) * r**k for k in range(n)), 1e-300)
        b_scale = np.array([m / r**k for k in range(n)])  # each term's size at |s| = r
        natural = np.concatenate([a_scale, b_scale])
        out = cls(nominal=plant, T=T, T_inv=T_inv, theta0=theta0,
                  scale=np.where(theta0 != 0.0, np.abs(theta0), natural), growth_limit=30.0 / frame_period,
                  same_bw=bool(np.array_equal(plant.Bw, plant.B)))
        for arr in (out.T, out.T_inv, out.theta0, out.scale):
            arr.setflags(write=False)
        return out

    def matrices(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The continuous ``(A, B)`` of ``theta = (a, b)`` (the nominal's plus the change)."""
        t = np.asarray(theta, dtype=float)
        n = self.n
        da = self.theta0[:n] - t[:n]  # A_c - A_c,nom: only its last column, -(a - a_nom)
        A = self.nominal.A + np.outer(self.T_inv @ da, self.T[-1])
        B = self.nominal.B + (self.T_inv @ (t[n:] - self.theta0[n:]))[:, None]
        return A, B

    def derivatives(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``dA`` (2n, n, n) and ``dB`` (2n, n, 1): by ``a_k`` ``-T^-1 e_k e_{n-1}^T T``, by
        ``b_k`` ``T^-1 e_k`` (constant: the matrices are affine in the coefficients)."""
        n = self.n
        dA = np.zeros((2 * n, n, n))
        dA[:n] = -np.einsum("ik,j->kij", self.T_inv, self.T[-1])
        dB = np.zeros((2 * n, n, 1))
        dB[n:, :, 0] = self.T_inv.T
        return dA, dB

    def admissible(self, theta: ArrayLike) -> bool:
        """Finite coefficients whose plant grows at most ``e^30`` over a frame period (the
        lifted matrices stay finite)."""
        t = np.asarray(theta, dtype=float)
        if not np.all(np.isfinite(t)):
            return False
        return bool(np.max(np.linalg.eigvals(self.matrices(t)[0]).real) < self.growth_limit)

    def scales(self, theta: ArrayLike) -> np.ndarray:
        """(2n,) each coefficient's magnitude: the larger of its value and the nominal's, and
        for a coefficient the nominal has 0 (a numerator without zeros) its natural size, so
        that it is judged by what it would change: ``a_k``: ``(s + r)^n``'s coefficient
        ``C(n, k) r^(n-k)``, ``b_k``: ``max_i |b_i| r^i / r^k`` (the numerator's largest term
        at ``|s| = r``), ``r = |a_0|^(1/n)`` the nominal's poles' geometric mean (every
        ``a_k = 0``: ``1 / frame_period``)."""
        return np.maximum(np.abs(np.asarray(theta, dtype=float)), self.scale)

    def limit_reason(self, index: int, relative: float) -> str:
        """Why parameter ``index`` has its limit: its magnitude, or its natural size where the
        nominal has it at 0 (:meth:`scales`)."""
        if self.theta0[index] == 0.0:
            return (f"{relative:g} times its natural size, the term's size at the poles' geometric mean "
                    f"(the nominal has it at 0)")
        return f"{relative:g} times its magnitude, the larger of its value and the nominal's"

    def derived(self, theta: ArrayLike) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """The physical figures of the coefficients and their derivatives by them.

        For ``n = 2`` with ``a_0 > 0``: ``natural_frequency = sqrt(a_0)`` and ``damping =
        a_1 / (2 sqrt(a_0))`` whatever the damping (the second-order parameters, as
        :class:`AxisModel`; their derivatives in closed form, valid at ``zeta = 1`` too).
        Otherwise from the poles ``s``, the roots of ``p(s) = s^n + sum_k a_k s^k``, with
        ``ds / da_k = -s^k / p'(s)``: a complex pair ``s, conj(s)`` gives
        ``natural_frequency = |s|`` and ``damping = -Re(s) / |s|``, a real pole the
        ``rate = -s`` (rad/s). Several pairs (or real poles) are numbered by ascending
        frequency (``natural_frequency1``, ...); one is not numbered. A repeated pole (within
        1e-6 of the largest pole's magnitude of another, where ``p'(s) -> 0``) has no
        delta-method derivative: its figures' Jacobian rows are NaN (``identify`` says so
        among its problems). And ``gain = b_0 / a_0`` (where ``a_0 != 0``): the DC gain
        without the feedthrough, ``-C A^-1 B`` (the plant's DC gain is ``D`` plus it).

        Args:
            theta: (2 n,) the coefficients ``(a_0 .. a_{n-1}, b_0 .. b_{n-1})``.

        Returns:
            ``(names, values (k,), jacobian (k, 2 n))``.
        """
        t = np.asarray(theta, dtype=float)
        n = self.n
        a = t[:n]
        names, values, rows = _second_order_figures(a) if n == 2 and a[0] > 0 else _pole_figures(a)
        jac = np.zeros((len(rows) + 1, 2 * n))
        if rows:
            jac[: len(rows), :n] = np.array(rows)
        if a[0] != 0.0:
            names.append("gain")
            values.append(t[n] / a[0])
            jac[len(rows), 0] = -t[n] / a[0] ** 2
            jac[len(rows), n] = 1.0 / a[0]
        else:
            jac = jac[: len(rows)]
        return tuple(names), np.array(values, dtype=float), jac


def _second_order_figures(a: np.ndarray) -> tuple[list[str], list[float], list[np.ndarray]]:
    """``s^2 + a_1 s + a_0`` (``a_0 > 0``): ``omega = sqrt(a_0)``, ``zeta = a_1 / (2 omega)``
    and their rows ``d / d(a_0, a_1)``: ``(1 / (2 omega), 0)``, ``(-zeta / (2 a_0), 1 / (2 omega))``."""
    a0, a1 = float(a[0]), float(a[1])
    w = math.sqrt(a0)
    z = a1 / (2.0 * w)
    return (["natural_frequency", "damping"], [w, z],
            [np.array([0.5 / w, 0.0]), np.array([-z / (2.0 * a0), 0.5 / w])])


def _pole_figures(a: np.ndarray) -> tuple[list[str], list[float], list[np.ndarray]]:
    """The poles' figures (:meth:`CanonicalModel.derived`) and their rows ``d / d a``."""
    n = len(a)
    p = np.concatenate([[1.0], a[::-1]])
    poles = np.roots(p)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ds = -(poles[:, None] ** np.arange(n)[None, :]) / np.polyval(np.polyder(p), poles)[:, None]
    size = max(float(np.abs(poles).max()), 1e-300)
    gap = np.abs(poles[:, None] - poles[None, :]) + np.diag(np.full(n, np.inf))
    repeated = gap.min(axis=1) <= _REPEATED * size
    ds[repeated | ~np.all(np.isfinite(ds), axis=1)] = np.nan  # no delta method at a repeated pole
    # a repeated real pole comes out of np.roots split into a pair about sqrt(eps) |s| apart: real
    tol = np.where(repeated, _REPEATED, 1e-9) * size
    pairs = sorted((i for i in range(n) if poles[i].imag > tol[i]), key=lambda i: abs(poles[i]))
    reals = sorted((i for i in range(n) if abs(poles[i].imag) <= tol[i]), key=lambda i: abs(poles[i]))
    names, values, rows = [], [], []
    for k, i in enumerate(pairs):
        s, d = poles[i], ds[i]
        w = abs(s)
        dw = (s.real * d.real + s.imag * d.imag) / w
        tag = "" if len(pairs) == 1 else str(k + 1)
        names += [f"natural_frequency{tag}", f"damping{tag}"]
        values += [w, -s.real / w]
        rows += [dw, -(d.real * w - s.real * dw) / w**2]
    for k, i in enumerate(reals):
        names.append("rate" if len(reals) == 1 else f"rate{k + 1}")
        values.append(-poles[i].real)
        rows.append(-ds[i].real)
    return names, values, [np.real(r) for r in rows]


@dataclass(frozen=True, eq=False)
class LagModel(Parametrization):
    """The mirror behind a first-order actuator lag, ``theta = (omega, zeta, gain, p)`` (the
    module's equations): the nominal third order, states ``(mirror, mirror, actuator)``.

    Attributes:
        nominal: the nominal plant.
        mirror: the :class:`AxisModel` of the nominal's mirror ``(A_m, c, C_m)``.
        theta0: (4,) the nominal's ``(omega, zeta, gain, p)``.
    """

    nominal: Plant
    mirror: AxisModel
    theta0: np.ndarray
    same_bw: bool
    bounded = (0, 1, 3)
    kind = "lag"
    ratio_index = (1,)

    @property
    def names(self) -> tuple[str, ...]:
        return LAG_PARAMETERS

    @classmethod
    def from_plant(cls, plant: Plant, owner: str = "plant") -> LagModel:
        """The parametrization around ``plant``, a mirror behind a lag.

        Args:
            plant: the nominal plant (third order, the structure of the module's equations).
            owner: the field the errors name.

        Returns:
            The :class:`LagModel` whose :attr:`theta0` gives ``plant`` back bit for bit.

        Raises:
            InvalidInputError: ``plant`` is not a Plant.
            InvalidValueError: it is not third order in the structure "mirror behind a lag"
                (``A[2, :2] = 0``, ``A[2, 2] = -p < 0``, ``B = [0, 0, k p]`` with ``k != 0``,
                ``C[0, 2] = 0``), or its mirror is not one ``plant="second_order"`` takes.
        """
        _check_plant(plant, owner)
        form = ("lag=True identifies a mirror behind a first-order lag: a third-order plant A = [[A_m, c], "
                "[0, 0, -p]], B = [0, 0, k p], C = [C_m, 0] (docs/identify.md)")
        if plant.n != 3:
            raise InvalidValueError(f"{owner}: {form}; got order {plant.n}", owner)
        A, B, C = plant.A, plant.B[:, 0], plant.C[0]
        p0 = -float(A[2, 2])
        why = [text for bad, text in (
            (bool(np.any(A[2, :2] != 0.0)), f"A[2, :2] = {A[2, :2].tolist()} is not 0 (the actuator is driven "
                                            "by the mirror)"),
            (not p0 > 0, f"A[2, 2] = {A[2, 2]:g} is not negative (no lag rate p > 0)"),
            (bool(np.any(B[:2] != 0.0)), f"B[:2] = {B[:2].tolist()} is not 0 (the input drives the mirror directly)"),
            (B[2] == 0.0, "B[2] = 0 (the input does not drive the actuator)"),
            (C[2] != 0.0, f"C[0, 2] = {C[2]:g} is not 0 (the actuator is seen on the sensor)"),
            (not np.any(A[:2, 2] != 0.0), "A[:2, 2] = 0 (the actuator does not drive the mirror)"),
        ) if bad]
        if why:
            raise InvalidValueError(f"{owner}: {form}; got {why[0]}", owner)
        try:
            mirror = AxisModel.from_plant(Plant(A=A[:2, :2], B=A[:2, 2:3], C=C[None, :2]), owner)
        except InvalidValueError as exc:  # the field stays the plant's; the message says it is its mirror
            raise InvalidValueError(str(exc).replace(f"{owner}:", f"{owner} (its mirror):", 1), owner) from None
        k = float(B[2]) / p0  # the lag's DC gain
        theta0 = np.array([mirror.theta0[0], mirror.theta0[1], mirror.theta0[2] * k, p0])
        theta0.setflags(write=False)
        return cls(nominal=plant, mirror=mirror, theta0=theta0, same_bw=bool(np.array_equal(plant.Bw, plant.B)))

    def matrices(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The continuous ``(A, B)`` of ``theta = (omega, zeta, gain, p)``."""
        w, z, g, p = (float(v) for v in theta)
        w0, g0, p0 = float(self.theta0[0]), float(self.theta0[2]), float(self.theta0[3])
        A = np.array(self.nominal.A, dtype=float)
        A[:2, :2] = self.mirror.state_matrix(w, z)
        A[:2, 2] = self.nominal.A[:2, 2] * ((g * w * w) / (g0 * w0 * w0))
        A[2, 2] = -p
        B = np.array(self.nominal.B, dtype=float)
        B[2, 0] = self.nominal.B[2, 0] * (p / p0)
        return A, B

    def derivatives(self, theta: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``dA`` (4, 3, 3) and ``dB`` (4, 3, 1) by ``omega``, ``zeta``, ``gain`` and ``p``."""
        w, z, g, _ = (float(v) for v in theta)
        w0, g0, p0 = float(self.theta0[0]), float(self.theta0[2]), float(self.theta0[3])
        c = self.nominal.A[:2, 2] / (g0 * w0 * w0)
        dA = np.zeros((4, 3, 3))
        dA[:2, :2, :2] = self.mirror.state_derivatives(w, z)
        dA[0, :2, 2] = 2.0 * g * w * c
        dA[2, :2, 2] = w * w * c
        dA[3, 2, 2] = -1.0
        dB = np.zeros((4, 3, 1))
        dB[3, 2, 0] = self.nominal.B[2, 0] / p0
        return dA, dB


def parametrization(plant: Plant, kind: str = "second_order", lag: bool = False, owner: str = "plant",
                    frame_period: float = 1.0) -> Parametrization:
    """The parametrization of one axis around its nominal ``plant``.

    Args:
        plant: the nominal plant.
        kind: ``"second_order"`` (:class:`AxisModel`, or :class:`LagModel` with ``lag``) or
            ``"canonical"`` (:class:`CanonicalModel`).
        lag: the mirror behind an actuator lag (only with ``"second_order"``; a bool).
        owner: the field the errors name.
        frame_period: the canonical form's growth horizon (s, positive;
            :meth:`CanonicalModel.from_plant`).

    Returns:
        The :class:`AxisModel`, :class:`LagModel` or :class:`CanonicalModel` around ``plant``.

    Raises:
        InvalidInputError: ``plant`` is not a Plant, ``lag`` not a bool (field ``lag``) or
            ``frame_period`` not a number.
        InvalidValueError: an unknown ``kind``, ``lag`` with ``"canonical"``, a
            ``frame_period`` that is not positive, or a nominal the parametrization cannot
            take (each ``from_plant`` says which).
    """
    if not isinstance(lag, (bool, np.bool_)):
        raise InvalidInputError(f"lag must be True or False, got {lag!r}", "lag")
    frame_period = number("frame_period", frame_period, positive=True)
    if kind not in PARAMETRIZATIONS:
        raise InvalidValueError(f"plant must be one of {', '.join(PARAMETRIZATIONS)}, got {kind!r}", "plant")
    if kind == "canonical":
        if lag:
            raise InvalidValueError("lag=True identifies the mirror behind a lag (plant='second_order'); "
                                    "plant='canonical' of order 3 holds a lag already", "lag")
        return CanonicalModel.from_plant(plant, owner, frame_period)
    return LagModel.from_plant(plant, owner) if lag else AxisModel.from_plant(plant, owner)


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
    E = np.stack([expm(b * tf) for b in big])  # one 2(n+1)-square exponential per parameter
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


def axis_sensitivity(model: Parametrization, theta: ArrayLike, timing: Timing) -> AxisSensitivity:
    """The lifted matrices of ``model.plant(theta)`` over ``timing`` and their exact derivatives.

    Args:
        model: the axis's parametrization.
        theta: (P,) its parameters.
        timing: the multi-rate timing (its fast period ``tf`` discretizes the plant).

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
