"""The IBE's settings objects (estimators.ibe.settings): defaults, validation, frozen values,
and that the estimator runs by them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import IBE
from estimators.ibe import GaussNewtonSettings, StartupSettings

#: The module constants these settings replace (estimators.ibe.estimator before them): the
#: defaults are these numbers, so a default IBE behaves as it did.
SOLVER_CONSTANTS = dict(max_iter=30, xtol=1e-10, ftol=1e-9, stat_tol=0.1, near=10.0, trusted=3.0, trusted_shift=0.01,
                        backtracks=12, turn_back_cos=0.5, turn_back_alpha=0.5, trial_jacobian=0.5, huber_reject=10.0,
                        huber_reject_max=0.01)
STARTUP_CONSTANTS = dict(hypotheses=4, candidates=500, refined=2, tries=4, per_axis=4, joint_per_axis=3, regions=6,
                         levels=(0.05, 0.3, 0.6), means=5, floor_sigmas=5.0, region_gap=4.0, region_margin=4.0,
                         spread_pad=1.0, bin_sigmas=2.0, refine_seeds=8, refine_scales=(0.15, 0.05), refine_split=2,
                         seed_separation=0.25, pick_separation=0.5, hypothesis_separation=0.05, held_fraction=1e-3,
                         slow_tone=1.0, baseline_stiffness=100.0, baseline_min_std=1e-2)


@pytest.mark.parametrize("cls, constants", [(GaussNewtonSettings, SOLVER_CONSTANTS),
                                            (StartupSettings, STARTUP_CONSTANTS)])
def test_the_defaults_are_the_former_constants(cls, constants):
    assert dataclasses.asdict(cls()) == constants
    assert {f.name for f in dataclasses.fields(cls)} == set(constants)


@pytest.mark.parametrize("cls", [GaussNewtonSettings, StartupSettings])
def test_settings_are_frozen_hashable_values(cls):
    a, b = cls(), cls()
    assert a == b and hash(a) == hash(b) and a is not b
    field = dataclasses.fields(cls)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(a, field, 7)
    changed = dataclasses.replace(a, **{field: 7})
    assert changed != a and getattr(changed, field) == 7


def test_values_are_normalized():
    """numpy numbers and lists are kept as Python numbers and tuples (hashable, printable)."""
    s = GaussNewtonSettings(max_iter=np.int64(7), xtol=np.float32(0.25))
    assert type(s.max_iter) is int and type(s.xtol) is float and s.max_iter == 7 and s.xtol == 0.25
    t = StartupSettings(levels=[0.1, np.float64(0.5)], refine_scales=[])
    assert t.levels == (0.1, 0.5) and t.refine_scales == ()
    hash(t)


BAD_VALUES = [
    (GaussNewtonSettings, "max_iter", 0), (GaussNewtonSettings, "max_iter", 10**6),
    (GaussNewtonSettings, "xtol", -1e-3), (GaussNewtonSettings, "xtol", 2.0), (GaussNewtonSettings, "ftol", math.nan),
    (GaussNewtonSettings, "stat_tol", -1.0), (GaussNewtonSettings, "near", 0.0), (GaussNewtonSettings, "trusted", -1.0),
    (GaussNewtonSettings, "trusted_shift", math.inf), (GaussNewtonSettings, "backtracks", 0),
    (GaussNewtonSettings, "turn_back_cos", 1.5), (GaussNewtonSettings, "turn_back_alpha", 0.0),
    (GaussNewtonSettings, "trial_jacobian", -0.5), (GaussNewtonSettings, "huber_reject", 0.0),
    (GaussNewtonSettings, "huber_reject_max", 1.5),
    (StartupSettings, "hypotheses", 0), (StartupSettings, "hypotheses", 101), (StartupSettings, "candidates", 0),
    (StartupSettings, "candidates", 10**9), (StartupSettings, "refined", 0), (StartupSettings, "levels", ()),
    (StartupSettings, "levels", (0.5, 1.5)), (StartupSettings, "levels", (0.0,)), (StartupSettings, "means", 0),
    (StartupSettings, "floor_sigmas", -1.0), (StartupSettings, "bin_sigmas", 0.0),
    (StartupSettings, "refine_scales", (-0.1,)), (StartupSettings, "held_fraction", 0.0),
    (StartupSettings, "baseline_stiffness", -5.0), (StartupSettings, "hypothesis_separation", math.nan),
]


@pytest.mark.parametrize("cls, field, value", BAD_VALUES, ids=lambda v: repr(v) if not isinstance(v, type) else "")
def test_out_of_range_values_are_refused_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field}") as raised:
        cls(**{field: value})
    assert not isinstance(raised.value, TypeError)  # the right kind, out of range
    assert isinstance(raised.value, InvalidValueError) and raised.value.field.startswith(f"{cls.__name__}.{field}")


WRONG_KINDS = [
    (GaussNewtonSettings, "max_iter", 3.0), (GaussNewtonSettings, "max_iter", True), (GaussNewtonSettings, "xtol", "1"),
    (GaussNewtonSettings, "stat_tol", None), (GaussNewtonSettings, "near", [1.0]),
    (StartupSettings, "hypotheses", "4"), (StartupSettings, "levels", 0.5), (StartupSettings, "levels", ("a",)),
    (StartupSettings, "refine_scales", None), (StartupSettings, "slow_tone", 1j),
]


@pytest.mark.parametrize("cls, field, value", WRONG_KINDS, ids=lambda v: repr(v) if not isinstance(v, type) else "")
def test_values_of_the_wrong_kind_are_refused_naming_the_field(cls, field, value):
    with pytest.raises(InvalidInputError, match=rf"{cls.__name__}\.{field}"):
        cls(**{field: value})


def test_the_rules_across_fields():
    with pytest.raises(ValueError, match=r"GaussNewtonSettings\.trusted must be <= near \(2\), got 3"):
        GaussNewtonSettings(near=2.0)
    GaussNewtonSettings(near=2.0, trusted=2.0)
    with pytest.raises(ValueError, match=r"StartupSettings\.tries must be >= refined \(3\), got 2"):
        StartupSettings(refined=3, tries=2)


INT_FIELDS = [(c, f.name) for c in (GaussNewtonSettings, StartupSettings) for f in dataclasses.fields(c)
              if f.type == "int"]


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.sampled_from(INT_FIELDS), st.integers(max_value=0))
def test_every_count_below_one_is_refused(case, value):
    cls, field = case
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} must be >= 1, got {value}"):
        cls(**{field: value})


FLOAT_FIELDS = [(c, f.name) for c in (GaussNewtonSettings, StartupSettings) for f in dataclasses.fields(c)
                if f.type == "float"]


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.sampled_from(FLOAT_FIELDS), st.one_of(st.floats(max_value=-1e-300), st.just(math.nan), st.just(math.inf)))
def test_every_negative_or_non_finite_real_is_refused(case, value):
    cls, field = case
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field}"):
        cls(**{field: value})


def test_the_estimator_runs_by_its_settings():
    """The defaults given explicitly are the defaults (the same bits); the settings reach the
    solver (``max_iter``) and the start-up (``hypotheses``)."""
    rng = np.random.default_rng(5)
    cam = Camera()
    base = IBE(camera=cam)
    us = np.zeros((base.timing.frame_steps, 1))
    x = np.array([0.5, -0.05])
    frames = []
    for _ in range(3):
        frames.append(cam.capture(base.lifted.exposure_outputs(x, us), base.timing.tf, rng))
        x = base.lifted.next_start(x, us)
    explicit = IBE(camera=cam, solver=GaussNewtonSettings(), startup=StartupSettings())
    for Y in frames:
        np.testing.assert_array_equal(base.update(Y, us), explicit.update(Y, us))
        np.testing.assert_array_equal(base.P_post, explicit.P_post)
    one = IBE(camera=cam, startup=StartupSettings(hypotheses=1))
    one.update(frames[0], us)
    assert one.diagnostics.extra["hypotheses"] == 1 and one.tracking.contest is None
    for max_iter in (30, 1):
        short = IBE(camera=cam, solver=GaussNewtonSettings(max_iter=max_iter))
        short.reset(x0=np.array([0.5, -0.05]) * 1.3)
        short.update(frames[0], us)
        assert (short.diagnostics.iterations == 1) == (max_iter == 1)


def test_the_estimator_refuses_what_is_not_a_settings_object():
    with pytest.raises(InvalidInputError, match="solver must be a GaussNewtonSettings"):
        IBE(solver={"max_iter": 3})
    with pytest.raises(InvalidInputError, match="startup must be a StartupSettings"):
        IBE(startup=GaussNewtonSettings())
