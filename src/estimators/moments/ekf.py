"""Higher-moment based estimator MBEp (paper Sec. V-C): an extended Kalman filter on moments.

State ``x(j, 0)`` at the frame rate, transition ``x(j+1, 0) = As x(j, 0) + Bs vec(us(j))``
(filterpy's ``F = As``, ``B = Bs``): the correction is filterpy's ``update`` with the
analytic Jacobian below, its equations (``S = H P H^T + R``, ``K = P H^T S^-1``,
``x = x + K y``, Joseph ``P = (I - K H) P (I - K H)^T + K R K^T``, SciPy's inverse) in
filterpy's order of operations on stacked arrays, so that one frame and a batch of
filters (:func:`estimators.core.batch.update_many`) run the same code; the covariance
prediction ``P_next = F P F^T + Q`` is the same equation as filterpy's ``predict``. Both
leave the filter object (:attr:`MomentEKF.ekf`) as filterpy's own calls would.
Measurement: the image moments of orders 1..p of the background-subtracted frame (eq. 12;
one axis ``m_1..m_p``, two axes every ``m_pq`` with ``1 <= p + q <= order``, in the order
of :func:`blur_env.moments.moment_orders`).
``order=2`` is the paper's MBE2.

Prediction, eq. 13-14 and 20, with the exposed outputs ``y(j, i) = O[i] x + G[i] vec(us)``::

    h_pq(x) = sum_r sum_s C(p, r) C(q, s) mPsi_{p-r, q-s} mdelta_rs(x)
    mdelta_rs(x) = 1/Ne sum_i yu(j, i)^r yv(j, i)^s

and its analytic Jacobian (eq. 39-41 combined with eq. 14)::

    d mdelta_rs / dx = 1/Ne sum_i (r yu^(r-1) yv^s O[0, i] + s yu^r yv^(s-1) O[1, i])

Conditioning: moments of order p about the pixel origin are ~eta^p (800^2 ~ 6e5 for the
paper's sensor). Every moment here is taken about the kernel centre ``eta0``
(coordinates ``eta - eta0``), so that ``mPsi`` are the kernel's central moments (eq. 15
shifted) and ``h`` tracks the path itself; internally the filter further divides moment
``pq`` by ``lx^p ly^q`` (per-axis length scales, the prior spread of the spot) so that the
innovation covariance ``S`` that filterpy inverts is well conditioned. ``measure``, ``h``,
``jacobian``, ``R`` and the diagnostics are in pixel units about ``eta0``.

Measurement noise (default ``R=None``): per-pixel noise variance
``sigma_pix^2 = read_noise^2 + E / gain (+ 1/12 with an ADC)`` with ``E`` estimated by the
measured frame (its own unbiased estimate; no rendering in the update), plus a tiny
floor ``(1e-6 a Tf)^2`` that keeps ``S`` invertible for a noiseless camera. A moment is a
ratio ``m = sum w S / sum S``; to first order ``dm = sum (w - m) dS / sum S``, so::

    R_ab = sum_eta (w_a - m_a)(w_b - m_b) sigma_pix^2 / (sum S)^2

(the full covariance, ``w_a = (eta_x - eta_x0)^p (eta_y - eta_y0)^q``, ``m_a`` the moments
of the frame). Stray light biases the moments; it is not part of ``R`` (the
paper's point: moment estimators degrade under stray light). With ``second_order=True``
(default) every update adds ``1/2 tr(Hess_a P Hess_b P)`` (the Gaussian second-order
filter's term for the neglected curvature of ``h`` under the prior) to ``R``: without it a
noiseless camera makes the filter trust a linearization that is poor far from the truth,
and orders >= 2 overshoot and diverge from priors that are tens of percent off. It fades as
``P`` converges. (Filters of order >= 3 on a noiseless camera with a short exposure, and of order >= 4
generally, can still diverge from a far prior: one linearization per frame is all an EKF
does; an estimate that leaves the sensor is then reported as not converged.) With
``Camera(mode="integrated")`` the kernel moments include the pixel box (variance + 1/12).
On a one-row sensor (``camera.shape[0] == 1``) ``mPsi`` are the moments of the PSF's cut
along the row (``kernel_moment_function(..., row=0.0)``), what the row sees of a
non-separable PSF; a separable one's (a diagonal Gaussian's) are the plane's.

Defaults of the covariances (``P0=None``, ``Q=None``), per axis: ``W = Bs_a Bs_a^T``, the
state covariance one frame period of unit white input produces, scaled so that the output
spread over the exposure ``sqrt(mean_i O_i W O_i^T)`` is a third of the room the spot has
(distance from ``eta0`` to the nearest sensor edge less 3 kernel sigmas, at least one
sigma); ``P0`` is that matrix (plus 1e-9 of its largest eigenvalue on the diagonal), and
``Q = 1e-4 P0`` (one percent of the prior standard deviation per frame: keeps the gain
alive against unmodelled disturbances without making a noiseless filter lazy).
"""

from __future__ import annotations

import math
import sys
from typing import NamedTuple

import numpy as np
import scipy
from filterpy.kalman import ExtendedKalmanFilter
from filterpy.stats import logpdf
from numpy.lib import NumpyVersion
from scipy import linalg

from blur_env import compiled
from blur_env.errors import InvalidInputError
from blur_env.moments import kernel_moment_function, moment_composition_matrix, moment_orders
from blur_env.noise import pixel_variance, variance_coefficients
from blur_env.validation import flag

from ..core.base import DEFAULT_Q_FRACTION, Correction, Diagnostics, Estimator, _float_array
from .compiled import DIVERGED, NO_LIGHT, ON_SENSOR, row_correction, row_layout

__all__ = ["MomentEKF", "DEFAULT_Q_FRACTION", "R_FLOOR"]

