"""The computed half of docs/gpu-plan.md: memory and time per stage on one 80 GB GPU, from published shapes.

    .venv/bin/python bench/gpu_plan.py            # prints the markdown tables, writes bench/out/gpu_plan.json

Everything here is *computed* (no GPU): parameter counts from the published configs instantiated on the
meta device (no memory), prompt tokens counted with the processor's resize math and the stand-in
tokenizer (Qwen2's split, 151,643 + special tokens; ``bench/rehearsal.py count_prompt_tokens``), FLOPs from
the shapes, time = FLOPs / (peak bf16 x an assumed utilisation) for training and prefill, and an assumed
per-token decode step for generation. The assumptions are the constants below; docs/gpu-plan.md marks every
figure as computed or measured, and the device check (bench/gpu_qwen2vl_2b_latency.py) replaces the
assumed ones with measurements.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

#: Assumptions (one 80 GB card). Peak dense bf16 TFLOP/s: H100 SXM 989, A100 312.
PEAK_TFLOPS = {"H100-80GB": 989.0, "A100-80GB": 312.0}
#: Model FLOPs utilisation of LoRA training with gradient checkpointing and sdpa/flash attention at ~5k tokens.
TRAIN_MFU = 0.30
#: Utilisation of the prefill (one forward over the prompt, vision tower included).
PREFILL_MFU = 0.40
#: Seconds per decode step of transformers' generate at small batch (launch / Python bound, not HBM bound):
#: the assumed figure the device check measures.
DECODE_STEP_S = {"H100-80GB": 0.020, "A100-80GB": 0.025}
#: The paper's settings: samples and epochs per stage, predicted clips (nuScenes val keyframes).
STAGES = {"stage_a": (100_000, 5), "stage_b": (10_000, 10), "stage_c": (10_000, 10)}
PREDICT_CLIPS = 6_019
ANSWER_TOKENS = {"stage_a": 12}  # a VQA answer ('{"distance": 12.3}' ...); B and C: the contract (counted)

_QWEN2_VL_7B_TEXT = dict(hidden_size=3584, intermediate_size=18944, num_hidden_layers=28, num_attention_heads=28,
                         num_key_value_heads=4, vocab_size=152064, tie_word_embeddings=False)


def model_configs() -> dict[str, dict]:
    """Published config.json dicts of the four backbones (7B: Qwen2-7B's LM with the 2B's vision tower
    projecting to 3584; the 2B / 3B ones are the stand-in's)."""
    import copy

    from tests.support.vlm_standin import PUBLISHED_CONFIGS

    two, three = PUBLISHED_CONFIGS["qwen2-vl-2b-instruct"], PUBLISHED_CONFIGS["qwen2.5-vl-3b-instruct"]
    seven = copy.deepcopy(two)
    seven.update(_QWEN2_VL_7B_TEXT)
    seven["vision_config"]["hidden_size"] = 3584
    seven25 = copy.deepcopy(three)
    seven25.update(_QWEN2_VL_7B_TEXT)
    seven25["vision_config"]["out_hidden_size"] = 3584
    return {"Qwen2-VL-2B": two, "Qwen2-VL-7B": seven, "Qwen2.5-VL-3B": three, "Qwen2.5-VL-7B": seven25}


def parameter_counts(cfg: dict) -> dict[str, int]:
    """Total / vision / LM-non-embedding / embedding / head parameters, from the model on the meta device."""
    import torch
    from transformers import AutoConfig

    from kept_lib.vlm.backbone import _model_class

    import tempfile

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "config.json").write_text(json.dumps(cfg))
        hf = AutoConfig.from_pretrained(d)
    with torch.device("meta"):
        model = _model_class(cfg["model_type"])._from_config(hf)
    out = {"total": 0, "vision": 0, "embedding": 0, "lm_head": 0, "lm_body": 0}
    for name, p in model.named_parameters(remove_duplicate=False):
        n = p.numel()
        if ".visual." in f".{name}":
            out["vision"] += n
        elif "embed_tokens" in name:
            out["embedding"] += n
        elif name.startswith("lm_head"):
            out["lm_head"] += n  # the tied head is counted here too (its matmul costs FLOPs either way)
        else:
            out["lm_body"] += n
    out["total"] = sum(p.numel() for p in model.parameters())
    out["lora"] = sum(2 * 8 * (m.in_features + m.out_features) for n, m in model.named_modules()
                      if isinstance(m, torch.nn.Linear) and ".language_model.layers." in f".{n}")
    return out


