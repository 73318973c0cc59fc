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
    assert episode_return(model, norm, env, EVAL_SEED) == first and np.isfinite(first) and first > 0
    obs, _ = env.reset(seed=EVAL_SEED)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(norm.normalize_obs(np.asarray(obs, np.float32)[None]), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action[0])
        total, done = total + float(reward), terminated or truncated
    assert total == first


# SB3's defaults on the registered state ids, the learning curve, K training seeds -----------------
@pytest.fixture(scope="module")
def seeds_result(tmp_path_factory):
    """Two training seeds of SB3's default PPO at a tiny budget (one rollout of 2048 agent
    steps each, 2-frame episodes), scored on two held-out seeds."""
    from estimators.experiments.training import train_seeds

    out = tmp_path_factory.mktemp("seeds")
    result = train_seeds("ppo", 64, str(out), seeds=2, eval_seeds=2, max_frames=2, eval_every=1024, defaults=True,
                         reps=300)
    return out, result


@pytest.mark.slow
def test_defaults_train_sb3s_default_ppo_on_the_state_id(seeds_result):
    from stable_baselines3 import PPO

    out, result = seeds_result
    config = json.loads((out / "seed-0" / "config.json").read_text())
    assert config["hyperparameters"] == "sb3_defaults" and config["env_id"] == "TipTiltMirrorVibrationState-v0"
    assert (config["n_envs"], config["gamma"], config["steps_taken"]) == (1, 0.99, 2048)  # one default rollout
    model = PPO.load(out / "seed-0" / "model.zip", device="cpu")
    default = PPO("MlpPolicy", "Pendulum-v1", device="cpu")
    for name in ("learning_rate", "n_steps", "batch_size", "n_epochs", "gae_lambda", "ent_coef", "vf_coef",
                 "max_grad_norm"):
        assert getattr(model, name) == getattr(default, name), name
    assert float(model.policy.log_std.detach().mean()) == pytest.approx(0.0, abs=0.1)  # SB3's log_std_init 0


@pytest.mark.slow
def test_k_seeds_are_scored_on_held_out_seeds_beside_the_baselines(seeds_result):
    from estimators.experiments.closed_loop import run_loop
    from estimators.experiments.keep_best import eval_seeds
    from estimators.experiments.training import HELD_OUT_SEED

    out, result = seeds_result
    assert result["config"]["training_seeds"] == [0, 1]
    held = result["config"]["held_out_seeds"]
    assert held == [HELD_OUT_SEED, HELD_OUT_SEED + 1] and not set(held) & set(eval_seeds())
    # each number is the benchmark's own episode (run_loop), so it reproduces
    again = run_loop("policy", "vibration", held[1], {"max_frames": 2}, str(out / "seed-1"))
    assert result["runs"][1]["held_out"]["rms_px"][1] == again["rms_px"]
    zero = run_loop("zero", "vibration", held[0], {"max_frames": 2})
    assert result["baselines"]["zero"]["held_out"]["rms_px"][0] == zero["rms_px"]
    scores = np.array([r["held_out"]["rms_px"] for r in result["runs"]])
    agg = result["aggregate"]
    assert agg["mean"] == pytest.approx(scores.mean()) and agg["mean_ci"][0] <= agg["mean"] <= agg["mean_ci"][1]
    for name in ("zero", "frame_rate"):
        against = result["against"][name]
        base = result["baselines"][name]["held_out"]["rms_px"]
        assert against["difference"]["mean"] == pytest.approx(scores.mean() - np.mean(base))
    expected = result["left_sensor"] == 0 and all(a["better"] for a in result["against"].values())
    assert result["beats_baselines"] == expected


@pytest.mark.slow
def test_the_learning_curve_has_every_runs_evaluations(seeds_result):
    _, result = seeds_result
    curve = result["learning_curve"]
    assert curve["steps"] == [1024, 2048]  # every 1024 agent steps, the end included
    assert len(curve["mean"]) == len(curve["ci"]) == len(curve["per_run"]) == 2
    for mean, (low, high), runs in zip(curve["mean"], curve["ci"], curve["per_run"]):
        assert low <= mean <= high and len(runs) == 2 and mean == pytest.approx(np.mean(runs))
    assert set(curve["baselines"]) == {"zero", "frame_rate"} and all(v > 0 for v in curve["baselines"].values())


