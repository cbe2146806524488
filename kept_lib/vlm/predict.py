"""Retrieval-augmented trajectory generation over clip rows (paper §3.5): the predict stage's work.

For each query clip the prompt holds its Top-K retrieved exemplars (kb clip rows; K = 0 allowed), each
with its 7 frames and ground-truth future, then the query's 7 frames and state. Queries are generated in
batches (left padding), greedy by default, with the constrained decoder on by default. Every clip gets a
``PredictionRow`` (``kept_lib.vlm.prediction_table``): a failed parse is never dropped; by config it is
left as a failure (pred null) or given the ``constant_velocity_last_displacement`` fallback.

Speed: exemplar frames recur across queries (a kb clip is the neighbour of many queries) and consecutive
stride-1 queries share 6 of 7 frames, so decoded images (``ImageCache``), their processed
``pixel_values`` (``PixelCache``) and the vision tower's output (``VisionFeatureCache``, passed to
generate() as ``mm_encoder_outputs``) are cached for the whole stage. ``latency_s`` is the batch's wall time
(scene loading, encoding, generation, parsing) divided by its size: the amortised cost per sample.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.caching import MIB
from kept_lib.engine.run_config import CacheBudget
from kept_lib.vlm.caches import ImageCache, PixelCache, VisionFeatureCache
from kept_lib.vlm.chat_encoding import encode_batch
from kept_lib.vlm.config import PredictConfig, VLMConfig
from kept_lib.dataset.constants import FUTURE_TIMES_S
from kept_lib.vlm.contract import ParseResult, parse_trajectory
from kept_lib.vlm.images import IMAGE_KEY
from kept_lib.vlm.prediction_table import PredictionRow
from kept_lib.vlm.prompts import build_messages, collect_images
from kept_lib.vlm.scene_inputs import SceneInputs, scene_from_clip_row

CacheStats = dict[str, dict[str, int] | None]  # cache name -> {"hits", "misses"}, None when caching is off


def last_displacement_fallback(hist_x: np.ndarray, hist_y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``on_failure`` fallback: the ``constant_velocity_last_displacement`` baseline (past positions only).

    Args:
        hist_x, hist_y: (7,) past poses t0-3.0 ... t0 in the t0 frame (last = 0, 0).

    Returns:
        (x, y, speed) each (6,) at FUTURE_TIMES_S; m and m/s (the speed of the repeated displacement).
    """
    from kept_lib.evaluation.baselines import constant_velocity_last_displacement

    xy = constant_velocity_last_displacement(hist_x, hist_y)  # (6, 2)
    step = FUTURE_TIMES_S[1] - FUTURE_TIMES_S[0]
    return xy[:, 0], xy[:, 1], np.full(len(FUTURE_TIMES_S), math.hypot(*xy[0]) / step)


def prediction_messages(target: SceneInputs, exemplars: Sequence[SceneInputs], vlm: VLMConfig) -> list[dict[str, Any]]:
    """The chat predict sends for one query: the input protocol's switches applied to ``build_messages``.

    ``target`` is built without its future; each exemplar (a kb clip) with its GT future.
    """
    return build_messages(target, exemplars, vlm.include_ego_status, "front", include_command=vlm.include_command)


