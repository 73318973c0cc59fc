"""Multi-rate lifting, eq. 7-9 and 23-24, for the axis-major state of one or two axes.

With ``x = x(j, 0)`` the state at the start of frame period ``j`` and ``us`` its ``N``
inputs per axis (shape (N, axes))::

    x(j, k)    = A^k x + sum_{m<k} A^(k-1-m) B u(m)                 (eq. 7,  As,k Bs,k)
    x(j+1, 0)  = As x + Bs vec(us),   As = A^N                      (S.S.)
    y(j, i)    = O[i] x + G[i] vec(us)     i < Ne, exposed outputs
    m1(j)      = Psi1 + Cs x + Ds vec(us),  Cs = mean_i O[i], Ds = mean_i G[i]   (eq. 23-24)

``vec(us)`` stacks the inputs axis-major (all N inputs of axis 0, then axis 1). The
read-out delay does not enter: it only decides when a frame can be used.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from blur_env.errors import InvalidInputError
from blur_env.plant import DiscretePlant, Plant, discretize, matrix_powers, stack_axes
from blur_env.timing import Timing

__all__ = ["Lifted", "lift", "fast_trajectory", "held_input_map"]


@dataclass(frozen=True, eq=False)
class Lifted:
    """Lifted matrices of the axis-major system (block diagonal over axes).

    Attributes:
        A, B, C, D: the fast block-diagonal model, (nx, nx), (nx, axes), (axes, nx), (axes,).
        As: (nx, nx) = A^N.
        Bs: (nx, axes*N) input-to-next-frame-start map.
        O: (axes, Ne, nx) exposed outputs from x(j,0): O[a, i] = C_a A_a^i in axis a's block.
        G: (axes, Ne, axes*N) exposed outputs from the inputs (lower-triangular Toeplitz, D on
            the diagonal).
        Cs: (axes, nx) = mean over the exposure of O; Ds: (axes, axes*N) likewise of G.
        Gc: (axes, Ne, Ne) the nonzero block of G per axis (only the first Ne inputs of a
            period reach its exposure).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    As: np.ndarray
    Bs: np.ndarray
    O: np.ndarray
    G: np.ndarray
    Cs: np.ndarray
    Ds: np.ndarray
    Gc: np.ndarray
    timing: Timing
    axes: int
    n: int

    @property
    def nx(self) -> int:
        return self.axes * self.n

    def __deepcopy__(self, memo) -> Lifted:
        return self  # read-only (:func:`lift`): a copied estimator shares it

    def next_start(self, x, inputs) -> np.ndarray:
        """The next frame's start.

        Returns:
            x(j+1, 0) = As x + Bs vec(us), (..., nx) for ``x`` (..., nx) and ``inputs``
            (..., N, axes).
        """
        return x @ self.As.T + vec_inputs(inputs) @ self.Bs.T

    def exposure_outputs(self, x, inputs) -> np.ndarray:
        """The exposed outputs of a period.

        Returns:
            y(j, i) = O[i] x + G[i] vec(us) for i < Ne, (..., Ne, axes).
        """
        x = np.asarray(x, dtype=float)
        state_part = (self.O @ x).T if x.ndim == 1 else np.einsum("ain,...n->...ia", self.O, x)
        return state_part + self.input_outputs(inputs)

    def input_outputs(self, inputs) -> np.ndarray:
        """The inputs' part of the exposed outputs, ``G vec(us)``: (..., Ne, axes).

        G is block diagonal over axes and causal: only the first Ne inputs of each axis reach
        the exposure, so this is a (Ne x Ne) Toeplitz product per axis.
        """
        u = np.asarray(inputs, dtype=float)[..., : self.Gc.shape[-1], :]
        if u.ndim == 2:  # one period: a batched matrix product over axes
            return (self.Gc @ u.T[:, :, None])[:, :, 0].T
        return np.einsum("aim,...ma->...ia", self.Gc, u)


def vec_inputs(inputs) -> np.ndarray:
    """Stack a period's inputs axis-major.

    Returns:
        (..., axes * N) from (..., N, axes): all N inputs of axis 0, then those of axis 1.
    """
    u = np.asarray(inputs, dtype=float)
    return np.swapaxes(u, -1, -2).reshape(u.shape[:-2] + (-1,))


