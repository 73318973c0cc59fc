"""``blur-env sweep mismatch``: the worlds off the model, the split of the frames, the sweep
end to end through the command, and what the estimators do in it."""

import csv
import json

import numpy as np
import pytest

from blur_env import Plant, SampledKernel
from blur_env.errors import InvalidValueError
from estimators import cli
from estimators.experiments.episode import estimator_model, paper_setup
from estimators.experiments.sweeps import (
    IDENTIFY_FRAMES,
    MISMATCH_ESTIMATORS,
    MISMATCH_WORLDS,
    SWEEPS,
    check_sweep,
    mismatch_frames,
    mismatch_world,
    sweep,
)
from estimators.sysid.model import AxisModel

NOMINAL = paper_setup(frames=12)


def _model(world):
    m = estimator_model(world)
    return m["plant"], m["camera"]


@pytest.mark.parametrize("base", [paper_setup(), paper_setup(axes=2)], ids=["row", "two-axes"])
def test_each_world_is_off_by_what_it_says_and_by_nothing_else(base):
    plants0, camera0 = _model(base)
    theta0 = [AxisModel.from_plant(p).theta0 for p in plants0]
    k0 = camera0.kernel
    for case, (what, c) in MISMATCH_WORLDS.items():
        world = mismatch_world(base, case)
        plants, camera = _model(world)
        k = camera.kernel
        factor = np.ones(3)
        if what == "natural_frequency":
            factor[0] = c
        elif what == "damping":
            factor[1] = c
        for a, p in enumerate(plants):
            np.testing.assert_allclose(AxisModel.from_plant(p).theta0, theta0[a] * factor, rtol=1e-12, err_msg=case)
            np.testing.assert_array_equal(p.C, plants0[a].C)  # the same state coordinates and output
        flux = c if what == "flux" else 1.0
        width = c if what == "width" else 1.0
        assert k.flux == pytest.approx(flux * k0.flux, rel=1e-12), case
        np.testing.assert_allclose(k.std, width * np.asarray(k0.std), rtol=1e-12, err_msg=case)
        np.testing.assert_array_equal(k.center, k0.center)
        assert camera.read_noise == camera0.read_noise and camera.shape == camera0.shape
        if what == "exact":
            assert world == base
    assert base == (paper_setup() if base["axes"] == 1 else paper_setup(axes=2))  # the nominal is not changed


def test_a_sampled_kernel_is_stretched_at_its_flux():
    from blur_env import Camera, GaussianKernel

    sampled = SampledKernel.from_gaussian(GaussianKernel(), oversampling=4)
    base = paper_setup(camera=Camera(kernel=sampled))
    k = mismatch_world(base, "width+10%")["camera"].kernel
    assert isinstance(k, SampledKernel)
    assert k.flux == pytest.approx(sampled.flux, rel=1e-9)
    np.testing.assert_allclose(k.std, 1.1 * np.asarray(sampled.std), rtol=1e-9)
    assert mismatch_world(base, "flux-10%")["camera"].kernel.flux == pytest.approx(0.9 * sampled.flux, rel=1e-12)


@pytest.mark.parametrize("J, split", [(4, (2, 3)), (12, (6, 9)), (30, (15, 18)), (40, (20, 23)), (100, (20, 23))])
def test_the_frames_split_into_identification_and_scored_ones(J, split):
    assert mismatch_frames(J) == split
    assert split[0] <= IDENTIFY_FRAMES and split[0] < split[1] <= J - 1


def test_what_the_sweep_cannot_run_is_refused_before_it_runs():
    with pytest.raises(ValueError, match="mismatch: unknown world 'omega\\+3%'"):
        mismatch_world(NOMINAL, "omega+3%")
    with pytest.raises(ValueError, match="at least 4 frames, got 3"):
        check_sweep("mismatch", paper_setup(frames=3))
    with pytest.raises(ValueError, match="ibe_id runs in the mismatch sweep only, not in noise"):
        check_sweep("noise", NOMINAL, ["mbe1", "ibe_id"])
    first_order = Plant(A=[[-5.0]], B=[[5.0]], C=[[100.0]])
    with pytest.raises(InvalidValueError, match="second-order"):
        check_sweep("mismatch", paper_setup(plant=first_order))
    assert check_sweep("mismatch", NOMINAL) == list(MISMATCH_ESTIMATORS)
    assert check_sweep("noise", NOMINAL, ["ibe_fixed"]) == ["ibe_fixed"]


