"""First-moment based estimator MBE1 (paper Sec. V-B, eq. 21-25).

A Luenberger observer at the slow rate on the first image moment. With ``x(j, 0)`` the
a priori state of frame period ``j`` and ``us(j)`` its inputs, the predicted first moment
is (eq. 22-24, per axis)::

    m1hat(j) = Psi1 + Cs x(j, 0) + Ds vec(us(j))        Psi1 = (eta_x0[, eta_y0])

``Psi1`` is the kernel's first moment (its centroid: the centre ``eta0`` of a Gaussian or
of a :class:`~blur_env.kernel.SampledKernel` whose ``origin`` is its centroid),
``Cs = mean_i C A^i``. The measured ``m1(j)`` is ``m10`` (and ``m01`` for two axes) of the
background-subtracted frame (eq. 12). Like every estimator's, ``measure`` and
``predict_moment`` work about the kernel centre ``eta0`` (``m1 - eta0``, predicted as
``(Psi1 - eta0) + Cs x + Ds vec(us)``, the kernel's first moments about its centre as the
camera samples them, :func:`blur_env.moments.kernel_moment_function`; zero for a
Gaussian), so the residual is the same either way. On a one-row sensor they are the
moments of the PSF's cut along the row (``row=0.0``), what the row sees of a
non-separable PSF.
The paper's update, eq. 21::

    x(j+1, 0) = x(j, N) + L (m1(j) - m1hat(j)),       x(j, N) = As x(j, 0) + Bs vec(us(j))

so that the a priori error obeys ``e(j+1) = (As - L Cs) e(j)`` (eq. 25). On the shared
interface the a posteriori estimate of period ``j`` is ``x(j, 0) + Lpost (m1 - m1hat)``
with ``As Lpost = L``: propagating it gives eq. 21 exactly.

The gain, stable by construction (:func:`observer_gains`, :meth:`MBE1._default_gain`):

- ``Lpost`` is never ``As^-1 L`` of an ill-conditioned ``As``. A zero-order-hold ``As =
  expm(A Tf)^N`` is invertible, but a fast mode makes it nearly singular (a 50 /s actuator
  lag: an eigenvalue ``exp(-50 Ts) = 2e-9``), and placing that mode at 0.5 asks for a
  gain that ``As^-1`` multiplies by 5e8 (6.9e6 per pixel of innovation: the estimate
  diverged to 1e7-1e11 px). A pole equal to an eigenvalue of ``As`` keeps its mode where
  it is, without gain: the placement works on the other modes' invariant subspace (an
  ordered Schur form) and inverts only their block; poles that would place a mode so
  fast that the block is ill-conditioned are refused, naming ``poles``.
- Default (no ``poles``, no ``L``): the paper's MBE1, every pole at 0.5, where every mode
  of ``As`` is slower than 0.5 and that placement's steady error at the camera's noise is
  within :data:`PLACEMENT_MARGIN` of the steady-state Kalman gain's (the paper's
  setups: a factor 2.6-3.5). Elsewhere the steady-state Kalman gain of the frame-rate
  first-moment system from ``Q`` and the moment noise ``R`` of the model's frame at rest
  (``design`` says which): a mode already faster than 0.5, or one the frame-rate moment
  barely sees (a lightly damped mirror ringing at a multiple of half the frame rate, where
  ``As`` is nearly a multiple of the identity and the placement's gain amplifies a dim
  frame's ~100 px moment noise 20-fold: the dim row's divergence), or a moment so noisy
  that pulling the error in by half per frame costs more than it gains.
- Where no stable first-moment observer exists (a mode with ``|lambda| >= 1`` that the
  first moment does not see: a tone at a multiple of half the frame rate, an undamped
  mirror ringing once per frame period) MBE1 refuses at construction, naming ``plant``
  (or ``disturbance``).

Covariance: a fixed gain is not optimal, but its error covariance is still exact to first
order. With ``R`` the first moment's noise covariance under the camera's pixel variance
(:func:`blur_env.noise.pixel_variance` of the measured frame, ``R_ab = sum (w_a - m_a)
(w_b - m_b) var / (sum S)^2``), the Joseph form for any gain::

    P_post  = (I - Lpost Cs) P_prior (I - Lpost Cs)^T + Lpost R Lpost^T
    P_next  = As P_post As^T + Q                               (Q = 1e-4 P0, P0 default_P0)

so ``P_prior``/``P_post`` say how far to trust MBE1, as MomentEKF's and IBE's do.
"""

from __future__ import annotations

import warnings
from functools import cached_property

import numpy as np
from scipy.linalg import LinAlgWarning, schur, solve_discrete_are, solve_discrete_lyapunov
from scipy.signal import place_poles

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.moments import kernel_moment_function
from blur_env.noise import pixel_variance
from blur_env.plant import matrix_powers

