"""Compare two committed runs of one benchmark (before / after a change): a table of ratios.

Reads two ``throughput.json`` (``flash-vpr bench``) or two
``transposed_vs_dense.json`` files and prints, per measured point, both
medians and ``after / before`` (below 1: the change is faster), then the
spread of the ratios. ``--out FILE.md`` also writes the table (atomically).
Not a test: the two runs must come from the same machine, one right after
the other, and say their load (both JSONs carry it).

Example::

    python experiments/compare_runs.py \
        experiments/results/throughput/before_refactor/throughput.json \
        experiments/results/throughput/throughput.json --out results/compare_throughput.md
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from flash_jax.atomic import atomic_path


def _points(report: dict) -> tuple[str, dict]:
    """``(kind, {key: seconds})`` of one run's Flash figures."""
    if "rows" in report:  # transposed_vs_dense.py
        points = {}
        for r in report["rows"]:
            key = f"N={r['n_refs']:,} k={r['k']} B={r['batch']}{'' if r['rac'] else ' no-RAC'}"
            points[f"transposed {key}"] = r["transposed_p50_s"]
            if r["k"] == report["rows"][0]["k"]:  # measured once per (B, RAC)
                points[f"dense N={r['n_refs']:,} B={r['batch']}"] = r["dense_p50_s"]
        return "transposed_vs_dense", points
    if "results" in report:  # throughput study
        points = {
            f"N={r['n_ref']:,} B={r['batch']} density={r['density']}": r["seconds"]
            for r in report["results"]
            if r["method"] == "flash"
        }
        return "throughput", points
    raise ValueError("neither a throughput.json nor a transposed_vs_dense.json")


def _load(report: dict) -> str:
    env = report.get("environment") or {}
    if "load_average_at_start" in env:
        return f"at start {env['load_average_at_start']}"
    note = (report.get("meta") or {}).get("note", "")
    return note[note.find("load") :].split(")")[0] + ")" if "load" in note else "not recorded"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--out", type=Path, default=None, help="markdown file to write")
    args = p.parse_args(argv)
    reports = [json.loads(path.read_text()) for path in (args.before, args.after)]
    (kind_b, before), (kind_a, after) = (_points(r) for r in reports)
    if kind_a != kind_b:
        raise SystemExit(f"error: {args.before} is a {kind_b} run, {args.after} a {kind_a} run")
    keys = [k for k in before if k in after]
    lines = [
        f"# {kind_a}: after / before",
        "",
        f"before: `{args.before}` (load {_load(reports[0])}); "
        f"after: `{args.after}` (load {_load(reports[1])})",
        "",
        "| point | before ms | after ms | after / before |",
        "|---|---:|---:|---:|",
    ]
    ratios = []
    for k in keys:
        ratio = after[k] / before[k]
        ratios.append(ratio)
        lines.append(f"| {k} | {before[k] * 1e3:.3g} | {after[k] * 1e3:.3g} | {ratio:.2f} |")
    if ratios:
        lines += [
            "",
            f"{len(ratios)} points: median ratio {statistics.median(ratios):.2f}, "
            f"range {min(ratios):.2f}-{max(ratios):.2f}; "
            f"{sum(r <= 1.10 for r in ratios)} within 10 % or faster.",
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            Path(tmp).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
