"""Exact search by regime: pruned vs transposed index, beside the row-read floor (not a test).

Issue 24. Synthetic databases of ``--refs`` references of 86x65 frames
(0.125 ms-like sparsity), one per regime:

* ``places``: distinctive places. ``--places`` place patterns of
  ``--pixels`` active pixels; the references walk along them (consecutive
  references of a place are noisy copies: each pixel dropped with p 0.2,
  a few random ones added), the queries are ``--per-place`` consecutive
  noisy copies per place;
* ``random``: uniformly random frames of ``--pixels`` active pixels for
  references and queries (no structure; the weak-match regime: the winner
  overlaps by a few pixels).

Search paths, all in the same process on the same queries, checked
identical to the transposed index before anything is timed:

* ``transposed``: :class:`flash_jax.TransposedIndex` with the default
  batching (one compiled call per batch where the block allows it);
* ``transposed-qb1``: the same index with ``query_batch=1`` (one call per
  query: the earlier default);
* ``pruned``: :class:`flash_jax.search.pruned.PrunedIndex` sharing the same
  full index (group bounds, survivors ranked on the host; routed queries
  searched in the full index);
* ``dense``: :class:`flash_jax.DenseIndex` (``--paths``; the GPU run of
  ``experiments/device_online.sh``).

Ratios are against the first of ``--paths``.

Per (regime, path, batch): queries/s over consecutive batches of ``batch``
queries, repeated ``--repeats`` times with the paths interleaved (A, B, C,
A, B, C; the best repeat is reported, the spread in the JSON), plus the
pruned index's survivors (groups kept, p50/p99) and routed share, and the
row-read floor: every query reads its active pixels' bit-rows (``N / 8``
bytes each) at the single-thread streaming-read bandwidth measured in the
same run.

Writes ``results/search_regimes/search_regimes.{json,md}`` (``--out``).

    python experiments/search_regimes.py                    # 1.3x10^6 references
    python experiments/search_regimes.py --refs 100000 --queries 128 --repeats 2
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import jax
import numpy as np
from _common import write_results

import flash_jax as fj
from flash_jax.bench.machine import environment, l3_bytes, measure_bandwidth
from flash_jax.search.pruned import PrunedIndex

RESULTS = Path(__file__).resolve().parent / "results" / "search_regimes"
FRAME = (86, 65)
N_PIXELS = FRAME[0] * FRAME[1]
N_WORDS = -(-N_PIXELS // 32)


def pack_pixels(pix_lists) -> np.ndarray:
    """uint32 ``(n, N_WORDS)`` frames from per-frame lists of pixel indices."""
    out = np.zeros((len(pix_lists), N_WORDS), np.uint32)
    rows = np.concatenate([np.full(len(p), i) for i, p in enumerate(pix_lists)])
    pix = np.concatenate(pix_lists).astype(np.int64)
    np.bitwise_or.at(out, (rows, pix // 32), np.uint32(1) << (pix % 32).astype(np.uint32))
    return out


def noisy(rng, base: np.ndarray, n: int, *, keep: float, extra: int) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        kept = base[rng.random(len(base)) < keep]
        out.append(np.unique(np.concatenate([kept, rng.integers(0, N_PIXELS, extra)])))
    return out


def places(rng, n_refs, n_queries, *, n_places, pixels, per_place):
    bases = [rng.choice(N_PIXELS, pixels, replace=False) for _ in range(n_places)]
    per_ref = -(-n_refs // n_places)
    refs = []
    for b in bases:
        refs += noisy(rng, b, per_ref, keep=0.8, extra=3)
    refs = pack_pixels(refs[:n_refs])
    chosen = rng.integers(0, n_places, -(-n_queries // per_place))
    queries = []
    for p in chosen:
        queries += noisy(rng, bases[p], per_place, keep=0.8, extra=3)
    return refs, pack_pixels(queries[:n_queries])


def uniform(rng, n_refs, n_queries, *, pixels, **_):
    def frames(n):
        return pack_pixels([rng.choice(N_PIXELS, pixels, replace=False) for _ in range(n)])

    return frames(n_refs), frames(n_queries)


REGIMES = {"places": places, "random": uniform}


def rate(index, queries, batch: int) -> float:
    """Queries per second over consecutive batches of ``batch`` queries."""
    t0 = time.perf_counter()
    for a in range(0, len(queries), batch):
        jax.block_until_ready(index.search(queries[a : a + batch]))
    return len(queries) / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--refs", type=int, default=1_300_000)
    p.add_argument("--queries", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", default="1,64")
    p.add_argument("--regimes", default="places,random")
    p.add_argument("--places", type=int, default=2000)
    p.add_argument("--per-place", type=int, default=64)
    p.add_argument("--pixels", type=int, default=27)
    p.add_argument("--group", type=int, default=64)
    p.add_argument("--single-queries", type=int, default=64, help="queries timed at batch 1")
    p.add_argument("--paths", default="transposed-qb1,transposed,pruned")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    chosen = [x.strip() for x in args.paths.split(",") if x.strip()]
    unknown = sorted(set(chosen) - {"transposed", "transposed-qb1", "pruned", "dense"})
    if unknown or not chosen:
        p.error(f"unknown --paths {unknown}")
    batches = [int(b) for b in args.batches.split(",")]
    env = environment()
    l3, l3_source = l3_bytes()
    bw = measure_bandwidth(256 << 20)
    single_bw = bw["numpy_1_thread_B_per_s"]
    rows, regimes = [], {}
    for name in args.regimes.split(","):
        rng = np.random.default_rng(0)
        refs, queries = REGIMES[name](
            rng, args.refs, args.queries, n_places=args.places, pixels=args.pixels,
            per_place=args.per_place,
        )  # fmt: skip
        t0 = time.perf_counter()
        full = fj.TransposedIndex.build(refs, frame_size=FRAME)
        t_full = time.perf_counter() - t0
        t0 = time.perf_counter()
        pruned = PrunedIndex.build(refs, group=args.group, full=full)
        t_pruned = time.perf_counter() - t0
        makers = {
            "transposed": lambda: full,
            "transposed-qb1": lambda: dataclasses.replace(full, query_batch=1),
            "pruned": lambda: pruned,
            "dense": lambda: fj.DenseIndex.build(refs, frame_size=FRAME),
        }
        paths = {label: makers[label]() for label in chosen}
        want = [np.asarray(x) for x in full.search(queries)]
        for label, index in paths.items():  # exact, and every shape compiled
            for b in batches:
                got = [np.asarray(x) for x in index.search(queries[: max(b, 1)])]
                assert all((g == w[: len(g)]).all() for g, w in zip(got, want, strict=True))
            got = [np.asarray(x) for x in index.search(queries)]
            assert all((g == w).all() for g, w in zip(got, want, strict=True)), label
        kept, routed = pruned.survivors(queries)
        q_pop = np.bitwise_count(queries).sum(axis=1)
        row_bytes = full.chunk * len(full.blocks) // 8
        floor_s = float(np.mean(q_pop)) * row_bytes / single_bw
        timings = {(label, b): [] for label in paths for b in batches}
        for _ in range(args.repeats):
            for b in batches:
                sub = queries if b > 1 else queries[: args.single_queries]
                for label, index in paths.items():
                    timings[(label, b)].append(rate(index, sub, b))
        base = {b: max(timings[(chosen[0], b)]) for b in batches}
        for (label, b), rates in timings.items():
            rows.append(
                dict(
                    regime=name,
                    n_refs=args.refs,
                    path=label,
                    batch=b,
                    queries_per_s=max(rates),
                    spread=[min(rates), max(rates)],
                    vs_first=max(rates) / base[b],
                    vs_floor=max(rates) * floor_s,
                )
            )
        regimes[name] = dict(
            mean_active_pixels=float(np.mean(q_pop)),
            groups=pruned.n_groups,
            kept_p50=float(np.percentile(kept, 50)),
            kept_p99=float(np.percentile(kept, 99)),
            routed_share=float(np.mean(routed)),
            floor_queries_per_s=1 / floor_s,
            row_bytes=row_bytes,
            build_s={"transposed": t_full, "pruned_extra": t_pruned},
            extra_bytes=int(pruned.summary.blocks[0].nbytes + pruned.floors.nbytes),
            transposed_bytes=int(sum(b.nbytes for b in full.blocks)),
        )
    env["load_average_at_end"] = list(os.getloadavg())
    record = dict(
        environment=env, l3_bytes=l3, l3_source=l3_source, bandwidth=bw, args=dict(vars(args)),
        rows=rows, regimes=regimes,
    )  # fmt: skip
    record["args"]["out"] = str(args.out)
    text = markdown(record)
    print(text)
    write_results(args.out, "search_regimes", record, text)
    return record


def markdown(record) -> str:
    env = record["environment"]
    out = [
        "# Exact search in three regimes: pruned vs transposed (experiments/search_regimes.py)\n",
        f"Machine: {env['processor']}, {env['cpu_count']} CPUs, jax {env['jax']}; load "
        f"{env['load_average_at_start']} at start, {env['load_average_at_end']} at end "
        "(a shared machine: compare ratios within this run). Single-thread streaming read "
        f"{record['bandwidth']['numpy_1_thread_B_per_s'] / 1e9:.1f} GB/s. Best of "
        f"{record['args']['repeats']} interleaved repeats; every path gave identical results.\n",
        f"| regime | N | path | batch | queries/s | vs {record['rows'][0]['path']} | "
        "of the row-read floor |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for r in record["rows"]:
        out.append(
            f"| {r['regime']} | {r['n_refs']:,} | {r['path']} | {r['batch']} | "
            f"{r['queries_per_s']:,.0f} | {r['vs_first']:.2f}x | {r['vs_floor']:.2f} |"
        )
    out += [
        "",
        "| regime | mean active px | groups | kept p50 | kept p99 | routed | floor q/s | "
        "extra memory / transposed |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, g in record["regimes"].items():
        out.append(
            f"| {name} | {g['mean_active_pixels']:.1f} | {g['groups']:,} | {g['kept_p50']:.0f} | "
            f"{g['kept_p99']:.0f} | {g['routed_share']:.0%} | {g['floor_queries_per_s']:,.0f} | "
            f"{g['extra_bytes'] / g['transposed_bytes']:.3f} |"
        )
    out.append(
        "\nFloor: mean active pixels x N/8 bytes per query at the single-thread read "
        "bandwidth (what reading each query's bit-rows once costs); 'of the floor' = the "
        "path's rate x the floor's time per query (1 = at the floor)."
    )
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
