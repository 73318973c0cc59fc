"""Adaptive tracks the kernel's brightness and width too: each window's fit measures them,
the inner IBE renders the tracked kernel and its nuisance follows the spot about it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sysid_worlds import off_recording

from blur_env.errors import InvalidValueError
from estimators import IBE, AdaptationSettings, Adaptive
from estimators.sysid.adapt import fuse

#: The exact plant, the model's spot 10 % brighter and 5 % wider than the world's.
KERNEL_OFF = {"natural_frequency": 1.0, "damping": 1.0, "gain": 1.0, "brightness": 1.1, "width": 1.05}


@pytest.fixture(scope="module")
def kernel_off():
    return off_recording(5, KERNEL_OFF, frames=26)


def test_a_kernel_off_is_identified_and_rendered(kernel_off):
    """After four windows the tracked kernel is within 3 std of the truth (measured: |z|
    1.2 and 0.3, std 0.2 %), the plant too (|z| at most 0.5), and the inner IBE renders it."""
    rec, nominal, truth = kernel_off
    est = Adaptive(**nominal.model_kwargs(), adaptation=AdaptationSettings(every=5, window=8))
    res = est.run(nominal.frames, nominal.inputs)
    assert est.adaptations >= 3 and est.kernel_names == ("kernel.log_brightness", "kernel.log_width")
    want = np.log([truth["kernel.brightness"], truth["kernel.width"]])
    std = np.sqrt(np.diag(est.kernel_log_cov))
    assert np.all(np.abs(est.kernel_log - want) < 3.0 * std), (est.kernel_log, want, std)
    assert np.all(std < 0.01)  # from the prior's 0.2 and 0.1
    for name, value in truth.items():
        if name.startswith("axis"):
            assert abs(est.params[name] - value) < 3.0 * est.std[name], name
    # the inner IBE rendered the last frame with the kernel predicted for it (the frame
    # before's report), the nominal kernel scaled; est.kernel is the coming frame's
    kernel = est.ibe.camera.kernel
    scaled = nominal.camera.kernel.scaled(*np.exp(res.diagnostics[-2].extra["kernel_log"]))
    assert kernel.peak == pytest.approx(scaled.peak, rel=1e-12) and np.allclose(kernel.std, scaled.std, rtol=1e-12)
    coming = nominal.camera.kernel.scaled(*np.exp(est.kernel_log))
    assert est.kernel.peak == pytest.approx(coming.peak, rel=1e-12)
    extra = res.diagnostics[-1].extra
    assert np.array_equal(extra["kernel_log"], est.kernel_log) and extra["kernel_log_std"].shape == (2,)
    # the background's knots stay the nominal kernel's while the tracked width moves
    assert est.ibe.nb == IBE(**nominal.model_kwargs()).nb
    assert est._options["background_spacing"] == IBE.default_background_spacing(nominal.camera.kernel)
    # a fit whose parameters come in another order is refused, not read as these
    ident = est.identification
    assert ident.names[:5] == est.names + ("kernel.brightness", "kernel.width")
    swapped = dataclasses.replace(ident, names=(ident.names[1], ident.names[0], *ident.names[2:]))
    with pytest.raises(RuntimeError, match="the window's fit has parameters"):
        est._measurement(swapped)


def test_kernel_none_tracks_no_kernel(kernel_off):
    _, nominal, _ = kernel_off
    est = Adaptive(**nominal.model_kwargs(), adaptation=AdaptationSettings(every=3, window=3, kernel=None))
    est.run(nominal.frames[:5], nominal.inputs[:5])
    assert est.adaptations == 1 and est.kernel_names == () and est.kernel_log.shape == (0,)
    assert est.ibe.camera.kernel == nominal.camera.kernel and "kernel_log" not in est.diagnostics.extra


def test_kernel_rate_std_is_checked():
    with pytest.raises(InvalidValueError, match="AdaptationSettings.kernel_rate_std") as info:
        AdaptationSettings(kernel_rate_std=-1e-3)
    assert info.value.field == "AdaptationSettings.kernel_rate_std"


def test_a_hand_over_to_a_shifted_kernel_renders_the_same_spot(kernel_off):
    """take_over with ``kernel_shift``: the new camera's kernel is the old one's scaled by
    exp(shift); the nuisance is re-expressed about it, so the kernel rendered is the same,
    and anchored there again."""
    _, nominal, _ = kernel_off
    old = IBE(**nominal.model_kwargs())
    for Y, u in zip(nominal.frames[:6], nominal.inputs[:6]):
        old.update(Y, u)
    shift = np.array([-0.04, -0.02])
    camera = dataclasses.replace(nominal.camera, kernel=nominal.camera.kernel.scaled(*np.exp(shift)))
    new = IBE(**dict(nominal.model_kwargs(), camera=camera))
    new.take_over(old, kernel_shift=shift)
    a, b = old.kernel_estimate, new.kernel_estimate
    assert b.peak == pytest.approx(a.peak, rel=1e-12) and np.allclose(b.std, a.std, rtol=1e-12)
    np.testing.assert_allclose(new.nuisance_estimate[0], old.nuisance_estimate[0] - shift, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(new.nuisance_estimate[1], old.nuisance_estimate[1])
    c_old, c_new = old._c_prior, new._c_prior
    np.testing.assert_array_equal(c_new[: old.nb], c_old[: old.nb])
    np.testing.assert_allclose(c_new[old.nb:], c_old[old.nb:] - shift, atol=1e-15)
    assert np.all(new._anchor) and np.array_equal(new.x_next, old.x_next)
    new.update(nominal.frames[6], nominal.inputs[6])  # and it goes on
    assert new.frame == 6
    for bad in ([0.1], [0.1, np.nan], [[0.1, 0.2]]):
        with pytest.raises(ValueError, match="kernel_shift must be"):
            new.take_over(old, kernel_shift=bad)
    with pytest.raises(ValueError, match="kernel_shift must be 0"):
        IBE(**nominal.model_kwargs(), nuisance=None).take_over(IBE(**nominal.model_kwargs(), nuisance=None),
                                                              kernel_shift=[0.1, 0.0])


def test_the_gate_judges_the_plants_part_alone():
    """A window whose kernel moved 20 of its prior sigmas is taken (the kernel's fit is the
    whole window's); one whose plant did is refused."""
    state, P = np.array([20.0, 0.015, 2.25, 0.0, 0.0]), np.diag([0.1, 1e-3, 0.01, 1e-3, 1e-3]) ** 2
    R = np.diag([0.01, 1e-4, 1e-3, 1e-4, 1e-4]) ** 2
    kernel_far = state + np.array([0.0, 0.0, 0.0, 0.02, 0.0])
    out, cov, d2, ok = fuse(state, P, kernel_far, R, gate=0.999, gated=3)
    assert ok and d2 < 1e-9 and out[3] == pytest.approx(0.02, rel=0.02)
    assert not fuse(state, P, kernel_far, R, gate=0.999)[3]  # all gated: refused
    plant_far = state + np.array([2.0, 0.0, 0.0, 0.0, 0.0])
    out, cov, d2, ok = fuse(state, P, plant_far, R, gate=0.999, gated=3)
    assert not ok and d2 > 100 and np.array_equal(out, state)
