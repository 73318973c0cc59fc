"""The command line: blur-env simulate."""

from __future__ import annotations

import numpy as np
import pytest

import blur_env.cli as cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_simulate_writes_png_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "s.png"
    assert cli.main(["simulate", "--frames", "3", "--out", str(out)]) == 0
    assert out.is_file()
    assert out.read_bytes()[:8] == PNG_MAGIC
    text = capsys.readouterr().out
    assert "frames delivered : 3" in text
    assert "fast steps       : 1200 (truncated)" in text
    assert "output range (px)" in text
    assert str(out) in text
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_simulate_two_axes(tmp_path, capsys):
    out = tmp_path / "two.png"
    assert cli.main(["simulate", "--frames", "2", "--axes", "2", "--seed", "3",
                     "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert "frames delivered : 2" in capsys.readouterr().out


def test_simulate_without_picture(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "--frames", "1", "--out", ""]) == 0
    text = capsys.readouterr().out
    assert "frames delivered : 1" in text
    assert "picture" not in text
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["simulate", "--frames", "0"], ["simulate", "--axes", "3"], []])
def test_bad_arguments_exit(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2


def test_excitation():
    a = cli.excitation(np.arange(1000), 1e-3, 2)
    assert a.shape == (1000, 2) and a.dtype == np.float32
    assert np.abs(a).max() <= 0.5 + 1e-6
    assert a[0, 0] == 0.0 and a[0, 1] == pytest.approx(0.5)
    assert cli.excitation(5, 1e-3, 1).shape == (1,)
