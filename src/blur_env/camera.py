"""The slow integrating camera: sensor, kernel, noise and stray light.

A frame is the expected image (eq. 10 plus background plus stray light, eq. 34)
with the noise of :mod:`blur_env.noise` applied. The stray light ``Y_d`` is one Gaussian
:class:`StrayLight`, several (their images add), a pattern of :mod:`blur_env.stray` (a
:class:`~blur_env.stray.Ramp`, a :class:`~blur_env.stray.Ring`) or any static (H, W) array
of counts per frame. The spot of output ``y`` (pixels,
one value per axis) sits at ``eta0 + y``; with one axis the motion is along ``eta_x``.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .kernel import GaussianKernel, Kernel, SampledKernel, StrayLight
from .noise import apply_noise
from .rendering import render
from .stray import StrayPattern
from .validation import MAX_PIXELS, integer, number, real_array

__all__ = ["Camera"]

# Limits that keep every frame finite, and numpy's Poisson draw (lam < ~1e19) possible:
_MAX_COUNTS = 1e15  # expected counts of a pixel (background + stray light + spot), read-noise std
_MAX_ELECTRONS = 1e15  # expected photo-electrons of a pixel (counts * gain)
_GAIN_RANGE = (1e-12, 1e12)  # electrons per count: one electron stays a finite count
_SIGMA_RANGE = (1e-3, 1e6)  # pixels: the spot's (and a stray light's) standard deviations
_MAX_MARGIN = 1e6  # kernel sigmas: Camera.room's margin (beyond it no sensor has room)

_STRAY_KINDS = (
    "None, a StrayLight, a non-empty list/tuple of StrayLight, a stray-light pattern (blur_env.stray.Ramp, "
    "Ring) or an (H, W) array of counts per frame"
)


def _stray_light(value, shape: tuple[int, int]):
    """``(stored, image)`` of a ``Camera.stray_light`` value: a StrayLight or a pattern kept
    as is, a sequence of StrayLights as a tuple, an array as a read-only float copy; ``image``
    is the read-only (H, W) Y_d (for None, zeros that take no memory: a broadcast view)."""
    if value is None:  # zeros that take no memory: a 2^26-pixel sensor would otherwise hold 512 MiB of them
        return value, np.broadcast_to(np.zeros(()), shape)
    if isinstance(value, StrayPattern):  # the value is kept (a config writes it back); its image checked as an array's
        return value, _stray_array(value.image(shape), shape)
    if isinstance(value, StrayLight):
        _check_stray(value, "Camera.stray_light")
        image = _stray_image(value, shape)
    elif isinstance(value, (list, tuple)) and any(isinstance(v, StrayLight) for v in value):
        for i, v in enumerate(value):
            if not isinstance(v, StrayLight):
                raise InvalidInputError(
                    f"Camera.stray_light[{i}] must be a StrayLight like the other elements, got {v!r}",
                    f"Camera.stray_light[{i}]",
                )
            _check_stray(v, f"Camera.stray_light[{i}]")
        value = tuple(value)
        image = _stray_image(value[0], shape)
        for v in value[1:]:
            image += _stray_image(v, shape)
    elif isinstance(value, (list, tuple)) and len(value) == 0:
        raise InvalidValueError(
            f"Camera.stray_light must not be an empty sequence (None: no stray light), got {value!r}",
            "Camera.stray_light",
        )
    else:
        value = _stray_array(value, shape)
        return value, value
    image.setflags(write=False)
    return value, image


def _check_kernel(kernel) -> None:
    """``Camera.kernel``: a Kernel the renderer knows, with standard deviations (its second
    moments about its centre) in ``_SIGMA_RANGE``."""
    if isinstance(kernel, GaussianKernel):
        _check_sigma(kernel, "Camera.kernel")
        return
    if not isinstance(kernel, SampledKernel):
        raise InvalidInputError(
            f"Camera.kernel must be a Kernel (GaussianKernel or SampledKernel), got {kernel!r}", "Camera.kernel"
        )
    lo, hi = _SIGMA_RANGE
    std = kernel.std
    if not (np.all(np.isfinite(std)) and np.all(std >= lo) and np.all(std <= hi)):
        raise InvalidValueError(
            f"Camera.kernel's standard deviations (its PSF's second moments about its centre) must lie in "
            f"[{lo:g}, {hi:g}] pixels, got {std.tolist()} (SampledKernel.width {kernel.width.tolist()})",
            "Camera.kernel.width",
        )


def _check_sigma(g, owner: str) -> None:
    """A Gaussian's covariance must be finite and positive definite with standard deviations
    in ``_SIGMA_RANGE``: GaussianKernel and StrayLight accept a sigma whose square over- or
    underflows (1e200, 1e-200), which would render nothing or fail to invert."""
    lo, hi = _SIGMA_RANGE
    cov = g.cov
    ok = bool(np.all(np.isfinite(cov)))
    if ok:
        eig = np.linalg.eigvalsh(cov)
        ok = bool(eig[0] > 0 and lo <= np.sqrt(eig[0]) and np.sqrt(eig[-1]) <= hi)
    if not ok:
        raise InvalidValueError(
            f"{owner}.sigma must give a finite, positive definite covariance whose standard "
            f"deviations lie in [{lo:g}, {hi:g}] pixels, got sigma={g.sigma!r}",
            f"{owner}.sigma",
        )


def _stray_image(v: StrayLight, shape: tuple[int, int]) -> np.ndarray:
    # a stray light centred far off the sensor squares huge offsets: exactly 0 there, no warning
    with np.errstate(over="ignore", under="ignore"):
        return v.image(shape)


def _check_stray(v: StrayLight, owner: str) -> None:
    _check_sigma(v, owner)
    if v.peak > _MAX_COUNTS:
        raise InvalidValueError(
            f"{owner}.peak must be at most {_MAX_COUNTS:g} counts per frame, got {v.peak!r}",
            f"{owner}.peak",
        )


def _stray_array(value, shape: tuple[int, int]) -> np.ndarray:
    """A static stray-light image: a read-only float copy of shape ``shape``, finite and >= 0."""
    if isinstance(value, (str, bytes, dict, set)):
        raise InvalidInputError(f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}", "Camera.stray_light")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting, unconvertible objects
        raise InvalidInputError(
            f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}",
            "Camera.stray_light",
        ) from exc
    if arr.ndim == 0:
        hint = " (a uniform level is Camera.background)" if arr.dtype.kind in "fiu" else ""
        raise InvalidInputError(f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}{hint}", "Camera.stray_light")
    if arr.dtype.kind not in "fiu":
        raise InvalidInputError(
            f"Camera.stray_light must be {_STRAY_KINDS}, got an array of dtype {arr.dtype} and shape {arr.shape}",
            "Camera.stray_light",
        )
    if arr.shape != shape:
        nested = " (a list/tuple is read as the rows of an array when it holds no StrayLight)"
        raise InvalidValueError(
            f"Camera.stray_light array must have the sensor's shape (H, W) = {shape}, got shape {arr.shape}"
            + (nested if isinstance(value, (list, tuple)) else ""),
            "Camera.stray_light",
        )
    out = np.array(arr, dtype=float)  # always a copy, never a view of the caller's array
    for bad, what in (
        (~np.isfinite(out), "finite"),
        (out < 0, ">= 0 (counts per frame)"),
        (out > _MAX_COUNTS, f"<= {_MAX_COUNTS:g} (counts per frame)"),
    ):
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise InvalidValueError(
                f"Camera.stray_light array must be {what}: {int(bad.sum())} pixel(s) are not, "
                f"the first {out[r, c]} at [row {r}, column {c}]",
                "Camera.stray_light",
            )
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Camera:
    """Sensor and noise model.

    Args:
        shape: sensor (H, W) in pixels; the paper's row sensor is (1, 1600).
        kernel: the spot at rest, a :class:`~blur_env.kernel.Kernel`: the Gaussian of eq. 3
            (default: sigma 15 px, a = 30000 counts/s, centre (800, 0)) or a
            :class:`~blur_env.kernel.SampledKernel` (a PSF table; both sampling modes).
        read_noise: Gaussian read-noise standard deviation in counts (0: off).
        gain: photo-electrons per count for Poisson shot noise (None: off).
        background: constant background / dark level in counts.
        bits: ADC resolution (None: no quantization or saturation).
        stray_light: Y_d of eq. 34, added to every frame (None: off). One of: a
            :class:`StrayLight`; a non-empty list or tuple of them, whose images add (stored
            as a tuple); a pattern of :mod:`blur_env.stray` (:class:`~blur_env.stray.Ramp`,
            :class:`~blur_env.stray.Ring`: stored as given, rendered on ``shape``); or a
            static array of shape exactly ``shape`` (H, W) of finite, non-negative counts per
            frame -- the unit of ``StrayLight.peak``: the value at ``[r, c]`` is added to
            pixel (row r, column c) of every frame, whatever the exposure (stored as a
            read-only float copy; :func:`~blur_env.stray.ramp` and
            :func:`~blur_env.stray.ring` build such arrays).
        mode: ``"point"`` (eq. 10 sampled at pixel centres) or ``"integrated"`` (over pixels).

    Limits (so that every frame stays finite and its Poisson draw possible): at most 2^26
    pixels; the kernel's (and each stray light's) standard deviations within [1e-3, 1e6]
    pixels (a sampled kernel's: its second moments about its centre); ``read_noise`` at
    most 1e15 counts; ``gain`` within [1e-12, 1e12]; a pixel's expected counts
    ``background + max(Y_d)`` -- plus the spot's ``a Te`` (``a`` the kernel's peak),
    checked by :meth:`check_exposure`, which the env calls -- at most 1e15, and times
    ``gain`` at most 1e15 photo-electrons.

    Cameras compare by value (the kernel's and stray lights' fields, a sampled kernel's table
    elementwise, a pattern's
    parameters, the stray-light array elementwise) and are unhashable, like :class:`~blur_env.plant.Plant`.

    Raises:
        InvalidInputError: a field of the wrong kind (a string for a number, a float for
            ``shape`` or ``bits``, a non-kernel ``kernel``, a non-string ``mode``).
        ValueError: a field out of range, or a limit above exceeded.

    The defaults give a frame of the paper's moving streak a peak of about 10^3 counts
    (10^3 more for the spot at rest), 12-bit, with realistic read and shot noise.
    """

    shape: tuple[int, int] = (1, 1600)
    kernel: Kernel = field(default_factory=GaussianKernel)
    read_noise: float = 5.0
    gain: float | None = 4.0
    background: float = 100.0
    bits: int | None = 12
    stray_light: StrayLight | Sequence[StrayLight] | StrayPattern | np.ndarray | None = None
    mode: str = "point"

    def __post_init__(self) -> None:
        try:
            H, W = self.shape
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"Camera.shape must be a pair (H, W), got {self.shape!r}", "Camera.shape") from exc
        if not all(isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) for v in (H, W)):
            raise InvalidInputError(f"Camera.shape must be a pair of integers, got {self.shape!r}", "Camera.shape")
        H, W = int(H), int(W)
        if H < 1 or W < 1:
            raise InvalidValueError(f"Camera.shape must be a non-empty sensor, got {self.shape!r}", "Camera.shape")
        if H * W > MAX_PIXELS:
            raise InvalidValueError(
                f"Camera.shape must have at most 2^26 = {MAX_PIXELS} pixels, got {self.shape!r}",
                "Camera.shape",
            )
        object.__setattr__(self, "shape", (H, W))
        _check_kernel(self.kernel)
        cx, cy = self.kernel.center
        if not (-0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5):
            raise InvalidValueError(
                f"Camera.kernel.center {tuple(self.kernel.center.tolist())} is off the sensor "
                f"of shape (H, W) = {(H, W)}",
                "Camera.kernel.center",
            )
        object.__setattr__(
            self, "read_noise",
            number("Camera.read_noise", self.read_noise, nonnegative=True, limit=_MAX_COUNTS),
        )
        object.__setattr__(
            self, "background",
            number("Camera.background", self.background, nonnegative=True, limit=_MAX_COUNTS),
        )
        if self.gain is not None:
            gain = number("Camera.gain (None: no shot noise)", self.gain, positive=True)
            if not _GAIN_RANGE[0] <= gain <= _GAIN_RANGE[1]:
                raise InvalidValueError(
                    f"Camera.gain must lie in [{_GAIN_RANGE[0]:g}, {_GAIN_RANGE[1]:g}] electrons per "
                    f"count (None: no shot noise), got {self.gain!r}",
                    "Camera.gain",
                )
            object.__setattr__(self, "gain", gain)
        if self.bits is not None:
            object.__setattr__(self, "bits", integer("Camera.bits", self.bits, 1, 32))
        if not isinstance(self.mode, str):
            raise InvalidInputError(f"Camera.mode must be 'point' or 'integrated', got {self.mode!r}", "Camera.mode")
        if self.mode not in ("point", "integrated"):
            raise InvalidValueError(f"Camera.mode must be 'point' or 'integrated', got {self.mode!r}", "Camera.mode")
        if self.mode == "integrated" and isinstance(self.kernel, GaussianKernel) and not self.kernel.is_diagonal:
            raise InvalidValueError("Camera.mode='integrated' needs a diagonal kernel covariance", "Camera.mode")
        stray_light, stray = _stray_light(self.stray_light, (H, W))
        object.__setattr__(self, "stray_light", stray_light)
        object.__setattr__(self, "_stray", stray)
        self.check_exposure(0.0)  # the baseline alone

    def __eq__(self, other) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.shape == other.shape
            and _same_kernel(self.kernel, other.kernel)
            and (self.read_noise, self.gain, self.background, self.bits, self.mode)
            == (other.read_noise, other.gain, other.background, other.bits, other.mode)
            and _same_stray(self.stray_light, other.stray_light)
        )

    __hash__ = None  # compared by value, and it holds arrays: like Plant, no hash

    def check_exposure(self, exposure_time: float) -> None:
        """Check that a frame of exposure ``Te`` stays within the count limits.

        The brightest expected pixel is at most ``background + max(Y_d) + a Te`` (the spot
        at rest on it the whole exposure); it must be at most 1e15 counts and, with shot
        noise, ``gain`` times it at most 1e15 electrons (numpy's Poisson draw fails near
        1e19, and the frame must stay finite in float32).

        Raises:
            ValueError: a limit is exceeded, naming the fields that make up the pixel.
        """
        te = number("exposure_time", exposure_time, nonnegative=True)
        base = self.background + float(np.max(self._stray))
        top = base + self.kernel.peak * te
        parts = f"Camera.background + max(stray light) = {base:g}"
        if te > 0:
            parts += f" plus Camera.kernel.peak * Te = {self.kernel.peak:g} * {te:g}"
        if not top <= _MAX_COUNTS:
            raise ValueError(f"a pixel's expected counts must be at most {_MAX_COUNTS:g}, got {top:g} = {parts}")
        if self.gain is not None and not top * self.gain <= _MAX_ELECTRONS:
            raise ValueError(
                f"a pixel's expected photo-electrons must be at most {_MAX_ELECTRONS:g}, got "
                f"{top * self.gain:g} = Camera.gain {self.gain:g} times ({parts})"
            )

    @property
    def saturation(self) -> float:
        """Largest count the ADC delivers (inf without ADC)."""
        return float("inf") if self.bits is None else float(2**self.bits - 1)

    @property
    def stray_image(self) -> np.ndarray:
        """Y_d at every pixel, (H, W) read-only counts per frame: the sum of the stray light's
        images, or its array (zeros without stray light)."""
        return self._stray

    @property
    def baseline(self) -> np.ndarray | float:
        """The expected frame without a spot: the background, plus the stray light if any."""
        return self.background if self.stray_light is None else self.background + self._stray

    def _outputs(self, outputs) -> np.ndarray:
        """``outputs`` (..., axes) as floats, axes 1 or 2, or an error naming them."""
        y = real_array("Camera: outputs", outputs, finite=False)
        if y.ndim < 1 or y.shape[-1] not in (1, 2):
            raise InvalidValueError(
                f"Camera: outputs must have shape (..., axes) with axes 1 or 2, got {y.shape}",
                "Camera: outputs",
            )
        return y

    def positions(self, outputs) -> np.ndarray:
        """Spot centres (..., Ne, 2) ``eta0 + y`` from outputs (..., Ne, axes).

        Raises:
            InvalidInputError: ``outputs`` not real numbers.
            ValueError: a last axis other than 1 or 2.
        """
        y = self._outputs(outputs)
        pos = np.broadcast_to(self.kernel.center, y.shape[:-1] + (2,)).copy()
        pos[..., : y.shape[-1]] += y
        return pos

    def expected(self, outputs, tf: float) -> np.ndarray:
        """Noise-free frame (counts): background + eq. 10 of the exposed outputs + stray light.

        Returns:
            (..., H, W) counts.

        Raises:
            InvalidInputError: ``outputs`` or ``tf`` not real numbers.
            ValueError: outputs of the wrong shape or not finite, ``tf`` not positive, or so
                long that a pixel's expected counts ``background + max(Y_d) + a tf Ne`` pass
                1e15 (or, with shot noise, ``gain`` times them 1e15 electrons).
        """
        tf = number("Camera: tf", tf, positive=True)
        y = self._outputs(outputs)
        if y.ndim < 2:
            raise InvalidValueError(
                f"Camera: outputs must have shape (..., Ne, axes) with axes 1 or 2, got {y.shape}",
                "Camera: outputs",
            )
        if not np.all(np.isfinite(y)):
            bad = np.argwhere(~np.isfinite(y))[0]
            raise InvalidValueError(
                f"Camera: outputs must be finite: {int(np.sum(~np.isfinite(y)))} are not, the first "
                f"{float(y[tuple(bad)])!r} at index {tuple(int(i) for i in bad)}",
                "Camera: outputs",
            )
        self._check_tf(tf, y.shape[-2])
        pos = np.broadcast_to(self.kernel.center, y.shape[:-1] + (2,)).copy()
        pos[..., : y.shape[-1]] += y
        streak = render(pos, self.kernel, self.shape, tf, mode=self.mode)
        return streak + self.baseline

    def _check_tf(self, tf: float, steps: int) -> None:
        """A frame of ``steps`` fast periods ``tf`` must keep a pixel within the count limits."""
        te = tf * steps
        base = self.background + float(np.max(self._stray))
        top = base + self.kernel.peak * te
        parts = (
            f"Camera.background + max(stray light) = {base:g} plus Camera.kernel.peak * tf * Ne = "
            f"{self.kernel.peak:g} * {tf:g} * {steps}"
        )
        if not top <= _MAX_COUNTS:
            raise InvalidValueError(
                f"Camera: tf={tf!r} is too long: a pixel's expected counts must be at most "
                f"{_MAX_COUNTS:g}, got {top:g} = {parts}",
                "Camera: tf",
            )
        if self.gain is not None and not top * self.gain <= _MAX_ELECTRONS:
            raise InvalidValueError(
                f"Camera: tf={tf!r} is too long: a pixel's expected photo-electrons must be at most "
                f"{_MAX_ELECTRONS:g}, got {top * self.gain:g} = Camera.gain {self.gain:g} times ({parts})",
                "Camera: tf",
            )

    def capture(self, outputs, tf: float, rng: np.random.Generator) -> np.ndarray:
        """A noisy frame of the exposed outputs (..., Ne, axes).

        Returns:
            (..., H, W) counts (float64).

        Raises:
            InvalidInputError: ``rng`` not a ``numpy.random.Generator``, or as :meth:`expected`.
            ValueError: as :meth:`expected`.
        """
        if not isinstance(rng, np.random.Generator):
            raise InvalidInputError(
                f"Camera.capture: rng must be a numpy.random.Generator, got {rng!r}",
                "Camera.capture: rng",
            )
        return apply_noise(
            self.expected(outputs, tf), rng, read_noise=self.read_noise, gain=self.gain,
            bits=self.bits,
        )

    def output_bounds(self, axes: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (axes,): the outputs y that keep the spot centre eta0 + y on the
        sensor (pixel edges at -1/2 and W - 1/2, H - 1/2).

        Raises:
            InvalidInputError: ``axes`` not an integer.
            ValueError: ``axes`` not 1 or 2.
        """
        axes = integer("axes", axes, 1, 2)
        H, W = self.shape
        c = self.kernel.center[:axes]
        return np.array([-0.5, -0.5])[:axes] - c, np.array([W - 0.5, H - 0.5])[:axes] - c

    def on_sensor(self, outputs) -> np.ndarray:
        """Whether the spot centre of each output (..., axes) lies on the sensor (NaN: no).

        Raises:
            InvalidInputError: ``outputs`` not real numbers.
            ValueError: a last axis other than 1 or 2.
        """
        y = self._outputs(outputs)
        axes = y.shape[-1]
        lo, hi = self.output_bounds(axes)
        inside = np.all((y >= lo) & (y <= hi), axis=-1)
        if axes == 1:  # the row through eta_y0 must be on the sensor too
            inside &= -0.5 <= self.kernel.center[1] <= self.shape[0] - 0.5
        return inside

    def room(self, axes: int, margin: float = 3.0) -> np.ndarray:
        """How far the spot may move from rest along each axis and stay ``margin`` sigmas inside.

        Per axis ``a`` (``eta_x``, then ``eta_y``), with ``extent = (W, H)`` and the pixel
        edges at -1/2 and ``extent - 1/2``::

            room_a = min(eta0_a + 1/2, extent_a - 1/2 - eta0_a) - margin * sigma_a

        Returns:
            (axes,) pixels; negative where the sensor is narrower than the margin.

        Raises:
            InvalidInputError: ``axes`` not an integer or ``margin`` not a real number.
            ValueError: ``axes`` not 1 or 2, or ``margin`` negative or above 1e6 sigmas.
        """
        axes = integer("axes", axes, 1, 2)
        margin = number("margin", margin, nonnegative=True, limit=_MAX_MARGIN)
        lo, hi = self.output_bounds(axes)
        return np.minimum(-lo, hi) - margin * self.kernel.std[:axes]


def _same_kernel(a, b) -> bool:
    """Kernels with the same fields: a SampledKernel compares by value (its table elementwise)."""
    if isinstance(a, SampledKernel) or isinstance(b, SampledKernel):
        return isinstance(a, SampledKernel) and isinstance(b, SampledKernel) and a == b
    return _same_gaussian(a, b)


def _same_gaussian(a, b) -> bool:
    """Kernels (or stray lights) with the same fields: GaussianKernel compares by identity."""
    return (
        type(a) is type(b)
        and a.peak == b.peak
        and np.array_equal(a.cov, b.cov)
        and np.array_equal(a.center, b.center)
    )


def _same_stray(a, b) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, StrayPattern) or isinstance(b, StrayPattern):
        # patterns compare by their parameters (a Ramp is never its image array)
        return isinstance(a, StrayPattern) and isinstance(b, StrayPattern) and a == b
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, tuple) or isinstance(b, tuple):
        return (
            isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b)
            and all(_same_gaussian(x, y) for x, y in zip(a, b))
        )
    return _same_gaussian(a, b)
