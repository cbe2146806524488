"""The KEPT pipeline, top to bottom.

Run it:
    kept run                                  # the embedded default (synthetic world, tiny Qwen2-VL)
    kept run --config configs/nuscenes.yaml   # real nuScenes + local Qwen2-VL weights
    kept run encoder.epochs=5 --force kb      # override a value, recompute one stage

Every call below is one stage: it reuses the artifact whose key (code + config + parents) already sits
in the store, or computes it. Stages the configuration switches off (e.g. ``stage_a.enabled=false``)
return None, and the next stage reads the last enabled one instead.
"""

from __future__ import annotations

from prefect import flow

import tasks.stages as t
from flows.runner import PipelineRun

KEPT = "kept_lib.graph:KEPT"


@flow(name="kept-pipeline", log_prints=True, persist_result=False)
def kept_pipeline(
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: list[str] | None = None,
    until: str | None = None,
) -> dict:
    """Run (or reuse) every stage of KEPT, or those needed for ``until``."""
    run = PipelineRun.start(KEPT, config_files or [], overrides or [], force or [], until, command="kept-pipeline")
    with run.failing_marks_record():
        dataset = run.stage(t.dataset)
        split = run.stage(t.split, dataset)
        clips = run.stage(t.clips, dataset, split)
        encoder = run.stage(t.encoder, dataset, clips)
        kb = run.stage(t.kb, dataset, clips, encoder)
        retrieve = run.stage(t.retrieve, kb, clips)
        backbone = run.stage(t.backbone)
        stage_a = run.stage(t.stage_a, backbone, dataset, clips)
        stage_b = run.stage(t.stage_b, stage_a or backbone, dataset, clips)
        stage_c = run.stage(t.stage_c, stage_b or stage_a or backbone, dataset, clips, retrieve)
        predict = run.stage(t.predict, stage_c, dataset, clips, retrieve)
        baselines = run.stage(t.baselines, clips, retrieve)
        run.stage(t.evaluate, predict, baselines, clips, dataset)
    return run.finish()
