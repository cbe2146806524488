"""Per-epoch validation of the encoder under training: the contrastive loss and the retrieval metric.

Every epoch (epoch 0 = the untrained encoder), on the validation clips (clips/val.parquet, or a scene-wise
holdout; ``kept_lib.video_encoder.splits``):

- :func:`validation_loss`: the contrastive loss with fixed view parameters (the same every epoch), the
  model in eval mode and in-batch negatives only (no queue), so the numbers are comparable across epochs;
- :class:`RetrievalProbe`: the retrieval metric the kb is built for (``val_retrieval_ade``): each
  validation clip, embedded exactly as the kb stage embeds (``kept_lib.video_encoder.embed``, on frames
  decoded once), retrieves its ``retrieval_k`` nearest clips of the database (clips/kb.parquet, or the
  training clips); the mean L2 between its future and theirs (metres, lower is better), plus the effective
  rank of the validation embeddings (collapse flag).

:func:`validate` combines both and the ``select_by`` score the best checkpoint is chosen by.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.video_encoder.data import ClipViews, load_frame, normalize
from kept_lib.video_encoder.embed import clips_from_frame_features, frame_index
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import TFSFEncoder
from kept_lib.video_encoder.quality import effective_rank, futures, knn_future_ade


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


class RetrievalProbe:
    """The validation retrieval metric of a model under training, on frames decoded once.

    Queries (the validation clips) and a database (clips/kb.parquet, or the training clips) are preprocessed
    exactly as ``embed.embed_clips`` does (the uint8 resized frames are cached; ImageNet normalisation at use);
    each call embeds both with the model in eval mode and scores :func:`quality.knn_future_ade` (the futures of
    each query's k nearest database clips) and the effective rank of the query embeddings.

    Args:
        queries, database: clips tables with ``front_paths``, ``fut_x``, ``fut_y``.
        dataroot: the dataset root.
        image_size: (H, W) of the encoder.
        k: neighbours per query.
        batch_size: clips per temporal forward; frames go in batches of 8 x this.
    """

    def __init__(self, queries: pd.DataFrame, database: pd.DataFrame, dataroot: Path, image_size: tuple[int, int],
                 k: int = 1, batch_size: int = 16):
        missing = [c for c in ("fut_x", "fut_y") for t in (queries, database) if c not in t.columns]
        if missing:
            raise StageInputError(f"validation retrieval needs future columns fut_x, fut_y in the clips; "
                                  f"missing {sorted(set(missing))}")
        unique, index = frame_index(pd.concat([queries[["front_paths"]], database[["front_paths"]]],
                                              ignore_index=True))
        size = tuple(image_size)
        rooted = RootedPaths(dataroot)
        self.frames = torch.stack([load_frame(rooted.join(p, "clip field front_paths"), size)
                                   for p in unique])  # (F, 3, H, W) uint8
        self.query_index, self.db_index = index[:len(queries)], index[len(queries):]
        self.query_fut = futures(queries["fut_x"], queries["fut_y"])  # (Nq, 6, 2)
        self.db_fut = futures(database["fut_x"], database["fut_y"])  # (Nd, 6, 2)
        self.k = min(k, len(database))
        self.batch_size = batch_size

    @torch.inference_mode()
    def __call__(self, model: TFSFEncoder) -> dict[str, float]:
        """-> {"val_retrieval_ade": metres (lower is better), "val_eff_rank": of the query embeddings}."""
        was_training = model.training
        model.eval()
        step = 8 * self.batch_size
        feats = torch.cat([model.forward_frames(normalize(self.frames[i:i + step]))
                           for i in range(0, len(self.frames), step)])  # (F, C')
        q = clips_from_frame_features(model, feats, self.query_index, self.batch_size)
        db = clips_from_frame_features(model, feats, self.db_index, self.batch_size)
        model.train(was_training)
        return {"val_retrieval_ade": knn_future_ade(q, self.query_fut, db, self.db_fut, self.k),
                "val_eff_rank": effective_rank(q.astype(np.float64))}


def validate(model: TFSFEncoder, data: ClipViews, loss_fn: HardNegativeInfoNCE, probe: RetrievalProbe,
             cfg: EncoderTrainConfig) -> dict[str, float]:
    """One epoch's validation: val_loss, val_retrieval_ade, val_eff_rank, and ``score``, the ``cfg.select_by``
    entry (lower is better) the saved checkpoint is chosen by."""
    out = {"val_loss": validation_loss(model, data, loss_fn, cfg.batch_size, cfg.batch_sampler), **probe(model)}
    return {**out, "score": out["val_retrieval_ade"] if cfg.select_by == "val_retrieval" else out["val_loss"]}
