"""The actuator's limit: the anti-windup keeps the clipped LQR out of its limit cycle."""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401
from blur_env import Timing, Vibration
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import IBE, DisturbanceModel
from estimators.control import LQRPolicy, OracleLQR, dlqr, pointing_weights
from estimators.control import constrained as cs
from estimators.experiments.episode import paper_setup


def tone_env(frequency, relative, axes=1, frames=30):
    """A tone of ``relative`` times the actuator's full-scale input on every axis (two axes:
    the paper's 2-D sensor, 128 x 128 px)."""
    kwargs = {"max_frames": frames} if axes == 1 else paper_setup(axes=2, frames=frames, timing=Timing())
    scale = float(np.min(gym.make("TipTiltMirror-v0", **kwargs).unwrapped.action_scale))
    return gym.make("TipTiltMirror-v0", **kwargs,
                    disturbance=Vibration(frequencies=(frequency,), amplitudes=(relative * scale,)))


def episode(policy, env, seed, from_frame=3):
    """RMS pointing error (px, all axes) from frame ``from_frame`` and the share of steps at the limit."""
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=seed)
    errors, limited = [], []
    done = False
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        done = terminated or truncated
        errors.append(float(np.sum(np.asarray(info["output"], float) ** 2)))
        limited.append(bool(np.any(np.abs(action) >= 1.0)))
    assert not terminated, "left the sensor"
    start = env.unwrapped.timing.frame_start(from_frame)
    return float(np.sqrt(np.mean(errors[start:]))), float(np.mean(limited[start:]))


def test_the_23_hz_tone_no_longer_locks_the_oracle_into_a_limit_cycle():
    """A 23 Hz tone of full-scale amplitude: the clipped LQR locks into a limit cycle (the
    action at the limit on most steps, 20 px on seed 0); the anti-windup stays within 2x the
    same loop on the tone at 0.6 of full scale (which never saturates), scaled to the amplitude."""
    reference, limited = episode(OracleLQR(tone_env(23.0, 0.6)), tone_env(23.0, 0.6), 0)
    assert limited == 0.0
    scaled = reference / 0.6
    env = tone_env(23.0, 1.0)
    plain, plain_limited = episode(OracleLQR(env, saturation=None), env, 0)
    assert plain > 10 * scaled and plain_limited > 0.9  # the limit cycle of the plain law
    for seed in (0, 1):
        rms, _ = episode(OracleLQR(env), env, seed)
        assert rms < 2 * scaled, (seed, rms, scaled)


def test_a_tone_beyond_the_actuator_is_rejected_near_what_the_limit_allows():
    """Two axes, a 31 Hz tone of twice the full-scale input: no bounded input cancels it; the
    best leaves ``|P(f)| (a - 4 u_max / pi)`` of the tone (a square wave against it), and the
    anti-windup comes within 1.6x of that floor, where the plain law does much worse."""
    f, relative = 31.0, 2.0
    env = tone_env(f, relative, axes=2, frames=12)
    base = env.unwrapped
    p = base.plants[0]
    s = 2j * np.pi * f
    A, B, C = (np.asarray(m, float) for m in (p.A, p.B, p.C))
    gain = abs((C @ np.linalg.solve(s * np.eye(len(A)) - A, B))[0, 0])
    scale = float(base.action_scale[0])
    # the fundamental left per axis, RMS amplitude / sqrt(2); two axes: sqrt(2) of that
    floor = gain * (relative * scale - 4 * scale / np.pi)
    rms, _ = episode(OracleLQR(env), env, 3)
    plain, _ = episode(OracleLQR(env, saturation=None), env, 3)
    assert 0.95 * floor <= rms < 1.6 * floor, (rms, floor)
    assert plain > 3 * floor


