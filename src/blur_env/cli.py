"""Command line: blur-env simulate, and the output checks every blur-env command shares.

simulate runs one episode under a documented excitation and writes its frames as a picture
into the results directory --out DIR (default ./simulate, made with its parents): the
picture DIR/simulate.png (--picture NAME: its suffix picks the format) and, last,
DIR/manifest.json (blur_env.files: the files, their sizes and sha256, the command line,
the version). --out '' writes nothing. The run ends with "wrote PATH, ...".

The checks (check_out_dir, check_out_file, check_distinct) run before anything else and
exit with status 2 naming the option: a target that exists and is not a regular file
(also through a symlink: a link to /dev/full), an output that is an input or another
output, a parent that is a file or not writable.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
from collections.abc import Iterable, Sequence

import gymnasium as gym
import numpy as np

from .camera import Camera
from .files import MANIFEST, atomic_write_bytes, existing_kind, resolved, start_results, write_manifest
from .kernel import GaussianKernel
from .validation import integer, number, real_array

__all__ = [
    "PICTURE",
    "add_simulate_arguments",
    "check_distinct",
    "check_out",
    "check_out_dir",
    "check_out_file",
    "excitation",
    "finish_outputs",
    "main",
    "picture_path",
    "run_episode",
    "simulate_command",
    "simulate_kwargs",
]

MAX_FRAMES = 10_000  # --frames: 4e6 fast steps on defaults, a minute of simulation, under 200 MB
PICTURE = "simulate.png"  # the picture's default name inside --out
_MAX_TILES = 24  # 2-D frames drawn side by side in the picture; more are summarized
_MAX_ROWS = 200  # row-sensor frames drawn, one picture row each (a figure shows a few hundred rows)


def excitation(k: np.ndarray | int, tf: float, axes: int) -> np.ndarray:
    """The documented excitation of ``simulate``: normalized actions at fast step ``k``.

    ``a(k) = 0.3 sin(2 pi 1 Hz t) + 0.2 sin(2 pi 7 Hz t)`` on the first axis (t = k Tf), a
    quarter period later on the second: below and above the mirror's 3.2 Hz resonance.

    Returns:
        float32 actions of shape ``k.shape + (axes,)``.

    Raises:
        InvalidInputError: ``k``, ``tf`` or ``axes`` of the wrong kind.
        ValueError: ``tf`` not positive and finite, ``axes`` not 1 or 2.
    """
    tf = number("excitation: tf", tf, positive=True)
    axes = integer("excitation: axes", axes, 1, 2)
    t = real_array("excitation: k", k) * tf
    a = 0.3 * np.sin(2 * np.pi * 1.0 * t) + 0.2 * np.sin(2 * np.pi * 7.0 * t)
    b = 0.3 * np.cos(2 * np.pi * 1.0 * t) + 0.2 * np.cos(2 * np.pi * 7.0 * t)
    return np.stack([a, b][:axes], axis=-1).astype(np.float32)


def run_episode(env: gym.Env, seed: int, keep_frames: int | None = None) -> dict:
    """One episode under :func:`excitation`, computed one frame period at a time (one
    vectorized call per N fast steps: called per step, it cost more than the step itself).
    With ``control_steps = M`` an agent step holds its action for M fast steps: action i is
    the excitation at its first fast step, ``k = i M``.

    Args:
        env: the env (its ``max_frames`` decides the episode's length).
        seed: the episode's seed.
        keep_frames: keep only the first ``keep_frames`` frames and paths (None: all):
            a picture of a 2-D camera shows a few, and 10 000 frames of 128 x 128 are 650 MB.

    Returns:
        ``frames`` (kept, H, W), their exposure ``paths``, ``n_frames``: the frames
        delivered, the ``outputs`` (one per agent step, axes), ``steps``: the fast steps
        taken, ``agent_steps``: the ``env.step`` calls, ``seconds``: the time spent in
        ``env.step`` alone (the env's own rate is ``steps / seconds`` fast steps per
        second), ``loop_seconds``: the whole loop's (the excitation and the bookkeeping
        too), and whether the episode ``terminated``.

    Raises:
        InvalidInputError, ValueError: a bad ``seed`` (as ``env.reset``).
    """
    _, info = env.reset(seed=seed)
    base = env.unwrapped
    M = int(base.control_steps)
    block = max(1, int(base.timing.frame_steps) // M)  # agent steps per excitation call
    frames, paths, n_frames = [], [], 0
    # one row per agent step, allocated once: a list of 4 million small arrays took GBs
    outputs = np.empty((base.episode_steps or block, base.axes))
    agent_steps, done, terminated, in_step = 0, False, False, 0.0
    t0 = time.perf_counter()
    while not done:
        for action in excitation(M * np.arange(agent_steps, agent_steps + block), base.timing.tf, base.axes):
            t = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            in_step += time.perf_counter() - t
            if agent_steps == len(outputs):  # no truncation (max_frames=None): grow
                outputs = np.concatenate([outputs, np.empty_like(outputs)])
            outputs[agent_steps] = info["output"]
            agent_steps += 1
            if info["frame_ready"]:
                n_frames += 1
                if keep_frames is None or len(frames) < keep_frames:
                    frames.append(obs["image"])
                    paths.append(base.frame_path)
            done = terminated or truncated
            if done:
                break
    return {
        "frames": np.array(frames),
        "paths": paths,
        "n_frames": n_frames,
        "outputs": outputs[:agent_steps],
        "steps": int(base.fast_steps),
        "agent_steps": agent_steps,
        "seconds": in_step,
        "loop_seconds": time.perf_counter() - t0,
        "terminated": bool(terminated),
    }


# the output checks of every blur-env command ---------------------------------------------------
def _folder_problem(folder: str) -> str | None:
    """Why files cannot be made in ``folder`` (made with its parents if missing), or None."""
    probe = folder
    while not os.path.lexists(probe):  # the nearest existing ancestor decides
        parent = os.path.dirname(probe)
        if parent == probe:
            return f"no part of {folder!r} exists"
        probe = parent
    if not os.path.isdir(probe):
        return f"{probe!r} is a file, not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"the directory {probe!r} is not writable"
    return None


def check_out_dir(parser: argparse.ArgumentParser, option: str, out: str, names: Iterable[str] = ()) -> str | None:
    """A results directory ``option`` = ``out``, checked before the run (exit 2 naming
    ``option``): an existing writable directory or one that can be made with its parents,
    in which none of the files ``names`` (and ``manifest.json``) exists as something other
    than a regular file. None for ``''`` (write nothing).

    Returns:
        The directory's absolute path, symlinks resolved.
    """
    if not out:
        return None
    path = resolved(out)
    if os.path.lexists(path) and not os.path.isdir(path):
        parser.error(f"{option} {out!r} exists and is not a directory")
    problem = _folder_problem(path)
    if problem:
        parser.error(f"{option} {out!r}: {problem}")
    for name in (*names, MANIFEST):
        kind = existing_kind(os.path.join(path, name))
        if kind is not None:
            parser.error(f"{option} {out!r}: {os.path.join(out, name)!r} exists and is {kind}, not a regular file")
    return path


def check_out_file(parser: argparse.ArgumentParser, option: str, out: str, suffixes: Sequence[str] = ()) -> str:
    """A file ``option`` = ``out`` writes, checked before the run (exit 2 naming ``option``):
    one of ``suffixes`` (case-insensitive; none: any); not an existing directory, FIFO,
    socket or device, also through symlinks; writable if it exists; in a directory that
    exists and is writable, or can be made with its parents.

    Returns:
        The file's absolute path, symlinks resolved (what the write replaces).
    """
    if suffixes and not out.lower().endswith(tuple(s.lower() for s in suffixes)):
        parser.error(f"{option} {out!r}: the file must end in {' or '.join(suffixes)}")
    path = resolved(out)
    kind = existing_kind(path)
    if kind == "a directory":
        parser.error(f"{option} {out!r} is an existing directory, not a file")
    if kind is not None:
        parser.error(f"{option} {out!r}: {path!r} exists and is {kind}, not a regular file")
    if os.path.isfile(path) and not os.access(path, os.W_OK):
        parser.error(f"{option} {out!r}: the existing file {path!r} is not writable")
    problem = _folder_problem(os.path.dirname(path))
    if problem:
        parser.error(f"{option} {out!r}: {problem}")
    return path


def _same(a: str, b: str) -> bool:
    """Whether paths ``a`` and ``b`` are one file: the same resolved path, or hard links."""
    if resolved(a) == resolved(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet): not the same file
        return False


def check_distinct(parser: argparse.ArgumentParser, outputs: Sequence[tuple[str, str]],
                   inputs: Sequence[tuple[str, str]] = ()) -> None:
    """No output is an input or another output (exit 2 naming both): ``outputs`` and
    ``inputs`` are ``(what, path)`` pairs, ``what`` the option or the file's role;
    compared by resolved path and, for hard links, by :func:`os.path.samefile`."""
    for i, (what, path) in enumerate(outputs):
        for source, given in inputs:
            if _same(path, given):
                parser.error(f"{what} {path!r} is {source} {given!r}, an input: it would be overwritten")
        for other, earlier in outputs[:i]:
            if _same(path, earlier):
                parser.error(f"{what} {path!r} and {other} {earlier!r} are the same file: one would replace the other")


def finish_outputs(out: str | None, written: Sequence[str], command: Sequence[str], stream=None) -> list[str]:
    """End a run: ``out``'s manifest (written last, listing ``written``) when ``out`` is a
    results directory, then "wrote PATH, ..." (every path written) or "wrote nothing
    (--out '')" on ``stream`` (default stdout).

    Returns:
        Every path written, the manifest last.

    Raises:
        OSError: the manifest cannot be written.
    """
    paths = list(written)
    if out and paths:
        manifest = write_manifest(out, [os.path.abspath(p) for p in paths], command)
        paths.append(os.path.join(out, os.path.basename(manifest)))
    stream = sys.stdout if stream is None else stream
    print("wrote " + ", ".join(paths) if paths else "wrote nothing (--out '')", file=stream)
    return paths


# simulate --------------------------------------------------------------------------------------
# picture formats by suffix: matplotlib's, less pgf (it needs LaTeX) and the raw buffers
_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp", "gif", "avif")


def _picture_formats() -> list[str]:
    """The suffixes ``--picture`` accepts here: ``_FORMATS`` that this matplotlib can write."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    supported = Figure().canvas.get_supported_filetypes()
    return [f for f in _FORMATS if f in supported]


