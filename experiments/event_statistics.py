"""Event statistics: mean events and active pixels per window (the paper's event-statistics table).

For each window size of the paper's table (15.625 us .. 1 ms) the mean
number of events and of active downsampled pixels per window
(:func:`flash_jax.event_statistics`), next to the paper's QCR and Brisbane
numbers (:data:`flash_jax.simulator.PAPER_EVENT_STATISTICS`). By default it
measures the synthetic ``indoor-ref`` (tuned to QCR rates) and
``outdoor-ref`` (tuned to Brisbane rates) traverses; or any event file.

    python experiments/event_statistics.py
    python experiments/event_statistics.py --events /work/shared/data/davis346_road.aedat4
    python experiments/event_statistics.py --dataset brisbane --root ~/data/brisbane \
        --reference sunset1

Writes ``event_statistics.{csv,json,png}`` and ``event_statistics.md``.
"""

from __future__ import annotations

from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script

import flash_jax as fj
from flash_jax.atomic import atomic_path
from flash_jax.plots import event_statistics_markdown, plot_event_statistics
from flash_jax.simulator import PAPER_EVENT_STATISTICS, PAPER_WINDOWS_MS

NAME = "event_statistics"


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def with_paper(rows: list[dict]) -> list[dict]:
    """Add the paper's numbers at the same window (NaN where the paper has none)."""
    out = []
    for r in rows:
        r = dict(r)
        for ds in ("qcr", "brisbane"):
            ev, act = PAPER_EVENT_STATISTICS[ds].get(r["window_ms"], (float("nan"),) * 2)
            r[f"paper_{ds}_events"] = ev
            r[f"paper_{ds}_active"] = act
        out.append(r)
    return out


def sources(args) -> list[tuple[str, object, tuple[int, int]]]:
    """``(label, events, sensor_size)`` of what to measure."""
    if args.events:
        ef = fj.load_events(args.events, sensor_size=args.sensor_size)
        return [(Path(args.events).name, ef.events, ef.sensor_size)]
    if args.dataset == "synthetic":
        names = [args.reference] if args.reference else ["indoor-ref", "outdoor-ref"]
        out = []
        for name in names:
            t = common.load_one(args, name, "ref")
            out.append((f"synthetic {name}", t.events, t.sensor_size))
        return out
    t = common.load_one(args, args.reference, "ref")
    return [(f"{args.dataset} {args.reference}", t.events, t.sensor_size)]


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0], pair=False)
    p.add_argument("--events", default=None, help="measure this event file instead")
    p.add_argument("--sensor-size", type=_size, default=None, help="WxH, if the file has none")
    p.add_argument("--frame-size", type=_size, default=fj.DEFAULT_FRAME_SIZE, help="WxH (86x65)")
    p.add_argument(
        "--windows",
        type=common.windows_arg,
        default=[f"{w * 1000:g}us" for w in PAPER_WINDOWS_MS],
        help="default: the paper's 15.625us .. 1ms",
    )
    args = p.parse_args(argv)
    out = common.out_dir(args, NAME)
    rows = []
    srcs = sources(args)
    with common.progress_bar(len(srcs), "event statistics") as step:
        for label, events, sensor_size in srcs:
            stats = fj.event_statistics(
                events, args.windows, sensor_size=sensor_size, frame_size=args.frame_size
            )
            rows += [dict(r, dataset=label) for r in stats]
            step(label)
    rows = with_paper(rows)
    common.print_table(
        rows,
        [
            "dataset",
            "window_ms",
            "mean_events",
            "mean_active_pixels",
            "paper_qcr_events",
            "paper_qcr_active",
            "paper_brisbane_events",
            "paper_brisbane_active",
        ],
    )
    paths = common.write_table(rows, out, NAME)
    md = out / f"{NAME}.md"
    paper = [
        {"dataset": f"paper {ds}", "window_ms": w, "mean_events": ev, "mean_active_pixels": act}
        for ds in ("qcr", "brisbane")
        for w, (ev, act) in PAPER_EVENT_STATISTICS[ds].items()
    ]
    with atomic_path(md) as tmp, open(tmp, "w") as f:
        f.write(event_statistics_markdown(rows))
        f.write("\nThe paper (QCR-Event-VPR, Brisbane-Event-VPR):\n\n")
        f.write(event_statistics_markdown(paper))
    png = out / f"{NAME}.png"
    plot_event_statistics(rows, path=png, title="Mean events and active pixels per window")
    paths += [md, png]
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
