"""The closed loop's disturbance scenarios: one table, read by ``control`` and ``train`` alike."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from blur_env import BandLimited, Drift, Vibration
from estimators.experiments import agents, closed_loop, scenarios, training


def test_control_and_training_read_the_same_scenarios():
    assert training.SCENARIOS is scenarios.SCENARIOS
    assert agents.SCENARIOS is scenarios.SCENARIOS and agents.MODELS is scenarios.MODELS
    # the closed loop reads the one table (its names are the ones it knows) and does not
    # re-export it: scenarios.py is where it is imported from
    assert not {"SCENARIOS", "MODELS"} & set(closed_loop.__all__)
    with pytest.raises(ValueError, match=f"known: {', '.join(scenarios.SCENARIOS)}$"):
        closed_loop.control_benchmark(scenarios=["nope"], seeds=[0])
    assert list(scenarios.MODELS) == list(scenarios.SCENARIOS) == ["none", "vibration", "drift", "band_limited"]


def test_each_model_has_its_scenarios_structure_not_its_amplitudes():
    """The ``_d`` estimators know the tones' frequencies and the bias, nothing else; the
    5 Hz band forgets itself between frames, so it gets no model."""
    vibration, drift = scenarios.SCENARIOS["vibration"], scenarios.SCENARIOS["drift"]
    assert isinstance(vibration, Vibration) and isinstance(drift, Drift)
    assert isinstance(scenarios.SCENARIOS["band_limited"], BandLimited)
    assert scenarios.MODELS["vibration"].frequencies == tuple(vibration.frequencies)
    assert scenarios.MODELS["drift"].frequencies == (drift.frequency,) and scenarios.MODELS["drift"].bias
    assert scenarios.SCENARIOS["none"] is scenarios.MODELS["none"] is scenarios.MODELS["band_limited"] is None


def test_each_scenario_disturbs_the_plant():
    """The same seed and no action: every scenario but ``none`` moves the mirror away from
    the undisturbed path."""
    paths = {}
    for name, disturbance in scenarios.SCENARIOS.items():
        env = gym.make("TipTiltMirror-v0", disturbance=disturbance, max_frames=1)
        env.reset(seed=3)
        outputs = [env.step(np.zeros(env.action_space.shape, np.float32))[4]["output"] for _ in range(200)]
        paths[name] = np.asarray(outputs, float)
        env.close()
    for name in ("vibration", "drift", "band_limited"):
        assert np.max(np.abs(paths[name] - paths["none"])) > 1.0, name


def test_the_scenarios_and_the_closed_loop_import_neither_training_nor_sb3():
    """The cycle is gone: the closed loop loads training (and stable-baselines3) only to run
    a trained agent."""
    code = ("import sys\nimport estimators.experiments.closed_loop\n"
            "print(sorted(m for m in sys.modules if m in ('estimators.experiments.training', 'stable_baselines3')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr
