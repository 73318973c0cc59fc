"""Command line: ``blur-env simulate``."""

from __future__ import annotations

import argparse
import io
import os
import sys
import time

import gymnasium as gym
import numpy as np

from .camera import Camera
from .files import atomic_write_bytes
from .kernel import GaussianKernel
from .validation import integer, number, real_array

__all__ = ["add_simulate_arguments", "excitation", "main", "run_episode", "simulate_command"]

MAX_FRAMES = 100_000  # --frames: 4e7 fast steps on defaults, minutes of simulation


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


def run_episode(env: gym.Env, seed: int) -> dict:
    """One episode under :func:`excitation`.

    Returns:
        ``frames`` (J, H, W), their exposure ``paths``, the ``outputs`` (steps, axes), the
        fast ``steps``, the ``seconds`` they took and whether the episode ``terminated``.

    Raises:
        InvalidInputError, ValueError: a bad ``seed`` (as ``env.reset``).
    """
    _, info = env.reset(seed=seed)
    base = env.unwrapped
    frames, paths, outputs = [], [], []
    steps, done = 0, False
    t0 = time.perf_counter()
    while not done:
        obs, _, terminated, truncated, info = env.step(excitation(steps, base.timing.tf, base.axes))
        steps += 1
        outputs.append(info["output"])
        if info["frame_ready"]:
            frames.append(obs["image"])
            paths.append(base.frame_path)
        done = terminated or truncated
    elapsed = time.perf_counter() - t0
    return {
        "frames": np.array(frames),
        "paths": paths,
        "outputs": np.array(outputs),
        "steps": steps,
        "seconds": elapsed,
        "terminated": bool(terminated),
    }


# picture formats by suffix: matplotlib's, less pgf (it needs LaTeX) and the raw buffers
_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp", "gif", "avif")


