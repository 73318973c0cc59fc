"""The batched estimator wrapper: every env's estimate equals the single wrapper's."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env
from blur_env import InvalidInputError, Timing
from blur_env.vector import TipTiltMirrorVectorEnv
from estimators import IBE, MBE1, DisturbanceModel, FastStateObservation, MomentEKF
from estimators.wrappers.vector import VectorFastStateObservation

VIBRATION = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]

CASES = {
    "MBE1": (lambda e: MBE1.from_env(e), {}, 1300),
    "moment EKF, tones, held actions, restarts": (
        lambda e: MomentEKF.from_env(e, order=2, disturbance=DisturbanceModel(frequencies=(5.0, 12.0))),
        {"disturbance": VIBRATION, "control_steps": 7, "max_frames": 2}, 400),
    "IBE, read-out delay, late start": (
        lambda e: IBE.from_env(e), {"max_frames": 3, "timing": Timing(start_step=30, readout_steps=20)}, 1300),
}
#: Held actions (7 fast steps, not a divisor of the period: agent steps straddle the periods'
#: ends) and a read-out delay (each frame used 130 steps after its exposure, its period's
#: inputs committed later): the three estimators, through several episodes.
HELD_AND_DELAYED = {"control_steps": 7, "max_frames": 3, "timing": Timing(start_step=30, readout_steps=130)}
CASES.update({
    f"{name}, held actions, read-out delay": (make, HELD_AND_DELAYED, 420)
    for name, make in (("MBE1", lambda e: MBE1.from_env(e)), ("moment EKF", lambda e: MomentEKF.from_env(e)),
                       ("IBE", lambda e: IBE.from_env(e)))
})


def _same_diagnostics(batched: dict, i: int, own: dict) -> None:
    """Env i's batched ``info["estimator"]`` is the single wrapper's: every key, numbers up to
    the batched fits' rounding (None is NaN where another env's number made the key's array
    a float one, as Gymnasium batches infos)."""
    assert {k for k in batched if not k.startswith("_")} == set(own)
    for key, value in own.items():
        assert batched[f"_{key}"][i], key
        got = batched[key][i]
        if value is None:
            assert got is None or np.isnan(got), key
        elif isinstance(value, (float, np.ndarray)):
            np.testing.assert_allclose(got, value, rtol=1e-6, atol=1e-9, err_msg=key)
        else:
            assert got == value, key


def _flat(obs):
    return np.concatenate([obs["plant"], obs["disturbance"]], axis=-1) if isinstance(obs, dict) else obs


#: the one case the fast subset runs (under 2 s; the others take longer)
FAST = "MBE1, held actions, read-out delay"


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == FAST else pytest.mark.slow)
                                  for name in CASES])
def test_every_env_gets_the_single_wrappers_estimate(name, mode):
    make, kwargs, steps = CASES[name]
    B = 3
    vec = TipTiltMirrorVectorEnv(num_envs=B, autoreset_mode=mode, **kwargs)
    wrapped = VectorFastStateObservation(vec, lambda: make(vec.env))
    singles = []
    for _ in range(B):
        env = gym.make("TipTiltMirror-v0", **kwargs)
        singles.append(FastStateObservation(env, make(env)))
    obs, info = wrapped.reset(seed=7)
    assert wrapped.observation_space.contains(obs)
    for i, w in enumerate(singles):
        o, _ = w.reset(seed=7 + i)
        np.testing.assert_array_equal(_flat(obs)[i], _flat(o))
    rng = np.random.default_rng(0)
    pending = [False] * B
    used = ends = diagnosed = 0
    for _ in range(steps):
        a = (0.3 * rng.uniform(-1, 1, size=(B, 1))).astype(np.float32)
        obs, reward, terminated, truncated, info = wrapped.step(a)
        assert wrapped.observation_space.contains(obs)
        for i, w in enumerate(singles):
            if pending[i]:  # the single env restarts as the batch does
                o, inf = w.reset()
                pending[i] = False
                if mode == "SameStep":  # the batch restarted it on the step it ended
                    continue
            else:
                o, r, te, tr, inf = w.step(a[i])
                pending[i] = te or tr
                ends += int(te or tr)
                if mode == "SameStep" and (te or tr):
                    np.testing.assert_allclose(_flat(info["final_obs"][i]), _flat(o), rtol=1e-5, atol=1e-5)
                    o, inf = w.reset()
                    pending[i] = False
            np.testing.assert_allclose(_flat(obs)[i], _flat(o), rtol=1e-5, atol=1e-5)
            assert info["estimate_frame"][i] == inf["estimate_frame"]
            used = max(used, inf["estimate_frame"])
            if "estimator" in info and info["_estimator"][i]:  # the single wrapper's diagnostics
                _same_diagnostics(info["estimator"], i, inf["estimator"])
                diagnosed += 1
    assert used >= 1 and diagnosed >= B
    if kwargs.get("max_frames", 30) <= 3:
        assert ends > 0


def test_the_batched_wrapper_trains_with_sb3():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from blur_env.sb3 import SB3VecEnvAdapter

    vec = TipTiltMirrorVectorEnv(num_envs=4, autoreset_mode="SameStep", max_frames=2, control_steps=10)
    env = SB3VecEnvAdapter(VectorFastStateObservation(vec, MBE1.from_env(vec.env)))
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, verbose=0)
    model.learn(512)
    assert model.num_timesteps >= 512
@pytest.mark.slow


def test_solve_threads_change_no_estimate(monkeypatch):
    """The IBEs' batched fits on 2 threads (batches of at most 2 fits, so a round of 5 envs has
    several) give every env the estimates and diagnostics of one thread, bit for bit, through
    start-ups, contests and restarts."""
    import estimators.core.batch as batch

    monkeypatch.setattr(batch, "MAX_BATCH", 2)
    pooled = []
    pool = batch.shared_pool
    monkeypatch.setattr(batch, "shared_pool", lambda threads: pooled.append(threads) or pool(threads))
    runs = []
    for threads in (1, 2):
        vec = TipTiltMirrorVectorEnv(num_envs=5, max_frames=3, disturbance=VIBRATION)
        wrapped = VectorFastStateObservation(vec, lambda vec=vec: IBE.from_env(vec.env), solve_threads=threads)
        assert wrapped.solve_threads == threads
        obs, _ = wrapped.reset(seed=3)
        rng = np.random.default_rng(0)
        seen, iterations = [obs], []
        for _ in range(1700):
            obs, _, _, _, info = wrapped.step((0.2 * rng.uniform(-1, 1, size=(5, 1))).astype(np.float32))
            seen.append(obs)
            if "estimator" in info:
                iterations.append(np.where(info["_estimator"], info["estimator"]["iterations"], -1))
        runs.append((np.array(seen), np.array(iterations)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert len(runs[0][1]) >= 4  # frames of two episodes of every env
    assert len(pooled) >= 4 and set(pooled) == {2}  # rounds of several batches ran on the pool


def test_bad_wrappers():
    vec = TipTiltMirrorVectorEnv(num_envs=2)
    assert 1 <= VectorFastStateObservation(vec, MBE1.from_env(vec.env)).solve_threads <= 4  # "auto"
    for bad, error in ((0, ValueError), ("all", InvalidInputError), (1.5, InvalidInputError)):
        with pytest.raises(error, match="solve_threads"):
            VectorFastStateObservation(vec, MBE1.from_env(vec.env), solve_threads=bad)
    with pytest.raises(InvalidInputError, match="TipTiltMirrorVectorEnv"):
        VectorFastStateObservation(gym.make_vec("CartPole-v1", num_envs=2), MBE1.from_env(vec.env))
    with pytest.raises(InvalidInputError, match="Estimator"):
        VectorFastStateObservation(vec, lambda: "ibe")
    other = gym.make("TipTiltMirror-v0", timing=Timing(frame_steps=200, exposure_steps=50))
    with pytest.raises(ValueError, match="timing"):
        VectorFastStateObservation(vec, MBE1.from_env(other))
    wrapped = VectorFastStateObservation(vec, MBE1.from_env(vec.env))
    with pytest.raises(ValueError, match="estimate"):
        wrapped.reset(options={"estimate": np.zeros(3)})
    with pytest.raises(ValueError, match=r"\['estimat'\]; known: \['estimate', 'state'\]"):
        wrapped.reset(options={"estimat": 1})
    obs, _ = wrapped.reset(seed=0, options={"estimate": np.full((2, 2), 0.01)})
    np.testing.assert_allclose(obs, 0.01)


def test_camera_models_compare_by_value_as_in_the_single_wrapper():
    from blur_env import Camera

    vec = TipTiltMirrorVectorEnv(num_envs=2)
    assert VectorFastStateObservation(vec, lambda: IBE.from_env(vec.env), strict=True).camera_matches
    wrong = MBE1(camera=Camera(background=250.0))
    assert not VectorFastStateObservation(vec, wrong).camera_matches  # a mismatch study: allowed, and said
    with pytest.raises(ValueError, match="strict"):
        VectorFastStateObservation(vec, wrong, strict=True)
    with pytest.raises(InvalidInputError, match="strict"):
        VectorFastStateObservation(vec, wrong, strict="yes")


def test_a_bad_guess_is_refused_before_the_env_resets():
    vec = TipTiltMirrorVectorEnv(num_envs=2)
    wrapped = VectorFastStateObservation(vec, MBE1.from_env(vec.env))
    wrapped.reset(seed=0)
    for _ in range(10):
        wrapped.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="estimate"):
        wrapped.reset(options={"estimate": [[0.0, 0.0], [1e30, 0.0]]})
    with pytest.raises(InvalidInputError, match="estimate"):
        wrapped.reset(options={"estimate": [["0.5", 0.0], [0.0, 0.0]]})
    *_, info = wrapped.step(np.zeros((2, 1)))
    assert np.all(info["step"] == 11)  # the env was not reset
    with pytest.raises(InvalidInputError, match="flatten"):
        VectorFastStateObservation(vec, MBE1.from_env(vec.env), flatten="yes")


def test_a_batchs_estimators_share_their_model_arrays():
    """Hundreds of IBEs hold one lifted model and one background basis (together about 2 MB on
    the row sensor), whether the wrapper copies an estimator or a factory makes them; the
    shared arrays are read-only."""
    vec = TipTiltMirrorVectorEnv(num_envs=3)
    for estimator in (lambda: IBE.from_env(vec.env), IBE.from_env(vec.env)):
        a, b = VectorFastStateObservation(vec, estimator).estimators[:2]
        bg = a.model.background
        assert a is not b and a.lifted is b.lifted and bg is b.model.background
        assert not (a.lifted.G.flags.writeable or bg.Bx.flags.writeable)
    other = IBE.from_env(TipTiltMirrorVectorEnv(num_envs=1, timing=Timing(frame_steps=200, exposure_steps=50)).env)
    assert other.lifted is not a.lifted and other.lifted.G.shape != a.lifted.G.shape


def test_every_estimator_is_checked_and_all_share_one_model():
    """The batch propagates every env's estimate with one model: a factory whose estimators
    differ (one with a disturbance model) is refused, and so is any estimator of the batch
    that does not fit the env, not only the first."""
    vec = TipTiltMirrorVectorEnv(num_envs=3)
    made = iter([MomentEKF.from_env(vec.env), MomentEKF.from_env(vec.env, disturbance=DisturbanceModel(bias=True)),
                 MomentEKF.from_env(vec.env)])
    with pytest.raises(ValueError, match="same plant model"):
        VectorFastStateObservation(vec, lambda: next(made))
    other = gym.make("TipTiltMirror-v0", timing=Timing(frame_steps=200, exposure_steps=50))
    made = iter([MBE1.from_env(vec.env), MBE1.from_env(vec.env), MBE1.from_env(other)])
    with pytest.raises(ValueError, match="timing"):
        VectorFastStateObservation(vec, lambda: next(made))
