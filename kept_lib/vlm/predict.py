"""Stage ``predict``: retrieval-augmented trajectory generation over one subset's clips (paper §3.5).

For each query clip of ``predict.subset`` the prompt holds its Top-K retrieved exemplars (rows of the
clips artifact's ``kb.parquet``, found by the ids in ``retrieve/<subset>.parquet``; K = 0 allowed), each
with its 7 frames and ground-truth future, then the query's 7 frames and state. Queries are generated in
batches (left padding), greedy by default, with the constrained decoder on by default. Every clip gets a
row in ``predictions.parquet``: a failed parse is never dropped; it is counted by reason and, by config,
left as a failure (pred null) or given the ``constant_velocity_last_displacement`` fallback (``fallback_used``).

Speed: exemplar frames recur across queries (a kb clip is the neighbour of many queries) and consecutive
stride-1 queries share 6 of 7 frames, so decoded images (``ImageCache``), their processed
``pixel_values`` (``PixelCache``) and the vision tower's output (``VisionFeatureCache``, passed to
generate() as ``mm_encoder_outputs``) are cached for the whole stage. ``latency_s`` is the batch's wall time
(scene loading, encoding, generation, parsing) divided by its size: the amortised cost per sample.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.caching import LRUCache
from kept_lib.dataset import get_dataroot
from kept_lib.parallel import map_parallelism, shard_count, shard_slices
from kept_lib.stage_api import StageContext, StageInputError
from kept_lib.vlm.config import PredictConfig, VLMConfig
from kept_lib.vlm.contract import HORIZONS, parse_trajectory
from kept_lib.vlm.exemplars import choose_exemplars
from kept_lib.vlm.prompts import (
    IMAGE_KEY,
    ImageCache,
    PixelCache,
    SceneInputs,
    build_messages,
    collect_images,
    encode_batch,
    scene_from_clip_row,
)

PREDICTIONS_FILE = "predictions.parquet"


def predictions_schema():
    """Explicit pyarrow schema of predictions.parquet (docs/contracts.md, plus ``exemplar_ids``)."""
    import pyarrow as pa

    # Variable-size lists (always 6 values when not null): pyarrow cannot read back null entries of a
    # fixed-size list column from Parquet.
    f64_6 = pa.list_(pa.float64())
    return pa.schema(
        [
            pa.field("clip_id", pa.string(), nullable=False),
            pa.field("raw_text", pa.string(), nullable=False),
            pa.field("parsed", pa.bool_(), nullable=False),
            pa.field("failure_reason", pa.string(), nullable=True),  # null when parsed
            pa.field("pred_x", f64_6, nullable=True),  # m, t0 ego frame; null when failed without fallback
            pa.field("pred_y", f64_6, nullable=True),
            pa.field("pred_speed", f64_6, nullable=True),  # m/s
            pa.field("fallback_used", pa.bool_(), nullable=False),
            pa.field("prompt_tokens", pa.int64(), nullable=False),
            pa.field("generated_tokens", pa.int64(), nullable=False),
            pa.field("latency_s", pa.float64(), nullable=False),  # amortised: batch wall time / batch size
            pa.field("exemplar_ids", pa.list_(pa.string()), nullable=False),  # the K kb clips in the prompt
        ]
    )


def last_displacement_fallback(hist_x: np.ndarray, hist_y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``on_failure`` fallback: the ``constant_velocity_last_displacement`` baseline (past positions only).

    Args:
        hist_x, hist_y: (7,) past poses t0-3.0 ... t0 in the t0 frame (last = 0, 0).

    Returns:
        (x, y, speed) each (6,) at HORIZONS; m and m/s (the speed of the repeated displacement).
    """
    from kept_lib.evaluation.baselines import constant_velocity_last_displacement

    xy = constant_velocity_last_displacement(hist_x, hist_y)  # (6, 2)
    step = HORIZONS[1] - HORIZONS[0]
    return xy[:, 0], xy[:, 1], np.full(len(HORIZONS), math.hypot(*xy[0]) / step)


