"""An EVT 3.0 word-by-word reference decoder and a small encoder, written from Prophesee's
format documentation; they share no code with flash_jax.

Words are 16-bit, the type in bits 15-12: EVT_ADDR_Y 0x0 (y in bits 10-0), EVT_ADDR_X
0x2 (x in 10-0, polarity bit 11: one event), VECT_BASE_X 0x3 (x, polarity), VECT_12 0x4
and VECT_8 0x5 (masks of 12 / 8 columns from x, then x advances by 12 / 8),
EVT_TIME_LOW 0x6, CONTINUED_4 0x7, EVT_TIME_HIGH 0x8, EXT_TRIGGER 0xA, OTHERS 0xE,
CONTINUED_12 0xF. Time = loops * 2**24 + (TIME_HIGH << 12) + TIME_LOW, each TIME_LOW taken
as sent; OpenEB's TIME_HIGH rule: a new value resets TIME_LOW to 0, a value at least 2048
below the previous counts a loop; words before the first TIME_HIGH are skipped.

Which events a vector yields near the right edge follows faery 0.7.1 (the decoder
flash_jax takes x, y and polarity from): the mask is cut to the ``width - x`` columns
left and x stops at ``width - 1``.
"""

from __future__ import annotations

import numpy as np


def decode(words, width, *, word_index=None):
    """-> (events before the first TIME_HIGH, [(t, x, y, p), ...] of the others).
    ``word_index``: a list that receives the index of the word of every event (dropped
    ones included)."""
    started, high, loops, low = False, 0, 0, 0
    x = y = pol = 0
    dropped, out = 0, []
    i = 0

    def emit(col):
        nonlocal dropped
        if word_index is not None:
            word_index.append(i)
        if started:
            out.append(((loops << 24) | (high << 12) | low, col, y, pol))
        else:
            dropped += 1

    for i, word in enumerate(words):
        kind, value = int(word) >> 12, int(word) & 0xFFF
        if kind == 0x8:
            if started and high >= 2048 + value:
                loops += 1
            if not started or value != high:
                low = 0
            high, started = value, True
        elif kind == 0x6:
            low = value
        elif kind == 0x0:
            y = value & 0x7FF
        elif kind in (0x2, 0x3):
            x, pol = value & 0x7FF, value >> 11
            if kind == 0x2:
                emit(x)
        elif kind in (0x4, 0x5):
            size = 12 if kind == 0x4 else 8
            for bit in range(min(size, width - x)):
                if value >> bit & 1:
                    emit(x + bit)
            x = min(x + size, width - 1)
    return dropped, out


def faery_times(words, width):
    """The times faery 0.7.1 gives every event (those before the first TIME_HIGH
    included), from its EVT3 decoder's rules (``src/evt/decoder.rs``): a TIME_LOW that
    differs from the previous one and gives a time not below the current one is taken; a
    TIME_HIGH is taken when it steps forward by less than 4094 (TIME_LOW then 0), or
    from 4095 to 0 (a loop); otherwise ignored."""
    t = overflows = msb = lsb = 0
    x = 0
    out = []
    for word in words:
        kind, value = int(word) >> 12, int(word) & 0xFFF
        if kind == 0x6 and value != lsb:
            lsb = value
            t = max(t, (overflows << 24) | (msb << 12) | lsb)
        elif kind == 0x8 and value != msb:
            if value > msb and value - msb < 4094:
                lsb, msb = 0, value
            elif value < msb and msb - value > 4094:
                overflows, lsb, msb = overflows + 1, 0, value
            t = max(t, (overflows << 24) | (msb << 12) | lsb)
        elif kind in (0x2, 0x3):
            x = value & 0x7FF
            if kind == 0x2:
                out.append(t)
        elif kind in (0x4, 0x5):
            size = 12 if kind == 0x4 else 8
            out += [t] * sum(value >> b & 1 for b in range(min(size, width - x)))
            x = min(x + size, width - 1)
    return out


def as_events(decoded):
    """The reference's events as a structured (t, x, y, p) array."""
    dtype = [("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")]
    return np.array([tuple(e) for e in decoded], dtype=dtype)


def encode(t, x, y, p, *, markers=(), vectors=False):
    """Words of events sorted by ``t`` (< 2**24 * loops, dense: no TIME_HIGH step
    skipped). ``markers``: TIME_HIGH values after which a camera-style marker ``TIME_LOW
    X, TIME_LOW Y`` with ``Y < X`` and no event between is written. ``vectors``: runs of
    events with one ``t``, ``y``, ``p`` and increasing ``x`` within 32 columns of the run's
    first one become ``VECT_BASE_X, VECT_12, VECT_12, VECT_8`` (the camera's 12-12-8)."""
    words = []
    cur_step = None  # (t >> 12): TIME_HIGH steps written so far
    cur_low = cur_y = None
    markers = set(markers)
    i, n = 0, len(t)
    while i < n:
        step, low = int(t[i]) >> 12, int(t[i]) & 0xFFF
        first = step if cur_step is None else cur_step + 1
        for s in range(first, step + 1):
            words.append(0x8000 | (s & 0xFFF))
            cur_low = None
            if (s & 0xFFF) in markers:
                words += [0x6000 | 0x800, 0x6000 | 0x123]
                cur_low = 0x123
        cur_step = step
        if low != cur_low:
            words.append(0x6000 | low)
            cur_low = low
        if int(y[i]) != cur_y:
            words.append(int(y[i]))
            cur_y = int(y[i])
        j = i + 1
        if vectors:
            while (
                j < n
                and t[j] == t[i]
                and y[j] == y[i]
                and p[j] == p[i]
                and x[j - 1] < x[j] < x[i] + 32
            ):
                j += 1
        if j - i > 1:
            base = int(x[i])
            mask = sum(1 << (int(c) - base) for c in x[i:j])
            words.append(0x3000 | (int(p[i]) << 11) | base)
            words += [0x4000 | (mask & 0xFFF), 0x4000 | (mask >> 12 & 0xFFF), 0x5000 | mask >> 24]
        else:
            words.append(0x2000 | (int(p[i]) << 11) | int(x[i]))
        i = j
    return np.array(words, "<u2")


def raw_file(path, words, size, extra_header=b""):
    """An EVT 3.0 ``.raw`` file: the ``%`` header Metavision writes, then the words."""
    header = f"% evt 3.0\n% format EVT3;width={size[0]};height={size[1]}\n".encode()
    path.write_bytes(header + extra_header + b"% end\n" + np.asarray(words, "<u2").tobytes())
    return path
