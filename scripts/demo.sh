#!/usr/bin/env bash
# `make demo`: render a small synthetic WoodScape-layout dataset, train SynDistNet on the CPU for ten
# minutes (configs/laptop.yaml), evaluate it on held-out drives beside two baselines, write figures.
# BIN is the folder of the virtual environment's executables (the Makefile passes .venv/bin).
set -euo pipefail
BIN=${BIN:-.venv/bin}
RUN=${RUN:-runs/demo}
# the package chooses the threads from the cores and the machine's load (chapter 09): no fixed count
unset OMP_NUM_THREADS
[ -f data/demo/train.txt ] || "$BIN/syndist" generate --out data/demo --sequences 28 --frames 6 --width 256 \
    --height 192 --cameras FV RV --supersample 1 --seed 0
[ -f data/demo_test/train.txt ] || "$BIN/syndist" generate --out data/demo_test --sequences 6 --frames 6 \
    --width 256 --height 192 --cameras FV RV --supersample 1 --seed 500
"$BIN/syndist" train --config configs/laptop.yaml --out "$RUN" ${TRAIN_SET:+--set $TRAIN_SET}
CKPT=$(ls "$RUN"/checkpoints/step_*.pt | tail -1)
# held-out drives (other worlds than any trained on); baselines fitted on the training split's ground truth
"$BIN/syndist" evaluate --checkpoint "$CKPT" --data data/demo_test --split all --baselines train \
    --baselines-data data/demo --out "$RUN/metrics.json"
"$BIN/syndist" predict --checkpoint "$CKPT" --input data/demo_test/rgb_images --out "$RUN/predictions"
# one held-out front-camera frame as small files (chapter 11's point clouds)
"$BIN/python" scripts/demo_point_cloud.py "$RUN" --data data/demo_test --frame 00021_FV --out "$RUN/point_cloud"
"$BIN/python" scripts/learning_curve.py "$RUN" --metrics "$RUN/metrics.json" --predictions "$RUN/predictions" \
    --data data/demo_test
