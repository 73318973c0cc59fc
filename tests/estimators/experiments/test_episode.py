"""The paper's setup and one episode with its truth."""

import numpy as np
import pytest

from blur_env import Camera, Plant, Timing
from estimators import lift
from estimators.experiments.episode import START_FRACTION, estimator_model, paper_setup, simulate
from estimators.experiments.metrics import period_trajectories

SMALL = paper_setup(frames=4)


def test_paper_setup_is_sec_ix_b():
    kw = paper_setup()
    assert kw["plant"] == Plant.fsm()
    t = kw["timing"]
    assert (t.tf, t.frame_steps, t.exposure_steps, t.start_step) == (1e-3, 400, 100, 1000)
    assert kw["camera"] == Camera() and kw["max_frames"] == 30 and kw["axes"] == 1
    assert paper_setup(axes=2)["camera"].shape == (128, 128)


def test_episode_shapes_truth_and_determinism():
    ep = simulate(SMALL, 3)
    assert ep.frames.shape == (4, 1, 1600) and ep.inputs.shape == (4, 400, 1)
    assert ep.states.shape == (4 * 400 + 1, 2)
    again = simulate(SMALL, 3)
    np.testing.assert_array_equal(ep.frames, again.frames)
    np.testing.assert_array_equal(ep.states, again.states)
    assert not np.array_equal(simulate(SMALL, 4).frames, ep.frames)
    # the truth is the plant driven by the recorded inputs
    lifted = lift(Plant.fsm(), SMALL["timing"], 1)
    np.testing.assert_allclose(period_trajectories(lifted, ep.states[::400][:4], ep.inputs), ep.states[:-1],
                               rtol=1e-9, atol=1e-12)


def test_initial_ringing_has_the_documented_size_and_the_guess_its_error():
    ep = simulate(SMALL, 0)
    lifted = lift(Plant.fsm(), SMALL["timing"], 1)
    y_true = period_trajectories(lifted, ep.states[:1], ep.inputs[:1]) @ lifted.C.T
    y_guess = period_trajectories(lifted, ep.guess[None], ep.inputs[:1]) @ lifted.C.T
    ringing = np.abs(y_true - y_guess).max()
    room = Camera().room(1)[0]
    # the ringing was START_FRACTION of the room at t = 0 and decays by exp(-0.3 Ta) by Ta = 1 s
    assert 0.5 * START_FRACTION * room < ringing < 1.05 * START_FRACTION * room


def test_estimator_model_leaves_stray_light_out():
    from blur_env import StrayLight

    world = paper_setup(camera=Camera(stray_light=StrayLight(50.0, (0.0, 0.0), 90.0)))
    assert estimator_model(world)["camera"].stray_light is None
    assert estimator_model(world, stray_light_known=True)["camera"].stray_light is not None


def test_an_episode_whose_spot_leaves_at_once_is_refused():
    # a mirror driven hard off the sensor before its first frame period ends
    kw = paper_setup(frames=2, timing=Timing(start_step=0), action_scale=1e4)
    with pytest.raises(ValueError, match="left the sensor"):
        simulate(kw, 0)


def test_frame_periods_pairs_each_delivered_frame_with_its_period_s_inputs():
    """:func:`frame_periods`: ``count`` pairs of an (H, W) image and its N inputs (N, axes),
    the same for the same seed and generator, another generator's actions another episode."""
    import gymnasium as gym

    from estimators.experiments.episode import frame_periods

    env = gym.make("TipTiltMirror-v0")
    base = env.unwrapped
    a = frame_periods(env, 3, 4, np.random.default_rng(7))
    b = frame_periods(env, 3, 4, np.random.default_rng(7))
    c = frame_periods(env, 3, 4, np.random.default_rng(8))
    assert len(a) == 4
    for (img, us), (img2, us2) in zip(a, b):
        assert img.shape == base.camera.shape and us.shape == (base.timing.frame_steps, base.axes)
        np.testing.assert_array_equal(img, img2)
        np.testing.assert_array_equal(us, us2)
    assert not np.array_equal(a[0][1], c[0][1])


@pytest.mark.parametrize("count, std", [(0, 0.06), (2, -0.1), (2, float("nan"))])
def test_frame_periods_refuses_a_bad_count_or_spread(count, std):
    import gymnasium as gym

    from estimators.experiments.episode import frame_periods

    with pytest.raises(ValueError, match="frame_periods"):
        frame_periods(gym.make("TipTiltMirror-v0"), 0, count, np.random.default_rng(0), std)
