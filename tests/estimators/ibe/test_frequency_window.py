"""The IBE's window fit of the tones' frequencies (``IBE._profile_tones``): how a window's
reading is weighed, the window that must not move them, and the loop on exact tones."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the envs)
from blur_env import Vibration
from estimators import IBE
from estimators.core.disturbance_model import DisturbanceModel

TONES = (5.0, 12.0)
MODEL = DisturbanceModel(frequencies=TONES, frequency_std=0.03)


def _ibe():
    """A window-fitting IBE whose window holds three (placeholder) frames: ``_profile_tones``
    reads only their count before it asks for a step."""
    env = gym.make("TipTiltMirror-v0", disturbance=Vibration(TONES, (26.0, 117.0)), max_frames=3)
    est = IBE.from_env(env, disturbance=MODEL, horizon=3)
    est._tracking.window = [SimpleNamespace(zbar=None, info=None)] * 3
    return est


def _fit(data_cost: float, prior_cost: float = 0.0, expected: float = 1000.0):
    return SimpleNamespace(data_cost=data_cost, cost=data_cost + prior_cost, expected=expected, theta=None, c=None)


def _profile(est, fit, step, var, refit_cost):
    """Run ``_profile_tones`` with the window's step ``step`` (Hz) of variance ``var`` (Hz^2)
    and a refit of cost ``refit_cost``; returns the fit it ends with and the steps it asked for."""
    asked = []
    est._frequency_step = lambda fit_, window, f: asked.append(f.copy()) or (np.asarray(step, float),
                                                                             np.diag(np.asarray(var, float)))
    est._request = lambda *args, **kwargs: "refit"
    gen = est._profile_tones(fit)
    try:
        request = next(gen)
        assert request == "refit"
        gen.send(_fit(refit_cost))
    except StopIteration as done:
        return done.value, asked
    raise AssertionError("_profile_tones asked for more than one refit of an accepted step")


def test_a_window_whose_prior_and_frames_disagree_leaves_the_frequencies():
    # the prior term above PROFILE_PRIOR_CONFLICT x the data term: no step is read at all
    est = _ibe()
    k = est.PROFILE_PRIOR_CONFLICT
    fit = _fit(2000.0, prior_cost=1.01 * k * 2000.0)
    out, asked = _profile(est, fit, [0.1, 0.3], [1e-6, 1e-6], 0.0)
    assert out is fit and not asked
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est.tone_frequency_cov, est._tone_var0)
    # just below it, the window reads its step
    est = _ibe()
    out, asked = _profile(est, _fit(2000.0, prior_cost=0.99 * k * 2000.0), [0.1, 0.3], [1e-6, 1e-6], 0.0)
    assert len(asked) == 1 and not np.array_equal(est.tone_frequencies, [TONES])


def test_a_window_reads_its_step_as_a_measurement_of_the_frequencies():
    # R = K (V + s^2) (K frames share each frame, s the phase floor over the window's span),
    # the Kalman gain P / (P + R) per tone, the move capped at one prior sigma; the refit that
    # costs no more than the fit keeps it and the model is re-lifted there
    est = _ibe()
    step, var = np.array([0.1, -0.2]), np.array([1e-4, 4e-4])
    P = np.diag(est.tone_frequency_cov).copy()
    out, asked = _profile(est, _fit(1000.0), step, var, 0.0)
    assert len(asked) == 1 and out.cost == 0.0
    Ts = est.timing.tf * est.timing.frame_steps
    s = est.PHASE_NOISE / (2 * np.pi * 2 * Ts)
    gain = P / (P + 3 * (var + s * s))
    sigma = np.sqrt(np.diag(est._tone_var0))
    np.testing.assert_allclose(est.tone_frequencies[0], np.array(TONES) + np.clip(gain * step, -sigma, sigma),
                               rtol=1e-12)
    np.testing.assert_allclose(np.diag(est.tone_frequency_cov), (1 - gain) * P, rtol=1e-12)
    np.testing.assert_array_equal(est._tone_lifted, est.tone_frequencies)


def _table():
    path = Path(__file__).parents[1] / "control" / "off_tone_table.py"
    spec = importlib.util.spec_from_file_location("off_tone_table", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_window_fit_keeps_exact_tones_where_the_start_up_misleads():
    """The registered vibration (exact tones), seed 5: the window after the start-up's fits a
    prior that its frames refute (prior cost 4.9 x the noise's, its frames 1.7 x) and read a
    step of -0.28 Hz at 12 Hz from it; taken, the loop ran at 20 px (0.47x no control), the
    frequency stuck near 11.93 Hz. The window fit now leaves such a window's reading out."""
    table = _table()
    world = Vibration(TONES, (26.0, 117.0))
    zero = table.episode("zero", world, MODEL, 5)["rms_px_steady"]
    rows = table.trace("ibe_lqr_d", world, MODEL, 5, horizon=3)
    steady = float(np.sqrt(np.mean([r["rms_px"] ** 2 for r in rows[3:]])))
    f12 = np.array([r["frequencies"][0][1] for r in rows])
    assert steady <= 0.15 * zero
    assert np.all(np.abs(f12 - 12.0) < 0.05)  # measured within 0.035; 11.915-11.94 without the rule
