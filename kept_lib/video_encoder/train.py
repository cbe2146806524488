"""Self-supervised training of the TFSF encoder (paper §3.2, Algorithm 1) and the ``encoder`` stage.

Per mini-batch: two clip-consistent augmented views per clip -> z^(1), z^(2) -> InfoNCE over the K hardest
of the in-batch negatives and the FIFO queue -> AdamW step (encoder lr, head lr) -> enqueue z^(2).

Validation, every epoch (epoch 0 = the untrained encoder), on clips/val.parquet (scene-disjoint from the
encoder scenes; the internal validation subset of docs/contracts.md) or a scene-wise holdout of
encoder.parquet when ``val_source="holdout"``:

- the contrastive loss, with fixed view parameters (the same every epoch), the model in eval mode and
  in-batch negatives only (no queue), so the numbers are comparable across epochs;
- the retrieval metric the kb is built for (``val_retrieval_ade``): each validation clip, embedded as the kb
  stage embeds, retrieves its ``retrieval_k`` nearest clips of the database (clips/kb.parquet, or the
  training clips with ``retrieval_database="train"``); the mean L2 between its future and theirs (metres,
  lower is better), plus the effective rank of the validation embeddings (collapse flag).

The checkpoint with the best ``select_by`` score (default: the lowest validation loss) is the one saved.
Learning rates follow a linear warm-up and then a cosine or flat schedule (``kept_lib.training.lr_scheduler``,
transformers' schedules, as in fine-tuning).

Stage outputs (docs/contracts.md, "encoder"): ``model.safetensors``, ``encoder_config.json``,
``curves.parquet`` (epoch, step, train_loss, val_loss, the mean positive and hard-negative cosine
similarities pos_sim, hard_neg_sim -- equal values flag a collapsed embedding --, val_retrieval_ade,
val_eff_rank, lr_encoder; epoch 0 = the untrained encoder), ``curves.png``.

Resume (docs/encoder.md, "Resume"): with a ``checkpoint_dir`` (the stage's ``ctx.checkpoint_dir``) every
epoch end -- and every ``checkpoint_every_steps`` optimizer steps when that keyword is > 0 -- writes an atomic
checkpoint in the format of ``kept_lib.training`` (model, best-so-far model, FIFO queue, AdamW moments, LR
scheduler, curves, counters, torch RNG; safetensors + JSON, no pickle). A rerun whose config and clips match
the checkpoint's fingerprint continues from it and ends with the same weights and curves as an uninterrupted
run.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kept_lib.dataset import get_dataroot
from kept_lib.parallel import torch_threads
from kept_lib.stage_api import StageContext, StageInputError
from kept_lib.training import CHECKPOINT_FORMAT, lr_scheduler, newest_checkpoint, save_checkpoint
from kept_lib.video_encoder.config import EncoderTrainConfig, TFSFModelConfig
from kept_lib.video_encoder.data import ClipViews, check_clips
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import TFSFEncoder, _create_tfsf

log = logging.getLogger(__name__)

CONFIG_FILE = "encoder_config.json"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FORMAT = 1
# what an encoder checkpoint's state.json holds besides the shared entries (kept_lib.training)
_STATE_KEYS = ("epoch", "batch", "curves", "best_val_loss", "best_score", "best_epoch", "partial", "seconds")


@dataclass
class TrainResult:
    """What :func:`train_encoder` returns: the best-validation model and the curves."""

    model: TFSFEncoder  # with the best-validation weights loaded, in eval mode
    curves: pd.DataFrame  # epoch, step, train_loss, val_loss, pos_sim, hard_neg_sim, val_retrieval_ade, ...
    best_val_loss: float  # validation loss of the saved (best_epoch) checkpoint
    best_epoch: int  # epoch of the best ``select_by`` score (0 = the untrained encoder)
    seconds: float
    train_clips: int
    val_clips: int
    resumed_from_epoch: int = 0  # completed epochs restored from a checkpoint (0 = a fresh run)
    resumed_from_step: int = 0  # optimizer steps restored from a checkpoint (0 = a fresh run)
    best_val_retrieval_ade: float = math.nan  # val_retrieval_ade of the saved checkpoint, metres


def build_optimizer(model: TFSFEncoder, cfg: EncoderTrainConfig) -> torch.optim.AdamW:
    """AdamW with two parameter groups: encoder theta at ``lr_encoder``, head phi at ``lr_head`` (eq. 21)."""
    enc, head = model.param_groups()
    return torch.optim.AdamW([{"params": enc, "lr": cfg.lr_encoder, "name": "encoder"},
                              {"params": head, "lr": cfg.lr_head, "name": "head"}],
                             weight_decay=cfg.weight_decay)


@torch.no_grad()
def validation_loss(model: TFSFEncoder, data: ClipViews, loss_fn: HardNegativeInfoNCE, batch_size: int,
                    sampler: str = "random") -> float:
    """Mean contrastive loss over ``data`` with fixed views and a fixed batch order (epoch 0), eval mode, no queue.

    With ``sampler="scene_diverse"`` the batches are the epoch-0 scene-diverse order (the same every call), so
    the false-negative mask leaves other-scene in-batch negatives; otherwise the clips in file order. A
    single-scene validation set would leave no negatives at all under the mask, so it is scored unmasked.
    """
    was_training = model.training
    model.eval()
    total, n = 0.0, 0
    shuffle = sampler == "scene_diverse"
    multi_scene = len(torch.unique(data.scene_codes)) > 1
    for v1, v2, idx in data.batches(batch_size, epoch=0, shuffle=shuffle, drop_last=False, sampler=sampler,
                                    with_index=True):
        groups = data.scene_codes[idx] if multi_scene else None
        out = loss_fn(model(v1), model(v2), use_queue=False, groups=groups, times=data.times[idx])
        total += float(out["loss"]) * v1.shape[0]
        n += v1.shape[0]
    model.train(was_training)
    return total / max(n, 1)


# ------------------------------------------------------------------------------------------ checkpoints


def train_digest(cfg: EncoderTrainConfig, train_clips: pd.DataFrame, val_clips: pd.DataFrame) -> str:
    """sha256 of what a checkpoint must match to be resumed: the train config (model config included) and the
    train / validation clip ids. Not the thread count: a run resumed on another machine's cores goes on."""
    payload = {"format": CHECKPOINT_FORMAT, "config": cfg.model_dump(mode="json", exclude={"torch_threads"}),
               "train_clips": [str(c) for c in train_clips["clip_id"]],
               "val_clips": [str(c) for c in val_clips["clip_id"]]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode("utf-8")).hexdigest()


