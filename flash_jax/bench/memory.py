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
import json, resource, sys, time
import jax
from flash_jax.bench.workload import generate_frames
from flash_jax.search import DenseIndex, HybridIndex, TransposedIndex

def peak():
    # VmHWM is this process image's own peak: ru_maxrss carries the parent's RSS at
    # fork over the exec, so a child of a large process reported the parent's peak
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

n, density, seed, layout, width, height = sys.argv[1:7]
refs, _ = generate_frames(int(n), int(density), seed=int(seed))
before = peak()
build = {"dense": DenseIndex, "transposed": TransposedIndex, "hybrid": HybridIndex}[layout]
t0 = time.perf_counter()
index = build.build(refs, frame_size=(int(width), int(height)))
jax.block_until_ready(jax.tree_util.tree_leaves(index.__dict__))
print(json.dumps({"db_peak_rss": before, "peak_rss": peak(),
                  "build_s": time.perf_counter() - t0}))
"""


def build_peak_rss(n_refs: int, layout: str, *, density: int, seed: int = 0) -> dict:
    """Peak RSS (bytes) of building ``layout`` over ``n_refs`` workload frames, in a child.

    Returns a dict with ``db_peak_rss`` (after generating the database),
    ``peak_rss`` (after the build), ``build_s``, ``packed_bytes`` and
    ``excess_over_packed`` (``(peak_rss - db_peak_rss) / packed_bytes``).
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
    )
    return row
