"""A four-stage toy pipeline that exercises the real store / plan / Prefect machinery in seconds.

source → double → total, plus an optional `flaky` stage that can fail half-way through writing.
Tests copy this package to a temporary folder (so they can edit its modules) and run
`kept --pipeline toy_kept.graph:TOY run ...` on it.
"""
