"""Typed configs of the ``baselines`` and ``evaluate`` stages, and the named, frozen eval protocols.

An eval protocol is data, like nuScenes' ``predict_2020_icra.json``: one frozen JSON file per name
under ``kept_lib/evaluation/protocols/``. A new protocol gets a new name; a preset is never edited in
place. ``get_protocol("uniad_noavg")`` loads one. See docs/evaluation.md for what each switch means.

This module imports only pydantic and the standard library.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

PROTOCOL_DIR = Path(__file__).with_name("protocols")

BaselineMethod = Literal[
    "stay_still",
    "constant_velocity_current_speed",
    "constant_velocity_last_displacement",
    "constant_velocity_yaw_rate",
    "ego_mlp",
    "traj_mlp",
    "retrieval_top1",
    "retrieval_mean_topk",
]

BASELINE_METHODS: tuple[str, ...] = get_args(BaselineMethod)
"""Every baseline ``run_baselines_stage`` can produce, in table order."""


class EvalProtocol(BaseModel):
    """One named open-loop planning protocol (frozen). Fields mirror planning-metrics.md §6.

    The grid fields reproduce each official implementation's frame and axis order (docs/evaluation.md
    §Collision variants); tests/kept_lib/evaluation/oracles/ re-implement the official functions.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str  # file stem under protocols/, e.g. "uniad_noavg"
    description: str  # one sentence saying what the protocol reproduces
    horizon_mode: Literal["noavg", "temavg"]  # noavg: value at step 2k; temavg: mean of steps 1..2k
    sample_filter: Literal["all_masked", "complete_future", "valid_steps"]  # all clips + masks (UniAD), complete futures only (VAD, ST-P3), or all clips with each step averaged over the clips that have it (KEPT authors' eval_L2.py)
    trajectory_point: Literal["future_lidar_origin", "uniad_sdc_box", "rear_axle"]  # the scored point: each future LIDAR_TOP origin in the t0 LiDAR frame (VAD, ST-P3), UniAD's pseudo ego box bottom centre there (0.78 m down the future sensor's z axis), or the rear-axle waypoint (the *_rear_axle variants, the KEPT authors)
    collision_metric: Literal["grid", "object_level"] = "grid"  # grid: per-sample BEV footprint hits; object_level: the KEPT authors' eval_collision.py (cumulative colliding / annotated boxes)
    vehicle_categories: tuple[str, ...] = Field(min_length=1)  # nuScenes category-name prefixes of the vehicles in the grid
    include_pedestrians: bool  # occupancy grid: also every ``human.*`` box (ST-P3, VAD) or not (UniAD)
    any_collision_so_far: bool  # BEV-Planner: Col@k = share of samples with any hit at steps <= 2k
    grid_origin: Literal["lidar", "rear_axle"]  # grid centre: the t0 LIDAR_TOP origin (UniAD, VAD) or the ego pose (ST-P3)
    grid_rows: Literal["forward", "backward"]  # row index grows forward (UniAD, ST-P3) or backward (VAD image rows: forward shift rounds up)
    grid_cols: Literal["left", "right"]  # column index grows to the left (ST-P3: ego y) or right (UniAD, VAD: LiDAR x)
    lidar_ahead_m: float = Field(ge=0)  # LIDAR_TOP origin ahead of the rear axle, 0.985793 m in nuScenes
    grid_resolution_m: float = Field(gt=0)  # BEV cell size, 0.5 m in every legacy protocol
    grid_half_extent_m: float = Field(gt=0)  # grid covers [-h, h] m on both axes (200 cells at 0.5 m)
    ego_length_m: float = Field(gt=0)  # ego footprint length, 4.084 m (nuScenes Renault Zoe)
    ego_width_m: float = Field(gt=0)  # ego footprint width, 1.85 m
    ego_box_center_ahead_m: float  # footprint centre ahead of the trajectory point in the grid, 0.5 m in the legacy code
    object_level_categories: tuple[str, ...] = ("vehicle", "human", "animal", "movable_object")  # object_level: category-name prefixes counted
    object_level_inflate_m: float = Field(default=0.1, ge=0)  # object_level: grown on every side of the ego and each box (--inflate)
    object_level_height_overlap: bool = False  # object_level: a box counts only if it also overlaps the ego in height (the script's default; its README runs --ignore-z, i.e. False)
    ego_height_m: float = Field(default=1.5, gt=0)  # object_level height test: ego box this tall, centred at the t0 ego pose's height

    @property
    def forward_rounding(self) -> str:
        """How a waypoint's forward displacement snaps to whole cells: ``floor``, or ``ceil`` on backward rows (VAD)."""
        return "floor" if self.grid_rows == "forward" else "ceil"

    @property
    def n_cells(self) -> int:
        """Cells per grid axis (200 for ±50 m at 0.5 m)."""
        return int(round(2 * self.grid_half_extent_m / self.grid_resolution_m))


