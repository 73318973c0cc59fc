"""Diffraction-limited spots: a pupil's PSF as a :class:`~blur_env.kernel.SampledKernel`.

Needs the ``[optics]`` extra (HCIPy: ``pip install "blur-env[optics]"``); importing
:mod:`blur_env` or this module never imports HCIPy, only calling :func:`pupil_kernel` or
:func:`pupil_image` does.

Units. The pupil has diameter ``D = 1`` and the wavelength is 1, so HCIPy's focal plane is
in resolution elements ``lambda / D`` (``lambda f / D`` on the detector). A camera pixel is
``1 / pixels_per_lambda_d`` of a resolution element (2: Nyquist sampling of the pupil's
cut-off frequency ``D / lambda``). The focal intensity of a pupil field ``E(x)`` normalized
to unit power is (Fraunhofer)::

    I(u) = | integral E(x) exp(-2 pi i x . u) dx |^2,        integral I(u) du = 1

and a spot at rest of flux ``F`` (counts per second through the pupil) lights the sensor
with ``Psi(eta) = F ppl^-2 I((eta - eta0) / ppl)`` counts per second per pixel area
(``ppl = pixels_per_lambda_d``). A tilt of the mirror by ``dy`` pixels is the linear pupil
phase ``exp(2 pi i x . dy / ppl)``: the PSF moves by ``dy`` without changing shape, which
is what the simulator's renderer assumes.

- :func:`pupil_kernel`: ``I`` sampled on a focal grid of ``oversampling`` points per camera
  pixel, out to ``radius`` resolution elements, as a ``SampledKernel`` (the renderer
  interpolates and pixel-integrates it).
- :func:`pupil_image`: HCIPy's own propagation of the pupil, tilted per fast step, onto the
  camera's pixels (point-sampled, or integrated by sub-pixel sampling): an independent
  diffraction simulator of eq. 10, for checking the renderer and for frames the
  renderer did not make.
- :func:`still_frames`: noisy still frames of a camera's spot at known offsets (a stepped
  mirror), the input of :func:`estimators.calibrate_psf`.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .kernel import DEFAULT_FLUX, SampledKernel
from .validation import integer, is_real, number, real_array

__all__ = ["PUPILS", "pupil_image", "pupil_kernel", "still_frames"]

#: The named pupils of :func:`pupil_kernel` (an array or an HCIPy Field is the third kind).
PUPILS = ("circular", "obstructed")

_INSTALL = 'pip install "blur-env[optics]"'
_MAX_HALF = 1024  # the focal table's half-width in samples: at most 2049 x 2049
_MAX_NOLL = 1000  # the highest Zernike mode (Noll index) a pupil may carry
_MAX_PIXELS_IMAGE = 1 << 22  # focal points per propagation of pupil_image (pixels x supersampling^2)
_MIN_PUPIL_SPAN = 0.5  # a Field pupil's light spans at least this share of its grid's unit (D)


def _hcipy():
    """HCIPy, or an ImportError that says how to install it."""
    try:
        import hcipy
    except ImportError as exc:
        raise ImportError(
            f"blur_env.optics needs HCIPy, the [optics] extra: {_INSTALL}"
        ) from exc
    return hcipy


@dataclass(frozen=True)
class _Pupil:
    """A validated pupil description (what :func:`pupil_kernel` and :func:`pupil_image` share)."""

    kind: str
    field: object  # the user's array or HCIPy Field (kind "array"), else None
    obstruction: float
    spiders: int
    spider_width: float
    zernike: tuple  # ((noll, rms radians), ...)
    samples: int

    def electric_field(self):
        """``(grid, E)``: the pupil grid and the complex pupil field, normalized to unit light
        through the pupil (a user field's ``sum |E|^2 dA``, a named pupil's open area)."""
        hc = _hcipy()
        if self.kind == "array":
            field = self.field
            if isinstance(field, hc.Field):
                grid, values = field.grid, np.asarray(field, dtype=complex)
            else:
                grid = hc.make_pupil_grid(field.shape[0], 1.0)
                # the grid's points run x fastest: a [row, column] array flattens to them
                values = np.asarray(field, dtype=complex).reshape(-1)
        else:
            grid = hc.make_pupil_grid(self.samples, 1.0)
            if self.kind == "circular":
                make = hc.make_circular_aperture(1.0)
            else:
                make = hc.make_obstructed_circular_aperture(1.0, self.obstruction, self.spiders, self.spider_width)
            # the aperture's edges averaged over 4 x 4 sub-points: no staircase in the PSF's wings
            values = np.asarray(hc.evaluate_supersampled(make, grid, 4), dtype=complex)
        if self.zernike:
            modes = [j for j, _ in self.zernike]
            basis = hc.make_zernike_basis(max(modes), 1.0, grid, 1)
            phase = np.zeros(grid.size)
            for j, rms in self.zernike:
                phase += rms * np.asarray(basis[j - 1])  # Noll-normalized: unit rms over the pupil
            values = values * np.exp(1j * phase)
        weights = np.broadcast_to(np.asarray(grid.weights, dtype=float), (grid.size,))
        # the light through the pupil: a user field's |E|^2; a named pupil's open area (its edge
        # samples hold the open fraction a of their area, whose |E|^2 = a^2 would undercount
        # the light of the binary aperture by about 1/4 % at 256 samples)
        power = float(np.sum((np.abs(values) if self.kind != "array" else np.abs(values) ** 2) * weights))
        if not power > 0 or not math.isfinite(power):
            raise InvalidValueError("pupil transmits no light (the field is zero everywhere)", "pupil")
        return grid, values / math.sqrt(power)


def _pupil(pupil, obstruction, spiders, spider_width, zernike, samples) -> _Pupil:
    """Check the pupil arguments shared by :func:`pupil_kernel` and :func:`pupil_image`."""
    obstruction = number("obstruction", obstruction, nonnegative=True)
    if not obstruction < 1.0:
        raise InvalidValueError(f"obstruction must be in [0, 1) (of the pupil diameter), got {obstruction!r}",
                                "obstruction")
    spiders = integer("spiders", spiders, 0, 64)
    spider_width = number("spider_width", spider_width, nonnegative=True)
    if not spider_width < 1.0:
        raise InvalidValueError(f"spider_width must be in [0, 1) (of the pupil diameter), got {spider_width!r}",
                                "spider_width")
    samples = integer("pupil_samples", samples, 16, 4096)
    terms = _zernike(zernike)
    if isinstance(pupil, str):
        if pupil not in PUPILS:
            raise InvalidValueError(
                f"pupil must be one of {PUPILS}, an (n, n) array or an HCIPy Field, got {pupil!r}", "pupil")
        return _Pupil(pupil, None, obstruction, spiders, spider_width, terms, samples)
    field = _pupil_array(pupil)
    return _Pupil("array", field, obstruction, spiders, spider_width, terms, samples)


def _pupil_array(pupil):
    """A user pupil: an HCIPy Field on a 2-D grid, or a square (n, n) real or complex array."""
    hc = _hcipy()
    if isinstance(pupil, hc.Field):
        grid = pupil.grid
        if grid.ndim != 2 or np.ndim(pupil) != 1:
            raise InvalidValueError(f"pupil must be a scalar Field on a 2-D grid, got one of shape "
                                    f"{np.shape(pupil)} on a {grid.ndim}-D grid", "pupil")
        values = np.asarray(pupil)
        _check_units(grid, values)
    else:
        if isinstance(pupil, (str, bytes, dict, set)) or pupil is None:
            raise InvalidInputError(
                f"pupil must be one of {PUPILS}, an (n, n) array or an HCIPy Field, got {pupil!r}", "pupil")
        try:
            values = np.asarray(pupil)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"pupil must be a regular (n, n) array, got {pupil!r}", "pupil") from exc
        if values.ndim != 2 or values.shape[0] != values.shape[1] or values.shape[0] < 8:
            raise InvalidValueError(
                f"pupil must be a square (n, n) array with n >= 8 (samples across the diameter), got shape "
                f"{values.shape}", "pupil")
    if values.dtype.kind not in "iufc" or values.dtype == np.bool_:
        raise InvalidInputError(f"pupil must hold real or complex numbers, got dtype {values.dtype}", "pupil")
    values = np.array(values, dtype=complex)
    if not np.all(np.isfinite(values)):
        raise InvalidValueError("pupil must be finite (a NaN or inf sample was given)", "pupil")
    if not np.any(values):
        raise InvalidValueError("pupil transmits no light (the field is zero everywhere)", "pupil")
    values.setflags(write=False)
    if isinstance(pupil, hc.Field):
        return hc.Field(values, pupil.grid)
    return values


def _check_units(grid, values: np.ndarray) -> None:
    """A Field pupil's grid must be in units of the pupil diameter D (``make_pupil_grid(n,
    1.0)`` or wider): the bounding box of its light (plus one sample) must span between
    :data:`_MIN_PUPIL_SPAN` and 1 (a sample of slack for supersampled edges). A grid in metres
    (an 8 m telescope's spans 8) would silently give a PSF at the wrong scale."""
    lit = np.abs(values) > 0
    if not lit.any():
        return  # a dark pupil: refused later, naming the missing light
    x, y = np.asarray(grid.x, dtype=float), np.asarray(grid.y, dtype=float)
    step = float(np.max(grid.delta)) if grid.is_regular else 0.0
    span = max(float(np.ptp(x[lit])), float(np.ptp(y[lit]))) + step
    if not _MIN_PUPIL_SPAN <= span <= 1.0 + 2.0 * step + 1e-9:
        raise InvalidValueError(
            f"pupil must be a Field on a grid in units of the pupil diameter D (e.g. hcipy.make_pupil_grid(n, "
            f"1.0)): its light spans {span:g} grid units, not about 1 (a grid in metres? divide its "
            f"coordinates by D, e.g. hcipy.make_pupil_grid(n, 1.0) and the aperture of diameter 1)", "pupil")


def _zernike(zernike) -> tuple:
    """``zernike`` (None or a dict Noll index -> rms radians) as sorted ``((j, rms), ...)``."""
    if zernike is None:
        return ()
    if not isinstance(zernike, dict):
        raise InvalidInputError(f"zernike must be None or a dict Noll index -> rms radians, got {zernike!r}",
                                "zernike")
    terms = []
    for j, rms in zernike.items():
        if isinstance(j, (bool, np.bool_)) or not isinstance(j, numbers.Integral):
            raise InvalidInputError(f"zernike keys must be Noll indices (integers >= 1), got {j!r}", "zernike")
        if not 1 <= j <= _MAX_NOLL:
            raise InvalidValueError(f"zernike keys must be Noll indices in [1, {_MAX_NOLL}], got {j}", "zernike")
        terms.append((int(j), number(f"zernike[{j}]", rms)))
    return tuple(sorted(terms))


def _resolution(pixels_per_lambda_d) -> float:
    ppl = number("pixels_per_lambda_d", pixels_per_lambda_d, positive=True)
    if not 1e-3 <= ppl <= 1e3:
        raise InvalidValueError(f"pixels_per_lambda_d must be in [1e-3, 1e3], got {pixels_per_lambda_d!r}",
                                "pixels_per_lambda_d")
    return ppl


def _focal_grid(hc, delta: float, dims, zero):
    """A regular HCIPy focal grid (resolution elements): ``dims = (nx, ny)`` points from ``zero``."""
    return hc.CartesianGrid(hc.RegularCoords(np.array([delta, delta]), np.array(dims), np.array(zero, dtype=float)))


def _intensity(hc, grid, E: np.ndarray, focal, tilt=(0.0, 0.0)) -> np.ndarray:
    """The focal intensity density (per resolution element squared) on ``focal`` (ny, nx),
    of the unit-power pupil field ``E`` tilted to move the PSF by ``tilt`` resolution elements."""
    prop = hc.FraunhoferPropagator(grid, focal)
    tx, ty = float(tilt[0]), float(tilt[1])
    if tx or ty:  # the linear phase exp(2 pi i x . u0) moves the PSF to u0
        E = E * np.exp(2j * np.pi * (tx * np.asarray(grid.x) + ty * np.asarray(grid.y)))
    wf = hc.Wavefront(hc.Field(E, grid), 1.0)
    power = np.asarray(prop(wf).power, dtype=float)  # power per focal point: sums to the power there
    weights = np.broadcast_to(np.asarray(focal.weights, dtype=float), power.shape)
    return (power / weights).reshape(tuple(focal.shape))


def pupil_kernel(
    pupil="circular",
    *,
    obstruction: float = 0.3,
    spiders: int = 4,
    spider_width: float = 0.02,
    zernike: dict | None = None,
    pixels_per_lambda_d: float = 2.0,
    oversampling: int = 4,
    radius: float = 12.0,
    flux: float = DEFAULT_FLUX,
    center=(800.0, 0.0),
    pupil_samples: int = 256,
    rtol: float = 1e-3,
) -> SampledKernel:
    """The PSF of a pupil, by HCIPy's Fraunhofer propagation, as a :class:`SampledKernel`.

    The table samples the focal intensity ``I(u)`` (module docstring) at
    ``u = (k_x, k_y) / (ppl * oversampling)`` resolution elements, ``k = -m .. m`` with
    ``m = ceil(radius * ppl * oversampling)``: ``oversampling`` samples per camera pixel,
    the optical axis at the middle sample, which is the kernel's ``origin`` (so the spot at
    rest has its optical axis, not its centroid, at ``center``; the two differ only for
    aberrations without the symmetry of the pupil, such as coma).

    Args:
        pupil: ``"circular"`` (a clear pupil of diameter D), ``"obstructed"`` (a central
            obstruction and spiders), an (n, n) real or complex array on
            ``hcipy.make_pupil_grid(n, 1.0)`` (amplitude and phase, n samples across the
            square of side D; row = y, column = x) or an HCIPy Field on a pupil grid in
            units of D (its light must span about 1 grid unit: a grid in metres is refused).
        obstruction: the central obstruction's diameter over D (``"obstructed"``), in [0, 1).
        spiders: the number of spiders (``"obstructed"``).
        spider_width: each spider's full width over D (``"obstructed"``), in [0, 1).
        zernike: aberrations added to the pupil's phase: a dict Noll index -> rms radians
            (Noll-normalized Zernike modes over the pupil of diameter D; 2 and 3 are tilts,
            4 defocus, 7 and 8 coma, 11 spherical); None: none.
        pixels_per_lambda_d: camera pixels per resolution element lambda / D (2: Nyquist).
        oversampling: table samples per camera pixel (the SampledKernel's ``oversampling``).
        radius: the table's half-width in resolution elements; light beyond it is left out
            (an Airy pattern keeps 98.5 % on the square of half-width 12).
        flux: the light through the pupil, counts per second. The kernel's ``flux`` is the
            part of it on the table (``flux * `` the table's share of the focal power).
        center: eta0, where the optical axis of the spot at rest lies (pixels).
        pupil_samples: samples across the pupil for the named pupils (their edges are
            averaged over 4 x 4 sub-samples).
        rtol: the SampledKernel's factorization accuracy.

    Returns:
        The SampledKernel (point samples of the optical PSF, before pixel integration).

    Raises:
        ImportError: HCIPy is not installed (``pip install "blur-env[optics]"``).
        InvalidInputError: an argument of the wrong kind.
        InvalidValueError: an argument out of range (the field named), a pupil without
            light, a Field pupil whose grid is not in units of D, or a table wider than
            2049 samples.
    """
    spec = _pupil(pupil, obstruction, spiders, spider_width, zernike, pupil_samples)
    ppl = _resolution(pixels_per_lambda_d)
    oversampling = integer("oversampling", oversampling, 1, 64)
    radius = number("radius", radius, positive=True)
    flux = number("flux", flux, positive=True)
    q = ppl * oversampling  # table samples per resolution element
    m = math.ceil(radius * q - 1e-9)
    if m < 2 or m > _MAX_HALF:
        raise InvalidValueError(
            f"radius * pixels_per_lambda_d * oversampling must give a table half-width of 2 to {_MAX_HALF} "
            f"samples, got {radius:g} * {ppl:g} * {oversampling} = {radius * q:g}", "radius")
    hc = _hcipy()
    grid, E = spec.electric_field()
    focal = _focal_grid(hc, 1.0 / q, (2 * m + 1, 2 * m + 1), (-m / q, -m / q))
    table = _intensity(hc, grid, E, focal)
    share = float(np.sum(table)) / (q * q)  # the focal power on the table (the pupil's is 1)
    return SampledKernel(psf=table, oversampling=oversampling, flux=flux * share, center=center,
                         origin=(float(m), float(m)), rtol=rtol)


def _positions(positions) -> np.ndarray:
    if not is_real(positions):
        raise InvalidInputError(f"positions must hold real numbers only, got {positions!r}", "positions")
    p = real_array("positions", positions)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise InvalidValueError(f"positions must have shape (..., Ne, 2), got {p.shape}", "positions")
    return p


def _shape(shape) -> tuple[int, int]:
    if not isinstance(shape, (tuple, list)) or len(shape) != 2:
        raise InvalidInputError(f"shape must be a pair (H, W) of integers, got {shape!r}", "shape")
    return integer("shape[0]", shape[0], 1), integer("shape[1]", shape[1], 1)


def pupil_image(
    positions,
    shape: tuple[int, int],
    tf: float = 1.0,
    *,
    pupil="circular",
    obstruction: float = 0.3,
    spiders: int = 4,
    spider_width: float = 0.02,
    zernike: dict | None = None,
    pixels_per_lambda_d: float = 2.0,
    flux: float = DEFAULT_FLUX,
    center=(800.0, 0.0),
    pupil_samples: int = 256,
    mode: str = "point",
    supersampling: int = 4,
) -> np.ndarray:
    """Eq. 10 by HCIPy: the pupil tilted to each fast step's position, propagated onto the pixels.

    ``Y(pixel) = tf * sum_i F ppl^-2 I_i(pixel)``, ``I_i`` the focal intensity of the pupil
    with the linear phase that moves its PSF from ``center`` to ``positions[i]``, evaluated
    at the pixel centres (``"point"``) or averaged over ``supersampling^2`` points spread
    evenly over each pixel (``"integrated"``: the midpoint rule of the pixel integral). The
    light is not truncated (every pixel gets its diffracted share). One propagation per
    step: a reference, not a fast renderer (:func:`blur_env.rendering.render` of
    :func:`pupil_kernel` is).

    Args:
        positions: (..., Ne, 2) spot positions (eta_x, eta_y), pixels (as ``render``'s).
        shape: the sensor (H, W).
        tf: the weight of each step (the fast period, seconds).
        pupil: as :func:`pupil_kernel`.
        obstruction: as :func:`pupil_kernel`.
        spiders: as :func:`pupil_kernel`.
        spider_width: as :func:`pupil_kernel`.
        zernike: as :func:`pupil_kernel`.
        pixels_per_lambda_d: as :func:`pupil_kernel`.
        flux: as :func:`pupil_kernel` (the light through the pupil, counts per second).
        center: as :func:`pupil_kernel` (where the optical axis of the spot at rest lies).
        pupil_samples: as :func:`pupil_kernel`.
        mode: ``"point"`` or ``"integrated"`` (``Camera.mode``).
        supersampling: sub-points per pixel and axis for ``"integrated"``.

    Returns:
        (..., H, W) expected counts (no background, no noise).

    Raises:
        ImportError: HCIPy is not installed.
        InvalidInputError, InvalidValueError: a bad argument, named.
    """
    spec = _pupil(pupil, obstruction, spiders, spider_width, zernike, pupil_samples)
    ppl = _resolution(pixels_per_lambda_d)
    p = _positions(positions)
    H, W = _shape(shape)
    tf = number("tf", tf, positive=True)
    flux = number("flux", flux, positive=True)
    c = real_array("center", center).reshape(-1)
    if c.shape != (2,):
        raise InvalidValueError(f"center must be a pair (eta_x, eta_y), got {center!r}", "center")
    if not isinstance(mode, str):
        raise InvalidInputError(f"mode must be 'point' or 'integrated', got {mode!r}", "mode")
    if mode not in ("point", "integrated"):
        raise InvalidValueError(f"mode must be 'point' or 'integrated', got {mode!r}", "mode")
    s = 1 if mode == "point" else integer("supersampling", supersampling, 1, 64)
    if H * W * s * s > _MAX_PIXELS_IMAGE:
        raise InvalidValueError(
            f"shape times supersampling^2 must be at most {_MAX_PIXELS_IMAGE} focal points, got "
            f"{H} * {W} * {s}^2", "shape")
    hc = _hcipy()
    grid, E = spec.electric_field()
    # sub-pixel points (k + 1/2) / s - 1/2 of each pixel, in resolution elements from the axis
    zero = ((-0.5 + 0.5 / s - c[0]) / ppl, (-0.5 + 0.5 / s - c[1]) / ppl)
    focal = _focal_grid(hc, 1.0 / (s * ppl), (W * s, H * s), zero)
    steps = p.reshape(-1, p.shape[-2], 2)
    out = np.zeros((steps.shape[0], H, W))
    scale = tf * flux / (ppl * ppl)
    for b, path in enumerate(steps):  # frames and steps: one propagation each (a reference)
        for pos in path:
            img = _intensity(hc, grid, E, focal, tilt=(pos - c) / ppl)
            out[b] += img.reshape(H, s, W, s).mean(axis=(1, 3))
    return scale * out.reshape(p.shape[:-2] + (H, W))


def still_frames(camera, offsets, exposure_time: float, rng: np.random.Generator) -> np.ndarray:
    """Noisy still frames of ``camera``'s spot held at known offsets from rest (a stepped mirror).

    Frame ``j`` is ``camera.capture`` of the spot still at ``eta0 + offsets[j]`` for the
    whole exposure: background, stray light, the kernel rendered in the camera's mode times
    ``exposure_time``, and the camera's noise. The input of
    :func:`estimators.calibrate_psf` (with ``offsets`` for a super-resolved table).

    Args:
        camera: a :class:`~blur_env.camera.Camera` (any kernel).
        offsets: (J, 2) offsets (eta_x, eta_y) in pixels, or (J, 1) along eta_x only.
        exposure_time: Te in seconds.
        rng: the numpy Generator all noise comes from.

    Returns:
        (J, H, W) frames in counts.

    Raises:
        InvalidInputError: ``camera`` not a Camera, ``rng`` not a Generator, ``offsets``
            not real numbers.
        InvalidValueError: ``offsets`` of the wrong shape or not finite, ``exposure_time``
            not positive (or too long for the camera's count limits).
    """
    from .camera import Camera

    if not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be a blur_env.Camera, got {camera!r}", "camera")
    d = real_array("offsets", offsets)
    if d.ndim != 2 or d.shape[1] not in (1, 2) or d.shape[0] < 1:
        raise InvalidValueError(f"offsets must have shape (J, 2) or (J, 1), got {d.shape}", "offsets")
    te = number("exposure_time", exposure_time, positive=True)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {rng!r}", "rng")
    camera.check_exposure(te)
    return camera.capture(d[:, None, :], te, rng, frame=np.arange(len(d)))  # one "step" of length Te per frame j
