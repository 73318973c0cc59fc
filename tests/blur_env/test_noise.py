"""Sensor noise: Poisson + Gaussian statistics, ADC rounding and saturation, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env.noise import apply_noise


def test_all_stages_off_is_identity():
    E = np.random.default_rng(0).uniform(0, 100, size=(3, 7))
    rng = np.random.default_rng(1)
    state = rng.bit_generator.state
    out = apply_noise(E, rng)
    np.testing.assert_array_equal(out, E)
    assert rng.bit_generator.state == state  # no randomness consumed


@pytest.mark.parametrize(
    ("level", "gain", "read_noise"),
    [(50.0, 4.0, 0.0), (50.0, None, 5.0), (200.0, 2.0, 3.0), (5.0, 0.5, 1.0), (1000.0, 4.0, 10.0)],
)
def test_mean_and_variance_match_poisson_gaussian_model(level, gain, read_noise):
    rng = np.random.default_rng(123)
    E = np.full((4, 50_000), level)
    Y = apply_noise(E, rng, read_noise=read_noise, gain=gain)
    var = (level / gain if gain is not None else 0.0) + read_noise**2
    assert Y.shape == E.shape and Y.dtype == np.float64
    assert Y.mean() == pytest.approx(level, rel=0.01, abs=0.01 * np.sqrt(var))
    assert Y.var() == pytest.approx(var, rel=0.03)


def test_shot_noise_is_quantized_in_electrons():
    rng = np.random.default_rng(0)
    gain = 4.0
    Y = apply_noise(np.full((1, 1000), 30.0), rng, gain=gain)
    electrons = Y * gain
    np.testing.assert_allclose(electrons, np.round(electrons), atol=1e-9)


def test_per_pixel_statistics_follow_the_expected_image():
    rng = np.random.default_rng(9)
    levels = np.array([[0.0, 10.0, 100.0, 1000.0]])
    draws = apply_noise(np.repeat(levels, 40_000, axis=0), rng, read_noise=2.0, gain=3.0)
    np.testing.assert_allclose(draws.mean(axis=0), levels[0], rtol=0.01, atol=0.05)
    np.testing.assert_allclose(draws.var(axis=0), levels[0] / 3.0 + 4.0, rtol=0.04)


def test_negative_expected_gives_no_shot_noise():
    rng = np.random.default_rng(0)
    Y = apply_noise(np.full((1, 100), -5.0), rng, gain=2.0)
    np.testing.assert_array_equal(Y, 0.0)


def test_adc_rounds_and_saturates():
    E = np.array([[-3.0, 0.2, 0.5, 1.5, 2.49, 2.51, 254.4, 254.6, 255.0, 300.0, 1e9]])
    Y = apply_noise(E, np.random.default_rng(0), bits=8)
    np.testing.assert_array_equal(
        Y, [[0.0, 0.0, 0.0, 2.0, 2.0, 3.0, 254.0, 255.0, 255.0, 255.0, 255.0]]
    )


@pytest.mark.parametrize("bits", [1, 8, 12, 16])
def test_adc_output_is_integer_and_in_range(bits):
    rng = np.random.default_rng(bits)
    E = rng.uniform(-0.1 * 2.0**bits, 1.1 * 2.0**bits, size=(20, 30))
    Y = apply_noise(E, rng, read_noise=3.0, gain=2.0, bits=bits)
    assert Y.min() >= 0 and Y.max() <= 2**bits - 1
    np.testing.assert_array_equal(Y, np.round(Y))
    assert Y.max() == 2**bits - 1  # some pixels saturate


def test_same_seed_same_image_different_seed_different():
    E = np.full((5, 40), 100.0)
    kw = {"read_noise": 5.0, "gain": 4.0, "bits": 12}
    a = apply_noise(E, np.random.default_rng(42), **kw)
    b = apply_noise(E, np.random.default_rng(42), **kw)
    c = apply_noise(E, np.random.default_rng(43), **kw)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_input_is_not_modified():
    E = np.full((2, 3), 10.0)
    before = E.copy()
    apply_noise(E, np.random.default_rng(0), read_noise=1.0, gain=1.0, bits=8)
    np.testing.assert_array_equal(E, before)


@pytest.mark.parametrize("stages", [{"gain": 4.0, "read_noise": 5.0, "bits": 12}, {"gain": 2.0}, {"read_noise": 3.0}])
def test_one_generator_per_frame_draws_each_frame_as_if_alone(stages):
    E = np.random.default_rng(0).uniform(0.0, 3000.0, size=(5, 2, 30))
    batch = [np.random.default_rng(s) for s in range(5)]
    alone = [np.random.default_rng(s) for s in range(5)]
    Y = apply_noise(E, batch, **stages)
    for n in range(5):
        np.testing.assert_array_equal(Y[n], apply_noise(E[n], alone[n], **stages))
        assert batch[n].bit_generator.state == alone[n].bit_generator.state


def test_bad_generators():
    E = np.ones((2, 1, 4))
    with pytest.raises(ValueError, match="2 generators|3 generators"):
        apply_noise(E, [np.random.default_rng(0)] * 3, gain=1.0)
    with pytest.raises(TypeError, match="rng"):
        apply_noise(E, 7, gain=1.0)
    with pytest.raises(TypeError, match="rng"):
        apply_noise(E, [np.random.default_rng(0), None], gain=1.0)
