"""The simulator with a sampled PSF (blur_env.SampledKernel): the single env and the batched
env in both sampling modes, one and two axes, frames that are the kernel's."""

from __future__ import annotations

import copy
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import blur_env  # noqa: F401  (registers TipTiltMirror-v0)
from blur_env import BandLimited, Camera, GaussianKernel, SampledKernel, Timing
from blur_env.vector import CAPTURE_CHUNK, THREADED_CAPTURE_MIN, TipTiltMirrorVectorEnv

SHORT = Timing(frame_steps=40, exposure_steps=10, start_step=5)
NOISELESS = {"read_noise": 0.0, "gain": None, "bits": None}


def _asymmetric(center=(24.0, 24.0), **kw) -> SampledKernel:
    """Two offset Gaussians, 2 samples per pixel: not separable (rank > 1), its centroid off
    its peak, where its origin is."""
    o = 2
    d = np.arange(-12 * o, 12 * o + 1) / o
    x, y = d[None, :], d[:, None]
    table = np.exp(-0.125 * ((x + 1.0) ** 2 + y**2)) + 0.5 * np.exp(-0.25 * ((x - 3.0) ** 2 + (y - 2.0) ** 2))
    row, col = np.unravel_index(np.argmax(table), table.shape)
    return SampledKernel(table, oversampling=o, flux=kw.pop("flux", 6e5), center=center,
                         origin=(float(col), float(row)), **kw)


def _scene(axes: int, mode: str, **camera) -> dict:
    if axes == 1:
        cam = Camera(kernel=SampledKernel.from_gaussian(GaussianKernel(), oversampling=2), mode=mode, **camera)
    else:
        cam = Camera(shape=(48, 48), kernel=_asymmetric(), mode=mode, **camera)
    return {"camera": cam, "axes": axes, "timing": SHORT, "max_frames": 4}


SCENES = {f"{axes} axis, {mode}": (axes, mode) for axes in (1, 2) for mode in ("point", "integrated")}


def test_the_two_axis_kernel_is_no_gaussian():
    kernel = _asymmetric()
    assert kernel.rank > 1 and not np.allclose([kernel.moment(1, 0), kernel.moment(0, 1)], kernel.center)


