"""``compare``: the paper's Sec. IX-C on the same episodes, and its acceptance on defaults."""

import json

import numpy as np
import pytest

from estimators.experiments.comparison import COMPARED, compare, compare_table
from estimators.experiments.episode import paper_setup


@pytest.fixture(scope="module")
def defaults():
    """The default comparison: the paper's setup, 5 seeds, 30 frames (about 3 s)."""
    return compare()


@pytest.mark.slow
def test_layout(defaults):
    r = defaults.results
    assert set(r) == {"config", "estimators"}
    assert list(r["estimators"]) == ["mbe1", "mbe2", "ibe_prior", "ibe_post", "ibe_plain"]
    for entry in r["estimators"].values():
        assert set(entry["steady_state"]) == {"e1", "e2", "cost"}
        assert {"e1", "e2", "cost"} <= set(entry["per_frame"])
        assert all(len(v) == 30 for v in entry["per_frame"].values())
        assert set(entry["per_seed"]) == {"e1", "e2", "cost"}  # each seed's, for the figures' spread
        assert all(np.shape(v) == (5, 30) for v in entry["per_seed"].values())
        assert entry["seconds_per_update"] > 0
    assert r["config"]["seeds"] == [0, 1, 2, 3, 4]
    assert r["config"]["setup"]["timing"]["start_step"] == 1000
    assert [s.split(",")[0] for s in r["config"]["states"]] == ["x1", "x2"]
    assert "rate" in r["config"]["states"][0] and "output" in r["config"]["states"][1]
    json.dumps(r)  # plain JSON


def test_acceptance_on_defaults(defaults):
    """ibe_post is deadbeat (steady state <= 1 %); the moment estimators need several frames."""
    est = defaults.results["estimators"]
    for s in ("e1", "e2"):
        assert est["ibe_post"]["steady_state"][s] <= 0.01
        assert est["ibe_prior"]["steady_state"][s] <= 0.01
        assert est["ibe_post"]["per_frame"][s][1] <= 0.01  # converged after one frame
        mbe1 = np.array(est["mbe1"]["per_frame"][s])
        assert np.all(mbe1[:4] > 5 * est["mbe1"]["steady_state"][s])  # a transient over frames 0..3
        assert np.all(np.diff(mbe1[:6]) < 0)
        mbe2 = np.array(est["mbe2"]["per_frame"][s])
        assert mbe2[0] > 10 * est["mbe2"]["steady_state"][s]
        assert est["mbe2"]["steady_state"][s] > 3 * est["ibe_post"]["steady_state"][s]
        assert est["mbe1"]["steady_state"][s] > 3 * est["mbe2"]["steady_state"][s]
    # the a priori estimate of period 0 is the guess; the cost falls to the noise floor
    assert est["ibe_prior"]["per_frame"]["e1"][0] == pytest.approx(1.0)
    floor = 1600 * (5.0**2 + 100 / 4.0)  # pixels x (read + shot variance at the background)
    assert est["ibe_post"]["steady_state"]["cost"] < 1.5 * floor
    assert est["mbe1"]["steady_state"]["cost"] > 10 * floor


def test_same_seeds_same_result_and_the_table(defaults):
    small = compare(paper_setup(frames=5), seeds=[1, 2], estimators=["mbe1", "ibe_post"])
    again = compare(paper_setup(frames=5), seeds=[1, 2], estimators=["mbe1", "ibe_post"])
    for name in ("mbe1", "ibe_post"):
        assert small.results["estimators"][name]["per_frame"] == again.results["estimators"][name]["per_frame"]
    text = compare_table(small.results)
    assert "MBE1" in text and "IBE a posteriori" in text and len(text.splitlines()) == 4 + 3 + 5


def test_two_axes():
    r = compare(paper_setup(axes=2, frames=4), seeds=1, estimators=["ibe_post", "mbe1"]).results
    assert r["estimators"]["ibe_post"]["steady_state"]["e2"] < 0.05


@pytest.mark.parametrize("bad, match", [
    ({"estimators": ["nope"]}, "unknown estimator 'nope'"),
    ({"estimators": []}, "at least one"),
    ({"seeds": 0}, "at least one seed"),
    ({"seeds": [-1]}, "all >= 0"),
])
def test_bad_arguments(bad, match):
    with pytest.raises(ValueError, match=match):
        compare(paper_setup(frames=2), **bad)


def test_compared_names_map_to_runs():
    assert {run for run, _ in COMPARED.values()} == {"mbe1", "mbe2", "ibe", "ibe_plain"}
