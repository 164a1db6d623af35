"""RAC ablation: Flash vs Flash-noRAC and Zoom vs Zoom-noRAC (the paper's "RAC gain").

Reference Activity Compensation (RAC) rescales each score by the relative
activity of query and reference. The paper reports how much more Recall@1 each
method gets with RAC than without, over all window sizes and at sub-ms ones
(Flash 1.39x on QCR, 23.87x on Brisbane). The table gives, per window and
for the means over all / sub-ms windows, ``ratio = R@1(RAC) / R@1(noRAC)`` and
``gain = ratio - 1`` (the paper's wording, "outperforms by 0.11x", reads as
the latter for small numbers; both are given).

    python experiments/rac_ablation.py
    python experiments/rac_ablation.py --dataset qcr --root ~/data/qcr \
        --reference bags_2021-08-19-08-25-42 --query bags_2021-08-19-08-28-43

Writes ``rac_ablation.{csv,json}`` (the ratios), ``recall.{csv,json}`` (the
evaluation rows) and ``rac_ablation.png``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

from flash_jax.plots import plot_recall_vs_window

NAME = "rac_ablation"
PAIRS = (("flash", "flash-norac"), ("zoom", "zoom-norac"))
DEFAULT_WINDOWS = ("0.125ms", "0.5ms", "2ms", "10ms")


def ablation_rows(rows: list[dict]) -> list[dict]:
    """Per window and per (RAC, noRAC) pair: both recalls, ratio and gain; plus the means."""
    r1 = {(r["method"], r["window_ms"]): r["recall@1"] for r in rows}
    windows = sorted({r["window_ms"] for r in rows})
    out = []
    for rac, norac in PAIRS:
        if not any(m == rac for m, _ in r1) or not any(m == norac for m, _ in r1):
            continue
        scopes = [(f"{w:g} ms", [w]) for w in windows]
        scopes += [("mean, all windows", windows)]
        sub = [w for w in windows if w < 1.0]
        if sub:
            scopes += [("mean, sub-ms windows", sub)]
        for scope, ws in scopes:
            a = float(np.mean([r1[(rac, w)] for w in ws]))
            b = float(np.mean([r1[(norac, w)] for w in ws]))
            ratio = common.ratio(a, b)
            out.append(
                {
                    "method": rac,
                    "scope": scope,
                    "window_ms": ws[0] if len(ws) == 1 else float("nan"),
                    "recall@1_rac": a,
                    "recall@1_norac": b,
                    "ratio": ratio,
                    "gain": ratio - 1.0,
                }
            )
    return out


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--windows", type=common.windows_arg, default=list(DEFAULT_WINDOWS))
    p.add_argument("--methods", type=common.methods_arg, default=[m for pr in PAIRS for m in pr])
    common.add_subset_options(p)
    args = p.parse_args(argv)
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    result, tol = common.evaluate(
        args, ref, qry, windows=args.windows, label="RAC ablation", top_n=20
    )
    rows = [dict(r, reference=ref.name, query=qry.name) for r in result.rows]
    table = ablation_rows(rows)
    print(f"{ref.name} vs {qry.name}, tolerance {tol:g} ({ref.positions.kind})")
    common.print_table(
        table, ["method", "scope", "recall@1_rac", "recall@1_norac", "ratio", "gain"]
    )
    paths = common.write_table(table, out, NAME) + common.write_table(rows, out, "recall")
    png = out / f"{NAME}.png"
    plot_recall_vs_window(rows, path=png, title=f"RAC ablation ({ref.name} vs {qry.name})")
    paths.append(png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
