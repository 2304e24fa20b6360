"""A tiny folder laid out as WoodScape's public release, for the tests of the real dataset's code paths.

What makes it the release's and not a ``syndist generate`` folder:

- no ``distance_gt/`` and no ``pose_gt/`` (the LiDAR was never published), no ``synthetic.json``;
- 1280×966 images with the cameras' 1280×966 calibration, under the release's folder names
  (``semantic_annotations/{gtLabels,rgbLabels}``, ``motion_annotations/gtLabels``,
  ``calibration_data/calibration``, ``vehicle_data/{rgb_images,previous_images}``);
- frame ids on both sides of 6054, the first frame of WoodScape's second car;
- the split files beside the code, not in the dataset folder: ``omnidet/data/{train,val,test}.txt`` with
  lines ``NNNNN_CAM.png`` (the authors' format), ``test.txt`` naming held-out frames the folder lacks;
- one pair recorded standing still (``ego_speed`` 0 in both vehicle files).

The pictures are a synthetic drive rendered small and scaled up (nearest neighbour, so that the PNGs stay
small): the tests read the layout, they do not judge the images.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2

CAMERAS = ("FV", "RV")
SIZE = (1280, 966)
TRAIN_IDS = (20, 138, 6053, 6054, 6100)
VAL_IDS = (102, 6200)
HELD_OUT_IDS = (0, 6500)
"""Frame ids of the test split: listed in omnidet/data/test.txt, absent from the folder (the benchmark)."""
STATIONARY = "00138_RV"
"""The pair recorded standing still."""


@dataclasses.dataclass(frozen=True)
class Release:
    root: Path  # the dataset folder (data.root)
    splits: Path  # the folder of the authors' split files (omnidet/data)

    def split(self, name: str) -> Path:
        return self.splits / f"{name}.txt"


def _scaled(source: Path, target: Path, nearest: bool = True) -> None:
    image = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
    target.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(target), cv2.resize(image, SIZE, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA))


def write_release(out: Path, seed: int = 5) -> Release:
    """Render the release-like folder into ``out/woodscape`` and the split files into ``out/omnidet/data``."""
    from syndist.woodscape import woodscape_camera
    from syndist.writers import GenerateConfig, generate_dataset

    ids = sorted(TRAIN_IDS + VAL_IDS)
    rendered = generate_dataset(GenerateConfig(out=out / "rendered", sequences=1, frames=len(ids), width=80,
                                               height=60, cameras=CAMERAS, supersample=1, seed=seed))
    root = out / "woodscape"
    for camera in CAMERAS:
        calibration = woodscape_camera(camera).to_woodscape(name=camera)  # the 1280×966 calibration
        for index, frame in enumerate(ids):
            old, new = f"{index:05d}_{camera}", f"{frame:05d}_{camera}"
            _scaled(rendered / "rgb_images" / f"{old}.png", root / "rgb_images" / f"{new}.png")
            _scaled(rendered / "previous_images" / f"{old}_prev.png", root / "previous_images" / f"{new}_prev.png")
            labels = rendered / "semantic_annotations" / "gtLabels" / f"{old}.png"
            _scaled(labels, root / "semantic_annotations" / "gtLabels" / f"{new}.png")
            _scaled(labels, root / "semantic_annotations" / "rgbLabels" / f"{new}.png")  # read by nobody
            _scaled(rendered / "motion_annotations" / "gtLabels" / f"{old}.png",
                    root / "motion_annotations" / "gtLabels" / f"{new}.png")
            path = root / "calibration_data" / "calibration" / f"{new}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(calibration, indent=2), encoding="utf-8")
            for folder in ("rgb_images", "previous_images"):
                vehicle = json.loads((rendered / "vehicle_data" / folder / f"{old}.json").read_text())
                if new == STATIONARY:
                    vehicle["ego_speed"] = "0.0"
                target = root / "vehicle_data" / folder / f"{new}.json"
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(json.dumps(vehicle), encoding="utf-8")
    shutil.rmtree(rendered)
    splits = out / "omnidet" / "data"
    splits.mkdir(parents=True)
    for name, frames in (("train", TRAIN_IDS), ("val", VAL_IDS), ("test", HELD_OUT_IDS)):
        lines = sorted(f"{frame:05d}_{camera}.png" for frame in frames for camera in CAMERAS)
        (splits / f"{name}.txt").write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return Release(root, splits)
