"""LQR on the IBE's fast-rate estimate against vibration above the camera's Nyquist rate.

The mirror is shaken at 5 and 12 Hz; the camera delivers a frame every 400 ms (Nyquist
1.25 Hz). The IBE, told the tones' frequencies (not their amplitudes or phases), estimates
the mirror and the disturbance from each blurred frame; the LQR cancels both at 1 kHz.

    python examples/lqr_on_ibe.py [--frames 30] [--seed 0]
"""

import argparse

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the tasks)
from estimators import IBE, DisturbanceModel
from estimators.control import FrameRatePolicy, LQRPolicy, ZeroPolicy


def rms_error(env, policy, seed):
    """RMS pointing error (px) from frame 3 on, one episode."""
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=seed)
    errors = []
    while True:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        errors.append(float(np.sum(info["output"] ** 2)))
        if terminated or truncated:
            break
    return float(np.sqrt(np.mean(errors[3 * 400:])))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = gym.make("TipTiltMirrorVibration-v0", max_frames=args.frames)
    tones = DisturbanceModel(frequencies=(5.0, 12.0))
    for name, policy in [
        ("no control", ZeroPolicy(env)),
        ("tuned camera loop (tones notched)", FrameRatePolicy(env, tones)),
        ("LQR on the IBE", LQRPolicy(env, IBE.from_env(env))),
        ("LQR on the IBE with the tones modelled", LQRPolicy(env, IBE.from_env(env, disturbance=tones))),
    ]:
        print(f"{name:42s} {rms_error(env, policy, args.seed):8.2f} px RMS from frame 3")


if __name__ == "__main__":
    main()
