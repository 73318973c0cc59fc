"""Fuzz: the wrapper under random legal actions over random scenes never fails.

Scenes mix stray light (from faint to saturating, on or off the streak), dim and
saturating spots, short and long frame periods, a read-out delay, and estimators whose
camera model is wrong (a background off by up to 150 counts). Every episode runs at least
60 frames; no step may raise, and every observation is finite and inside the space.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, StrayLight, Timing
from estimators import IBE, MBE1, FastStateObservation, MomentEKF

FRAMES = 60
SCENES = 8


def _scene(rng: np.random.Generator) -> tuple[dict, dict]:
    N = int(rng.choice([50, 100, 400]))
    Ne = int(rng.integers(5, N // 2))
    timing = Timing(frame_steps=N, exposure_steps=Ne, readout_steps=int(rng.integers(0, N - Ne)))
    peak = float(10 ** rng.uniform(2.3, 6.5))  # a spot at rest from barely visible to saturating
    stray = None
    if rng.random() < 0.6:
        stray = StrayLight(peak=float(10 ** rng.uniform(1, 5)),
                           center=(float(rng.uniform(0, 1600)), 0.0), sigma=float(rng.uniform(5, 400)))
    cam = Camera(kernel=GaussianKernel(peak=peak), stray_light=stray)
    env_kwargs = dict(camera=cam, timing=timing, max_frames=FRAMES, action_scale=float(rng.uniform(0.1, 3)))
    est_camera = dataclasses.replace(cam, stray_light=None, background=100.0 + float(rng.uniform(-50, 150)))
    return env_kwargs, {"camera": est_camera if rng.random() < 0.4 else None}


@pytest.mark.slow
@pytest.mark.parametrize("cls", [MBE1, MomentEKF, IBE], ids=lambda c: c.__name__)
def test_wrapper_fuzz(cls):
    rng = np.random.default_rng(2026)
    for scene in range(SCENES):
        env_kwargs, est_kwargs = _scene(rng)
        env = gym.make("TipTiltMirror-v0", **env_kwargs)
        base = env.unwrapped
        if est_kwargs["camera"] is None:
            est = cls.from_env(env, stray_light_known=bool(rng.random() < 0.5))
        else:
            est = cls(plant=list(base.plants), timing=base.timing, camera=est_kwargs["camera"])
        w = FastStateObservation(env, est)
        frames = 0
        obs, _ = w.reset(seed=int(rng.integers(2**31)))
        while frames < FRAMES:
            obs, reward, term, trunc, info = w.step(rng.uniform(-1, 1, 1).astype(np.float32))
            assert np.all(np.isfinite(obs)) and w.observation_space.contains(obs), (scene, info["estimator"])
            assert np.isfinite(reward)
            frames += bool(info["frame_ready"])
            if term or trunc:
                obs, _ = w.reset(seed=int(rng.integers(2**31)))
