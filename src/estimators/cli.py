"""blur-env: the tip-tilt mirror simulator and the paper's experiments.

  blur-env compare                  the paper's Sec. IX-C: MBE1, MBE2, IBE on 5 seeds (Fig. 9-11)
  blur-env sweep NAME [--quick]     stray-far, stray-overlap, noise, mismatch or stray-motion; joblib or --scheduler
  blur-env control                  closed-loop pointing: LQR on IBE/EKF/MBE1, the oracle, a camera loop
  blur-env analyze                  the loops' sensitivities, disturbance rejection and margins
  blur-env train --steps 40000      PPO on the moment EKF's fast-rate state; control --policy evaluates it
  blur-env simulate                 one episode, its frames as a picture
  blur-env record --out run.npz     a recording from the simulator, truth included
  blur-env estimate run.npz --out est.npz [--model model.toml]
  blur-env identify run.npz --out model.toml   the plant and kernel from a recording's streaks
  blur-env tones run.npz --out tones.json     the disturbance's tones, their frequencies and amplitudes
  blur-env config [--out rig.toml]  the setup as a TOML config to edit

Every command that builds a world takes --config FILE.toml (docs/config.md).

Outputs, one rule for every command:
  compare, sweep, control, analyze, train and simulate write their results into the directory
  --out DIR (default ./COMMAND; sweep: ./sweep-NAME), made with its parents. --out ''
  writes nothing (train needs a directory). DIR/manifest.json is written last: the
  files with their sizes and sha256, the command line and the blur-env version; a
  directory without it, or whose files differ from it, is a cut run.
  record, estimate and identify write --out FILE (and estimate its --figure), config
  prints to stdout unless --out FILE; parent directories are made.
  Every command ends with "wrote PATH, ..." (on stderr with --json: stdout is the JSON).
  Files are written atomically. A target that exists and is not a regular file (a FIFO,
  a device, a directory, also behind a symlink), an output that is one of the inputs
  (the recording, --config, --model, --policy) or another output: exit 2 before the run.

Exit status: 0; 2 for bad arguments or files, before anything runs (also when a Dask
scheduler goes away mid-run: nothing is written then); 1 when the run fails or a file
cannot be written after it; 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable

__all__ = ["build_parser", "main", "subparsers"]

# The registries' names and defaults, written down once here so that building the parser
# (and --help) imports none of the modules that define them (the estimators, the
# simulator, SciPy, matplotlib, torch); tests/estimators/test_cli_help.py holds them equal
# to the real ones.
COMPARED = ("mbe1", "mbe2", "ibe_prior", "ibe_post", "ibe_plain")  # experiments.comparison.COMPARED
ESTIMATORS = ("mbe1", "mbe2", "ibe", "ibe_plain", "ibe_frame")  # experiments.runner.ESTIMATORS
SWEEPS = ("stray-far", "stray-overlap", "noise", "mismatch", "stray-motion")  # experiments.sweeps.SWEEPS
SWEEP_ESTIMATORS = ("mbe1", "mbe2", "ibe", "ibe_plain", "ibe_frame", "ibe_fixed", "ibe_id")  # experiments.sweeps
QUICK_FRAMES = 12  # experiments.sweeps.QUICK_FRAMES
SCENARIOS = ("none", "vibration", "drift", "band_limited")  # experiments.scenarios.SCENARIOS
CONTROLLERS = ("zero", "oracle_lqr", "ibe_lqr", "ekf_lqr", "mbe1_lqr", "frame_rate", "ibe_lqr_d", "ekf_lqr_d",
               "integrator", "ekf_classical")  # experiments.closed_loop.CONTROLLERS
ANALYZED = tuple(c for c in CONTROLLERS if c != "zero")  # the loops analyze takes (zero has none)
ALGOS = ("ppo", "sac")  # experiments.training
TRAIN_ESTIMATORS = ("ibe", "ekf", "mbe1")
DEFAULT_STEPS = 40_000
DEFAULT_EVAL_EVERY = 10_000
DEFAULT_N_ENVS = 16
DEFAULT_CONTROL_STEPS = 10
DEFAULT_ESTIMATOR = "ekf"
VIDEO_SUFFIXES = (".gif", ".mp4")  # experiments.video.VIDEO_SUFFIXES
SIMULATE_MAX_FRAMES = 10_000  # blur_env.cli.MAX_FRAMES
PICTURE = "simulate.png"  # blur_env.cli.PICTURE
MAX_RECORDING_MIB = 128  # estimators.recording.archive.MAX_RECORDING_BYTES / 2**20
RECORD_EXCITATIONS = ("env", "identification")  # record --excitation

# The files each results directory gets (besides manifest.json), checked before the run:
# none may exist as something other than a regular file. The test of each command holds
# them equal to what it writes.
OUTPUT_NAMES = {
    "compare": ("results.json", "fig9_output.png", "fig10_cost.png", "fig11_errors.png"),
    "sweep": ("results.csv", "config.json", "sweep_{name}.png"),
    "control": ("results.json", "control.png"),
    "analyze": ("results.json", "analyze.png"),
    "train": ("model.zip", "vecnormalize.pkl", "config.json"),  # and the directory tb/
}
POLICY_FILES = ("model.zip", "vecnormalize.pkl", "config.json")  # what control --policy reads

MAX_SEEDS = 10_000
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
MAX_FRAMES = 10_000


def _version() -> str:
    """The installed package's version (its metadata), else the source's."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("blur-env")
    except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
        from blur_env import __version__

        return __version__


def _count(minimum: int, maximum: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in ``minimum .. maximum`` (argparse names the option on
    error). The same as ``blur_env.cli._count``, which this module does not import."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {value}")
        return value

    return parse


def _names(choices, aliases: dict | None = None) -> Callable[[str], list[str]]:
    """An argparse type: a comma-separated list of names, each one of ``choices`` (or an
    alias for several)."""
    aliases = aliases or {}

    def parse(text: str) -> list[str]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in choices and n not in aliases]
        if bad or not names:
            known = ", ".join([*choices, *aliases])
            raise argparse.ArgumentTypeError(f"must be a comma-separated list of {known}, got {text!r}")
        out = [m for n in names for m in aliases.get(n, [n])]
        return list(dict.fromkeys(out))

    return parse


# checks before the run ---------------------------------------------------------------------
def _check_input(parser: argparse.ArgumentParser, option: str, path: str | None, directory: bool = False,
                 must_exist: bool = True) -> None:
    """An input file (or directory) exists and is one: a FIFO would block its reader.
    ``must_exist=False``: a missing file is left to its reader's own message."""
    if path is None:
        return
    from blur_env.files import existing_kind

    kind = existing_kind(path)
    if must_exist and kind is None and not os.path.exists(path):
        parser.error(f"{option} {path!r} does not exist")
    if directory and kind == "a directory":
        return
    if kind is not None:
        parser.error(f"{option} {path!r} is {kind}, not a file")


def _inputs(args: argparse.Namespace) -> list[tuple[str, str]]:
    """The files a command reads, as ``(option, path)``: outputs must be none of them."""
    inputs = []
    if getattr(args, "config", None):
        inputs.append(("--config", args.config))
    if getattr(args, "file", None):
        inputs.append(("the recording", args.file))
    if getattr(args, "model", None):
        inputs.append(("--model", args.model))
    policy = getattr(args, "policy", None)
    if policy:
        folder = policy if os.path.isdir(policy) else os.path.dirname(policy) or "."
        inputs += [("--policy", policy), ("--policy's directory", folder)]
        inputs += [("--policy", os.path.join(folder, name)) for name in POLICY_FILES]
    return inputs


def _results_dir(parser: argparse.ArgumentParser, args: argparse.Namespace, names: tuple[str, ...]) -> str | None:
    """``--out DIR`` checked before the run (exit 2): a directory that is or can be made,
    none of its ``names`` or its manifest a non-regular file, an input or another output.
    Returns ``args.out`` (None for ``''``)."""
    from blur_env.cli import check_distinct, check_out_dir

    if check_out_dir(parser, "--out", args.out, names) is None:
        return None
    outputs = [("--out", args.out)] + [(f"--out's {n}", os.path.join(args.out, n)) for n in (*names, "manifest.json")]
    check_distinct(parser, outputs, _inputs(args))
    return args.out


def _setup(parser: argparse.ArgumentParser, args: argparse.Namespace, default_frames: int | None = None) -> dict:
    """The world: ``--config`` (or the paper's setup), ``--frames`` and ``--axes`` applied."""
    from blur_env.config import ConfigError, load_config

    from .experiments.episode import paper_setup

    if getattr(args, "config", None):
        _check_input(parser, "--config", args.config)
        try:
            kwargs = load_config(args.config)
        except ConfigError as exc:
            parser.error(f"--config: {exc}")
        if getattr(args, "axes", None) is not None and args.axes != kwargs.get("axes", 1):
            parser.error(f"--axes {args.axes} contradicts the config's env.axes = {kwargs.get('axes', 1)}")
    else:
        kwargs = paper_setup(axes=getattr(args, "axes", None) or 1)
    frames = getattr(args, "frames", None)  # analyze has no --frames
    frames = frames if frames is not None else default_frames
    if frames is not None:
        kwargs["max_frames"] = frames
    return kwargs


def _model_of(kwargs: dict) -> tuple:
    """The world's ``(plants, timing, camera, axes)``, its defaults filled in (the env's own
    :func:`blur_env.model.resolve_model`, without building an env)."""
    from blur_env.model import resolve_model

    return resolve_model(kwargs.get("plant"), kwargs.get("timing"), kwargs.get("camera"), kwargs.get("axes", 1))


