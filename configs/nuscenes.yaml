# KEPT on real nuScenes with local Qwen2-VL weights: the paper's settings.
#
#   kept run --config configs/nuscenes.yaml dataset.dataroot=/data/sets/nuscenes vlm.model=/models/Qwen2-VL-2B-Instruct
#
# Values not listed keep the defaults of `kept config`. Nothing is downloaded: the dataroot and the model
# directory must exist locally (a missing path is an error naming it).
run:                                   # how it runs, in no artifact key; the arithmetic: docs/data-path.md
  # Loader workers per stage (spawned, order-preserving: the same batches as 0), for a 16-core H100 host.
  # Per core (bench/bench_loaders.py, CPU time on 1600x900 JPEGs): a 504x280 frame is 6.3 ms to decode with
  # draft + 1.1 ms to Qwen2-VL pixels = 7.4 ms. One H100 (docs/gpu-plan.md, Qwen2-VL-2B, computed) takes
  # 0.016 / 0.083 / 0.277 s per Stage A / B / C sample of 1 / 6 / 21 frames, so the image work is 0.47 / 0.54 /
  # 0.56 of a core: 1 worker each; 2 leave room for tokenising and collating (not measured) and a slower core.
  # Encoder: 2 augmented views (apply_view, 30 ms each) + 7 frame decodes (336x336, 6.8 ms) = 108 ms per clip;
  # the H100 could take ~700 clips/s (computed, 30 % MFU) = 76 cores, so it gets all but the main core and one
  # spare (14: ~130 clips/s, 50 epochs of 10k clips in ~64 min; on a smaller host use its cores - 2).
  loader_workers: {encoder: 14, stage_a: 2, stage_b: 2, stage_c: 2}
  cache_mib:                           # byte bounds, MiB per stage (shared by its main process and workers)
    frames: 5120                       # the encoder split's ~14.3k CAM_FRONT frames at 336x336 are 4.5 GiB: all fit in one process
    images: 2048                       # 504x280 RGB, 0.40 MiB each: ~5.1k frames (predict's query windows, recurring exemplars)
    pixels: 2048                       # 3.23 MiB each: ~630 frames (a miss re-costs 1.1 ms of processing)
    features: 12288                    # predict, on the GPU: 2B 0.53 MiB each (all ~21k frames), 7B 1.23 MiB (~10k)

dataset:
  source: nuscenes
  dataroot: /data/sets/nuscenes        # holds samples/, maps/ and v1.0-trainval/
  version: v1.0-trainval               # or v1.0-mini (splits mini_train / mini_val)

split:
  proportions: {encoder: 10000, finetune: 10000, kb: 10000, val: 4000}   # paper: 10k / 10k / 10k / 4k samples
  eval_split: val                      # the official val split is the held-out test set

clips:
  navigation: command                  # UniAD/VAD command from the GT endpoint (leaks the future; `none` does not)

encoder:                               # paper §3.2: Swin-T at 224, P=16, C'=64, 4x8-head temporal, 50 epochs
  model:
    variant: full
    swin: tiny
    image_size: [224, 224]
    patch_size: 16
    fused_channels: 64
    temporal_layers: 4
    temporal_heads: 8
    pretrained_swin_path: null         # optional local timm Swin-T weights (.safetensors); never downloaded
  epochs: 50
  batch_size: 8
  lr_encoder: 1.0e-5
  lr_head: 1.0e-4
  lr_schedule: constant                # paper: no schedule stated (the demo default is a cosine with warm-up)
  warmup_epochs: 0
  weight_decay: 1.0e-4
  temperature: 0.07
  queue_size: 1024
  hard_negatives: 10

kb:
  strategy: kmeans_hnsw
  n_clusters: 10
  ef_construction: 200
  ef_search: 50

retrieve:
  top_k: 5

vlm:
  model: /models/Qwen2-VL-2B-Instruct  # or Qwen2-VL-7B / Qwen2.5-VL-3B / -7B (local directory)
  image_width: 504                     # multiples of 28; 504x280 = 180 visual tokens per frame
  image_height: 280
  input_protocol: paper_ego             # ego status + GT-derived command (Table 2 `*` rows); paper_no_ego, ego_no_command, no_command

pretrain: {enabled: false}               # real weights know numbers: no kinematics pretraining
stage_a: {epochs: 5, lr: 1.0e-4, per_device_batch_size: 1, grad_accum: 8, max_samples: 100000}
stage_b: {epochs: 10, lr: 1.0e-4, per_device_batch_size: 1, grad_accum: 8}
stage_c: {epochs: 10, lr: 1.0e-4, per_device_batch_size: 1, grad_accum: 8, top_k: 2}

predict:
  subset: test
  top_k: 2
  constrained: true
  max_new_tokens: 256                  # Qwen's tokenizer writes digits one by one: a contract answer is ~190 tokens (docs/gpu-plan.md)
  batch_size: 16

# What `kept ablate NAME` sweeps (in no artifact key). Table 7 needs the local checkpoints named:
# ablations:
#   backbones:                         # vlm.model per variant; `--backbone DIR` flags replace this list
#     - /models/Qwen2-VL-2B-Instruct
#     - /models/Qwen2-VL-7B-Instruct
#     - /models/Qwen2.5-VL-3B-Instruct
#     - /models/Qwen2.5-VL-7B-Instruct
#   top_ks: [0, 1, 2, 3, 4]            # Table 4 (each <= retrieve.top_k)
#   retrieval_strategies: [exact, kmeans, hnsw, kmeans_hnsw]   # Table 5 (each built by kb; see kb.ablation_strategies)
