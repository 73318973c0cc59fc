"""The exception classes (blur_env.errors): the kinds they are, the field they carry."""

from __future__ import annotations

import pickle

import pytest
from hypothesis import given
from hypothesis import strategies as st

from blur_env import GaussianKernel, Timing
from blur_env.errors import InvalidInputError, InvalidValueError, field_of


def test_the_hierarchy():
    assert issubclass(InvalidValueError, ValueError) and not issubclass(InvalidValueError, TypeError)
    assert issubclass(InvalidInputError, InvalidValueError)
    assert issubclass(InvalidInputError, ValueError) and issubclass(InvalidInputError, TypeError)


def test_the_field_is_optional_and_the_message_is_as_given():
    e = InvalidInputError("x must be a number, got 'a'")
    assert e.field is None and str(e) == "x must be a number, got 'a'" and e.args == ("x must be a number, got 'a'",)
    e = InvalidValueError("Timing.tf must be > 0, got 0.0", "Timing.tf")
    assert e.field == "Timing.tf" and str(e) == "Timing.tf must be > 0, got 0.0"


@pytest.mark.parametrize("cls", [InvalidValueError, InvalidInputError])
def test_errors_pickle_with_their_field(cls):
    """A process pool (a sweep's workers) hands errors back pickled: the field comes too."""
    back = pickle.loads(pickle.dumps(cls("Camera.bits must be <= 32, got 40", "Camera.bits")))
    assert type(back) is cls and back.field == "Camera.bits" and str(back) == "Camera.bits must be <= 32, got 40"


def test_relabel_replaces_the_leading_field_only():
    e = InvalidValueError("Timing.exposure_steps must be < Timing.frame_steps", "Timing.exposure_steps")
    assert e.relabel("timing.exposure_steps") == "timing.exposure_steps must be < Timing.frame_steps"
    # a message that does not start with its field (or has none) keeps its text, prefixed
    e = InvalidValueError("a pixel's counts must be at most 1e15", "Camera")
    assert e.relabel("camera") == "camera: a pixel's counts must be at most 1e15"
    assert InvalidValueError("bad").relabel("env") == "env: bad"


@given(field=st.text(min_size=1, max_size=20), rest=st.text(max_size=40), path=st.text(min_size=1, max_size=20))
def test_relabel_of_any_field(field, rest, path):
    e = InvalidValueError(field + rest, field)
    assert e.relabel(path) == path + rest


def test_field_of():
    assert field_of(InvalidValueError("m", "f")) == "f"
    assert field_of(ValueError("f must be")) is None and field_of(InvalidInputError("m")) is None
    e = ValueError("m")
    e.field = 3  # not a name
    assert field_of(e) is None


def test_the_constructors_errors_carry_their_field():
    with pytest.raises(InvalidValueError) as info:
        GaussianKernel(peak=-1.0)
    assert info.value.field == "GaussianKernel.peak"
    with pytest.raises(InvalidInputError) as info:
        Timing(frame_steps=2.5)
    assert info.value.field == "Timing.frame_steps"
