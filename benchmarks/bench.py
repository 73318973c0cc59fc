"""Benchmarks (run on demand, not in the test suite): ``python benchmarks/bench.py``.

Every figure is a median over repeats, with its baseline measured in the same run:

- env fast steps per second vs ``gymnasium.make("CartPole-v1")``;
- one 1 x 1600 frame (Ne = 100) vs the dense eq. 10; a 128 x 128 two-axis frame;
- IBE warm-start update (row sensor; 128 x 128 two axes) vs scipy least_squares with a
  numerical Jacobian on the dense renderer;
- MomentEKF update (if present).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from scipy.optimize import least_squares

import blur_env
from blur_env import Camera, GaussianKernel, render, render_dense
from estimators import IBE


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def steps_per_second(env, steps: int) -> float:
    env.reset(seed=0)
    actions = [env.action_space.sample() for _ in range(1000)]
    t = time.perf_counter()
    for i in range(steps):
        _, _, term, trunc, _ = env.step(actions[i % 1000])
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def bench_env(rounds: int, steps: int) -> None:
    # interleaved rounds, the ratio taken per round: a shared machine drifts between rounds
    ours, cart = [], []
    for _ in range(rounds):
        cart.append(steps_per_second(gym.make("CartPole-v1"), steps))
        ours.append(steps_per_second(gym.make("TipTiltMirror-v0"), steps))
    o, c = np.median(ours), np.median(cart)
    ratio = np.median(np.array(ours) / np.array(cart))
    print(f"env steps/s        TipTiltMirror-v0 {o:9.0f}   CartPole-v1 {c:9.0f}   "
          f"ratio {ratio:.2f} (median of {rounds} rounds)")


def bench_render(repeats: int) -> None:
    k = GaussianKernel()
    rng = np.random.default_rng(0)
    pos = np.stack([800 + rng.uniform(-250, 250, 100), np.zeros(100)], axis=-1)
    fast = median_time(lambda: render(pos, k, (1, 1600), 1e-3), repeats)
    dense = median_time(lambda: render_dense(pos, k, (1, 1600), 1e-3), max(5, repeats // 10))
    print(f"frame 1x1600 Ne=100 fast {fast * 1e6:8.0f} us   dense {dense * 1e6:8.0f} us   "
          f"speed-up {dense / fast:.1f}x")
    k2 = GaussianKernel(3.0, 30000.0, (64, 64))
    pos2 = 64 + rng.uniform(-30, 30, (100, 2))
    fast2 = median_time(lambda: render(pos2, k2, (128, 128), 1e-3), repeats)
    dense2 = median_time(lambda: render_dense(pos2, k2, (128, 128), 1e-3), 5)
    print(f"frame 128x128 2-axis fast {fast2 * 1e6:7.0f} us   dense {dense2 * 1e6:8.0f} us   "
          f"speed-up {dense2 / fast2:.1f}x")


def _scene(camera, axes, rng):
    est = IBE(camera=camera, axes=axes, horizon=1)
    x = np.tile([1.2, 0.25], axes) * (1 if axes == 1 else 0.08)
    us = rng.normal(0, 20, size=(400, axes))
    img = camera.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng)
    return est, x, us, img


def bench_ibe(repeats: int) -> None:
    rng = np.random.default_rng(1)
    for name, cam, axes in [
        ("IBE 1x1600", Camera(), 1),
        ("IBE 128x128 2-axis", Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))), 2),
    ]:
        est, x, us, img = _scene(cam, axes, rng)
        # warm start: the prior a frame of propagation would give, 1 % off
        prior = x * 1.01

        def ours():
            est.reset(x0=prior)
            est.update(img, us)

        t_ours = median_time(ours, repeats)
        iters = est.diagnostics.iterations
        L = est.lifted

        def resid(th):
            pos = cam.positions(L.exposure_outputs(th, us))
            return (render_dense(pos, cam.kernel, cam.shape, 1e-3) + cam.background - img).ravel()

        t_base = median_time(lambda: least_squares(resid, prior, method="lm"), 3, warmup=1)
        print(f"{name:20s} warm update {t_ours * 1e3:7.2f} ms ({iters} GN it.)   "
              f"least_squares+dense {t_base * 1e3:8.1f} ms   speed-up {t_base / t_ours:.0f}x")


def bench_ibe_online(frames: int) -> None:
    """Online IBE: each update warm-starts from the previous frame's propagated estimate."""
    rng = np.random.default_rng(4)
    for name, cam, axes in [
        ("1x1600", Camera(), 1),
        ("128x128 2-axis", Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))), 2),
    ]:
        for horizon in (1, 2):
            est = IBE(camera=cam, axes=axes, horizon=horizon)
            L = est.lifted
            x = np.tile([1.2, 0.25], axes) * (1 if axes == 1 else 0.08)
            seq = []
            for _ in range(frames):
                us = rng.normal(0, 20, size=(400, axes))
                seq.append((cam.capture(L.exposure_outputs(x, us), 1e-3, rng), us))
                x = L.next_start(x, us)
            times, iters = [], []
            for _ in range(3):
                est.reset()
                for j, (img, us) in enumerate(seq):
                    t = time.perf_counter()
                    est.update(img, us)
                    if j >= 2:  # past the cold start
                        times.append(time.perf_counter() - t)
                        iters.append(est.diagnostics.iterations)
            print(f"IBE online {name:15s} horizon {horizon}: update {np.median(times) * 1e3:6.2f} ms "
                  f"(median of {len(times)}, {np.median(iters):.0f} GN it.)")


def bench_ekf(repeats: int) -> None:
    try:
        from estimators import MomentEKF
    except ImportError:
        print("MomentEKF          not available")
        return
    rng = np.random.default_rng(2)
    cam = Camera()
    est = MomentEKF(camera=cam, order=2)
    x = np.array([1.2, 0.25])
    us = rng.normal(0, 20, size=(400, 1))
    img = cam.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng)
    est.reset(x0=x * 1.01)

    def upd():
        est.update(img, us)

    t = median_time(upd, repeats)
    print(f"MomentEKF order 2  update {t * 1e6:8.0f} us")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    r = 20 if args.quick else 100
    print(f"blur-env {blur_env.__version__}, numpy {np.__version__}; medians")
    bench_env(5 if args.quick else 11, 20000 if args.quick else 30000)
    bench_render(r)
    bench_ibe(max(10, r // 4))
    bench_ibe_online(10 if args.quick else 30)
    bench_ekf(r)


if __name__ == "__main__":
    main()
