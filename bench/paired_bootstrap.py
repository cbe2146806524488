"""Is one KEPT run better than another on the same test clips, or is the difference within the noise?

    .venv/bin/python bench/paired_bootstrap.py STORE/evaluate/KEY_A STORE/evaluate/KEY_B [--protocol uniad_noavg]

Reads both evaluate artifacts' per_sample.parquet, takes KEPT's per-clip L2 (the mean over the protocol's steps,
valid steps only) on the clips both scored, and reports the mean difference B - A with two 95 % intervals:
resampling clips (10,000 draws), and resampling scenes (the clips of a scene share its roads and traffic, so
they are not independent: the honest interval when the test set has few scenes). Seeded: the same files give
the same figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

DRAWS = 10_000


def per_clip_l2(evaluate_dir: Path, protocol: str) -> pd.Series:
    scores = pd.read_parquet(evaluate_dir / "per_sample.parquet")
    kept = scores[(scores.method == "KEPT") & (scores.protocol == protocol) & scores.valid]
    return kept.groupby("clip_id").l2.mean()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("a", type=Path, help="evaluate artifact A (the reference)")
    ap.add_argument("b", type=Path, help="evaluate artifact B")
    ap.add_argument("--protocol", default="uniad_noavg")
    args = ap.parse_args()
    both = pd.concat([per_clip_l2(args.a, args.protocol).rename("a"),
                      per_clip_l2(args.b, args.protocol).rename("b")], axis=1).dropna()
    diff = (both.b - both.a).to_numpy()
    scenes = both.index.str.split("/").str[0].to_numpy()
    rng = np.random.default_rng(0)
    by_clip = [rng.choice(diff, len(diff)).mean() for _ in range(DRAWS)]
    names = np.unique(scenes)
    sums = np.array([diff[scenes == s].sum() for s in names])
    counts = np.array([(scenes == s).sum() for s in names])
    by_scene = []
    for _ in range(DRAWS):
        pick = rng.integers(0, len(names), len(names))
        by_scene.append(sums[pick].sum() / counts[pick].sum())
    print(f"{len(both)} clips in {len(names)} scenes scored by both; KEPT per-clip L2 ({args.protocol}, mean over steps):")
    print(f"  A {both.a.mean():.3f} m, B {both.b.mean():.3f} m; B - A = {diff.mean():.3f} m")
    print(f"  95 % interval, clips resampled:  [{np.percentile(by_clip, 2.5):.3f}, {np.percentile(by_clip, 97.5):.3f}]")
    print(f"  95 % interval, scenes resampled: [{np.percentile(by_scene, 2.5):.3f}, {np.percentile(by_scene, 97.5):.3f}]")
    print(f"  A better on {(diff > 0).sum()} of {len(diff)} clips, in {(sums > 0).sum()} of {len(names)} scenes")


if __name__ == "__main__":
    main()
