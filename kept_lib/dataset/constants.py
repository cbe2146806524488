"""The nuScenes facts that every stage shares, in one place (as nuscenes-devkit's ``eval/*/constants.py``).

The real-data path owns them: clip extraction, the prompts, the output contract and the evaluation read
them from here, and the synthetic world imports them to look like nuScenes, never the other way round.
Only the standard library: every stage may import this module at no cost.
"""

from __future__ import annotations

#: The 13 tables (``<version>/<name>.json``) of a nuScenes release.
TABLE_NAMES: tuple[str, ...] = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
    "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)

#: The camera of a clip's 7 history frames (t0-3.0 ... t0), the first of ``SURROUND_CAMERAS``.
FRONT_CAMERA = "CAM_FRONT"

#: The six surround cameras at t0, in the order of the clips' ``surround_paths`` and of Stage B's prompt.
SURROUND_CAMERAS: tuple[str, ...] = (
    FRONT_CAMERA,
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

#: The sensor whose frame the nuScenes planning protocols score in (UniAD, VAD, ST-P3).
LIDAR_CHANNEL = "LIDAR_TOP"

#: Seconds relative to t0 of a clip's 7 front frames and history poses, oldest first (the 2 Hz keyframes of
#: the last 3 s and t0 itself).
HISTORY_TIMES_S: tuple[float, ...] = (-3.0, -2.5, -2.0, -1.5, -1.0, -0.5, 0.0)

#: Seconds after t0 of the six future waypoints: the 2 Hz keyframes of the next 3 s. A clip stores its
#: future at these times, the model answers one waypoint per time (``vlm.contract``), the metrics score them.
FUTURE_TIMES_S: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)

#: The 23 annotated nuScenes categories (names as in v1.0 ``category.json``; short descriptions).
CATEGORIES: dict[str, str] = {
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "human.pedestrian.wheelchair": "Wheelchairs.",
    "human.pedestrian.stroller": "Strollers.",
    "human.pedestrian.personal_mobility": "Personal mobility devices.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.construction_worker": "Construction worker.",
    "animal": "All animals.",
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.motorcycle": "Gasoline or electric powered 2-wheeled vehicle.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle.",
    "vehicle.bus.bendy": "Bendy bus subcategory.",
    "vehicle.bus.rigid": "Rigid bus subcategory.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.construction": "Vehicles primarily designed for construction.",
    "vehicle.emergency.ambulance": "All types of ambulances.",
    "vehicle.emergency.police": "All types of police vehicles.",
    "vehicle.trailer": "Any vehicle trailer.",
    "movable_object.barrier": "Temporary road barrier placed in the scene.",
    "movable_object.trafficcone": "All types of traffic cone.",
    "movable_object.pushable_pullable": "Objects that a pedestrian may push or pull.",
    "movable_object.debris": "Movable object that is left on the driveable surface.",
    "static_object.bicycle_rack": "Area or device intended to park or secure the bicycles in a row.",
}

#: Every category name of the nuScenes taxonomy: the 23 annotated classes of v1.0 plus the 9 that
#: the lidarseg release added to category.json (never used by a box, but legal in the table).
NUSCENES_CATEGORIES: frozenset[str] = frozenset(CATEGORIES) | {
    "noise", "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
}

__all__ = ["CATEGORIES", "FRONT_CAMERA", "FUTURE_TIMES_S", "HISTORY_TIMES_S", "LIDAR_CHANNEL", "NUSCENES_CATEGORIES", "SURROUND_CAMERAS", "TABLE_NAMES"]
