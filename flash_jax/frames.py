"""Windows of events -> binary and count frames.

Conventions:

* windows are disjoint and half-open, ``[t_start + i*delta, t_start + (i+1)*delta)``
  with exact (possibly fractional) durations (see :mod:`flash_jax.windows`);
  the incomplete last window is dropped; empty windows are kept as all-zero
  frames (a silent camera still produces queries);
* frames are stamped with their window **start** (float64 µs);
* downsampling maps sensor pixel ``(x, y)`` of a ``W x H`` sensor to
  ``(x * W' // W, y * H' // H)`` of a ``W' x H'`` frame, so every sensor pixel
  lands in exactly one frame pixel; the default 86x65 is the 0.25 resize of
  the DAVIS346 (346x260) that the paper's percentages imply (its text says
  86x45, but a 0.25 resize of 260 rows gives 65). ``frame_size == sensor_size`` means no
  downsampling;
* frame stacks are ``(n_windows, H, W)`` row-major; polarity is ignored
  (binary frames mark "any event", counts add ON and OFF);
* every builder computes its output's bytes first and refuses more than the
  per-call limit (:mod:`flash_jax.limits`: half the physical memory, or
  ``$FLASH_JAX_MAX_BYTES``) with a :class:`~flash_jax.limits.MemoryLimitError`
  naming the windows and bytes, before allocating anything.

Cost: a builder makes one pass over the events of the windows it builds and
writes its output once (packed: ``ceil(H * W / 32)`` uint32 words per frame);
measured timings are in ``experiments/results/frame_building/notes.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from .bits import n_words, pack_frames
from .checks import check_size
from .events import DAVIS346, validate_events
from .limits import check_allocation
from .windows import STARTS_PEAK_BYTES, WindowGrid, as_window_us, format_window, window_grid

__all__ = [
    "COUNT_DTYPES",
    "check_count_frames",
    "DEFAULT_FRAME_SIZE",
    "FrameConfig",
    "binary_frames",
    "count_frames",
    "frame_pixel_index",
    "packed_frames",
]

#: Default downsampled frame size (width, height): 0.25 x the DAVIS346.
DEFAULT_FRAME_SIZE: tuple[int, int] = (86, 65)

_INT64_MAX = np.iinfo(np.int64).max
_BLOCK_PIXELS = 1 << 26  # dense scratch per block: 64 MB of bools


@dataclass(frozen=True)
class FrameConfig:
    """How frames were made: everything a query must share with its database.

    Attributes:
      sensor_size: ``(width, height)`` of the camera.
      frame_size: ``(width, height)`` of the (downsampled) frames.
      window_us: window duration, exact Fraction of microseconds.
    """

    sensor_size: tuple[int, int] = DAVIS346
    frame_size: tuple[int, int] = DEFAULT_FRAME_SIZE
    window_us: Fraction = Fraction(125, 1)

    def __post_init__(self):
        sensor = check_size("sensor_size", self.sensor_size)
        frame = check_size("frame_size", self.frame_size)
        if frame[0] > sensor[0] or frame[1] > sensor[1]:
            raise ValueError(
                f"frame_size {frame[0]}x{frame[1]} is larger than the sensor "
                f"{sensor[0]}x{sensor[1]}; frames can only downsample"
            )
        object.__setattr__(self, "sensor_size", sensor)
        object.__setattr__(self, "frame_size", frame)
        object.__setattr__(self, "window_us", as_window_us(self.window_us))

    @property
    def n_pixels(self) -> int:
        """Pixels per frame, ``W' * H'``."""
        return self.frame_size[0] * self.frame_size[1]

    @property
    def n_words(self) -> int:
        """uint32 words per packed frame."""
        return n_words(self.frame_size)

    def describe(self) -> str:
        """E.g. ``'86x65 frames from a 346x260 sensor, 125 us windows'``."""
        return (
            f"{self.frame_size[0]}x{self.frame_size[1]} frames from a "
            f"{self.sensor_size[0]}x{self.sensor_size[1]} sensor, {self.window_us} us windows"
        )


#: Dtypes of count frames the count baselines accept (see :func:`count_frames`).
COUNT_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))


def check_count_frames(name: str, frames) -> np.ndarray:
    """Validate count frames ``(n, H, W)`` uint8/uint16; return them as numpy (no copy)."""
    if not hasattr(frames, "dtype") or not hasattr(frames, "shape"):
        frames = np.asarray(frames)
    if np.dtype(frames.dtype) not in COUNT_DTYPES:
        raise TypeError(
            f"{name} must be count frames of dtype uint8 or uint16 (see "
            f"flash_jax.count_frames(..., dtype=np.uint8)), got dtype {frames.dtype}"
        )
    if frames.ndim != 3:
        raise ValueError(f"{name} must have shape (n, H, W), got {tuple(frames.shape)}")
    if frames.shape[1] == 0 or frames.shape[2] == 0:
        raise ValueError(f"{name} have empty frames of shape {tuple(frames.shape[1:])}")
    return np.asarray(frames)


def frame_pixel_index(x, y, *, sensor_size=DAVIS346, frame_size=DEFAULT_FRAME_SIZE) -> np.ndarray:
    """Flat frame pixel ``y' * W' + x'`` of sensor pixels ``(x, y)`` (int64)."""
    (w, h), (fw, fh) = sensor_size, frame_size
    xs = np.asarray(x, dtype=np.int64) * fw // w
    ys = np.asarray(y, dtype=np.int64) * fh // h
    return ys * fw + xs


