"""The image predictor C_hat (eq. 11) over a horizon of frames, with its Jacobian, and the CRLB.

For a window of K frames starting at ``theta = x(j0, 0)``::

    x(j0 + m, 0) = Phi_m theta + psi_m           Phi_m = As^m, psi_m from the inputs
    y(j0 + m, i) = O[i] x(j0 + m, 0) + G[i] vec(us(j0 + m))
    C_hat_m      = background + Tf sum_i Psi(eta - eta0 - y(j0 + m, i))           (eq. 10)

``window_model`` returns C_hat (K, H, W) and d C_hat / d theta (K, nx, H, W), rendered in
one batched call. With Gaussian read noise only, the least-squares IBE is the maximum
likelihood estimator and ``cramer_rao_bound`` is its covariance bound.
"""

from __future__ import annotations

import numpy as np

from blur_env.camera import Camera
from blur_env.noise import pixel_variance
from blur_env.rendering import render

from .lifting import Lifted

__all__ = ["window_affine", "position_tangents", "predict_frames", "window_model", "window_states", "cramer_rao_bound"]


#: Spot positions are clipped this many pixels beyond the sensor before rendering.
FAR_OFF_SENSOR = 1e6


def window_states(lifted: Lifted, theta, inputs) -> tuple[np.ndarray, np.ndarray]:
    """Frame-start states x(j0+m, 0) (K, nx) and their sensitivities Phi_m (K, nx, nx).

    ``inputs`` (K, N, axes): the inputs of each frame period in the window.

    Returns:
        ``(x, Phi)``: ``x[m] = x(j0 + m, 0)`` (K, nx) with ``x[0] = theta``, and
        ``Phi[m] = As^m = d x[m] / d theta`` (K, nx, nx).

    Raises:
        ValueError: ``theta`` or ``inputs`` does not fit the lifted model's shapes.
    """
    K = len(inputs)
    x = np.empty((K, lifted.nx))
    Phi = np.empty((K, lifted.nx, lifted.nx))
    x[0] = theta
    Phi[0] = np.eye(lifted.nx)
    for m in range(1, K):  # K is the (small) horizon, not steps or pixels
        x[m] = lifted.next_start(x[m - 1], inputs[m - 1])
        Phi[m] = lifted.As @ Phi[m - 1]
    return x, Phi


def window_affine(lifted: Lifted, inputs) -> tuple[np.ndarray, np.ndarray]:
    """The exposed outputs of the window as an affine map of theta: ``y = M theta + c``.

    ``M`` (K, Ne, axes, nx) = O Phi_m and ``c`` (K, Ne, axes) = O psi_m + G vec(us(j0 + m)):
    fixed by the inputs, so a solve computes them once; ``M`` is also d y / d theta.

    Returns:
        ``(M, c)`` as above, for ``inputs`` (K, N, axes).

    Raises:
        ValueError: ``inputs`` does not fit the lifted model's shapes.
    """
    inputs = np.asarray(inputs, dtype=float)
    zero = np.zeros(lifted.nx)
    psi, Phi = window_states(lifted, zero, inputs)
    M = np.einsum("ain,knp->kiap", lifted.O, Phi)
    c = np.einsum("ain,kn->kia", lifted.O, psi) + lifted.input_outputs(inputs)
    return M, c


def position_tangents(M: np.ndarray) -> np.ndarray:
    """d pos / d theta (K, Ne, 2, nx) from ``M``: the second coordinate moves only with two axes.

    Returns:
        ``M`` itself for two axes; for one, ``M`` with a zero ``eta_y`` row appended.
    """
    return M if M.shape[2] == 2 else np.concatenate([M, np.zeros_like(M)], axis=2)


