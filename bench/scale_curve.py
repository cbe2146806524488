"""The rehearsal's cost curve: each stage's seconds against its clips at every size bench/scale.py ran.

    python bench/scale_curve.py            # reads bench/out/scale_<N>.json, writes bench/out/scale_curve.json
                                           # and docs/images/scale_curve.png (log-log, one line per stage)

The growth exponent of a stage is the slope of log(seconds) on log(clips) by least squares over the sizes
(numpy.polyfit, degree 1), and, beside it, the slope between the two largest sizes (fixed costs matter least
there: what the next size up will cost), where clips = every clip of the world (the sum of the clips stage's subsets):
1 is linear, below 1 sublinear (fixed costs dominate), above 1 superlinear. Stages whose work the scale config
caps (encoder training, pretrain, Stage A / B / C optimizer steps) are marked: their exponent measures only
the uncapped part (sample building, embedding, validation). Store operations (plan, cached rerun, verify,
lineage, gc) get the same fit on their process wall time.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
PLOT = REPO / "docs" / "images" / "scale_curve.png"
CAPPED = {"encoder", "pretrain", "stage_a", "stage_b", "stage_c"}  # training steps capped in configs/scale.yaml
# "stage_a samples" ...: the stage's data_s (building, checking and writing its samples at the paper's counts)
FIXED_SIZE = {"backbone", "pretrain"}  # built from the config alone: no dataset input


def world_clips(store: Path) -> int:
    """Every clip of the world: ``clips_total`` of the clips artifact's summary (all subsets)."""
    totals = [json.loads(m.read_text()).get("summary", {}).get("clips_total")
              for m in sorted((store / "clips").glob("*/manifest.json"))]
    totals = [t for t in totals if isinstance(t, int)]
    if len(totals) != 1:
        raise SystemExit(f"{store}: expected one clips artifact with clips_total, found {len(totals)}")
    return totals[0]


def load_points() -> list[dict]:
    points = []
    for path in sorted(OUT.glob("scale_*.json")):
        if not path.stem.split("_")[1].isdigit() or path.stem.count("_") != 1:
            continue
        run = json.loads(path.read_text())
        if "failed" in run or "stages" not in run:
            continue
        store = Path(run["store"])
        clips = run.get("clips") or world_clips(store)
        seconds = {r["stage"]: r["stage_s"] for r in run["stages"] if r.get("stage_s") is not None}
        for stage in ("stage_a", "stage_b", "stage_c"):  # sample building at the paper's counts, apart from the capped steps
            summaries = [json.loads(m.read_text()).get("summary", {}) for m in sorted((store / stage).glob("*/manifest.json"))]
            if len(summaries) == 1 and "data_s" in summaries[0]:
                seconds[f"{stage} samples"] = summaries[0]["data_s"]
        seconds.update({f"kept {op}": o["wall_s"] for op, o in run.get("store_ops", {}).items()})
        rss = {r["stage"]: r["peak_rss_mib"] for r in run["stages"]}
        rss.update({f"kept {op}": o["peak_rss_mib"] for op, o in run.get("store_ops", {}).items()})
        points.append({"scenes": run["scenes"], "clips": clips, "seconds": seconds, "rss_mib": rss,
                       "wall_s": run.get("rehearsal_wall_s"), "store": run.get("store_size"),
                       "world": run.get("world", {}), "started": run.get("started"), "commit": run.get("commit"),
                       "load": [r.get("load_1m") for r in run["stages"]]})
    return sorted(points, key=lambda p: p["clips"])