from ..core.base import Correction, Diagnostics, Estimator, _float_array
from ..core.lifting import vec_inputs

__all__ = [
    "MBE1", "mbe1_gain", "observer_gains", "DEFAULT_POLE", "ILL_CONDITIONED", "KEEP_TOLERANCE", "PLACEMENT_MARGIN",
]

#: Default pole of every mode of the error dynamics ``As - L Cs``: the error shrinks by about
#: half per frame. Deadbeat (0) reacts fully to every noisy moment; 0.5 is a moderate,
#: noise-tolerant transient (the paper's MBEs also show a transient over several frames).
DEFAULT_POLE = 0.5
#: A pole within this distance of an eigenvalue of ``As`` keeps that mode where it is (no gain):
#: a mode that makes ``As`` ill-conditioned (``|lambda|`` below about 1e-8) is kept by a pole at 0.
KEEP_TOLERANCE = 1e-8
#: A block of ``As`` to invert (the placed modes', or ``As`` for a given ``L``) at or above
#: this condition number is refused: ``As^-1 L`` would amplify the moment's noise by it.
ILL_CONDITIONED = 1e8
#: The default gain is the paper's placement while its steady error is within this factor
#: of the steady-state Kalman gain's (:meth:`MBE1._default_gain`), else that Kalman gain.
PLACEMENT_MARGIN = 10.0


