"""numpy re-implementations of the official planning-metric code, used as oracles by the tests.

Each module is written from the published source (read, not copied) in that code's own frame and axis
order, so that it is independent of ``kept_lib.evaluation.collision`` (which works in the ego frame):

- ``uniad``: OpenDriveLab/UniAD ``planning_metrics.py`` ``PlanningMetric`` and the occupancy rasterisation
  of ``occflow_label.py`` ``GenerateOccFlowLabels`` (t0 LiDAR frame, x right, y forward).
- ``vad``: hustvl/VAD ``planner/metric_stp3.py`` ``PlanningMetric`` and ``VAD.compute_planner_metric_stp3``
  (t0 LiDAR frame; VAD's grid is an image, forward is up).
- ``stp3``: OpenDriveLab/ST-P3 ``stp3/metrics.py`` ``PlanningMetric``, its ``evaluate.py`` reduction and the
  rasterisation of ``NuscenesData.get_birds_eye_view_label`` (trajectory in the t0 LiDAR frame, grid in the
  rear-axle ego frame, x forward, y left).
- ``skimage_polygon``: scikit-image's ``draw.polygon`` rule, which the official code uses for the ego
  footprint (scikit-image is not a dependency of this project).

The official code runs on torch tensors (often float32); these oracles compute in float64. They differ
only where a coordinate lies within float32 rounding of a cell boundary.
"""
