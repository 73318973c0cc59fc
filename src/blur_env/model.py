"""The model parts every consumer shares (env, estimators), validated in one place."""

from __future__ import annotations

import numbers
from collections.abc import Sequence

from .camera import Camera
from .errors import InvalidInputError, InvalidValueError
from .plant import Plant
from .timing import Timing

__all__ = ["resolve_model"]

# How to get a two-axis setup, for the error on a row sensor: the camera blur-env itself
# uses for two axes (cli.py, examples/configs/two_axis.toml), a 128 x 128 sensor with the
# spot at rest in its middle
_TWO_AXES = (
    "a two-axis mirror moves the spot along eta_x and eta_y, so give a 2-D camera, e.g. "
    "camera=Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))), or start from the "
    "two-axis config: `blur-env config --axes 2` or examples/configs/two_axis.toml"
)


def resolve_model(
    plant: Plant | Sequence[Plant] | None, timing: Timing | None, camera: Camera | None, axes: int
) -> tuple[list[Plant], Timing, Camera, int]:
    """Defaults filled in and checked: ``(plants per axis, timing, camera, axes)``.

    ``plant`` is one :class:`Plant` for every axis or one per axis, all of the same order
    (default ``Plant.fsm()``); ``axes`` is 1 (motion along eta_x) or 2 (needs a 2-D sensor).

    Returns:
        ``(plants, timing, camera, axes)``, ``plants`` a list of ``axes`` Plants.

    Raises:
        InvalidInputError: a part of the wrong kind (``axes`` not an integer, ``timing`` not a
            Timing, ``camera`` not a Camera, ``plant`` neither a Plant nor Plants).
        ValueError: ``axes`` not 1 or 2, a row sensor for two axes (the message says which
            2-D camera or config to use instead), the wrong number of
            plants or different orders, or a frame of the timing's exposure too bright for
            the camera's limits (:meth:`Camera.check_exposure`).
    """
    if isinstance(axes, bool) or not isinstance(axes, numbers.Integral):
        raise InvalidInputError(f"axes must be 1 or 2, got {axes!r}", "axes")
    if axes not in (1, 2):
        raise InvalidValueError(f"axes must be 1 or 2, got {axes!r}", "axes")
    axes = int(axes)
    timing = Timing() if timing is None else timing
    if not isinstance(timing, Timing):
        raise InvalidInputError(f"timing must be a Timing, got {timing!r}", "timing")
    camera = Camera() if camera is None else camera
    if not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be a Camera, got {camera!r}", "camera")
    if axes == 2 and camera.shape[0] < 2:
        raise InvalidValueError(
            f"axes=2 needs a 2-D sensor, got camera.shape={camera.shape} (a row sensor): {_TWO_AXES}",
            "axes",
        )
    try:
        camera.check_exposure(timing.exposure_time)
    except ValueError as exc:
        te = timing.exposure_time
        raise InvalidValueError(f"camera with timing (Te = Timing.exposure_time = {te!r} s): {exc}", "camera") from None
    if plant is None:
        plants = [Plant.fsm()] * axes
    elif isinstance(plant, Plant):
        plants = [plant] * axes
    elif isinstance(plant, Sequence) and all(isinstance(p, Plant) for p in plant):
        plants = list(plant)
        if len(plants) != axes:
            raise InvalidValueError(f"plant: got {len(plants)} plants for axes={axes}", "plant")
    else:
        raise InvalidInputError(f"plant must be a Plant or a sequence of Plants, got {plant!r}", "plant")
    orders = [p.n for p in plants]
    if len(set(orders)) != 1:
        raise InvalidValueError(f"plant: every axis needs the same order n, got {orders}", "plant")
    return plants, timing, camera, axes
