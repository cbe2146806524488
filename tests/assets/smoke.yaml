# The smallest world and models that still run every KEPT stage for real (CPU smoke tests).
run:
  show_progress: false
dataset:
  synthetic:
    n_scenes: 8
    n_val_scenes: 2
    scene_keyframes: 18
    image_width: 96
    image_height: 54
    lidar_rings: 2
    lidar_azimuth_steps: 24
split:
  proportions: {encoder: 1, finetune: 1, kb: 1, val: 1}
encoder:
  model: {image_size: [32, 32], swin: test, patch_size: 8, fused_channels: 16, temporal_layers: 1, temporal_heads: 2, head_hidden: 32}
  epochs: 1
  batch_size: 4
  queue_size: 16
  hard_negatives: 4
kb:
  n_clusters: 2
  n_init: 1
  ablation_strategies: []
retrieve:
  top_k: 5  # predict.top_k up to 4 in the top_k ablation test
  bench: false
vlm:
  image_width: 56
  image_height: 56
pretrain: {enabled: true, max_samples: 16, val_limit: 2, per_device_batch_size: 2, grad_accum: 2, checkpoint_every_steps: 0, noise_frames: 2}  # 2 x 2: splits over the 2-rank launch test
stage_a: {max_samples: 6, epochs: 1, checkpoint_every_steps: 2, val_limit: 2}
stage_b: {max_samples: 4, epochs: 1, checkpoint_every_steps: 2, val_limit: 2}
stage_c: {max_samples: 4, epochs: 1, checkpoint_every_steps: 2, val_limit: 2, top_k: 1}
predict:
  top_k: 1
  limit: 6
  batch_size: 6
baselines:
  mlp: {epochs: 20, hidden_dim: 16}
evaluate:
  n_report_clips: 1
