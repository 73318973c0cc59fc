"""Command line: ``blur-env simulate``."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np

from .camera import Camera
from .kernel import GaussianKernel

__all__ = ["main", "excitation", "run_episode"]


def excitation(k: np.ndarray | int, tf: float, axes: int) -> np.ndarray:
    """The documented excitation of ``simulate``: normalized actions at fast step ``k``.

    ``a(k) = 0.3 sin(2 pi 1 Hz t) + 0.2 sin(2 pi 7 Hz t)`` on the first axis (t = k Tf), a
    quarter period later on the second: below and above the mirror's 3.2 Hz resonance.
    """
    t = np.asarray(k, dtype=float) * tf
    a = 0.3 * np.sin(2 * np.pi * 1.0 * t) + 0.2 * np.sin(2 * np.pi * 7.0 * t)
    b = 0.3 * np.cos(2 * np.pi * 1.0 * t) + 0.2 * np.cos(2 * np.pi * 7.0 * t)
    return np.stack([a, b][:axes], axis=-1).astype(np.float32)


def run_episode(env: gym.Env, seed: int) -> dict:
    """One episode under :func:`excitation`; returns frames, their paths and timing."""
    _, info = env.reset(seed=seed)
    base = env.unwrapped
    frames, paths, outputs = [], [], []
    steps, done = 0, False
    t0 = time.perf_counter()
    while not done:
        obs, _, terminated, truncated, info = env.step(excitation(steps, base.timing.tf, base.axes))
        steps += 1
        outputs.append(info["output"])
        if info["frame_ready"]:
            frames.append(obs["image"])
            paths.append(base.frame_path)
        done = terminated or truncated
    elapsed = time.perf_counter() - t0
    return {
        "frames": np.array(frames),
        "paths": paths,
        "outputs": np.array(outputs),
        "steps": steps,
        "seconds": elapsed,
        "terminated": bool(terminated),
    }


def _plot(result: dict, env: gym.Env, path: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SystemExit("blur-env simulate needs matplotlib: pip install 'blur-env[plot]'") from exc
    frames = result["frames"]
    base = env.unwrapped
    fig, ax = plt.subplots(figsize=(10, 6))
    if base.camera.shape[0] == 1:
        strip = frames[:, 0, :]
        ax.imshow(strip, aspect="auto", cmap="gray", interpolation="nearest",
                  extent=(-0.5, strip.shape[1] - 0.5, len(strip) - 0.5, -0.5))
        for j, p in enumerate(result["paths"]):
            ax.plot(p[:, 0], j - 0.5 + (np.arange(len(p)) + 0.5) / len(p), color="tab:red", lw=0.8)
        ax.set_xlabel(r"$\eta_x$ (pixel)")
        ax.set_ylabel("frame j (time runs down within each frame)")
    else:
        strip = np.concatenate(list(frames), axis=1)
        ax.imshow(strip, cmap="gray", interpolation="nearest")
        W = base.camera.shape[1]
        for j, p in enumerate(result["paths"]):
            ax.plot(p[:, 0] + j * W, p[:, 1], color="tab:red", lw=0.8)
        ax.set_xlabel("frames side by side")
    ax.set_title("blur-env simulate: blurred frames, true exposure paths in red")
    fig.tight_layout()
    tmp = tempfile.NamedTemporaryFile(
        dir=os.path.dirname(os.path.abspath(path)) or ".", suffix=".png", delete=False
    )
    tmp.close()
    try:
        fig.savefig(tmp.name, dpi=110)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp.name, 0o666 & ~umask)  # a temporary file is private; the picture is not
        os.replace(tmp.name, path)  # never leave a half-written picture behind
    finally:
        if os.path.exists(tmp.name):
            os.unlink(tmp.name)
        plt.close(fig)


def _simulate(args: argparse.Namespace) -> int:
    kwargs: dict = {"axes": args.axes, "max_frames": args.frames}
    if args.axes == 2:
        kwargs["camera"] = Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))
    env = gym.make("TipTiltMirror-v0", **kwargs)
    result = run_episode(env, args.seed)
    if args.out:
        _plot(result, env, args.out)
    y = result["outputs"]
    print(f"frames delivered : {len(result['frames'])}")
    print(f"fast steps       : {result['steps']} ({'terminated' if result['terminated'] else 'truncated'})")
    print(f"fast steps / s   : {result['steps'] / result['seconds']:.0f}")
    print(f"output range (px): {y.min():.1f} .. {y.max():.1f}")
    if args.out:
        print(f"picture          : {args.out}")
    env.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    import blur_env  # noqa: F401  (registers the env)

    parser = argparse.ArgumentParser(prog="blur-env", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="one episode on defaults under a documented excitation")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--frames", type=int, default=30, help="frames per episode (default 30)")
    sim.add_argument("--axes", type=int, choices=(1, 2), default=1)
    sim.add_argument("--out", default="simulate.png", help="picture path ('' for none)")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    return _simulate(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
