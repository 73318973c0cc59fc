"""The documented input for identification: a multisine on the record's harmonics within the actuator's limits.

::

    u_a(k) = c sum_{l=1}^{L} cos(2 pi m_l k / K + phi_{a,l})       k = 0 .. K - 1

``K = start_step + frames N`` fast steps, the whole record, and ``m_l`` distinct harmonics of
its length ``T = K Tf``, the nearest to ``L`` frequencies log-spaced over the band (default
from the nominal's poles: ``0.2 min |p|`` to ``5 max |p|`` over ``2 pi``, a decade and a
half around a mirror's resonance: below it the DC gain, at it the damping, above it the
inertia; at most 0.9 times the Nyquist frequency). On harmonics the input is periodic over
the record, and its crest factor ``max |u| / rms(u)`` is the phases' to choose: they start
from Schroeder's phases for lines of equal power at any harmonics,
``phi_l = -2 pi sum_{i<l} (m_l - m_i) / L`` (a quarter-turn per line more on the second
axis, two distinct inputs), and are improved by iterative clipping (Van der Ouderaa,
Schoukens and Renneboog, 1988: clip the signal at 0.7 of its peak, keep the lines' phases
of the clipped signal's spectrum and their amplitudes; :data:`CLIP_ITERATIONS` rounds, the
best kept). Measured crest factors over 20 frames of the paper's timing: 2.3-2.35 for the
default 12 lines and 2.0-2.1 for 30, where Schroeder's phases alone give 2.8-3.4 on the
same lines and random phases 3.1-3.3 on average (log-spaced lines are sparse harmonics:
the 1.7 of Schroeder's phases holds for consecutive ones). The lower the crest factor, the
more power within the same limits. The scale ``c`` is the largest that keeps both limits
over the whole input::

    max_k |u_a(k)| <= limit_a          max_k |y_a(k)| <= fraction * room_a

where ``y_a`` is the nominal plant's output from rest under the input
(:func:`estimators.core.lifting.fast_trajectory`) and ``room_a`` the camera's room to the
sensor edge less 3 kernel sigmas (:meth:`blur_env.camera.Camera.room`); the rest of the room
is left for the mirror's own motion at the start and for the model's error.
"""

from __future__ import annotations

import numpy as np

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import Plant, discretize
from blur_env.timing import Timing
from blur_env.validation import integer, number, real_array

from ..core.lifting import fast_trajectory, lift

__all__ = ["identification_excitation", "crest_factor", "CLIP_ITERATIONS"]

#: Rounds of iterative clipping that lower the multisine's crest factor.
CLIP_ITERATIONS = 200
#: The clipping level of a round, relative to the signal's peak.
_CLIP = 0.7


def _plants(plant, axes: int) -> list[Plant]:
    plants = list(plant) if isinstance(plant, (list, tuple)) else [plant] * axes
    if len(plants) != axes or not all(isinstance(p, Plant) for p in plants):
        raise InvalidInputError(
            f"identification_excitation: plant must be a Plant or one per axis ({axes}), got {plant!r}",
            "identification_excitation: plant",
        )
    return plants


def _limits(limits, axes: int) -> np.ndarray:
    lim = real_array("identification_excitation: limits", limits)
    lim = np.broadcast_to(lim, (axes,)) if lim.ndim == 0 or lim.shape == (1,) else lim
    if lim.shape != (axes,) or not np.all(lim > 0):
        raise InvalidValueError(
            f"identification_excitation: limits must be positive, a number or one per axis ({axes}), got {limits!r}",
            "identification_excitation: limits",
        )
    return np.array(lim, dtype=float)


def _band(band, plants: list[Plant], tf: float) -> tuple[float, float]:
    nyquist = 0.5 / tf
    if band is None:  # from the poles: a decade and a half around them, below the Nyquist frequency
        mags = np.concatenate([np.abs(np.linalg.eigvals(p.A)) for p in plants])
        mags = mags[mags > 0]
        if mags.size == 0:
            raise InvalidValueError("identification_excitation: the plants have no pole off 0 to place the band "
                                    "by: give band=(low, high) in Hz", "identification_excitation: band")
        band = (0.2 * float(mags.min()) / (2 * np.pi), min(5.0 * float(mags.max()) / (2 * np.pi), 0.9 * nyquist))
    lo = number("identification_excitation: band[0]", band[0], positive=True)
    hi = number("identification_excitation: band[1]", band[1], positive=True)
    if not lo < hi <= nyquist:
        raise InvalidValueError(
            f"identification_excitation: band must be (low, high) Hz with 0 < low < high <= the fast rate's "
            f"Nyquist frequency {nyquist:g} Hz, got {band!r}",
            "identification_excitation: band",
        )
    return lo, hi


def _harmonics(lo: float, hi: float, lines: int, K: int, tf: float) -> np.ndarray:
    """The ``lines`` distinct harmonics of the record ``K Tf`` nearest log-spaced frequencies
    over ``(lo, hi)`` (a short record moves the upper ones up, one harmonic apart)."""
    m = np.maximum(np.round(np.geomspace(lo, hi, lines) * K * tf).astype(np.int64), 1)
    m = np.maximum.accumulate(m - np.arange(lines)) + np.arange(lines)  # distinct, increasing
    if m[-1] >= (K + 1) // 2:
        raise InvalidValueError(
            f"identification_excitation: {lines} distinct lines do not fit below the Nyquist frequency of "
            f"{K} fast steps: fewer lines or more frames", "identification_excitation: lines"
        )
    return m


