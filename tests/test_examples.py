"""Every script in examples/ runs as a user runs it, on a tiny budget."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

RUNS = {
    "lqr_on_ibe.py": ["--frames", "4"],
    "custom_estimator.py": ["--frames", "4"],
    "estimate_recording.py": ["--frames", "4"],
    "train_ppo.py": ["--steps", "128", "--frames", "2"],
    "batched_envs.py": ["--envs", "8", "--frames", "4"],
    "cleanrl_ppo.py": ["--total-timesteps", "256", "--num-steps", "128", "--num-minibatches", "4",
                       "--update-epochs", "2", "--max-frames", "2", "--eval-episodes", "1"],
}


def test_every_example_is_run_here():
    assert {p.name for p in EXAMPLES.glob("*.py")} == set(RUNS)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(RUNS))
def test_example_runs(script, tmp_path):
    if script == "train_ppo.py":
        pytest.importorskip("stable_baselines3")
    if script == "cleanrl_ppo.py":
        pytest.importorskip("torch")
    args = RUNS[script] + (["--out", str(tmp_path / "run")] if script == "train_ppo.py" else [])
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "px" in proc.stdout or "x_post" in proc.stdout or "mean return" in proc.stdout
