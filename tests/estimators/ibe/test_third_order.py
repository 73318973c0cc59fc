"""The IBE on a third-order plant: the paper's mirror behind a 50 /s first-order actuator lag
(``x = [scaled rate, angle, actuator a]``), a camera with read noise only at 1 % of a still
spot's peak (the issue's scene; tests/estimators/ibe/third_order_table.py tabulates more).

- a cold start is right on every seed by frame 1: the output error at most 1 px, the spot
  never put off the sensor on frames 0-1 (a streak drawn over most of the sensor is light a
  smooth background would explain: the start-up's candidates scored after removing that
  lost its path; :data:`~estimators.ibe.estimator.STREAK_SIGMAS`);
- online, the IBE is within 1.1x MomentEKF(order 2) on every state, on a truth without
  process noise too: the actuator, a mode the plant forgets within a frame and a frame
  tells less of than the prior does, stays at its prior (the consider update,
  :func:`~estimators.ibe.startup.prior_kept`), not moved by the frame's noise;
- a stiffer mirror behind a lag rings through the exposure: its cold start finds the
  true path on every seed whose frames show it (the moment shell's candidates,
  :func:`~estimators.ibe.startup.moment_shell`).
"""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, Plant, Timing
from estimators import IBE, MomentEKF, cramer_rao_bound

RATE = 50.0
PLANT = Plant(A=[[0.0, -400.0, 1.0], [1.0, -0.6, 0.0], [0.0, 0.0, -RATE]], B=[[0.0], [0.0], [RATE]],
              C=[[0.0, 900.0, 0.0]])
#: read noise only, 1 % of a still spot's peak over the exposure (30000 x 1e-3 x 100 = 3000 counts)
CAMERA = Camera(gain=None, bits=None, read_noise=0.01 * 30000.0 * Timing().tf * Timing().exposure_steps)
INPUT_STD = 20.0


@pytest.mark.slow
def test_cold_start_is_right_by_frame_one_on_every_seed():
    """Ten seeds, the truth's x(0, 0) drawn from the default P0 (actuator std 70), the
    default IBE started cold: on frame 1 the output error |C (x_hat - x)| is at most 1 px,
    and on neither frame 0 nor 1 is the spot put off the sensor (the frames show it).
    (Measured before: frame-1 errors up to 370 px, a -5980 for a true 50 on seed 3.)"""
    est = IBE(plant=PLANT, camera=CAMERA)
    L = est.lifted
    chol = np.linalg.cholesky(est.default_P0())
    frame1, off = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        x = chol @ rng.normal(size=3)
        est.reset()
        for j in range(2):
            us = rng.normal(0.0, INPUT_STD, (est.timing.frame_steps, 1))
            y = L.exposure_outputs(x, us)
            xe = est.update(CAMERA.capture(y, est.timing.tf, rng), us)
            if est._path_on_sensor(y) and not est._path_on_sensor(L.exposure_outputs(xe, us)):
                off.append((seed, j))
            if j == 1:
                frame1.append(abs(900.0 * (xe - x)[1]))
            x = L.next_start(x, us)
    assert not off, f"spot put off the sensor on (seed, frame) {off}"
    assert max(frame1) <= 1.0, f"frame-1 output errors {np.round(frame1, 3)} px"


def _online_rms(process_noise: bool, seeds: int = 6) -> dict[str, np.ndarray]:
    """Per-state RMS from frame 3 of IBE and MomentEKF (defaults) warm-started at one prior,
    ``x(0, 0) - prior ~ N(0, 0.01 P0)``, 30 frames a seed."""
    out = {}
    for cls in (IBE, MomentEKF):
        errors = []
        for seed in range(seeds):
            est = cls(plant=PLANT, camera=CAMERA)
            L = est.lifted
            P0 = 0.01 * est.default_P0()
            est.reset(x0=np.linalg.cholesky(P0) @ np.random.default_rng(100 + seed).normal(size=3), P0=P0)
            rng = np.random.default_rng(seed)
            chol = np.linalg.cholesky(est.Q)
            x = np.zeros(3)
            for j in range(30):
                us = rng.normal(0.0, INPUT_STD, (est.timing.frame_steps, 1))
                e = est.update(CAMERA.capture(L.exposure_outputs(x, us), est.timing.tf, rng), us) - x
                if j >= 3:
                    errors.append(e)
                x = L.next_start(x, us)
                if process_noise:
                    x = x + chol @ rng.normal(size=3)
        out[cls.__name__] = np.sqrt(np.mean(np.square(errors), axis=0))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("process_noise", [False, True], ids=["noise-free truth", "truth follows the model"])
def test_fifty_per_second_lag_within_a_tenth_of_moment_ekf(process_noise):
    """6 seeds x 30 frames: the IBE's per-state RMS at most 1.1x MomentEKF's on every state
    (measured before, truth without process noise: the actuator 1.28x-2.1x)."""
    out = _online_rms(process_noise)
    ibe, ekf = out["IBE"], out["MomentEKF"]
    assert np.all(ibe <= 1.1 * ekf), f"per-state RMS: IBE {ibe}, MomentEKF {ekf} (ratio {ibe / ekf})"


