"""A traverse: one recording of a route, as events plus ground-truth positions.

Readers of real datasets (:mod:`flash_jax.datasets`) and the simulator
(:mod:`flash_jax.simulator`) both return a :class:`Traverse`; the evaluation
code only ever sees this type.

Positions are a time series sampled at ``times_us`` (float64 microseconds, on
the same clock as the events) and linearly interpolated in between
(:meth:`Positions.at`). Their ``kind`` says how distances are measured:

* ``"metres"`` -- Euclidean coordinates in metres, shape ``(k, d)``;
* ``"latlon"`` -- WGS84 latitude, longitude in degrees, shape ``(k, 2)``;
  distances are geodesic (haversine) metres;
* ``"percent"`` -- route progress in percent, shape ``(k, 1)``;
* ``"frame"`` -- a frame/place index, shape ``(k, 1)`` (frame-aligned data).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .events import validate_events

__all__ = ["POSITION_KINDS", "Positions", "Traverse"]

POSITION_KINDS = ("metres", "latlon", "percent", "frame")


@dataclass(frozen=True)
class Positions:
    """Ground-truth positions as a function of time.

    Attributes:
      times_us: sample times, float64 microseconds, shape ``(k,)``, strictly
        increasing.
      values: positions at those times, float64, shape ``(k, d)``.
      kind: one of :data:`POSITION_KINDS` (see the module docstring).
    """

    times_us: np.ndarray
    values: np.ndarray
    kind: str

    def __post_init__(self):
        times = np.asarray(self.times_us, dtype=np.float64)
        values = np.asarray(self.values, dtype=np.float64)
        if values.ndim == 1:
            values = values[:, None]
        if times.ndim != 1 or values.ndim != 2 or len(times) != len(values):
            raise ValueError(
                f"positions need times (k,) and values (k, d), got {times.shape} and {values.shape}"
            )
        if len(times) == 0:
            raise ValueError("positions need at least one sample")
        if np.any(np.diff(times) <= 0):
            i = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
            raise ValueError(f"position times must increase strictly; times_us[{i}] does not")
        if not np.all(np.isfinite(values)):
            raise ValueError("position values must be finite")
        if self.kind not in POSITION_KINDS:
            raise ValueError(f"position kind must be one of {POSITION_KINDS}, got {self.kind!r}")
        if self.kind == "latlon" and values.shape[1] != 2:
            raise ValueError(f"latlon positions need 2 columns, got {values.shape[1]}")
        object.__setattr__(self, "times_us", times)
        object.__setattr__(self, "values", values)

    def at(self, t_us) -> np.ndarray:
        """Positions at times ``t_us`` (float µs, shape ``(n,)``) -> ``(n, d)``.

        Linear interpolation between samples; times outside the sampled range
        take the first/last sample (clamped, no extrapolation).
        """
        t = np.asarray(t_us, dtype=np.float64).reshape(-1)
        out = np.empty((len(t), self.values.shape[1]), dtype=np.float64)
        for j in range(self.values.shape[1]):
            out[:, j] = np.interp(t, self.times_us, self.values[:, j])
        return out


@dataclass(frozen=True)
class Traverse:
    """One recording of a route.

    Attributes:
      name: e.g. ``"sunset1"`` or ``"synthetic-indoor-ref"``.
      events: the event stream (:data:`flash_jax.EVENT_DTYPE`).
      sensor_size: ``(width, height)`` of the camera.
      positions: ground truth as a function of time.
      metadata: free-form facts (source files, sync offsets, simulator seed...).
    """

    name: str
    events: np.ndarray
    sensor_size: tuple[int, int]
    positions: Positions
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "sensor_size", tuple(int(v) for v in self.sensor_size))
        object.__setattr__(
            self, "events", validate_events(self.events, sensor_size=self.sensor_size)
        )
