"""The slow integrating camera: sensor, kernel, noise and stray light.

A frame is the expected image (eq. 10 plus background plus stray light, eq. 34)
with the noise of :mod:`blur_env.noise` applied. The spot of output ``y`` (pixels,
one value per axis) sits at ``eta0 + y``; with one axis the motion is along ``eta_x``.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np

from .kernel import GaussianKernel, StrayLight
from .noise import apply_noise
from .rendering import render
from .validation import integer, number

__all__ = ["Camera"]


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
        stray_light: a :class:`StrayLight` added to every frame (None: off).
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
    stray_light: StrayLight | None = None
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
        if self.stray_light is not None and not isinstance(self.stray_light, StrayLight):
            raise TypeError(
                f"Camera.stray_light must be a StrayLight or None, got {self.stray_light!r}"
            )
        if self.mode not in ("point", "integrated"):
            raise ValueError(f"Camera.mode must be 'point' or 'integrated', got {self.mode!r}")
        if self.mode == "integrated" and not self.kernel.is_diagonal:
            raise ValueError("Camera.mode='integrated' needs a diagonal kernel covariance")
        stray = np.zeros((H, W)) if self.stray_light is None else self.stray_light.image((H, W))
        stray.setflags(write=False)
        object.__setattr__(self, "_stray", stray)

    @property
    def saturation(self) -> float:
        """Largest count the ADC delivers (inf without ADC)."""
        return float("inf") if self.bits is None else float(2**self.bits - 1)

    @property
    def stray_image(self) -> np.ndarray:
        """Y_d at every pixel (zeros without stray light)."""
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
