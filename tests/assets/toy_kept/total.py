import time

from kept_lib.engine.stage_api import stage


@stage("total", sections=("total",), description="the sum")
def run_total(ctx, double):
    time.sleep(ctx.config.delay_s)
    values = double.read_json("values.json")
    ctx.write_json("total.json", {"total": sum(values)})
    return {"total": sum(values)}