def lift(plants: Plant | DiscretePlant | list, timing: Timing, axes: int = 1, *, cache: bool = True) -> Lifted:
    """Lift continuous or discrete plants (one, or one per axis) over ``timing``.

    Args:
        plants: the plant (one, or one per axis).
        timing: the frame timing.
        axes: the number of axes.
        cache: share the lift with callers of an equal model (default); False: a lift of its
            own, kept out of the shared cache (an estimator that re-lifts at its tones'
            current frequencies would only evict the shared lifts).

    Returns:
        The :class:`Lifted` matrices of the axis-major system: read-only arrays, one object
        per model (callers with equal plants, timing and axes share it).

    Raises:
        InvalidInputError: a plant that is not a Plant or DiscretePlant, a timing that is
            not a Timing, or axes not an integer; ValueError: axes not 1 or 2, or the plants
            not one per axis of one order.
    """
    if isinstance(axes, bool) or not isinstance(axes, numbers.Integral):
        raise InvalidInputError(f"axes must be 1 or 2, got {axes!r}")
    if axes not in (1, 2):
        raise ValueError(f"axes must be 1 or 2, got {axes!r}")
    if not isinstance(timing, Timing):
        raise InvalidInputError(f"timing must be a Timing, got {timing!r}")
    if not isinstance(plants, (list, tuple)):
        plants = [plants] * axes
    if len(plants) != axes:
        raise ValueError(f"plants: got {len(plants)} for axes={axes}")
    for p in plants:
        if not isinstance(p, (Plant, DiscretePlant)):
            raise InvalidInputError(f"plants must be Plant or DiscretePlant objects, got {p!r}")
    disc = [p if isinstance(p, DiscretePlant) else discretize(p, timing.tf) for p in plants]
    n = disc[0].n
    if any(d.n != n for d in disc):
        raise ValueError(f"plants: every axis needs the same order, got {[d.n for d in disc]}")
    if not cache:
        return _lift(disc, timing, axes)
    key = (timing, axes, tuple((m.shape, m.tobytes()) for d in disc for m in map(np.asarray, (d.A, d.B, d.C, d.D))))
    out = _LIFTED.get(key)
    if out is None:
        out = _lift(disc, timing, axes)
        if len(_LIFTED) >= _LIFTED_MAX:
            _LIFTED.pop(next(iter(_LIFTED)))
        _LIFTED[key] = out
    return out


#: Lifts already made, by model: a batch's estimators share theirs (read-only arrays of a
#: few hundred kB at the default frame period), the oldest dropped past the bound.
_LIFTED: dict[tuple, Lifted] = {}
_LIFTED_MAX = 32


def _lift(disc: list[DiscretePlant], timing: Timing, axes: int) -> Lifted:
    n = disc[0].n
    N, Ne = timing.frame_steps, timing.exposure_steps
    nx = axes * n
    O = np.zeros((axes, Ne, nx))
    G = np.zeros((axes, Ne, axes * N))
    As_blocks, Bs_blocks = [], []
    for a, d in enumerate(disc):
        # powers A^k for k = 0..N, C A^k and the impulse response h(k) = C A^(k-1) B
        Ak = matrix_powers(d.A, N + 1)
        CA = np.einsum("j,kji->ki", d.C[0], Ak[:Ne])
        O[a, :, a * n : (a + 1) * n] = CA
        h = np.concatenate([[d.D[0, 0]], np.einsum("j,kji,i->k", d.C[0], Ak[: Ne - 1], d.B[:, 0])])
        # G[i, m] = h(i - m) for m <= i (h(0) = D): a Toeplitz block
        i_idx = np.arange(Ne)[:, None]
        m_idx = np.arange(N)[None, :]
        lag = i_idx - m_idx
        block = np.where(lag >= 0, h[np.clip(lag, 0, Ne - 1)], 0.0)
        G[a, :, a * N : (a + 1) * N] = block
        As_blocks.append(Ak[N])
        # Bs = [A^(N-1) B ... B]
        Bs_blocks.append(np.einsum("kij,j->ik", Ak[N - 1 :: -1], d.B[:, 0]))
    As = block_diag(*As_blocks)
    Bs = block_diag(*Bs_blocks)
    fast = stack_axes(disc)  # the block-diagonal fast model, as the env builds it
    out = Lifted(
        A=np.array(fast.A),
        B=np.array(fast.B),
        C=np.array(fast.C),
        D=np.array(fast.D),
        As=As,
        Bs=Bs,
        O=O,
        G=G,
        Cs=O.mean(axis=1),
        Ds=G.mean(axis=1),
        Gc=np.stack([G[a, :, a * N : a * N + Ne] for a in range(axes)]),
        timing=timing,
        axes=axes,
        n=n,
    )
    for v in vars(out).values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return out


def fast_trajectory(lifted: Lifted, x0, inputs) -> np.ndarray:
    """x(j, k) for k = 0..len(inputs): (K+1, nx), the fast recursion without a Python loop per step.

    ``x(k+1) = A x(k) + B u(k)`` is an affine scan: with ``s_k = x(k+1)`` and
    ``b_0 = A x0 + B u(0)``, ``b_k = B u(k)``, doubling ``s_k += A^d s_(k-d)`` for
    d = 1, 2, 4, ... gives every state in log2(K) matrix products.

    Returns:
        (K + 1, nx): x0 and the K states after it.
    """
    u = np.asarray(inputs, dtype=float).reshape(-1, lifted.axes)
    x0 = np.asarray(x0, dtype=float)
    K = len(u)
    out = np.empty((K + 1, lifted.nx))
    out[0] = x0
    if K == 0:
        return out
    s = u @ lifted.B.T
    s[0] += lifted.A @ x0
    Ad = lifted.A
    d = 1
    while d < K:
        s[d:] = s[d:] + s[:-d] @ Ad.T
        Ad = Ad @ Ad
        d *= 2
    out[1:] = s
    return out


def held_input_map(A: np.ndarray, B: np.ndarray, steps: int) -> np.ndarray:
    """``[A^M, G_M]`` with ``G_M = sum_{i<M} A^i B``: M fast steps under one held input,
    ``x(k+M) = A^M x(k) + G_M u``.

    Returns:
        (nx, nx + m).
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    Ak, G = np.eye(A.shape[0]), np.zeros_like(B)
    for _ in range(int(steps)):
        G = A @ G + B
        Ak = A @ Ak
    return np.hstack([Ak, G])
