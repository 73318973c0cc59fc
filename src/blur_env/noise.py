"""Sensor noise: shot noise, read noise, background, ADC quantization and saturation.

Applied to the expected image ``E = background + Tf sum Psi + Y_d`` (counts)::

    Y = clip(round(Poisson(gain E) / gain + N(0, read_noise^2)), 0, 2^bits - 1)

each stage optional. All randomness comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import numpy as np

__all__ = ["variance_coefficients", "apply_noise", "pixel_variance"]


def apply_noise(
    expected,
    rng,
    *,
    read_noise: float = 0.0,
    gain: float | None = None,
    bits: int | None = None,
) -> np.ndarray:
    """One noisy realisation of the expected image (counts, float64).

    Args:
        expected: (..., H, W) expected counts, background and stray light included.
        rng: the random generator; or a sequence of them, one per frame along the leading
            axis, each frame's noise drawn from its own generator exactly as if alone (a
            batch of envs: only the draws run frame by frame).
        read_noise: Gaussian read-noise standard deviation in counts (0: off).
        gain: photo-electrons per count for Poisson shot noise (None: off).
        bits: ADC resolution: round to integer counts and saturate at ``2^bits - 1`` (None: off).

    Raises:
        ValueError: a sequence of generators whose length is not the frames'.
    """
    Y = np.asarray(expected, dtype=float)
    if isinstance(rng, np.random.Generator):
        streams = None
    else:
        streams = list(rng) if isinstance(rng, (list, tuple)) else None
        if streams is None or not all(isinstance(g, np.random.Generator) for g in streams):
            raise TypeError(f"apply_noise: rng must be a numpy.random.Generator or a list of them, got {rng!r}")
        if Y.ndim < 3 or len(streams) != Y.shape[0]:
            raise ValueError(f"apply_noise: {len(streams)} generators for expected of shape {Y.shape}: "
                             f"give one per frame along the leading axis")

    def draw(method, dtype, *args) -> np.ndarray:
        # every generator draws its frame's stage in turn (the stages' order per generator
        # is the single frame's: shot noise, then read noise)
        if streams is None:
            return getattr(rng, method)(*args, size=Y.shape)
        out = np.empty(Y.shape, dtype)
        for n, g in enumerate(streams):
            out[n] = getattr(g, method)(*(a[n] if isinstance(a, np.ndarray) else a for a in args), size=Y.shape[1:])
        return out

    # in place after the first stage that makes a new array (a batch's frames are megabytes)
    fresh = False
    if gain is not None:
        lam = np.maximum(Y, 0.0)
        lam *= gain
        Y = np.divide(draw("poisson", np.int64, lam), gain, out=lam)
        fresh = True
    if read_noise > 0:
        read = draw("normal", float, 0.0, read_noise)
        Y = np.add(Y, read, out=Y if fresh else read)
        fresh = True
    if bits is not None:
        Y = np.rint(Y, out=Y) if fresh else np.rint(Y)
        np.clip(Y, 0.0, float(2**bits - 1), out=Y)
    return Y


def pixel_variance(
    expected, *, read_noise: float = 0.0, gain: float | None = None, bits: int | None = None,
    floor: float = 0.0,
) -> np.ndarray:
    """Variance (counts^2) of each pixel of a frame whose expectation is ``expected``.

    ``read_noise^2 + E / gain + 1/12``: read noise, shot noise (Poisson electrons over the
    gain) and uniform quantization with an ADC, the stages of :func:`apply_noise`, at
    least ``floor`` (keeps weights finite for a noise-free camera).
    """
    E = np.asarray(expected, dtype=float)
    const, slope = variance_coefficients(read_noise=read_noise, gain=gain, bits=bits)
    if gain is None:
        var = np.full(E.shape, const)
    else:  # in place: this is on every estimator's hot path
        var = np.maximum(E, 0.0)
        var *= slope
        var += const
    if floor > const:
        np.maximum(var, floor, out=var)
    return var


def variance_coefficients(
    *, read_noise: float = 0.0, gain: float | None = None, bits: int | None = None
) -> tuple[float, float]:
    """``(c0, c1)`` with ``pixel_variance(E) = c0 + c1 max(E, 0)`` (before the floor).

    ``c0 = read_noise^2 (+ 1/12 with an ADC)``, ``c1 = 1 / gain`` (0 without shot noise):
    affine in the expectation, so sums of the variance against any weights are the same
    sums of the frame, which estimators use to avoid a pass over the pixels.
    """
    const = float(read_noise) ** 2 + (1.0 / 12.0 if bits is not None else 0.0)
    return const, (0.0 if gain is None else 1.0 / gain)
