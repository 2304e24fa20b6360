"""A tiny KITTI laid out as the two real downloads unpack, for tests/test_kitti.py.

``make_kitti_release(out)`` renders three synthetic drives (``syndist generate --layout kitti``) and rewrites
them as

- **KITTI raw** ``out/kitti_raw/``: ``DATE/calib_cam_to_cam.txt`` with both colour cameras (``P_rect_02``,
  ``S_rect_02``, ``P_rect_03``, ``S_rect_03``), and per drive ``DATE/DATE_drive_NNNN_sync/image_02/data/`` and
  ``image_03/data/`` as **JPEG** (the copies monodepth2's instructions make, the PNGs deleted),
  ``image_0N/timestamps.txt``, ``oxts/data/*.txt`` and ``oxts/timestamps.txt``; no ``proj_depth`` and no
  ``pose_gt`` in the drives (the real release has neither);
- **the annotated depth** ``out/kitti_raw/data_depth_annotated/{train,val}/DATE_drive_NNNN_sync/proj_depth/
  groundtruth/image_0N/*.png`` (uint16, metres × 256), the drives without their date folder, as
  ``data_depth_annotated.zip`` unpacks: drive 1 in ``train/``, drives 2 and 3 in ``val/``;
- split files ``train.txt``, ``val.txt``, ``test.txt`` (drives 1, 2, 3) with monodepth2's lines
  ``DATE/DRIVE FRAME l`` (frame numbers not zero-padded); ``train.txt`` also has a right-camera line.

One frame of each split has no annotated depth (the real annotation leaves out the first and last five
frames of every drive): :data:`WITHOUT_DEPTH`.

Camera 3 is camera 2 mirrored left to right (its images, its depth, and ``cx`` mirrored in ``P_rect_03``), so
that reading the wrong camera shows.

``kitti_reference`` measures one frame by monodepth2's KITTI protocol, re-implemented here from its formulas
with numpy and OpenCV, independently of ``syndist.metrics``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from syndist.writers import GenerateConfig, generate_dataset

DATE = "2011_09_26"
WIDTH, HEIGHT = 96, 48
"""The images' (and the annotated depth's) own size."""
FRAMES = 3
"""Samples per drive: images 0 to 4, split lines 1 to 3."""
SPLITS = {"train": 1, "val": 2, "test": 3}
"""The drive (NNNN of ``DATE_drive_NNNN_sync``) of each split."""
WITHOUT_DEPTH = {"train": 1, "val": 3, "test": 2}
"""The frame of each split's drive whose annotated depth is missing."""


def drive_name(number: int) -> str:
    return f"{DATE}_drive_{number:04d}_sync"


def make_kitti_release(out: Path, seed: int = 0) -> Path:
    """Write the tiny release under ``out``; returns the raw folder ``out/kitti_raw``."""
    generated = generate_dataset(GenerateConfig(out=out / "generated", layout="kitti", sequences=3, frames=FRAMES,
                                                width=WIDTH, height=HEIGHT, supersample=1, seed=seed,
                                                val_sequences=1, test_sequences=1))
    raw = out / "kitti_raw"
    annotated = raw / "data_depth_annotated"
    calib = (generated / DATE / "calib_cam_to_cam.txt").read_text(encoding="utf-8").splitlines()
    p_rect = [float(v) for v in next(line for line in calib if line.startswith("P_rect_02:")).split()[1:]]
    p_rect[2] = WIDTH - 1 - p_rect[2]  # the mirrored camera's principal point
    p_rect[3] = -0.54 * p_rect[0]  # KITTI's 0.54 m stereo baseline
    calib += [f"S_rect_03: {WIDTH:.6e} {HEIGHT:.6e}", "P_rect_03: " + " ".join(f"{v:.6e}" for v in p_rect)]
    (raw / DATE).mkdir(parents=True)
    (raw / DATE / "calib_cam_to_cam.txt").write_text("\n".join(calib) + "\n", encoding="utf-8")
    for split, number in SPLITS.items():
        source, target = generated / DATE / drive_name(number), raw / DATE / drive_name(number)
        shutil.copytree(source / "oxts", target / "oxts")
        depth_folder = annotated / ("train" if split == "train" else "val") / drive_name(number) / "proj_depth" / \
            "groundtruth"
        for camera in ("image_02", "image_03"):
            mirror = camera == "image_03"
            (target / camera / "data").mkdir(parents=True)
            shutil.copy(source / "image_02" / "timestamps.txt", target / camera / "timestamps.txt")
            for png in sorted((source / "image_02" / "data").glob("*.png")):
                image = cv2.imread(str(png), cv2.IMREAD_COLOR)
                image = image[:, ::-1] if mirror else image
                jpeg = target / camera / "data" / f"{png.stem}.jpg"
                assert cv2.imwrite(str(jpeg), np.ascontiguousarray(image), [cv2.IMWRITE_JPEG_QUALITY, 92])
            (depth_folder / camera).mkdir(parents=True)
            for png in sorted((source / "proj_depth" / "groundtruth" / "image_02").glob("*.png")):
                if int(png.stem) == WITHOUT_DEPTH[split]:
                    continue
                depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(depth_folder / camera / png.name), np.ascontiguousarray(depth[:, ::-1] if mirror
                                                                                       else depth))
        lines = [f"{DATE}/{drive_name(number)} {frame} l" for frame in range(1, FRAMES + 1)]
        if split == "train":
            lines.append(f"{DATE}/{drive_name(number)} 2 r")
        (raw / f"{split}.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    shutil.rmtree(generated)
    return raw


def eigen_errors(gt: np.ndarray, pred: np.ndarray) -> list[float]:
    """Eigen et al.'s seven measures of two 1-D arrays, written out from their formulas (float64)."""
    diff = pred - gt
    ratio = np.maximum(pred / gt, gt / pred)
    return [float(np.mean(np.abs(diff) / gt)), float(np.mean(diff**2 / gt)), float(np.sqrt(np.mean(diff**2))),
            float(np.sqrt(np.mean((np.log(pred) - np.log(gt)) ** 2)))] + \
        [float(np.mean(ratio < 1.25**k)) for k in (1, 2, 3)]


def kitti_reference(pred_depth: np.ndarray, gt: np.ndarray, median_scaling: bool) -> list[float] | None:
    """One frame by monodepth2's KITTI protocol, re-implemented here with numpy and OpenCV: the inverse depth
    resized to the ground truth's size with cv2.resize (bilinear), inverted; Garg's crop with its bounds cast
    to int32; 1e-3 < gt < 80; numpy's median ratio; the prediction clipped to [1e-3, 80]."""
    height, width = gt.shape
    depth = 1.0 / cv2.resize(1.0 / pred_depth, (width, height), interpolation=cv2.INTER_LINEAR)
    top, bottom = (np.array([0.40810811, 0.99189189]) * height).astype(np.int32)
    left, right = (np.array([0.03594771, 0.96405229]) * width).astype(np.int32)
    inside = np.zeros(gt.shape, dtype=bool)
    inside[top:bottom, left:right] = True
    keep = inside & (gt > 1e-3) & (gt < 80.0)
    if not keep.any():
        return None
    g, p = gt[keep], depth[keep]
    if median_scaling:
        p = p * (np.median(g) / np.median(p))
    return eigen_errors(g, np.clip(p, 1e-3, 80.0))
