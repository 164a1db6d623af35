"""The EVT 3.0 time base as Prophesee's OpenEB decodes it, from the raw 16-bit words.

EVT 3.0 (Prophesee ``.raw`` files of Gen4/IMX636 cameras; ROS ``EventPacket``
payloads with ``encoding = "evt3"``) is a stream of little-endian 16-bit
words, the type in the top 4 bits and 12 bits of content:

===== ============== ===============================================
type  name           content
===== ============== ===============================================
0x0   EVT_ADDR_Y     y (11 bits): the row of the following events
0x2   EVT_ADDR_X     x (11 bits), polarity (bit 11): one CD event
0x3   VECT_BASE_X    x, polarity of the following vectors
0x4   VECT_12        12-bit mask: events at x .. x + 11, then x += 12
0x5   VECT_8         8-bit mask: events at x .. x + 7, then x += 8
0x6   EVT_TIME_LOW   the low 12 bits of the µs time
0x7   CONTINUED_4    extra data
0x8   EVT_TIME_HIGH  the next 12 bits of the µs time
0xA   EXT_TRIGGER    trigger edge (no CD event)
0xE   OTHERS         system words
0xF   CONTINUED_12   extra data
===== ============== ===============================================

The time of a CD event is that of the word that yields it:
``loops * 2**24 + (TIME_HIGH << 12) + TIME_LOW`` with the last TIME_HIGH
and TIME_LOW words before it, each **taken as sent** (a TIME_LOW below the
previous one moves the time back). Following OpenEB
(``evt3_decoder.h``): a TIME_HIGH that differs from the previous one
resets TIME_LOW to 0; a TIME_HIGH at least 2048 below the previous one is
the 24-bit counter looping (``loops += 1``), so a silence of up to 2048
TIME_HIGH steps (8.39 s) across a loop decodes right, and a smaller step
back is a step back in time; words before the first TIME_HIGH have no
defined time and their events are dropped (OpenEB skips them). Camera
streams hold periodic markers ``TIME_HIGH, TIME_LOW X, TIME_LOW Y`` with
``Y < X`` and no event between: only the last TIME_LOW before an event
counts, so they do not shift later events (faery 0.7.1 ignores a TIME_LOW
below its predecessor and returns such events late by ``X - Y`` µs).

:class:`Evt3Clock` computes these times vectorised with numpy, block by
block (state carried across blocks): one time per event word, repeated by
the events the word yields, so the result is aligned with any decoder that
yields the CD events in word order. The number of events per word mirrors
faery 0.7.1 (the decoder that :mod:`flash_jax.readers.prophesee` takes
``x``, ``y`` and polarity from), including its rule at the right edge of
the sensor: a vector mask is cut to the ``width - x`` columns left and
``x`` stops at ``width - 1``.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["Evt3Clock", "Evt3FileTimes", "TIME_HIGH_LOOP_THRESHOLD"]

EVT_ADDR_Y = 0x0
EVT_ADDR_X = 0x2
VECT_BASE_X = 0x3
VECT_12 = 0x4
VECT_8 = 0x5
EVT_TIME_LOW = 0x6
EVT_TIME_HIGH = 0x8

#: A TIME_HIGH at least this much below its predecessor counts a 2**24 µs loop (OpenEB).
TIME_HIGH_LOOP_THRESHOLD = 1 << 11


class Evt3Clock:
    """The times of the CD events of an EVT 3.0 word stream, fed block by block.

    Args:
      width: the sensor width the events are decoded for (the vector rule at
        the right edge, module docstring).
      t0: µs added to every time (faery adds a ``% t0`` header line's value).

    :meth:`feed` takes the next words (any block sizes; the state is carried)
    and returns the times of the events they yield. Memory: a few temporaries
    of 1-8 bytes per word of the block and 8 bytes per event.
    """

    def __init__(self, *, width: int, t0: int = 0):
        self.width = int(width)
        self.t0 = int(t0)
        self.started = False  # a TIME_HIGH has been seen
        self.high = 0
        self.loops = 0
        self.low = 0
        self.x = 0  # the decoder's column state (vectors advance it)
        self.dropped = 0  # events before the first TIME_HIGH
        self.events = 0  # events timed so far

    def feed(self, words: np.ndarray) -> tuple[int, np.ndarray]:
        """Times of the events that ``words`` (uint16, in stream order) yield.

        Returns:
          ``(dropped, t)``: how many of the events of these words come before
          the stream's first TIME_HIGH (the first ones; they have no time and
          are dropped), and the ``uint64`` µs times of the rest, in order.
        """
        words = np.asarray(words, np.uint16)
        kind = (words >> 12).astype(np.uint8)
        counts, event_pos = self._counts(words, kind)
        th = np.flatnonzero(kind == EVT_TIME_HIGH)
        high_time, low_pos, low_val = self._time_words(words, kind, th)
        # The last TIME_HIGH and the last low-setting word before each event word.
        j = np.searchsorted(th, event_pos) - 1
        times = np.where(j >= 0, high_time[np.maximum(j, 0)] if th.size else 0, self._high_time())
        k = np.searchsorted(low_pos, event_pos) - 1
        times += np.where(k >= 0, low_val[np.maximum(k, 0)] if low_pos.size else 0, self.low)
        dropped = 0
        if not self.started:
            before = event_pos < th[0] if th.size else np.ones(len(event_pos), bool)
            dropped = int(counts[before].sum())
            keep = ~before
            times, counts = times[keep], counts[keep]
        self._advance(words, th, high_time, low_pos, low_val)
        if self.t0:
            times += self.t0
        out = np.repeat(times.astype(np.uint64), counts)
        self.dropped += dropped
        self.events += len(out)
        return dropped, out

    def _high_time(self) -> int:
        return (self.loops << 24) | (self.high << 12)

    def _counts(self, words, kind):
        """(events per event word, positions of the event words) for this block."""
        sel = np.flatnonzero((kind >= EVT_ADDR_X) & (kind <= VECT_8))
        k = kind[sel]
        v = (words[sel] & 0xFFF).astype(np.int64)
        is_set = k <= VECT_BASE_X  # EVT_ADDR_X and VECT_BASE_X set the column
        inc = np.where(k == VECT_12, 12, np.where(k == VECT_8, 8, 0))
        before = np.cumsum(inc) - inc  # column advance before each word
        seg = np.cumsum(is_set)  # which setter the word follows (0: the carried state)
        base = np.concatenate([[self.x], v[is_set] & 0x7FF])
        start = np.concatenate([[0], before[is_set]])
        x = np.minimum(base[seg] + before - start[seg], self.width - 1)
        if len(sel):
            self.x = int(min(x[-1] + inc[-1], self.width - 1))
        is_event = ~(k == VECT_BASE_X)
        room = np.clip(self.width - x, 0, 12)
        bits = np.minimum(np.where(k == VECT_12, 12, 8), room)
        masked = v & ((1 << bits) - 1)
        counts = np.where(k == EVT_ADDR_X, 1, np.bitwise_count(masked))
        return counts[is_event], sel[is_event]

    def _time_words(self, words, kind, th):
        """(time of each TIME_HIGH, positions and values of the words that set TIME_LOW)."""
        thv = (words[th] & 0xFFF).astype(np.int64)
        prev = np.concatenate([[self.high], thv[:-1]])
        loop = prev >= TIME_HIGH_LOOP_THRESHOLD + thv
        changed = thv != prev
        if not self.started and th.size:
            loop[0], changed[0] = False, True
        loops = self.loops + np.cumsum(loop)
        high_time = (loops << 24) | (thv << 12)
        sets_low = kind == EVT_TIME_LOW
        sets_low[th[changed]] = True  # a new TIME_HIGH resets TIME_LOW to 0
        low_pos = np.flatnonzero(sets_low)
        low_val = np.where(kind[low_pos] == EVT_TIME_LOW, words[low_pos] & 0xFFF, 0).astype(
            np.int64
        )
        self._loops_after = int(loops[-1]) if th.size else self.loops
        return high_time, low_pos, low_val

    def _advance(self, words, th, high_time, low_pos, low_val):
        if th.size:
            self.started = True
            self.high = int(words[th[-1]] & 0xFFF)
            self.loops = self._loops_after
        if low_pos.size:
            self.low = int(low_val[-1])


class Evt3FileTimes:
    """The event times of an EVT 3.0 file, served in order, ``n`` at a time.

    The words after the header are read through a memory map (no copy of
    the file), ``block_words`` at a time, with an :class:`Evt3Clock`; the
    times wait in a queue until :meth:`take` asks for them, so the blocks
    need not line up with the packets of the decoder they are paired with.

    Args:
      path: the file.
      offset: byte offset of the first word (the end of the ``%`` header).
      width, t0: as :class:`Evt3Clock`.
      block_words: words per block (temporaries ~30 bytes per word of one block).
    """

    def __init__(self, path, *, offset: int, width: int, t0: int = 0, block_words: int = 1 << 18):
        size = os.path.getsize(path)
        self.n_words = max(0, (size - offset) // 2)
        self.words = (
            np.memmap(path, dtype="<u2", mode="r", offset=offset, shape=(self.n_words,))
            if self.n_words
            else np.empty(0, np.uint16)
        )
        self.clock = Evt3Clock(width=width, t0=t0)
        self.block_words = int(block_words)
        self.pos = 0
        self.queue = np.empty(0, np.uint64)
        self.head = 0  # times of self.queue already taken
        self.to_drop = 0  # events not yet taken that come before the first TIME_HIGH

    def _feed_block(self) -> bool:
        if self.pos >= self.n_words:
            return False
        stop = min(self.n_words, self.pos + self.block_words)
        dropped, times = self.clock.feed(self.words[self.pos : stop])
        self.pos = stop
        self.to_drop += dropped
        rest = self.queue[self.head :]
        self.queue = np.concatenate([rest, times]) if len(rest) else times
        self.head = 0
        return True

    def take(self, n: int) -> tuple[int, np.ndarray | None]:
        """The next ``n`` events: ``(dropped, t)``, the first ``dropped`` of them come
        before the first TIME_HIGH (no time), ``t`` the times of the other
        ``n - dropped``; ``t`` is None when the words yield fewer than ``n`` events."""
        while self.to_drop + len(self.queue) - self.head < n and self._feed_block():
            pass
        drop = min(self.to_drop, n)  # the dropped events come before every timed one
        self.to_drop -= drop
        need = n - drop
        if len(self.queue) - self.head < need:
            return drop, None
        out = self.queue[self.head : self.head + need]
        self.head += need
        return drop, out

    def remaining(self) -> int:
        """How many events the words not yet taken yield (reads to the end of the file)."""
        while self._feed_block():
            pass
        return self.to_drop + len(self.queue) - self.head

    def close(self) -> None:
        self.words = np.empty(0, np.uint16)
