"""``blur-env control``: the closed-loop benchmark on small episodes."""

import json

import pytest

from estimators.experiments.closed_loop import CONTROLLERS, control_benchmark, control_table, make_policy, run_loop
from estimators.experiments.scenarios import SCENARIOS

SMALL = {"max_frames": 6}


@pytest.mark.slow
def test_every_controller_closes_the_loop_on_every_scenario():
    result = control_benchmark(seeds=1, env_kwargs=SMALL, n_jobs=2)
    assert set(result["scenarios"]) == set(SCENARIOS)
    for rows in result["scenarios"].values():
        assert list(rows) == list(CONTROLLERS)
        for r in rows.values():
            assert r["rms_px"] > 0 and r["effort"] >= 0 and r["seeds"] == 1
            assert r["rms_px_seeds"] == [r["rms_px"]] and r["rms_px_steady_seeds"] == [r["rms_px_steady"]]
            assert r["left_sensor_seeds"] == [bool(r["left_sensor"])]
            assert r["rms_px_steady_std"] == (None if r["rms_px_steady"] is None else 0.0)
    json.dumps(result, allow_nan=False)  # strict JSON: no NaN
    none = result["scenarios"]["none"]
    assert none["oracle_lqr"]["rms_px"] < 0.5 * none["zero"]["rms_px"]
    assert none["ibe_lqr"]["rms_px_steady"] < 0.1 * none["zero"]["rms_px_steady"]
    assert "oracle_lqr" in control_table(result)


def test_an_episode_is_deterministic_and_reports_its_parts():
    a = run_loop("ibe_lqr", "vibration", 4, SMALL)
    b = run_loop("ibe_lqr", "vibration", 4, SMALL)
    assert a == b
    assert a["steps"] == 2400 and not a["left_sensor"] and a["rms_px_steady"] is not None


@pytest.mark.parametrize("bad, match", [
    ({"scenarios": ["storm"]}, "scenarios: unknown scenario 'storm'"),
    ({"controllers": ["pid"]}, "controllers: unknown controller 'pid'"),
    ({"seeds": 0}, "at least one seed"),
])
def test_bad_arguments(bad, match):
    with pytest.raises(ValueError, match=match):
        control_benchmark(env_kwargs=SMALL, **bad)


def test_an_unknown_controller_is_refused_naming_the_field():
    import gymnasium as gym

    with pytest.raises(ValueError, match="unknown controller 'pid'") as exc:
        make_policy("pid", gym.make("TipTiltMirror-v0"))
    assert exc.value.field == "controllers"


@pytest.mark.slow
def test_a_disturbance_model_lets_the_ibe_loop_cancel_vibration_above_nyquist():
    """5 and 12 Hz tones, frames every 400 ms: the disturbance-aware IBE loop holds the spot
    to about a pixel, a camera-rate loop cannot follow at all; on the drift (DC plus a
    0.2 Hz swing) the loop modelling a tone and a bias beats the camera loop twice over."""
    result = control_benchmark(["vibration", "drift"], ["zero", "frame_rate", "ibe_lqr", "ibe_lqr_d"], seeds=2,
                               env_kwargs={"max_frames": 8}, n_jobs=2)
    vib, drift = result["scenarios"]["vibration"], result["scenarios"]["drift"]
    assert vib["ibe_lqr_d"]["rms_px_steady"] < 3.0
    assert vib["ibe_lqr_d"]["rms_px_steady"] < 0.2 * vib["frame_rate"]["rms_px_steady"]
    assert vib["ibe_lqr"]["rms_px_steady"] > 10 * vib["ibe_lqr_d"]["rms_px_steady"]
    assert drift["ibe_lqr_d"]["rms_px_steady"] < drift["zero"]["rms_px_steady"]
    assert drift["ibe_lqr_d"]["rms_px_steady"] < 0.5 * drift["frame_rate"]["rms_px_steady"]
    assert not any(r["left_sensor"] for rows in result["scenarios"].values() for r in rows.values())


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 5, 8, 9])
def test_the_disturbance_aware_loop_holds_the_spot_where_a_start_up_misleads(seed):
    """Vibration episodes whose mirror rings across much of the sensor in the first exposure:
    acting on the one-frame start-up (wild tones fitted to that frame) drove the spot off the
    sensor on each of these seeds. The start-up's mirror-only candidates and the loop's trust
    gate (it closes on the second frame, on converged fits) hold it within a few pixels."""
    loop = run_loop("ibe_lqr_d", "vibration", seed, {"max_frames": 8})
    camera = run_loop("frame_rate", "vibration", seed, {"max_frames": 8})
    assert not loop["left_sensor"] and loop["steps"] == 8 * 400
    assert loop["rms_px_steady"] < min(5.0, 0.2 * camera["rms_px_steady"])


def test_the_table_warns_where_no_control_leaves_the_sensor():
    # the registered vibration (12 Hz, 117 input units) swings the spot far beyond a 200 px
    # row: no loop can be judged there, and the table says so rather than list exits
    from blur_env import Camera, GaussianKernel

    small = {"max_frames": 6, "camera": Camera(shape=(1, 200), kernel=GaussianKernel(center=(100.0, 0.0)))}
    result = control_benchmark(["vibration", "none"], ["zero"], 1, small)
    assert result["scenarios"]["vibration"]["zero"]["left_sensor"] == 1
    assert result["scenarios"]["none"]["zero"]["left_sensor"] == 0
    table = control_table(result)
    assert "warning: with no control the spot left the sensor in 'vibration' on 1 of 1 seeds" in table
    assert "'none'" not in table


def test_the_disturbance_aware_ibe_fits_its_tones_frequencies_within_what_the_frames_resolve():
    import gymnasium as gym

    import blur_env  # noqa: F401  (registers the env)
    from blur_env import Vibration
    from estimators.core.disturbance_model import MAX_PHASE_CYCLES, DisturbanceModel
    from estimators.experiments.closed_loop import TRACKED_FREQUENCY_STD, TRACKING_HORIZON, tracking_ibe

    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["vibration"])
    period = env.unwrapped.timing.tf * env.unwrapped.timing.frame_steps
    est = tracking_ibe(env, DisturbanceModel(frequencies=(5.0, 12.0)))
    assert est.horizon == TRACKING_HORIZON and est.disturbance_model.frequency_std == TRACKED_FREQUENCY_STD
    assert make_policy("ibe_lqr_d", env, DisturbanceModel(frequencies=(5.0, 12.0))).estimator.horizon == 3
    # a fast tone: the prior narrowed to the widest the frames still tell apart, not refused
    fast = tracking_ibe(gym.make("TipTiltMirror-v0", disturbance=Vibration((47.0,), (10.0,))),
                        DisturbanceModel(frequencies=(47.0,)))
    assert fast.disturbance_model.frequency_std == pytest.approx(MAX_PHASE_CYCLES / (47.0 * period))
    # no tones, or a prior the user chose: the model as it is, one frame
    for model in (None, DisturbanceModel(bias=True), DisturbanceModel(frequencies=(5.0,), frequency_std=0.01)):
        plain = tracking_ibe(env, model)
        assert plain.horizon == 1 and (model is None or plain.disturbance_model == model)
