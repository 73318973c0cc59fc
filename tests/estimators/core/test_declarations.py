"""What a subclass declares: its covariances (``P0``, ``Q``) and whether its corrections batch
(``batched_correction``, ``correct_many``, the batch model); the batching protocol of the
moment estimators' solve request (``CorrectRequest``)."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera
from estimators import IBE, MBE1, Correction, Diagnostics, Estimator, MomentEKF
from estimators.core.base import CorrectRequest
from estimators.core.lifting import vec_inputs

X0 = np.array([0.12, 0.03])
U = np.zeros((400, 1))
CAM = Camera()


def _frame(est, x, seed: int = 0) -> np.ndarray:
    return CAM.capture(est.lifted.exposure_outputs(x, U), 1e-3, np.random.default_rng(seed))


class Centroid(Estimator):
    """A first-moment Kalman filter that declares its covariances (the base does the rest)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.P0 = self.default_P0()
        self.Q = 1e-4 * self.P0

    def _correct(self, Y, us) -> Correction:
        Cs = self.lifted.Cs
        y = self.measure(Y) - (Cs @ self.x_prior + self.lifted.Ds @ vec_inputs(us))
        S = Cs @ self.P_prior @ Cs.T + np.eye(self.axes)
        K = self.P_prior @ Cs.T @ np.linalg.inv(S)
        return Correction(self.x_prior + K @ y, (np.eye(self.nx) - K @ Cs) @ self.P_prior,
                          Diagnostics(cost=float(y @ y), converged=True))


