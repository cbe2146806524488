"""Which clips the encoder trains on and which validate it: ``cfg.val_source`` and the seeded clip caps."""

from __future__ import annotations

import numpy as np
import pandas as pd

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.config import EncoderTrainConfig


def subsample(df: pd.DataFrame, cap: int | None, seed: int) -> pd.DataFrame:
    """At most ``cap`` rows of ``df`` (None = all), a seeded choice kept in file order; index reset."""
    if cap is None or len(df) <= cap:
        return df.reset_index(drop=True)
    idx = np.sort(np.random.default_rng(seed).choice(len(df), size=cap, replace=False))
    return df.iloc[idx].reset_index(drop=True)


def split_train_val(encoder_clips: pd.DataFrame, val_clips: pd.DataFrame | None, cfg: EncoderTrainConfig
                    ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Apply ``cfg.val_source`` and the clip caps -> (train clips, validation clips).

    ``val_source="val_subset"``: ``val_clips`` (clips/val.parquet) validate; ``"holdout"``: a seeded
    scene-wise ``val_fraction`` of ``encoder_clips``. Then at most ``max_train_clips`` / ``max_val_clips``.
    """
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
    return subsample(train, cfg.max_train_clips, cfg.seed), subsample(val, cfg.max_val_clips, cfg.seed + 1)
