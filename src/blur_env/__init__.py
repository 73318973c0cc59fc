"""blur-env: a fast-rate tip-tilt mirror seen by a slow, integrating, motion-blurring camera.

Modules, one concept each:

- :mod:`~blur_env.plant`: the continuous LTI plant per axis, its ZOH discretization, the
  axes stacked into one block-diagonal model, the controllability Gramian.
- :mod:`~blur_env.timing`: fast period, frame period N, exposure Ne, start, read-out delay.
- :mod:`~blur_env.kernel`: the spot kernels (``Kernel``: the Gaussian of eq. 3, ``SampledKernel``
  a PSF table) and stray light (eq. 34).
- :mod:`~blur_env.stray`: non-Gaussian stray-light patterns (``Ramp``, ``Ring``: values that
  build their image) for ``Camera``, and light that changes while the camera runs
  (``Changing``: a moving centre, a gain profile ``Switching``, ``Linear`` or ``Table``).
- :mod:`~blur_env.rendering`: the discretized camera (eq. 10) and its Jacobian.
- :mod:`~blur_env.moments`: image, path and kernel moments (eq. 12-14).
- :mod:`~blur_env.noise`, :mod:`~blur_env.camera`: the sensor.
- :mod:`~blur_env.disturbance`: process disturbances through Bw.
- :mod:`~blur_env.model`: the shared, validated model parts (plants, timing, camera, axes).
- :mod:`~blur_env.validation`, :mod:`~blur_env.errors`: argument checks, ``InvalidInputError``:
  a value of the wrong kind raises it (a ValueError and a TypeError), one out of range
  ``InvalidValueError`` (a ValueError); both carry the field they name as ``.field``.
- :mod:`~blur_env.step_model`: ``StepModel``, the frozen fast-step model (matrices, bounds,
  reward weights, horizon) both envs step with, and its decisions.
- :mod:`~blur_env.env`: the Gymnasium environment ``TipTiltMirror-v0``;
  :mod:`~blur_env.vector`: ``TipTiltMirrorVectorEnv``, a batch of them;
  :mod:`~blur_env.sb3`: ``SB3VecEnvAdapter``, the batch for stable-baselines3 (the ``[rl]`` extra).
- :mod:`~blur_env.video`: ``RecordCameraVideo``, one video frame per camera frame (needs
  moviepy: ``pip install "gymnasium[other]"``), and ``video_frame``, its legend-bearing picture.
- :mod:`~blur_env.config`: hardware configs in TOML (the env's keyword arguments);
  :mod:`~blur_env.files`: atomic writes.
"""

from gymnasium.envs.registration import register, registry

from .camera import Camera
from .disturbance import BandLimited, Drift, SweptVibration, Vibration, White
from .env import TipTiltMirrorEnv
from .errors import InvalidInputError, InvalidValueError
from .kernel import GaussianKernel, Kernel, SampledKernel, StrayLight
from .moments import combined_moment, image_moment, image_moments, path_moment
from .plant import DiscretePlant, Plant, StackedPlant, controllability_gramian, discretize, stack_axes
from .rendering import render, render_dense
from .step_model import StepModel
from .stray import Changing, Linear, Profile, Ramp, Ring, StrayPattern, Switching, Table, ramp, ring
from .timing import Timing
from .validation import ModelWarning
from .version import __version__ as __version__
from .video import RecordCameraVideo, video_frame

__all__ = [
    "BandLimited",
    "Camera",
    "Changing",
    "DiscretePlant",
    "Drift",
    "GaussianKernel",
    "InvalidInputError",
    "InvalidValueError",
    "Kernel",
    "Linear",
    "ModelWarning",
    "Plant",
    "Profile",
    "Ramp",
    "RecordCameraVideo",
    "Ring",
    "SampledKernel",
    "StackedPlant",
    "StepModel",
    "StrayLight",
    "StrayPattern",
    "SweptVibration",
    "Switching",
    "Table",
    "Timing",
    "TipTiltMirrorEnv",
    "Vibration",
    "White",
    "combined_moment",
    "controllability_gramian",
    "discretize",
    "image_moment",
    "image_moments",
    "path_moment",
    "ramp",
    "render",
    "render_dense",
    "ring",
    "stack_axes",
    "video_frame",
]

#: The registered tasks: the configurable one and two fixed variants with disturbances, so
#: that RL results compare across papers (docs/task.md).
TASKS = {
    "TipTiltMirror-v0": {},
    # tones above the camera's Nyquist rate (1.25 Hz): 5 Hz (about 40 px) and 12 Hz (about 20 px)
    "TipTiltMirrorVibration-v0": {"disturbance": Vibration(frequencies=(5.0, 12.0), amplitudes=(26.0, 117.0))},
    # a DC offset of about 50 px plus a 0.2 Hz swing of about 100 px
    "TipTiltMirrorDrift-v0": {"disturbance": Drift(offset=22.0, amplitude=44.0, frequency=0.2)},
}
EPISODE_STEPS = 12000  # the default episode: 30 frames of N = 400, in fast steps
#: Each task's ``reward_threshold``: the return (at most 12 000, one per fast step) that
#: "solves" it. Each lies between doing nothing, which never reaches it, and the oracle LQR
#: on the true state, which reaches it on every seed measured (docs/task.md gives the
#: table: seeds 0-59, and 600 seeds of doing nothing on the undisturbed task, whose best is
#: 11 426: a seed with little ringing left). With the reward's sharp half at one spot radius
#: and its wide half at 189 px (the env card), 11 500 is a constant error of 4.5 px over the
#: episode and 10 000 one of 10.5 px.
REWARD_THRESHOLDS = {
    "TipTiltMirror-v0": 11500.0,
    "TipTiltMirrorVibration-v0": 10000.0,
    "TipTiltMirrorDrift-v0": 10000.0,
}

for _id, _kwargs in TASKS.items():
    if _id not in registry:
        # no registered time limit: gym.make would wrap it in a TimeLimit that overrides the
        # env's own arguments (max_frames=60 stopped at frame 29). The env truncates itself
        # after s0 + max_frames N fast steps (30 frames, 12 000 steps, by default: the fixed
        # variants' comparable length) and its spec reports that, in agent steps
        # (TipTiltMirrorEnv.spec); gym.make(..., max_episode_steps=K) still applies K
        register(
            id=_id, entry_point="blur_env.env:TipTiltMirrorEnv",
            vector_entry_point="blur_env.vector:TipTiltMirrorVectorEnv", kwargs=_kwargs,
            reward_threshold=REWARD_THRESHOLDS[_id], max_episode_steps=None,
        )
