"""SFT sets on disk: JSON lines, and the LLaMA-Factory sharegpt export (with its checks and args file).

The samples are those of ``kept_lib.finetune.samples``; image paths stay relative to the dataroot.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


def write_jsonl(samples: Iterable[Mapping[str, Any]], path: Path) -> int:
    """One sample per line (UTF-8); returns the count."""
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with open(path, "w", encoding="utf-8") as f:
        for s in samples:
            f.write(json.dumps(s, ensure_ascii=False) + "\n")
            n += 1
    return n


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def sample_images(sample: Mapping[str, Any]) -> list[str]:
    """The image paths of a sample, in prompt order."""
    return [item["image"] for m in sample["messages"] if not isinstance(m["content"], str)
            for item in m["content"] if item.get("type") == "image"]


def to_sharegpt(sample: Mapping[str, Any]) -> dict[str, Any]:
    """One sample in LLaMA-Factory's sharegpt multimodal format (``<image>`` tags + ``images`` list).

    The turns are the sample's own (system, then user/assistant pairs: a Stage C exemplar is a user turn and
    its real future the assistant turn) plus the final assistant answer; ``sharegpt_problems`` is empty for
    every sample the stage builders make.
    """
    messages = []
    for m in sample["messages"]:
        content = m["content"]
        if not isinstance(content, str):
            content = "".join("<image>" if it.get("type") == "image" else it.get("text", "") for it in content)
        messages.append({"role": m["role"], "content": content})
    messages.append({"role": "assistant", "content": sample["answer"]})
    return {"messages": messages, "images": sample_images(sample)}


#: LLaMA-Factory's placeholder for one image in a sharegpt turn (``IMAGE_PLACEHOLDER``).
SHAREGPT_IMAGE_TAG = "<image>"


def sharegpt_problems(record: Mapping[str, Any]) -> list[str]:
    """Why LLaMA-Factory would drop or refuse a sharegpt record (empty list: it is accepted).

    The rules of its ``SharegptDatasetConverter`` (data/converter.py) with our ``dataset_info`` tags, and of
    its multimodal plugin's input check (data/mm_plugin.py): an optional leading ``system`` turn; after it,
    turns alternate ``user`` / ``assistant`` starting with ``user`` ("Invalid role tag" otherwise), in an even
    count ("Invalid message count"); the ``<image>`` tags over all turns equal the ``images`` list in number.
    """
    problems: list[str] = []
    messages = list(record.get("messages") or [])
    if messages and messages[0].get("role") == "system":
        messages = messages[1:]
    expected = ("user", "assistant")
    for i, m in enumerate(messages):
        if m.get("role") != expected[i % 2]:
            problems.append(f"turn {i} after the system turn is {m.get('role')!r}, LLaMA-Factory expects {expected[i % 2]!r}")
            break
    if len(messages) % 2:
        problems.append(f"{len(messages)} turns after the system turn; LLaMA-Factory needs an even count")
    if not messages:
        problems.append("no user/assistant turns")
    tags = sum(str(m.get("content", "")).count(SHAREGPT_IMAGE_TAG) for m in record.get("messages") or [])
    n_images = len(record.get("images") or [])
    if tags != n_images:
        problems.append(f"{tags} {SHAREGPT_IMAGE_TAG} tags but {n_images} images")
    return problems


#: LLaMA-Factory training arguments that make its run train what our stage trains (paper's recipe): the loss
#: on the last turn only, LoRA on every LM linear layer, vision tower and projector frozen.
LLAMAFACTORY_ARGS: dict[str, Any] = {
    "stage": "sft", "do_train": True, "finetuning_type": "lora", "lora_target": "all", "lora_rank": 8,
    "lora_alpha": 16, "lora_dropout": 0.0, "freeze_vision_tower": True, "freeze_multi_modal_projector": True,
    "template": "qwen2_vl", "mask_history": True, "per_device_train_batch_size": 1, "gradient_accumulation_steps": 8,
    "learning_rate": 1.0e-4, "lr_scheduler_type": "cosine", "warmup_ratio": 0.1, "bf16": True,
}


def export_llamafactory(samples: Sequence[Mapping[str, Any]], out_dir: Path, name: str,
                        media_dir: Path | None = None, mask_history: bool = True) -> dict[str, Path]:
    """Write ``<name>.json`` (sharegpt), ``dataset_info.json`` registering it and ``<name>_args.json``.

    Image paths stay relative to the nuScenes dataroot: LLaMA-Factory's ``media_dir`` (in the args file when
    ``media_dir`` is given) resolves them. The args file holds ``LLAMAFACTORY_ARGS`` plus ``dataset``,
    ``dataset_dir`` and ``media_dir`` (and ``mask_history``: False when the stage supervises every assistant
    turn); merge it into a LLaMA-Factory YAML (model path, epochs, output dir).

    Raises:
        ValueError: a record LLaMA-Factory would drop (``sharegpt_problems``): a bug in a stage builder.
    """
    records = [to_sharegpt(s) for s in samples]
    for s, r in zip(samples, records):
        if problems := sharegpt_problems(r):
            raise ValueError(f"sample {s.get('id')!r} is not valid LLaMA-Factory sharegpt: {'; '.join(problems)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    data = out_dir / f"{name}.json"
    with open(data, "w", encoding="utf-8") as f:
        json.dump(records, f, ensure_ascii=False)
    info = {
        name: {
            "file_name": data.name,
            "formatting": "sharegpt",
            "columns": {"messages": "messages", "images": "images"},
            "tags": {"role_tag": "role", "content_tag": "content", "user_tag": "user",
                     "assistant_tag": "assistant", "system_tag": "system"},
        }
    }
    info_path = out_dir / "dataset_info.json"
    info_path.write_text(json.dumps(info, indent=2), encoding="utf-8")
    # dataset_dir "." : the folder of this args file (run llamafactory-cli there); out_dir is a temporary
    # build folder of the store, renamed once the artifact is whole, so its absolute path would be stale.
    args = {**LLAMAFACTORY_ARGS, "mask_history": mask_history, "dataset": name, "dataset_dir": ".",
            "media_dir": str(media_dir) if media_dir is not None else None}
    args_path = out_dir / f"{name}_args.json"
    args_path.write_text(json.dumps(args, indent=2), encoding="utf-8")
    return {"data": data, "dataset_info": info_path, "args": args_path}


__all__ = [
    "LLAMAFACTORY_ARGS",
    "SHAREGPT_IMAGE_TAG",
    "export_llamafactory",
    "read_jsonl",
    "sample_images",
    "sharegpt_problems",
    "to_sharegpt",
    "write_jsonl",
]
