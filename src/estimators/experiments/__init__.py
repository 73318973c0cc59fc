"""The paper's experiments, reproducible from the command line and from Python.

Modules, one step each:

- :mod:`~estimators.experiments.episode`: the paper's setup (Sec. IX-B), its documented
  excitation and start, and one simulated episode with its truth (an :class:`Episode`).
- :mod:`~estimators.experiments.metrics`: eq. 33's normalized errors, the cost per frame,
  steady-state means.
- :mod:`~estimators.experiments.runner`: the estimators compared (``mbe1``, ``mbe2``,
  ``ibe``, ``ibe_plain``) run on the same episode.
- :mod:`~estimators.experiments.comparison`: ``blur-env compare`` (Fig. 9-11).
- :mod:`~estimators.experiments.sweeps`: ``blur-env sweep`` (Fig. 12-17 and the noise sweep
  against the Cramer-Rao bound), on joblib or a Dask cluster.
- :mod:`~estimators.experiments.logs`: ``blur-env record`` and ``estimate`` (recordings).
- :mod:`~estimators.experiments.scenarios`: the closed loop's disturbance scenarios and the
  disturbance models the estimators get for them.
- :mod:`~estimators.experiments.closed_loop`: ``blur-env control``, the controllers per scenario.
- :mod:`~estimators.experiments.training`: ``blur-env train``, a stable-baselines3 agent on an
  estimator's state; :mod:`~estimators.experiments.keep_best`: its evaluations (the ``[rl]`` extra);
  :mod:`~estimators.experiments.agents`: the agents' envs and a saved agent as a controller;
  :mod:`~estimators.experiments.aggregate`: statistics across training seeds (mean, IQM,
  stratified-bootstrap intervals).
- :mod:`~estimators.experiments.parallel`: independent tasks on joblib or a Dask cluster.
- :mod:`~estimators.experiments.video`: an episode as a video.
- :mod:`~estimators.experiments.figures`: the figures (matplotlib, the ``[plot]`` extra).

This package sits above the simulator (:mod:`blur_env`), the estimators, their wrappers
and the controllers (:mod:`estimators.control`); only the command (:mod:`estimators.cli`)
sits above it (pyproject.toml's ``[tool.importlinter]`` layers).
"""

from .comparison import compare, compare_table
from .episode import Episode, paper_setup, simulate
from .metrics import frame_costs, normalized_errors, steady_state
from .runner import ESTIMATORS, evaluate
from .sweeps import SWEEPS, sweep, sweep_table

__all__ = [
    "ESTIMATORS",
    "Episode",
    "SWEEPS",
    "compare",
    "compare_table",
    "evaluate",
    "frame_costs",
    "normalized_errors",
    "paper_setup",
    "simulate",
    "steady_state",
    "sweep",
    "sweep_table",
]
