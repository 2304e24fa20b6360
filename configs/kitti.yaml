# SynDistNet on KITTI raw (pinhole camera 2), the paper's settings: 640×192, batch 20, Ranger, lr 1e-4 for
# 12 epochs then 1e-5 for 5 of 17; the network predicts depth (D = 1/(a·σ + b)); evaluated up to 80 m.
#
#   syndist train --config configs/kitti.yaml --set data.root=/data/kitti_raw --out runs/kitti
data:
  source: kitti
  root: null            # the folder holding the date folders: --set data.root=PATH
  train_split: train
  val_split: val
  width: 640
  height: 192
  batch_size: 20
model:
  depth: 18
  range_kind: depth
  num_scales: 1
  # KITTI raw has no semantic labels: the distance network alone (with attention), no dynamic mask
  use_semantic_head: false
  use_semantic_guidance: false
masking:
  use_masking: false
loss:
  robust: adaptive
  scale_recovery: rescale
optim:
  name: ranger
  lr: 1.0e-4
schedule:
  epochs: 17
  decay_epochs: [12]
  decay_factor: 0.1
run:
  out: runs/kitti
  device: auto
  checkpoint_every: 2000
  eval_every: 2000
