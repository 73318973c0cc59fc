"""The closed loop's disturbance scenarios: one table, read by ``control`` and ``train`` alike."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from scipy.linalg import expm

from blur_env import BandLimited, Drift, SweptVibration, Vibration, White
from blur_env.errors import InvalidInputError
from estimators.core.disturbance_model import DisturbanceModel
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
    """The ``_d`` estimators know the tones' frequencies and the bias, not the tones'
    amplitudes; the scenario's band-limited noise (5 Hz, above the 400 ms frames' Nyquist
    rate) is white to the frames: no model."""
    vibration, drift = scenarios.SCENARIOS["vibration"], scenarios.SCENARIOS["drift"]
    band = scenarios.SCENARIOS["band_limited"]
    assert isinstance(vibration, Vibration) and isinstance(drift, Drift) and isinstance(band, BandLimited)
    assert scenarios.MODELS["vibration"] == DisturbanceModel(frequencies=tuple(vibration.frequencies))
    assert scenarios.MODELS["drift"] == DisturbanceModel(frequencies=(drift.frequency,), bias=True)
    assert band.cutoff >= 0.5 / scenarios.FRAME_PERIOD and scenarios.MODELS["band_limited"] is None
    assert scenarios.SCENARIOS["none"] is scenarios.MODELS["none"] is None
    for name, disturbance in scenarios.SCENARIOS.items():
        assert scenarios.MODELS[name] == scenarios.implied_model(disturbance), name


@pytest.mark.parametrize("cutoff", [0.5, 1.0, 2.0, 5.0, 40.0])
def test_the_band_limited_model_is_the_noises_own_state(cutoff):
    """Over one fast step the model's band-limited state decays as the env's noise does,
    ``exp(A_d Tf) = alpha = exp(-2 pi f_c Tf)``, its prior std is the noise's stationary std,
    and its input enters where the noise does (``h = 1``)."""
    noise = BandLimited(std=3.5, cutoff=cutoff)
    model = scenarios.implied_model(noise, frame_period=1e-3)  # 1 ms frames: every band below Nyquist
    tf = gym.make("TipTiltMirror-v0").unwrapped.timing.tf
    state = noise.init(np.random.default_rng(0), 1, tf)
    np.testing.assert_allclose(expm(model.dynamics() * tf), [[state["alpha"]]], rtol=1e-12)
    assert model.std == noise.std and model.n_states == 1 and model.h.tolist() == [1.0]
    assert not model.frequencies and not model.bias


def test_implied_models_of_every_disturbance_kind():
    swept = SweptVibration(frequencies=(7.0, 19.0), amplitudes=(1.0, 2.0), sweeps=(0.1, 0.0))
    assert scenarios.implied_model(swept) == DisturbanceModel(frequencies=(7.0, 19.0))
    assert scenarios.implied_model(Drift(offset=3.0, amplitude=0.0, frequency=0.0)) == DisturbanceModel(bias=True)
    assert scenarios.implied_model(White(std=2.0)) is None and scenarios.implied_model(None) is None
    assert scenarios.implied_model(BandLimited(std=0.0, cutoff=3.0)) is None  # no noise: no state to track
    # 400 ms frames: a band below their 1.25 Hz Nyquist rate is tracked, a wider one is white to them
    assert scenarios.implied_model(BandLimited(std=10.0, cutoff=1.0)) == DisturbanceModel(cutoff=1.0, std=10.0)
    assert scenarios.implied_model(BandLimited(std=10.0, cutoff=5.0)) is None
    assert scenarios.MODELS["band_limited"] is None
    with pytest.raises(InvalidInputError, match="disturbance") as info:
        scenarios.implied_model("vibration")
    assert info.value.field == "disturbance"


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
