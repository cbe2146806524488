# The embedded default: synthetic nuScenes-format world, tiny Qwen2-VL, sized for a 2-core CPU.
#
#   kept run                                    # uses this file when no --config is given
#   kept config > configs/default.yaml          # regenerate after changing a default in kept_lib
#
# Every value here equals the config classes' defaults (a test keeps them in step); change a copy, or
# override single values on the command line (`kept run encoder.epochs=10`).
store:
  root: null
run:
  show_progress: true
  publish_prefect_artifacts: true
  task_runner: sequential
  dask_address: null
  dask_workers: 2
  numerics: native
  local_processes: null
dataset:
  source: synthetic
  dataroot: null
  version: null
  synthetic:
    seed: 0
    n_scenes: 40
    n_val_scenes: 8
    scene_keyframes: 40
    image_width: 192
    image_height: 108
    jpeg_quality: 85
    render_images: true
    version: v1.0-synth
    agent_density: 1.0
    night_fraction: 0.15
    dusk_glare_fraction: 0.1
    rain_fraction: 0.15
    lidar_rings: 8
    lidar_azimuth_steps: 180
    annotation_radius_m: 60.0
  spot_check_files: 200
split:
  proportions:
    encoder: 10000.0
    finetune: 10000.0
    kb: 10000.0
    val: 4000.0
  seed: 0
  eval_split: val
clips:
  history_frames: 6
  future_frames: 6
  stride: 1
  finetune_sft_stride: 7
  pose_channel: LIDAR_TOP
  navigation: command
  command_threshold_m: 2.0
  waypoint_steps: 6
  require_full_future: true
  on_missing_image: fail
  verify_images: header
  on_unknown_category: fail
  eval_agents_subsets:
  - val
  - test
  vqa_subsets:
  - finetune
  - val
  vqa_max_distance_m: 50.0
  vqa_min_visibility: 2
  vqa_min_box_px: 4.0
encoder:
  model:
    variant: full
    swin: demo
    image_size:
    - 64
    - 64
    patch_size: 8
    freq_hidden: 256
    fused_channels: 32
    temporal_layers: 4
    temporal_heads: 4
    temporal_mlp_ratio: 4.0
    temporal_dropout: 0.0
    frames: 7
    head_hidden: 256
    embed_dim: 128
    fast_fusion: true
    pretrained_swin_path: null
  augment:
    crop_scale:
    - 0.8
    - 1.0
    crop_ratio:
    - 0.75
    - 1.3333333
    hflip_p: 0.0
    jitter_p: 0.8
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.05
    blur_p: 0.2
    blur_sigma:
    - 0.1
    - 1.5
    load_scale: 1.5
  epochs: 10
  batch_size: 8
  lr_encoder: 0.0001
  lr_head: 0.0003
  lr_schedule: cosine
  warmup_epochs: 0.5
  weight_decay: 0.0001
  temperature: 0.07
  queue_size: 1024
  hard_negatives: 10
  negatives_include_positive: true
  exclude_same_scene_negatives: true
  negative_window: null
  batch_sampler: scene_diverse
  val_source: val_subset
  val_fraction: 0.1
  max_train_clips: null
  max_val_clips: 64
  select_by: val_loss
  retrieval_database: kb
  retrieval_k: 1
  retrieval_max_clips: 1024
  seed: 0
  torch_threads: null
kb:
  strategy: kmeans_hnsw
  ablation_strategies:
  - exact
  - kmeans
  - hnsw
  - kmeans_hnsw
  n_clusters: 10
  n_init: 10
  max_iter: 300
  seed: 42
  space: cosine
  M: 16
  ef_construction: 200
  ef_search: 50
  n_probe: 2
  probe_margin: 0.1
  num_threads: -1
  embed_batch_size: 16
retrieve:
  top_k: 5
  strategy: null
  ef_search: null
  n_probe: null
  subsets:
  - finetune
  - val
  - test
  bench: true
  bench_top_ks:
  - 1
  - 2
  - 3
  - 4
  - 5
  bench_max_queries: 2000
  bench_warmup: 200
  bench_seed: 0
vlm:
  model: tiny
  image_width: 56
  image_height: 56
  input_protocol: paper_ego
  seed: 0
  device: auto
  dtype: auto
  cpu_threads: null
  tiny_hidden_size: 128
  tiny_intermediate_size: 256
  tiny_num_layers: 2
  tiny_num_heads: 4
  tiny_num_kv_heads: 2
  tiny_vision_depth: 2
  tiny_vision_embed_dim: 64
  tiny_vision_num_heads: 2
  tiny_vision_mlp_ratio: 2
  tiny_patch_size: 14
  tiny_spatial_merge_size: 2
  tiny_number_tokens: numbers
  tiny_number_embedding: random
  tiny_vocab_size: 2048
  tiny_max_position_embeddings: 8192
pretrain:
  enabled: true
  epochs: 1.0
  max_steps: 0
  lr: 0.003
  head_lr: null
  weight_decay: 0.0
  adam_betas:
  - 0.9
  - 0.999
  warmup_ratio: 0.05
  scheduler: cosine
  max_grad_norm: 1.0
  per_device_batch_size: 8
  grad_accum: 1
  lora_rank: 8
  lora_alpha: 16.0
  lora_dropout: 0.0
  target_modules:
  - q_proj
  - k_proj
  - v_proj
  - o_proj
  - gate_proj
  - up_proj
  - down_proj
  trainable:
    vision_tower: frozen
    merger: frozen
    language_model: full
    lm_head: full
  gradient_checkpointing: false
  checkpoint_every_steps: 100
  keep_checkpoints: 2
  merge_previous: true
  max_samples: 4000
  val_limit: 32
  eval_every_steps: 0
  seed: 0
  number_label_sigma: 0.0
  supervise: last_answer
  save_merged: true
  top_k: 2
  reference_spread: 1.0
  change_probability: 0.5
  stopped_fraction: 0.2
  max_speed: 14.0
  command_threshold_m: 2.0
  noise_frames: 16
