"""The slow integrating camera: sensor, kernel, noise and stray light.

A frame is the expected image (eq. 10 plus background plus stray light, eq. 34)
with the noise of :mod:`blur_env.noise` applied. The stray light ``Y_d`` is one Gaussian
:class:`StrayLight`, several (their images add), a pattern of :mod:`blur_env.stray` (a
:class:`~blur_env.stray.Ramp`, a :class:`~blur_env.stray.Ring`), any static (H, W) array
of counts per frame, or a :class:`~blur_env.stray.Changing` light that moves and changes
from frame to frame (:meth:`Camera.expected` takes the frame's index and first fast step). The
spot of output ``y`` (pixels, one value per axis) sits at ``eta0 + y``; with one axis the
motion is along ``eta_x``.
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
from .stray import Changing, StrayPattern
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
    "Ring), a blur_env.stray.Changing (light that moves or changes) or an (H, W) array of counts per frame"
)


def _stray_light(value, shape: tuple[int, int]):
    """``(stored, image)`` of a ``Camera.stray_light`` value: a StrayLight or a pattern kept
    as is, a sequence of StrayLights as a tuple, an array as a read-only float copy; ``image``
    is the read-only (H, W) Y_d (for None, zeros that take no memory: a broadcast view)."""
    if value is None:  # zeros that take no memory: a 2^26-pixel sensor would otherwise hold 512 MiB of them
        return value, np.broadcast_to(np.zeros(()), shape)
    if isinstance(value, Changing):
        return value, _changing_image(value, shape)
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


def _changing_image(value: Changing, shape: tuple[int, int]) -> np.ndarray:
    """A Changing's checks (its Gaussians' sizes, its peak bound within the count limit) and
    its read-only image at t = 0."""
    light = value.light
    if isinstance(light, StrayLight):
        _check_stray(light, "Camera.stray_light.light")
    elif isinstance(light, tuple):
        for i, v in enumerate(light):
            _check_stray(v, f"Camera.stray_light.light[{i}]")
    bound = value.peak_bound()
    if not bound <= _MAX_COUNTS:
        raise InvalidValueError(
            f"Camera.stray_light's largest value (its peak times the profile's max_gain) must be at most "
            f"{_MAX_COUNTS:g} counts per frame, got {bound:g}",
            "Camera.stray_light",
        )
    image = value.image(shape, 0.0)
    image.setflags(write=False)
    return image


def _stray_top(value, image: np.ndarray, shape: tuple[int, int]) -> float:
    """The largest stray light any frame can hold: the image's maximum for a static light; for
    a Changing, the profile's max_gain times its still light's maximum on the sensor, or its
    :meth:`~blur_env.stray.Changing.peak_bound` if it moves (it may pass any pixel)."""
    if not isinstance(value, Changing):
        return float(np.max(image))
    if value.moves:
        return value.peak_bound()
    gain = 1.0 if value.profile is None else value.profile.max_gain
    return float(np.max(Changing(value.light).image(shape, 0.0))) * gain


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
            :func:`~blur_env.stray.ring` build such arrays); or a
            :class:`~blur_env.stray.Changing` (any of the non-array forms with a velocity and
            a gain profile over frames or fast steps): then :attr:`stray_changes` is True and
            each frame's light is :meth:`stray_frame` of its index (:meth:`expected`'s
            ``frame`` and ``first_step``), its largest value
            :meth:`~blur_env.stray.Changing.peak_bound` in the count limits below.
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
        object.__setattr__(self, "_stray_top", _stray_top(stray_light, stray, (H, W)))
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
        base = self.background + self._stray_top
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
        images, or its array (zeros without stray light). A :class:`~blur_env.stray.Changing`
        light's at ``t = 0`` (``Changing.image(shape, 0)``); a frame's is :meth:`stray_frame`."""
        return self._stray

    @property
    def baseline(self) -> np.ndarray | float:
        """The expected frame without a spot: the background, plus the stray light if any (a
        changing light's at ``t = 0``, as :attr:`stray_image`)."""
        return self.background if self.stray_light is None else self.background + self._stray

    @property
    def stray_changes(self) -> bool:
        """Whether the stray light changes with time (a :class:`~blur_env.stray.Changing`);
        False for every static form and for none."""
        return isinstance(self.stray_light, Changing)

    def stray_frame(self, frame: int = 0, first_step: int = 0, steps: int = 1) -> np.ndarray:
        """Frame ``frame``'s stray light, (H, W) counts per frame.

        A static light's is :attr:`stray_image` (the same read-only array, whatever the
        frame); a :class:`~blur_env.stray.Changing` light's is
        ``Changing.frame_image(shape, frame, first_step, steps)`` (a fresh array): the light
        at ``t = frame`` (unit ``"frame"``) or its mean over the fast steps ``first_step ..
        first_step + steps - 1`` of the frame's exposure (unit ``"step"``).

        Args:
            frame: the frame index j (>= 0).
            first_step: the first fast step of its exposure (>= 0).
            steps: the exposure's fast steps Ne (>= 1).

        Raises:
            InvalidInputError: an argument that is not an integer.
            ValueError: an argument out of range.
        """
        frame = integer("Camera.stray_frame: frame", frame, 0)
        first_step = integer("Camera.stray_frame: first_step", first_step, 0)
        steps = integer("Camera.stray_frame: steps", steps, 1)
        if not isinstance(self.stray_light, Changing):
            return self._stray
        return self.stray_light.frame_image(self.shape, frame, first_step, steps)

    def _frame_light(self, batch: tuple[int, ...], frame, first_step, steps: int) -> np.ndarray:
        """The changing light of each frame of a batch: (*batch, H, W), one
        :meth:`~blur_env.stray.Changing.frame_image` per distinct frame (and, for unit
        ``"step"``, first step) of ``frame`` and ``first_step`` broadcast over ``batch``."""
        f = _frame_indices("frame", frame, batch)
        k = _frame_indices("first_step", first_step, batch)
        light = self.stray_light
        if light.unit == "frame":  # the first step does not matter: one image per frame
            k = np.zeros_like(k)
        pairs, inverse = np.unique(np.stack([f.ravel(), k.ravel()], axis=1), axis=0, return_inverse=True)
        images = np.stack([light.frame_image(self.shape, int(j), int(k0), steps) for j, k0 in pairs])
        return images[inverse.reshape(-1)].reshape(batch + self.shape)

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

    def expected(self, outputs, tf: float, *, frame=0, first_step=0) -> np.ndarray:
        """Noise-free frame (counts): background + eq. 10 of the exposed outputs + stray light.

        The stray light is the frame's (:meth:`stray_frame` with ``steps = Ne``, the outputs'
        second-last axis): for a static light the same every frame, bit for bit what it was
        before frames were counted; for a :class:`~blur_env.stray.Changing` light that of
        frame ``frame`` whose exposure starts at fast step ``first_step``.

        Args:
            outputs: the exposed outputs (..., Ne, axes).
            tf: the fast period in seconds (> 0).
            frame: the frame index j: an int or an integer array broadcast over the leading
                batch dimensions ``...`` of ``outputs`` (>= 0).
            first_step: the first fast step of the exposure, as ``frame`` (>= 0).

        Returns:
            (..., H, W) counts.

        Raises:
            InvalidInputError: ``outputs`` or ``tf`` not real numbers, ``frame`` or
                ``first_step`` not integers.
            ValueError: outputs of the wrong shape or not finite, ``tf`` not positive, or so
                long that a pixel's expected counts ``background + max(Y_d) + a tf Ne`` pass
                1e15 (or, with shot noise, ``gain`` times them 1e15 electrons); ``frame`` or
                ``first_step`` negative or not broadcastable to the batch.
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
        batch = y.shape[:-2]
        if not isinstance(self.stray_light, Changing):  # checked all the same: a wrong index is a bug
            _frame_indices("frame", frame, batch)
            _frame_indices("first_step", first_step, batch)
        pos = np.broadcast_to(self.kernel.center, y.shape[:-1] + (2,)).copy()
        pos[..., : y.shape[-1]] += y
        streak = render(pos, self.kernel, self.shape, tf, mode=self.mode)
        if isinstance(self.stray_light, Changing):
            return streak + (self.background + self._frame_light(batch, frame, first_step, y.shape[-2]))
        return streak + self.baseline

    def _check_tf(self, tf: float, steps: int) -> None:
        """A frame of ``steps`` fast periods ``tf`` must keep a pixel within the count limits."""
        te = tf * steps
        base = self.background + self._stray_top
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

    def capture(self, outputs, tf: float, rng: np.random.Generator, *, frame=0, first_step=0) -> np.ndarray:
        """A noisy frame of the exposed outputs (..., Ne, axes): :meth:`expected` with the
        noise of :func:`~blur_env.noise.apply_noise` drawn from ``rng``.

        Args:
            outputs: the exposed outputs (..., Ne, axes).
            tf: the fast period in seconds (> 0).
            rng: the noise's generator.
            frame: the frame index j (an int or an integer array over the batch), as
                :meth:`expected`.
            first_step: the first fast step of the exposure, as :meth:`expected`.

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
            self.expected(outputs, tf, frame=frame, first_step=first_step), rng, read_noise=self.read_noise,
            gain=self.gain, bits=self.bits,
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


