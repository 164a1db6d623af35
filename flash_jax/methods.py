"""Every matching method behind one interface, by name: a registry.

    method = get_method("zoom")                 # or METHODS["zoom"], or with options:
    method = get_method("randpix-sad", n_pixels=100, seed=3)
    method.frames                               # "binary" or "count": what to feed it
    index = method.prepare(ref_frames)          # once per reference traverse: its index
    index = METHODS["flash"].prepare(reference_db)  # Flash: the database's kept dense index
    idx, scores = method.match(index, query_frames)       # idx int32 (n_query,)
    idx, scores = method.match(index, query_frames, k=5)  # (n_query, 5), best first

Each entry of :data:`METHODS` names what a method is made of: its frame kind
(``method.frames``), its pixel selection (``method.selection``, count methods)
and its index (``method.index_kind``: the class :meth:`prepare` builds, a
:class:`flash_jax.search.Index`). ``match`` is ``index.search(queries, k=k,
rac=method.rac)``.

Frames:

* ``method.frames == "binary"`` (Flash): a :class:`flash_jax.ReferenceDatabase`
  (its dense index, built once per database and shared by every Flash
  method; what :func:`flash_jax.evaluate` passes), an index of the Flash
  family (used as it is), or **packed** uint32 ``(n, n_words)`` frames
  (:func:`flash_jax.frames.packed_frames` or :func:`flash_jax.bits.pack_frames`),
  laid out for this method alone; queries are always packed frames;
* ``method.frames == "count"`` (all others): uint8/uint16 ``(n, H, W)``
  (:func:`flash_jax.frames.count_frames`; counts above the dtype saturate).

Results are always **best first**: ``indices[q]`` (or ``indices[q, 0]``) is
the best reference of query ``q``, ties -> lowest reference index, empty
queries answered (index 0 by the tie rule). ``scores`` (float32, same shape)
are each method's native score: a similarity for Flash
(``method.higher_is_better`` True), a distance for the others (False).

=================================  ======  ===================================
name                               frames  score
=================================  ======  ===================================
``flash``                          binary  ``S_w`` (RAC), higher is better
``flash-norac``                    binary  ``S = |Q AND R|``
``zoom``                           count   ``D * w'`` over ``Omega_Q``, lower
``zoom-norac``                     count   ``D`` over ``Omega_Q``
``sad``                            count   SAD over all pixels
``randpix-sad``                    count   SAD over 150 uniform random pixels
``sparse-event-vpr``               count   SAD over the 150 highest-variance
                                           reference pixels
``sparse-event-vpr-mean-sampling`` count   SAD over 150 pixels sampled by mean
                                           count (the original code), clip 10
=================================  ======  ===================================

Methods are frozen dataclasses of their options (keyword-only);
``get_method(name, **options)`` is ``dataclasses.replace(METHODS[name], ...)``
with a clear error for unknown options. Pixel-selection methods expose the
chosen pixels as ``index.pixels`` (a
:class:`~flash_jax.pixel_selection.PixelSelection` with ``.x``, ``.y``,
``.xy``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Literal, NamedTuple

import jax

from .database import ReferenceDatabase
from .frames import check_count_frames
from .pixel_selection import (
    PixelSelection,
    mean_sampling_pixels,
    random_pixels,
    variance_pixels,
)
from .search import LAYOUTS, CountIndex, DenseIndex, HybridIndex, Index, TransposedIndex
from .search.checks import check_packed

__all__ = [
    "METHODS",
    "CountMethod",
    "FlashMethod",
    "Matches",
    "get_method",
]


class Matches(NamedTuple):
    """Result of :meth:`match`: unpack as ``idx, scores = method.match(...)``.

    Attributes:
      indices: int32 ``(n_query,)`` or ``(n_query, k)``, best first.
      scores: float32, same shape: the method's score of those references.
    """

    indices: jax.Array
    scores: jax.Array


@dataclass(frozen=True, kw_only=True)
class FlashMethod:
    """Flash (binary frames, popcount overlap, optional RAC); higher is better.

    Attributes:
      name: registry name.
      rac: Reference Activity Compensation.
      ref_chunk: references per scan step of the dense kernel (power of two);
        None = the kernel's default, with which a
        :class:`~flash_jax.ReferenceDatabase`'s kept index is reused (another
        value builds an index of its own; results are identical either way).
      query_batch: queries per compiled call of the dense index it builds.
      layout: the index :meth:`prepare` builds: ``"dense"`` (default, one
        packed frame per reference), ``"transposed"`` (one bit-row per
        pixel: far cheaper for the sparse frames of sub-ms windows) or
        ``"auto"`` (both, chosen per batch; a database's
        :meth:`~flash_jax.ReferenceDatabase.index` layouts). Results are
        identical for every layout; ``ref_chunk`` and ``query_batch`` tune
        the dense layout only.
    """

    frames: ClassVar[Literal["binary"]] = "binary"
    higher_is_better: ClassVar[bool] = True
    selection: ClassVar[Literal["all"]] = "all"  # every pixel of the packed frame
    index_kind: ClassVar[type] = DenseIndex

    name: str = "flash"
    rac: bool = True
    ref_chunk: int | None = None
    query_batch: int = 256
    layout: Literal["dense", "transposed", "auto"] = "dense"

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")

    def prepare(self, ref_frames) -> Index:
        """The index (of ``layout``) of a :class:`flash_jax.ReferenceDatabase` or of packed frames.

        Args:
          ref_frames: a :class:`flash_jax.ReferenceDatabase`: its dense index
            (:meth:`~flash_jax.ReferenceDatabase.index`, built on the first
            call and kept by the database, so every Flash method shares it;
            it knows the frame size and rejects queries with padding bits
            set); an index of the Flash family (returned as it is); or
            packed uint32 ``(n_ref, n_words)`` frames, laid out here
            (:meth:`flash_jax.DenseIndex.build`).

        Returns:
          The index for :meth:`match`.

        Raises:
          TypeError: anything else (count frames, wrong dtype or shape).
        """
        options = {"query_batch": self.query_batch}
        if self.ref_chunk is not None:
            options["ref_chunk"] = self.ref_chunk
        if self.layout != "dense" and not _is_flash_index(ref_frames):
            if not isinstance(ref_frames, ReferenceDatabase):
                _check_packed(self.name, "reference frames", ref_frames)
                if self.layout == "transposed":
                    return TransposedIndex.build(ref_frames)
                return HybridIndex.build(ref_frames)
            return ref_frames.index(layout=self.layout)
        if isinstance(ref_frames, ReferenceDatabase):
            if self.ref_chunk is None and self.query_batch == DenseIndex.query_batch:
                return ref_frames.index(layout="dense")
            size = ref_frames.config.frame_size
            return DenseIndex.build(ref_frames.packed, frame_size=size, **options)
        if _is_flash_index(ref_frames):
            return ref_frames
        _check_packed(self.name, "reference frames", ref_frames)
        return DenseIndex.build(ref_frames, **options)

    def match(self, index, query_frames, *, k: int | None = None) -> Matches:
        """Best references of packed uint32 ``(n_query, n_words)`` queries (see module doc)."""
        if not _is_flash_index(index):
            raise TypeError(
                f"method {self.name!r} needs a Flash index (from its prepare()), "
                f"got {type(index).__name__}"
            )
        _check_packed(self.name, "query frames", query_frames)
        if query_frames.shape[1] != index.n_words:
            raise ValueError(
                f"query frames have {query_frames.shape[1]} words but the database was built "
                f"from frames of {index.n_words} words: different frame sizes"
            )
        return Matches(*index.search(query_frames, k=k, rac=self.rac))


def _is_flash_index(index) -> bool:
    return isinstance(index, Index) and getattr(index, "higher_is_better", True) is True


def _check_packed(method: str, what: str, frames) -> None:
    """The search's packed-frame check, with a message naming the method."""
    try:
        check_packed(what, frames)
    except (TypeError, ValueError) as err:
        dtype, shape = getattr(frames, "dtype", None), getattr(frames, "shape", None)
        raise TypeError(
            f"{method!r} takes packed binary {what}: uint32 (n, n_words) from "
            f"flash_jax.packed_frames/pack_frames; got dtype {dtype} shape {shape} ({err})"
        ) from None