def test_the_disturbance_cancelling_ibe_loop_keeps_out_of_the_limit_cycle():
    """The IBE loop that models the tone, on a 23 Hz tone of full-scale amplitude (seed 0:
    19 px without the anti-windup, the action at the limit on almost every step)."""
    env = tone_env(23.0, 1.0, frames=12)
    model = DisturbanceModel(frequencies=(23.0,))
    plain, plain_limited = episode(LQRPolicy(env, IBE.from_env(env, disturbance=model), saturation=None), env, 0)
    rms, _ = episode(LQRPolicy(env, IBE.from_env(env, disturbance=model)), env, 0)
    assert plain > 10 and plain_limited > 0.9
    assert rms < 1.0


small = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(small, small, small, small), min_size=1, max_size=20), st.booleans())
def test_the_antiwindup_is_the_plain_lqr_while_nothing_saturates(states, disturbed):
    """Bit for bit, on every state whose action fits, with and without a disturbance estimate."""
    env = gym.make("TipTiltMirror-v0")
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0,)) if disturbed else None)
    aw = LQRPolicy(env, est, gate=False)
    plain = LQRPolicy(env, est, gate=False, saturation=None)
    for x1, x2, d1, d2 in states:
        plant = np.array([x1 * 0.1, x2 * 1e-3])  # |K x| <= 200 of the 335 the actuator has
        obs = {"plant": plant, "disturbance": np.array([d1, d2]) * 60.0} if disturbed else plant
        a, b = aw.act(obs), plain.act(obs)
        assert np.all(np.abs(b) <= 1.0)
        np.testing.assert_array_equal(a, b)
        assert not np.any(aw.xi)


@settings(max_examples=40, deadline=None)
@given(st.floats(-3000.0, 3000.0), st.floats(-3.0, 3.0), st.integers(1, 5))
def test_the_unconstrained_loop_is_recovered_exactly(v0, p0, steps):
    """``x - xi`` follows the unconstrained closed loop ``x' = (A_M - B_M K) x`` whatever the
    saturation does to the command (clipped as the env clips it)."""
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    K = dlqr(A, B, Q, R)
    K_aw, _ = cs.antiwindup_gain(A, B, Q, R)
    A_M, B_M = cs.held_model(A, B, steps)
    limit = np.asarray(env.unwrapped.action_scale, float)
    x = np.array([v0, p0])
    xi = np.zeros(2)
    linear = x.copy()
    for _ in range(60):
        u_lin = -(K @ (x - xi))
        command, xi_next = cs.antiwindup_step(u_lin, xi, K_aw @ xi, A_M, B_M, limit)
        np.testing.assert_array_equal(command, u_lin - K_aw @ xi)
        xi = xi_next
        x = A_M @ x + B_M @ np.clip(command, -limit, limit)  # what the env applies
        linear = A_M @ linear - B_M @ (K @ linear)
        size = 1 + max(np.abs(x).max(), np.abs(xi).max())
        np.testing.assert_allclose(x - xi, linear, rtol=0, atol=1e-12 * size)


def test_the_circle_criterion_is_positive_realness_on_the_unit_circle():
    """``Z(z) = 1 + k / (z - a)`` is positive real exactly when ``k < 1 + a`` (its least real
    part is at z = -1); the mirror's LQR fails it by far."""
    a = 0.5
    for k, sign in ((1.4, 1), (1.6, -1)):
        assert np.sign(cs.circle_margin(np.array([[a]]), np.array([[1.0]]), np.array([[k]]))) == sign
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    assert cs.circle_margin(A, B, dlqr(A, B, Q, R)) < -1000


def test_the_describing_function_finds_the_jump_and_the_antiwindup_gain_has_none():
    """The plain LQR jumps on tones from the resonance (3.2 Hz) to about 51 Hz (where the
    23 Hz limit cycle is); the anti-windup's gain is the first rung of the ladder without a
    jump: the one below it still has one. A loop that cannot jump: a first-order plant whose
    ``Re g`` stays above -1/2 (``F(a)`` then grows)."""
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    low, high = np.array(cs.jump_band(A, B, dlqr(A, B, Q, R))) / (2 * np.pi * env.unwrapped.timing.tf)
    assert low < 8.0 and 40.0 < high < 60.0
    K_aw, factor = cs.antiwindup_gain(A, B, Q, R)
    assert cs.jump_band(A, B, K_aw) is None and factor > 1
    assert cs.jump_band(A, B, dlqr(A, B, Q, R * factor / 2)) is not None
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K_aw))) < 1
    assert cs.jump_band(np.array([[0.5]]), np.array([[1.0]]), np.array([[0.2]])) is None
    np.testing.assert_allclose(cs.saturation_gain(np.array([0.5, 1.0])), 1.0)
    np.testing.assert_allclose(cs.saturation_gain(np.array([1e6])), 4 / (np.pi * 1e6), rtol=1e-6)


