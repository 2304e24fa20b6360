# SynDistNet on WoodScape, the paper's settings (Ravi Kumar et al., WACV 2021, implementation details):
# 512×256 crops of the fisheye images, batch 20, Ranger (RAdam + Lookahead), lr 1e-4 for 12 epochs then
# 1e-5 for the last 5 of 17, single-scale output, translation rescaled to speed × time; distances are
# evaluated up to 40 m.
#
# What to download. The public release (https://woodscape.valeo.com; the Google Drive linked from
# github.com/valeoai/WoodScape's README): the RGB images, the previous images, the semantic annotations,
# the calibration data and the vehicle (CAN) data, unpacked into one folder, data.root, so that it holds
#   rgb_images/NNNNN_CAM.png                        previous_images/NNNNN_CAM_prev.png
#   semantic_annotations/gtLabels/NNNNN_CAM.png     calibration_data/calibration/NNNNN_CAM.json
#   vehicle_data/rgb_images/NNNNN_CAM.json          vehicle_data/previous_images/NNNNN_CAM.json
# (motion_annotations/ is read too when present). It has no distance ground truth (the LiDAR was not
# published): validation measures the photometric loss on the validation split and mIoU, and
# `syndist evaluate --layout woodscape` reports the same, saying which distance measures it cannot give.
#
# Where the splits live. Not in the dataset folder: the authors' split files are beside their code,
# omnidet/data/train.txt (8,029 frames) and val.txt (205, a random 2.5 % of the frames, not whole drives)
# in github.com/valeoai/WoodScape; omnidet/data/test.txt lists the 1,766 held-out benchmark frames, which
# the public release does not contain (reading it names the first missing image). Point the run at them:
#
#   syndist train --config configs/woodscape.yaml --set data.root=/data/woodscape \
#       data.train_split=/src/WoodScape/omnidet/data/train.txt data.val_split=/src/WoodScape/omnidet/data/val.txt \
#       --out runs/woodscape
#   torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config configs/woodscape.yaml \
#       --set data.root=/data/woodscape data.train_split=... data.val_split=... --out runs/woodscape
#   syndist evaluate --checkpoint runs/woodscape/checkpoints/step_NNNNNNN.pt --layout woodscape \
#       --data /data/woodscape --split /src/WoodScape/omnidet/data/val.txt
#
# Crops: data.crop: true crops each car's body as the authors' loader does, the first car's boxes below frame
# id 6054 and the second car's from it on (syndist.data.WOODSCAPE_CAR_CROPS); give other boxes as
# {CAM: [left, top, right, bottom], CAM@6054: [...]} on the 1280×966 originals. Pairs slower than
# data.min_speed_kmh (the car standing still: no parallax) are left out of training and validation, and
# counted in the run's output; the authors' loader keeps them (data.min_speed_kmh=0).
#
# Initialisation: random (torchvision's scheme), model.pretrained: null below. The paper's family
# (FisheyeDistanceNet, OmniDet, SynDistNet) starts its encoders from ImageNet; for that, download
# torchvision's resnet18-f37072fd.pth (https://download.pytorch.org/models/) once and add
# --set model.pretrained=/path/to/resnet18-f37072fd.pth (the encoder and the pose network's ResNet-18 start
# from it; nothing is downloaded at run time, and checkpoints hold the trained weights, never the file).
#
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
  crop: true            # both cars' boxes by frame id (see the header)
  min_speed_kmh: 1.0    # pairs recorded standing still are left out
model:
  encoder_depth: 18
  pretrained: null      # random initialisation; the paper's family: ImageNet (see the header)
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
