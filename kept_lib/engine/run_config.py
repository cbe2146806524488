"""The two config sections every pipeline has besides its stages: where artifacts live, how a run executes.

Neither is part of any artifact key: moving the store moves no result, and ``run`` changes how a stage runs,
not what it computes. A pipeline's config model holds them as ``store: StoreConfig`` and ``run: RunConfig``
(kept_lib/config.py; the toy pipeline's tests/assets/toy_kept/config.py); engine/config_loading.py loads it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

# The stages of KEPT that want a GPU (training, embedding, generation); the others are data and CPU work.
GPU_STAGE_DEPLOYMENT = "kept-stage/stage-gpu"  # prefect.yaml: flows/stage_flow.py on the kept-gpu pool
CPU_STAGE_DEPLOYMENT = "kept-stage/stage"  # prefect.yaml: flows/stage_flow.py on the kept-process pool
KEPT_GPU_STAGES = ("encoder", "kb", "pretrain", "stage_a", "stage_b", "stage_c", "predict")


class StoreConfig(BaseModel):
    """Where artifacts live. Not part of any artifact key (moving the store changes nothing)."""

    model_config = ConfigDict(extra="forbid")

    root: str | None = None  # artifact store root; None = $KEPT_ARTIFACTS or ./artifacts


class CacheBudget(BaseModel):
    """Byte bounds of the per-stage memo caches (``kept_lib.caching.LRUCache``), in MiB per stage process.

    A cache only memoises (a hit equals a recompute), so these change speed and memory, never a result: they are
    run settings, in no artifact key. With ``loader_workers`` > 0 a stage's budget is shared by its main process
    and its workers (each gets ``budget / (workers + 1)``), so the stage's total stays within it.
    docs/data-path.md has the entry sizes and the paper-scale arithmetic.
    """

    model_config = ConfigDict(extra="forbid")

    frames: int = Field(1024, ge=0)  # encoder: decoded uint8 frames at load_scale x image_size (FrameCache; 336x336: 0.32 MiB each)
    images: int = Field(512, ge=0)  # VLM stages: decoded, resized RGB images (ImageCache; 504x280: 0.40 MiB each)
    pixels: int = Field(1024, ge=0)  # VLM stages: processed pixel_values (PixelCache; 504x280 Qwen2-VL: 3.23 MiB each)
    features: int = Field(1024, ge=0)  # predict: vision-tower outputs, on the model's device (VisionFeatureCache; 2B at 504x280: 0.53 MiB each)


class RunConfig(BaseModel):
    """How the pipeline is executed. Not part of any artifact key: it cannot change what a stage computes,
    only (``numerics``) which CPU kernels compute it, so the last digits of its floats (docs/reproducibility.md)."""

    model_config = ConfigDict(extra="forbid")

    show_progress: bool = True  # progress bars / periodic progress log lines in long stages
    publish_prefect_artifacts: bool = True  # per-stage summary markdown + lineage table in Prefect
    task_runner: Literal["sequential", "dask"] = "sequential"  # dask: fan clips/embedding/predict work out
    dask_address: str | None = None  # tcp://scheduler:8786 of an existing cluster; None = local cluster
    dask_workers: int = Field(2, ge=1)  # workers of the local Dask cluster when dask_address is None
    # native: each library's fastest kernels for this CPU (one machine repeats its numbers); reproducible: baseline
    # kernels on 1 thread, deterministic algorithms, set before torch / numpy load (the same numbers on any x86-64)
    numerics: Literal["native", "reproducible"] = "native"
    local_processes: int | None = Field(None, ge=1)  # processes a sequential-runner stage may start for independent work (the synthetic world's scenes); None = this machine's cores, at most 4
    # stage -> worker processes (a torch DataLoader, order-preserving) that prepare its training batches ahead of the
    # step; read by the LoRA stages (pretrain, stage_a/b/c) and the encoder. Not named: 0, in the stage's process.
    # The batches are the same with any count (tested), so no key holds it; docs/data-path.md sizes it per H100
    loader_workers: dict[str, int] = Field(default_factory=dict)
    cache_mib: CacheBudget = Field(default_factory=CacheBudget)  # byte bounds of the stages' memo caches
    # local: every stage in this flow run's process; deployments: each stage that is not stored yet as a flow run
    # of the Prefect deployment that stage_deployments names (its work pool's workers run it; flows/dispatch.py)
    dispatch: Literal["local", "deployments"] = "local"
    # stage -> "flow/deployment" that runs it under dispatch=deployments; a stage not named goes to default_deployment
    stage_deployments: dict[str, str] = Field(default_factory=lambda: {s: GPU_STAGE_DEPLOYMENT for s in KEPT_GPU_STAGES})
    default_deployment: str = CPU_STAGE_DEPLOYMENT  # where the other stages go (the CPU pool)

    @field_validator("loader_workers")
    @classmethod
    def _workers_non_negative(cls, v: dict[str, int]) -> dict[str, int]:
        bad = {k: n for k, n in v.items() if n < 0}
        if bad:
            raise ValueError(f"loader_workers must be >= 0, got {bad}")
        return v