def test_the_rung_follows_the_demand_a_tone_would_lock_it_at():
    """The ladder runs from the plain LQR (rung 0: the anti-windup is then the plain clipped
    law) to the jump-free gain, each rung with the weakest tone that can lock it, rising;
    the policy climbs it as a tone's demand grows and stays at rung 0 without one."""
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    gains, forcing, factors = cs.antiwindup_ladder(A, B, Q, R)
    np.testing.assert_allclose(gains[0], dlqr(A, B, Q, R))
    assert factors[0] == 1 and np.isinf(forcing[-1]) and np.all(np.diff(forcing) > 0)
    assert 0.1 < cs.jump_forcing(A, B, gains[0]) == forcing[0] < 0.3  # a tone of 0.17 of full scale can lock the LQR
    assert cs.jump_forcing(A, B, gains[-1]) == np.inf
    np.testing.assert_array_equal(cs.antiwindup_rung(forcing[None], np.array([0.0])), [0])
    np.testing.assert_array_equal(cs.antiwindup_rung(forcing[None], np.array([5.0])), [len(forcing) - 1])
    two = gym.make("TipTiltMirror-v0", **paper_setup(axes=2))
    policy = OracleLQR(two)
    np.testing.assert_allclose(policy.K_aw, policy.K, rtol=0, atol=1e-6)  # rung 0 before any demand
    assert np.all(policy.rho_aw_factor > 1)
    tone = OracleLQR(tone_env(23.0, 1.0, frames=2))
    quiet = OracleLQR(tone_env(23.0, 0.0, frames=2))
    for policy, env in ((tone, tone_env(23.0, 1.0, frames=2)), (quiet, tone_env(23.0, 0.0, frames=2))):
        episode(policy, env, 3, from_frame=0)
    assert np.all(tone.rung == len(tone._aw_forcing[0]) - 1) and tone.level[0] > 0.5
    assert np.all(quiet.rung == 0) and quiet.level[0] < 0.05
    A1, B1, _, _ = pointing_weights(env)
    assert cs.jump_band(A1, B1, tone.K_aw) is None


def test_the_level_counts_tones_that_can_lock_and_not_a_drift():
    """The demand is high-passed at half the lowest tone that can lock the LQR (about 1.6 Hz)
    before its median is tracked: a 0.2 Hz swing of 0.8 of full scale leaves the level near
    zero, a 12 Hz tone of the same amplitude brings it to its median (0.8 sin(pi/4))."""
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    cutoff_hz = cs.demand_cutoff(A, B, Q, R) / (2 * np.pi * env.unwrapped.timing.tf)
    assert 1.0 < cutoff_hz < 2.0
    scale = env.unwrapped.action_scale
    k = np.arange(3000)
    for f, low, high in ((0.2, 0.0, 0.15), (12.0, 0.5, 0.65)):
        policy = OracleLQR(env)
        for u in 0.8 * scale[0] * np.sin(2 * np.pi * f * 1e-3 * k):
            policy._antiwindup(np.array([u]))
        assert low <= policy.level[0] <= high, (f, policy.level)


def test_reset_and_the_open_gate_clear_the_antiwindups_state():
    env = gym.make("TipTiltMirror-v0")
    oracle = OracleLQR(env)
    oracle.act(np.array([0.0, 0.5]))  # 450 px off: saturates
    assert np.any(oracle.xi)
    oracle.reset()
    assert not np.any(oracle.xi)
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0,)))
    gated = LQRPolicy(env, est)
    gated.xi[:] = 1.0
    assert not gated.trusted()
    np.testing.assert_array_equal(gated.act({"plant": np.zeros(2), "disturbance": np.zeros(2)}), 0.0)
    assert not np.any(gated.xi)


