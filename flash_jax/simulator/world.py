"""The world: a long procedurally textured wall along a 1-D route.

The wall is stored as a 2-D log-reflectance image ``log_reflectance[row,
col]`` (float32) whose texel is exactly one camera pixel at the preset's
viewing distance (``texel_m = distance_m / focal_px``). At route position
``p`` metres (and no jitter) image column ``u`` sees texture column
``margin_cols + p / texel_m + u`` and image row ``v`` texture row
``margin_rows + v``. The texture has structure at several scales:

* multi-octave value noise (blobs, from metres down to a few pixels);
* panels: piecewise-constant vertical strips with a horizontal split (sharp
  vertical and horizontal edges, like doors, cupboards, fences);
* repeated segments: one periodic brick/window pattern reused in several
  places along the route, so that distinct places look alike (aliasing);
* landmarks: a few large high-contrast discs, rings and crosses;
* pixel-scale fine detail (foliage, carpet), the main source of events.

Everything is deterministic given ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import check_int, check_number
from .presets import SimPreset, get_preset

__all__ = ["Route", "make_route"]


@dataclass(frozen=True, eq=False)
class Route:
    """A textured route (see the module docstring for the layout).

    Attributes:
      seed: the seed it was generated from.
      preset: the :class:`SimPreset` whose texel size and texture statistics
        it was made with.
      length_m: drivable length; camera positions lie in ``[0, length_m]``.
      log_reflectance: float32 ``(rows, cols)`` wall texture, natural log.
      margin_rows: rows above (and below) the nominal view, for pitch jitter.
      margin_cols: columns before route position 0, for yaw jitter.
    """

    seed: int
    preset: SimPreset
    length_m: float
    log_reflectance: np.ndarray
    margin_rows: int
    margin_cols: int

    @property
    def texel_m(self) -> float:
        """Metres of wall per texture column (= per camera pixel)."""
        return self.preset.texel_m

    def key(self) -> dict:
        """The parameters that determine the texture (for cache keys)."""
        return {"seed": self.seed, "length_m": self.length_m, "preset": self.preset.to_dict()}


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth random field, zero mean unit-ish variance, features ~``cell`` texels."""
    rows, cols = shape
    cell = max(float(cell), 1.0)
    gr = int(np.ceil(rows / cell)) + 2
    gc = int(np.ceil(cols / cell)) + 2
    grid = rng.standard_normal((gr, gc)).astype(np.float32)
    off_r, off_c = rng.uniform(0, 1, size=2)

    def axis(n):
        pos = np.arange(n) / cell + np.float32(0)
        i0 = np.floor(pos).astype(np.int64)
        f = pos - i0
        f = f * f * (3 - 2 * f)  # smoothstep: no kinks at cell borders
        return i0, f.astype(np.float32)

    ri, rf = axis(rows)
    ci, cf = axis(cols)
    ri = np.minimum(ri + int(off_r > 0.5), gr - 2)
    ci = np.minimum(ci + int(off_c > 0.5), gc - 2)
    a = grid[ri][:, ci]
    b = grid[ri][:, ci + 1]
    c = grid[ri + 1][:, ci]
    d = grid[ri + 1][:, ci + 1]
    top = a + (b - a) * cf[None, :]
    bot = c + (d - c) * cf[None, :]
    return top + (bot - top) * rf[:, None]


def _blur3(img: np.ndarray) -> np.ndarray:
    """[1, 2, 1]/4 blur along both axes (lens blur; edges replicate)."""
    p = np.pad(img, 1, mode="edge")
    h = 0.25 * p[:, :-2] + 0.5 * p[:, 1:-1] + 0.25 * p[:, 2:]
    return (0.25 * h[:-2] + 0.5 * h[1:-1] + 0.25 * h[2:]).astype(np.float32)