def _as_poles(poles, axes: int, n: int) -> np.ndarray:
    """Poles as an (axes, n) complex array: (n,) is used for every axis."""
    raw = np.asarray(poles, dtype=object) if not isinstance(poles, np.ndarray) else poles
    if raw.dtype == bool or any(isinstance(v, (bool, np.bool_, str, bytes)) for v in np.ravel(raw)):
        raise InvalidInputError(f"poles must be numbers, got {poles!r}")
    try:
        P = np.asarray(poles, dtype=complex)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"poles must be numbers, got {poles!r}") from exc
    if P.ndim == 0:
        P = P.reshape(1)
    if P.ndim == 1:
        if P.shape[0] != n:
            raise ValueError(
                f"poles: need {n} per axis (the plant order), got {P.shape[0]}: {poles!r}"
            )
        P = np.broadcast_to(P, (axes, n))
    elif P.shape != (axes, n):
        raise ValueError(f"poles must have shape ({n},) or ({axes}, {n}), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"poles must be finite, got {np.asarray(poles).tolist()}")
    for a in range(axes):
        row = P[a]
        if not np.allclose(np.sort_complex(row), np.sort_complex(row.conj()), rtol=0, atol=1e-12):
            raise ValueError(
                f"poles of axis {a} must be real or come in complex-conjugate pairs, got "
                f"{row.tolist()}"
            )
    return P


def _ackermann(A: np.ndarray, c: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Observer gain l (n,) with eig(A - l c) = poles, Ackermann's formula (repeated poles)."""
    n = A.shape[0]
    O = np.vstack([c @ np.linalg.matrix_power(A, k) for k in range(n)])
    coeffs = np.real(np.poly(poles))  # characteristic polynomial, leading 1
    phi = np.zeros_like(A)
    for a_k in coeffs:  # Horner: phi(A) = (..((A + a1) A + a2) A ..) + an
        phi = phi @ A + a_k * np.eye(n)
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    return phi @ np.linalg.solve(O, e_n)


def _matched(poles: np.ndarray, eigs: np.ndarray) -> np.ndarray:
    """Which ``poles`` are eigenvalues of the block (within :data:`KEEP_TOLERANCE`), each
    eigenvalue matched at most once: those modes are kept where they are (bool (n,))."""
    kept = np.zeros(len(poles), dtype=bool)
    free = list(range(len(eigs)))
    for i, p in enumerate(poles):
        if free:
            d = np.abs(eigs[free] - p)
            k = int(np.argmin(d))
            if d[k] <= KEEP_TOLERANCE:
                kept[i] = True
                free.pop(k)
    return kept


def _placed_block(A_a: np.ndarray, c_a: np.ndarray, keep: np.ndarray, axis: int):
    """``(U1, T11, c1)``: the modes of ``A_a`` to place, apart from those kept.

    Without a kept mode, ``U1 = I`` and the block is ``A_a`` itself (eq. 21 as the paper
    places it). Otherwise an ordered real Schur form ``A_a = U T U^T`` puts the placed
    modes first; ``U1`` (n, k) spans their invariant subspace and ``T11`` (k, k) is ``A_a``
    on it, so a gain ``U1 l1`` moves only them (the kept modes' block ``T22`` is untouched).
    """
    n = A_a.shape[0]
    if keep.size == 0:
        return np.eye(n), A_a, c_a
    tol = KEEP_TOLERANCE

    def placed(re, im):  # scipy hands real and imaginary parts
        return bool(np.all(np.abs(keep - complex(re, im)) > tol))

    T, Z, k = schur(A_a, output="real", sort=placed)
    if k != n - keep.size:  # a conjugate pair split between kept and placed
        raise ValueError(
            f"poles of axis {axis}: a complex pair of As must be kept or placed together, got kept "
            f"{keep.tolist()}"
        )
    return Z[:, :k], T[:k, :k], c_a @ Z[:, :k]


def observer_gains(As, Cs, poles) -> tuple[np.ndarray, np.ndarray]:
    """MBE1's gains ``(L, Lpost)``, (nx, axes) each, placing the eigenvalues of ``As - L Cs``
    at ``poles``, with ``As Lpost = L`` computed without inverting ``As``.

    Args:
        As: (nx, nx) lifted transition, block diagonal over the axes (``Lifted.As``).
        Cs: (axes, nx) lifted first-moment output (``Lifted.Cs``), axis ``a`` reading block ``a``.
        poles: n = nx / axes poles used for every axis, or (axes, n), one row per axis.
            Real, or complex in conjugate pairs. A pole equal to an eigenvalue of the axis'
            block (within :data:`KEEP_TOLERANCE`) keeps that mode where it is.

    Returns:
        ``L``, the a priori gain of eq. 21, and ``Lpost``, its a posteriori form: the
        estimate of period j is ``x(j, 0) + Lpost (m1 - m1hat)`` and ``L = As Lpost``
        (eq. 21 then reads ``x(j+1, 0) = As x_post + Bs us``).

    The placed modes (all of them when none is kept) form a block ``T11`` of ``As`` on
    their invariant subspace ``U1`` (:func:`_placed_block`). Each axis is designed on the
    dual pair ``(T11^T, (c U1)^T)`` with ``scipy.signal.place_poles`` (Ackermann's formula
    for a repeated pole, which ``place_poles`` cannot place with one output), giving
    ``l1``; then ``L = U1 l1`` and ``Lpost = U1 T11^-1 l1``. A kept mode takes no gain, so
    a mode of ``As`` near zero (a fast actuator lag: ``exp(-50 Ts) = 2e-9``) never enters
    ``T11^-1``: ``Lpost`` stays as small as ``L``.

    Raises:
        ValueError: a pair ``(T11, c U1)`` not observable (its poles cannot be placed),
            malformed poles, a non-finite gain, or a placed block so ill-conditioned
            (``cond(T11) >= ILL_CONDITIONED``: a mode placed far slower than it decays on
            its own) that ``Lpost`` would amplify the moment's noise by the condition number.
    """
    As = np.asarray(As, dtype=float)
    Cs = np.atleast_2d(np.asarray(Cs, dtype=float))
    if As.ndim != 2 or As.shape[0] != As.shape[1]:
        raise ValueError(f"As must be square, got shape {As.shape}")
    axes, nx = Cs.shape
    if nx != As.shape[0] or nx % axes:
        raise ValueError(f"Cs must have shape (axes, {As.shape[0]}), got {Cs.shape}")
    n = nx // axes
    P = _as_poles(poles, axes, n)
    blocks = []  # per axis (U1, T11, l1)
    for a in range(axes):
        blk = slice(a * n, (a + 1) * n)
        A_a = As[blk, blk]
        p_a = P[a]
        kept = _matched(p_a, np.linalg.eigvals(A_a))
        U1, T11, c1 = _placed_block(A_a, Cs[a, blk], p_a[kept], a)
        blocks.append((U1, T11, _place(T11, c1, p_a[~kept], P[a], a)))
    # all axes at once: U1 and T11 block diagonal (As itself when no mode is kept)
    sizes = np.cumsum([0] + [len(b[2]) for b in blocks])
    U1 = np.zeros((nx, sizes[-1]))
    T11 = np.zeros((sizes[-1], sizes[-1]))
    l1 = np.zeros((sizes[-1], axes))
    for a, (u, t, g) in enumerate(blocks):
        part = slice(sizes[a], sizes[a + 1])
        U1[a * n:(a + 1) * n, part], T11[part, part], l1[part, a] = u, t, g
    L = U1 @ l1
    Lpost = U1 @ np.linalg.solve(T11, l1) if sizes[-1] else np.zeros((nx, axes))
    return L, Lpost


def _place(T11: np.ndarray, c1: np.ndarray, p: np.ndarray, asked: np.ndarray, a: int) -> np.ndarray:
    """``l1`` placing the eigenvalues of ``T11 - l1 c1`` at ``p`` (see
    :func:`observer_gains`; ``asked``: the axis' poles as given, for the messages)."""
    k = T11.shape[0]
    if k == 0:
        return np.zeros(0)
    O = np.vstack([c1 @ np.linalg.matrix_power(T11, i) for i in range(k)])
    s = np.linalg.svd(O, compute_uv=False)
    if s[-1] <= 1e-12 * max(s[0], 1e-300):
        raise ValueError(f"(As, Cs) of axis {a} is not observable: its poles cannot be placed")
    if np.all(np.abs(p.imag) == 0):
        p = p.real
    gaps = np.abs(p[:, None] - p[None, :])[~np.eye(k, dtype=bool)]
    repeated = gaps.size > 0 and float(np.min(gaps)) < 1e-9 * max(1.0, float(np.max(np.abs(p))))
    with np.errstate(all="ignore"):  # absurd poles overflow: caught as a non-finite gain
        if repeated:
            l1 = _ackermann(T11, c1, p)
        else:
            l1 = place_poles(T11.T, c1[:, None], p).gain_matrix[0]
    if not np.all(np.isfinite(l1)):
        raise ValueError(f"poles {asked.tolist()} of axis {a} give a non-finite gain L")
    cond = float(np.linalg.cond(T11))
    if not cond < ILL_CONDITIONED:
        ev = np.linalg.eigvals(T11)
        small = ev[np.argmin(np.abs(ev))]
        raise ValueError(
            f"poles {np.real_if_close(asked).tolist()} of axis {a}: they place the mode of As at "
            f"{small:.3g}, which decays faster than its pole, and the placed block is ill-conditioned "
            f"(cond {cond:.3g}), so the a posteriori gain As^-1 L would amplify the moment's noise by it; "
            "keep that mode (give its eigenvalue, or 0, as its pole) or leave poles=None (MBE1 then "
            "chooses a gain for the plant)"
        )
    return l1


def mbe1_gain(As, Cs, poles) -> np.ndarray:
    """MBE1's a priori gain L (nx, axes): the first of :func:`observer_gains`.

    Args:
        As: (nx, nx) lifted transition, block diagonal over the axes (``Lifted.As``).
        Cs: (axes, nx) lifted first-moment output (``Lifted.Cs``).
        poles: n poles per axis, or (axes, n) (:func:`observer_gains`).

    Returns:
        L (nx, axes) with ``eig(As - L Cs) = poles``.

    Raises:
        ValueError: see :func:`observer_gains`.
    """
    return observer_gains(As, Cs, poles)[0]


class MBE1(Estimator):
    """First-moment Luenberger observer at the frame rate, eq. 21-25.

    Args:
        plant: the mirror's plant, one for every axis or a list of one per axis (default
            ``Plant.fsm()``; see :class:`~estimators.core.base.Estimator`).
        timing: the multi-rate timing (default ``Timing()``).
        camera: the camera model the estimator assumes (default ``Camera()``).
        axes: 1 or 2, the mirror's axes.
        poles: eigenvalues of the error dynamics ``As - L Cs``; n per axis (used for every
            axis) or (axes, n); a pole equal to an eigenvalue of ``As`` keeps that mode.
            Default: every pole at :data:`DEFAULT_POLE` (0.5) where that design applies,
            else the steady-state Kalman gain (module docstring, ``design``).
        L: the gain (nx, axes) of eq. 21 directly (not with ``poles``; refused for an
            ill-conditioned ``As``, whose ``As^-1 L`` is undefined).
        P0: (nx, nx) covariance of ``reset(x0=...)`` without one (default
            :meth:`~estimators.core.base.Estimator.default_P0`): where the fixed-gain error
            covariance that MBE1 propagates starts.
        Q: (nx, nx) process noise per frame period of that covariance (default ``1e-4 P0``).
        disturbance: a :class:`~estimators.core.disturbance_model.DisturbanceModel` whose
            states augment the mirror's (a bias or a band-limited term; one moment does not
            observe a tone), or None.

    Attributes:
        L: the a priori gain of eq. 21; ``Lpost`` its a posteriori form (``As Lpost = L``).
        design: ``"poles"`` (placed), ``"kalman"`` (the default's steady-state Kalman gain)
            or ``"L"`` (given).
        poles: the poles placed ((axes, n)), or the eigenvalues of ``As - L Cs``.
        Psi1: (axes,) kernel first moments about the pixel origin (eta_x0[, eta_y0] for a
            Gaussian).

    Raises:
        ValueError: malformed ``poles`` or ``L`` (named), poles outside the unit circle or
            that cannot be placed (a mode the moment does not see, an ill-conditioned block).
        InvalidValueError: no stable first-moment observer of the model exists (field
            ``plant``, or ``disturbance`` for a disturbance model's tone).
    """

    def __init__(
        self, plant=None, timing=None, camera=None, axes=1, *, poles=None, L=None, P0=None, Q=None,
        disturbance=None,
    ):
        super().__init__(plant, timing, camera, axes, disturbance=disturbance)
        lf = self.lifted
        kern = self.camera.kernel
        # a one-row sensor (y = 0) sees the PSF's cut along its row, whose moments are not
        # the plane's unless the PSF is separable (a diagonal Gaussian's are, bit for bit)
        row = 0.0 if self.camera.shape[0] == 1 else None
        origin = kernel_moment_function(kern, "point", about="origin", row=row)
        self.Psi1 = np.array([origin(1, 0), origin(0, 1)])[: self.axes]
        # Psi1 - eta0 as the camera samples the kernel: a sampled PSF's centroid need not sit
        # at its centre (an origin at its peak); it is the moment that eq. 14 composes
        about = kernel_moment_function(kern, self.camera.mode, about="center", row=row)
        offset = np.array([about(1, 0), about(0, 1)])[: self.axes]
        self._offset = offset if np.any(offset != 0.0) else None  # a Gaussian's: none at all
        self.P0 = self.default_P0() if P0 is None else self._cov("P0", P0)
        self.Q = self.default_Q(self.P0) if Q is None else self._cov("Q", Q)
        H, W = self.camera.shape
        center = self.camera.kernel.center
        self._dx = np.arange(W, dtype=float) - center[0]
        self._dy = np.arange(H, dtype=float) - center[1]
        if L is not None:
            if poles is not None:
                raise ValueError("give either L or poles, not both")
            self.L, self.Lpost = self._given_gain(L)
            self.design, self.poles = "L", np.linalg.eigvals(self.error_matrix)
        elif poles is not None:
            P = _as_poles(poles, self.axes, lf.n)
            if np.any(np.abs(P) >= 1.0):  # the observer's error must shrink
                raise ValueError(
                    f"poles must lie inside the unit circle (|p| < 1), got {np.asarray(poles).tolist()}"
                )
            self.L, self.Lpost = self._gain(poles)
            self.design, self.poles = "poles", P
        else:
            self.L, self.Lpost, self.design = self._default_gain()
            self.poles = self.paper_poles() if self.design == "poles" else np.linalg.eigvals(self.error_matrix)
        if not np.all(np.isfinite(self.L)) or not np.all(np.isfinite(self.Lpost)):
            raise ValueError(f"poles {np.asarray(poles).tolist()} give a non-finite gain L")

    def _given_gain(self, L) -> tuple[np.ndarray, np.ndarray]:
        """``(L, Lpost)`` of a gain given directly: checked, stable, ``Lpost = As^-1 L``."""
        lf = self.lifted
        G = _float_array("L", L)
        if G.ndim == 1 and self.axes == 1:
            G = G[:, None]
        if G.shape != (self.nx, self.axes):
            raise ValueError(
                f"L must have shape (nx, axes) = ({self.nx}, {self.axes}), got {np.shape(L)}"
            )
        if not np.all(np.isfinite(G)):
            raise ValueError("L must be finite")
        with np.errstate(all="ignore"):
            poles = np.linalg.eigvals(lf.As - G @ lf.Cs)
            if not np.all(np.abs(poles) < 1.0):
                raise ValueError(
                    f"L gives error dynamics As - L Cs with poles {poles.tolist()}: they "
                    f"must lie inside the unit circle"
                )
        cond = float(np.linalg.cond(lf.As))
        if not cond < ILL_CONDITIONED:
            raise ValueError(
                f"L: As is ill-conditioned (cond {cond:.3g}), so the a posteriori gain As^-1 L cannot be "
                "formed without amplifying the moment's noise by it; give poles instead (a mode of As "
                "that decays faster than its pole is then kept, without gain)"
            )
        return G.copy(), np.linalg.solve(lf.As, G)

    def paper_poles(self) -> np.ndarray:
        """The paper's poles for this plant, (axes, n): :data:`DEFAULT_POLE` for every mode
        of ``As`` slower than it (``|lambda| > 0.5``), each faster mode's own eigenvalue (kept
        where it is: moving it to 0.5 would slow it down, through a gain ``As^-1 L`` that
        grows as ``1 / |lambda|``). On the paper's mirror both modes (``|lambda| = 0.89``)
        are placed at 0.5, the paper's MBE1 and the default; ``poles=est.paper_poles()``
        places them on any plant."""
        n = self.lifted.n
        out = np.empty((self.axes, n), dtype=complex)
        for a in range(self.axes):
            blk = slice(a * n, (a + 1) * n)
            ev = np.linalg.eigvals(self.lifted.As[blk, blk])
            out[a] = np.where(np.abs(ev) > DEFAULT_POLE, DEFAULT_POLE, ev)
        return out

    def _default_gain(self) -> tuple[np.ndarray, np.ndarray, str]:
        """``(L, Lpost, design)`` without poles or L.

        The paper's MBE1, every pole at :data:`DEFAULT_POLE` (``"poles"``), where that
        design applies: every mode of ``As`` is slower than the pole (none would be slowed
        down), the first moment observes them all, and the placement's steady error at the
        camera's noise is within :data:`PLACEMENT_MARGIN` times that of the best fixed gain,
        the steady-state Kalman gain of the frame-rate first-moment system
        (:meth:`steady_output_error` of both). Elsewhere that Kalman gain (``"kalman"``,
        :meth:`kalman_gain`), stable whenever any first-moment observer is.

        The margin is met by 2.6-3.5 on the paper's setups (one and two axes, read noise
        1-50 counts, Ne = 50-399); it fails where the placement pulls a mode that the
        frame-rate moment barely sees (a lightly damped mirror ringing near a multiple of
        half the frame rate: ``As`` nearly a multiple of the identity) by an enormous gain,
        or where a dim frame's moment is so noisy that moving the error by half per frame
        costs more than it gains (14-47 on the paper's mirror with Ne = 12 and a peak of
        3000-10000 counts/s).

        Raises:
            InvalidValueError: no stable first-moment observer exists (field ``plant``; or
                ``disturbance`` when a disturbance model is given).
        """
        poles = self.paper_poles()
        R = self.nominal_noise_cov()
        placed, why = None, []
        if np.all(poles == DEFAULT_POLE):  # no mode is faster than the pole: the paper's design
            try:
                placed = observer_gains(self.lifted.As, self.lifted.Cs, poles)
            except ValueError as exc:
                if "not observable" not in str(exc) and "ill-conditioned" not in str(exc):
                    raise
                why.append(str(exc))
        try:
            kalman = self.kalman_gain(R)
        except ValueError as exc:
            if placed is not None:  # the placement is stable: keep it
                return placed[0], placed[1], "poles"
            self._refuse("; ".join(why + [str(exc)]))
        if placed is not None:
            if np.all(self.steady_output_error(*placed, R=R)
                      <= PLACEMENT_MARGIN * self.steady_output_error(*kalman, R=R)):
                return placed[0], placed[1], "poles"
        return kalman[0], kalman[1], "kalman"

    def _refuse(self, why: str):
        """Raise: no stable first-moment observer of this model exists."""
        model = self.disturbance_model
        if model is not None:
            raise InvalidValueError(
                f"disturbance: MBE1 cannot observe {model!r} from the first moment alone ({why}); "
                "use MomentEKF or IBE for tones, or a model MBE1 observes", "disturbance"
            )
        ev = np.linalg.eigvals(self.lifted.As)
        slow = np.real_if_close(np.round(ev[np.abs(ev) >= 1.0 - 1e-9], 6)).tolist()
        raise InvalidValueError(
            f"plant: no stable first-moment observer exists: a mode of As that does not decay (|lambda| >= 1: "
            f"{slow}) is not observable from the frame-rate first moment ({why}); use MomentEKF or IBE, or "
            "another frame period", "plant",
        )

    def nominal_noise_cov(self) -> np.ndarray:
        """R (axes, axes): the first moment's noise covariance on the model's noise-free
        frame of the spot at rest (:meth:`noise_cov` of ``camera.expected``), pixels^2."""
        lf, tm = self.lifted, self.timing
        outputs = lf.exposure_outputs(np.zeros(self.nx), np.zeros((tm.frame_steps, self.axes)))
        return self._noise_cov(self.camera.expected(outputs, tm.tf)[None])[0]

    def steady_output_error(self, L=None, Lpost=None, R=None) -> np.ndarray:
        """(axes,) RMS steady-state error of the a posteriori path over a frame period
        (``y(j, k) = C A^k x(j, 0)``, k < N) of a fixed gain, pixels.

        The a priori error ``P- = F P- F^T + Q + L R L^T`` (``F = As - L Cs``, a discrete
        Lyapunov equation), the a posteriori one its Joseph form ``(I - Lpost Cs) P-
        (I - Lpost Cs)^T + Lpost R Lpost^T``; the path's variance is
        ``mean_k C A^k P+ (C A^k)^T`` per axis.

        Args:
            L: the a priori gain (default: MBE1's own).
            Lpost: its a posteriori form (default: MBE1's own).
            R: the moment noise (default :meth:`nominal_noise_cov`).

        Returns:
            (axes,) pixels (zeros where ``R`` is undefined; inf where it overflows).
        """
        lf = self.lifted
        L = self.L if L is None else L
        Lpost = self.Lpost if Lpost is None else Lpost
        R = self.nominal_noise_cov() if R is None else R
        if not np.all(np.isfinite(R)):
            return np.zeros(self.axes)
        F = lf.As - L @ lf.Cs
        with np.errstate(all="ignore"), warnings.catch_warnings():
            # a placement's huge gain makes the equation ill-conditioned: its error is huge either way
            warnings.simplefilter("ignore", LinAlgWarning)
            Pm = solve_discrete_lyapunov(F, self.Q + L @ R @ L.T)
            IKC = np.eye(self.nx) - Lpost @ lf.Cs
            Pp = IKC @ Pm @ IKC.T + Lpost @ R @ Lpost.T
            n = lf.n
            out = np.empty(self.axes)
            for a, rows in enumerate(self._period_rows):
                blk = slice(a * n, (a + 1) * n)
                out[a] = np.sqrt(np.mean(np.einsum("ki,ij,kj->k", rows, Pp[blk, blk], rows)))
        return np.where(np.isfinite(out), out, np.inf)

    @cached_property
    def _period_rows(self) -> list[np.ndarray]:
        """Per axis (N, n): ``C A^k``, k < N, the free output over a frame period."""
        N = self.timing.frame_steps
        return [np.einsum("j,kji->ki", d.C[0], matrix_powers(d.A, N)) for d in self._discrete]

    def kalman_gain(self, R=None) -> tuple[np.ndarray, np.ndarray]:
        """``(L, Lpost)`` of the steady-state Kalman filter of the frame-rate first-moment
        system ``x(j+1, 0) = As x(j, 0) + w``, ``m1 = Cs x + v`` (``cov w = Q``, ``cov v = R``).

        ``P`` solves the discrete algebraic Riccati equation (the a priori covariance),
        ``Lpost = P Cs^T (Cs P Cs^T + R)^-1`` and ``L = As Lpost``: no inverse of ``As``.

        Args:
            R: the moment noise (default :meth:`nominal_noise_cov`).

        Returns:
            ``(L, Lpost)``, (nx, axes) each, with ``As - L Cs`` of spectral radius < 1.

        Raises:
            ValueError: no stabilizing solution (the pair ``(As, Cs)`` not detectable), or
                ``R`` undefined.
        """
        lf = self.lifted
        R = self.nominal_noise_cov() if R is None else np.asarray(R, dtype=float)
        if not np.all(np.isfinite(R)):
            raise ValueError("the moment noise R is undefined: the model's frame at rest holds no net light")
        try:
            with np.errstate(all="ignore"):
                P = solve_discrete_are(lf.As.T, lf.Cs.T, self.Q, R)
                S = lf.Cs @ P @ lf.Cs.T + R
                Lpost = np.linalg.solve(S.T, (P @ lf.Cs.T).T).T
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"the Riccati equation has no stabilizing solution: {exc}") from exc
        L = lf.As @ Lpost
        with np.errstate(all="ignore"):
            radius = float(np.max(np.abs(np.linalg.eigvals(lf.As - L @ lf.Cs)))) if np.all(np.isfinite(L)) else np.inf
        if not radius < 1.0:
            raise ValueError(f"the Kalman gain's error dynamics have spectral radius {radius:.6g} >= 1 "
                             "(the pair (As, Cs) is not detectable)")
        return L, Lpost

    def _gain(self, poles) -> tuple[np.ndarray, np.ndarray]:
        """:func:`observer_gains` of the lifted model; an unobservable model because of the
        disturbance model is named as such (the frames' first moment cannot tell a tone
        from the mirror's own motion)."""
        lf = self.lifted
        try:
            return observer_gains(lf.As, lf.Cs, poles)
        except ValueError as exc:
            model = self.disturbance_model
            if model is None or "not observable" not in str(exc):
                raise
            raise InvalidValueError(
                f"disturbance: MBE1 cannot observe {model!r} from the first moment alone ({exc}); "
                "use MomentEKF or IBE for tones, or a model MBE1 observes", "disturbance"
            ) from exc

    def _repr_args(self) -> dict:
        poles = np.real_if_close(np.asarray(self.poles))
        args = {"poles": np.round(poles, 6).tolist()}
        return args if self.design == "poles" else {"design": self.design, **args}

    @property
    def error_matrix(self) -> np.ndarray:
        """As - L Cs: the a priori error e(j+1) = (As - L Cs) e(j), eq. 25."""
        return self.lifted.As - self.L @ self.lifted.Cs

    def predict_moment(self, x, us) -> np.ndarray:
        """The predicted first moment about the kernel centre, eq. 23.

        Args:
            x: a priori x(j, 0), (nx,) or stacked (..., nx).
            us: the period's inputs (N, axes), or stacked (..., N, axes) with ``x``.

        Returns:
            ``m1hat - eta0 = (Psi1 - eta0) + Cs x + Ds vec(us)``, (..., axes) pixels
            (``Psi1 = eta0`` for a Gaussian kernel).
        """
        lf = self.lifted
        m = np.asarray(x, dtype=float) @ lf.Cs.T + vec_inputs(us) @ lf.Ds.T
        return m if self._offset is None else m + self._offset

    def noise_cov(self, Y) -> np.ndarray:
        """Covariance of the measured first moments of frame ``Y`` (module docstring).

        Returns:
            R (axes, axes) in pixels^2; NaN when the frame holds no net light.

        Raises:
            InvalidInputError: the image is not a real numeric array; ValueError: its shape.
        """
        return self._noise_cov(self._inspect_frame(self._image(Y))[0])

    def _noise_cov(self, Y: np.ndarray, m: np.ndarray | None = None) -> np.ndarray:
        """:meth:`noise_cov` of frames (..., H, W) already checked and masked (``m``: their
        first moments (..., axes), when the caller has them): (..., axes, axes)."""
        m = self._first_moments(Y) if m is None else m
        total = self.signal(Y).sum(axis=(-2, -1))
        cam = self.camera
        finite = np.isfinite(Y)
        var = np.where(finite, pixel_variance(np.where(finite, Y, 0.0), read_noise=cam.read_noise,
                                              gain=cam.gain, bits=cam.bits), 0.0)
        ex = self._dx - m[..., :1]
        with np.errstate(invalid="ignore", divide="ignore"):
            Rxx = np.einsum("...w,...w->...", var.sum(axis=-2), ex**2)
            if self.axes == 1:
                R = Rxx[..., None, None]
            else:
                ey = self._dy - m[..., 1:]
                Ryy = np.einsum("...h,...h->...", var.sum(axis=-1), ey**2)
                Rxy = np.einsum("...h,...hw,...w->...", ey, var, ex)
                R = np.stack([Rxx, Rxy, Rxy, Ryy], axis=-1).reshape(Rxx.shape + (2, 2))
            R = R / (total**2)[..., None, None]
        return np.where(np.isfinite(m).all(axis=-1)[..., None, None], R, np.nan)  # NaN: no net light

    def _correct(self, Y, us) -> Correction:
        """The correction of one frame: :meth:`_correct_stacked` on a batch of one."""
        corr = self._correct_stacked([self], Y[None], us[None])[0]
        if corr is None:
            return Correction(self.x_prior.copy(), None, Diagnostics(
                skipped=True, reason="no net light above the modelled background (moment undefined)"
            ))
        return corr

    # batched corrections (estimators.core.batch.update_many) ---------------------------------------
    batched_correction = True

    def _batch_constants(self) -> tuple:
        lf = self.lifted
        return (self.axes, self.nx) + tuple(
            np.ascontiguousarray(a).tobytes() for a in (self.L, self.Lpost, lf.As, lf.Bs, lf.Cs, lf.Ds))

    @classmethod
    def correct_many(cls, requests) -> list[Correction | None]:
        """:meth:`_correct` of many estimators of one :attr:`batch_model` at once
        (:meth:`_correct_stacked`); None where the frame holds no net light or an estimator
        has no covariance (its own ``_correct`` reports it)."""
        ests = [r.est for r in requests]
        if any(e.P_prior is None for e in ests):  # a batch has a covariance throughout, or none
            return [None] * len(requests)
        return cls._correct_stacked(ests, np.array([r.Y for r in requests]), np.array([r.us for r in requests]))

    @staticmethod
    def _correct_stacked(ests: list, Y: np.ndarray, us: np.ndarray) -> list[Correction | None]:
        """The correction of eq. 21 and its Joseph covariance (module docstring) for B
        estimators of one :attr:`batch_model`, each against its ``x_prior``/``P_prior``.

        The one implementation of MBE1's correction: :meth:`_correct` runs it on a batch of
        one, :meth:`correct_many` on many. Every product is a stacked matrix product over
        the batch, whose entries for one estimator do not depend on the others.

        Args:
            ests: the estimators, all with ``P_prior`` set or all with None.
            Y: their frames (B, H, W), checked and masked (masked pixels NaN).
            us: their periods' inputs (B, N, axes).

        Returns:
            One :class:`Correction` per estimator (``x_next`` eq. 21 itself, exact even for a
            poorly conditioned As; ``P_post`` None without ``P_prior``), None where the frame
            holds no net light above the modelled background (the moment is undefined).
        """
        e = ests[0]
        lf = e.lifted
        X = np.array([est.x_prior for est in ests])  # (B, nx)
        m1 = e._first_moments(Y)
        lit = np.isfinite(m1).all(axis=1)
        resid = m1 - e.predict_moment(X, us)  # measured minus predicted, eq. 23
        x_post = X + resid @ e.Lpost.T
        x_next = lf.next_start(X, us) + resid @ e.L.T  # eq. 21
        P_post: list | np.ndarray = [None] * len(ests)
        if e.P_prior is not None:
            IKC = np.eye(e.nx) - e.Lpost @ lf.Cs
            P = np.array([est.P_prior for est in ests])
            P_post = IKC @ P @ IKC.T + e.Lpost @ e._noise_cov(Y, m1) @ e.Lpost.T
        cost = (resid[:, None, :] @ resid[:, :, None])[:, 0, 0]
        return [
            Correction(x_post[b], P_post[b], Diagnostics(
                iterations=0, cost=float(cost[b]), converged=True, moment_residual=resid[b].copy(),
            ), x_next=x_next[b]) if lit[b] else None
            for b in range(len(ests))
        ]
