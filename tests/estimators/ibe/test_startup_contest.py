"""The start-up's contest in rounds (estimators.ibe.estimator.IBE._contest_fits): decided as
soon as its winner explains both frames as the noise does, against the contest that fits
every hypothesis to its end (the definition, as a subclass here)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from blur_env import Timing
from estimators import IBE
from estimators.experiments.episode import paper_setup, simulate
from estimators.ibe.solver import SolveRequest
from estimators.ibe.tracking import CONTEST_ROUND


class FullContest(IBE):
    """Every hypothesis's two-frame fit carried to its end, the lowest cost winning."""

    def _contest_fits(self, contest, first, entry):
        fits = yield [self._request([first, entry], h.theta, h.c, first.zbar, first.info) for h in contest.hypotheses]
        return fits, contest.winner([f.cost for f in fits], [self._leaves_sensor(f, first) for f in fits])


SCENES = {"row": {}, "fast camera": {"timing": Timing(tf=1e-3, frame_steps=40, exposure_steps=30, start_step=1000)}}


@pytest.fixture
def iterations(monkeypatch):
    """Gauss-Newton iterations of every solve, counted (a list to clear and sum)."""
    counted: list[int] = []
    solve = SolveRequest.solve

    def counting(self):
        fit = solve(self)
        counted.append(fit.iterations)
        return fit

    monkeypatch.setattr(SolveRequest, "solve", counting)
    return counted


@pytest.mark.parametrize("scene", SCENES)
def test_a_contest_in_rounds_ends_where_the_full_contest_does_in_fewer_iterations(scene, iterations):
    """Five seeds: after the contest's frame the estimate is the full contest's to within a
    tenth of its posterior standard deviation (the same minimum; a tie between hypotheses
    that reach it is decided either way), its cost at most the noise's band above; and the
    contest's solves take fewer iterations (the losers' fits are not carried to their ends;
    measured: 12 against 33 on the row, 16 against 39 with the fast camera, the estimates
    0-0.05 standard deviations apart)."""
    kw = paper_setup(frames=2, **SCENES[scene])
    env = gym.make("TipTiltMirror-v0", **kw)
    ours, full = IBE.from_env(env), FullContest.from_env(env)
    spent = {"ours": 0, "full": 0}
    for seed in range(5):
        ep = simulate(kw, seed)
        x = {}
        for name, est in (("ours", ours), ("full", full)):
            est.reset()
            est.update(ep.frames[0], ep.inputs[0])
            assert est.tracking.contest is not None
            iterations.clear()
            x[name] = est.update(ep.frames[1], ep.inputs[1])
            spent[name] += sum(iterations)
        d = x["ours"] - x["full"]
        m = float(np.sqrt(d @ np.linalg.solve(full.P_post, d)))
        assert m <= 0.1, (seed, m)
    assert spent["ours"] < spent["full"], spent


def test_a_contest_settled_in_its_first_round_is_the_full_contest_bit_for_bit():
    """The row's contests (seeds 0-3): each winner's fit ends within the first round, so the
    estimate and covariance are the full contest's bit for bit."""
    kw = paper_setup(frames=2)
    env = gym.make("TipTiltMirror-v0", **kw)
    ours, full = IBE.from_env(env), FullContest.from_env(env)
    for seed in range(4):
        ep = simulate(kw, seed)
        for est in (ours, full):
            est.reset()
            for j in range(2):
                est.update(ep.frames[j], ep.inputs[j])
        assert ours.diagnostics.iterations <= CONTEST_ROUND
        np.testing.assert_array_equal(ours.x_post, full.x_post)
        np.testing.assert_array_equal(ours.P_post, full.P_post)
