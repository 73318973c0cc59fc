"""FastStateObservation over an env that holds each action for several fast steps."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401
from blur_env import Timing
from estimators import IBE, DisturbanceModel, FastStateObservation, MomentEKF


@pytest.mark.parametrize("M", [7, 10, 400])
@pytest.mark.parametrize("make", [lambda env: IBE.from_env(env),
                                  lambda env: MomentEKF.from_env(env, disturbance=DisturbanceModel(bias=True))],
                         ids=["ibe", "ekf with a bias"])
def test_held_actions_give_the_estimate_of_stepping_one_by_one(M, make, lockstep):
    timing = Timing(readout_steps=13, start_step=50)
    fine = gym.make("TipTiltMirror-v0", max_frames=4, timing=timing, disturbance={"kind": "white", "std": 0.5})
    coarse = gym.make("TipTiltMirror-v0", max_frames=4, timing=timing, disturbance={"kind": "white", "std": 0.5},
                      control_steps=M)
    a, b = FastStateObservation(fine, make(fine)), FastStateObservation(coarse, make(coarse))
    for (xa, _, _, _, ia), (xb, _, _, _, ib) in lockstep(a, b, seed=3, repeat=M):
        assert ib["step"] == ia["step"]
        xa_flat = np.concatenate([xa["plant"], xa["disturbance"]]) if isinstance(xa, dict) else xa
        xb_flat = np.concatenate([xb["plant"], xb["disturbance"]]) if isinstance(xb, dict) else xb
        np.testing.assert_allclose(xb_flat, xa_flat, rtol=1e-5, atol=1e-6)
        assert ib["estimate_frame"] == ia["estimate_frame"]
    assert ib["estimate_frame"] == 3
