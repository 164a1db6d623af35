"""Peak resident memory of building each index layout, each in a fresh process.

A child process generates the workload database (``N`` packed frames), reads
its peak RSS (``VmHWM`` of ``/proc/self/status``: the peak of the child's own
image; ``ru_maxrss`` would report the parent's RSS at the fork), builds one
layout (``dense``: :class:`flash_jax.DenseIndex`, ``transposed``:
:class:`flash_jax.TransposedIndex`, ``hybrid``: both) and reads the peak RSS
again. The excess over the database alone is what the
build costs; on CPU the device arrays live in the same process memory, so it
includes the layouts themselves (each about the packed size).
"""

from __future__ import annotations

import json
import subprocess
import sys

from .workload import FRAME_BYTES, HEIGHT, WIDTH

LAYOUTS = ("dense", "transposed", "hybrid")

_CHILD = """
import dataclasses, json, resource, sys, time
import jax
from flash_jax.bench.workload import generate_frames
from flash_jax.search import DenseIndex, HybridIndex, TransposedIndex

def status(key):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None

def peak():
    # VmHWM is this process image's own peak: ru_maxrss carries the parent's RSS at
    # fork over the exec, so a child of a large process reported the parent's peak
    hwm = status("VmHWM")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 if hwm is None else hwm

def arrays(obj):
    # every jax.Array inside an index: HybridIndex holds two index dataclasses, which
    # are not pytrees (tree_leaves returned them whole and nothing was awaited)
    if isinstance(obj, jax.Array):
        return [obj]
    if dataclasses.is_dataclass(obj):
        return [a for f in dataclasses.fields(obj) for a in arrays(getattr(obj, f.name))]
    if isinstance(obj, (tuple, list)):
        return [a for x in obj for a in arrays(x)]
    return []

n, density, seed, layout, width, height = sys.argv[1:7]
refs, _ = generate_frames(int(n), int(density), seed=int(seed))
before, resident = peak(), status("VmRSS")
build = {"dense": DenseIndex, "transposed": TransposedIndex, "hybrid": HybridIndex}[layout]
t0 = time.perf_counter()
index = build.build(refs, frame_size=(int(width), int(height)))
leaves = arrays(index)
jax.block_until_ready(leaves)
print(json.dumps({"db_peak_rss": before, "db_rss": resident, "peak_rss": peak(),
                  "index_bytes": sum(a.nbytes for a in leaves),
                  "build_s": time.perf_counter() - t0}))
"""


def build_peak_rss(n_refs: int, layout: str, *, density: int, seed: int = 0) -> dict:
    """Peak RSS (bytes) of building ``layout`` over ``n_refs`` workload frames, in a child.

    Returns a dict with ``db_peak_rss`` (peak after generating the database,
    its transients included), ``db_rss`` (resident just before the build),
    ``peak_rss`` (after the build, every array of the index awaited),
    ``index_bytes`` (the index's device arrays), ``build_s``,
    ``packed_bytes``, ``excess_over_packed`` (``(peak_rss - db_peak_rss) /
    packed_bytes``, the figure of earlier runs: generation transients hide
    part of the build's) and ``peak_over_resident`` (``(peak_rss - db_rss) /
    packed_bytes``: everything the build added at its peak, runtime and
    compilation included).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    args = [str(v) for v in (n_refs, density, seed, layout, WIDTH, HEIGHT)]
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"the {layout} build of N={n_refs} failed: {tail[0]}")
    row = json.loads(done.stdout.strip().splitlines()[-1])
    packed = n_refs * FRAME_BYTES
    row.update(
        n_refs=n_refs,
        layout=layout,
        packed_bytes=packed,
        excess_over_packed=(row["peak_rss"] - row["db_peak_rss"]) / packed,
        peak_over_resident=None
        if row["db_rss"] is None
        else (row["peak_rss"] - row["db_rss"]) / packed,
    )
    return row
