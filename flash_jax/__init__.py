"""flash_jax: Flash, sub-millisecond visual place recognition with event cameras.

The data path is the package layout:

    events -> frames (windows) -> bits (packing) -> database -> search (kernel)
           -> metrics -> evaluation -> plots

Conventions (stated once, used everywhere):

* timestamps are int64 **microseconds**; window durations may be fractional
  microseconds and are handled exactly (see :mod:`flash_jax.frames`);
* sensor and frame sizes are ``(width, height)``; frame stacks are
  ``(n, height, width)`` row-major;
* similarity matrices are ``scores[query, ref]``; Flash scores are
  "higher is better", distances (SAD, Zoom) "lower is better";
* ties always go to the lowest reference index.
"""

from importlib.metadata import PackageNotFoundError, version

from .events import DAVIS346 as DAVIS346
from .events import EVENT_DTYPE as EVENT_DTYPE
from .events import events_between as events_between
from .events import make_events as make_events
from .events import validate_events as validate_events

try:
    __version__ = version("flash-jax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"
