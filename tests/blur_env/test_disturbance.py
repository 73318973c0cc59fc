"""Process disturbances: shapes, determinism, chunked sampling continuity, validation."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import BandLimited, Drift, InvalidInputError, InvalidValueError, Vibration, White
from blur_env.disturbance import make_disturbance, used_up
from blur_env.env import TipTiltMirrorEnv
from blur_env.vector import TipTiltMirrorVectorEnv

TF = 1e-3
ALL = [
    White(std=2.0),
    Vibration(frequencies=(5.0, 37.0), amplitudes=(20.0, 3.0)),
    BandLimited(std=1.5, cutoff=10.0),
]


def _draw(dist, seed: int, axes: int, chunks) -> np.ndarray:
    rng = np.random.default_rng(seed)
    state = dist.init(rng, axes, TF)
    out = []
    for n in chunks:
        w, state = dist.sample(state, rng, n)
        out.append(w)
    return np.concatenate(out)


@pytest.mark.parametrize("dist", ALL, ids=lambda d: type(d).__name__)
@pytest.mark.parametrize("axes", [1, 2])
@pytest.mark.parametrize("steps", [1, 400])
def test_shapes(dist, axes, steps):
    rng = np.random.default_rng(0)
    state = dist.init(rng, axes, TF)
    w, _ = dist.sample(state, rng, steps)
    assert w.shape == (steps, axes)
    assert np.all(np.isfinite(w))


@pytest.mark.parametrize("dist", ALL, ids=lambda d: type(d).__name__)
def test_deterministic_with_seeded_generator(dist):
    a = _draw(dist, 7, 2, [400, 400])
    b = _draw(dist, 7, 2, [400, 400])
    c = _draw(dist, 8, 2, [400, 400])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("chunks", [[400, 400, 400], [1, 399, 250, 550], [7] * 50 + [850]])
@pytest.mark.parametrize(
    "dist",
    [BandLimited(std=1.5, cutoff=10.0), BandLimited(std=0.3, cutoff=300.0),
     Vibration(frequencies=(5.0, 37.0, 260.0), amplitudes=(20.0, 3.0, 1.0)), White(std=2.0)],
    ids=["band_slow", "band_fast", "vibration", "white"],
)
def test_chunked_sampling_equals_one_long_draw(dist, chunks):
    total = sum(chunks)
    long = _draw(dist, 3, 2, [total])
    pieces = _draw(dist, 3, 2, chunks)
    assert pieces.shape == long.shape == (total, 2)
    np.testing.assert_allclose(pieces, long, rtol=1e-10, atol=1e-12)


def test_sample_does_not_mutate_state():
    for dist in ALL:
        rng = np.random.default_rng(0)
        state = dist.init(rng, 2, TF)
        snapshot = {k: np.copy(v) for k, v in state.items()} if isinstance(state, dict) else state
        dist.sample(state, rng, 100)
        if isinstance(state, dict):
            for k, v in snapshot.items():
                np.testing.assert_array_equal(state[k], v)
        else:
            assert state == snapshot


@pytest.mark.parametrize("dist", [Vibration(frequencies=(5.0, 37.0, 120.0), amplitudes=(20.0, 3.0, 0.5)),
                                  Drift(offset=2.0, amplitude=3.0, frequency=0.2)], ids=lambda d: type(d).__name__)
@pytest.mark.parametrize("axes", [1, 2])
def test_sample_many_is_each_episode_sampled_alone(dist, axes):
    """The batched env's call: many episodes' blocks at once, each bitwise its own sample."""
    rng = np.random.default_rng(4)
    states = [dist.init(rng, axes, TF) for _ in range(5)]
    for i, s in enumerate(states):
        s["k"] = 400 * i + 7  # episodes at different points
    snapshot = [dict(s) for s in states]
    many, after = dist.sample_many(states, [rng] * 5, 400)
    assert many.shape == (5, 400, axes)
    for s, w, a, snap in zip(states, many, after, snapshot):
        alone, a_alone = dist.sample(s, rng, 400)
        np.testing.assert_array_equal(w, alone)
        assert a["k"] == a_alone["k"] == snap["k"] + 400 and s["k"] == snap["k"]  # states not changed


@pytest.mark.parametrize("dist", [*ALL, Drift(offset=2.0, amplitude=3.0, frequency=0.2)],
                         ids=lambda d: type(d).__name__)
def test_sample_many_draws_each_episode_from_its_own_generator(dist):
    """Every kind has sample_many (the batched env calls it, whatever the kind): the random
    ones draw episode i's block from rngs[i], as sample would, the same bits."""
    axes, seeds = 2, [3, 9, 27]
    states = [dist.init(np.random.default_rng(s), axes, TF) for s in seeds]
    many, after = dist.sample_many(states, [np.random.default_rng(s + 1) for s in seeds], 250)
    assert many.shape == (3, 250, axes) and len(after) == 3
    for s, state, w, a in zip(seeds, states, many, after):
        rng = np.random.default_rng(s + 1)
        alone, a_alone = dist.sample(state, rng, 250)
        np.testing.assert_array_equal(w, alone)
        if isinstance(a, dict):  # the new states are sample's
            assert a.keys() == a_alone.keys()
            for key in a:
                np.testing.assert_array_equal(a[key], a_alone[key])
        else:
            assert a == a_alone


