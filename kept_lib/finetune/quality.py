"""Does fine-tuning help? Greedy generation on held-out SFT samples, unconstrained, against the ground truth.

``evaluate_lora_quality`` generates for Stage B / C samples (``data/val.jsonl`` of a stage artifact, or any
built with ``kept_lib.finetune.samples``) with the tokens left free (no constrained decoding), and reports the
parse rate and the L2 error (NoAvg: at 1, 2 and 3 s, and their mean) over the parsed answers, plus the
stay-still and both constant-velocity baselines on the same samples (``kept_lib.evaluation.baselines``): the
last displacement from the prompt's past states (shown under every input protocol), the current speed from
the clip rows (``--clips``; a prompt without ego status has no current speed, see docs/vlm.md). ``compare_models`` runs it for several
model folders (e.g. the untrained backbone and the Stage C model) on the same samples.

Usage (after a pipeline run)::

    python -m kept_lib.finetune.quality --model artifacts/backbone/<key>/model \
        --model artifacts/stage_c/<key>/model --samples artifacts/stage_c/<key>/data/val.jsonl \
        --dataroot <dataroot> --image-size 56 56 --clips artifacts/clips/<key>/val.parquet
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Indices of the 1 s, 2 s and 3 s poses among the 6 at 0.5 s steps.
NOAVG_STEPS = {"1s": 1, "2s": 3, "3s": 5}


def _future_of(sample: Mapping[str, Any]) -> np.ndarray:
    from kept_lib.vlm.config import CONTRACT_MAX_ABS, ValueBounds
    from kept_lib.vlm.contract import parse_trajectory

    # a target is data, not a model's answer: only the contract's own limit applies to it
    gt = parse_trajectory(sample["answer"], ValueBounds(max_abs_position_m=CONTRACT_MAX_ABS, max_velocity_kmh=CONTRACT_MAX_ABS))
    if not gt.ok:
        raise ValueError(f"sample {sample.get('id')!r} has no trajectory answer (Stage B / C samples only)")
    return np.stack([gt.x, gt.y], axis=1)  # (6, 2)


def l2_noavg(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """L2 at 1, 2, 3 s (UniAD NoAvg) and their mean.

    Args:
        pred, gt: (N, 6, 2) positions, metres.
    """
    if len(pred) == 0:
        return {k: float("nan") for k in (*NOAVG_STEPS, "avg")}
    d = np.linalg.norm(pred - gt, axis=-1)  # (N, 6)
    out = {k: float(d[:, i].mean()) for k, i in NOAVG_STEPS.items()}
    out["avg"] = float(np.mean([out[k] for k in NOAVG_STEPS]))
    return out


def _last_history_position(sample: Mapping[str, Any]) -> tuple[float, float]:
    """(x, y) at t0-0.5 s from the target scene's past states (``0.5 s ago (x, y, v)``), in the t0 frame."""
    import re

    text = json.dumps(sample["messages"][-1])
    m = re.findall(r"0\.5 s ago \((-?[0-9.]+), (-?[0-9.]+), ", text)
    if not m:
        raise ValueError(f"sample {sample.get('id')!r}: no past state 0.5 s ago in the target scene's text")
    return float(m[-1][0]), float(m[-1][1])


def cv_baselines(samples: Sequence[Mapping[str, Any]], clips=None) -> dict[str, np.ndarray | None]:
    """Both constant-velocity baselines for ``samples``: ``{name: (N, 6, 2) or None}``.

    ``constant_velocity_last_displacement`` comes from the prompt's past states (one decimal, as the model
    sees them); ``constant_velocity_current_speed`` from the clip rows' ``speed_mps`` (``clips``: a clips
    DataFrame holding every sample's ``clip_id``), None without them.
    """
    from kept_lib.evaluation.baselines import constant_velocity_current_speed, constant_velocity_last_displacement

    last = np.array([_last_history_position(s) for s in samples]).reshape(-1, 2)
    hx = np.concatenate([np.zeros((len(last), 5)), last[:, :1], np.zeros((len(last), 1))], axis=1)  # (N, 7)
    hy = np.concatenate([np.zeros((len(last), 5)), last[:, 1:], np.zeros((len(last), 1))], axis=1)
    out: dict[str, np.ndarray | None] = {
        "constant_velocity_last_displacement": constant_velocity_last_displacement(hx, hy),
        "constant_velocity_current_speed": None,
    }
    if clips is not None:
        speed = clips.set_index("clip_id")["speed_mps"]
        missing = [s["clip_id"] for s in samples if s["clip_id"] not in speed.index]
        if missing:
            raise ValueError(f"clips table has no row for sample clip {missing[0]!r}")
        out["constant_velocity_current_speed"] = constant_velocity_current_speed(
            np.array([speed[s["clip_id"]] for s in samples], dtype=np.float64))
    return out


