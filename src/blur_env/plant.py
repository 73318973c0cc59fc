"""Fast-rate plant: a continuous-time LTI model of one mirror axis.

Notation (paper, eq. F.S.)::

    x(k+1) = A x(k) + B u(k) + Bw w(k)        y(k) = C x(k) + D u(k)

``A, B, C, D, Bw`` of :class:`Plant` are the continuous-time matrices;
:func:`discretize` (zero-order hold at the fast period ``tf``) gives the
discrete ones that everything else uses. ``y`` is the spot displacement in
pixels along the axis; ``u`` is the physical actuator input; ``w`` is a process
disturbance entering through ``Bw`` (default: ``B``, a disturbance at the input).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import block_diag, expm

from .errors import InvalidInputError, InvalidValueError
from .validation import integer, number, real_array, warn_model

__all__ = [
    "Plant",
    "DiscretePlant",
    "StackedPlant",
    "controllability_gramian",
    "discretize",
    "is_unstable",
    "matrix_powers",
    "stack_axes",
]


def _as_matrix(name: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    # real_array rejects what numpy would quietly coerce: "1.5", True, the real part of 1j
    arr = real_array(f"Plant.{name}", value, finite=False)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        # a 1-D B/Bw is a column, a 1-D C a row: the natural reading for one input/output
        arr = arr.reshape(-1, 1) if shape[1] == 1 else arr.reshape(1, -1)
    if arr.ndim != 2:
        raise InvalidValueError(f"Plant.{name} must be 2-D, got shape {arr.shape}", f"Plant.{name}")
    for axis, want in enumerate(shape):
        if want is not None and arr.shape[axis] != want:
            raise InvalidValueError(
                f"Plant.{name} has shape {arr.shape}, expected {tuple(s or '-' for s in shape)}",
                f"Plant.{name}",
            )
    if not np.all(np.isfinite(arr)):
        raise InvalidValueError(f"Plant.{name} must be finite, got {arr.tolist()}", f"Plant.{name}")
    return arr


# An eigenvalue of A counts as unstable when its real part exceeds this fraction of
# n max|a_ij| (a bound on |A| that cannot overflow): rounding puts a marginal mode (an
# integrator, an undamped oscillator of a disturbance model) up to ~sqrt(eps) |A| off the
# imaginary axis, never 1e-6 |A|.
_UNSTABLE_TOLERANCE = 1e-6


def is_unstable(A) -> bool:
    """Whether the continuous state matrix ``A`` has an unstable mode: an eigenvalue whose
    real part exceeds ``1e-6 n max|a_ij|`` (``n max|a_ij| >= |A|``, a bound that cannot
    overflow). Marginal modes (integrators, undamped oscillators) are not unstable: rounding
    puts them up to ~sqrt(eps) |A| off the imaginary axis, never 1e-6 |A|.

    Args:
        A: (n, n) the continuous state matrix.

    Returns:
        True when ``max Re(eig A) > 1e-6 n max|a_ij|`` (the threshold :class:`Plant` warns at).
    """
    A = np.asarray(A, dtype=float)
    return _worst_unstable(A, np.linalg.eigvals(A)) is not None


def _worst_unstable(A: np.ndarray, eig: np.ndarray):
    """The eigenvalue of largest real part when it is unstable (:func:`is_unstable`), else None."""
    worst = eig[int(np.argmax(eig.real))]
    return worst if worst.real > _UNSTABLE_TOLERANCE * A.shape[0] * float(np.abs(A).max()) else None


def _warn_useless(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> None:
    """Warn (:class:`~blur_env.validation.ModelWarning`) about a plant that is legal but does
    not work as a mirror: one that nothing moves, that moves nothing, or that runs away."""
    feedthrough = bool(D.any())
    if not C.any():
        how = "only the feedthrough D u moves it" if feedthrough else "every frame shows the spot at rest"
        warn_model("Plant.C", f"is zero, got C={C.tolist()}: the state never reaches the output, so the spot "
                   f"never moves with the mirror ({how}) and there is nothing to estimate", stacklevel=4)
    if not B.any():
        how = "only the feedthrough D u responds to them" if feedthrough else "they do nothing at all"
        warn_model("Plant.B", f"is zero, got B={B.tolist()}: the inputs (the actions) never move the mirror's "
                   f"state ({how})", stacklevel=4)
    worst = _worst_unstable(A, np.linalg.eigvals(A))
    if worst is not None:  # is_unstable's threshold
        value = f"{worst.real:.6g}" if worst.imag == 0 else f"{worst.real:.6g}{worst.imag:+.6g}j"
        warn_model("Plant.A", f"is unstable: its eigenvalue {value} has a positive real part (a mode that grows "
                   f"e-fold every {1.0 / worst.real:.3g} s): an uncontrolled episode leaves "
                   "the sensor and the estimators' covariances grow without bound; "
                   f"A={A.tolist()}", stacklevel=4)


def _same_matrices(a, b, names) -> bool:
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


@dataclass(frozen=True, eq=False)
class Plant:
    """Continuous-time single-input single-output LTI model of one axis, any order ``n``.

    Args:
        A: (n, n) state matrix.
        B: (n, 1) input matrix.
        C: (1, n) output matrix: output in pixels.
        D: (1, 1) feedthrough (default 0).
        Bw: (n, 1) disturbance input matrix (default ``B``).

    Raises:
        InvalidInputError: a matrix holds something that is not a real number (a string,
            a bool, a complex number) or is ragged.
        ValueError: a matrix is not finite or has the wrong shape (``A`` square, n >= 1).

    Warns:
        ModelWarning: (:class:`blur_env.validation.ModelWarning`) a plant that is legal but
            useless as a mirror: ``C = 0`` (the spot never moves), ``B = 0`` (the inputs never
            move the state), or an unstable ``A`` (an eigenvalue whose real part exceeds
            1e-6 n max|a_ij|: marginal modes such as integrators and undamped oscillators are
            not warned about). The message names the matrix and the value.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    Bw: np.ndarray | None = None

    def __post_init__(self) -> None:
        A = _as_matrix("A", self.A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n) or n == 0:
            raise InvalidValueError(f"Plant.A must be square and at least 1 x 1, got shape {A.shape}", "Plant.A")
        B = _as_matrix("B", self.B, (n, 1))
        C = _as_matrix("C", self.C, (1, n))
        D = _as_matrix("D", self.D, (1, 1))
        Bw = B.copy() if self.Bw is None else _as_matrix("Bw", self.Bw, (n, 1))
        _warn_useless(A, B, C, D)
        for name, arr in (("A", A), ("B", B), ("C", C), ("D", D), ("Bw", Bw)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    def __eq__(self, other) -> bool:
        if not isinstance(other, Plant):
            return NotImplemented
        return _same_matrices(self, other, ("A", "B", "C", "D", "Bw"))

    __hash__ = None  # like the arrays it holds: equal plants need not share an identity

    @classmethod
    def fsm(cls) -> Plant:
        """The paper's fast steering mirror (Sec. IX-B), one axis.

        ``A = [[0, -400], [1, -0.6]]``, ``B = [1, 0]^T``, ``C = [0, 900]``, ``D = 0``:
        natural frequency 20 rad/s, damping ratio 0.015; ``x[1]`` is the mirror
        angle (``y = 900 x[1]`` pixels), ``x[0]`` its scaled rate.
        """
        return cls(A=[[0.0, -400.0], [1.0, -0.6]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])

    def dc_gain(self) -> float:
        """Steady-state output per unit constant input, ``D - C A^-1 B`` (inf if A is singular,
        or so nearly singular that it overflows)."""
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                g = float((self.D - self.C @ np.linalg.solve(self.A, self.B))[0, 0])
        except np.linalg.LinAlgError:
            return float("inf")
        return g if np.isfinite(g) else float("inf")

    def discretize(self, tf: float) -> DiscretePlant:
        """Zero-order-hold discretization at the fast period ``tf``."""
        return discretize(self, tf)


@dataclass(frozen=True, eq=False)
class DiscretePlant:
    """Zero-order-hold discretization of a :class:`Plant` at ``tf`` (matrices named as in eq. F.S.)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Bw: np.ndarray
    tf: float

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def __eq__(self, other) -> bool:
        if not isinstance(other, DiscretePlant):
            return NotImplemented
        return self.tf == other.tf and _same_matrices(self, other, ("A", "B", "C", "D", "Bw"))

    __hash__ = None


def discretize(plant: Plant, tf: float) -> DiscretePlant:
    """Zero-order-hold discretization at the fast period ``tf``::

        [[Ad, Bd, Bwd], [0, I, 0], [0, 0, I]] = expm([[A, B, Bw], [0, 0, 0], [0, 0, 0]] tf)

    Returns:
        The :class:`DiscretePlant` (read-only matrices; ``C``, ``D`` unchanged).

    Raises:
        InvalidInputError: ``plant`` is not a :class:`Plant` or ``tf`` not a real number.
        ValueError: ``tf`` is not positive and finite, or the discrete model is not finite
            (a mode of A grows by more than the float range within one period ``tf``).
    """
    if not isinstance(plant, Plant):
        raise InvalidInputError(f"discretize: plant must be a Plant, got {plant!r}", "discretize: plant")
    tf = number("discretize: tf", tf, positive=True)
    n = plant.n
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = plant.A
    M[:n, n : n + 1] = plant.B
    M[:n, n + 1 : n + 2] = plant.Bw
    with np.errstate(over="ignore", invalid="ignore"):
        E = expm(M * tf)
    if not np.all(np.isfinite(E[:n])):
        raise ValueError(
            f"discretize: the plant (A={plant.A.tolist()}, B={plant.B[:, 0].tolist()}, "
            f"Bw={plant.Bw[:, 0].tolist()}) overflows at Tf={tf!r}: its zero-order-hold model "
            f"exp([[A, B, Bw], [0, 0, 0]] Tf) is not finite (the matrices times Tf are far too large)"
        )
    out = DiscretePlant(
        A=E[:n, :n].copy(),
        B=E[:n, n : n + 1].copy(),
        C=plant.C.copy(),
        D=plant.D.copy(),
        Bw=E[:n, n + 1 : n + 2].copy(),
        tf=tf,
    )
    for arr in (out.A, out.B, out.C, out.D, out.Bw):
        arr.setflags(write=False)
    return out


def matrix_powers(A: np.ndarray, K: int) -> np.ndarray:
    """A^k for k = 0..K-1, shape (K, n, n), by repeated squaring of the block (log K products).

    Returns:
        (K, n, n) float array (inf where a power overflows).

    Raises:
        InvalidInputError: ``A`` not real numbers or ``K`` not an integer.
        ValueError: ``A`` not square or not finite, or ``K < 1``.
    """
    A = real_array("matrix_powers: A", A)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise InvalidValueError(f"matrix_powers: A must be square (n, n), got shape {A.shape}", "matrix_powers: A")
    K = integer("matrix_powers: K", K, 1)
    n = A.shape[0]
    out = np.empty((K, n, n))
    out[0] = np.eye(n)
    filled = 1
    step = A.copy()  # A^filled
    while filled < K:
        m = min(filled, K - filled)
        out[filled : filled + m] = out[:m] @ step
        filled += m
        step = out[filled - 1] @ A if filled < K else step
    return out


def controllability_gramian(A, B, steps: int) -> np.ndarray:
    """The finite-horizon controllability Gramian ``W = sum_{k<steps} A^k B B^T A^kT``.

    The state covariance that ``steps`` steps of unit white input through ``B`` produce
    from rest. Computed by doubling over the binary digits of ``steps`` (log2(steps)
    products), from ``W_{a+b} = W_a + A^a W_b A^aT``.

    Args:
        A: (n, n) discrete state matrix.
        B: (n, m) input matrix (a 1-D B is a column).
        steps: the horizon, >= 0 (0: the zero matrix).

    Returns:
        (n, n) symmetric positive semi-definite. Where the sum leaves the float range (a
        mode of ``A`` that grows by more than ~1e154 over the horizon), the entries that
        overflow, and those the doubling can no longer form once a power of ``A`` has
        overflowed (possibly every entry), are ``+inf`` -- never NaN, which inf - inf would
        give; the finite entries are exact. A caller tests
        ``np.all(np.isfinite(W))`` and shortens the horizon, or falls back, where it fails.

    Raises:
        InvalidInputError: a matrix holds something not real, or ``steps`` is not an integer.
        ValueError: a matrix is not finite, the shapes do not match, or ``steps < 0``.
    """
    A = real_array("controllability_gramian: A", A)
    B = real_array("controllability_gramian: B", B)
    if B.ndim == 1:
        B = B[:, None]
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise InvalidValueError(
            f"controllability_gramian: A must be (n, n) and B (n, m), got {A.shape} and {B.shape}",
            "controllability_gramian: A",
        )
    steps = integer("controllability_gramian: steps", steps, 0)
    n = A.shape[0]
    W, Ar = np.zeros((n, n)), np.eye(n)  # W_r and A^r of the digits taken so far
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported as inf below
        Wp, Ap = B @ B.T, A.copy()  # W_p and A^p, p = 2^bit
        while steps:
            if steps & 1:
                W, Ar = W + Ar @ Wp @ Ar.T, Ar @ Ap
            steps >>= 1
            if steps:
                Wp, Ap = Wp + Ap @ Wp @ Ap.T, Ap @ Ap
        W = 0.5 * (W + W.T)
    # an overflowed power makes inf - inf = NaN in the sums: those entries are out of range
    W[np.isnan(W) | np.isinf(W)] = np.inf
    return W


@dataclass(frozen=True, eq=False)
class StackedPlant:
    """The axes' discrete plants as one block-diagonal system over the axis-major state::

        x(k+1) = A x(k) + B u(k) + Bw w(k)        y(k) = C x(k) + D * u(k)

    ``x`` stacks the axes' states (axis 0 first), ``u``, ``w``, ``y`` have one entry per
    axis; ``D`` is the vector of the axes' feedthroughs (``D * u`` elementwise).

    Attributes:
        A: (axes n, axes n); B, Bw: (axes n, axes); C: (axes, axes n); D: (axes,).
        tf: the fast period shared by the axes.
        orders: each axis' state dimension.
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    C: np.ndarray
    D: np.ndarray
    tf: float
    orders: tuple[int, ...]

    @property
    def axes(self) -> int:
        return len(self.orders)

    @property
    def nx(self) -> int:
        """The stacked state dimension."""
        return int(sum(self.orders))


def stack_axes(discrete_plants) -> StackedPlant:
    """One block-diagonal :class:`StackedPlant` of the axes' :class:`DiscretePlant` s.

    ``A = blkdiag(A_0, A_1, ...)``, likewise ``B``, ``Bw``, ``C``; ``D = (D_0, D_1, ...)``.

    Returns:
        The stacked model (read-only arrays).

    Raises:
        InvalidInputError: ``discrete_plants`` is not a sequence of DiscretePlant.
        ValueError: it is empty or the plants were discretized at different periods.
    """
    if isinstance(discrete_plants, DiscretePlant):
        discrete_plants = [discrete_plants]
    try:
        parts = list(discrete_plants)
    except TypeError:
        parts = None
    if parts is None or not all(isinstance(d, DiscretePlant) for d in parts):
        raise InvalidInputError(
            f"stack_axes: discrete_plants must be a sequence of DiscretePlant, got {discrete_plants!r}",
            "stack_axes: discrete_plants",
        )
    if not parts:
        raise InvalidValueError("stack_axes: discrete_plants must not be empty", "stack_axes: discrete_plants")
    periods = sorted({d.tf for d in parts})
    if len(periods) != 1:
        raise ValueError(f"stack_axes: every axis needs the same period tf, got {periods}")
    out = StackedPlant(
        A=block_diag(*[d.A for d in parts]),
        B=block_diag(*[d.B for d in parts]),
        Bw=block_diag(*[d.Bw for d in parts]),
        C=block_diag(*[d.C for d in parts]),
        D=np.array([d.D[0, 0] for d in parts]),
        tf=periods[0],
        orders=tuple(d.n for d in parts),
    )
    for arr in (out.A, out.B, out.Bw, out.C, out.D):
        arr.setflags(write=False)
    return out