def fit(points: list[dict]) -> dict[str, dict]:
    names = sorted({n for p in points for n in p["seconds"]}, key=lambda n: (n.startswith("kept "), n))
    out = {}
    for name in names:
        xs = [p["clips"] for p in points if name in p["seconds"] and p["seconds"][name] > 0]
        ys = [p["seconds"][name] for p in points if name in p["seconds"] and p["seconds"][name] > 0]
        slope = float(np.polyfit(np.log(xs), np.log(ys), 1)[0]) if len(xs) >= 2 else None
        # the slope between the two largest sizes: what the next size up will cost, fixed costs mostly gone
        top = (float(np.log(ys[-1] / ys[-2]) / np.log(xs[-1] / xs[-2]))) if len(xs) >= 2 else None
        out[name] = {"clips": xs, "seconds": ys, "exponent": None if slope is None else round(slope, 3),
                     "top_exponent": None if top is None else round(top, 3),
                     "capped": name in CAPPED, "fixed_size": name in FIXED_SIZE}
    return out


def markdown(points: list[dict], curves: dict[str, dict]) -> str:
    """The table docs/scale.md quotes: per stage, seconds and peak RSS at every size, and the exponent."""
    head = " | ".join(f"{p['scenes']} scenes ({p['clips']:,} clips): s / peak GiB" for p in points)
    lines = [f"| stage | {head} | exponent (all sizes) | exponent (two largest) |",
             "| --- |" + " --- |" * (len(points) + 2)]
    for name, c in curves.items():
        cells = []
        for p in points:
            sec, rss = p["seconds"].get(name), p["rss_mib"].get(name)
            cells.append("-" if sec is None else f"{sec:.2f} / {rss / 1024:.2f}" if rss is not None else f"{sec:.2f}")
        note = " (steps capped)" if c["capped"] else " (no dataset input)" if c["fixed_size"] else ""
        lines.append(f"| {name}{note} | " + " | ".join(cells) + f" | {c['exponent']} | {c['top_exponent']} |")
    total = " | ".join(f"{sum(v for k, v in p['seconds'].items() if not k.startswith('kept ') and not k.endswith(' samples')):.0f} s stages, "
                       f"{p['wall_s']:.0f} s wall" for p in points)
    lines.append(f"| **all stages** | {total} | | |")
    return "\n".join(lines)


def plot(curves: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw={"width_ratios": [3, 2]})
    for ax, store_ops in zip(axes, (False, True)):
        names = [n for n, c in curves.items() if n.startswith("kept ") == store_ops and len(c["clips"]) >= 2]
        for i, name in enumerate(names):
            c = curves[name]
            label = f"{name} ({c['exponent']:.2f}{', capped' if c['capped'] else ''})"
            ax.plot(c["clips"], c["seconds"], marker="o", label=label, color=plt.cm.tab20(i % 20),
                    linestyle="--" if c["capped"] else "-")
        xs = sorted({x for c in curves.values() for x in c["clips"]})
        if xs:  # a linear guide through the first point's median
            ax.plot(xs, [xs[0] and x / xs[0] for x in xs], color="0.6", linestyle="--", label="slope 1 (linear)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("clips in the world")
        ax.set_ylabel("seconds" + (" (process wall)" if store_ops else " (stage's own)"))
        ax.set_title("store operations" if store_ops else "stages (exponent in brackets)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    PLOT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(PLOT, dpi=110)


def main() -> None:
    points = load_points()
    if len(points) < 2:
        sys.exit("need bench/out/scale_<N>.json at two sizes or more (python bench/scale.py --scenes N)")
    curves = fit(points)
    (OUT / "scale_curve.json").write_text(json.dumps({"points": [{k: p[k] for k in ("scenes", "clips")} for p in points],
                                                      "curves": curves}, indent=1))
    plot(curves)
    (OUT / "scale_table.md").write_text(markdown(points, curves) + "\n")
    for name, c in curves.items():
        print(f"{name:22s} exponent {c['exponent']} (two largest {c['top_exponent']}){'  (capped)' if c['capped'] else ''}  "
              + "  ".join(f"{x}:{y:.1f}s" for x, y in zip(c["clips"], c["seconds"])))
    print(f"-> {OUT / 'scale_curve.json'}, {OUT / 'scale_table.md'}, {PLOT}")


if __name__ == "__main__":
    main()
