"""Per-call memory limit: estimate what a call needs before allocating it.

Every builder of a large array (frame stacks, packed frames, window starts,
a database read from disk) computes the bytes it is about to allocate and
calls :func:`check_allocation` first, so an impossible request (a 1 ns window
over a second of events, a crafted file declaring 10^9 frames) is refused
with the numbers instead of failing deep inside numpy with ``MemoryError``
after minutes of swapping.

The limit is per call and per array, **half the physical memory** of the
machine by default (read at run time), or the value of the environment
variable ``FLASH_JAX_MAX_BYTES`` (bytes, or with a unit: ``500MB``, ``8GiB``).
A reference database has at most :data:`MAX_REFERENCES` frames: match
indices are int32.
"""

from __future__ import annotations

import os
import re

from .checks import check_int

__all__ = [
    "MAX_BYTES_ENV",
    "MAX_REFERENCES",
    "MemoryLimitError",
    "check_allocation",
    "format_bytes",
    "memory_limit_bytes",
]

#: Environment variable overriding the per-call memory limit.
MAX_BYTES_ENV = "FLASH_JAX_MAX_BYTES"
#: Largest number of references in one database (match indices are int32).
MAX_REFERENCES = 2**31 - 1

_FALLBACK_BYTES = 8 << 30  # where the physical memory cannot be read
_UNITS = {
    "": 1,
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}
_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zA-Z]*)\s*$")


class MemoryLimitError(ValueError, MemoryError):
    """A call would allocate more than :func:`memory_limit_bytes`.

    Both a ValueError (bad input: change the option named in the message) and
    a MemoryError (code that handles running out of memory catches it too).
    """


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def memory_limit_bytes() -> int:
    """The per-call limit in bytes: ``$FLASH_JAX_MAX_BYTES`` or half the physical memory.

    Raises:
      ValueError: the environment variable is set but not a size.
    """
    text = os.environ.get(MAX_BYTES_ENV)
    if text is None or not text.strip():
        phys = _physical_memory()
        return phys // 2 if phys else _FALLBACK_BYTES
    m = _SIZE.match(text)
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS:
        raise ValueError(f"{MAX_BYTES_ENV}={text!r} is not a size; use bytes or e.g. 500MB, 8GiB")
    value = float(m.group(1)) * _UNITS[unit]
    if not value >= 1:
        raise ValueError(f"{MAX_BYTES_ENV}={text!r} must be at least 1 byte")
    return int(value)


def format_bytes(n: int | float) -> str:
    """``1.5 GB``-style label (powers of 1000)."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def check_allocation(
    what: str, count: int, bytes_each: int, *, unit: str, advice: str, fixed_bytes: int = 0
) -> int:
    """Refuse ``count * bytes_each + fixed_bytes`` bytes above :func:`memory_limit_bytes`.

    Args:
      what: what is being built, e.g. ``"packed frames"``.
      count: number of items (windows, frames).
      bytes_each: bytes per item.
      unit: the items' name, e.g. ``"windows"``.
      advice: what the caller can change, e.g. ``"use a longer window_us"``.
      fixed_bytes: bytes needed besides the items (a scratch block).

    Returns:
      The total bytes (a Python int: no overflow).

    Raises:
      TypeError: ``count``, ``bytes_each`` or ``fixed_bytes`` not an integer.
      ValueError: one of them negative.
      MemoryLimitError: the total exceeds the limit; the message names the
        count, the bytes, the limit and ``advice``.
    """
    count = check_int("count", count, minimum=0)
    bytes_each = check_int("bytes_each", bytes_each, minimum=0)
    fixed_bytes = check_int("fixed_bytes", fixed_bytes, minimum=0)
    total = count * bytes_each + fixed_bytes
    limit = memory_limit_bytes()
    if total > limit:
        scratch = f" + {format_bytes(int(fixed_bytes))} scratch" if fixed_bytes else ""
        raise MemoryLimitError(
            f"{what}: {int(count):,} {unit} x {int(bytes_each):,} B{scratch} = "
            f"{format_bytes(total)} "
            f"exceeds the per-call memory limit of {format_bytes(limit)} "
            f"(set {MAX_BYTES_ENV} to change it); {advice}"
        )
    return total