def _check_world(parser: argparse.ArgumentParser, kwargs: dict, moved: bool = False) -> None:
    """Before the run: the estimators can use the world's model (a plant whose exposed
    outputs do not depend on its state, ``C = 0``, cannot be estimated), and with ``moved``
    the inputs move the mirror (with ``B = 0`` every episode starts at rest, where the
    estimators' initial guess is, so eq. 33's normalized error is undefined)."""
    from .core.base import check_estimable

    plants, timing, _, _ = _model_of(kwargs)
    try:
        check_estimable(plants, timing)
    except ValueError as exc:
        parser.error(f"the world's model: {exc}")
    if moved and not any(p.B.any() for p in plants):
        parser.error("the world's plant has B = 0: the inputs never move the mirror, every episode starts at rest "
                     "where the estimators' guess is, and eq. 33 normalizes by that guess's (zero) error")


def _make_parent(path: str) -> None:
    """Make the directory a file goes into, with its parents: the directory of what ``path``
    resolves to (a dangling symlink's target is the file written)."""
    from blur_env.files import resolved

    os.makedirs(os.path.dirname(resolved(path)), exist_ok=True)


def _seeds(args) -> list[int]:
    return list(range(args.seed, args.seed + args.seeds))


def _json(data) -> str:
    return json.dumps(data, indent=2, default=_plain)


def _plain(v):
    import numpy as np

    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def _report(args) -> object:
    """Where the summary and "wrote ..." go: stderr with ``--json`` (stdout is the JSON)."""
    return sys.stderr if getattr(args, "json", False) else sys.stdout


def _write_fail(command: str, what: str, exc: OSError) -> int:
    print(f"blur-env {command}: cannot write {what}: {exc.strerror or exc}", file=sys.stderr)
    return 1


def _run_failed(command: str, args, exc: Exception) -> int:
    """The exit status of a run that raised ``exc``: 2 when the scheduler went away (a
    clear message, nothing written), 1 when it could not be reached or the run failed."""
    from .experiments.parallel import SchedulerLost

    if isinstance(exc, SchedulerLost):
        print(f"blur-env {command}: {exc}; nothing was written", file=sys.stderr)
        return 2
    if isinstance(exc, OSError):  # the scheduler cannot be reached
        print(f"blur-env {command}: --scheduler {args.scheduler!r}: {exc}", file=sys.stderr)
        return 1
    print(f"blur-env {command}: {exc}", file=sys.stderr)
    return 1


def _write_results(command: str, args, texts: dict, figures) -> int:
    """Write ``texts`` (file name -> text) into ``--out`` (made if missing, its old
    manifest removed first), then the figures ``figures(out) -> paths`` when matplotlib is
    there, then the manifest; say what was written. Returns the exit status."""
    from blur_env.cli import finish_outputs
    from blur_env.files import atomic_write_text, start_results

    from .experiments.figures import have_matplotlib

    out = args.out
    try:
        start_results(out)
        written = []
        for name, text in texts.items():
            atomic_write_text(os.path.join(out, name), text)
            written.append(os.path.join(out, name))
        if have_matplotlib():
            written += figures(out)
        else:
            print(f"blur-env {command}: no figures: matplotlib is missing (pip install 'blur-env[plot]')",
                  file=sys.stderr)
        finish_outputs(out, written, args.command_line, _report(args))
    except OSError as exc:
        return _write_fail(command, f"into {out!r}", exc)
    return 0


def _nothing_written(args) -> int:
    print("wrote nothing (--out '')", file=_report(args))
    return 0


# compare -----------------------------------------------------------------------------------
def _compare(args, parser) -> int:
    kwargs = _setup(parser, args)
    _check_world(parser, kwargs, moved=True)
    out = _results_dir(parser, args, OUTPUT_NAMES["compare"])
    from .experiments.comparison import compare, compare_table
    from .experiments.figures import compare_figures

    t0 = time.perf_counter()
    try:
        comparison = compare(kwargs, _seeds(args), args.estimators, progress=not args.no_progress)
    except ValueError as exc:
        print(f"blur-env compare: {exc}", file=sys.stderr)
        return 1
    results = comparison.results
    results["config"]["seconds"] = round(time.perf_counter() - t0, 3)
    print(compare_table(results, per_frame=not args.brief), file=_report(args))
    if args.json:
        print(_json(results))
    if out is None:
        return _nothing_written(args)
    return _write_results("compare", args, {"results.json": _json(results) + "\n"},
                          lambda d: compare_figures(comparison, d))


# sweep, control ----------------------------------------------------------------------------
def _schemes() -> list[str]:
    """The schemes of a remote Dask scheduler's address: distributed's, less inproc."""
    try:
        from distributed.comm.registry import backends
    except ImportError:  # pragma: no cover - checked before
        return ["tcp", "tls"]
    return sorted(set(backends) - {"inproc"})


def _check_scheduler(parser: argparse.ArgumentParser, address: str | None) -> None:
    """``--scheduler``: Dask installed and the address of a remote scheduler, refused
    before the run otherwise (exit 2) with the schemes accepted."""
    if address is None:
        return
    try:
        from distributed.comm import parse_address, parse_host_port
    except ImportError:
        parser.error("--scheduler needs Dask: pip install 'blur-env[dask]' (or leave it out to run on joblib)")
    schemes = _schemes()
    accepted = f"a scheduler address such as tcp://HOST:8786 (schemes: {', '.join(schemes)})"
    try:
        scheme, location = parse_address(address)
    except (ValueError, TypeError) as exc:
        parser.error(f"--scheduler {address!r} is not {accepted}: {exc}")
    if scheme == "inproc":
        parser.error(f"--scheduler {address!r}: inproc:// names a scheduler inside one Python process, and blur-env "
                     f"starts none; give {accepted}")
    if scheme not in schemes:
        hint = " (http:// is the dashboard's address, not the scheduler's)" if scheme in ("http", "https") else ""
        parser.error(f"--scheduler {address!r}: unknown scheme {scheme + '://'!r}{hint}; give {accepted}")
    try:
        host, port = parse_host_port(location)
    except (ValueError, TypeError) as exc:
        parser.error(f"--scheduler {address!r} is not {accepted}: {exc}")
    if not host or not 0 < int(port) < 65536:
        parser.error(f"--scheduler {address!r}: needs a host and a port in 1 .. 65535, as in {accepted}")


def _sweep(args, parser) -> int:
    _check_scheduler(parser, args.scheduler)
    if args.out is None:
        args.out = f"sweep-{args.name}"
    kwargs = _setup(parser, args, QUICK_FRAMES if args.quick and args.frames is None and not args.config else None)
    _check_world(parser, kwargs, moved=True)
    from .experiments.sweeps import check_sweep

    try:  # the estimators the sweep runs, and a world the mismatch sweep can move
        check_sweep(args.name, kwargs, args.estimators)
    except ValueError as exc:
        parser.error(str(exc))
    names = tuple(n.format(name=args.name) for n in OUTPUT_NAMES["sweep"])
    out = _results_dir(parser, args, names)
    from .experiments.figures import sweep_figure
    from .experiments.parallel import SchedulerLost
    from .experiments.sweeps import sweep, sweep_table

    try:
        result = sweep(
            args.name, kwargs, _seeds(args), quick=args.quick, estimators=args.estimators,
            n_jobs=args.jobs, scheduler=args.scheduler, progress=not args.no_progress,
        )
    except (OSError, ValueError, SchedulerLost) as exc:
        return _run_failed("sweep", args, exc)
    print(sweep_table(result), file=_report(args))
    if args.json:
        print(_json({"config": result.config, "rows": result.rows}))
    if out is None:
        return _nothing_written(args)
    return _write_results("sweep", args, {"results.csv": result.csv(), "config.json": _json(result.config) + "\n"},
                          lambda d: [sweep_figure(result, d)])


def _check_policy(parser: argparse.ArgumentParser, policy: str | None) -> None:
    """``--policy``: a ``blur-env train`` directory (or its model.zip), before the run."""
    if policy is None:
        return
    _check_input(parser, "--policy", policy, directory=True)
    folder = policy if os.path.isdir(policy) else os.path.dirname(policy) or "."
    for name in POLICY_FILES:
        if not os.path.isfile(os.path.join(folder, name)):
            parser.error(f"--policy {policy!r} is not a blur-env train directory: {name} is missing in {folder!r}")


def _control(args, parser) -> int:
    _check_scheduler(parser, args.scheduler)
    _check_policy(parser, args.policy)
    kwargs = {} if not args.config else _setup(parser, args)
    if kwargs:
        _check_world(parser, kwargs)
    if args.frames is not None:
        kwargs["max_frames"] = args.frames
    out = _results_dir(parser, args, OUTPUT_NAMES["control"])
    from .experiments.closed_loop import control_benchmark, control_table
    from .experiments.figures import control_figure
    from .experiments.parallel import SchedulerLost

    try:
        result = control_benchmark(args.scenarios, args.controllers, _seeds(args), kwargs, n_jobs=args.jobs,
                                   scheduler=args.scheduler, progress=not args.no_progress, policy=args.policy)
    except (OSError, ValueError, SchedulerLost) as exc:
        return _run_failed("control", args, exc)
    print(control_table(result), file=_report(args))
    if args.json:
        print(_json(result))
    if out is None:
        return _nothing_written(args)
    return _write_results("control", args, {"results.json": _json(result) + "\n"},
                          lambda d: [control_figure(result, d)])


