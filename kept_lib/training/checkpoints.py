"""The resumable checkpoint format both training loops share, and deterministic safetensors files.

The TFSF encoder (kept_lib.video_encoder.train) and the LoRA fine-tuning loop (kept_lib.finetune.train)
write the same checkpoint: a folder ``step_<8 digits>/`` under the run's checkpoint directory with

- one ``<name>.safetensors`` per tensor group the loop names (encoder: model, best, queue; LoRA:
  trainable), plus ``optimizer.safetensors`` (AdamW moments as ``<param index>.<key>``) and
  ``rng.safetensors`` (the torch CPU generator state, uint8);
- ``state.json``, written last: format, step, the optimizer's param groups, the LR scheduler's state and
  whatever the loop adds (its ``fingerprint`` -- what a run must match to resume -- curves, counters).

No pickle: safetensors and JSON only. A folder is written under a temporary name and renamed, so a crash
leaves either a complete checkpoint or none; a folder without ``state.json`` is not a checkpoint.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FORMAT = 1
STATE_FILE = "state.json"  # written last: a checkpoint folder without it is incomplete
_PREFIX = "step_"
_TMP_PREFIX = ".tmp_"

def save_safetensors(tensors: Mapping[str, torch.Tensor], path: Path | str,
                     metadata: Mapping[str, str] | None = None) -> None:
    """``safetensors.torch.save_file`` whose bytes depend only on the tensors and metadata.

    safetensors writes the header's ``__metadata__`` from a Rust ``HashMap``, so with two or more entries
    their order (and the file's sha256) changes from process to process; a recomputed artifact must be
    byte-identical. The header is re-serialised with the metadata sorted: the same entries in another
    order, so its length and every tensor offset stay as safetensors wrote them.
    """
    from safetensors.torch import save

    blob = save(dict(tensors), metadata=dict(metadata) if metadata else None)
    size = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + size])
    if "__metadata__" in header:
        header = {"__metadata__": dict(sorted(header.pop("__metadata__").items())), **header}
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if len(text) > size:  # cannot happen for a reordering; never write a file safetensors cannot read
        raise RuntimeError(f"re-serialised safetensors header grew from {size} to {len(text)} bytes")
    with open(path, "wb") as f:
        f.write(blob[:8] + text.ljust(size, b" ") + blob[8 + size :])


def checkpoint_path(checkpoint_dir: Path, step: int) -> Path:
    """The folder of the checkpoint taken after optimizer step ``step``."""
    return Path(checkpoint_dir) / f"{_PREFIX}{step:08d}"


def list_checkpoints(checkpoint_dir: Path) -> list[Path]:
    """Complete checkpoints under ``checkpoint_dir`` (those with a state.json), oldest first."""
    checkpoint_dir = Path(checkpoint_dir)
    if not checkpoint_dir.is_dir():
        return []
    done = [p for p in checkpoint_dir.glob(f"{_PREFIX}*")
            if p.name[len(_PREFIX):].isdigit() and (p / STATE_FILE).is_file()]
    return sorted(done, key=lambda p: int(p.name[len(_PREFIX):]))


def _cpu(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def save_checkpoint(checkpoint_dir: Path, step: int, *, tensors: Mapping[str, Mapping[str, torch.Tensor]],
                    optimizer: torch.optim.Optimizer, scheduler: Any, state: Mapping[str, Any], keep: int = 1) -> Path:
    """Write the checkpoint of ``step`` atomically and keep only the newest ``keep`` complete ones.

    Args:
        checkpoint_dir: the run's checkpoint folder (created when missing).
        step: optimizer steps done.
        tensors: file stem -> tensors, each written to ``<stem>.safetensors`` (moved to the CPU).
        optimizer: its state goes to optimizer.safetensors and its param groups to state.json.
        scheduler: an LR scheduler (``lr_scheduler``) whose state goes to state.json, or None.
        state: JSON-able entries for state.json (NaN allowed), e.g. the run's ``fingerprint`` and curves.
        keep: how many complete checkpoints to keep (>= 1).

    Returns:
        The checkpoint's folder.
    """
    from safetensors.torch import save_file

    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    checkpoint_dir = Path(checkpoint_dir)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    final = checkpoint_path(checkpoint_dir, step)
    tmp = checkpoint_dir / f"{_TMP_PREFIX}{final.name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for stem, group in tensors.items():
        save_file(_cpu(group), str(tmp / f"{stem}.safetensors"))
    opt = optimizer.state_dict()
    save_file({f"{idx}.{k}": (v if isinstance(v, torch.Tensor) else torch.tensor(v)).detach().cpu().contiguous()
               for idx, pstate in opt["state"].items() for k, v in pstate.items()}, str(tmp / "optimizer.safetensors"))
    save_file({"cpu": torch.get_rng_state()}, str(tmp / "rng.safetensors"))
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in opt["param_groups"]]
    sched = None if scheduler is None else {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    payload = {"format": CHECKPOINT_FORMAT, "step": step, "tensor_files": sorted(tensors),
               "optimizer_param_groups": groups, "scheduler": sched, **state}
    with open(tmp / STATE_FILE, "w", encoding="utf-8") as f:
        json.dump(payload, f, indent=1, default=float)  # NaN allowed (an epoch-0 train loss)
        f.flush()
        os.fsync(f.fileno())
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    for old in list_checkpoints(checkpoint_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    for stale in checkpoint_dir.glob(f"{_TMP_PREFIX}{_PREFIX}*"):  # a crashed writer's leftovers
        shutil.rmtree(stale, ignore_errors=True)
    return final


@dataclass
class Checkpoint:
    """Everything one checkpoint folder holds, in memory."""

    path: Path
    step: int
    state: dict[str, Any]  # state.json
    tensors: dict[str, dict[str, torch.Tensor]]  # file stem -> tensors
    optimizer: dict[str, Any]  # a torch optimizer state_dict
    rng: torch.Tensor  # torch CPU generator state

    def restore(self, optimizer: torch.optim.Optimizer, scheduler: Any) -> None:
        """Load the optimizer, the scheduler and the torch RNG (the model is the loop's to load)."""
        optimizer.load_state_dict(self.optimizer)
        if scheduler is not None:
            if self.state.get("scheduler") is None:
                raise ValueError(f"checkpoint {self.path} holds no scheduler state")
            scheduler.load_state_dict({**self.state["scheduler"],
                                       "lr_lambdas": [None] * len(optimizer.param_groups)})
        torch.set_rng_state(self.rng)


def read_checkpoint(path: Path, required: Sequence[str] = ()) -> Checkpoint:
    """Load every file of the checkpoint at ``path``.

    Raises:
        ValueError: another format, or state.json lacks one of ``required``; safetensors / json errors
            for a missing or corrupt file.
    """
    from safetensors.torch import load_file

    path = Path(path)
    state = json.loads((path / STATE_FILE).read_text(encoding="utf-8"))
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint format {state.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    missing = [k for k in ("step", "tensor_files", "optimizer_param_groups", *required) if k not in state]
    if missing:
        raise ValueError(f"{STATE_FILE} lacks {missing}")
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in load_file(str(path / "optimizer.safetensors")).items():
        idx, k = name.split(".", 1)
        opt_state.setdefault(int(idx), {})[k] = t
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in state["optimizer_param_groups"]]
    return Checkpoint(path=path, step=int(state["step"]), state=state,
                      tensors={stem: load_file(str(path / f"{stem}.safetensors")) for stem in state["tensor_files"]},
                      optimizer={"state": opt_state, "param_groups": groups},
                      rng=load_file(str(path / "rng.safetensors"))["cpu"])


def newest_checkpoint(checkpoint_dir: Path, fingerprint: Any, log: logging.Logger,
                      required: Sequence[str] = ()) -> Checkpoint | None:
    """The newest complete checkpoint made for ``fingerprint`` (state.json's ``fingerprint``), read.

    None when there is none, and, with a warning on ``log``, when the newest is unreadable or was made
    for another fingerprint (another config or other data): the run then starts fresh.
    """
    ckpts = list_checkpoints(checkpoint_dir)
    if not ckpts:
        return None
    path = ckpts[-1]
    try:
        ck = read_checkpoint(path, required)
    except Exception as e:  # json / safetensors raise several types for a half-written or corrupt file
        log.warning("ignoring checkpoint %s: unreadable (%s: %s); training from scratch", path, type(e).__name__, e)
        return None
    if ck.state.get("fingerprint") != fingerprint:
        log.warning("ignoring checkpoint %s: made for another config or other data (fingerprint %s, this run %s); "
                    "training from scratch", path, ck.state.get("fingerprint"), fingerprint)
        return None
    return ck
