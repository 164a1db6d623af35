"""Time transposed_match against flash_match on sparse synthetic frames (not a test).

N = 10^5 and 10^6 references of 86x65 px (175 words), queries with k = 27 and 90
active pixels (the 0.125 ms statistics of QCR and Brisbane), B = 1 and 64 queries;
median of 5 runs after a warm-up (compile) run. Both layouts must return identical
indices and scores before anything is timed. Writes
results/transposed/transposed_vs_dense.json (atomically).

    python experiments/transposed_vs_dense.py [--sizes 100000 1000000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from flash_jax.atomic import atomic_path
from flash_jax.search import flash_match, prepare_refs
from flash_jax.transposed import build_transposed_index, transposed_match

FRAME = (86, 65)
N_WORDS = 175


def random_packed(rng, n, k, n_pixels=FRAME[0] * FRAME[1]):
    """``n`` packed frames with ``k`` active pixels each (without replacement)."""
    out = np.zeros((n, N_WORDS), np.uint32)
    for start in range(0, n, 100_000):
        m = min(100_000, n - start)
        pix = np.argsort(rng.random((m, n_pixels), dtype=np.float32), axis=1)[:, :k]
        rows = np.repeat(np.arange(m), k)
        np.bitwise_or.at(
            out[start : start + m],
            (rows, pix.ravel() // 32),
            (np.uint32(1) << (pix.ravel() % 32).astype(np.uint32)),
        )
    return out


def median_time(fn, runs=5):
    jax.block_until_ready(fn())  # warm-up (compile)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--out", default="results/transposed/transposed_vs_dense.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for n in args.sizes:
        for k in (27, 90):
            refs = random_packed(rng, n, k)
            queries = random_packed(rng, 64, k)
            t0 = time.perf_counter()
            index = build_transposed_index(refs, frame_size=FRAME)
            build_s = time.perf_counter() - t0
            prepared = prepare_refs(refs)
            del refs
            for b in (1, 64):
                q = queries[:b]
                for rac in (True, False):
                    t_idx, t_sc = transposed_match(q, index, rac=rac)
                    d_idx, d_sc = flash_match(q, prepared, rac=rac)
                    assert np.array_equal(np.asarray(t_idx), np.asarray(d_idx))
                    assert np.array_equal(np.asarray(t_sc), np.asarray(d_sc))
                    dense = median_time(lambda: flash_match(q, prepared, rac=rac))  # noqa: B023
                    trans = median_time(lambda: transposed_match(q, index, rac=rac))  # noqa: B023
                    row = dict(
                        n_refs=n,
                        k=k,
                        batch=b,
                        rac=rac,
                        dense_s=dense,
                        transposed_s=trans,
                        speedup=dense / trans,
                        build_s=build_s,
                    )
                    rows.append(row)
                    print(
                        f"N={n:>8} k={k:>3} B={b:>2} rac={rac!s:5} dense {dense * 1e3:9.3f} ms"
                        f"  transposed {trans * 1e3:9.3f} ms  speedup {dense / trans:6.1f}x",
                        flush=True,
                    )
            index = prepared = None  # free before the next size
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        note="median of 5 after warm-up; shared noisy machine; ratios measured in one process",
        frame=FRAME,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