def _curve_row(epoch: int, step: int, val: dict[str, float], *, train_loss: float = math.nan,
               pos_sim: float = math.nan, hard_neg_sim: float = math.nan, lr_encoder: float = math.nan) -> dict:
    """One row of curves.parquet, columns in the contract's order; ``val``: the epoch's validation metrics
    (NaN training entries: epoch 0, the untrained encoder)."""
    return {"epoch": epoch, "step": step, "train_loss": train_loss, "val_loss": val["val_loss"], "pos_sim": pos_sim,
            "hard_neg_sim": hard_neg_sim, "val_retrieval_ade": val["val_retrieval_ade"],
            "val_eff_rank": val["val_eff_rank"], "lr_encoder": lr_encoder}


def _state_copy(model: TFSFEncoder) -> dict[str, torch.Tensor]:
    """A detached copy of the model's weights and BN statistics (the best-so-far checkpoint)."""
    return {k: t.detach().clone() for k, t in model.state_dict().items()}


def train_encoder(cfg: EncoderTrainConfig, train_clips: pd.DataFrame, val_clips: pd.DataFrame, dataroot: Path, *,
                  progress: Callable | None = None, checkpoint_dir: Path | None = None,
                  checkpoint_every_steps: int = 0, retrieval_db: pd.DataFrame | None = None,
                  on_epoch_end: Callable[[int, TFSFEncoder], None] | None = None) -> TrainResult:
    """Train a TFSF encoder from scratch (or from local Swin weights) on ``train_clips``.

    Args:
        cfg: the training config.
        train_clips: clips table (clip_id, scene_name, front_paths) to train on.
        val_clips: clips table for the validation loss and retrieval metric (model selection); with
            ``fut_x``, ``fut_y`` like ``train_clips`` (the retrieval metric compares futures).
        dataroot: root the ``front_paths`` are relative to.
        progress: ``progress(iterable, total=, desc=)`` wrapper for the batch loop (e.g. ctx.progress).
        checkpoint_dir: where resumable checkpoints are written (every epoch end); a complete, compatible
            one found there is resumed from. None = no checkpoints.
        checkpoint_every_steps: also checkpoint every N optimizer steps mid-epoch (0 = epoch ends only; the
            results do not depend on it).
        retrieval_db: the clips the validation retrieval metric searches (the stage passes clips/kb.parquet when
            ``cfg.retrieval_database == "kb"``); None = ``train_clips``. Capped at ``cfg.retrieval_max_clips``.
        on_epoch_end: ``on_epoch_end(epoch, model)`` after each epoch's validation (epoch 0 = untrained), for
            benchmarks that score the model on other data; it must not change the model or draw from torch's
            RNG (e.g. it runs eval-mode inference). Not called for epochs restored from a checkpoint.

    Returns:
        The best-validation model and the curves.
    """
    check_clips(train_clips, cfg.model.frames, "train clips")
    check_clips(val_clips, cfg.model.frames, "validation clips")
    if len(train_clips) < cfg.batch_size:
        raise StageInputError(f"encoder clips: {len(train_clips)} clips, fewer than batch_size={cfg.batch_size}")
    if len(val_clips) < 1:
        raise StageInputError("validation clips: empty")
    progress = progress or (lambda it, total=None, desc=None: it)
    start = time.monotonic()

    train_data = ClipViews(train_clips, dataroot, cfg.model.image_size, cfg.augment, seed=cfg.seed)
    val_data = ClipViews(val_clips, dataroot, cfg.model.image_size, cfg.augment, seed=cfg.seed + 1)
    n_batches = train_data.num_batches(cfg.batch_size, drop_last=True)
    total_steps, warmup_steps = cfg.epochs * n_batches, int(round(cfg.warmup_epochs * n_batches))

    def fresh() -> tuple[TFSFEncoder, HardNegativeInfoNCE, torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
        torch.manual_seed(cfg.seed)
        model = _create_tfsf(cfg.model, seed=cfg.seed)
        loss_fn = HardNegativeInfoNCE(cfg.model.embed_dim, cfg.temperature, cfg.hard_negatives, cfg.queue_size,
                                      cfg.negatives_include_positive,
                                      exclude_same_scene=cfg.exclude_same_scene_negatives, window=cfg.negative_window)
        optimizer = build_optimizer(model, cfg)
        return model, loss_fn, optimizer, lr_scheduler(optimizer, cfg.lr_schedule, warmup_steps, total_steps)

    from kept_lib.video_encoder.embed import RetrievalProbe  # embed imports this module (save/load helpers)

    model, loss_fn, optimizer, scheduler = fresh()
    database = train_clips if retrieval_db is None else retrieval_db
    check_clips(database, cfg.model.frames, "retrieval database clips")
    probe = RetrievalProbe(val_clips, _subsample(database, cfg.retrieval_max_clips, cfg.seed + 2), dataroot,
                           cfg.model.image_size, k=cfg.retrieval_k)
    digest = train_digest(cfg, train_clips, val_clips)

    def validate() -> dict[str, float]:
        """The epoch's validation row entries and its selection score (lower is better)."""
        out = {"val_loss": validation_loss(model, val_data, loss_fn, cfg.batch_size, cfg.batch_sampler),
               **probe(model)}
        return {**out, "score": out["val_retrieval_ade"] if cfg.select_by == "val_retrieval" else out["val_loss"]}

    ck = newest_checkpoint(Path(checkpoint_dir), digest, log, _STATE_KEYS) if checkpoint_dir is not None else None
    if ck is not None:
        try:
            model.load_state_dict(ck.tensors["model"], strict=True)
            loss_fn.queue.load_state_tensors(ck.tensors["queue"])
            ck.restore(optimizer, scheduler)
        except Exception as e:  # applying failed halfway: start over from a clean state
            log.warning("ignoring encoder checkpoint %s: cannot be restored (%s: %s); training from scratch",
                        ck.path, type(e).__name__, e)
            model, loss_fn, optimizer, scheduler = fresh()
            ck = None
    if ck is not None:
        st = ck.state
        rows = list(st["curves"])
        best_val, best_score, best_epoch = float(st["best_val_loss"]), float(st["best_score"]), int(st["best_epoch"])
        best_state = ck.tensors["best"]
        done_epochs, done_batches, step = int(st["epoch"]), int(st["batch"]), int(st["step"])
        partial = st["partial"]
        prior_seconds = float(st["seconds"])
        log.info("resumed encoder training from epoch %d step %d (%s)", done_epochs, step, checkpoint_dir)
    else:
        v0 = validate()
        rows = [_curve_row(0, 0, v0)]
        best_val, best_score, best_epoch = v0["val_loss"], v0["score"], 0
        best_state = _state_copy(model)
        done_epochs, done_batches, step = 0, 0, 0
        partial = {"losses": [], "pos_sims": [], "neg_sims": []}
        prior_seconds = 0.0
        log.info("encoder: %d train / %d val clips, untrained val loss %.4f, val retrieval %.3f m",
                 len(train_data), len(val_data), v0["val_loss"], v0["val_retrieval_ade"])
        if on_epoch_end is not None:
            on_epoch_end(0, model)
    resumed_epoch, resumed_step = done_epochs, step

    def checkpoint(epoch_done: int, batch: int, lists: dict) -> None:
        if checkpoint_dir is None:
            return
        save_checkpoint(Path(checkpoint_dir), step,
                        tensors={"model": model.state_dict(), "best": best_state,
                                 "queue": loss_fn.queue.state_tensors()},  # queue: embeddings, scene_ids, t0
                        optimizer=optimizer, scheduler=scheduler, state={
            "fingerprint": digest, "epoch": epoch_done, "batch": batch, "curves": rows,
            "best_val_loss": best_val, "best_score": best_score, "best_epoch": best_epoch, "partial": lists,
            "seconds": prior_seconds + time.monotonic() - start, "queue_write_pointer": len(loss_fn.queue),
            "data_rng": "numpy default_rng([seed, epoch, index]) per clip view, [seed, epoch, 10**6] per batch "
                        "order: derived, nothing to store"})

    lr_encoder = math.nan  # the encoder group's learning rate in the latest optimizer step
    for epoch in range(done_epochs + 1, cfg.epochs + 1):
        model.train()
        loss_fn.train()
        skip = done_batches if epoch == done_epochs + 1 else 0
        losses = list(partial["losses"]) if skip else []
        pos_sims = list(partial["pos_sims"]) if skip else []
        neg_sims = list(partial["neg_sims"]) if skip else []
        batches = train_data.batches(cfg.batch_size, epoch, shuffle=True, drop_last=True, sampler=cfg.batch_sampler,
                                     with_index=True)
        batches = itertools.islice(batches, skip, None)  # a mid-epoch checkpoint: the order is a function of epoch
        for b, (v1, v2, idx) in enumerate(progress(batches, total=n_batches - skip,
                                                   desc=f"encoder epoch {epoch}/{cfg.epochs}"), start=skip + 1):
            out = loss_fn(model(v1), model(v2), groups=train_data.scene_codes[idx],
                          times=train_data.times[idx])  # z1, z2: (B, m)
            optimizer.zero_grad(set_to_none=True)
            out["loss"].backward()
            lr_encoder = next(g["lr"] for g in optimizer.param_groups if g["name"] == "encoder")
            optimizer.step()
            scheduler.step()
            losses.append(out["loss"].item())
            pos_sims.append(out["pos_sim"].item())
            neg_sims.append(out["hard_neg_sim"].item())
            step += 1
            if b < n_batches and checkpoint_every_steps and step % checkpoint_every_steps == 0:
                checkpoint(epoch - 1, b, {"losses": losses, "pos_sims": pos_sims, "neg_sims": neg_sims})
        v = validate()
        neg = np.asarray(neg_sims)[~np.isnan(neg_sims)]  # NaN: a step whose every candidate was masked
        rows.append(_curve_row(epoch, step, v, train_loss=float(np.mean(losses)), pos_sim=float(np.mean(pos_sims)),
                               hard_neg_sim=float(neg.mean()) if len(neg) else math.nan, lr_encoder=float(lr_encoder)))
        if v["score"] < best_score:
            best_val, best_score, best_epoch = v["val_loss"], v["score"], epoch
            best_state = _state_copy(model)
        if on_epoch_end is not None:
            on_epoch_end(epoch, model)
        log.info("encoder epoch %d/%d: train %.4f val %.4f, val retrieval %.3f m, eff. rank %.1f (best %s %.4f "
                 "@ %d), pos sim %.3f, hard-neg sim %.3f, queue %d, %.0fs", epoch, cfg.epochs, rows[-1]["train_loss"],
                 v["val_loss"], v["val_retrieval_ade"], v["val_eff_rank"], cfg.select_by, best_score, best_epoch,
                 rows[-1]["pos_sim"], rows[-1]["hard_neg_sim"], len(loss_fn.queue), time.monotonic() - start)
        checkpoint(epoch, 0, {"losses": [], "pos_sims": [], "neg_sims": []})
    model.load_state_dict(best_state)
    model.eval()
    curves = pd.DataFrame(rows)
    return TrainResult(model=model, curves=curves, best_val_loss=float(best_val), best_epoch=best_epoch,
                       seconds=prior_seconds + time.monotonic() - start, train_clips=len(train_data),
                       val_clips=len(val_data), resumed_from_epoch=resumed_epoch, resumed_from_step=resumed_step,
                       best_val_retrieval_ade=float(curves["val_retrieval_ade"].iloc[best_epoch]))


# ------------------------------------------------------------------------------------ save / render


def save_encoder(model: TFSFEncoder, out_dir: Path) -> None:
    """Write ``model.safetensors`` and ``encoder_config.json`` (everything :func:`embed.load_encoder` needs)."""
    from safetensors.torch import save_file

    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(out_dir / WEIGHTS_FILE), metadata={"format": "kept-tfsf", "version": str(CONFIG_FORMAT)})
    # pretrained Swin weights are already inside model.safetensors; rebuilding must not need the file
    cfg = model.cfg.model_copy(update={"pretrained_swin_path": None})
    with open(out_dir / CONFIG_FILE, "w", encoding="utf-8") as f:
        json.dump({"format": CONFIG_FORMAT, "model": cfg.model_dump(mode="json"),
                   "pretrained_swin_path": model.cfg.pretrained_swin_path}, f, indent=2, sort_keys=True)


