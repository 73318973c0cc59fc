"""Property: any constructor or reset argument gives an error naming it, or finite results."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blur_env import Camera
from estimators import IBE, MBE1, MomentEKF

X0 = np.array([0.12, 0.03])
U = np.zeros((400, 1))
CAM = Camera()
FRAME = CAM.capture(MBE1().lifted.exposure_outputs(X0, U), 1e-3, np.random.default_rng(0))

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e-300, 1e300, -1e300, 0.5, 2.0]),
    st.integers(-3, 5),
    st.booleans(),
    st.complex_numbers(max_magnitude=1e3),
    st.text(max_size=3),
    st.none(),
)
vectors = st.one_of(numbers, st.lists(numbers, min_size=0, max_size=3))
matrices = st.one_of(
    vectors,
    st.lists(st.lists(numbers, min_size=2, max_size=2), min_size=2, max_size=2),
    st.sampled_from([np.eye(2), -np.eye(2), np.array([[1.0, 2.0], [0.0, 1.0]]), 1e300 * np.eye(2)]),
)

CASES = st.one_of(
    st.tuples(st.just(MBE1), st.just("poles"), vectors),
    st.tuples(st.just(MBE1), st.just("L"), vectors),
    st.tuples(st.just(MBE1), st.just("P0"), matrices),
    st.tuples(st.just(MomentEKF), st.just("order"), numbers),
    st.tuples(st.just(MomentEKF), st.just("Q"), matrices),
    st.tuples(st.just(MomentEKF), st.just("R"), matrices),
    st.tuples(st.just(MomentEKF), st.just("P0"), matrices),
    st.tuples(st.just(MomentEKF), st.just("second_order"), numbers),
    st.tuples(st.just(IBE), st.just("horizon"), numbers),
    st.tuples(st.just(IBE), st.just("huber_delta"), numbers),
    st.tuples(st.just(IBE), st.just("reacquire"), numbers),
    st.tuples(st.just(IBE), st.just("background_drift"), numbers),
    st.tuples(st.just(IBE), st.just("weighting"), st.one_of(numbers, st.sampled_from(["camera", "x"]))),
    st.tuples(st.just(IBE), st.just("axes"), numbers),
    st.tuples(st.just(MBE1), st.just("x0"), vectors),
    st.tuples(st.just(MomentEKF), st.just("reset P0"), matrices),
)


# an extreme covariance a user gives (P0 or R at 1e-300 beside 1) makes filterpy's S
# ill-conditioned: scipy warns, the results stay finite, which is what is asserted
@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")
@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(CASES)
def test_an_argument_is_named_or_the_results_are_finite(case):
    cls, field, value = case
    name = field.split()[-1]
    try:
        if field == "x0":
            est = cls(camera=CAM)
            est.reset(x0=value)
        elif field == "reset P0":
            est = cls(camera=CAM)
            est.reset(x0=X0, P0=value)
        else:
            est = cls(camera=CAM, **{field: value})
            est.reset(x0=X0)
    except (ValueError, TypeError) as exc:
        assert name in str(exc), (field, value, exc)
        return
    x = est.update(FRAME, U)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(est.x_next))
    if est.P_next is not None:
        assert np.all(np.isfinite(est.P_next))