def prediction_messages(target: SceneInputs, exemplars: Sequence[SceneInputs], vlm: VLMConfig) -> list[dict[str, Any]]:
    """The chat predict sends for one query: the input protocol's switches applied to ``build_messages``.

    ``target`` is built without its future; each exemplar (a kb clip) with its GT future.
    """
    return build_messages(target, exemplars, vlm.include_ego_status, "front", include_command=vlm.include_command)


class VisionFeatureCache(LRUCache[str, Any]):
    """The vision tower's output (merged visual tokens) per image key, for one model.

    A frame seen by many queries (kb exemplars, overlapping stride-1 windows) goes through the vision
    tower once; generate() then receives ``mm_encoder_outputs`` instead of ``pixel_values``.
    """

    def __init__(self, max_items: int = 8192) -> None:
        super().__init__(max_items)

    def features(self, model, keys: Sequence[str | None], pixels: Sequence[tuple[Any, Any]]):
        """Per image (n_tokens_i, hidden); runs the vision tower once on all misses."""
        import torch

        def encode(firsts: list[int]) -> list[Any]:
            pv = torch.cat([pixels[i][0] for i in firsts], dim=0).to(model.device, model.dtype)  # (sum patches, D)
            grid = torch.stack([pixels[i][1] for i in firsts], dim=0).to(model.device)  # (n, 3)
            with torch.inference_mode():
                return list(model.model.get_image_features(pv, grid, return_dict=True).pooler_output)  # n x (tokens, hidden)

        return self.get_or_compute_many(list(keys), encode)


@dataclass
class PredictionRow:
    clip_id: str
    raw_text: str
    parsed: bool
    failure_reason: str | None
    pred_x: list[float] | None
    pred_y: list[float] | None
    pred_speed: list[float] | None
    fallback_used: bool
    prompt_tokens: int
    generated_tokens: int
    latency_s: float
    exemplar_ids: list[str]


