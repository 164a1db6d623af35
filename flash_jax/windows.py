"""Exact time windows.

A stream is cut into disjoint, half-open windows of duration ``delta``:
window ``i`` holds the events with ``t_start + i*delta <= t < t_start + (i+1)*delta``
(the paper writes ``(t_i, t_i + delta]``; flash_jax uses the half-open
``[start, end)`` convention everywhere). Frames are stamped with their window
**start**.

Durations are kept as :class:`fractions.Fraction` microseconds, so 15.625 µs
(= 125/8 µs) is exact: window membership is computed with integer arithmetic
``i = floor((t - t_start) * den / num)`` and never drifts, however many
windows there are. Durations can be given as numbers of microseconds (int,
float, Fraction, Decimal) or as strings with a unit: ``"15.625us"``,
``"0.125ms"``, ``"1s"``.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from decimal import Decimal
from fractions import Fraction
from numbers import Rational

import numpy as np

from .checks import check_number, is_int
from .limits import check_allocation

__all__ = [
    "MAX_WINDOW_DENOMINATOR",
    "MAX_WINDOW_US",
    "WindowGrid",
    "as_window_us",
    "format_window",
    "whole_us",
    "window_grid",
]

_UNITS = {
    "ns": Fraction(1, 1000),
    "us": Fraction(1),
    "µs": Fraction(1),
    "ms": Fraction(1000),
    "s": Fraction(1_000_000),
}
_DURATION = re.compile(r"^\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ns|us|µs|ms|s)?\s*$")
_INT64_SAFE = 2**62
STARTS_PEAK_BYTES = 24  #: peak bytes per window of WindowGrid.starts_us (three 8-byte arrays)
_INT64_LIMIT = 2**63


def as_window_us(value) -> Fraction:
    """A window duration as an exact number of microseconds.

    The one parser of window durations: frames, the database, evaluation,
    metrics, the online localizer and every CLI option go through it.

    Args:
      value: microseconds as int, float, Fraction or Decimal (a float is
        read by its shortest decimal representation, so ``15.625`` and
        ``0.1`` mean exactly what they say), or a string with a unit
        ``"15.625us"``, ``"0.125ms"``, ``"1s"``, ``"500ns"`` (no unit = µs).

    Returns:
      The duration as a positive :class:`fractions.Fraction` of microseconds,
      at most :data:`MAX_WINDOW_US` (float64's largest value: results report
      windows as float64) and with a denominator of at most
      :data:`MAX_WINDOW_DENOMINATOR` = 2**62 (windows are cut with the int64
      arithmetic ``(t - t_start) * den // num``, which a larger denominator
      overflows for every span of 1 µs or more). Any duration in that range is
      accepted; a window longer than the stream simply has no complete window.

    Raises:
      ValueError: zero, negative, NaN, infinite, unparsable, too long or too
        fine durations (``"1e400us"``, ``"1e-400us"``), the message naming
        the window as given.
      TypeError: an unsupported type (bool, complex, None, ...).
    """
    label = _label(value)
    if isinstance(value, bool | np.bool_):
        raise TypeError(f"a window duration cannot be a bool, got {label}")
    if isinstance(value, str):
        match = _DURATION.match(value)
        if match is None:
            raise ValueError(
                f"cannot parse window duration {label}; use a positive number with a unit, "
                "e.g. '15.625us', '0.125ms', '1s'"
            )
        number, unit = match.groups()
        result = _exact_decimal(Decimal(number), label) * _UNITS[unit or "us"]
    elif isinstance(value, Rational):
        result = Fraction(value)
    elif isinstance(value, Decimal):
        if not value.is_finite():
            raise ValueError(f"window duration must be finite, got {label}")
        result = _exact_decimal(value, label)
    elif isinstance(value, float | np.floating):
        if not np.isfinite(value):
            raise ValueError(f"window duration must be finite, got {label}")
        as_float = float(value)  # a longdouble beyond float64's range becomes inf or 0
        if value != 0 and (as_float == 0 or not np.isfinite(as_float)):
            raise _out_of_range(label, too_long=as_float != 0)
        result = Fraction(repr(as_float))
    elif isinstance(value, np.integer):
        result = Fraction(int(value))
    else:
        raise TypeError(
            f"window duration must be a number or a string, got {type(value).__name__} {label}"
        )
    if result <= 0:
        raise ValueError(f"window duration must be positive, got {label}")
    if result > MAX_WINDOW_US:
        raise _out_of_range(label, too_long=True)
    if result.denominator > MAX_WINDOW_DENOMINATOR:
        raise _out_of_range(label, too_long=False)
    return result


#: Longest window duration (µs): float64's largest finite value.
MAX_WINDOW_US = Fraction(sys.float_info.max)
#: Largest denominator of a window duration in µs (exact int64 window arithmetic).
MAX_WINDOW_DENOMINATOR = 2**62
# Decimal exponents beyond these are out of range whatever the digits (float64 ~1.8e308;
# a value below 10**-19 has a denominator above 2**62): refused before any 10**huge.
_MAX_EXPONENT = 320
_MIN_EXPONENT = -30


def _exact_decimal(value: Decimal, label: str) -> Fraction:
    """``value`` as a Fraction, refusing exponents out of range before building it."""
    if value.is_zero() or value < 0:
        raise ValueError(f"window duration must be positive, got {label}")
    exponent = value.adjusted()  # value = d.ddd * 10**exponent
    if exponent > _MAX_EXPONENT or exponent < _MIN_EXPONENT:
        raise _out_of_range(label, too_long=exponent > 0)
    try:
        return Fraction(value)
    except (ValueError, ArithmeticError):  # e.g. more digits than int() converts
        raise ValueError(f"window duration {label} has too many digits") from None


def _out_of_range(label: str, *, too_long: bool) -> ValueError:
    if too_long:
        return ValueError(
            f"window duration {label} is too long: at most {float(MAX_WINDOW_US):.4g} us "
            "(float64's range; a window longer than the stream is allowed and simply "
            "holds no complete window)"
        )
    return ValueError(
        f"window duration {label} is too fine: as a fraction num/den of a microsecond "
        f"its denominator must be at most 2**62, which exact int64 window arithmetic "
        f"needs (e.g. '1e-18us' is the finest power of ten)"
    )


def _label(value) -> str:
    """``repr(value)`` for messages, shortened (a Fraction may have thousands of digits)."""
    try:
        text = repr(value)
    except ValueError:  # int too large to print
        text = f"<{type(value).__name__} too large to print>"
    return text if len(text) <= 60 else text[:45] + "..." + text[-10:]


def format_window(window_us) -> str:
    """A human label for a duration: ``0.125 ms``, ``15.625 us``, ``1 s``."""
    w = as_window_us(window_us)
    for unit, scale in (("s", 1_000_000), ("ms", 1000), ("us", 1)):
        if w >= scale:
            value = w / scale
            text = f"{float(value):.6g}"
            return f"{text} {unit}"
    return f"{float(w) * 1000:.6g} ns"


@dataclass(frozen=True)
class WindowGrid:
    """Disjoint half-open windows ``[t_start + i*window_us, t_start + (i+1)*window_us)``.

    Attributes:
      t_start: start of window 0, integer microseconds.
      window_us: duration, exact Fraction of microseconds.
      n_windows: number of complete windows.
    """

    t_start: int
    window_us: Fraction
    n_windows: int

    def starts_us(self, *, indices=None) -> np.ndarray:
        """Window start times, float64 µs, shape ``(n_windows,)`` (or of ``indices``).

        Each start is computed from its integer index (``t_start + i*num/den``),
        so there is no accumulated drift; the only error is float64 rounding of
        the final value (exact for whole-µs starts up to 2**53 µs).

        Args:
          indices: optional int64 window indices (default: all windows);
            memory O(len(indices)).

        Memory: at most ``STARTS_PEAK_BYTES`` (24) bytes per window at the
        peak, the 8-byte result included.

        Raises:
          MemoryLimitError: those bytes exceed the per-call limit
            (:mod:`flash_jax.limits`).
        """
        if indices is None:
            check_allocation(
                "window starts",
                self.n_windows,
                STARTS_PEAK_BYTES,
                unit="windows",
                advice="use a longer window or a shorter time span",
            )
            i = np.arange(self.n_windows, dtype=np.int64)
        else:
            i = np.asarray(indices, dtype=np.int64)
        num, den = self.window_us.numerator, self.window_us.denominator
        if num >= _INT64_SAFE or (i.size and int(i.max()) * num >= _INT64_SAFE):
            # exact in Python integers (rare: huge windows or indices)
            return np.array(
                [float(self.t_start + Fraction(int(k) * num, den)) for k in i], dtype=np.float64
            )
        # the same float operations as (t_start + whole) + rest / den, with at most three
        # 8-byte arrays alive at once (STARTS_PEAK_BYTES)
        prod = i * num if indices is not None else np.multiply(i, num, out=i)
        del i
        whole, rest = np.divmod(prod, den)
        del prod
        whole += self.t_start
        out = whole.astype(np.float64)
        del whole
        frac = rest.astype(np.float64)
        del rest
        frac /= den
        out += frac
        return out

    def index_of(self, t: np.ndarray) -> np.ndarray:
        """Window index ``floor((t - t_start) / window_us)`` of integer µs times (int64).

        Times before ``t_start`` give negative indices; callers filter
        ``0 <= i < n_windows``.
        """
        t = np.asarray(t, dtype=np.int64)
        num, den = self.window_us.numerator, self.window_us.denominator
        if t.size == 0:
            return np.zeros(t.shape, dtype=np.int64)
        # the span in Python integers: t - t_start can overflow int64 itself
        span = max(abs(int(t.min()) - self.t_start), abs(int(t.max()) - self.t_start))
        if span * den > _INT64_SAFE:
            raise ValueError(
                f"time span {span} us with window {self.window_us} us overflows "
                "exact int64 window arithmetic; use a window with a smaller denominator"
            )
        rel = t - np.int64(self.t_start)
        if num > _INT64_SAFE:  # |rel * den| < num: every time is in window 0 or -1
            return np.where(rel >= 0, 0, -1).astype(np.int64)
        return (rel * den) // num

    def time_range_us(self) -> tuple[int, Fraction]:
        """``(t_start, t_end)`` covered by the complete windows (end exclusive, exact)."""
        return self.t_start, self.t_start + self.n_windows * self.window_us


def window_grid(events_t: np.ndarray, window_us, *, t_start=None, t_end=None) -> WindowGrid:
    """The complete windows of a stream.

    Args:
      events_t: sorted int64 timestamps (µs), shape ``(n,)``.
      window_us: window duration (see :func:`as_window_us`).
      t_start: start of window 0 (µs, int); default: the first event.
      t_end: end of the covered span (µs, exclusive); default: the last
        event + 1 µs. Only windows ending at or before ``t_end`` are kept
        (the incomplete last window is dropped).

    Returns:
      A :class:`WindowGrid` (``n_windows`` may be 0).
    """
    window = as_window_us(window_us)
    t = np.asarray(events_t)
    if t_start is None:
        if t.size == 0:
            raise ValueError("t_start must be given for an empty event stream")
        t_start = int(t[0])
    if t_end is None:
        if t.size == 0:
            raise ValueError("t_end must be given for an empty event stream")
        t_end = int(t[-1]) + 1
    if t.size > 1 and t[-1] < t[0]:
        raise ValueError("event timestamps are not sorted (the last is before the first)")
    t_start = whole_us("t_start", t_start)
    t_end = whole_us("t_end", t_end, exclusive_end=True)
    if t_end < t_start:
        raise ValueError(f"t_end ({t_end}) is before t_start ({t_start})")
    n = int((t_end - t_start) // window)
    return WindowGrid(t_start=t_start, window_us=window, n_windows=n)


def whole_us(name, value, *, exclusive_end: bool = False) -> int:
    """``value`` as a Python int of µs within int64, or TypeError/ValueError naming ``name``.

    An exclusive end may be ``2**63`` (one past the largest int64 timestamp).
    """
    if is_int(value):
        result = int(value)  # exact for integers: no float round trip
    elif isinstance(value, float | np.floating):
        if not check_number(name, value).is_integer():
            raise ValueError(f"{name} must be a whole number of microseconds, got {value}")
        result = int(value)
    else:
        raise TypeError(f"{name} must be an integer number of microseconds, got {value!r}")
    if not -_INT64_LIMIT <= result < _INT64_LIMIT + exclusive_end:
        raise ValueError(f"{name} = {result} us does not fit int64 timestamps")
    return result
