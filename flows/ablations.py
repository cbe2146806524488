"""Ablation flows (paper Tables 3–7): run the pipeline once per variant, reusing cached artifacts.

    kept ablate stages                    # Stage A / Stage B on-off (Table 3)
    kept ablate top_k                     # K = ablations.top_ks exemplars at inference (Table 4)
    kept ablate retrieval                 # retrieve.strategy = ablations.retrieval_strategies (Table 5)
    kept ablate encoder                   # ablations.encoder_variants of the TFSF encoder (Table 6)
    kept ablate backbones                 # vlm.model = ablations.backbones (Table 7), or, replacing the list:
    kept ablate backbones --backbone /models/Qwen2-VL-2B-Instruct --backbone /models/Qwen2.5-VL-3B-Instruct

Each variant is a subflow run of the pipeline with a few overrides; only the stages those overrides reach
recompute. The variant lists are the config's ``ablations`` section (``kept_lib.ablations.AblationsConfig``).
The table is stored as an ``ablation`` artifact and published to Prefect.
"""

from __future__ import annotations

import time

from prefect import get_run_logger
from prefect.artifacts import create_markdown_artifact

from flows.console import status_counts
from flows.kept_flow import kept_flow
from flows.pipeline import kept_pipeline
from kept_lib import KEPT_PIPELINE
from kept_lib.ablations import ablation_variants, write_ablation
from kept_lib.engine.dag import load_definition
from kept_lib.engine.execute import say, stage_lines_off
from kept_lib.engine.store import ArtifactStore


@kept_flow(name="kept-ablation", log_prints=True, persist_result=False)
def ablation_flow(ablation: str, config_files: list[str] | None = None, overrides: list[str] | None = None) -> dict:
    """Run every variant of ``ablation`` (lists from the config's ``ablations`` section) and store the table."""
    base = load_definition(KEPT_PIPELINE).load_config(config_files or [], overrides or [])
    runs, store_root = [], None
    for variant in ablation_variants(ablation, base):
        get_run_logger().info("ablation %s: variant %s", ablation, variant.labels)
        started = time.perf_counter()
        with stage_lines_off():  # one console line per variant, not thirteen
            result = kept_pipeline(config_files or [], [*(overrides or []), *variant.overrides])
        labels = ", ".join(f"{k}={v}" for k, v in variant.labels.items())
        computed = [n for n, ref in result["stages"].items() if ref["status"] != "reused"]
        say(f"  {labels}: {status_counts(result['stages'])}{' (' + ', '.join(computed) + ')' if computed else ''}"
            f" in {time.perf_counter() - started:.1f} s")
        runs.append({"labels": variant.labels, "stages": {n: ref["key"] for n, ref in result["stages"].items()}})
        store_root = result["store_root"]
    path, status = write_ablation(ArtifactStore(store_root), ablation, runs)
    create_markdown_artifact(key=f"kept-ablation-{ablation.replace('_', '-')}", markdown=(path / "table.md").read_text(),
                             description=f"ablation {ablation} ({status})")
    return {"ablation": ablation, "artifact": str(path), "status": status}
