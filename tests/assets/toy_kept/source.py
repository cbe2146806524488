import time

from kept_lib.engine.stage_api import stage


@stage("source", sections=("source",), description="a list of numbers")
def run_source(ctx):
    time.sleep(ctx.config.delay_s)
    values = list(range(ctx.config.n))
    ctx.write_json("values.json", values)
    return {"n": len(values)}