def make_route(
    seed: int = 0, *, preset: str | SimPreset = "indoor", length_m: float | None = None
) -> Route:
    """Generate a textured route, deterministically from ``seed``.

    Args:
      seed: integer seed; different seeds give unrelated routes.
      preset: ``"indoor"``, ``"outdoor"`` or a :class:`SimPreset`; fixes the
        texel size (``distance_m / focal_px``) and texture statistics.
      length_m: drivable length in metres (default: the preset's
        ``route_length_m``).

    Returns:
      A :class:`Route` whose texture is ``(height + 2 * margin_rows,
      length_m / texel_m + width + 2 * margin_cols)`` texels, float32.

    Raises:
      ValueError: non-positive length, or a texture above 64 M texels.
    """
    cfg = get_preset(preset)
    seed = check_int("seed", seed)
    length_m = check_number(
        "length_m", cfg.route_length_m if length_m is None else length_m, positive=True
    )
    width, height = cfg.sensor_size
    jitter_px = np.deg2rad(cfg.jitter_deg) * cfg.focal_px
    margin = int(np.ceil(3.0 * jitter_px)) + 4
    rows = height + 2 * margin
    cols = int(np.ceil(length_m / cfg.texel_m)) + width + 2 * margin + 2
    if rows * cols > 64_000_000:
        raise ValueError(
            f"route texture would be {rows}x{cols} texels; shorten length_m ({length_m} m)"
        )
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    shape = (rows, cols)
    tex = np.zeros(shape, dtype=np.float32)

    # Multi-octave blobs: cell sizes relative to the view height.
    for cell_frac, amp in ((0.8, 0.45), (0.3, 0.35), (0.1, 0.25), (0.035, 0.2)):
        tex += np.float32(amp) * _value_noise(rng, shape, cell_frac * height)

    # Panels with sharp vertical edges and a horizontal split.
    widths = rng.uniform(0.15, 1.2, size=cols // 10 + 2) * height
    bounds = np.cumsum(widths)
    n_panels = int(np.searchsorted(bounds, cols)) + 1
    panel = np.searchsorted(bounds[:n_panels], np.arange(cols), side="right")
    top = rng.normal(0.0, 0.5, size=n_panels + 1).astype(np.float32)
    bottom = rng.normal(0.0, 0.5, size=n_panels + 1).astype(np.float32)
    split = rng.uniform(0.2, 0.8, size=n_panels + 1) * rows
    is_top = np.arange(rows)[:, None] < split[panel][None, :]
    tex += np.where(is_top, top[panel][None, :], bottom[panel][None, :])

    # Repeated segments: one periodic pattern reused along the route.
    if cfg.repeat_fraction > 0:
        period_c = int(rng.integers(height // 4, height // 2))
        period_r = int(rng.integers(height // 6, height // 3))
        duty = 0.55
        rr = (np.arange(rows) % period_r) < duty * period_r
        stagger = ((np.arange(rows) // period_r) % 2)[:, None] * (period_c // 2)
        cc2 = ((np.arange(cols)[None, :] + stagger) % period_c) < duty * period_c
        pattern = np.where(rr[:, None] & cc2, 0.9, -0.6).astype(np.float32)
        seg_len = int(rng.integers(width, 3 * width))
        n_seg = max(1, int(round(cfg.repeat_fraction * cols / seg_len)))
        starts = np.sort(rng.choice(max(cols - seg_len, 1), size=n_seg, replace=False))
        mask = np.zeros(cols, dtype=bool)
        for s in starts:
            mask[s : s + seg_len] = True
        # Inside a segment the pattern replaces the panels and coarse blobs.
        tex = np.where(mask[None, :], 0.3 * tex + pattern, tex)

    # Landmarks: large high-contrast shapes.
    n_land = max(1, int(round(length_m / cfg.landmark_spacing_m)))
    rr_all = np.arange(rows, dtype=np.float32)
    for _ in range(n_land):
        cx = rng.uniform(0, cols)
        cy = rng.uniform(0.3, 0.7) * rows
        rad = rng.uniform(0.15, 0.35) * height
        c0, c1 = int(max(cx - rad - 1, 0)), int(min(cx + rad + 2, cols))
        if c1 <= c0:
            continue
        dx = np.arange(c0, c1, dtype=np.float32)[None, :] - cx
        dy = rr_all[:, None] - cy
        r = np.sqrt(dx * dx + dy * dy)
        kind = int(rng.integers(3))
        sign = np.float32(rng.choice([-1.5, 1.5]))
        if kind == 0:  # disc
            shape_mask = r < rad
        elif kind == 1:  # ring
            shape_mask = (r < rad) & (r > 0.6 * rad)
        else:  # cross
            shape_mask = (r < rad) & ((np.abs(dx) < 0.2 * rad) | (np.abs(dy) < 0.2 * rad))
        tex[:, c0:c1] = np.where(shape_mask, sign, tex[:, c0:c1])

    # Pixel-scale detail: where most events come from.
    if cfg.fine_detail > 0:
        fine = _value_noise(rng, shape, 2.0) + 0.5 * _value_noise(rng, shape, 5.0)
        tex += np.float32(cfg.fine_detail) * fine

    tex = _blur3(tex * np.float32(cfg.texture_contrast))
    tex -= np.float32(tex.mean())
    return Route(
        seed=seed,
        preset=cfg,
        length_m=length_m,
        log_reflectance=tex,
        margin_rows=margin,
        margin_cols=margin,
    )