#: The highest moment order: a moment of order p sums (distance to eta0)^p over the pixels,
#: and beyond about this the filter's linear algebra loses the precision to use them.
MAX_ORDER = 8
#: Per-pixel noise floor in the default R, relative to one fast step's peak ``a Tf``.
R_FLOOR = 1e-6
#: Whether ``scipy.linalg.inv`` inverts a stack of matrices in one call (SciPy 1.16).
_SCIPY_BATCHES = NumpyVersion(scipy.__version__) >= "1.16.0"


class MomentEKF(Estimator):
    """MBEp: an extended Kalman filter (``filterpy``) on the image moments of orders 1..p.

    Args:
        plant: the mirror's plant, one for every axis or a list of one per axis (default
            ``Plant.fsm()``; see :class:`~estimators.core.base.Estimator`).
        timing: the multi-rate timing (default ``Timing()``).
        camera: the camera model the estimator assumes (default ``Camera()``).
        axes: 1 or 2, the mirror's axes.
        order: p, the highest moment order (2: the paper's MBE2).
        Q: (nx, nx) process noise of the frame-rate state (default: ``1e-4 P0``).
        R: measurement noise of the moments in pixel units about eta0: (M, M), (M,) a
            diagonal, or a scalar; None: derived from the camera's noise model every frame.
        P0: (nx, nx) default a priori covariance of ``reset`` (see the module docstring).
        second_order: add :meth:`linearization_cov` to R in every update (default True):
            keeps a poor prior from an overconfident, overshooting first update.
        disturbance: a :class:`~estimators.core.disturbance_model.DisturbanceModel` whose
            states augment the mirror's (tones, a bias, a band-limited term), or None.

    Attributes:
        ekf: the ``filterpy.kalman.ExtendedKalmanFilter``, its public attributes in
            filterpy's meanings (read them, do not write them in place). After an update
            (and after :meth:`predict`): ``x``, ``P`` and ``x_prior``, ``P_prior`` the next
            frame's prior (:attr:`x_next`/:attr:`P_next`), as filterpy's ``predict`` leaves
            them; ``x_post``, ``P_post`` the last frame's posterior; ``z``, ``y``, ``S``,
            ``SI``, ``K`` that frame's measured moments, innovation, its covariance and
            inverse, and the gain, in the filter's scaled moment units (moment ``pq``
            divided by ``lx^p ly^q``; :class:`~estimators.core.base.Diagnostics` has the
            innovation and S in pixel units); ``log_likelihood``, ``likelihood`` and
            ``mahalanobis`` derived from ``y`` and ``S``. ``F``, ``B``, ``Q`` are the model's.
            The estimator's own ``x_prior``/``P_prior``, ``x_post``/``P_post`` and ``P`` are
            the base's (:class:`~estimators.core.base.Estimator`: the prior the frame was
            fused with, its posterior).
        orders: the (p, q) measured.
    """

    def __init__(
        self, plant=None, timing=None, camera=None, axes=1, *, order=2, Q=None, R=None,
        P0=None, second_order=True,
        disturbance=None,
    ):
        super().__init__(plant, timing, camera, axes, disturbance=disturbance)
        self.second_order = flag("second_order", second_order)
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
            raise InvalidInputError(f"order must be an integer >= 1, got {order!r}")
        if not 1 <= order <= MAX_ORDER:
            raise ValueError(
                f"order must be in 1..{MAX_ORDER} (moments beyond lose all precision in floats), got {order}"
            )
        self.order = int(order)
        self.orders = moment_orders(self.order, self.axes)
        self.dim_z = len(self.orders)
        lf = self.lifted
        cam = self.camera
        kern = cam.kernel
        self.center = np.asarray(kern.center, dtype=float)

        # eq. 14 as a constant matrix: h = K vec(mdelta), mdelta[r, s] for r, s <= order
        K1 = self.order + 1
        # a one-row sensor (y = 0) sees the PSF's cut along its row: its moments, not the
        # plane's (the same for a separable PSF, bit for bit for a diagonal Gaussian)
        row = 0.0 if cam.shape[0] == 1 else None
        self._K = moment_composition_matrix(
            self.orders, kernel_moment_function(kern, cam.mode, about="center", row=row), self.order
        )
        # a constant piece of the path moments: the outer products O_a[i]^T O_b[i] of the
        # output sensitivities
        self._OO = np.einsum("ain,bim->abinm", lf.O, lf.O)
        self._k1 = np.arange(1, K1, dtype=float)[:, None]
        if self.axes == 1:  # only the s = 0 columns of K matter (see _predict)
            K0 = self._K[:, ::K1]
            r = np.arange(K1, dtype=float)
            Ne = lf.O.shape[1]
            self._K1h = K0 / Ne
            self._K1d = K0[:, 1:] * r[1:] / Ne
            self._K1dd = K0[:, 2:] * (r[2:] * (r[2:] - 1.0)) / Ne
            self._O0 = np.ascontiguousarray(lf.O[0])
            self._W1 = np.hstack([np.ones((Ne, 1)), self._O0, self._OO[0, 0].reshape(Ne, -1)])
        self._pp = np.array([p for p, _ in self.orders])
        self._qq = np.array([q for _, q in self.orders])
        self._pab = self._pp[:, None] + self._pp[None, :]
        self._qab = self._qq[:, None] + self._qq[None, :]
        # the same entries as flat indices into power sums V[..., q, p] of q, p <= 2 order
        # (one ``take`` each on the hot path, not a two-array fancy index)
        n2 = 2 * self.order + 1
        self._ia = self._qq * n2 + self._pp
        self._iab = self._qab * n2 + self._pab
        self._var_floor = (R_FLOOR * kern.peak * self.timing.tf) ** 2

        # pixel coordinates about eta0 and their powers, for the measured moments
        H, W = cam.shape
        dx = np.arange(W, dtype=float) - self.center[0]
        dy = np.arange(H, dtype=float) - self.center[1]
        self._wx = dx[None, :] ** np.arange(K1)[:, None]  # (K1, W)
        self._wy = dy[None, :] ** np.arange(K1)[:, None]  # (K1, H)
        self._wx2 = dx[None, :] ** np.arange(2 * self.order + 1)[:, None]  # powers for R
        self._wy2 = dy[None, :] ** np.arange(2 * self.order + 1)[:, None]
        # the same tables transposed and contiguous, as the hot path's matrix products want them
        self._wxT = np.ascontiguousarray(self._wx.T)
        self._wx2T = np.ascontiguousarray(self._wx2.T)
        # the variance is affine in the frame (blur_env.noise.variance_coefficients): power
        # sums of the baseline and of ones, once, let one pass over a frame serve z and R
        self._var_c0, self._var_c1 = variance_coefficients(
            read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits
        )
        self._affine_var = self._var_floor <= self._var_c0
        base = np.broadcast_to(self._baseline, cam.shape)
        self._row = cam.shape[0] == 1 and self.center[1] == 0.0  # wy2 = (1, 0, 0, ..)^T
        wy = (lambda S: S) if self._row else (lambda S: self._wy2 @ S)
        self._base_sums = wy(base @ self._wx2T)
        self._ones_sums = wy(np.ones(cam.shape) @ self._wx2T)
        self._var0_sums = self._var_c0 * self._ones_sums  # the variance's constant part, summed

        P0 = self.default_P0() if P0 is None else self._cov("P0", P0)
        self.P0 = 0.5 * (P0 + P0.T)
        self.Q = self.default_Q(self.P0) if Q is None else self._cov("Q", Q)
        self.R = None if R is None else self._fixed_R(R)

        # per-axis length scales of the internal moment scaling (prior spread of the spot)
        spread = np.sqrt(np.einsum("ain,nm,aim->a", lf.O, self.P0, lf.O) / lf.O.shape[1])
        ell = np.maximum(spread, kern.std[: self.axes])
        lx = ell[0]
        ly = ell[1] if self.axes == 2 else 1.0
        self._scale = lx**self._pp * ly**self._qq  # z_scaled = z / scale
        self._scale2 = np.outer(self._scale, self._scale)

        self._eye = np.eye(self.nx)  # filterpy's I of the Joseph form
        # the compiled correction's constants (estimators.moments.compiled)
        self._R_fixed = np.zeros((0, 0)) if self.R is None else self.R
        self._row_range = tuple(float(b[0]) for b in self._output_range)
        fields, self._row_length = row_layout(self.dim_z, self.nx)
        self._row_fields = [span for name, span in fields.items() if name != "status"]  # the kernel's order
        self.ekf = _Filter(dim_x=self.nx, dim_z=self.dim_z)
        self.ekf.F = lf.As.copy()
        self.ekf.B = lf.Bs.copy()
        self.ekf.Q = self.Q.copy()
        self.reset()

    def _repr_args(self) -> dict:
        return {"order": self.order, "second_order": self.second_order, "R": "camera" if self.R is None else "fixed"}

    def _fixed_R(self, R) -> np.ndarray:
        M = self.dim_z
        Rm = _float_array("R", R)
        if Rm.ndim == 0:
            Rm = np.eye(M) * float(Rm)
        elif Rm.shape == (M,):
            Rm = np.diag(Rm)
        if Rm.shape != (M, M) or not np.all(np.isfinite(Rm)):
            raise ValueError(
                f"R must be a scalar, ({M},) or a finite ({M}, {M}) matrix, got {np.shape(R)}"
            )
        scale = max(float(np.abs(Rm).max()), 1e-300)
        if scale > 1e200:  # its products with the filter's matrices would overflow
            raise ValueError(f"R must be at most 1e+200 in magnitude, got {Rm.tolist()}")
        if not np.allclose(Rm, Rm.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError(f"R must be symmetric, got {Rm.tolist()}")
        Rm = 0.5 * Rm + 0.5 * Rm.T
        if np.any(np.linalg.eigvalsh(Rm) <= 0):
            raise ValueError(f"R must be positive definite, got {Rm.tolist()}")
        return Rm

    # state ---------------------------------------------------------------------------------
    def reset(self, x0=None, P0=None) -> None:
        """A priori x(0, 0) and its covariance (default: the constructor's P0)."""
        super().reset(x0, P0)
        if self.P_next is None:
            self.P_next = self.P_prior = self.P0.copy()
        self._hold_prior(np.zeros(self.nx) if self.x_next is None else self.x_next.copy(), self.P_next.copy())

    # model ---------------------------------------------------------------------------------
    def measure(self, Y) -> np.ndarray:
        """Moments of background-subtracted frames (..., H, W) about eta0, eq. 12.

        Returns:
            (..., M) in pixel units (``(eta_x - eta_x0)^p (eta_y - eta_y0)^q``), in the order
            of :attr:`orders` (the first moments first); NaN for a frame without light.
        """
        Y = np.asarray(Y)
        if Y.dtype.kind not in "fiu" or Y.dtype == bool:
            raise InvalidInputError(f"image must be a real numeric array, got dtype {Y.dtype}")
        if Y.ndim < 2 or Y.shape[-2:] != self.camera.shape:
            H, W = self.camera.shape
            raise ValueError(f"image must have shape (..., {H}, {W}), got {Y.shape}")
        Y = Y.astype(float)
        if Y.ndim == 2:  # one frame: checked and masked as update() does
            Y = self._inspect_frame(Y)[0]
        return self._moments(self._power_sums(self.signal(Y)))

    def _power_sums(self, S: np.ndarray) -> np.ndarray:
        """T[..., q, p] = sum (eta_y - eta_y0)^q (eta_x - eta_x0)^p S over the pixels."""
        return self._wy @ (S @ self._wxT)

    def _moments(self, T: np.ndarray) -> np.ndarray:
        """The measured moments (..., M) from power sums: each over the total light."""
        total = T[..., 0, 0][..., None]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, T[..., self._qq, self._pp] / total, np.nan)

    def outputs(self, x, us) -> np.ndarray:
        """Predicted exposed outputs.

        Returns:
            y(j, i) = O[i] x + G[i] vec(us), (Ne, axes).
        """
        return self.lifted.exposure_outputs(np.asarray(x, dtype=float), us)

    def _state_outputs(self, X: np.ndarray) -> np.ndarray:
        """The state's part of the exposed outputs, ``O[i] x`` (B, Ne, axes) for X (B, nx):
        one matrix product per axis, whose entries for one state do not depend on the
        others in the batch."""
        if self.axes == 1:
            return _mm(X, self._O0.T)[..., None]
        return np.transpose(self.lifted.O @ X.T)  # (axes, Ne, B) -> (B, Ne, axes)

    def _path(self, X, c, deriv: int = 0):
        """Path moments mdelta[r, s] (B, K1, K1) of two axes and, up to ``deriv``, their
        x-derivatives, at states X (B, nx).

        ``c`` (B, Ne, 2) is the inputs' part of the exposed outputs
        (:meth:`Lifted.input_outputs`). Returns ``(md, d, dd)``: ``d`` (B, K1, K1, nx) and
        ``dd`` (B, K1, K1, nx, nx) or None. (One axis needs none of this: :meth:`_predict`.)
        """
        lf = self.lifted
        y = self._state_outputs(X) + c  # (B, Ne, 2) the exposed outputs
        lead, Ne = y.shape[:-2], y.shape[-2]
        K1 = self.order + 1
        k = np.arange(K1)
        Pu = _powers(y[..., 0], K1)  # (B, K1, Ne), Pu[r] = yu^r
        Pv = _powers(y[..., 1], K1)

        def lower(P):  # d(y^r)/dy = r y^(r-1), as rows r = 0..K1-1
            out = np.zeros_like(P)
            out[..., 1:, :] = k[1:, None] * P[..., :-1, :]
            return out

        md = _mm(Pu, Pv.swapaxes(-1, -2)) / Ne  # mdelta[r, s]
        if deriv < 1:
            return md, None, None

        def pair(A, B, M):  # sum_i A[r, i] B[s, i] M[i, ...] / Ne as one matrix product
            AB = (A[..., :, None, :] * B[..., None, :, :]).reshape(lead + (K1 * K1, Ne))
            return _mm(AB, M.reshape(Ne, -1)).reshape(lead + (K1, K1) + M.shape[1:]) / Ne

        dPu, dPv = lower(Pu), lower(Pv)
        # d(yu^r yv^s) = r yu^(r-1) yv^s dyu + s yu^r yv^(s-1) dyv, dyu / dx = O[0, i]
        d = pair(dPu, Pv, lf.O[0]) + pair(Pu, dPv, lf.O[1])
        if deriv < 2:
            return md, d, None
        cross = pair(dPu, dPv, self._OO[0, 1])
        dd = pair(lower(dPu), Pv, self._OO[0, 0]) + cross + cross.swapaxes(-1, -2)
        dd = dd + pair(Pu, lower(dPv), self._OO[1, 1])
        return md, d, dd

    def _predict(self, X, c, deriv: int = 0):
        """``(h, dh/dx, d2h/dx2)`` at states X (B, nx), eq. 14 applied to :meth:`_path`:
        (B, M), (B, M, nx) and (B, M, nx, nx) (None beyond ``deriv``); ``c`` (B, Ne, axes)
        the inputs' part of the exposed outputs.

        With one axis only the ``s = 0`` path moments are non-zero, so eq. 14 reduces to
        the matching columns of K, applied to the power sums directly.
        """
        nx = self.nx
        if self.axes == 2:
            md, d, dd = self._path(X, c, deriv)
            K = self._K
            lead = md.shape[:-2]
            return (
                _mm(md.reshape(lead + (-1,)), K.T),
                None if d is None else _mm(K, d.reshape(lead + (-1, nx))),
                None if dd is None else _mm(K, dd.reshape(lead + (K.shape[1], -1))).reshape(lead + (-1, nx, nx)),
            )
        y = _mm(X, self._O0.T) + c[..., 0]  # (B, Ne) the exposed outputs (:meth:`_state_outputs`' product)
        # one product gives sum_i y^r, sum_i y^r O[i] and sum_i y^r O[i]^T O[i] for every r;
        # the derivatives r y^(r-1), r (r-1) y^(r-2) and 1/Ne are folded into K
        Q = _mm(_powers(y, self.order + 1), self._W1)
        h = _mm(Q[..., 0], self._K1h.T)
        if deriv < 1:
            return h, None, None
        J = _mm(self._K1d, Q[..., :-1, 1 : 1 + nx])
        if deriv < 2:
            return h, J, None
        return h, J, _mm(self._K1dd, Q[..., :-2, 1 + nx :]).reshape(h.shape + (nx, nx))

    def _predict_one(self, x, us, deriv: int):
        """:meth:`_predict` of one state (nx,) and one period's inputs (N, axes)."""
        X = self.check_state("x", x)[None]
        return [None if a is None else a[0] for a in self._predict(X, self.lifted.input_outputs(us)[None], deriv)]

    def h(self, x, us) -> np.ndarray:
        """Predicted moments about eta0 from the a priori x(j, 0), eq. 13-14.

        Returns:
            h(x) (M,), pixel units, in the order of :attr:`orders`.
        """
        return self._predict_one(x, us, 0)[0]

    def jacobian(self, x, us) -> np.ndarray:
        """The analytic Jacobian of :meth:`h` (eq. 39-41 with eq. 14).

        Returns:
            dh/dx (M, nx).
        """
        return self._predict_one(x, us, 1)[1]

    def hessian(self, x, us) -> np.ndarray:
        """The analytic Hessians of :meth:`h` (the moments are polynomials in x).

        Returns:
            d^2 h / dx^2 (M, nx, nx).
        """
        return self._predict_one(x, us, 2)[2]

    def noise_cov(self, Y) -> np.ndarray:
        """R (M, M) of the moments (pixel units about eta0) of the measured frame ``Y``.

        The fixed ``R`` if one was given. Otherwise the first-order moment covariance of the
        module docstring, with the per-pixel variance taken from the measured frame (an
        unbiased estimate of the expected one: no rendering in the filter's hot path). The
        sum ``sum_eta (w_a - m_a)(w_b - m_b) var`` expands into power sums of ``var`` up to
        twice the order, one small matrix product.

        Returns:
            R (M, M), pixel units about eta0.

        Raises:
            ValueError: the frame holds no net light (the moments are undefined).
        """
        if self.R is not None:
            return self.R.copy()
        R = self._moments_and_noise(np.asarray(Y, dtype=float))[1]
        if R is None:
            raise ValueError("noise_cov: the frame holds no net light; R is undefined")
        return R

    def _moments_and_noise(self, Y: np.ndarray, with_R: bool = True):
        """The moments z (M,) of ``Y`` and, unless R is fixed, their covariance R (M, M):
        one pass over the pixels serves both (the update's hot path). NaN pixels (masked)
        hold no light and no variance; without net light z is NaN and R None."""
        cam = self.camera
        if self._affine_var and Y.min() >= 0.0:  # also False for NaN: no pixel masked
            m, R = self._one_pass(Y, with_R)
            return m, R if math.isfinite(m[0]) else None
        finite = np.isfinite(Y)
        clean = bool(finite.all())
        Yc = Y if clean else np.where(finite, Y, 0.0)
        S = Yc - self._baseline
        if not clean:
            S[~finite] = 0.0
        T = self._power_sums(S)
        total = T[0, 0]
        if not total > 0:  # no net light: the moments are undefined
            return np.full(self.dim_z, np.nan), None
        m = self._moments(T)
        if not with_R:
            return m, None
        var = pixel_variance(Yc, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits,
                             floor=self._var_floor)
        if not clean:
            var[~finite] = 0.0
        return m, self._moment_cov(m, self._wy2 @ (var @ self._wx2T), total)

    def _one_pass(self, Y: np.ndarray, with_R: bool = True):
        """``(z, R)`` of frames (..., H, W) without masked or negative pixels, in one pass:
        power sums of the frame give the light's (less the baseline's) and, the variance
        being affine in the frame, the variance's too (R None unless ``with_R``). Where a
        frame holds no net light its z is NaN (:meth:`_moments`), and so is its R."""
        PY = _mm(Y, self._wx2T)  # (..., H, 2p+1)
        PY = PY if self._row else _mm(self._wy2, PY)  # a row at eta_y0: the y powers are 1, 0, ..
        T = PY - self._base_sums
        total = T[..., 0, 0]
        Ta = T.reshape(T.shape[:-2] + (-1,)).take(self._ia, axis=-1)
        lit = total > 0
        # the usual frame: no NaN to make, no floating-point state to switch (one frame's
        # ``lit`` is a NumPy bool: its truth, without the cost of an array reduction)
        if lit if T.ndim == 2 else lit.all():
            m = Ta / np.asarray(total)[..., None]
            R = self._moment_cov(m, self._var_c1 * PY + self._var0_sums, total) if with_R else None
            return m, R
        with np.errstate(invalid="ignore", divide="ignore"):
            m = Ta / np.asarray(total)[..., None]
            m[~lit] = np.nan  # no net light: the moments are undefined (as :meth:`_moments`)
            R = self._moment_cov(m, self._var_c1 * PY + self._var0_sums, total) if with_R else None
        return m, R

    def _moment_cov(self, m: np.ndarray, V: np.ndarray, total: float) -> np.ndarray:
        """R from the moments, the variance's power sums ``V[q, p] = sum ey^q ex^p var`` and
        the total light (module docstring)."""
        Vf = V.reshape(V.shape[:-2] + (-1,))
        Vab = Vf.take(self._iab, axis=-1)
        Va = Vf.take(self._ia, axis=-1)
        mc = m[..., :, None]
        mVa = mc * Va[..., None, :]
        Rm = Vab - mVa - mVa.swapaxes(-1, -2) + (mc * m[..., None, :]) * Vf[..., 0, None, None]
        Rm /= np.asarray(total**2)[..., None, None]
        return Rm

    def linearization_cov(self, x, us, P) -> np.ndarray:
        """Covariance (M, M) of the quadratic Taylor term of h under x ~ N(x, P).

        ``1/2 tr(Hess_a P Hess_b P)``: the measurement-noise term of the Gaussian
        second-order filter. Large while the prior is poor (the moments of order >= 2 are
        strongly nonlinear on the scale of P), negligible once P has converged.

        Returns:
            (M, M), pixel units about eta0.
        """
        return _quadratic_term_cov(self.hessian(x, us), np.asarray(P, dtype=float))

    # filter hooks ------------------------------------------------------------------------------
    def _correct(self, Y, us) -> Correction:
        """The correction of one frame (masked pixels too): :meth:`_correct_compiled` on a
        batch of one where it applies, else its moments, then :meth:`_correct_stacked`."""
        fast = self._correct_compiled([self], Y[None], us[None]) if self._compiles else None
        if fast is not None:
            corr = fast[0]
            if corr is None:
                return Correction(self.x_prior.copy(), None, Diagnostics(
                    skipped=True, reason="no net light above the modelled background (moments undefined)"
                ))
            return corr
        c = self.lifted.input_outputs(us)[None]
        m, R_measured = self._moments_and_noise(Y, with_R=self.R is None)
        try:
            corr = self._correct_stacked([self], m[None], None if R_measured is None else R_measured[None], c)[0]
        except (ValueError, np.linalg.LinAlgError) as exc:  # a singular S
            return Correction(self.x_prior.copy(), None, Diagnostics(
                skipped=True, reason=f"update failed: {exc}"
            ))
        if corr is None:
            return Correction(self.x_prior.copy(), None, Diagnostics(
                skipped=True, reason="no net light above the modelled background (moments undefined)"
            ))
        return corr

    def _propagate_cov(self, P, us):
        """``P_next = F P F^T + Q`` with ``F = As`` (filterpy's predict step; done here in one
        product chain, as filterpy does it, without its copies of the state), and the filter
        left at the prior, as filterpy's ``predict`` leaves it (``x``, ``P`` and
        ``x_prior``, ``P_prior`` the next frame's prior)."""
        As = self.lifted.As
        Pn = _mm(_mm(As, P), As.T) + self.Q
        Pn = 0.5 * (Pn + Pn.T)
        self._hold_prior(self.x_next, Pn)
        return Pn

    def _relifted(self) -> None:
        """The model's tones moved (:meth:`~estimators.core.base.Estimator.retune`): the
        constants made of the lifting and the filter's ``F``, ``B`` follow it."""
        lf = self.lifted
        self._OO = np.einsum("ain,bim->abinm", lf.O, lf.O)
        if self.axes == 1:
            Ne = lf.O.shape[1]
            self._O0 = np.ascontiguousarray(lf.O[0])
            self._W1 = np.hstack([np.ones((Ne, 1)), self._O0, self._OO[0, 0].reshape(Ne, -1)])
        self.ekf.F = lf.As.copy()
        self.ekf.B = lf.Bs.copy()

    def _add_prior_cov(self, dP) -> None:
        """The frequencies' part of the prior covariance, the filter left at the new prior."""
        super()._add_prior_cov(dP)
        if self.x_next is not None and self.P_next is not None:
            self._hold_prior(self.x_next, self.P_next)

    def _hold_prior(self, x: np.ndarray, P: np.ndarray) -> None:
        """Leave :attr:`ekf` at the prior x, P of the coming frame (filterpy's meaning of
        ``x``, ``P``, ``x_prior``, ``P_prior`` after its ``predict``)."""
        ekf = self.ekf
        ekf.x, ekf.P = x, P
        ekf.x_prior, ekf.P_prior = x.copy(), P.copy()

    # batched corrections (estimators.core.batch.update_many) ---------------------------------------
    batched_correction = True

    def _batch_constants(self) -> tuple:
        lf = self.lifted
        return (self.axes, self.nx, self.order, self.second_order, self._var_floor) + tuple(
            None if a is None else np.ascontiguousarray(a).tobytes()
            for a in (lf.O, lf.Gc, self._K, self._scale, self.R))

    @classmethod
    def correct_many(cls, requests) -> list[Correction | None]:
        """:meth:`_correct` of many filters of one :attr:`batch_model` at once
        (:meth:`_correct_compiled` where it applies, else :meth:`_correct_stacked`). None
        where the frame is off the one-pass path (masked or negative pixels) or holds no net
        light: its own ``_correct`` runs."""
        e = requests[0].est
        out: list[Correction | None] = [None] * len(requests)
        if not e._affine_var:
            return out
        Y = np.array([r.Y for r in requests])
        with np.errstate(invalid="ignore"):
            idx = np.flatnonzero(Y.min(axis=(1, 2)) >= 0.0)  # NaN: False
        if not len(idx):
            return out
        ests = [requests[i].est for i in idx]
        U = np.array([requests[i].us for i in idx])
        corrs = cls._correct_compiled(ests, Y[idx], U) if e._compiles else None
        if corrs is None:
            m, R = e._one_pass(Y[idx], with_R=e.R is None)
            corrs = cls._correct_stacked(ests, m, R, e.lifted.input_outputs(U))
        for i, corr in zip(idx, corrs):
            out[i] = corr
        return out

    @staticmethod
    def _correct_stacked(
        ests: list, m: np.ndarray, R_measured: np.ndarray | None, c: np.ndarray
    ) -> list[Correction | None]:
        """filterpy's EKF update (module docstring) of B filters of one :attr:`batch_model`,
        each against its ``x_prior``/``P_prior``, on their frames' measured moments.

        The numpy implementation of MomentEKF's correction, the reference: :meth:`_correct`
        runs it on a batch of one, :meth:`correct_many` on many (every product a stacked
        matrix product whose entries for one filter do not depend on the others), wherever
        the compiled kernel (:meth:`_correct_compiled`, the same equations) does not apply.
        Each filter's :attr:`ekf` is left as filterpy's ``update`` leaves it
        (:func:`_kalman_update`).

        Args:
            ests: the filters.
            m: their frames' moments (B, M), pixel units about eta0; NaN rows: no net light.
            R_measured: the moments' noise covariances (B, M, M), or None with a fixed ``R``.
            c: the inputs' part of their exposed outputs (B, Ne, axes).

        Returns:
            One :class:`Correction` per filter; None where the frame holds no net light.

        Raises:
            numpy.linalg.LinAlgError: a singular innovation covariance S.
        """
        e = ests[0]
        out: list[Correction | None] = [None] * len(ests)
        lit = np.isfinite(m[:, 0])  # NaN throughout: the frame holds no net light
        if np.count_nonzero(lit) == len(ests):
            lit = range(len(ests))
        else:
            lit = np.flatnonzero(lit)
            if not len(lit):
                return out
            ests, m, c = [ests[i] for i in lit], m[lit], c[lit]
            R_measured = None if R_measured is None else R_measured[lit]
        scale, scale2 = e._scale, e._scale2
        X = np.array([f.x_prior for f in ests])
        P = np.array([f.P_prior for f in ests])
        h, H, Hs = e._predict(X, c, 2 if e.second_order else 1)
        R = e.R if R_measured is None else R_measured
        if e.second_order:
            R = R + _quadratic_term_cov(Hs, P)
        z = m / scale
        up = _kalman_update(X, P, z, h / scale, H / scale[:, None], R / scale2, e._eye)
        nis = _mm(_mm(up.y[:, None, :], up.SI), up.y[:, :, None])[:, 0, 0]
        good = np.isfinite(nis) & np.isfinite(up.x).all(axis=1)
        y = e._state_outputs(up.x) + c  # the posteriors' exposed outputs (they share the inputs' part)
        residual, S_px, nis_list, good_list = up.y * scale, up.S * scale2, nis.tolist(), good.tolist()
        for b, (i, f) in enumerate(zip(lit, ests)):
            ok = good_list[b]
            out[i] = _correction(f, _Update(*(a[b] for a in up)), z[b], nis_list[b], ok,
                                 f._path_on_sensor(y[b]) if ok else None, residual[b], S_px[b], None)
        return out

    @property
    def _compiles(self) -> bool:
        """Whether this filter's one-pass corrections run compiled
        (:mod:`estimators.moments.compiled`): one axis on a one-row sensor, a variance
        affine in the frame, numba importable and the kernels on."""
        return self.axes == 1 and self._row and self._affine_var and compiled.enabled()

    @staticmethod
    def _correct_compiled(ests: list, Y: np.ndarray, U: np.ndarray) -> list[Correction | None] | None:
        """:meth:`_correct_stacked` of filters of one :attr:`batch_model` on their frames
        (B, 1, W) and periods' inputs U (B, N, 1), with their moments and the next frame's
        prior, by the compiled kernel
        (:func:`estimators.moments.compiled.row_correction`): the same equations, equal to
        rounding. None where a frame has a negative or masked pixel (the general moments),
        or an innovation covariance is singular or not finite: the caller runs the numpy
        path, which raises as filterpy's update would."""
        e, B = ests[0], len(ests)
        X = e.x_prior[None] if B == 1 else np.array([f.x_prior for f in ests])
        P = e.P_prior[None] if B == 1 else np.array([f.P_prior for f in ests])
        lo, hi = e._row_range
        lf = e.lifted  # (it follows a retune)
        out_rows = np.empty((B, e._row_length))
        row_correction()(
            Y, e._wx2, e._base_sums[0], e._var_c1, e._var0_sums[0], e._ia, e._iab, e.R is None, e._R_fixed,
            X, P, U, lf.Gc[0], lf.As, lf.Bs, e._O0, e._W1, e._K1h, e._K1d, e._K1dd, e.second_order, e._scale,
            lo, hi, out_rows,
        )
        statuses = out_rows[:, 0].tolist()
        if max(statuses) > ON_SENSOR:  # S singular or not finite, or a masked pixel: the numpy path
            return None
        out: list[Correction | None] = [None] * B
        fields = e._row_fields
        for i, status in enumerate(statuses):
            if status == NO_LIGHT:
                continue
            r = out_rows[i]
            z, x, P_post, y, S, SI, K, nis, residual, S_px, x_next = (r[a:b].reshape(shape) for a, b, shape in fields)
            ok = status != DIVERGED
            out[i] = _correction(ests[i], _Update(x, P_post, y, S, SI, K), z, float(nis), ok,
                                 status == ON_SENSOR if ok else None, residual, S_px, x_next if ok else None)
        return out

    def _hold_update(self, up: _Update, z: np.ndarray) -> None:
        """Leave :attr:`ekf` as filterpy's ``update`` leaves it, with this filter's update
        ``up`` and (scaled) measurements ``z``: its public attributes ``x``, ``P`` (the
        posterior), ``x_post``, ``P_post`` (copies), ``z``, ``y``, ``S``, ``SI`` and ``K``, all
        in the filter's scaled moment units."""
        ekf = self.ekf
        ekf.x, ekf.P, ekf.y, ekf.S, ekf.SI, ekf.K = up
        ekf.z, ekf.x_post, ekf.P_post = z.copy(), up.x.copy(), up.P.copy()


