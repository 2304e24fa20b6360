data:
  source: synthetic
  root: data/benchmark
  depth_root: null
  train_split: train
  val_split: val
  width: 128
  height: 64
  batch_size: 4
  micro_batch_size: null
  workers: 0
  cameras:
  - FV
  - MVL
  - MVR
  - RV
  crop: true
  min_speed_kmh: 1.0
  synthetic_pairs: 2000
  synthetic_val_pairs: 32
  synthetic_seed: 0
  use_next_frame: true
  color_augmentation: true
  augmentation_strength: 0.2
  max_distance: null
model:
  depth: 18
  use_attention: true
  use_distance_head: true
  use_semantic_head: true
  use_semantic_guidance: true
  guidance_gradients: true
  num_classes: 10
  range_kind: distance
  min_range: 0.1
  max_range: 100.0
  num_scales: 1
  in_frames: 1
  pretrained: null
  decoder_channels:
  - 16
  - 32
  - 64
  - 128
  - 256
  init_sigma: 1.0
loss:
  ssim_weight: 0.85
  robust: adaptive
  alpha: 1.0
  alpha_lo: 0.001
  alpha_hi: 1.999
  alpha_init: 1.0
  scale: 0.01
  learn_scale: false
  automask: true
  tie_break: 1.0e-05
  clip: false
  clip_lambda: 0.5
  smoothness_weight: 0.001
  smoothness_decay: 2.0
  consistency_weight: 0.0
  scale_recovery: rescale
  velocity_weight: 0.05
masking:
  use_masking: false
  epsilon: 0.1
  start_epoch: 1
  ground_truth_labels: false
mtl:
  form: paper
  init_sigma: 1.0
  semantic_weight: 1.0
optim:
  name: adam
  lr: 0.0003
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  weight_decay: 0.0
  lookahead_k: 6
  lookahead_alpha: 0.5
  grad_clip_norm: null
  weighting_lr: 0.01
  robust_lr: 0.01
schedule:
  epochs: 1000
  decay_epochs:
  - 12
  decay_factor: 0.1
  warmup_steps: 0
  max_steps: 900
  max_minutes: null
run:
  out: results/ablation/runs/rl_attn_sem/seed_6
  device: cpu
  precision: fp32
  channels_last: false
  compile: false
  seed: 6
  threads: 1
  log_every: 10
  eval_every: 100000
  checkpoint_every: 100
  keep_checkpoints: 1
  nan_policy: stop
  max_skipped: 10
  debug_checks: false
  tensorboard: false
  image_every: null
init_distance: 2.0
backward_sequence: false
pose_frame: vehicle
pose_prior: planar
