"""``blur-env record`` and ``blur-env estimate``: recordings from the simulator, estimators on recordings.

:func:`record` turns a simulated episode (:func:`.episode.simulate`) into a
:class:`~estimators.recording.archive.Recording` (frames, inputs, the estimators' model, the truth);
:func:`estimate` runs any compared estimator on a recording, from the simulator or from
your own camera, and returns the fast-rate trajectory with its covariance (and the errors
when the recording holds the truth); :func:`save_estimate` writes it atomically as ``.npz``.
"""

from __future__ import annotations

import io

import numpy as np

from blur_env.errors import InvalidValueError
from blur_env.files import atomic_write_bytes
from blur_env.plant import matrix_powers

from ..recording.archive import Recording
from .episode import estimator_model, simulate
from .metrics import steady_frames
from .runner import ESTIMATORS, check_names

__all__ = ["ESTIMATE_KEYS", "estimate", "record", "save_estimate"]

ESTIMATE_KEYS = ("trajectory", "trajectory_cov", "x_prior", "P_prior", "x_post", "P_post", "cost", "skipped")


def record(env_kwargs: dict, seed: int, config: dict | None = None, actions: np.ndarray | None = None,
           excitation: str | None = None, excitation_options: dict | None = None) -> Recording:
    """One simulated episode as a recording: the world's frames, the estimators' model
    (the world's stray light left out, as an unknown), and the truth.

    Args:
        env_kwargs: the world (``gym.make("TipTiltMirror-v0", **env_kwargs)``).
        seed: the episode's seed.
        config: the world as a config dict, kept as ``metadata["world"]``.
        actions: None, the documented excitation; else :func:`.episode.simulate`'s
            normalized actions, given with their name ``excitation``.
        excitation: the name of ``actions`` (``metadata["excitation"]``; e.g.
            ``"identification"``): given with ``actions`` and only with them.
        excitation_options: what shaped ``actions`` (``metadata["excitation_options"]``,
            e.g. ``{"lines": 12, "fraction": 0.5}``); only with ``excitation``.

    Returns:
        The recording.

    Raises:
        InvalidValueError: ``actions`` without ``excitation`` or the reverse, or
            ``excitation_options`` without them.
    """
    if (actions is None) != (excitation is None):
        given, missing = ("actions", "excitation") if excitation is None else ("excitation", "actions")
        raise InvalidValueError(f"record: {given} given without {missing}: give the actions and the excitation "
                                "that names them, both or neither", f"record: {missing}")
    if excitation_options is not None and excitation is None:
        raise InvalidValueError("record: excitation_options without an excitation they shaped",
                                "record: excitation_options")
    episode = simulate(env_kwargs, seed, actions=actions)
    model = estimator_model(env_kwargs)
    metadata = {"source": "blur-env record", "seed": int(seed), "terminated": episode.terminated}
    if excitation is not None:
        metadata["excitation"] = str(excitation)
        if excitation_options is not None:
            metadata["excitation_options"] = dict(excitation_options)
    if config is not None:
        metadata["world"] = config
    return Recording(
        frames=episode.frames, inputs=episode.inputs, timing=model["timing"], camera=model["camera"],
        plants=tuple(model["plant"]), states=episode.states, metadata=metadata,
    )


def estimate(recording: Recording, name: str = "ibe", source: str = "") -> dict:
    """Run estimator ``name`` (a key of :data:`.runner.ESTIMATORS`) on ``recording`` from its
    default start (``reset()``).

    Returns:
        ``trajectory`` (J N + 1, nx) the a posteriori fast-rate states x(j, k) from s0,
        ``trajectory_cov`` (J N + 1, nx, nx) their covariance ``A^k P_post(j) A^kT`` (None
        for an estimator without one), ``x_prior``, ``P_prior``, ``x_post``, ``P_post`` per
        frame, ``cost`` and ``skipped`` per frame, and with the truth ``rms`` (J, nx) the RMS
        error of each state over each period and ``rms_output`` (J, axes), with their
        steady-state means over frames 3 .. J - 1 (all of them for J <= 3; ``frames`` says which).

    Raises:
        ValueError: an unknown estimator.
    """
    (name,) = check_names([name], ESTIMATORS, "estimator")
    est = ESTIMATORS[name].build(recording.model_kwargs())
    result = est.run(recording.frames, recording.inputs)
    lifted, J, N = est.lifted, recording.n_frames, recording.inputs.shape[1]
    traj = result.trajectory
    cov = None
    if result.P_post is not None:
        powers = matrix_powers(lifted.A, N)  # A^k, k < N
        P = np.nan_to_num(result.P_post, nan=np.inf)
        cov = np.einsum("kab,jbc,kdc->jkad", powers, P, powers).reshape(J * N, lifted.nx, lifted.nx)
        last = lifted.As @ P[-1] @ lifted.As.T
        cov = np.concatenate([cov, last[None]])
        cov[~np.isfinite(cov)] = np.nan  # before the first spot there is no covariance
    out = {
        "estimator": name, "source": source, "trajectory": traj, "trajectory_cov": cov,
        "x_prior": result.x_prior, "P_prior": result.P_prior, "x_post": result.x_post, "P_post": result.P_post,
        "cost": np.array([d.cost for d in result.diagnostics], dtype=float),
        "skipped": np.array([bool(d.skipped) for d in result.diagnostics]),
        "reasons": [d.reason for d in result.diagnostics],
    }
    if recording.states is not None:
        d = (recording.states[: J * N] - traj[: J * N]).reshape(J, N, -1)
        rms = np.sqrt(np.mean(d**2, axis=1))
        y = np.einsum("an,jkn->jka", lifted.C, d)
        out["rms"] = rms
        out["rms_output"] = np.sqrt(np.mean(y**2, axis=1))
        first, last = steady_frames(J)
        out["steady_state"] = {
            "frames": [first, last],
            "rms": np.mean(rms[first:], axis=0).tolist(),
            "rms_output": np.mean(out["rms_output"][first:], axis=0).tolist(),
        }
    return out


def save_estimate(path: str, result: dict) -> None:
    """Write :func:`estimate`'s result as ``.npz`` (atomically; absent covariances left out)."""
    arrays = {k: np.asarray(result[k]) for k in ESTIMATE_KEYS if result.get(k) is not None}
    for k in ("rms", "rms_output"):
        if k in result:
            arrays[k] = np.asarray(result[k])
    arrays["estimator"] = np.asarray(result["estimator"])
    arrays["source"] = np.asarray(result["source"])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


