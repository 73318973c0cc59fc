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
    est._tracking.scanned = True  # the first window's scan (its own tests below) is behind it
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


# --- the first window's scan (IBE._scan_tones) ---------------------------------------------

#: what the noise explains of the constructed windows below
E = 1000.0


def _two_basins(k: np.ndarray) -> float:
    """A window's cost over the frequencies, in prior sigmas off the model's (``k``, flat):
    the truth's basin at (1, -1), explained as the noise explains it, and an alias's at
    (-2.5, 0) that one tone's scan alone prefers (4 E on the model's line against 5 E for
    either tone's move toward the truth) but that explains nothing."""
    truth = E * (1.0 + 4.0 * (k[0] - 1.0) ** 2 + 4.0 * (k[1] + 1.0) ** 2)
    alias = E * (4.0 + 8.0 * (k[0] + 2.5) ** 2 + 8.0 * k[1] ** 2)
    return float(min(truth, alias))


def _scan(est, profile):
    """Run ``_scan_tones`` on a constructed window whose refits cost ``profile(k)`` (``k`` the
    request's frequencies in prior sigmas off the model's, read from a stand-in lifting that
    carries them; ``retune`` only records where the model is lifted); the refinement's step
    is zero. Returns the fit it keeps, the window's fit and the number of refits asked for."""
    f0, sigma = np.ravel(est._tone_f0), np.sqrt(np.diag(est._tone_var0))
    est._lifted_at = lambda f: (None, None, np.ravel(f).copy())
    est.retune = lambda f: setattr(est, "_tone_lifted", np.asarray(f, float).reshape(est._tone_f0.shape).copy())
    est._frequency_step = lambda fit_, window, f: (np.zeros_like(f), np.eye(f.size))
    fit = _fit(profile(np.zeros(2)), expected=E)
    gen, asked = est._scan_tones(fit, est._tracking.window), 0
    try:
        request = next(gen)
        while True:
            batch = request if isinstance(request, list) else [request]
            asked += len(batch)
            answers = [_fit(profile((np.asarray(r.model.lifted) - f0) / sigma), expected=E) for r in batch]
            request = gen.send(answers if isinstance(request, list) else answers[0])
    except StopIteration as done:
        return done.value, fit, asked


def test_the_first_window_scans_the_tones_jointly_and_keeps_what_explains_it():
    # one tone's scan from the model prefers the alias (4 E); the beam also scans the other
    # tone from each tone's move toward the truth (5 E), and (1, -1) explains the window
    est = _ibe()
    out, fit, asked = _scan(est, _two_basins)
    sigma = np.sqrt(np.diag(est._tone_var0))
    truth = np.array(TONES) + np.array([1.0, -1.0]) * sigma
    np.testing.assert_allclose(est.tone_frequencies[0], truth, rtol=1e-12)
    np.testing.assert_allclose(est._tone_lifted[0], truth, rtol=1e-12)  # the model lifted there
    np.testing.assert_allclose(np.diag(est.tone_frequency_cov), (est.SCAN_STEP * sigma) ** 2, rtol=1e-12)
    assert out.data_cost == E and out is not fit
    grid = len(est.SCAN_GRID)
    assert asked <= 1 + 2 * grid + est.SCAN_BEAM * grid  # the reference, then a round per tone
    # a beam of one (a greedy scan) ends in the alias, which explains nothing: the window's
    # fit, the model's frequencies and their prior stay
    est = _ibe()
    est.SCAN_BEAM = 1
    out, fit, _ = _scan(est, _two_basins)
    assert out is fit
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est._tone_lifted, [TONES])
    np.testing.assert_array_equal(est.tone_frequency_cov, est._tone_var0)


def test_a_scan_whose_best_point_leaves_the_window_misfit_changes_nothing():
    # a spot wider than the model's: frequencies take some of the misfit (20 E to 4 E), not
    # all of it; the frequencies, their covariance and the lifted model stay
    est = _ibe()
    out, fit, _ = _scan(est, lambda k: E * (20.0 - 16.0 * np.exp(-float(np.sum((k - 0.5) ** 2)))))
    assert out is fit
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est._tone_lifted, [TONES])
    np.testing.assert_array_equal(est.tone_frequency_cov, est._tone_var0)


@pytest.mark.parametrize("after,before,kept", [
    (1.4 * E, 9.0 * E, True),  # within SCAN_EXPLAINED, 95 % of the excess gone
    (1.6 * E, 9.0 * E, False),  # above it
    (1.4 * E, 2.4 * E, False),  # 71 % of the excess gone: under SCAN_SHARE
    (1.0 * E, 1.05 * E, True),
])
def test_a_scan_is_kept_where_it_explains_the_window(after, before, kept):
    assert _ibe()._scan_explains(_fit(after, expected=E), before) is kept


def test_only_the_tracks_first_misfit_window_is_scanned():
    # exact tones' first window (its data cost the noise's): no scan, the track marked all the same
    est = _ibe()
    est._tracking.scanned = False
    est._scan_tones = lambda fit, window: (_ for _ in ()).throw(AssertionError("scanned"))
    _profile(est, _fit(E, expected=E), [0.0, 0.0], [1e-6, 1e-6], 0.0)
    assert est._tracking.scanned
    # a divergence forgets the track: its next first window is scanned again
    est._tracking.forget()
    assert not est._tracking.scanned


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