stage_a:
  enabled: true
  epochs: 1.0
  max_steps: 0
  lr: 0.003
  head_lr: null
  weight_decay: 0.0
  adam_betas:
  - 0.9
  - 0.999
  warmup_ratio: 0.1
  scheduler: cosine
  max_grad_norm: 1.0
  per_device_batch_size: 2
  grad_accum: 1
  lora_rank: 8
  lora_alpha: 16.0
  lora_dropout: 0.0
  target_modules:
  - q_proj
  - k_proj
  - v_proj
  - o_proj
  - gate_proj
  - up_proj
  - down_proj
  trainable:
    vision_tower: frozen
    merger: frozen
    language_model: lora
    lm_head: frozen
  gradient_checkpointing: false
  checkpoint_every_steps: 20
  keep_checkpoints: 2
  merge_previous: true
  max_samples: 320
  val_limit: 16
  eval_every_steps: 0
  seed: 0
  number_label_sigma: 0.0
  supervise: last_answer
  save_merged: true
  tasks:
  - classify
  - size
  - distance
  questions_per_object: 3
  min_visibility: 2
  max_distance_m: 80.0
stage_b:
  enabled: true
  epochs: 2.0
  max_steps: 0
  lr: 0.003
  head_lr: null
  weight_decay: 0.0
  adam_betas:
  - 0.9
  - 0.999
  warmup_ratio: 0.1
  scheduler: cosine
  max_grad_norm: 1.0
  per_device_batch_size: 2
  grad_accum: 1
  lora_rank: 8
  lora_alpha: 16.0
  lora_dropout: 0.0
  target_modules:
  - q_proj
  - k_proj
  - v_proj
  - o_proj
  - gate_proj
  - up_proj
  - down_proj
  trainable:
    vision_tower: frozen
    merger: frozen
    language_model: lora
    lm_head: frozen
  gradient_checkpointing: false
  checkpoint_every_steps: 20
  keep_checkpoints: 2
  merge_previous: true
  max_samples: 160
  val_limit: 16
  eval_every_steps: 0
  seed: 0
  number_label_sigma: 0.0
  supervise: last_answer
  save_merged: true
  clips_file: finetune.parquet
stage_c:
  enabled: true
  epochs: 3.0
  max_steps: 0
  lr: 0.003
  head_lr: null
  weight_decay: 0.0
  adam_betas:
  - 0.9
  - 0.999
  warmup_ratio: 0.1
  scheduler: cosine
  max_grad_norm: 1.0
  per_device_batch_size: 2
  grad_accum: 1
  lora_rank: 8
  lora_alpha: 16.0
  lora_dropout: 0.0
  target_modules:
  - q_proj
  - k_proj
  - v_proj
  - o_proj
  - gate_proj
  - up_proj
  - down_proj
  trainable:
    vision_tower: frozen
    merger: frozen
    language_model: lora
    lm_head: frozen
  gradient_checkpointing: false
  checkpoint_every_steps: 20
  keep_checkpoints: 2
  merge_previous: true
  max_samples: 256
  val_limit: 16
  eval_every_steps: 0
  seed: 0
  number_label_sigma: 0.0
  supervise: last_answer
  save_merged: true
  top_k: 2
  clips_file: finetune.parquet
predict:
  subset: test
  top_k: 2
  batch_size: 16
  max_new_tokens: 96
  constrained: true
  do_sample: false
  temperature: 1.0
  top_p: 1.0
  number_choice: mean
  on_failure: constant_velocity_last_displacement
  bounds:
    max_abs_position_m: 180.0
    max_velocity_kmh: 216.0
  limit: null
  kv_cache: static
  cache_exemplar_pixels: true
baselines:
  subsets:
  - test
  methods:
  - stay_still
  - constant_velocity_current_speed
  - constant_velocity_last_displacement
  - constant_velocity_yaw_rate
  - ego_mlp
  - traj_mlp
  - retrieval_top1
  - retrieval_mean_topk
  retrieval_mean_k: null
  yaw_rate_eps: 0.001
  mlp:
    train_subset: finetune
    hidden_dim: 128
    n_hidden_layers: 2
    epochs: 300
    batch_size: 256
    lr: 0.001
    weight_decay: 0.0001
    seed: 0
evaluate:
  subset: test
  protocols:
  - uniad_noavg
  - stp3_temavg
  - kept_authors
  include_pedestrians: null
  failure_policy: stay_still
  max_abs_position_m: 180.0
  sample_set: predicted
  methods: null
  kept_label: KEPT
  exact_collision: true
  object_level_ratio: true
  object_level_categories:
  - vehicle
  - human
  - animal
  - movable_object
  object_level_inflate_m: 0.1
  n_report_clips: 4
  report_clip_ids: []
  report_overlay_methods:
  - constant_velocity_current_speed
ablations:
  top_ks:
  - 0
  - 1
  - 2
  - 3
  - 4
  top_k_training: fixed
  encoder_variants:
  - spatial_only
  - frequency_only
  - full
  retrieval_strategies:
  - exact
  - kmeans
  - hnsw
  - kmeans_hnsw
  backbones: []