_Selection = Literal["all", "random", "variance", "mean-sampling"]


@dataclass(frozen=True, kw_only=True)
class CountMethod:
    """SAD-family and Zoom methods on count frames; lower is better.

    Attributes:
      name: registry name.
      distance: ``"sad"`` (all selected pixels) or ``"zoom"`` (masked to the
        query's active pixels).
      rac: Zoom's weight ``w' = |R|/|Q|`` when ``|R| >= |Q|`` (Zoom only).
      selection: which pixels: ``"all"``, ``"random"`` (uniform, seeded),
        ``"variance"`` (top variance of the references) or
        ``"mean-sampling"`` (Sparse-Event-VPR's sampler,
        :func:`~flash_jax.pixel_selection.mean_sampling_pixels`).
      n_pixels: pixels to select (not for ``"all"``).
      seed: seed of the random selections.
      exclusion_radius: mean-sampling's minimum pixel distance (exclusive).
      clip: clip counts at this value in references and queries (and in
        the selection statistics); None for no clipping.
      outlier_value: mean-sampling's weight of outlier pixels.
      ref_chunk: references per scan step (power of two).
      query_batch: queries per compiled call.
    """

    frames: ClassVar[Literal["count"]] = "count"
    higher_is_better: ClassVar[bool] = False
    index_kind: ClassVar[type] = CountIndex

    name: str
    distance: Literal["sad", "zoom"] = "sad"
    rac: bool = False
    selection: _Selection = "all"
    n_pixels: int = 150
    seed: int = 0
    exclusion_radius: float = 7.0
    clip: int | None = None
    outlier_value: float = 0.01
    ref_chunk: int = 1024
    query_batch: int = 64

    def __post_init__(self):
        if self.distance not in ("sad", "zoom"):
            raise ValueError(f"distance must be 'sad' or 'zoom', got {self.distance!r}")
        if self.selection not in ("all", "random", "variance", "mean-sampling"):
            raise ValueError(
                "selection must be 'all', 'random', 'variance' or 'mean-sampling', "
                f"got {self.selection!r}"
            )
        if self.rac and self.distance != "zoom":
            raise ValueError("rac applies to distance='zoom' only")
        if self.distance == "zoom" and self.selection != "all":
            raise ValueError("zoom compares all pixels (selection='all')")

    def select_pixels(self, ref_frames) -> PixelSelection | None:
        """The pixels this method compares (None: all), from the reference frames."""
        refs = check_count_frames("reference frames", ref_frames)
        if self.selection == "all":
            return None
        if self.selection == "random":
            return random_pixels(refs.shape[1:], n_pixels=self.n_pixels, seed=self.seed)
        if self.selection == "variance":
            return variance_pixels(refs, n_pixels=self.n_pixels, clip=self.clip)
        return mean_sampling_pixels(
            refs,
            n_pixels=self.n_pixels,
            seed=self.seed,
            exclusion_radius=self.exclusion_radius,
            clip=self.clip,
            outlier_value=self.outlier_value,
        )

    def prepare(self, ref_frames) -> CountIndex:
        """Pick pixels (if any) and lay out uint8/uint16 ``(n_ref, H, W)`` references.

        Returns:
          The :class:`~flash_jax.search.CountIndex` for :meth:`match`; its
          ``pixels`` are the chosen pixels (None for all-pixel methods).
        """
        refs = check_count_frames("reference frames", ref_frames)
        pixels = self.select_pixels(refs)
        return CountIndex.build(
            refs,
            pixel_index=None if pixels is None else pixels.flat_index,
            clip=self.clip,
            ref_chunk=self.ref_chunk,
            masked=self.distance == "zoom",
            query_batch=self.query_batch,
            pixels=pixels,
            built_by=self.name,
        )

    def match(self, index: CountIndex, query_frames, *, k: int | None = None) -> Matches:
        """Best references of uint8/uint16 ``(n_query, H, W)`` queries (see module doc)."""
        if not isinstance(index, CountIndex):
            raise TypeError(
                f"method {self.name!r} needs an index from its own prepare(), "
                f"got {type(index).__name__}"
            )
        if index.built_by != self.name:
            raise TypeError(f"this index was prepared by {index.built_by!r}, not by {self.name!r}")
        return Matches(*index.search(query_frames, k=k, rac=self.rac))


