# Real-size rehearsal (issue 19): the whole `kept run` path on a stand-in of a real checkpoint, sized to a
# 2-core CPU: a tiny synthetic world, 56x56 frames, 2 optimizer steps per stage, 2 predicted clips.
#
#   python -m tests.support.vlm_standin /tmp/standin-2b --layers 2        # or no --layers: the full 2B
#   kept run --config configs/rehearsal.yaml vlm.model=/tmp/standin-2b
#   python bench/rehearsal.py --layers 2                               # both, plus the measured report
#
# Everything else is the paper's recipe (configs/nuscenes.yaml): LoRA rank 8 / alpha 16 on the LM's linear
# layers, vision tower and projector frozen, K = 2 exemplars in Stage C and predict, constrained decoding.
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
  top_k: 5
  bench: false
vlm:
  model: /tmp/kept-standin/qwen2-vl-2b-instruct   # replaced on the command line (vlm.model=...)
  image_width: 56
  image_height: 56
  input_protocol: paper_ego
  dtype: float32                      # CPU; on a GPU: bfloat16
pretrain: {enabled: false}               # real weights know numbers: no kinematics pretraining
stage_a: {lr: 1.0e-4, trainable: {vision_tower: frozen, merger: frozen, language_model: lora, embed_tokens: frozen, lm_head: frozen}, max_samples: 2, epochs: 1, per_device_batch_size: 1, grad_accum: 1, checkpoint_every_steps: 0, val_limit: 1, gradient_checkpointing: true}
stage_b: {lr: 1.0e-4, trainable: {vision_tower: frozen, merger: frozen, language_model: lora, embed_tokens: frozen, lm_head: frozen}, max_samples: 2, epochs: 1, per_device_batch_size: 1, grad_accum: 1, checkpoint_every_steps: 0, val_limit: 1, gradient_checkpointing: true}
stage_c: {lr: 1.0e-4, trainable: {vision_tower: frozen, merger: frozen, language_model: lora, embed_tokens: frozen, lm_head: frozen}, max_samples: 2, epochs: 1, per_device_batch_size: 1, grad_accum: 1, checkpoint_every_steps: 0, val_limit: 1, gradient_checkpointing: true, top_k: 2, clips_file: finetune.parquet}
predict:
  top_k: 2
  limit: 2
  batch_size: 2
  max_new_tokens: 256                 # the real tokenizer writes digits one by one: a contract answer is ~190 tokens
baselines:
  mlp: {epochs: 20, hidden_dim: 16}
evaluate:
  n_report_clips: 1
