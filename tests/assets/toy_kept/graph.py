from kept_lib.pipeline import PipelineDefinition, StageGraph, StageSpec
from toy_kept.config import ToyConfig

TOY = PipelineDefinition(
    name="toy",
    graph=StageGraph(
        (
            StageSpec("source", "toy_kept.source:run_source", ("source",)),
            StageSpec("double", "toy_kept.double:run_double", ("double",), ("source",)),
            StageSpec("total", "toy_kept.total:run_total", ("total",), ("double",)),
            StageSpec("flaky", "toy_kept.flaky:run_flaky", ("flaky",), ("source",), enabled=lambda c: c.flaky.enabled),
        )
    ),
    config_model=ToyConfig,
)
