"""Where a LoRA stage starts: the parent model it fine-tunes and, when it keeps one adapter, the adapter.

A stage starts from the ``model/`` of its ``start`` input: the DAG (kept_lib/pipeline.py) gives it the last
enabled model before it (``start=stage_b or stage_a or base``), so a disabled Stage A or B simply means the
next stage starts from the earlier one. With
``merge_previous=True`` a fresh LoRA goes on the parent's merged weights; with ``False`` the parent's
adapter is continued on the parent's own base, found through the parent's ``lineage.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kept_lib.finetune.config import LoRAStageConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError

if TYPE_CHECKING:
    from kept_lib.vlm.config import VLMConfig

LINEAGE_FILE = "lineage.json"


def vlm_config(ctx: StageContext) -> VLMConfig:
    """The stage's ``vlm`` config section.

    Raises:
        StageInputError: ``ctx.sections`` has no VLMConfig under ``vlm``.
    """
    from kept_lib.vlm.config import VLMConfig

    cfg = ctx.sections.get("vlm")
    if not isinstance(cfg, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig) in ctx.sections")
    return cfg


def _model_dir_of(view: ArtifactView, vlm_cfg) -> Path:
    if view.stage == "backbone":
        from kept_lib.vlm.backbone import resolve_model_source

        return resolve_model_source(vlm_cfg, view)
    return view.file("model")


def _sibling(view: ArtifactView, stage: Any, key: Any) -> ArtifactView:
    """Another artifact of the same store (``<root>/<stage>/<key>``), for walking lineage; the names come from
    the artifact's lineage file, so they must name a folder inside the store (kept_lib.dataset.paths)."""
    from kept_lib.dataset.paths import RootedPaths

    where = f"{view.stage}/{view.key}/{LINEAGE_FILE}, field adapter_base"
    if not isinstance(stage, str) or not isinstance(key, str) or "/" in stage or "/" in key:
        raise StageInputError(f"{where}: stage and key must be plain names, got {stage!r:.80} / {key!r:.80}")
    path = RootedPaths(view.path.parent.parent, "the artifact store").join(f"{stage}/{key}", where)
    if not path.is_dir():
        raise StageInputError(f"lineage names artifact {stage}/{key[:12]}, which is not in the store at {path}")
    manifest = {}
    if (path / "manifest.json").is_file():
        manifest = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    return ArtifactView(stage=stage, key=key, path=path, manifest=manifest)


def resolve_start(parent: ArtifactView, cfg: LoRAStageConfig, vlm_cfg: VLMConfig) -> dict[str, Any]:
    """Where training starts: the base model folder and (keep-one-adapter mode) the adapter to continue.

    Args:
        parent: the model artifact the stage starts from (its ``start`` input).
        cfg: the stage's config (``merge_previous``).
        vlm_cfg: the ``vlm`` section (where a local backbone's weights are).

    Returns:
        {"parent": view, "base_view": view, "base_dir": Path, "adapter_dir": Path | None}
    """
    parent_dir = _model_dir_of(parent, vlm_cfg)
    if cfg.merge_previous or not (parent.path / LINEAGE_FILE).is_file():
        return {"parent": parent, "base_view": parent, "base_dir": parent_dir, "adapter_dir": None}
    lineage = parent.read_json(LINEAGE_FILE)
    base = lineage.get("adapter_base") if isinstance(lineage, dict) else None
    if not isinstance(base, dict):
        raise StageInputError(f"{parent.stage}/{parent.key}/{LINEAGE_FILE} has no 'adapter_base' object")
    base_view = _sibling(parent, base.get("stage"), base.get("key"))
    return {"parent": parent, "base_view": base_view, "base_dir": _model_dir_of(base_view, vlm_cfg),
            "adapter_dir": parent.file("adapter")}


__all__ = ["LINEAGE_FILE", "resolve_start", "vlm_config"]
