"""The study: the grid of (method, N, B, density), checked, then timed."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from ..search import flash_match
from .machine import available_memory, l3_bytes
from .measure import Timing, measure
from .peers import make_peers
from .reference import (
    check_faiss,
    check_indices,
    faiss_hammings,
    merge_best,
    numpy_overlaps,
    reference_match,
    winner_scores,
)
from .workload import (
    DENSITIES,
    FRAME_BYTES,
    N_PIXELS,
    OPS_PER_COMPARISON,
    PRIMARY_DENSITY,
    generate_frames,
    popcounts,
)

# --------------------------------------------------------------------------- the study


@dataclass
class Config:
    sizes: list[int]
    batches: list[int]
    densities: list[int]
    methods: list[str]
    repeats: int = 5
    slow_s: float = 2.0
    block: int = 1_000_000
    seed: int = 0
    check_queries: int = 8
    budget_s: float = 60.0
    faiss_budget_s: float = 300.0
    heavy: float = 5e6
    matmul_memory: int | None = None
    bandwidth_bytes: int = 2 << 30
    query_batch: int = 256
    ref_chunk: int = 512
    out: Path = Path("results/throughput")
    quiet: bool = False
    skipped: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


class Study:
    """Runs the grid; rows of results in ``self.rows``."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.rows: list[dict] = []
        self.history: dict[tuple[str, int, int], float] = {}
        self.options = {"query_batch": cfg.query_batch, "ref_chunk": cfg.ref_chunk}
        self.peers = make_peers(self.options)
        self.l3, self.l3_source = l3_bytes()
        self.matmul_memory = cfg.matmul_memory or int(0.4 * available_memory())

    def log(self, text: str) -> None:
        if not self.cfg.quiet:
            print(text, flush=True)

    def skip(self, method, n, b, density, reason) -> None:
        self.cfg.skipped.append(
            {"method": method, "n_ref": n, "batch": b, "density": density, "reason": reason}
        )
        self.log(f"  skip {method:6s} N={n:<8d} B={b:<5d} d={density}: {reason}")

    def estimate(self, method: str, n: int, b: int) -> float | None:
        """Seconds per call, extrapolated linearly from the nearest smaller measurement."""
        same_b = [(n0, t) for (m, n0, b0), t in self.history.items() if m == method and b0 == b]
        same_b = [(n0, t) for n0, t in same_b if n0 <= n]
        if same_b:
            n0, t = max(same_b)
            return t * n / n0
        smaller = [
            (n0 * b0, t)
            for (m, n0, b0), t in self.history.items()
            if m == method and n0 <= n and b0 <= b
        ]
        if smaller:
            w0, t = max(smaller)
            return t * n * b / w0
        return None

    def run(self) -> None:
        cfg = self.cfg
        max_b = max(cfg.batches)
        for density in cfg.densities:
            self.log(f"density {density} ({DENSITIES.get(density, 'custom')})")
            queries, _ = generate_frames(max_b, density, seed=cfg.seed, stream=1)
            in_memory = [n for n in cfg.sizes if n <= cfg.block]
            refs_all = None
            if in_memory:
                t0 = time.perf_counter()
                refs_all, _ = generate_frames(max(in_memory), density, seed=cfg.seed)
                self.log(f"  generated {max(in_memory)} frames in {time.perf_counter() - t0:.1f} s")
            for n in cfg.sizes:
                if n <= cfg.block:
                    blocks = [lambda n=n: refs_all[:n]]
                else:
                    blocks = [
                        lambda lo=lo, n=n: generate_frames(
                            min(cfg.block, n - lo), density, seed=cfg.seed, start=lo
                        )[0]
                        for lo in range(0, n, cfg.block)
                    ]
                self.run_size(n, density, queries, blocks)
            refs_all = None  # free before the next density

    def _plan(self, n: int, density: int, streamed: bool) -> dict[int, list[str]]:
        """Which methods run at each batch size (the rest is recorded as skipped)."""
        cfg = self.cfg
        plan = {}
        for b in cfg.batches:
            if (
                n * b > cfg.heavy
                and density != PRIMARY_DENSITY
                and PRIMARY_DENSITY in (cfg.densities)
            ):
                for m in cfg.methods:
                    self.skip(m, n, b, density, f"N*B > {cfg.heavy:.0e}: primary density only")
                continue
            run = []
            for m in cfg.methods:
                if m == "faiss" and not has_faiss():
                    self.skip(m, n, b, density, "faiss is not installed")
                    continue
                if m == "matmul":
                    need = min(n, cfg.block) * N_PIXELS * 4
                    if streamed:
                        self.skip(m, n, b, density, "streamed database: dense peer not run")
                        continue
                    if need > self.matmul_memory:
                        self.skip(
                            m, n, b, density,
                            f"unpacked database {need / 2**30:.1f} GiB > "
                            f"{self.matmul_memory / 2**30:.1f} GiB allowed",
                        )  # fmt: skip
                        continue
                budget = {"numpy": cfg.budget_s, "matmul": cfg.budget_s}.get(m)
                if m == "faiss":
                    budget = cfg.faiss_budget_s
                est = self.estimate(m, n, b)
                if budget is not None and est is not None:
                    runs = cfg.repeats if est <= cfg.slow_s else 3 if est <= 5 * cfg.slow_s else 2
                    total = est * (1 + runs)
                    if total > budget:
                        self.skip(m, n, b, density, f"estimated {total:.0f} s > {budget:.0f} s")
                        continue
                run.append(m)
            plan[b] = run
        return plan

    def run_size(self, n: int, density: int, queries: np.ndarray, blocks) -> None:
        cfg = self.cfg
        streamed = len(blocks) > 1
        plan = self._plan(n, density, streamed)
        needed = sorted({m for ms in plan.values() for m in ms} | {"flash"})
        if not any(plan.values()):
            return
        n_check = min(cfg.check_queries, max(plan))
        check_q = queries[:n_check]
        # per (method, batch): summed block medians, and the merged running best
        acc: dict[tuple[str, int], dict] = {}
        ref_best = {True: None, False: None}
        flash_plain_best = None
        offset = 0
        for block_fn in blocks:
            refs = block_fn()
            r_pop = popcounts(refs)
            # ----- the numpy reference on the check subset, this block
            s_check = numpy_overlaps(check_q, refs)
            q_pop_check = popcounts(check_q)
            for rac in (True, False):
                idx = reference_match(s_check, q_pop_check, r_pop, rac=rac)
                s_w, m_w = winner_scores(check_q, refs, idx, rac=rac)
                ref_best[rac] = merge_best(ref_best[rac], idx, s_w, m_w, offset)
            states = {}
            for m in needed:
                t0 = time.perf_counter()
                states[m] = self.peers[m].setup(refs)
                states[m + "_setup_s"] = time.perf_counter() - t0
            # ----- flash without RAC on the check subset (for the FAISS check)
            plain, _ = flash_match(check_q, states["flash"], rac=False)
            plain = np.asarray(plain)
            s_w, m_w = winner_scores(check_q, refs, plain, rac=False)
            flash_plain_best = merge_best(flash_plain_best, plain, s_w, m_w, offset)
            if "faiss" in needed:
                check_faiss(
                    faiss_hammings(check_q, refs), s_check, q_pop_check, r_pop,
                    flash_plain=plain,
                    flash_rac=np.asarray(flash_match(check_q, states["flash"], rac=True)[0]),
                    knn_distances=self.peers["faiss"].run(states["faiss"], check_q)[1],
                    what=f"N={n} d={density} block at {offset}",
                )  # fmt: skip
            for b, methods in plan.items():
                q = queries[:b]
                for m in methods:
                    timing = measure(
                        lambda m=m, q=q: self.peers[m].run(states[m], q),
                        repeats=cfg.repeats,
                        slow_s=cfg.slow_s,
                    )
                    entry = acc.setdefault((m, b), {"median": 0.0, "first": 0.0, "blocks": []})
                    entry["median"] += timing.median
                    entry["first"] += timing.first_s
                    entry["blocks"].append(timing)
                    entry["setup_s"] = entry.get("setup_s", 0.0) + states[m + "_setup_s"]
                    out = timing.output
                    if m == "faiss":
                        idx, dist = out
                        prev = entry.get("best")
                        g = idx + offset
                        if prev is None:
                            entry["best"] = (g, dist)
                        else:
                            take = dist < prev[1]  # ties: the earlier block (lower index)
                            entry["best"] = (np.where(take, g, prev[0]), np.minimum(dist, prev[1]))
                    else:
                        s_w, m_w = winner_scores(q, refs, out)
                        entry["best"] = merge_best(entry.get("best"), out, s_w, m_w, offset)
                    self.log(
                        f"  {m:6s} N={n:<8d} B={b:<5d} d={density:<4d} "
                        f"{timing.median * 1e3:10.2f} ms  (first {timing.first_s * 1e3:.1f} ms)"
                    )
            states = refs = None  # free the block before the next one
            offset += cfg.block
        # ----- checks on the merged answers, then the rows
        what = f"N={n} B={{b}} d={density}"
        check_indices("flash(rac=False)", flash_plain_best[0], ref_best[False][0], what=f"N={n}")
        flash_by_b = {}
        for b, methods in plan.items():
            if "flash" in methods:
                got = acc[("flash", b)]["best"][0]
                check_indices("flash", got[:n_check], ref_best[True][0][: min(b, n_check)],
                              what=what.format(b=b))  # fmt: skip
                flash_by_b[b] = got
        for b in sorted(flash_by_b):
            smaller = [b0 for b0 in flash_by_b if b0 < b]
            if smaller:
                b0 = max(smaller)
                check_indices("flash", flash_by_b[b][:b0], flash_by_b[b0],
                              what=f"{what.format(b=b)} vs B={b0}")  # fmt: skip
        for b, methods in plan.items():
            for m in methods:
                if m in ("numpy", "matmul"):
                    check_indices(m, acc[(m, b)]["best"][0], flash_by_b[b], what=what.format(b=b))
        for b, methods in plan.items():
            for m in methods:
                entry = acc[(m, b)]
                self.history[(m, n, b)] = entry["median"] / len(blocks)
                self.rows.append(self._row(m, n, b, density, entry, streamed, n_check))

    def _row(self, m, n, b, density, entry, streamed, n_check) -> dict:
        cfg = self.cfg
        timings: list[Timing] = entry["blocks"]
        t = entry["median"]
        db_bytes = n * FRAME_BYTES
        compiles = [x.new_compile for x in timings]
        checked = {
            "flash": f"numpy reference on the first {n_check} queries; B-prefix consistency",
            "numpy": "flash on the whole batch",
            "matmul": "flash on the whole batch",
            "faiss": f"hammings -> S == numpy S, argmax == flash on {n_check} queries; "
            "k=1 at min Hamming",
        }[m]
        return {
            "method": m,
            "n_ref": n,
            "batch": b,
            "density": density,
            "density_label": DENSITIES.get(density, "custom"),
            "seconds": t,
            "n_repeats": min(len(x.times) for x in timings),
            "times_s": [x.times for x in timings] if streamed else timings[0].times,
            "first_call_s": entry["first"],
            "compile_s": max(0.0, entry["first"] - t),
            "new_compile": None if None in compiles else any(compiles),
            "setup_s": entry["setup_s"],
            "comparisons_per_s": n * b / t,
            "int_ops_per_s": n * b * OPS_PER_COMPARISON / t,
            "db_bytes": db_bytes,
            "db_bytes_per_s": db_bytes / t,
            "bandwidth_fraction": db_bytes / t / self.bandwidth,
            "bytes_per_comparison": FRAME_BYTES / b,
            "int_ops_per_comparison": OPS_PER_COMPARISON,
            "int_ops_per_db_byte": b * OPS_PER_COMPARISON / FRAME_BYTES,
            "db_fits_l3": None if self.l3 is None else min(n, cfg.block) * FRAME_BYTES <= self.l3,
            "rss_peak_bytes": max(x.rss_peak for x in timings),
            "rss_extra_bytes": max(x.rss_peak - x.rss_before for x in timings),
            "streamed_blocks": len(timings),
            "checked_against": checked,
            "device": str(jax.devices()[0]) if m in ("flash", "matmul") else "host CPU",
        }


def has_faiss() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True
