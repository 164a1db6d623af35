"""An event-camera simulator: synthetic multi-traverse data with exact ground truth.

A virtual DAVIS346 (346x260) moves sideways along a long procedurally
textured wall (:mod:`.world`) with small pitch/yaw jitter (:mod:`.camera`);
its pixels fire ON/OFF events when their log intensity changes by a contrast
threshold (:mod:`.dvs`), with per-pixel thresholds, a refractory period,
background activity and hot pixels. :mod:`.traverses` strings this together
into :class:`flash_jax.Traverse` objects (events in µs from 0, positions in
metres along the route) and caches them as the project's HDF5 event files.

Typical use::

    from flash_jax.simulator import synthetic_pair, load_synthetic
    ref, query = synthetic_pair(preset="indoor", cache_dir="~/.cache/flash_jax")
    other = load_synthetic("indoor-other")  # a different route
"""

from .camera import SPEED_PROFILES as SPEED_PROFILES
from .camera import Illumination as Illumination
from .dvs import SensorPixels as SensorPixels
from .dvs import make_sensor as make_sensor
from .presets import PRESETS as PRESETS
from .presets import SIMULATOR_VERSION as SIMULATOR_VERSION
from .presets import SimPreset as SimPreset
from .presets import get_preset as get_preset
from .traverses import PAPER_EVENT_STATISTICS as PAPER_EVENT_STATISTICS
from .traverses import PAPER_WINDOWS_MS as PAPER_WINDOWS_MS
from .traverses import SYNTHETIC_TRAVERSES as SYNTHETIC_TRAVERSES
from .traverses import load_synthetic as load_synthetic
from .traverses import measure_rates as measure_rates
from .traverses import simulate_traverse as simulate_traverse
from .traverses import synthetic_pair as synthetic_pair
from .world import Route as Route
from .world import make_route as make_route

__all__ = [
    "PAPER_EVENT_STATISTICS",
    "PAPER_WINDOWS_MS",
    "PRESETS",
    "SIMULATOR_VERSION",
    "SPEED_PROFILES",
    "SYNTHETIC_TRAVERSES",
    "Illumination",
    "Route",
    "SensorPixels",
    "SimPreset",
    "get_preset",
    "load_synthetic",
    "make_route",
    "make_sensor",
    "measure_rates",
    "simulate_traverse",
    "synthetic_pair",
]