def list_protocols() -> list[str]:
    """Names of every frozen protocol shipped in ``protocols/``."""
    return sorted(p.stem for p in PROTOCOL_DIR.glob("*.json"))


@lru_cache(maxsize=None)
def get_protocol(name: str) -> EvalProtocol:
    """Load the frozen protocol ``name``.

    Raises:
        ValueError: no protocol of that name exists, or its file disagrees with its name.
    """
    path = PROTOCOL_DIR / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"unknown eval protocol {name!r}; known: {list_protocols()}")
    proto = EvalProtocol.model_validate(json.loads(path.read_text(encoding="utf-8")))
    if proto.name != name:
        raise ValueError(f"protocol file {path.name} names itself {proto.name!r}")
    return proto


class EgoMLPConfig(BaseModel):
    """The AD-MLP-style ego MLP (history + ego status → 6 future waypoints)."""

    model_config = ConfigDict(extra="forbid")

    train_subset: str = "finetune"  # clips subset it is trained on (never the evaluated one)
    hidden_dim: int = Field(default=128, ge=8)  # width of each hidden layer
    n_hidden_layers: int = Field(default=2, ge=1, le=8)  # number of hidden Linear+ReLU blocks
    epochs: int = Field(default=300, ge=1)  # full passes over the training clips
    batch_size: int = Field(default=256, ge=1)  # minibatch size
    lr: float = Field(default=1e-3, gt=0)  # AdamW learning rate
    weight_decay: float = Field(default=1e-4, ge=0)  # AdamW weight decay
    seed: int = 0  # torch seed for init and shuffling (the result is deterministic on CPU)


class BaselinesConfig(BaseModel):
    """Config of the ``baselines`` stage (section ``baselines``)."""

    model_config = ConfigDict(extra="forbid")

    subsets: list[str] = Field(default_factory=lambda: ["test"])  # clip subsets to predict for
    methods: list[BaselineMethod] = Field(default_factory=lambda: list(BASELINE_METHODS))  # baselines to run

    @field_validator("methods", mode="before")
    @classmethod
    def _unambiguous_cv(cls, v):
        return refuse_ambiguous_cv(v, "methods")
    retrieval_mean_k: int | None = Field(default=None, ge=1)  # K of "mean of top-K"; None: every neighbour retrieved
    yaw_rate_eps: float = Field(default=1e-3, gt=0)  # |yaw rate| (rad/s) below which CV+yaw rate is straight CV
    mlp: EgoMLPConfig = Field(default_factory=EgoMLPConfig)  # both MLP baselines (ego_mlp, traj_mlp)

    @field_validator("subsets")
    @classmethod
    def _subsets_nonempty(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"subsets: need at least one subset and no duplicates, got {v}")
        return v

    @field_validator("methods")
    @classmethod
    def _methods_nonempty(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"methods: need at least one baseline and no duplicates, got {v}")
        return v

    @model_validator(mode="after")
    def _mlp_not_on_eval(self) -> BaselinesConfig:
        uses_mlp = {"ego_mlp", "traj_mlp"} & set(self.methods)
        if uses_mlp and self.mlp.train_subset in self.subsets:
            raise ValueError(
                f"mlp.train_subset: {self.mlp.train_subset!r} is also a predicted subset {self.subsets}; "
                "the MLP would be scored on its own training clips"
            )
        return self


