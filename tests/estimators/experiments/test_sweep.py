"""``sweep``: the three sweeps on a small grid, and the same results on every backend."""

import numpy as np
import pytest

from estimators.experiments.episode import paper_setup
from estimators.experiments.sweeps import CSV_COLUMNS, SWEEPS, sweep, sweep_table

TINY = paper_setup(frames=8)


def _errors(result):
    return [(r["value"], r["estimator"], r["e1_mean"], r["e2_mean"], r["e1_std"]) for r in result.rows]


@pytest.fixture(scope="module")
def serial():
    # the mismatch sweep (its own episodes, identification, scoring) is tested in test_mismatch.py
    return {name: sweep(name, TINY, seeds=3, quick=True, n_jobs=1) for name in SWEEPS if name != "mismatch"}


@pytest.mark.slow
def test_every_sweep_runs_and_writes_its_columns(serial):
    for name, result in serial.items():
        values = SWEEPS[name].quick
        assert len(result.rows) == len(values) * len({r["estimator"] for r in result.rows})
        header = result.csv().splitlines()[0].split(",")
        assert header[: len(CSV_COLUMNS)] == list(CSV_COLUMNS)
        assert len(result.csv().splitlines()) == 1 + len(result.rows)
        assert all(r["seeds"] == 3 and r["seconds_per_update"] > 0 for r in result.rows)
        assert name in sweep_table(result)
        assert result.config["states"][1].startswith("x2, the output's state")  # for the figure's titles
    assert {r["estimator"] for r in serial["stray-far"].rows} == {"mbe1", "mbe2", "ibe", "ibe_plain"}
    noise = serial["noise"].rows
    assert "ibe_frame" in {r["estimator"] for r in noise}
    assert all(r["crlb1"] > 0 and r["rmse2"] > 0 and r["efficiency1"] > 0 for r in noise)


def test_the_swept_light_hurts_the_moment_estimators_not_the_ibe(serial):
    rows = {(r["value"], r["estimator"]): r for r in serial["stray-far"].rows}
    assert rows[(1500, "mbe1")]["e2_mean"] > 20 * rows[(0, "mbe1")]["e2_mean"]
    assert rows[(1500, "ibe")]["e2_mean"] < 2 * rows[(0, "ibe")]["e2_mean"]
    ov = {(r["value"], r["estimator"]): r for r in serial["stray-overlap"].rows}
    assert ov[("blob", "ibe")]["e2_mean"] < 2 * ov[(0, "ibe")]["e2_mean"]
    assert ov[("blob", "ibe_plain")]["e2_mean"] > 4 * ov[(0, "ibe_plain")]["e2_mean"]


def test_joblib_gives_the_serial_results(serial):
    parallel = sweep("stray-far", TINY, seeds=3, quick=True, n_jobs=2)
    assert _errors(parallel) == _errors(serial["stray-far"])
    assert parallel.config["backend"] == "joblib"


@pytest.mark.slow
def test_dask_cluster_gives_the_serial_results(serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = sweep("stray-far", TINY, seeds=3, quick=True, scheduler=cluster.scheduler_address)
    assert _errors(result) == _errors(serial["stray-far"])
    assert result.config["backend"] == "dask"


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown sweep 'nope'"):
        sweep("nope", TINY)
    with pytest.raises(ValueError, match="unknown estimator 'x'"):
        sweep("noise", TINY, estimators=["x"], quick=True)
    with pytest.raises(ValueError, match="seed"):
        sweep("noise", TINY, seeds=0, quick=True)


def test_explicit_values_and_seeds():
    r = sweep("noise", TINY, seeds=[3], values=[4.0], estimators=["ibe_frame"], n_jobs=1)
    (row,) = r.rows
    assert row["value"] == 4.0 and row["seeds"] == 1
    assert 0.3 < row["efficiency2"] < 3
    assert np.isfinite(row["e1_mean"])


def test_the_held_kernel_ibe_is_the_ibe_with_nuisance_none_in_any_sweep():
    from estimators.experiments.episode import estimator_model, simulate
    from estimators.experiments.runner import evaluate
    from estimators.experiments.sweeps import _world

    r = sweep("noise", TINY, seeds=[1], values=[5.0], estimators=["ibe_fixed", "mbe1"], n_jobs=1)
    assert [row["estimator"] for row in r.rows] == ["ibe_fixed", "mbe1"]
    assert "nuisance=None" in r.config["estimators"]["ibe_fixed"]
    world = _world("noise", 5.0, TINY)
    held = evaluate(simulate(world, 1), ["ibe"], {**estimator_model(world), "nuisance": None})["ibe"]
    e = held["post"]["e"][:, 3:].mean(axis=1)
    assert (r.rows[0]["e1_mean"], r.rows[0]["e2_mean"]) == (float(e[0]), float(e[1]))
    with pytest.raises(ValueError, match="ibe_id runs in the mismatch sweep only"):
        sweep("stray-far", TINY, estimators=["ibe_id"], quick=True)