def predict_frames(
    camera: Camera, tf: float, M, c, theta, *, jacobian: bool = True, tol: float = 1e-9, T=None
):
    """Frames (K, H, W) predicted from the affine outputs ``M theta + c``, and d/d theta (K, nx, H, W).

    ``T``: :func:`position_tangents` of ``M``, when the caller keeps it across calls.

    Returns:
        The predicted frames (background and the camera's stray light included) and, with
        ``jacobian``, ``(frames, J)``, ``J`` (K, nx, H, W) = d frames / d theta.

    Raises:
        ValueError: a predicted spot position is not finite, or the shapes do not fit
            (see :func:`blur_env.rendering.render`).
    """
    y = M @ theta + c
    # a spot this far off the sensor images to exactly zero in floats, with a zero Jacobian:
    # clipping it there changes nothing and keeps a wild iterate from overflowing the renderer
    H, W = camera.shape
    pos = np.clip(camera.positions(y), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)  # (K, Ne, 2)
    bg = camera.baseline
    if not jacobian:
        return render(pos, camera.kernel, camera.shape, tf, mode=camera.mode, tol=tol) + bg
    T = position_tangents(M) if T is None else T
    img, J = render(pos, camera.kernel, camera.shape, tf, tangents=T, mode=camera.mode, tol=tol)
    img += bg
    return img, J


def window_model(
    lifted: Lifted, camera: Camera, theta, inputs, *, jacobian: bool = True, tol: float = 1e-9
):
    """Predicted frames (K, H, W) of the window starting at ``theta``, and d/d theta (K, nx, H, W).

    Returns:
        The frames C_hat of eq. 10 for the K frame periods of ``inputs`` (K, N, axes), and
        with ``jacobian`` also their derivative, as :func:`predict_frames`.

    Raises:
        ValueError: as :func:`window_affine` and :func:`predict_frames`.
    """
    M, c = window_affine(lifted, inputs)
    return predict_frames(
        camera, lifted.timing.tf, M, c, np.asarray(theta, dtype=float), jacobian=jacobian, tol=tol
    )


def cramer_rao_bound(
    lifted: Lifted, camera: Camera, theta, inputs, noise_std: float | None = None
) -> np.ndarray:
    """Cramer-Rao bound (nx, nx) of x(j0, 0) from the K frames of ``inputs`` (K, N, axes).

    ``inv(J^T R^-1 J)`` with J the stacked image Jacobian and R the diagonal per-pixel noise
    variance: ``noise_std^2`` on every pixel (Gaussian read noise only), or by default the
    camera's own variance at the predicted image, :func:`blur_env.noise.pixel_variance`
    (read noise, shot noise ``E / gain``, and ``1/12`` of uniform quantization with an ADC).
    Saturation is not modelled: the bound assumes no pixel clips.

    Args:
        lifted: the lifted model.
        camera: the camera whose frames are observed (its kernel, mode and noise).
        theta: x(j0, 0) (nx,), where the bound is evaluated.
        inputs: (K, N, axes) the inputs of the K frame periods, or (N, axes) for one.
        noise_std: read-noise standard deviation in counts overriding the camera's noise
            model (None: the camera's).

    Returns:
        The (nx, nx) covariance bound of any unbiased estimator of x(j0, 0) from the frames.

    Raises:
        ValueError: a noise variance is not positive (``noise_std=0``, or a camera with no
            noise at all), or the frames carry no information on some direction of the
            state (a singular Fisher matrix).
    """
    inputs = np.asarray(inputs, dtype=float)
    if inputs.ndim == 2:
        inputs = inputs[None]
    img, J = window_model(lifted, camera, theta, inputs)
    if noise_std is not None:
        var = np.full(img.shape, float(noise_std) ** 2)
    else:
        var = pixel_variance(img, read_noise=camera.read_noise, gain=camera.gain, bits=camera.bits)
    if np.any(~(var > 0)):
        raise ValueError("cramer_rao_bound needs a positive noise variance (noise_std or camera)")
    Jf = np.moveaxis(J, 1, -1).reshape(-1, lifted.nx)
    F = Jf.T @ (Jf / var.reshape(-1, 1))
    try:
        return np.linalg.inv(F)
    except np.linalg.LinAlgError as exc:
        raise ValueError(
            "cramer_rao_bound: the Fisher matrix is singular (the frames do not determine "
            "every state)"
        ) from exc
