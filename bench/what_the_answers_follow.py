"""What a planner's answers follow: the truth, the t0 speed in its prompt, or the futures of its references?

    .venv/bin/python bench/what_the_answers_follow.py STORE/predict/KEY [STORE/predict/KEY ...] [--probe N]

For each predict artifact, on its parsed answers: the L2 to the truth per step, and the forward position at
3 s (x, the coordinate that carries the speed) set against three things the answer could be following:

- the truth (``fut_x`` at 3 s);
- the t0-speed extrapolation ``speed_mps * 3`` (what a planner that reads "Current speed" and nothing else
  would write);
- the mean x at 3 s of the clip's retrieved references (``exemplar_ids``, their futures from the clips
  artifact's ``kb.parquet``; these futures are in the prompt, as the references' answers).

For each: the Pearson correlation, the least-squares slope of the answer on it (1 = follows it one for one,
0 = ignores it), both again within scenes (each scene's mean taken out of both: on a test set of a few scenes
most of the speed's spread is between scenes, so a correlation over clips can be a few scenes' levels), and the
mean absolute difference. A planner that reads its inputs correlates with the truth and
the speed; one that copies its references has a slope near 1 on their mean and none on the speed. The clips
artifact is the predict artifact's parent named in its manifest (same store). Nothing is written.

``--probe N`` also asks the model itself (the predict artifact's Stage C model, its vlm and predict config,
its references): for each of the first N clips it scales the clip's whole past motion (past positions, past
speeds and the t0 speed) by 0.5, 1 and 1.5 and generates again. A planner that reads its prompt's numbers
writes a longer x at 3 s for a faster past; the exemplars and images stay the clip's own. This loads the model
and generates 3N answers (minutes on a CPU).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

STEPS_S = np.arange(1, 7) * 0.5  # the contract's 6 future steps, 0.5 ... 3.0 s


def _stack(column: pd.Series) -> np.ndarray:
    return np.stack(column.to_numpy()).astype(float)  # (N, 6)


def _within_scenes(values: np.ndarray, scenes: np.ndarray) -> np.ndarray:
    """``values`` minus the mean of their scene: what is left once each scene's level is taken out."""
    out = values.astype(float).copy()
    for scene in np.unique(scenes):
        out[scenes == scene] -= values[scenes == scene].mean()
    return out


def fit(answer: np.ndarray, other: np.ndarray, scenes: np.ndarray) -> dict[str, float] | None:
    """How ``answer`` (N,) follows ``other`` (N,): Pearson correlation and least-squares slope over the clips,
    both again within scenes (``scenes`` (N,): most of the speed's spread lies between the few scenes of a test
    set, so the first pair alone can be a few scenes' levels), and the mean absolute difference. None when
    fewer than 3 clips have a finite ``other`` (a planner without references has no references' mean)."""
    ok = np.isfinite(other)
    if ok.sum() < 3:
        return None
    a, o, sc = answer[ok], other[ok], scenes[ok]
    wa, wo = _within_scenes(a, sc), _within_scenes(o, sc)
    spread = wo.std() > 0 and wa.std() > 0
    return {"corr": float(np.corrcoef(a, o)[0, 1]), "slope": float(np.polyfit(o, a, 1)[0]),
            "corr_within": float(np.corrcoef(wa, wo)[0, 1]) if spread else float("nan"),
            "slope_within": float(np.polyfit(wo, wa, 1)[0]) if wo.std() > 0 else float("nan"),
            "mean_abs_diff": float(np.abs(a - o).mean())}


def _predict_and_clips(predict_dir: Path):
    """The predict artifact at ``predict_dir`` (STORE/predict/KEY) and the clips artifact it read, as the store's
    views (a missing manifest is refused by name)."""
    from kept_lib.engine.store import ArtifactStore

    store = ArtifactStore(predict_dir.parents[1])
    predict = store.view("predict", predict_dir.name)
    return store, predict, store.view("clips", predict.manifest["parents"]["clips"])


def follow(predict_dir: Path) -> dict:
    """The figures of one predict artifact (the module docstring): its L2 per step and, for the x at 3 s, a
    ``fit`` against each of ``truth``, ``speed`` and ``references``."""
    _, predict, clips = _predict_and_clips(predict_dir)
    manifest, clips_dir = predict.manifest, clips.path
    subset = manifest["summary"]["subset"]
    truth = pd.read_parquet(clips_dir / f"{subset}.parquet").set_index("clip_id")
    kb = pd.read_parquet(clips_dir / "kb.parquet", columns=["clip_id", "fut_x"]).set_index("clip_id")
    pred = pd.read_parquet(predict_dir / "predictions.parquet")
    parsed = pred[pred.parsed & ~pred.fallback_used]
    rows = truth.loc[parsed.clip_id]
    x, y = _stack(parsed.pred_x), _stack(parsed.pred_y)  # (N, 6) each
    true_x, true_y = _stack(rows.fut_x), _stack(rows.fut_y)
    valid = _stack(rows.fut_valid) > 0  # (N, 6): a step past the scene's end has no truth
    l2 = np.nanmean(np.where(valid, np.hypot(x - true_x, y - true_y), np.nan), axis=0)  # (6,) over valid steps
    speed_x = rows.speed_mps.to_numpy() * STEPS_S[-1]  # (N,)
    refs_x = np.array([np.mean([kb.fut_x.loc[e][-1] for e in ids]) if ids is not None and len(ids) else np.nan
                       for ids in parsed.exemplar_ids])  # (N,)
    at_3s = valid[:, -1]  # the clips whose 3 s step has a truth
    scenes = rows.scene_name.to_numpy()[at_3s]
    answer_3s = x[at_3s, -1]
    return {"key": manifest["key"], "subset": subset, "top_k": manifest["config"]["predict"]["top_k"],
            "model": manifest["parents"].get("stage_c", "?"), "n_parsed": len(parsed), "n": len(pred),
            "l2": l2, "n_at_3s": int(at_3s.sum()), "n_scenes": len(np.unique(scenes)),
            "answer_mean_3s": float(answer_3s.mean()), "truth_mean_3s": float(true_x[at_3s, -1].mean()),
            "distinct_3s": len(np.unique(answer_3s)),
            "truth": fit(answer_3s, true_x[at_3s, -1], scenes), "speed": fit(answer_3s, speed_x[at_3s], scenes),
            "references": fit(answer_3s, refs_x[at_3s], scenes)}


