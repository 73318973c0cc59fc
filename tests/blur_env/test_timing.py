"""Timing (eq. 5): validation, delivery step, locate and is_exposed."""

from __future__ import annotations

import re

import numpy as np
import pytest

from blur_env import InvalidInputError, Timing


def test_defaults_are_the_papers():
    t = Timing()
    assert (t.tf, t.frame_steps, t.exposure_steps, t.start_step, t.readout_steps) == (
        1e-3,
        400,
        100,
        0,
        0,
    )
    assert t.frame_period == pytest.approx(0.4)
    assert t.exposure_time == pytest.approx(0.1)


def test_numpy_integers_are_accepted_and_normalized():
    t = Timing(tf=np.float64(1e-3), frame_steps=np.int64(10), exposure_steps=np.int32(3))
    assert type(t.frame_steps) is int and type(t.exposure_steps) is int
    assert type(t.tf) is float


@pytest.mark.parametrize(("N", "Ne"), [(400, 400), (400, 401), (2, 2), (10, 50)])
def test_exposure_not_shorter_than_frame_raises(N, Ne):
    with pytest.raises(ValueError, match="exposure_steps"):
        Timing(frame_steps=N, exposure_steps=Ne)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("frame_steps", 400.0),
        ("frame_steps", 10.5),
        ("frame_steps", "400"),
        ("frame_steps", True),
        ("exposure_steps", 2.5),
        ("exposure_steps", None),
        ("start_step", 1.5),
        ("readout_steps", 0.5),
        ("readout_steps", False),
    ],
)
def test_non_integer_fields_raise(field, value):
    with pytest.raises((TypeError, ValueError), match=field):
        Timing(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("frame_steps", 1),
        ("frame_steps", -400),
        ("exposure_steps", 0),
        ("exposure_steps", -1),
        ("start_step", -1),
        ("readout_steps", -1),
    ],
)
def test_negative_or_too_small_fields_raise(field, value):
    with pytest.raises(ValueError, match=field):
        Timing(**{field: value})


@pytest.mark.parametrize("tf", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_tf_raises(tf):
    with pytest.raises(ValueError, match="tf"):
        Timing(tf=tf)


def test_non_numeric_tf_raises():
    with pytest.raises((TypeError, ValueError), match="tf"):
        Timing(tf="fast")


def test_smallest_valid_timing():
    t = Timing(frame_steps=2, exposure_steps=1)
    assert t.delivery_step(0) == 0
    assert t.delivery_step(3) == 6


@pytest.mark.parametrize(
    ("N", "Ne", "s0", "r"), [(10, 4, 3, 2), (400, 100, 0, 0), (400, 100, 1000, 7), (5, 1, 0, 12)]
)
def test_delivery_step(N, Ne, s0, r):
    t = Timing(frame_steps=N, exposure_steps=Ne, start_step=s0, readout_steps=r)
    for j in range(5):
        assert t.frame_start(j) == s0 + j * N
        assert t.delivery_step(j) == s0 + j * N + Ne - 1 + r
        # never before the last exposed step (causality)
        assert t.delivery_step(j) >= t.frame_start(j) + Ne - 1


@pytest.mark.parametrize(("N", "Ne", "s0"), [(10, 4, 3), (7, 6, 0), (400, 100, 1000)])
def test_locate_and_is_exposed(N, Ne, s0):
    t = Timing(frame_steps=N, exposure_steps=Ne, start_step=s0)
    for k in range(s0 + 3 * N + 1):
        j, i = t.locate(k)
        if k < s0:
            assert j == -1
            assert i == k - s0
            assert not t.is_exposed(k)
        else:
            assert 0 <= i < N
            assert k == s0 + j * N + i
            assert t.is_exposed(k) == (i < Ne)
    # exactly Ne exposed steps per frame period
    exposed = [k for k in range(s0, s0 + 3 * N) if t.is_exposed(k)]
    assert len(exposed) == 3 * Ne
    assert exposed[:Ne] == list(range(s0, s0 + Ne))


def test_frozen():
    t = Timing()
    with pytest.raises(AttributeError):
        t.frame_steps = 10


@pytest.mark.parametrize(
    ("field", "value"),
    [("tf", True), ("tf", "1e-3"), ("tf", 1j), ("frame_steps", 400.0), ("exposure_steps", np.True_)],
)
def test_wrong_kind_raises_invalid_input(field, value):
    with pytest.raises(InvalidInputError, match=rf"Timing\.{field}"):
        Timing(**{field: value})


def test_limits():
    with pytest.raises(ValueError, match=r"Timing\.frame_steps must be <= 1000000"):
        Timing(frame_steps=10**9, exposure_steps=1)
    t = Timing(frame_steps=10**6, exposure_steps=1, start_step=10**30, readout_steps=100 * 10**6)
    assert t.delivery_step(0) == 10**30 + 10**8


@pytest.mark.parametrize("tf", [1e-300, 1e-10, 9.99e-10, 1000.0001, 1e4, 1e300])
def test_tf_outside_the_physical_range_raises(tf):
    """1 ns .. 17 min: tf = 1e-300 made LAPACK's scaling fail and every estimator cost NaN."""
    with pytest.raises(ValueError, match=r"^Timing\.tf must lie in \[1e-09, 1000\] s \(a fast period of 1 ns to "
                       rf"17 minutes\), got {re.escape(repr(tf))}$") as info:
        Timing(tf=tf)
    assert not isinstance(info.value, InvalidInputError)


@pytest.mark.parametrize("tf", [1e-9, 2.5e-4, 1e-3, 1.0, 1e3])
def test_tf_within_the_physical_range(tf):
    assert Timing(tf=tf).tf == tf


@pytest.mark.parametrize(("N", "r"), [(400, 40001), (400, 10**10), (2, 201), (10**6, 10**8 + 1)])
def test_a_readout_beyond_100_frame_periods_raises(N, r):
    with pytest.raises(ValueError, match=rf"^Timing\.readout_steps must be at most 100 frame periods "
                       rf"\(100 \* frame_steps = {100 * N} fast steps\), got {r}$"):
        Timing(frame_steps=N, exposure_steps=1, readout_steps=r)


@pytest.mark.parametrize(("N", "Ne", "r"), [(400, 100, 40000), (400, 100, 450), (2, 1, 200), (5, 1, 12)])
def test_a_readout_of_a_few_frame_periods_is_legal(N, Ne, r):
    """A delay above N - Ne delivers the frame in a later period (docs/conventions.md)."""
    t = Timing(frame_steps=N, exposure_steps=Ne, readout_steps=r)
    assert t.readout_steps == r and t.delivery_step(0) == Ne - 1 + r


@pytest.mark.parametrize("k", [-1, -400, np.int64(-5)])
def test_negative_steps_are_no_steps(k):
    t = Timing(start_step=10)
    with pytest.raises(ValueError, match="k must be >= 0"):
        t.locate(k)
    with pytest.raises(ValueError, match="k must be >= 0"):
        t.is_exposed(k)
    assert t.locate(0) == (-1, -10)  # a step before s0 is still a step