# analyze -----------------------------------------------------------------------------------
def _analyze(args, parser) -> int:
    kwargs = {} if not args.config else _setup(parser, args)
    if kwargs:
        _check_world(parser, kwargs)
    axes = _model_of(kwargs)[3] if kwargs else 1
    if args.axis >= axes:
        parser.error(f"--axis {args.axis}: the world has {axes} axis(es), so --axis must be below {axes}")
    out = _results_dir(parser, args, OUTPUT_NAMES["analyze"])
    import gymnasium as gym
    import numpy as np

    import blur_env  # noqa: F401  (registers the tasks)

    from .control.analysis import analysis_figure, loop_analysis, measured_curve
    from .experiments.closed_loop import make_policy
    from .experiments.scenarios import MODELS, SCENARIOS

    t0 = time.perf_counter()
    analyses, refused = [], {}
    try:
        env = gym.make("TipTiltMirror-v0", **{**kwargs, "disturbance": SCENARIOS[args.scenario]})
    except ValueError as exc:
        return _run_failed("analyze", args, exc)
    for name in args.controllers:
        # a loop without a linear model (an estimator whose model the centroid does not
        # detect) or a design that misses its margins is reported, not fatal to the others
        try:
            analyses.append(loop_analysis(env, make_policy(name, env, MODELS[args.scenario]), axis=args.axis))
        except ValueError as exc:
            refused[name] = str(exc)
    model = MODELS[args.scenario]
    tones = tuple(model.frequencies) if model is not None else ()
    measured = _measure_refused(args, kwargs, refused, tones, measured_curve, make_policy, MODELS[args.scenario])
    if not analyses and not measured:
        print(f"blur-env analyze: no loop could be analyzed: {refused}", file=sys.stderr)
        return 1
    result = {
        "config": {"scenario": args.scenario, "disturbance": repr(SCENARIOS[args.scenario]),
                   "disturbance_model": repr(model), "axis": args.axis, "controllers": list(args.controllers),
                   "seconds": round(time.perf_counter() - t0, 3)},
        "loops": {a.name: a.to_dict() for a in analyses},
        "not_analyzed": refused,
        "measured": {m.name: m.to_dict() for m in measured},
    }
    report = _report(args)
    print(f"{'loop':15s}{'GM dB':>8s}{'PM deg':>8s}{'delay s':>9s}{'|S| min':>9s}{'|S| max':>9s}  stable, model",
          file=report)

    def fmt(v, spec):
        return "inf" if v is None else format(v, spec)

    for a in analyses:
        m = a.margins.to_dict()
        print(f"{a.name:15s}{fmt(m['gain_margin_db'], '.1f'):>8s}{fmt(m['phase_margin_deg'], '.0f'):>8s}"
              f"{fmt(m['delay_margin_s'], '.3f'):>9s}{a.rejection.min():>9.3f}{a.rejection.max():>9.2f}  "
              f"{a.stable}, {'exact' if a.exact else 'linearized'}", file=report)
    for m in measured:
        r = m.rejection[np.isfinite(m.rejection)]
        lo, hi = (f"{r.min():>9.3f}", f"{r.max():>9.2f}") if r.size else (f"{'-':>9s}", f"{'-':>9s}")
        left = f", left the sensor at {int(np.sum(m.left))} tone(s)" if np.any(m.left) else ""
        print(f"{m.name:15s}{'-':>8s}{'-':>8s}{'-':>9s}{lo}{hi}  measured in the env at {m.frequencies_hz.size} "
              f"tones{left} (no linear model)", file=report)
    for name, why in refused.items():
        print(f"{name:15s}not analyzed: {why}", file=report)
    if args.json:
        print(_json(result))
    if out is None:
        return _nothing_written(args)
    title = f"disturbance rejection at the fast rate, scenario {args.scenario}, axis {args.axis}"
    return _write_results("analyze", args, {"results.json": _json(result) + "\n"},
                          lambda d: [analysis_figure(analyses, os.path.join(d, "analyze.png"), tones_hz=tones,
                                                     title=title, measured=measured,
                                                     nyquist_hz=0.5 / env.unwrapped.timing.frame_period)])


def _measure_refused(args, kwargs, refused: dict, tones: tuple, measured_curve, make_policy, model) -> list:
    """The loops analyze could not model, measured in the env tone by tone (``--measure K``:
    ``K`` log-spaced tones from 0.5 to 50 Hz and the scenario's own tones)."""
    import numpy as np

    if not refused or args.measure == 0:
        return []
    freqs = np.unique(np.round(np.concatenate([np.geomspace(0.5, 50.0, args.measure), tones]), 6))
    measured = []
    for name in refused:
        try:
            measured.append(measured_curve(kwargs, lambda env, n=name: make_policy(n, env, model), freqs, name=name))
        except ValueError as exc:
            refused[name] += f"; not measured either: {exc}"
    return measured


# train -------------------------------------------------------------------------------------
TRAIN_SEEDS_NAMES = ("results.json", "learning_curve.png")  # train --seeds K, beside the runs' seed-S/
DEFAULT_EVAL_SEEDS = 10  # experiments.training.DEFAULT_EVAL_SEEDS
STATE_SCENARIOS = ("none", "vibration", "drift")  # experiments.training.STATE_IDS: the registered state ids


def _check_run_dir(parser: argparse.ArgumentParser, out: str, option: str = "--out") -> None:
    """A run directory's files and its TensorBoard directory ``tb/``: none of them something
    else than they must be (exit 2)."""
    from blur_env.cli import check_out_dir
    from blur_env.files import existing_kind

    check_out_dir(parser, option, out, OUTPUT_NAMES["train"])
    tb = existing_kind(os.path.join(out, "tb"))
    if tb not in (None, "a directory"):  # TensorBoard's log directory
        parser.error(f"{option} {out!r}: {os.path.join(out, 'tb')!r} exists and is {tb}, not a directory")


def _check_train(args, parser) -> None:
    """train's arguments that depend on each other, before the run (exit 2)."""
    if not args.out:
        parser.error("--out '': train needs a directory for its agent (model.zip, vecnormalize.pkl, config.json)")
    if args.defaults:
        if args.scenario not in STATE_SCENARIOS:
            parser.error(f"--defaults trains on a registered state id; --scenario {args.scenario!r} has none "
                         f"(those with one: {', '.join(STATE_SCENARIOS)})")
        for option, value, default in (("--estimator", args.estimator, DEFAULT_ESTIMATOR),
                                       ("--control-steps", args.control_steps, DEFAULT_CONTROL_STEPS)):
            if value is not None and value != default:
                parser.error(f"--defaults trains on the registered state id (the moment EKF, {DEFAULT_CONTROL_STEPS} "
                             f"fast steps per action): {option} {value} contradicts it")
    if args.seeds is None:
        for option, value in (("--eval-seeds", args.eval_seeds), ("--jobs", args.jobs)):
            if value is not None:
                parser.error(f"{option} needs --seeds K (the held-out evaluation of K training seeds)")
        return
    if args.eval_every == 0:
        parser.error("--eval-every 0 with --seeds: the learning curve needs evaluations (>= 1 agent step apart)")
    if args.frames < 2:
        parser.error(f"--frames {args.frames} with --seeds: the tuned frame_rate baseline's design needs >= 2 frames")
    if args.seed + args.seeds - 1 + (args.n_envs or DEFAULT_N_ENVS) > 1000:
        parser.error(f"--seed {args.seed} --seeds {args.seeds}: the training envs' seeds must stay below 1000, "
                     "apart from the evaluation seeds")


