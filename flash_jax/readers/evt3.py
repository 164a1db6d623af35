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

:meth:`Evt3Clock.feed` computes these times vectorised with numpy, block
by block (state carried across blocks): one time per event word, repeated
by the events the word yields, so the result is aligned with any decoder
that yields the CD events in word order. The number of events per word
mirrors faery 0.7.1 (the decoder that :mod:`flash_jax.readers.prophesee`
takes ``x``, ``y`` and polarity from), including its rule at the right edge
of the sensor: a vector mask is cut to the ``width - x`` columns left and
``x`` stops at ``width - 1``.

Where faery's own times are already OpenEB's, they are kept
(:meth:`Evt3Clock.feed_packet`, :meth:`Evt3Clock.agree_ahead`; much cheaper
than recomputing them). faery 0.7.1 accepts a TIME_HIGH that steps forward
by less than 4094 or from 4095 to 0 (a loop), ignores any other, and keeps
the largest time seen. So while every TIME_HIGH so far stepped like that
("regular"; OpenEB then counts the same loops), faery's time is the running
maximum of OpenEB's, restarted at each new TIME_HIGH. Given that the two
agree where a packet starts, they agree over the whole packet when its
TIME_LOW words never fall below the largest earlier TIME_LOW of their
TIME_HIGH step and no TIME_HIGH repeats its predecessor (a sufficient
condition; repeats are left to the computed path for simplicity). Any other
packet gets the computed times, and after an irregular TIME_HIGH every
packet does. faery decodes 65536 bytes per packet
(:data:`FAERY_PACKET_WORDS` words), so :class:`Evt3Packets` cuts the words
the same way; the event count of every packet is checked against faery's
either way (a mismatch is a ``ValueError``, never shifted times).

Cost: O(words). The check costs one compaction of the time words and a few
comparisons per word, run 16 packets at a time (temporaries: ~4 bytes per
word of 512 K words, kept between calls, plus 2-8 bytes per time word); the
computed path ~30 bytes per word of one packet and 8 bytes per event.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["FAERY_PACKET_WORDS", "Evt3Clock", "Evt3Packets", "TIME_HIGH_LOOP_THRESHOLD"]

EVT_ADDR_X = 0x2
VECT_BASE_X = 0x3
VECT_12 = 0x4
VECT_8 = 0x5
EVT_TIME_LOW = 0x6
EVT_TIME_HIGH = 0x8

#: A TIME_HIGH at least this much below its predecessor counts a 2**24 µs loop (OpenEB).
TIME_HIGH_LOOP_THRESHOLD = 1 << 11
#: faery 0.7.1 decodes 65536 bytes per packet (one ``read``), from the end of the header.
FAERY_PACKET_WORDS = 1 << 15


