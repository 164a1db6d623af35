"""Summaries (ratios, scaling, targets), markdown and the plot."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..atomic import atomic_path
from .workload import N_WORDS, OPS_PER_WORD, PRIMARY_DENSITY

# --------------------------------------------------------------------------- summaries


def add_ratios(rows: list[dict]) -> None:
    """``x_faiss`` / ``x_numpy``: the peer's time over this method's time (same workload)."""
    by_key = {(r["method"], r["n_ref"], r["batch"], r["density"]): r for r in rows}
    for r in rows:
        for peer in ("faiss", "numpy"):
            other = by_key.get((peer, r["n_ref"], r["batch"], r["density"]))
            r[f"x_{peer}"] = None if other is None else other["seconds"] / r["seconds"]


def scaling(rows: list[dict]) -> list[dict]:
    """Exponent of time vs N per (method, batch, density), least squares in log-log."""
    groups: dict[tuple, list[tuple[int, float]]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["batch"], r["density"]), []).append(
            (r["n_ref"], r["seconds"])
        )
    out = []
    for (m, b, d), pts in sorted(groups.items()):
        if len(pts) < 2:
            continue
        x = np.log([p[0] for p in pts])
        y = np.log([p[1] for p in pts])
        slope = float(np.polyfit(x, y, 1)[0])
        big = [p for p in pts if p[0] >= 100_000]
        tail = None
        if len(big) >= 2:
            (n0, t0), (n1, t1) = sorted(big)[0], sorted(big)[-1]
            tail = math.log(t1 / t0) / math.log(n1 / n0)
        out.append(
            {
                "method": m,
                "batch": b,
                "density": d,
                "sizes": [p[0] for p in sorted(pts)],
                "exponent": slope,
                "exponent_n_ge_1e5": tail,
            }
        )
    return out


def targets(rows: list[dict], db_read_s: dict[int, float]) -> list[dict]:
    """The throughput targets at N = 10^5 and 10^6, one row per density measured.

    Targets (Flash with RAC): at B = 1024 at least 2.5x FAISS's throughput;
    at B = 1 no slower than FAISS and within 2x of a streaming read of the
    database (``db_read_s``: N -> seconds). Each row: ``target``, ``n_ref``,
    ``density``, ``value`` (the ratio) and ``met``.
    """
    by_key = {(r["method"], r["n_ref"], r["batch"], r["density"]): r for r in rows}
    out = []
    for (m, n, b, d), r in sorted(by_key.items()):
        if m != "flash" or n not in (100_000, 1_000_000):
            continue
        faiss_row = by_key.get(("faiss", n, b, d))
        if b == 1024 and faiss_row:
            ratio = faiss_row["seconds"] / r["seconds"]
            out.append(
                {"target": "B=1024: >= 2.5x FAISS throughput", "n_ref": n, "density": d,
                 "value": ratio, "met": ratio >= 2.5}
            )  # fmt: skip
        if b == 1:
            if faiss_row:
                ratio = faiss_row["seconds"] / r["seconds"]
                out.append(
                    {"target": "B=1: no slower than FAISS", "n_ref": n, "density": d,
                     "value": ratio, "met": ratio >= 1.0}
                )  # fmt: skip
            if n in db_read_s:
                ratio = r["seconds"] / db_read_s[n]
                out.append(
                    {"target": "B=1: within 2x of a streaming read of the database",
                     "n_ref": n, "density": d, "value": ratio, "met": ratio <= 2.0}
                )  # fmt: skip
    return out


def measure_db_reads(sizes: Sequence[int], block: int) -> dict[int, float]:
    """Seconds of one streaming read of a database of each size (fastest of numpy/JAX)."""
    out = {}
    threads = os.cpu_count() or 1
    with ThreadPoolExecutor(threads) as pool:
        for n in sizes:
            if n > block:
                continue
            a = np.ones((n, N_WORDS), np.uint32)
            parts = np.array_split(a.reshape(-1), threads)
            dev = jnp.asarray(a)
            total = jax.jit(lambda x: jnp.sum(x, dtype=jnp.uint32))
            fns = [lambda: total(dev).block_until_ready()]
            if jax.default_backend() == "cpu":
                fns.append(
                    lambda: list(pool.map(lambda p: np.add.reduce(p, dtype=np.uint32), parts))
                )
            best = math.inf
            for fn in fns:
                fn()
                for _ in range(5):
                    t0 = time.perf_counter()
                    fn()
                    best = min(best, time.perf_counter() - t0)
            out[n] = best
    return out


def _fmt(x, spec=".3g", none="-") -> str:
    if x is None:
        return none
    if isinstance(x, bool):
        return "yes" if x else "no"
    return format(x, spec)


def markdown(report: dict) -> str:
    env, bw, cache = report["environment"], report["bandwidth"], report["cache"]
    lines = [
        "# Throughput of the Flash kernel",
        "",
        f"Machine: {env['processor']}, {env['cpu_count']} CPUs; backend **{env['backend']}** "
        f"({', '.join(env['devices'])}); jax {env['jax']}, numpy {env['numpy']}, "
        f"faiss {env['faiss']['version'] if env['faiss'] else 'not installed'}.",
        f"Streaming read measured here: {bw['streaming_B_per_s'] / 1e9:.1f} GB/s "
        f"(numpy 1 thread {bw['numpy_1_thread_B_per_s'] / 1e9:.1f}, all "
        f"{bw['threads']} threads {bw['numpy_all_threads_B_per_s'] / 1e9:.1f}, "
        f"JAX sum {bw['jax_sum_B_per_s'] / 1e9:.1f} GB/s; "
        f"{bw['array_bytes'] / 2**30:.1f} GiB array, best of 3).",
        f"Largest cache: {_fmt(cache['l3_bytes'] and cache['l3_bytes'] / 2**20, '.0f')} MiB "
        f"({cache['source']}): a database fits it up to "
        f"{_fmt(cache['l3_frames'], ',d')} frames.",
        "",
        "Workload: " + report["workload"]["description"],
        "",
        "## Methods",
        "",
    ]
    lines += [f"* `{k}`: {v}" for k, v in report["methods"].items()]
    lines += [
        "",
        "## Results",
        "",
        "Median of `runs` timed calls after one warm-up; `x FAISS` / `x numpy` = the "
        "peer's time / this time (> 1: faster); `%BW` = database bytes per second / "
        "streaming-read bandwidth; `RSS+` = peak RSS during the call minus before.",
        "",
        "| method | N | B | density | median ms | runs | compile s | M cmp/s | DB GB/s "
        "| %BW | ops/byte | RSS MiB | RSS+ MiB | DB in L3 | x FAISS | x numpy |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in report["results"]:
        lines.append(
            f"| {r['method']} | {r['n_ref']:,} | {r['batch']} | {r['density']} "
            f"| {r['seconds'] * 1e3:.3g} | {r['n_repeats']} | {r['compile_s']:.2f} "
            f"| {r['comparisons_per_s'] / 1e6:.4g} | {r['db_bytes_per_s'] / 1e9:.3g} "
            f"| {100 * r['bandwidth_fraction']:.0f} | {r['int_ops_per_db_byte']:.3g} "
            f"| {r['rss_peak_bytes'] / 2**20:.0f} | {r['rss_extra_bytes'] / 2**20:.0f} "
            f"| {_fmt(r['db_fits_l3'])} | {_fmt(r.get('x_faiss'), '.2f')} "
            f"| {_fmt(r.get('x_numpy'), '.2f')} |"
        )
    lines += ["", "## Targets", ""]
    if report["targets"]:
        lines += ["| target | N | density | value | met |", "|---|---:|---:|---:|---|"]
        for t in report["targets"]:
            lines.append(
                f"| {t['target']} | {t['n_ref']:,} | {t['density']} | {t['value']:.2f} "
                f"| {'yes' if t['met'] else '**no**'} |"
            )
    else:
        lines.append("No target workload (N = 10^5 / 10^6 with B = 1 / 1024) in this run.")
    lines += [
        "",
        "Database streaming-read times used for the B = 1 bound: "
        + ", ".join(f"N={n:,}: {s * 1e3:.3g} ms" for n, s in report["db_read_s"].items()),
        "",
        "## Scaling of time with N (exponent 1 = linear)",
        "",
        "| method | B | density | sizes | exponent | exponent N >= 10^5 |",
        "|---|---:|---:|---|---:|---:|",
    ]
    for s in report["scaling"]:
        lines.append(
            f"| {s['method']} | {s['batch']} | {s['density']} "
            f"| {', '.join(f'{n:.0e}' for n in s['sizes'])} | {s['exponent']:.2f} "
            f"| {_fmt(s['exponent_n_ge_1e5'], '.2f')} |"
        )
    if report.get("memory"):
        lines += [
            "",
            "## Memory of building each layout (peak RSS, each in a fresh process)",
            "",
            "`above DB` = peak RSS after the build minus peak RSS with the database alone, "
            "in units of the packed database (on CPU the layouts live in process memory: "
            "about 1 per layout).",
            "",
            "| layout | N | packed GiB | DB alone GiB | peak GiB | above DB | build s |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for m in report["memory"]:
            lines.append(
                f"| {m['layout']} | {m['n_refs']:,} | {m['packed_bytes'] / 2**30:.2f} "
                f"| {m['db_peak_rss'] / 2**30:.2f} | {m['peak_rss'] / 2**30:.2f} "
                f"| {m['excess_over_packed']:.2f}x | {m['build_s']:.1f} |"
            )
    if report["skipped"]:
        lines += ["", "## Skipped", ""]
        lines += [
            f"* {s['method']} N={s['n_ref']:,} B={s['batch']} density={s['density']}: {s['reason']}"
            for s in report["skipped"]
        ]
    if report["notes"]:
        lines += ["", "## Notes", ""] + [f"* {n}" for n in report["notes"]]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.8), layout="constrained")
    FigureCanvasAgg(fig)
    roof, scale = fig.subplots(1, 2)
    rows = report["results"]
    colors = {"flash": "C0", "faiss": "C1", "numpy": "C2", "matmul": "C3"}
    markers = {1: "o", 64: "s", 1024: "^", 4096: "D"}
    bw = report["bandwidth"]["streaming_B_per_s"]
    xs = [r["int_ops_per_db_byte"] for r in rows] or [1.0]
    x = np.geomspace(min(xs) / 2, max(xs) * 2, 50)
    roof.loglog(x, bw * x, "k--", lw=1, label=f"memory roof {bw / 1e9:.1f} GB/s (measured)")
    peak = report.get("peak_words_per_s")  # the user's figure for this machine, if given
    if peak:
        roof.axhline(peak * OPS_PER_WORD, color="gray", ls=":", lw=1, label="peak (given)")
    for r in rows:
        if r["density"] != PRIMARY_DENSITY and any(q["density"] == PRIMARY_DENSITY for q in rows):
            continue
        roof.scatter(
            r["int_ops_per_db_byte"], r["int_ops_per_s"], color=colors.get(r["method"], "k"),
            marker=markers.get(r["batch"], "x"), s=14 + 14 * math.log10(r["n_ref"]) - 40,
        )  # fmt: skip
    for m, c in colors.items():
        if any(r["method"] == m for r in rows):
            roof.scatter([], [], color=c, marker="o", label=m)
    roof.set_xlabel("integer ops per database byte (0.75 B)")
    roof.set_ylabel("integer ops / s (525 per comparison)")
    roof.set_title("Roofline (density 170 if measured; larger marker = larger N)")
    roof.legend(fontsize=7)
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault((r["method"], r["batch"], r["density"]), []).append(r)
    dens = {r["density"] for r in rows}
    shown = PRIMARY_DENSITY if PRIMARY_DENSITY in dens else min(dens, default=0)
    for (m, b, d), rs in sorted(groups.items()):
        if d != shown or len(rs) < 1:
            continue
        rs = sorted(rs, key=lambda r: r["n_ref"])
        scale.loglog(
            [r["n_ref"] for r in rs], [r["seconds"] for r in rs], color=colors.get(m, "k"),
            marker=markers.get(b, "x"), label=f"{m} B={b}",
        )  # fmt: skip
    if rows:
        n = np.array(sorted({r["n_ref"] for r in rows}), float)
        t0 = min(r["seconds"] for r in rows)
        scale.loglog(n, t0 * n / n[0], color="gray", ls=":", lw=1, label="linear in N")
    scale.set_xlabel("database size N (frames)")
    scale.set_ylabel("seconds per batch (median)")
    scale.set_title(f"Scaling with N (density {shown})")
    scale.legend(fontsize=7, ncol=2)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130)
