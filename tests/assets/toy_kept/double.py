import time

from kept_lib.engine.stage_api import stage
from toy_kept.helpers import scale


@stage("double", sections=("double",), description="every number times the factor")
def run_double(ctx, source):
    time.sleep(ctx.config.delay_s)
    values = source.read_json("values.json")
    ctx.write_json("values.json", scale(values, ctx.config.factor))
    return {"n": len(values)}