def _correction(f: MomentEKF, up: _Update, z: np.ndarray, q: float, ok: bool, on_sensor: bool | None,
                residual: np.ndarray, S_px: np.ndarray, x_next: np.ndarray | None) -> Correction:
    """One filter's :class:`Correction` from its update ``up`` (one filter's arrays) and
    scaled measurements ``z``, its :attr:`MomentEKF.ekf` left as filterpy's ``update``
    leaves it; the diagnostics carry ``y^T S^-1 y`` (``q``), the innovation ``residual`` and
    ``S_px`` in pixel units; ``x_next`` the next prior ``As x_post + Bs vec(us)`` where it
    was computed with the update (None: the base computes it)."""
    f._hold_update(up, z)
    return Correction(up.x, up.P.copy(), Diagnostics(
        iterations=0, cost=q, converged=ok, nis=q, moment_residual=residual, innovation_cov=S_px,
    ), x_next=x_next, on_sensor=on_sensor)


class _Filter(ExtendedKalmanFilter):
    """filterpy's ``ExtendedKalmanFilter`` as :class:`MomentEKF` holds it.

    The update runs on stacked arrays (:func:`_kalman_update`, filterpy's own equations)
    and leaves its results under filterpy's public names; filterpy's ``update`` is not
    called. So the three measures of the last innovation that filterpy derives from ``y``
    and ``S`` (and caches in private fields its ``update`` resets) are derived here from
    the public ``y``, ``S`` and ``SI`` on every read, with filterpy's formulas. Before the
    first update they are filterpy's initial values.
    """

    def _updated(self) -> bool:
        return bool(np.any(self.S))  # filterpy starts with S = 0

    @property
    def log_likelihood(self) -> float:
        """Log-likelihood of the last innovation ``y`` under ``N(0, S)``, as filterpy's."""
        if not self._updated():
            return super().log_likelihood
        return float(logpdf(x=self.y, cov=self.S))

    @property
    def likelihood(self) -> float:
        """``exp(log_likelihood)``, at least ``sys.float_info.min``, as filterpy's."""
        if not self._updated():
            return super().likelihood
        return max(math.exp(self.log_likelihood), sys.float_info.min)

    @property
    def mahalanobis(self) -> float:
        """``sqrt(y^T SI y)``, the innovation's Mahalanobis distance, as filterpy's."""
        if not self._updated():
            return super().mahalanobis
        return math.sqrt(float(self.y @ self.SI @ self.y))


