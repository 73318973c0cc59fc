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
from scipy.linalg import expm

__all__ = ["Plant", "DiscretePlant", "discretize", "matrix_powers"]


def _as_matrix(name: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"Plant.{name} must be a numeric matrix, got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        # a 1-D B/Bw is a column, a 1-D C a row: the natural reading for one input/output
        arr = arr.reshape(-1, 1) if shape[1] == 1 else arr.reshape(1, -1)
    if arr.ndim != 2:
        raise ValueError(f"Plant.{name} must be 2-D, got shape {arr.shape}")
    for axis, want in enumerate(shape):
        if want is not None and arr.shape[axis] != want:
            raise ValueError(
                f"Plant.{name} has shape {arr.shape}, expected {tuple(s or '-' for s in shape)}"
            )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Plant.{name} must be finite, got {arr.tolist()}")
    return arr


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
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    Bw: np.ndarray | None = None

    def __post_init__(self) -> None:
        A = _as_matrix("A", self.A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"Plant.A must be square, got shape {A.shape}")
        B = _as_matrix("B", self.B, (n, 1))
        C = _as_matrix("C", self.C, (1, n))
        D = _as_matrix("D", self.D, (1, 1))
        Bw = B.copy() if self.Bw is None else _as_matrix("Bw", self.Bw, (n, 1))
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
        """Steady-state output per unit constant input, ``D - C A^-1 B`` (inf if A is singular)."""
        try:
            g = self.D - self.C @ np.linalg.solve(self.A, self.B)
        except np.linalg.LinAlgError:
            return float("inf")
        return float(g[0, 0])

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
    """ZOH discretization: ``[[Ad, Bd, Bwd], [0, I, 0], [0, 0, I]] = expm([[A, B, Bw], [0, 0, 0]] tf)``."""
    tf = float(tf)
    if not (np.isfinite(tf) and tf > 0):
        raise ValueError(f"tf must be a positive finite period, got {tf}")
    n = plant.n
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = plant.A
    M[:n, n : n + 1] = plant.B
    M[:n, n + 1 : n + 2] = plant.Bw
    E = expm(M * tf)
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
    """A^k for k = 0..K-1, shape (K, n, n), by repeated squaring of the block (log K products)."""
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
