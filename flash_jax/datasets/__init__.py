"""Real datasets: traverse names -> files on disk -> :class:`flash_jax.Traverse`.

``load_traverse("brisbane", "sunset1", root=...)`` or
``load_traverse("qcr", "bags_2022-03-28-11-51-26", root=...)``: events from
the dataset's files (:mod:`flash_jax.readers`) plus ground-truth positions
(Brisbane: GPS lat/lon from NMEA, :mod:`.brisbane`; QCR: route percent from
annotated place times, :mod:`.qcr`). Each loader's docstring states its
folder layout, clock alignment and ground truth.
"""

from __future__ import annotations

from ..traverse import Traverse
from .brisbane import load_brisbane
from .nmea import GpsTrack, parse_nmea, read_nmea
from .qcr import load_qcr, place_percents, read_annotations

__all__ = [
    "DATASETS",
    "GpsTrack",
    "load_brisbane",
    "load_qcr",
    "load_traverse",
    "parse_nmea",
    "place_percents",
    "read_annotations",
    "read_nmea",
]

DATASETS = ("brisbane", "qcr", "synthetic")


def load_traverse(dataset: str, traverse: str, *, root=None, **options) -> Traverse:
    """Load one traverse of a dataset.

    Args:
      dataset: ``"brisbane"``, ``"qcr"`` or ``"synthetic"`` (the simulator's
        standard traverses, e.g. ``"indoor-ref"``; no files needed).
      traverse: a traverse name of that dataset.
      root: the folder holding its files (brisbane, qcr); for synthetic, an
        optional cache folder for the simulated events.
      **options: keyword options of :func:`load_brisbane` / :func:`load_qcr`
        / :func:`flash_jax.simulator.load_synthetic`.

    Returns:
      A :class:`flash_jax.Traverse`.

    Raises:
      ValueError: unknown dataset (and as the dataset loader).
    """
    if dataset == "synthetic":
        from ..simulator import load_synthetic

        return load_synthetic(traverse, cache_dir=root, **options)
    if root is None:
        raise ValueError(f"dataset {dataset!r} needs root= (the folder holding its files)")
    if dataset == "brisbane":
        return load_brisbane(traverse, root=root, **options)
    if dataset == "qcr":
        return load_qcr(traverse, root=root, **options)
    raise ValueError(f"unknown dataset {dataset!r}; one of {DATASETS}")
