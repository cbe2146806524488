"""Real-size rehearsal (issue 19): the whole `kept run` path on a stand-in of Qwen2-VL-2B / Qwen2.5-VL-3B.

    .venv/bin/python bench/rehearsal.py --layers 2                 # develop: 2 decoder layers, real widths + vocab
    OMP_NUM_THREADS=2 .venv/bin/python bench/rehearsal.py          # the full published depth (2B: ~2.2 B parameters)
    .venv/bin/python bench/rehearsal.py --preset qwen2.5-vl-3b-instruct --layers 2

1. writes the stand-in checkpoint (tests.support.vlm_standin) unless it is there;
2. checks what trains: ``apply_trainable`` with the paper's policy on the stand-in gives exactly LoRA A/B on
   the 7 linear layers of every decoder layer (``expected_trainable_names``, computed independently), and
   the stages' own ``trainable.json`` say the same;
3. runs ``kept run --config configs/rehearsal.yaml vlm.model=<stand-in>`` in a child process (the same code
   as a user's run: backbone load through the Auto classes, Stage A/B/C LoRA with merges between stages,
   predict with K=2 and constrained decoding on the 151k vocabulary, evaluate) and records its peak RSS;
4. reports, from the stage summaries: s per training step, s per predicted sample; counted (not run): prompt
   tokens per Stage C / predict sample at the paper's 504x280 frames, with the processor's own resize math
   (``smart_resize``) and the stand-in tokenizer; measured: the constrained decoder's per-token overhead on
   the real vocabulary (table build once, then per generated token, against an unconstrained step).

Writes bench/out/rehearsal_<preset>_<layers>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _scene(rng, w: int, h: int, with_future: bool):
    from PIL import Image

    from kept_lib.vlm.scene_inputs import SceneInputs

    imgs = [Image.fromarray(rng.randint(0, 255, (h, w, 3), dtype=np.uint8)) for _ in range(7)]
    v = float(rng.uniform(3, 12))
    t = np.arange(-6, 1) * 0.5
    fut = (v * np.arange(1, 7) * 0.5, rng.normal(0, 0.5, 6).cumsum(), np.full(6, v)) if with_future else None
    return SceneInputs(imgs, None, v * t, 0.1 * t, np.full(7, v), v, 0.2, -0.1, 0.01, "go straight", 31.2, -1.5, fut)


def count_prompt_tokens(processor, width: int, height: int, k: int = 2, seed: int = 0) -> dict[str, int]:
    """Tokens of one K-exemplar front-view prompt at ``width x height`` frames, counted without running the
    model: the image processor's ``smart_resize`` gives each frame's patch grid (merge 2x2 -> visual
    tokens), the tokenizer counts the chat text with one ``<|image_pad|>`` per image, which the processor
    expands to that many visual tokens. Also the answer's tokens (the contract of the first exemplar)."""
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

    from kept_lib.vlm.contract import format_trajectory
    from kept_lib.vlm.prompts import build_messages

    ip = processor.image_processor
    merge = ip.merge_size
    factor = ip.patch_size * merge
    size = ip.size
    min_px = size.get("shortest_edge") if hasattr(size, "get") else size["shortest_edge"]
    max_px = size.get("longest_edge") if hasattr(size, "get") else size["longest_edge"]
    rh, rw = smart_resize(height, width, factor=factor, min_pixels=min_px, max_pixels=max_px)
    per_image = (rh // ip.patch_size) * (rw // ip.patch_size) // (merge * merge)
    rng = np.random.RandomState(seed)
    exemplars = [_scene(rng, 56, 56, True) for _ in range(k)]
    msgs = build_messages(_scene(rng, 56, 56, False), exemplars, include_ego_status=True)
    text = processor.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True)
    n_images = text.count("<|image_pad|>")
    text_tokens = len(processor.tokenizer(text, add_special_tokens=False)["input_ids"])
    answer = format_trajectory(*exemplars[0].future)
    return {
        "frame": [width, height], "resized_frame": [rw, rh], "visual_tokens_per_frame": int(per_image),
        "frames": n_images, "visual_tokens": int(per_image * n_images),
        "text_tokens": int(text_tokens - n_images),  # the pads themselves are counted as visual tokens
        "prompt_tokens": int(text_tokens - n_images + per_image * n_images),
        "answer_tokens": len(processor.tokenizer(answer, add_special_tokens=False)["input_ids"]) + 1,  # + <|im_end|>
    }


