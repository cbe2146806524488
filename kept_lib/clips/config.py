"""Typed configs of the ``split`` and ``clips`` stages.

Defaults are the embedded demo (the synthetic world); the same defaults are right for nuScenes
trainval. This module imports only pydantic and the standard library, so the flow signature and
``prefect.yaml`` can validate against it without pulling in numpy or the devkit.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: The four subsets drawn from the official *train* scenes, in the order they are filled.
TRAIN_SUBSETS: tuple[str, ...] = ("encoder", "finetune", "kb", "val")
#: Every subset a clips artifact holds; ``test`` is the official *val* split.
ALL_SUBSETS: tuple[str, ...] = (*TRAIN_SUBSETS, "test")


class SplitConfig(BaseModel):
    """Scene-level split of the official train scenes into encoder / finetune / kb / val, plus test.

    The proportions are relative weights on the number of *samples* (keyframes) a subset receives,
    not on the number of scenes, because the paper states its subsets in samples (10k / 10k / 10k /
    4k of about 34k). Whole scenes are assigned, so the achieved shares are close to, not exactly,
    the weights; split.json records both.
    """

    model_config = ConfigDict(extra="forbid")

    proportions: dict[str, float] = Field(
        default_factory=lambda: {"encoder": 10000.0, "finetune": 10000.0, "kb": 10000.0, "val": 4000.0}
    )  # relative sample weights per train subset (paper: 10k/10k/10k/4k); 0 leaves a subset empty
    seed: int = 0  # seeds the scene shuffle; the split is a pure function of (scene list, seed, proportions)
    eval_split: str = "val"  # official split that becomes the held-out `test` subset; only "val" has annotations

    @field_validator("proportions")
    @classmethod
    def _check_proportions(cls, v: dict[str, float]) -> dict[str, float]:
        if set(v) != set(TRAIN_SUBSETS):
            raise ValueError(
                f"proportions must have exactly the keys {list(TRAIN_SUBSETS)}, got {sorted(v)}"
            )
        bad = {k: w for k, w in v.items() if not (w >= 0.0)}  # also catches NaN
        if bad:
            raise ValueError(f"proportions must be >= 0 (a weight), got {bad}")
        if sum(v.values()) <= 0.0:
            raise ValueError("proportions must not all be 0: no train subset would receive a scene")
        # Fixed key order so the resolved config (and so the artifact key) does not depend on YAML order.
        return {k: float(v[k]) for k in TRAIN_SUBSETS}

    @field_validator("eval_split")
    @classmethod
    def _check_eval_split(cls, v: str) -> str:
        if v == "test":
            raise ValueError(
                "eval_split='test' is refused: the official nuScenes test split ships without annotations "
                "(no ego future to score, no agent boxes), so open-loop planning metrics cannot be computed "
                "on it. Use eval_split='val', the held-out split every planning paper reports on."
            )
        if v != "val":
            raise ValueError(f"eval_split must be 'val' (the official val split), got {v!r}")
        return v


class ClipsConfig(BaseModel):
    """Clip extraction: which keyframe windows become clips, and what each row carries.

    A clip is a keyframe t0 with ``history_frames`` earlier and ``future_frames`` later keyframes of
    the same scene. Both lengths are fixed by the data contract (docs/contracts.md) and validated
    here rather than silently accepted, so a typo cannot produce Parquet files that break every
    downstream reader.
    """

    model_config = ConfigDict(extra="forbid")

    history_frames: int = 6  # keyframes before t0 (t0-3.0 ... t0-0.5 s at 2 Hz); the contract fixes 6
    future_frames: int = 6  # keyframes after t0 (+0.5 ... +3.0 s); the contract fixes 6
    stride: int = Field(1, ge=1)  # t0 step for encoder / finetune / kb / val / test: 1 = every keyframe (overlapping clips)
    finetune_sft_stride: int = Field(7, ge=1)  # t0 step for finetune_sft (Stage C): 7 = non-overlapping 7-frame inputs
    pose_channel: Literal["LIDAR_TOP", "CAM_FRONT"] = "LIDAR_TOP"  # whose keyframe ego_pose is "the" ego pose
    navigation: Literal["command", "waypoint", "none"] = "command"  # what nav_* holds; command/waypoint leak GT
    command_threshold_m: float = Field(2.0, gt=0)  # |y| at the last future step beyond which the command turns (UniAD: 2 m)
    waypoint_steps: int = Field(6, ge=1)  # navigation="waypoint": GT ego position this many keyframes ahead (capped at scene end)
    require_full_future: bool = True  # False keeps test t0s with < future_frames later keyframes (fut_valid False)
    on_missing_image: Literal["fail", "skip", "ignore"] = "fail"  # missing or corrupt image: fail raises naming the path; skip drops the clip (counted); ignore checks nothing
    verify_images: Literal["none", "header", "decode"] = "header"  # header: JPEG/PNG start and end markers (2 small reads per file, fine at trainval scale); decode: full PIL decode (thorough, ~10 ms per nuScenes image)
    on_unknown_category: Literal["fail", "unknown"] = "fail"  # annotation category outside the nuScenes taxonomy: fail names it; unknown maps it to "unknown" (counted; not in the collision grid)
    eval_agents_subsets: list[str] = Field(default_factory=lambda: ["val", "test"])  # subsets with future agents
    vqa_subsets: list[str] = Field(default_factory=lambda: ["finetune", "val"])  # subsets whose t0 objects feed Stage A (finetune: training, val: its validation loss)
    vqa_max_distance_m: float = Field(50.0, gt=0)  # objects farther than this from the ego are not VQA rows (nuScenes det range)
    vqa_min_visibility: int = Field(2, ge=1, le=4)  # nuScenes visibility level 1..4 (0-40/40-60/60-80/80-100 %); keep >= this
    vqa_min_box_px: float = Field(4.0, ge=0)  # drop objects whose clipped 2D box is thinner than this many pixels

    @field_validator("history_frames")
    @classmethod
    def _check_history(cls, v: int) -> int:
        if v != 6:
            raise ValueError(
                f"history_frames must be 6 (7 CAM_FRONT frames t0-3.0 ... t0 per docs/contracts.md), got {v}"
            )
        return v

    @field_validator("future_frames")
    @classmethod
    def _check_future(cls, v: int) -> int:
        if v != 6:
            raise ValueError(f"future_frames must be 6 (+0.5 ... +3.0 s per docs/contracts.md), got {v}")
        return v

    @field_validator("eval_agents_subsets", "vqa_subsets")
    @classmethod
    def _check_subsets(cls, v: list[str], info) -> list[str]:
        unknown = sorted(set(v) - set(ALL_SUBSETS))
        if unknown:
            raise ValueError(f"{info.field_name} has unknown subsets {unknown}; known: {list(ALL_SUBSETS)}")
        # Canonical order and no duplicates, so equal configs hash to equal artifact keys.
        return [s for s in ALL_SUBSETS if s in v]

    @model_validator(mode="after")
    def _check_waypoint_horizon(self) -> ClipsConfig:
        if self.navigation == "waypoint" and self.waypoint_steps > 2 * self.future_frames + 1:
            # Beyond ~6.5 s the "waypoint" is mostly the scene's last pose (scenes are 20 s); refuse
            # instead of silently returning the same capped point for most clips.
            raise ValueError(
                f"waypoint_steps={self.waypoint_steps} is too far ahead; use at most {2 * self.future_frames + 1}"
            )
        return self