def _windowed(
    events,
    window_us,
    sensor_size,
    frame_size,
    t_start,
    t_end,
    windows,
    what,
    bytes_of,
    scratch_of=None,
):
    """Validated config, window count, starts, and (output window, flat pixel) per event.

    ``bytes_of(config)`` is the output's bytes per window, ``scratch_of(config,
    n_out)`` the builder's scratch bytes besides it: the total is refused
    (:func:`flash_jax.limits.check_allocation`) before anything is allocated.
    """
    config = FrameConfig(sensor_size=sensor_size, frame_size=frame_size, window_us=window_us)
    events = validate_events(events, sensor_size=config.sensor_size)
    t = events["t"]
    grid = window_grid(t, config.window_us, t_start=t_start, t_end=t_end)
    sel = None if windows is None else _check_windows(windows, grid.n_windows)
    n_out = grid.n_windows if sel is None else len(sel)
    check_allocation(
        what,
        n_out,
        bytes_of(config) + STARTS_PEAK_BYTES,  # + the starts (peak of their computation)
        unit=f"windows of {format_window(config.window_us)}",
        advice="use a longer window, a shorter span (t_start/t_end) or a window subset (windows=)",
        fixed_bytes=0 if scratch_of is None else scratch_of(config, n_out),
    )
    lo, hi = _event_range(t, grid)
    inside = events[lo:hi]
    win = grid.index_of(inside["t"])
    pix = frame_pixel_index(
        inside["x"], inside["y"], sensor_size=config.sensor_size, frame_size=config.frame_size
    )
    if sel is None:
        return config, grid.n_windows, grid.starts_us(), win, pix
    pos = np.searchsorted(sel, win)
    keep = pos < len(sel)
    keep[keep] = sel[pos[keep]] == win[keep]
    return config, len(sel), grid.starts_us(indices=sel), pos[keep], pix[keep]


def _check_windows(windows, n_windows: int) -> np.ndarray:
    sel = np.asarray(windows)
    if sel.ndim != 1 or not (sel.size == 0 or np.issubdtype(sel.dtype, np.integer)):
        raise TypeError(
            f"windows must be a 1-D array of window indices, got {sel.dtype} {sel.shape}"
        )
    sel = sel.astype(np.int64)
    if sel.size and (sel[0] < 0 or sel[-1] >= n_windows or np.any(np.diff(sel) <= 0)):
        raise ValueError(
            f"windows must be strictly increasing indices in [0, {n_windows}), got "
            f"{sel[:5].tolist()}{'...' if sel.size > 5 else ''}"
        )
    return sel


