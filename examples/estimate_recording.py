"""Run an estimator on a recording: here one made by the simulator, or your own ``.npz``.

A recording (docs/recording.md) holds the frames, the inputs of every fast step, the
camera and plant model, and optionally the truth; no simulator is needed to read it.

    python examples/estimate_recording.py [RECORDING.npz] [--frames 10]
"""

import argparse
import os
import tempfile

import numpy as np

from estimators import IBE, MomentEKF, Recording
from estimators.experiments import paper_setup
from estimators.experiments.logs import record


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", nargs="?", help="a .npz recording (default: one simulated here)")
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    path = args.recording
    if path is None:
        path = os.path.join(tempfile.mkdtemp(), "run.npz")
        record(paper_setup(frames=args.frames), seed=0).save(path)
    rec = Recording.load(path)
    print(f"{path}: {rec.n_frames} frames of {rec.camera.shape}, truth: {rec.has_truth}")
    for est in (IBE(**rec.model_kwargs()), MomentEKF(**rec.model_kwargs(), order=2)):
        result = est.run(rec.frames, rec.inputs)
        line = f"{type(est).__name__:10s} x_post(last) = {np.round(result.x_post[-1], 4)}"
        if rec.has_truth:
            N = rec.inputs.shape[1]
            y = (result.trajectory[: rec.n_frames * N] - rec.states[: rec.n_frames * N]) @ est.lifted.C.T
            line += f"   output error {np.sqrt(np.mean(y[3 * N:] ** 2)):.3f} px RMS from frame 3"
        print(line)


if __name__ == "__main__":
    main()
