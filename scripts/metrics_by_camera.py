"""Evaluate a checkpoint camera by camera, beside the two median baselines fitted on that camera alone.

    python scripts/metrics_by_camera.py runs/demo/checkpoints/step_0000494.pt --data data/demo_test \
        --baselines-data data/demo --out results/demo/metrics_by_camera.json

`syndist evaluate` averages over every image of the test folder; a rig whose cameras see different scenes
(the front camera looks along the drive, the rear one back at where the car has been) can hide a camera
that learns nothing behind one that learns well. This prints and writes one table per camera.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from syndist.checkpoint import load_model
from syndist.evaluation import evaluate_checkpoint, format_table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--data", type=Path, required=True, help="the test folder (a `syndist generate` output)")
    parser.add_argument("--baselines-data", type=Path, required=True, help="the folder whose train split fits "
                        "the baselines")
    parser.add_argument("--out", type=Path, default=None, help="write the tables here as JSON")
    args = parser.parse_args(argv)
    _, config = load_model(args.checkpoint)
    results = {camera: evaluate_checkpoint(args.checkpoint, args.data, split=None, baselines_split="train",
                                           batch_size=8, baselines_data=args.baselines_data, cameras=(camera,))
               for camera in config.data.cameras}
    for camera, table in results.items():
        print(camera)
        print(format_table(table))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
