"""The two config sections every pipeline has besides its stages: where artifacts live, how a run executes.

Neither is part of any artifact key: moving the store moves no result, and ``run`` changes how a stage runs,
not what it computes. A pipeline's config model holds them as ``store: StoreConfig`` and ``run: RunConfig``
(kept_lib/config.py; the toy pipeline's tests/assets/toy_kept/config.py); engine/config_loading.py loads it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

# The stages of KEPT that want a GPU (training, embedding, generation); the others are data and CPU work.
GPU_STAGE_DEPLOYMENT = "kept-stage/stage-gpu"  # prefect.yaml: flows/stage_flow.py on the kept-gpu pool
CPU_STAGE_DEPLOYMENT = "kept-stage/stage"  # prefect.yaml: flows/stage_flow.py on the kept-process pool
KEPT_GPU_STAGES = ("encoder", "kb", "pretrain", "stage_a", "stage_b", "stage_c", "predict")


class StoreConfig(BaseModel):
    """Where artifacts live. Not part of any artifact key (moving the store changes nothing)."""

    model_config = ConfigDict(extra="forbid")

    root: str | None = None  # artifact store root; None = $KEPT_ARTIFACTS or ./artifacts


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
    # local: every stage in this flow run's process; deployments: each stage that is not stored yet as a flow run
    # of the Prefect deployment that stage_deployments names (its work pool's workers run it; flows/dispatch.py)
    dispatch: Literal["local", "deployments"] = "local"
    # stage -> "flow/deployment" that runs it under dispatch=deployments; a stage not named goes to default_deployment
    stage_deployments: dict[str, str] = Field(default_factory=lambda: {s: GPU_STAGE_DEPLOYMENT for s in KEPT_GPU_STAGES})
    default_deployment: str = CPU_STAGE_DEPLOYMENT  # where the other stages go (the CPU pool)
