"""Identification: its config writes and reads back as the model, its keywords build every estimator."""

from __future__ import annotations

import numpy as np
import pytest
from sysid_worlds import ISSUE_OFFSETS, off_recording

from blur_env.config import load_config
from estimators import IBE, MBE1, MomentEKF, identify


@pytest.fixture(scope="module")
def ident():
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=4)
    return identify(nominal)


def test_the_toml_is_a_config_of_the_identified_model(ident, tmp_path):
    path = tmp_path / "model.toml"
    ident.to_toml(path)
    text = path.read_text()
    assert text == ident.dumps()
    for name, value in ident.params.items():  # the parameters and their std as comments
        assert f"#   {name}" in text and f"{value:.10g} +- {ident.std[name]:.3g}" in text
    kwargs = load_config(path)
    assert kwargs["plant"] == list(ident.plants) and kwargs["camera"] == ident.camera
    assert kwargs["timing"] == ident.timing and kwargs["axes"] == ident.axes


def test_model_kwargs_build_every_estimator(ident):
    kw = ident.model_kwargs()
    assert kw == {"plant": list(ident.plants), "timing": ident.timing, "camera": ident.camera, "axes": 1}
    for make in (IBE, MBE1, lambda **k: MomentEKF(**k, order=2)):
        assert make(**kw).nx == 2


def test_params_std_and_cov_agree_and_are_read_only(ident):
    assert list(ident.params) == list(ident.std) == list(ident.names)
    assert np.allclose(np.sqrt(np.diag(ident.cov)), list(ident.std.values()))
    assert np.allclose(ident.cov, ident.cov.T)
    for arr in (ident.values, ident.cov, ident.x0):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    p = ident.params
    assert ident.camera.kernel.peak == pytest.approx(30000.0 * 1.1 * p["kernel.brightness"], rel=1e-12)
    assert ident.camera.kernel.std[0] == pytest.approx(15.0 * 1.05 * p["kernel.width"], rel=1e-12)
    assert ident.plants[0].dc_gain() == pytest.approx(p["axis0.gain"], rel=1e-9)