def test_the_actuator_is_kept_at_its_prior_on_a_weak_frame():
    """One tracked frame: the actuator's estimate is the prior's (the frame tells less of it
    than the prior does) and its variance the prior's; the mirror's states move with the
    frame. (The kernel exact, ``nuisance=None``: the self-calibration's anchor conditions
    the estimate on the model's kernel afterwards, which moves every state a little.)"""
    est = IBE(plant=PLANT, camera=CAMERA, nuisance=None)
    L = est.lifted
    assert est._fast_modes is not None
    P0 = 0.01 * est.default_P0()
    rng = np.random.default_rng(7)
    x = np.array([1.0, 0.1, 5.0])
    est.reset(x0=x, P0=P0)
    est.update(CAMERA.capture(L.exposure_outputs(x, us := rng.normal(0, INPUT_STD, (400, 1))), 1e-3, rng), us)
    x = L.next_start(x, us)
    prior, P_prior = est.x_next.copy(), est.P_next.copy()
    us = rng.normal(0.0, INPUT_STD, (400, 1))
    post = est.update(CAMERA.capture(L.exposure_outputs(x, us), 1e-3, rng), us)
    E = est._fast_modes
    np.testing.assert_allclose(E @ post, E @ prior, atol=1e-9 * np.linalg.norm(prior))
    np.testing.assert_allclose(E @ est.P_post @ E.T, E @ P_prior @ E.T, rtol=1e-6)
    assert abs(post[1] - prior[1]) > 0  # the mirror moved with the frame


def _mirror_lag(frequency: float, damping_ratio: float, rate: float) -> Plant:
    """The paper's mirror ``frequency`` times as fast (stiffness ``400 frequency^2``), damping
    ratio ``damping_ratio``, behind a ``rate`` /s lag."""
    w = 20.0 * frequency
    return Plant(A=[[0.0, -w * w, 1.0], [1.0, -2.0 * damping_ratio * w, 0.0], [0.0, 0.0, -rate]],
                 B=[[0.0], [0.0], [rate]], C=[[0.0, 900.0, 0.0]])


@pytest.mark.slow
@pytest.mark.parametrize("frequency, damping_ratio, rate", [(3.0, 0.015, 50.0), (4.0, 0.05, 50.0)],
                         ids=["3x the paper's frequency", "4x, damping 0.05"])
def test_a_stiff_mirror_behind_a_lag_starts_on_its_path(frequency, damping_ratio, rate):
    """Ten seeds, x(0, 0) from the default P0, the read-noise camera, cold starts: the
    frame-1 output error is within 1 px or 3 of its own Cramer-Rao standard deviations
    (both frames) on every seed whose true path stays on the sensor on both frames, and
    no seed's spot is put off the sensor where the frame shows it. (Measured before the
    moment shell: 3x, frame-1 errors 69-158 px on 5 of the 9 seeds shown; 4x, 9-14 px on 2.)
    A frame whose path leaves the sensor is left out: its start-up hypotheses must stay on
    the sensor, so the true path is not among them."""
    plant = _mirror_lag(frequency, damping_ratio, rate)
    est = IBE(plant=plant, camera=CAMERA)
    L = est.lifted
    chol = np.linalg.cholesky(est.default_P0())
    bad, off, shown = [], [], 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        x = chol @ rng.normal(size=3)
        x0, est_ok, us_all = x.copy(), True, []
        est.reset()
        for j in range(2):
            us = rng.normal(0.0, INPUT_STD, (est.timing.frame_steps, 1))
            us_all.append(us)
            y = L.exposure_outputs(x, us)
            xe = est.update(CAMERA.capture(y, est.timing.tf, rng), us)
            est_ok &= est._path_on_sensor(y)
            if est._path_on_sensor(y) and not est._path_on_sensor(L.exposure_outputs(xe, us)):
                off.append((seed, j))
            x = L.next_start(x, us) if j == 0 else x
        if not est_ok:
            continue
        shown += 1
        G = np.array(plant.C, float) @ L.As
        crb = float(np.sqrt((G @ cramer_rao_bound(L, CAMERA, x0, np.stack(us_all), noise_std=CAMERA.read_noise)
                             @ G.T)[0, 0]))
        err = abs(900.0 * (xe - x)[1])
        if err > max(1.0, 3.0 * crb):
            bad.append((seed, round(err, 3), round(crb, 3)))
    assert shown >= 8  # the scene is what it says: most seeds' frames show the path
    assert not off, f"spot put off the sensor on (seed, frame) {off}"
    assert not bad, f"frame-1 errors beyond max(1 px, 3 CRB) (seed, error, CRB): {bad}"


def test_a_frame_alone_the_noise_does_not_explain_is_fitted_again_from_the_candidates():
    """Frames alone (``use_prior=False``) on the 50 /s lag: the tracked fit starts from the
    last frame's propagated estimate, whose actuator the inputs drove anywhere; on seed 0's
    frame 9 (a streak 10 px long) it settled 143 px RMS off the path at 8.9x the true
    minimum's cost, one frame only (no contest). Fitted again from the start-up's
    candidates when its cost is beyond what the noise explains, it is on the path."""
    est = IBE(plant=PLANT, camera=CAMERA, use_prior=False, nuisance=None)
    L = est.lifted
    rng = np.random.default_rng(0)
    x = np.zeros(3)
    est.reset(x0=x)
    for _ in range(10):
        us = rng.normal(0.0, INPUT_STD, (est.timing.frame_steps, 1))
        y = L.exposure_outputs(x, us)
        xe = est.update(CAMERA.capture(y, est.timing.tf, rng), us)
        x = L.next_start(x, us)
    path = float(np.sqrt(np.mean((L.exposure_outputs(xe, us) - y) ** 2)))
    assert path < 1.0, f"frame 9's path {path:.2f} px RMS off"
    d = est.diagnostics
    assert d.cost <= 1.2 * 0.5 * d.expected_chi_square
