"""The freeze policy: one function applies a stage's ``trainable`` map to a Qwen2-VL / Qwen2.5-VL model.

Components (parameter-name prefixes in transformers 5):

| component | parameters |
| --- | --- |
| ``vision_tower`` | ``model.visual.*`` except the merger |
| ``merger`` | ``model.visual.merger.*`` (the vision-language projector) |
| ``language_model`` | ``model.language_model.*`` except ``embed_tokens`` (decoder layers, final norm) |
| ``embed_tokens`` | ``model.language_model.embed_tokens.*`` |
| ``lm_head`` | ``lm_head.*`` |

A component is ``"frozen"``, ``"lora"`` (peft LoRA adapters on its linear layers named by
``target_modules``; its own weights stay frozen) or ``"full"`` (every weight trains). Next to LoRA, a
``"full"`` component is a peft ``modules_to_save`` entry (with ``ensure_weight_tying``, so a tied
``lm_head`` / ``embed_tokens`` pair stays one trained tensor): the adapter folder then carries every trained
weight, and ``PeftModel.from_pretrained(base, adapter).merge_and_unload()`` -- plain transformers + peft --
is the model the stage trained (tested equal to the stage's merged ``model/``). The default map
(``vision_tower``/``merger``/``embed_tokens``/``lm_head`` frozen, ``language_model`` LoRA) is
LLaMA-Factory's ``lora_target: all`` with ``freeze_vision_tower`` and ``freeze_multi_modal_projector``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

from kept_lib.finetune.config import COMPONENTS, LoRAStageConfig

_PEFT_PREFIX = re.compile(r"^(base_model\.model\.)")
#: peft's copy of a ``modules_to_save`` module (the trained one); ``original_module`` is the frozen base.
_SAVED_COPY = ".modules_to_save.default."
_COMPONENT_PATTERNS: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("merger", re.compile(r"(^|\.)visual\.merger(\.|$)")),
    ("vision_tower", re.compile(r"(^|\.)visual(\.|$)")),
    ("embed_tokens", re.compile(r"(^|\.)language_model\.embed_tokens(\.|$)")),
    ("language_model", re.compile(r"(^|\.)language_model(\.|$)")),
    ("lm_head", re.compile(r"^lm_head(\.|$)")),
)


def component_of(name: str) -> str | None:
    """The component (one of ``COMPONENTS``) that a parameter or module name belongs to, else None.

    Works on plain model names (``model.visual.merger.mlp.0.weight``) and on peft-wrapped ones
    (``base_model.model.model.language_model.layers.0.self_attn.q_proj.lora_A.default.weight``).
    """
    bare = _PEFT_PREFIX.sub("", name).replace(_SAVED_COPY, ".").replace(".original_module.", ".")
    for comp, pat in _COMPONENT_PATTERNS:
        if pat.search(bare):
            return comp
    return None


def lora_target_names(model: nn.Module, trainable: Mapping[str, str], target_modules: Sequence[str]) -> list[str]:
    """Full names of the ``nn.Linear`` modules that get LoRA adapters.

    Args:
        model: the (unwrapped) VLM.
        trainable: component -> mode map; only components in ``"lora"`` mode are searched.
        target_modules: leaf names (``"q_proj"``) or ``["all"]`` for every linear layer of those components.

    Returns:
        Sorted module names, e.g. ``model.language_model.layers.0.self_attn.q_proj``.

    Raises:
        ValueError: if a ``"lora"`` component has no matching linear layer.
    """
    lora_comps = {c for c, mode in trainable.items() if mode == "lora"}
    leaves = set(target_modules)
    names: list[str] = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.Linear) or component_of(name) not in lora_comps:
            continue
        if "all" in leaves or name.rsplit(".", 1)[-1] in leaves:
            names.append(name)
    found = {component_of(n) for n in names}
    missing = sorted(lora_comps - found)
    if missing:
        raise ValueError(f"target_modules {list(target_modules)} match no linear layer in components {missing}")
    return sorted(names)


def full_module_names(model: nn.Module, trainable: Mapping[str, str]) -> list[str]:
    """The smallest set of module names that holds every parameter of the ``"full"`` components.

    A component that is one module (``lm_head``, ``embed_tokens``, ``merger``) is named as that module;
    otherwise (``language_model``, ``vision_tower``) every module with parameters of its own in it. These
    are the peft ``modules_to_save`` of a stage that also trains LoRA.
    """
    full = {c for c, mode in trainable.items() if mode == "full"}
    names: list[str] = []
    for name, module in model.named_modules():
        comp = component_of(name) if name else None
        if comp not in full or any(name.startswith(n + ".") for n in names):
            continue
        whole = all(component_of(f"{name}.{pn}") == comp for pn, _ in module.named_parameters())
        single = name.rsplit(".", 1)[-1] in ("lm_head", "embed_tokens", "merger")
        if (single and whole) or (not single and next(module.parameters(recurse=False), None) is not None):
            names.append(name)
    return sorted(names)


def _has_tied_head(model: nn.Module) -> bool:
    head, emb = model.get_output_embeddings(), model.get_input_embeddings()
    return head is not None and emb is not None and head.weight is emb.weight


def apply_trainable(
    model: nn.Module,
    cfg: LoRAStageConfig,
    adapter_dir: Path | None = None,
) -> nn.Module:
    """Apply a stage's freeze policy: freeze everything, then add LoRA / unfreeze per ``cfg.trainable``.

    Args:
        model: the VLM (a ``Qwen2VLForConditionalGeneration`` or ``Qwen2_5_VL...``), not yet wrapped.
        cfg: the stage config (``trainable``, ``target_modules``, ``lora_rank``/``alpha``/``dropout``, ``seed``).
        adapter_dir: when given, continue training this saved peft adapter (``merge_previous=False``)
            instead of adding a fresh one.

    Returns:
        A ``peft.PeftModel`` when some component is in ``"lora"`` mode, else ``model`` itself.

    Raises:
        ValueError: ``lm_head: lora`` on a model whose head is tied to its input embeddings (the tiny
            backbone, Qwen2-VL-2B): merging the adapter would fold the head's delta into the shared tensor,
            so the merged model's input embeddings would move too and it would no longer be the model that
            trained (peft issue #2018). Use ``lm_head: full`` (one tied tensor trains) or ``frozen``.
    """
    if cfg.trainable.get("lm_head") == "lora" and _has_tied_head(model):
        raise ValueError("trainable.lm_head: lora on a head tied to the input embeddings: merging would move the "
                         "embeddings too; use lm_head: full or frozen")
    for p in model.parameters():
        p.requires_grad_(False)
    wrapped: nn.Module = model
    if "lora" in cfg.trainable.values():
        from peft import LoraConfig, PeftModel, get_peft_model

        targets = lora_target_names(model, cfg.trainable, cfg.target_modules)
        if adapter_dir is not None:
            wrapped = PeftModel.from_pretrained(model, str(adapter_dir), is_trainable=True)
            loaded = set(wrapped.peft_config["default"].target_modules or [])
            if loaded != set(targets):
                raise ValueError(
                    f"adapter {adapter_dir} targets {len(loaded)} modules, not the {len(targets)} configured ones; "
                    "keep trainable/target_modules equal across stages when merge_previous=False"
                )
        else:
            torch.manual_seed(cfg.seed)
            saved = full_module_names(model, cfg.trainable)
            lcfg = LoraConfig(
                r=cfg.lora_rank,
                lora_alpha=cfg.lora_alpha,
                lora_dropout=cfg.lora_dropout,
                target_modules=targets,
                bias="none",
                # full components travel in the adapter folder; a tied head and embedding stay one tensor
                modules_to_save=saved or None,
                ensure_weight_tying=bool(saved) and _has_tied_head(model),
            )
            wrapped = get_peft_model(model, lcfg)
        for adapter_cfg in wrapped.peft_config.values():
            # peft keeps target_modules as a set and writes adapter_config.json in its hash order, which
            # changes with each process's string-hash seed; a sorted list writes the same bytes every time
            if isinstance(adapter_cfg.target_modules, set):
                adapter_cfg.target_modules = sorted(adapter_cfg.target_modules)
        return wrapped  # peft sets requires_grad on the LoRA weights and the modules_to_save copies only
    # no LoRA: plain model, full components train in place
    # remove_duplicate=False: a tied lm_head / embed_tokens tensor is reached under both names
    for name, p in wrapped.named_parameters(remove_duplicate=False):
        if cfg.trainable.get(component_of(name) or "", "frozen") == "full":
            p.requires_grad_(True)
    return wrapped


def trainable_parameter_names(model: nn.Module) -> list[str]:
    """Sorted names of parameters with ``requires_grad``, in the base model's naming (peft prefix and
    ``modules_to_save`` copy stripped: ``lm_head.modules_to_save.default.weight`` -> ``lm_head.weight``)."""
    return sorted(_PEFT_PREFIX.sub("", n).replace(_SAVED_COPY, ".")
                  for n, p in model.named_parameters() if p.requires_grad)


def expected_trainable_names(base: nn.Module, cfg: LoRAStageConfig) -> list[str]:
    """What ``apply_trainable`` must make trainable, computed independently from the unwrapped model.

    LoRA components contribute ``<module>.lora_A.default.weight`` and ``<module>.lora_B.default.weight``
    for each target module; ``"full"`` components contribute all their parameters.
    """
    names: list[str] = []
    lora_set: set[str] = set()
    if "lora" in cfg.trainable.values():
        lora_set = set(lora_target_names(base, cfg.trainable, cfg.target_modules))
        for m in sorted(lora_set):
            names += [f"{m}.lora_A.default.weight", f"{m}.lora_B.default.weight"]
    full = {id(p) for n, p in base.named_parameters(remove_duplicate=False)
            if cfg.trainable.get(component_of(n) or "", "frozen") == "full"}
    for n, p in base.named_parameters():  # tied weights appear once, under their first name
        if id(p) in full:
            names.append(n.replace(".weight", ".base_layer.weight") if n[: -len(".weight")] in lora_set else n)
    return sorted(names)


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold LoRA adapters into the base weights and drop the peft wrapper (no-op for a plain model)."""
    if hasattr(model, "merge_and_unload"):
        return model.merge_and_unload()
    return model


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Total and trainable parameter counts, and trainable counts per component."""
    out = {"total": 0, "trainable": 0}
    for name, p in model.named_parameters():
        out["total"] += p.numel()
        if p.requires_grad:
            out["trainable"] += p.numel()
            key = f"trainable_{component_of(name) or 'other'}"
            out[key] = out.get(key, 0) + p.numel()
    return out


__all__ = [
    "COMPONENTS",
    "apply_trainable",
    "component_of",
    "count_parameters",
    "expected_trainable_names",
    "full_module_names",
    "lora_target_names",
    "merge_lora",
    "trainable_parameter_names",
]
