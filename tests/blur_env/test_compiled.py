"""The row sensor's image path: frames rendered a block at a time, and the optional compiled
kernel (numba), each bit for bit the numpy path's frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import GaussianKernel, compiled, render
from blur_env.errors import InvalidInputError

W = 1600


def _paths(rng: np.random.Generator, frames: int, Ne: int, off_row: bool) -> np.ndarray:
    """(frames, Ne, 2) streaks across the row, with far-off steps left, right and beyond any
    window (their values are evaluated directly), and the spot off the row when ``off_row``."""
    x = 800.0 + np.cumsum(rng.normal(0.0, 8.0, (frames, Ne)), axis=1)
    y = rng.uniform(-0.8, 0.8, (frames, Ne)) if off_row else np.zeros((frames, Ne))
    p = np.stack([x, y], axis=-1)
    p[:, 1, 0] = -60.0
    p[:, 2, 0] = W + 45.5
    p[:, 3, 0] = 1e12
    return p


@pytest.fixture
def numpy_path():
    """The numpy path for the test's body (the setting restored after)."""
    previous = compiled.set_enabled(False)
    yield
    compiled.set_enabled(previous)


@pytest.mark.parametrize("sigma", [15.0, 2.0, (40.0, 3.0)])
@pytest.mark.parametrize("off_row", [False, True])
def test_a_batch_rendered_in_blocks_equals_each_frame_alone(numpy_path, sigma, off_row):
    rng = np.random.default_rng(4)
    kernel = GaussianKernel(sigma, 3e4, (800.0, 0.0))
    p = _paths(rng, 90, 100, off_row)  # several blocks (2-3 frames each at sigma 15) and a partial one
    batch = render(p, kernel, (1, W), 1e-3)
    alone = np.stack([render(q, kernel, (1, W), 1e-3) for q in p])
    assert batch.shape == (90, 1, W)
    assert np.array_equal(batch, alone)
    nested = render(p[:84].reshape(4, 21, 100, 2), kernel, (1, W), 1e-3)
    assert np.array_equal(nested, alone[:84].reshape(4, 21, 1, W))


def test_the_switch_takes_bools_only_and_returns_the_previous_setting():
    previous = compiled.set_enabled(False)
    try:
        assert not compiled.enabled()
        assert compiled.set_enabled(True) is False
        assert compiled.enabled() == compiled.available()
        with pytest.raises(InvalidInputError, match="flag must be True or False"):
            compiled.set_enabled(1)
    finally:
        compiled.set_enabled(previous)


needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba not installed (the 'fast' extra)")


@needs_numba
@pytest.mark.parametrize("sigma", [15.0, 4.5, (60.0, 2.0)])
@pytest.mark.parametrize("off_row", [False, True])
@pytest.mark.parametrize("batch", [(), (7,), (2, 40)])
def test_the_compiled_row_streak_is_the_numpy_paths_bit_for_bit(sigma, off_row, batch):
    rng = np.random.default_rng(9)
    kernel = GaussianKernel(sigma, 3e4, (800.0, 0.0))
    frames = int(np.prod(batch, dtype=int))
    p = _paths(rng, frames, 50, off_row).reshape(batch + (50, 2))
    previous = compiled.set_enabled(False)
    try:
        expected = render(p, kernel, (1, W), 1e-3)
        compiled.set_enabled(True)
        assert compiled.enabled()
        got = render(p, kernel, (1, W), 1e-3)
    finally:
        compiled.set_enabled(previous)
    assert got.shape == expected.shape == batch + (1, W)
    assert np.array_equal(got, expected)
    assert got.max() > 0  # a streak, not an empty frame


@needs_numba
def test_the_compiled_path_serves_the_image_alone(monkeypatch):
    """The kernel runs for a factorized point-sampled window only, and never for a Jacobian."""
    calls = []
    kernel_fn = compiled.row_streak()
    monkeypatch.setattr(compiled, "row_streak", lambda: lambda *a: calls.append(1) or kernel_fn(*a))
    previous = compiled.set_enabled(True)
    try:
        k = GaussianKernel(15.0, 3e4, (800.0, 0.0))
        p = _paths(np.random.default_rng(1), 2, 20, False)
        render(p, k, (1, W), 1e-3)
        assert len(calls) == 1
        render(p, k, (1, W), 1e-3, mode="integrated")
        render(p, GaussianKernel(1.0, 3e4, (800.0, 0.0)), (1, W), 1e-3)  # a narrow window
        render(p, k, (1, W), 1e-3, tangents=np.ones(p.shape + (1,)))
        assert len(calls) == 1
    finally:
        compiled.set_enabled(previous)


def test_the_environment_variable_forces_the_numpy_path():
    import os
    import subprocess
    import sys

    env = {**os.environ, "BLUR_ENV_COMPILED": "0"}
    code = "from blur_env import compiled; print(compiled.enabled())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@needs_numba
@pytest.mark.parametrize("threads", [1, 2])
def test_the_batched_envs_frames_are_the_same_with_the_compiled_kernel(threads):
    """The vector env's frames (noise included, each env's own stream) with the kernel on and off."""
    from blur_env.vector import THREADED_CAPTURE_MIN, TipTiltMirrorVectorEnv

    def frames(flag: bool) -> list[np.ndarray]:
        previous = compiled.set_enabled(flag)
        try:
            vec = TipTiltMirrorVectorEnv(THREADED_CAPTURE_MIN + 3, capture_threads=threads)
            vec.reset(seed=11)
            rng = np.random.default_rng(0)
            out = []
            for _ in range(2 * vec.env.timing.frame_steps):
                obs, *_ = vec.step(rng.uniform(-0.5, 0.5, vec.action_space.shape))
                if obs["new_frame"].any():
                    out.append(obs["image"].copy())
            return out
        finally:
            compiled.set_enabled(previous)

    on, off = frames(True), frames(False)
    assert len(on) == len(off) == 2
    assert all(np.array_equal(a, b) for a, b in zip(on, off))


@pytest.mark.parametrize("flag", [False, True])
@pytest.mark.parametrize("shape", [(0, 2), (3, 0, 2), (0, 5, 2)])
def test_empty_paths_give_empty_frames_on_both_paths(flag, shape):
    previous = compiled.set_enabled(flag)
    try:
        image = render(np.zeros(shape), GaussianKernel(15.0, 3e4, (800.0, 0.0)), (1, W), 1e-3)
    finally:
        compiled.set_enabled(previous)
    assert image.shape == shape[:-2] + (1, W)
    assert not image.any()
