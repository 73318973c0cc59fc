"""Videos a reader can use: one video frame per camera frame, with a legend.

:class:`RecordCameraVideo` records an episode of ``TipTiltMirror-v0`` as an MP4 with one
video frame per delivered camera frame (``every="frame"``, the default) or one per ``M``
agent steps (``every=M``), played in real time by default. Gymnasium's own
``RecordVideo`` takes a picture on every ``step()`` and holds them all in memory until the
episode ends: with ``control_steps=1`` that is 1000 video frames per second of simulated
time, 400 of them per camera frame that all show the same frame (for two camera frames 800
pictures, 245 MB of memory, measured on the row sensor); this wrapper records the two
pictures that differ and streams them to the file.

:func:`video_frame` draws one such picture: the frame in grey, the true exposure path (a
solid red line), optionally an estimated path (a dashed cyan line, drawn last so that it
stays visible where it lies on the truth, which shows through its gaps), each line on a
black casing so that it reads on the bright streak and on the dark sky alike; a legend
band above says which line is which and what the frame is (its index, exposure times, a
caption), a scale band below gives the sensor's pixel coordinate. ``blur-env simulate
--video`` uses it to draw an estimator's path with the truth.

Needs: :func:`video_frame` needs Pillow; :class:`RecordCameraVideo` needs moviepy (which
brings Pillow and an ffmpeg binary through imageio-ffmpeg): ``pip install
"gymnasium[other]"`` (or ``pip install moviepy``). Neither is needed by the env itself
(its ``render()`` draws with numpy alone).

Size: on the default row sensor a picture is 1600 x 128 pixels (the 64-row frame, the
caption, legend and scale bands). An episode of 30 camera frames at 2.5 frames/s is a 12 s
MP4 of about 0.1 MB (H.264; measured: 15 kB for 2 frames, 93 kB for 30); one picture per
fast step would be 12 000 pictures, 400 times as many.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from functools import lru_cache

import gymnasium as gym
import numpy as np

from .env import TipTiltMirrorEnv
from .errors import InvalidInputError
from .files import commit_temporary, new_temporary
from .picture import frame_picture
from .validation import integer, number, real_array

__all__ = ["ESTIMATE_COLOUR", "TRUE_COLOUR", "RecordCameraVideo", "video_frame"]

TRUE_COLOUR = (255, 64, 64)  # red: the true exposure path, a solid line
ESTIMATE_COLOUR = (0, 215, 255)  # cyan: an estimated path, a dashed line over the truth
_CASING = (0, 0, 0)  # under each line: it reads on the white streak and on the black sky
_BAND = (28, 28, 28)  # legend and scale bands
_TEXT = (235, 235, 235)
_FONT_PX = 12
_LINE_PX = 16  # text line height in the bands
_MIN_WIDTH = 320  # narrower sensors are scaled up (whole pixels) so that the legend fits
_BLOCK = 16  # picture sides are multiples of 16: every H.264 writer takes them as they are
_DASH = (6.0, 6.0)  # on, off (picture pixels along the path): the truth shows through half of it
_TRUE_WIDTH, _ESTIMATE_WIDTH = 4, 2
_MAX_DASHES = 400
MOVIEPY_HINT = 'pip install "blur-env[video]" (or "gymnasium[other]", or moviepy alone)'


def _pillow():
    """Pillow's ``Image`` and ``ImageDraw``, or an ImportError that says what to install."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise ImportError("blur_env.video needs Pillow to draw a video frame: pip install pillow "
                          f"(moviepy brings it: {MOVIEPY_HINT})") from None
    return Image, ImageDraw