class Predictor:
    """Batched, cached generation for clip rows with a loaded model.

    Args:
        model, processor: from ``load_vlm`` (eval mode, left padding).
        vlm: the vlm section (image size, ego-status switch, seed).
        cfg: the predict section (K, batch size, decoding, fallback, caching switch).
        dataroot: the folder the rows' image paths are relative to.
        cache_mib: byte bounds of the three caches (``run.cache_mib``; None: ``CacheBudget``'s defaults).
    """

    def __init__(self, model, processor, vlm: VLMConfig, cfg: PredictConfig, dataroot: Path,
                 cache_mib: CacheBudget | None = None) -> None:
        from kept_lib.engine.stage_api import StageInputError
        from kept_lib.vlm.constrained import TrajectoryJSONLogitsProcessor, end_token_id_of

        self.model, self.processor, self.vlm, self.cfg = model, processor, vlm, cfg
        self.dataroot = Path(dataroot)
        mib = cache_mib or CacheBudget()
        on = cfg.cache_exemplar_pixels
        self.image_cache = ImageCache(mib.images * MIB) if on else None
        self.pixel_cache = PixelCache(mib.pixels * MIB) if on else None
        self.feature_cache = VisionFeatureCache(mib.features * MIB) if on else None
        tok = processor.tokenizer
        tok.padding_side = "left"
        self.end_id = end_token_id_of(tok)
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else self.end_id
        stop = {self.end_id}
        if tok.eos_token_id is not None:
            stop.add(int(tok.eos_token_id))
        self.stop_ids = sorted(stop)
        # One grammar processor for every generate() call (reset before each); building it here also refuses a
        # number choice or a token budget this tokenizer cannot serve, before any clip.
        self.grammar: TrajectoryJSONLogitsProcessor | None = None
        if cfg.constrained:
            try:
                self.grammar = TrajectoryJSONLogitsProcessor(tok, self.end_id, cfg.max_new_tokens, cfg.bounds,
                                                             number_choice=cfg.number_choice)
            except ValueError as e:
                raise StageInputError(f"predict config: {e}") from None
        self.gen_time_s = 0.0
        self.generated_tokens = 0

    def _scene(self, row: Mapping[str, Any], with_future: bool) -> SceneInputs:
        return scene_from_clip_row(
            row, self.dataroot, self.vlm.image_size, with_future=with_future, image_cache=self.image_cache
        )

    def _chat(self, row: Mapping[str, Any], ex_rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
        """The prompt of one query: its scene without the future, its exemplars' with theirs."""
        target = self._scene(row, with_future=False)
        exemplars = [self._scene(r, with_future=True) for r in ex_rows]
        return prediction_messages(target, exemplars, self.vlm)

    def _encode(self, chats: Sequence[list[dict[str, Any]]]) -> dict[str, Any]:
        """The batch's generate() inputs on the model's device; cached vision features replace the pixels."""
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
        return batch

    def _generation_kwargs(self) -> dict[str, Any]:
        """generate() settings of ``cfg`` (the constrained-decoding processor reset for each call)."""
        from transformers import LogitsProcessorList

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
        if self.grammar is not None:
            self.grammar.reset()  # its state is the previous call's rows: a new batch starts at the grammar's start
            gen_kwargs["logits_processor"] = LogitsProcessorList([self.grammar])
        return gen_kwargs

    def _generate(self, batch: dict[str, Any]) -> tuple[list[list[int]], list[int]]:
        """(new token ids per row, prompt tokens per row) of one generate() call."""
        import torch

        gen_kwargs = self._generation_kwargs()
        t_gen = time.perf_counter()
        with torch.inference_mode():
            out = self.model.generate(**batch, **gen_kwargs)  # (B, T + new)
        self.gen_time_s += time.perf_counter() - t_gen
        prompt_len = batch["input_ids"].shape[1]
        return out[:, prompt_len:].tolist(), batch["attention_mask"].sum(dim=1).tolist()

    def _trajectory(self, res: ParseResult, row: Mapping[str, Any]):
        """(pred_x, pred_y, pred_speed, fallback_used): the parse, the fallback, or None x 3 (left as failure)."""
        if res.ok:
            return res.x.tolist(), res.y.tolist(), res.speed_mps.tolist(), False
        if self.cfg.on_failure == "constant_velocity_last_displacement":
            cx, cy, cs = last_displacement_fallback(np.asarray(row["hist_x"], float), np.asarray(row["hist_y"], float))
            return cx.tolist(), cy.tolist(), cs.tolist(), True
        return None, None, None, False

    def _row(self, row: Mapping[str, Any], ex_rows: Sequence[Mapping[str, Any]], seq: list[int],
             prompt_tokens: int) -> PredictionRow:
        """Decode one row's new tokens up to the first stop token and parse them (latency filled in later)."""
        stop = set(self.stop_ids)
        n = next((j + 1 for j, t in enumerate(seq) if t in stop), len(seq))
        self.generated_tokens += n
        text = self.processor.tokenizer.decode(seq[:n], skip_special_tokens=True)
        res = parse_trajectory(text, self.cfg.bounds)
        px, py, ps, fallback = self._trajectory(res, row)
        return PredictionRow(
            clip_id=str(row["clip_id"]),
            raw_text=text,
            parsed=res.ok,
            failure_reason=None if res.ok else res.reason.value,
            pred_x=px,
            pred_y=py,
            pred_speed=ps,
            fallback_used=fallback,
            prompt_tokens=int(prompt_tokens),
            generated_tokens=int(n),
            latency_s=0.0,
            exemplar_ids=[str(r["clip_id"]) for r in ex_rows],
        )

    def predict_batch(self, rows: Sequence[Mapping[str, Any]], exemplar_rows: Sequence[Sequence[Mapping[str, Any]]]) -> list[PredictionRow]:
        """Generate and parse one batch; ``exemplar_rows[i]`` are the K kb rows of ``rows[i]``."""
        t_start = time.perf_counter()
        chats = [self._chat(row, ex_rows) for row, ex_rows in zip(rows, exemplar_rows)]
        new, prompt_tokens = self._generate(self._encode(chats))
        results = [self._row(row, exemplar_rows[i], new[i], prompt_tokens[i]) for i, row in enumerate(rows)]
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

    def cache_stats(self) -> CacheStats:
        """Hits and misses of the three caches (None for each when ``cache_exemplar_pixels`` is off)."""
        caches = {"image_cache": self.image_cache, "pixel_cache": self.pixel_cache,
                  "vision_feature_cache": self.feature_cache}
        return {name: {"hits": c.hits, "misses": c.misses} if c is not None else None for name, c in caches.items()}


def sum_cache_stats(parts: Sequence[CacheStats]) -> CacheStats:
    """The cache counts of several predictors (shards) added up."""
    return {name: None if parts[0][name] is None else
            {k: sum(p[name][k] for p in parts) for k in ("hits", "misses")} for name in parts[0]}


def inference_device(vlm: VLMConfig):
    """(torch device, dtype, CPU threads or None) that prediction runs with: ``vlm.device`` / ``vlm.dtype`` resolved."""
    from kept_lib.vlm.backbone import cpu_threads_for, resolve_dtype, select_device

    device, default_dtype = select_device(vlm.device)
    dtype = resolve_dtype(vlm.dtype, device) if vlm.dtype != "auto" else default_dtype
    threads = cpu_threads_for(vlm) if device.type == "cpu" else None
    return device, dtype, threads


def predict_rows(
    model_dir: Path,
    dataroot: Path,
    vlm: VLMConfig,
    cfg: PredictConfig,
    rows: Sequence[Mapping[str, Any]],
    exemplars: Sequence[Sequence[Mapping[str, Any]]],
    progress: Callable[[Iterable, int], Iterable] | None = None,
    cache_mib: CacheBudget | None = None,
) -> tuple[list[PredictionRow], float, float, CacheStats]:
    """Load the model once and generate for ``rows`` (``exemplars[i]``: the kb rows of ``rows[i]``).

    Returns:
        (prediction rows in input order, wall seconds of the generation loop (model load excluded),
        generate() seconds, cache hit/miss counts).
    """
    from kept_lib.engine.parallel import torch_threads
    from kept_lib.vlm.backbone import load_vlm

    device, dtype, threads = inference_device(vlm)
    with torch_threads(threads):
        model, processor = load_vlm(Path(model_dir), device=device, dtype=dtype)
        predictor = Predictor(model, processor, vlm, cfg, Path(dataroot), cache_mib)
        t0 = time.perf_counter()
        preds = predictor.predict(rows, exemplars, progress=progress)
        wall = time.perf_counter() - t0
    return preds, wall, predictor.gen_time_s, predictor.cache_stats()


def predict_shard(args: tuple) -> tuple[list[PredictionRow], float, CacheStats]:
    """One ``ctx.map`` item of the predict stage: load the model once, generate for a chunk of queries.

    Args:
        args: ``(model folder, dataroot, VLMConfig, PredictConfig, query rows, their exemplar rows, CacheBudget)``;
            the chunk starts on a multiple of ``batch_size``, so its batches are the sequential loop's batches.

    Returns:
        (prediction rows in chunk order, generate() seconds, cache hit/miss counts).
    """
    model_dir, dataroot, vlm, cfg, rows, exemplars, cache_mib = args
    preds, _wall, gen_time_s, caches = predict_rows(model_dir, dataroot, vlm, cfg, rows, exemplars, cache_mib=cache_mib)
    return preds, gen_time_s, caches
