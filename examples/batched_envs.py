"""Many mirrors at once: the batched env, every env's fast-rate estimate, and SB3 on the batch.

``gymnasium.make_vec`` builds ``TipTiltMirrorVectorEnv`` for any registered id; the batched
wrapper gives every env its estimator's fast-rate state, and ``SB3VecEnvAdapter`` hands
the batch to stable-baselines3 (optional: the ``[rl]`` extra).

    python examples/batched_envs.py [--envs 64] [--frames 10]
"""

import argparse
import time

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the ids)
from estimators import MBE1, MomentEKF
from estimators.wrappers.vector import VectorFastStateObservation


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--frames", type=int, default=10, help="frame periods to run")
    args = parser.parse_args()

    vec = gym.make_vec("TipTiltMirror-v0", num_envs=args.envs, vectorization_mode="vector_entry_point")
    wrapped = VectorFastStateObservation(vec, MomentEKF.from_env(vec.env, order=2))
    obs, info = wrapped.reset(seed=0)
    steps = args.frames * vec.env.timing.frame_steps
    C = vec.env.stacked.C
    t = time.perf_counter()
    errors = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = wrapped.step(np.zeros((args.envs, 1)))
        errors.append((obs.astype(float) - info["state"]) @ C.T)  # estimate vs truth, in px
    rate = steps * args.envs / (time.perf_counter() - t)
    e = np.concatenate(errors[3 * vec.env.timing.frame_steps:])
    print(f"{args.envs} envs, {steps} fast steps each: {rate:,.0f} env steps/s; the moment EKF's RMS output "
          f"error from frame 3 on {np.sqrt(np.mean(e ** 2)):.2f} px")

    try:
        from stable_baselines3 import PPO
    except ImportError:
        print("stable-baselines3 is not installed: pip install 'blur-env[rl]' to train on the batch")
        return
    from blur_env.sb3 import SB3VecEnvAdapter
    from blur_env.vector import TipTiltMirrorVectorEnv

    batch = TipTiltMirrorVectorEnv(8, autoreset_mode="SameStep", control_steps=10, max_frames=2)
    model = PPO("MlpPolicy", SB3VecEnvAdapter(VectorFastStateObservation(batch, MBE1.from_env(batch.env))),
                n_steps=32, batch_size=128, seed=0, verbose=0)
    model.learn(512)
    print(f"PPO ran {model.num_timesteps} agent steps on 8 batched envs through SB3VecEnvAdapter")


if __name__ == "__main__":
    main()
