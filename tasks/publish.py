"""Prefect artifacts of one stage, made inside its task run so the UI hangs them on that task run.

Each stage publishes its summary as a markdown artifact (``kept-<stage>``), its top-level ``table.parquet``
and retrieve's ``latency_table`` (from its summary) as table artifacts and its HTML report as a link; the run's
lineage table (``kept-lineage``) is the flow run's (flows/runner.py, ``PrefectBackend.finished``).
"""

from __future__ import annotations

import json
import socket
from typing import Any

from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_table_artifact

from kept_lib.engine.stage_api import ArtifactView

# Top-level Parquet files of an artifact that are published as Prefect table artifacts.
TABLE_FILES = {"table.parquet"}


def artifact_key_for(text: str) -> str:
    """A Prefect artifact key: lowercase letters, digits and dashes only, so ``kept-stage_c`` becomes
    ``kept-stage-c`` (README, "Prefect UI", documents the keys in this form)."""
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")


def publish_stage(view: ArtifactView, status: str) -> None:
    """The stage's Prefect artifacts (call it from the stage's task run)."""
    stage, key = view.stage, view.key
    summary = view.summary
    rows = "\n".join(f"| {k} | {_fmt(v)} |" for k, v in summary.items() if not isinstance(v, (dict, list)))
    md = f"### {stage} `{key[:12]}` ({status})\n\n| metric | value |\n| --- | --- |\n{rows}\n"
    for name in view.manifest.get("files", {}):
        if name.endswith(".md") and "/" not in name:
            md += "\n" + (view.path / name).read_text(encoding="utf-8")
    create_markdown_artifact(key=artifact_key_for(f"kept-{stage}"), markdown=md, description=f"{stage} summary")
    if isinstance(summary.get("latency_table"), list) and summary["latency_table"]:  # retrieve's benchmark (a
        # timing, so it lives in the manifest's summary, not in a content file)
        create_table_artifact(key=artifact_key_for(f"kept-{stage}-latency"), table=summary["latency_table"][:200],
                              description=f"{stage} latency / recall per strategy ({key[:12]})")
    for name in view.manifest.get("files", {}):
        if name in TABLE_FILES:
            import pandas as pd

            table = pd.read_parquet(view.path / name).head(200)
            create_table_artifact(
                key=artifact_key_for(f"kept-{stage}-{name.removesuffix('.parquet')}"),
                table=json.loads(table.to_json(orient="records")),
                description=f"{stage} {name} ({key[:12]})",
            )
        if name.endswith(".html") and "/" not in name:
            # A file:// link opens only on the machine that ran the stage (the table itself is
            # published above); the description says which machine that is.
            host = socket.gethostname()
            create_link_artifact(
                key=artifact_key_for(f"kept-{stage}-report"),
                link=(view.path / name).as_uri(),
                link_text=f"{stage} report ({key[:12]}, on {host})",
                description=f"file:// path on {host}, valid only on that machine; the metric table is "
                            f"the {artifact_key_for(f'kept-{stage}-table')} artifact",
            )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
