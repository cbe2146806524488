"""Time one K=2 KEPT sample end to end on a randomly initialised Qwen2-VL-2B (paper Table 7: 7.36 s on an A800).

How to run (from the repository root; nothing is downloaded):

    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py                       # cuda, bf16, Qwen2-VL-2B architecture
    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py --image-size 812x448  # larger frames (~1.0 M px per 3 frames)
    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py --tiny                # CPU dry run with the tiny dims

The model is Qwen2VLForConditionalGeneration built from Qwen2-VL-2B-Instruct's architecture written out
below (28 layers, hidden 1536, 12 heads / 2 KV heads, MLP 8960, vocab 151936, vision 32 x 1280 with patch
14 and merge 2), random weights in bf16 on the GPU. The tokenizer is the tiny one built here with Qwen2's
pre-tokenizer (digits one by one), so the prompt and the answer have about the token counts the real
tokenizer gives; the special-token ids in the config are pointed at it (the architecture is unchanged).
The sample is our real prompt (system, 2 exemplars with their futures, the target: 21 frames) through
the real processor and the constrained decoder, greedy. With random weights the constrained decoder
still emits a full contract instance, so the generated length is realistic.

Reported per repeat: encode (processor) s, generate s (prefill + decode), total s, prompt tokens,
generated tokens; then the mean total over repeats after one warm-up. JSON to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
os.environ.setdefault("HF_HUB_OFFLINE", "1")

#: Qwen2-VL-2B-Instruct's architecture (config.json of the release), without token ids.
QWEN2_VL_2B = {
    "text_config": {
        "vocab_size": 151936,
        "hidden_size": 1536,
        "intermediate_size": 8960,
        "num_hidden_layers": 28,
        "num_attention_heads": 12,
        "num_key_value_heads": 2,
        "hidden_act": "silu",
        "max_position_embeddings": 32768,
        "rms_norm_eps": 1e-6,
        "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
        "use_sliding_window": False,
    },
    "vision_config": {
        "depth": 32,
        "embed_dim": 1280,
        "hidden_size": 1536,
        "mlp_ratio": 4,
        "num_heads": 16,
        "in_channels": 3,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
    },
    "tie_word_embeddings": True,
}


def build_model(tokenizer, tiny: bool, device, dtype):
    import torch
    from transformers import Qwen2VLConfig, Qwen2VLForConditionalGeneration

    ids = tokenizer.convert_tokens_to_ids
    arch = json.loads(json.dumps(QWEN2_VL_2B))
    if tiny:
        arch["text_config"].update(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                   num_attention_heads=4, num_key_value_heads=2)
        arch["text_config"]["rope_parameters"]["mrope_section"] = [2, 3, 3]
        arch["vision_config"].update(depth=2, embed_dim=32, hidden_size=64, num_heads=2, mlp_ratio=2)
    arch["text_config"].update(bos_token_id=ids("<|endoftext|>"), eos_token_id=ids("<|im_end|>"), pad_token_id=ids("<|endoftext|>"))
    cfg = Qwen2VLConfig(
        **arch,
        image_token_id=ids("<|image_pad|>"),
        video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"),
        vision_end_token_id=ids("<|vision_end|>"),
    )
    torch.manual_seed(0)
    with torch.device(device):
        model = Qwen2VLForConditionalGeneration._from_config(cfg, dtype=dtype)
    return model.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="CPU dry run with tiny dims (checks the script, times nothing useful)")
    ap.add_argument("--image-size", default="448x252", help="WxH every frame is resized to (multiples of 28)")
    ap.add_argument("--k", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-new-tokens", type=int, default=256)
    ap.add_argument("--out", type=Path, default=Path("bench/out/gpu_qwen2vl_2b_latency.json"))
    args = ap.parse_args()

    import torch
    from PIL import Image
    from transformers import LogitsProcessorList

    from kept_lib.vlm.backbone import build_tiny_processor
    from kept_lib.vlm.config import VLMConfig
    from kept_lib.vlm.constrained import TrajectoryJSONLogitsProcessor, end_token_id_of
    from kept_lib.vlm.contract import parse_trajectory
    from kept_lib.vlm.prompts import SceneInputs, build_messages, encode_messages, prompt_corpus
    from kept_lib.vlm.tokenizer import build_tiny_tokenizer

    w, h = (int(v) for v in args.image_size.lower().split("x"))
    if args.tiny:
        w, h = 56, 56
        device, dtype = torch.device("cpu"), torch.float32
        torch.set_num_threads(1)  # tiny ops: threads only add OpenMP spin-waits
    else:
        if not torch.cuda.is_available():
            sys.exit("no CUDA device: run with --tiny for a CPU dry run")
        device, dtype = torch.device("cuda"), torch.bfloat16
    vlm = VLMConfig(image_width=w, image_height=h)
    tokenizer = build_tiny_tokenizer(prompt_corpus(0), vocab_size=2048, pre_split="qwen")
    processor = build_tiny_processor(vlm, tokenizer)
    model = build_model(tokenizer, args.tiny, device, dtype)
    n_params = sum(p.numel() for p in model.parameters())

    rng = np.random.RandomState(0)

    def scene(with_future: bool) -> SceneInputs:
        imgs = [Image.fromarray(rng.randint(0, 255, (h, w, 3), dtype=np.uint8)) for _ in range(7)]
        v = float(rng.uniform(3, 12))
        t = np.arange(-6, 1) * 0.5
        fut = (v * np.arange(1, 7) * 0.5, np.zeros(6), np.full(6, v)) if with_future else None
        return SceneInputs(imgs, None, v * t, 0.1 * t, np.full(7, v), v, 0.2, 0.0, 0.01, "straight", 30.0, 0.5, fut)

    end = end_token_id_of(tokenizer)
    runs = []
    for i in range(args.repeats + 1):
        msgs = build_messages(scene(False), [scene(True) for _ in range(args.k)], include_ego_status=True)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        batch = encode_messages(processor, msgs, None, add_generation_prompt=True).to(device)
        batch["pixel_values"] = batch["pixel_values"].to(dtype)
        t1 = time.perf_counter()
        lp = TrajectoryJSONLogitsProcessor(tokenizer, end, args.max_new_tokens)
        with torch.inference_mode():
            out = model.generate(**batch, max_new_tokens=args.max_new_tokens, do_sample=False, temperature=None,
                                 top_p=None, top_k=None, eos_token_id=[end], pad_token_id=tokenizer.pad_token_id,
                                 logits_processor=LogitsProcessorList([lp]))
        if device.type == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        gen = out[0, batch["input_ids"].shape[1]:]
        text = tokenizer.decode(gen, skip_special_tokens=True)
        run = {"encode_s": round(t1 - t0, 3), "generate_s": round(t2 - t1, 3), "total_s": round(t2 - t0, 3),
               "prompt_tokens": int(batch["input_ids"].shape[1]), "generated_tokens": int(gen.numel()),
               "parsed": parse_trajectory(text).ok}
        print(("warm-up " if i == 0 else f"run {i}  ") + json.dumps(run), flush=True)
        if i:
            runs.append(run)
    result = {
        "command": "python " + " ".join(sys.argv),
        "device": torch.cuda.get_device_name(0) if device.type == "cuda" else f"cpu ({platform.machine()})",
        "dtype": str(dtype), "parameters": n_params, "k": args.k, "image_size": [w, h], "frames": 7 * (args.k + 1),
        "runs": runs, "mean_total_s": round(float(np.mean([r["total_s"] for r in runs])), 3),
        "paper_s_per_sample": 7.36, "torch": torch.__version__,
    }
    if device.type == "cuda":
        result["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}))


if __name__ == "__main__":
    main()
