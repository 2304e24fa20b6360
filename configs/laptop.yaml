# SynDistNet on a laptop CPU: `make demo` renders a small synthetic WoodScape-layout dataset into
# data/demo and trains on it for ten minutes. What differs from the paper's configs/woodscape.yaml, and why
# (chapter 09 measures it):
#   - 128×64 images and batch 4: a step in about a second on two cores;
#   - the output starts at 2 m (init_distance) instead of σ = 0.5 ≈ 50 m, where a street gives little signal;
#   - Adam at lr 3e-4 instead of Ranger at 1e-4: ten minutes are a hundred to a few hundred steps, not 17
#     epochs. RAdam's automatic warm-up lasts about 2/(1 − β₂) = 2,000 steps (its rectifier is 0.2 at step
#     100) and Lookahead halves the progress of consistent steps: on the paper's schedule that is the first
#     percent of training, on a laptop's it is all of it (a Ranger run made 83 steps without the distance
#     improving); lr 1e-3 is too much: the distance ran to the top of its range within 100 steps;
#   - frame t alone through the network (no backward sequence, no distance consistency, which need the
#     distance of frame t−1 too): half the network's work per sample, spent on more samples;
#   - no loss clipping: with few steps, clipping the largest errors removes most of what there is to learn;
#   - no dynamic-object mask: it starts after an epoch of segmentation training, and its gain is small
#     (the paper calls it incremental on WoodScape); --set masking.use_masking=true turns it on.
#   - the pose network predicts the vehicle's motion (pose_frame: vehicle), which each camera's extrinsic
#     turns into its own: one pose network for the front and rear cameras otherwise learns "forward" for
#     both, and the rear camera's distance never recovers from the wrong sign;
#   - that motion is a car's on a flat road (pose_prior: planar): the network learns the yaw alone and the
#     translation runs along the arc's chord; with six free numbers the rear camera's translation settled
#     perpendicular to the true one in a ten-minute run.
data:
  source: synthetic
  root: data/demo
  width: 128
  height: 64
  batch_size: 4
  cameras: [FV, RV]          # what scripts/demo.sh renders
model:
  encoder_depth: 18
  num_scales: 1
loss:
  robust: adaptive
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
  max_minutes: 10
masking:
  use_masking: false
init_distance: 2.0
backward_sequence: false
pose_frame: vehicle
pose_prior: planar
run:
  out: runs/demo
  device: cpu
  log_every: 10
  eval_every: 100
  checkpoint_every: 100
