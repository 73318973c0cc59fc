"""Tones off the disturbance model's frequencies (issue 25, item 1): the default
disturbance-aware IBE loop against no control on scenes of this file's own (not the table's
examples), and what bounds it (``off_tone_table.py``: its trace and the frames' information).

The default loop fits its tones' frequencies over a window of 3 frames, its first windows
scanning them over their prior (``IBE._scan_tones``); docs/control.md, "Tones off the model".
The acceptance (tones 2-3 % off, either sign: the default ``ibe_lqr_d`` at most 0.2x no control
on every seed) is met on this file's seeds 20-23 and not on seed 24 (a start-up whose first
window no frequency explains); that seed's test is a strict xfail, so it reports when a change
meets it.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from blur_env.disturbance import Vibration
from estimators.core.disturbance_model import DisturbanceModel


def _table():
    """``off_tone_table.py`` beside this file (a script, not a package module)."""
    spec = importlib.util.spec_from_file_location("off_tone_table", Path(__file__).with_name("off_tone_table.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: this file's scene: the registered vibration's tones (5 and 12 Hz, 26 and 117 input units)
#: at 0.9 of their amplitude, the world's 5 Hz tone 2.4 % low and its 12 Hz tone 2.8 % high
WORLD = Vibration((5.0 * (1 - 0.024), 12.0 * (1 + 0.028)), (23.4, 105.3))
EXACT = Vibration((5.0, 12.0), (23.4, 105.3))
MODEL = DisturbanceModel(frequencies=(5.0, 12.0))
SEED = 23


@pytest.mark.slow
def test_the_table_reads_its_controller_specs():
    table = _table()
    assert table._controller("ibe_lqr_d") == ("ibe_lqr_d", {}, 0)
    assert table._controller("ibe_lqr_d#1") == ("ibe_lqr_d", {}, 1)
    assert table._controller("ibe_lqr_d@0.03#3") == ("ibe_lqr_d", {"frequency_std": 0.03}, 3)
    assert table._controller("ekf_lqr_d@0.02") == ("ekf_lqr_d", {"frequency_std": 0.02}, 0)
    for bad in ("oracle_lqr", "ekf_lqr_d#3", "ibe_lqr_d#0", "ibe_lqr_d#x"):
        with pytest.raises(ValueError, match="unknown controller"):
            table._controller(bad)


@pytest.mark.slow
def test_three_frames_pin_the_tones_phases_that_one_frame_cannot():
    """The frames' information (Cramer-Rao bound) of each tone's phase while the loop cancels
    the tones exactly: one frame leaves the phases unseen (a bound of thousands of rad: one
    exposure's image gives about one signed number, its mean position, for six states), three
    frames pin both to a fraction of a radian and five to hundredths, 12 Hz included, whose
    exposure mean sees only 0.16 of it. So a loop that loses the tones' phases does not lack
    the frames' information: a one-frame fit (the IBE's default horizon) does."""
    table = _table()
    one = table.phase_information(1, 0.0, seed=SEED)
    three = table.phase_information(3, 0.0, seed=SEED)
    five = table.phase_information(5, 0.0, seed=SEED)
    assert np.all(one > 10.0)
    assert np.all(three < 0.2) and np.all(five < 0.05) and np.all(five <= three)


@pytest.mark.slow
def test_the_default_loop_on_tones_off_its_model_stays_on_the_sensor():
    table = _table()
    out = table.episode("ibe_lqr_d", WORLD, MODEL, SEED)
    assert not out["left_sensor"] and np.isfinite(out["rms_px_steady"])


@pytest.mark.slow
def test_the_default_loop_cancels_exact_tones_of_another_amplitude():
    """Exact tones at 0.9 of the registered amplitudes: the default loop at most 0.05x no control."""
    table = _table()
    zero = table.episode("zero", EXACT, MODEL, SEED)["rms_px_steady"]
    loop = table.episode("ibe_lqr_d", EXACT, MODEL, SEED)
    assert not loop["left_sensor"] and loop["rms_px_steady"] <= 0.05 * zero


@pytest.mark.slow
def test_the_trace_reads_the_estimates_tones_against_the_worlds():
    """On exact tones the default loop holds (the test above), its trace shows the estimate's
    tones at the world's phase and amplitude over the episode's second half (the trace's
    conventions: a wrong sign or quadrature would show errors of about pi/2 or a turning phase)."""
    table = _table()
    rows = table.trace("ibe_lqr_d", EXACT, MODEL, SEED)
    assert [r["frame"] for r in rows] == list(range(1, len(rows) + 1)) and len(rows) >= 25
    late = rows[len(rows) // 2:]
    phase = np.array([r["phase_error"] for r in late])
    amplitude = np.array([r["amplitude_ratio"] for r in late])
    assert phase.shape == (len(late), 1, 2) and np.all(np.abs(phase) < 0.3)
    assert np.all(np.abs(amplitude - 1.0) < 0.3)
    # the default loop fits the frequencies (a 3 % prior over a window of 3 frames): on exact
    # tones its estimate stays within 0.05 Hz of them
    f = np.array([r["frequencies"] for r in rows], float)
    assert f.shape == (len(rows), 1, 2) and np.all(np.abs(f - [5.0, 12.0]) < 0.05)


@pytest.mark.slow
def test_the_default_loop_fits_the_frequencies_of_tones_off_its_model():
    # the default ibe_lqr_d fits its tones' frequencies (a 3 % prior, a window of 3 frames,
    # IBE._profile_tones; its first windows scan them, IBE._scan_tones): at most 0.2x no
    # control on each of seeds 20-23 (measured 0.015, 0.018, 0.020, 0.047; without the scan
    # and the supervisor's shorter hold after a danger it did not make, 0.56, 0.48, 0.49,
    # 0.97; with the scan and the hold of 4 frames, 0.56, 0.018, 0.49, 0.047), where the
    # exact-frequency loop is 1.21x (seed 23)
    table = _table()
    ratios = []
    for seed in range(20, 24):
        zero = table.episode("zero", WORLD, MODEL, seed)["rms_px_steady"]
        loop = table.episode("ibe_lqr_d", WORLD, MODEL, seed)
        assert not loop["left_sensor"]
        ratios.append(loop["rms_px_steady"] / zero)
    assert max(ratios) <= 0.2, ratios
    zero = table.episode("zero", WORLD, MODEL, SEED)["rms_px_steady"]
    exact = DisturbanceModel(frequencies=(5.0, 12.0), frequency_std=None)
    fixed = table.episode("ibe_lqr_d", WORLD, exact, SEED, horizon=1)  # the frequencies exact: 1.21x
    assert fixed["rms_px_steady"] > zero


@pytest.mark.slow
def test_the_window_fit_of_the_frequencies_keeps_exact_tones():
    # the opt-in on exact tones of another amplitude: at most 0.05x no control (measured
    # 0.025x; the fixed model's loop 0.05x bound above)
    table = _table()
    zero = table.episode("zero", EXACT, MODEL, SEED)["rms_px_steady"]
    model = DisturbanceModel(frequencies=(5.0, 12.0), frequency_std=0.03)
    loop = table.episode("ibe_lqr_d", EXACT, model, SEED, horizon=3)
    assert not loop["left_sensor"] and loop["rms_px_steady"] <= 0.05 * zero


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not met on every seed: seed 24 starts 233 px off, its first window misfits "
                                       "20x the noise at any frequency, the second window's scan finds them, and the "
                                       "loop is tried only at frame 5: 0.63x no control")
def test_the_default_loop_holds_tones_2_to_3_percent_off_its_model_within_a_fifth_of_no_control():
    table = _table()
    zero = table.episode("zero", WORLD, MODEL, 24)["rms_px_steady"]
    loop = table.episode("ibe_lqr_d", WORLD, MODEL, 24)
    assert not loop["left_sensor"] and loop["rms_px_steady"] <= 0.2 * zero


@pytest.mark.slow
def test_a_tone_near_the_resonance_is_not_opened_for_the_ring_it_builds_up():
    """Tones 2.5 % below 3 and 31 Hz (the 3 Hz one beside the mirror's 3.2 Hz resonance,
    whose ring builds up over seconds beyond what the first open-loop frames showed), seed 2:
    the supervised loop on its confirmed estimate holds them (measured 2.1 px from frame 3;
    73 px, 0.26x no control, where the estimate's implied open-loop pointing opened it)."""
    table = _table()
    world, f = table.SCENES["3_31Hz-2.5%"]
    zero = table.episode("zero", world, DisturbanceModel(frequencies=f), 2)["rms_px_steady"]
    loop = table.episode("ibe_lqr_d", world, DisturbanceModel(frequencies=f), 2)
    assert not loop["left_sensor"] and loop["rms_px_steady"] <= 0.05 * zero