FailurePolicy = Literal["stay_still", "constant_velocity_current_speed", "constant_velocity_last_displacement", "exclude"]

#: The name both constant-velocity variants used to share; refused with the two names to choose from.
_AMBIGUOUS_CV = "constant_velocity"


def refuse_ambiguous_cv(v, field: str):
    """Refuse the old name ``constant_velocity`` (which of the two baselines?) with a message naming both."""
    if v == _AMBIGUOUS_CV or (isinstance(v, list) and _AMBIGUOUS_CV in v):
        raise ValueError(
            f"{field}: 'constant_velocity' is ambiguous; use 'constant_velocity_current_speed' (the t0 speed "
            "along +x, reads the ego status) or 'constant_velocity_last_displacement' (the last 0.5 s "
            "displacement repeated, past positions only)"
        )
    return v


class EvaluateConfig(BaseModel):
    """Config of the ``evaluate`` stage (section ``evaluate``)."""

    model_config = ConfigDict(extra="forbid")

    subset: str = "test"  # evaluated clips subset (test = official val split, held out)
    protocols: list[str] = Field(default_factory=lambda: ["uniad_noavg", "stp3_temavg", "kept_authors"])  # frozen protocol names
    include_pedestrians: bool | None = None  # override the protocols' occupancy classes; None: each protocol's own
    failure_policy: FailurePolicy = "stay_still"  # what every KEPT failure (not parsed from the model's own text, predict's fallback included) is scored as; "exclude" drops it from every method's sample set and reports it
    max_abs_position_m: float = Field(default=180.0, gt=0)  # a KEPT (or scored file's) waypoint with |x| or |y| above this is a failure ("out_of_range"); 3 s at 60 m/s, like predict.bounds
    sample_set: Literal["predicted", "subset"] = "predicted"  # predicted: the subset's clips the predict stage ran on; subset: all (unpredicted = failed)
    methods: list[str] | None = None  # baselines to include (None: every file in the baselines artifact)
    kept_label: str = "KEPT"  # table row name of the predict artifact
    exact_collision: bool = True  # also score the oriented-box polygon-intersection variant
    object_level_ratio: bool = True  # also compute KEPT-reference object-level cumulative ratio (comparison only)
    object_level_categories: list[str] = Field(
        default_factory=lambda: ["vehicle", "human", "animal", "movable_object"]
    )  # category-name prefixes the reference code counts
    object_level_inflate_m: float = Field(default=0.1, ge=0)  # the reference code's box inflation on ego and agents
    n_report_clips: int = Field(default=4, ge=0, le=50)  # clips drawn in the report (spread over KEPT's error)
    report_clip_ids: list[str] = Field(default_factory=list)  # explicit clips for the report (take precedence)
    report_overlay_methods: list[str] = Field(default_factory=lambda: ["constant_velocity_current_speed"])  # baselines drawn beside KEPT in the BEV

    @field_validator("failure_policy", "report_overlay_methods", "methods", mode="before")
    @classmethod
    def _unambiguous_cv(cls, v, info):
        return refuse_ambiguous_cv(v, info.field_name)

    @field_validator("protocols")
    @classmethod
    def _known_protocols(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"protocols: need at least one protocol and no duplicates, got {v}")
        known = list_protocols()
        unknown = [p for p in v if p not in known]
        if unknown:
            raise ValueError(f"protocols: unknown {unknown}; known frozen presets: {known}")
        return v

    @field_validator("object_level_categories")
    @classmethod
    def _categories_nonempty(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("object_level_categories: need at least one category prefix")
        return v
