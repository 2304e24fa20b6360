# SynDistNet on a laptop CPU: `make demo` renders a small synthetic WoodScape-layout dataset into
# data/demo and trains on it for ten minutes. What differs from the paper's configs/woodscape.yaml, and why
# (chapter 09 measures it):
#   - 128×64 images and batch 4: a step in about a second on two cores;
#   - the output starts at 2 m (init_distance) instead of σ = 0.5 ≈ 50 m, where a street gives little signal;
#   - lr 3e-4: ten minutes are a few hundred steps, not 17 epochs;
#   - no loss clipping: with few steps, clipping the largest errors removes most of what there is to learn;
#   - no dynamic-object mask: it starts after an epoch of segmentation training, and its gain is small
#     (the paper calls it incremental on WoodScape); --set masking.enabled=true turns it on.
data:
  source: synthetic
  root: data/demo
  width: 128
  height: 64
  batch_size: 4
  cameras: [FV, MVL, MVR, RV]
model:
  depth: 18
  num_scales: 1
loss:
  robust: adaptive
  scale_recovery: rescale
  clip: false
optim:
  name: ranger
  lr: 3.0e-4
schedule:
  epochs: 1000
  max_minutes: 10
masking:
  enabled: false
init_distance: 2.0
run:
  out: runs/demo
  device: cpu
  log_every: 10
  eval_every: 100
  checkpoint_every: 100
