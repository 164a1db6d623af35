"""Pixel choice for the sparse-pixel baselines (Rand-Pix+SAD, Sparse-Event-VPR).

Every selector returns a :class:`PixelSelection`: flat row-major indices
``y * W + x`` into ``(H, W)`` frames plus their ``(x, y)`` coordinates (for
plotting), deterministic given the seed. Statistics of the reference set are
accumulated chunk by chunk in int64/float64, so a 1.3 M-frame uint8 database is
never widened as a whole.

* ``random``: ``n_pixels`` distinct pixels drawn uniformly (Rand-Pix+SAD).
* ``variance``: the ``n_pixels`` pixels with the highest variance of the
  reference count frames ("pixels with high variance across the reference
  set", the Flash paper's description of Sparse-Event-VPR); ranked exactly by
  the integer ``n * sum(c**2) - sum(c)**2``; ties -> lowest flat index.
* ``mean-sampling``: the sampler of the public Sparse-Event-VPR code (Fischer &
  Milford, RA-L 2022), see :func:`mean_sampling_pixels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import check_number, check_positive
from .frames import check_count_frames

__all__ = [
    "ORIGINAL_EXCLUSION_RADIUS_PX",
    "ORIGINAL_OUTLIER_VALUE",
    "ORIGINAL_SENSOR_SIZE",
    "ORIGINAL_WINDOW_US",
    "PixelSelection",
    "mean_sampling_options",
    "mean_sampling_pixels",
    "random_pixels",
    "variance_pixels",
]

_STAT_CHUNK = 8192  # frames per pass when accumulating statistics

#: The original Sparse-Event-VPR code's settings and the frames they were made for:
#: a 7-pixel exclusion radius on full-resolution DAVIS346 (346x260) frames of 1 s,
#: hot pixels given a mean count of 0.01 events per frame.
ORIGINAL_EXCLUSION_RADIUS_PX: float = 7.0
ORIGINAL_SENSOR_SIZE: tuple[int, int] = (346, 260)
ORIGINAL_WINDOW_US: float = 1e6
ORIGINAL_OUTLIER_VALUE: float = 0.01


@dataclass(frozen=True)
class PixelSelection:
    """Pixels chosen for a sparse-pixel method.

    Attributes:
      flat_index: int64 ``(n_pixels,)`` row-major indices ``y * W + x``, in
        the order chosen.
      frame_shape: ``(H, W)`` of the frames.
      selection: ``"random"``, ``"variance"`` or ``"mean-sampling"``.
      n_spaced: how many of the first pixels respect the exclusion radius
        (``mean-sampling`` only; equals ``n_pixels`` unless it fell back).
    """

    flat_index: np.ndarray
    frame_shape: tuple[int, int]
    selection: str
    n_spaced: int

    @property
    def x(self) -> np.ndarray:
        """Column of each chosen pixel, int64 ``(n_pixels,)``."""
        return self.flat_index % self.frame_shape[1]

    @property
    def y(self) -> np.ndarray:
        """Row of each chosen pixel, int64 ``(n_pixels,)``."""
        return self.flat_index // self.frame_shape[1]

    @property
    def xy(self) -> np.ndarray:
        """``(n_pixels, 2)`` int64 ``(x, y)`` pairs, e.g. for ``plt.scatter(*sel.xy.T)``."""
        return np.stack([self.x, self.y], axis=1)

    @property
    def fell_back(self) -> bool:
        """True when the exclusion radius could not be kept for every pixel."""
        return self.n_spaced < self.flat_index.size


def _check_n(n_pixels, frame_shape) -> int:
    h, w = frame_shape
    n_pixels = check_positive("n_pixels", n_pixels)
    if n_pixels > h * w:
        raise ValueError(f"n_pixels={n_pixels} exceeds the {w}x{h} = {h * w} pixels of a frame")
    return int(n_pixels)


def _frame_shape(frame_shape) -> tuple[int, int]:
    h, w = (int(v) for v in frame_shape)
    if h < 1 or w < 1:
        raise ValueError(f"frame_shape must be positive (H, W), got {frame_shape!r}")
    return h, w


def random_pixels(frame_shape, *, n_pixels: int = 150, seed: int = 0) -> PixelSelection:
    """``n_pixels`` distinct pixels drawn uniformly at random (Rand-Pix+SAD).

    Args:
      frame_shape: ``(H, W)`` of the frames.
      n_pixels: how many pixels.
      seed: seed of ``numpy.random.default_rng``.
    """
    shape = _frame_shape(frame_shape)
    n = _check_n(n_pixels, shape)
    rng = np.random.default_rng(seed)
    idx = rng.choice(shape[0] * shape[1], size=n, replace=False).astype(np.int64)
    return PixelSelection(idx, shape, "random", n)


def _pixel_sums(refs: np.ndarray, clip: int | None):
    """Per-pixel ``sum(c)`` and ``sum(c**2)`` (int64 ``(H*W,)``) over the reference set."""
    n, h, w = refs.shape
    flat = refs.reshape(n, h * w)
    s1 = np.zeros(h * w, np.int64)
    s2 = np.zeros(h * w, np.int64)
    for start in range(0, n, _STAT_CHUNK):
        block = flat[start : start + _STAT_CHUNK].astype(np.int64)
        if clip is not None:
            np.minimum(block, clip, out=block)
        s1 += block.sum(axis=0)
        s2 += (block * block).sum(axis=0)
    return s1, s2


def variance_pixels(ref_frames, *, n_pixels: int = 150, clip: int | None = None) -> PixelSelection:
    """The ``n_pixels`` highest-variance pixels of the reference count frames.

    Variance is ranked exactly by the integer ``n * sum(c**2) - sum(c)**2``
    (``n`` times the variance times ``n``; Python integers, no overflow).
    Ties -> lowest flat index, so a constant reference set gives pixels
    ``0 .. n_pixels - 1``.

    Args:
      ref_frames: uint8/uint16 ``(n_ref, H, W)`` reference count frames.
      n_pixels: how many pixels.
      clip: clip counts at this value before the statistics (None: no clip).

    Raises:
      TypeError: wrong dtype. ValueError: empty set, ``n_pixels`` too large.
    """
    refs = check_count_frames("reference frames", ref_frames)
    if refs.shape[0] == 0:
        raise ValueError("the reference set is empty")
    shape = refs.shape[1:]
    k = _check_n(n_pixels, shape)
    s1, s2 = _pixel_sums(refs, clip)
    n = refs.shape[0]
    key = [n * int(b) - int(a) * int(a) for a, b in zip(s1, s2, strict=True)]
    order = sorted(range(len(key)), key=lambda i: (-key[i], i))
    return PixelSelection(
        np.asarray(order[:k], np.int64), (int(shape[0]), int(shape[1])), "variance", k
    )


def mean_sampling_options(
    frame_size, *, window_us, sensor_size=ORIGINAL_SENSOR_SIZE
) -> dict[str, float]:
    """The original sampler's radius and hot-pixel weight, scaled to these frames.

    * ``exclusion_radius`` = 7 px x ``frame_width / sensor_width``: the original
      keeps 7 sensor pixels between chosen pixels at 346x260; on 86x65 frames
      of a DAVIS346 that is 7 x 86 / 346 = 1.74 frame pixels (7 frame pixels
      there would leave room for only ~87 of 150 pixels).
    * ``outlier_value`` = 0.01 x ``(window / 1 s)`` x ``(sensor pixels per
      frame pixel)``: the weight 0.01 is a mean count per 1 s frame of one
      sensor pixel; mean counts grow linearly with the window and with the
      number of sensor pixels a frame pixel sums, so the weight keeps the
      same place relative to the typical means (e.g. 0.125 ms windows on
      86x65 frames: 0.01 x 1.25e-4 x 16.1 = 2.0e-5).

    Args:
      frame_size: ``(width, height)`` of the frames.
      window_us: the window duration, microseconds.
      sensor_size: ``(width, height)`` of the sensor the frames come from.

    Returns:
      ``{"exclusion_radius": float, "outlier_value": float}``, keyword
      options of :func:`mean_sampling_pixels` (and of the
      ``sparse-event-vpr-mean-sampling`` method).
    """
    fw, fh = (int(v) for v in frame_size)
    sw, sh = (int(v) for v in sensor_size)
    w = float(window_us)
    if min(fw, fh, sw, sh) < 1 or not (w > 0):
        raise ValueError(
            f"need positive sizes and window, got frame {frame_size}, sensor {sensor_size}, "
            f"window {window_us!r} us"
        )
    return {
        "exclusion_radius": ORIGINAL_EXCLUSION_RADIUS_PX * fw / sw,
        "outlier_value": ORIGINAL_OUTLIER_VALUE * (w / ORIGINAL_WINDOW_US) * (sw * sh) / (fw * fh),
    }


def mean_sampling_pixels(
    ref_frames,
    *,
    n_pixels: int = 150,
    seed: int = 0,
    exclusion_radius: float = 7.0,
    clip: int | None = 10,
    outlier_sigma: float = 2.0,
    outlier_value: float = 0.01,
) -> PixelSelection:
    """Sparse-Event-VPR's sampler: random pixels, probability ~ mean event count.

    As in the public code of Fischer & Milford (RA-L 2022):

    1. ``m`` = per-pixel mean count over the reference frames, counts clipped
       at ``clip`` (the code's burst removal at 10);
    2. pixels with ``m > mean(m) + outlier_sigma * std(m)`` (statistics over
       the image) are set to ``outlier_value`` (hot pixels are rarely drawn);
    3. probabilities ``p = m / sum(m)``;
    4. pixels are drawn one at a time; a pixel at Euclidean distance
       ``<= exclusion_radius`` from one already chosen is rejected.

    Step 4 is done without a rejection loop: each draw is from ``p``
    restricted to the still-eligible pixels (not chosen, farther than the
    radius from all chosen) and renormalised, which is the distribution that
    rejection sampling converges to, but cannot stall (the original raises
    after 100 consecutive rejections).

    Fallback, when the radius makes ``n_pixels`` impossible: if every eligible
    pixel has ``p = 0`` the draw is uniform over the eligible pixels (spacing
    kept); once no pixel is eligible, the remaining pixels are drawn from all
    not-yet-chosen pixels by ``p`` (uniform if those are all 0), ignoring the
    radius. ``PixelSelection.n_spaced`` says how many pixels kept the radius
    (``fell_back`` is True when fewer than ``n_pixels``). An all-zero reference
    set gives uniform draws.

    Args:
      ref_frames: uint8/uint16 ``(n_ref, H, W)`` reference count frames.
      n_pixels: how many pixels.
      seed: seed of ``numpy.random.default_rng``.
      exclusion_radius: minimum distance in (frame) pixels, exclusive. The
        original's 7 px are sensor pixels of a 346-wide DAVIS346: scale it to
        the frame with :func:`mean_sampling_options` (1.74 px at 86x65).
      clip: clip counts at this value before averaging (None: no clip).
      outlier_sigma: outlier threshold in standard deviations of ``m``.
      outlier_value: mean count given to outliers, in counts per frame (the
        original's 0.01 is for 1 s full-resolution frames; scale it with
        :func:`mean_sampling_options`).
    """
    refs = check_count_frames("reference frames", ref_frames)
    if refs.shape[0] == 0:
        raise ValueError("the reference set is empty")
    h, w = (int(v) for v in refs.shape[1:])
    k = _check_n(n_pixels, (h, w))
    exclusion_radius = check_number("exclusion_radius", exclusion_radius, minimum=0)
    s1, _ = _pixel_sums(refs, clip)
    mean = s1.astype(np.float64) / refs.shape[0]
    weights = mean.copy()
    weights[mean > mean.mean() + outlier_sigma * mean.std()] = outlier_value
    rng = np.random.default_rng(seed)
    ys, xs = np.divmod(np.arange(h * w), w)
    eligible = np.ones(h * w, bool)
    unchosen = np.ones(h * w, bool)
    chosen: list[int] = []
    n_spaced = 0
    r2 = float(exclusion_radius) ** 2
    for _ in range(k):
        pool = eligible if eligible.any() else unchosen
        if pool is eligible:
            n_spaced += 1
        p = np.where(pool, weights, 0.0)
        total = p.sum()
        p = pool / pool.sum() if total <= 0 else p / total
        pick = int(rng.choice(h * w, p=p))
        chosen.append(pick)
        unchosen[pick] = False
        eligible[pick] = False
        eligible &= (ys - ys[pick]) ** 2 + (xs - xs[pick]) ** 2 > r2
    return PixelSelection(np.asarray(chosen, np.int64), (h, w), "mean-sampling", n_spaced)