@lru_cache(maxsize=1)
def _font():
    """Pillow's built-in font at 12 px (its fixed-size bitmap font where FreeType is missing)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=_FONT_PX)
    except (TypeError, ImportError, OSError):  # Pillow < 10.1, or no FreeType
        return ImageFont.load_default()


def _path(name: str, value) -> np.ndarray | None:
    """A path (Ne, 2) of spot centres (px), finite; None for None or an empty one."""
    if value is None or (hasattr(value, "__len__") and len(value) == 0):
        return None
    pos = real_array(f"video_frame: {name}", value)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"video_frame: {name} must be (Ne, 2) spot centres in px, got shape {pos.shape}")
    return pos


def _points(pos: np.ndarray, row_sensor: bool, top: int, rows: int, scale: int, width: int) -> np.ndarray:
    """A path's points in picture coordinates: a row sensor's path with time running down
    the frame's rows, a 2-D sensor's at its pixels (scaled), far-off points clipped near the
    picture (a line to them still leaves the picture where it should)."""
    x = pos[:, 0] * scale + (scale - 1) / 2.0
    if row_sensor:
        y = top + (np.arange(len(pos)) + 0.5) * rows / len(pos)
    else:
        y = top + pos[:, 1] * scale + (scale - 1) / 2.0
    span = 4.0 * max(width, rows)
    return np.column_stack([np.clip(x, -span, span), np.clip(y, top - span, top + span)])


def _dashes(pts: np.ndarray, on: float, off: float) -> list[np.ndarray]:
    """The polyline ``pts`` cut into dashes ``on`` long with ``off`` gaps (arc length)."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if len(pts) < 2 or s[-1] <= 0:
        return [pts[:1]]
    # a wild path (a diverging estimate, far off the picture) gets longer dashes, at most
    # _MAX_DASHES of them: the same pattern, drawn in bounded time
    stretch = max(1.0, s[-1] / ((on + off) * _MAX_DASHES))
    on, off = on * stretch, off * stretch
    out = []
    for a in np.arange(0.0, s[-1], on + off):
        b = min(a + on, s[-1])
        inside = (s > a) & (s < b)
        t = np.concatenate([[a], s[inside], [b]])
        out.append(np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])]))
    return out


def _line(draw, pts: np.ndarray, colour: tuple, width: int) -> None:
    """A cased polyline (a dot for a single point)."""
    if len(pts) == 1 or np.ptp(pts, axis=0).max() == 0:
        x, y = pts[0]
        for c, r in ((_CASING, width / 2 + 1), (colour, width / 2)):
            draw.ellipse([x - r, y - r, x + r, y + r], fill=c)
        return
    flat = [tuple(p) for p in pts.tolist()]
    draw.line(flat, fill=_CASING, width=width + 2, joint="curve")
    draw.line(flat, fill=colour, width=width, joint="curve")


def _swatch(draw, x: int, y: int, dashed: bool) -> None:
    """The legend's sample of a line style, 24 px wide, centred on row ``y``."""
    pts = np.array([[x + 1.0, y], [x + 23.0, y]])
    if dashed:
        for d in _dashes(pts, *_DASH):
            _line(draw, d, ESTIMATE_COLOUR, _ESTIMATE_WIDTH)
    else:
        _line(draw, pts, TRUE_COLOUR, _TRUE_WIDTH)


def _legend_layout(entries: list[tuple[bool | None, str]], width: int) -> list[list[tuple[int, bool | None, str]]]:
    """Entries (dashed / solid / None: text alone, label) packed into lines of ``width`` px:
    each line a list of (x, style, label)."""
    font, lines, x = _font(), [[]], 6
    for style, label in entries:
        w = (0 if style is None else 30) + int(math.ceil(font.getlength(label)))
        if x > 6 and x + w > width - 6:
            lines.append([])
            x = 6
        lines[-1].append((x, style, label))
        x += w + 18
    return lines


def _caption_lines(caption: str, width: int) -> list[str]:
    """``caption``'s parts (split at " | ") packed into lines of ``width`` px."""
    font, lines = _font(), []
    for part in caption.split(" | ") if caption else []:
        if lines and font.getlength(lines[-1] + " | " + part) <= width - 12:
            lines[-1] += " | " + part
        else:
            lines.append(part)
    return lines


