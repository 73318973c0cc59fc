"""Renders the IBE reuses instead of repeating (issue 26): a solve's first linearization is
kept with its fit (``Fit.start``), and the light test of a tracked frame reads the frame at
its prior mean from it instead of rendering it again. The reuse must be the render it
replaces bit for bit (the image does not depend on whether its Jacobian was taken)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from blur_env import Camera, GaussianKernel
from estimators import IBE
from estimators.ibe.problem import Entry, WindowProblem
from estimators.ibe.solver import SolveRequest

SQUARE = dict(camera=Camera(shape=(48, 48), kernel=GaussianKernel(2.0, 30000.0, (24, 24))), axes=2)


@pytest.mark.parametrize("kwargs", [{}, SQUARE])
def test_the_light_test_reads_the_prior_frame_from_the_fit_bit_for_bit(kwargs, monkeypatch, episode_frames):
    """On a tracked default IBE, every frame whose fit started at its prior mean reuses the
    fit's first render: the residual and prediction are those a fresh render gives, bit for
    bit; and the reuse happens (not a test that cannot fail)."""
    env = gym.make("TipTiltMirror-v0", **kwargs)
    est = IBE.from_env(env)
    reused = []
    original = IBE._at_prior

    def checked(self, problem, fit, entry):
        r, pred = original(self, problem, fit, entry)
        nx = self.nx
        r0, pred0, _ = problem.residual(entry.zbar[:nx], entry.zbar[nx:], jacobian=False)
        np.testing.assert_array_equal(pred, pred0)
        np.testing.assert_array_equal(r, r0)
        reused.append(pred is fit.start[2])
        return r, pred

    monkeypatch.setattr(IBE, "_at_prior", checked)
    for img, us in episode_frames(env, 3, 8):
        est.update(img, us)
    assert reused and sum(reused) >= len(reused) // 2


def test_a_fit_keeps_its_start_and_the_render_there(episode_frames):
    """``Fit.start`` is a single solve's start and the problem's prediction there, bit for
    bit; a batch's fits keep none (the light test renders theirs)."""
    env = gym.make("TipTiltMirror-v0")
    est = IBE.from_env(env)
    frames = episode_frames(env, 5, 3)
    for img, us in frames[:2]:
        est.update(img, us)
    img, us = frames[2]
    zbar, info = est._prior()
    entry = Entry(img, us, zbar, info)
    requests = [SolveRequest(est.model, [entry], zbar[: est.nx] * f, zbar[est.nx :], zbar, info)
                for f in (1.0, 1.01, 0.99)]
    fits = [r.solve() for r in requests]
    batch = SolveRequest.solve_many(requests)
    problem = WindowProblem(est.model, [entry], None, None)
    for r, fit, b in zip(requests, fits, batch, strict=True):
        theta0, c0, pred0 = fit.start
        np.testing.assert_array_equal(theta0, r.theta0)
        np.testing.assert_array_equal(c0, r.c0)
        np.testing.assert_array_equal(pred0, problem.residual(r.theta0, r.c0, jacobian=False)[1])
        assert b.start is None
