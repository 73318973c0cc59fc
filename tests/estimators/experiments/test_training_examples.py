"""The shipped training recipes run as a user runs them: the CleanRL-style script and every RL Zoo
file (examples/zoo/*.yml) through rl_zoo3, on a tiny budget."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
ZOO = ROOT / "examples" / "zoo"
STATE_IDS = ("TipTiltMirrorState-v0", "TipTiltMirrorVibrationState-v0", "TipTiltMirrorDriftState-v0")
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # torch on one thread: a tiny net


def _run(args, cwd, timeout=600):
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=ENV)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


def test_every_zoo_file_names_every_state_id_and_the_algorithm_it_is_for():
    yaml = pytest.importorskip("yaml")

    files = sorted(ZOO.glob("*.yml"))
    assert {f.stem for f in files} >= {"ppo", "sac", "td3", "a2c"}
    for f in files:
        params = yaml.safe_load(f.read_text())
        assert set(params) == set(STATE_IDS), f.name
        for sid in STATE_IDS:
            assert params[sid]["policy"] == "MlpPolicy" and params[sid]["n_timesteps"] > 0
        assert f"--algo {f.stem} " in f.read_text() and "--gym-packages estimators" in f.read_text()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "a2c"])
def test_each_zoo_file_trains_through_the_rl_zoo(algo, tmp_path):
    """``python -m rl_zoo3.train --algo ALGO --env TipTiltMirrorVibrationState-v0 --gym-packages
    estimators --conf-file examples/zoo/ALGO.yml``, the budget cut to a few hundred agent steps
    on 2-frame episodes: it trains and saves the agent where the Zoo does."""
    pytest.importorskip("rl_zoo3")
    sid = "TipTiltMirrorVibrationState-v0"
    args = ["-m", "rl_zoo3.train", "--algo", algo, "--env", sid, "--gym-packages", "estimators",
            "--conf-file", str(ZOO / f"{algo}.yml"), "-n", "300", "--eval-freq", "-1", "-f", str(tmp_path),
            "--env-kwargs", "max_frames:2", "--seed", "0"]
    if algo in ("sac", "td3"):  # gradient steps within the tiny budget
        args += ["--hyperparams", "learning_starts:100"]
    proc = _run(args, tmp_path)
    assert "You must use MultiInputPolicy" not in proc.stderr
    run = tmp_path / algo / f"{sid}_1"
    assert (run / f"{sid}.zip").is_file()
    # the Zoo's agent scored as the benchmark scores the others
    from estimators.experiments.closed_loop import run_loop
    from estimators.experiments.training import import_zoo_run

    config = import_zoo_run(str(run), str(tmp_path / "agent"))
    assert (config["algo"], config["scenario"], config["model"]) == (algo, "vibration", f"{sid}.zip")
    episode = run_loop("policy", "vibration", 2000, {"max_frames": 2}, str(tmp_path / "agent"))
    assert episode["steps"] > 0 and np.isfinite(episode["rms_px"])


def test_a_folder_that_is_no_zoo_run_is_refused(tmp_path):
    pytest.importorskip("stable_baselines3")
    from estimators.experiments.training import import_zoo_run

    with pytest.raises(ValueError, match="is not an RL Zoo run"):
        import_zoo_run(str(tmp_path / "ppo" / "CartPole-v1_1"), str(tmp_path / "out"))
    empty = tmp_path / "ppo" / "TipTiltMirrorVibrationState-v0_1"
    empty.mkdir(parents=True)
    with pytest.raises(ValueError, match="holds no agent"):
        import_zoo_run(str(empty), str(tmp_path / "out"))


@pytest.mark.slow
def test_the_cleanrl_script_learns_on_a_tiny_budget_and_writes_its_curve(tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "curve.csv"
    proc = _run([str(ROOT / "examples" / "cleanrl_ppo.py"), "--total-timesteps", "256", "--num-steps", "128",
                 "--num-envs", "2", "--num-minibatches", "4", "--update-epochs", "2", "--max-frames", "2",
                 "--eval-episodes", "1", "--seed", "3", "--csv", str(out)], tmp_path)
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == ["global_step", "episodic_return", "episodic_length"]
    steps = [int(r["global_step"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] <= 256
    # a fast step's reward is at most 1, an agent step's (10 fast steps) at most 10
    assert all(0 < float(r["episodic_return"]) <= 10 * int(r["episodic_length"]) for r in rows)
    assert "held-out seeds 2000..2000: mean return" in proc.stdout
    again = tmp_path / "again.csv"
    _run([str(ROOT / "examples" / "cleanrl_ppo.py"), "--total-timesteps", "256", "--num-steps", "128",
          "--num-envs", "2", "--num-minibatches", "4", "--update-epochs", "2", "--max-frames", "2",
          "--eval-episodes", "0", "--seed", "3", "--csv", str(again)], tmp_path)
    assert again.read_text() == out.read_text()  # seeded: the same run twice


def test_the_cleanrl_script_refuses_bad_flags(tmp_path):
    pytest.importorskip("torch")
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "cleanrl_ppo.py"), "--num-steps", "0"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path, env=ENV)
    assert proc.returncode == 2 and "--num-steps must be >= 1, got 0" in proc.stderr