def grammar_overhead(tokenizer, vocab_rows: int, steps: int = 60, batch: int = 2) -> dict[str, float]:
    """Seconds to build the constraint tables for ``tokenizer`` (once per tokenizer, cached) and the
    constrained decoder's cost per generated token on (batch, vocab_rows) scores, driven along a valid
    answer by always taking the best allowed token, against an argmax over the same scores."""
    import torch

    from kept_lib.vlm.constrained import TrajectoryJSONLogitsProcessor, end_token_id_of, get_constraint_tables

    end = end_token_id_of(tokenizer)
    t0 = time.perf_counter()
    tables = get_constraint_tables(tokenizer, end)
    build_s = time.perf_counter() - t0
    lp = TrajectoryJSONLogitsProcessor(tokenizer, end, max_new_tokens=256)
    gen = torch.Generator().manual_seed(0)
    ids = torch.zeros(batch, 1, dtype=torch.long)
    per_token, plain = [], []
    for _ in range(steps):
        scores = torch.randn(batch, vocab_rows, generator=gen)
        t1 = time.perf_counter()
        nxt = scores.argmax(dim=-1)
        plain.append(time.perf_counter() - t1)
        t1 = time.perf_counter()
        masked = lp(ids, scores.clone())
        nxt = masked.argmax(dim=-1)
        per_token.append(time.perf_counter() - t1)
        ids = torch.cat([ids, nxt[:, None]], dim=1)
        if bool((nxt == end).all()):
            break
    return {"table_build_s": round(build_s, 3), "tokens_stepped": len(per_token),
            "min_answer_tokens": int(tables.min_tokens),
            "per_token_ms": round(1e3 * float(np.median(per_token)), 3),
            "argmax_only_ms": round(1e3 * float(np.median(plain)), 3), "batch": batch, "vocab_rows": vocab_rows}


def check_trainable(model_dir: Path) -> dict[str, object]:
    """The paper's freeze policy on the stand-in: exactly LoRA A/B on every LM linear layer."""
    from kept_lib.finetune.config import LLM_LINEAR_LAYERS, StageCConfig
    from kept_lib.finetune.lora import apply_trainable, count_parameters, expected_trainable_names, trainable_parameter_names
    from kept_lib.vlm.backbone import load_vlm

    cfg = StageCConfig()
    model, _ = load_vlm(model_dir, device="cpu", for_training=True)
    n_layers = model.config.text_config.num_hidden_layers
    expected = expected_trainable_names(model, cfg)
    wrapped = apply_trainable(model, cfg)
    got = trainable_parameter_names(wrapped)
    counts = count_parameters(wrapped)
    ok = (got == expected and len(got) == n_layers * len(LLM_LINEAR_LAYERS) * 2
          and all(".lora_" in n and ".language_model.layers." in n for n in got))
    return {"ok": bool(ok), "n_trainable_tensors": len(got), "trainable_parameters": counts["trainable"],
            "total_parameters": counts["total"], "layers": n_layers}


