"""Open-loop evaluation of KEPT: metrics, collision, baselines, the ``baselines`` / ``evaluate`` stages, report.

- ``metrics``: per-step L2, UniAD masking, NoAvg / TemAvg reduction (pure numpy).
- ``collision``: BEV occupancy grid, legacy ego footprint, exact polygon variant, the reference code's
  object-level ratio.
- ``baselines``: stay-still, CV, CV + yaw rate, retrieval mean (numpy), and what each baseline reads;
  ``mlp_baseline``: the AD-MLP-style MLPs; ``baseline_predictions``: every baseline of a subset, the file.
- ``data``: reading the parent artifacts; ``predictions``: KEPT's and the baselines' predictions to score;
  ``failures``: what counts as a failure and how it is scored; ``sample_set``: the scored sample set.
- ``scoring``: every method under every protocol; ``per_step``: the per-step / per-sample frames;
  ``tables``: the metric table, its Markdown, ``build_ablation_table``; ``summary``: the stage summary.
- ``report``: the self-contained HTML / Markdown report; ``provenance``: what a result is; ``export``: JSON
  planner outputs in and out.
- ``stage``: the adapters ``run_baselines_stage`` and ``run_evaluate_stage``.
- ``config``: ``BaselinesConfig``, ``EvaluateConfig`` and the frozen protocols (``get_protocol``).
"""

from kept_lib.evaluation.config import BaselinesConfig, EvalProtocol, EvaluateConfig, get_protocol, list_protocols

__all__ = ["BaselinesConfig", "EvalProtocol", "EvaluateConfig", "get_protocol", "list_protocols"]