def _multisine(m: np.ndarray, K: int, phi: np.ndarray) -> np.ndarray:
    """``sum_l cos(2 pi m_l k / K + phi_l)``, ``k < K``, by one inverse FFT."""
    X = np.zeros(K // 2 + 1, dtype=complex)
    X[m] = np.exp(1j * phi) * (K / 2.0)
    return np.fft.irfft(X, n=K)


def crest_factor(u) -> np.ndarray:
    """``max |u| / rms(u)`` of each column of ``u`` (K, axes): 1 for a square wave,
    ``sqrt(2)`` for one sine."""
    u = np.asarray(u, dtype=float)
    return np.abs(u).max(axis=0) / np.sqrt(np.mean(u * u, axis=0))


def _low_crest(m: np.ndarray, K: int, phi: np.ndarray) -> np.ndarray:
    """The phases of lower crest factor by iterative clipping (module docstring), from ``phi``."""
    best, best_crest = phi, np.inf
    for _ in range(CLIP_ITERATIONS):  # rounds of a fixed-point iteration, each one vectorized
        u = _multisine(m, K, phi)
        peak = float(np.abs(u).max())
        crest = peak / float(np.sqrt(np.mean(u * u)))
        if crest < best_crest:
            best, best_crest = phi, crest
        phi = np.angle(np.fft.rfft(np.clip(u, -_CLIP * peak, _CLIP * peak))[m])
    return best


def identification_excitation(
    plant: Plant | list,
    limits=1.0,
    *,
    timing: Timing | None = None,
    camera: Camera | None = None,
    axes: int = 1,
    frames: int = 20,
    band: tuple[float, float] | None = None,
    lines: int = 12,
    fraction: float = 0.5,
) -> np.ndarray:
    """The physical inputs u(k) of an identification run (the module's multisine).

    Args:
        plant: the nominal plant (one, or one per axis).
        limits: the actuator's limit ``|u| <= limits`` in physical input units (a number or
            one per axis). The env's normalized actions are ``u / env.action_scale``.
        timing: the timing (default ``Timing()``): the input covers ``start_step + frames N``
            fast steps from step 0.
        camera: the camera (default ``Camera()``), whose room bounds the spot's excursion.
        axes: 1 or 2.
        frames: J, the frames to record after ``start_step``.
        band: (low, high) in Hz (default from the nominal's poles: ``0.2 min |p|`` to
            ``5 max |p|`` over ``2 pi``, at most 0.9 times the Nyquist frequency).
        lines: L, the number of sines (at least 1), on distinct harmonics of the record.
        fraction: the share of the camera's room the nominal output may use, in (0, 1].

    Returns:
        (K, axes) physical inputs, ``K = start_step + frames N``.

    Raises:
        InvalidInputError: an argument of the wrong kind.
        InvalidValueError: an argument out of range (a limit not positive, a band beyond the
            Nyquist frequency, more lines than harmonics below it, plants whose poles are
            all at 0 without a band, a camera with no room for the spot).
    """
    axes = integer("identification_excitation: axes", axes, 1, 2)
    timing = Timing() if timing is None else timing
    camera = Camera() if camera is None else camera
    if not isinstance(timing, Timing) or not isinstance(camera, Camera):
        raise InvalidInputError("identification_excitation: timing must be a Timing and camera a Camera",
                                "identification_excitation: timing")
    plants = _plants(plant, axes)
    lim = _limits(limits, axes)
    frames = integer("identification_excitation: frames", frames, 1, 10**6)
    lines = integer("identification_excitation: lines", lines, 1, 1000)
    fraction = number("identification_excitation: fraction", fraction, positive=True)
    if fraction > 1:
        raise InvalidValueError(f"identification_excitation: fraction must be in (0, 1], got {fraction!r}",
                                "identification_excitation: fraction")
    lo, hi = _band(band, plants, timing.tf)
    room = camera.room(axes) * fraction
    if np.any(room <= 0):
        raise InvalidValueError(f"identification_excitation: the camera leaves no room for the spot ({room})",
                                "identification_excitation: camera")
    K = timing.start_step + frames * timing.frame_steps
    m = _harmonics(lo, hi, lines, K, timing.tf)
    ell = np.arange(1, lines + 1)
    schroeder = -2.0 * np.pi * np.array([np.sum(m[i] - m[:i]) for i in range(lines)]) / lines
    u = np.empty((K, axes))
    for a in range(axes):  # axes, not steps
        u[:, a] = _multisine(m, K, _low_crest(m, K, schroeder + a * np.pi * ell / 2))
    lifted = lift([discretize(p, timing.tf) for p in plants], timing, axes)
    y = fast_trajectory(lifted, np.zeros(lifted.nx), u)[1:] @ lifted.C.T + u * lifted.D
    scale = np.minimum(lim / np.abs(u).max(axis=0), room / np.maximum(np.abs(y).max(axis=0), 1e-300))
    return u * scale
