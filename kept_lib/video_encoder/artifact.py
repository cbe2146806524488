"""The encoder artifact's model files: ``model.safetensors`` and ``encoder_config.json``.

``save_encoder`` writes them (the ``encoder`` stage's model outputs, docs/contracts.md "encoder");
``read_model_config`` and ``load_encoder`` read them back for every later user (the kb stage's embeddings,
benchmarks). The config file is ``{"format": 1, "model": TFSFModelConfig, "pretrained_swin_path": ...}``;
the stored model config has ``pretrained_swin_path`` cleared, since those weights are inside
model.safetensors and rebuilding the model must not need the file.
"""

from __future__ import annotations

import json
from pathlib import Path

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.config import TFSFModelConfig
from kept_lib.video_encoder.model import TFSFEncoder, _create_tfsf

CONFIG_FILE = "encoder_config.json"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FORMAT = 1


def save_encoder(model: TFSFEncoder, out_dir: Path) -> None:
    """Write ``model.safetensors`` and ``encoder_config.json`` (everything :func:`load_encoder` needs)."""
    from kept_lib.training.checkpoints import save_safetensors

    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_safetensors(state, out_dir / WEIGHTS_FILE, metadata={"format": "kept-tfsf", "version": str(CONFIG_FORMAT)})
    # pretrained Swin weights are already inside model.safetensors; rebuilding must not need the file
    cfg = model.cfg.model_copy(update={"pretrained_swin_path": None})
    with open(out_dir / CONFIG_FILE, "w", encoding="utf-8") as f:
        json.dump({"format": CONFIG_FORMAT, "model": cfg.model_dump(mode="json"),
                   "pretrained_swin_path": model.cfg.pretrained_swin_path}, f, indent=2, sort_keys=True)


def read_model_config(encoder_dir: Path) -> TFSFModelConfig:
    """The TFSFModelConfig stored next to an encoder's weights."""
    path = Path(encoder_dir) / CONFIG_FILE
    if not path.is_file():
        raise StageInputError(f"encoder folder {encoder_dir} has no {CONFIG_FILE}")
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if data.get("format") != CONFIG_FORMAT:
        raise StageInputError(f"{path}: field 'format' is {data.get('format')!r}, expected {CONFIG_FORMAT}")
    return TFSFModelConfig(**data["model"])


def load_encoder(encoder_dir: Path) -> TFSFEncoder:
    """Rebuild the encoder from ``encoder_config.json`` and load ``model.safetensors``; eval mode.

    Raises:
        StageInputError: a file is missing or the weights do not match the config.
    """
    from safetensors.torch import load_file

    encoder_dir = Path(encoder_dir)
    cfg = read_model_config(encoder_dir)
    weights = encoder_dir / WEIGHTS_FILE
    if not weights.is_file():
        raise StageInputError(f"encoder folder {encoder_dir} has no {WEIGHTS_FILE}")
    model = _create_tfsf(cfg, seed=0)
    try:
        model.load_state_dict(load_file(str(weights)), strict=True)
    except RuntimeError as e:
        raise StageInputError(f"{weights} does not match {encoder_dir / CONFIG_FILE}: {e}") from e
    return model.eval()
