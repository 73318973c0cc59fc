"""The exception rule: a value of the wrong kind raises InvalidInputError, one out of range ValueError."""

from __future__ import annotations

import dataclasses
import math
import warnings
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import (
    ModelWarning,
    check_fields,
    count_rule,
    flag,
    integer,
    is_real,
    model_context,
    number,
    real_array,
    real_rule,
    warn_model,
)

WRONG_KIND = ["1.5", b"1", True, np.True_, 1j, np.complex128(1.0), None, {}, [1.0], np.array([1.0]), object()]


def test_invalid_input_error_is_both_value_and_type_error():
    assert issubclass(InvalidInputError, ValueError)
    assert issubclass(InvalidInputError, TypeError)


@pytest.mark.parametrize("value", WRONG_KIND)
def test_number_rejects_the_wrong_kind(value):
    with pytest.raises(InvalidInputError, match=r"Foo\.bar must be a real number, got"):
        number("Foo.bar", value)


@pytest.mark.parametrize(
    ("value", "kw", "match"),
    [
        (float("nan"), {}, "finite"),
        (float("inf"), {}, "finite"),
        (10**400, {}, "finite"),
        (0.0, {"positive": True}, "> 0"),
        (-1.0, {"nonnegative": True}, ">= 0"),
        (2.0, {"limit": 1.0}, "at most 1 in magnitude"),
        (-2.0, {"limit": 1.0}, "at most 1 in magnitude"),
        (2.0, {"positive": True, "limit": 1.0}, "<= 1"),
    ],
)
def test_number_out_of_range_is_a_plain_value_error(value, kw, match):
    with pytest.raises(ValueError, match=match) as info:
        number("Foo.bar", value, **kw)
    assert not isinstance(info.value, InvalidInputError)
    assert "Foo.bar" in str(info.value)


@pytest.mark.parametrize("value", [1, 2.5, np.float32(2.5), np.int64(3), np.array(4.0), Fraction(1, 2)])
def test_number_accepts_real_scalars(value):
    assert number("x", value) == float(value)


@pytest.mark.parametrize("value", [1.0, True, np.bool_(False), "3", None])
def test_integer_rejects_the_wrong_kind(value):
    with pytest.raises(InvalidInputError, match="n must be an integer"):
        integer("n", value)


def test_integer_range():
    assert integer("n", np.int32(5), 1, 9) == 5
    with pytest.raises(ValueError, match=">= 1, got 0"):
        integer("n", 0, 1)
    with pytest.raises(ValueError, match="<= 9, got 10"):
        integer("n", 10, 1, 9)


@pytest.mark.parametrize(
    "value",
    [[0.5, True], np.array([True]), np.array([1j]), [1, None], ["1", "2"], "abc", [[1, 2], [3]], {"a": 1}],
)
def test_real_array_rejects_the_wrong_kind(value):
    with pytest.raises(InvalidInputError, match="state"):
        real_array("state", value)


