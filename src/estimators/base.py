"""The interface every estimator shares, and input validation.

An estimator runs at the frame rate on arrays, with or without the env::

    est = IBE(plant=Plant.fsm(), timing=Timing(), camera=Camera())   # or IBE.from_env(env)
    est.reset(x0=guess)                  # a priori x(0,0); None: the estimator's own start-up
    x_post = est.update(image, inputs)   # frame j and the N physical inputs of period j
    est.x_prior                          # a priori x(j+1, 0) = As x_post + Bs us(j)
    est.trajectory()                     # a posteriori x(j, k), k = 0..N
    est.propagate(inputs_next)           # causal x(j+1, k) from the inputs applied so far

States are axis-major, the layout of the env's ``info["state"]``; inputs are (N, axes).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError
from blur_env.model import resolve_model
from blur_env.plant import Plant
from blur_env.timing import Timing

from .lifting import Lifted, fast_trajectory, lift

__all__ = ["Estimator", "Diagnostics", "DEFAULT_Q_FRACTION"]

#: Default process noise of the frame-rate state, as a fraction of the default (or given) P0:
#: one percent of the prior standard deviation per frame period.
DEFAULT_Q_FRACTION = 1e-4


@dataclass
class Diagnostics:
    """What one update did."""

    iterations: int = 0
    cost: float | None = None  # None before any update
    converged: bool = False
    seconds: float = 0.0
    skipped: bool = False
    reason: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {
            "iterations": self.iterations,
            "cost": self.cost,
            "converged": self.converged,
            "seconds": self.seconds,
            "skipped": self.skipped,
            "reason": self.reason,
        }
        d.update(self.extra)
        return d


class Estimator:
    """Base class: model parts, lifting, state bookkeeping and validation.

    Subclasses implement :meth:`_correct` (the a posteriori x(j, 0) from the a priori one
    and frame j) and may override :meth:`_start` (a cold start without a prior).
    """

    def __init__(
        self,
        plant: Plant | list | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
    ):
        self.plants, self.timing, self.camera, self.axes = resolve_model(
            plant, timing, camera, axes
        )
        plants = self.plants
        self.lifted: Lifted = lift(plants, self.timing, self.axes)
        self._output_range = self.camera.output_bounds(self.axes)
        self.nx = self.lifted.nx
        self.x_prior: np.ndarray | None = None
        self.x_post: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.frame = -1
        self.diagnostics = Diagnostics()
        self._last_inputs: np.ndarray | None = None

    @classmethod
    def from_env(cls, env, *, stray_light_known: bool = False, **kwargs):
        """Build from a ``TipTiltMirrorEnv`` (or a wrapper of one): its plant, timing, camera, axes.

        The env's stray light is part of the world, not of the estimator's model: by default
        the estimator's camera has none (the paper's robustness setting, where stray light is
        an unknown disturbance). ``stray_light_known=True`` hands it over as calibrated
        background.
        """
        base = env.unwrapped
        camera = base.camera
        if not stray_light_known and camera.stray_light is not None:
            camera = dataclasses.replace(camera, stray_light=None)
        return cls(
            plant=list(base.plants), timing=base.timing, camera=camera, axes=base.axes, **kwargs
        )

    # state ---------------------------------------------------------------------------------
    def reset(self, x0=None, P0=None) -> None:
        """Set the a priori x(0, 0) (None: the estimator's start-up decides) and covariance."""
        self.x_prior = None if x0 is None else self._state("x0", x0)
        self.x_post = None
        self.P = None if P0 is None else self._cov("P0", P0)
        self.frame = -1
        self.diagnostics = Diagnostics()
        self._last_inputs = None

    def update(self, image, inputs) -> np.ndarray:
        """Use frame j; return the a posteriori x(j, 0) and keep the a priori x(j+1, 0)."""
        Y = self._image(image)
        us = self._inputs(inputs)
        t0 = time.perf_counter()
        signal = self._has_spot(Y)
        if self.x_prior is None:
            if not signal:
                # no prior and nothing to see: the start-up waits for a frame with a spot
                # (it estimates that frame's own x(j, 0), so nothing needs propagating)
                self.x_post = None
                self.frame += 1
                self.diagnostics = Diagnostics(
                    skipped=True, reason="no spot in frame; start-up waits for one",
                    seconds=time.perf_counter() - t0,
                )
                return np.zeros(self.nx)  # the prior mean
            self.x_prior = self._start(Y, us)
        if signal:
            x_post, diag = self._correct(Y, us)
        else:
            x_post, diag = self.x_prior.copy(), Diagnostics(skipped=True, reason="no spot in frame")
            self._skip(us)
        if not np.all(np.isfinite(x_post)):  # never let a failed solve poison the state
            x_post = self.x_prior.copy()
            diag.converged = False
            diag.reason = (diag.reason + "; " if diag.reason else "") + "non-finite estimate"
        # a subclass that checked its estimate leaves (x, verdict); trusted for that x only
        checked = diag.extra.pop("on_sensor", None)
        on_sensor = checked[1] if checked is not None and np.array_equal(checked[0], x_post) else None
        if on_sensor is None and signal and diag.converged:
            on_sensor = self._stays_on_sensor(x_post, us)
        if signal and diag.converged and on_sensor is False:
            diag.converged = False
            diag.reason = (diag.reason + "; " if diag.reason else "") + (
                "the estimate puts the spot off the sensor"
            )
        diag.seconds = time.perf_counter() - t0
        self.x_post = x_post
        self.x_prior = self.lifted.next_start(x_post, us)
        self._after(us)
        self._last_inputs = us
        self.frame += 1
        self.diagnostics = diag
        return x_post.copy()

    def commit_inputs(self, inputs) -> np.ndarray:
        """Replace the inputs of the last updated period by the complete ones; returns x(j+1, 0).

        A frame can arrive before its period ends (``Ne + readout < N``): a causal user
        updates with the inputs known so far (zeros after them) and commits the full N once
        the period is over. Only the a priori state moves: the correction used the exposed
        inputs, which were all known.
        """
        us = self._inputs(inputs)
        if self.x_post is None:
            if self.frame < 0:
                raise RuntimeError("commit_inputs() needs an update() first")
            # the start-up is still waiting for a spot: there is no estimate to move
            return None if self.x_prior is None else self.x_prior.copy()
        self._last_inputs = us
        self.x_prior = self.lifted.next_start(self.x_post, us)
        self._commit(us)
        return self.x_prior.copy()

    def predict(self, inputs) -> np.ndarray:
        """Propagate the a priori x(j+1, 0) without a frame (a frame missed): returns it anew."""
        us = self._inputs(inputs)
        if self.x_prior is None:
            raise RuntimeError("predict() needs a prior: call reset(x0=...) or update() first")
        self.x_post = None
        self._skip(us)  # as in update(): before the prior moves on
        self.x_prior = self.lifted.next_start(self.x_prior, us)
        self._after(us)
        self.frame += 1
        return self.x_prior.copy()

    def trajectory(self) -> np.ndarray:
        """A posteriori fast-rate states x(j, k), k = 0..N, of the last updated period: (N+1, nx)."""
        if self.x_post is None or self._last_inputs is None:
            raise RuntimeError("trajectory() needs an update() first")
        return fast_trajectory(self.lifted, self.x_post, self._last_inputs)

    def propagate(self, inputs) -> np.ndarray:
        """Causal estimate x(j+1, k) from the a priori x(j+1, 0) and the k inputs applied since.

        ``inputs`` (k, axes) (or (k,) with one axis), any k >= 0: past the period's end the
        estimate runs on through the next periods.
        """
        if self.x_prior is None:
            raise RuntimeError("propagate() needs a prior: call reset(x0=...) or update() first")
        u = _float_array("inputs", inputs)
        if u.ndim == 1 and self.axes == 1:
            u = u[:, None]
        if u.ndim != 2 or u.shape[1] != self.axes:
            raise ValueError(f"inputs must have shape (k, axes={self.axes}), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("inputs must be finite (got NaN or inf)")
        return fast_trajectory(self.lifted, self.x_prior, u)[-1]

    # subclass hooks --------------------------------------------------------------------------
    def _start(self, Y: np.ndarray, us: np.ndarray) -> np.ndarray:
        """A priori x(0, 0) without a prior: the rest state unless a subclass knows better."""
        return np.zeros(self.nx)

    def _correct(self, Y: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        raise NotImplementedError

    def _skip(self, us: np.ndarray) -> None:
        """A frame brought no information (covariance-carrying estimators propagate P here)."""

    def _after(self, us: np.ndarray) -> None:
        """After every update (covariance propagation, horizon bookkeeping)."""

    def _commit(self, us: np.ndarray) -> None:
        """The last period's inputs were completed (see :meth:`commit_inputs`)."""

    # default covariances ---------------------------------------------------------------------
    def default_P0(self) -> np.ndarray:
        """The default a priori covariance of x(0, 0), per axis (block diagonal).

        ``W = Bs_a Bs_a^T``, the state covariance one frame period of unit white input
        produces, scaled so that the output spread over the exposure
        ``sqrt(mean_i O_i W O_i^T)`` is a third of the room the spot has (distance from eta0
        to the nearest sensor edge less 3 kernel sigmas, at least one sigma); plus 1e-9 of
        its largest eigenvalue on the diagonal.
        """
        lf = self.lifted
        cam = self.camera
        n = lf.n
        H, W = cam.shape
        extent = np.array([W, H], dtype=float)
        std = cam.kernel.std
        center = cam.kernel.center
        P0 = np.zeros((self.nx, self.nx))
        BB = lf.Bs @ lf.Bs.T
        for a in range(self.axes):
            blk = slice(a * n, (a + 1) * n)
            Wa = BB[blk, blk]
            c = center[a]
            room = min(c, extent[a] - 1.0 - c) - 3.0 * std[a]
            target = max(room / 3.0, std[a])
            Oa = lf.O[a][:, blk]
            out_var = float(np.mean(np.einsum("in,nm,im->i", Oa, Wa, Oa)))
            if not (np.isfinite(out_var) and out_var > 0):
                Wa = np.eye(n)
                out_var = float(np.mean(np.sum(Oa**2, axis=1)))
                out_var = out_var if out_var > 0 else 1.0
            Pa = Wa * (target**2 / out_var)
            lam = float(np.max(np.linalg.eigvalsh(0.5 * (Pa + Pa.T))))
            P0[blk, blk] = Pa + 1e-9 * max(lam, 1e-300) * np.eye(n)
        return P0

    # model helpers ---------------------------------------------------------------------------
    def _stays_on_sensor(self, x: np.ndarray, us: np.ndarray) -> bool:
        """Whether the spot of x(j, 0) stays on the sensor over the exposure (a sanity check:
        a frame with a spot cannot come from a state that puts it elsewhere)."""
        return self._path_on_sensor(self.lifted.exposure_outputs(x, us))

    def _path_on_sensor(self, y: np.ndarray) -> bool:
        """Whether the spot stays on the sensor along exposed outputs y (Ne, axes)."""
        lo, hi = self._output_range
        return bool(np.all(y.min(axis=0) >= lo) and np.all(y.max(axis=0) <= hi))

    def signal(self, Y: np.ndarray) -> np.ndarray:
        """The spot's light: the frame less the known background (and the camera model's stray
        light, if it has one: known stray light is background), NaN pixels set to zero."""
        S = Y - self.camera.baseline
        return np.where(np.isfinite(S), S, 0.0)

    def noise_std(self) -> float:
        """Per-pixel noise standard deviation at the background level (counts)."""
        cam = self.camera
        var = cam.read_noise**2 + (cam.background / cam.gain if cam.gain else 0.0)
        if cam.bits is not None:
            var += 1.0 / 12.0
        return float(np.sqrt(max(var, 1e-12)))

    def _has_spot(self, Y: np.ndarray) -> bool:
        """Whether the frame holds a spot: its brightest pixels stand out of the noise."""
        sigma = self.noise_std()
        # a spot at rest peaks at a Ne Tf; a streak spreads it, but never below one step's worth
        one_step = self.camera.kernel.peak * self.timing.tf
        threshold = max(6.0 * sigma, 0.5 * one_step)
        base = self.camera.baseline
        excess = Y - base if np.ndim(base) else Y  # a scalar background comes off the max
        brightest = np.fmax.reduce(excess, axis=None)  # NaN pixels ignored (NaN only if all are)
        return bool(brightest - (0.0 if np.ndim(base) else base) > threshold)

    # validation ------------------------------------------------------------------------------
    def _image(self, image) -> np.ndarray:
        Y = np.asarray(image)
        if Y.dtype.kind not in "fiu" or Y.dtype == bool:
            raise InvalidInputError(f"image must be a real numeric array, got dtype {Y.dtype}")
        if Y.shape != self.camera.shape:
            raise ValueError(f"image must have shape {self.camera.shape}, got {Y.shape}")
        return Y.astype(float)

    def _inputs(self, inputs) -> np.ndarray:
        u = _float_array("inputs", inputs)
        N = self.timing.frame_steps
        if u.ndim == 1 and self.axes == 1:
            u = u[:, None]
        if u.shape != (N, self.axes):
            raise ValueError(
                f"inputs must have shape (N, axes) = ({N}, {self.axes}) for one frame period, "
                f"got {u.shape}"
            )
        if not np.all(np.isfinite(u)):
            raise ValueError("inputs must be finite (got NaN or inf)")
        return u

    def _state(self, name: str, x) -> np.ndarray:
        v = _float_array(name, x).reshape(-1)
        if v.shape != (self.nx,):
            raise ValueError(f"{name} must have shape ({self.nx},), got {np.shape(x)}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
        return v

    def _cov(self, name: str, P) -> np.ndarray:
        M = _float_array(name, P)
        if M.shape != (self.nx, self.nx) or not np.all(np.isfinite(M)):
            raise ValueError(f"{name} must be a finite ({self.nx}, {self.nx}) matrix, got {M.shape}")
        scale = max(float(np.abs(M).max()), 1e-300)
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError(f"{name} must be symmetric, got {M.tolist()}")
        if np.linalg.eigvalsh(0.5 * (M + M.T)).min() < -1e-9 * scale:
            raise ValueError(f"{name} must be positive semi-definite, got {M.tolist()}")
        return 0.5 * (M + M.T)


def _float_array(name: str, value) -> np.ndarray:
    """``value`` as a float array, or a TypeError naming ``name``."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {value!r}") from exc