def _latest_summaries(store: Path) -> dict[str, dict]:
    from kept_lib.engine.store import ArtifactStore

    out: dict[str, dict] = {}
    for m in ArtifactStore(store).iter_manifests():
        stage = m.get("stage")
        if stage and (stage not in out or str(m.get("created", "")) > str(out[stage].get("created", ""))):
            out[stage] = m
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="qwen2-vl-2b-instruct")
    ap.add_argument("--layers", type=int, default=None, help="decoder layers = vision blocks (default: published)")
    ap.add_argument("--standin-root", type=Path, default=Path("/tmp/kept-standin"))
    ap.add_argument("--store", type=Path, default=None, help="artifact store (default: a fresh one per size)")
    ap.add_argument("--skip-run", action="store_true", help="only the stand-in, counts and grammar overhead")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("overrides", nargs="*", help="extra key=value for kept run")
    args = ap.parse_args()

    from tests.support.vlm_standin import write_standin_checkpoint

    tag = f"{args.preset}-{args.layers or 'full'}"
    model_dir = args.standin_root / tag
    report: dict[str, object] = {"command": "python " + " ".join(sys.argv), "machine": platform.machine(),
                                 "cpus": os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    t0 = time.perf_counter()
    if not (model_dir / "standin.json").is_file():
        report["standin"] = write_standin_checkpoint(model_dir, args.preset, layers=args.layers,
                                                     log=lambda m: print(m, flush=True))
    else:
        report["standin"] = json.loads((model_dir / "standin.json").read_text())
    print("stand-in:", json.dumps({k: report["standin"][k] for k in ("parameters", "layers", "tokenizer_len")}))
    report["trainable_check"] = check_trainable(model_dir)
    print("trainable:", json.dumps(report["trainable_check"]), flush=True)
    # The processor only: the full-depth model is ~9 GB in fp32, and the `kept run` child below needs the memory.
    from transformers import AutoProcessor

    processor = AutoProcessor.from_pretrained(str(model_dir), local_files_only=True)
    report["prompt_tokens_504x280"] = count_prompt_tokens(processor, 504, 280)
    report["prompt_tokens_56x56"] = count_prompt_tokens(processor, 56, 56)
    print("prompt tokens at 504x280 (counted):", json.dumps(report["prompt_tokens_504x280"]), flush=True)
    report["grammar"] = grammar_overhead(processor.tokenizer, int(report["standin"]["embedding_rows"]))
    print("grammar:", json.dumps(report["grammar"]), flush=True)

    if not args.skip_run:
        store = args.store or (args.standin_root / f"store-{tag}")
        cmd = [sys.executable, "-m", "flows.cli", "--store", str(store), "run", "--config",
               str(REPO / "configs" / "rehearsal.yaml"), f"vlm.model={model_dir}", *args.overrides]
        print("running:", " ".join(cmd), flush=True)
        t1 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
        report["kept_run_s"] = round(time.perf_counter() - t1, 1)
        report["kept_run_rc"] = proc.returncode
        # ru_maxrss of the largest waited-for descendant (KiB on Linux): the run's peak resident memory
        report["peak_rss_gib"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20, 2)
        summaries = _latest_summaries(store)
        stages = {}
        for name in ("backbone", "stage_a", "stage_b", "stage_c", "predict", "evaluate"):
            m = summaries.get(name)
            if m is None:
                continue
            s = m.get("summary", {})
            row = {"seconds": m.get("seconds")}
            if name.startswith("stage_"):
                steps = max(int(s.get("steps_done") or 0), 1)
                row.update(train_s=s.get("train_s"), steps=steps, s_per_step=round(float(s.get("train_s", 0)) / steps, 2),
                           trainable_parameters=s.get("trainable_parameters"), tokens_mean=s.get("tokens_mean_tokens"))
                tj = store / name / m["key"] / "trainable.json"
                if tj.is_file():
                    names = json.loads(tj.read_text())["parameters"]
                    row["trainable_is_llm_lora_only"] = all(".lora_" in n and ".language_model.layers." in n for n in names)
            elif name == "predict":
                row.update({k: s.get(k) for k in ("n_clips", "parsed", "parse_rate", "failures", "wall_s", "generate_s",
                                                   "prompt_tokens_mean", "generated_tokens_mean", "latency_s_mean")
                            if k in s})
                if s.get("n_clips"):
                    row["s_per_sample"] = round(float(s["wall_s"]) / int(s["n_clips"]), 2)
            elif name == "evaluate":
                row["summary"] = {k: v for k, v in s.items() if isinstance(v, (int, float, str))}
            stages[name] = row
        report["stages"] = stages
        print(json.dumps(stages, indent=2), flush=True)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    out = args.out or REPO / "bench" / "out" / f"rehearsal_{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return int(report.get("kept_run_rc", 0) or 0)


if __name__ == "__main__":
    sys.exit(main())
