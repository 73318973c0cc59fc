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
with ``As Lpost = L``: propagating it gives eq. 21 exactly. (``As`` of a zero-order-hold
plant, ``expm(A Tf)^N``, is always invertible; for an ill-conditioned ``As`` the minimum-norm
``Lpost`` is used and the a priori state is still set to eq. 21 exactly.)

Covariance: a fixed gain is not optimal, but its error covariance is still exact to first
order. With ``R`` the first moment's noise covariance under the camera's pixel variance
(:func:`blur_env.noise.pixel_variance` of the measured frame, ``R_ab = sum (w_a - m_a)
(w_b - m_b) var / (sum S)^2``), the Joseph form for any gain::

    P_post  = (I - Lpost Cs) P_prior (I - Lpost Cs)^T + Lpost R Lpost^T
    P_next  = As P_post As^T + Q                               (Q = 1e-4 P0, P0 default_P0)

so ``P_prior``/``P_post`` say how far to trust MBE1, as MomentEKF's and IBE's do.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import place_poles

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.moments import kernel_moment_function
from blur_env.noise import pixel_variance

from ..core.base import Correction, Diagnostics, Estimator, _float_array
from ..core.lifting import vec_inputs

__all__ = ["MBE1", "mbe1_gain", "DEFAULT_POLE"]

#: Default pole of every mode of the error dynamics ``As - L Cs``: the error shrinks by about
#: half per frame. Deadbeat (0) reacts fully to every noisy moment; 0.5 is a moderate,
#: noise-tolerant transient (the paper's MBEs also show a transient over several frames).
DEFAULT_POLE = 0.5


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


