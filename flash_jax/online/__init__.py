"""Online localisation: feed the event stream as it arrives, get a place estimate per window.

* :class:`Localizer` -- ``push(packet) -> list[Estimate]``, ``flush()``,
  ``stats() -> LocalizerStats``; windows cut on event timestamps with exactly
  the offline rules (:mod:`flash_jax.online.localizer`);
* :func:`replay` -- packets of a file or array at recorded pace, faster, or
  as fast as possible; :class:`CameraSource` -- a live camera through
  ``faery`` (:mod:`flash_jax.online.sources`).

Example::

    import flash_jax as fj
    db = fj.ReferenceDatabase.load("db.h5")
    loc = fj.Localizer(db, "0.125ms")
    for packet in fj.replay("query.aedat4", packet_us=1000, speed=1.0):
        for est in loc.push(packet):
            print(est.window, est.index, est.position, est.latency_s)
    loc.flush()
    print(loc.stats().real_time_factor)
"""

from .localizer import SPAN_WINDOWS as SPAN_WINDOWS
from .localizer import Estimate as Estimate
from .localizer import Localizer as Localizer
from .localizer import LocalizerOverload as LocalizerOverload
from .localizer import LocalizerStats as LocalizerStats
from .localizer import as_packet as as_packet
from .sources import CameraSource as CameraSource
from .sources import event_chunks as event_chunks
from .sources import paced_packets as paced_packets
from .sources import replay as replay

__all__ = [
    "SPAN_WINDOWS",
    "CameraSource",
    "Estimate",
    "Localizer",
    "LocalizerOverload",
    "LocalizerStats",
    "as_packet",
    "event_chunks",
    "paced_packets",
    "replay",
]
