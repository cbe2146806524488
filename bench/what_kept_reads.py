"""Does KEPT's answer follow its own inputs or its exemplars? (issue 17's lever diagnostic, docs/finetune.md)

    .venv/bin/python bench/what_kept_reads.py --store artifacts --predict <key prefix> [--subset val]

For each horizon it prints the correlation of KEPT's forward coordinate x with the truth, with constant
velocity from the clip's current speed (`speed_mps x t`, a number the prompt shows) and with the mean of
the futures of the exemplars its prompt showed (the predictions' `exemplar_ids`, looked up in the clips
artifact's `kb.parquet`: the prompt's other numeric source), the least-squares weights
of the prediction on those two sources, and the mean |error| of each; then how many answers go backwards
somewhere and how rough the answers are (mean |second difference| of x over the six horizons). A low L2
with correlations near 0 is a model that emits typical trajectories without reading its inputs.

The predict artifact names the clips artifact it read (its manifest's parents), so only its
key is needed. Failed answers (no parsed trajectory) are left out and counted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.engine.store import ArtifactStore, StoreError
from kept_lib.dataset.constants import FUTURE_TIMES_S

HORIZONS_S = np.asarray(FUTURE_TIMES_S)  # (6,) the contract's horizons, s


def _parent(store: ArtifactStore, manifest: dict, stage: str) -> Path:
    if stage not in manifest["parents"]:
        raise SystemExit(f"the predict manifest names no {stage} parent")
    return store.view(stage, manifest["parents"][stage]).path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=Path("artifacts"))
    ap.add_argument("--predict", required=True, help="the predict artifact's key (or a unique prefix)")
    ap.add_argument("--subset", default=None, help="the clips subset it predicted (default: from its config)")
    args = ap.parse_args()

    store = ArtifactStore(args.store)
    try:
        predict = store.resolve(f"predict/{args.predict}")
    except StoreError as e:
        print(f"what_kept_reads: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    pred_dir, manifest = predict.path, predict.manifest
    subset = args.subset or manifest["config"]["predict"]["subset"]
    pred = pd.read_parquet(pred_dir / "predictions.parquet")
    failed = int((~pred.parsed).sum())
    pred = pred[pred.parsed]
    clips_dir = _parent(store, manifest, "clips")
    clips = pd.read_parquet(clips_dir / f"{subset}.parquet").set_index("clip_id")
    kb_fut_x = pd.read_parquet(clips_dir / "kb.parquet", columns=["clip_id", "fut_x"]).set_index("clip_id").fut_x
    if any(len(ids) == 0 for ids in pred.exemplar_ids):
        raise SystemExit("what_kept_reads: some answers were given with no exemplar (top_k 0): nothing to compare")

    c = clips.loc[pred.clip_id]
    kept_x = np.stack(pred.pred_x.values)  # (N, 6)
    truth_x = np.stack(c.fut_x.values)  # (N, 6)
    cv_x = c.speed_mps.to_numpy()[:, None] * HORIZONS_S  # (N, 6)
    # the exemplars each prompt showed, in its order (a neighbour with a non-finite future was skipped there)
    exemplar_x = np.stack([np.stack(kb_fut_x.loc[list(ids)].to_numpy()).mean(0) for ids in pred.exemplar_ids])  # (N, 6)

    print(f"{pred_dir}: {len(pred)} parsed answers of {subset} ({failed} failed, left out)")
    print("horizon | corr with truth / const. velocity / exemplar mean | weight on cv / exemplars | mean |error| of x: kept / cv / exemplars")
    for h, t in enumerate(HORIZONS_S):
        corr = [np.corrcoef(kept_x[:, h], src[:, h])[0, 1] for src in (truth_x, cv_x, exemplar_x)]
        design = np.stack([cv_x[:, h], exemplar_x[:, h], np.ones(len(kept_x))], 1)  # (N, 3)
        weight = np.linalg.lstsq(design, kept_x[:, h], rcond=None)[0]
        err = [np.abs(src[:, h] - truth_x[:, h]).mean() for src in (kept_x, cv_x, exemplar_x)]
        print(f"{t:.1f} s | {corr[0]:.2f} / {corr[1]:.2f} / {corr[2]:.2f} | {weight[0]:.2f} / {weight[1]:.2f} | "
              f"{err[0]:.2f} / {err[1]:.2f} / {err[2]:.2f}")

    def steps(x):  # (N, 6) positions -> (N, 6) displacement per half second, from t0's origin
        return np.diff(np.concatenate([np.zeros((len(x), 1)), x], 1), axis=1)

    kept_steps = steps(kept_x)
    backwards = int((kept_steps < -0.05).any(1).sum())
    rough = np.abs(np.diff(kept_steps, axis=1)).mean()
    rough_truth = np.abs(np.diff(steps(truth_x), axis=1)).mean()
    print(f"answers going backwards somewhere (an x step < -0.05 m): {backwards} of {len(kept_x)}")
    print(f"mean |second difference| of x: kept {rough:.2f} m, truth {rough_truth:.2f} m")
    print(f"x at 3 s: kept mean {kept_x[:, 5].mean():.1f} std {kept_x[:, 5].std():.2f}; "
          f"truth mean {truth_x[:, 5].mean():.1f} std {truth_x[:, 5].std():.2f}")


if __name__ == "__main__":
    main()
