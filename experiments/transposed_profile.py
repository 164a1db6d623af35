"""Where a single transposed-index query spends its time, and the XLA:CPU workarounds (not a test).

Issue 7, section 3. Backs the numbers quoted in the code of
`flash_jax/transposed.py` and `flash_jax/transposed_kernels.py`: each row times
one XLA program (or host step) of a single query against a block of N
references (default 1.3x10^6, the bit-rows random with ~12 % of bits set, as
sparse 0.125 ms frames give), p50 / p10 over `--runs` calls with a fresh
random query each (its rows come from memory, as in real use), after a
warm-up call. Every variant is checked to return exactly what the shipped
program returns before it is timed.

Rows:
* the shipped filter program (nibble groups summed straight into the
  slices, lanes folded by halving) at 30 rows with RAC, and the variants it
  replaced: the byte stage first (`_slices(_counts(...))`), the 16 lanes
  folded one strided slice at a time;
* a 15-row bucket without RAC, with and without the second group of zero
  rows (the fusion pathology);
* the ranking of one query's candidates: the host ranking (numpy, zero-copy
  rows) against the device ranking program;
* the constants of `transposed._host_affordable`: the host recount per
  active pixel and segment, the counts program the device passes start with
  per bucket row and segment;
* one query end to end through `transposed_match` (an index made of these
  rows), best match and top-10.

    python experiments/transposed_profile.py            # ~1 minute on 2 cores

Writes results/transposed_profile/transposed_profile.{json,md} (atomically).
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from flash_jax.search import transposed as T
from flash_jax.search import transposed_programs as K
from flash_jax.search.compiled import CPU_OPTIONS

RESULTS = Path(__file__).resolve().parent.parent / "results" / "transposed_profile"
N_PIXELS = 86 * 65


def _filter_bytes_first(rows, ids, inv, q_pop, *, rac):
    """The filter through the byte stage (the layout the device passes still use)."""

    def one(rows, ids, inv, q_pop):
        return K._cells_one(K._slices(K._counts(rows, ids)), inv, q_pop, rac=rac)

    return jax.vmap(one, (None, 0, None, 0))(rows, ids, inv, q_pop)


def _filter_lanes_one_by_one(rows, ids, inv, q_pop, *, rac):
    """The shipped filter, with the 16 lanes folded one strided slice at a time."""

    def one(rows, ids, inv, q_pop):
        groups = ids.shape[0] // K.NIBBLE_ROWS
        nib = [K._nibble_group(rows, ids[g * 15 : (g + 1) * 15]) for g in range(groups)]
        s_list = K._nibble_slices(lax.optimization_barrier(jnp.stack(nib)))
        keys = K._keys(s_list, inv, q_pop) if rac else [s.astype(jnp.float32) for s in s_list]
        cell = K._chain(jnp.maximum, keys)
        return K._chain(jnp.maximum, [cell[:, lane] for lane in range(cell.shape[1])])

    return jax.vmap(one, (None, 0, None, 0))(rows, ids, inv, q_pop)


def _filter_one_group_unpadded(rows, ids, inv, q_pop, *, rac):
    """The shipped filter for a 15-row bucket without the second group of zero rows."""

    def one(rows, ids, inv, q_pop):
        s_list = K._nibble_slices(lax.optimization_barrier(K._nibble_group(rows, ids)[None]))
        return K._cells_one(s_list, inv, q_pop, rac=rac)

    return jax.vmap(one, (None, 0, None, 0))(rows, ids, inv, q_pop)


def _jit(fn, rac):
    return jax.jit(functools.partial(fn, rac=rac), compiler_options=CPU_OPTIONS)


def _times(fn, make_args, runs):
    jax.block_until_ready(fn(*make_args()))
    out = []
    for _ in range(runs):
        args = make_args()
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t0)
    return np.asarray(out)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-refs", type=int, default=1_300_000)
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.n_refs < 64 * 512:
        parser.error("--n-refs must be at least 32768 (64 segments of 512 are recounted)")
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    rng = np.random.default_rng(0)
    n_seg = -(-args.n_refs // 512)
    shape = (N_PIXELS + 1, n_seg, 16)
    bits = rng.integers(0, 2**32, shape, dtype=np.uint32)
    for _ in range(2):  # three random words ANDed: ~12 % of the bits set
        bits &= rng.integers(0, 2**32, shape, dtype=np.uint32)
    bits[N_PIXELS] = 0  # the zero row
    rows = jnp.asarray(bits)
    del bits
    pops = rng.integers(14, 41, n_seg * 512).astype(np.int32)
    inv = jnp.asarray(
        (np.float32(K.INV_SCALE) / pops[K.position_refs(n_seg).reshape(-1)])
        .astype(np.float16)
        .reshape(32, n_seg, 16)
    )

    def query(k, bucket):
        ids = np.full((1, bucket), N_PIXELS, np.int32)
        ids[0, :k] = rng.choice(N_PIXELS, k, replace=False)
        return ids, np.array([k], np.int32)

    table = []

    def row(name, fn, k, bucket, rac, reference=None):
        def make():
            ids, q_pop = query(k, bucket)
            return rows, ids, inv, q_pop

        if reference is not None:
            ids, q_pop = query(k, bucket)
            want = np.asarray(reference(rows, ids, inv, q_pop))
            assert np.array_equal(np.asarray(fn(rows, ids, inv, q_pop)), want), name
        t = _times(fn, make, args.runs)
        table.append(
            dict(
                step=name,
                k=k,
                rows=bucket,
                rac=rac,
                p50_ms=float(np.median(t) * 1e3),
                p10_ms=float(np.percentile(t, 10) * 1e3),
            )
        )
        print(
            f"{name:55s} k={k:3d} rows={bucket:3d} rac={rac!s:5} "
            f"p50 {table[-1]['p50_ms']:.3f} ms  p10 {table[-1]['p10_ms']:.3f} ms",
            flush=True,
        )

    shipped = {rac: _jit(K._filter_impl, rac) for rac in (True, False)}
    row("filter program (shipped)", shipped[True], 27, 30, True)
    row("filter, byte stage first", _jit(_filter_bytes_first, True), 27, 30, True, shipped[True])
    row(
        "filter, lanes folded one by one",
        _jit(_filter_lanes_one_by_one, True),
        27,
        30,
        True,
        shipped[True],
    )
    row("filter program (shipped), 15 rows", shipped[False], 3, 15, False)
    row(
        "filter, 15 rows without the zero group",
        _jit(_filter_one_group_unpadded, False),
        3,
        15,
        False,
        shipped[False],
    )

    # ranking one query's candidates: host (numpy) vs the device ranking program
    ids, q_pop = query(27, 30)
    seg_max = shipped[True](rows, ids, inv, q_pop)
    seg = np.asarray(seg_max)[0]
    thr = seg.max() - seg.max() * np.float32(K.FILTER_SLACK)
    cand = np.flatnonzero(seg >= thr)
    rows_h = np.asarray(rows)
    pops_pos = jnp.asarray(pops[K.position_refs(n_seg).reshape(-1)].reshape(32, n_seg, 16))
    host = _times(
        lambda: T._host_best(rows_h, ids[0, :27], cand, pops, 27, rac=True), lambda: (), args.runs
    )
    best = K.initial_best(1)

    def device():
        return K.resolve_kernel(
            best,
            seg_max,
            None,
            None,
            rows,
            ids,
            pops_pos,
            inv,
            q_pop,
            np.int32(0),
            rac=True,
            wide=False,
            on_cpu=True,
        )

    dev = _times(device, lambda: (), args.runs)
    s_h, m_h, r_h = T._host_best(rows_h, ids[0, :27], cand, pops, 27, rac=True)
    cand_d, complete, _, merged, _ = device()
    if bool(complete):
        assert int(np.asarray(merged[2])[0]) == r_h, "host and device rankings differ"
    for name, t in (("ranking on the host (numpy)", host), ("device ranking program", dev)):
        table.append(
            dict(
                step=name,
                k=27,
                rows=30,
                rac=True,
                p50_ms=float(np.median(t) * 1e3),
                p10_ms=float(np.percentile(t, 10) * 1e3),
                candidate_segments=len(cand),
            )
        )
        print(f"{name:55s} ({len(cand)} candidate segments) p50 {table[-1]['p50_ms']:.3f} ms")

    # the constants of transposed._host_affordable: the host recount per active pixel and
    # segment, against the whole-block counts program the device passes start with
    segs = np.sort(rng.choice(n_seg, 64, replace=False))
    recount = _times(lambda: T.recount(rows_h, ids[0, :27], segs), lambda: (), args.runs)
    counts = _times(lambda: K.count_kernel(rows, ids, on_cpu=True), lambda: (), args.runs)
    units = {
        "host recount, 64 segments": (recount, 27 * 64, "us per active pixel x segment"),
        "counts program (device passes)": (counts, 30 * n_seg, "us per bucket row x segment"),
    }
    for name, (t, n_units, unit) in units.items():
        per = float(np.median(t) * 1e6 / n_units)
        table.append(
            dict(
                step=name,
                k=27,
                rows=30,
                rac=True,
                p50_ms=float(np.median(t) * 1e3),
                p10_ms=float(np.percentile(t, 10) * 1e3),
                per_unit_us=per,
                unit=unit,
            )
        )
        print(f"{name:55s} p50 {table[-1]['p50_ms']:.3f} ms = {per:.4f} {unit}")

    # a single query end to end, best match and top-10 (host ranking), on an index of these rows
    index = T.TransposedIndex(
        blocks=(rows,),
        block_popcounts=(pops_pos,),
        block_inverse=(inv,),
        n_refs=n_seg * 512,
        frame_words=175,
        n_pixels=N_PIXELS,
        chunk=n_seg * 512,
        ref_popcounts=pops,
    )

    def packed_query():
        frame = np.zeros((1, 175), np.uint32)
        pix = rng.choice(N_PIXELS, 27, replace=False)
        np.bitwise_or.at(frame[0], pix // 32, np.uint32(1) << (pix % 32).astype(np.uint32))
        return (frame,)

    for top in (None, 10):
        t = _times(lambda q, k=top: T.transposed_match(q, index, k=k), packed_query, args.runs)
        table.append(
            dict(
                step=f"transposed_match, k={top}",
                k=27,
                rows=30,
                rac=True,
                p50_ms=float(np.median(t) * 1e3),
                p10_ms=float(np.percentile(t, 10) * 1e3),
            )
        )
        print(f"transposed_match k={top!s:4} p50 {table[-1]['p50_ms']:.3f} ms")

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        n_refs=args.n_refs,
        note=f"one process, shared noisy machine (load at end {load})",
    )
    lines = [
        "# Transposed index: one query's steps and the XLA:CPU workarounds",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}; "
        f"N = {args.n_refs:,} references; {meta['note']}",
        "",
        "| step | k | rows | RAC | p50 ms | p10 ms | per unit |",
        "|---|---:|---:|---|---:|---:|---|",
    ]
    for r in table:
        per = f"{r['per_unit_us']:.4f} {r['unit']}" if "unit" in r else ""
        lines.append(
            f"| {r['step']} | {r['k']} | {r['rows']} | {'yes' if r['rac'] else 'no'} "
            f"| {r['p50_ms']:.3f} | {r['p10_ms']:.3f} "
            f"| {per} |"
        )
    md = "\n".join(lines) + "\n"
    common.write_results(args.out, "transposed_profile", dict(meta=meta, rows=table), md)
    print(md)
    print(f"wrote {args.out}/transposed_profile.json, .md")


if __name__ == "__main__":
    main()
