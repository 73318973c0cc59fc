"""The row sensor's image path: frames rendered a block at a time, and the optional compiled
kernels (numba): the image bit for bit the numpy path's frame by frame, its Jacobians equal
to the numpy path's to rounding."""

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
def test_the_compiled_kernels_serve_factorized_point_windows_only(monkeypatch):
    """The image kernel runs for a frame alone, the Jacobian kernel for a frame with its
    Jacobians; neither for pixel integrals or a narrow window (the numpy path's)."""
    calls = []
    image_fn, jacobian_fn = compiled.row_streak(), compiled.row_streak_jacobian()
    monkeypatch.setattr(compiled, "row_streak", lambda: lambda *a: calls.append("image") or image_fn(*a))
    monkeypatch.setattr(compiled, "row_streak_jacobian", lambda: lambda *a: calls.append("J") or jacobian_fn(*a))
    previous = compiled.set_enabled(True)
    try:
        k = GaussianKernel(15.0, 3e4, (800.0, 0.0))
        p = _paths(np.random.default_rng(1), 2, 20, False)
        render(p, k, (1, W), 1e-3)
        assert calls == ["image"]
        render(p, k, (1, W), 1e-3, tangents=np.ones(p.shape + (1,)))
        render(p, k, (1, W), 1e-3, kernel_jacobian=True)
        assert calls == ["image", "J", "J"]
        render(p, k, (1, W), 1e-3, mode="integrated")
        render(p, k, (1, W), 1e-3, mode="integrated", tangents=np.ones(p.shape + (1,)))
        render(p, GaussianKernel(1.0, 3e4, (800.0, 0.0)), (1, W), 1e-3)  # a narrow window
        render(p, GaussianKernel(1.0, 3e4, (800.0, 0.0)), (1, W), 1e-3, kernel_jacobian=True)
        render(p, k, (1, W), 1e-3, path_jacobian=True)
        assert calls == ["image", "J", "J"]
    finally:
        compiled.set_enabled(previous)


def _both_paths(*args, **kwargs):
    """``render(*args, **kwargs)`` on the numpy path, then with the compiled kernels."""
    previous = compiled.set_enabled(False)
    try:
        expected = render(*args, **kwargs)
        compiled.set_enabled(True)
        got = render(*args, **kwargs)
    finally:
        compiled.set_enabled(previous)
    return expected, got


@needs_numba
@pytest.mark.parametrize("sigma", [15.0, 4.5, (60.0, 2.0)])
@pytest.mark.parametrize("off_row", [False, True])
@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
@pytest.mark.parametrize("what", ["tangents", "kernel", "both"])
def test_the_compiled_jacobians_equal_the_numpy_paths_to_rounding(sigma, off_row, batch, what):
    """The image bit for bit; the tangents' Jacobian and the kernel Jacobian (brightness and
    both widths) to rounding (the numpy path sums the steps in BLAS's order), far-off steps
    and a spot off the row included."""
    rng = np.random.default_rng(5)
    kernel = GaussianKernel(sigma, 3e4, (800.0, 0.0))
    frames = int(np.prod(batch, dtype=int))
    p = _paths(rng, frames, 50, off_row).reshape(batch + (50, 2))
    T = rng.normal(size=batch + (50, 2, 3))
    if not off_row:
        T[..., 1, :] = 0.0  # a row sensor's usual path: no motion across the row
    kwargs = dict(tangents=T if what != "kernel" else None, kernel_jacobian=what != "tangents", tol=1e-9)
    expected, got = _both_paths(p, kernel, (1, W), 1e-3, **kwargs)
    assert len(got) == len(expected) == (3 if what == "both" else 2)
    assert np.array_equal(got[0], expected[0])
    for g, e in zip(got[1:], expected[1:]):
        assert g.shape == e.shape
        scale = np.abs(e).max()
        assert scale > 0
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-13 * scale)


@needs_numba
def test_the_compiled_jacobian_is_the_derivative_of_the_image():
    """Central differences of the compiled image along a tangent and in the kernel's width
    agree with the compiled Jacobians (the kernel's formulas, not only the numpy path's)."""
    rng = np.random.default_rng(8)
    kernel = GaussianKernel((12.0, 1.5), 3e4, (800.0, 0.0))
    p = _paths(rng, 1, 40, True)[0, 4:]  # on the sensor
    T = rng.normal(size=p.shape + (1,))
    _, (img, J, K) = _both_paths(p, kernel, (1, W), 1e-3, tangents=T, kernel_jacobian=True)
    h = 1e-5
    previous = compiled.set_enabled(True)
    try:
        step = T[..., 0]
        dJ = (render(p + h * step, kernel, (1, W), 1e-3) - render(p - h * step, kernel, (1, W), 1e-3)) / (2 * h)
        sx, sy = kernel.std
        wide = GaussianKernel((sx * np.exp(h), sy), 3e4, (800.0, 0.0))
        narrow = GaussianKernel((sx * np.exp(-h), sy), 3e4, (800.0, 0.0))
        dK = (render(p, wide, (1, W), 1e-3) - render(p, narrow, (1, W), 1e-3)) / (2 * h)
    finally:
        compiled.set_enabled(previous)
    np.testing.assert_allclose(J[0], dJ, atol=1e-6 * np.abs(dJ).max())
    # the peak is held as the width changes: d image / d log sx of the renderer's kernel
    np.testing.assert_allclose(K[1], dK, atol=1e-6 * np.abs(dK).max())
    np.testing.assert_array_equal(K[0], img)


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
        kernel = GaussianKernel(15.0, 3e4, (800.0, 0.0))
        image = render(np.zeros(shape), kernel, (1, W), 1e-3)
        img, J, K = render(np.zeros(shape), kernel, (1, W), 1e-3, tangents=np.zeros(shape + (2,)),
                           kernel_jacobian=True)
    finally:
        compiled.set_enabled(previous)
    assert image.shape == img.shape == shape[:-2] + (1, W)
    assert J.shape == shape[:-2] + (2, 1, W) and K.shape == shape[:-2] + (3, 1, W)
    assert not image.any() and not img.any() and not J.any() and not K.any()


def test_the_kernels_block_length_is_the_renderers():
    pytest.importorskip("numba")
    from blur_env import _numba_rows, rendering

    assert _numba_rows.BLOCK == rendering._BLOCK