def read_model_config(encoder_dir: Path) -> TFSFModelConfig:
    """The TFSFModelConfig stored next to an encoder's weights."""
    path = Path(encoder_dir) / CONFIG_FILE
    if not path.is_file():
        raise StageInputError(f"encoder folder {encoder_dir} has no {CONFIG_FILE}")
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if data.get("format") != CONFIG_FORMAT:
        raise StageInputError(f"{path}: field 'format' is {data.get('format')!r}, expected {CONFIG_FORMAT}")
    return TFSFModelConfig(**data["model"])


def render_curves(curves: pd.DataFrame, path: Path) -> None:
    """Plot train and validation loss, and the validation retrieval metric, against epoch to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.2), dpi=100)
    ax.plot(curves["epoch"], curves["train_loss"], "o-", label="train")
    ax.plot(curves["epoch"], curves["val_loss"], "s-", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("hard-negative InfoNCE")
    ax.set_title("TFSF encoder")
    ax.grid(alpha=0.3)
    ax.legend()
    if "val_retrieval_ade" in curves:
        ax2.plot(curves["epoch"], curves["val_retrieval_ade"], "d-", color="C2")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("future L2 of nearest database clip (m)")
    ax2.set_title("validation retrieval (lower is better)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- stage


def _subsample(df: pd.DataFrame, cap: int | None, seed: int) -> pd.DataFrame:
    if cap is None or len(df) <= cap:
        return df.reset_index(drop=True)
    idx = np.sort(np.random.default_rng(seed).choice(len(df), size=cap, replace=False))
    return df.iloc[idx].reset_index(drop=True)


def split_train_val(encoder_clips: pd.DataFrame, val_clips: pd.DataFrame | None, cfg: EncoderTrainConfig
                    ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Apply ``cfg.val_source`` and the clip caps -> (train clips, validation clips)."""
    if cfg.val_source == "val_subset":
        if val_clips is None or len(val_clips) == 0:
            raise StageInputError("clips artifact: val.parquet is empty; set encoder.val_source='holdout'")
        train, val = encoder_clips, val_clips
    else:
        scenes = np.array(sorted(encoder_clips["scene_name"].unique()))
        if len(scenes) < 2:
            raise StageInputError("encoder.parquet: val_source='holdout' needs >= 2 scenes")
        n_val = max(1, int(round(cfg.val_fraction * len(scenes))))
        held = set(np.random.default_rng(cfg.seed).choice(scenes, size=n_val, replace=False))
        mask = encoder_clips["scene_name"].isin(held)
        train, val = encoder_clips[~mask], encoder_clips[mask]
    return _subsample(train, cfg.max_train_clips, cfg.seed), _subsample(val, cfg.max_val_clips, cfg.seed + 1)


