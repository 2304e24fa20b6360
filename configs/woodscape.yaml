# SynDistNet on WoodScape, the paper's settings (Ravi Kumar et al., WACV 2021, implementation details):
# 512×256 crops of the fisheye images, batch 20, Ranger (RAdam + Lookahead), lr 1e-4 for 12 epochs then
# 1e-5 for the last 5 of 17, single-scale output, translation rescaled to speed × time; distances are
# evaluated up to 40 m.
#
#   syndist train --config configs/woodscape.yaml --set data.root=/data/woodscape --out runs/woodscape
#   torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config configs/woodscape.yaml \
#       --set data.root=/data/woodscape --out runs/woodscape
# Faster on a recent GPU, outside the paper's description: --set run.precision=bf16 run.channels_last=true
# One pose network for the whole rig, outside the paper's description too: --set pose_frame=vehicle
data:
  source: woodscape
  root: null            # the WoodScape folder: --set data.root=PATH
  train_split: train
  val_split: val
  width: 512
  height: 256
  batch_size: 20
  cameras: [FV, MVL, MVR, RV]
model:
  depth: 18
  use_attention: true
  use_semantic_guidance: true
  num_scales: 1
loss:
  robust: adaptive
  scale_recovery: rescale
masking:
  use_masking: true
  epsilon: 0.1
  start_epoch: 12
mtl:
  form: paper
optim:
  name: ranger
  lr: 1.0e-4
schedule:
  epochs: 17
  decay_epochs: [12]
  decay_factor: 0.1
run:
  out: runs/woodscape
  device: auto
  precision: fp32
  checkpoint_every: 2000
  eval_every: 2000
