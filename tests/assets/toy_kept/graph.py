from kept_lib.engine.dag import PipelineDefinition
from toy_kept.config import ToyConfig
from toy_kept.double import run_double
from toy_kept.flaky import run_flaky
from toy_kept.source import run_source
from toy_kept.total import run_total


def toy_dag(stage):
    source = stage(run_source)
    double = stage(run_double, source)
    stage(run_total, double)
    stage(run_flaky, source)


TOY = PipelineDefinition.from_dag("toy", toy_dag, ToyConfig)