class _Update(NamedTuple):
    """A stacked EKF update, filterpy's names (B, ...): posterior x, P; innovation y, its
    covariance S and inverse SI; gain K."""

    x: np.ndarray
    P: np.ndarray
    y: np.ndarray
    S: np.ndarray
    SI: np.ndarray
    K: np.ndarray


def _inv(S: np.ndarray) -> np.ndarray:
    """``scipy.linalg.inv`` (filterpy's inverse) of stacked matrices (B, M, M): one call
    where SciPy takes a batch (1.16 and later), else one matrix at a time; the same bits
    either way. Raises LinAlgError for a singular one, ValueError for a non-finite one."""
    if _SCIPY_BATCHES:
        # SciPy's own finiteness check (``asarray_chkfinite``) costs more than inverting a
        # small S: one ufunc scan here, and a non-finite S goes to the checked call, which
        # raises its ValueError. The inversion is the same call either way.
        if np.isfinite(S).all():
            return linalg.inv(S, check_finite=False)
        return linalg.inv(S)
    return np.array([linalg.inv(s) for s in S])


def _kalman_update(X, P, z, h, H, R, eye) -> _Update:
    """filterpy's ``ExtendedKalmanFilter.update`` on stacked arrays, in its order of
    operations: ``S = H P H^T + R``, ``K = P H^T S^-1``, ``x = x + K (z - h)``, and the
    Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``, for priors X (B, nx), P
    (B, nx, nx), measurements z (B, M), predictions h (B, M), Jacobians H (B, M, nx),
    noise R (B, M, M) or (M, M) and the identity ``eye`` (nx, nx).

    A batch of one (one filter's :meth:`MomentEKF.update`) runs the same products on its
    2-D matrices (:func:`_mm`: ``ndarray.dot``, the same BLAS calls and bits as the stacked
    ``matmul``, at a fraction of its set-up cost on matrices this small)."""
    one = len(X) == 1
    if one:  # the batch axis off (R may be the fixed (M, M) one already)
        X, P, z, h, H = X[0], P[0], z[0], h[0], H[0]
        R = R if R.ndim == 2 else R[0]
    PHT = _mm(P, H.swapaxes(-1, -2))
    S = _mm(H, PHT) + R
    SI = _inv(S)
    K = _mm(PHT, SI)
    y = z - h
    x = X + _mm(K, y[..., None])[..., 0]
    I_KH = eye - _mm(K, H)
    P_post = _mm(_mm(I_KH, P), I_KH.swapaxes(-1, -2)) + _mm(_mm(K, R), K.swapaxes(-1, -2))
    if one:
        return _Update(x[None], P_post[None], y[None], S[None], SI[None], K[None])
    return _Update(x, P_post, y, S, SI, K)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b``; for 2-D operands, or one filter's (a leading batch of one on a 3-D operand),
    ``ndarray.dot`` on the 2-D matrices: the same BLAS call, so the same bits, without the
    set-up of a broadcasting ``matmul``, which costs a few times the product of matrices as
    small as a filter's."""
    one_a = a.ndim == 3 and len(a) == 1
    one_b = b.ndim == 3 and len(b) == 1
    if (a.ndim == 2 or one_a) and (b.ndim == 2 or one_b):
        out = (a[0] if one_a else a).dot(b[0] if one_b else b)
        return out[None] if one_a or one_b else out
    return a @ b


def _powers(y: np.ndarray, K1: int) -> np.ndarray:
    """Rows y^0 .. y^(K1-1), (..., K1, Ne) from y (..., Ne), by repeated products."""
    P = np.empty(y.shape[:-1] + (K1, y.shape[-1]))
    P[..., 0, :] = 1.0
    for r in range(1, K1):  # K1 is the moment order plus one
        np.multiply(P[..., r - 1, :], y, out=P[..., r, :])
    return P


def _quadratic_term_cov(Hs: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``1/2 tr(Hess_a P Hess_b P)`` (..., M, M) from Hessians (..., M, nx, nx) and P
    (..., nx, nx)."""
    HP = Hs @ P[..., None, :, :]
    lead, M = HP.shape[:-3], HP.shape[-3]
    # tr(A B) = sum of A * B^T: one product of the flattened matrices (symmetric: the
    # Hessians are, and so is P)
    A = HP.reshape(lead + (M, -1))
    return 0.5 * _mm(A, HP.swapaxes(-1, -2).reshape(lead + (M, -1)).swapaxes(-1, -2))