def run_encoder_stage(ctx: StageContext) -> dict:
    """Stage ``encoder``: train the TFSF encoder on clips/encoder.parquet; save the best-validation checkpoint.

    Parents: ``dataset`` (the dataroot), ``clips`` (encoder.parquet, val.parquet; kb.parquet as the database of
    the validation retrieval metric when ``retrieval_database="kb"``).

    Returns:
        Summary: best_val_loss, best_epoch, untrained_val_loss, select_by, best_val_retrieval_ade,
        untrained_val_retrieval_ade (metres), final_train_loss, epochs, steps,
        train_clips, val_clips, parameters, seconds, resumed_from_epoch (0 = a fresh run; resumes from the
        newest compatible checkpoint in ``ctx.checkpoint_dir``).
    """
    cfg = ctx.config
    if not isinstance(cfg, EncoderTrainConfig):
        raise StageInputError(f"encoder stage needs an EncoderTrainConfig, got {type(cfg).__name__}")
    dataroot, _version = get_dataroot(ctx.parent("dataset"))
    clips_view = ctx.parent("clips")
    encoder_clips = clips_view.read_parquet("encoder.parquet")
    val_clips = clips_view.read_parquet("val.parquet") if cfg.val_source == "val_subset" else None
    train, val = split_train_val(encoder_clips, val_clips, cfg)
    retrieval_db = clips_view.read_parquet("kb.parquet") if cfg.retrieval_database == "kb" else None
    with torch_threads(cfg.torch_threads):
        result = train_encoder(cfg, train, val, dataroot, progress=ctx.progress, checkpoint_dir=ctx.checkpoint_dir,
                               retrieval_db=retrieval_db)

    save_encoder(result.model, ctx.out_dir)
    result.curves.to_parquet(ctx.out_dir / "curves.parquet", index=False)
    render_curves(result.curves, ctx.out_dir / "curves.png")
    trained = result.curves[result.curves["epoch"] > 0]
    return {
        "best_val_loss": round(result.best_val_loss, 6),
        "best_epoch": result.best_epoch,
        "untrained_val_loss": round(float(result.curves["val_loss"].iloc[0]), 6),
        "select_by": cfg.select_by,
        "best_val_retrieval_ade": round(result.best_val_retrieval_ade, 4),
        "untrained_val_retrieval_ade": round(float(result.curves["val_retrieval_ade"].iloc[0]), 4),
        "final_train_loss": round(float(trained["train_loss"].iloc[-1]), 6),
        "epochs": cfg.epochs,
        "steps": int(trained["step"].iloc[-1]),
        "train_clips": result.train_clips,
        "val_clips": result.val_clips,
        "val_source": cfg.val_source,
        "parameters": int(sum(p.numel() for p in result.model.parameters())),
        "seconds": round(result.seconds, 1),
        "resumed_from_epoch": result.resumed_from_epoch,
    }