def _start_training(args, parser) -> int | None:
    """Refuse a missing stable-baselines3 (exit 2), then open ``--out``; the exit status of a
    failed open, else None."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        parser.error("train needs stable-baselines3: pip install 'blur-env[rl]' (with the CPU build of torch)")
    from blur_env.files import start_results

    try:
        start_results(args.out)
    except OSError as exc:
        return _write_fail("train", repr(args.out), exc)
    return None


def _train(args, parser) -> int:
    _check_train(args, parser)
    if args.seeds is not None:
        return _train_seeds(args, parser)
    _results_dir(parser, args, OUTPUT_NAMES["train"])
    _check_run_dir(parser, args.out)
    failed = _start_training(args, parser)
    if failed is not None:
        return failed
    from blur_env.cli import finish_outputs

    from .experiments.training import train

    config = train(args.algo, args.steps, args.out, scenario=args.scenario,
                   estimator=args.estimator or DEFAULT_ESTIMATOR, n_envs=args.n_envs,
                   control_steps=args.control_steps or DEFAULT_CONTROL_STEPS, seed=args.seed,
                   progress=not args.no_progress, max_frames=args.frames, eval_every=args.eval_every,
                   defaults=args.defaults)
    print(f"trained {args.algo} for {args.steps} agent steps in {config['seconds']:.1f} s ({config['fps']:.0f} "
          f"steps/s) on {args.scenario} through {args.estimator}")
    if config.get("evaluations"):
        best = max(r for _, r in config["evaluations"])
        print(f"kept the agent of step {config['kept_step']} (mean return {best:.4g} over "
              f"{len(config['evaluations'])} evaluations, {config['eval_seconds']:.1f} s)")
    print(f"evaluate it: blur-env control --scenarios {args.scenario} --policy {args.out}")
    names = [*OUTPUT_NAMES["train"], "tb"]
    written = [os.path.join(args.out, n) for n in names if os.path.exists(os.path.join(args.out, n))]
    try:
        finish_outputs(args.out, written, args.command_line)
    except OSError as exc:
        return _write_fail("train", f"into {args.out!r}", exc)
    return 0


def _train_seeds(args, parser) -> int:
    """``train --seeds K``: K runs in ``--out``/seed-S, scored on held-out seeds beside the
    baselines; results.json, learning_curve.png and the manifest."""
    _results_dir(parser, args, TRAIN_SEEDS_NAMES)
    seeds = list(range(args.seed, args.seed + args.seeds))
    for s in seeds:
        _check_run_dir(parser, os.path.join(args.out, f"seed-{s}"), f"--out's seed-{s}")
    failed = _start_training(args, parser)
    if failed is not None:
        return failed
    from blur_env.cli import finish_outputs
    from blur_env.files import atomic_write_text

    from .experiments.figures import have_matplotlib
    from .experiments.training import learning_curve_figure, train_seeds, train_table

    try:
        result = train_seeds(args.algo, args.steps, args.out, seeds=seeds,
                             eval_seeds=DEFAULT_EVAL_SEEDS if args.eval_seeds is None else args.eval_seeds,
                             scenario=args.scenario, estimator=args.estimator or DEFAULT_ESTIMATOR,
                             n_envs=args.n_envs, control_steps=args.control_steps or DEFAULT_CONTROL_STEPS,
                             max_frames=args.frames, eval_every=args.eval_every, defaults=args.defaults,
                             n_jobs=args.jobs or 1, progress=not args.no_progress)
    except ValueError as exc:
        return _run_failed("train", args, exc)
    print(train_table(result))
    written = [os.path.join(args.out, f"seed-{s}") for s in seeds]
    try:
        path = os.path.join(args.out, TRAIN_SEEDS_NAMES[0])
        atomic_write_text(path, _json(result) + "\n")
        written.insert(0, path)
        if have_matplotlib():
            written.insert(1, learning_curve_figure(result, os.path.join(args.out, TRAIN_SEEDS_NAMES[1])))
        else:
            print("blur-env train: no figure: matplotlib is missing (pip install 'blur-env[plot]')", file=sys.stderr)
        finish_outputs(args.out, written, args.command_line)
    except OSError as exc:
        return _write_fail("train", f"into {args.out!r}", exc)
    return 0


# record, estimate, config ------------------------------------------------------------------
def _out_file(parser, args, option: str, path: str, suffixes: tuple[str, ...], others=()) -> None:
    """A file output checked before the run (exit 2): its suffix, its target, not an input
    nor one of the ``others`` outputs (``(option, path)`` pairs)."""
    from blur_env.cli import check_distinct, check_out_file

    check_out_file(parser, option, path, suffixes)
    check_distinct(parser, [*others, (option, path)], _inputs(args))


def _recording_bytes(kwargs: dict) -> int:
    """The arrays of ``record``'s recording of the world ``kwargs``, as float64, in bytes:
    what ``estimate --max-mib`` counts (frames J H W, inputs J N axes, truth (J N + 1) axes n)."""
    plants, timing, camera, axes = _model_of(kwargs)
    J, N, (H, W) = kwargs.get("max_frames") or 30, timing.frame_steps, camera.shape
    return 8 * (J * H * W + J * N * axes + (J * N + 1) * axes * plants[0].n)


def _record_actions(parser: argparse.ArgumentParser, args: argparse.Namespace,
                    kwargs: dict) -> tuple[object, dict | None]:
    """``record``'s actions and the options that shaped them: ``(None, None)`` for the env's
    documented excitation, else the identification excitation's
    (:func:`estimators.sysid.identification_excitation` on the world's plant, within the
    actuator's limits ``|u| <= action_scale`` and with the spot's nominal output within
    ``--fraction`` of the sensor's room) as the env's normalized actions
    ``clip(u / action_scale, -1, 1)`` (the limit binds up to rounding: the clip keeps the
    quotient in the env's box), with the effective ``{"lines", "fraction"}`` (defaults
    included); bad values exit 2 here, before the run."""
    if args.excitation != "identification":
        given = [name for name, value in (("--lines", args.lines), ("--fraction", args.fraction)) if value is not None]
        if given:
            verb = "shape" if len(given) > 1 else "shapes"
            parser.error(f"{' and '.join(given)} {verb} the identification input: give --excitation identification")
        return None, None
    if args.fraction is not None and not 0.0 < args.fraction <= 1.0:
        parser.error(f"--fraction must be in (0, 1], got {args.fraction!r}")
    import inspect

    import gymnasium as gym
    import numpy as np

    from blur_env.errors import InvalidValueError

    from .experiments.episode import PAPER_FRAMES
    from .sysid.excitation import identification_excitation

    env = gym.make("TipTiltMirror-v0", **kwargs)
    base = env.unwrapped
    env.close()
    scale = np.broadcast_to(np.asarray(base.action_scale, dtype=float), (base.axes,))
    defaults = inspect.signature(identification_excitation).parameters
    options = {name: defaults[name].default if value is None else value
               for name, value in (("lines", args.lines), ("fraction", args.fraction))}
    try:
        u = identification_excitation(list(base.plants), scale, timing=base.timing, camera=base.camera,
                                      axes=base.axes, frames=base.max_frames or PAPER_FRAMES, **options)
    except InvalidValueError as exc:  # e.g. more lines than the record's harmonics: names the field
        option = {"identification_excitation: lines": "--lines"}.get(exc.field, "--excitation identification")
        parser.error(f"{option}: {exc}")
    return np.clip(u / scale, -1.0, 1.0), options


def _record(args, parser) -> int:
    _out_file(parser, args, "--out", args.out, (".npz",))
    kwargs = _setup(parser, args)
    _check_world(parser, kwargs)
    size = _recording_bytes(kwargs)
    if size > args.max_mib * 2**20:  # estimate would refuse it: say so before the run
        parser.error(f"the recording would hold {size / 2**20:.0f} MiB of arrays, more than --max-mib {args.max_mib}"
                     f" (what estimate reads by default): record fewer --frames, or pass --max-mib "
                     f"{-(-size // 2**20)} here and to estimate")
    actions, options = _record_actions(parser, args, kwargs)
    from .experiments.episode import setup_dict
    from .experiments.logs import record

    try:
        rec = record(kwargs, args.seed, config=setup_dict(kwargs), actions=actions,
                     excitation=None if actions is None else args.excitation, excitation_options=options)
    except ValueError as exc:
        print(f"blur-env record: {exc}", file=sys.stderr)
        return 1
    try:
        _make_parent(args.out)
        rec.save(args.out)
    except OSError as exc:
        return _write_fail("record", repr(args.out), exc)
    print(f"recorded {rec.n_frames} frames of {rec.camera.shape[0]} x {rec.camera.shape[1]} px, "
          f"{rec.inputs.shape[1]} inputs per frame ({args.excitation} excitation), truth included")
    print(f"wrote {args.out}")
    return 0


def _estimate_outputs(args, parser) -> str | None:
    """Check ``estimate``'s inputs and outputs before the run; returns the figure's path
    (None for none)."""
    _check_input(parser, "the recording", args.file, must_exist=False)  # Recording.load names a missing one
    _out_file(parser, args, "--out", args.out, (".npz",))
    figure = args.figure if args.figure is not None else os.path.splitext(args.out)[0] + ".png"
    if figure:
        _out_file(parser, args, "--figure", figure, FIGURE_SUFFIXES, others=[("--out", args.out)])
    return figure or None


def _load_recording(command: str, args):
    """The recording of ``args.file``, or None after saying why (the caller exits 2)."""
    from .recording.archive import Recording, RecordingError

    try:
        return Recording.load(args.file, max_bytes=args.max_mib * 2**20)
    except (RecordingError, ValueError) as exc:  # InvalidInputError too: the file, not the code
        hint = (f" (--max-mib {args.max_mib}: raise it to read a larger recording you trust)"
                if "more than max_bytes" in str(exc) else "")
        print(f"blur-env {command}: {exc}{hint}", file=sys.stderr)
        return None


def _model_file(parser: argparse.ArgumentParser, path: str) -> dict:
    """``--model FILE.toml`` read as a config (exit 2 on a bad file): its plants and camera,
    and its timing where the file gives one (``timing`` None where it has no ``[timing]``)."""
    from blur_env.config import ConfigError, load_config

    _check_input(parser, "--model", path)
    try:
        kwargs = load_config(path)
    except ConfigError as exc:
        parser.error(f"--model: {exc}")
    plants, timing, camera, axes = _model_of(kwargs)
    return {"plants": tuple(plants), "camera": camera, "axes": axes,
            "timing": timing if _has_table(path, "timing") else None}


def _has_table(path: str, name: str) -> bool:
    """Whether the TOML file ``path`` (already read as a config) has the top-level ``name``."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    with open(path, "rb") as f:
        return name in tomllib.load(f)


def _with_model(rec, model: dict, path: str):
    """``rec`` with the model file's plants and camera (its timing is the recording's own:
    a different ``[timing]`` in the file is said and left out), or None after saying why
    they do not fit it (the caller exits 2): another number of axes, another plant order,
    another camera shape, or another output matrix ``C`` (the states' coordinates: the
    estimate would not mean what the recording's states mean)."""
    import dataclasses

    import numpy as np

    from .recording.archive import RecordingError

    if model["axes"] != rec.axes:
        print(f"blur-env estimate: --model {path!r} has env.axes = {model['axes']} but the recording has "
              f"{rec.axes} axis(es)", file=sys.stderr)
        return None
    for a, (mine, theirs) in enumerate(zip(model["plants"], rec.plants)):
        if mine.C.shape == theirs.C.shape and not np.allclose(mine.C, theirs.C, rtol=1e-12, atol=0.0):
            print(f"blur-env estimate: --model {path!r}: axis {a}'s output matrix C = {mine.C.tolist()} is not the "
                  f"recording's {theirs.C.tolist()}: its states are in other coordinates than the recording's "
                  f"(blur-env identify keeps the recording's C)", file=sys.stderr)
            return None
    if model["timing"] is not None and model["timing"] != rec.timing:
        print(f"blur-env estimate: warning: --model {path!r} has [timing] {model['timing']} but the recording's "
              f"frames were taken with {rec.timing}: the recording's timing is used", file=sys.stderr)
    try:
        return dataclasses.replace(rec, plants=model["plants"], camera=model["camera"])
    except (RecordingError, ValueError) as exc:
        print(f"blur-env estimate: --model {path!r} does not fit the recording: {exc}", file=sys.stderr)
        return None


def _estimate(args, parser) -> int:
    figure = _estimate_outputs(args, parser)
    model = _model_file(parser, args.model) if args.model else None
    import numpy as np

    from .experiments.figures import estimate_figure, have_matplotlib
    from .experiments.logs import estimate, save_estimate

    rec = _load_recording("estimate", args)
    if rec is not None and model is not None:
        rec = _with_model(rec, model, args.model)
    if rec is None:
        return 2
    result = estimate(rec, args.estimator, source=args.file)
    written = [args.out]
    try:
        _make_parent(args.out)
        save_estimate(args.out, result)
        if figure and have_matplotlib():
            _make_parent(figure)
            estimate_figure(figure, rec, result)
            written.append(figure)
    except OSError as exc:
        return _write_fail("estimate", f"{exc.filename or args.out!r}", exc)
    skipped = int(np.sum(result["skipped"]))
    on_model = f" with the model of {args.model}" if args.model else ""
    print(f"{args.estimator} on {args.file}{on_model}: {rec.n_frames} frames ({skipped} without an update), "
          f"trajectory of {len(result['trajectory'])} fast steps")
    if "steady_state" in result:
        ss = result["steady_state"]
        print("RMS error against the truth, frames {} .. {}: states ".format(*ss["frames"])
              + ", ".join(f"{v:.4g}" for v in ss["rms"]) + "; output (px) "
              + ", ".join(f"{v:.4g}" for v in ss["rms_output"]))
    print("wrote " + ", ".join(written))
    return 0


def _identifiable(rec, args) -> str | None:
    """Why ``rec``'s model cannot be identified and written (None when it can), checked
    before the fit: its camera as a config (an array of stray light has no TOML), every
    axis's plant as ``--plant`` and ``--lag``'s parametrization takes it (second order,
    resonant, observable; canonical: observable; a lag: a third-order mirror behind a lag)."""
    from blur_env.config import config_to_dict

    from .sysid.model import parametrization

    try:
        config_to_dict(camera=rec.camera)
    except ValueError as exc:
        return f"the recording's camera cannot be written as a model config: {exc}"
    try:
        for a, plant in enumerate(rec.plants):
            parametrization(plant, args.plant, args.lag, f"the recording's plant of axis {a}")
    except ValueError as exc:
        return str(exc)
    return None


def _finite_or_null(data):
    """``data`` with every non-finite float (a repeated pole's std, ``chi2/dof`` without
    degrees of freedom) as None: JSON has no NaN (``json.dumps`` would write a bare ``NaN``)."""
    import numpy as np

    if isinstance(data, dict):
        return {k: _finite_or_null(v) for k, v in data.items()}
    if isinstance(data, (list, tuple, np.ndarray)):
        return [_finite_or_null(v) for v in (data.tolist() if isinstance(data, np.ndarray) else data)]
    if isinstance(data, (float, np.floating)) and not np.isfinite(data):
        return None
    return data


def _identify(args, parser) -> int:
    if args.lag and args.plant != "second_order":
        parser.error(f"--lag identifies the mirror behind a lag (--plant second_order), got --plant {args.plant} "
                     f"(a canonical plant of order 3 holds a lag already)")
    _check_input(parser, "the recording", args.file, must_exist=False)  # Recording.load names a missing one
    _out_file(parser, args, "--out", args.out, (".toml",))
    rec = _load_recording("identify", args)
    if rec is None:
        return 2
    if args.frames is not None and args.frames > rec.n_frames:
        print(f"blur-env identify: --frames {args.frames} is more than the recording's {rec.n_frames} frames",
              file=sys.stderr)
        return 2
    problem = _identifiable(rec, args)
    if problem is not None:
        print(f"blur-env identify: {problem}", file=sys.stderr)
        return 2
    from .sysid import identify

    t0 = time.perf_counter()
    try:
        result = identify(rec, frames=args.frames, kernel=None if args.kernel == "none" else args.kernel,
                          process_noise=args.process_noise, plant=args.plant, lag=args.lag)
    except ValueError as exc:  # the frames decide nothing (a degenerate Fisher information)
        print(f"blur-env identify: {exc}", file=sys.stderr)
        return 1
    seconds = time.perf_counter() - t0
    report = _report(args)
    q = "given" if result.process_noise is None else f"{result.process_noise:.3g} x the IBE's Q"
    print(f"identified from {result.frames} frames of {args.file} in {seconds:.1f} s ({result.iterations} "
          f"iterations{'' if result.converged else ', NOT converged'}; chi2/dof {result.chi2_dof:.4g}, "
          f"process noise {q}):", file=report)
    std = result.std
    for name, value in result.params.items():
        print(f"  {name:<26} {value:.8g} +- {std[name]:.3g}", file=report)
    if result.derived_names:
        print("derived from them:", file=report)
        for name, value in result.derived.items():
            print(f"  {name:<26} {value:.8g} +- {result.derived_std[name]:.3g}", file=report)
    psf = result.psf  # --kernel sampled: the table from the streaks, held in the fit above
    if psf is not None:
        print(f"sampled PSF {psf.table.shape[0]}x{psf.table.shape[1]} (oversampling {psf.oversampling}, "
              f"{result.rounds_kept} round(s) kept): light {psf.flux:.6g} +- {psf.flux_std:.3g} counts/s, "
              f"chi2/dof {psf.chi2:.4g}", file=report)
    if result.problems and not args.force:
        print(f"blur-env identify: the fit is poor ({len(result.problems)} problem(s) above); nothing written "
              f"(--force writes it anyway, the problems in its header)", file=sys.stderr)
        return 1
    try:
        _make_parent(args.out)
        result.to_toml(args.out)
    except ValueError as exc:  # the model has no config (checked before the fit; a kernel that has none)
        print(f"blur-env identify: the model cannot be written as a config: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        return _write_fail("identify", repr(args.out), exc)
    if args.json:  # after the write: stdout's JSON describes a file that exists (valid JSON: NaN as null)
        print(_json(_finite_or_null({
            "names": list(result.names), "params": result.params, "std": std, "cov": result.cov,
            "frames": result.frames, "iterations": result.iterations, "converged": result.converged,
            "cost": result.cost, "chi2_dof": result.chi2_dof, "dof": result.dof,
            "process_noise": result.process_noise, "problems": list(result.problems),
            "parametrization": result.parametrization, "derived": result.derived,
            "derived_std": result.derived_std, "derived_cov": result.derived_cov,
            "psf": None if psf is None else {
                "shape": list(psf.table.shape), "oversampling": psf.oversampling, "flux": psf.flux,
                "flux_std": psf.flux_std, "center": psf.center, "center_std": psf.center_std, "chi2": psf.chi2,
                "rounds_kept": result.rounds_kept},
            "seconds": round(seconds, 3)})))
    print(f"wrote {args.out}", file=report)
    return 0


def _real(accept: Callable[[float], bool], what: str) -> Callable[[str], float]:
    """An argparse type: a number that ``accept`` takes, else "must be ``what``, got TEXT"
    (text that is no number is NaN, which no bound takes; argparse names the option)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


def _finite_positive(value: float) -> bool:
    """``0 < value < inf`` (False for NaN)."""
    return 0 < value < float("inf")


_positive_factor = _real(_finite_positive, "'auto' or a positive number")


def _process_noise_arg(text: str) -> float | None:
    """``--process-noise``: ``auto`` (None: chosen from the data) or a positive factor."""
    return None if text == "auto" else _positive_factor(text)


# tones -------------------------------------------------------------------------------------
#: ``--fmin``/``--fmax``: a finite frequency > 0 in Hz
_positive_hz = _real(_finite_positive, "a frequency > 0 in Hz")
#: ``--false-alarm``: a probability in (0, 1)
_probability = _real(lambda value: 0 < value < 1, "a probability in (0, 1)")


def _tones(args, parser) -> int:
    if args.fmax is not None and not args.fmin < args.fmax:
        parser.error(f"--fmin {args.fmin:g} must be below --fmax {args.fmax:g}")
    _check_input(parser, "the recording", args.file, must_exist=False)  # Recording.load names a missing one
    _out_file(parser, args, "--out", args.out, (".json",))
    if args.figure:
        _out_file(parser, args, "--figure", args.figure, FIGURE_SUFFIXES, others=[("--out", args.out)])
    rec = _load_recording("tones", args)
    if rec is None:
        return 2
    nyquist = 0.5 / rec.timing.tf
    for option, value in (("--fmin", args.fmin), ("--fmax", args.fmax)):
        if value is not None and value >= nyquist:
            print(f"blur-env tones: {option} {value:g} is not below the fast rate's Nyquist frequency {nyquist:g} Hz "
                  f"of {args.file}", file=sys.stderr)
            return 2
    from blur_env.files import atomic_write_bytes

    from .experiments.figures import have_matplotlib
    from .sysid import identify_tones

    t0 = time.perf_counter()
    try:
        result = identify_tones(rec, max_tones=args.max_tones, fmin=args.fmin, fmax=args.fmax,
                                false_alarm=args.false_alarm)
    except ValueError as exc:  # too few usable frames
        print(f"blur-env tones: {exc}", file=sys.stderr)
        return 1
    seconds = time.perf_counter() - t0
    report = _report(args)
    print(f"{result.n_tones} tone(s) in {args.file} ({result.frames_used} of {rec.n_frames} frames used, "
          f"chi2/dof {result.chi2_dof:.4g}, {seconds:.1f} s):", file=report)
    for i, (f, s) in enumerate(zip(result.frequencies, result.frequency_std)):
        amps = ", ".join(f"{a:.4g}" for a in result.amplitudes[i])
        print(f"  {f:.6g} +- {s:.2g} Hz  amplitude {amps} (input units)  false alarm {result.false_alarm[i]:.2g}  "
              f"alias margin {result.alias_margin[i]:.3g}" + (" (the aliases f +- n/Ts fit nearly as well)"
                                                             if result.alias_margin[i] < 10 else ""), file=report)
    print("  bias " + ", ".join(f"{b:.4g} +- {s:.2g}" for b, s in zip(result.bias, result.bias_std))
          + " (input units); centroid residual " + ", ".join(f"{r:.3g}" for r in result.residual_std)
          + " px against the noise " + ", ".join(f"{r:.3g}" for r in result.centroid_noise) + " px", file=report)
    model = result.model()
    data = _finite_or_null({**result.to_dict(), "recording": args.file, "seconds": round(seconds, 3),
                            "model": {"frequencies": list(model.frequencies), "bias": model.bias,
                                      "frequency_std": list(result.frequency_std)},
                            "options": {"max_tones": args.max_tones, "fmin": args.fmin, "fmax": args.fmax,
                                        "false_alarm": args.false_alarm}})
    written = [args.out]
    try:
        _make_parent(args.out)
        atomic_write_bytes(args.out, (_json(data) + "\n").encode())
        if args.figure and have_matplotlib():
            _make_parent(args.figure)
            result.figure(args.figure)
            written.append(args.figure)
    except OSError as exc:
        return _write_fail("tones", f"{exc.filename or args.out!r}", exc)
    if args.json:
        print(_json(data))
    print("wrote " + ", ".join(written), file=report)
    return 0


def _config_command(args, parser) -> int:
    if args.out:
        _out_file(parser, args, "--out", args.out, (".toml",))
    kwargs = _setup(parser, args)
    from blur_env.config import config_to_dict, dumps_toml
    from blur_env.files import atomic_write_text

    text = dumps_toml({"schema": "blur-env-config", "version": 1, **config_to_dict(**kwargs)})
    if not args.out:
        print(text, end="")  # stdout is the config: nothing else goes there
        return 0
    try:
        _make_parent(args.out)
        atomic_write_text(args.out, text)
    except OSError as exc:
        return _write_fail("config", repr(args.out), exc)
    print(f"wrote {args.out}")
    return 0


# simulate ----------------------------------------------------------------------------------
def _simulate_outputs(args, sub) -> str | None:
    """Check ``simulate``'s outputs before the run; returns the picture's format."""
    from blur_env import cli as simulator_cli

    fmt = simulator_cli.check_out(sub, args)
    outputs = []
    if args.out:
        outputs = [("--out", args.out), ("--picture", simulator_cli.picture_path(args)),
                   ("--out's manifest.json", os.path.join(args.out, "manifest.json"))]
    if args.video:
        outputs.append(("--video", args.video))
        simulator_cli.check_out_file(sub, "--video", args.video, VIDEO_SUFFIXES)
        if args.video.lower().endswith(".mp4"):
            try:
                import imageio.v3  # noqa: F401
            except ImportError:
                sub.error("--video: an .mp4 needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg);"
                          " a .gif needs nothing more")
    simulator_cli.check_distinct(sub, outputs, _inputs(args))
    return fmt


def _simulate(args, sub) -> int:
    kwargs = None
    if args.config:
        from blur_env.config import ConfigError, load_config

        _check_input(sub, "--config", args.config)
        try:
            kwargs = load_config(args.config)
        except ConfigError as exc:
            sub.error(f"--config: {exc}")
    fmt = _simulate_outputs(args, sub)
    from blur_env import cli as simulator_cli

    world = simulator_cli.simulate_kwargs(args, kwargs)  # the picture's episode is the video's
    if args.video and world.get("control_steps", 1) != 1:
        sub.error(f"--video draws every fast step's estimate: it needs the config's env.control_steps = 1, "
                  f"got {world['control_steps']}")
    code, written = simulator_cli.run_simulate(args, fmt, kwargs)
    if code != 0:
        return code
    if args.video:
        from .experiments.video import episode_video

        try:
            _make_parent(args.video)
            frames = episode_video(args.video, world, args.seed, args.estimator, start="env")
        except OSError as exc:
            return _write_fail("simulate", repr(args.video), exc)
        except ValueError as exc:
            print(f"blur-env simulate: --video: {exc}", file=sys.stderr)
            return 1
        print(f"video            : {args.video} ({frames} frames; true path red, {args.estimator} cyan)")
        written.append(args.video)
    try:
        simulator_cli.finish_outputs(args.out, written, args.command_line)
    except OSError as exc:
        return _write_fail("simulate", f"into {args.out!r}", exc)
    return 0


# the parser --------------------------------------------------------------------------------
class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written (plain text); every option's help ends with its default,
    unless the help states it already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or not action.option_strings or action.default in (None, argparse.SUPPRESS):
            return text
        if action.default is False and action.nargs == 0:
            return f"{text} (default: off)"
        return f"{text} (default: %(default)s)"


def _sub(sub, name: str, text: str) -> argparse.ArgumentParser:
    """A command's parser: ``text`` is its line in ``blur-env --help`` and its description."""
    return sub.add_parser(name, help=text, description=text, formatter_class=_HelpFormatter)


def _config_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE.toml",
                   help="a hardware config (docs/config.md) (default: the paper's setup)")


def _common(p: argparse.ArgumentParser, frames_help: str) -> None:
    _config_option(p)
    p.add_argument("--frames", type=_count(1, MAX_FRAMES), default=None, help=frames_help)


def _seed_options(p: argparse.ArgumentParser, seeds: int, what: str) -> None:
    p.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=seeds, help=f"{what}, 1 .. {MAX_SEEDS}")
    p.add_argument("--seed", type=_count(0), default=0, help="the first seed, >= 0")