def mbe1_gain(As, Cs, poles) -> np.ndarray:
    """MBE1 gain L (nx, axes) placing the eigenvalues of ``As - L Cs`` at ``poles``.

    Args:
        As: (nx, nx) lifted transition, block diagonal over the axes (``Lifted.As``).
        Cs: (axes, nx) lifted first-moment output (``Lifted.Cs``), axis ``a`` reading block ``a``.
        poles: n = nx / axes poles used for every axis, or (axes, n), one row per axis.
            Real, or complex in conjugate pairs.

    Each axis block is designed on the dual pair ``(As_a^T, Cs_a^T)`` with
    ``scipy.signal.place_poles``; a set with a repeated pole (which ``place_poles`` cannot
    place with one output) uses Ackermann's formula instead. Raises ValueError if a pair
    ``(As_a, Cs_a)`` is not observable or the poles are malformed.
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
    L = np.zeros((nx, axes))
    for a in range(axes):
        blk = slice(a * n, (a + 1) * n)
        A_a = As[blk, blk]
        c_a = Cs[a, blk]
        O = np.vstack([c_a @ np.linalg.matrix_power(A_a, k) for k in range(n)])
        s = np.linalg.svd(O, compute_uv=False)
        if s[-1] <= 1e-12 * max(s[0], 1e-300):
            raise ValueError(
                f"(As, Cs) of axis {a} is not observable: its poles cannot be placed"
            )
        p_a = P[a]
        if np.all(np.abs(p_a.imag) == 0):
            p_a = p_a.real
        gaps = np.abs(p_a[:, None] - p_a[None, :])[~np.eye(n, dtype=bool)]
        repeated = gaps.size > 0 and float(np.min(gaps)) < 1e-9 * max(
            1.0, float(np.max(np.abs(p_a)))
        )
        with np.errstate(all="ignore"):  # absurd poles overflow: caught as a non-finite gain
            if repeated:
                l_a = _ackermann(A_a, c_a, p_a)
            else:
                res = place_poles(A_a.T, c_a[:, None], p_a)
                l_a = res.gain_matrix[0]
        if not np.all(np.isfinite(l_a)):
            raise ValueError(f"poles {P[a].tolist()} of axis {a} give a non-finite gain L")
        L[blk, a] = l_a
    return L


class MBE1(Estimator):
    """First-moment Luenberger observer at the frame rate, eq. 21-25.

    Args:
        plant: the mirror's plant, one for every axis or a list of one per axis (default
            ``Plant.fsm()``; see :class:`~estimators.core.base.Estimator`).
        timing: the multi-rate timing (default ``Timing()``).
        camera: the camera model the estimator assumes (default ``Camera()``).
        axes: 1 or 2, the mirror's axes.
        poles: eigenvalues of the error dynamics ``As - L Cs``; n per axis (used for every
            axis) or (axes, n). Default: every pole at :data:`DEFAULT_POLE` (0.5).
        L: the gain (nx, axes) of eq. 21 directly (overrides ``poles``).
        P0: (nx, nx) covariance of ``reset(x0=...)`` without one (default
            :meth:`~estimators.core.base.Estimator.default_P0`): where the fixed-gain error
            covariance that MBE1 propagates starts.
        Q: (nx, nx) process noise per frame period of that covariance (default ``1e-4 P0``).
        disturbance: a :class:`~estimators.core.disturbance_model.DisturbanceModel` whose
            states augment the mirror's (a bias or a band-limited term; one moment does not
            observe a tone), or None.

    Attributes:
        L: the a priori gain of eq. 21; ``Lpost`` its a posteriori form (``As Lpost = L``).
        Psi1: (axes,) kernel first moments about the pixel origin (eta_x0[, eta_y0] for a
            Gaussian).
    """

    def __init__(
        self, plant=None, timing=None, camera=None, axes=1, *, poles=None, L=None, P0=None, Q=None,
        disturbance=None,
    ):
        super().__init__(plant, timing, camera, axes, disturbance=disturbance)
        lf = self.lifted
        if L is not None:
            if poles is not None:
                raise ValueError("give either L or poles, not both")
            G = _float_array("L", L)
            if G.ndim == 1 and self.axes == 1:
                G = G[:, None]
            if G.shape != (self.nx, self.axes):
                raise ValueError(
                    f"L must have shape (nx, axes) = ({self.nx}, {self.axes}), got {np.shape(L)}"
                )
            if not np.all(np.isfinite(G)):
                raise ValueError("L must be finite")
            self.L = G.copy()
            with np.errstate(all="ignore"):
                self.poles = np.linalg.eigvals(lf.As - self.L @ lf.Cs)
                if not np.all(np.abs(self.poles) < 1.0):
                    raise ValueError(
                        f"L gives error dynamics As - L Cs with poles {self.poles.tolist()}: they "
                        f"must lie inside the unit circle"
                    )
        else:
            if poles is None:
                poles = np.full(lf.n, DEFAULT_POLE)
            P = _as_poles(poles, self.axes, lf.n)
            if np.any(np.abs(P) >= 1.0):  # the observer's error must shrink
                raise ValueError(
                    f"poles must lie inside the unit circle (|p| < 1), got {np.asarray(poles).tolist()}"
                )
            self.L = self._gain(poles)
            self.poles = P
        if np.linalg.cond(lf.As) < 1e8:
            self.Lpost = np.linalg.solve(lf.As, self.L)
        else:
            self.Lpost = np.linalg.lstsq(lf.As, self.L, rcond=None)[0]
        if not np.all(np.isfinite(self.L)) or not np.all(np.isfinite(self.Lpost)):
            raise ValueError(f"poles {np.asarray(poles).tolist()} give a non-finite gain L")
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

    def _gain(self, poles) -> np.ndarray:
        """:func:`mbe1_gain` of the lifted model; an unobservable model because of the
        disturbance model is named as such (the frames' first moment cannot tell a tone
        from the mirror's own motion)."""
        lf = self.lifted
        try:
            return mbe1_gain(lf.As, lf.Cs, poles)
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
        return {"poles": np.round(poles, 6).tolist()}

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