def _frame_indices(name: str, value, batch: tuple[int, ...]) -> np.ndarray:
    """``Camera: frame`` (or ``first_step``): non-negative integers broadcast to ``batch``."""
    field = f"Camera: {name}"
    if isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{field} must be an integer or an integer array, got {value!r}", field)
    arr = np.asarray(value) if isinstance(value, (numbers.Integral, np.ndarray, list, tuple)) else None
    if arr is None or arr.dtype.kind not in "iu":
        raise InvalidInputError(f"{field} must be an integer or an integer array, got {value!r}", field)
    if arr.size and arr.min() < 0:
        raise InvalidValueError(f"{field} must be >= 0, got {value!r}", field)
    if arr.size and arr.max() > 2**53:  # a time the light's float t holds exactly
        raise InvalidValueError(f"{field} must be at most 2^53, got {value!r}", field)
    try:
        return np.broadcast_to(arr, batch).astype(np.int64)
    except ValueError:
        raise InvalidValueError(
            f"{field} of shape {arr.shape} must broadcast over the outputs' batch dimensions {batch}", field
        ) from None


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
    if isinstance(a, Changing) or isinstance(b, Changing):  # by value: light, velocity, profile, unit
        return isinstance(a, Changing) and isinstance(b, Changing) and a == b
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
