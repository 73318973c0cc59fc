"""filterpy's names, one meaning each (``filterpy.kalman``): after ``update(frame j)`` the
attributes ``x_prior``/``P_prior`` (the prior frame j was fused with) and ``x_post``/``P_post``
(its posterior) are ``RunResult``'s row j, for every estimator, through start-up, skipped and
missed frames; ``x_next``/``P_next`` is the next frame's prior."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera
from estimators import IBE, MBE1, MomentEKF

ESTIMATORS = [IBE, MomentEKF, MBE1]
X0 = np.array([0.12, 0.03])
CAM = Camera()
N = 400
#: What a frame of a recording is: a spot, one without any (background only: skipped, or the
#: start-up waits), a saturated one (skipped), a missed one (None: predicted through).
KINDS = ("spot", "empty", "saturated", "missed")


def _recording(kinds, seed: int = 0):
    """Frames of the given kinds along a moving spot, and their inputs."""
    rng = np.random.default_rng(seed)
    lifted = MBE1(camera=CAM).lifted
    us = rng.normal(0.0, 5.0, size=(len(kinds), N, 1))
    x, frames = X0.copy(), []
    for kind, u in zip(kinds, us):
        if kind == "spot":
            frames.append(CAM.capture(lifted.exposure_outputs(x, u), 1e-3, rng))
        elif kind == "empty":
            frames.append(CAM.capture(np.full((100, 1), 5000.0), 1e-3, rng))  # the spot far off
        elif kind == "saturated":
            frames.append(np.full(CAM.shape, CAM.saturation))
        else:
            frames.append(None)
        x = lifted.next_start(x, u)
    return frames, us


def _state(x, nx):
    return np.zeros(nx) if x is None else x


def _cov(P, nx):
    return np.full((nx, nx), np.nan) if P is None else P


def _check_against_run(cls, kinds, x0=None, seed: int = 0) -> list:
    """Update by hand and compare every frame's attributes with ``run``'s rows bit for bit;
    returns the run's diagnostics (the frames' fates)."""
    frames, us = _recording(kinds, seed)
    res = cls(camera=CAM).run(frames, us, x0=x0)
    est = cls(camera=CAM)
    est.reset(x0=x0)
    nx = est.nx
    missed = np.full(CAM.shape, np.nan)
    for j, (Y, u) in enumerate(zip(frames, us)):
        x_next, P_next = est.x_next, est.P_next
        x_post = est.update(missed if Y is None else Y, u)
        np.testing.assert_array_equal(x_post, res.x_post[j])
        # the prior the frame was fused with is the one the last update predicted
        assert est.x_prior is x_next and est.P_prior is P_next
        np.testing.assert_array_equal(_state(est.x_prior, nx), res.x_prior[j])
        np.testing.assert_array_equal(_state(est.x_post, nx), res.x_post[j])
        if res.P_prior is not None:
            np.testing.assert_array_equal(_cov(est.P_prior, nx), res.P_prior[j])
            np.testing.assert_array_equal(_cov(est.P_post, nx), res.P_post[j])
        if est.x_post is not None:  # the next prior is the posterior propagated
            assert est.x_next is not None and est.P is est.P_post
            np.testing.assert_allclose(est.x_next, est.lifted.next_start(est.x_post, u), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(res.trajectory[-1], _state(est.x_next, nx))
    return res.diagnostics


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_attributes_are_the_run_result_through_start_up_skipped_and_missed_frames(cls):
    kinds = ["empty", "spot", "spot", "missed", "spot", "saturated", "empty", "spot", "missed", "spot"]
    diags = _check_against_run(cls, kinds)
    # the recording has what it is meant to have: a start-up that waits, then starts
    assert diags[0].skipped and "start-up waits" in diags[0].reason
    assert not diags[1].skipped
    assert diags[3].skipped and diags[3].reason.startswith("frame missed")
    assert diags[5].skipped and "saturated" in diags[5].reason
    assert diags[6].skipped and not diags[7].skipped


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_a_cold_start_frame_has_no_prior_and_a_warm_one_its_reset(cls):
    frames, us = _recording(["spot", "spot"])
    est = cls(camera=CAM)
    est.reset()
    est.update(frames[0], us[0])
    assert est.x_prior is None and est.x_post is not None and est.x_next is not None
    est.update(frames[1], us[1])
    assert est.x_prior is not None
    est.reset(x0=X0 * 1.05)
    x0 = est.x_next
    est.update(frames[0], us[0])
    assert est.x_prior is x0


@settings(max_examples=6, deadline=None, derandomize=True, database=None)
@given(kinds=st.lists(st.sampled_from(KINDS), min_size=1, max_size=7), warm=st.booleans(),
       cls=st.sampled_from(ESTIMATORS))
def test_attributes_are_the_run_result_for_any_recording(kinds, warm, cls):
    _check_against_run(cls, kinds, x0=X0 * 1.05 if warm else None, seed=len(kinds))


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_the_exposure_path_is_the_posterior_trajectorys_pointing_over_the_exposure(cls):
    frames, us = _recording(["spot", "spot"])
    est = cls(camera=CAM)
    with pytest.raises(RuntimeError, match="exposure_path"):
        est.exposure_path()
    est.reset(x0=X0 * 1.05)
    est.update(frames[0], us[0])
    path = est.exposure_path()
    Ne = est.timing.exposure_steps
    # y(j, i) = C x(j, i) over the exposure's steps: the fast trajectory's outputs
    C = np.asarray(est.lifted.O, float)[:, 0, :]  # the output map of the exposure's first step
    assert path.shape == (Ne, est.axes)
    np.testing.assert_allclose(path, est.trajectory()[:Ne] @ C.T, rtol=1e-9, atol=1e-9)
    est.predict(us[1])
    np.testing.assert_array_equal(est.exposure_path(), path)  # still the last updated frame's


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_predict_keeps_the_posterior_and_makes_the_prediction_the_prior(cls):
    frames, us = _recording(["spot", "spot"])
    est = cls(camera=CAM)
    est.reset(x0=X0 * 1.05)
    est.update(frames[0], us[0])
    post, P_post, x_next, P_next = est.x_post, est.P_post, est.x_next, est.P_next
    traj = est.trajectory()
    x = est.predict(us[1])
    assert est.x_post is post and est.P_post is P_post  # filterpy keeps them
    np.testing.assert_array_equal(x, est.lifted.next_start(x_next, us[1]))
    np.testing.assert_array_equal(est.x_next, x)
    As = est.lifted.As
    np.testing.assert_allclose(est.P_next, As @ P_next @ As.T + est.Q, rtol=1e-9, atol=1e-18)
    assert est.x_prior is est.x_next and est.P_prior is est.P_next and est.P is est.P_next
    np.testing.assert_array_equal(est.trajectory(), traj)  # still the last updated period's
    # the period of the last update is past: committing its inputs moves nothing
    np.testing.assert_array_equal(est.commit_inputs(us[0]), est.x_next)
    np.testing.assert_array_equal(est.x_next, x)
