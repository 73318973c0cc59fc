"""SB3VecEnvAdapter (blur_env.sb3): stable-baselines3's VecEnv over a batched env, and the
clear ImportError of the module where stable-baselines3 is missing."""

import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

from blur_env import InvalidInputError
from blur_env.vector import TipTiltMirrorVectorEnv


def _without_sb3(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter in which importing stable_baselines3 fails (a None
    in ``sys.modules`` makes any import of it raise ImportError, as if it were not installed)."""
    prelude = "import sys\nsys.modules['stable_baselines3'] = None\n"
    return subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=300)


def test_without_sb3_the_module_says_what_to_install():
    done = _without_sb3("""
        try:
            import blur_env.sb3
        except ImportError as exc:
            assert isinstance(exc.__cause__, ImportError), exc.__cause__
            print("ImportError:", exc)
        else:
            print("imported without stable-baselines3")
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ImportError: blur_env.sb3 needs stable-baselines3")
    assert 'pip install "blur-env[rl]"' in done.stdout


def test_without_sb3_the_simulator_and_the_batch_still_work():
    done = _without_sb3("""
        import gymnasium as gym
        import numpy as np
        import blur_env.vector
        assert not hasattr(blur_env.vector, "SB3VecEnvAdapter")  # it lives in blur_env.sb3 only
        vec = gym.make_vec("TipTiltMirror-v0", num_envs=2, vectorization_mode="vector_entry_point")
        vec.reset(seed=0)
        print(vec.step(np.zeros((2, 1)))[1].shape)
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(2,)"


def test_the_adapter_is_a_top_level_class_of_its_module():
    sb3 = pytest.importorskip("blur_env.sb3")
    assert sb3.SB3VecEnvAdapter.__qualname__ == "SB3VecEnvAdapter"
    assert sb3.SB3VecEnvAdapter.__module__ == "blur_env.sb3" and sb3.__all__ == ["SB3VecEnvAdapter"]


@pytest.mark.slow
def test_sb3_trains_on_the_adapter():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv

    from blur_env.sb3 import SB3VecEnvAdapter

    vec = TipTiltMirrorVectorEnv(num_envs=4, autoreset_mode="SameStep", max_frames=1, control_steps=20)
    env = SB3VecEnvAdapter(vec)
    assert isinstance(env, VecEnv) and env.num_envs == 4
    env.seed(3)
    obs = env.reset()
    assert obs["image"].shape == (4, 1, 1600) and obs["image"].flags.writeable
    obs, rewards, dones, infos = env.step(np.zeros((4, 1), np.float32))
    assert rewards.dtype == np.float32 and dones.dtype == bool and len(infos) == 4
    for _ in range(30):
        obs, rewards, dones, infos = env.step(np.zeros((4, 1), np.float32))
        if dones.any():
            break
    assert dones.all()  # the 1-frame episodes end together (20 fast steps an action)
    assert all(i["TimeLimit.truncated"] and i["terminal_observation"]["frame_age"][0] > 0 for i in infos)
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, verbose=0)
    model.learn(256)
    assert model.num_timesteps >= 256
    with pytest.raises(ValueError, match="SameStep"):
        SB3VecEnvAdapter(TipTiltMirrorVectorEnv(num_envs=2))
    with pytest.raises(InvalidInputError, match="VectorEnv"):
        SB3VecEnvAdapter(gym.make("TipTiltMirror-v0"))


def test_the_adapter_passes_sb3_reset_options_to_the_batch():
    pytest.importorskip("stable_baselines3")
    from blur_env.sb3 import SB3VecEnvAdapter

    vec = TipTiltMirrorVectorEnv(num_envs=3, autoreset_mode="SameStep")
    env = SB3VecEnvAdapter(vec)
    x0 = np.array([0.5, -0.2])
    env.set_options({"state": x0})  # one dict for all envs, as SB3 allows
    env.reset()
    np.testing.assert_array_equal(vec._Z[:, :2], np.tile(x0, (3, 1)))
    env.reset()  # options apply to one reset, as in SB3
    assert not np.allclose(vec._Z[:, :2], np.tile(x0, (3, 1)))
    env.set_options([{"state": x0}, {"state": -x0}, {"state": 2 * x0}])
    env.reset()
    np.testing.assert_array_equal(vec._Z[:, :2], [x0, -x0, 2 * x0])
    env.set_options([{"state": x0}, {}, {"state": x0}])
    with pytest.raises(ValueError, match="same keys"):
        env.reset()


def test_the_adapter_acts_on_the_whole_batch_or_says_it_cannot():
    """SB3's per-env calls on one batch: for every env, or a clear error (never a silent reset
    of all envs for ``indices=[0]``); ``env_is_wrapped`` sees the batch's vector wrappers;
    a Dict-observation Gymnasium vector env's final observations reach SB3 as dicts."""
    pytest.importorskip("stable_baselines3")
    from gymnasium.vector import AutoresetMode
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    from blur_env.sb3 import SB3VecEnvAdapter

    env = SB3VecEnvAdapter(RecordEpisodeStatistics(TipTiltMirrorVectorEnv(num_envs=3, autoreset_mode="SameStep")))
    env.reset()
    assert env.env_is_wrapped(RecordEpisodeStatistics) == [True] * 3
    assert env.env_is_wrapped(TipTiltMirrorVectorEnv) == [True] * 3 and env.env_is_wrapped(gym.Wrapper) == [False] * 3
    names = env.env_method("__str__", indices=[2, 0, 1])  # every env named: one call, its result for each
    assert len(names) == 3 and len(set(names)) == 1
    with pytest.raises(ValueError, match=r"env_method: indices=\[0\]"):
        env.env_method("reset", indices=[0])
    with pytest.raises(ValueError, match="set_attr"):
        env.set_attr("foo", 1, indices=1)
    env.set_attr("foo", 1)
    assert env.get_attr("foo", indices=[1]) == [1]
    sync = SB3VecEnvAdapter(gym.make_vec("TipTiltMirror-v0", num_envs=2, vectorization_mode="sync",
                                         vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
                                         max_frames=1, control_steps=200))
    sync.reset()
    sync.step(np.zeros((2, 1), np.float32))
    _, _, dones, infos = sync.step(np.zeros((2, 1), np.float32))
    assert dones.all() and all(isinstance(i["terminal_observation"], dict) for i in infos)
    assert infos[0]["terminal_observation"]["image"].shape == (1, 1600)
