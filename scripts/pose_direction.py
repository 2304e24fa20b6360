"""How well a checkpoint's pose network knows which way each camera moves.

    python scripts/pose_direction.py runs/demo/checkpoints/step_0000612.pt data/demo_test --cameras FV RV

For every sample of the folder, the camera's T_{t-1→t} as the training step warps with it
(``SynDistObjective.camera_motion``: the run's pose prior, the translation rescaled to speed × time, turned
into the camera's frame when the run reads poses in the vehicle frame) against the ground truth
``pose_gt/NAME.json`` (``T_prev_from_current``, whose inverse is T_{t-1→t}): the cosine between the two
translations (+1: the right direction, −1: reversed, 0: perpendicular) and the rotation error in degrees.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from syndist.checkpoint import load_checkpoint
from syndist.config import TrainConfig, config_from_dict
from syndist.data import WoodScapeDataset
from syndist.geometry import invert_pose
from syndist.objective import SynDistObjective


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("data", type=Path, help="a `syndist generate` folder with pose_gt/")
    parser.add_argument("--cameras", nargs="+", default=["FV", "RV"])
    args = parser.parse_args(argv)
    state = load_checkpoint(args.checkpoint)
    config = config_from_dict(TrainConfig, state["config"])
    objective = SynDistObjective(config)
    objective.load_state_dict(state["objective"])
    objective.eval()
    size = (config.data.width, config.data.height)
    print(f"{args.checkpoint}: pose_frame={config.pose_frame}, pose_prior={config.pose_prior}")
    for camera in args.cameras:
        dataset = WoodScapeDataset(args.data, None, cameras=(camera,), size=size, crop=config.data.crop)
        cosines, angles = [], []
        for i in range(len(dataset)):
            item = dataset[i]
            with torch.no_grad():  # T^c_{t-1→t}, as the training step warps with it
                T, _ = objective.camera_motion(item["image_prev"][None], item["image"][None],
                                               item["displacement"][None].float(), item["camera"])
            truth = json.loads((args.data / "pose_gt" / f"{item['name']}.json").read_text())["T_prev_from_current"]
            truth = invert_pose(torch.tensor(truth, dtype=torch.float32)[None])[0]  # T_{t-1→t}
            cosines.append(torch.nn.functional.cosine_similarity(T[0, :3, 3], truth[:3, 3], dim=0))
            error = T[0, :3, :3] @ truth[:3, :3].T
            angles.append(torch.rad2deg(torch.arccos(((error.trace() - 1) / 2).clamp(-1, 1))))
        c, a = torch.stack(cosines), torch.stack(angles)
        print(f"{camera}: {len(dataset)} samples, translation cosine mean {c.mean():+.3f} (min {c.min():+.3f}, "
              f"max {c.max():+.3f}), rotation error mean {a.mean():.2f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
