"""blur-env: a fast-rate tip-tilt mirror seen by a slow, integrating, motion-blurring camera.

Modules, one concept each:

- :mod:`~blur_env.plant`: the continuous LTI plant per axis, its ZOH discretization, the
  axes stacked into one block-diagonal model, the controllability Gramian.
- :mod:`~blur_env.timing`: fast period, frame period N, exposure Ne, start, read-out delay.
- :mod:`~blur_env.kernel`: the Gaussian image kernel (eq. 3) and stray light (eq. 34).
- :mod:`~blur_env.stray`: non-Gaussian stray-light images (ramps, rings) for ``Camera``.
- :mod:`~blur_env.rendering`: the discretized camera (eq. 10) and its Jacobian.
- :mod:`~blur_env.moments`: image, path and kernel moments (eq. 12-14).
- :mod:`~blur_env.noise`, :mod:`~blur_env.camera`: the sensor.
- :mod:`~blur_env.disturbance`: process disturbances through Bw.
- :mod:`~blur_env.model`: the shared, validated model parts (plants, timing, camera, axes).
- :mod:`~blur_env.validation`, :mod:`~blur_env.errors`: argument checks, ``InvalidInputError``:
  a value of the wrong kind raises it (a ValueError and a TypeError), one out of range
  ValueError, each naming the field.
- :mod:`~blur_env.env`: the Gymnasium environment ``TipTiltMirror-v0``.
- :mod:`~blur_env.config`: hardware configs in TOML (the env's keyword arguments);
  :mod:`~blur_env.files`: atomic writes.
"""

from gymnasium.envs.registration import register, registry

from .camera import Camera
from .disturbance import BandLimited, Vibration, White
from .env import TipTiltMirrorEnv
from .errors import InvalidInputError
from .kernel import GaussianKernel, StrayLight
from .moments import combined_moment, image_moment, image_moments, path_moment
from .plant import DiscretePlant, Plant, StackedPlant, controllability_gramian, discretize, stack_axes
from .rendering import render, render_dense
from .stray import ramp, ring
from .timing import Timing

__version__ = "0.1.0"

__all__ = [
    "BandLimited",
    "Camera",
    "DiscretePlant",
    "GaussianKernel",
    "InvalidInputError",
    "Plant",
    "StackedPlant",
    "StrayLight",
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
]

if "TipTiltMirror-v0" not in registry:
    # the 30-frame limit (the paper's J) is the env's own max_frames: it follows the timing
    register(id="TipTiltMirror-v0", entry_point="blur_env.env:TipTiltMirrorEnv")
