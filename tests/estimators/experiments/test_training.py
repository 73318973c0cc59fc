"""``blur-env train`` on a tiny budget, and the saved agent evaluated beside the baselines."""

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from estimators import cli  # noqa: E402
from estimators.experiments.closed_loop import control_benchmark  # noqa: E402
from estimators.experiments.training import TrainedPolicy, make_training_env, train  # noqa: E402


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    # the IBE's state here (the default-budget test below trains on the default, the EKF's)
    config = train("ppo", 256, str(out), scenario="vibration", estimator="ibe", n_envs=2, max_frames=2)
    assert config["policy"] == "MlpPolicy" and config["fps"] > 0 and config["estimator"] == "ibe"
    return out


@pytest.mark.slow
def test_a_run_directory_holds_the_model_its_statistics_and_logs(run_dir):
    assert {p.name for p in run_dir.iterdir()} >= {"model.zip", "vecnormalize.pkl", "config.json", "tb"}
    config = json.loads((run_dir / "config.json").read_text())
    assert config["scenario"] == "vibration" and config["control_steps"] == 10 and config["gamma"] == 0.99
    assert any((run_dir / "tb").iterdir())  # TensorBoard's event files


@pytest.mark.slow
def test_the_best_evaluated_agent_is_kept(tmp_path):
    config = train("ppo", 512, str(tmp_path), scenario="none", n_envs=2, max_frames=1, eval_every=128)
    steps = [step for step, _ in config["evaluations"]]
    assert steps == sorted(steps) and len(steps) >= 4 and steps[-1] >= 512  # every 128 steps and at the end
    best = max(config["evaluations"], key=lambda e: e[1])
    assert config["kept_step"] == best[0] and config["eval_seconds"] > 0
    assert (tmp_path / "model.zip").is_file() and (tmp_path / "vecnormalize.pkl").is_file()
    plain = train("ppo", 128, str(tmp_path / "last"), scenario="none", n_envs=1, max_frames=1, eval_every=0)
    assert "evaluations" not in plain and (tmp_path / "last" / "model.zip").is_file()


def test_the_agent_speaks_the_policy_interface(run_dir):
    env = gym.make("TipTiltMirror-v0", max_frames=2)
    policy = TrainedPolicy(env, str(run_dir))
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=0)
    actions = []
    for _ in range(30):
        action, state = policy.predict(obs)
        assert state is None and env.action_space.contains(action)
        actions.append(action.copy())
        obs, *_ = loop.step(action)
    assert all(np.array_equal(actions[0], a) for a in actions[:10])  # held for control_steps fast steps


def test_the_agent_is_benchmarked_beside_the_baselines(run_dir, tmp_path):
    result = control_benchmark(["vibration"], ["zero"], seeds=1, env_kwargs={"max_frames": 2}, n_jobs=1,
                               policy=str(run_dir / "model.zip"))
    assert set(result["scenarios"]["vibration"]) == {"zero", "policy"}
    with pytest.raises(ValueError, match="not a blur-env train directory"):
        control_benchmark(["none"], ["zero"], seeds=1, policy=str(tmp_path / "nowhere"))


def test_the_training_env_passes_sb3s_checker():
    from stable_baselines3.common.env_checker import check_env

    check_env(make_training_env("drift", "ekf", max_frames=2), warn=True)


@pytest.mark.slow
def test_train_and_control_from_the_command_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # control writes ./control by default
    out = tmp_path / "agent"
    assert cli.main(["train", "--steps", "128", "--n-envs", "1", "--frames", "2", "--scenario", "none",
                     "--out", str(out), "--no-progress"]) == 0
    assert "blur-env control --scenarios none --policy" in capsys.readouterr().out
    assert cli.main(["control", "--scenarios", "none", "--controllers", "zero", "--frames", "2", "--seeds", "1",
                     "--jobs", "1", "--policy", str(out), "--json", "--no-progress"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert "policy" in data["scenarios"]["none"]
    assert (tmp_path / "control" / "manifest.json").is_file()


@pytest.mark.slow
def test_the_default_budget_learns_to_beat_no_control_and_the_camera_loop(tmp_path):
    """PPO on ``blur-env train``'s defaults (40 000 agent steps through the moment EKF, 16
    envs, seed 0, about 20 s), evaluated as ``blur-env control`` does (the vibration task,
    seeds 0 to 2): it never leaves the sensor and its mean RMS from frame 3 is below 0.8x no
    control's and the camera loop's (docs/control.md: 26.7 px against 42.6 and 57.7)."""
    from estimators.experiments.closed_loop import run_loop
    from estimators.experiments.training import DEFAULT_STEPS

    config = train("ppo", DEFAULT_STEPS, str(tmp_path))
    assert (config["estimator"], config["n_envs"]) == ("ekf", 16)
    runs = {c: [run_loop(c, "vibration", s, {}, str(tmp_path) if c == "policy" else None) for s in range(3)]
            for c in ("policy", "zero", "frame_rate")}
    assert not any(r["left_sensor"] for rs in runs.values() for r in rs)
    rms = {c: float(np.mean([r["rms_px_steady"] for r in rs])) for c, rs in runs.items()}
    assert rms["policy"] < 0.8 * min(rms["zero"], rms["frame_rate"]), rms


def test_training_imports_without_sb3_and_its_evaluations_say_what_to_install():
    """Without stable-baselines3 the training module still imports (its env builders need no
    SB3); the evaluations' module, which imports SB3 at its top, says what to install."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "sys.modules['stable_baselines3'] = None  # as if not installed: importing it raises ImportError\n"
        "import estimators.experiments.training\n"
        "try:\n"
        "    import estimators.experiments.keep_best\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "need stable-baselines3: pip install 'blur-env[rl]'" in proc.stdout


def test_an_evaluation_episode_is_deterministic():
    """The evaluations score an agent on fixed seeds: the same agent, statistics and seed give
    the same return, the sum of the episode's rewards."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from estimators.experiments.keep_best import EVAL_SEED, episode_return

    def make():
        return make_training_env("vibration", "mbe1", max_frames=1)

    norm = VecNormalize(DummyVecEnv([make]))
    model = PPO("MlpPolicy", norm, n_steps=64, batch_size=64, seed=0, device="cpu")
    env = make()
    first = episode_return(model, norm, env, EVAL_SEED)
    assert episode_return(model, norm, env, EVAL_SEED) == first and np.isfinite(first) and first < 0
    obs, _ = env.reset(seed=EVAL_SEED)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(norm.normalize_obs(np.asarray(obs, np.float32)[None]), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action[0])
        total, done = total + float(reward), terminated or truncated
    assert total == first
