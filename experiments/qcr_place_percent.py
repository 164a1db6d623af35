"""How much Recall@1 moves with the QCR place-percent choice, on QCR-like synthetic traverses.

QCR-Event-VPR's ground truth is 11 annotated place times per traverse; the
route percent of each place is not published (:mod:`flash_jax.datasets.qcr`).
Here the synthetic indoor pair (exact positions in metres) is turned into
QCR-style annotations: 11 places at the route fractions of the shipped table's
``mean-fraction`` percents (0, 4.25, ..., 100 % of the route both traverses
cover), their passing times found in each traverse, and progress interpolated
linearly between them with each choice of ``place_percent``:

* ``true``: the places' real route fractions (the oracle the others estimate);
* ``mean-fraction`` (the loader's default): time fractions averaged over the
  two traverses;
* ``time-fraction``: each traverse's own time fraction (the prior code's);
* ``table``: evenly spaced 0, 10, ..., 100 (the shipped table's column).

The matches are computed once per (method, window) with
:func:`flash_jax.evaluate` and judged under each choice at the 2 % tolerance;
the table gives Recall@1 per choice and its difference to ``true``, and the
Jaccard overlap of each choice's true-match set with the oracle's
(query, reference) pairs within tolerance.

    python experiments/qcr_place_percent.py

Writes ``qcr_place_percent.{csv,json}``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj
from flash_jax.datasets.qcr import ANNOTATIONS, place_percents, read_annotations

NAME = "qcr_place_percent"
CHOICES = ("true", "mean-fraction", "time-fraction", "table")
TOLERANCE_PERCENT = 2.0


def place_times(traverse: fj.Traverse, at_m: np.ndarray) -> np.ndarray:
    """When the traverse first reaches each route position (µs), from its exact positions."""
    t = traverse.positions.times_us
    x = np.maximum.accumulate(traverse.positions.values[:, 0])
    i = np.searchsorted(x, at_m, side="left")
    i = np.clip(i, 1, len(x) - 1)
    x0, x1, t0, t1 = x[i - 1], x[i], t[i - 1], t[i]
    frac = np.where(x1 > x0, (at_m - x0) / np.where(x1 > x0, x1 - x0, 1), 0.0)
    out = t0 + np.clip(frac, 0, 1) * (t1 - t0)
    out[0] = max(out[0], t[0])
    return out


def percent_positions(times: dict, choice: str, fractions: np.ndarray) -> dict:
    """``name -> Positions(kind="percent")`` for a place-percent choice."""
    tf = {n: 100 * (ts - ts[0]) / (ts[-1] - ts[0]) for n, ts in times.items()}
    if choice == "true":
        per = {n: fractions for n in times}
    elif choice == "mean-fraction":
        mean = np.mean(list(tf.values()), axis=0)
        per = {n: mean for n in times}
    elif choice == "time-fraction":
        per = tf
    else:
        per = {n: np.linspace(0, 100, len(fractions)) for n in times}
    return {n: fj.Positions(times[n], per[n], "percent") for n in times}


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--windows", type=common.windows_arg, default=["2ms", "10ms"])
    p.add_argument("--methods", type=common.methods_arg, default=["flash", "sad", "zoom"])
    common.add_subset_options(p)
    args = p.parse_args(argv)
    if args.dataset != "synthetic":
        raise SystemExit("this study needs exact positions: --dataset synthetic only")
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    table = read_annotations(ANNOTATIONS)
    fractions = place_percents(table, "bags_2022-03-28-11-51-26")  # the shipped default
    covered = min(ref.positions.values[-1, 0], qry.positions.values[-1, 0])
    start = max(ref.positions.values[0, 0], qry.positions.values[0, 0])
    at_m = start + fractions / 100 * (covered - start)
    times = {"ref": place_times(ref, at_m), "query": place_times(qry, at_m)}
    judged = {c: percent_positions(times, c, fractions) for c in CHOICES}
    result, _ = common.evaluate(
        args, ref, qry, windows=args.windows, label="place percent", top_n=1
    )
    rows = []
    for r in result.rows:
        w = r["window_us"]
        q_t = fj.window_grid(qry.events["t"], w).starts_us()[result.query_windows[w]]
        r_t = fj.window_grid(ref.events["t"], w).starts_us()
        matched = result.matches[(r["method"], w)][:, 0]
        # the oracle's true-match pairs, for the Jaccard overlaps (bounded: queries x refs)
        every = np.broadcast_to(np.arange(len(r_t)), (len(q_t), len(r_t)))
        sets = {}
        row = {"method": r["method"], "window_ms": r["window_ms"], "n_query": len(q_t)}
        for c in CHOICES:
            qp, rp = judged[c]["query"].at(q_t), judged[c]["ref"].at(r_t)
            ok = fj.match_is_correct(qp, rp, matched, tolerance=TOLERANCE_PERCENT, kind="percent")
            row[f"recall@1_{c}"] = float(ok.mean())
            sets[c] = fj.match_is_correct(
                qp, rp, every, tolerance=TOLERANCE_PERCENT, kind="percent"
            )
        for c in CHOICES[1:]:
            row[f"delta_{c}"] = row[f"recall@1_{c}"] - row["recall@1_true"]
            inter = np.count_nonzero(sets[c] & sets["true"])
            union = np.count_nonzero(sets[c] | sets["true"])
            row[f"jaccard_{c}"] = inter / union if union else float("nan")
        rows.append(row)
    print(f"{ref.name} vs {qry.name}, tolerance {TOLERANCE_PERCENT:g} % of the route")
    common.print_table(
        rows,
        ["method", "window_ms"]
        + [f"recall@1_{c}" for c in CHOICES]
        + [f"jaccard_{c}" for c in CHOICES[1:]],
    )
    common.report(common.write_table(rows, out, NAME))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
