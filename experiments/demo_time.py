"""Time the main job, ``flash-vpr demo``, as a user runs it (a benchmark, not a test).

Runs ``flash-vpr demo --out OUT [options]`` in a child process and records its
wall time, its CPU time (user + system of the child and its threads: the work
done, which a loaded machine does not inflate as much as the wall time), its
peak RSS, the load average before and after, and the CPU. Writes
``demo_time.json`` and ``demo_time.md`` (the timing and the demo's table) to
``OUT``, next to the demo's own outputs (``results.csv``, ``results.json`` and
the four figures).

    python experiments/demo_time.py                      # -> experiments/results/demo/
    python experiments/demo_time.py --out /tmp/demo -- --quick

Everything after ``--`` goes to ``flash-vpr demo``. The traverses are
simulated on the first run and cached (``~/.cache/flash_jax``); the record
says whether the cache held them before the run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

from _common import write_results

from flash_jax.bench.machine import cpu_model

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "demo"


def run_demo(out: Path, demo_args: list[str]) -> dict:
    """Run the demo once; its timing as a dict (raises CalledProcessError when it fails)."""
    cmd = [sys.executable, "-m", "flash_jax.cli", "demo", "--out", str(out), *demo_args]
    load_before = os.getloadavg()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "command": " ".join(["flash-vpr", "demo", "--out", os.path.relpath(out), *demo_args]),
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_per_wall": cpu / wall,
        "peak_rss_bytes": after.ru_maxrss * 1024,  # Linux reports KiB
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "stdout": proc.stdout,
    }


def markdown(record: dict, rows: list[dict]) -> str:
    lines = [
        "# `flash-vpr demo`: wall time and work done",
        "",
        f"CPU: {record['cpu']} x {record['cpu_count']}; python {record['python']}.",
        f"Command: `{record['command']}`.",
        "",
        "| wall | CPU (user + system) | CPU / wall | peak RSS | load average before -> after |",
        "|---:|---:|---:|---:|---|",
        f"| {record['wall_s']:.0f} s | {record['cpu_s']:.0f} s | {record['cpu_per_wall']:.2f} "
        f"| {record['peak_rss_bytes'] / 2**30:.2f} GiB "
        f"| {record['load_average_before'][0]:.1f} -> {record['load_average_after'][0]:.1f} |",
        "",
        "The demo's table (`results.json`):",
        "",
        "| method | window ms | Recall@1 | Recall@5 | PR AUC | TCM CDF @ 1 ms | n_ref |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['window_ms']:g} | {r['recall@1']:.2f} | {r['recall@5']:.2f} "
            f"| {r['pr_auc']:.3f} | {r['tcm_cdf@1ms']:.2f} | {r['n_ref']:,} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    demo_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    args = p.parse_args(own)
    args.out.mkdir(parents=True, exist_ok=True)
    cache = Path.home() / ".cache" / "flash_jax"
    record = {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "cache_existed": cache.is_dir() and any(cache.iterdir()),
        **run_demo(args.out, demo_args),
    }
    rows = json.loads((args.out / "results.json").read_text())
    print(record.pop("stdout"), end="")
    text = markdown(record, rows)
    paths = write_results(args.out, "demo_time", record, text)
    print(text)
    print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
