"""Scaling of the sharded Flash search with the device count (issue 7, section 4).

For each device count D (default 1, 2, 4) a subprocess starts JAX with
``XLA_FLAGS=--xla_force_host_platform_device_count=D`` (CPU), builds the same
seeded database (N = 10^6 packed 86x65 frames, 175 words, ~87 active pixels
per frame) and query batch (B = 64), shards it with
:func:`flash_jax.search.shard_refs`, checks that
:func:`flash_jax.search.sharded_match` returns exactly what
:func:`flash_jax.flash_match` returns on one device, then times both (median
of ``--repeats`` runs after a warm-up / compile call). The ratio
``sharded / single`` is measured within the same process.

Then, per layout of ``--index-layouts`` (dense, transposed, hybrid), a
:class:`flash_jax.search.ShardedIndex` over the same devices: checked
identical to ``flash_match``, then ``search`` timed for the batch and for one
query, with the shards searched in one host thread each (``concurrent=True``,
the default on several devices) and in turn (``concurrent=False``; the
field of :class:`~flash_jax.ShardedIndex`).

**Forced host devices are not extra hardware.** They are XLA CPU devices that
share the same cores (2 here), so this measures the overhead of sharding
(per-device dispatch, the all-gather and the exact merge), not a speedup. Real
scaling needs real devices: run the same script on a multi-GPU node with
``--real`` (it then uses all visible devices of one process and no
XLA_FLAGS; ``JAX_PLATFORMS`` is left alone).

Output: a table on stdout, ``results/sharding/sharding_scaling.json`` and
``.md`` (atomic writes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "sharding"
N_WORDS = 175  # 86 x 65 frames


def _index_rows(refs, queries, want, layouts, repeats, median_time) -> list[dict]:
    """:class:`ShardedIndex` of each layout: exactness vs ``want``, then search times with
    the shards in one thread each (``concurrent``) and in turn, for the batch and B = 1."""
    import dataclasses
    import time

    import jax
    import numpy as np

    from flash_jax.search import ShardedIndex

    rows = []
    for layout in layouts:
        t0 = time.perf_counter()
        index = ShardedIndex.build(refs, layout=layout)
        index.search(queries[:1])  # hybrid shards calibrate their choice here
        build_s = time.perf_counter() - t0
        got = index.search(queries)
        identical = all(
            np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(got, want, strict=True)
        )
        if not identical:
            raise AssertionError(f"ShardedIndex({layout}) differs from flash_match")
        row = {"layout": layout, "shards": len(index.shards), "build_s": build_s}
        for name, q in (("batch", queries), ("single", queries[:1])):
            for concurrent in (True, False):
                ix = dataclasses.replace(index, concurrent=concurrent)
                fn = lambda q=q, ix=ix: ix.search(q)  # noqa: E731
                med, _ = median_time(fn)
                row[f"{name}_{'concurrent' if concurrent else 'serial'}_s"] = med
        row["batch_concurrent_over_serial"] = row["batch_concurrent_s"] / row["batch_serial_s"]
        row["single_concurrent_over_serial"] = row["single_concurrent_s"] / row["single_serial_s"]
        rows.append(row)
        del index
        jax.clear_caches()
    return rows


def _child(n_ref: int, batch: int, repeats: int, seed: int, real: bool, layouts=()) -> dict:
    """One device count: build, check exactness, time. Returns the row as a dict."""
    import time

    import jax
    import numpy as np

    from flash_jax.search import flash_match, prepare_refs, shard_refs, sharded_match

    rng = np.random.default_rng(seed)

    def sparse(shape):  # bit density 2**-6: ~87 of 5,600 bits per frame
        out = rng.integers(0, 2**32, shape, dtype=np.uint32)
        for _ in range(5):
            out &= rng.integers(0, 2**32, shape, dtype=np.uint32)
        return out

    refs = sparse((n_ref, N_WORDS))
    queries = refs[rng.integers(0, n_ref, batch)] ^ sparse((batch, N_WORDS))

    def median_time(fn):
        jax.block_until_ready(fn())
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), times

    t0 = time.perf_counter()
    sharded = shard_refs(refs)
    jax.block_until_ready(sharded.words)
    shard_s = time.perf_counter() - t0
    prepared = prepare_refs(refs)
    t0 = time.perf_counter()
    got = sharded_match(queries, sharded)
    jax.block_until_ready(got)
    first_s = time.perf_counter() - t0
    want = flash_match(queries, prepared)
    identical = all(
        np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(got, want, strict=True)
    )
    if not identical:
        raise AssertionError("sharded_match differs from flash_match")
    sharded_s, sharded_all = median_time(lambda: sharded_match(queries, sharded))
    single_s, single_all = median_time(lambda: flash_match(queries, prepared))
    index_rows = _index_rows(refs, queries, want, layouts, repeats, median_time)
    return {
        "devices": sharded.n_devices,
        "device_kind": jax.devices()[0].device_kind,
        "platform": jax.devices()[0].platform,
        "real_devices": real,
        "n_ref": n_ref,
        "batch": batch,
        "shard_len": sharded.shard_len,
        "identical_to_single_device": identical,
        "shard_refs_s": shard_s,
        "first_call_s": first_s,
        "sharded_median_s": sharded_s,
        "single_median_s": single_s,
        "sharded_over_single": sharded_s / single_s,
        "comparisons_per_s": n_ref * batch / sharded_s,
        "sharded_runs_s": sharded_all,
        "single_runs_s": single_all,
        "sharded_index": index_rows,
    }


def _run_child(devices: int, args) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"])
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, __file__, "--child", *_common_args(args)]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"D={devices} failed:\n{run.stdout}\n{run.stderr}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _common_args(args) -> list[str]:
    return [
        *("--n-ref", str(args.n_ref), "--batch", str(args.batch)),
        *("--repeats", str(args.repeats), "--seed", str(args.seed)),
        *("--index-layouts", args.index_layouts),
    ]


def _table(rows: list[dict]) -> str:
    lines = [
        "| devices | shard | sharded median (s) | 1-device median (s) | ratio "
        "| refs x queries / s |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['devices']} | {r['shard_len']} | {r['sharded_median_s']:.4f} | "
            f"{r['single_median_s']:.4f} | {r['sharded_over_single']:.2f} | "
            f"{r['comparisons_per_s']:.3g} |"
        )
    return "\n".join(lines)


def _index_table(rows: list[dict]) -> str:
    lines = [
        "ShardedIndex.search, median s (shards in one thread each / in turn):",
        "",
        "| devices | layout | B concurrent | B in turn | ratio | B=1 concurrent | B=1 in turn "
        "| ratio |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        for x in r["sharded_index"]:
            lines.append(
                f"| {r['devices']} | {x['layout']} | {x['batch_concurrent_s']:.4f} | "
                f"{x['batch_serial_s']:.4f} | {x['batch_concurrent_over_serial']:.2f} | "
                f"{x['single_concurrent_s'] * 1e3:.2f} ms | {x['single_serial_s'] * 1e3:.2f} ms | "
                f"{x['single_concurrent_over_serial']:.2f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", default="1,2,4", help="forced CPU device counts")
    parser.add_argument("--n-ref", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--index-layouts",
        default="dense,transposed,hybrid",
        help="ShardedIndex layouts to time (comma-separated; empty: none)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--real", action="store_true", help="use the visible devices as they are")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    layouts = [x for x in args.index_layouts.split(",") if x]
    if args.child:
        row = _child(args.n_ref, args.batch, args.repeats, args.seed, real=False, layouts=layouts)
        print(json.dumps(row))
        return 0
    if args.real:
        rows = [_child(args.n_ref, args.batch, args.repeats, args.seed, real=True, layouts=layouts)]
    else:
        rows = []
        for d in (int(x) for x in args.devices.split(",")):
            rows.append(_run_child(d, args))
            print(f"D={d}: {rows[-1]['sharded_median_s']:.4f} s", flush=True)
    table = _table(rows) + "\n\n" + _index_table(rows)
    note = (
        "Real devices (one process, all visible devices)."
        if args.real
        else f"Forced XLA CPU host devices on {os.cpu_count()} cores: they share the same cores, "
        "so this shows the overhead of sharding, not a speedup; real scaling needs real devices."
    )
    print(table)
    print(note)
    from flash_jax.atomic import atomic_path

    args.out.mkdir(parents=True, exist_ok=True)
    record = {
        "machine": {
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "load_average_1_5_15_min_at_end": list(os.getloadavg()),
        },
        "note": note,
        "rows": rows,
    }
    with atomic_path(args.out / "sharding_scaling.json") as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")
    with atomic_path(args.out / "sharding_scaling.md") as tmp:
        tmp.write_text(table + "\n\n" + note + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