@pytest.mark.parametrize("scene", SCENES.values(), ids=SCENES.keys())
def test_check_env(scene):
    env = gym.make("TipTiltMirror-v0", **_scene(*scene), disturbance=BandLimited(std=0.5, cutoff=5.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("scene", SCENES.values(), ids=SCENES.keys())
def test_the_batch_equals_the_single_env(scene):
    """The same seeds and actions: the batch's frames, rewards and states are each env's own,
    over episodes that end and restart."""
    kwargs = _scene(*scene)
    B, seed = 3, 7
    vec = TipTiltMirrorVectorEnv(num_envs=B, **kwargs)
    singles = [gym.make("TipTiltMirror-v0", **kwargs) for _ in range(B)]
    vec.reset(seed=seed)
    for i, env in enumerate(singles):
        env.reset(seed=seed + i)
    rng = np.random.default_rng(1)
    pending, frames, restarts = [False] * B, 0, 0
    for _ in range(2 * (SHORT.start_step + 4 * SHORT.frame_steps)):
        actions = (0.3 * rng.uniform(-1, 1, size=(B, kwargs["axes"]))).astype(np.float32)
        obs, reward, terminated, truncated, info = vec.step(actions)
        for i, env in enumerate(singles):
            if pending[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
                restarts += 1
            else:
                o, r, te, tr, inf = env.step(actions[i])
            pending[i] = te or tr
            assert (te, tr) == (terminated[i], truncated[i])
            assert r == pytest.approx(reward[i], rel=1e-9, abs=1e-9)
            np.testing.assert_allclose(info["state"][i], inf["state"], rtol=1e-9, atol=1e-12)
            assert obs["new_frame"][i] == o["new_frame"]
            np.testing.assert_allclose(obs["image"][i], o["image"], atol=1e-3)
            frames += int(o["new_frame"])
    vec.close()
    assert frames >= 3 * B and restarts >= B


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("scene", [(1, "integrated"), (2, "point")], ids=["row, integrated", "2-D, point"])
def test_frames_rendered_in_chunks_equal_each_env_captured_alone(scene, threads):
    n = THREADED_CAPTURE_MIN + 3  # full chunks and a partial one, split across the threads
    vec = TipTiltMirrorVectorEnv(num_envs=n, capture_threads=threads, **_scene(*scene))
    assert n % CAPTURE_CHUNK
    vec.reset(seed=3)
    rng = np.random.default_rng(0)
    exposure = rng.normal(0.0, 5.0, vec._exposure.shape) + np.cumsum(rng.normal(0, 0.5, vec._exposure.shape), axis=1)
    exposure[1] += 1e4  # a spot far off the sensor (and its table) shares a chunk with spots on it
    vec._exposure[:] = exposure
    streams = copy.deepcopy(vec._rngs)
    vec._capture(np.arange(n), np.zeros(n, dtype=np.int64))
    cam, tf = vec.env.camera, vec.env.timing.tf
    for i in range(n):
        np.testing.assert_array_equal(vec._pend_img[i, 0], cam.capture(exposure[i], tf, streams[i]))
    vec.close()


def _still_frame(kwargs: dict) -> np.ndarray:
    """The first frame of a spot held at rest (no spread, no action), float64."""
    env = gym.make("TipTiltMirror-v0", **kwargs, init_spread=0.0)
    env.reset(seed=0)
    while True:
        obs, *_, info = env.step(np.zeros(kwargs["axes"], np.float32))
        if info["frame_ready"]:
            env.close()
            return np.asarray(obs["image"], dtype=float)


@pytest.mark.parametrize("mode", ["point", "integrated"])
@pytest.mark.parametrize("axes", [1, 2])
def test_a_sampled_gaussian_world_images_the_gaussian(axes, mode):
    """A still spot's noiseless frame: the sampled Gaussian's is the Gaussian's to 1e-3 of its peak."""
    g = GaussianKernel() if axes == 1 else GaussianKernel(2.5, 30000.0, (24.0, 24.0))
    shape = (1, 1600) if axes == 1 else (48, 48)
    frames = [_still_frame({"camera": Camera(shape=shape, kernel=k, mode=mode, **NOISELESS), "axes": axes,
                            "timing": SHORT}) for k in (g, SampledKernel.from_gaussian(g))]
    signal = frames[0] - 100.0
    assert signal.max() > 100.0
    np.testing.assert_allclose(frames[1], frames[0], atol=1e-3 * signal.max())


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_an_asymmetric_psf_sits_where_its_moments_say(mode):
    """x is the column, y the row: the frame's total and centroid are the kernel's flux and
    first moments (about the pixel origin, as the mode samples them), its peak at the centre."""
    kernel = _asymmetric()
    frame = _still_frame({"camera": Camera(shape=(48, 48), kernel=kernel, mode=mode, **NOISELESS), "axes": 2,
                          "timing": SHORT}) - 100.0
    te = SHORT.exposure_time
    assert frame.sum() == pytest.approx(kernel.flux * te, rel=1e-3)
    rows, cols = np.mgrid[: frame.shape[0], : frame.shape[1]]
    centroid = [(cols * frame).sum() / frame.sum(), (rows * frame).sum() / frame.sum()]
    np.testing.assert_allclose(centroid, [kernel.moment(1, 0, mode), kernel.moment(0, 1, mode)], atol=1e-3)
    np.testing.assert_allclose(centroid, [24.8, 24.4], atol=1e-3)  # right of and below the peak
    assert np.unravel_index(np.argmax(frame), frame.shape) == (24, 24)
    mirrored = _still_frame({"camera": Camera(shape=(48, 48), mode=mode, **NOISELESS, kernel=SampledKernel(
        kernel.psf[:, ::-1], oversampling=2, flux=kernel.flux, center=(24.0, 24.0),
        origin=(kernel.psf.shape[1] - 1 - kernel.origin[0], kernel.origin[1]))), "axes": 2, "timing": SHORT}) - 100.0
    # the table's columns are x: mirrored about column 24, mirrored[:, 24 + k] = frame[:, 24 - k]
    np.testing.assert_allclose(mirrored[:, 1:], frame[:, :0:-1], atol=1e-5 * frame.max())


def test_the_reward_scale_is_the_kernels_width():
    kernel = _asymmetric()
    env = gym.make("TipTiltMirror-v0", camera=Camera(shape=(48, 48), kernel=kernel), axes=2)
    assert env.unwrapped.reward_scale == pytest.approx(float(kernel.std[0]))
    env.close()
