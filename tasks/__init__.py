"""Thin Prefect tasks: one per stage, each calling one kept_lib function through the artifact store."""
