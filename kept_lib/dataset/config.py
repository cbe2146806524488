"""Configuration of the dataset stage (pydantic + stdlib only)."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kept_lib.synthetic.config import SyntheticWorldConfig


class DatasetConfig(BaseModel):
    """Where the nuScenes data comes from.

    ``source="synthetic"`` (the default) generates the embedded world into the artifact;
    ``source="nuscenes"`` points at a nuScenes dataroot on disk (v1.0-mini or v1.0-trainval, as in the
    paper) which the stage checks and references without copying.
    """

    model_config = ConfigDict(extra="forbid")

    source: Literal["synthetic", "nuscenes"] = "synthetic"  # generate the embedded world, or use real nuScenes
    dataroot: str | None = None  # nuScenes dataroot (holds samples/, maps/, <version>/); required for nuscenes
    version: str | None = None  # table folder: "v1.0-mini" / "v1.0-trainval"; synthetic: defaults to synthetic.version
    synthetic: SyntheticWorldConfig = Field(default_factory=SyntheticWorldConfig)  # the world (source=synthetic)
    spot_check_files: int = Field(200, ge=0)  # nuscenes: sample_data files checked for existence (0 = none)

    @field_validator("version")
    @classmethod
    def _version(cls, v: str | None) -> str | None:
        # the tables are read from <dataroot>/<version>/: a folder name, never a path leading elsewhere
        if v is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", v):
            raise ValueError(f"version must be a plain folder name like 'v1.0-mini', got {v[:200]!r}")
        return v

    @model_validator(mode="after")
    def _source_fields(self) -> DatasetConfig:
        if self.source == "nuscenes":
            if not self.dataroot:
                raise ValueError("dataroot is required when source='nuscenes' (the folder holding samples/ and "
                                 "the version folder, e.g. /data/sets/nuscenes)")
            if not self.version:
                raise ValueError("version is required when source='nuscenes' (e.g. 'v1.0-mini' or 'v1.0-trainval')")
        else:
            if self.dataroot is not None:
                raise ValueError("dataroot must be unset when source='synthetic' (the world is generated into the "
                                 "artifact); set source='nuscenes' to use a dataroot on disk")
            if self.version is not None and self.version != self.synthetic.version:
                raise ValueError(f"version={self.version!r} disagrees with synthetic.version="
                                 f"{self.synthetic.version!r}; set only synthetic.version for a synthetic world")
        return self

    @property
    def resolved_version(self) -> str:
        """The devkit version string the stage will load."""
        return self.version if self.source == "nuscenes" else self.synthetic.version
