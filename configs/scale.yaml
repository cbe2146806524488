# The trainval-scale rehearsal (issue 35): every data-building step at the size of nuScenes v1.0-trainval,
# the models CPU-sized and their optimizer steps capped, so that the whole DAG runs on a 2-core machine.
#
#   python bench/scale.py                                  # world (850 scenes, once) + this config + store ops
#   kept run -c configs/scale.yaml dataset.dataroot=/tmp/kept-scale/world-850   # the run alone, on that world
#
# The world is written by `python bench/scale.py world` (kept_lib.synthetic at 850 scenes x 40 keyframes,
# 700 train / 150 val, agent_density 3.6 for ~35 boxes per sample like nuScenes, six 192x108 cameras);
# it is read here as a nuScenes dataroot, as a real run reads v1.0-trainval. Full size: the paper's split
# weights (10k / 10k / 10k / 4k samples of the 700 train scenes; test = the 150 val scenes, every keyframe a
# t0), every clip, the whole kb, retrieval for every finetune / val / test clip, Stage A / B / C samples
# built at the paper's counts (Stage A up to 100k VQA pairs, B and C up to 10k), predict and evaluate
# (three collision protocols) on every test clip, the report. Capped: encoder training clips and epochs,
# pretrain / Stage A / B / C optimizer steps (max_steps). docs/scale.md has the measured figures.
run:
  show_progress: true
dataset:
  source: nuscenes
  dataroot: /tmp/kept-scale/world-850   # bench/scale.py passes the world it wrote (dataset.dataroot=...)
  version: v1.0-synth
  spot_check_files: 200
split:
  proportions: {encoder: 10000, finetune: 10000, kb: 10000, val: 4000}   # the paper's samples
  eval_split: val                        # the 150 official val scenes are the test subset
encoder:                                 # the demo's small TFSF (64x64 frames), trained briefly
  epochs: 1
  max_train_clips: 512                   # of ~7k encoder clips (a seeded subsample): the one training cap
  max_val_clips: 64
  retrieval_max_clips: 1024
kb:
  strategy: kmeans_hnsw                  # and the three other strategies of Table 5 (ablation_strategies)
pretrain:                                # the tiny backbone's number prior, its steps capped
  enabled: true
  lr: 3.0e-3
  per_device_batch_size: 8
  grad_accum: 1
  warmup_ratio: 0.05
  max_samples: 4000
  max_steps: 40
  val_limit: 32
stage_a:                                 # samples at the paper's count, steps capped
  epochs: 1
  lr: 3.0e-3
  per_device_batch_size: 2
  grad_accum: 1
  max_samples: 100000
  max_steps: 20
  val_limit: 16
  trainable: {vision_tower: frozen, merger: frozen, language_model: lora, lm_head: frozen}   # the demo's: LoRA on the LM, pretrain's head kept
stage_b:
  epochs: 1
  lr: 3.0e-3
  per_device_batch_size: 2
  grad_accum: 1
  max_samples: 10000
  max_steps: 20
  val_limit: 16
  trainable: {vision_tower: frozen, merger: frozen, language_model: lora, lm_head: frozen}   # the demo's: LoRA on the LM, pretrain's head kept
stage_c:
  epochs: 1
  lr: 3.0e-3
  per_device_batch_size: 2
  grad_accum: 1
  max_samples: 10000
  max_steps: 20
  val_limit: 16
  trainable: {vision_tower: frozen, merger: frozen, language_model: lora, lm_head: frozen}   # the demo's: LoRA on the LM, pretrain's head kept
  top_k: 2
  clips_file: finetune.parquet           # the stride-1 finetune clips (~7k at this size), capped at 10k
