from kept_lib.engine.stage_api import stage


@stage("flaky", sections=("flaky",), enabled=lambda cfg: cfg.flaky.enabled, description="writes one file, may fail")
def run_flaky(ctx, source):
    (ctx.out_dir / "part.bin").write_bytes(b"x" * 1000)
    if ctx.config.fail_midway:
        raise RuntimeError("flaky stage failed half-way through writing its artifact")
    return {"ok": True}
