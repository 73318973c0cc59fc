"""A supervisor that keeps a loop from making the pointing worse than a lower mode does.

:class:`Supervisor` wraps any :class:`~estimators.control.policy.Policy` and walks a ladder
of modes, the wrapped loop's own first::

    full -> no_feedforward -> reduced -> zero

``full`` is the wrapped policy as it is; ``no_feedforward`` (offered where the policy
cancels an estimated disturbance: an LQR on an estimator with a
:class:`~estimators.DisturbanceModel`) hands it the observation with the disturbance
states zeroed, so ``u = -K x`` without ``- G w_hat``; ``reduced`` scales its action by
``gain_scale`` (and keeps the feedforward off); ``zero`` holds the actuator at zero (the
mirror rings as without control, the reference every loop must beat).

The evidence, once per frame, needs no model: the streak's moments give the pointing
over the exposure (:func:`exposure_error`),

    e_j^2 = sum_a (mu_a - r_a)^2 + max(s_a^2 - k_a^2, 0)

(``mu_a`` the streak's mean along axis ``a``, ``s_a^2`` its variance, ``k_a^2`` the
kernel's, ``r_a`` the reference): the RMS pointing error over the exposure, with the
background taken robustly from the frame (its median and MAD, then a line through the
streak's flanks, so read noise, an offset or a ramp of stray light do not bias it; the
streak is the run of light nearest the last frame's whose light matches the spot's flux
over an exposure, so a stray blob of other brightness is left out, even where the streak
passes it). Beside it the wrapped estimator's misfit (IBE: ``chi_square / expected_chi_square``;
moment EKF: ``nis / M``; a re-initialization counts as a misfit) says whether the model
still explains the frames, and the plant alone gives a counterfactual: had the actuator
been held at zero from the start, the (linear) world would have shown ``y_0 = y - y_u``,
``y_u`` the nominal plant's response to the inputs applied so far (``x_u(k + 1) = A x_u(k)
+ B u(k)``, ``y_u = C x_u + D u``). The frame gives ``y_0``'s mean over the exposure
exactly and its spread to within the unknown order of the path, so

    e_0,j^2 >= sum_a (mu_a - mean(y_u,a) - r_a)^2 + (s_a - std(y_u,a))^2

(``s_a^2 = max(s_a^2 - k_a^2, 0)`` the path's variance): the *floor*, a lower bound on
what no control would have shown on frame ``j``, whatever the disturbance.

The rules, each frame (a frame counts for the mode that held over its whole exposure, the
frames before the wrapped loop first acts, its trust gate's start-up, for ``zero``; a
mode's *level* is the median of its last ``window`` frames, a trial's the geometric mean of
its frames):

0. ``floor``: a mode whose RMS error over its last ``window`` frames is at most ``floor``
   times the RMS of their floors is not worse than no control: it is never stepped down
   from (rules 2-4); rules 2 and 4, whose trials cost the loop a transient each way, need
   the error above ``worse`` times the floor.
1. ``danger``: no light on the sensor, or the streak reaches ``danger`` of the room from
   the reference to the sensor's edge, or the estimate the loop is about to act on
   disagrees with the frame (its pointing ``C x_hat`` beyond two of the path's standard
   deviations and ``mismatch`` spot radii from the streak's mean: a loop on a wrong
   estimate drives the spot off the sensor within a frame period): ``zero`` at once, and
   no trial up while the estimate disagreed with any of the last ``trial`` frames; and at
   every fast step, for a loop on an estimator's state, an estimate whose pointing lies
   beyond ``danger`` of the room: ``zero`` at that step (a full-scale input moves the spot
   most of the room within one frame period: the next frame would come too late).
2. ``growth``: the error grew every frame over the last ``growth_frames`` frames, by
   ``growth`` a frame on average, and is large (as in 4): a trial of ``zero``, judged
   against what the loop would have reached had it gone on growing.
3. ``worse``: the mode's level is large (as in 4) and exceeds ``worse`` times the level a
   lower mode had in the last ``memory`` frames: down to the best of them.
4. ``trial down``: the level is above ``suspect`` spot radii and above ``zero_share`` of the
   open loop's last level while the misfit (mean over ``window`` frames) is above
   ``max_misfit`` (a loop that reports no misfit: above ``blind_suspect`` spot radii):
   ``zero`` for ``trial`` frames (once the open loop's level is known, the next mode down);
   the loop stays down if it was ``worse`` times the trial's error, else it resumes and is
   not tried again for ``memory`` frames.
5. ``trial up``: after ``hold`` frames below the top, the next mode up is tried for
   ``trial`` frames and kept where its error is at most the lower one's or at most
   ``floor`` times its frames' floors (a loop that the frames cannot tell from no control
   is not worth the transients of its trials); a failed try doubles the hold (up to
   ``max_hold``).

A loop whose model holds (its misfit near 1 and its error below ``suspect``) is never
touched: the supervisor costs it nothing; leaving ``zero`` resets the wrapped policy's
memory (its integrators and anti-windup state), so a loop resumes without a kick.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import gymnasium as gym
import numpy as np

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.moments import kernel_moment_function
from blur_env.plant import discretize, stack_axes
from blur_env.rendering import render
from blur_env.validation import check_fields, count_rule, real_rule

from .policy import Policy

__all__ = ["MODES", "Supervisor", "SupervisorSettings", "exposure_error", "streak_profile_moments"]

#: the ladder, top first (a policy without a disturbance feedforward skips ``no_feedforward``)
MODES = ("full", "no_feedforward", "reduced", "zero")
_MAD_TO_STD = 1.4826  # the MAD of a normal sample over its standard deviation
_BACKGROUND_PASSES = 4  # refits of the profile's background line without the light above it
#: a run of light is taken for the streak only within this factor of the spot's expected
#: light (a world 50 % brighter or a streak partly off the sensor still passes; a stray blob
#: of 2.7 times the light does not)
LIGHT_RATIO = 2.5


@dataclass(frozen=True)
class SupervisorSettings:
    """The supervisor's rules (module docstring), all checked at construction.

    Args:
        window: frames whose median is a mode's level, and over which the misfit is averaged.
        worse: the factor by which a mode's error must exceed a lower one's to be left.
        growth: the frame-over-frame growth factor that marks a loop amplifying.
        growth_frames: how many frames in a row the error must grow so.
        suspect: the error, in spot radii (the env's ``reward_scale``), above which a loop
            whose model misfits its frames is tried against a lower mode.
        blind_suspect: the same for a loop that reports no misfit (MBE1, a loop without an
            estimator): its error alone must be this many spot radii.
        max_misfit: the mean misfit (chi-square over its expectation) above which the model
            no longer explains the frames.
        danger: the share of the room from the reference to the sensor's edge that the
            streak may reach before the loop is opened at once.
        trial: frames a trial mode is held before it is judged.
        hold: frames below the top before the next mode up is tried.
        max_hold: the longest hold (a failed try doubles it).
        memory: frames after which a mode's measured level is forgotten.
        zero_share: a trial down needs the error above this share of the open loop's last
            measured level, where one was measured (in (0, 1)).
        gain_scale: the action's factor in the ``reduced`` mode (in (0, 1)).
        threshold: the streak's detection threshold in robust noise sigmas of the profile.
        floor: a mode is never stepped down from while its error over its last ``window``
            frames is at most ``floor`` times the open loop's counterfactual floor over the
            same frames (rule 0 of the module docstring; >= 1).
        mismatch: the spot radii by which the estimated pointing may lie beyond the
            frame's streak before the estimate is taken to disagree with the frame (rule 1).

    Raises:
        InvalidInputError: a field that is not a number (an integer where one is asked).
        InvalidValueError: a field out of range (the error's ``field`` names it).
    """

    window: int = 3
    worse: float = 1.5
    growth: float = 1.5
    growth_frames: int = 3
    suspect: float = 1.0
    blind_suspect: float = 4.0
    max_misfit: float = 1.5
    danger: float = 0.75
    trial: int = 2
    hold: int = 4
    max_hold: int = 16
    memory: int = 10
    zero_share: float = 0.5
    gain_scale: float = 0.5
    threshold: float = 5.0
    floor: float = 1.1
    mismatch: float = 4.0

    def __post_init__(self) -> None:
        positive, share = real_rule(positive=True), real_rule(positive=True, below=1.0)
        check_fields(self, {
            "window": count_rule(1), "worse": real_rule(above=1.0), "growth": real_rule(above=1.0),
            "growth_frames": count_rule(1), "suspect": positive, "blind_suspect": positive, "max_misfit": positive,
            "danger": share, "trial": count_rule(1), "hold": count_rule(1), "max_hold": count_rule(1),
            "memory": count_rule(1), "zero_share": share, "gain_scale": share, "threshold": positive,
            "floor": real_rule(low=1.0), "mismatch": positive,
        })
        if self.max_hold < self.hold:
            raise InvalidValueError(f"SupervisorSettings.max_hold must be >= hold ({self.hold}), got {self.max_hold!r}",
                                    "SupervisorSettings.max_hold")

    def to_dict(self) -> dict:
        """The settings as a plain dict (for a manifest)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def streak_profile_moments(profile: np.ndarray, threshold: float, margin: float,
                           near: float | None = None, light: float | None = None) -> tuple | None:
    """The light's mean and variance along a 1-D profile, its background removed robustly.

    Light is what stands ``threshold`` noise sigmas above a line fitted to the profile's
    dark pixels (refitted without what stood above it, a few times: an offset or a ramp
    of stray light is no light), the noise sigma from the median of the profile's first
    differences (``1.4826 / sqrt 2`` of it: the streak and the background's slope hardly
    move it); gaps shorter than ``margin`` are joined; the streak is
    the run nearest ``near`` (the last frame's streak: a static stray blob elsewhere is left
    out), or the one with the most light; with ``light`` (the streak's expected light: the
    spot's flux over the exposure, whatever its path) only among the runs whose light above
    the line lies within a factor :data:`LIGHT_RATIO` of it, where one does (a stray blob of
    other brightness is never taken for the streak, even where the streak passes near it).
    Its window, widened by ``margin`` each side, is measured after subtracting the line
    through the medians of the two flanks of width ``margin`` (a constant where only one
    flank lies on the sensor), so an offset or a ramp of stray light does not bias the
    moments:

        mu = sum_i x_i p_i / sum_i p_i,    s^2 = sum_i (x_i - mu)^2 p_i / sum_i p_i

    Args:
        profile: the light per pixel along one axis (L,).
        threshold: the detection threshold in sigmas.
        margin: the streak window's widening and the flanks' width, in pixels.
        near: where the streak is expected, in pixel coordinates (None: anywhere).
        light: the streak's expected light in counts (None: any).

    Returns:
        ``(mu, s2, light)`` in pixel coordinates, or None when no pixel holds light.
    """
    p = np.asarray(profile, float)
    L = p.size
    p = np.where(np.isfinite(p), p, np.nanmedian(p) if np.isfinite(p).any() else 0.0)
    noise = max(_MAD_TO_STD * float(np.median(np.abs(np.diff(p)))) / np.sqrt(2.0), 1e-12) if L > 1 else 1e-12
    xs = np.arange(L, dtype=float)
    dark = np.ones(L, dtype=bool)
    for _ in range(_BACKGROUND_PASSES):
        coef = np.polyfit(xs[dark], p[dark], 1) if dark.sum() >= 2 else (0.0, float(np.median(p)))
        above = p - (coef[0] * xs + coef[1]) > threshold * noise
        if not (~above).sum() >= 2 or np.array_equal(dark, ~above):
            break
        dark = ~above
    if not above.any():
        return None
    idx = np.flatnonzero(above)
    gap = max(int(np.ceil(margin)), 1)
    breaks = np.flatnonzero(np.diff(idx) > gap)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    if light is not None and starts.size > 1:
        excess = np.concatenate([[0.0], np.cumsum(p - (coef[0] * xs + coef[1]))])
        runs = excess[ends + 1] - excess[starts]
        fits = (runs > light / LIGHT_RATIO) & (runs < light * LIGHT_RATIO)
        if fits.any() and not fits.all():
            starts, ends = starts[fits], ends[fits]
    if near is None:
        cum = np.concatenate([[0.0], np.cumsum(p - np.median(p))])
        best = int(np.argmax(cum[ends + 1] - cum[starts]))
    else:  # the run nearest the expected place (zero distance inside it)
        best = int(np.argmin(np.maximum(starts - near, 0) + np.maximum(near - ends, 0)))
    m = max(int(np.ceil(margin)), 1)
    lo, hi = max(int(starts[best]) - m, 0), min(int(ends[best]) + m, L - 1)
    left, right = p[max(lo - m, 0):lo], p[hi + 1:min(hi + 1 + m, L)]
    x = np.arange(lo, hi + 1, dtype=float)
    if left.size and right.size:
        xl, xr = (max(lo - m, 0) + lo - 1) / 2.0, (hi + 1 + min(hi + 1 + m, L) - 1) / 2.0
        bl, br = float(np.median(left)), float(np.median(right))
        background = bl + (br - bl) * (x - xl) / (xr - xl)
    else:
        flank = left if left.size else right if right.size else p
        background = np.full_like(x, float(np.median(flank)))
    w = p[lo:hi + 1] - background
    light = float(w.sum())
    if not light > 0:
        return None
    mu = float(w @ x) / light
    s2 = float(w @ (x - mu) ** 2) / light
    return mu, s2, light


def exposure_error(image: np.ndarray, center: np.ndarray, reference: np.ndarray, kernel_var: np.ndarray,
                   threshold: float = 5.0, near: np.ndarray | None = None,
                   light: float | None = None) -> tuple | None:
    """The RMS pointing error over a frame's exposure from the streak's moments (no model).

    Per axis the streak's profile (the frame summed over the other axis) gives the mean
    ``mu_a`` and variance ``s_a^2`` of the light (:func:`streak_profile_moments`); the
    path's spread is the light's less the kernel's, so

        e^2 = sum_a (mu_a - c_a - r_a)^2 + max(s_a^2 - k_a^2, 0)

    and the streak's reach ``max_a |mu_a - c_a - r_a| + sqrt(2 max(s_a^2 - k_a^2, 0))``
    (a tone's peak is sqrt(2) of its RMS).

    Args:
        image: the frame (H, W).
        center: the kernel's centre per axis, ``(eta_x0[, eta_y0])`` in px.
        reference: the reference per axis (px from the centre).
        kernel_var: the kernel's variance per axis as the camera samples it (px^2).
        threshold: the detection threshold in robust sigmas.
        near: where the streak is expected per axis, px from the centre (None: the light
            with the most counts is the streak).
        light: the streak's expected light in counts (:func:`streak_profile_moments`).

    Returns:
        ``(e, reach, mu, spread)`` in px (``mu`` the streak's mean per axis, px from the
        centre; ``spread`` the path's standard deviation per axis, the square root of
        ``max(s_a^2 - k_a^2, 0)``), or None for a frame without light.
    """
    Y = np.asarray(image, float)
    axes = len(center)
    e2, reach, means, spreads = 0.0, 0.0, np.zeros(axes), np.zeros(axes)
    for a in range(axes):
        profile = np.nansum(Y, axis=0 if a == 0 else 1)
        margin = 3.0 * float(np.sqrt(kernel_var[a]))
        hint = None if near is None else float(near[a]) + float(center[a])
        got = streak_profile_moments(profile, threshold, margin, hint, light)
        if got is None:
            return None
        mu, s2, _ = got
        means[a] = mu - float(center[a])
        offset = means[a] - float(reference[a])
        spread = max(s2 - float(kernel_var[a]), 0.0)
        spreads[a] = np.sqrt(spread)
        e2 += offset * offset + spread
        reach = max(reach, abs(offset) + float(np.sqrt(2.0 * spread)))
    return float(np.sqrt(e2)), reach, means, spreads


class _FrameTap(gym.Wrapper):
    """Passes everything through; hands the supervisor each frame as the env delivers it
    (under the wrapped policy's own wrapper, which replaces the observation) and writes its
    mode into ``info["supervisor"]``."""

    def __init__(self, env: gym.Env, supervisor: Supervisor):
        super().__init__(env)
        self._supervisor = supervisor

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._supervisor._start()
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        sup = self._supervisor
        sup._advance(np.asarray(info["input"], float), int(info["step"]))
        sup._next_step = int(info["step"])
        if info["frame_ready"]:
            sup._pending = (int(info["frame_index"]), np.asarray(obs["image"]).copy())
        return obs, reward, terminated, truncated, self._info(info)

    def _info(self, info: dict) -> dict:
        info["supervisor"] = {"mode": self._supervisor.mode, "reason": self._supervisor.reason}
        return info


def _misfit(estimator) -> float | None:
    """The last update's misfit, chi-square over its expectation (None: none reported)."""
    if estimator is None or getattr(estimator, "frame", -1) < 0:
        return None
    d = estimator.diagnostics
    if d.reinitialized:
        return np.inf
    if d.chi_square is not None and d.expected_chi_square:
        return float(d.chi_square / d.expected_chi_square)
    nis = getattr(d, "nis", None)
    if nis is not None and d.moment_residual is not None and len(d.moment_residual):
        return float(nis) / len(d.moment_residual)
    return None


class Supervisor(Policy):
    """A mode ladder over a wrapped policy that backs off when the frames say it hurts
    (module docstring).

    Args:
        policy: the loop to supervise (any :class:`~estimators.control.policy.Policy`; its
            ``estimator``, where it has one, gives the misfit).
        env: the env (for the camera's kernel, the reference, the sensor and the spot radius).
        settings: the rules (:class:`SupervisorSettings`).
        feedforward: whether the ladder has the ``no_feedforward`` mode (None: where the
            policy's estimator has a disturbance model and the policy reads it).
        name: the name in tables (default: the wrapped policy's).

    Attributes:
        mode: the mode in force (a name of :data:`MODES`).
        reason: why it was entered (``"start"`` at first).
        history: one dict per frame: ``frame``, ``error_px`` (None: no light), ``misfit``,
            ``mode`` (after the frame's decision) and ``reason``.
        ladder: the modes this policy has, top first.

    Raises:
        InvalidInputError: ``policy`` not a Policy, ``settings`` not SupervisorSettings,
            ``feedforward`` not a bool or None.
    """

    def __init__(self, policy: Policy, env: gym.Env, settings: SupervisorSettings | None = None, *,
                 feedforward: bool | None = None, name: str | None = None):
        if not isinstance(policy, Policy):
            raise InvalidInputError(f"policy must be a Policy, got {policy!r}", "policy")
        settings = SupervisorSettings() if settings is None else settings
        if not isinstance(settings, SupervisorSettings):
            raise InvalidInputError(f"settings must be SupervisorSettings or None, got {settings!r}", "settings")
        est = getattr(policy, "estimator", None)
        if feedforward is None:
            feedforward = (est is not None and getattr(est, "disturbance_model", None) is not None
                           and getattr(policy, "_h", None) is not None)
        if not isinstance(feedforward, (bool, np.bool_)):
            raise InvalidInputError(f"feedforward must be True, False or None, got {feedforward!r}", "feedforward")
        self.policy, self.settings = policy, settings
        self.name = getattr(policy, "name", "policy") if name is None else name
        self.estimator = est
        self.ladder = tuple(m for m in MODES if feedforward or m != "no_feedforward")
        base = env.unwrapped
        cam = base.camera
        self.axes = base.axes
        H, W = cam.shape
        kmom = kernel_moment_function(cam.kernel, cam.mode, "center", 0.0 if H == 1 else None)
        kvar = [kmom(2, 0) - kmom(1, 0) ** 2, kmom(0, 2) - kmom(0, 1) ** 2]
        self._kernel_var = np.array(kvar[: self.axes], float)
        self._center = np.asarray(cam.kernel.center, float)[: self.axes]
        self._reference = np.broadcast_to(np.asarray(base.reference, float), (self.axes,)).copy()
        edges = np.array([W - 1.0, H - 1.0])[: self.axes]
        target = self._center + self._reference
        self._room = float(np.min(np.minimum(target, edges - target)))
        self._radius = float(base.reward_scale)
        self._timing = base.timing
        # the streak's light: the spot's flux over an exposure, wherever its path runs
        E = base.timing.exposure_steps
        at = np.broadcast_to(np.asarray(cam.kernel.center, float), (E, 2)).copy()
        at[:, : self.axes] += self._reference
        self._light = float(np.sum(render(at, cam.kernel, cam.shape, base.timing.tf, mode=cam.mode)))
        # the nominal plant at the fast rate: the response to the inputs applied so far
        plant = stack_axes([discretize(p, base.timing.tf) for p in base.plants])
        self._plant = tuple(np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D))
        # the estimated pointing C x_hat of a loop on an estimator's state (its observation)
        self._C = None if est is None else self._plant[2]
        self._n_actions = self.axes
        self._start()

    # --- the policy interface ------------------------------------------------------------
    def wrap(self, env: gym.Env) -> gym.Env:
        """The wrapped policy's env over a tap that hands this supervisor the frames."""
        return self.policy.wrap(_FrameTap(env, self))

    def reset(self) -> None:
        """Forget the episode: back to the top mode, the wrapped policy reset too."""
        self.policy.reset()
        self._start()

    def act(self, obs) -> np.ndarray:
        if self._pending is not None:
            j, image = self._pending
            self._pending = None
            self._on_frame(j, image, obs)
        mode = self.mode
        # until the wrapped loop first acts (its trust gate's start-up frames) the frames
        # show the open loop: they count for zero; later gate openings are the loop's own
        if mode != "zero" and not self._acted:
            self._acted = bool(getattr(self.policy, "trusted", lambda: True)())
        applied = mode if self._acted else "zero"
        if applied != self._applied:
            self._applied, self._changed_at = applied, self._next_step
        if mode == "zero":
            return np.zeros(self._n_actions)
        if self._C is not None and self._estimate_away(obs):
            # the loop would act on an estimate that puts the spot beyond what the frames
            # allow: open it now, not a frame period later (a full-scale input moves the spot
            # most of the room within one)
            self._go("zero", "danger: the estimate leaves the room", self._frames_seen - 1)
            self._hold = self.settings.hold
            self._trial = None
            self._applied, self._changed_at = "zero", self._next_step
            return np.zeros(self._n_actions)
        if mode != "full" and isinstance(obs, dict) and "no_feedforward" in self.ladder:
            obs = {**obs, "disturbance": np.zeros_like(np.asarray(obs["disturbance"]))}
        u = np.asarray(self.policy.act(obs), float)
        return u * self.settings.gain_scale if mode == "reduced" else u

    def _pointing(self, obs) -> np.ndarray | None:
        """The estimated pointing ``C x_hat`` per axis (px) of an estimator loop's observation
        (None: not a plant state)."""
        x = np.asarray(obs["plant"] if isinstance(obs, dict) else obs, float)
        return self._C @ x if x.shape == (self._C.shape[1],) else None

    def _estimate_away(self, obs) -> bool:
        """Whether the estimated pointing ``C x_hat`` is beyond ``danger`` of the room."""
        y = self._pointing(obs)
        return y is not None and bool(np.max(np.abs(y - self._reference)) > self.settings.danger * self._room)

    def _agrees(self, obs, got) -> bool | None:
        """Whether the estimate the loop is about to act on agrees with the frame: per axis
        ``|C x_hat - mu_a| <= 2 s_a + mismatch r`` (the path's end lies within two of its
        standard deviations of its mean: a ramp's within sqrt 3, a tone's within sqrt 2;
        ``r`` the spot radius). None: no estimate, or one the loop does not act on (its
        trust gate holds it)."""
        if self._C is None or obs is None or not bool(getattr(self.policy, "trusted", lambda: True)()):
            return None
        y = self._pointing(obs)
        if y is None:
            return None
        slack = 2.0 * got[3] + self.settings.mismatch * self._radius
        return bool(np.all(np.abs(y - got[2]) <= slack))

    def _advance(self, u: np.ndarray, step: int) -> None:
        """The nominal plant's response to the inputs applied so far, ``y_u(k) = C x_u(k) +
        D u(k)``, ``x_u(k + 1) = A x_u(k) + B u(k)`` from ``x_u(0) = 0``, one row per fast
        step up to ``step`` (an action held over ``control_steps`` fast steps)."""
        A, B, C, D = self._plant
        u = u.reshape(-1)[: B.shape[1]]
        for _ in range(step - self._next_step):
            self._forced.append(C @ self._xu + D @ u)
            self._xu = A @ self._xu + B @ u

    def _zero_floor(self, j: int, got) -> float | None:
        """A lower bound on the open loop's RMS error over frame ``j``'s exposure.

        Had the actuator been held at zero from the start, the world (linear, near the
        nominal plant) would have shown ``y_0(k) = y(k) - y_u(k)`` (:meth:`_advance`). Over
        the exposure ``y_0``'s mean is the streak's less ``y_u``'s, and its standard deviation
        at least ``|s_a - std(y_u)|`` (the triangle inequality; the streak does not tell the
        path's order), so

            e_0^2 >= sum_a (mu_a - mean(y_u,a) - r_a)^2 + (s_a - std(y_u,a))^2

        None: the exposure's inputs are not all known.
        """
        k0, E = self._timing.frame_start(j), self._timing.exposure_steps
        if len(self._forced) < k0 + E:
            return None
        yu = np.array(self._forced[k0:k0 + E])[:, : self.axes]
        offset = got[2] - yu.mean(axis=0) - self._reference
        spread = got[3] - yu.std(axis=0)
        return float(np.sqrt(np.sum(offset**2 + spread**2)))

    # --- the ladder ----------------------------------------------------------------------
    def _start(self) -> None:
        self.mode, self.reason = self.ladder[0], "start"
        self.history: list[dict] = []
        self._records: dict[str, list[tuple[int, float]]] = {m: [] for m in self.ladder}
        self._misfits: list[float | None] = []
        self._entered = {m: -1 for m in self.ladder}
        self._entered[self.mode] = 0
        self._trial = None  # (from mode, to mode, the frame from which it is judged, from's level)
        self._vetted = -10**9  # the frame a trial down last cleared the loop
        self._hold = self.settings.hold
        self._pending = None
        self._frames_seen = 0
        self._near = self._reference.copy()
        self._next_step = 0
        self._xu = np.zeros(self._plant[0].shape[0])
        self._forced: list[np.ndarray] = []
        self._floors: dict[int, float] = {}
        self._consistent: list[bool | None] = []
        self._acted = False
        self._applied, self._changed_at = "zero", 0

    def _go(self, mode: str, reason: str, j: int) -> None:
        if mode == self.mode:
            return
        if self.mode == "zero":
            self.policy.reset()  # leaving the open loop: the policy's memory of it is stale
        self.mode, self.reason = mode, reason
        self._entered[mode] = j + 1

    def _level(self, mode: str, j: int, since: int | None = None) -> float | None:
        """The median error of ``mode``'s last ``window`` frames (since ``since`` if given,
        else within ``memory`` frames of ``j``)."""
        s = self.settings
        first = (j - s.memory) if since is None else since
        vals = [e for f, e in self._records[mode] if f >= first]
        if since is not None and len(vals) < s.window:
            return None
        return float(np.median(vals[-s.window:])) if vals else None

    def _on_frame(self, j: int, image: np.ndarray, obs=None) -> None:
        s = self.settings
        self._frames_seen = j + 1
        got = exposure_error(image, self._center, self._reference, self._kernel_var, s.threshold, self._near,
                             self._light)
        # the next frame's streak is looked for near this one's (the reference at first)
        self._near = self._reference.copy() if got is None else got[2]
        floor = None if got is None else self._zero_floor(j, got)
        self.observe(j, got, _misfit(self.estimator), self._applied,
                     clean=self._changed_at <= self._timing.frame_start(j), floor=floor,
                     consistent=None if got is None else self._agrees(obs, got))

    def observe(self, frame: int, measured: tuple[float, float] | None, misfit: float | None, mode: str, *,
                clean: bool = True, floor: float | None = None, consistent: bool | None = None) -> str:
        """Take one frame's evidence and decide the mode (the rules of the module docstring).

        :meth:`act` calls it on each frame the env delivers, with :func:`exposure_error` of
        the frame; it is public so that a recording's frames (or constructed evidence) can be
        replayed through the rules.

        Args:
            frame: the frame's index.
            measured: ``(error, reach, ...)`` in px of :func:`exposure_error`, None: no light.
            misfit: the estimator's misfit on the frame (None: none reported).
            mode: the mode that acted over the frame's exposure (``"zero"`` where the
                wrapped policy held the actuator at zero itself, e.g. its trust gate).
            clean: whether that mode held over the whole exposure (else the error is not
                attributed to a mode).
            floor: the open loop's counterfactual floor on the frame (:meth:`_zero_floor`;
                None: unknown).
            consistent: whether the estimate the loop acts on agrees with the frame
                (:meth:`_agrees`; None: not asked).

        Returns:
            The mode in force from now on.

        Raises:
            InvalidValueError: ``mode`` not one of :attr:`ladder`.
        """
        if mode not in self.ladder:
            raise InvalidValueError(f"mode must be one of {self.ladder}, got {mode!r}", "mode")
        self._misfits.append(misfit)
        e = None if measured is None else float(measured[0])
        if e is not None and clean:
            self._records[mode].append((frame, e))
        if floor is not None:
            self._floors[frame] = float(floor)
        self._decide(frame, measured, mode if clean else None, consistent)
        self.history.append({"frame": frame, "error_px": e, "misfit": misfit, "mode": self.mode,
                             "reason": self.reason, "zero_floor": floor, "consistent": consistent})
        return self.mode

    def _decide(self, j: int, got, measured: str | None, consistent: bool | None = None) -> None:
        s = self.settings
        self._consistent.append(consistent)
        if got is None or got[1] > s.danger * self._room or consistent is False:
            self._trial = None
            self._hold = s.hold
            why = ("no light" if got is None else "near the sensor's edge" if got[1] > s.danger * self._room
                   else "the estimate disagrees with the frame")
            self._go("zero", f"danger: {why}", j)
            return
        if self._trial is not None:
            self._judge_trial(j)
            return
        rung = self.ladder.index(self.mode)
        if self.mode != "zero" and measured == self.mode and self._step_down(j, rung):
            return
        agreed = self._consistent[-s.trial:]
        if rung > 0 and j + 1 - self._entered[self.mode] >= self._hold and False not in agreed:
            # (an estimate that disagreed with any of the last ``trial`` frames is not tried)
            before = [e for _, e in self._records[self.mode]][-self.settings.window:]
            self._start_trial(self.ladder[rung - 1], "trial up", float(np.median(before)) if before else np.inf, j)

    def _amplifies(self, j: int) -> bool:
        s = self.settings
        recs = [e for f, e in self._records[self.mode] if f >= self._entered[self.mode]][-(s.growth_frames + 1):]
        if len(recs) < s.growth_frames + 1 or not self._large(recs[-1]) or not recs[0] > 0:
            return False
        # growing every frame, by growth a frame on average: (e_last / e_first)^(1/n) (a
        # noise-driven loop's frames rise and fall; an amplifying loop's rise each frame)
        rising = all(b > a for a, b in zip(recs[:-1], recs[1:]))
        return rising and (recs[-1] / recs[0]) ** (1.0 / s.growth_frames) >= s.growth

    def _large(self, error: float, radii: float | None = None) -> bool:
        """Whether an error is worth a trial: above ``radii`` (default ``suspect``) spot
        radii and above ``zero_share`` of the open loop's last measured level (where one
        was measured)."""
        s = self.settings
        if not error > (s.suspect if radii is None else radii) * self._radius:
            return False
        zero = [e for _, e in self._records["zero"]][-s.window:]
        return not zero or error > s.zero_share * float(np.median(zero))

    def _above_floor(self, factor: float, since: int | None = None) -> bool:
        """Whether the mode's last ``window`` frames (its frames from ``since`` on, if given)
        could be worse than the open loop's: their RMS error above ``factor`` times the RMS
        of the open loop's counterfactual floor over the same frames (True where a floor is
        unknown)."""
        s = self.settings
        recs = [(f, e) for f, e in self._records[self.mode] if f >= self._entered[self.mode]][-s.window:]
        if since is not None:
            recs = [(f, e) for f, e in self._records[self.mode] if f >= since]
        floors = [self._floors.get(f) for f, _ in recs]
        if not recs or None in floors:
            return True
        return float(np.sum(np.square([e for _, e in recs]))) > factor**2 * float(np.sum(np.square(floors)))

    def _step_down(self, j: int, rung: int) -> bool:
        s = self.settings
        if not self._above_floor(s.floor):
            # the frames bound what the open loop would have shown over them from below:
            # a loop at or under that floor is not worse than it, whatever the noise
            return False
        level = self._level(self.mode, j, since=self._entered[self.mode])
        # a trial costs the loop a transient each way: only where the floor leaves room for
        # the loop being ``worse`` than the open loop
        tries = self._above_floor(s.worse)
        if tries and self._amplifies(j):
            # against what the loop would reach by the trial's end if it went on growing
            self._start_trial("zero", "trial down: growth", self._records[self.mode][-1][1] * s.growth ** s.trial, j)
            return True
        if level is None:
            return False
        lower = {m: self._level(m, j) for m in self.ladder[rung + 1:]}
        lower = {m: v for m, v in lower.items() if v is not None}
        if lower and self._large(level):  # an error below suspect is fine whatever did better
            best = min(lower, key=lower.get)
            if level > s.worse * lower[best]:
                self._go(best, f"worse than {best}", j)
                return True
        misfit = self._misfit_high()
        radii = s.blind_suspect if misfit is None else s.suspect
        if tries and misfit is not False and self._large(level, radii) and j - self._vetted >= s.memory:
            # against the open loop first; once its level is known (and this mode is not
            # worse than it), against the next mode down
            target = "zero" if "zero" not in lower else self.ladder[rung + 1]
            self._start_trial(target, "trial down: misfit", level, j)
            return True
        return False

    def _start_trial(self, target: str, reason: str, source_level: float, j: int) -> None:
        self._trial = (self.mode, target, j + 1, source_level)
        self._go(target, reason, j)

    def _misfit_high(self) -> bool | None:
        """Whether the mean misfit of the last ``window`` frames is above ``max_misfit``
        (None: the loop reports none, the error alone decides, at ``blind_suspect``)."""
        recent = self._misfits[-self.settings.window:]
        known = [m for m in recent if m is not None]
        if not known:
            return None
        return float(np.mean(np.minimum(known, 1e6))) > self.settings.max_misfit

    def _judge_trial(self, j: int) -> None:
        s = self.settings
        source, target, since, source_level = self._trial
        vals = [e for f, e in self._records[target] if f >= since]
        if len(vals) < s.trial:
            return
        self._trial = None
        trial_level = float(np.exp(np.mean(np.log(np.maximum(vals, 1e-9)))))
        down = self.ladder.index(target) > self.ladder.index(source)
        if down:
            if source_level > s.worse * trial_level:
                self.reason = f"trial down: {source} {source_level:.3g} px against {trial_level:.3g}"
            else:
                self._vetted = j
                self._go(source, "trial down: the loop is not worse", j)
        elif trial_level > source_level and self._above_floor(s.floor, since):
            # a mode is given back only where its frames show it no worse than the mode below
            # or than the open loop's floor (a loop at zero's level is not worth the
            # transients of its trials)
            self._hold = min(2 * self._hold, s.max_hold)
            self._go(source, f"trial up: {target} {trial_level:.3g} px against {source_level:.3g}", j)
        else:
            self._hold = s.hold
            self.reason = f"trial up: {target} kept"

    def summary(self) -> dict:
        """The episode's modes: frames per mode (after each frame's decision) and the
        switches (``[(frame, mode, reason), ...]``)."""
        counts = {m: 0 for m in self.ladder}
        switches = []
        last = self.ladder[0]
        for h in self.history:
            counts[h["mode"]] += 1
            if h["mode"] != last:
                switches.append((h["frame"], h["mode"], h["reason"]))
                last = h["mode"]
        return {"frames": counts, "switches": switches}