class HookedCentroid(Centroid):
    """The same filter through the covariance hooks (a subclass written before P0/Q were
    declared: it overrides them instead)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.P0 = None  # the hooks below stand in for the declarations
        self._Q = self.Q
        self.Q = None

    def _initial_cov(self):
        return self.default_P0()

    def _propagate_cov(self, P, us):
        As = self.lifted.As
        return None if P is None else As @ P @ As.T + self._Q


def test_declared_covariances_start_and_propagate_the_prior():
    est = Centroid(camera=CAM)
    est.reset(x0=X0)
    np.testing.assert_array_equal(est.P_next, est.P0)
    assert est.P_next is not est.P0  # a copy: the declaration is never written through
    est.update(_frame(est, X0), U)
    As = est.lifted.As
    P = As @ est.P_post @ As.T + est.Q
    np.testing.assert_array_equal(est.P_next, 0.5 * (P + P.T))
    # a reset covariance wins over the declared one
    est.reset(x0=X0, P0=2.0 * est.P0)
    np.testing.assert_array_equal(est.P_next, 2.0 * est.P0)


def test_a_subclass_through_the_hooks_gives_the_same_run():
    Ys = np.stack([_frame(Centroid(camera=CAM), X0, s) for s in range(4)])
    us = np.zeros((4, 400, 1))
    a = Centroid(camera=CAM).run(Ys, us, x0=X0)
    b = HookedCentroid(camera=CAM).run(Ys, us, x0=X0)
    np.testing.assert_allclose(a.x_post, b.x_post, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.P_post, b.P_post, rtol=1e-9, atol=1e-18)


def test_an_estimator_without_covariance_keeps_none():
    class Plain(Estimator):
        def _correct(self, Y, us):
            return Correction(self.x_prior.copy(), None, Diagnostics(converged=True))

    est = Plain(camera=CAM)
    assert est.P0 is None and est.Q is None
    res = est.run(np.stack([_frame(est, X0)]), np.zeros((1, 400, 1)), x0=X0)
    assert res.P_prior is None and res.P_post is None and est.P_next is None and est.P is None


def test_which_classes_batch_is_declared():
    assert MBE1.batched_correction and MomentEKF.batched_correction
    assert not Estimator.batched_correction and not IBE.batched_correction and not Centroid.batched_correction

    class Alone(MBE1):  # its own correction, declared to run alone
        batched_correction = False

        def _correct(self, Y, us):
            return super()._correct(Y, us)

    class OwnBatch(MBE1):  # its own correction and batch, declared batched
        batched_correction = True

        def _correct(self, Y, us):
            return super()._correct(Y, us)

        @classmethod
        def correct_many(cls, requests):
            return super().correct_many(requests)

    class Inherits(MBE1):  # changes nothing of the correction
        pass

    class OwnCov(Centroid):  # a class that was never batched needs no declaration
        def _correct(self, Y, us):
            return super()._correct(Y, us)

    assert not Alone.batched_correction and Alone(camera=CAM).batch_model is None
    assert OwnBatch.batched_correction and Inherits.batched_correction and Inherits(camera=CAM).batch_model
    assert not OwnCov.batched_correction


@pytest.mark.parametrize("parent", [MBE1, MomentEKF], ids=lambda c: c.__name__)
def test_an_undeclared_correction_of_a_batched_class_is_refused_at_its_creation(parent):
    """A subclass with its own ``_correct`` would inherit a batch that is not its correction
    (update_many would give other results than its update): it must say which it is."""
    with pytest.raises(TypeError, match=(
        rf"Undeclared overrides _correct of a batched estimator \({parent.__name__} declares "
        r"batched_correction = True\): declare batched_correction = False in .*Undeclared's body"
    )):
        class Undeclared(parent):
            def _correct(self, Y, us):
                return super()._correct(Y, us)

    # a correct_many of its own is no declaration either
    with pytest.raises(TypeError, match="OwnBatchUndeclared overrides _correct"):
        class OwnBatchUndeclared(parent):
            def _correct(self, Y, us):
                return super()._correct(Y, us)

            @classmethod
            def correct_many(cls, requests):
                return super().correct_many(requests)

    class Declared(parent):  # the declaration is read down the hierarchy: a grandchild too
        batched_correction = False

        def _correct(self, Y, us):
            return super()._correct(Y, us)

    class Grandchild(Declared):
        def _correct(self, Y, us):
            return super()._correct(Y, us)

    assert not Grandchild.batched_correction


def test_an_undeclared_correction_names_the_class_that_declared_the_batch():
    class Batched(MBE1):  # declares it again: the class a grandchild is told about
        batched_correction = True

        def _correct(self, Y, us):
            return super()._correct(Y, us)

    class Child(Batched):  # no _correct: inherits the declaration
        pass

    with pytest.raises(TypeError, match=r"\(.*Batched declares batched_correction = True\)"):
        class Grandchild(Child):
            def _correct(self, Y, us):
                return super()._correct(Y, us)


@pytest.mark.parametrize("cls", [MBE1, MomentEKF], ids=lambda c: c.__name__)
def test_a_batched_correction_is_a_request_with_its_batch_key(cls):
    ests = [cls(camera=CAM) for _ in range(3)]
    other = cls(camera=Camera())  # an equal camera, another object
    for e in ests + [other]:
        e.reset(x0=X0)
    Y, us = _frame(ests[0], X0), U
    steps = ests[0].update_steps(Y, us)
    request = next(steps)
    assert isinstance(request, CorrectRequest) and request.est is ests[0]
    # the batch model is computed once and keys requests of one model and camera alike
    assert ests[0].batch_model is ests[0].batch_model
    keys = {CorrectRequest(e, Y, us).batch_key() for e in ests}
    assert len(keys) == 1 and None not in keys
    assert CorrectRequest(other, Y, us).batch_key() not in keys
    assert CorrectRequest(MBE1(camera=CAM, poles=[0.2, 0.3]), Y, us).batch_key() != CorrectRequest(
        MBE1(camera=CAM), Y, us).batch_key()
    # solve_many gives each request's solve()
    Ys = [_frame(ests[0], X0 * (1.0 + 0.01 * i), i) for i in range(3)]
    requests = [CorrectRequest(e, e._inspect_frame(y.astype(float))[0], us) for e, y in zip(ests, Ys)]
    for e in ests:
        e.x_prior, e.P_prior = e.x_next, e.P_next  # the prior an update fuses with
    many = CorrectRequest.solve_many(requests)
    for r, got in zip(requests, many):
        own = r.solve()
        np.testing.assert_allclose(got.x_post, own.x_post, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.P_post, own.P_post, rtol=1e-7, atol=1e-15)


def test_an_estimator_that_does_not_batch_corrects_at_once():
    est = Centroid(camera=CAM)
    est.reset(x0=X0)
    assert est.batch_model is None
    steps = est.update_steps(_frame(est, X0), U)
    with pytest.raises(StopIteration) as done:  # no request: the correction ran inside
        next(steps)
    assert done.value.value.shape == (2,) and not est.diagnostics.skipped
    np.testing.assert_array_equal(done.value.value, est.x_post)
    with pytest.raises(NotImplementedError, match="Centroid"):
        Centroid.correct_many([])