class Evt3Clock:
    """The times of the CD events of an EVT 3.0 word stream, fed block by block.

    Args:
      width: the sensor width the events are decoded for (the vector rule at
        the right edge, module docstring).
      t0: µs added to every time (faery adds a ``% t0`` header line's value).

    :meth:`feed` takes the next words (any block sizes; the state is carried)
    and returns the times of the events they yield; :meth:`feed_packet` does
    the same for the words of one faery packet, or says that faery's own times
    are right. Memory: temporaries of ~30 bytes per word of the block and
    8 bytes per event.
    """

    def __init__(self, *, width: int, t0: int = 0):
        self.width = int(width)
        self.t0 = int(t0)
        self.started = False  # a TIME_HIGH has been seen
        self.high = 0
        self.loops = 0
        self.low = 0
        self.x = 0  # the decoder's column state (vectors advance it)
        # faery's state, modelled (module docstring): every TIME_HIGH so far regular, and
        # the largest TIME_LOW of the current TIME_HIGH step (faery's time = high | this).
        self.regular = True
        self.step_max = 0
        self._buffers = None

    def feed(self, words: np.ndarray) -> tuple[int, np.ndarray]:
        """Times of the events that ``words`` (uint16, in stream order) yield.

        Returns:
          ``(dropped, t)``: how many of the events of these words come before
          the stream's first TIME_HIGH (the first ones; they have no time and
          are dropped), and the ``uint64`` µs times of the rest, in order.
        """
        words = np.asarray(words, np.uint16)
        kind = words >> 12
        is_vector = (kind == VECT_12) | (kind == VECT_8)
        vectors = bool(is_vector.any())
        # The words that yield events or set the time, in order ("compressed" below).
        pos = np.flatnonzero(
            (kind == EVT_ADDR_X) | (kind == EVT_TIME_LOW) | (kind == EVT_TIME_HIGH) | is_vector
        )
        cwords = words[pos]
        tw = np.flatnonzero(cwords >= EVT_TIME_LOW << 12)  # time words (compressed indices)
        tval = cwords[tw]
        is_th = tval >= EVT_TIME_HIGH << 12
        # Event words between consecutive time words (before the first, after the last).
        runs = np.diff(np.concatenate([[-1], tw, [len(pos)]])) - 1
        if vectors:  # events per event word; then per run
            counts, self.x = self._counts(words, kind)
            cum = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
            runs = np.diff(cum[np.concatenate([[0], tw - np.arange(len(tw)), [len(cum) - 1]])])
        else:
            self.x = self._x_after(words, kind)
        self._model_faery(tval, is_th)
        # The carried time, then the time after each time word (OpenEB's rule).
        was_started = self.started
        times = self._time_after(is_th, (tval & 0xFFF).astype(np.int64))
        dropped = 0
        if not was_started:  # runs before the first TIME_HIGH have no time
            first = int(np.argmax(is_th)) + 1 if is_th.any() else len(runs)
            dropped = int(runs[:first].sum())
            runs[:first] = 0
        if self.t0:
            times += self.t0
        out = np.repeat(times.astype(np.uint64), runs)
        return dropped, out

    def feed_packet(self, words: np.ndarray, n_events: int) -> tuple[int, np.ndarray] | None:
        """:meth:`feed` for the words of one faery packet that holds ``n_events``
        events; None when faery's own times of them are OpenEB's already.

        Raises:
          ValueError: the words yield another number of events than ``n_events``.
        """
        words = np.asarray(words, np.uint16)
        kind = words >> 12
        # faery's time equals OpenEB's at the start (the model: same TIME_HIGH, loops and
        # largest TIME_LOW of the step as the current one), and stays so over these words.
        in_sync = self.regular and self.started and self.step_max == self.low
        if in_sync and self._faery_agrees(words, kind):
            counts = self._quick_count(words, kind)
            if counts != n_events:
                counts = int(self._counts(words, kind)[0].sum())
            if counts != n_events:
                raise ValueError(
                    f"the EVT3 words of a packet yield {counts} CD events, faery decoded {n_events}"
                )
            self.x = self._x_after(words, kind)
            return None
        dropped, times = self.feed(words)
        if dropped + len(times) != n_events:
            raise ValueError(
                f"the EVT3 words of a packet yield {dropped + len(times)} CD events, faery "
                f"decoded {n_events}"
            )
        return dropped, times

    def _faery_agrees(self, words, kind) -> bool:
        """Whether faery's times of these words' events are OpenEB's (module docstring);
        if so, the state is advanced past the words."""
        state = self._agreement(words, kind)
        if state is None:
            return False
        self.loops, self.high, self.low = state
        self.step_max = self.low
        return True

    def _agreement(self, words, kind, time_words=None):
        """(loops, TIME_HIGH, TIME_LOW) after these words when faery's times of their
        events are OpenEB's (given that they agree before them), else None."""
        if time_words is None:
            time_words = (kind == EVT_TIME_LOW) | (kind == EVT_TIME_HIGH)
        tval = words[np.flatnonzero(time_words)]
        if not tval.size:
            return self.loops, self.high, self.low
        # Each TIME_LOW at least the previous time word when that is a TIME_LOW (the type
        # bits compare too: 0x6... < 0x8...), the first at least the step's largest so far.
        if tval[0] < ((EVT_TIME_LOW << 12) | self.step_max):
            return None
        if not np.all((tval[1:] >= tval[:-1]) | (tval[:-1] >= EVT_TIME_HIGH << 12)):
            return None
        loops, high = self.loops, self.high
        th = tval[tval >= EVT_TIME_HIGH << 12]
        if th.size:
            th = (th & 0xFFF).astype(np.int64)
            step = th - np.concatenate([[high], th[:-1]])
            loop = step == -0xFFF  # 4095 -> 0
            if not np.all(((step > 0) & (step < 4094)) | loop):  # repeats excluded too
                return None
            loops, high = loops + int(np.count_nonzero(loop)), int(th[-1])
        last = int(tval[-1])
        return loops, high, 0 if last >= EVT_TIME_HIGH << 12 else last & 0xFFF

    def agree_ahead(self, words: np.ndarray, packet_words: int):
        """:meth:`feed_packet`'s shortcut for several packets at once: when faery's times
        of all the events of ``words`` are OpenEB's, advance the state past them and return
        ``(events of each packet of packet_words words when no vector is cut at the right
        edge, column state at the start)``; else None (nothing changed). The word-sized
        temporaries live in buffers kept between calls."""
        if not (self.regular and self.started and self.step_max == self.low):
            return None
        words = np.asarray(words, np.uint16)
        n = len(words)
        if self._buffers is None or len(self._buffers[0]) < n:
            self._buffers = (np.empty(n, np.uint16), np.empty(n, bool), np.empty(n, bool))
        kind, a, b = (buf[:n] for buf in self._buffers)
        np.right_shift(words, 12, out=kind)
        np.equal(kind, EVT_TIME_LOW, out=a)
        np.logical_or(a, np.equal(kind, EVT_TIME_HIGH, out=b), out=a)
        state = self._agreement(words, kind, a)
        if state is None:
            return None
        cuts = range(0, n, packet_words)
        np.equal(kind, EVT_ADDR_X, out=a)
        counts = [int(np.count_nonzero(a[c : c + packet_words])) for c in cuts]
        np.equal(kind, VECT_12, out=a)
        if np.logical_or(a, np.equal(kind, VECT_8, out=b), out=a).any():
            bits = self._vector_bits(words, kind)
            counts = [
                k + int(bits[c : c + packet_words].sum()) for k, c in zip(counts, cuts, strict=True)
            ]
        x_start = self.x
        self.loops, self.high, self.low = state
        self.step_max = self.low
        self.x = self._x_after(words, kind)
        return counts, x_start

    def count_events(self, words: np.ndarray, x: int) -> int:
        """The exact number of events of ``words`` from column state ``x`` (faery's rule)."""
        words = np.asarray(words, np.uint16)
        saved, self.x = self.x, x
        try:
            return int(self._counts(words, words >> 12)[0].sum())
        finally:
            self.x = saved

    def x_after(self, words: np.ndarray, x: int) -> int:
        """The column state after ``words`` from column state ``x``."""
        words = np.asarray(words, np.uint16)
        saved, self.x = self.x, x
        try:
            return self._x_after(words, words >> 12)
        finally:
            self.x = saved

    def _model_faery(self, tval, is_th) -> None:
        """Advance the model of faery's state (``regular``, ``step_max``) past these time
        words (before :meth:`_time_after` moves ``high``)."""
        th = np.flatnonzero(is_th)
        thv = (tval[th] & 0xFFF).astype(np.int64)
        prev = np.concatenate([[self.high], thv[:-1]])
        forward = (thv > prev) & (thv - prev < 4094)
        regular = forward | (thv == prev) | ((prev == 0xFFF) & (thv == 0))
        if not regular.all():
            self.regular = False
        if not self.regular:
            return
        low = tval & 0xFFF
        new = th[thv != prev]  # faery restarts its step at a TIME_HIGH it accepts
        if new.size:
            after = low[new[-1] + 1 :][~is_th[new[-1] + 1 :]]
            self.step_max = int(after.max()) if after.size else 0
        else:
            tl = low[~is_th]
            if tl.size:
                self.step_max = max(self.step_max, int(tl.max()))

    def _time_after(self, is_th, tval):
        """[carried time, time after each time word] (int64 µs, before ``t0``); updates the
        TIME_HIGH / TIME_LOW / loop state."""
        th = np.flatnonzero(is_th)
        thv = tval[th]
        prev = np.concatenate([[self.high], thv[:-1]])
        loop = prev >= TIME_HIGH_LOOP_THRESHOLD + thv
        changed = thv != prev
        if not self.started and th.size:
            loop[0], changed[0] = False, True  # the first TIME_HIGH: nothing before it
        loops = self.loops + np.cumsum(loop)
        high = np.concatenate(
            [[(self.loops << 24) | (self.high << 12)], (loops << 24) | (thv << 12)]
        )
        # The TIME_HIGH part after each time word: that of the last TIME_HIGH at or before it.
        high = np.repeat(high, np.diff(np.concatenate([[0], th + 1, [len(tval) + 1]])))
        # TIME_LOW: a TIME_LOW word's value; 0 after a new TIME_HIGH; unchanged otherwise.
        low = np.concatenate([[self.low], np.where(is_th, 0, tval)])
        if not changed.all():
            keep = np.ones(len(low), bool)
            keep[th[~changed] + 1] = False
            last = np.maximum.accumulate(np.where(keep, np.arange(len(low)), 0))
            low = low[last]
        if th.size:
            self.started = True
            self.high, self.loops = int(thv[-1]), int(loops[-1])
        self.low = int(low[-1])
        return high + low

    def _x_after(self, words, kind) -> int:
        """The column state after these words: the last EVT_ADDR_X / VECT_BASE_X, advanced
        by the vectors after it (faery's rule, :meth:`_counts`); searched from the end."""
        x, start, width = self.x, 0, 64
        while True:
            lo = max(0, len(kind) - width)
            tail = kind[lo:]
            hits = np.flatnonzero((tail == EVT_ADDR_X) | (tail == VECT_BASE_X))
            if hits.size:
                x, start = int(words[lo + hits[-1]] & 0x7FF), lo + int(hits[-1]) + 1
                break
            if lo == 0:
                break
            width *= 16
        tail = kind[start:]
        advance = 12 * int(np.count_nonzero(tail == VECT_12)) + 8 * int(
            np.count_nonzero(tail == VECT_8)
        )
        return min(x + advance, self.width - 1)

    def _quick_count(self, words, kind) -> int:
        """Events of these words when no vector mask is cut at the right edge."""
        n = int(np.count_nonzero(kind == EVT_ADDR_X))
        if ((kind == VECT_12) | (kind == VECT_8)).any():
            n += int(self._vector_bits(words, kind).sum(dtype=np.int64))
        return n

    @staticmethod
    def _vector_bits(words, kind):
        """Set bits of each word's vector mask (12 for VECT_12, 8 for VECT_8, else none)."""
        masks = (kind == VECT_12) * np.uint16(0xFFF) + (kind == VECT_8) * np.uint16(0xFF)
        return np.bitwise_count(words & masks)

    def _counts(self, words, kind):
        """(events per event word (EVT_ADDR_X, VECT_12, VECT_8) of these words, in order;
        the column state after them). Mirrors faery 0.7.1: EVT_ADDR_X and VECT_BASE_X set
        the column, a vector advances it by 12 / 8 but not past ``width - 1``, and its mask
        is cut to the ``width - x`` columns left."""
        sel = np.flatnonzero((kind >= EVT_ADDR_X) & (kind <= VECT_8))
        k = kind[sel]
        v = (words[sel] & 0xFFF).astype(np.int64)
        is_set = k <= VECT_BASE_X
        inc = np.where(k == VECT_12, 12, np.where(k == VECT_8, 8, 0))
        before = np.cumsum(inc) - inc  # column advance before each word
        seg = np.cumsum(is_set)  # which setter the word follows (0: the carried state)
        base = np.concatenate([[self.x], v[is_set] & 0x7FF])
        start = np.concatenate([[0], before[is_set]])
        x = np.minimum(base[seg] + before - start[seg], self.width - 1)
        x_after = int(min(x[-1] + inc[-1], self.width - 1)) if len(sel) else self.x
        room = np.clip(self.width - x, 0, 12)
        bits = np.minimum(np.where(k == VECT_12, 12, 8), room)
        counts = np.where(k == EVT_ADDR_X, 1, np.bitwise_count(v & ((1 << bits) - 1)))
        return counts[k != VECT_BASE_X], x_after


