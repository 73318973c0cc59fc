"""The IBE on the compiled row kernels (``blur_env.compiled``, the ``fast`` extra) and on the
numpy path: the frames are the same bit for bit and the Gauss-Newton renders' Jacobians
equal to rounding, so the estimates agree to rounding over a tracked episode (the default
IBE: free nuisance, unknown background, cold start), its solves and its renders."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from blur_env import compiled
from estimators import IBE, DisturbanceModel

needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba not installed (the 'fast' extra)")


def _run(env, seq, flag: bool, **kwargs) -> tuple[np.ndarray, list[int]]:
    """The a posteriori states and each update's iterations, the kernels on (``flag``) or off."""
    previous = compiled.set_enabled(flag)
    try:
        est = IBE.from_env(env, **kwargs)
        xs, its = [], []
        for img, us in seq:
            xs.append(est.update(img, us))
            its.append(est.diagnostics.iterations)
        return np.array(xs), its
    finally:
        compiled.set_enabled(previous)


@needs_numba
@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("kwargs", [{}, {"disturbance": DisturbanceModel(frequencies=(5.0, 12.0))}],
                         ids=["default", "disturbance model"])
def test_the_ibe_on_the_compiled_kernels_equals_the_numpy_path_to_rounding(seed, kwargs, episode_frames):
    env = gym.make("TipTiltMirror-v0")
    seq = episode_frames(env, seed, 8)
    on, its_on = _run(env, seq, True, **kwargs)
    off, its_off = _run(env, seq, False, **kwargs)
    assert its_on == its_off  # the same solves: no decision moved
    scale = np.abs(off).max(axis=0)
    assert np.all(scale > 0)
    np.testing.assert_allclose(on, off, rtol=0, atol=1e-9 * scale.max())
