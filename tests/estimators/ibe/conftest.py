"""Shared pieces of the IBE's tests."""

from __future__ import annotations

import numpy as np
import pytest


def random_episode(env, seed: int, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` (image, the period's inputs) pairs of an episode from ``env.reset(seed=seed)``
    under small random actions (its own camera's frames and noise)."""
    rng = np.random.default_rng(seed)
    base = env.unwrapped
    N = base.timing.frame_steps
    env.reset(seed=seed)
    out, us, img = [], [], None
    while len(out) < count:
        obs, _, term, trunc, info = env.step(np.clip(rng.normal(0.0, 0.06, base.axes), -1, 1).astype(np.float32))
        us.append(np.asarray(info["input"], dtype=float))
        if info["frame_ready"]:
            img = np.asarray(obs["image"], dtype=float)
        if len(us) == N:
            if img is not None:
                out.append((img, np.array(us)))
            us, img = [], None
        assert not (term or trunc)
    return out


@pytest.fixture
def episode_frames():
    """:func:`random_episode`, for the tests that fit an env's own frames."""
    return random_episode
