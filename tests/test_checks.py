"""flash_jax.checks: the package's argument rules, each checked on the values users pass."""

import math
from fractions import Fraction

import numpy as np
import pytest

from flash_jax.checks import (
    check_bool,
    check_int,
    check_number,
    check_positive,
    check_size,
    is_int,
)

INTEGERS = [0, 7, -3, np.int64(5), np.uint8(200), np.int32(-1), 2**70]
NOT_INTEGERS = [True, False, np.bool_(True), 2.0, 2.5, np.float64(3.0), "2", None, math.nan, 1j]


@pytest.mark.parametrize("value", INTEGERS, ids=repr)
def test_integers_are_returned_as_python_ints(value):
    got = check_int("n", value)
    assert type(got) is int and got == int(value)
    assert is_int(value)


@pytest.mark.parametrize("value", NOT_INTEGERS, ids=repr)
def test_bools_floats_and_strings_are_not_integers(value):
    assert not is_int(value)
    with pytest.raises(TypeError, match=r"^n must be an integer, got "):
        check_int("n", value)
    with pytest.raises(TypeError, match=r"^n must be a positive integer, got "):
        check_positive("n", value)


@pytest.mark.parametrize(
    ("value", "bounds", "message"),
    [
        (-1, {"minimum": 0}, "workers must be >= 0, got -1"),
        (11, {"maximum": 10}, "workers must be <= 10, got 11"),
        (np.int64(0), {"minimum": 1, "maximum": 3}, "workers must be >= 1, got 0"),
    ],
)
def test_integer_bounds_name_the_argument_and_value(value, bounds, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        check_int("workers", value, **bounds)


def test_integer_bounds_are_inclusive():
    assert check_int("k", 0, minimum=0, maximum=0) == 0
    assert check_int("k", -(2**63), minimum=-(2**63)) == -(2**63)
    assert check_int("k", 2**63 - 1, maximum=2**63 - 1) == 2**63 - 1


@pytest.mark.parametrize("value", [0, -1, np.int16(-5)], ids=repr)
def test_positive_refuses_zero_and_negatives(value):
    with pytest.raises(ValueError, match=f"^step must be a positive integer, got {int(value)}$"):
        check_positive("step", value)


def test_positive_returns_a_python_int():
    got = check_positive("step", np.uint64(3))
    assert type(got) is int and got == 3


@pytest.mark.parametrize("value", [True, False, np.bool_(False)], ids=repr)
def test_flags_are_bools(value):
    got = check_bool("rac", value)
    assert type(got) is bool and got == bool(value)


@pytest.mark.parametrize("value", [0, 1, "yes", None, 1.0, np.int8(1)], ids=repr)
def test_flags_refuse_zero_one_and_strings(value):
    with pytest.raises(TypeError, match=r"^rac must be True or False, got "):
        check_bool("rac", value)


@pytest.mark.parametrize(
    "value", [0, 2.5, -1e300, np.float32(0.5), np.int64(4), Fraction(1, 3)], ids=repr
)
def test_finite_numbers_are_returned_as_floats(value):
    got = check_number("tolerance", value)
    assert type(got) is float and got == float(value)


@pytest.mark.parametrize("value", [True, np.bool_(False), "1", None, 1j, [1.0]], ids=repr)
def test_numbers_refuse_bools_strings_and_complex(value):
    with pytest.raises(TypeError, match=r"^tolerance must be a real number, got "):
        check_number("tolerance", value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float64("nan")], ids=str)
def test_numbers_must_be_finite(value):
    with pytest.raises(ValueError, match=r"^tolerance must be a finite number, got "):
        check_number("tolerance", value, minimum=0)


def test_number_bounds():
    assert check_number("r", 0, minimum=0) == 0.0
    with pytest.raises(ValueError, match=r"^r must be >= 0, got -0\.5$"):
        check_number("r", -0.5, minimum=0)
    with pytest.raises(ValueError, match=r"^speed must be > 0, got 0$"):
        check_number("speed", 0, positive=True)
    with pytest.raises(ValueError, match=r"^speed must be > 0, got -2\.0$"):
        check_number("speed", -2.0, positive=True)
    assert check_number("speed", 1e-300, positive=True) == 1e-300


@pytest.mark.parametrize(
    "value", [(86, 65), [86, 65], np.array([86, 65]), (np.uint16(1), np.int64(1))], ids=repr
)
def test_sizes_are_pairs_of_positive_ints(value):
    got = check_size("frame_size", value)
    assert got == (int(value[0]), int(value[1]))
    assert all(type(v) is int for v in got)


@pytest.mark.parametrize(
    "value", [(86.0, 65), (86, True), "86x65", 86, (86,), (86, 65, 1), None, iter((8, 6))], ids=str
)
def test_sizes_refuse_floats_bools_and_other_shapes(value):
    pair = r"^frame_size must be a pair \(width, height\) of integers"
    with pytest.raises(TypeError, match=pair):
        check_size("frame_size", value)


@pytest.mark.parametrize("value", [(0, 65), (86, -1)], ids=str)
def test_sizes_must_be_positive(value):
    with pytest.raises(ValueError, match=r"^frame_size must be positive, got \("):
        check_size("frame_size", value)


def test_the_checks_module_imports_nothing_from_the_package():
    # the bottom floor: every module may import it without a cycle
    import ast
    from pathlib import Path

    import flash_jax.checks

    tree = ast.parse(Path(flash_jax.checks.__file__).read_text())
    imported = [
        (node.level, node.module)
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom | ast.Import)
        and (getattr(node, "level", 0) or "flash_jax" in str(getattr(node, "module", "")))
    ]
    assert imported == []


def test_the_old_homes_are_the_same_functions():
    # events, search.checks and the readers keep their names working, without copies
    import flash_jax.events
    import flash_jax.search.checks

    assert flash_jax.events.check_int is check_int
    assert flash_jax.events.check_bool is check_bool
    assert flash_jax.search.checks.check_flag is check_bool
    assert flash_jax.search.checks.check_positive is check_positive
