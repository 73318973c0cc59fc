"""Benchmarks (run on demand, not in the test suite): ``python benchmarks/bench.py``.

Every figure is a median over repeats, with its baseline measured in the same run:

- env fast steps per second vs ``gymnasium.make("CartPole-v1")``;
- ``FastStateObservation`` with the IBE, MomentEKF and MBE1 vs the raw env on the same
  seeds, and per fast step the env's time, the estimator's updates and the wrapper's own;
- one 1 x 1600 frame (Ne = 100) vs the dense eq. 10; a 128 x 128 two-axis frame;
- IBE warm-start update (row sensor; 128 x 128 two axes) vs scipy least_squares with a
  numerical Jacobian on the dense renderer;
- IBE cold start (``reset()`` then one ``update``) on default-env frames vs the warm online
  update on the same episodes;
- IBE online update (row; 128 x 128 two axes) vs one render + its Jacobian of the IBE's
  own problem on the same frames;
- IBE online update with a noise-free camera;
- IBE online update with the robust background (stray light in the world, not in the
  model) vs ``background=None, use_prior=False`` (the paper's IBE) on the same frames;
- the unknown background's cost: the default IBE vs ``background=None`` on the same frames;
- MomentEKF update vs filterpy's ``ExtendedKalmanFilter.update`` alone on the same inputs;
- ``--sb3`` (alone): SB3 PPO training steps per second on ``blur-env train``'s env vs
  PPO on Pendulum-v1, interleaved, at 4 envs and 16 (``blur-env train``'s), with PPO's
  own rate on an idle VecEnv (the bound on any env's);
- ``--vector`` (alone): the batched env's fast steps per second at 64 and 256 envs vs
  Gymnasium's batched CartPole, the batched updates (``estimators.core.batch``: IBE, MBE1,
  moment EKF) vs their own, the batched wrapper's fast steps per second (the IBE's on its
  default solve threads and on one), the memory a 256-env batch holds (bare and with the
  IBE wrapper), and SB3 PPO on ``SB3VecEnvAdapter`` (16 envs) vs a ``DummyVecEnv`` of 16
  single envs (with the ratio a free env would give).

Issue 26's table: every run ends with the rows it measured, each with its value, its bound
or peer measured in the same run, the target and a met / NOT met verdict (``--all`` runs the
three parts, so one run gives every row). Absolute targets are the issue's, set on another
machine; where the issue names a bound the verdict also reads the target as a ratio to it
(the machine's speed cancels), and the table says which reading each verdict is.

``--threads N`` sets the BLAS threads (OPENBLAS/OMP/MKL_NUM_THREADS) before numpy loads: on
a loaded 2-core machine OpenBLAS's default threads can make small products 100x slower.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from dataclasses import dataclass


def _threads_arg(argv: list[str]) -> str | None:
    """``--threads N`` / ``--threads=N`` from the command line (read before numpy is imported)."""
    for i, a in enumerate(argv):
        if a.startswith("--threads="):
            return a.split("=", 1)[1]
        if a == "--threads" and i + 1 < len(argv):
            return argv[i + 1]
    return None


if __name__ == "__main__" and _threads_arg(sys.argv[1:]) is not None:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = _threads_arg(sys.argv[1:])

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import blur_env  # noqa: E402
from blur_env import Camera, GaussianKernel, StrayLight, compiled, render, render_dense  # noqa: E402
from blur_env.vector import TipTiltMirrorVectorEnv  # noqa: E402
from estimators import IBE  # noqa: E402
from estimators.experiments.episode import frame_periods  # noqa: E402


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


@dataclass(frozen=True)
class Row:
    """One row of issue 26's table as this run measured it."""

    figure: str
    value: str
    bound: str
    target: str
    met: bool | None  # None: a reference row (no target of its own)
    reading: str = ""  # how the verdict reads the target (absolute, ratio to the bound)


#: The issue's rows, in its order (the table is printed in it).
ISSUE_ROWS = (
    "one frame render, 1 x 1600, Ne = 100",
    "default IBE online update, 1 x 1600",
    "default IBE online, 128 x 128 two axes",
    "with unknown stray light, 1 x 1600 / 128 x 128",
    "the unknown background's cost",
    "IBE cold start, first update",
    "FastStateObservation with the IBE",
    "MomentEKF update",
    "batched env, 256 envs, image observations",
    "batched IBE wrapper, 256 envs",
    "SB3 PPO through the IBE, 16 envs",
    "peer: scipy.optimize.least_squares on the dense model",
)
ROWS: dict[str, Row] = {}


def row(figure: str, value: str, bound: str, target: str, met: bool | None, reading: str = "") -> None:
    """Record a row of the table (``figure`` one of :data:`ISSUE_ROWS`)."""
    assert figure in ISSUE_ROWS, figure
    ROWS[figure] = Row(figure, value, bound, target, met, reading)


def _met(ok: bool | None) -> str:
    return "-" if ok is None else ("met" if ok else "NOT met")


def print_table() -> None:
    """The rows this run measured, in the issue's order (markdown)."""
    if not ROWS:
        return
    print("\nthe speed targets, this run (each bound or peer measured in the same run):\n")
    print("| figure | this run | bound or peer (same run) | target | verdict |")
    print("|---|---|---|---|---|")
    for name in ISSUE_ROWS:
        r = ROWS.get(name)
        if r is not None:
            verdict = _met(r.met) + (f" ({r.reading})" if r.reading else "")
            print(f"| {r.figure} | {r.value} | {r.bound} | {r.target} | {verdict} |")
    missing = [n for n in ISSUE_ROWS if n not in ROWS]
    if missing:
        print(f"\nnot measured in this run (see --all): {'; '.join(missing)}")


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


