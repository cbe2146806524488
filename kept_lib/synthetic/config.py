"""Configuration of the embedded synthetic driving world (pydantic + stdlib only)."""

from __future__ import annotations

import re

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# Smallest scene that still makes a KEPT clip (6 past + t0 + 6 future keyframes) is 13 keyframes;
# the generator itself only needs two keyframes (a prev/next chain), tests use 8.
_MIN_KEYFRAMES = 2


class SyntheticWorldConfig(BaseModel):
    """Size, look and randomness of the synthetic nuScenes-format world.

    The defaults are the embedded demo world (``SyntheticWorldConfig.demo()``): 40 scenes of 40 keyframes
    (20 s at 2 Hz), six 192x108 cameras. Real nuScenes: 850 trainval scenes of ~40 keyframes, 1600x900.
    """

    model_config = ConfigDict(extra="forbid")

    seed: int = 0  # master seed; every scene draws its own generator from (seed, scene index)
    n_scenes: int = Field(40, ge=1, le=9999)  # scenes in the world (nuScenes trainval: 850); names are scene-NNNN
    n_val_scenes: int = 8  # of those, scenes in the official 'val' split (the last ones; trainval: 150)
    scene_keyframes: int = Field(40, ge=_MIN_KEYFRAMES)  # keyframes per scene (>= 2: a prev/next chain) at 2 Hz (40 = 19.5 s, like nuScenes' ~20 s scenes)
    image_width: int = Field(192, ge=16, le=4096)  # camera image width in pixels (nuScenes: 1600)
    image_height: int = Field(108, ge=16, le=4096)  # camera image height in pixels (nuScenes: 900)
    jpeg_quality: int = Field(85, ge=1, le=95)  # JPEG quality of the camera images (PIL's useful range 1..95)
    render_images: bool = True  # False: metadata-only world (tables, map masks; no camera/lidar files)
    version: str = "v1.0-synth"  # name of the table folder, i.e. the devkit's `version` argument
    agent_density: float = Field(1.0, ge=0.0, le=5.0)  # multiplier on background traffic, parked cars and pedestrians per 100 m
    night_fraction: float = Field(0.15, ge=0.0, le=1.0)  # share of scenes driven at night
    dusk_glare_fraction: float = Field(0.1, ge=0.0, le=1.0)  # share of scenes with a low sun (glare), day only
    rain_fraction: float = Field(0.15, ge=0.0, le=1.0)  # share of scenes in rain (darker, fog, streaks)
    lidar_rings: int = Field(8, ge=1)  # LIDAR_TOP elevation rings (nuScenes: 32); sets num_lidar_pts resolution
    lidar_azimuth_steps: int = Field(180, ge=1)  # LIDAR_TOP rays per ring (nuScenes: ~1000)
    annotation_radius_m: float = Field(60.0, gt=0)  # agents within this distance of the ego are annotated

    @field_validator("version")
    @classmethod
    def _version(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", v):
            raise ValueError(f"version must be a plain folder name like 'v1.0-synth', got {v!r}")
        return v

    @model_validator(mode="after")
    def _val_split(self) -> SyntheticWorldConfig:
        if not 0 <= self.n_val_scenes < self.n_scenes:
            raise ValueError(
                f"n_val_scenes must be in [0, n_scenes) so that the train split is not empty; "
                f"got n_val_scenes={self.n_val_scenes}, n_scenes={self.n_scenes}"
            )
        return self

    @classmethod
    def demo(cls) -> SyntheticWorldConfig:
        """The embedded default world: 40 scenes x 40 keyframes (32 train / 8 val), 192x108 images."""
        return cls()

    @classmethod
    def trainval_metadata(cls) -> SyntheticWorldConfig:
        """A trainval-sized world for scale benchmarks: 850 scenes x 40 keyframes (700/150), no images."""
        return cls(n_scenes=850, n_val_scenes=150, scene_keyframes=40, render_images=False)

    @classmethod
    def tiny(cls) -> SyntheticWorldConfig:
        """A world for unit tests: 2 scenes x 8 keyframes, 64x36 images, few lidar rays."""
        return cls(
            n_scenes=2,
            n_val_scenes=1,
            scene_keyframes=8,
            image_width=64,
            image_height=36,
            lidar_rings=4,
            lidar_azimuth_steps=90,
        )