def _axes_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--axes", type=int, choices=(1, 2), default=None,
                   help="1 (the 1 x 1600 row sensor) or 2 (a 128 x 128 camera) (default: the config's, else 1)")


def _parallel_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=_count(1, 4096), default=None,
                   help="joblib workers, at most one per task and per core (default: every core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on a running Dask scheduler, tcp://HOST:PORT or tls://HOST:PORT (pip install "
                        "'blur-env[dask]') (default: none, joblib here)")


def _output_options(p: argparse.ArgumentParser, out: str, what: str) -> None:
    p.add_argument("--out", default=out, metavar="DIR",
                   help=f"results directory, made with its parents: {what} and manifest.json; '' writes nothing")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout (the table on stderr)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_compare(sub) -> None:
    cmp = _sub(sub, "compare", "the paper's comparison (Fig. 9-11): MBE1, MBE2, IBE a priori/a posteriori")
    _common(cmp, f"frames per episode, 1 .. {MAX_FRAMES} (default: the config's, else 30, the paper's J)")
    _seed_options(cmp, 5, "episodes")
    _axes_option(cmp)
    cmp.add_argument("--estimators", type=_names(COMPARED, {"ibe": ["ibe_prior", "ibe_post"]}),
                     default=list(COMPARED),
                     help=f"comma-separated, of {','.join(COMPARED)}; ibe: both IBE estimates (default: all)")
    _output_options(cmp, "compare", "results.json, the figures")
    cmp.add_argument("--brief", action="store_true", help="the steady-state table only")


