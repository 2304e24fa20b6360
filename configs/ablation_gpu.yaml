# The base of `syndist ablate` with the paper's settings (chapter 10), for one GPU or several: the
# benchmark's gpu preset rendered at WoodScape's 1280×966, trained at 512×256 with batch 20, Ranger at
# 1e-4 for 12 epochs then 1e-5 for the last 5 of 17, the mask from epoch 12, distances evaluated to 40 m.
#   syndist benchmark --preset gpu --out data/benchmark_gpu
#   syndist ablate --config configs/ablation_gpu.yaml --seeds 0 1 2 --out runs/ablation_gpu
# One row on one GPU or several (torchrun): write its complete configuration, train it, tabulate it:
#   syndist ablate --config configs/ablation_gpu.yaml --rows syndistnet --seeds 0 --out runs/ablation_gpu \
#       --write-configs runs/ablation_gpu/configs
#   torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config runs/ablation_gpu/configs/syndistnet_seed0.yaml
#   syndist ablate --report --out runs/ablation_gpu
# A budget in minutes instead of the 17 epochs: --minutes M (schedule.max_minutes).
# bf16 and channels-last are outside the paper's description, and faster.
data:
  source: synthetic
  root: data/benchmark_gpu
  train_split: train
  val_split: val
  width: 512
  height: 256
  batch_size: 20
  cameras: [FV, MVL, MVR, RV]
model:
  encoder_depth: 18
loss:
  scale_recovery: rescale
masking:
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
  out: runs/ablation_gpu
  device: auto
  precision: bf16
  channels_last: true
  checkpoint_every: 2000
  eval_every: 2000
  keep_checkpoints: 1