def evaluate_lora_quality(
    model_dir: Path,
    samples: Sequence[Mapping[str, Any]],
    dataroot: Path,
    image_size: tuple[int, int],
    *,
    limit: int = 16,
    batch_size: int = 4,
    max_new_tokens: int = 200,
    device: str = "cpu",
    clips=None,
) -> dict[str, Any]:
    """Unconstrained greedy generation on ``samples``: parse rate, L2 (NoAvg) and baselines.

    Args:
        clips: optional clips DataFrame with the samples' clip rows, for the current-speed baseline.

    Returns:
        {"n", "parse_rate", "l2" (over parsed), "l2_cv_fallback" (failures replaced by the last-displacement
        baseline, predict's fallback), "stay_still", "constant_velocity_last_displacement",
        "constant_velocity_current_speed" (None without ``clips``), "s_per_sample", "example"}.
    """
    import torch

    from kept_lib.finetune.encoding import SFTEncoder
    from kept_lib.vlm.backbone import load_vlm
    from kept_lib.vlm.contract import parse_trajectory
    from kept_lib.vlm.chat_encoding import encode_batch

    samples = list(samples)[:limit]
    model, processor = load_vlm(Path(model_dir), device=device, dtype=torch.float32, for_training=False)
    enc = SFTEncoder(processor, dataroot, image_size)
    gts, preds, ok, texts = [], [], [], []
    t0 = time.monotonic()
    for i in range(0, len(samples), batch_size):
        chunk = samples[i : i + batch_size]
        feats = encode_batch(processor, [enc.chat(s) for s in chunk], add_generation_prompt=True,
                             pixel_cache=enc.pixels)
        feats = {k: v.to(device) for k, v in feats.items()}
        with torch.no_grad():
            out = model.generate(**feats, max_new_tokens=max_new_tokens, do_sample=False,
                                 eos_token_id=enc.eos_id, pad_token_id=enc.pad_id)
        new = out[:, feats["input_ids"].shape[1] :]
        for s, ids in zip(chunk, new):
            text = processor.tokenizer.decode(ids, skip_special_tokens=True)
            texts.append(text)
            res = parse_trajectory(text)
            gts.append(_future_of(s))
            ok.append(bool(res.ok))
            preds.append(np.stack([res.x, res.y], axis=1) if res.ok else None)
    wall = time.monotonic() - t0
    gt = np.stack(gts) if gts else np.zeros((0, 6, 2))
    cvs = cv_baselines(samples, clips) if samples else {"constant_velocity_last_displacement": gt,
                                                        "constant_velocity_current_speed": None}
    cv = cvs["constant_velocity_last_displacement"]
    parsed = np.array(ok, dtype=bool)
    pred_parsed = np.stack([p for p in preds if p is not None]) if parsed.any() else np.zeros((0, 6, 2))
    filled = np.stack([p if p is not None else c for p, c in zip(preds, cv)]) if samples else gt
    return {
        "model": str(model_dir),
        "n": len(samples),
        "parse_rate": float(parsed.mean()) if samples else float("nan"),
        "l2": l2_noavg(pred_parsed, gt[parsed]),
        "l2_cv_fallback": l2_noavg(filled, gt),
        "stay_still": l2_noavg(np.zeros_like(gt), gt),
        **{name: None if pred is None else l2_noavg(pred, gt) for name, pred in cvs.items()},
        "s_per_sample": wall / max(len(samples), 1),
        "example": texts[0] if texts else "",
    }


def compare_models(model_dirs: Sequence[Path], samples, dataroot, image_size, **kw) -> list[dict[str, Any]]:
    """``evaluate_lora_quality`` for each model on the same samples."""
    return [evaluate_lora_quality(m, samples, dataroot, image_size, **kw) for m in model_dirs]


def main(argv: Sequence[str] | None = None) -> None:
    from kept_lib.finetune.sft_files import read_jsonl

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", action="append", required=True, help="model folder (repeatable)")
    ap.add_argument("--samples", required=True, help="a Stage B/C data/val.jsonl")
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--image-size", type=int, nargs=2, default=(56, 56))
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--clips", help="the clips parquet of the samples (for the current-speed baseline)")
    args = ap.parse_args(argv)
    clips = None
    if args.clips:
        from kept_lib.clips.schema import read_clips

        clips = read_clips(Path(args.clips))
    rows = compare_models([Path(m) for m in args.model], read_jsonl(Path(args.samples)), Path(args.dataroot),
                          tuple(args.image_size), limit=args.limit, clips=clips)
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