def _add_sweep(sub) -> None:
    sw = _sub(sub, "sweep", "steady-state errors over stray light (static or changing), noise or a model mismatch, "
                            "many seeds, in parallel")
    sw.add_argument("name", choices=SWEEPS, help="the sweep: " + ", ".join(SWEEPS) + " (stray-motion: light that "
                                                 "drifts, switches or brightens while the camera runs, scored from "
                                                 "frame 6, so at least 7 frames)")
    _common(sw, f"frames per episode, 1 .. {MAX_FRAMES} (default: the config's, else 30; {QUICK_FRAMES} "
                "with --quick)")
    _seed_options(sw, 10, "episodes per value")
    sw.add_argument("--quick", action="store_true", help="a small grid: well under a minute")
    sw.add_argument("--estimators", type=_names(SWEEP_ESTIMATORS), default=None,
                    help=f"comma-separated, of {','.join(SWEEP_ESTIMATORS)}; ibe_fixed: the IBE with nuisance=None, "
                         "ibe_id (mismatch only): the IBE on a model identified from the first frames (default: "
                         "mbe1,mbe2,ibe,ibe_plain; and ibe_frame for noise; ibe,ibe_fixed,ibe_id,mbe2,mbe1 for "
                         "mismatch)")
    _parallel_options(sw)
    sw.add_argument("--out", default=None, metavar="DIR",
                    help="results directory, made with its parents: results.csv, config.json, the figure and "
                         "manifest.json; '' writes nothing (default: sweep-NAME)")
    sw.add_argument("--json", action="store_true", help="print the rows as JSON on stdout (the table on stderr)")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_control(sub) -> None:
    ctl = _sub(sub, "control", "closed-loop pointing per controller and disturbance scenario")
    _common(ctl, f"frames per episode, 1 .. {MAX_FRAMES} (default: the config's, else 30)")
    ctl.add_argument("--scenarios", type=_names(SCENARIOS), default=list(SCENARIOS),
                     help=f"comma-separated, of {','.join(SCENARIOS)} (default: all)")
    ctl.add_argument("--controllers", type=_names(CONTROLLERS), default=list(CONTROLLERS),
                     help=f"comma-separated, of {','.join(CONTROLLERS)} (default: all)")
    _seed_options(ctl, 3, "episodes per pair")
    _parallel_options(ctl)
    ctl.add_argument("--policy", metavar="DIR", default=None,
                     help="a trained agent (blur-env train's --out, or its model.zip) to evaluate beside the others "
                          "(default: none)")
    _output_options(ctl, "control", "results.json, the figure")