@pytest.mark.slow
def test_the_learning_curve_figure_is_written(seeds_result, tmp_path):
    from estimators.experiments.training import learning_curve_figure, train_table

    pytest.importorskip("matplotlib")
    _, result = seeds_result
    path = learning_curve_figure(result, str(tmp_path / "curve.png"))
    assert (tmp_path / "curve.png").stat().st_size > 10_000 and path.endswith("curve.png")
    table = train_table(result)
    assert "IQM" in table and "frame_rate" in table and "95 % CI" in table


def test_bad_seeds_are_refused_naming_the_field(tmp_path):
    from blur_env.errors import InvalidValueError
    from estimators.experiments.training import train_seeds

    for kwargs, field in [({"seeds": 0}, "seeds"), ({"seeds": [1, 1]}, "seeds"), ({"eval_seeds": [-1]}, "eval_seeds"),
                          ({"eval_seeds": [1000]}, "eval_seeds"), ({"eval_every": 0}, "eval_every"),
                          ({"max_frames": 1}, "max_frames")]:
        with pytest.raises(InvalidValueError) as err:
            train_seeds("ppo", 64, str(tmp_path), **kwargs)
        assert err.value.field == field
    assert not any(tmp_path.iterdir())  # refused before any run
    with pytest.raises(ValueError, match="no registered state id"):
        train("ppo", 64, str(tmp_path / "b"), scenario="band_limited", defaults=True)


def test_a_state_id_agent_sees_in_the_benchmark_what_it_saw_in_training():
    """TrainedPolicy rebuilds a state-id run's observation on the benchmark's fast-step env
    (state_observation) and scales its action to the task's full scale (action_fraction): the
    same vector the registered id gives at the same step."""
    from estimators.experiments.scenarios import SCENARIOS
    from estimators.experiments.training import STATE_IDS, action_fraction, state_observation

    for scenario, env_id in STATE_IDS.items():
        fraction = np.float32(action_fraction(scenario)[0])
        registered = gym.make(env_id, max_frames=2)
        fast = state_observation(gym.make("TipTiltMirror-v0", disturbance=SCENARIOS[scenario], max_frames=2))
        a, _ = registered.reset(seed=3)
        b, _ = fast.reset(seed=3)
        assert registered.observation_space == fast.observation_space
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        for _ in range(30):  # 30 agent steps = 300 fast steps, the action held
            action = np.array([0.2], np.float32)
            a, *_ = registered.step(action)
            for _ in range(10):
                b, *_ = fast.step(action * fraction)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_train_seeds_from_the_command_line(tmp_path, capsys):
    from blur_env.files import read_manifest

    out = tmp_path / "seeds"
    assert cli.main(["train", "--seeds", "2", "--steps", "64", "--n-envs", "1", "--frames", "2", "--scenario", "none",
                     "--eval-every", "64", "--eval-seeds", "1", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "IQM" in text and "beats every baseline" in text
    data = json.loads((out / "results.json").read_text())
    assert data["config"]["training_seeds"] == [0, 1] and data["config"]["hyperparameters"] == "tuned"
    listed = {f["path"] for f in read_manifest(out)["files"]}
    assert {"results.json", "learning_curve.png", "seed-0/model.zip", "seed-1/config.json"} <= listed


@pytest.mark.parametrize("argv, message", [
    (["--defaults", "--scenario", "band_limited"], "has none"),
    (["--defaults", "--estimator", "ibe"], "--estimator ibe contradicts it"),
    (["--defaults", "--control-steps", "5"], "--control-steps 5 contradicts it"),
    (["--eval-seeds", "3"], "--eval-seeds needs --seeds K"),
    (["--seeds", "2", "--eval-every", "0"], "the learning curve needs evaluations"),
    (["--seeds", "0"], "must be >= 1"),
    (["--seeds", "3", "--seed", "990"], "must stay below 1000"),
    (["--seeds", "2", "--frames", "1"], "needs >= 2 frames"),
])
def test_bad_train_arguments_exit_2_before_the_run(argv, message, tmp_path, capsys, monkeypatch):
    from estimators.experiments import training

    def ran(*args, **kwargs):
        raise AssertionError("the run started")

    monkeypatch.setattr(training, "train", ran)
    monkeypatch.setattr(training, "train_seeds", ran)
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", *argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_the_command_line_knows_trainings_defaults():
    from estimators.experiments import training

    assert cli.DEFAULT_EVAL_SEEDS == training.DEFAULT_EVAL_SEEDS
    assert cli.STATE_SCENARIOS == tuple(training.STATE_IDS)
