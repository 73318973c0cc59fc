"""SweptVibration: tones whose frequencies move linearly in time."""

import numpy as np
import pytest

from blur_env.disturbance import SweptVibration, Vibration, make_disturbance
from blur_env.errors import InvalidValueError


def _draw(d, steps=400, blocks=3, axes=2, seed=0):
    rng = np.random.default_rng(seed)
    state = d.init(rng, axes, 1e-3)
    out = []
    for _ in range(blocks):
        w, state = d.sample(state, rng, steps)
        out.append(w)
    return np.concatenate(out)


def test_no_sweep_is_the_vibration():
    v = Vibration((5.0, 12.0), (26.0, 117.0))
    s = SweptVibration((5.0, 12.0), (26.0, 117.0), (0.0, 0.0))
    np.testing.assert_allclose(_draw(s), _draw(v), rtol=0, atol=1e-9)


def test_instantaneous_frequency_moves_at_the_sweep():
    # one tone, amplitude 1, phase 0 on the first axis: w = sin(2 pi (f t + s t^2 / 2) + phi)
    f, sweep, tf = 5.0, 0.5, 1e-3
    d = SweptVibration((f,), (1.0,), (sweep,))
    rng = np.random.default_rng(3)
    state = d.init(rng, 1, tf)
    phi = state["phases"][0, 0]
    w, _ = d.sample(state, rng, 4000)
    t = np.arange(4000) * tf
    np.testing.assert_allclose(w[:, 0], np.sin(2 * np.pi * (f * t + 0.5 * sweep * t**2) + phi), atol=1e-9)


def test_sample_many_is_sample_per_episode():
    d = SweptVibration((5.0, 12.0), (1.0, 2.0), (0.02, -0.05))
    rngs = [np.random.default_rng(s) for s in range(3)]
    states = [d.init(r, 2, 1e-3) for r in rngs]
    states = [{**s, "k": 400 * i} for i, s in enumerate(states)]
    many, new = d.sample_many(states, rngs, 400)
    for i, s in enumerate(states):
        one, st = d.sample(s, rngs[i], 400)
        np.testing.assert_array_equal(many[i], one)
        assert st["k"] == new[i]["k"] == s["k"] + 400


def test_dict_spec_and_bound():
    d = make_disturbance({"kind": "swept_vibration", "frequencies": (5.0,), "amplitudes": (3.0,), "sweeps": (0.1,)})
    assert isinstance(d, SweptVibration) and d.sweeps == (0.1,) and d.bound == 3.0


@pytest.mark.parametrize("sweeps", [(0.1, 0.2), (np.nan,), ("a",)])
def test_bad_sweeps_name_the_field(sweeps):
    with pytest.raises((InvalidValueError, TypeError)) as e:
        SweptVibration((5.0,), (1.0,), sweeps)
    assert "SweptVibration.sweeps" in str(e.value)
