"""Does the TFSF embedding retrieve clips whose future resembles the query's? (issue 5, quality measure)

For every query clip (val and test subsets) the future ADE (mean over the 6 steps of the L2 distance between
its future and a kb clip's future, metres) of: the nearest kb clip by the trained encoder's embedding, the
nearest by the untrained encoder (the same config at its initialisation: the training seed's when training
here, else --untrained-seed), a random kb clip (exact expectation over the kb), and the oracle kb clip
nearest by future. Lower is better; the trained encoder must beat random and untrained clearly.

Run on a pipeline artifact store (the newest encoder artifact, or one named by --encoder):
    .venv/bin/python bench/encoder_quality.py --store artifacts
    .venv/bin/python bench/encoder_quality.py --store artifacts --encoder encoder/3fa2
Or standalone on files:
    .venv/bin/python bench/encoder_quality.py --encoder-dir ENC --clips-dir CLIPS --dataroot ROOT
(CLIPS holds kb.parquet and val.parquet / test.parquet with clip_id, front_paths, fut_x, fut_y.)
Train first (the ``encoder`` stage's work with the default EncoderTrainConfig, or --config JSON overrides, on
CLIPS/encoder.parquet + val.parquet; wall and CPU seconds and the load average are printed), one encoder per
seed (ENC/seed_<s>), then measure each and the mean over seeds; --per-epoch also scores every epoch's model
on the kb (val and test queries; printed next to the training curves, never used for selection):
    .venv/bin/python bench/encoder_quality.py --train --seeds 0,1,2 --encoder-dir ENC --clips-dir CLIPS \\
        --dataroot ROOT --per-epoch
With several seeds the summary also gives, per subset, the paired change of the trained encoder's error
against its own initialisation and against a random kb clip (mean over seeds, 95 % t interval, least
favourable seed, wins); --per-scene adds each query scene's errors (a few scenes decide a split's mean).
Measure encoders trained earlier, without training: --seeds 0,1,2 --encoder-dir ENC (ENC/seed_<s> each).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kept_lib.video_encoder.artifact import load_encoder, read_model_config  # noqa: E402
from kept_lib.video_encoder.embed import embed_clips_with  # noqa: E402
from kept_lib.video_encoder.model import _create_tfsf  # noqa: E402
from kept_lib.video_encoder.quality import futures, paired_gain, retrieval_errors  # noqa: E402
from kept_lib.video_encoder.validation import RetrievalProbe  # noqa: E402


def _from_store(store_root: Path, address: str | None) -> tuple[Path, Path, Path]:
    from kept_lib.dataset import get_dataroot
    from kept_lib.engine.store import ArtifactStore

    store = ArtifactStore(store_root)
    if address:
        enc = store.resolve(address if "/" in address else f"encoder/{address}")
    else:
        manifests = [m for m in store.iter_manifests() if m["stage"] == "encoder"]
        if not manifests:
            raise SystemExit(f"no encoder artifact in {store_root}")
        newest = max(manifests, key=lambda m: str(m.get("created", "")))
        enc = store.view("encoder", newest["key"])
    parents = enc.manifest.get("parents", {})
    clips = store.view("clips", parents["clips"])
    dataroot, _ = get_dataroot(store.view("dataset", parents["dataset"]))
    return enc.path, clips.path, dataroot


def _load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def _train(enc_dir: Path, clips_dir: Path, dataroot: Path, overrides: dict, subsets: list[str],
           per_epoch: bool) -> dict:
    """Train with EncoderTrainConfig(**overrides) as the encoder stage does and save to ``enc_dir``."""
    from kept_lib.video_encoder.config import EncoderTrainConfig
    from kept_lib.video_encoder.artifact import save_encoder
    from kept_lib.video_encoder.splits import split_train_val
    from kept_lib.video_encoder.train import train_encoder

    cfg = EncoderTrainConfig.model_validate(overrides)
    train, val = split_train_val(pd.read_parquet(clips_dir / "encoder.parquet"),
                                 pd.read_parquet(clips_dir / "val.parquet"), cfg)
    kb_epoch: dict[int, dict[str, float]] = {}
    hook = None
    if per_epoch:  # nearest-kb future ADE of each epoch's model (k = 1, as in the final table)
        kb = pd.read_parquet(clips_dir / "kb.parquet")
        probes = {s: RetrievalProbe(pd.read_parquet(clips_dir / f"{s}.parquet"), kb, dataroot, cfg.model.image_size)
                  for s in subsets if (clips_dir / f"{s}.parquet").is_file()}

        def hook(epoch, model):
            kb_epoch[epoch] = {f"{s}_kb_nn": p(model)["val_retrieval_ade"] for s, p in probes.items()}

    retrieval_db = pd.read_parquet(clips_dir / "kb.parquet") if cfg.retrieval_database == "kb" else None
    load0 = _load()
    cpu, wall = time.process_time(), time.monotonic()
    result = train_encoder(cfg, train, val, dataroot, retrieval_db=retrieval_db, on_epoch_end=hook)
    cpu, wall = time.process_time() - cpu, time.monotonic() - wall
    save_encoder(result.model, enc_dir)
    curves = result.curves.drop(columns=["lr_encoder"])
    if kb_epoch:
        curves = curves.join(pd.DataFrame.from_dict(kb_epoch, orient="index"), on="epoch")
    text = curves.to_string(index=False, float_format=lambda v: f"{v:.3f}")
    print(f"seed {cfg.seed}: trained {result.train_clips} clips ({result.val_clips} val) in {wall:.1f} s wall, "
          f"{cpu:.1f} s CPU (probe time included; {load0} before, {_load()} after); best epoch "
          f"{result.best_epoch} by {cfg.select_by}\n{text}", flush=True)
    return {"seed": cfg.seed, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "best_epoch": result.best_epoch,
            "curves": json.loads(curves.to_json(orient="records"))}


ERROR_COLUMNS = ["trained_nn", "untrained_nn", "random_kb", "oracle"]  # metres, per query and their means


def _measure(enc_dir: Path, clips_dir: Path, dataroot: Path, subsets: list[str], untrained_seed: int,
             batch_size: int) -> tuple[list[dict], list[pd.DataFrame]]:
    """Mean errors per subset (one row each) and the per-query errors (one frame per subset)."""
    trained = load_encoder(enc_dir)
    untrained = _create_tfsf(read_model_config(enc_dir), seed=untrained_seed).eval()
    kb = pd.read_parquet(clips_dir / "kb.parquet")
    kb_fut = futures(kb["fut_x"], kb["fut_y"])
    kb_emb = {name: embed_clips_with(m, kb, dataroot, batch_size) for name, m in
              (("trained", trained), ("untrained", untrained))}
    rows, per_query = [], []
    for subset in subsets:
        path = clips_dir / f"{subset}.parquet"
        if not path.is_file():
            print(f"(no {path.name}; skipped)")
            continue
        q = pd.read_parquet(path)
        if len(q) == 0:
            continue
        q_fut = futures(q["fut_x"], q["fut_y"])
        err = {name: retrieval_errors(embed_clips_with(m, q, dataroot, batch_size), q_fut, kb_emb[name], kb_fut)
               for name, m in (("trained", trained), ("untrained", untrained))}
        frame = pd.DataFrame({
            "subset": subset, "scene": q["scene_name"].to_numpy() if "scene_name" in q else "?",
            "speed": q["speed_mps"].to_numpy() if "speed_mps" in q else float("nan"),
            "trained_nn": err["trained"]["nearest"], "untrained_nn": err["untrained"]["nearest"],
            "random_kb": err["trained"]["random"], "oracle": err["trained"]["oracle"]})
        if "scene_name" in kb:
            kb_scene = kb["scene_name"].to_numpy()
            frame["trained_kb_scene"] = kb_scene[err["trained"]["nearest_index"]]
            frame["untrained_kb_scene"] = kb_scene[err["untrained"]["nearest_index"]]
        rows.append({"subset": subset, "queries": len(q), "kb": len(kb),
                     **{col: float(frame[col].mean()) for col in ERROR_COLUMNS}})
        per_query.append(frame)
    return rows, per_query


def _per_scene(per_query: pd.DataFrame) -> pd.DataFrame:
    """Per query scene (pooled over the seeds): mean errors, ego speed and the kb scene retrieved most often."""
    agg = {"clips": ("trained_nn", "size"), "seeds": ("seed", "nunique"), "speed": ("speed", "mean"),
           **{col: (col, "mean") for col in ERROR_COLUMNS}}
    for col in ("trained_kb_scene", "untrained_kb_scene"):
        if col in per_query:
            agg[col.replace("_scene", "_top")] = (col, lambda x: x.value_counts().index[0])
    scenes = per_query.groupby(["subset", "scene"], sort=False).agg(**agg).reset_index()
    scenes["clips"] //= scenes["seeds"]
    return scenes


def _paired(table: pd.DataFrame) -> pd.DataFrame:
    """Per subset over the seeds: trained vs its own untrained initialisation and vs a random kb clip."""
    rows = []
    for subset, g in table.groupby("subset", sort=False):
        for against in ("untrained_nn", "random_kb"):
            rows.append({"subset": subset, "against": against.removesuffix("_nn").removesuffix("_kb"),
                         **paired_gain(g["trained_nn"].to_numpy(), g[against].to_numpy())})
    return pd.DataFrame(rows)


def _with_gains(table: pd.DataFrame) -> pd.DataFrame:
    table = table.copy()
    table["vs_untrained_%"] = 100.0 * (table["trained_nn"] / table["untrained_nn"] - 1.0)
    table["vs_random_%"] = 100.0 * (table["trained_nn"] / table["random_kb"] - 1.0)
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="artifact store root")
    ap.add_argument("--encoder", help="encoder artifact address in the store (stage/key prefix); default newest")
    ap.add_argument("--encoder-dir", type=Path)
    ap.add_argument("--clips-dir", type=Path)
    ap.add_argument("--dataroot", type=Path)
    ap.add_argument("--subsets", default="val,test", help="query subsets (comma-separated)")
    ap.add_argument("--untrained-seed", type=int, default=0,
                    help="init seed of the untrained encoder when not training here (with --train: each seed's)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--train", action="store_true", help="train into --encoder-dir first (standalone mode only)")
    ap.add_argument("--config", default="{}", help="JSON overrides of EncoderTrainConfig for --train")
    ap.add_argument("--seeds", help="comma-separated seeds, one encoder each in ENC/seed_<s>, trained here with "
                                    "--train, else measured as found (default: the config's seed, ENC itself)")
    ap.add_argument("--per-epoch", action="store_true", help="with --train: score every epoch on the kb too")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core box)")
    ap.add_argument("--per-scene", action="store_true",
                    help="also print each query scene's mean errors (a few scenes decide a split's mean)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    if args.store:
        enc_dir, clips_dir, dataroot = _from_store(args.store, args.encoder)
    elif args.encoder_dir and args.clips_dir and args.dataroot:
        enc_dir, clips_dir, dataroot = args.encoder_dir, args.clips_dir, args.dataroot
    else:
        raise SystemExit("give --store, or --encoder-dir, --clips-dir and --dataroot")
    subsets = args.subsets.split(",")
    overrides = json.loads(args.config)
    if args.seeds and args.store:
        raise SystemExit("--seeds needs --encoder-dir (ENC/seed_<s> per seed)")
    runs = ([(int(s), enc_dir / f"seed_{int(s)}") for s in args.seeds.split(",")] if args.seeds else
            [(int(overrides.get("seed", 0)) if args.train else args.untrained_seed, enc_dir)])

    if args.seeds and not args.train:
        missing = [str(d) for _, d in runs if not (d / "encoder_config.json").is_file()]
        if missing:
            raise SystemExit(f"no trained encoder in {', '.join(missing)} (train with --train, or give other seeds)")
    rows, trainings, per_query = [], [], []
    for seed, run_dir in runs:
        if args.train:
            if args.store:
                raise SystemExit("--train needs --encoder-dir, --clips-dir and --dataroot")
            trainings.append(_train(run_dir, clips_dir, dataroot, {**overrides, "seed": seed}, subsets,
                                    args.per_epoch))
        t0 = time.monotonic()
        seed_rows, seed_queries = _measure(run_dir, clips_dir, dataroot, subsets, seed, args.batch_size)
        rows += [{"seed": seed, **row} for row in seed_rows]
        per_query += [frame.assign(seed=seed) for frame in seed_queries]
        print(f"measured {run_dir} in {time.monotonic() - t0:.0f} s", flush=True)
    table = _with_gains(pd.DataFrame(rows))
    paired = _paired(table) if len(runs) > 1 else None
    if len(runs) > 1:
        mean = table.groupby("subset", sort=False)[["queries", "kb", *ERROR_COLUMNS]].mean().reset_index()
        table = pd.concat([table, _with_gains(mean.assign(seed="mean"))], ignore_index=True)
    print(f"clips {clips_dir}\nconfig overrides {json.dumps(overrides)}\nmean future ADE (m) of the retrieved kb "
          f"clip, lower is better; {_load()}")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if paired is not None:
        print("paired over seeds, % change of the trained encoder's error (negative = better; 95 % t interval; "
              "p of the t-test against no change; worst = least favourable seed; wins = seeds where it is lower):")
        print(paired.to_string(index=False, float_format=lambda v: f"{v:.1f}",
                               formatters={"p_value": lambda v: f"{v:.1e}"}))
    scenes = None
    if args.per_scene and per_query:
        scenes = _per_scene(pd.concat(per_query, ignore_index=True))
        print("per query scene (all seeds pooled):")
        print(scenes.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    if trainings:
        print("training wall s: " + ", ".join(f"seed {t['seed']} {t['wall_s']} ({t['cpu_s']} CPU)"
                                              for t in trainings))
    if args.json:
        out = {"overrides": overrides, "table": json.loads(table.to_json(orient="records")), "trainings": trainings}
        if paired is not None:
            out["paired"] = json.loads(paired.to_json(orient="records"))
        if scenes is not None:
            out["per_scene"] = json.loads(scenes.to_json(orient="records"))
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