@pytest.mark.parametrize(("value", "error"), [("mpc", InvalidValueError), ("clip", InvalidValueError),
                                              (1, InvalidInputError), (True, InvalidInputError)])
def test_bad_saturation_options_raise_naming_the_field(value, error):
    env = gym.make("TipTiltMirror-v0")
    for make in (lambda: OracleLQR(env, saturation=value), lambda: LQRPolicy(env, IBE.from_env(env), saturation=value)):
        with pytest.raises(error, match="saturation") as info:
            make()
        assert info.value.field == "saturation"


def _saturation_table():
    """``saturation_table.py`` beside this file (a script, not a package module)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("saturation_table", Path(__file__).with_name("saturation_table.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_saturation_table_measures_each_loop_against_its_unsaturated_reference():
    """The table's ratio ``(rms / r) / (rms_ref / r_ref)``: the oracle on a 23 Hz tone at full
    scale is within 2x its reference (a tone of half the scale, which does not clip); its
    plain clipped law, measured the same way, is the limit cycle (many times it)."""
    table = _saturation_table()
    ref = table.reference("oracle_lqr", 23.0, 0, 6)
    assert ref["clean"] and ref["relative"] == table.REFERENCE_SCALES[0] and ref["limited"] == 0.0
    full = table.episode("oracle_lqr", 23.0, 1.0, 0, 6)
    assert full["limited"] > 0.1 and not full["left_sensor"]  # it does saturate
    out = table.table([23.0], [1.0], [0], ["oracle_lqr"], frames=6)
    (row,) = out["rows"]
    assert row["worst_ratio"] == pytest.approx((full["rms_px"] / 1.0) / ref["per_amplitude"])
    assert row["worst_ratio"] < table.WITHIN and row["clean_references"] and row["left"] == 0
    env = tone_env(23.0, 1.0, frames=6)
    plain, _ = episode(OracleLQR(env, saturation=None), env, 0)
    assert plain / ref["per_amplitude"] > 5 * table.WITHIN
    with pytest.raises(SystemExit):
        table.main(["--tones", "23", "--amplitudes", "5"])  # beyond 4x full scale: refused before any episode


def test_a_rung_counts_only_the_forcing_at_the_known_tones():
    """With the forcing's tones known, a rung whose jump band (by the describing function)
    misses every tone's band cannot be locked by them (forcing inf); the others' forcing is at
    least the any-frequency one. The gains and factors are the ladder's own either way."""
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    gains, forcing, factors = cs.antiwindup_ladder(A, B, Q, R)
    tf = env.unwrapped.timing.tf
    for tones_hz in ((23.0,), (39.0,), (9.0, 31.0)):
        w = 2 * np.pi * np.array(tones_hz) * tf
        g, f, c = cs.antiwindup_ladder(A, B, Q, R, tones=w)
        np.testing.assert_array_equal(g, gains)
        np.testing.assert_array_equal(c, factors)
        assert np.all(f >= forcing) and np.all(f[1:] >= f[:-1]) and np.isinf(f[-1])
        assert np.isfinite(f[0])  # the plain LQR jumps from 3.2 to 51 Hz: these tones can lock it
        bands = cs.tone_bands(w)
        for i, K in enumerate(g[:-1]):
            band = cs.jump_band(A, B, K)
            if band is None or all(band[1] < lo or band[0] > hi for lo, hi in bands):
                assert np.isinf(cs.jump_forcing(A, B, K, w)), (tones_hz, i)
            else:
                assert cs.jump_forcing(A, B, K, w) >= cs.jump_forcing(A, B, K)
        assert np.any(np.isinf(f[:-1])), tones_hz  # a rung below the jump-free one is safe at them
    # the higher the tone, the sooner the ladder is safe from it
    first = [int(np.argmax(np.isinf(cs.antiwindup_ladder(A, B, Q, R, tones=[2 * np.pi * hz * tf])[1])))
             for hz in (9.0, 23.0, 47.0)]
    assert first[0] > first[1] > first[2] > 0
    for bad in (0.0, -1.0, 4.0):
        with pytest.raises(ValueError, match="tones"):
            cs.tone_bands([bad])


