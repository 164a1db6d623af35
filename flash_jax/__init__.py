"""flash_jax: Flash, sub-millisecond visual place recognition with event cameras.

The data path is the package layout:

    events -> frames (windows) -> bits (packing) -> database -> search (kernel)
           -> metrics -> precision_recall -> sequence -> evaluation -> plots

Conventions (stated once, used everywhere):

* timestamps are int64 **microseconds**; window durations may be fractional
  microseconds and are handled exactly (see :mod:`flash_jax.frames`);
* sensor and frame sizes are ``(width, height)``; frame stacks are
  ``(n, height, width)`` row-major;
* similarity matrices are ``scores[query, ref]``; Flash scores are
  "higher is better", distances (SAD, Zoom) "lower is better";
* ties always go to the lowest reference index.
"""

# first: Ctrl-C while JAX is imported is held, not lost (see flash_jax.import_signals)
from . import import_signals

_held = import_signals.hold_signals()

from importlib.metadata import PackageNotFoundError, version

from .bits import n_words as n_words
from .bits import pack_frames as pack_frames
from .bits import popcount as popcount
from .bits import unpack_frames as unpack_frames
from .database import ReferenceDatabase as ReferenceDatabase
from .datasets import load_traverse as load_traverse
from .evaluation import QuerySubset as QuerySubset
from .evaluation import evaluate as evaluate
from .evaluation import evaluate_pairs as evaluate_pairs
from .evaluation import save_table as save_table
from .events import DAVIS346 as DAVIS346
from .events import EVENT_DTYPE as EVENT_DTYPE
from .events import events_between as events_between
from .events import make_events as make_events
from .events import validate_events as validate_events
from .frames import DEFAULT_FRAME_SIZE as DEFAULT_FRAME_SIZE
from .frames import FrameConfig as FrameConfig
from .frames import binary_frames as binary_frames
from .frames import count_frames as count_frames
from .frames import packed_frames as packed_frames
from .ground_truth import distance as distance
from .ground_truth import has_true_match as has_true_match
from .ground_truth import haversine_m as haversine_m
from .ground_truth import match_is_correct as match_is_correct
from .limits import MemoryLimitError as MemoryLimitError
from .limits import memory_limit_bytes as memory_limit_bytes
from .methods import METHODS as METHODS
from .methods import CountMethod as CountMethod
from .methods import FlashMethod as FlashMethod
from .methods import Matches as Matches
from .methods import get_method as get_method
from .metrics import event_statistics as event_statistics
from .metrics import recall_at_n as recall_at_n
from .metrics import recall_table as recall_table
from .metrics import subsampling_study as subsampling_study
from .metrics import tcm_cdf as tcm_cdf
from .metrics import tcm_cdf_at as tcm_cdf_at
from .metrics import tcm_cdf_subset as tcm_cdf_subset
from .metrics import tcm_distribution as tcm_distribution
from .metrics import tcm_values as tcm_values
from .metrics import tcm_values_ms as tcm_values_ms
from .online import CameraSource as CameraSource
from .online import Estimate as Estimate
from .online import Localizer as Localizer
from .online import LocalizerOverload as LocalizerOverload
from .online import LocalizerStats as LocalizerStats
from .online import replay as replay
from .pixel_selection import PixelSelection as PixelSelection
from .pixel_selection import mean_sampling_options as mean_sampling_options
from .pixel_selection import mean_sampling_pixels as mean_sampling_pixels
from .pixel_selection import random_pixels as random_pixels
from .pixel_selection import variance_pixels as variance_pixels
from .precision_recall import pr_summary as pr_summary
from .precision_recall import precision_recall as precision_recall
from .readers import EventFile as EventFile
from .readers import iter_events as iter_events
from .readers import load_events as load_events
from .readers import save_events as save_events
from .search import CostModel as CostModel
from .search import CountIndex as CountIndex
from .search import DenseIndex as DenseIndex
from .search import DistributedIndex as DistributedIndex
from .search import HybridIndex as HybridIndex
from .search import Index as Index
from .search import PrunedIndex as PrunedIndex
from .search import ShardedIndex as ShardedIndex
from .search import ShardedRefs as ShardedRefs
from .search import TransposedIndex as TransposedIndex
from .search import build_transposed_index as build_transposed_index
from .search import check_query_frame_size as check_query_frame_size
from .search import flash_match as flash_match
from .search import flash_overlaps as flash_overlaps
from .search import flash_scores as flash_scores
from .search import prefer_transposed as prefer_transposed
from .search import prepare_refs as prepare_refs
from .search import shard_refs as shard_refs
from .search import sharded_match as sharded_match
from .search import transposed_match as transposed_match
from .sequence import sequence_match as sequence_match
from .sequence import sequence_scores as sequence_scores
from .traverse import Positions as Positions
from .traverse import Traverse as Traverse
from .windows import WindowGrid as WindowGrid
from .windows import as_window_us as as_window_us
from .windows import format_window as format_window
from .windows import window_grid as window_grid

try:
    __version__ = version("flash-jax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

import_signals.release_signals(_held)
del _held