def picture_path(args: argparse.Namespace) -> str | None:
    """Where ``simulate`` writes its picture: ``--out``/``--picture`` (None for ``--out ''``)."""
    return os.path.join(args.out, args.picture) if args.out else None


def check_out(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """Check ``simulate``'s ``--out`` and ``--picture`` before the run (this command's and
    ``blur-env simulate``'s).

    Args:
        parser: the (sub)command's parser, whose ``error`` exits with status 2.
        args: the parsed arguments, with ``out`` and ``picture``.

    Returns:
        The picture's format (its suffix, lower case), or None for no picture (``--out ''``).

    Raises:
        SystemExit: status 2 through ``parser.error``, naming the argument: a ``--picture``
            that is no plain file name or whose suffix is no picture format, an ``--out``
            that cannot be a results directory, a picture target that is not a writable
            regular file.
    """
    if not args.out:
        return None
    name = args.picture
    if not name or name in (".", "..") or os.sep in name or (os.altsep and os.altsep in name):
        parser.error(f"--picture {name!r}: a file name inside --out, without a directory")
    try:
        formats = _picture_formats()
    except ImportError:  # pragma: no cover - depends on the install
        parser.error("--out needs matplotlib for the picture: pip install 'blur-env[plot]', or pass --out ''")
    fmt = os.path.splitext(name)[1].lower().lstrip(".")
    if fmt not in formats:
        got = f"suffix '.{fmt}'" if fmt else "no suffix"
        parser.error(f"--picture {name!r}: the suffix names the picture's format, one of {', '.join(formats)}; "
                     f"got {got}")
    check_out_dir(parser, "--out", args.out)
    check_out_file(parser, "--out", picture_path(args))
    return fmt


def _line(color: str, label: str):
    from matplotlib.lines import Line2D

    return Line2D([], [], color=color, lw=1.5, label=label)


def _plot_rows(plt, frames: np.ndarray, paths: list, title: str, total: int):
    """A row sensor: one picture row per frame (the first ``_MAX_ROWS``), the true path drawn
    through it."""
    fig, ax = plt.subplots(figsize=(10, 6), layout="constrained")
    strip = frames[:, 0, :]
    image = ax.imshow(strip, aspect="auto", cmap="gray", interpolation="nearest",
                      extent=(-0.5, strip.shape[1] - 0.5, len(strip) - 0.5, -0.5))
    xs, ys = [], []
    for j, p in enumerate(paths):  # one line with gaps, not one plot call per frame
        xs += [p[:, 0], [np.nan]]
        ys += [j - 0.5 + (np.arange(len(p)) + 0.5) / len(p), [np.nan]]
    ax.plot(np.concatenate(xs), np.concatenate(ys), color="tab:red", lw=0.8)
    ax.set_xlabel(r"spot position $\eta_x$ (pixel)")
    ax.set_ylabel("frame j (within a frame's row, the exposure time runs down)")
    fig.colorbar(image, ax=ax, label="pixel value (counts)")
    fig.legend(handles=[_line("tab:red", "true spot path during the exposure")], loc="outside lower right")
    ax.set_title(title + (f" (frames 0 .. {len(frames) - 1} shown)" if len(frames) < total else ""))
    return fig


def _plot_tiles(plt, frames: np.ndarray, paths: list, title: str, total: int):
    """A 2-D camera: the first ``_MAX_TILES`` frames in a grid, each with its true path."""
    shown = min(len(frames), _MAX_TILES)
    cols = min(shown, 6)
    rows = -(-shown // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols + 1.6, 2.3 * rows + 1.0), squeeze=False,
                             sharex=True, sharey=True, layout="constrained")
    lo, hi = float(frames[:shown].min()), float(frames[:shown].max())
    for j, ax in enumerate(axes.flat):
        if j >= shown:
            ax.set_visible(False)
            continue
        image = ax.imshow(frames[j], cmap="gray", interpolation="nearest", vmin=lo, vmax=hi)
        ax.plot(paths[j][:, 0], paths[j][:, 1], color="tab:red", lw=0.8)
        ax.set_title(f"frame {j}", fontsize=9)
    fig.supxlabel(r"$\eta_x$ (pixel)")
    fig.supylabel(r"$\eta_y$ (pixel)")
    fig.colorbar(image, ax=axes, label="pixel value (counts)", shrink=0.8)
    fig.legend(handles=[_line("tab:red", "true spot path during the exposure")], loc="outside lower right")
    more = f" (frames 0 .. {shown - 1} shown)" if shown < total else ""
    fig.suptitle(title + more)
    return fig


def _plot(result: dict, env: gym.Env, path: str, fmt: str, seed: int = 0) -> None:
    """Draw the episode's frames and write them to ``path`` in format ``fmt``, atomically
    (:func:`blur_env.files.atomic_write_bytes`): the picture is drawn into memory under
    ``path``'s name (an .svgz's gzip header names the file), then replaces the target once
    complete. A symlink ``path`` is followed (its target is replaced, not the link).

    Raises:
        OSError: the picture cannot be written; its filename is ``path``, never the
            temporary file's.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = result["frames"]
    H, W = env.unwrapped.camera.shape
    title = f"blur-env simulate, seed {seed}: {result['n_frames']} blurred frames of the {H} x {W} camera"
    if len(frames) == 0:
        fig, ax = plt.subplots(figsize=(10, 6))
        ax.text(0.5, 0.5, "no frame delivered (the spot left the sensor)", ha="center", va="center")
        ax.set_title(title)
    elif H == 1:
        fig = _plot_rows(plt, frames, result["paths"], title, result["n_frames"])
    else:
        fig = _plot_tiles(plt, frames, result["paths"], title, result["n_frames"])
    try:
        buf = io.BytesIO()
        buf.name = os.path.basename(resolved(path))  # what a gzip (.svgz) header records: the picture's own name
        fig.savefig(buf, dpi=110, format=fmt)
        atomic_write_bytes(path, buf.getvalue())  # never leave a half-written picture behind
    finally:
        plt.close(fig)


def simulate_kwargs(args: argparse.Namespace, env_kwargs: dict | None) -> dict:
    """The env arguments of ``simulate``'s episode: the config's (``env_kwargs``), else the
    defaults with ``--axes`` (a 128 x 128 camera for two), and ``--frames``."""
    if env_kwargs is None:
        kwargs: dict = {"axes": args.axes, "max_frames": args.frames}
        if args.axes == 2:
            kwargs["camera"] = Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))
        return kwargs
    return {**env_kwargs, "max_frames": args.frames}


def _make_env(args: argparse.Namespace, env_kwargs: dict | None) -> gym.Env:
    return gym.make("TipTiltMirror-v0", **simulate_kwargs(args, env_kwargs))


def run_simulate(args: argparse.Namespace, fmt: str | None, env_kwargs: dict | None = None) -> tuple[int, list[str]]:
    """Run ``simulate``'s episode, write its picture (format ``fmt``; None: no picture)
    into ``--out`` (made, its old manifest removed) and print the summary.

    Returns:
        The exit status (0, or 1 when the picture cannot be written) and the paths written.
    """
    env = _make_env(args, env_kwargs)
    # only the frames the picture draws are kept: 10 000 frames of 128 x 128 are 650 MB
    result = run_episode(env, args.seed, keep_frames=_MAX_ROWS if env.unwrapped.camera.shape[0] == 1 else _MAX_TILES)
    written = []
    if fmt is not None:
        picture = picture_path(args)
        try:
            start_results(args.out)
            _plot(result, env, picture, fmt, args.seed)
        except OSError as exc:  # the disk filled up, the directory went away during the run
            reason = exc.strerror or str(exc)
            print(f"blur-env simulate: cannot write the picture {picture!r}: {reason}", file=sys.stderr)
            return 1, written
        written.append(picture)
    y = result["outputs"]
    print(f"frames delivered : {result['n_frames']}")
    held = "" if result["agent_steps"] == result["steps"] else f"{result['agent_steps']} agent steps, "
    print(f"fast steps       : {result['steps']} ({held}{'terminated' if result['terminated'] else 'truncated'})")
    print(f"env.step rate    : {result['steps'] / result['seconds']:.0f} fast steps/s (env.step alone: "
          f"{result['seconds']:.3f} s; the loop with the excitation, one call per frame: "
          f"{result['loop_seconds']:.3f} s)")
    print(f"output range (px): {y.min():.1f} .. {y.max():.1f}")
    env.close()
    return 0, written


def _count(minimum: int, maximum: int | None = None):
    """An argparse type: an integer in ``minimum .. maximum`` (argparse names the option on error)."""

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


def add_simulate_arguments(sim: argparse.ArgumentParser) -> None:
    """The options of ``blur-env simulate`` (``--config`` is the caller's). The
    ``blur-env`` command (:mod:`estimators.cli`) declares the same ones without importing
    this module (its help must not load the simulator); a test holds them equal."""
    sim.add_argument("--seed", type=_count(0), default=0, help="episode seed, >= 0 (default 0)")
    sim.add_argument("--frames", type=_count(1, MAX_FRAMES), default=30,
                     help=f"frames per episode, 1 .. {MAX_FRAMES} (default 30)")
    sim.add_argument("--axes", type=int, choices=(1, 2), default=1,
                     help="1 (the 1 x 1600 row sensor) or 2 (a 128 x 128 camera) (default 1)")
    sim.add_argument("--out", default="simulate", metavar="DIR",
                     help="results directory, made with its parents: the picture and manifest.json; '' writes "
                          "nothing (default simulate)")
    sim.add_argument("--picture", default=PICTURE, metavar="NAME",
                     help=f"the picture's file name in --out; its suffix picks the format (png, pdf, svg, ...) "
                          f"(default {PICTURE})")


def simulate_command(args: argparse.Namespace, parser: argparse.ArgumentParser, env_kwargs: dict | None = None,
                     command: Sequence[str] = ()) -> int:
    """Run ``blur-env simulate`` with parsed ``args`` (``env_kwargs``: a loaded config, whose
    setup replaces ``--axes``): the checks (errors exit through ``parser``, status 2), the
    run, the manifest (``command``: the command line it records) and "wrote ...".

    Returns:
        The exit status: 0, or 1 when a file cannot be written after the run.
    """
    fmt = check_out(parser, args)
    code, written = run_simulate(args, fmt, env_kwargs)
    if code != 0:
        return code
    try:
        finish_outputs(args.out, written, command)
    except OSError as exc:
        print(f"blur-env simulate: cannot write {exc.filename!r}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``blur-env simulate [--seed S] [--frames J] [--axes 1|2] [--out DIR] [--picture NAME]``.

    The ``blur-env`` command itself is :func:`estimators.cli.main`, which adds the
    experiments; this entry runs the simulator alone.

    Returns:
        The exit status: 0, or 1 when a file cannot be written after the run.

    Raises:
        SystemExit: status 2 on a bad argument, before anything runs: a seed below 0,
            fewer than 1 frame or more than ``MAX_FRAMES``, a ``--picture`` whose suffix is
            no picture format, an ``--out`` that is a file or under one, or in which the
            picture exists (after following symlinks) and is not a writable regular file.
    """
    import blur_env  # noqa: F401  (registers the env)

    parser = argparse.ArgumentParser(prog="blur-env", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="one episode on defaults under a documented excitation")
    add_simulate_arguments(sim)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    return simulate_command(args, sim, command=["blur-env", *argv])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