def test_a_tone_cancelling_loop_counts_the_rungs_forcing_at_its_tones():
    """The LQR on an estimator with tones takes its ladder's forcing at them (at the action
    rate); the oracle, which knows no tones, at every frequency."""
    env = tone_env(31.0, 1.0, frames=2)
    A, B, Q, R = pointing_weights(env)
    w = 2 * np.pi * 31.0 * env.unwrapped.timing.tf
    _, at_tone, _ = cs.antiwindup_ladder(A, B, Q, R, tones=[w])
    _, anywhere, _ = cs.antiwindup_ladder(A, B, Q, R)
    np.testing.assert_array_equal(OracleLQR(env)._aw_forcing[0, :len(anywhere)], anywhere)
    policy = LQRPolicy(env, IBE.from_env(env, disturbance=DisturbanceModel(frequencies=(31.0,))))
    np.testing.assert_array_equal(policy._aw_forcing[0, :len(at_tone)], at_tone)


def test_the_ibe_loop_cancelling_a_full_scale_tone_stays_within_2x_its_unsaturated_error():
    """A 31 Hz tone of full scale, which the IBE loop cancels with no headroom: its demand's
    peaks clip, and each clip's ``xi`` is recovered by the first rung the tone cannot lock
    (10 ms) rather than the last (85 ms: 4.7x the unsaturated error on this seed)."""
    model = DisturbanceModel(frequencies=(31.0,))
    half = tone_env(31.0, 0.5, frames=12)
    reference, limited = episode(LQRPolicy(half, IBE.from_env(half, disturbance=model)), half, 1)
    assert limited == 0.0
    env = tone_env(31.0, 1.0, frames=12)
    rms, _ = episode(LQRPolicy(env, IBE.from_env(env, disturbance=model)), env, 1)
    assert rms < 2 * reference / 0.5, (rms, reference)


@pytest.mark.slow
def test_the_default_tracking_loop_on_a_full_scale_23_hz_tone_has_no_period_three_pattern():
    """``make_policy("ibe_lqr_d")`` (its IBE fits a window of 3 frames) on a 23 Hz tone of full
    scale, seed 1: each window's arrival prior comes of one chain through the frames (its
    frame's own prior, the fit 3 frames earlier's, made 3 interleaved chains: RMS errors of
    0.09, 2.66, 1.61 px frame after frame, 1.28 px over the episode); 0.18 px now."""
    from estimators.experiments.closed_loop import make_policy

    env = tone_env(23.0, 1.0, frames=30)
    rms, _ = episode(make_policy("ibe_lqr_d", env, DisturbanceModel(frequencies=(23.0,))), env, 1)
    assert rms < 0.6, rms


@pytest.mark.slow
def test_the_default_tracking_loop_on_a_full_scale_23_hz_tone_is_not_opened_by_its_own_right_estimate():
    """``make_policy("ibe_lqr_d")`` on a 23 Hz tone of full scale, seed 3: at frame 1 the loop
    had driven the spot through part of the tone's cycle (the streak's mean 377 px, spread
    162), so the estimate's end (-14 px; the truth -4) lay beyond two spreads of the mean, and
    the supervisor opened the loop and climbed back a rung per trial: 30.9 px over the
    episode, 126x its unsaturated seeds' share. The estimate's fitted path has the streak's
    moments (376 and 162 px): it agrees, and the loop runs at 0.075 px."""
    from estimators.experiments.closed_loop import make_policy

    env = tone_env(23.0, 1.0, frames=30)
    rms, _ = episode(make_policy("ibe_lqr_d", env, DisturbanceModel(frequencies=(23.0,))), env, 3)
    assert rms < 0.6, rms
