"""Open-loop evaluation of KEPT: metrics, collision, baselines, the ``baselines`` / ``evaluate`` stages, report.

- ``metrics``: per-step L2, UniAD masking, NoAvg / TemAvg reduction (pure numpy).
- ``collision``: BEV occupancy grid, legacy ego footprint, exact polygon variant, the reference code's
  object-level ratio.
- ``baselines``: stay-still, CV, CV + yaw rate, AD-MLP-style MLPs, retrieval only; ``run_baselines_stage``.
- ``stage``: ``run_evaluate_stage``, ``build_ablation_table``.
- ``report``: the self-contained HTML / Markdown report.
- ``config``: ``BaselinesConfig``, ``EvaluateConfig`` and the frozen protocols (``get_protocol``).
"""

from kept_lib.evaluation.config import BaselinesConfig, EvalProtocol, EvaluateConfig, get_protocol, list_protocols

__all__ = ["BaselinesConfig", "EvalProtocol", "EvaluateConfig", "get_protocol", "list_protocols"]