def token_counts() -> dict[str, dict]:
    """Prompt tokens per sample of each stage at 504x280 (counted; no model runs)."""
    from rehearsal import count_prompt_tokens
    from transformers import Qwen2VLImageProcessor, Qwen2VLProcessor, Qwen2VLVideoProcessor

    from kept_lib.finetune.samples import STAGE_A_SYSTEM, STAGE_A_TEMPLATES
    from tests.support.vlm_standin import PUBLISHED_PREPROCESSOR, build_qwen2_tokenizer

    tok = build_qwen2_tokenizer()
    pp = dict(PUBLISHED_PREPROCESSOR)
    proc = Qwen2VLProcessor(image_processor=Qwen2VLImageProcessor(**pp), tokenizer=tok,
                            video_processor=Qwen2VLVideoProcessor(**pp), chat_template=tok.chat_template)
    c = count_prompt_tokens(proc, 504, 280, k=2)
    per_frame = c["visual_tokens_per_frame"]
    a_text = len(tok(STAGE_A_SYSTEM + STAGE_A_TEMPLATES["size"][0].format(box="[120, 340, 560, 780]", category="car"))["input_ids"]) + 12
    # Stage B: the surround prompt, 6 views (same text machinery as C without exemplars)
    from kept_lib.vlm.prompts import build_messages
    from rehearsal import _scene
    import numpy as np

    s = _scene(np.random.RandomState(0), 56, 56, False)
    s.surround_images = s.front_images[:6]
    text = proc.apply_chat_template(build_messages(s, [], True, task="surround"), tokenize=False, add_generation_prompt=True)
    b_text = len(tok(text, add_special_tokens=False)["input_ids"]) - 6
    return {
        "stage_a": {"frames": 1, "prompt_tokens": a_text + per_frame, "answer_tokens": ANSWER_TOKENS["stage_a"]},
        "stage_b": {"frames": 6, "prompt_tokens": b_text + 6 * per_frame, "answer_tokens": c["answer_tokens"]},
        "stage_c": {"frames": 21, "prompt_tokens": c["prompt_tokens"], "answer_tokens": c["answer_tokens"],
                    "text_tokens": c["text_tokens"], "visual_tokens": c["visual_tokens"]},
        "visual_tokens_per_frame": per_frame, "patches_per_frame": per_frame * 4,
    }


def plan(cfg: dict, counts: dict, tokens: dict, gpu: str) -> dict:
    """Memory (GiB) and time (h) per stage and predict s/sample for one model on one GPU (all computed)."""
    text = cfg
    hid, layers, vocab = text["hidden_size"], text["num_hidden_layers"], text["vocab_size"]
    inter = text["intermediate_size"]
    vis_body = counts["vision"]
    peak = PEAK_TFLOPS[gpu] * 1e12
    out = {"weights_gib": round(counts["total"] * 2 / 2**30, 1)}
    for stage, (samples, epochs) in STAGES.items():
        t = tokens[stage]["prompt_tokens"] + tokens[stage]["answer_tokens"]
        patches = tokens[stage]["frames"] * tokens["patches_per_frame"]
        attn = 4 * layers * hid * t / 2  # causal score + value FLOPs per token, mean context t/2
        lm_fwd = t * (2 * counts["lm_body"] + attn) + t * 2 * hid * vocab  # logits at every position (train)
        vis_fwd = patches * 2 * vis_body
        flops = vis_fwd + 3 * lm_fwd  # frozen vision: forward only; LM: forward + recompute + input-grad backward
        step_s = flops / (peak * TRAIN_MFU)
        mem = (counts["total"] * 2  # bf16 weights
               + counts["lora"] * (4 + 4 + 8)  # fp32 LoRA weights, grads, AdamW moments
               + layers * t * hid * 2 * 2  # checkpointed layer inputs (bf16) + their grads in flight
               + t * (6 * hid + 3 * inter) * 2 * 2  # one layer recomputed with its backward
               + t * vocab * (2 + 4 + 4)  # logits bf16, fp32 upcast for the loss, its gradient
               + patches * 1280 * 12 * 2)  # the vision tower's largest live activations (no grad)
        out[stage] = {"tokens": t, "tflop_per_sample": round(flops / 1e12, 2), "s_per_sample": round(step_s, 3),
                      "hours": round(samples * epochs * step_s / 3600, 1), "memory_gib": round(mem / 2**30, 1)}
    t = tokens["stage_c"]["prompt_tokens"]
    patches = tokens["stage_c"]["frames"] * tokens["patches_per_frame"]
    prefill = t * (2 * counts["lm_body"] + 4 * layers * hid * t / 2) + patches * 2 * vis_body
    gen = tokens["stage_c"]["answer_tokens"]
    kv = 2 * layers * text["num_key_value_heads"] * (hid // text["num_attention_heads"]) * 2  # bytes per token
    for batch in (1, 16):
        s = (batch * prefill / (peak * PREFILL_MFU) + gen * DECODE_STEP_S[gpu]) / batch
        out[f"predict_b{batch}_s_per_sample"] = round(s, 3)
    out["predict_kv_cache_gib_per_sample"] = round((t + gen) * kv / 2**30, 2)
    out["predict_hours_b16"] = round(PREDICT_CLIPS * out["predict_b16_s_per_sample"] / 3600, 2)
    return out


def main() -> int:
    tokens = token_counts()
    result = {"assumptions": {"peak_tflops": PEAK_TFLOPS, "train_mfu": TRAIN_MFU, "prefill_mfu": PREFILL_MFU,
                              "decode_step_s": DECODE_STEP_S, "stages": STAGES, "predict_clips": PREDICT_CLIPS},
              "tokens": tokens, "models": {}}
    for name, cfg in model_configs().items():
        counts = parameter_counts(cfg)
        result["models"][name] = {"parameters": counts,
                                  **{gpu: plan(cfg, counts, tokens, gpu) for gpu in PEAK_TFLOPS}}
    print(json.dumps(tokens))
    for gpu in PEAK_TFLOPS:
        print(f"\n{gpu} (computed)\n")
        print("| model | params (B) | weights GiB | A: GiB / h | B: GiB / h | C: GiB / h | predict s/sample b1 / b16 |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for name, m in result["models"].items():
            p = m[gpu]
            cells = [f"{p[s]['memory_gib']} / {p[s]['hours']}" for s in STAGES]
            print(f"| {name} | {m['parameters']['total'] / 1e9:.2f} | {p['weights_gib']} | " + " | ".join(cells)
                  + f" | {p['predict_b1_s_per_sample']} / {p['predict_b16_s_per_sample']} |")
    out = REPO / "bench" / "out" / "gpu_plan.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
