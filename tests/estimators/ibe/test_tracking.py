"""The IBE's tracking state (estimators.ibe.tracking): its transitions, and the estimator
moving through them (a cold start's contest, a frame without light, divergence, a
re-acquisition)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, StrayLight
from blur_env.errors import InvalidInputError
from estimators import IBE
from estimators.ibe.problem import Entry
from estimators.ibe.solver import Fit
from estimators.ibe.tracking import (
    CONTEST_SIGMAS,
    COST_HISTORY,
    REACQUIRE_MARGIN,
    Contest,
    ContestKind,
    StartUp,
    Tracking,
    explains,
)

STARTUP, REACQUISITION = ContestKind.STARTUP, ContestKind.REACQUISITION


def _fit(x=0.0) -> Fit:
    return Fit(theta=np.array([x, 0.0]), c=np.zeros(0), hessian=np.eye(2), data_cost=1.0, cost=1.0, expected=1.0,
               iterations=1, converged=True, last_path=np.zeros((1, 1)))


def _entry(k: int = 0) -> Entry:
    return Entry(np.full((1, 4), float(k)), np.zeros((3, 1)), None, None)


def test_a_contest_is_two_fits_or_more_of_a_known_kind():
    assert not Contest(STARTUP, (_fit(), _fit(1.0))).reacquisition
    assert Contest(REACQUISITION, (_fit(), _fit(1.0))).reacquisition
    for kind in ("start-up", "revote", None):  # a kind is a ContestKind, not its name
        with pytest.raises(InvalidInputError, match="kind"):
            Contest(kind, (_fit(), _fit(1.0)))
    with pytest.raises(ValueError, match="two fits"):
        Contest(REACQUISITION, (_fit(),))
    start = StartUp((_fit(2.0), _fit()))
    assert start.fit.theta[0] == 2.0 and start.background is None


def test_the_contest_winner_is_the_lowest_on_the_sensor_and_the_track_keeps_a_tie():
    fits = (_fit(), _fit(1.0), _fit(2.0))
    startup, reacq = Contest(STARTUP, fits), Contest(REACQUISITION, fits)
    assert startup.winner([3.0, 1.0, 2.0], [False] * 3) == 1
    assert startup.winner([3.0, 1.0, 2.0], [False, True, False]) == 2  # off the sensor: no light explained
    assert startup.winner([3.0, 1.0, 2.0], [True] * 3) == 1  # all off: the lowest of all
    assert startup.winner([np.nan, 1.0, 2.0], [False] * 3) == 1
    tie = [1.0 + 0.5 * REACQUIRE_MARGIN, 1.0, 5.0]  # the track within the margin of a candidate
    assert reacq.winner(tie, [False] * 3) == 0 and startup.winner(tie, [False] * 3) == 1
    assert reacq.winner([1.0 + 2 * REACQUIRE_MARGIN, 1.0, 5.0], [False] * 3) == 1
    assert reacq.winner([-1.0, -1.0 - 0.5 * REACQUIRE_MARGIN, 0.0], [False] * 3) == 0  # a negative cost too
    with pytest.raises(ValueError, match="per hypothesis"):
        startup.winner([1.0, 2.0], [False, False])


@settings(max_examples=100, deadline=None)
@given(costs=st.lists(st.floats(-1e6, 1e6) | st.just(float("nan")), min_size=2, max_size=5),
       data=st.data(), reacquisition=st.booleans())
def test_the_winner_is_on_the_sensor_and_beats_every_other_fit_there(costs, data, reacquisition):
    """For any costs and sensor flags: the winner is on the sensor unless every fit is off;
    no eligible fit costs less than it (the track, in a re-acquisition, by the margin)."""
    off = data.draw(st.lists(st.booleans(), min_size=len(costs), max_size=len(costs)))
    contest = Contest(REACQUISITION if reacquisition else STARTUP, tuple(_fit(i) for i in range(len(costs))))
    best = contest.winner(costs, off)
    eligible = [i for i in range(len(costs)) if not off[i]] or list(range(len(costs)))
    assert best in eligible or all(np.isnan(costs[i]) for i in eligible)
    if np.isnan(costs[best]):
        assert all(np.isnan(costs[i]) for i in eligible)
        return
    score = list(costs)
    if reacquisition and 0 in eligible:
        score[0] = costs[0] - REACQUIRE_MARGIN * abs(costs[0])
    assert all(score[best] <= score[i] for i in eligible if not np.isnan(score[i]))


def _fitted(cost: float, converged: bool = True, expected: float = 100.0) -> Fit:
    return Fit(theta=np.zeros(2), c=np.zeros(0), hessian=np.eye(2), data_cost=cost, cost=cost, expected=expected,
               iterations=1, converged=converged, last_path=np.zeros((1, 1)))


def test_a_contest_is_settled_by_a_converged_winner_on_the_sensor_that_the_noise_explains():
    """Decided beyond doubt: the winner of the costs so far converged, is on the sensor and
    its data cost is within CONTEST_SIGMAS noise deviations of what the noise explains
    (expected 100: at most 100 + 3 x 10)."""
    edge = 100.0 + CONTEST_SIGMAS * 10.0
    contest = Contest(STARTUP, (_fit(), _fit(1.0), _fit(2.0)))
    on = [False] * 3
    assert contest.settled([_fitted(edge), _fitted(5000.0, False), _fitted(9000.0, False)], on) == 0
    above = [_fitted(edge + 0.5), _fitted(5000.0, False), _fitted(9000.0)]
    assert contest.settled(above, on) is None  # above the noise's band
    assert contest.settled([_fitted(120.0, False), _fitted(5000.0), _fitted(9000.0)], on) is None  # not ended
    assert contest.settled([_fitted(500.0), _fitted(110.0), _fitted(9000.0, False)], on) == 1
    # the lowest leaves the sensor: the winner is the next, and it is not explained
    assert contest.settled([_fitted(110.0), _fitted(500.0), _fitted(9000.0)], [True, False, False]) is None
    # a re-acquisition: the track keeps its tie (the margin) and so wins, explained
    reacq = Contest(REACQUISITION, (_fit(), _fit(1.0)))
    assert reacq.settled([_fitted(110.0 * (1 + 0.5 * REACQUIRE_MARGIN)), _fitted(110.0)], [False] * 2) == 0
    with pytest.raises(ValueError, match="per hypothesis"):
        contest.settled([_fitted(1.0)] * 2, [False] * 2)


def test_a_contest_may_settle_only_if_a_hypothesis_explains_its_own_frame():
    """A hypothesis (a single frame's fit) within the noise's band makes a contest that may
    be decided in its first round; none (light the model lacks): every fit to its end."""
    edge = 100.0 + CONTEST_SIGMAS * 10.0
    assert explains(_fitted(edge)) and not explains(_fitted(edge + 1e-6))
    assert Contest(STARTUP, (_fitted(5 * edge), _fitted(edge))).may_settle()
    assert not Contest(REACQUISITION, (_fitted(5 * edge), _fitted(2 * edge))).may_settle()


@settings(max_examples=100, deadline=None)
@given(costs=st.lists(st.floats(0.0, 1e4), min_size=2, max_size=5), data=st.data(), reacquisition=st.booleans())
def test_a_settled_contest_is_won_by_its_winner(costs, data, reacquisition):
    """For any fits: ``settled`` is the index ``winner`` picks exactly where that fit
    converged, is on the sensor and lies within the noise's band; else None."""
    n = len(costs)
    off = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    converged = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    fits = [_fitted(c, v) for c, v in zip(costs, converged)]
    contest = Contest(REACQUISITION if reacquisition else STARTUP, tuple(_fit(i) for i in range(n)))
    w = contest.winner(costs, off)
    decided = converged[w] and not off[w] and costs[w] <= 100.0 + CONTEST_SIGMAS * 10.0
    assert contest.settled(fits, off) == (w if decided else None)


def test_the_cost_record_questions_a_track_on_two_high_frames_in_a_row():
    t = Tracking()
    assert t.reference() == 1.0 and t.observe(4.0, 5.0) == (False, 1.0)
    assert not t.costs  # no record until a contest the track won starts one
    assert t.observe(6.0, 5.0) == (False, 1.0) and t.high == 1
    assert t.observe(2.0, 5.0) == (False, 1.0) and t.high == 0  # not in a row
    t.observe(6.0, 5.0)
    assert t.observe(7.0, 5.0) == (True, 1.0) and t.high == 2
    t.heard()
    assert t.high == 0
    assert t.observe(1e9, None) == (False, 1.0)  # no re-acquisition: never high
    t.rebase(3.0)  # a track that held its contest: its own cost is the reference
    assert list(t.costs) == [3.0] and t.reference() == 3.0
    for q in (2.0, 4.0, 20.0):  # 20 is high (above 5 x 3): not recorded
        t.observe(q, 5.0)
    assert list(t.costs) == [3.0, 2.0, 4.0] and t.reference() == 3.0
    for _ in range(COST_HISTORY + 2):
        t.observe(1.5, 5.0)
    assert len(t.costs) == COST_HISTORY
    t.rebase()
    assert not t.costs and t.reference() == 1.0


def test_the_window_moves_on_beyond_the_horizon():
    est = IBE()
    t = Tracking()
    t.begin(_entry(0))
    t.fitted(np.array([0.3, 0.01]))
    us = np.random.default_rng(0).normal(0, 5, (est.timing.frame_steps, 1))
    t.commit(us)
    t.extend(Entry(np.zeros((1, 4)), us, None, None), 2, est.lifted)
    assert len(t.window) == 2 and t.theta[0] == 0.3
    t.extend(_entry(2), 2, est.lifted)
    assert len(t.window) == 2 and t.window[-1].Y[0, 0] == 2.0
    np.testing.assert_array_equal(t.theta, est.lifted.next_start(np.array([0.3, 0.01]), us))
    t.commit(np.ones((3, 1)))
    np.testing.assert_array_equal(t.window[-1].us, np.ones((3, 1)))


def test_a_contest_opens_and_concludes():
    t = Tracking()
    contest = Contest(REACQUISITION, (_fit(), _fit(1.0)), track_cost=2.5)
    t.begin(_entry(1), contest)
    assert t.contest is contest and len(t.window) == 1
    window = [t.window[0], _entry(2)]
    assert t.conclude(window) is contest
    assert t.contest is None and t.window == window


def test_a_broken_window_and_divergence_forget_what_they_say():
    t = Tracking()
    t.begin(_entry(1), Contest(STARTUP, (_fit(), _fit(1.0))))
    t.rebase(2.0)
    t.high = 1
    t.break_window()  # a frame without light: the window and any contest, not the record
    assert t.window == [] and t.contest is None and list(t.costs) == [2.0] and t.high == 1
    t.forget()  # divergence: everything
    assert t.window == [] and t.contest is None and not t.costs and t.high == 0


def _scene(est: IBE, frames: int, seed: int):
    rng = np.random.default_rng(seed)
    L = est.lifted
    x = np.array([0.6, -0.05])
    out = []
    for _ in range(frames):
        us = rng.normal(0.0, 10.0, (est.timing.frame_steps, 1))
        out.append((est.camera.capture(L.exposure_outputs(x, us), est.timing.tf, rng), us))
        x = L.next_start(x, us)
    return out


def test_a_cold_start_opens_a_contest_that_the_next_frame_decides():
    """The start-up's hypotheses (the best fit and its time reversal at least) compete on the
    second frame; a frame without light breaks the window; the track goes on."""
    est = IBE(camera=Camera())
    data = _scene(est, 4, seed=2)
    est.update(*data[0])
    t = est.tracking
    assert t.contest is not None and t.contest.kind is STARTUP and len(t.contest.hypotheses) >= 2
    assert len(t.window) == 1 and t.window[0].cold
    assert est.diagnostics.reason == "start-up"
    est.update(*data[1])
    assert t.contest is None and len(t.window) == 1
    assert est.diagnostics.extra["hypotheses"] >= 2
    est.update(np.full(est.camera.shape, est.camera.background), data[2][1])
    assert est.diagnostics.skipped and t.window == [] and t.contest is None
    est.update(*data[3])
    assert len(t.window) == 1 and not t.window[0].cold and t.contest is None
    est.reset()
    assert est.tracking is not t and est.tracking.window == []


def test_a_track_questioned_twice_opens_a_re_acquisition_that_it_holds():
    """A compact flash the model lacks on two frames raises the track's cost twice in a row:
    the track and fresh start-up fits compete (``re-acquisition``); the track, right all
    along, holds, and its own cost becomes its reference."""
    est = IBE(camera=Camera())
    data = _scene(est, 9, seed=1)
    blob = StrayLight(peak=3000.0, center=(200.0, 0.0), sigma=15.0).image(est.camera.shape)
    est.reset(x0=np.array([0.6, -0.05]))
    kinds = []
    for j, (Y, us) in enumerate(data):
        if j in (5, 6):
            Y = np.minimum(Y + blob, est.camera.saturation)
        est.update(Y, us)
        kinds.append(None if est.tracking.contest is None else est.tracking.contest.kind)
    assert REACQUISITION in kinds
    opened = kinds.index(REACQUISITION)
    assert kinds[opened + 1] is None  # decided on the next frame
    assert len(est.tracking.costs) >= 1  # the track held: its own cost is its reference now


def test_the_start_up_returns_its_background_guess_and_moves_no_state():
    """The cold start's background guess travels in its StartUp, not through the estimator:
    the start-up alone leaves the estimator as it was; the frame's correction takes the
    guess as the cold prior's mean."""
    est = IBE(camera=Camera())
    Y, us = _scene(est, 1, seed=2)[0]
    start = est._start(Y, us)
    assert est.background_image is None and est.tracking.window == []
    # the secondary unknowns: the background (a clean frame's: zero, the camera's own; with
    # the nuisance off, the guess under the frame's light) and the nuisance at its prior mean
    np.testing.assert_array_equal(start.background[: est.nb], np.zeros(est.nb))
    np.testing.assert_array_equal(start.background[est.nb :], np.zeros(est.nn))
    off = IBE(camera=Camera(), nuisance=None)
    np.testing.assert_array_equal(off._start(Y, us).background, off._baseline_fit(Y))
    est.update(Y, us)
    np.testing.assert_array_equal(est.tracking.window[0].zbar[est.nx :], start.background)
    np.testing.assert_array_equal(IBE(camera=Camera(), background=None)._start(Y, us).background, np.zeros(2))
    assert IBE(camera=Camera(), background=None, nuisance=None)._start(Y, us).background is None


def test_a_decided_contest_gives_its_window_new_entries_with_the_winners_arrival_prior():
    """The contest's window is made of new entries (nothing outside Tracking changes those
    in the window): a first frame without any prior gets the state's zero mean, the second
    the winner's first-frame fit propagated."""
    est = IBE(camera=Camera(), background=None, horizon=2, nuisance=None)  # no prior at all
    data = _scene(est, 2, seed=2)
    est.update(*data[0])
    t = est.tracking
    first = t.window[0]
    hyps = t.contest.hypotheses
    assert first.zbar is None  # no background, no disturbance model: no prior at all
    est.update(*data[1])
    assert t.contest is None and len(t.window) == 2
    assert first.zbar is None and t.window[0] is not first  # the old entry is left as it was
    np.testing.assert_array_equal(t.window[0].zbar, np.zeros(est.nx))
    assert t.window[0].Y is first.Y and t.window[0].cold
    arrivals = [est.lifted.next_start(h.theta, first.us) for h in hyps]
    assert any(np.array_equal(t.window[1].zbar, a) for a in arrivals)
    assert t.window[1].info is not None


def test_a_frame_leaving_the_window_hands_the_next_one_its_arrival_prior_one_chain():
    """Once the window is full, the frame that leaves it passes its arrival prior on: its
    MAP update linearized at the window's fit (one Gauss-Newton step from it), propagated:
    ``z = z* + H^-1 g``, ``zbar_next = [As x + Bs us]``, ``P_next = As H^-1 As^T + Q``; so
    every window's prior comes of one chain through all the frames (the frame's own prior,
    the fit ``K`` frames before's, would make ``K`` interleaved chains)."""
    from estimators.ibe.problem import WindowProblem

    est = IBE(camera=Camera(), background=None, horizon=3, nuisance=None)
    data = _scene(est, 7, seed=4)
    for d in data[:4]:
        est.update(*d)
    t = est.tracking
    for d in data[4:]:
        assert len(t.window) == 3
        first, nxt, theta = t.window[0], t.window[1], t.theta.copy()
        problem = WindowProblem(est.model, [first], first.zbar, first.info)
        r, pred, J = problem.residual(theta, np.zeros(0), True)
        H, g = problem.system(r, problem.irls_weights(r, problem.weights(pred)), J, theta, np.zeros(0))
        x = theta + np.linalg.solve(H, g)
        P = est.lifted.As @ np.linalg.inv(H) @ est.lifted.As.T + est.Q
        est.update(*d)
        new = t.window[0]
        assert new.Y is nxt.Y and new is not nxt and nxt.zbar is not None  # the old entry is left as it was
        np.testing.assert_allclose(new.zbar, est.lifted.next_start(x, first.us), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.linalg.inv(new.info), P, rtol=1e-6, atol=1e-9)
        assert not np.allclose(new.zbar, nxt.zbar)  # not the prior it arrived with