def _add_analyze(sub) -> None:
    ana = _sub(sub, "analyze", "the loops' sensitivities, disturbance rejection and margins (python-control)")
    _config_option(ana)
    ana.add_argument("--scenario", choices=SCENARIOS, default="vibration",
                     help="the disturbance whose model the loops get (the tones notched or estimated)")
    ana.add_argument("--controllers", type=_names(ANALYZED), default=list(ANALYZED),
                     help=f"comma-separated, of {','.join(ANALYZED)} (default: all)")
    ana.add_argument("--axis", type=_count(0, 1), default=0, help="the axis analyzed, 0 or 1")
    ana.add_argument("--measure", type=_count(0, 40), default=8, metavar="K",
                     help="a loop without a linear model is measured in the env instead, at K tones from 0.5 to 50 "
                          "Hz and the scenario's own (one tone at a time; 0: not measured; default 8)")
    ana.add_argument("--out", default="analyze", metavar="DIR",
                     help="results directory, made with its parents: results.json, the figure and manifest.json; "
                          "'' writes nothing")
    ana.add_argument("--json", action="store_true", help="print the results as JSON on stdout (the table on stderr)")


def _add_train(sub) -> None:
    trn = _sub(sub, "train", "train a stable-baselines3 agent on an estimator's fast-rate state")
    trn.add_argument("--algo", choices=ALGOS, default="ppo", help="the algorithm: " + ", ".join(ALGOS))
    trn.add_argument("--steps", type=_count(1, 10**9), default=DEFAULT_STEPS,
                     help=f"agent steps (default {DEFAULT_STEPS}: about 20 s on 2 cores)")
    trn.add_argument("--scenario", choices=SCENARIOS, default="vibration",
                     help="the disturbance trained on: " + ", ".join(SCENARIOS))
    trn.add_argument("--estimator", choices=TRAIN_ESTIMATORS, default=None,
                     help=f"the agent's observation (default {DEFAULT_ESTIMATOR}: the moment EKF on 16 envs trains "
                          "3.6x faster than ibe on 4)")
    trn.add_argument("--n-envs", type=_count(1, 256), default=None,
                     help=f"parallel envs, batched (default {DEFAULT_N_ENVS}; 1 with --defaults, SB3's)")
    trn.add_argument("--control-steps", type=_count(1, 400), default=None,
                     help=f"fast steps per agent action (default {DEFAULT_CONTROL_STEPS})")
    trn.add_argument("--seed", type=_count(0), default=0, help="the training seed, >= 0")
    trn.add_argument("--defaults", action="store_true",
                     help="SB3's default hyperparameters (PPO('MlpPolicy', env)) on the scenario's registered state "
                          "id (TipTiltMirror[Vibration|Drift]State-v0), no normalization; default: the tuned ones "
                          "(estimators.experiments.training.algo_settings) with VecNormalize")
    trn.add_argument("--seeds", type=_count(1, 100), default=None, metavar="K",
                     help="train K seeds (--seed .. --seed + K - 1) into --out/seed-S, score each agent and the "
                          "baselines (zero, the tuned frame_rate loop) on held-out seeds, and write results.json "
                          "(mean, IQM, stratified-bootstrap 95%% CIs) and learning_curve.png (default: one run "
                          "into --out)")
    trn.add_argument("--eval-seeds", type=_count(1, 1000), default=None, metavar="N",
                     help=f"with --seeds: held-out episodes per agent, seeds 2000 .. 2000 + N - 1 "
                          f"(default {DEFAULT_EVAL_SEEDS})")
    trn.add_argument("--jobs", type=_count(1, 256), default=None,
                     help="with --seeds: workers for the held-out episodes (default 1)")
    trn.add_argument("--frames", type=_count(1, MAX_FRAMES), default=30, help="frames per training episode")
    trn.add_argument("--out", default="train", metavar="DIR",
                     help="run directory, made with its parents: model.zip, vecnormalize.pkl, config.json, tb/ "
                          "and manifest.json")
    trn.add_argument("--eval-every", type=_count(0, 10**9), default=DEFAULT_EVAL_EVERY,
                     help=f"agent steps between evaluations; the best agent is kept (default {DEFAULT_EVAL_EVERY}; "
                          "0: keep the last)")
    trn.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_simulate(sub) -> None:
    sim = _sub(sub, "simulate", "one episode on defaults under a documented excitation")
    sim.add_argument("--config", metavar="FILE.toml",
                     help="a hardware config (docs/config.md); replaces --axes (default: the paper's setup)")
    # the options of blur_env.cli.add_simulate_arguments, declared here without importing
    # the simulator (test_cli_help holds them equal)
    sim.add_argument("--seed", type=_count(0), default=0, help="episode seed, >= 0 (default 0)")
    sim.add_argument("--frames", type=_count(1, SIMULATE_MAX_FRAMES), default=30,
                     help=f"frames per episode, 1 .. {SIMULATE_MAX_FRAMES} (default 30)")
    sim.add_argument("--axes", type=int, choices=(1, 2), default=1,
                     help="1 (the 1 x 1600 row sensor) or 2 (a 128 x 128 camera) (default 1)")
    sim.add_argument("--out", default="simulate", metavar="DIR",
                     help="results directory, made with its parents: the picture and manifest.json; '' writes "
                          "nothing (default simulate)")
    sim.add_argument("--picture", default=PICTURE, metavar="NAME",
                     help=f"the picture's file name in --out; its suffix picks the format (png, pdf, svg, ...) "
                          f"(default {PICTURE})")
    sim.add_argument("--video", metavar="FILE.gif", default=None,
                     help="also a video at FILE (a path of its own, not inside --out), one video frame per camera "
                          "frame: true path red, estimate cyan (.gif; .mp4 with imageio-ffmpeg) (default: none)")
    sim.add_argument("--estimator", choices=ESTIMATORS, default="ibe", help="the video's estimate")


