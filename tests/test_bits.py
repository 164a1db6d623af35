"""Tests for flash_jax.bits: packing binary frames into uint32 words.

The bit order is checked against an independent Python computation of the
documented rule: pixel ``(y, x)`` of an ``(H, W)`` frame is bit ``(y*W+x) % 32``
(LSB first) of word ``(y*W+x) // 32``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flash_jax.bits import n_words, pack_frames, popcount, unpack_frames

# No "explain" phase: it imports libcst, whose DeprecationWarning breaks filterwarnings=error
# and hides the falsifying example behind an INTERNALERROR.
PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]


def reference_pack(frames: np.ndarray) -> np.ndarray:
    """Pack with Python integers, one pixel at a time (the documented bit order)."""
    n, h, w = frames.shape
    words = math.ceil(h * w / 32)
    out = np.zeros((n, words), dtype=np.uint32)
    for i in range(n):
        acc = [0] * words
        for y in range(h):
            for x in range(w):
                if frames[i, y, x]:
                    k = y * w + x
                    acc[k // 32] |= 1 << (k % 32)
        out[i] = acc
    return out


def reference_popcount(packed: np.ndarray) -> np.ndarray:
    as_bytes = np.ascontiguousarray(packed, dtype="<u4").view(np.uint8)
    return np.unpackbits(as_bytes, axis=1).sum(axis=1)


@st.composite
def frame_stacks(draw, max_side=12):
    n = draw(st.integers(0, 4))
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    return draw(hnp.arrays(np.bool_, (n, h, w)))


# Sizes whose pixel count is and is not a multiple of 32, incl. the paper's 86x65.
SIZES = {
    "1x1": (1, 1),
    "1x32-exact": (32, 1),
    "8x4-exact": (8, 4),
    "16x16-exact": (16, 16),
    "7x5": (7, 5),
    "33x1": (33, 1),
    "86x65-paper": (86, 65),
}


@pytest.mark.parametrize("width,height", list(SIZES.values()), ids=list(SIZES))
def test_n_words_is_ceil_of_pixels_over_32(width, height):
    assert n_words((width, height)) == math.ceil(width * height / 32)


def test_paper_frame_takes_175_words():
    # 86 x 65 = 5,590 bits -> ceil(5590 / 32) = 175 words.
    assert n_words((86, 65)) == 175


@settings(max_examples=60, deadline=None, phases=PHASES)
@given(frame_stacks())
def test_round_trip(frames):
    packed = pack_frames(frames)
    n, h, w = frames.shape
    assert packed.dtype == np.uint32
    assert packed.shape == (n, math.ceil(h * w / 32))
    back = unpack_frames(packed, (w, h))
    assert back.dtype == np.bool_
    np.testing.assert_array_equal(back, frames)


@settings(max_examples=40, deadline=None, phases=PHASES)
@given(frame_stacks(max_side=9))
def test_bit_order_matches_documented_rule(frames):
    np.testing.assert_array_equal(pack_frames(frames), reference_pack(frames))


@pytest.mark.parametrize("width,height", list(SIZES.values()), ids=list(SIZES))
def test_round_trip_exact_and_inexact_multiples(width, height):
    rng = np.random.default_rng(width * 1000 + height)
    frames = rng.random((3, height, width)) < 0.3
    packed = pack_frames(frames)
    np.testing.assert_array_equal(packed, reference_pack(frames))
    np.testing.assert_array_equal(unpack_frames(packed, (width, height)), frames)


def test_single_pixel_positions():
    h, w = 5, 9
    for y, x in [(0, 0), (0, 1), (0, 31 % w), (3, 5), (h - 1, w - 1)]:
        frame = np.zeros((1, h, w), dtype=bool)
        frame[0, y, x] = True
        packed = pack_frames(frame)
        k = y * w + x
        expected = np.zeros(math.ceil(h * w / 32), dtype=np.uint32)
        expected[k // 32] = np.uint32(1 << (k % 32))
        np.testing.assert_array_equal(packed[0], expected)


@pytest.mark.parametrize("width,height", list(SIZES.values()), ids=list(SIZES))
def test_padding_bits_are_zero(width, height):
    frames = np.ones((2, height, width), dtype=bool)
    packed = pack_frames(frames)
    hw = width * height
    words = math.ceil(hw / 32)
    total = 0
    for word_index in range(words):
        valid = min(32, hw - 32 * word_index)  # bits of this word that are pixels
        expected = (1 << valid) - 1
        assert int(packed[0, word_index]) == expected
        total += valid
    assert total == hw
    assert (packed[1] == packed[0]).all()


@settings(max_examples=40, deadline=None, phases=PHASES)
@given(frame_stacks())
def test_popcount_matches_unpackbits(frames):
    packed = pack_frames(frames)
    counts = popcount(packed)
    assert counts.shape == (frames.shape[0],)
    np.testing.assert_array_equal(counts, reference_popcount(packed))
    np.testing.assert_array_equal(counts, frames.sum(axis=(1, 2)))


def test_popcount_of_arbitrary_words():
    rng = np.random.default_rng(0)
    packed = rng.integers(0, 2**32, size=(6, 11), dtype=np.uint64).astype(np.uint32)
    packed[0] = 0
    packed[1] = np.uint32(0xFFFFFFFF)
    expected = [sum(bin(int(v)).count("1") for v in row) for row in packed]
    assert popcount(packed).tolist() == expected
    assert expected[1] == 32 * 11


def test_integer_zero_one_frames_pack_like_bool():
    rng = np.random.default_rng(1)
    frames = rng.random((2, 6, 7)) < 0.5
    for dtype in (np.uint8, np.int32, np.int64):
        np.testing.assert_array_equal(pack_frames(frames.astype(dtype)), pack_frames(frames))


def test_single_frame_is_packed_as_one_row():
    frame = np.eye(6, 7, dtype=bool)
    packed = pack_frames(frame)
    assert packed.shape == (1, math.ceil(42 / 32))
    np.testing.assert_array_equal(packed, reference_pack(frame[None]))


def test_empty_stack_round_trips():
    frames = np.zeros((0, 65, 86), dtype=bool)
    packed = pack_frames(frames)
    assert packed.shape == (0, 175) and packed.dtype == np.uint32
    assert unpack_frames(packed, (86, 65)).shape == (0, 65, 86)
    assert popcount(packed).shape == (0,)


@pytest.mark.parametrize(
    "layout",
    [np.asfortranarray, lambda a: a[::-1], lambda a: np.repeat(a, 2, axis=1)[:, ::2]],
    ids=["fortran-order", "reversed-rows", "strided-columns"],
)
def test_unpack_and_popcount_accept_non_contiguous_input(layout):
    rng = np.random.default_rng(2)
    frames = rng.random((5, 7, 9)) < 0.4
    packed = pack_frames(frames)
    view = layout(packed)
    np.testing.assert_array_equal(view, layout(packed.copy()))
    expected_frames = unpack_frames(np.ascontiguousarray(view), (9, 7))
    np.testing.assert_array_equal(unpack_frames(view, (9, 7)), expected_frames)
    np.testing.assert_array_equal(popcount(view), reference_popcount(view))


# --- errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "frames,error",
    [
        (np.zeros((2, 3, 4), dtype=np.float32), TypeError),
        (np.zeros((2, 3, 4), dtype=np.float64), TypeError),
        (np.full((1, 3, 4), 2, dtype=np.uint8), ValueError),
        (np.full((1, 3, 4), -1, dtype=np.int8), ValueError),
        (np.zeros(12, dtype=bool), ValueError),
        (np.zeros((1, 1, 3, 4), dtype=bool), ValueError),
    ],
    ids=["float32", "float64", "value-2", "value-minus-1", "1-D", "4-D"],
)
def test_pack_rejects(frames, error):
    with pytest.raises(error):
        pack_frames(frames)


@pytest.mark.parametrize(
    "dtype", [np.int32, np.uint64, np.int64, np.uint8, np.float32], ids=lambda d: d.__name__
)
def test_unpack_and_popcount_reject_wrong_dtype(dtype):
    packed = np.zeros((2, 2), dtype=dtype)
    with pytest.raises(TypeError, match="uint32"):
        unpack_frames(packed, (8, 7))
    with pytest.raises(TypeError, match="uint32"):
        popcount(packed)


@pytest.mark.parametrize("shape", [(4,), (1, 2, 2)], ids=["1-D", "3-D"])
def test_unpack_and_popcount_reject_wrong_ndim(shape):
    packed = np.zeros(shape, dtype=np.uint32)
    with pytest.raises(ValueError, match="shape"):
        unpack_frames(packed, (4, 1))
    with pytest.raises(ValueError, match="shape"):
        popcount(packed)


@pytest.mark.parametrize("words", [174, 176, 1], ids=lambda w: f"{w}-words")
def test_unpack_rejects_wrong_word_count(words):
    with pytest.raises(ValueError, match="175"):
        unpack_frames(np.zeros((1, words), dtype=np.uint32), (86, 65))


@pytest.mark.parametrize("bit", [22, 23, 31], ids=lambda b: f"bit-{b}")
def test_unpack_rejects_padding_bits(bit):
    # 86x65 = 5590 px = 174 full words + 22 pixel bits in word 174; bits 22..31 pad.
    packed = pack_frames(np.ones((2, 65, 86), dtype=bool))
    assert unpack_frames(packed, (86, 65)).all()
    packed[1, 174] |= np.uint32(1 << bit)
    with pytest.raises(ValueError, match="padding"):
        unpack_frames(packed, (86, 65))


@pytest.mark.parametrize("bad", [(-1, 5), (0, 3), 5, (1.5, 2), (True, 3)])
def test_n_words_rejects_bad_frame_sizes(bad):
    with pytest.raises((TypeError, ValueError), match="frame_size"):
        n_words(bad)