Method = FlashMethod | CountMethod

#: Every method by name, with the paper's settings (see the module docstring).
METHODS: dict[str, Method] = {
    "flash": FlashMethod(name="flash", rac=True),
    "flash-norac": FlashMethod(name="flash-norac", rac=False),
    "zoom": CountMethod(name="zoom", distance="zoom", rac=True),
    "zoom-norac": CountMethod(name="zoom-norac", distance="zoom", rac=False),
    "sad": CountMethod(name="sad"),
    "randpix-sad": CountMethod(name="randpix-sad", selection="random"),
    "sparse-event-vpr": CountMethod(name="sparse-event-vpr", selection="variance"),
    "sparse-event-vpr-mean-sampling": CountMethod(
        name="sparse-event-vpr-mean-sampling", selection="mean-sampling", clip=10
    ),
}


def get_method(name: str, **options) -> Method:
    """The method ``name`` of :data:`METHODS`, with some options changed.

    Args:
      name: a key of :data:`METHODS`.
      **options: fields of its dataclass (e.g. ``n_pixels=100``, ``seed=1``,
        ``ref_chunk=4096``).

    Raises:
      ValueError: unknown name. TypeError: unknown option.
    """
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {sorted(METHODS)}")
    base = METHODS[name]
    fields = {f.name for f in dataclasses.fields(base)} - {"name"}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise TypeError(f"method {name!r} has no option(s) {unknown}; options: {sorted(fields)}")
    return dataclasses.replace(base, **options)
