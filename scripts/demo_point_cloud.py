"""One held-out frame of ``make demo`` as a network sees it: the image, the predicted and the true distance,
and the camera, small enough to commit (chapter 11 draws its point clouds from them).

Writes ``OUT.npz`` (``image`` uint8 3×H×W, ``predicted`` and ``ground_truth`` float16 H×W metres, at the
network's input size) and ``OUT.json`` (the camera as WoodScape calibration JSON, the frame's name, the
checkpoint's step, this frame's Abs Rel, and the command and commit that made the files).

``make demo`` runs it into its run folder; by hand, after ``make demo``: ``.venv/bin/python
scripts/demo_point_cloud.py runs/demo --data data/demo_test
--frame 00021_FV --out results/demo/point_cloud``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from syndist.checkpoint import latest_checkpoint, load_model
from syndist.metrics import FISHEYE_CAP, distance_metrics
from syndist.pipeline import build_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a syndist train run folder (its newest checkpoint is used)")
    parser.add_argument("--data", type=Path, required=True, help="the held-out dataset folder")
    parser.add_argument("--frame", required=True, help="the sample's name, e.g. 00021_FV")
    parser.add_argument("--out", type=Path, required=True, help="output path without extension")
    args = parser.parse_args()
    checkpoint = latest_checkpoint(args.run)
    if checkpoint is None:
        sys.exit(f"{args.run}: no checkpoint (run make demo first)")
    model, config = load_model(checkpoint)
    dataset = build_dataset(dataclasses.replace(config.data, source="synthetic", root=str(args.data)), None)
    names = [Path(name).stem for name in dataset.names]
    if args.frame not in names:
        sys.exit(f"{args.data}: no sample {args.frame!r} (there are {names[0]} … {names[-1]})")
    item = dataset[names.index(args.frame)]
    with torch.no_grad():
        predicted = model(item["image"][None])["distance"][0, 0]
    truth = item["distance_gt"][0]
    abs_rel = distance_metrics(predicted[None, None], truth[None, None], FISHEYE_CAP)["abs_rel"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out.with_suffix(".npz"),
                        image=(item["image"] * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy(),
                        predicted=predicted.numpy().astype(np.float16), ground_truth=truth.numpy().astype(np.float16))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    meta = {"frame": args.frame, "data": str(args.data), "checkpoint_step": int(checkpoint.stem.split("_")[1]),
            "abs_rel": abs_rel, "camera": item["camera"].to_woodscape(name=args.frame.split("_")[-1]),
            "command": "python " + " ".join(sys.argv), "commit": commit}
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {args.out}.npz and .json: {args.frame}, Abs Rel {abs_rel:.3f}")


if __name__ == "__main__":
    main()