def _episode_time(env, seed: int) -> tuple[float, int]:
    """Wall time and fast steps of one whole default episode (30 frames), zero actions."""
    env.reset(seed=seed)
    a = np.zeros(env.action_space.shape, np.float32)
    n, done = 0, False
    t = time.perf_counter()
    while not done:
        _, _, term, trunc, _ = env.step(a)
        n += 1
        done = term or trunc
    return time.perf_counter() - t, n


class _TimedUpdates:
    """An estimator's ``update`` with its wall time summed (the wrapper calls ``update``)."""

    def __init__(self, est):
        self.update, self.seconds = est.update, 0.0
        est.update = self

    def __call__(self, image, inputs):
        t = time.perf_counter()
        try:
            return self.update(image, inputs)
        finally:
            self.seconds += time.perf_counter() - t


def bench_wrapper(rounds: int) -> None:
    """``FastStateObservation(env, X.from_env(env))`` against the raw env on the same seeds,
    interleaved, the ratio per episode; and what the wrapper adds on top of the estimator:
    the wrapped episode's time less the raw env's and less the estimator's updates, per
    fast step."""
    from estimators import MBE1, FastStateObservation, MomentEKF

    ratios, own = {}, {}
    for cls in (IBE, MomentEKF, MBE1):
        raw, wrapped, extra, upd, raw_step = [], [], [], [], []
        for seed in range(rounds):
            t_raw, n = _episode_time(gym.make("TipTiltMirror-v0"), seed)
            env = gym.make("TipTiltMirror-v0")
            est = cls.from_env(env)
            timed = _TimedUpdates(est)
            t_w, n_w = _episode_time(FastStateObservation(env, est), seed)
            raw.append(n / t_raw)
            wrapped.append(n_w / t_w)
            raw_step.append(t_raw / n)
            upd.append(timed.seconds / n_w)
            extra.append((t_w - timed.seconds) / n_w - t_raw / n)
        ratios[cls.__name__] = ratio = float(np.median(np.array(wrapped) / np.array(raw)))
        own[cls.__name__] = (float(np.median(extra)), float(np.median(upd)), float(np.median(raw_step)))
        print(f"wrapper {cls.__name__:10s} fast steps/s {np.median(wrapped):9.0f}   raw env "
              f"{np.median(raw):9.0f}   ratio {ratio:.2f} (median of {rounds} episodes)   "
              f"per fast step: env {own[cls.__name__][2] * 1e6:5.2f} us, estimator updates "
              f"{own[cls.__name__][1] * 1e6:5.2f} us, the wrapper's own {own[cls.__name__][0] * 1e6:5.2f} us   "
              f"target >= 0.6x {'met' if ratio >= 0.6 else 'NOT met'}")
    w, u, e = own["IBE"]
    # the ratio the IBE would give with a free wrapper (its updates and the env alone)
    free = e / (e + u)
    row("FastStateObservation with the IBE", f"{ratios['IBE']:.2f}x the raw env",
        f"MBE1 {ratios['MBE1']:.2f}x, MomentEKF {ratios['MomentEKF']:.2f}x; per fast step the env "
        f"{e * 1e6:.2f} us, the IBE's updates {u * 1e6:.2f} us, the wrapper's own {w * 1e6:.2f} us "
        f"(a free wrapper: {free:.2f}x)", ">= 0.6x", ratios["IBE"] >= 0.6, "ratio")