def _fit_text(f: dict[str, float] | None) -> str:
    if f is None:
        return "n/a (fewer than 3 clips)"
    return (f"corr {f['corr']:+.2f}, slope {f['slope']:+.2f}; within scenes corr {f['corr_within']:+.2f}, "
            f"slope {f['slope_within']:+.2f}; mean |diff| {f['mean_abs_diff']:.2f} m")


def print_follow(f: dict) -> None:
    print(f"predict/{f['key'][:12]} ({f['subset']}, top_k {f['top_k']}, model {f['model'][:12]}): "
          f"{f['n_parsed']} of {f['n']} answers parsed without a fallback")
    print("  L2 to the truth per step (m): " + " ".join(f"{v:.2f}" for v in f["l2"]))
    print(f"  x at 3 s: answers' mean {f['answer_mean_3s']:.1f} m, truth's {f['truth_mean_3s']:.1f} m; "
          f"{f['distinct_3s']} distinct answers")
    print(f"  x at 3 s against ({f['n_at_3s']} clips, {f['n_scenes']} scenes):")
    print(f"    the truth:              {_fit_text(f['truth'])}")
    print(f"    speed_mps x 3 s:        {_fit_text(f['speed'])}")
    print(f"    the references' mean:   {_fit_text(f['references'])}")


PROBE_SCALES = (0.5, 1.0, 1.5)
SCALED_COLUMNS = ("hist_x", "hist_y", "hist_speed", "speed_mps", "speed_kmh")  # the past motion and the t0 speed


def probe(predict_dir: Path, n_clips: int) -> None:
    """Regenerate the first ``n_clips`` answers with the past motion scaled by each of ``PROBE_SCALES``."""
    from kept_lib.dataset import get_dataroot
    from kept_lib.vlm.config import PredictConfig, VLMConfig
    from kept_lib.vlm.predict import predict_rows

    store, predict, clips = _predict_and_clips(predict_dir)
    parents, config, clips_dir = predict.manifest["parents"], predict.manifest["config"], clips.path
    cfg = PredictConfig(**config["predict"])
    vlm = VLMConfig(**config["vlm"])
    truth = pd.read_parquet(clips_dir / f"{cfg.subset}.parquet").set_index("clip_id", drop=False)
    kb = pd.read_parquet(clips_dir / "kb.parquet").set_index("clip_id", drop=False)
    answered = pd.read_parquet(predict_dir / "predictions.parquet").head(n_clips)
    rows, exemplars = [], []
    for clip_id, ids in zip(answered.clip_id, answered.exemplar_ids):
        for scale in PROBE_SCALES:
            row = truth.loc[clip_id].to_dict()
            row.update({c: np.asarray(row[c], dtype=float) * scale if np.ndim(row[c]) else float(row[c]) * scale
                        for c in SCALED_COLUMNS})
            rows.append(row)
            exemplars.append([kb.loc[e].to_dict() for e in (ids if ids is not None else [])])
    dataroot, _ = get_dataroot(store.view("dataset", parents["dataset"]))
    model_dir = store.view("stage_c", parents["stage_c"]).file("model")
    answers, *_ = predict_rows(model_dir, dataroot, vlm, cfg, rows, exemplars)
    print(f"  probe: x at 3 s (m) with the past motion scaled by {' / '.join(map(str, PROBE_SCALES))} "
          f"(the t0 speed x 3 s in brackets)")
    for i in range(0, len(rows), len(PROBE_SCALES)):
        cells = [f"{a.pred_x[-1]:.1f} [{r['speed_mps'] * STEPS_S[-1]:.1f}]" if a.pred_x else "failed"
                 for r, a in zip(rows[i:i + len(PROBE_SCALES)], answers[i:i + len(PROBE_SCALES)])]
        stored = answered.pred_x.iloc[i // len(PROBE_SCALES)]
        stored_text = f"{stored[-1]:.1f}" if stored is not None else "failed"
        print(f"    {rows[i]['clip_id']}: " + " / ".join(cells) + f"; truth {rows[i]['fut_x'][-1]:.1f}; "
              f"the stored answer {stored_text} (scale 1 regenerates it, up to batch composition)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("predict", type=Path, nargs="+", help="predict artifact folders (STORE/predict/KEY)")
    ap.add_argument("--probe", type=int, default=0, metavar="N",
                    help="also regenerate the first N clips with their past motion scaled (loads the model)")
    args = ap.parse_args(argv)
    for predict_dir in args.predict:
        print_follow(follow(predict_dir))
        if args.probe:
            probe(predict_dir, args.probe)


if __name__ == "__main__":
    main()
