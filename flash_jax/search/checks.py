"""Argument checks shared by the search engine (and the count baselines).

Every check raises a TypeError for a value of the wrong type and a
ValueError for a value out of range, naming the argument and the value.

What a raw packed array can and cannot tell: a uint32 ``(n, n_words)`` array
carries its word count only. Frames of two sizes with the same word count
(80x70 = 5,600 pixels and 86x65 = 5,590 pixels both pack to 175 words) are
indistinguishable unless a pixel past the smaller frame is set. An index
that knows its frame size (built with ``frame_size``) therefore rejects
queries with any *padding bit* set (a bit past ``W * H``, see
:func:`check_padding`) and, when the caller states the queries' frame size,
a different one (:func:`check_frame_size`); queries of another size whose
padding bits happen to be zero cannot be detected from the array alone.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_bool, check_int, check_positive, is_int

MAX_PIXELS = 1 << 17  # the exact 2-limb comparison of ranking.compare holds up to here


def next_pow2(n: int) -> int:
    """The smallest power of two >= ``n`` (1 for ``n <= 1``)."""
    return 1 << max(0, int(n - 1).bit_length())


# the flag and integer rules of the whole package live in flash_jax.checks; the search
# engine's names for them stay: check_flag is check_bool, check_positive is imported above
check_flag = check_bool


def check_chunk(ref_chunk, *, minimum: int = 1, name: str = "ref_chunk") -> int:
    """``ref_chunk`` as an int; ValueError naming ``name`` unless a power of two >= ``minimum``."""
    value = check_int(name, ref_chunk)
    if value < minimum or value & (value - 1):
        need = "a positive power of two" if minimum <= 1 else f"a power of two >= {minimum}"
        raise ValueError(f"{name} must be {need}, got {ref_chunk!r}")
    return value


def check_top_k(k, n_refs: int, *, name: str = "k") -> int:
    """``k`` (None = 1) as an int, or ValueError unless ``1 <= k <= n_refs``."""
    value = 1 if k is None else k
    if not is_int(value):
        raise TypeError(f"{name} must be a positive integer or None, got {k!r}")
    if value < 1:
        raise ValueError(f"{name} must be a positive integer or None, got {k!r}")
    if value > n_refs:
        raise ValueError(f"{name}={value} exceeds the database size {n_refs}")
    return int(value)


def check_same_words(
    query_words: int, ref_words: int, refs: str = "the references have", frame_size=None
) -> None:
    """ValueError unless queries and references have the same words per packed frame.

    ``frame_size``: the references' ``(width, height)`` when known (named in
    the message).
    """
    if query_words != ref_words:
        if frame_size is not None:
            ref_words = f"{ref_words} ({frame_size[0]}x{frame_size[1]} frames)"
        raise ValueError(
            f"queries have {query_words} words per frame but {refs} {ref_words}: "
            "they were built with different frame sizes"
        )


def check_packed(name: str, arr):
    """Packed frames: uint32 ``(n, n_words)`` with ``1 <= n_words`` and ``32 n_words <= 2**17``.

    Returns ``arr`` itself (a numpy or JAX array; other sequences become numpy).
    Raises TypeError for another dtype, ValueError for another shape.
    """
    if not hasattr(arr, "dtype") or not hasattr(arr, "shape"):
        arr = np.asarray(arr)
    if arr.dtype != np.uint32:
        raise TypeError(
            f"{name} must be packed uint32 frames (see flash_jax.pack_frames), "
            f"got dtype {arr.dtype}"
        )
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (n, n_words), got {tuple(arr.shape)}")
    if arr.shape[1] == 0:
        raise ValueError(f"{name} has zero words per frame")
    if arr.shape[1] * 32 > MAX_PIXELS:
        raise ValueError(
            f"{name} has {arr.shape[1]} words ({arr.shape[1] * 32} bits); at most "
            f"{MAX_PIXELS} pixels per frame are supported"
        )
    return arr


def check_database(name: str, refs):
    """:func:`check_packed` plus ValueError for an empty database; returns ``refs``."""
    refs = check_packed(name, refs)
    if refs.shape[0] == 0:
        raise ValueError("the reference database is empty")
    return refs


def check_devices(devices) -> list:
    """``devices`` (None = all of ``jax.devices()``) as a list; ValueError if empty or repeated."""
    import jax  # noqa: PLC0415 (the other checks need no JAX)

    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty: give at least one device")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must be distinct, got {devices}")
    return devices


def frame_pixels(frame_size, n_words: int, *, name: str = "packed_refs") -> int:
    """``W * H`` of ``frame_size = (W, H)`` (``32 n_words`` for None), checked vs ``n_words``."""
    if frame_size is None:
        return 32 * int(n_words)
    try:
        width, height = frame_size
    except (TypeError, ValueError):
        raise TypeError(f"frame_size must be (width, height) or None, got {frame_size!r}") from None
    width, height = check_positive("frame width", width), check_positive("frame height", height)
    n_pixels = width * height
    if -(-n_pixels // 32) != n_words:
        raise ValueError(
            f"{name} have {n_words} words per frame, but {width}x{height} frames "
            f"need {-(-n_pixels // 32)}"
        )
    return n_pixels


def check_padding(name: str, packed, n_pixels: int, frame_size=None) -> None:
    """ValueError if a frame of ``packed`` has a bit set past pixel ``n_pixels`` (its padding).

    ``packed``: uint32 ``(n, n_words)`` (numpy or JAX; only the last word is read).
    """
    n_words = int(packed.shape[1])
    spare = 32 * n_words - int(n_pixels)
    if spare <= 0 or packed.shape[0] == 0:
        return
    last = np.asarray(packed[:, -1])
    bad = np.flatnonzero(last >> np.uint32(32 - spare))
    if bad.size:
        size = "" if frame_size is None else f" of {frame_size[0]}x{frame_size[1]} frames"
        raise ValueError(
            f"{name} have padding bits set past pixel {n_pixels}{size} (frame {int(bad[0])} "
            f"and {bad.size - 1} more): they come from another frame size, or are corrupt"
        )


def check_frame_size(frame_size, index_frame_size, *, what: str = "the index") -> None:
    """ValueError if queries of ``frame_size`` cannot query frames of ``index_frame_size``.

    Either may be None (unknown): then nothing is checked.
    """
    if frame_size is None or index_frame_size is None:
        return
    mine, theirs = tuple(int(v) for v in index_frame_size), tuple(int(v) for v in frame_size)
    if mine != theirs:
        raise ValueError(
            f"query frames are {theirs[0]}x{theirs[1]} but {what} holds {mine[0]}x{mine[1]} frames"
        )
