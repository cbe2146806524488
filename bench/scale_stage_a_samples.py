"""Stage A's sample building alone, on a rehearsal store: is it linear in samples? (docs/scale.md)

    python bench/scale_stage_a_samples.py /tmp/kept-scale/store-200 /tmp/kept-scale/world-200
    python bench/scale_stage_a_samples.py /tmp/kept-scale/store-850 /tmp/kept-scale/world-850

The rehearsal's fit put Stage A's ``data_s`` at exponent 1.16 between 200 and 850 scenes; this repeats what
``run_lora_stage`` does before training, part by part, on the store's clips artifact: build the samples
(``build_stage_a_samples``, the paper's 100k cap), check every image path against the dataroot, write
train.jsonl, the LLaMA-Factory export, and the data digest, three times in one process (the first as cold as
the stage's: its image headers read for the first time in the process). Prints the seconds of each part and
the microseconds per sample of each pass.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from kept_lib.dataset.paths import RootedPaths  # noqa: E402
from kept_lib.engine.artifact_keys import digest  # noqa: E402
from kept_lib.finetune.samples import build_stage_a_samples  # noqa: E402
from kept_lib.finetune.sft_files import export_llamafactory, sample_images, write_jsonl  # noqa: E402


def main() -> None:
    store, dataroot = Path(sys.argv[1]), Path(sys.argv[2])
    (clips,) = sorted((store / "clips").glob("*/vqa_objects.parquet"))
    vqa, finetune = pd.read_parquet(clips), pd.read_parquet(clips.parent / "finetune.parquet")
    for attempt in range(1, 4):
        with tempfile.TemporaryDirectory() as out:
            t = [time.perf_counter()]
            samples = build_stage_a_samples(vqa, finetune, dataroot, max_samples=100_000)
            t.append(time.perf_counter())
            rooted = RootedPaths(dataroot)
            for s in samples:
                rooted.check_all(sample_images(s), "a sample's images")
            t.append(time.perf_counter())
            write_jsonl(samples, Path(out) / "train.jsonl")
            t.append(time.perf_counter())
            export_llamafactory(samples, Path(out) / "llamafactory", "kept_stage_a", media_dir=dataroot,
                                mask_history=True)
            t.append(time.perf_counter())
            digest({"train": samples, "val": []})
            t.append(time.perf_counter())
        parts = dict(zip(("build", "check", "jsonl", "export", "digest"), (b - a for a, b in zip(t, t[1:]))))
        total = t[-1] - t[0]
        print(f"pass {attempt}: {len(samples)} samples: " + ", ".join(f"{k} {v:.2f} s" for k, v in parts.items())
              + f"; total {total:.2f} s = {1e6 * total / len(samples):.0f} us per sample", flush=True)
        del samples

if __name__ == "__main__":
    main()
