"""A supervisor that keeps a loop from making the pointing worse than a lower mode does.

:class:`Supervisor` wraps any :class:`~estimators.control.policy.Policy` and walks a ladder
of modes, the wrapped loop's own first::

    full -> no_feedforward -> reduced -> zero

``full`` is the wrapped policy as it is; ``no_feedforward`` (offered where the policy
cancels an estimated disturbance: an LQR on an estimator with a
:class:`~estimators.DisturbanceModel`) hands it the observation with the disturbance
states zeroed, so ``u = -K x`` without ``- G w_hat``; ``reduced`` scales its action by
``gain_scale`` (and keeps the feedforward off); ``zero`` gives the mirror back to no
control, the reference every loop must beat: it *unwinds* what the loop's own inputs still
do to the mirror, ``a = -K_u x_u`` (:func:`unwind_gain`: an LQR on the nominal plant's
response ``x_u`` to the inputs applied so far, below), so the pointing goes to what no
control shows, ``y -> y_0``, instead of ringing on with what the loop put in (the paper's
mirror is damped by 0.015; ``unwind=False``: the actuator held at zero), and holds exactly
zero where the loop's inputs left nothing.

The evidence, once per frame, needs no model: the streak's moments give the pointing
over the exposure (:func:`exposure_error`),

    e_j^2 = sum_a (mu_a - r_a)^2 + max(s_a^2 - k_a^2, 0)

(``mu_a`` the streak's mean along axis ``a``, ``s_a^2`` its variance, ``k_a^2`` the
kernel's, ``r_a`` the reference): the RMS pointing error over the exposure, with the
background taken robustly from the frame (its median and MAD, then a line through the
streak's flanks, so read noise, an offset or a ramp of stray light do not bias it; the
streak is the run of light nearest the last frame's whose light matches the spot's flux
over an exposure, so a stray blob of other brightness is left out, even where the streak
passes it; a glow of stray light under both is taken apart by a grey opening). A streak
whose light is not the spot's flux (learned from the clear frames, :class:`StreakTracker`:
stray light on it, or part of it off the sensor) is *unclear*: its error counts for no mode
and moves neither the flux nor the place the next streak is looked for. Beside it the
wrapped estimator's misfit (IBE: ``chi_square / expected_chi_square``;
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
   the reference to the sensor's edge on a frame worse than ``floor`` times its floor (a
   frame within it shows the disturbance's own reach, which no control shows as well), or
   the estimate the loop is about to act on
   disagrees with the frame (its pointing ``C x_hat`` beyond two of the path's standard
   deviations and ``mismatch`` spot radii from the streak's mean, and unless the
   estimator's model explains the frame, misfit at most ``max_misfit``, with a fitted path
   over the exposure of the streak's mean and spread within ``mismatch`` spot radii; an
   unclear streak's moments need not be the path's and judge no estimate whose model
   explains the frame: a loop
   on a wrong estimate drives the spot off the sensor within a frame period): ``zero`` at
   once, held for ``hold`` frames (``trial`` where the frame was within ``floor`` of its
   floor and its misfit at most ``max_misfit``: the loop had not made it), and no trial up
   while the estimate disagreed with any of the last ``trial`` frames; and at
   every fast step, for a loop on an estimator's state, ``zero`` at that step (a full-scale
   input moves the spot most of the room within one frame period: the next frame would come
   too late) where the estimate's pointing lies beyond ``danger`` of the room, or the
   open-loop pointing it implies, ``C x_hat - y_u``, beyond ``implied`` times the largest
   reach the open loop showed (on the frames under no input of the loop's) plus
   ``mismatch`` spot radii (until a frame under the loop's own action has confirmed the
   estimate, and again whenever its model misfits the latest frame or reports no misfit: a
   tone near the mirror's resonance rings up beyond what the first frames showed), or,
   until a frame under the loop's own action has confirmed it (clear, agreeing with its
   estimate, within ``floor`` of the floor) and while its model misfits the latest frame
   (or it reports no misfit), the loop's own response ``|y_u|``
   plus that reach exceeds ``danger`` of the room (a first estimate can take the streak the
   wrong way: a streak reads the same run either way); such a step's ``zero`` is held for
   one frame, not ``hold`` (the loop had not acted on that estimate, and the checks repeat
   at every step): the next frame that passes a trial up's guards tries the loop again.
   A danger of the estimate (it disagrees with the frame, or a step's check) says nothing
   of the mode: the first trial up after it goes back to the mode it opened, not one rung
   (rule 5); no light, or a streak near the edge, which the loop may have made, climb back
   a rung per trial.
2. ``growth``: the error grew every frame over the last ``growth_frames`` frames, by
   ``growth`` a frame on average, and is large (as in 4): a trial of ``zero``, judged
   against what the loop would have reached had it gone on growing.
3. ``worse``: the mode's level is large (as in 4) and exceeds ``worse`` times the level a
   lower mode had in the last ``memory`` frames, and, where both modes' frames have their
   floors, so does its error in units of them (``RMS(e) / RMS(f)`` over those frames): down
   to the best of them. (A lower mode's level was measured on other frames, under another
   stretch of the disturbance: a band-limited noise's envelope changes within a few frames;
   the floor is loose under the loop's own response: each alone backs off loops that are no
   worse than the lower mode.) ``drift``: the
   CUSUM ``S <- max(0, S + ln(e_j / (floor f_j)))`` of the mode's frames against their
   floors ``f_j`` exceeds ``drift`` (a loop a little worse than the open loop frame after
   frame): a trial of ``zero``, which it stays in unless the loop was within ``floor`` of it.
4. ``trial down``: the level is above ``suspect`` spot radii and above ``zero_share`` of the
   open loop's last level while the misfit (mean over ``window`` frames) is above
   ``max_misfit`` (a loop that reports no misfit: above ``blind_suspect`` spot radii):
   ``zero`` for ``trial`` frames (once the open loop's level is known, the next mode down);
   the loop stays down if it was ``worse`` times the trial's error, else it resumes and is
   not tried again for ``memory`` frames (``window`` frames where it was within ``worse``
   of the trial's error: two frames under another stretch of the disturbance are weak
   evidence either way).
5. ``trial up``: after ``hold`` frames below the top, the next mode up (after a danger
   of the estimate, the mode it opened: rule 1) is tried for
   ``trial`` frames and kept where its error is at most the lower one's or at most
   ``floor`` times its frames' floors (a loop that the frames cannot tell from no control
   is not worth the transients of its trials); a failed try doubles the hold (up to
   ``max_hold``), a kept one tries the next mode up after ``trial`` frames; a trial is
   given back at once, the hold doubled, on a frame under it whose misfit exceeds
   ``resume_misfit`` or whose error, large, exceeds ``worse^2`` times the lower mode's level
   (a trial that ruins one frame need not ruin the next). No trial up
   starts while any of the last ``trial`` frames was unclear or the mean misfit of the
   last ``window`` frames is above ``resume_misfit`` (a model that does not explain the
   frames gives an estimate no loop should be handed back).

A loop whose model holds (its misfit near 1 and its error below ``suspect``) is never
touched: the supervisor costs it nothing; leaving ``zero`` resets the wrapped policy's
memory (its integrators and anti-windup state), so a loop resumes without a kick.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import gymnasium as gym
import numpy as np
from scipy.linalg import solve_discrete_are
from scipy.ndimage import grey_opening, median_filter

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.moments import kernel_moment_function
from blur_env.plant import discretize, stack_axes
from blur_env.rendering import render
from blur_env.validation import check_fields, count_rule, flag, real_rule

from .policy import Policy

__all__ = ["MODES", "StreakTracker", "Supervisor", "SupervisorSettings", "exposure_error", "streak_profile_moments",
           "unwind_gain"]

#: the ladder, top first (a policy without a disturbance feedforward skips ``no_feedforward``)
MODES = ("full", "no_feedforward", "reduced", "zero")
_MAD_TO_STD = 1.4826  # the MAD of a normal sample over its standard deviation
_BACKGROUND_PASSES = 4  # refits of the profile's background line without the light above it
#: the width, in streak margins (3 kernel sigmas), of the opening that takes a wide hump of
#: stray light for background (:func:`streak_profile_moments`): 360 px on the paper's camera,
#: wider than an open loop's streak
_OPENING = 8.0
#: a run of light is taken for the streak only within this factor of the spot's expected
#: light (a world 50 % brighter or a streak partly off the sensor still passes; a stray blob
#: of 2.7 times the light does not)
LIGHT_RATIO = 2.5
#: a streak whose light is outside this factor of the spot's flux (learned from the clear
#: frames, the median of the last _FLUX_FRAMES) is unclear: stray light merged with it or
#: part of it off the sensor (a blob of the streak's light on it doubles it)
FLUX_BAND = 1.6
_FLUX_FRAMES = 10
#: the unwinding LQR's weight of the normalized action against the pointing in units of the
#: room (:func:`unwind_gain`)
UNWIND_WEIGHT = 0.2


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
        unwind: whether the ``zero`` mode takes back what the loop's own inputs still do
            to the mirror (``a = -K x_u``, the module docstring's unwinding) rather than
            hold the actuator at zero while the mirror rings on with them.
        resume_misfit: a trial up needs the mean misfit of the last ``window`` frames at
            most this (a model that does not explain the frames gives an estimate no loop
            should be handed back; a loop that reports no misfit is not held by it).
        implied: at every fast step, an estimate whose implied open-loop pointing
            ``C x_hat - y_u`` lies beyond this factor of the largest reach the open loop
            showed on its frames (plus ``mismatch`` spot radii) opens the loop at once
            (rule 1; >= 1).
        drift: the CUSUM of ``ln(e_j / (floor f_j))`` over the mode's frames (``f_j`` the
            open loop's floor) above which the mode is tried against ``zero`` and left unless
            it was within ``floor`` of it (rule 3b: a slow drift away).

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
    unwind: bool = True
    resume_misfit: float = 3.0
    implied: float = 3.0
    drift: float = 1.5

    def __post_init__(self) -> None:
        positive, share = real_rule(positive=True), real_rule(positive=True, below=1.0)
        check_fields(self, {
            "window": count_rule(1), "worse": real_rule(above=1.0), "growth": real_rule(above=1.0),
            "growth_frames": count_rule(1), "suspect": positive, "blind_suspect": positive, "max_misfit": positive,
            "danger": share, "trial": count_rule(1), "hold": count_rule(1), "max_hold": count_rule(1),
            "memory": count_rule(1), "zero_share": share, "gain_scale": share, "threshold": positive,
            "floor": real_rule(low=1.0), "mismatch": positive, "unwind": flag,
            "resume_misfit": positive, "implied": real_rule(low=1.0), "drift": positive,
        })
        if self.max_hold < self.hold:
            raise InvalidValueError(f"SupervisorSettings.max_hold must be >= hold ({self.hold}), got {self.max_hold!r}",
                                    "SupervisorSettings.max_hold")

    def to_dict(self) -> dict:
        """The settings as a plain dict (for a manifest)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def streak_profile_moments(profile: np.ndarray, threshold: float, margin: float,
                           near: float | None = None, light: float | None = None, *,
                           opening: bool = False) -> tuple | None:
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
        opening: whether a hump of light wider than ``_OPENING`` margins (a glow of stray
            light) is taken for background before the runs are found (its grey opening):
            it takes a streak apart from a glow under it, but eats the middle of a streak
            wider than that (:func:`exposure_error` asks for it only where the plain
            search finds no run of the spot's light).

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
    excess = p - (coef[0] * xs + coef[1])
    if opening:
        # a hump of stray light wider than any streak (a glow) is background too: the
        # opening (a grey erosion, then a dilation) over _OPENING margins of the residual,
        # after a short median against the noise's extremes, keeps what is wider than the
        # window and removes the rest (a streak, a compact blob), so the glow does not join
        # them into one run (it would also eat the middle of a streak wider than the window)
        width = min(max(int(_OPENING * margin), 3), L)
        excess = excess - np.maximum(grey_opening(median_filter(excess, size=min(5, L), mode="nearest"),
                                                  size=width, mode="nearest"), 0.0)
        above = excess > threshold * noise
    if not above.any():
        return None
    idx = np.flatnonzero(above)
    gap = max(int(np.ceil(margin)), 1)
    breaks = np.flatnonzero(np.diff(idx) > gap)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    if light is not None and starts.size > 1:
        cum = np.concatenate([[0.0], np.cumsum(excess)])
        runs = cum[ends + 1] - cum[starts]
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
        light: the streak's expected light in counts (:func:`streak_profile_moments`);
            where the run found is not within :data:`FLUX_BAND` of it, the search is made
            again with the ``opening`` (a glow under the streak), and its run kept where
            that one is.

    Returns:
        ``(e, reach, mu, spread, light)`` in px (``mu`` the streak's mean per axis, px from
        the centre; ``spread`` the path's standard deviation per axis, the square root of
        ``max(s_a^2 - k_a^2, 0)``) and counts (``light`` the streak's light per axis, above
        its flanks), or None for a frame without light.
    """
    Y = np.asarray(image, float)
    axes = len(center)
    e2, reach, means, spreads, lights = 0.0, 0.0, np.zeros(axes), np.zeros(axes), np.zeros(axes)
    for a in range(axes):
        profile = np.nansum(Y, axis=0 if a == 0 else 1)
        margin = 3.0 * float(np.sqrt(kernel_var[a]))
        hint = None if near is None else float(near[a]) + float(center[a])
        got = streak_profile_moments(profile, threshold, margin, hint, light)
        if light is not None and (got is None or not abs(np.log(max(got[2], 1e-300) / light)) <= np.log(FLUX_BAND)):
            # not the spot's light: stray light joined to it (a glow under both), or a
            # streak among humps of light; taken apart by the opening where that finds it
            apart = streak_profile_moments(profile, threshold, margin, hint, light, opening=True)
            if apart is not None and abs(np.log(apart[2] / light)) <= np.log(FLUX_BAND):
                got = apart
        if got is None:
            return None
        mu, s2, lights[a] = got
        means[a] = mu - float(center[a])
        offset = means[a] - float(reference[a])
        spread = max(s2 - float(kernel_var[a]), 0.0)
        spreads[a] = np.sqrt(spread)
        e2 += offset * offset + spread
        reach = max(reach, abs(offset) + float(np.sqrt(2.0 * spread)))
    return float(np.sqrt(e2)), reach, means, spreads, lights


class StreakTracker:
    """The streak from frame to frame: :func:`exposure_error` near the last clear frame's
    streak, with the spot's flux learned from the clear frames.

    A frame's streak is *unclear* where its light lies outside :data:`FLUX_BAND` of the
    flux (stray light merged with it, or part of it off the sensor): it says nothing
    sure of the pointing, and neither moves the place the next streak is looked for
    (the last clear streak's; the reference at first and after a frame without light)
    nor the flux (the median light of the last ``_FLUX_FRAMES`` clear frames, the spot's
    nominal flux over an exposure at first, so a brighter world is learned).

    Args:
        env: the env (the camera's kernel and sensor, the reference, the timing).
        threshold: the detection threshold in robust noise sigmas.

    Attributes:
        center, reference: the kernel's centre and the reference per axis (px).
        kernel_var: the kernel's variance per axis as the camera samples it (px^2).
        light: the spot's nominal light over an exposure (counts).
        flux: the light learned so far (counts).
    """

    def __init__(self, env: gym.Env, threshold: float = 5.0):
        base = env.unwrapped
        cam = base.camera
        self.axes, self.threshold = base.axes, float(threshold)
        H, _ = cam.shape
        kmom = kernel_moment_function(cam.kernel, cam.mode, "center", 0.0 if H == 1 else None)
        kvar = [kmom(2, 0) - kmom(1, 0) ** 2, kmom(0, 2) - kmom(0, 1) ** 2]
        self.kernel_var = np.array(kvar[: self.axes], float)
        self.center = np.asarray(cam.kernel.center, float)[: self.axes]
        self.reference = np.broadcast_to(np.asarray(base.reference, float), (self.axes,)).copy()
        # the streak's light: the spot's flux over an exposure, wherever its path runs
        E = base.timing.exposure_steps
        at = np.broadcast_to(np.asarray(cam.kernel.center, float), (E, 2)).copy()
        at[:, : self.axes] += self.reference
        self.light = float(np.sum(render(at, cam.kernel, cam.shape, base.timing.tf, mode=cam.mode)))
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the streak looked for at the reference, the nominal flux."""
        self._near = self.reference.copy()
        self.flux, self._lights = self.light, []

    def measure(self, image: np.ndarray) -> tuple[tuple | None, bool]:
        """The frame's :func:`exposure_error` and whether it is unclear (the class docstring).

        Returns:
            ``(got, unclear)``: ``got`` None for a frame without light (``unclear`` False).
        """
        got = exposure_error(image, self.center, self.reference, self.kernel_var, self.threshold, self._near,
                             self.flux)
        if got is None:
            self._near = self.reference.copy()
            return None, False
        unclear = not bool(np.all(np.abs(np.log(np.maximum(got[4], 1e-300) / self.flux)) <= np.log(FLUX_BAND)))
        if not unclear:
            self._near = got[2]
            self._lights.append(float(np.mean(got[4])))
            self.flux = float(np.median(self._lights[-_FLUX_FRAMES:]))
        return got, unclear


def unwind_gain(A: np.ndarray, B: np.ndarray, C: np.ndarray, scale: np.ndarray, room: float) -> np.ndarray:
    """The gain that takes back a loop's own input response: ``a = -K x_u`` minimizes

        sum_k |C x_u(k)|^2 / room^2 + UNWIND_WEIGHT |a(k)|^2,    x_u(k + 1) = A x_u(k) + B diag(scale) a(k)

    (the discrete LQR, ``K = (R + B_n' P B_n)^-1 B_n' P A`` with ``P`` the Riccati equation's
    solution, ``B_n = B diag(scale)``, ``R = UNWIND_WEIGHT I``). ``x_u`` is the nominal plant's
    response to the inputs applied so far, so in a world near the nominal plant the pointing
    goes to what no control shows, ``y -> y_0``, instead of ringing on with what the loop put
    into the mirror (the paper's mirror is damped by 0.015: a ring the loop pumped up
    outlasts the episode). On the paper's mirror it takes back a 500 px offset within about
    80 ms at up to 0.9 of full scale.

    Args:
        A: the nominal plant's state matrix at the fast rate (all axes stacked).
        B: its input matrix.
        C: its output matrix.
        scale: the action scale per axis (input per unit action).
        room: the room from the reference to the sensor's edge (px).

    Returns:
        ``K`` (axes, states); zeros where the Riccati equation has no stabilizing solution
        (a plant the unwinding cannot steer: the mode then holds the actuator at zero).
    """
    Bn = np.asarray(B, float) * np.asarray(scale, float)[None, :]
    Q = np.asarray(C, float).T @ np.asarray(C, float) / room**2
    R = UNWIND_WEIGHT * np.eye(Bn.shape[1])
    try:
        P = solve_discrete_are(np.asarray(A, float), Bn, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return np.zeros((Bn.shape[1], Bn.shape[0]))
    return np.linalg.solve(R + Bn.T @ P @ Bn, Bn.T @ P @ np.asarray(A, float))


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
        self.streak = StreakTracker(env, settings.threshold)
        self._center, self._reference = self.streak.center, self.streak.reference
        edges = np.array([W - 1.0, H - 1.0])[: self.axes]
        target = self._center + self._reference
        self._room = float(np.min(np.minimum(target, edges - target)))
        self._radius = float(base.reward_scale)
        self._timing = base.timing
        # the nominal plant at the fast rate: the response to the inputs applied so far
        plant = stack_axes([discretize(p, base.timing.tf) for p in base.plants])
        self._plant = tuple(np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D))
        # the zero mode's unwinding gain on the loop's own input response x_u
        scale = np.broadcast_to(np.asarray(base.action_scale, float), (self.axes,))
        self._unwind_gain = unwind_gain(*self._plant[:3], scale, self._room)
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
            return self._unwinding()
        away = None if self._C is None else self._estimate_away(obs)
        if not away and not self._confirmed and self._open > 0 and self._unsure():
            # until a frame under the loop's own action has shown it right, a loop whose
            # model misfits the frames (or reports no misfit) may not put into the mirror
            # more than the room the open loop leaves (a first estimate can have the streak's
            # direction wrong: a streak reads the same either way)
            push = float(np.max(np.abs(self._plant[2] @ self._xu)))
            if self._open + push > self.settings.danger * self._room:
                away = "a loop not yet confirmed by a frame could push the spot off"
        if away:
            # the loop would act on an estimate that puts the spot beyond what the frames
            # allow: open it now, not a frame period later (a full-scale input moves the spot
            # most of the room within one)
            self._opened_by_danger()
            self._go("zero", f"danger: {away}", self._frames_seen - 1)
            self.step_openings.append((self._frames_seen - 1, self._next_step, away))
            # a danger the loop did not make (it would only now act on the estimate), and
            # one this check repeats at every step: the loop is tried again from the next
            # frame on that passes a trial up's guards (the last ``trial`` frames agreeing
            # with the estimate, its misfit below ``resume_misfit``), not after ``hold``
            self._hold = 1
            self._trial = None
            self._applied, self._changed_at = "zero", self._next_step
            return self._unwinding()
        if mode != "full" and isinstance(obs, dict) and "no_feedforward" in self.ladder:
            obs = {**obs, "disturbance": np.zeros_like(np.asarray(obs["disturbance"]))}
        u = np.asarray(self.policy.act(obs), float)
        return u * self.settings.gain_scale if mode == "reduced" else u

    def _opened_by_danger(self) -> None:
        """A danger of the estimate opens the loop (rule 1: it disagrees with the frame, or a
        step's check): the first trial up goes back to the mode it opened (such a danger says
        the estimate was suspect, not that the mode was worse than the ones below it; a
        streak near the edge or no light, which the loop may have made, climb back a rung
        per trial; measured, a 9 Hz tone at full scale, a start-up's danger at frame 1:
        climbing back a rung per trial ran frames 5-7 at 19-32 px in ``reduced``, where the
        unsupervised loop ran at 0.1-0.5 px from frame 2)."""
        if self.mode != "zero":
            self._resume = self.mode

    def _unwinding(self) -> np.ndarray:
        """The ``zero`` mode's action: ``a = -K x_u`` within full scale (:func:`unwind_gain`),
        exactly zero where the loop's inputs left nothing (``x_u = 0``) or ``unwind`` is off."""
        if not self.settings.unwind or not np.any(self._xu):
            return np.zeros(self._n_actions)
        return np.clip(-(self._unwind_gain @ self._xu), -1.0, 1.0)

    def _unsure(self) -> bool:
        """Whether the latest frame's misfit is unknown or above ``max_misfit``."""
        last = self._misfits[-1] if self._misfits else None
        return last is None or not last <= self.settings.max_misfit

    def _pointing(self, obs) -> np.ndarray | None:
        """The estimated pointing ``C x_hat`` per axis (px) of an estimator loop's observation
        (None: not a plant state)."""
        x = np.asarray(obs["plant"] if isinstance(obs, dict) else obs, float)
        return self._C @ x if x.shape == (self._C.shape[1],) else None

    def _estimate_away(self, obs) -> str | None:
        """Why the estimate the loop acts on is beyond what the frames allow, or None: its
        pointing ``C x_hat`` beyond ``danger`` of the room, or the open-loop pointing it
        implies, ``C x_hat - y_u`` (the loop's own part taken off), beyond ``implied`` times
        the largest reach the open loop showed on its frames (:meth:`_open_reach`) plus
        ``mismatch`` spot radii (a loop on such an estimate pumps
        the mirror), the latter until a frame under the loop's own action has confirmed
        the estimate and whenever its model misfits the latest frame or reports no misfit."""
        y = self._pointing(obs)
        if y is None:
            return None
        s = self.settings
        if np.max(np.abs(y - self._reference)) > s.danger * self._room:
            return "the estimate leaves the room"
        # an estimate a frame under the loop's own action has confirmed, and whose model
        # explains the latest frame, is not held to the open loop's first frames: a tone near
        # the mirror's resonance builds its ring up over seconds, beyond 3x what they showed
        # (measured: tones 2.5 % below 3 and 31 Hz, seed 2, an estimate its frames had
        # confirmed, the tones' phases within 0.3 rad over that frame and 0.07 rad from the
        # next on, implied 386 px against a bound of 385 at frame 2; opened at that step, the
        # loop ran frames 2-4 at 112-280 px, and 47, 1.0 and 1.0 px without it)
        if self._open > 0 and not (self._confirmed and not self._unsure()):
            implied = y - (self._plant[2] @ self._xu)[: self.axes] - self._reference
            if np.max(np.abs(implied)) > s.implied * self._open + s.mismatch * self._radius:
                return "the estimate implies a pointing no control showed"
        return None

    def _open_reach(self, j: int, got) -> float | None:
        """How far the open loop's pointing reached over frame ``j``'s exposure, where the
        frame shows the open loop (the loop's own response ``y_u`` within a spot radius over
        the exposure): ``max_a |mu_a - mean(y_u,a) - r_a| + sqrt 2 (s_a + std(y_u,a))`` (an
        upper bound: its mean exactly, its spread at most the streak's plus the loop's; a
        tone's peak is sqrt 2 of its RMS). None: not such a frame, or the exposure's inputs
        not all known."""
        k0, E = self._timing.frame_start(j), self._timing.exposure_steps
        if len(self._forced) < k0 + E:
            return None
        yu = np.array(self._forced[k0:k0 + E])[:, : self.axes]
        if not np.max(np.abs(yu)) <= self._radius:
            return None
        offset = np.abs(got[2] - yu.mean(axis=0) - self._reference)
        return float(np.max(offset + np.sqrt(2.0) * (got[3] + yu.std(axis=0))))

    def _agrees(self, obs, got, misfit: float | None) -> bool | None:
        """Whether the estimate the loop is about to act on agrees with the frame: per axis
        ``|C x_hat - mu_a| <= 2 s_a + mismatch r`` (the path's end lies within two of its
        standard deviations of its mean: a ramp's within sqrt 3, a tone's within sqrt 2;
        ``r`` the spot radius), or the estimator's model explains the frame (its ``misfit``
        at most ``max_misfit``) and its path over the exposure
        (:meth:`~estimators.core.base.Estimator.exposure_path`) has the streak's mean and
        spread, each within ``mismatch r`` (a path the loop drove through part of a fast
        tone's cycle ends where its mean does not say: measured, a 23 Hz tone at full scale,
        the streak's mean 377 px and spread 162, the estimate's path 376 and 162, its end at
        -4 px, the truth's -4). None: no estimate, or one the loop does not act on (its
        trust gate holds it)."""
        if self._C is None or obs is None or not bool(getattr(self.policy, "trusted", lambda: True)()):
            return None
        y = self._pointing(obs)
        if y is None:
            return None
        tol = self.settings.mismatch * self._radius
        mu, sd = np.asarray(got[2], float), np.asarray(got[3], float)
        if np.all(np.abs(y - mu) <= 2.0 * sd + tol):
            return True
        # the fitted path is evidence only where its model explains the frame (a moment
        # filter's path has the streak's moments whatever its misfit)
        if misfit is None or not misfit <= self.settings.max_misfit:
            return False
        path = self._estimated_path()
        return bool(path is not None and np.all(np.abs(path.mean(axis=0) - mu) <= tol)
                    and np.all(np.abs(path.std(axis=0) - sd) <= tol))

    def _estimated_path(self) -> np.ndarray | None:
        """The wrapped estimator's pointing over the last frame's exposure (Ne, axes), or None
        (no estimator, or none updated yet)."""
        path = getattr(self.estimator, "exposure_path", None)
        if path is None:
            return None
        try:
            out = np.asarray(path(), float)
        except RuntimeError:  # not updated yet
            return None
        return out if out.ndim == 2 and out.shape[1] == self.axes else None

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
        #: the steps a step's check opened the loop at, ``(frame, step, why)`` (``frame``: the
        #: last frame seen, -1 before the first): :attr:`history` has one entry a frame, and a
        #: loop tried again from the next frame shows in it in its own mode only
        self.step_openings: list[tuple[int, int, str]] = []
        self._records: dict[str, list[tuple[int, float]]] = {m: [] for m in self.ladder}
        self._misfits: list[float | None] = []
        self._entered = {m: -1 for m in self.ladder}
        self._entered[self.mode] = 0
        self._trial = None  # (from mode, to mode, the frame from which it is judged, from's level)
        self._vetted = -10**9  # the frame a trial down last cleared the loop
        self._vetted_for = self.settings.memory  # ... and the frames it cleared it for (_cleared)
        self._hold = self.settings.hold
        #: the mode a danger opened the loop from (a trial up goes back to it): None where
        #: the loop came down by its own error
        self._resume: str | None = None
        self._pending = None
        self._frames_seen = 0
        self.streak.reset()
        self._next_step = 0
        self._xu = np.zeros(self._plant[0].shape[0])
        self._forced: list[np.ndarray] = []
        self._floors: dict[int, float] = {}
        self._consistent: list[bool | None] = []
        self._unclear: list[bool] = []
        self._open = 0.0  # the largest reach the open loop showed (_open_reach)
        self._confirmed = False  # whether a frame under the loop's action has shown it right
        self._cusum, self._trial_factor = 0.0, self.settings.worse  # _drifts; the trial's judgment
        self._acted = False
        self._applied, self._changed_at = "zero", 0

    def _go(self, mode: str, reason: str, j: int) -> None:
        if mode == self.mode:
            return
        if self.mode == "zero":
            self.policy.reset()  # leaving the open loop: the policy's memory of it is stale
            self._confirmed = False  # and what it will do is to be shown again
        self._cusum = 0.0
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

    def _relative(self, mode: str, j: int, since: int | None = None) -> float | None:
        """``mode``'s error on the frames of its :meth:`_level` in units of their floors,
        ``RMS(e) / RMS(f)`` (None: a floor unknown, or no such frames)."""
        s = self.settings
        first = (j - s.memory) if since is None else since
        sums = self._floor_sums([(f, e) for f, e in self._records[mode] if f >= first][-s.window:])
        if sums is None or not sums[1] > 0:
            return None
        return float(np.sqrt(sums[0] / sums[1]))

    def _floor_sums(self, recs: list) -> tuple[float, float] | None:
        """``(sum e^2, sum f^2)`` of frames ``recs`` (``(frame, error)`` pairs) and their floors
        ``f`` (None: no frames, or a floor unknown)."""
        floors = [self._floors.get(f) for f, _ in recs]
        if not recs or None in floors:
            return None
        return float(np.sum(np.square([e for _, e in recs]))), float(np.sum(np.square(floors)))

    def _on_frame(self, j: int, image: np.ndarray, obs=None) -> None:
        s = self.settings
        self._frames_seen = j + 1
        got, unclear = self.streak.measure(image)
        reach = None if got is None or unclear else self._open_reach(j, got)
        if reach is not None:
            self._open = max(self._open, reach)
        floor = None if got is None or unclear else self._zero_floor(j, got)
        clean = self._changed_at <= self._timing.frame_start(j)
        # an unclear streak's moments need not be the path's (part of it off the sensor, too
        # faint where the spot ran fast, or stray light on it): they cannot overrule an
        # estimator whose model explains the frame (measured: a 9 Hz tone at full scale, the
        # streak's mean 631 px where the fitted path's, its end right to 1 px, was 466), but
        # still catch one whose model does not (a moment filter misled by a blob on the streak)
        misfit = _misfit(self.estimator)
        explained = misfit is not None and misfit <= s.max_misfit
        consistent = None if got is None or (unclear and explained) else self._agrees(obs, got, misfit)
        if (floor is not None and clean and self._applied != "zero" and reach is None and consistent is not False
                and got[0] <= s.floor * floor):
            # a clear frame under the loop's own action (its response beyond a spot radius)
            # that agrees with its estimate and is no worse than the open loop's floor
            self._confirmed = True
        self.observe(j, got, misfit, self._applied, clean=clean, floor=floor,
                     consistent=consistent, unclear=unclear)

    def observe(self, frame: int, measured: tuple[float, float] | None, misfit: float | None, mode: str, *,
                clean: bool = True, floor: float | None = None, consistent: bool | None = None,
                unclear: bool = False) -> str:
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
            unclear: whether the streak could not be told apart from other light (its light
                not the spot's): its error is attributed to no mode, and no trial up starts
                while any of the last ``trial`` frames was unclear (rule 1's danger still
                holds).

        Returns:
            The mode in force from now on.

        Raises:
            InvalidValueError: ``mode`` not one of :attr:`ladder`.
        """
        if mode not in self.ladder:
            raise InvalidValueError(f"mode must be one of {self.ladder}, got {mode!r}", "mode")
        self._misfits.append(misfit)
        e = None if measured is None else float(measured[0])
        self._unclear.append(bool(unclear))
        if e is not None and clean and not unclear:
            self._records[mode].append((frame, e))
        if floor is not None:
            self._floors[frame] = float(floor)
        self._decide(frame, measured, mode if clean and not unclear else None, consistent)
        self.history.append({"frame": frame, "error_px": e, "misfit": misfit, "mode": self.mode,
                             "reason": self.reason, "zero_floor": floor, "consistent": consistent,
                             "unclear": bool(unclear)})
        return self.mode

    def _decide(self, j: int, got, measured: str | None, consistent: bool | None = None) -> None:
        s = self.settings
        self._consistent.append(consistent)
        as_open = got is not None and self._as_open_loop(j, got)
        edge = got is not None and got[1] > s.danger * self._room and not as_open
        if got is None or edge or consistent is False:
            self._trial = None
            # a frame that showed the open loop, and that the model explained, was not the
            # loop's doing: its estimate is tried again once it agreed with ``trial`` frames
            # (the hold keeps a loop that made the danger itself, or whose estimator has not
            # settled, from trying at once: measured, a moment EKF at misfit 4.5 on such a
            # frame, tried 2 frames later, kicked the mirror and misfit 4-14 from then on)
            explained = self._misfits[-1] is not None and self._misfits[-1] <= s.max_misfit
            self._hold = s.trial if as_open and explained else s.hold
            why = ("no light" if got is None else "near the sensor's edge" if edge
                   else "the estimate disagrees with the frame")
            if got is not None and not edge:  # the estimate's danger, not the loop's own
                self._opened_by_danger()
            self._go("zero", f"danger: {why}", j)
            return
        if self._trial is not None:
            self._judge_trial(j)
            return
        rung = self.ladder.index(self.mode)
        if self.mode != "zero" and measured == self.mode and self._step_down(j, rung):
            return
        agreed = self._consistent[-s.trial:]
        if (rung > 0 and j + 1 - self._entered[self.mode] >= self._hold and False not in agreed
                and not any(self._unclear[-s.trial:]) and self._misfit_high(s.resume_misfit) is not True):
            # (an estimate that disagreed with any of the last ``trial`` frames is not tried,
            # nor one the frames cannot judge, nor one whose model misfits them)
            before = [e for _, e in self._records[self.mode]][-self.settings.window:]
            target = self.ladder[rung - 1] if self._resume is None or self.mode != "zero" else self._resume
            self._resume = None
            self._start_trial(target, "trial up", float(np.median(before)) if before else np.inf, j)

    def _as_open_loop(self, j: int, got) -> bool:
        """Whether frame ``j``'s error is within ``floor`` of its open-loop floor (rule 0's
        test, on the one frame): a streak that reaches near the sensor's edge so is the
        disturbance's own reach, which no control shows as well (the floor bounds the open
        loop's error from below), and opening the loop takes none of it back (measured, a
        tone near full scale: the open loop's first frames reach 0.8 of the room, and the
        loop held open on them, then climbing back a rung at a time, ran frames 1-5 at the
        open loop's 260-410 px where its lowest rung, tried at frame 5, reached 0.35)."""
        f = self._floors.get(j)
        return f is not None and f > 0 and float(got[0]) <= self.settings.floor * f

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
        sums = self._floor_sums(recs)
        return True if sums is None else sums[0] > factor**2 * sums[1]

    def _step_down(self, j: int, rung: int) -> bool:
        s = self.settings
        if self._drifts(j) and self._cleared(j):
            # the loop's frames have stayed above the open loop's floor, frame after frame:
            # against the open loop, kept down unless the loop was within ``floor`` of it
            recent = [e for f, e in self._records[self.mode] if f >= self._entered[self.mode]][-s.window:]
            if self._large(float(np.sqrt(np.mean(np.square(recent))))):
                self._start_trial("zero", "trial down: drift", float(np.sqrt(np.mean(np.square(recent)))), j,
                                  s.floor)
                return True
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
            # a lower mode's frames are other frames than this one's, under another stretch of
            # the disturbance (a band-limited noise's envelope changes within a few frames):
            # where both modes have their frames' floors, it must be worse in units of them
            # too (the floor is loose under the loop's own response, the px level under a
            # changing disturbance: each alone backs off loops that are not worse)
            mine = self._relative(self.mode, j, since=self._entered[self.mode])
            worse = [m for m, v in lower.items() if level > s.worse * v
                     and (mine is None or (r := self._relative(m, j)) is None or mine > s.worse * r)]
            if worse:
                best = min(worse, key=lower.get)
                self._go(best, f"worse than {best}", j)
                return True
        misfit = self._misfit_high()
        radii = s.blind_suspect if misfit is None else s.suspect
        if tries and misfit is not False and self._large(level, radii) and self._cleared(j):
            # against the open loop first; once its level is known (and this mode is not
            # worse than it), against the next mode down
            target = "zero" if "zero" not in lower else self.ladder[rung + 1]
            self._start_trial(target, "trial down: misfit", level, j)
            return True
        return False

    def _cleared(self, j: int) -> bool:
        """Whether the loop may be tried down again: the frames the last trial down cleared it
        for (``memory``, or ``window`` after a verdict within ``worse``) have passed."""
        return j - self._vetted >= self._vetted_for

    def _drifts(self, j: int) -> bool:
        """The CUSUM of the mode's frames against the open loop's floor: on each of its clean
        frames ``S <- max(0, S + ln(e_j / (floor f_j)))`` (``f_j`` the frame's floor), True
        once ``S`` exceeds ``drift`` (a loop a little worse than the open loop each frame, as
        a slow drift away, adds up where no single frame shows it)."""
        f, recs = self._floors.get(j), self._records[self.mode]
        if f is not None and f > 0 and recs and recs[-1][0] == j:
            self._cusum = max(0.0, self._cusum + float(np.log(max(recs[-1][1], 1e-12) / (self.settings.floor * f))))
        return self._cusum > self.settings.drift

    def _start_trial(self, target: str, reason: str, source_level: float, j: int, factor: float | None = None) -> None:
        self._trial = (self.mode, target, j + 1, source_level)
        self._trial_factor = self.settings.worse if factor is None else factor
        self._go(target, reason, j)

    def _misfit_high(self, limit: float | None = None) -> bool | None:
        """Whether the mean misfit of the last ``window`` frames is above ``limit`` (default
        ``max_misfit``; None: the loop reports none, the error alone decides, at
        ``blind_suspect``)."""
        recent = self._misfits[-self.settings.window:]
        known = [m for m in recent if m is not None]
        if not known:
            return None
        return float(np.mean(np.minimum(known, 1e6))) > (self.settings.max_misfit if limit is None else limit)

    def _fails_early(self, vals: list[float], source_level: float) -> str | None:
        """Why a trial up fails before its ``trial`` frames are in (rule 5), or None: the
        latest frame's misfit above ``resume_misfit`` (the guard a trial up starts under
        no longer holds), or its error, large, above ``worse^2`` times the lower mode's level
        (measured under a stray blob moving 40 px a frame through the streak's place, seed
        1: the model's misfit 24.5 on the trial's first frame, its error 362 px on the
        second against 32 px in ``zero``, before a step's check opened the loop)."""
        s = self.settings
        misfit = self._misfits[-1] if self._misfits else None
        if misfit is not None and misfit > s.resume_misfit:
            return f"its model misfits the frame ({misfit:.3g})"
        if vals and vals[-1] > s.worse ** 2 * source_level and self._large(vals[-1]):
            return f"{vals[-1]:.3g} px against {source_level:.3g}"
        return None

    def _give_back(self, source: str, reason: str, j: int) -> None:
        """A failed trial up: back to ``source``, the hold doubled (up to ``max_hold``)."""
        self._hold = min(2 * self._hold, self.settings.max_hold)
        self._go(source, reason, j)

    def _judge_trial(self, j: int) -> None:
        s = self.settings
        source, target, since, source_level = self._trial
        vals = [e for f, e in self._records[target] if f >= since]
        down = self.ladder.index(target) > self.ladder.index(source)
        if len(vals) < s.trial:
            why = None if down else self._fails_early(vals, source_level)
            if why is not None:
                self._trial = None
                self._give_back(source, f"trial up: {target} given back at once, {why}", j)
            return
        self._trial = None
        trial_level = float(np.exp(np.mean(np.log(np.maximum(vals, 1e-9)))))
        if down:
            if source_level > self._trial_factor * trial_level:
                self.reason = f"trial down: {source} {source_level:.3g} px against {trial_level:.3g}"
            else:
                self._vetted = j
                # clearly better (by ``worse``): not tried again for ``memory`` frames; within
                # ``worse`` of the trial, whose frames came under another stretch of the
                # disturbance, only for ``window`` frames (measured, tones 3 % off: a loop at
                # 0.92x the trial's two frames went on at 2-5x its frames' floors for the ten
                # frames the verdict bought it, 1.4x no control over the episode)
                self._vetted_for = s.memory if source_level * s.worse <= trial_level else s.window
                self._go(source, "trial down: the loop is not worse", j)
        elif trial_level > source_level and self._above_floor(s.floor, since):
            # a mode is given back only where its frames show it no worse than the mode below
            # or than the open loop's floor (a loop at zero's level is not worth the
            # transients of its trials)
            self._give_back(source, f"trial up: {target} {trial_level:.3g} px against {source_level:.3g}", j)
        else:
            # the rung held: the next one up is tried as soon as the rules allow (a hold
            # between rungs that are each kept only delays the loop's return)
            self._hold = s.trial
            self.reason = f"trial up: {target} kept"

    def summary(self) -> dict:
        """The episode's modes: frames per mode (after each frame's decision), the
        switches (``[(frame, mode, reason), ...]``) and the steps a step's check opened the
        loop at (``step_openings``, :attr:`step_openings`: such an opening between two frames
        that the next frame's trial takes back shows in neither of the others)."""
        counts = {m: 0 for m in self.ladder}
        switches = []
        last = self.ladder[0]
        for h in self.history:
            counts[h["mode"]] += 1
            if h["mode"] != last:
                switches.append((h["frame"], h["mode"], h["reason"]))
                last = h["mode"]
        return {"frames": counts, "switches": switches, "step_openings": list(self.step_openings)}