class Predictor:
    """Batched, cached generation for clip rows with a loaded model.

    Args:
        model, processor: from ``load_vlm`` (eval mode, left padding).
        vlm: the vlm section (image size, ego-status switch, seed).
        cfg: the predict section (K, batch size, decoding, fallback, caching switch).
        dataroot: the folder the rows' image paths are relative to.
    """

    def __init__(self, model, processor, vlm: VLMConfig, cfg: PredictConfig, dataroot: Path) -> None:
        from kept_lib.vlm.constrained import end_token_id_of

        self.model, self.processor, self.vlm, self.cfg = model, processor, vlm, cfg
        self.dataroot = Path(dataroot)
        self.image_cache = ImageCache() if cfg.cache_exemplar_pixels else None
        self.pixel_cache = PixelCache() if cfg.cache_exemplar_pixels else None
        self.feature_cache = VisionFeatureCache() if cfg.cache_exemplar_pixels else None
        tok = processor.tokenizer
        tok.padding_side = "left"
        self.end_id = end_token_id_of(tok)
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else self.end_id
        stop = {self.end_id}
        if tok.eos_token_id is not None:
            stop.add(int(tok.eos_token_id))
        self.stop_ids = sorted(stop)
        self.gen_time_s = 0.0
        self.generated_tokens = 0

    def _scene(self, row: Mapping[str, Any], with_future: bool) -> SceneInputs:
        return scene_from_clip_row(
            row, self.dataroot, self.vlm.image_size, with_future=with_future, image_cache=self.image_cache
        )

    def predict_batch(self, rows: Sequence[Mapping[str, Any]], exemplar_rows: Sequence[Sequence[Mapping[str, Any]]]) -> list[PredictionRow]:
        """Generate and parse one batch; ``exemplar_rows[i]`` are the K kb rows of ``rows[i]``."""
        import torch
        from transformers import LogitsProcessorList

        from kept_lib.vlm.constrained import TrajectoryJSONLogitsProcessor

        t_start = time.perf_counter()
        chats = []
        for row, ex_rows in zip(rows, exemplar_rows):
            target = self._scene(row, with_future=False)
            exemplars = [self._scene(r, with_future=True) for r in ex_rows]
            chats.append(prediction_messages(target, exemplars, self.vlm))
        batch = encode_batch(self.processor, chats, add_generation_prompt=True, pixel_cache=self.pixel_cache)
        dev = self.model.device
        batch = {k: v.to(dev) for k, v in batch.items()}
        if "pixel_values" in batch and self.feature_cache is not None:
            from transformers.modeling_outputs import BaseModelOutputWithPooling

            images = [img for chat in chats for img in collect_images(chat)]
            keys = [img.info.get(IMAGE_KEY) for img in images]
            feats = self.feature_cache.features(self.model, keys, self.pixel_cache.lookup(self.processor, images))
            del batch["pixel_values"]
            batch["mm_encoder_outputs"] = {"image": BaseModelOutputWithPooling(pooler_output=tuple(feats))}
        elif "pixel_values" in batch:
            batch["pixel_values"] = batch["pixel_values"].to(self.model.dtype)
        gen_kwargs: dict[str, Any] = dict(
            max_new_tokens=self.cfg.max_new_tokens,
            do_sample=self.cfg.do_sample,
            eos_token_id=self.stop_ids,
            pad_token_id=self.pad_id,
        )
        if self.cfg.do_sample:
            gen_kwargs.update(temperature=self.cfg.temperature, top_p=self.cfg.top_p, top_k=0)
        else:
            gen_kwargs.update(temperature=None, top_p=None, top_k=None)
        if self.cfg.kv_cache == "static":
            gen_kwargs["cache_implementation"] = "static"
        if self.cfg.constrained:
            gen_kwargs["logits_processor"] = LogitsProcessorList(
                [TrajectoryJSONLogitsProcessor(self.processor.tokenizer, self.end_id, self.cfg.max_new_tokens,
                                               self.cfg.bounds)]
            )
        t_gen = time.perf_counter()
        with torch.inference_mode():
            out = self.model.generate(**batch, **gen_kwargs)  # (B, T + new)
        self.gen_time_s += time.perf_counter() - t_gen
        prompt_len = batch["input_ids"].shape[1]
        new = out[:, prompt_len:].tolist()
        prompt_tokens = batch["attention_mask"].sum(dim=1).tolist()
        stop = set(self.stop_ids)
        results = []
        for i, row in enumerate(rows):
            seq = new[i]
            n = next((j + 1 for j, t in enumerate(seq) if t in stop), len(seq))
            self.generated_tokens += n
            text = self.processor.tokenizer.decode(seq[:n], skip_special_tokens=True)
            res = parse_trajectory(text, self.cfg.bounds)
            fallback = False
            if res.ok:
                px, py, ps = res.x.tolist(), res.y.tolist(), res.speed_mps.tolist()
            elif self.cfg.on_failure == "constant_velocity_last_displacement":
                cx, cy, cs = last_displacement_fallback(np.asarray(row["hist_x"], float), np.asarray(row["hist_y"], float))
                px, py, ps, fallback = cx.tolist(), cy.tolist(), cs.tolist(), True
            else:
                px = py = ps = None
            results.append(
                PredictionRow(
                    clip_id=str(row["clip_id"]),
                    raw_text=text,
                    parsed=res.ok,
                    failure_reason=None if res.ok else res.reason.value,
                    pred_x=px,
                    pred_y=py,
                    pred_speed=ps,
                    fallback_used=fallback,
                    prompt_tokens=int(prompt_tokens[i]),
                    generated_tokens=int(n),
                    latency_s=0.0,
                    exemplar_ids=[str(r["clip_id"]) for r in exemplar_rows[i]],
                )
            )
        per = (time.perf_counter() - t_start) / max(len(rows), 1)
        for r in results:
            r.latency_s = per
        return results

    def predict(
        self,
        rows: Sequence[Mapping[str, Any]],
        exemplar_rows: Sequence[Sequence[Mapping[str, Any]]],
        progress: Callable[[Iterable, int], Iterable] | None = None,
    ) -> list[PredictionRow]:
        """All rows, ``cfg.batch_size`` at a time, in input order."""
        import torch

        if self.cfg.do_sample:
            torch.manual_seed(self.vlm.seed)
        bs = self.cfg.batch_size
        starts = range(0, len(rows), bs)
        it = progress(starts, len(starts)) if progress is not None else starts
        out: list[PredictionRow] = []
        for s in it:
            out.extend(self.predict_batch(rows[s : s + bs], exemplar_rows[s : s + bs]))
        return out