def test_real_array_is_a_float_copy_and_checks_finiteness():
    src = np.arange(3)
    out = real_array("x", src)
    assert out.dtype == np.float64 and not np.shares_memory(out, src)
    np.testing.assert_array_equal(real_array("x", [[1, 2], [3, 4]]), [[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(ValueError, match="x must be finite"):
        real_array("x", [1.0, np.nan])
    assert np.isnan(real_array("x", [np.nan], finite=False)[0])


def test_is_real():
    assert is_real(1) and is_real(np.float16(1)) and is_real([[1, 2.0]]) and is_real(np.zeros(3))
    assert is_real(np.array([1.0, 2.0], dtype=object))
    assert not is_real(np.array([True, 1.0], dtype=object))
    assert not is_real([1, [2, "3"]])


def test_negative_zero_is_zero():
    v = number("std", -0.0, nonnegative=True)
    assert v == 0.0 and np.copysign(1.0, v) == 1.0
    np.random.default_rng(0).normal(0.0, v)  # numpy rejects a scale of -0.0


# every helper's error carries its field ---------------------------------------------------

FIELD_ERRORS = [
    (lambda n: number(n, "1.5"), InvalidInputError),
    (lambda n: number(n, [1.0]), InvalidInputError),
    (lambda n: number(n, math.nan), InvalidValueError),
    (lambda n: number(n, 0.0, positive=True), InvalidValueError),
    (lambda n: number(n, -1.0, nonnegative=True), InvalidValueError),
    (lambda n: number(n, 2.0, limit=1.0), InvalidValueError),
    (lambda n: integer(n, 1.0), InvalidInputError),
    (lambda n: integer(n, 0, 1), InvalidValueError),
    (lambda n: integer(n, 10, 1, 9), InvalidValueError),
    (lambda n: flag(n, 1), InvalidInputError),
    (lambda n: flag(n, "false"), InvalidInputError),
    (lambda n: real_array(n, [1, None]), InvalidInputError),
    (lambda n: real_array(n, [[1, 2], [3]]), InvalidInputError),
    (lambda n: real_array(n, [1.0, math.inf]), InvalidValueError),
    (lambda n: real_array(n, [10**400]), InvalidValueError),
]


@pytest.mark.parametrize(("call", "error"), FIELD_ERRORS)
@settings(max_examples=25)
@given(name=st.text(st.characters(categories=["L", "N"], include_characters="._[]: '"), min_size=1, max_size=30))
def test_every_helper_error_carries_its_field(call, error, name):
    """The ``name`` a helper is given is the error's ``field``, whatever it is, and the
    message starts with it: what a reader of a file relabels with its key path."""
    with pytest.raises(error) as info:
        call(name)
    assert info.value.field == name and str(info.value).startswith(f"{name} ")
    assert isinstance(info.value, ValueError) and isinstance(info.value, TypeError) == (error is InvalidInputError)
    assert info.value.relabel("camera.x") == "camera.x" + str(info.value)[len(name):]


def test_flag():
    assert flag("strict", True) is True and flag("strict", np.False_) is False
    with pytest.raises(InvalidInputError, match=r"^strict must be True or False, got 0$"):
        flag("strict", 0)


# ModelWarning and the context that names where a model comes from ---------------------------


def _a_constructor():
    warn_model("Plant.C", "is zero")  # stacklevel 2: the line that called the constructor


def test_warn_model_issues_one_filterable_category():
    assert issubclass(ModelWarning, RuntimeWarning)
    with pytest.warns(ModelWarning, match=r"^Plant.C is zero$") as record:
        _a_constructor()
    assert record[0].filename == __file__ and record[0].lineno != _a_constructor.__code__.co_firstlineno + 1
    assert record[0].message.field == "Plant.C"  # the field as an attribute, as errors carry it
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", ModelWarning)
        _a_constructor()


def _axis_1(field):
    """A reader's relabel: the plant's fields as the keys of ``[[plant.axis]]`` number 1."""
    return "plant.axis[1]" + field[len("Plant"):] if field.startswith("Plant.") else None


def test_model_context_relabels_the_field_and_prefixes_and_nests():
    with model_context("rec.npz"):
        with model_context("model", _axis_1):
            with pytest.warns(ModelWarning, match=r"^rec.npz: model: plant.axis\[1\].A is unstable$") as record:
                warn_model("Plant.A", "is unstable")
            assert record[0].message.field == "plant.axis[1].A"
            with pytest.warns(ModelWarning, match=r"^rec.npz: model: Camera.gain is useless$") as record:
                warn_model("Camera.gain", "is useless")  # a field the reader does not relabel keeps its name
            assert record[0].message.field == "Camera.gain"
        with pytest.warns(ModelWarning, match=r"^rec.npz: Plant.B is zero$") as record:
            warn_model("Plant.B", "is zero")
        assert record[0].message.field == "Plant.B"
    with pytest.warns(ModelWarning, match=r"^Plant.B is zero$"):
        warn_model("Plant.B", "is zero")  # the context is gone


def test_nested_relabels_apply_inner_first():
    """A recording's model read from a config: the inner reader's key path, then the outer's."""
    with model_context("rec.npz", lambda f: "model." + f if f.startswith("plant.") else None):
        with model_context("setup.toml", _axis_1):
            with pytest.warns(ModelWarning, match=r"^rec.npz: setup.toml: model.plant.axis\[1\].C is zero$") as rec:
                warn_model("Plant.C", "is zero")
    assert rec[0].message.field == "model.plant.axis[1].C"


def test_the_message_is_not_rewritten_where_it_repeats_a_class_name():
    """Only the field is relabelled: a value or an explanation that happens to spell the
    class's name is the user's text and stays as it was (a string replace rewrote it)."""
    with model_context("setup.toml", _axis_1):
        with pytest.warns(ModelWarning, match=r"^setup.toml: plant.axis\[1\].A is unstable \(see Plant.A's docs\)$"):
            warn_model("Plant.A", "is unstable (see Plant.A's docs)")


def test_a_model_warning_is_a_warning_with_or_without_its_field():
    assert ModelWarning("Plant.C is zero").field is None
    w = ModelWarning("Plant.C is zero", "Plant.C")
    assert (str(w), w.field) == ("Plant.C is zero", "Plant.C")


def test_model_context_is_per_thread():
    """Two loads at once (threads of a sweep) do not name each other's files."""
    import threading

    seen = {}

    def run(name):
        with model_context(name), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            barrier.wait()
            warn_model("Plant.C", "is zero")
        seen[name] = str(caught[0].message)

    barrier = threading.Barrier(2)
    threads = [threading.Thread(target=run, args=(n,)) for n in ("a.toml", "b.toml")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert seen == {"a.toml": "a.toml: Plant.C is zero", "b.toml": "b.toml: Plant.C is zero"}


# --- the dataclass field rules ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Settings:
    count: int = 2
    weight: float = 0.5


def _checked(**kwargs) -> _Settings:
    s = _Settings(**kwargs)
    check_fields(s, {"count": count_rule(1, 5), "weight": real_rule(above=0.0, below=1.0)})
    return s


def test_check_fields_normalizes_each_field_in_place():
    s = _checked(count=np.int64(3), weight=np.float32(0.25))
    assert (s.count, s.weight) == (3, 0.25) and type(s.count) is int and type(s.weight) is float


@pytest.mark.parametrize(("kwargs", "field", "kind"), [
    ({"count": 0}, "_Settings.count", InvalidValueError), ({"count": 6}, "_Settings.count", InvalidValueError),
    ({"count": 1.5}, "_Settings.count", InvalidInputError), ({"weight": 0.0}, "_Settings.weight", InvalidValueError),
    ({"weight": 1.0}, "_Settings.weight", InvalidValueError),
    ({"weight": float("nan")}, "_Settings.weight", ValueError),
    ({"weight": "x"}, "_Settings.weight", InvalidInputError),
])
def test_check_fields_refuses_a_field_naming_it(kwargs, field, kind):
    with pytest.raises(kind, match=field.replace(".", r"\.")) as exc:
        _checked(**kwargs)
    assert exc.value.field == field


def test_a_field_without_a_rule_is_a_bug_of_the_caller():
    with pytest.raises(KeyError):
        check_fields(_Settings(), {"count": count_rule()})


@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6))
def test_real_rule_bounds_are_inclusive_or_strict_as_named(x):
    inclusive, strict = real_rule(low=-1.0, high=1.0), real_rule(above=-1.0, below=1.0)
    ok = -1.0 <= x <= 1.0
    if ok:
        assert inclusive("x", x) == x
    else:
        with pytest.raises(InvalidValueError):
            inclusive("x", x)
    if -1.0 < x < 1.0:
        assert strict("x", x) == x
    else:
        with pytest.raises(InvalidValueError):
            strict("x", x)
