"""Train PPO on the moment EKF's fast-rate state (the vibration task), then compare it with the baselines.

Needs the RL extra: ``pip install "torch==2.13.0" -e ".[rl]"``. The project's tuned settings by
default; ``--defaults``: SB3's default PPO on the registered state id
``TipTiltMirrorVibrationState-v0`` (docs/control.md, "An RL baseline", gives what each reaches).
``blur-env train`` is the same with options (``--estimator ibe`` for the IBE's state, ``--seeds K``
for K training seeds scored on held-out seeds).

    python examples/train_ppo.py [--steps 40000] [--defaults] [--out ppo-run]
"""

import argparse

from estimators.experiments.closed_loop import control_benchmark, control_table
from estimators.experiments.training import train


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--out", default="ppo-run")
    parser.add_argument("--frames", type=int, default=30, help="frames per episode")
    parser.add_argument("--defaults", action="store_true", help="SB3's default PPO on the registered state id")
    args = parser.parse_args()
    config = train("ppo", args.steps, args.out, scenario="vibration", max_frames=args.frames, defaults=args.defaults)
    print(f"trained {config['steps']} steps in {config['seconds']} s")
    result = control_benchmark(["vibration"], ["zero", "frame_rate", "ibe_lqr_d"], seeds=1,
                               env_kwargs={"max_frames": args.frames}, policy=args.out, n_jobs=1)
    print(control_table(result))


if __name__ == "__main__":
    main()
