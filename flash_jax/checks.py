"""Argument checks of the whole package: one rule per kind of argument, in one place.

This module is the bottom floor: it imports nothing from flash_jax, so every
module (events, windows, frames, search, readers, CLI...) can use it.

Every check returns the value in its plain Python type (``int``, ``bool``,
``float``, a tuple of ints) or raises, naming the argument and showing the
value it got:

* ``TypeError`` for a value of the wrong type,
* ``ValueError`` for a value of the right type out of range.

The rules:

* **Integers** are Python or numpy integers. ``True``, ``2.0``, ``2.5``,
  ``"2"`` and NaN are refused, never truncated or rounded.
* **Flags** are Python or numpy bools. ``0``, ``1``, ``"yes"`` and None are
  refused.
* **Numbers** are real numbers (Python or numpy ints and floats,
  :class:`fractions.Fraction`) that are finite. Bools, strings and complex
  numbers are refused; NaN and infinities are out of range.
* **Sizes** are pairs ``(width, height)`` of positive integers.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

__all__ = [
    "check_bool",
    "check_int",
    "check_number",
    "check_positive",
    "check_size",
    "is_int",
]


def is_int(value) -> bool:
    """True for a Python or numpy integer that is not a bool (the package's integer rule)."""
    return not isinstance(value, bool | np.bool_) and isinstance(value, int | np.integer)


def check_int(name: str, value, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as a Python int within ``[minimum, maximum]`` (None = unbounded).

    Raises:
      TypeError: ``value`` is not an integer (see the module docstring).
      ValueError: ``value < minimum`` or ``value > maximum``.
    """
    if not is_int(value):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_positive(name: str, value) -> int:
    """``value`` as a Python int >= 1.

    Raises:
      TypeError: ``value`` is not an integer.
      ValueError: ``value < 1``.
    """
    if not is_int(value):
        raise TypeError(
            f"{name} must be a positive integer, got {value!r} ({type(value).__name__})"
        )
    if value < 1:
        raise ValueError(f"{name} must be a positive integer, got {int(value)}")
    return int(value)


def check_bool(name: str, value) -> bool:
    """``value`` as a Python bool.

    Raises:
      TypeError: ``value`` is not a Python or numpy bool (``0``/``1`` refused).
    """
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
    return bool(value)


def check_number(
    name: str, value, *, minimum: float | None = None, positive: bool = False
) -> float:
    """``value`` as a finite Python float, ``>= minimum`` and, with ``positive``, ``> 0``.

    Raises:
      TypeError: ``value`` is not a real number (bools and strings refused).
      ValueError: NaN, infinite, below ``minimum``, or not ``> 0`` with ``positive``.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, Real | np.integer | np.floating):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if positive and not result > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if minimum is not None and result < minimum:
        raise ValueError(f"{name} must be >= {minimum:g}, got {value!r}")
    return result


def check_size(name: str, value) -> tuple[int, int]:
    """``value = (width, height)`` as two Python ints >= 1.

    Raises:
      TypeError: not a pair (strings refused), or an element that is not an
        integer (``86.0`` is refused, not truncated).
      ValueError: an element below 1.
    """
    try:
        if isinstance(value, str | bytes) or not hasattr(value, "__len__"):
            raise TypeError
        width, height = value
    except (TypeError, ValueError):
        raise TypeError(
            f"{name} must be a pair (width, height) of integers, got {value!r}"
        ) from None
    for v in (width, height):
        if not is_int(v):
            raise TypeError(
                f"{name} must be a pair (width, height) of integers, got {value!r} "
                f"({type(v).__name__} {v!r})"
            )
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"{name} must be positive, got {(width, height)}")
    return width, height