class Evt3Packets:
    """The words of an EVT 3.0 file cut as faery 0.7.1 cuts them into packets, each timed
    by an :class:`Evt3Clock` (:meth:`Evt3Clock.feed_packet`).

    The words after the header are read through a memory map (no copy of the
    file), ``packet_words`` at a time.

    Args:
      path: the file.
      offset: byte offset of the first word (faery's end of the header).
      width, t0: as :class:`Evt3Clock`.
      packet_words: words per packet (:data:`FAERY_PACKET_WORDS`).
    """

    #: packets checked at once by :meth:`Evt3Clock.agree_ahead` (fewer numpy calls)
    batch = 16

    def __init__(self, path, *, offset: int, width: int, t0: int = 0, packet_words=None):
        size = os.path.getsize(path)
        self.n_words = max(0, (size - offset) // 2)
        self.words = (
            np.memmap(path, dtype="<u2", mode="r", offset=offset, shape=(self.n_words,))
            if self.n_words
            else np.empty(0, np.uint16)
        )
        self.clock = Evt3Clock(width=width, t0=t0)
        self.packet_words = int(packet_words or FAERY_PACKET_WORDS)
        self.pos = 0
        self.ahead = []  # event counts of the next packets whose faery times are right
        self.ahead_start = 0  # (word, column state) where those packets start
        self.ahead_x = 0
        self.single = 0  # packets to take one by one (after a batch that did not agree)

    def next_packet(self, n_events: int) -> tuple[int, np.ndarray] | None:
        """The times of the next packet's ``n_events`` events: None when faery's own are
        right, else ``(dropped, t)`` as :meth:`Evt3Clock.feed`.

        Raises:
          ValueError: no words are left, or they yield another number of events.
        """
        if self.pos >= self.n_words:
            raise ValueError("faery decoded more packets than the EVT3 words fill")
        size = self.packet_words
        if not self.ahead and not self.single:
            words = self.words[self.pos : self.pos + self.batch * size]
            found = self.clock.agree_ahead(words, size)
            if found is None:
                self.single = self.batch
            else:
                self.ahead, self.ahead_x = found[0][::-1], found[1]
                self.ahead_start = self.pos
        start, stop = self.pos, min(self.n_words, self.pos + size)
        self.pos = stop
        if self.ahead:
            expected = self.ahead.pop()
            if expected != n_events:  # a vector cut at the right edge: count exactly
                x = self.clock.x_after(self.words[self.ahead_start : start], self.ahead_x)
                expected = self.clock.count_events(self.words[start:stop], x)
            if expected != n_events:
                raise ValueError(
                    f"the EVT3 words of a packet yield {expected} CD events, faery decoded "
                    f"{n_events}"
                )
            return None
        self.single -= 1
        return self.clock.feed_packet(self.words[start:stop], n_events)

    def words_left(self) -> int:
        return self.n_words - self.pos

    def close(self) -> None:
        self.words = np.empty(0, np.uint16)