def _add_files(sub) -> None:
    rec = _sub(sub, "record", "a recording (.npz, docs/recording.md) from the simulator, truth included")
    _common(rec, f"frames, 1 .. {MAX_FRAMES} (default: the config's, else 30)")
    rec.add_argument("--seed", type=_count(0), default=0, help="episode seed, >= 0")
    _axes_option(rec)
    rec.add_argument("--out", required=True, metavar="FILE.npz",
                     help="the recording to write (required; its directory is made)")
    rec.add_argument("--max-mib", type=_count(1, 2**20), default=MAX_RECORDING_MIB, metavar="MIB",
                     help="the largest recording to make, MiB of its arrays as float64, checked before the run: "
                          f"what estimate reads by default (default: {MAX_RECORDING_MIB})")
    rec.add_argument("--excitation", choices=RECORD_EXCITATIONS, default="env",
                     help="the inputs: env, the documented 1 Hz and 7 Hz sines (default); identification, the "
                          "input for blur-env identify (docs/identify.md): a low-crest multisine on the record's "
                          "harmonics around the plant's resonance, within the actuator's limits (|action| <= 1) "
                          "with the spot's nominal path within --fraction of the sensor's room")
    rec.add_argument("--lines", type=_count(1, 1000), default=None,
                     help="--excitation identification: the multisine's sines, on distinct harmonics below the "
                          "Nyquist frequency (default 12)")
    rec.add_argument("--fraction", type=float, default=None,
                     help="--excitation identification: the share of the sensor's room (to the edge, less 3 kernel "
                          "sigmas) the nominal path may use, in (0, 1] (default 0.5; the rest is left for the "
                          "mirror's own motion and the model's error)")

    est = _sub(sub, "estimate", "run an estimator on a recording: the fast-rate trajectory and covariances")
    est.add_argument("file", metavar="RECORDING.npz", help="the recording (docs/recording.md)")
    est.add_argument("--estimator", choices=ESTIMATORS, default="ibe", help="the estimator: " + ", ".join(ESTIMATORS))
    est.add_argument("--out", required=True, metavar="FILE.npz",
                     help="the estimate to write (required; its directory is made)")
    est.add_argument("--figure", default=None, metavar="FILE.png",
                     help="png, pdf or svg; '' for none (default: --out with .png)")
    est.add_argument("--max-mib", type=_count(1, 2**20), default=MAX_RECORDING_MIB, metavar="MIB",
                     help="the largest recording to read, MiB of its arrays as float64, checked before "
                          f"reading (docs/recording.md) (default: {MAX_RECORDING_MIB})")
    est.add_argument("--model", metavar="FILE.toml", default=None,
                     help="a model (blur-env identify's --out, or any config): its plant and camera replace the "
                          "recording's, the recording's timing stays (default: the recording's model)")

    idn = _sub(sub, "identify", "the plant and kernel from a recording's streaks (maximum likelihood, "
                                "docs/identify.md)")
    idn.add_argument("file", metavar="RECORDING.npz", help="the recording (docs/recording.md): its model is the start")
    idn.add_argument("--out", required=True, metavar="FILE.toml",
                     help="the identified model to write, a config (required; its directory is made)")
    idn.add_argument("--frames", type=_count(2, MAX_FRAMES), default=None,
                     help="identify from the first N frames (default: all)")
    idn.add_argument("--plant", choices=("second_order", "canonical"), default="second_order",
                     help="second_order: per axis the natural frequency, damping ratio and DC gain of a second-order "
                          "nominal; canonical: per axis the observable canonical form's 2n coefficients a0..a(n-1), "
                          "b0..b(n-1) of a nominal of any order n, with the natural frequency, damping, pole rates "
                          "and DC gain derived from them (default: second_order)")
    idn.add_argument("--lag", action="store_true",
                     help="the mirror behind a first-order actuator lag p/(s+p): natural frequency, damping, DC gain "
                          "and the lag's rate p (rad/s); the recording's plant must be third order, a mirror behind "
                          "a lag (docs/identify.md); only with --plant second_order")
    idn.add_argument("--kernel", choices=("scale", "sampled", "none"), default="scale",
                     help="scale: the kernel's brightness and width are identified too (factors of the recording's "
                          "kernel); sampled: then a sampled PSF from the streaks, the plant refitted with it "
                          "(written inline in the TOML); none: the kernel is held as recorded")
    idn.add_argument("--process-noise", type=_process_noise_arg, default=None, metavar="auto|Q",
                     help="how tightly consecutive frames are tied: a factor of the IBE's Q per frame period, or "
                          "auto, chosen from the frames by the evidence (about 1e-4 for a calibration without "
                          "disturbance; under a disturbance, e.g. a white one, its own size, where 1e-4 would put "
                          "it down to the plant) (default: auto)")
    idn.add_argument("--force", action="store_true",
                     help="write the model even when the fit is poor (chi2 per degree of freedom far above 1, a "
                          "parameter at its bound or not determined, no convergence): the problems are printed and "
                          "kept in its header; without it a poor fit exits 1 and writes nothing")
    idn.add_argument("--json", action="store_true",
                     help="print the parameters, standard deviations, covariance, chi2/dof and problems as JSON on "
                          "stdout, after the model is written")
    idn.add_argument("--max-mib", type=_count(1, 2**20), default=MAX_RECORDING_MIB, metavar="MIB",
                     help="the largest recording to read, MiB of its arrays as float64, checked before "
                          f"reading (docs/recording.md) (default: {MAX_RECORDING_MIB})")

    ton = _sub(sub, "tones", "the disturbance's tones in a recording: how many, their frequencies with standard "
                             "errors, amplitudes, a bias (docs/identify.md)")
    ton.add_argument("file", metavar="RECORDING.npz", help="the recording (docs/recording.md): its model is assumed")
    ton.add_argument("--out", required=True, metavar="FILE.json",
                     help="the tones found and their disturbance model, JSON (required; its directory is made)")
    ton.add_argument("--figure", default=None, metavar="FILE.png",
                     help="the periodogram, its threshold and the tones found (default: none)")
    ton.add_argument("--max-tones", type=_count(0, 16), default=4, help="the most tones to look for, 0 .. 16")
    ton.add_argument("--fmin", type=_positive_hz, default=1.0, help="the band's lower end, Hz")
    ton.add_argument("--fmax", type=_positive_hz, default=None,
                     help="the band's upper end, Hz, below the fast rate's Nyquist frequency (default: 50 Hz, at "
                          "most 0.45 of the fast rate)")
    ton.add_argument("--false-alarm", type=_probability, default=1e-3,
                     help="the probability that noise alone makes a tone")
    ton.add_argument("--json", action="store_true", help="print the JSON on stdout too, after the file is written")
    ton.add_argument("--max-mib", type=_count(1, 2**20), default=MAX_RECORDING_MIB, metavar="MIB",
                     help="the largest recording to read, MiB of its arrays as float64, checked before "
                          f"reading (docs/recording.md) (default: {MAX_RECORDING_MIB})")

    cfg = _sub(sub, "config", "print (or --out) the setup as a TOML config to edit")
    _common(cfg, f"frames per episode, 1 .. {MAX_FRAMES} (default: the config's, else 30)")
    _axes_option(cfg)
    cfg.add_argument("--out", default="", metavar="FILE.toml",
                     help="the config to write, its directory made (default: print it on stdout)")


class _VersionAction(argparse.Action):
    """``--version``: "blur-env X.Y.Z", the version read only when asked for (reading the
    package metadata costs 40 ms of every start-up otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        parser._print_message(f"blur-env {_version()}\n", sys.stdout)
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The ``blur-env`` parser, built from this module alone (no estimator, simulator or
    plotting module is imported: ``--help`` answers at once)."""
    parser = argparse.ArgumentParser(prog="blur-env", description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--version", action=_VersionAction, help="print blur-env's version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_compare, _add_sweep, _add_control, _add_analyze, _add_train, _add_simulate, _add_files):
        add(sub)
    return parser


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The command name -> subparser map of a :func:`build_parser` parser."""
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def main(argv: list[str] | None = None) -> int:
    """Run ``blur-env``.

    BLAS runs on one thread (the products are small; a sweep's parallelism is its workers).

    Returns:
        The exit status: 0; 1 when the run fails or its files cannot be written; 2 when a
        Dask scheduler went away mid-run; 130 when interrupted (Ctrl-C); 141 when the
        reader of stdout went away (``| head``).

    Raises:
        SystemExit: status 2 on a bad argument, config or recording, or a deleted working
            directory, before anything runs.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = ["blur-env", *argv]
    sub = subparsers(parser)[args.command]
    try:
        os.getcwd()
    except FileNotFoundError:  # every relative path (and the default --out) would fail later
        sub.error("the working directory no longer exists (it was deleted): cd into an existing directory")
    import warnings

    from threadpoolctl import threadpool_limits

    try:
        with threadpool_limits(1), warnings.catch_warnings(), _stopped_by_signals():  # one BLAS thread: 10-50x
            warnings.showwarning = _warning_printer(args.command, warnings.showwarning)  # faster on a busy machine
            return _dispatch(args, sub)
    except KeyboardInterrupt:
        print(f"blur-env {args.command}: interrupted; no partial file was written", file=sys.stderr)
        return 130
    except _Stopped as stop:
        print(f"blur-env {args.command}: stopped by signal {stop.signum}; no partial file was written",
              file=sys.stderr)
        return 128 + stop.signum
    except BrokenPipeError:  # the reader (| head) went away: not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


class _Stopped(BaseException):
    """SIGTERM or SIGHUP: raised in the main thread, so that every ``finally`` runs (an atomic
    write removes its temporary) before the command exits with 128 + the signal's number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def _stopped_by_signals():
    """While a command runs: SIGTERM (``kill``, ``timeout``) and SIGHUP (a closed terminal)
    stop it as Ctrl-C does, leaving no temporary file behind (their default ends the
    process at once). Off the main thread (a test calling ``main``) nothing changes."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise _Stopped(signum)

    names = [s for s in ("SIGTERM", "SIGHUP") if hasattr(signal, s)]
    before = {name: signal.signal(getattr(signal, name), stop) for name in names}
    try:
        yield
    finally:
        for name, handler in before.items():
            signal.signal(getattr(signal, name), handler)


def _warning_printer(command: str, default: Callable) -> Callable:
    """``warnings.showwarning`` for a command: a model that is legal but useless (a
    :class:`blur_env.ModelWarning`: an unstable plant, C = 0, B = 0) is one line on stderr,
    ``blur-env COMMAND: warning: ...``, not Python's file, line and source; other warnings
    as ``default`` shows them."""
    from blur_env.validation import ModelWarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, ModelWarning):
            print(f"blur-env {command}: warning: {message}", file=sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)

    return show


_COMMANDS = {"compare": _compare, "sweep": _sweep, "record": _record, "estimate": _estimate,
             "identify": _identify, "tones": _tones, "config": _config_command, "control": _control,
             "analyze": _analyze, "train": _train, "simulate": _simulate}


def _dispatch(args: argparse.Namespace, sub: argparse.ArgumentParser) -> int:
    return _COMMANDS[args.command](args, sub)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