def _draw_legend(draw, lines, caption: list[str]) -> None:
    font, y = _font(), 2
    for text in caption:
        draw.text((6, y), text, fill=_TEXT, font=font)
        y += _LINE_PX
    for line in lines:
        for x, style, label in line:
            if style is not None:
                _swatch(draw, x, y + _LINE_PX // 2 - 1, style)
                x += 30
            draw.text((x, y), label, fill=_TEXT, font=font)
        y += _LINE_PX


def _tick_step(width_px: int, scale: int) -> int:
    """A 1-2-5 step (sensor px) that puts the labelled ticks at least 80 picture px apart."""
    raw = 80.0 / scale
    for mag in (10 ** k for k in range(0, 12)):
        for m in (1, 2, 5):
            if m * mag >= raw:
                return m * mag
    return max(1, width_px)


def _draw_scale(draw, top: int, sensor_width: int, scale: int) -> None:
    """Ticks and labels of the sensor's pixel coordinate (eta_x) below the frame."""
    font, step = _font(), _tick_step(sensor_width, scale)
    for v in range(0, sensor_width + 1, step):
        x = v * scale + (scale - 1) / 2.0
        draw.line([(x, top), (x, top + 4)], fill=_TEXT, width=1)
        label = f"{v} px" if v == 0 else str(v)
        w = font.getlength(label)
        draw.text((min(max(x - w / 2, 2), sensor_width * scale - w - 2), top + 4), label, fill=_TEXT, font=font)


def video_frame(frame, true_path=None, *, saturation: float | None = None, estimated=None,
                estimate_label: str = "estimated path", true_label: str = "true exposure path",
                caption: str = "") -> np.ndarray:
    """One video frame: ``frame`` in grey with its true and estimated paths and a legend.

    The true path is a solid red line, the estimated one a dashed cyan line drawn over it
    (the truth shows through the gaps where they coincide), both on a black casing. A row
    sensor's frame is stretched to 64 rows and its paths drawn with time running down the
    rows (the streak's history); a 2-D sensor's paths are drawn at their pixels. Sensors
    narrower than 320 px are scaled up by whole pixels. A band above holds ``caption`` and
    the legend, one below the pixel scale of eta_x; the sides are padded to multiples of
    16 px (H.264 writers need even sides, imageio's a multiple of 16).

    Args:
        frame: (H, W) counts.
        true_path: None or (Ne, 2) spot centres (px) of the frame's exposure, as
            ``Camera.positions`` gives them (the env's ``frame_path``).
        saturation: counts drawn white (None: the frame's maximum).
        estimated: None or an estimator's (Ne, 2) spot centres of the same exposure.
        estimate_label: the legend's words for ``estimated``.
        true_label: the legend's words for ``true_path``.
        caption: text above the legend (the frame's index and time, say); its parts,
            separated by ``" | "``, wrap onto more lines where the picture is narrow.

    Returns:
        The (h, w, 3) uint8 picture; on the 1 x 1600 row sensor 112 x 1600, 128 x 1600 with
        a one-line caption.

    Raises:
        ImportError: Pillow is missing (the message says what to install).
        InvalidInputError: ``frame`` or a path holds something not real, a label not a str.
        ValueError: ``frame`` not a finite (H, W) array, a path not finite (Ne, 2).
    """
    Image, ImageDraw = _pillow()
    for name, text in (("estimate_label", estimate_label), ("true_label", true_label), ("caption", caption)):
        if not isinstance(text, str):
            raise InvalidInputError(f"video_frame: {name} must be a str, got {text!r}")
    grey = frame_picture(frame, None, saturation)  # validates the frame
    H, W = np.shape(frame)
    true, est = _path("true_path", true_path), _path("estimated", estimated)
    scale = max(1, -(-_MIN_WIDTH // W))
    image = np.repeat(grey, scale, axis=1) if H == 1 else np.repeat(np.repeat(grey, scale, 0), scale, 1)
    rows, width = image.shape[:2]
    entries = [(False, true_label)] + ([(True, estimate_label)] if est is not None else [])
    entries.append((None, "time runs down the exposure" if H == 1 else "eta_x across, eta_y down"))
    lines, captions = _legend_layout(entries, width), _caption_lines(caption, width)
    top = 4 + _LINE_PX * (len(lines) + len(captions))
    height = top + rows + _LINE_PX + 6
    canvas = Image.new("RGB", (-(-width // _BLOCK) * _BLOCK, -(-height // _BLOCK) * _BLOCK), _BAND)
    canvas.paste(Image.fromarray(image), (0, top))
    draw = ImageDraw.Draw(canvas)
    if true is not None:
        _line(draw, _points(true, H == 1, top, rows, scale, width), TRUE_COLOUR, _TRUE_WIDTH)
    if est is not None:  # last: over the truth
        for dash in _dashes(_points(est, H == 1, top, rows, scale, width), *_DASH):
            _line(draw, dash, ESTIMATE_COLOUR, _ESTIMATE_WIDTH)
    draw.rectangle([0, 0, canvas.width, top - 1], fill=_BAND)  # a path off the frame stays off the bands
    draw.rectangle([0, top + rows, canvas.width, canvas.height], fill=_BAND)
    _draw_legend(draw, lines, captions)
    _draw_scale(draw, top + rows, W, scale)
    return np.array(canvas)


def _moviepy_writer():
    """moviepy's streaming ffmpeg writer, or an ImportError that says what to install."""
    try:
        from moviepy.video.io.ffmpeg_writer import FFMPEG_VideoWriter
    except ImportError:
        raise ImportError(f"RecordCameraVideo needs moviepy to write MP4 videos: {MOVIEPY_HINT}") from None
    _pillow()
    return FFMPEG_VideoWriter


def _every(every) -> str | int:
    if isinstance(every, str):
        if every != "frame":
            raise ValueError(f"RecordCameraVideo: every must be 'frame' or an integer M >= 1 (agent steps), "
                             f"got {every!r}")
        return every
    return integer("RecordCameraVideo: every", every, 1)


def _name_prefix(prefix) -> str:
    if not isinstance(prefix, str):
        raise InvalidInputError(f"RecordCameraVideo: name_prefix must be a str, got {prefix!r}")
    if not prefix or prefix.startswith(".") or any(c in prefix for c in ("/", "\\", "\0", os.sep)):
        raise ValueError(f"RecordCameraVideo: name_prefix must be a plain file name (no path, not hidden), "
                         f"got {prefix!r}")
    return prefix


def _folder(video_folder) -> str:
    if not isinstance(video_folder, (str, os.PathLike)) or isinstance(video_folder, bytes):
        raise InvalidInputError(f"RecordCameraVideo: video_folder must be a path, got {video_folder!r}")
    folder = os.path.abspath(os.fspath(video_folder))
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise ValueError(f"RecordCameraVideo: video_folder {os.fspath(video_folder)!r} exists and is not a directory")
    return folder


class RecordCameraVideo(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Record episodes of ``TipTiltMirror-v0`` as MP4 videos, one picture per camera frame.

    Each picture is :func:`video_frame` of the env's latest delivered frame and its true
    exposure path, captioned with the frame's index, its exposure times and the fast step
    it is shown at. ``every="frame"``: one picture per delivered camera frame, played at
    the camera's rate ``1 / (N Tf)`` (2.5 frames/s on the defaults: real time); an episode
    of J frames is J pictures whatever ``control_steps`` is. ``every=M``: one picture at
    ``reset()`` and one every M agent steps, played at ``1 / (M control_steps Tf)``; the
    pictures between two frames then show the same frame (``frame_age`` grows).

    The video of episode i is ``<video_folder>/<name_prefix>-episode-<i>.mp4``, written
    when the episode ends (terminated or truncated), at the next ``reset()`` or at
    ``close()`` for one cut short. Pictures stream into ffmpeg as they are drawn (no
    episode is held in memory); the file is written under a temporary name in
    ``video_folder`` and renamed into place, so a reader never sees half a video. The
    temporaries are :mod:`blur_env.files`' (``.<name>.<pid>-<random>.tmp``): one a killed run
    left is removed when that video is next written, one a live process is writing never.
    A target that exists and is not a regular file (after following symlinks) is refused
    when its episode starts, never replaced.
    :attr:`videos` lists the files written.

    Size (H.264, 1600 x 128 pictures, measured on the default row sensor): 15 kB for 2
    camera frames, 93 kB for 30 (a default episode), about 12 MB of memory while
    recording; Gymnasium's ``RecordVideo`` of the same episode with ``control_steps=1``
    takes 12 000 pictures and holds them in memory (0.3 MB each).

    Needs moviepy (and Pillow, which it brings): ``pip install "gymnasium[other]"``.

    Args:
        env: a ``TipTiltMirror-v0`` env (any render mode) or a wrapper of one.
        video_folder: the folder for the videos (created if missing).
        every: ``"frame"`` or an integer M >= 1 (agent steps between pictures).
        episode_trigger: which episodes to record, ``episode_id -> bool`` (None:
            Gymnasium's capped cubic schedule, episodes 0, 1, 8, 27, ..., then every 1000th).
        name_prefix: the files' name prefix (a plain file name).
        fps: the video's frames per second (None: real time, as above).

    Raises:
        ImportError: moviepy (or Pillow) is missing; the message names
            ``pip install "gymnasium[other]"``.
        InvalidInputError: ``env`` is no TipTiltMirrorEnv; an argument of the wrong kind.
        ValueError: ``every`` below 1 or another string, ``fps`` not > 0, ``name_prefix``
            not a plain file name, ``video_folder`` an existing non-directory.
    """

    def __init__(self, env: gym.Env, video_folder: str | os.PathLike, every: str | int = "frame", *,
                 episode_trigger: Callable[[int], bool] | None = None, name_prefix: str = "camera",
                 fps: float | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, video_folder=video_folder, every=every,
                                                 episode_trigger=episode_trigger, name_prefix=name_prefix, fps=fps)
        gym.Wrapper.__init__(self, env)
        self._writer_class = _moviepy_writer()
        base = env.unwrapped
        if not isinstance(base, TipTiltMirrorEnv):
            raise InvalidInputError(f"RecordCameraVideo needs a TipTiltMirrorEnv (or a wrapper of one), got {env!r}")
        self.every = _every(every)
        if episode_trigger is not None and not callable(episode_trigger):
            raise InvalidInputError(f"RecordCameraVideo: episode_trigger must be None or a function of the "
                                    f"episode index, got {episode_trigger!r}")
        if episode_trigger is None:
            from gymnasium.utils.save_video import capped_cubic_video_schedule as episode_trigger
        self.episode_trigger = episode_trigger
        self.name_prefix = _name_prefix(name_prefix)
        t = base.timing
        real_time = 1.0 / (t.frame_steps * t.tf) if self.every == "frame" else 1.0 / (
            self.every * base.control_steps * t.tf)
        self.frames_per_sec = real_time if fps is None else number("RecordCameraVideo: fps", fps, positive=True)
        self.video_folder = _folder(video_folder)
        os.makedirs(self.video_folder, exist_ok=True)
        self.episode_id = -1
        #: the videos written, in order (absolute paths)
        self.videos: list[str] = []
        self._writer = None
        self._tmp: str | None = None
        self._target: str | None = None
        self._count = 0  # pictures in the video being written
        self._recording = False
        self._steps = 0
        self._shown = -1  # the frame index of the last picture (every="frame")

    @property
    def recording(self) -> bool:
        """Whether the current episode is being recorded."""
        return self._recording

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env; finish the video of an episode cut short and start the next one's."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._finish()
        self.episode_id += 1
        self._steps, self._shown = 0, -1
        if self.episode_trigger(self.episode_id):
            self._start()
            if self.every != "frame":
                self._capture()
        return obs, info

    def step(self, action):
        """Step the env; take a picture on a new camera frame (or every M steps); write the
        video when the episode ends."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self._recording:
            base = self.env.unwrapped
            due = base.frame_index != self._shown if self.every == "frame" else self._steps % self.every == 0
            if due:
                self._capture()
            if terminated or truncated:
                self._finish()
        return obs, reward, terminated, truncated, info

    def close(self):
        """Write the video of an episode in progress, then close the env."""
        try:
            self._finish()
        finally:
            super().close()

    def __del__(self):
        # dropped without close(): the episode in progress is lost, its temporary removed
        if getattr(self, "_writer", None) is not None or getattr(self, "_tmp", None) is not None:
            try:
                gym.logger.warn("RecordCameraVideo: an unfinished video was not saved (call close())")
                self._abandon()
            except Exception:  # at interpreter exit os or the logger may be gone
                pass

    # recording ------------------------------------------------------------------------------
    def _start(self) -> None:
        # the temporary of blur_env.files (named with this process's id, so that a later write
        # of the same video removes it once this process is gone, never while it writes); the
        # target is refused here if it exists and is not a regular file
        self._target = os.path.join(self.video_folder, f"{self.name_prefix}-episode-{self.episode_id}.mp4")
        self._tmp = new_temporary(self._target)
        self._recording, self._count = True, 0

    def _caption(self, base: TipTiltMirrorEnv) -> str:
        j, k, t = base.frame_index, base.fast_steps, base.timing
        if j < 0:
            return f"no frame delivered yet | fast step {k} ({k * t.tf:.3f} s)"
        t0 = t.frame_start(j) * t.tf
        return (f"frame_index {j} | exposed {t0:.3f}-{t0 + t.exposure_steps * t.tf:.3f} s | shown at fast step {k} "
                f"({k * t.tf:.3f} s)")

    def _capture(self) -> None:
        base = self.env.unwrapped
        j = base.frame_index
        picture = video_frame(base.frame, base.frame_path if j >= 0 else None, saturation=base.camera.saturation,
                              caption=self._caption(base))
        if self._writer is None:
            h, w = picture.shape[:2]
            # the temporary's name ends in .tmp: the container is named, not guessed from it
            self._writer = self._writer_class(self._tmp, (w, h), self.frames_per_sec, codec="libx264",
                                              ffmpeg_params=["-f", "mp4"])
        try:
            self._writer.write_frame(picture)
        except OSError:
            self._abandon()
            raise
        self._count += 1
        self._shown = j

    def _finish(self) -> None:
        """Close the video being recorded and rename it into place (nothing for no picture)."""
        if not self._recording:
            return
        self._recording = False
        if self._writer is None:
            gym.logger.warn(f"RecordCameraVideo: episode {self.episode_id} gave no picture; no video written")
            self._abandon()
            return
        try:
            self._writer.close()
            self._writer = None
            commit_temporary(self._tmp, self._target)
            self._tmp = None
        finally:
            self._abandon()
        self.videos.append(os.path.realpath(self._target))

    def _abandon(self) -> None:
        """Stop the writer and remove its temporary file (after a failure, or when done)."""
        if self._writer is not None:
            try:
                self._writer.close()
            except OSError:
                pass
            self._writer = None
        if self._tmp is not None:
            try:
                os.unlink(self._tmp)
            except FileNotFoundError:
                pass
            self._tmp = None
        self._recording = False

