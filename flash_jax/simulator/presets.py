"""Simulator configuration: the camera/scene presets and the simulator version.

A :class:`SimPreset` fixes everything about a synthetic recording that is not
the route itself, the speed profile, the illumination or the noise seed: the
virtual camera (a side-facing DAVIS346 at a fixed distance from a textured
wall), the event-pixel model (contrast thresholds, refractory period, noise)
and the texture statistics used by :func:`flash_jax.simulator.make_route`.

Units: metres, seconds (``*_s``), microseconds (``*_us``), hertz (``*_hz``),
pixels (``*_px``); log intensities are natural logs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..checks import check_number, check_size

__all__ = ["PRESETS", "SIMULATOR_VERSION", "SimPreset", "get_preset"]

#: Bumped whenever a change alters the events produced for given parameters;
#: part of every cache key, so a stale cache is never reused.
SIMULATOR_VERSION = "1"


@dataclass(frozen=True)
class SimPreset:
    """A virtual camera looking sideways at a textured wall, and its pixels.

    The camera translates parallel to the wall at ``distance_m``; one sensor
    pixel then covers ``texel_m = distance_m / focal_px`` metres of wall, and
    the image moves by ``speed * focal_px / distance_m`` pixels per second.
    The route texture (:func:`~flash_jax.simulator.make_route`) is generated
    at exactly that texel size, so rendering a view is a sub-pixel shift.

    Attributes:
      name: preset name (``"indoor"``, ``"outdoor"`` or a custom one).
      sensor_size: ``(width, height)`` in pixels; DAVIS346 is ``(346, 260)``.
      focal_px: focal length in pixels (250 px ~ the 70 deg horizontal field
        of view of a DAVIS346 with a 4.5 mm lens).
      distance_m: camera-to-wall distance.
      speed_mps: nominal speed along the route.
      route_length_m: default length of a route for this preset.
      render_hz: render steps per second; event timestamps are interpolated
        linearly between steps. Keep ``flow / render_hz`` below ~0.5 px.
      threshold: mean ON and OFF contrast threshold (log-intensity units).
      threshold_sigma: standard deviation of the per-pixel thresholds (fixed
        per camera, i.e. the same across traverses of one ``camera_seed``).
      refractory_us: a pixel fires no event sooner than this after its last.
      noise_rate_hz: mean background-activity rate per pixel (Poisson; the
        per-pixel rate is log-normally spread around it).
      hot_pixels: number of hot pixels (fixed per camera).
      hot_rate_hz: event rate of each hot pixel.
      jitter_deg: RMS-ish amplitude of the pitch and yaw jitter at nominal
        speed (it fades to zero when the camera stops).
      log_eps: dark level of the lin-log response, ``L = log(I + log_eps)``
        with the wall intensity ``I`` around 1; dimmer illumination therefore
        gives less contrast and fewer events.
      texture_contrast: overall scale of the wall's log reflectance.
      fine_detail: relative weight of the pixel-scale texture (foliage,
        gravel); the main knob of the event rate besides speed.
      repeat_fraction: fraction of the route covered by the repeated
        (aliasing) pattern.
      landmark_spacing_m: mean distance between distinctive landmarks.
    """

    name: str
    sensor_size: tuple[int, int] = (346, 260)
    focal_px: float = 250.0
    distance_m: float = 1.5
    speed_mps: float = 1.0
    route_length_m: float = 40.0
    render_hz: float = 1000.0
    threshold: float = 0.25
    threshold_sigma: float = 0.03
    refractory_us: float = 100.0
    noise_rate_hz: float = 0.05
    hot_pixels: int = 4
    hot_rate_hz: float = 100.0
    jitter_deg: float = 0.15
    log_eps: float = 0.05
    texture_contrast: float = 0.45
    fine_detail: float = 0.0
    repeat_fraction: float = 0.25
    landmark_spacing_m: float = 5.0

    def __post_init__(self):
        w, h = check_size("sensor_size", self.sensor_size)
        object.__setattr__(self, "sensor_size", (w, h))
        if w < 2 or h < 2:
            raise ValueError(f"sensor_size must be at least 2x2, got {self.sensor_size}")
        positive = (
            "focal_px",
            "distance_m",
            "route_length_m",
            "render_hz",
            "threshold",
            "log_eps",
        )
        for name in positive:
            check_number(name, getattr(self, name), positive=True)
        non_negative = (
            "speed_mps",
            "threshold_sigma",
            "refractory_us",
            "noise_rate_hz",
            "hot_pixels",
            "hot_rate_hz",
            "jitter_deg",
            "texture_contrast",
            "fine_detail",
            "repeat_fraction",
        )
        for name in non_negative:
            check_number(name, getattr(self, name), minimum=0)
        if self.repeat_fraction > 0.9:
            raise ValueError(f"repeat_fraction must be <= 0.9, got {self.repeat_fraction}")
        check_number("landmark_spacing_m", self.landmark_spacing_m, positive=True)

    @property
    def texel_m(self) -> float:
        """Metres of wall seen by one pixel."""
        return self.distance_m / self.focal_px

    @property
    def flow_px_per_s(self) -> float:
        """Image motion at nominal speed, pixels per second."""
        return self.speed_mps / self.texel_m

    def to_dict(self) -> dict:
        """All fields as plain JSON-able values (used in cache keys)."""
        d = asdict(self)
        d["sensor_size"] = list(self.sensor_size)
        return d


#: QCR-Event-VPR-like: a robot at ~1 m/s along an indoor wall 1.5 m away.
#: Calibrated to ~230 events/ms at 346x260 (paper: 226.58 events/ms).
INDOOR = SimPreset(name="indoor")

#: Brisbane-Event-VPR-like: a car at ~12 m/s, roadside scenery ~10 m away,
#: dense fine detail (foliage). Calibrated to ~800 events/ms (paper: 809.90).
OUTDOOR = SimPreset(
    name="outdoor",
    distance_m=10.0,
    speed_mps=12.0,
    route_length_m=300.0,
    render_hz=1500.0,
    threshold=0.25,
    noise_rate_hz=0.1,
    hot_pixels=6,
    jitter_deg=0.3,
    texture_contrast=0.46,
    fine_detail=0.15,
    repeat_fraction=0.2,
    landmark_spacing_m=25.0,
)

PRESETS: dict[str, SimPreset] = {"indoor": INDOOR, "outdoor": OUTDOOR}


def get_preset(preset: str | SimPreset) -> SimPreset:
    """A preset by name (``"indoor"``/``"outdoor"``), or the preset itself.

    Raises:
      ValueError: unknown name.
      TypeError: neither a string nor a :class:`SimPreset`.
    """
    if isinstance(preset, SimPreset):
        return preset
    if isinstance(preset, str):
        try:
            return PRESETS[preset]
        except KeyError:
            raise ValueError(
                f"unknown simulator preset {preset!r}; choose one of {sorted(PRESETS)} "
                "or pass a SimPreset"
            ) from None
    raise TypeError(f"preset must be a name or a SimPreset, got {type(preset).__name__}")