def bench_render(repeats: int) -> None:
    k = GaussianKernel()
    rng = np.random.default_rng(0)
    pos = np.stack([800 + rng.uniform(-250, 250, 100), np.zeros(100)], axis=-1)
    fast = median_time(lambda: render(pos, k, (1, 1600), 1e-3), repeats)
    dense = median_time(lambda: render_dense(pos, k, (1, 1600), 1e-3), max(5, repeats // 10))
    print(f"frame 1x1600 Ne=100 fast {fast * 1e6:8.0f} us   dense {dense * 1e6:8.0f} us   "
          f"speed-up {dense / fast:.1f}x   ({_path_name()})")
    if compiled.enabled():  # the numpy path in the same run, and a batch of 256 frames both ways
        batch = np.stack([pos + [rng.uniform(-100, 100), 0.0] for _ in range(256)])
        on = median_time(lambda: render(batch, k, (1, 1600), 1e-3), max(3, repeats // 10))
        previous = compiled.set_enabled(False)
        try:
            one = median_time(lambda: render(pos, k, (1, 1600), 1e-3), repeats)
            off = median_time(lambda: render(batch, k, (1, 1600), 1e-3), max(3, repeats // 10))
        finally:
            compiled.set_enabled(previous)
        print(f"frame 1x1600 Ne=100 numpy path {one * 1e6:8.0f} us ({one / fast:.1f}x the compiled); 256 frames "
              f"compiled {on * 1e3:.1f} ms, numpy {off * 1e3:.1f} ms ({off / on:.1f}x)")
        # with its Jacobians, as the IBE's Gauss-Newton iteration renders it: two state
        # tangents and the kernel's brightness and widths (the free nuisance)
        T = np.zeros((100, 2, 2))
        T[:, 0, 0], T[:, 0, 1] = 1.0, np.linspace(0.0, 0.1, 100)
        jac = dict(tangents=T, kernel_jacobian=True, tol=1e-9)
        j_on = median_time(lambda: render(pos, k, (1, 1600), 1e-3, **jac), repeats)
        previous = compiled.set_enabled(False)
        try:
            j_off = median_time(lambda: render(pos, k, (1, 1600), 1e-3, **jac), repeats)
        finally:
            compiled.set_enabled(previous)
        print(f"frame 1x1600 Ne=100 with its Jacobians (2 tangents, the kernel's 3): compiled {j_on * 1e6:6.0f} us "
              f"({j_on / fast:.1f}x the image alone), numpy path {j_off * 1e6:6.0f} us ({j_off / j_on:.1f}x)")
    row("one frame render, 1 x 1600, Ne = 100", f"{fast * 1e6:.0f} us",
        f"dense eq. 10: {dense * 1e3:.1f} ms ({dense / fast:.0f}x slower)", "(the unit of the rows below)", None)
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
    """The IBE's warm-start update (the prior 1 % off) against ``least_squares`` with a
    numerical Jacobian on the dense renderer, the same frame."""
    rng = np.random.default_rng(1)
    leads = []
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
        leads.append((name, t_ours, t_base))
    row("peer: scipy.optimize.least_squares on the dense model",
        " / ".join(f"IBE {b / o:.0f}x faster" for _, o, b in leads) + " (1 x 1600 / 128 x 128)",
        " / ".join(f"least_squares {b * 1e3:.0f} ms, IBE {o * 1e3:.2f} ms" for _, o, b in leads),
        "keep the lead (36x, 211x on the machine the targets were set on)", all(b > o for _, o, b in leads))


def render_jacobian_time(est, img, us, theta, repeats: int) -> float:
    """One render of the IBE's frame and its Jacobian, as a Gauss-Newton iteration of the
    estimator's own problem makes them (``estimators.ibe.problem.WindowProblem.residual``
    with the Jacobian: the streak, its state columns and, with the free nuisance, the
    kernel's; the unknown background's image added): the bound of one iteration."""
    from estimators.ibe.problem import Entry, WindowProblem

    prob = WindowProblem(est.model, [Entry(np.asarray(img, float), us, None, None)], None, None)
    c = np.zeros(est.model.nb)
    return median_time(lambda: prob.residual(theta, c, True), repeats)


def bench_ibe_online(frames: int) -> None:
    """Online IBE: each update warm-starts from the previous frame's propagated estimate;
    against one render + its Jacobian on the same frames (horizon 1, the default)."""
    rng = np.random.default_rng(4)
    for name, cam, axes, target in [
        ("1x1600", Camera(), 1, 1.0e-3),
        ("128x128 2-axis", Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))), 2, 2.5e-3),
    ]:
        for horizon in (1, 2):
            est = IBE(camera=cam, axes=axes, horizon=horizon)
            L = est.lifted
            x = np.tile([1.2, 0.25], axes) * (1 if axes == 1 else 0.08)
            seq = []
            for _ in range(frames):
                us = rng.normal(0, 20, size=(400, axes))
                seq.append((cam.capture(L.exposure_outputs(x, us), 1e-3, rng), us, x))
                x = L.next_start(x, us)
            times, iters = [], []
            for _ in range(3):
                est.reset()
                for j, (img, us, _) in enumerate(seq):
                    t = time.perf_counter()
                    est.update(img, us)
                    if j >= 2:  # past the cold start
                        times.append(time.perf_counter() - t)
                        iters.append(est.diagnostics.iterations)
            t = float(np.median(times))
            if horizon == 1:  # the bound, on the sequence's frames (their own states)
                unit = float(np.median([render_jacobian_time(est, img, us, xj, 20) for img, us, xj in seq[2::4]]))
            bound = f"   one render + its Jacobian {unit * 1e3:5.2f} ms   ratio {t / unit:.1f}x" if horizon == 1 else ""
            print(f"IBE online {name:15s} horizon {horizon}: update {t * 1e3:6.2f} ms "
                  f"(median of {len(times)}, {np.median(iters):.0f} GN it.){bound}")
            if horizon != 1:
                continue
            if axes == 1:
                row("default IBE online update, 1 x 1600", f"{t * 1e3:.2f} ms ({np.median(iters):.0f} GN it.)",
                    f"one render + its Jacobian {unit * 1e3:.2f} ms: {t / unit:.1f}x",
                    "<= 1.0 ms, and <= 3x one render + Jacobian", t <= target and t <= 3 * unit,
                    f"1.0 ms {_met(t <= target)}, 3x {_met(t <= 3 * unit)}")
            else:
                row("default IBE online, 128 x 128 two axes", f"{t * 1e3:.2f} ms ({np.median(iters):.0f} GN it.)",
                    f"one render + its Jacobian {unit * 1e3:.2f} ms: {t / unit:.1f}x", "<= 2.5 ms", t <= target,
                    "absolute")


# --- default-env frames and the online loop ------------------------------------------------

ACTION_STD = 0.06  # normalized actions, about the physical N(0, 20) inputs used above
STRAY = StrayLight(peak=333.0, center=(0.0, 0.0), sigma=600.0)  # a third of the streak's peak
SQUARE = dict(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))


def env_frames(env, seed: int, frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``frames`` (image, the period's N inputs) pairs of an episode from ``env.reset(seed=seed)``.

    Small random actions; the episode's own frames (its camera, noise and stray light).
    """
    return frame_periods(env, seed, frames, np.random.default_rng(1000 + seed), ACTION_STD)


def _contest(est) -> bool:
    """The update opened or decided a start-up / re-acquisition contest."""
    d = est.diagnostics
    return bool(d.extra.get("contest")) or d.extra.get("hypotheses", 1) > 1


class Online:
    """Timings of one estimator run online over episodes: each update warm from the last."""

    def __init__(self, est, skip: int = 2):
        self.est, self.skip = est, skip  # skip: the cold start and the start-up's second frame
        self.times: list[float] = []
        self.iters: list[int] = []
        self.contests = 0

    def run(self, seq) -> None:
        est = self.est
        est.reset()
        for j, (img, us) in enumerate(seq):
            t = time.perf_counter()
            est.update(img, us)
            dt = time.perf_counter() - t
            if j >= self.skip:
                self.times.append(dt)
                self.iters.append(est.diagnostics.iterations)
                self.contests += _contest(est)

    @property
    def median(self) -> float:
        return float(np.median(self.times))

    def summary(self) -> str:
        return (f"{self.median * 1e3:6.2f} ms (median of {len(self.times)}, {np.median(self.iters):.0f} GN it., "
                f"{self.contests} in contests)")


def _verdict(t: float, target: float) -> str:
    return f"target <= {target * 1e3:g} ms {'met' if t <= target else 'NOT met'}"


def bench_cold_start(seeds: int, frames: int, repeats: int = 3) -> None:
    """First update after ``reset()`` vs the warm online update on the same episodes: the
    paper's row and the 128 x 128 two-axis sensor ("everywhere")."""
    got = []
    for name, kwargs in (("1x1600", {}), ("128x128 2-axis", dict(camera=Camera(**SQUARE), axes=2))):
        env = gym.make("TipTiltMirror-v0", **kwargs)
        est = IBE.from_env(env)
        seqs = [env_frames(env, s, frames) for s in range(seeds)]
        cold, iters = [], []
        warm = Online(est)
        for seq in seqs:  # interleaved: the machine drifts
            img, us = seq[0]
            for _ in range(repeats):
                est.reset()
                t = time.perf_counter()
                est.update(img, us)
                cold.append(time.perf_counter() - t)
            iters.append(est.diagnostics.iterations)
            warm.run(seq)
        c = float(np.median(cold))
        got.append((name, c, warm.median))
        print(f"IBE cold start {name:15s} first update {c * 1e3:6.2f} ms (median of {seeds} frames x {repeats}; "
              f"{np.median(iters):.0f} GN it. on the best)   "
              f"warm online {warm.median * 1e3:5.2f} ms   cold/warm {c / warm.median:.1f}x   {_verdict(c, 5e-3)}")
    row("IBE cold start, first update", " / ".join(f"{c * 1e3:.2f} ms" for _, c, _ in got) + " (1 x 1600 / 128 x 128)",
        "warm update " + " / ".join(f"{w * 1e3:.2f} ms ({c / w:.1f}x)" for _, c, w in got), "<= 5 ms everywhere",
        all(c <= 5e-3 for _, c, _ in got), "absolute")


def bench_noise_free(seeds: int, frames: int) -> None:
    """Online update on the row with a camera without read, shot or quantization noise."""
    cam = Camera(read_noise=0.0, gain=None, background=0.0, bits=None)
    env = gym.make("TipTiltMirror-v0", camera=cam)
    on = Online(IBE.from_env(env))
    for s in range(seeds):
        on.run(env_frames(env, s, frames))
    print(f"IBE noise-free camera 1x1600 online update {on.summary()}   {_verdict(on.median, 2e-3)}")


def bench_robust_background(seeds: int, frames: int) -> None:
    """Online update with the spline background, stray light in the world but not in the model.

    Baseline on the same frames: the paper's IBE, ``background=None, use_prior=False``.
    """
    got = []
    for name, cam, axes, target in [
        ("1x1600", Camera(stray_light=STRAY), 1, 1.2e-3),
        ("128x128 2-axis", Camera(**SQUARE, stray_light=STRAY), 2, 3e-3),
    ]:
        env = gym.make("TipTiltMirror-v0", camera=cam, axes=axes)
        ours = Online(IBE.from_env(env))  # the model has no stray light: background "auto" -> spline
        paper = Online(IBE.from_env(env, background=None, use_prior=False))
        for s in range(seeds):
            seq = env_frames(env, s, frames)
            ours.run(seq)
            paper.run(seq)
        got.append((ours.median, paper.median, target))
        print(f"IBE stray light {name:15s} online update {ours.summary()}   "
              f"background=None,use_prior=False {paper.summary()}   ratio {ours.median / paper.median:.2f}   "
              f"{_verdict(ours.median, target)}")
    row("with unknown stray light, 1 x 1600 / 128 x 128", " / ".join(f"{o * 1e3:.2f}" for o, _, _ in got) + " ms",
        "the paper's IBE (background=None, use_prior=False) " + " / ".join(f"{p * 1e3:.2f}" for _, p, _ in got)
        + " ms", "<= 1.2 / 3 ms", all(o <= t for o, _, t in got), "absolute")


def bench_background_cost(seeds: int, frames: int) -> None:
    """What the unknown background costs: the default IBE (its spline background on: the
    model has no stray light) against ``background=None`` on the same default-env frames
    (no stray light in the world either), per episode interleaved; the ratio of medians."""
    got = []
    for name, kwargs in (("1x1600", {}), ("128x128 2-axis", dict(camera=Camera(**SQUARE), axes=2))):
        env = gym.make("TipTiltMirror-v0", **kwargs)
        ours, none = Online(IBE.from_env(env)), Online(IBE.from_env(env, background=None))
        for s in range(seeds):
            seq = env_frames(env, s, frames)
            ours.run(seq)
            none.run(seq)
        got.append((name, ours.median, none.median))
        print(f"IBE background cost {name:15s} default (spline background) {ours.summary()}   "
              f"background=None {none.summary()}   ratio {ours.median / none.median:.2f}   target <= 1.3x "
              f"{'met' if ours.median <= 1.3 * none.median else 'NOT met'}")
    row("the unknown background's cost", " / ".join(f"{o / n:.2f}x" for _, o, n in got) + " (1 x 1600 / 128 x 128)",
        "the no-background update " + " / ".join(f"{n * 1e3:.2f} ms (with it {o * 1e3:.2f})" for _, o, n in got),
        "<= 1.3x", all(o <= 1.3 * n for _, o, n in got), "ratio")


def bench_ekf(repeats: int) -> None:
    """MomentEKF's whole update (order 2, the row) against filterpy's
    ``ExtendedKalmanFilter.update`` alone with the same prior, moments, Jacobian and noise
    (the step the update is built around; its inputs precomputed), interleaved in rounds."""
    from filterpy.kalman import ExtendedKalmanFilter

    from estimators import MomentEKF

    rng = np.random.default_rng(2)
    cam = Camera()
    est = MomentEKF(camera=cam, order=2)
    x = np.array([1.2, 0.25])
    us = rng.normal(0, 20, size=(400, 1))
    img = cam.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng)
    est.reset(x0=x * 1.01)
    prior, P = est.x_next.copy(), est.P_next.copy()
    sc = est._scale
    z = est.measure(img) / sc
    H = est.jacobian(prior, us) / sc[:, None]
    h = est.h(prior, us) / sc
    R = (est.noise_cov(img) + est.linearization_cov(prior, us, P)) / est._scale2
    ref = ExtendedKalmanFilter(dim_x=est.nx, dim_z=est.dim_z)

    def filterpy_update():
        ref.x, ref.P = prior.copy(), P.copy()
        ref.update(z, lambda _: H, lambda _: h, R=R)

    def numpy_update():
        previous = compiled.set_enabled(False)
        try:
            est.update(img, us)
        finally:
            compiled.set_enabled(previous)

    ours, fp, plain = [], [], []
    for _ in range(5):  # interleaved rounds: the machine drifts
        ours.append(median_time(lambda: est.update(img, us), max(4, repeats // 5)))
        fp.append(median_time(filterpy_update, max(4, repeats // 5)))
        if compiled.enabled():  # the numpy path's update in the same round
            plain.append(median_time(numpy_update, max(4, repeats // 5)))
    t, f = float(np.median(ours)), float(np.median(fp))
    print(f"MomentEKF order 2  update {t * 1e6:8.0f} us   filterpy's update alone {f * 1e6:6.0f} us   "
          f"ratio {t / f:.1f}x   target <= 60 us {'met' if t <= 60e-6 else 'NOT met'}, "
          f"<= 3x filterpy's (60 / 20 us) {'met' if t <= 3 * f else 'NOT met'}   ({_path_name()})")
    if plain:
        p = float(np.median(plain))
        print(f"MomentEKF order 2  update on the numpy path {p * 1e6:6.0f} us ({p / f:.1f}x filterpy's, "
              f"{p / t:.1f}x the compiled)")
    row("MomentEKF update", f"{t * 1e6:.0f} us", f"filterpy's update alone {f * 1e6:.0f} us: {t / f:.1f}x",
        "<= 60 us (against filterpy's 20 us there: <= 3x filterpy's)", t <= 60e-6 and t <= 3 * f,
        f"60 us {_met(t <= 60e-6)}, 3x {_met(t <= 3 * f)}")


def bench_compare(rounds: int) -> None:
    """``blur-env compare`` on its defaults (5 seeds x 30 frames, 4 estimator runs each), in process."""
    from estimators.experiments import compare

    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        compare()
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    verdict = "met" if t <= 30 else "NOT met"
    print(f"blur-env compare defaults  {t:6.2f} s (median of {rounds})   target <= 30 s {verdict}")


def _sb3_fps(make, steps: int, n_envs: int = 4) -> float:
    """SB3 PPO agent steps per second, set up as ``blur-env train`` does (VecNormalize, its settings):
    ``make`` gives one env (run in SB3's DummyVecEnv), or the string ``"ibe"``/``"ekf"``: the
    training batch through the adapter, as ``blur-env train`` runs it."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from blur_env.sb3 import SB3VecEnvAdapter
    from estimators.experiments.training import DEFAULT_GAMMA, algo_settings, make_training_vec_env

    if isinstance(make, str):
        batch = SB3VecEnvAdapter(make_training_vec_env("vibration", make, n_envs))
        batch.seed(0)
        venv = VecNormalize(batch, gamma=DEFAULT_GAMMA)
    else:
        venv = VecNormalize(make_vec_env(make, n_envs=n_envs, seed=0), gamma=DEFAULT_GAMMA)
    model = PPO("MlpPolicy", venv, gamma=DEFAULT_GAMMA, seed=0, verbose=0, device="cpu",
                **algo_settings("ppo", n_envs, steps))
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t)


def _ppo_floor_fps(steps: int, n_envs: int) -> float:
    """PPO's own agent steps per second with ``blur-env train``'s settings on a VecEnv that
    does nothing (the task's spaces, 1200-step episodes): what no env can beat."""
    from idle_vec_env import IdleVecEnv
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from estimators.experiments.training import DEFAULT_GAMMA, algo_settings, make_training_env

    single = make_training_env("vibration", "ekf")
    idle = IdleVecEnv(n_envs, single.observation_space, single.action_space)
    model = PPO("MlpPolicy", VecNormalize(idle, gamma=DEFAULT_GAMMA), gamma=DEFAULT_GAMMA, seed=0, verbose=0,
                device="cpu", **algo_settings("ppo", n_envs, steps))
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t)


def bench_sb3(rounds: int, steps: int) -> None:
    """SB3 PPO training on the wrapped task (``blur-env train``'s env: vibration, 10 fast
    steps per action, through the moment EKF, its default, or the IBE) against PPO on
    Pendulum-v1 with as many envs, in interleaved rounds; the ratio per round. At 4 envs
    and 16 (``blur-env train``'s default); with PPO's own rate on an idle VecEnv, the bound
    on any env's. ``steps`` is for 4 envs; a larger batch runs proportionally more, so
    every env sees as many frames (start-ups amortize alike)."""
    try:
        import torch
    except ImportError:
        print("sb3: skipped (no torch; pip install -e '.[rl]')")
        return
    from estimators.experiments.training import DEFAULT_ESTIMATOR, DEFAULT_N_ENVS

    torch.set_num_threads(1)
    for n_envs in (4, 16):
        n_steps = steps * n_envs // 4
        rows = {"ibe": [], "ekf": []}
        pend, idle = [], []
        for _ in range(rounds):
            pend.append(_sb3_fps(lambda: gym.make("Pendulum-v1"), n_steps, n_envs))
            idle.append(_ppo_floor_fps(n_steps, n_envs))
            for est in rows:
                rows[est].append(_sb3_fps(est, n_steps, n_envs))
        ratios = {est: float(np.median(np.array(fps) / np.array(pend))) for est, fps in rows.items()}
        if n_envs == 16:
            row("SB3 PPO through the IBE, 16 envs", f"{ratios['ibe']:.2f}x PPO on Pendulum-v1",
                f"the EKF route {ratios['ekf']:.2f}x; PPO alone on an idle VecEnv "
                f"{float(np.median(np.array(idle) / np.array(pend))):.2f}x", ">= 0.6x", ratios["ibe"] >= 0.6, "ratio")
        for est, fps in rows.items():
            ratio = ratios[est]
            default = "  (blur-env train's default)" if (est, n_envs) == (DEFAULT_ESTIMATOR, DEFAULT_N_ENVS) else ""
            print(f"SB3 PPO {n_envs:2d} envs on the task through {est:3s}  {np.median(fps):6.0f} steps/s   Pendulum-v1 "
                  f"{np.median(pend):6.0f}   ratio {ratio:.2f} (median of {rounds} rounds of {n_steps})   "
                  f"{_verdict_ratio(ratio, 0.6 if est == 'ibe' else 0.8)}{default}")
        print(f"SB3 PPO {n_envs:2d} envs on an idle VecEnv (PPO alone)  {np.median(idle):6.0f} steps/s   Pendulum-v1 "
              f"at {np.median(np.array(pend) / np.array(idle)):.2f}x of it")


def _path_name() -> str:
    """Which row renderer runs: the compiled kernel (numba) or numpy."""
    return "compiled row kernel" if compiled.enabled() else "numpy path"


def _vector_rate(vec, steps: int) -> float:
    """Env fast steps per second of a vector env (all its envs), zero actions."""
    vec.reset(seed=0)
    a = np.zeros(vec.action_space.shape, vec.action_space.dtype)
    for _ in range(20):
        vec.step(a)
    t = time.perf_counter()
    for _ in range(steps):
        vec.step(a)
    return steps * vec.num_envs / (time.perf_counter() - t)


def bench_vector(rounds: int, steps: int) -> None:
    """The batched env (row sensor, image observations, frames rendered and delivered) against
    Gymnasium's own batched CartPole, both through ``make_vec(..., "vector_entry_point")``;
    on its defaults (``capture_threads="auto"``) and, for comparison, on one thread."""
    from blur_env.vector import TipTiltMirrorVectorEnv

    for n in (64, 256):
        ours, cart, one, plain = [], [], [], []
        for _ in range(rounds):
            cart.append(_vector_rate(gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point"),
                                     steps))
            ours.append(_vector_rate(gym.make_vec("TipTiltMirror-v0", num_envs=n,
                                                  vectorization_mode="vector_entry_point"), steps))
            one.append(_vector_rate(gym.make_vec("TipTiltMirror-v0", num_envs=n,
                                                 vectorization_mode="vector_entry_point", capture_threads=1), steps))
            if compiled.enabled():  # the numpy path in the same round
                previous = compiled.set_enabled(False)
                try:
                    plain.append(_vector_rate(gym.make_vec("TipTiltMirror-v0", num_envs=n,
                                                           vectorization_mode="vector_entry_point"), steps))
                finally:
                    compiled.set_enabled(previous)
        threads = TipTiltMirrorVectorEnv(1).capture_threads
        print(f"vector env {n:3d} envs  capture_threads=1   fast steps/s {np.median(one):9.0f}   "
              f"ratio {float(np.median(np.array(one) / np.array(cart))):.2f}   (the default below: {threads} threads, "
              f"{_path_name()})")
        if plain:
            print(f"vector env {n:3d} envs  numpy path          fast steps/s {np.median(plain):9.0f}   "
                  f"ratio {float(np.median(np.array(plain) / np.array(cart))):.2f}   "
                  f"(the compiled kernel {float(np.median(np.array(ours) / np.array(plain))):.2f}x it)")
        ratio = float(np.median(np.array(ours) / np.array(cart)))
        rate = float(np.median(ours))
        target = ("   target >= 0.7x: " + _met(ratio >= 0.7) + ", >= 2e6 steps/s: " + _met(rate >= 2e6)
                  if n == 256 else "")
        print(f"vector env {n:3d} envs  fast steps/s {rate:9.0f}   CartPole-v1 vector "
              f"{np.median(cart):9.0f}   ratio {ratio:.2f} (median of {rounds} rounds of {steps}){target}")
        if n == 256:
            row("batched env, 256 envs, image observations", f"{rate / 1e6:.2f} M fast steps/s, {ratio:.2f}x",
                f"CartPole vector {np.median(cart) / 1e6:.2f} M/s; capture_threads=1 {np.median(one) / 1e6:.2f} M/s",
                ">= 2 M/s and >= 0.7x", rate >= 2e6 and ratio >= 0.7,
                f"2 M/s {_met(rate >= 2e6)}, 0.7x {_met(ratio >= 0.7)}")


def bench_vector_wrapper(n_envs: int = 256, periods: int = 3) -> None:
    """The batched estimator wrapper over the batched env (row sensor, zero actions): fast
    steps per second of the whole batch over ``periods`` frame periods, after two (the
    estimators' start-ups) left out; the IBE also with its fits on one thread."""
    from estimators import MBE1, MomentEKF
    from estimators.wrappers.vector import VectorFastStateObservation

    rates = {}
    for name, make, threads in (("MBE1", MBE1.from_env, "auto"),
                                ("MomentEKF", lambda e: MomentEKF.from_env(e, order=2), "auto"),
                                ("IBE", IBE.from_env, "auto"), ("IBE", IBE.from_env, 1)):
        vec = TipTiltMirrorVectorEnv(n_envs)
        wrapped = VectorFastStateObservation(vec, lambda make=make, vec=vec: make(vec.env), solve_threads=threads)
        wrapped.reset(seed=0)
        a = np.zeros((n_envs, 1))
        N = vec.env.timing.frame_steps
        for _ in range(2 * N):
            wrapped.step(a)
        t = time.perf_counter()
        for _ in range(periods * N):
            wrapped.step(a)
        rate = periods * N * n_envs / (time.perf_counter() - t)
        rates.setdefault(name, rate)  # the IBE's first: its default solve threads
        target = f"   target >= 5e5: {_met(rate >= 5e5)}" if name == "IBE" else ""
        print(f"vector wrapper {name:9s} {n_envs} envs  solve_threads={wrapped.solve_threads}  fast steps/s "
              f"{rate:9.0f} (frames 2..{2 + periods}){target}")
    vec = TipTiltMirrorVectorEnv(n_envs)
    bare = _vector_rate(vec, periods * vec.env.timing.frame_steps)
    row("batched IBE wrapper, 256 envs", f"{rates['IBE'] / 1e3:.0f} k fast steps/s",
        f"MBE1 wrapper {rates['MBE1'] / 1e3:.0f} k/s, MomentEKF {rates['MomentEKF'] / 1e3:.0f} k/s, "
        f"the bare batch {bare / 1e3:.0f} k/s", ">= 500 k/s", rates["IBE"] >= 5e5, "absolute")


def bench_vector_memory(n_envs: int = 256, steps: int = 1300) -> None:
    """What a batch of row sensors holds (tracemalloc, after ``steps`` zero-action steps: three
    frames each), bare and with every env's IBE (the target: the bare batch well under 100 MB)."""
    import tracemalloc

    from estimators.wrappers.vector import VectorFastStateObservation

    for name in ("bare batch", "with the IBE wrapper"):
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        vec = TipTiltMirrorVectorEnv(n_envs)
        env = vec if name == "bare batch" else VectorFastStateObservation(vec, lambda vec=vec: IBE.from_env(vec.env))
        env.reset(seed=0)
        a = np.zeros((n_envs, 1))
        for _ in range(steps):
            env.step(a)
        held, peak = (v - base for v in tracemalloc.get_traced_memory())
        tracemalloc.stop()
        target = f"   target well under 100 MB: {'met' if held < 50e6 else 'NOT met'}" if name == "bare batch" else ""
        print(f"vector memory {n_envs} envs {name:20s} {held / 1e6:6.1f} MB held, peak {peak / 1e6:6.1f} MB "
              f"(after {steps} steps){target}")
        del env, vec


def bench_batched(rounds: int, n_envs: int = 32, frames: int = 8) -> None:
    """``estimators.core.batch.update_many`` (the IBEs' tracked fits as one batched Gauss-Newton,
    MBE1's and the moment EKF's corrections as stacked arrays) against each estimator's own
    ``update``, on the same default-env frames (one seed per env), interleaved; the time of
    frames 2.. (after the start-ups) per update and the ratio per round."""
    from estimators import MBE1, MomentEKF
    from estimators.core.batch import update_many

    env = gym.make("TipTiltMirror-v0")
    seq = [env_frames(env, seed, frames) for seed in range(n_envs)]
    frames = min(len(s) for s in seq)
    for name, make in (("IBE", IBE.from_env), ("MBE1", MBE1.from_env),
                       ("MomentEKF", lambda e: MomentEKF.from_env(e, order=2))):
        own, batched = [], []
        for _ in range(rounds):
            a = [make(env) for _ in range(n_envs)]
            b = [make(env) for _ in range(n_envs)]
            ta = tb = 0.0
            for j in range(frames):
                t = time.perf_counter()
                for i, est in enumerate(a):
                    est.update(*seq[i][j])
                dt_a = time.perf_counter() - t
                t = time.perf_counter()
                update_many(b, [seq[i][j][0] for i in range(n_envs)], [seq[i][j][1] for i in range(n_envs)])
                dt_b = time.perf_counter() - t
                if j >= 2:
                    ta, tb = ta + dt_a, tb + dt_b
            n = n_envs * (frames - 2)
            own.append(ta / n)
            batched.append(tb / n)
        ratio = float(np.median(np.array(batched) / np.array(own)))
        print(f"{name:9s} tracked update, {n_envs} envs  batched {np.median(batched) * 1e3:5.2f} ms/env   own "
              f"{np.median(own) * 1e3:5.2f} ms/env   time ratio {ratio:.2f} (median of {rounds} rounds)")


def bench_sb3_vector(rounds: int, steps: int, n_envs: int = 16) -> None:
    """SB3 PPO as ``blur-env train --n-envs 16`` runs it (the batched env and wrapper through
    ``SB3VecEnvAdapter``) against PPO on SB3's ``DummyVecEnv`` of 16 single wrapped envs
    (the same estimator, task and settings), interleaved."""
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize
    except ImportError:
        print("sb3 vector: skipped (no stable-baselines3; pip install -e '.[rl]')")
        return
    from blur_env.sb3 import SB3VecEnvAdapter
    from estimators.experiments.training import DEFAULT_GAMMA, algo_settings, make_training_env, make_training_vec_env

    torch.set_num_threads(1)

    def fps(venv):
        model = PPO("MlpPolicy", VecNormalize(venv, gamma=DEFAULT_GAMMA), gamma=DEFAULT_GAMMA, seed=0, verbose=0,
                    device="cpu", **algo_settings("ppo", n_envs, steps))
        t = time.perf_counter()
        model.learn(total_timesteps=steps)
        return steps / (time.perf_counter() - t)

    idle = [_ppo_floor_fps(steps, n_envs) for _ in range(rounds)]
    for est in ("ibe", "ekf"):
        adapter, dummy = [], []
        for _ in range(rounds):
            dummy.append(fps(make_vec_env(lambda est=est: make_training_env("vibration", est), n_envs=n_envs, seed=0)))
            adapter.append(fps(SB3VecEnvAdapter(make_training_vec_env("vibration", est, n_envs))))
        ratio = float(np.median(np.array(adapter) / np.array(dummy)))
        bound = float(np.median(idle) / np.median(dummy))
        print(f"SB3 PPO {n_envs} envs through {est:3s}  adapter {np.median(adapter):6.0f} steps/s   DummyVecEnv "
              f"{np.median(dummy):6.0f}   ratio {ratio:.2f} (median of {rounds} rounds of {steps})   "
              f"{_verdict_ratio(ratio, 2.0)}   (a free env: {bound:.2f}x)")
    print(f"SB3 PPO {n_envs} envs on an idle VecEnv (PPO alone)  {np.median(idle):6.0f} steps/s (median of {rounds})")


def _verdict_ratio(ratio: float, target: float) -> str:
    return f"target >= {target}x {'met' if ratio >= target else 'NOT met'}"


def run_env_and_estimators(quick: bool) -> None:
    """The default part: the env, the wrappers, the renderer, the estimators."""
    r = 20 if quick else 100
    bench_env(5 if quick else 11, 20000 if quick else 30000)
    bench_wrapper(3 if quick else 7)
    bench_render(r)
    bench_ibe(max(10, r // 4))
    bench_ibe_online(10 if quick else 30)
    seeds, frames = (5, 6) if quick else (20, 10)
    bench_cold_start(seeds, frames)
    bench_noise_free(seeds, frames)
    bench_robust_background(seeds, frames)
    bench_background_cost(seeds, frames)
    bench_ekf(r)
    bench_compare(1 if quick else 3)


def run_vector(quick: bool) -> None:
    """``--vector``: batched envs, batched estimators and wrappers, SB3 on the adapter."""
    bench_vector(3 if quick else 7, 1000 if quick else 3000)
    bench_batched(3 if quick else 7)
    bench_vector_wrapper(256, 1 if quick else 3)
    bench_vector_memory(256)
    bench_sb3_vector(2 if quick else 3, 8192 if quick else 16384)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--sb3", action="store_true",
                        help="only SB3 PPO training speed on the task vs Pendulum-v1 (needs the [rl] extra)")
    parser.add_argument("--vector", action="store_true",
                        help="only the batched env vs CartPole's, and SB3 on its adapter vs a DummyVecEnv")
    parser.add_argument("--all", action="store_true",
                        help="the default part, --vector and --sb3 in one run: every row of the table")
    parser.add_argument("--threads", type=int, default=None,
                        help="BLAS threads (set before numpy loads; default: the library's)")
    args = parser.parse_args()
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"blur-env {blur_env.__version__}, numpy {np.__version__}, BLAS threads {threads}, "
          f"{os.cpu_count()} CPUs; medians")
    parts = []
    if args.all or not (args.sb3 or args.vector):
        parts.append(lambda: run_env_and_estimators(args.quick))
    if args.all or args.vector:
        parts.append(lambda: run_vector(args.quick))
    if args.all or args.sb3:
        parts.append(lambda: bench_sb3(2 if args.quick else 3, 4096 if args.quick else 8192))
    failed = False
    for part in parts:  # a part that fails is reported, and the table still has the others' rows
        try:
            part()
        except Exception:  # noqa: BLE001 (reported in full, and the exit status says so)
            traceback.print_exc()
            failed = True
    print_table()
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