def _picture_formats() -> list[str]:
    """The suffixes ``--out`` accepts here: ``_FORMATS`` that this matplotlib can write."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    supported = Figure().canvas.get_supported_filetypes()
    return [f for f in _FORMATS if f in supported]


def _check_out(parser: argparse.ArgumentParser, out: str) -> str | None:
    """The picture format of ``--out`` (None for no picture), or an argparse error (exit 2)
    before the run: an unknown suffix, a missing or unwritable directory, a directory."""
    if not out:
        return None
    try:
        formats = _picture_formats()
    except ImportError:  # pragma: no cover - depends on the install
        parser.error("--out needs matplotlib: pip install 'blur-env[plot]', or pass --out ''")
    path = os.path.abspath(out)
    if os.path.isdir(path):
        parser.error(f"--out {out!r} is an existing directory, not a picture file")
    fmt = os.path.splitext(out)[1].lower().lstrip(".")
    if fmt not in formats:
        got = f"suffix '.{fmt}'" if fmt else "no suffix"
        parser.error(f"--out {out!r}: the suffix names the picture's format, one of {', '.join(formats)}; got {got}")
    target = _target(out)  # a symlink is followed: the picture replaces what it points to
    folder = os.path.dirname(target)
    if not os.path.isdir(folder):
        parser.error(f"--out {out!r}: the directory {folder!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        parser.error(f"--out {out!r}: the directory {folder!r} is not writable")
    if os.path.lexists(target):
        if os.path.isdir(target):
            parser.error(f"--out {out!r} points to an existing directory {target!r}, not a picture file")
        if not os.path.isfile(target):
            parser.error(f"--out {out!r}: {target!r} exists and is not a regular file")
        if not os.access(target, os.W_OK):
            parser.error(f"--out {out!r}: the existing file {target!r} is not writable")
    return fmt


def _target(out: str) -> str:
    """The file ``--out`` writes: its absolute path with every symlink resolved."""
    return os.path.realpath(os.path.abspath(out))


def _plot(result: dict, env: gym.Env, path: str, fmt: str) -> None:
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
    base = env.unwrapped
    fig, ax = plt.subplots(figsize=(10, 6))
    if len(frames) == 0:
        ax.text(0.5, 0.5, "no frame delivered (the spot left the sensor)", ha="center", va="center")
    elif base.camera.shape[0] == 1:
        strip = frames[:, 0, :]
        ax.imshow(strip, aspect="auto", cmap="gray", interpolation="nearest",
                  extent=(-0.5, strip.shape[1] - 0.5, len(strip) - 0.5, -0.5))
        for j, p in enumerate(result["paths"]):
            ax.plot(p[:, 0], j - 0.5 + (np.arange(len(p)) + 0.5) / len(p), color="tab:red", lw=0.8)
        ax.set_xlabel(r"$\eta_x$ (pixel)")
        ax.set_ylabel("frame j (time runs down within each frame)")
    else:
        strip = np.concatenate(list(frames), axis=1)
        ax.imshow(strip, cmap="gray", interpolation="nearest")
        W = base.camera.shape[1]
        for j, p in enumerate(result["paths"]):
            ax.plot(p[:, 0] + j * W, p[:, 1], color="tab:red", lw=0.8)
        ax.set_xlabel("frames side by side")
    ax.set_title("blur-env simulate: blurred frames, true exposure paths in red")
    fig.tight_layout()
    try:
        buf = io.BytesIO()
        buf.name = os.path.basename(_target(path))  # what a gzip (.svgz) header records: the picture's own name
        fig.savefig(buf, dpi=110, format=fmt)
        atomic_write_bytes(path, buf.getvalue())  # never leave a half-written picture behind
    finally:
        plt.close(fig)


def _simulate(args: argparse.Namespace, fmt: str | None, env_kwargs: dict | None = None) -> int:
    if env_kwargs is None:
        kwargs: dict = {"axes": args.axes, "max_frames": args.frames}
        if args.axes == 2:
            kwargs["camera"] = Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))
    else:
        kwargs = {**env_kwargs, "max_frames": args.frames}
    env = gym.make("TipTiltMirror-v0", **kwargs)
    result = run_episode(env, args.seed)
    if fmt is not None:
        try:
            _plot(result, env, args.out, fmt)
        except OSError as exc:  # the disk filled up, the directory went away during the run
            reason = exc.strerror or str(exc)
            print(f"blur-env simulate: cannot write the picture {args.out!r}: {reason}", file=sys.stderr)
            return 1
    y = result["outputs"]
    print(f"frames delivered : {len(result['frames'])}")
    print(f"fast steps       : {result['steps']} ({'terminated' if result['terminated'] else 'truncated'})")
    print(f"fast steps / s   : {result['steps'] / result['seconds']:.0f}")
    print(f"output range (px): {y.min():.1f} .. {y.max():.1f}")
    if fmt is not None:
        print(f"picture          : {args.out}")
    env.close()
    return 0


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
    """The options of ``blur-env simulate`` (``--config`` is the caller's)."""
    sim.add_argument("--seed", type=_count(0), default=0, help="episode seed, >= 0 (default 0)")
    sim.add_argument(
        "--frames", type=_count(1, MAX_FRAMES), default=30,
        help=f"frames per episode, 1 .. {MAX_FRAMES} (default 30)",
    )
    sim.add_argument("--axes", type=int, choices=(1, 2), default=1)
    sim.add_argument(
        "--out", default="simulate.png",
        help="picture path; its suffix picks the format (png, pdf, svg, ...); '' for none",
    )


def simulate_command(args: argparse.Namespace, parser: argparse.ArgumentParser, env_kwargs: dict | None = None) -> int:
    """Run ``blur-env simulate`` with parsed ``args`` (``env_kwargs``: a loaded config, whose
    setup replaces ``--axes``); errors in ``--out`` exit through ``parser`` (status 2)."""
    fmt = _check_out(parser, args.out)
    return _simulate(args, fmt, env_kwargs)


def main(argv: list[str] | None = None) -> int:
    """``blur-env simulate [--seed S] [--frames J] [--axes 1|2] [--out PICTURE]``.

    The ``blur-env`` command itself is :func:`estimators.cli.main`, which adds the
    experiments; this entry runs the simulator alone.

    Returns:
        The exit status: 0, or 1 when the picture cannot be written after the run.

    Raises:
        SystemExit: status 2 on a bad argument, before anything runs: a seed below 0,
            fewer than 1 frame or more than ``MAX_FRAMES``, an ``--out`` whose suffix is no
            picture format or whose directory is missing or unwritable, that is a directory,
            or that exists (after following symlinks) and is not a writable regular file.
    """
    import blur_env  # noqa: F401  (registers the env)

    parser = argparse.ArgumentParser(prog="blur-env", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="one episode on defaults under a documented excitation")
    add_simulate_arguments(sim)
    args = parser.parse_args(argv)
    return simulate_command(args, sim)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
