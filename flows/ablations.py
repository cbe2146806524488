"""Ablation flows (paper Tables 3–7): run the pipeline once per variant, reusing cached artifacts.

    kept ablate stages                    # Stage A / Stage B on-off (Table 3)
    kept ablate top_k                     # K = 0..4 exemplars at inference (Table 4)
    kept ablate retrieval                 # retrieval strategies (Table 5; latency + recall in retrieve)
    kept ablate encoder                   # spatial-only / frequency-only / full TFSF (Table 6)
    kept ablate backbones --backbone /models/Qwen2-VL-2B-Instruct --backbone /models/Qwen2.5-VL-3B-Instruct

Each variant is a subflow run of the pipeline with a few overrides; only the stages those overrides reach
recompute. The table is stored as an ``ablation`` artifact and published to Prefect.
"""

from __future__ import annotations

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact

from flows.pipeline import kept_pipeline
from kept_lib.ablations import variants, write_ablation
from kept_lib.store import ArtifactStore


@flow(name="kept-ablation", log_prints=True)
def ablation_flow(
    ablation: str,
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    backbones: list[str] | None = None,
    strategies: list[str] | None = None,
) -> dict:
    """Run every variant of ``ablation`` and store the comparison table."""
    runs = []
    for variant in variants(ablation, backbones, strategies):
        get_run_logger().info("ablation %s: variant %s", ablation, variant.labels)
        result = kept_pipeline(config_files or [], [*(overrides or []), *variant.overrides])
        stages = result["stages"]
        store_root = result.get("store_root")
        extra = {}
        runs.append({"labels": variant.labels, "evaluate": stages["evaluate"]["key"], "extra": extra,
                     "predict": stages["predict"]["key"], "retrieve": stages["retrieve"]["key"]})
    store = ArtifactStore(store_root)
    for r in runs:  # inference time and retrieval latency beside the metrics, as in the paper's tables
        pred = store.view("predict", r.pop("predict")).summary
        ret = store.view("retrieve", r.pop("retrieve")).summary
        for k in ("mean_latency_s", "latency_s_mean", "seconds_per_sample"):
            if k in pred:
                r["extra"]["Avg. Inf. Time (s)"] = pred[k]
                break
        if ablation == "retrieval":
            for k, v in ret.items():
                if "p50" in k and isinstance(v, (int, float)):
                    r["extra"][k] = v
    path, status = write_ablation(store, ablation, runs)
    create_markdown_artifact(key=f"kept-ablation-{ablation.replace('_', '-')}", markdown=(path / "table.md").read_text(),
                             description=f"ablation {ablation} ({status})")
    return {"ablation": ablation, "artifact": str(path), "status": status}
