"""The dataset stage and the accessors every later stage uses to reach the nuScenes data."""

from kept_lib.dataset.dataroot import get_dataroot, get_official_splits, load_nuscenes

__all__ = ["get_dataroot", "get_official_splits", "load_nuscenes"]
