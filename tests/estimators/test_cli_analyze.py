"""``blur-env analyze``: the loops' results JSON, figure and manifest; bad arguments exit 2."""

from __future__ import annotations

import json
import os

import pytest

from blur_env.files import read_manifest
from estimators import cli


def test_analyze_writes_results_figure_and_manifest(tmp_path, capsys):
    out = tmp_path / "an"
    argv = ["analyze", "--scenario", "vibration", "--controllers", "integrator,ekf_lqr_d", "--measure", "2",
            "--out", str(out)]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "integrator" in text and "not analyzed" in text  # the 5 Hz tone: not LTI-analyzable from centroids
    assert text.strip().splitlines()[-1].startswith("wrote ")
    assert sorted(os.listdir(out)) == sorted([*cli.OUTPUT_NAMES["analyze"], "manifest.json"])
    result = json.loads((out / "results.json").read_text())
    loop = result["loops"]["integrator"]
    assert loop["stable"] and 5.0 < loop["margins"]["gain_margin_db"] < 6.0
    assert loop["nyquist_hz"] == pytest.approx(1.25)
    assert len(loop["frequencies_hz"]) == len(loop["rejection"]) == len(loop["complementary"])
    assert "ekf_lqr_d" in result["not_analyzed"]
    # ... and measured in the env instead: 0.5 and 50 Hz and the scenario's 5 and 12 Hz tones
    measured = result["measured"]["ekf_lqr_d"]
    assert measured["frequencies_hz"] == [0.5, 5.0, 12.0, 50.0]
    assert all(r is None or r > 0 for r in measured["rejection"])
    assert measured["rejection"][2] < 0.5  # its own 12 Hz tone: rejected
    assert "measured in the env" in text
    manifest = read_manifest(str(out))
    assert {f["path"] if isinstance(f, dict) else f for f in manifest["files"]} >= {"results.json", "analyze.png"}
    assert (out / "analyze.png").stat().st_size > 10_000


def test_analyze_json_and_nothing_written(capsys):
    assert cli.main(["analyze", "--controllers", "integrator", "--out", "", "--json"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["loops"]["integrator"]["structure"] == "camera"
    assert "wrote nothing" in cap.err


@pytest.mark.parametrize(("argv", "names"), [
    (["analyze", "--controllers", "zero"], "--controllers"),
    (["analyze", "--controllers", "nonsense"], "--controllers"),
    (["analyze", "--scenario", "storm"], "--scenario"),
    (["analyze", "--axis", "1"], "--axis"),
    (["analyze", "--axis", "2"], "--axis"),
])
def test_bad_arguments_exit_2_naming_them(argv, names, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert names in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_analyze_takes_a_config(tmp_path, capsys):
    """``--config`` sets the world (analyze has no ``--frames``: the config's own stays)."""
    config = tmp_path / "rig.toml"
    assert cli.main(["config", "--out", str(config)]) == 0
    capsys.readouterr()
    assert cli.main(["analyze", "--config", str(config), "--controllers", "integrator", "--out", "", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["loops"]["integrator"]["stable"]
