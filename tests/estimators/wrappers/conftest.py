"""Fixtures of the wrapper tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
import pytest


def _lockstep(first: gym.Env, second: gym.Env, seed: int, repeat: int = 1) -> Iterator[tuple[tuple, tuple]]:
    """Reset both envs with ``seed`` and step them with the same actions, uniform in
    ``[-0.05, 0.05]`` per axis from ``default_rng(0)``, until ``second``'s episode ends:
    ``first`` takes each action ``repeat`` times (stopping at its own episode's end), as an
    env of ``control_steps = 1`` does what one of ``repeat`` does in one step.

    Yields:
        ``(first's last step, second's step)`` per action, each ``env.step``'s 5-tuple.
    """
    first.reset(seed=seed)
    second.reset(seed=seed)
    rng = np.random.default_rng(0)
    axes = second.unwrapped.axes
    done = False
    while not done:
        action = rng.uniform(-0.05, 0.05, axes).astype(np.float32)
        for _ in range(repeat):
            a = first.step(action)
            if a[2] or a[3]:
                break
        b = second.step(action)
        yield a, b
        done = b[2] or b[3]


@pytest.fixture
def lockstep() -> Callable[..., Iterator[tuple[tuple, tuple]]]:
    """``lockstep(first, second, seed, repeat=1)``: two envs stepped side by side on the same
    random actions, ``(first's step, second's step)`` per action (:func:`_lockstep`)."""
    return _lockstep
