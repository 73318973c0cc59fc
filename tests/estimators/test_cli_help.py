"""``blur-env --help``: fast (nothing heavy imported), plain text, every option's help and
default; ``--version``; the names written down in the CLI equal the real registries."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import pytest

from estimators import cli

HEAVY = ("scipy.signal", "estimators.ibe.estimator", "matplotlib", "torch", "stable_baselines3")
# and more than the issue names: nothing of the simulator or the estimators either
NOT_FOR_HELP = (*HEAVY, "blur_env", "gymnasium", "scipy", "numpy", "estimators.experiments", "distributed")


def _installed() -> list[str]:
    """The installed ``blur-env`` script beside this Python (the venv's), else ``-m``."""
    script = os.path.join(os.path.dirname(sys.executable), "blur-env")
    return [script] if os.path.isfile(script) else [sys.executable, "-m", "estimators.cli"]


def test_help_runs_fast_in_a_fresh_process():
    """The issue's bound is 1 s on an idle machine (0.1 s here); 3 s leaves room for a
    loaded one. What makes it fast is held exactly by the next test."""
    best = float("inf")
    for _ in range(3):  # the best of three: a busy machine's hiccups are not the command's
        t0 = time.perf_counter()
        proc = subprocess.run([*_installed(), "--help"], capture_output=True, text=True, timeout=60)
        best = min(best, time.perf_counter() - t0)
        assert proc.returncode == 0 and "compare" in proc.stdout, proc.stderr
    assert best < 3.0, f"blur-env --help took {best:.2f} s"


@pytest.mark.parametrize("argv", [["--help"], ["sweep", "--help"], ["train", "--help"], ["simulate", "--help"],
                                  ["--version"], []])
def test_the_parser_and_its_help_import_nothing_heavy(argv):
    """In a fresh interpreter: building the parser and printing any help leaves every heavy
    module unimported (the robust form of "--help is fast")."""
    code = (
        "import sys, contextlib, io\n"
        "from estimators import cli\n"
        "p = cli.build_parser()\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        "    try:\n"
        f"        p.parse_args({argv!r})\n"
        "    except SystemExit:\n"
        "        pass\n"
        f"print(sorted(m for m in sys.modules if any(m == h or m.startswith(h + '.') for h in {NOT_FOR_HELP!r})))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_version(capsys):
    import blur_env

    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"blur-env {blur_env.__version__}\n" == "blur-env 0.1.0\n"


def test_help_is_plain_text(capsys):
    for argv in (["--help"], *([name, "--help"] for name in cli.subparsers(cli.build_parser()))):
        with pytest.raises(SystemExit):
            cli.main(argv)
        text = capsys.readouterr().out
        assert "``" not in text and ":func:" not in text and ":mod:" not in text and "::" not in text, argv


def _actions():
    for name, sub in cli.subparsers(cli.build_parser()).items():
        for action in sub._actions:
            if not isinstance(action, argparse._HelpAction):
                yield name, sub, action


def test_every_option_has_help_that_states_its_default():
    missing = []
    for name, sub, action in _actions():
        what = f"{name} {'/'.join(action.option_strings) or action.dest}"
        if not action.help:
            missing.append(f"{what}: no help")
            continue
        shown = sub._get_formatter()._expand_help(action)
        if action.option_strings and not action.required and "default" not in shown:
            missing.append(f"{what}: no default in {shown!r}")
        if action.option_strings and action.required and "required" not in shown:
            missing.append(f"{what}: required, and its help does not say so")
    assert missing == []


def test_train_says_what_algo_scenario_and_seed_are(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "the algorithm: ppo, sac (default: ppo)" in text
    assert "(default: vibration)" in text and "the training seed, >= 0 (default: 0)" in text


def test_the_names_written_down_are_the_registries():
    from blur_env import cli as simulator_cli
    from estimators.experiments import closed_loop, comparison, runner, scenarios, sweeps, training, video

    assert cli.COMPARED == tuple(comparison.COMPARED)
    assert cli.ESTIMATORS == tuple(runner.ESTIMATORS)
    assert cli.SWEEPS == tuple(sweeps.SWEEPS)
    assert cli.SWEEP_ESTIMATORS == tuple(sweeps.SWEEP_ESTIMATORS)
    assert cli.QUICK_FRAMES == sweeps.QUICK_FRAMES
    assert cli.SCENARIOS == tuple(scenarios.SCENARIOS) == tuple(scenarios.MODELS)
    assert cli.CONTROLLERS == tuple(closed_loop.CONTROLLERS)
    assert cli.ALGOS == tuple(training.ALGOS)
    assert cli.TRAIN_ESTIMATORS == tuple(training.TRAIN_ESTIMATORS)
    assert (cli.DEFAULT_STEPS, cli.DEFAULT_EVAL_EVERY, cli.DEFAULT_N_ENVS, cli.DEFAULT_CONTROL_STEPS,
            cli.DEFAULT_ESTIMATOR) == (training.DEFAULT_STEPS, training.DEFAULT_EVAL_EVERY, training.DEFAULT_N_ENVS,
                                       training.DEFAULT_CONTROL_STEPS, training.DEFAULT_ESTIMATOR)
    assert cli.VIDEO_SUFFIXES == tuple(video.VIDEO_SUFFIXES)
    assert (cli.SIMULATE_MAX_FRAMES, cli.PICTURE) == (simulator_cli.MAX_FRAMES, simulator_cli.PICTURE)
    from estimators import recording

    assert cli.MAX_RECORDING_MIB * 2**20 == recording.MAX_RECORDING_BYTES


def _options(parser: argparse.ArgumentParser) -> dict:
    return {a.dest: (a.option_strings, a.default, a.choices, a.help, a.metavar) for a in parser._actions}


def test_simulates_options_are_the_simulators():
    """blur-env simulate declares blur_env.cli's options itself (its help must not import
    the simulator): the same options, defaults, choices and help; the same bounds."""
    from blur_env import cli as simulator_cli

    reference = argparse.ArgumentParser()
    simulator_cli.add_simulate_arguments(reference)
    ours = _options(cli.subparsers(cli.build_parser())["simulate"])
    theirs = _options(reference)
    assert {k: ours[k] for k in theirs} == theirs
    sim = cli.subparsers(cli.build_parser())["simulate"]
    for argv in (["--frames", str(simulator_cli.MAX_FRAMES + 1)], ["--seed", "-1"]):
        with pytest.raises(SystemExit):
            sim.parse_args(argv)
        with pytest.raises(SystemExit):
            reference.parse_args(argv)


def test_the_package_imports_its_names_on_first_use():
    """``import estimators`` (which ``import estimators.cli`` runs) loads no estimator; each
    public name is its home's own object once asked for, defined in that home (the module, or
    a module of that sub-package), and only then is its home loaded."""
    code = (
        "import importlib, sys\n"
        "import estimators\n"
        "assert 'blur_env' not in sys.modules and 'estimators.ibe.estimator' not in sys.modules\n"
        "assert not [m for m in sys.modules if m.startswith('estimators.')], sorted(sys.modules)\n"
        "assert set(estimators.__all__) == set(estimators._HOMES) <= set(dir(estimators))\n"
        "from estimators import IBE\n"
        "assert IBE is importlib.import_module('estimators.ibe.estimator').IBE\n"
        "for name, home in estimators._HOMES.items():\n"
        "    value = getattr(estimators, name)\n"
        "    assert value is getattr(importlib.import_module('estimators.' + home), name), name\n"
        "    where = value.__module__\n"
        "    assert where == 'estimators.' + home or where.startswith('estimators.' + home + '.'), (name, where)\n"
        "ns = {}\n"
        "exec('from estimators import *', ns)\n"
        "assert set(estimators.__all__) <= set(ns)\n"
        "try:\n"
        "    estimators.nothing\n"
        "except AttributeError as exc:\n"
        "    assert 'nothing' in str(exc)\n"
        "else:\n"
        "    raise AssertionError('no AttributeError')\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_the_package_names_its_layers_and_their_public_names():
    """The package's docstring names every sub-package (the layers), and the public names
    include the batch of updates and the batched wrapper; every home is a layer below the
    applications (no name of control, experiments or the CLI is imported by the package)."""
    import pkgutil

    import estimators

    layers = {m.name for m in pkgutil.iter_modules(estimators.__path__)}
    assert layers == {"cli", "control", "core", "experiments", "ibe", "moments", "recording", "sysid", "wrappers"}
    missing = [name for name in sorted(layers) if f":mod:`~estimators.{name}`" not in estimators.__doc__]
    assert missing == []
    assert {"update_many", "VectorFastStateObservation", "FastStateObservation", "IBE"} <= set(estimators.__all__)
    homes = {home.split(".")[0] for home in estimators._HOMES.values()}
    assert homes == {"core", "moments", "ibe", "wrappers", "recording", "sysid"}


def test_a_bad_name_list_error_lists_the_aliases_too():
    import argparse

    from estimators.cli import _names

    parse = _names(("mbe1", "ibe_post"), {"ibe": ["ibe_post"]})
    assert parse("ibe,mbe1") == ["ibe_post", "mbe1"]
    with pytest.raises(argparse.ArgumentTypeError, match=r"of mbe1, ibe_post, ibe, got 'foo'"):
        parse("foo")
