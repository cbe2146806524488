import time

from toy_kept.helpers import scale


def run_double(ctx):
    time.sleep(ctx.config.delay_s)
    values = ctx.parent("source").read_json("values.json")
    ctx.write_json("values.json", scale(values, ctx.config.factor))
    return {"n": len(values)}
