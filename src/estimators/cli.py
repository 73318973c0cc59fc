"""The ``blur-env`` command: the simulator and the paper's experiments.

::

    blur-env compare                      # the paper's Sec. IX-C: MBE1, MBE2, IBE on 5 seeds
    blur-env sweep stray-far|stray-overlap|noise [--quick] [--scheduler tcp://host:8786]
    blur-env simulate                     # one episode, its frames as a picture
    blur-env record --out run.npz         # a recording from the simulator
    blur-env estimate run.npz --estimator ibe --out est.npz
    blur-env control                      # closed-loop pointing: LQR on IBE/EKF/MBE1, the oracle, a camera loop
    blur-env train --steps 40000          # PPO on the moment EKF's fast-rate state; control --policy evaluates it

Every subcommand that builds a world takes ``--config FILE.toml`` (docs/config.md). Bad
arguments and unusable files exit with status 2 and a message naming them, before
anything runs; a write that fails after the run exits with 1. Files are written
atomically. This module sits above :mod:`blur_env` and :mod:`estimators`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from blur_env import Timing
from blur_env import cli as simulator_cli
from blur_env.config import ConfigError, config_to_dict, dumps_toml, load_config
from blur_env.files import atomic_write_text

from .experiments.closed_loop import CONTROLLERS, SCENARIOS, control_benchmark, control_table
from .experiments.comparison import COMPARED, compare, compare_table
from .experiments.episode import paper_setup, setup_dict
from .experiments.figures import compare_figures, control_figure, estimate_figure, have_matplotlib, sweep_figure
from .experiments.logs import estimate, record, save_estimate
from .experiments.runner import ESTIMATORS
from .experiments.sweeps import QUICK_FRAMES, SWEEP_ESTIMATORS, SWEEPS, sweep, sweep_table
from .experiments.training import (
    ALGOS,
    DEFAULT_CONTROL_STEPS,
    DEFAULT_ESTIMATOR,
    DEFAULT_EVAL_EVERY,
    DEFAULT_N_ENVS,
    DEFAULT_STEPS,
    TRAIN_ESTIMATORS,
    train,
)
from .experiments.video import VIDEO_SUFFIXES, episode_video
from .recording import Recording, RecordingError

__all__ = ["main"]

MAX_SEEDS = 10_000
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
MAX_FRAMES = 10_000
_count = simulator_cli._count


def _names(choices, aliases: dict | None = None) -> callable:
    """An argparse type: a comma-separated list of names, each one of ``choices`` (or an
    alias for several)."""
    aliases = aliases or {}

    def parse(text: str) -> list[str]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in choices and n not in aliases]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"must be a comma-separated list of {', '.join(choices)}, got {text!r}")
        out = [m for n in names for m in aliases.get(n, [n])]
        return list(dict.fromkeys(out))

    return parse


def _setup(parser: argparse.ArgumentParser, args: argparse.Namespace, default_frames: int | None = None) -> dict:
    """The world: ``--config`` (or the paper's setup), ``--frames`` and ``--axes`` applied."""
    if getattr(args, "config", None):
        try:
            kwargs = load_config(args.config)
        except ConfigError as exc:
            parser.error(f"--config: {exc}")
        if getattr(args, "axes", None) is not None and args.axes != kwargs.get("axes", 1):
            parser.error(f"--axes {args.axes} contradicts the config's env.axes = {kwargs.get('axes', 1)}")
    else:
        kwargs = paper_setup(axes=getattr(args, "axes", None) or 1)
    frames = args.frames if args.frames is not None else default_frames
    if frames is not None:
        kwargs["max_frames"] = frames
    return kwargs


def _writable_folder(parser: argparse.ArgumentParser, option: str, out: str, folder: str) -> None:
    """``folder``, where ``option``'s ``out`` goes, exists as a writable directory (or exit 2)."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        parser.error(f"{option} {out!r}: {folder!r} is a file, not a directory")
    if not os.path.isdir(folder):
        parser.error(f"{option} {out!r}: the directory {folder!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        parser.error(f"{option} {out!r}: the directory {folder!r} is not writable")


def _out_dir(parser: argparse.ArgumentParser, out: str) -> str | None:
    """``--out DIR``, checked before the run: an existing writable directory, or one whose
    parent is (it is made when the results are written); None for ``''``."""
    if not out:
        return None
    path = os.path.realpath(os.path.abspath(out))
    if os.path.exists(path) and not os.path.isdir(path):
        parser.error(f"--out {out!r} exists and is not a directory")
    _writable_folder(parser, "--out", out, path if os.path.isdir(path) else os.path.dirname(path))
    return path


def _make_dir(path: str) -> None:
    os.makedirs(path, exist_ok=True)


def _out_file(parser: argparse.ArgumentParser, out: str, suffix: str | tuple, option: str = "--out") -> str:
    """A file ``option`` writes, checked before the run: its suffix, a writable directory."""
    path = os.path.realpath(os.path.abspath(out))
    suffixes = (suffix,) if isinstance(suffix, str) else suffix
    if not out.lower().endswith(suffixes):
        parser.error(f"{option} {out!r}: the file must end in {' or '.join(suffixes)}")
    if os.path.isdir(path):
        parser.error(f"{option} {out!r} is a directory")
    _writable_folder(parser, option, out, os.path.dirname(path))
    return out


def _seeds(args) -> list[int]:
    return list(range(args.seed, args.seed + args.seeds))


def _json(data) -> str:
    return json.dumps(data, indent=2, default=_plain)


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def _write_fail(command: str, what: str, exc: OSError) -> int:
    print(f"blur-env {command}: cannot write {what}: {exc.strerror or exc}", file=sys.stderr)
    return 1


def _write_results(command: str, args, out: str, texts: dict, figures) -> int:
    """Write ``texts`` (file name -> text) into ``out`` (made if missing), then the figures
    ``figures(out) -> paths`` when matplotlib is there; say what was written (on stderr
    with ``--json``, whose stdout is the JSON). Returns the exit status."""
    try:
        _make_dir(out)
        written = []
        for name, text in texts.items():
            atomic_write_text(os.path.join(out, name), text)
            written.append(os.path.join(out, name))
        if have_matplotlib():
            written += figures(out)
        else:
            print(f"blur-env {command}: no figures: matplotlib is missing (pip install 'blur-env[plot]')",
                  file=sys.stderr)
    except OSError as exc:
        return _write_fail(command, f"into {args.out!r}", exc)
    print("wrote " + ", ".join(os.path.relpath(p) for p in written), file=sys.stderr if args.json else sys.stdout)
    return 0


# compare -----------------------------------------------------------------------------------
def _compare(args, parser) -> int:
    kwargs = _setup(parser, args)
    out = _out_dir(parser, args.out)
    t0 = time.perf_counter()
    try:
        comparison = compare(kwargs, _seeds(args), args.estimators, progress=not args.no_progress)
    except ValueError as exc:
        print(f"blur-env compare: {exc}", file=sys.stderr)
        return 1
    results = comparison.results
    results["config"]["seconds"] = round(time.perf_counter() - t0, 3)
    text = compare_table(results, per_frame=not args.brief)
    print(text, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(_json(results))
    if out is None:
        return 0
    return _write_results("compare", args, out, {"results.json": _json(results) + "\n"},
                          lambda d: compare_figures(comparison, d))


# sweep -------------------------------------------------------------------------------------
def _check_scheduler(parser: argparse.ArgumentParser, address: str) -> None:
    """``--scheduler``: Dask installed and an address it can parse, before the run."""
    try:
        from distributed.comm import parse_address, parse_host_port
    except ImportError:
        parser.error("--scheduler needs Dask: pip install 'blur-env[dask]' (or leave it out to run on joblib)")
    try:
        scheme, location = parse_address(address)
        if scheme in ("tcp", "tls", "ucx", "ws", "wss"):
            parse_host_port(location)
    except (ValueError, TypeError) as exc:
        parser.error(f"--scheduler {address!r} is not a scheduler address such as tcp://host:8786: {exc}")


def _sweep(args, parser) -> int:
    if args.scheduler is not None:
        _check_scheduler(parser, args.scheduler)
    kwargs = _setup(parser, args, QUICK_FRAMES if args.quick and args.frames is None and not args.config else None)
    out = _out_dir(parser, args.out)
    try:
        result = sweep(
            args.name, kwargs, _seeds(args), quick=args.quick, estimators=args.estimators,
            n_jobs=args.jobs, scheduler=args.scheduler, progress=not args.no_progress,
        )
    except OSError as exc:  # the scheduler cannot be reached
        print(f"blur-env sweep: --scheduler {args.scheduler!r}: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"blur-env sweep: {exc}", file=sys.stderr)
        return 1
    print(sweep_table(result), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(_json({"config": result.config, "rows": result.rows}))
    if out is None:
        return 0
    return _write_results("sweep", args, out,
                          {"results.csv": result.csv(), "config.json": _json(result.config) + "\n"},
                          lambda d: [sweep_figure(result, d)])


# record, estimate --------------------------------------------------------------------------
def _record(args, parser) -> int:
    _out_file(parser, args.out, ".npz")
    kwargs = _setup(parser, args)
    try:
        rec = record(kwargs, args.seed, config=setup_dict(kwargs))
    except ValueError as exc:
        print(f"blur-env record: {exc}", file=sys.stderr)
        return 1
    try:
        rec.save(args.out)
    except OSError as exc:
        return _write_fail("record", repr(args.out), exc)
    print(f"wrote {args.out}: {rec.n_frames} frames of {rec.camera.shape[0]} x {rec.camera.shape[1]} px, "
          f"{rec.inputs.shape[1]} inputs per frame, truth included")
    return 0


def _estimate(args, parser) -> int:
    _out_file(parser, args.out, ".npz")
    if os.path.exists(args.file) and os.path.exists(args.out) and os.path.samefile(args.file, args.out):
        parser.error(f"--out {args.out!r} is the recording itself: it would be replaced by the estimate")
    figure = args.figure if args.figure is not None else os.path.splitext(args.out)[0] + ".png"
    if figure:
        _out_file(parser, figure, FIGURE_SUFFIXES, "--figure")
    try:
        rec = Recording.load(args.file)
    except (RecordingError, ValueError) as exc:  # InvalidInputError too: the file, not the code
        print(f"blur-env estimate: {exc}", file=sys.stderr)
        return 2
    result = estimate(rec, args.estimator, source=args.file)
    try:
        save_estimate(args.out, result)
        if figure and have_matplotlib():
            estimate_figure(figure, rec, result)
    except OSError as exc:
        return _write_fail("estimate", f"{args.out!r}", exc)
    skipped = int(np.sum(result["skipped"]))
    print(f"{args.estimator} on {args.file}: {rec.n_frames} frames ({skipped} without an update), "
          f"trajectory of {len(result['trajectory'])} fast steps -> {args.out}")
    if "steady_state" in result:
        ss = result["steady_state"]
        print("RMS error against the truth, frames 3 .. J - 1: states "
              + ", ".join(f"{v:.4g}" for v in ss["rms"]) + "; output (px) "
              + ", ".join(f"{v:.4g}" for v in ss["rms_output"]))
    if figure and have_matplotlib():
        print(f"figure: {figure}")
    return 0


def _control(args, parser) -> int:
    if args.scheduler is not None:
        _check_scheduler(parser, args.scheduler)
    kwargs = {} if not args.config else _setup(parser, args)
    if args.frames is not None:
        kwargs["max_frames"] = args.frames
    out = _out_dir(parser, args.out)
    try:
        result = control_benchmark(args.scenarios, args.controllers, _seeds(args), kwargs, n_jobs=args.jobs,
                                   scheduler=args.scheduler, progress=not args.no_progress, policy=args.policy)
    except OSError as exc:
        print(f"blur-env control: --scheduler {args.scheduler!r}: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"blur-env control: {exc}", file=sys.stderr)
        return 1
    print(control_table(result), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(_json(result))
    if out is None:
        return 0
    return _write_results("control", args, out, {"results.json": _json(result) + "\n"},
                          lambda d: [control_figure(result, d)])


def _train(args, parser) -> int:
    out = _out_dir(parser, args.out)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        parser.error("train needs stable-baselines3: pip install 'blur-env[rl]' (with the CPU build of torch)")
    _make_dir(out)
    config = train(args.algo, args.steps, out, scenario=args.scenario, estimator=args.estimator, n_envs=args.n_envs,
                   control_steps=args.control_steps, seed=args.seed, progress=not args.no_progress,
                   max_frames=args.frames, eval_every=args.eval_every)
    print(f"trained {args.algo} for {args.steps} agent steps in {config['seconds']:.1f} s ({config['fps']:.0f} "
          f"steps/s) on {args.scenario} through {args.estimator}; wrote {os.path.relpath(out)}/model.zip, "
          f"vecnormalize.pkl, config.json, tb/")
    if config.get("evaluations"):
        best = max(r for _, r in config["evaluations"])
        print(f"kept the agent of step {config['kept_step']} (mean return {best:.4g} over "
              f"{len(config['evaluations'])} evaluations, {config['eval_seconds']:.1f} s)")
    print(f"evaluate it: blur-env control --scenarios {args.scenario} --policy {os.path.relpath(out)}")
    return 0


def _config_command(args, parser) -> int:
    if args.out:
        _out_file(parser, args.out, ".toml")
    kwargs = _setup(parser, args)
    text = dumps_toml({"schema": "blur-env-config", "version": 1, **config_to_dict(**kwargs)})
    if args.out:
        try:
            atomic_write_text(args.out, text)
        except OSError as exc:
            return _write_fail("config", repr(args.out), exc)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0


# the parser --------------------------------------------------------------------------------
def _common(p: argparse.ArgumentParser, frames_help: str) -> None:
    p.add_argument("--config", metavar="FILE.toml",
                   help="a hardware config (docs/config.md); default: the paper's setup")
    p.add_argument("--frames", type=_count(1, MAX_FRAMES), default=None, help=frames_help)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="blur-env", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    cmp = sub.add_parser("compare", help="the paper's comparison (Fig. 9-11): MBE1, MBE2, IBE a priori/a posteriori")
    _common(cmp, "frames per episode (default 30, the paper's J)")
    cmp.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=5, help="episodes (default 5)")
    cmp.add_argument("--seed", type=_count(0), default=0, help="the first seed (default 0)")
    cmp.add_argument("--axes", type=int, choices=(1, 2), default=None, help="1 (the row sensor) or 2 (128 x 128)")
    cmp.add_argument("--estimators", type=_names(list(COMPARED), {"ibe": ["ibe_prior", "ibe_post"]}),
                     default=list(COMPARED),
                     help=f"comma-separated, of {','.join(COMPARED)}; ibe: both IBE estimates (default all)")
    cmp.add_argument("--out", default="compare", help="directory for results.json and the figures ('' for none)")
    cmp.add_argument("--json", action="store_true", help="print results.json on stdout (the table goes to stderr)")
    cmp.add_argument("--brief", action="store_true", help="the steady-state table only")
    cmp.add_argument("--no-progress", action="store_true", help="no progress bar")

    sw = sub.add_parser("sweep", help="steady-state errors over stray light or noise, many seeds, in parallel")
    sw.add_argument("name", choices=list(SWEEPS), help="the sweep")
    _common(sw, f"frames per episode (default 30; {QUICK_FRAMES} with --quick)")
    sw.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=10, help="episodes per value (default 10)")
    sw.add_argument("--seed", type=_count(0), default=0, help="the first seed (default 0)")
    sw.add_argument("--quick", action="store_true", help="a small grid: well under a minute")
    sw.add_argument("--estimators", type=_names(list(SWEEP_ESTIMATORS)), default=None,
                    help=f"comma-separated, of {','.join(SWEEP_ESTIMATORS)} "
                         "(default: all but ibe_frame; all for noise)")
    sw.add_argument("--jobs", type=_count(1, 4096), default=None, help="joblib workers (default: every core)")
    sw.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run on an existing Dask cluster, e.g. tcp://host:8786 (pip install 'blur-env[dask]')")
    sw.add_argument("--out", default="", help="directory for results.csv, config.json and the figure")
    sw.add_argument("--json", action="store_true", help="print the rows as JSON on stdout")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")

    ctl = sub.add_parser("control", help="closed-loop pointing per controller and disturbance scenario")
    _common(ctl, "frames per episode (default 30)")
    ctl.add_argument("--scenarios", type=_names(list(SCENARIOS)), default=list(SCENARIOS),
                     help=f"comma-separated, of {','.join(SCENARIOS)} (default all)")
    ctl.add_argument("--controllers", type=_names(list(CONTROLLERS)), default=list(CONTROLLERS),
                     help=f"comma-separated, of {','.join(CONTROLLERS)} (default all)")
    ctl.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=3, help="episodes per pair (default 3)")
    ctl.add_argument("--seed", type=_count(0), default=0, help="the first seed (default 0)")
    ctl.add_argument("--jobs", type=_count(1, 4096), default=None, help="joblib workers (default: every core)")
    ctl.add_argument("--scheduler", metavar="ADDRESS", default=None, help="run on an existing Dask cluster")
    ctl.add_argument("--policy", metavar="DIR", default=None,
                     help="a trained agent (blur-env train's --out, or its model.zip) to evaluate beside the others")
    ctl.add_argument("--out", default="", help="directory for results.json and the figure")

    trn = sub.add_parser("train", help="train a stable-baselines3 agent on an estimator's fast-rate state")
    trn.add_argument("--algo", choices=list(ALGOS), default="ppo")
    trn.add_argument("--steps", type=_count(1, 10**9), default=DEFAULT_STEPS,
                     help=f"agent steps (default {DEFAULT_STEPS}: about 20 s here)")
    trn.add_argument("--scenario", choices=list(SCENARIOS), default="vibration")
    trn.add_argument("--estimator", choices=list(TRAIN_ESTIMATORS), default=DEFAULT_ESTIMATOR,
                     help=f"the agent's observation (default {DEFAULT_ESTIMATOR}: the moment EKF on 16 envs trains "
                          "3.6x faster than ibe on 4)")
    trn.add_argument("--n-envs", type=_count(1, 256), default=DEFAULT_N_ENVS,
                     help=f"parallel envs, batched (default {DEFAULT_N_ENVS})")
    trn.add_argument("--control-steps", type=_count(1, 400), default=DEFAULT_CONTROL_STEPS,
                     help=f"fast steps per agent action (default {DEFAULT_CONTROL_STEPS})")
    trn.add_argument("--seed", type=_count(0), default=0)
    trn.add_argument("--frames", type=_count(1, MAX_FRAMES), default=30, help="frames per training episode")
    trn.add_argument("--out", default="train", help="run directory: model.zip, vecnormalize.pkl, config.json, tb/")
    trn.add_argument("--eval-every", type=_count(0, 10**9), default=DEFAULT_EVAL_EVERY,
                     help=f"agent steps between evaluations; the best agent is kept (default {DEFAULT_EVAL_EVERY}; "
                          "0: keep the last)")
    trn.add_argument("--no-progress", action="store_true", help="no progress bar")
    ctl.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    ctl.add_argument("--no-progress", action="store_true", help="no progress bar")

    sim = sub.add_parser("simulate", help="one episode on defaults under a documented excitation")
    sim.add_argument("--config", metavar="FILE.toml", help="a hardware config (docs/config.md); replaces --axes")
    simulator_cli.add_simulate_arguments(sim)
    sim.add_argument("--video", metavar="FILE.gif", default=None,
                     help="also a video, one video frame per camera frame: true path red, estimate cyan (.gif; .mp4 "
                          "with imageio-ffmpeg)")
    sim.add_argument("--estimator", choices=list(ESTIMATORS), default="ibe", help="the video's estimate (default ibe)")

    rec = sub.add_parser("record", help="a recording (.npz, docs/recording.md) from the simulator, truth included")
    _common(rec, "frames (default 30)")
    rec.add_argument("--seed", type=_count(0), default=0, help="episode seed (default 0)")
    rec.add_argument("--axes", type=int, choices=(1, 2), default=None, help="1 (the row sensor) or 2 (128 x 128)")
    rec.add_argument("--out", required=True, metavar="FILE.npz", help="the recording to write")

    est = sub.add_parser("estimate", help="run an estimator on a recording: the fast-rate trajectory and covariances")
    est.add_argument("file", metavar="RECORDING.npz")
    est.add_argument("--estimator", choices=list(ESTIMATORS), default="ibe", help="default ibe")
    est.add_argument("--out", required=True, metavar="FILE.npz", help="the estimate to write")
    est.add_argument("--figure", default=None, metavar="FILE.png",
                     help="png, pdf or svg; default: --out with .png; '' for none")

    cfg = sub.add_parser("config", help="print (or --out) the setup as a TOML config to edit")
    _common(cfg, "frames per episode")
    cfg.add_argument("--axes", type=int, choices=(1, 2), default=None)
    cfg.add_argument("--out", default="", metavar="FILE.toml")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``blur-env``.

    BLAS runs on one thread (the products are small; a sweep's parallelism is its workers).

    Returns:
        The exit status: 0; 1 when the run fails or its files cannot be written; 130 when
        interrupted (Ctrl-C); 141 when the reader of stdout went away (``| head``).

    Raises:
        SystemExit: status 2 on a bad argument, config or recording, before anything runs.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    sub = parser._subparsers._group_actions[0].choices[args.command]
    try:
        with threadpool_limits(1):  # small products: one BLAS thread is 10-50x faster on a busy machine
            return _dispatch(args, sub)
    except KeyboardInterrupt:
        print(f"blur-env {args.command}: interrupted; no partial file was written", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader (| head) went away: not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def _dispatch(args: argparse.Namespace, sub: argparse.ArgumentParser) -> int:
    if args.command == "simulate":
        kwargs = None
        if args.config:
            try:
                kwargs = load_config(args.config)
            except ConfigError as exc:
                sub.error(f"--config: {exc}")
        if args.video:
            _out_file(sub, args.video, VIDEO_SUFFIXES, "--video")
            if args.video.lower().endswith(".mp4"):
                try:
                    import imageio.v3  # noqa: F401
                except ImportError:
                    sub.error("--video: an .mp4 needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg);"
                              " a .gif needs nothing more")
        code = simulator_cli.simulate_command(args, sub, kwargs)
        if code == 0 and args.video:
            world = dict(kwargs) if kwargs is not None else paper_setup(axes=args.axes, timing=Timing())  # as simulate
            world["max_frames"] = args.frames
            try:
                frames = episode_video(args.video, world, args.seed, args.estimator)
            except OSError as exc:
                return _write_fail("simulate", repr(args.video), exc)
            except ValueError as exc:
                print(f"blur-env simulate: --video: {exc}", file=sys.stderr)
                return 1
            print(f"video            : {args.video} ({frames} frames; true path red, {args.estimator} cyan)")
        return code
    commands = {"compare": _compare, "sweep": _sweep, "record": _record, "estimate": _estimate,
                "config": _config_command, "control": _control, "train": _train}
    return commands[args.command](args, sub)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
