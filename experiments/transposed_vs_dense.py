"""Latency of the transposed index against the dense kernel vs query sparsity (not a test).

Issue 7, section 3: reference databases of 86x65 frames (175 words) with the
0.125 ms indoor density (`flash_jax.bench.generate_frames`, ~27 active
pixels per frame), N = 1.3x10^6 by default (QCR scale at 0.125 ms windows);
queries with exactly k active pixels, k = 3 .. 500; batches B = 1, 16, 64.
For each (k, B): the p50 (median) and p90 latency of `transposed_match` and of
`flash_match` over `--runs` timed calls after a warm-up (compile) call, with
and without RAC at B = 1. Both layouts must return identical indices and
scores before anything is timed. Prints a table and writes
results/transposed/transposed_vs_dense.{json,md} (atomically); the rule of
`flash_jax.prefer_transposed`, with the `CostModel` that
`CostModel.calibrate(n_words=175)` measures in this process before the
sweep (its wall time, compilation included, is recorded), is checked against
the measured winner: the table ends with how many picks matched.

    python experiments/transposed_vs_dense.py               # ~3 minutes on 2 cores
    python experiments/transposed_vs_dense.py --sizes 100000 1300000 --ks 3 27 90
    python experiments/transposed_vs_dense.py --ks 27 --batches 64 --query-batch 64 \
        --out results/transposed/query_batch_64         # calls of 64 queries instead of 1
    python experiments/transposed_vs_dense.py --ks 27 170 --batches 16 --query-batch 4 \
        --out results/transposed/query_batch_4          # calls of 4
    python experiments/transposed_vs_dense.py --ks 3 27 90 --batches 1 16 --ranking device \
        --out results/transposed/device_ranking         # the pure-JAX ranking (GPU/TPU path)
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import platform
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import jax
import numpy as np

from flash_jax.bench import generate_frames
from flash_jax.search import (
    CostModel,
    build_transposed_index,
    flash_match,
    prefer_transposed,
    prepare_refs,
    transposed_match,
)

FRAME = (86, 65)
N_PIXELS = FRAME[0] * FRAME[1]
N_WORDS = 175
DEFAULT_QUERY_BATCH = inspect.signature(transposed_match).parameters["query_batch"].default
RESULTS = Path(__file__).resolve().parent.parent / "results" / "transposed"


def queries_with_k(rng, n, k):
    """``n`` packed frames with exactly ``k`` active pixels each (without replacement)."""
    out = np.zeros((n, N_WORDS), np.uint32)
    for row in out:
        pix = rng.choice(N_PIXELS, size=k, replace=False)
        np.bitwise_or.at(row, pix // 32, np.uint32(1) << (pix % 32).astype(np.uint32))
    return out


def latencies(fn, runs):
    """Seconds of ``runs`` timed calls after one warm-up (compile) call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