@pytest.mark.slow
def test_the_quick_sweep_end_to_end_through_the_command(tmp_path, capsys):
    out = tmp_path / "mm"
    code = cli.main(["sweep", "mismatch", "--quick", "--seeds", "1", "--jobs", "1", "--out", str(out),
                     "--no-progress"])
    stdout = capsys.readouterr().out
    assert code == 0
    assert "sweep mismatch" in stdout and "x2/ibe" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "manifest.json", "results.csv",
                                                     "sweep_mismatch.png"]
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    quick = SWEEPS["mismatch"].quick
    assert [(r["value"], r["estimator"]) for r in rows] == [(w, e) for w in quick for e in MISMATCH_ESTIMATORS]
    assert all(float(r["rmse2"]) > 0 and float(r["e2_mean"]) > 0 and r["seeds"] == "1" for r in rows)
    by = {(r["value"], r["estimator"]): r for r in rows}
    assert float(by[("exact", "ibe")]["exact_ratio2"]) == 1.0
    assert float(by[("exact", "ibe_id")]["identify_seconds"]) > 0
    assert by[("exact", "mbe2")]["identify_seconds"] == ""
    config = json.loads((out / "config.json").read_text())
    assert config["sweep"] == "mismatch" and config["quick"] is True
    assert config["identify_frames"] == 6 and config["steady_state_frames"] == [9, 11]
    assert list(config["worlds"]) == list(quick) and list(config["estimators"])[-2:] == ["ibe_fixed", "ibe_id"]
    assert (out / "sweep_mismatch.png").read_bytes()[:4] == b"\x89PNG"
    manifest = json.loads((out / "manifest.json").read_text())
    assert "sweep_mismatch.png" in json.dumps(manifest)


