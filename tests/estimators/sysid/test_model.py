"""The parametrization and its sensitivities: the nominal back exactly, derivatives equal to
central differences of the lifted matrices, bad nominal plants refused naming the field."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sysid_worlds import assert_sensitivities

from blur_env import Plant, Timing
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import discretize
from estimators.core.lifting import lift
from estimators.sysid.model import AxisModel, axis_sensitivity

TIMING = Timing(frame_steps=40, exposure_steps=10)


def _other_coordinates() -> Plant:
    """A resonant plant in coordinates that are not the canonical ones, with a zero."""
    T = np.array([[2.0, 0.5], [-0.3, 1.5]])
    A = np.array([[0.0, -300.0], [1.0, -0.9]])
    B = np.array([[1.0], [0.2]])
    C = np.array([[0.0, 700.0]])
    Ti = np.linalg.inv(T)
    return Plant(A=Ti @ A @ T, B=Ti @ B, C=C @ T)


@pytest.mark.parametrize("plant", [Plant.fsm(), _other_coordinates()])
def test_the_nominal_parameters_give_the_nominal_plant(plant):
    model = AxisModel.from_plant(plant)
    assert model.plant(model.theta0) == plant
    w, z, g = model.theta0
    assert np.isclose(w, np.sqrt(np.linalg.det(plant.A))) and np.isclose(plant.dc_gain(), g)
    assert np.isclose(2 * z * w, -np.trace(plant.A))


@settings(max_examples=20, deadline=None)
@given(st.floats(0.5, 2.0), st.floats(0.2, 5.0), st.floats(-3.0, 3.0).filter(lambda g: abs(g) > 0.1))
def test_the_parameters_are_what_they_say(fw, fz, g):
    """For every (omega, zeta, gain): the plant's characteristic polynomial and DC gain, its C
    the nominal's (the state coordinates never move)."""
    model = AxisModel.from_plant(_other_coordinates())
    w, z = model.theta0[0] * fw, model.theta0[1] * fz
    p = model.plant([w, z, g])
    assert np.allclose(np.poly(p.A), [1.0, 2 * z * w, w * w], rtol=1e-9)
    assert np.isclose(p.dc_gain(), g, rtol=1e-9)
    assert np.array_equal(p.C, model.nominal.C)


@pytest.mark.parametrize("plant", [Plant.fsm(), _other_coordinates()])
def test_the_sensitivities_are_central_differences_of_the_lifted_matrices(plant):
    model = AxisModel.from_plant(plant)
    theta = model.theta0 * np.array([1.03, 1.4, 0.9])
    assert_sensitivities(model, theta, TIMING)
    sens = axis_sensitivity(model, theta, TIMING)
    assert sens.lifted is lift(discretize(model.plant(theta), TIMING.tf), TIMING, 1)


def test_bad_nominal_plants_are_refused_naming_the_field():
    with pytest.raises(InvalidInputError, match="plant must be a blur_env.Plant") as exc:
        AxisModel.from_plant("fsm")
    assert exc.value.field == "plant"
    third = Plant(A=-np.eye(3), B=np.ones((3, 1)), C=np.ones((1, 3)))
    with pytest.raises(InvalidValueError, match="second-order plants, got order 3"):
        AxisModel.from_plant(third, "recording.plants[0]")
    with pytest.raises(InvalidValueError, match="no positive natural frequency"):
        AxisModel.from_plant(Plant(A=[[-1.0, 0.0], [0.0, 0.0]], B=[[1.0], [1.0]], C=[[1.0, 1.0]]))
    with pytest.raises(InvalidValueError, match="not observable"):
        AxisModel.from_plant(Plant(A=[[-1.0, 0.0], [0.0, -2.0]], B=[[1.0], [1.0]], C=[[1.0, 0.0]]))