def markdown(meta, rows):
    lines = [
        "# Transposed index vs dense kernel: latency vs active pixels per query",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}; "
        f"86x65 frames (175 words); references: {meta['references']}. {meta['note']}",
        "",
        "| N | k | B | RAC | transposed p50 ms | p90 ms | dense p50 ms | dense / transposed "
        "| rule picks | faster |",
        "|---:|---:|---:|---|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n_refs']:,} | {r['k']} | {r['batch']} | {'yes' if r['rac'] else 'no'} "
            f"| {r['transposed_p50_s'] * 1e3:.3f} | {r['transposed_p90_s'] * 1e3:.3f} "
            f"| {r['dense_p50_s'] * 1e3:.2f} | {r['speedup']:.1f} "
            f"| {'transposed' if r['rule_transposed'] else 'dense'} "
            f"| {'transposed' if r['speedup'] > 1 else 'dense'} |"
        )
    right = sum(r["rule_transposed"] == (r["speedup"] > 1) for r in rows)
    seconds = ", ".join(f"{m['calibration_s']:.3f} s" for m in meta["cost_models"].values())
    lines += [
        "",
        f"The rule picked the faster layout in {right} of {len(rows)} cases "
        f"(cost model calibrated in {seconds}, compilation included).",
    ]
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_300_000])
    parser.add_argument("--ks", type=int, nargs="+", default=[3, 9, 27, 60, 90, 170, 300, 500])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--runs", type=int, default=21, help="timed calls at B=1 (fewer above)")
    parser.add_argument(
        "--query-batch",
        type=int,
        default=None,
        help="transposed_match query_batch (default: its own default)",
    )
    parser.add_argument(
        "--ranking",
        choices=["auto", "host", "device"],
        default="auto",
        help="transposed_match host_ranking: auto (host on CPU), host, or device (pure JAX)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    options = {} if args.query_batch is None else {"query_batch": args.query_batch}
    if args.ranking != "auto":
        options["host_ranking"] = args.ranking == "host"
    rows, models = [], {}
    for n in args.sizes:
        refs, _ = generate_frames(n, 27, seed=0)
        t0 = time.perf_counter()
        index = build_transposed_index(refs, frame_size=FRAME)
        build_s = time.perf_counter() - t0
        prepared = prepare_refs(refs)
        jax.block_until_ready((prepared.blocks, index.blocks))  # nothing queued before timing
        del refs
        print(f"N={n:,}: transposed index built in {build_s:.1f} s", flush=True)
        t0 = time.perf_counter()  # the layout choice's cost model, measured here and now
        model = CostModel.calibrate(n_words=N_WORDS)
        calibration_s = time.perf_counter() - t0
        models[n] = dict(dataclasses.asdict(model), calibration_s=calibration_s)
        print(f"cost model calibrated in {calibration_s:.3f} s: {model}", flush=True)
        dense_cache = {}
        for k in args.ks:
            queries = queries_with_k(rng, max(args.batches), k)
            for b in args.batches:
                q = queries[:b]
                for rac in (True, False) if b == 1 else (True,):
                    t_idx, t_sc = transposed_match(q, index, rac=rac, **options)
                    d_idx, d_sc = flash_match(q, prepared, rac=rac)
                    assert np.array_equal(np.asarray(t_idx), np.asarray(d_idx)), (n, k, b, rac)
                    assert np.array_equal(np.asarray(t_sc), np.asarray(d_sc)), (n, k, b, rac)
                    runs = args.runs if b == 1 else max(3, args.runs // 4)
                    trans = latencies(
                        lambda: transposed_match(q, index, rac=rac, **options),  # noqa: B023
                        runs,
                    )
                    if (b, rac) not in dense_cache:  # the dense kernel does not depend on k
                        dense_cache[b, rac] = latencies(
                            lambda: flash_match(q, prepared, rac=rac),  # noqa: B023
                            max(3, runs // 4),
                        )
                    dense = dense_cache[b, rac]
                    row = dict(
                        n_refs=n,
                        k=k,
                        batch=b,
                        rac=rac,
                        transposed_p50_s=float(np.median(trans)),
                        transposed_p90_s=float(np.percentile(trans, 90)),
                        dense_p50_s=float(np.median(dense)),
                        speedup=float(np.median(dense) / np.median(trans)),
                        rule_transposed=bool(prefer_transposed(b, k, model=model)),
                        build_s=build_s,
                        runs=len(trans),
                        query_batch=options.get("query_batch", DEFAULT_QUERY_BATCH),
                        ranking=args.ranking,
                    )
                    rows.append(row)
                    print(
                        f"N={n:>9,} k={k:>3} B={b:>2} rac={rac!s:5} "
                        f"transposed p50 {row['transposed_p50_s'] * 1e3:8.3f} ms "
                        f"p90 {row['transposed_p90_s'] * 1e3:8.3f} ms  "
                        f"dense {row['dense_p50_s'] * 1e3:8.2f} ms  x{row['speedup']:6.1f}  "
                        f"rule: {'transposed' if row['rule_transposed'] else 'dense'}",
                        flush=True,
                    )
        index = prepared = None  # free before the next size
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        references="flash_jax.bench.generate_frames(N, 27, seed=0): 14..40 active pixels",
        note=(
            "p50/p90 over the timed calls after a warm-up; the dense time is measured once per "
            f"(B, RAC); shared noisy machine (load at end {load}); ratios from one process"
        ),
        frame=FRAME,
        cost_models=models,
    )
    common.write_results(
        args.out, "transposed_vs_dense", dict(meta=meta, rows=rows), markdown(meta, rows)
    )
    print(markdown(meta, rows))
    print(f"wrote {args.out}/transposed_vs_dense.json, .md")


if __name__ == "__main__":
    main()
