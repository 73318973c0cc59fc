"""The batched wrapper with estimators that swap their model online (sysid.Adaptive): every env
propagates between frames with its own estimator's current model, as the single wrapper does."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the env)
from blur_env.cli import excitation
from blur_env.vector import TipTiltMirrorVectorEnv
from estimators import AdaptationSettings, Adaptive, FastStateObservation
from estimators.experiments.episode import paper_setup
from estimators.wrappers.bookkeeping import EstimatorTrack
from estimators.wrappers.vector import VectorFastStateObservation

#: Windows of 4 frames every 3: the first re-identification before frame 4, then (a drift
#: rate tracked) a new model on every frame; 9 frames of the paper's world.
SETTINGS = AdaptationSettings(every=3, window=4)
WORLD = paper_setup(frames=9)


def _run(control_steps: int = 1):
    """The batched and the single wrappers over 2 envs of the same seeds under the env's
    excitation (held for ``control_steps`` fast steps):
    ``(vector wrapper, single wrappers, batched observations, single ones, truths)``."""
    B = 2
    world = dict(WORLD, control_steps=control_steps)
    vec = TipTiltMirrorVectorEnv(num_envs=B, **world)
    wrapped = VectorFastStateObservation(vec, lambda: Adaptive.from_env(vec.env, adaptation=SETTINGS))
    singles = []
    for _ in range(B):
        env = gym.make("TipTiltMirror-v0", **world)
        singles.append(FastStateObservation(env, Adaptive.from_env(env, adaptation=SETTINGS)))
    wrapped.reset(seed=7)
    for i, w in enumerate(singles):
        w.reset(seed=7 + i)
    tf = vec.env.timing.tf
    steps = vec.env.timing.start_step + 9 * vec.env.timing.frame_steps
    actions = excitation(np.arange(steps), tf, 1)
    got, own, truth = [], [], []
    for k in range(0, steps - control_steps, control_steps):  # the last step ends it (the batch would restart)
        a = np.repeat(actions[k][None], B, axis=0)
        obs, _, term, trunc, info = wrapped.step(a)
        got.append(obs.copy())
        own.append(np.stack([w.step(a[i])[0] for i, w in enumerate(singles)]))
        truth.append(info["state"].copy())
        assert not (term.any() or trunc.any())
    return wrapped, singles, np.array(got), np.array(own), np.array(truth)


@pytest.mark.slow
def test_every_env_propagates_with_its_estimators_current_model(monkeypatch):
    wrapped, singles, got, own, truth = _run()
    ests = wrapped.estimators
    assert all(e.adaptations >= 1 for e in ests)
    nominal = wrapped._model.propagation
    for tr, est in zip(wrapped._tracks, ests):  # each env's track is on its estimator's model ...
        assert tr.propagation.describes(est.lifted) and not nominal.describes(est.lifted)
    assert ests[0].ibe.lifted is not ests[1].ibe.lifted  # ... and the two models are the envs' own
    # the single wrapper's estimate (up to the batched fits' rounding), the estimate the
    # controller sees between frames included
    np.testing.assert_allclose(got, own, rtol=1e-5, atol=1e-7)
    first = WORLD["timing"].start_step + 5 * WORLD["timing"].frame_steps  # after two swaps
    error = np.abs((got[first:] - truth[first:]) @ np.array([0.0, 900.0]))
    assert np.sqrt(np.mean(error**2)) < 1.0  # px

    # propagated with the nominal model instead (as before), the envs' estimates differ from
    # the single wrapper's between frames: what this test holds is not a tautology
    monkeypatch.setattr(EstimatorTrack, "follow", lambda self: self.propagation)
    _, _, stale, own_stale, _ = _run()
    assert not np.allclose(stale, own, rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_held_actions_give_the_single_wrappers_estimate():
    """Actions held for 3 fast steps: frames are used inside an agent step, after steps of
    it, with the batched update run before those steps and the model swapped in it. (Those
    steps propagate with the model they started on, as the single wrapper's do; their
    open-loop estimate is replaced at the frame's use once the estimator has a posterior, so
    what this holds is the path as a whole, not that one choice.)"""
    wrapped, singles, got, own, _ = _run(control_steps=3)
    assert all(e.adaptations >= 1 for e in wrapped.estimators)
    use = [wrapped._model.use_step(j) for j in range(9)]
    assert any(k % 3 != 1 for k in use)  # frames used after steps of their agent step (it covers k0+1 .. k0+3)
    np.testing.assert_allclose(got, own, rtol=1e-5, atol=1e-7)
