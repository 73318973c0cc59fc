"""Recordings: camera logs on disk, their format and their checks (docs/recording.md).

- :mod:`.archive`: :class:`~estimators.recording.archive.Recording` and its errors.
"""

from .archive import MAX_RECORDING_BYTES, Recording, RecordingError, RecordingKindError

__all__ = ["MAX_RECORDING_BYTES", "Recording", "RecordingError", "RecordingKindError"]