@pytest.mark.parametrize("dist", [*ALL, Drift()], ids=lambda d: type(d).__name__)
def test_sample_many_wants_one_generator_per_episode(dist):
    rng = np.random.default_rng(0)
    states = [dist.init(rng, 1, TF) for _ in range(3)]
    with pytest.raises(InvalidValueError, match="one generator per episode, got 2 for 3 episodes") as info:
        dist.sample_many(states, [rng, rng], 10)
    assert info.value.field == "rngs"


def test_used_up_is_the_one_rule_both_envs_draw_by():
    assert used_up(400, 400) and used_up(401, 400) and not used_up(399, 400) and not used_up(0, 400)
    np.testing.assert_array_equal(used_up(np.array([0, 399, 400, 7]), 400), [False, False, True, False])


def test_the_single_env_draws_a_block_where_it_is_used_up(monkeypatch):
    """A new episode starts used up (the first step draws) and draws again exactly every
    frame period, from the env's own generator."""
    env = TipTiltMirrorEnv(disturbance=White(std=1.0), max_frames=3)
    env.reset(seed=0)
    calls = []
    real = White.sample_many

    def spy(self, states, rngs, steps):
        calls.append((env.fast_steps, steps, rngs[0] is env.np_random))
        return real(self, states, rngs, steps)

    monkeypatch.setattr(White, "sample_many", spy)
    N = env.timing.frame_steps
    for _ in range(2 * N + 1):
        env.step(np.zeros(env.action_space.shape))
    assert calls == [(0, N, True), (N, N, True), (2 * N, N, True)]


def test_the_batched_env_draws_every_kind_through_sample_many(monkeypatch):
    """No kind is told apart by its attributes: every env's block comes from sample_many,
    the due envs' together, each with its own stream."""
    vec = TipTiltMirrorVectorEnv(num_envs=3, disturbance=BandLimited(std=1.0, cutoff=20.0))
    vec.reset(seed=1)
    calls = []
    real = BandLimited.sample_many

    def spy(self, states, rngs, steps):
        calls.append((len(states), len({id(r) for r in rngs})))
        return real(self, states, rngs, steps)

    monkeypatch.setattr(BandLimited, "sample_many", spy)
    vec.step(np.zeros(vec.action_space.shape))
    assert calls == [(3, 3)]


def test_vibration_formula():
    dist = Vibration(frequencies=(5.0, 37.0), amplitudes=(20.0, 3.0))
    rng = np.random.default_rng(1)
    state = dist.init(rng, 2, TF)
    phases = state["phases"]
    assert phases.shape == (2, 2)
    w, _ = dist.sample(state, rng, 500)
    k = np.arange(500)[:, None]
    want = 20.0 * np.sin(2 * np.pi * 5.0 * k * TF + phases[0]) + 3.0 * np.sin(
        2 * np.pi * 37.0 * k * TF + phases[1]
    )
    np.testing.assert_allclose(w, want, rtol=1e-12, atol=1e-10)


def test_band_limited_statistics():
    dist = BandLimited(std=2.0, cutoff=10.0)
    w = _draw(dist, 0, 4, [100_000])
    alpha = np.exp(-2 * np.pi * 10.0 * TF)
    assert w.std() == pytest.approx(2.0, rel=0.05)
    lag1 = np.mean(w[1:] * w[:-1]) / np.mean(w * w)
    assert lag1 == pytest.approx(alpha, abs=0.01)


def test_band_limited_starts_stationary():
    dist = BandLimited(std=2.0, cutoff=10.0)
    starts = np.array([_draw(dist, s, 1, [1])[0, 0] for s in range(2000)])
    assert starts.std() == pytest.approx(2.0, rel=0.06)


def test_white_statistics():
    w = _draw(White(std=3.0), 0, 2, [50_000])
    assert w.mean() == pytest.approx(0.0, abs=0.05)
    assert w.std() == pytest.approx(3.0, rel=0.02)


