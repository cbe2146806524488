"""Prefect flows: the KEPT pipeline DAG, one flow per stage, ablations, and the `kept` CLI."""
