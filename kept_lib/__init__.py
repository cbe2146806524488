"""KEPT's library: the stages' code (one package each), the engine that plans and stores them, and the
pipeline that wires them (kept_lib/pipeline.py). Nothing here imports Prefect."""

#: ``module:attribute`` of the KEPT pipeline definition: how the CLI, the flows and the processes that load
#: it by reference (a Prefect task, a deployment, torchrun ranks) name it, without importing every stage.
KEPT_PIPELINE = "kept_lib.pipeline:KEPT"
