# The base of `syndist ablate` on a laptop CPU (chapter 10): every row of the ablation trains with these
# settings, and the row sets only its switches (network, robust loss, mask). The benchmark comes first:
#   syndist benchmark --out data/benchmark
#   syndist ablate --config configs/ablation_laptop.yaml --seeds 0 1 2 --jobs 2 --set run.threads=1 \
#       --out results/ablation
# The settings are the course's own enablers, not the paper's contributions (chapter 10 says why each):
# what configs/laptop.yaml changes for a CPU (chapter 09 measures it) — 128×64 images, batch 4, Adam at
# 3e-4, the output starting at 2 m, frame t alone through the network, no loss clipping, one pose network
# for the rig reading the car's motion (pose_frame: vehicle) on a flat road (pose_prior: planar, which suits
# the synthetic world's flat, no-slip drives) — and a budget of 900 updates (five epochs of the benchmark's
# 720 training samples) instead of 17 epochs. σ and α learn at their own rates (optim.weighting_lr,
# optim.robust_lr: 1e-2). The mask starts in the second epoch (update 180), after one epoch of semantic
# training, and acts on the remaining four.
data:
  source: synthetic
  root: data/benchmark
  train_split: train
  val_split: val
  width: 128
  height: 64
  batch_size: 4
  cameras: [FV, MVL, MVR, RV]
  workers: 0
model:
  encoder_depth: 18
loss:
  scale_recovery: rescale
  clip: false
  consistency_weight: 0.0
optim:
  name: adam
  lr: 3.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
schedule:
  epochs: 1000
  max_steps: 900
masking:
  start_epoch: 1
init_distance: 2.0
backward_sequence: false
pose_frame: vehicle
pose_prior: planar
run:
  out: runs/ablation
  device: cpu
  log_every: 10
  eval_every: 100000
  checkpoint_every: 100
  keep_checkpoints: 1