# ----------------------------------------------------------------------------------------------- stage


_CLIP_COLUMNS = ("clip_id", "scene_name", "front_paths", "hist_x", "hist_y", "hist_speed", "speed_mps", "accel_forward", "accel_left", "yaw_rate")


def write_predictions(rows: Sequence[PredictionRow], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = predictions_schema()
    cols = {f.name: [getattr(r, f.name) for r in rows] for f in schema}
    table = pa.Table.from_pydict(cols, schema=schema)
    pq.write_table(table, path)


def summarize(rows: Sequence[PredictionRow], wall_s: float, gen_time_s: float) -> dict[str, Any]:
    n = len(rows)
    reasons = Counter(r.failure_reason for r in rows if not r.parsed)
    gen_tokens = sum(r.generated_tokens for r in rows)
    return {
        "n_clips": n,
        "parsed": sum(r.parsed for r in rows),
        "parse_rate": (sum(r.parsed for r in rows) / n) if n else None,
        "failures": n - sum(r.parsed for r in rows),
        "failures_by_reason": dict(sorted(reasons.items())),
        "fallbacks": sum(r.fallback_used for r in rows),
        "left_as_failure": sum((not r.parsed) and (not r.fallback_used) for r in rows),
        "wall_s": wall_s,
        "generate_s": gen_time_s,
        "samples_per_s": (n / wall_s) if wall_s > 0 else None,
        "generated_tokens_per_s": (gen_tokens / gen_time_s) if gen_time_s > 0 else None,
        "prompt_tokens_mean": float(np.mean([r.prompt_tokens for r in rows])) if n else None,
        "generated_tokens_mean": float(np.mean([r.generated_tokens for r in rows])) if n else None,
        "latency_s_mean": float(np.mean([r.latency_s for r in rows])) if n else None,
    }


def _cache_stats(predictor: Predictor) -> dict[str, dict[str, int] | None]:
    caches = {"image_cache": predictor.image_cache, "pixel_cache": predictor.pixel_cache,
              "vision_feature_cache": predictor.feature_cache}
    return {name: {"hits": c.hits, "misses": c.misses} if c is not None else None for name, c in caches.items()}


def predict_shard(args: tuple) -> tuple[list[PredictionRow], float, dict[str, dict[str, int] | None]]:
    """One ``ctx.map`` item of the predict stage: load the model once, generate for a chunk of queries.

    Args:
        args: ``(model folder, dataroot, VLMConfig, PredictConfig, query rows, their exemplar rows)``; the
            chunk starts on a multiple of ``batch_size``, so its batches are the sequential loop's batches.

    Returns:
        (prediction rows in chunk order, generate() seconds, cache hit/miss counts).
    """
    from kept_lib.parallel import torch_threads
    from kept_lib.vlm.backbone import cpu_threads_for, load_vlm, resolve_dtype, select_device

    model_dir, dataroot, vlm, cfg, rows, exemplars = args
    device, default_dtype = select_device(vlm.device)
    dtype = resolve_dtype(vlm.dtype, device) if vlm.dtype != "auto" else default_dtype
    with torch_threads(cpu_threads_for(vlm) if device.type == "cpu" else None):
        model, processor = load_vlm(Path(model_dir), device=device, dtype=dtype)
        predictor = Predictor(model, processor, vlm, cfg, Path(dataroot))
        preds = predictor.predict(rows, exemplars)
    return preds, predictor.gen_time_s, _cache_stats(predictor)


def _sum_cache_stats(parts: Sequence[dict[str, dict[str, int] | None]]) -> dict[str, dict[str, int] | None]:
    return {name: None if parts[0][name] is None else
            {k: sum(p[name][k] for p in parts) for k in ("hits", "misses")} for name in parts[0]}


def run_predict_stage(ctx: StageContext) -> dict[str, Any]:
    """Stage ``predict``: parents stage_c (its ``model/``), dataset, clips, retrieve.

    Writes ``predictions.parquet`` (schema: ``predictions_schema()``).

    Returns:
        summary: parse rate, failures by reason, fallbacks, samples/s, tokens/s, token counts, cache hits,
        ``shards`` (chunks of whole batches generated through ``ctx.map``; 1 on the sequential map or when
        sampling).

    Raises:
        StageInputError: a parent file or column is missing, a neighbour is unknown, too few neighbours.
    """
    from kept_lib.parallel import torch_threads
    from kept_lib.vlm.backbone import cpu_threads_for, load_vlm, resolve_dtype, select_device

    cfg = ctx.config
    if not isinstance(cfg, PredictConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs a PredictConfig, got {type(cfg).__name__}")
    vlm = ctx.sections.get("vlm")
    if not isinstance(vlm, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig)")
    model_dir = ctx.parent("stage_c").file("model")
    dataroot, _version = get_dataroot(ctx.parent("dataset"))
    clips = ctx.parent("clips")
    queries = clips.read_parquet(f"{cfg.subset}.parquet", _CLIP_COLUMNS)
    from kept_lib.clips.schema import require_clips

    require_clips(queries, clips, f"{cfg.subset}.parquet", ctx.stage)
    if cfg.limit is not None:
        queries = queries.iloc[: cfg.limit]
    neighbors = kb = None
    if cfg.top_k > 0:
        neighbors = ctx.parent("retrieve").read_parquet(f"{cfg.subset}.parquet", ("clip_id", "neighbor_ids"))
        kb = clips.read_parquet("kb.parquet", (*_CLIP_COLUMNS, "fut_x", "fut_y", "fut_speed"))
    # the one exemplar rule Stage C trains with (skip non-finite futures, own scene = leak error)
    choice = choose_exemplars(queries.to_dict("records"), neighbors, kb, cfg.top_k, f"retrieve/{cfg.subset}.parquet")
    exemplars, skipped = choice.rows, choice.skipped_invalid_future

    device, default_dtype = select_device(vlm.device)
    dtype = resolve_dtype(vlm.dtype, device) if vlm.dtype != "auto" else default_dtype
    threads = cpu_threads_for(vlm) if device.type == "cpu" else None
    rows = queries.to_dict("records")
    # Sampling draws from one seeded stream over all batches, so only greedy decoding is sharded.
    n_batches = -(-len(rows) // cfg.batch_size)
    n_shards = 1 if cfg.do_sample else shard_count(n_batches, map_parallelism(ctx.map))
    if n_shards > 1:  # chunks of whole batches, one model load per chunk
        slices = shard_slices(len(rows), n_shards, unit=cfg.batch_size)
        items = [(str(model_dir), str(dataroot), vlm, cfg, rows[sl], exemplars[sl]) for sl in slices]
        t0 = time.perf_counter()
        parts = ctx.map(predict_shard, items)
        wall = time.perf_counter() - t0
        preds = [r for p in parts for r in p[0]]
        gen_time_s = sum(p[1] for p in parts)
        caches = _sum_cache_stats([p[2] for p in parts])
        n_shards = len(items)
    else:
        with torch_threads(threads):
            model, processor = load_vlm(model_dir, device=device, dtype=dtype)
            predictor = Predictor(model, processor, vlm, cfg, dataroot)
            t0 = time.perf_counter()
            preds = predictor.predict(rows, exemplars, progress=lambda it, n: ctx.progress(it, total=n, desc="predict"))
            wall = time.perf_counter() - t0
        gen_time_s = predictor.gen_time_s
        caches = _cache_stats(predictor)
    write_predictions(preds, ctx.out_dir / PREDICTIONS_FILE)
    summary = summarize(preds, wall, gen_time_s)
    summary.update(
        subset=cfg.subset,
        top_k=cfg.top_k,
        constrained=cfg.constrained,
        on_failure=cfg.on_failure,
        decoding="sampling" if cfg.do_sample else "greedy",
        batch_size=cfg.batch_size,
        kv_cache=cfg.kv_cache,
        device=str(device),
        cpu_threads=threads,
        dtype=str(dtype).replace("torch.", ""),
        exemplars_skipped_invalid_future=skipped,
        shards=n_shards,
        **caches,
    )
    ctx.log.info(
        "predict %s: %d clips, parse rate %.3f, %d fallbacks, %.2f samples/s",
        cfg.subset, summary["n_clips"], summary["parse_rate"] or 0.0, summary["fallbacks"], summary["samples_per_s"] or 0.0,
    )
    return summary
