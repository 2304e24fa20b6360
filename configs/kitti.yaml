# SynDistNet on KITTI raw (pinhole camera 2), the paper's settings: 640×192, batch 20, Ranger, lr 1e-4 for
# 12 epochs then 1e-5 for 5 of 17; the network predicts depth (D = 1/(a·σ + b)); evaluated up to 80 m.
#
#   syndist train --config configs/kitti.yaml --set data.root=/data/kitti_raw --out runs/kitti
#   syndist evaluate --checkpoint runs/kitti/checkpoints/step_NNNNNNN.pt --data /data/kitti_raw --layout kitti \
#       --split eigen_benchmark
#
# Evaluation follows monodepth2's protocol: each prediction upsampled to its ground truth's full resolution,
# Garg's crop, 1e-3 < depth < 80 m, frames without annotated depth skipped and counted. Images may be KITTI's
# PNGs or monodepth2's JPEG copies. The annotated depth is read where data_depth_annotated.zip unpacks
# (data.root/data_depth_annotated/{train,val}/DRIVE/..., or data.depth_root / evaluate --depth-root). Split
# lines are 'DATE/DRIVE FRAME l|r' (l: image_02, r: image_03), e.g. monodepth2's eigen_zhou train_files.txt.
data:
  source: kitti
  root: null            # the folder holding the date folders: --set data.root=PATH
  train_split: train
  val_split: val
  width: 640
  height: 192
  batch_size: 20
model:
  encoder_depth: 18
  # Initialisation: random (torchvision's scheme). The paper's family starts from ImageNet: download
  # torchvision's resnet18-f37072fd.pth (https://download.pytorch.org/models/) once and set
  # model.pretrained=/path/to/resnet18-f37072fd.pth; nothing is downloaded at run time, and checkpoints
  # hold the trained weights, never the file.
  pretrained: null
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
