"""The anti-windup's ladder engages only on a persistent saturation: a short clip is the
plain clipped law, bit for bit; a tone's clipped peaks step down the ladder."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the tasks)
from estimators.control import OracleLQR
from estimators.control.lqr import DEMAND_AT_LIMIT, PERSISTENT_CLIPPING


def _states(n: int, spike: slice, amplitude: float, frequency_hz: float = 0.0) -> np.ndarray:
    """Plant states whose plain law saturates on the steps of ``spike`` (a tone of
    ``frequency_hz`` there, else a constant offset) and is small elsewhere."""
    k = np.arange(n)
    x = np.zeros((n, 2))
    x[:, 1] = 2e-4 * np.sin(2 * np.pi * 3.2e-3 * k)  # a ringing of 0.2 px: within the limit
    tone = np.cos(2 * np.pi * frequency_hz * 1e-3 * k[spike]) if frequency_hz else 1.0
    x[spike, 1] += amplitude * tone
    return x


def test_a_short_clip_is_the_plain_clipped_law_bit_for_bit():
    env = gym.make("TipTiltMirror-v0")
    aw, plain = OracleLQR(env), OracleLQR(env, saturation=None)
    xs = _states(600, slice(100, 104), 0.5)  # four steps far beyond full scale
    clipped = 0
    for x in xs:
        a, b = aw.act(x), plain.act(x)
        clipped += bool(np.any(np.abs(b) > 1))
        np.testing.assert_array_equal(a, b)
        assert not aw.engaged.any()
    assert clipped == 4 and aw.clipping[0] < PERSISTENT_CLIPPING


def test_a_persistent_clip_of_a_tone_steps_down_the_ladder():
    """A 23 Hz demand of several times full scale clips most steps: the ladder engages and
    the rung follows the demand's level, with the actions no longer the plain law's."""
    env = gym.make("TipTiltMirror-v0")
    aw, plain = OracleLQR(env), OracleLQR(env, saturation=None)
    xs = _states(400, slice(50, 400), 0.05, 23.0)
    differ = 0
    for x in xs:
        differ += not np.array_equal(aw.act(x), plain.act(x))
    assert aw.engaged[0] and aw.rung[0] > 0 and differ > 100
    assert aw.level[0] * np.sqrt(2) > DEMAND_AT_LIMIT or aw.clipping[0] > PERSISTENT_CLIPPING
    aw.reset()
    assert not aw.engaged.any() and aw.clipping[0] == 0.0
