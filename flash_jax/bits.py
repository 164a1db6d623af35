"""Bit-packing of binary frames into uint32 words.

Bit order: a frame ``(H, W)`` is flattened row-major, so pixel ``(y, x)`` is
flat index ``k = y * W + x``; flat index ``k`` is bit ``k % 32`` (LSB = bit 0)
of word ``k // 32``. Pixel ``(0, 0)`` is therefore bit 0 of word 0. A frame of
``H * W`` pixels takes ``ceil(H * W / 32)`` words (86x65 = 5,590 px -> 175
words); padding bits past ``H * W`` are always zero.
"""

from __future__ import annotations

import numpy as np

from .checks import check_size

__all__ = ["n_words", "pack_frames", "popcount", "unpack_frames"]


def n_words(frame_size) -> int:
    """Words per packed frame of ``frame_size = (width, height)``.

    Raises:
      TypeError / ValueError: not a pair of positive integers.
    """
    width, height = check_size("frame_size", frame_size)
    return -(-(width * height) // 32)


def pack_frames(frames) -> np.ndarray:
    """Pack binary frames ``(n, H, W)`` into ``uint32 (n, ceil(H*W/32))``.

    Args:
      frames: bool (or 0/1 integer) array of shape ``(n, H, W)``; a single
        frame ``(H, W)`` is accepted and packed as ``(1, words)``.

    Returns:
      uint32 array ``(n, words)``, bit order as in the module docstring.
    """
    arr = np.asarray(frames)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"frames must have shape (n, H, W), got {arr.shape}")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"binary frames must be bool or 0/1 integers, got dtype {arr.dtype}")
        if arr.size and (arr.min() < 0 or arr.max() > 1):
            raise ValueError("binary frames must hold only 0 and 1 (use frames > 0 for counts)")
        arr = arr.astype(bool)
    n, h, w = arr.shape
    words = -(-(h * w) // 32)
    flat = np.zeros((n, words * 32), dtype=bool)
    flat[:, : h * w] = arr.reshape(n, h * w)
    packed = np.packbits(flat, axis=1, bitorder="little")
    return packed.view("<u4").astype(np.uint32, copy=False).reshape(n, words)


def unpack_frames(packed, frame_size) -> np.ndarray:
    """Inverse of :func:`pack_frames`: ``uint32 (n, words)`` -> bool ``(n, H, W)``.

    Args:
      packed: uint32 array ``(n, words)``.
      frame_size: ``(width, height)`` of the frames.

    Raises:
      ValueError: the word count does not match ``frame_size`` or padding
        bits are set.
    """
    arr = _check_packed(packed)
    width, height = check_size("frame_size", frame_size)
    words = n_words((width, height))
    if arr.shape[1] != words:
        raise ValueError(
            f"packed frames have {arr.shape[1]} words, but {width}x{height} frames need {words}"
        )
    # C order: a byte view needs a contiguous last axis (Fortran-ordered input would fail).
    little = np.ascontiguousarray(arr, dtype="<u4")
    bits = np.unpackbits(little.view(np.uint8), axis=1, bitorder="little")
    if bits[:, width * height :].any():
        raise ValueError("packed frames have padding bits set (corrupt data?)")
    return bits[:, : width * height].astype(bool).reshape(-1, height, width)


def popcount(packed) -> np.ndarray:
    """Active pixels per packed frame: ``uint32 (n, words)`` -> int32 ``(n,)``."""
    arr = _check_packed(packed)
    return np.bitwise_count(arr).sum(axis=1, dtype=np.int32)


def _check_packed(packed) -> np.ndarray:
    arr = np.asarray(packed)
    if arr.dtype != np.uint32:
        raise TypeError(f"packed frames must be uint32, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"packed frames must have shape (n, words), got {arr.shape}")
    return arr
