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


def _child(n_ref: int, batch: int, repeats: int, seed: int, real: bool) -> dict:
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", default="1,2,4", help="forced CPU device counts")
    parser.add_argument("--n-ref", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--real", action="store_true", help="use the visible devices as they are")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_child(args.n_ref, args.batch, args.repeats, args.seed, real=False)))
        return 0
    if args.real:
        rows = [_child(args.n_ref, args.batch, args.repeats, args.seed, real=True)]
    else:
        rows = []
        for d in (int(x) for x in args.devices.split(",")):
            rows.append(_run_child(d, args))
            print(f"D={d}: {rows[-1]['sharded_median_s']:.4f} s", flush=True)
    table = _table(rows)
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
