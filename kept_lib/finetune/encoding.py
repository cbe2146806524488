"""SFT samples as model tensors, with labels on the answer only.

``SFTEncoder`` turns a sample (``kept_lib.finetune.samples``) into model tensors at training time: it
loads and resizes the images to the one ``VLMConfig.image_size``, encodes the prompt with
``add_generation_prompt=True`` -- exactly what inference sees -- and appends the answer tokens plus
``<|im_end|>``; labels are ``-100`` on every prompt and image token (``supervise="last_answer"``, the
paper's recipe, LLaMA-Factory's ``mask_history: true``). With ``supervise="every_answer"`` the answers of
the earlier assistant turns inside the prompt (the reference scenes' futures) and their ``<|im_end|>``
carry labels too, as they stand in the prompt (LLaMA-Factory's ``mask_history: false``): the same
forward pass then teaches K + 1 answers, each from what precedes it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from kept_lib.caching import MIB
from kept_lib.engine.run_config import CacheBudget
from kept_lib.finetune.batches import IGNORE_INDEX
from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError


class SFTEncoder:
    """Turns samples into model tensors with answer-only labels (see the module docstring).

    Args:
        processor: the VLM's processor (``load_vlm``).
        dataroot: root the samples' image paths are relative to (None: text-only samples, e.g. the
            generated kinematics corpus; an image item then raises).
        image_size: (width, height) every image is resized to (``VLMConfig.image_size``).
        supervise: "last_answer" or "every_answer" (see the module docstring).
        image_cache_bytes, pixel_cache_bytes: byte bounds of its decoded-image and pixel caches (memoisation
            only; ``run.cache_mib``, split between a stage's processes by the recipe).
    """

    def __init__(self, processor, dataroot: Path | None, image_size: tuple[int, int],
                 supervise: str = "last_answer", *, image_cache_bytes: int = CacheBudget().images * MIB,
                 pixel_cache_bytes: int = CacheBudget().pixels * MIB) -> None:
        from kept_lib.vlm.caches import ImageCache, PixelCache

        self.processor = processor
        self.dataroot = Path(dataroot) if dataroot is not None else None
        self.rooted = RootedPaths(dataroot) if dataroot is not None else None
        self.image_size = tuple(image_size)
        self.images = ImageCache(image_cache_bytes)
        self.pixels = PixelCache(pixel_cache_bytes)
        tok = processor.tokenizer
        self.eos_id = tok.convert_tokens_to_ids("<|im_end|>")
        if self.eos_id is None or self.eos_id == tok.unk_token_id:
            raise StageInputError("the tokenizer has no <|im_end|> token (not a Qwen chat tokenizer)")
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else self.eos_id
        if supervise not in ("last_answer", "every_answer"):
            raise ValueError(f"supervise must be 'last_answer' or 'every_answer', got {supervise!r}")
        self.supervise = supervise
        self.im_start_id = tok.convert_tokens_to_ids("<|im_start|>")
        self.assistant_header = list(tok("assistant\n", add_special_tokens=False)["input_ids"])

    def chat(self, sample: Mapping[str, Any]) -> list[dict[str, Any]]:
        """The sample's prompt with image paths replaced by loaded, resized PIL images."""
        out = []
        for m in sample["messages"]:
            content = m["content"]
            if not isinstance(content, str):
                content = [
                    {"type": "image", "image": self._image(sample, it["image"])} if it.get("type") == "image" else dict(it)
                    for it in content
                ]
            out.append({"role": m["role"], "content": content})
        return out

    def _image(self, sample: Mapping[str, Any], path: str):
        if self.rooted is None:
            raise StageInputError(f"sample {sample.get('id')!r} has images but the stage has no dataroot to read them from")
        return self.images.get(self.rooted.join(path, f"sample {sample.get('id')!r}, an image item"), self.image_size)

    def encode(self, sample: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """input_ids / labels / mm_token_type_ids (T,), pixel_values and image_grid_thw when images."""
        from kept_lib.vlm.chat_encoding import encode_batch

        feats = encode_batch(self.processor, [self.chat(sample)], add_generation_prompt=True,
                             pixel_cache=self.pixels)
        prompt = feats["input_ids"][0]
        answer = self.processor.tokenizer(sample["answer"], add_special_tokens=False)["input_ids"]
        answer_t = torch.tensor(list(answer) + [self.eos_id], dtype=torch.long)
        prompt_labels = torch.full_like(prompt, IGNORE_INDEX)
        if self.supervise == "every_answer":
            self._label_earlier_answers(sample, prompt, prompt_labels)
        item = {
            "input_ids": torch.cat([prompt, answer_t]),
            "labels": torch.cat([prompt_labels, answer_t]),
        }
        if "mm_token_type_ids" in feats:
            item["mm_token_type_ids"] = torch.cat([feats["mm_token_type_ids"][0].long(),
                                                   torch.zeros_like(answer_t)])
        if "pixel_values" in feats:
            item["pixel_values"] = feats["pixel_values"]
            item["image_grid_thw"] = feats["image_grid_thw"]
        return item

    def _label_earlier_answers(self, sample: Mapping[str, Any], prompt: torch.Tensor, labels: torch.Tensor) -> None:
        """Copy into ``labels`` (T,) the tokens of every assistant turn inside ``prompt`` (T,), content and
        ``<|im_end|>``, located as ``<|im_start|>assistant\\n ... <|im_end|>``; checked against the messages."""
        ids = prompt.tolist()
        header = self.assistant_header
        spans = []
        for p, t in enumerate(ids):
            start = p + 1 + len(header)
            if t == self.im_start_id and ids[p + 1:start] == header and self.eos_id in ids[start:]:
                spans.append((start, ids.index(self.eos_id, start)))
        expected = [m["content"] for m in sample["messages"] if m["role"] == "assistant"]
        decoded = [self.processor.tokenizer.decode(ids[a:b]) for a, b in spans]
        if decoded != [c if isinstance(c, str) else "".join(it.get("text", "") for it in c) for c in expected]:
            raise StageInputError(f"sample {sample.get('id')!r}: its assistant turns could not be located in the "
                                  f"encoded prompt ({len(spans)} found, {len(expected)} in the messages)")
        for a, b in spans:
            labels[a:b + 1] = prompt[a:b + 1]


class EncodedSFTDataset:
    """An ``SFTDataset`` (``kept_lib.finetune.batches``) over samples, encoding each item when it is read."""

    def __init__(self, samples: Sequence[Mapping[str, Any]], encoder: SFTEncoder) -> None:
        self.samples = list(samples)
        self.encoder = encoder

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.encoder.encode(self.samples[i])


def token_stats(dataset: EncodedSFTDataset, limit: int = 16) -> dict[str, float]:
    """Mean prompt / answer / image-token counts over the first ``limit`` samples (for the summary)."""
    n = min(limit, len(dataset))
    if n == 0:
        return {}
    tot = ans = img = 0
    image_id = dataset.encoder.processor.image_token_id
    for i in range(n):
        it = dataset[i]
        tot += int(it["input_ids"].numel())
        ans += int((it["labels"] != IGNORE_INDEX).sum())
        img += int((it["input_ids"] == image_id).sum())
    return {"mean_tokens": tot / n, "mean_answer_tokens": ans / n, "mean_image_tokens": img / n,
            "measured_on": n}


__all__ = ["EncodedSFTDataset", "SFTEncoder", "token_stats"]