def test_zero_std_is_silent():
    np.testing.assert_array_equal(_draw(White(std=0.0), 0, 2, [10]), 0.0)
    np.testing.assert_array_equal(_draw(BandLimited(std=0.0), 0, 2, [10]), 0.0)


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        (lambda: White(std=-1.0), "White.std"),
        (lambda: White(std=float("nan")), "White.std"),
        (lambda: BandLimited(std=-0.1), "BandLimited.std"),
        (lambda: BandLimited(cutoff=0.0), "BandLimited.cutoff"),
        (lambda: BandLimited(cutoff=-5.0), "BandLimited.cutoff"),
        (lambda: BandLimited(cutoff=float("inf")), "BandLimited.cutoff"),
        (lambda: Vibration(frequencies=(1.0, 2.0), amplitudes=(1.0,)), "Vibration.amplitudes"),
        (lambda: Vibration(frequencies=(-1.0,), amplitudes=(1.0,)), "Vibration.frequencies"),
        (lambda: Vibration(frequencies=(np.nan,), amplitudes=(1.0,)), "Vibration.frequencies"),
        (lambda: Vibration(frequencies=(1.0,), amplitudes=(np.inf,)), "Vibration.amplitudes"),
    ],
)
def test_bad_parameters_raise(factory, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        factory()


def test_non_numeric_parameters_raise():
    with pytest.raises(TypeError, match=r"White\.std"):
        White(std="loud")
    with pytest.raises((TypeError, ValueError)):
        Vibration(frequencies=("a",), amplitudes=(1.0,))


def test_make_disturbance():
    assert make_disturbance(None) is None
    d = White(std=1.0)
    assert make_disturbance(d) is d
    assert make_disturbance({"kind": "white", "std": 2.0}) == White(std=2.0)
    assert make_disturbance({"kind": "band_limited", "std": 1.0, "cutoff": 5.0}) == BandLimited(
        std=1.0, cutoff=5.0
    )
    v = make_disturbance({"kind": "vibration", "frequencies": [3.0], "amplitudes": [1.0]})
    assert v == Vibration(frequencies=(3.0,), amplitudes=(1.0,))
    spec = {"kind": "white", "std": 2.0}
    make_disturbance(spec)
    assert spec == {"kind": "white", "std": 2.0}  # the spec is not consumed
    with pytest.raises(ValueError, match="kind"):
        make_disturbance({"kind": "pink"})
    with pytest.raises(ValueError, match="kind"):
        make_disturbance({"std": 1.0})
    with pytest.raises(TypeError, match="disturbance"):
        make_disturbance(3.0)


# --- the exception rule, bounds --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        (lambda: Vibration(frequencies="abc"), "Vibration.frequencies"),
        (lambda: Vibration(frequencies=[1j]), "Vibration.frequencies"),
        (lambda: Vibration(frequencies=np.array([1.0 + 0j])), "Vibration.frequencies"),
        (lambda: Vibration(frequencies=[True]), "Vibration.frequencies"),
        (lambda: Vibration(amplitudes=[None]), "Vibration.amplitudes"),
        (lambda: Vibration(frequencies=[[1.0], [2.0, 3.0]]), "Vibration.frequencies"),
        (lambda: White(std=True), "White.std"),
        (lambda: White(std="1.5"), "White.std"),
        (lambda: BandLimited(cutoff=1j), "BandLimited.cutoff"),
        (lambda: make_disturbance({"kind": 3}), "kind"),
        (lambda: make_disturbance([("kind", "white")]), "disturbance"),
        (lambda: make_disturbance("white"), "disturbance"),
    ],
)
def test_wrong_kind_raises_invalid_input(factory, field):
    with pytest.raises(InvalidInputError, match=field.replace(".", r"\.")):
        factory()


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: White(std=1e300), r"White\.std must be <= 1e\+100"),
        (lambda: BandLimited(std=1e101), r"BandLimited\.std must be <= 1e\+100"),
        (lambda: BandLimited(cutoff=1e300), r"BandLimited\.cutoff must be <= 1e\+100"),
        (lambda: Vibration(amplitudes=(-1e300,)), r"Vibration\.amplitudes must be finite and at most 1e\+100"),
        (lambda: Vibration(frequencies=(1e300,)), r"Vibration\.frequencies must be finite, >= 0 and <= 1e\+100"),
        (lambda: Vibration(frequencies=[[1.0]], amplitudes=[[1.0]]), r"Vibration\.frequencies must be .* 1-D"),
        (lambda: make_disturbance({"kind": "white", "foo": 1}),
         r"'white': unknown key\(s\) \['foo'\]; known: \['std'\]"),
    ],
)
def test_out_of_range_raises_value_error(factory, match):
    with pytest.raises(ValueError, match=match) as info:
        factory()
    assert not isinstance(info.value, InvalidInputError)


def test_bounds():
    assert White(std=2.0).bound == 20.0
    assert BandLimited(std=0.5).bound == 5.0
    assert Vibration(frequencies=(1.0, 2.0), amplitudes=(3.0, -4.0)).bound == 7.0
    for dist in ALL:
        assert np.max(np.abs(_draw(dist, 0, 2, [5000]))) < dist.bound


def test_negative_zero_std_is_silent():
    np.testing.assert_array_equal(_draw(White(std=-0.0), 0, 1, [5]), 0.0)
    np.testing.assert_array_equal(_draw(BandLimited(std=-0.0), 0, 1, [5]), 0.0)
