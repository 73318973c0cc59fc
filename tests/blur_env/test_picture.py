"""frame_picture: the uint8 picture of a frame with its path."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import InvalidInputError
from blur_env.picture import frame_picture


def test_row_sensor_picture_is_stretched_with_the_path_in_red():
    frame = np.zeros((1, 50))
    frame[0, 20] = 10.0
    pos = np.column_stack([np.linspace(10, 30, 8), np.zeros(8)])
    pic = frame_picture(frame, pos)
    assert pic.shape == (64, 50, 3) and pic.dtype == np.uint8
    assert (pic == (255, 40, 40)).all(axis=2).sum() == 8


def test_far_off_points_are_dropped():
    pic = frame_picture(np.ones((8, 8)), [[1e300, -1e300], [3.0, 3.0]])
    assert (pic == (255, 40, 40)).all(axis=2).sum() == 1


@pytest.mark.parametrize(
    ("frame", "positions", "exc", "match"),
    [
        ("a", None, InvalidInputError, "frame"),
        (np.zeros((2, 2), bool), None, InvalidInputError, "frame"),
        (np.zeros(4), None, ValueError, "frame must be a non-empty"),
        (np.full((2, 2), np.nan), None, ValueError, "frame must be finite"),
        (np.zeros((2, 2)), [["a", 1]], InvalidInputError, "positions"),
        (np.zeros((2, 2)), [[1.0, 2.0, 3.0]], ValueError, r"positions must be \(Ne, 2\)"),
        (np.zeros((2, 2)), [[np.nan, 1.0]], ValueError, "positions must be finite"),
    ],
)
def test_bad_input(frame, positions, exc, match):
    with pytest.raises(exc, match=match):
        frame_picture(frame, positions)
