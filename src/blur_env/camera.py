"""The slow integrating camera: sensor, kernel, noise and stray light.

A frame is the expected image (eq. 10 plus background plus stray light, eq. 34)
with the noise of :mod:`blur_env.noise` applied. The stray light ``Y_d`` is one Gaussian
:class:`StrayLight`, several (their images add) or any static (H, W) array of counts per
frame (:mod:`blur_env.stray` builds ramps and rings). The spot of output ``y`` (pixels,
one value per axis) sits at ``eta0 + y``; with one axis the motion is along ``eta_x``.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInputError
from .kernel import GaussianKernel, StrayLight
from .noise import apply_noise
from .rendering import render
from .validation import integer, number

__all__ = ["Camera"]

_STRAY_KINDS = (
    "None, a StrayLight, a non-empty list/tuple of StrayLight or an (H, W) array of counts per frame"
)


def _stray_light(value, shape: tuple[int, int]):
    """``(stored, image)`` of a ``Camera.stray_light`` value: a StrayLight kept as is, a
    sequence of them as a tuple, an array as a read-only float copy; ``image`` is the
    read-only (H, W) Y_d (zeros for None)."""
    if value is None:
        image = np.zeros(shape)
    elif isinstance(value, StrayLight):
        image = value.image(shape)
    elif isinstance(value, (list, tuple)) and any(isinstance(v, StrayLight) for v in value):
        for i, v in enumerate(value):
            if not isinstance(v, StrayLight):
                raise InvalidInputError(
                    f"Camera.stray_light[{i}] must be a StrayLight like the other elements, got {v!r}"
                )
        value = tuple(value)
        image = value[0].image(shape)
        for v in value[1:]:
            image += v.image(shape)
    elif isinstance(value, (list, tuple)) and len(value) == 0:
        raise ValueError(f"Camera.stray_light must not be an empty sequence (None: no stray light), got {value!r}")
    else:
        value = _stray_array(value, shape)
        return value, value
    image.setflags(write=False)
    return value, image


def _stray_array(value, shape: tuple[int, int]) -> np.ndarray:
    """A static stray-light image: a read-only float copy of shape ``shape``, finite and >= 0."""
    if isinstance(value, (str, bytes, dict, set)):
        raise InvalidInputError(f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting, unconvertible objects
        raise InvalidInputError(f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}") from exc
    if arr.ndim == 0:
        hint = " (a uniform level is Camera.background)" if arr.dtype.kind in "fiu" else ""
        raise InvalidInputError(f"Camera.stray_light must be {_STRAY_KINDS}, got {value!r}{hint}")
    if arr.dtype.kind not in "fiu":
        raise InvalidInputError(
            f"Camera.stray_light must be {_STRAY_KINDS}, got an array of dtype {arr.dtype} and shape {arr.shape}"
        )
    if arr.shape != shape:
        nested = " (a list/tuple is read as the rows of an array when it holds no StrayLight)"
        raise ValueError(
            f"Camera.stray_light array must have the sensor's shape (H, W) = {shape}, got shape {arr.shape}"
            + (nested if isinstance(value, (list, tuple)) else "")
        )
    out = np.array(arr, dtype=float)  # always a copy, never a view of the caller's array
    for bad, what in ((~np.isfinite(out), "finite"), (out < 0, ">= 0 (counts per frame)")):
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ValueError(
                f"Camera.stray_light array must be {what}: {int(bad.sum())} pixel(s) are not, "
                f"the first {out[r, c]} at [row {r}, column {c}]"
            )
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Camera:
    """Sensor and noise model.

    Args:
        shape: sensor (H, W) in pixels; the paper's row sensor is (1, 1600).
        kernel: the spot at rest (eq. 3); default: sigma 15 px, a = 30000 counts/s, centre (800, 0).
        read_noise: Gaussian read-noise standard deviation in counts (0: off).
        gain: photo-electrons per count for Poisson shot noise (None: off).
        background: constant background / dark level in counts.
        bits: ADC resolution (None: no quantization or saturation).
        stray_light: Y_d of eq. 34, added to every frame (None: off). One of: a
            :class:`StrayLight`; a non-empty list or tuple of them, whose images add (stored
            as a tuple); or a static array of shape exactly ``shape`` (H, W) of finite,
            non-negative counts per frame -- the unit of ``StrayLight.peak``: the value at
            ``[r, c]`` is added to pixel (row r, column c) of every frame, whatever the
            exposure (stored as a read-only float copy). :mod:`blur_env.stray` builds ramps
            and rings.
        mode: ``"point"`` (eq. 10 sampled at pixel centres) or ``"integrated"`` (over pixels).

    The defaults give a frame of the paper's moving streak a peak of about 10^3 counts
    (10^3 more for the spot at rest), 12-bit, with realistic read and shot noise.
    """

    shape: tuple[int, int] = (1, 1600)
    kernel: GaussianKernel = field(default_factory=GaussianKernel)
    read_noise: float = 5.0
    gain: float | None = 4.0
    background: float = 100.0
    bits: int | None = 12
    stray_light: StrayLight | Sequence[StrayLight] | np.ndarray | None = None
    mode: str = "point"

    def __post_init__(self) -> None:
        try:
            H, W = self.shape
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Camera.shape must be a pair (H, W), got {self.shape!r}") from exc
        if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (H, W)):
            raise ValueError(f"Camera.shape must be a pair of integers, got {self.shape!r}")
        H, W = int(H), int(W)
        if H < 1 or W < 1:
            raise ValueError(f"Camera.shape must be a non-empty sensor, got {self.shape!r}")
        object.__setattr__(self, "shape", (H, W))
        if not isinstance(self.kernel, GaussianKernel):
            raise TypeError(f"Camera.kernel must be a GaussianKernel, got {self.kernel!r}")
        cx, cy = self.kernel.center
        if not (-0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5):
            raise ValueError(
                f"Camera.kernel.center {tuple(self.kernel.center.tolist())} is off the sensor "
                f"of shape (H, W) = {(H, W)}"
            )
        object.__setattr__(self, "read_noise", number("Camera.read_noise", self.read_noise, nonnegative=True))
        object.__setattr__(self, "background", number("Camera.background", self.background, nonnegative=True))
        if self.gain is not None:
            object.__setattr__(self, "gain", number("Camera.gain (None: no shot noise)", self.gain, positive=True))
        if self.bits is not None:
            if not 1 <= integer("Camera.bits", self.bits) <= 32:
                raise ValueError(f"Camera.bits must be in 1..32, got {self.bits}")
            object.__setattr__(self, "bits", int(self.bits))
        if self.mode not in ("point", "integrated"):
            raise ValueError(f"Camera.mode must be 'point' or 'integrated', got {self.mode!r}")
        if self.mode == "integrated" and not self.kernel.is_diagonal:
            raise ValueError("Camera.mode='integrated' needs a diagonal kernel covariance")
        stray_light, stray = _stray_light(self.stray_light, (H, W))
        object.__setattr__(self, "stray_light", stray_light)
        object.__setattr__(self, "_stray", stray)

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

    def positions(self, outputs) -> np.ndarray:
        """Spot centres (..., Ne, 2) ``eta0 + y`` from outputs (..., Ne, axes)."""
        y = np.asarray(outputs, dtype=float)
        pos = np.broadcast_to(self.kernel.center, y.shape[:-1] + (2,)).copy()
        pos[..., : y.shape[-1]] += y
        return pos

    def expected(self, outputs, tf: float) -> np.ndarray:
        """Noise-free frame (counts): background + eq. 10 of the exposed outputs + stray light."""
        streak = render(self.positions(outputs), self.kernel, self.shape, tf, mode=self.mode)
        return streak + self.baseline

    def capture(self, outputs, tf: float, rng: np.random.Generator) -> np.ndarray:
        """A noisy frame of the exposed outputs (..., Ne, axes)."""
        return apply_noise(
            self.expected(outputs, tf), rng, read_noise=self.read_noise, gain=self.gain,
            bits=self.bits,
        )

    def output_bounds(self, axes: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (axes,): the outputs y that keep the spot centre eta0 + y on the
        sensor (pixel edges at -1/2 and W - 1/2, H - 1/2)."""
        H, W = self.shape
        c = self.kernel.center[:axes]
        return np.array([-0.5, -0.5])[:axes] - c, np.array([W - 0.5, H - 0.5])[:axes] - c

    def on_sensor(self, outputs) -> np.ndarray:
        """Whether the spot centre of each output (..., axes) lies on the sensor."""
        y = np.asarray(outputs, dtype=float)
        axes = y.shape[-1]
        lo, hi = self.output_bounds(axes)
        inside = np.all((y >= lo) & (y <= hi), axis=-1)
        if axes == 1:  # the row through eta_y0 must be on the sensor too
            inside &= -0.5 <= self.kernel.center[1] <= self.shape[0] - 0.5
        return inside