def _event_range(t: np.ndarray, grid: WindowGrid) -> tuple[int, int]:
    start, end = grid.time_range_us()
    end_int = -(-end.numerator // end.denominator)  # t < end  <=>  t < ceil(end) for integer t
    lo = int(np.searchsorted(t, start, side="left"))
    # an end past the largest int64 (t_end = 2**63) holds every event: no int64 overflow
    hi = len(t) if end_int > _INT64_MAX else int(np.searchsorted(t, end_int, side="left"))
    return lo, max(lo, hi)


def binary_frames(
    events,
    window_us,
    *,
    sensor_size=DAVIS346,
    frame_size=DEFAULT_FRAME_SIZE,
    t_start=None,
    t_end=None,
    windows=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Binary frames: pixel = 1 if at least one event of the window fell in it.

    Args:
      events: event stream (:data:`flash_jax.EVENT_DTYPE`), sorted.
      window_us: window duration, µs or a string with a unit (``"0.125ms"``).
      sensor_size: ``(width, height)`` of the sensor.
      frame_size: ``(width, height)`` of the output frames.
      t_start: start of window 0 in µs (default: first event).
      t_end: exclusive end of the covered span in µs (default: last event + 1).
      windows: optional strictly increasing window indices: build only those
        frames (e.g. a query subset of a long traverse; memory O(len(windows))).

    Returns:
      ``(frames, starts_us)``: bool ``(n_windows, H, W)`` and float64
      ``(n_windows,)`` window start times in µs. An empty stream needs
      ``t_start``/``t_end`` and gives all-zero frames (or ``(0, H, W)``).

    Raises:
      ValueError / TypeError: bad events, sizes, window, or ``t_start`` /
        ``t_end`` (non-finite, fractional, outside int64: named).
      MemoryLimitError: the output and the window starts (``n_windows *
        (H*W + 24)`` bytes here) exceed the per-call limit (module docstring).
    """
    config, n, starts, win, pix = _windowed(
        events,
        window_us,
        sensor_size,
        frame_size,
        t_start,
        t_end,
        windows,
        "binary frames",
        lambda c: c.n_pixels,
    )
    fw, fh = config.frame_size
    frames = np.zeros(n * fw * fh, dtype=bool)
    frames[win * (fw * fh) + pix] = True
    return frames.reshape(n, fh, fw), starts


def count_frames(
    events,
    window_us,
    *,
    sensor_size=DAVIS346,
    frame_size=DEFAULT_FRAME_SIZE,
    t_start=None,
    t_end=None,
    windows=None,
    dtype=np.uint16,
) -> tuple[np.ndarray, np.ndarray]:
    """Count frames: pixel = number of events (ON + OFF) of the window in it.

    Same windows and arguments as :func:`binary_frames`, plus:

    Args:
      dtype: unsigned output type, ``uint8``, ``uint16`` (default) or
        ``uint32``. Counts above the type's maximum **saturate** (at sub-ms
        windows counts rarely exceed a few events per pixel). A uint8 stack
        of N 86x65 frames takes N * 5,590 bytes: 0.56 GB for 10^5 frames,
        7.3 GB for the 1.3 M frames of QCR at 0.125 ms (use the 150-pixel
        baselines, or subsample, at that scale).

    Returns:
      ``(frames, starts_us)``: ``dtype (n_windows, H, W)`` and float64 starts.
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.uint32)):
        raise TypeError(f"count frames must be uint8, uint16 or uint32, got {dtype}")
    config, n, starts, win, pix = _windowed(
        events,
        window_us,
        sensor_size,
        frame_size,
        t_start,
        t_end,
        windows,
        f"{dtype} count frames",
        lambda c: c.n_pixels * dtype.itemsize,
    )
    fw, fh = config.frame_size
    hw = fw * fh
    out = np.zeros(n * hw, dtype=dtype)
    cap = np.iinfo(dtype).max
    # One sort of the event keys: O(events log events), independent of the number of
    # windows (a bincount over n_windows * H * W would not be, at sub-ms windows).
    keys, counts = np.unique(win * hw + pix, return_counts=True)
    out[keys] = np.minimum(counts, cap).astype(dtype)
    return out.reshape(n, fh, fw), starts


def _windows_per_block(config) -> int:
    return max(1, _BLOCK_PIXELS // config.n_pixels)


def _packing_scratch(config, n_windows: int) -> int:
    """Peak scratch of :func:`packed_frames`: one block's dense bools, and
    :func:`flash_jax.bits.pack_frames`' padded bool copy and packed words."""
    per_window = config.n_pixels + 32 * config.n_words + 4 * config.n_words
    return min(n_windows, _windows_per_block(config)) * per_window


def packed_frames(
    events,
    window_us,
    *,
    sensor_size=DAVIS346,
    frame_size=DEFAULT_FRAME_SIZE,
    t_start=None,
    t_end=None,
    windows=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Binary frames built directly in packed form (no dense bool stack).

    Equal to ``pack_frames(binary_frames(...)[0])`` (bit order of
    :mod:`flash_jax.bits`), but the memory is O(events + n_windows * words):
    5.8 M windows of 86x65 take 4 GB packed instead of 32 GB as bools. The
    windows are packed in blocks of at most 2**26 pixels; the block's scratch
    (its bools, a padded copy, the words: ~2.1x the block's pixels in bytes,
    at most ~140 MB) is counted in the memory check with the output.

    Returns:
      ``(packed, starts_us)``: uint32 ``(n_windows, words)`` and float64 starts.
    """
    config, n, starts, win, pix = _windowed(
        events,
        window_us,
        sensor_size,
        frame_size,
        t_start,
        t_end,
        windows,
        "packed frames",
        lambda c: 4 * c.n_words,
        _packing_scratch,
    )
    words = config.n_words
    out = np.zeros(n * words, dtype=np.uint32)
    hw = config.n_pixels
    windows_per_block = _windows_per_block(config)
    for w0 in range(0, n, windows_per_block):
        w1 = min(n, w0 + windows_per_block)
        a, b = np.searchsorted(win, [w0, w1], side="left")
        dense = np.zeros((w1 - w0) * hw, dtype=bool)
        dense[(win[a:b] - w0) * hw + pix[a:b]] = True
        out[w0 * words : w1 * words] = pack_frames(
            dense.reshape(w1 - w0, config.frame_size[1], config.frame_size[0])
        ).reshape(-1)
    return out.reshape(n, words), starts