@pytest.mark.parametrize("argv, message", [
    (["sweep", "noise", "--estimators", "mbe1,ibe_id"], "ibe_id runs in the mismatch sweep only"),
    (["sweep", "mismatch", "--frames", "3"], "at least 4 frames, got 3"),
])
def test_the_command_refuses_what_the_sweep_cannot_run(argv, message, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--out", str(out), "--no-progress"])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_self_calibration_absorbs_the_kernel_and_identification_the_plant():
    """One seed, 12 frames (scored 9 .. 11): the issue's claims in the small, with wide margins."""
    result = sweep("mismatch", NOMINAL, seeds=[0], quick=True, n_jobs=1)
    rmse = {(r["value"], r["estimator"]): r["rmse2"] for r in result.rows}
    for world in ("flux+10%", "width-10%"):
        assert rmse[(world, "ibe")] < 2.0 * rmse[("exact", "ibe")]  # the self-calibration takes up the kernel
        assert rmse[(world, "ibe_fixed")] > 3.0 * rmse[(world, "ibe")]  # the held kernel cannot
        assert rmse[(world, "mbe2")] > 3.0 * rmse[(world, "ibe")]
    assert rmse[("omega+5%", "ibe")] > 10.0 * rmse[("exact", "ibe")]  # a plant error it cannot calibrate
    assert rmse[("omega+5%", "ibe_id")] < 2.0 * rmse[("exact", "ibe")]  # the identified model can
    assert rmse[("omega+5%", "mbe2")] > 10.0 * rmse[("omega+5%", "ibe_id")]


# diffraction frames (the scene of benchmarks/diffraction.py, compact: nothing is imported from benchmarks/)
def _ibe_output_errors(camera, frames, episode, model):
    """The default IBE's output errors (px) and 2-sigma half-widths over the steady fast steps."""
    from estimators.core.lifting import lift
    from estimators.experiments.logs import estimate
    from estimators.recording.archive import Recording

    rec = Recording(frames=frames, inputs=episode.inputs, timing=model["timing"], camera=camera,
                    plants=tuple(model["plant"]), states=episode.states)
    out = estimate(rec, "ibe")
    C = lift(model["plant"], model["timing"], model["axes"]).C
    J, N = rec.n_frames, rec.inputs.shape[1]
    steady = slice(3 * N, J * N)
    err = (episode.states[:J * N] - out["trajectory"][:J * N])[steady] @ C.T
    var = np.einsum("ai,kij,aj->ka", C, out["trajectory_cov"][:J * N][steady], C)
    return np.sqrt(np.mean(err**2)), float(np.mean(np.abs(err) <= 2 * np.sqrt(var)))


@pytest.mark.slow
def test_the_ibe_on_diffraction_frames_with_a_calibrated_sampled_psf():
    """An aberrated pupil (coma along the row: no Gaussian fits it), one seed, 16 frames (13
    scored; a frame's error scatters by 10x, so the bounds are wide): with the PSF from 8
    still frames at known offsets the IBE is near the Gaussian world it models exactly and
    near the true PSF, its band is honest, and it beats the Gaussian calibration of the same
    lab."""
    import dataclasses

    from blur_env import Camera, GaussianKernel
    from estimators import calibrate_kernel, calibrate_psf
    from estimators.core.lifting import lift
    from estimators.experiments.episode import simulate

    pytest.importorskip("hcipy")
    from blur_env.optics import pupil_kernel, still_frames

    unit = pupil_kernel(pixels_per_lambda_d=4.0, flux=1.0)
    kernel = pupil_kernel(zernike={4: 0.3, 6: 0.3, 8: 0.3}, pixels_per_lambda_d=4.0, flux=30000.0 / unit.peak)
    camera = Camera(kernel=kernel, mode="integrated")
    world = paper_setup(frames=16, camera=camera)
    model = estimator_model(world)
    te = model["timing"].exposure_steps * model["timing"].tf
    episode = simulate(world, 0)
    rng = np.random.default_rng(7)
    rest = still_frames(camera, np.zeros((8, 1)), te, rng)
    offsets = (np.arange(8) / 8)[:, None]
    psf = calibrate_psf(still_frames(camera, offsets, te, rng), te, camera.background, offsets=offsets,
                        camera=camera).kernel
    gauss = calibrate_kernel(rest, te, camera.background)
    # the Gaussian world: the same trajectory, a Gaussian of the PSF's flux and least-squares width
    sigma = float(calibrate_kernel(dataclasses.replace(camera, mode="point").expected(np.zeros((1, 1)), te), te,
                                   camera.background).std[0])
    twin = dataclasses.replace(camera, kernel=GaussianKernel(sigma, kernel.flux / (2 * np.pi * sigma**2)))
    N = episode.inputs.shape[1]
    outputs = lift(model["plant"], model["timing"], 1).exposure_outputs(episode.states[::N][:16], episode.inputs)
    reference, _ = _ibe_output_errors(twin, twin.capture(outputs, model["timing"].tf, rng), episode, model)
    rms_psf, inside_psf = _ibe_output_errors(dataclasses.replace(camera, kernel=psf), episode.frames, episode, model)
    rms_gauss, _ = _ibe_output_errors(dataclasses.replace(camera, kernel=gauss), episode.frames, episode, model)
    rms_true, _ = _ibe_output_errors(camera, episode.frames, episode, model)
    assert rms_psf < 2.5 * reference
    assert rms_psf < 1.6 * rms_true
    assert inside_psf > 0.7
    assert rms_psf < rms_gauss


def test_the_diffraction_figure_draws_every_pupil_kernel_and_seed(tmp_path):
    from estimators.experiments.figures import DIFFRACTION_KERNELS, _build_diffraction_figure, diffraction_figure

    def part(rms, inside):
        return {"rms": rms, "inside": inside, "ratio": rms / 0.1, "ms_per_update": 1.0}

    rows = {k: part(0.1 * (i + 1), 0.9) for i, k in enumerate(DIFFRACTION_KERNELS)}
    summary = {p: {"pooled": rows, "seeds": {0: rows, 1: rows}} for p in ("circular", "aberrated")}
    fig = _build_diffraction_figure(summary, 1.5, 0.85)
    err_ax, in_ax = fig.axes
    markers = [ln for ln in err_ax.get_lines() if ln.get_linestyle() == "None"]
    assert len(markers) == 2 * len(DIFFRACTION_KERNELS) * 2  # per pupil and kernel: the seeds, the pooled one
    assert err_ax.get_yscale() == "log" and [t.get_text() for t in in_ax.get_xticklabels()] == list(summary)
    assert {t.get_text() for t in fig.legends[0].get_texts()} >= {v[0] for v in DIFFRACTION_KERNELS.values()}
    assert diffraction_figure(summary, str(tmp_path / "d.png")).endswith("d.png")
    assert (tmp_path / "d.png").read_bytes()[:4] == b"\x89PNG"


def test_the_mismatch_figure_has_a_log_panel_per_state_and_a_series_per_estimator(tmp_path):
    from estimators.experiments import figures
    from estimators.experiments.sweeps import SweepResult

    worlds = ["exact", "omega+5%", "width+10%"]
    rows = [{"sweep": "mismatch", "estimator": e, "value": w, "seeds": 2, "e1_mean": 0.1, "e1_std": 0.0,
             "e2_mean": 0.1, "e2_std": 0.0, "seconds_per_update": 1e-3, "rmse1": 1e-3 * (i + 1) * (j + 1),
             "rmse2": 1e-4 * (i + 1) * (j + 1)}
            for j, w in enumerate(worlds) for i, e in enumerate(MISMATCH_ESTIMATORS)]
    config = {"steady_state_frames": [23, 39], "identify_frames": 20, "states": ["x1, the rate", "x2, the output"],
              "worlds": {w: w for w in worlds}}
    result = SweepResult("mismatch", rows, config)
    fig = figures._build_mismatch_figure(result)
    assert len(fig.axes) == 2
    for k, ax in enumerate(fig.axes):
        assert ax.get_yscale() == "log"
        assert [t.get_text() for t in ax.get_xticklabels()] == worlds
        series = [ln for ln in ax.get_lines() if ln.get_linestyle() == "None"]
        assert len(series) == len(MISMATCH_ESTIMATORS)  # one marker series per estimator, every world
        assert all(len(ln.get_xdata()) == len(worlds) for ln in series)
        np.testing.assert_allclose(series[0].get_ydata(), [r[f"rmse{k + 1}"] for r in rows if r["estimator"] == "ibe"])
        ref = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
        assert len(ref) == 1 and ref[0].get_ydata()[0] == rows[0][f"rmse{k + 1}"]  # the IBE in the exact world
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert {figures.MISMATCH_LABELS[e] for e in ("ibe", "ibe_fixed", "ibe_id")} <= labels
    assert "frames 23 .. 39" in fig._suptitle.get_text() and "0 .. 19" in fig._suptitle.get_text()
    assert figures.sweep_figure(result, str(tmp_path)).endswith("sweep_mismatch.png")
