# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # B · Dataset formats on disk
#
# The course's data lives in two published layouts, so that the same code trains on the real datasets and
# on the synthetic one: **WoodScape**'s, four fisheye cameras with calibration and vehicle files, and
# **KITTI raw**'s, one pinhole camera with OXTS odometry. This appendix has
#
# 1. the WoodScape calibration file, read into a `FisheyeCamera` (`syndist.camera`);
# 2. the writers behind `syndist generate` (`syndist.writers`), which add what the public WoodScape release
#    lacks: distance ground truth, poses and motion masks;
# 3. the readers (`syndist.data`), strict about every file, which crop the images and the cameras together
#    and batch cameras with different intrinsics.

# %%
#| hide
from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import Rectangle

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.grading import check, compare
from syndist.scenes import relative_pose, sample_pair, with_lead_vehicle  # chapters 02 and 07
from syndist.validation import check_finite
from syndist.woodscape import CLASS_NAMES, WOODSCAPE_CAMERAS, woodscape_camera  # chapter 02
from syndist.world.renderer import View, World, render  # appendix A
from syndist.world.rig import (  # chapter 02
    FRAME_INTERVAL, FRAME_INTERVAL_US, KITTI_MOUNT, KITTI_P_RECT_02, KITTI_SIZE, kitti_camera,
    vehicle_from_camera,
)

torch.manual_seed(0)
FV = {
    "name": "FV",
    "intrinsic": {"model": "radial_poly", "poly_order": 4, "k1": 339.749, "k2": -31.988, "k3": 48.275,
                  "k4": -7.201, "cx_offset": 3.942, "cy_offset": -3.093, "aspect_ratio": 1.0, "width": 1280,
                  "height": 966},
    "extrinsic": {"quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
                  "translation": [3.7484, 0.0, 0.66017]},
}


# %% [markdown]
# ## B.1 · The WoodScape calibration file
#
# A WoodScape calibration JSON holds the intrinsics and the **extrinsic** pose of the camera on the car: a
# unit quaternion $(q_x, q_y, q_z, q_w)$ and a translation in metres, mapping camera coordinates into the
# vehicle frame (ISO 8855: x forward, y left, z up, origin on the ground below the rear axle):
# $\mathbf{X}_\text{vehicle} = R(q)\,\mathbf{X}_\text{camera} + \mathbf{t}$. The rotation of a unit
# quaternion is the standard
#
# $$R(q) = \begin{pmatrix}
# 1 - 2(q_y^2 + q_z^2) & 2(q_xq_y - q_zq_w) & 2(q_xq_z + q_yq_w) \\
# 2(q_xq_y + q_zq_w) & 1 - 2(q_x^2 + q_z^2) & 2(q_yq_z - q_xq_w) \\
# 2(q_xq_z - q_yq_w) & 2(q_yq_z + q_xq_w) & 1 - 2(q_x^2 + q_y^2)
# \end{pmatrix}.$$
#
# Errors in these files should be caught when they are read, with the file and the key in the message,
# not three chapters later as a NaN in a loss.


# %%
#| export camera
def rotation_from_quaternion(quaternion: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions in WoodScape's (x, y, z, w) order, …×4 → …×3×3 (normalised first)."""
    q = quaternion / quaternion.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - z * w),
        2 * (x * z + y * w),
        2 * (x * y + z * w),
        1 - 2 * (x * x + z * z),
        2 * (y * z - x * w),
        2 * (x * z - y * w),
        2 * (y * z + x * w),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def quaternion_from_rotation(rotation: torch.Tensor) -> torch.Tensor:
    """The unit quaternion (x, y, z, w), w ≥ 0, of a rotation matrix 3×3 (Shepperd's method: the largest of
    w, x, y, z is computed first, so no division by a small number)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    diagonal = torch.stack([trace, m[0, 0], m[1, 1], m[2, 2]])
    i = int(torch.argmax(diagonal))
    if i == 0:
        w = torch.sqrt(1 + trace) / 2
        q = torch.stack(
            [(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w), w]
        )
    elif i == 1:
        x = torch.sqrt(1 + m[0, 0] - m[1, 1] - m[2, 2]) / 2
        q = torch.stack(
            [x, (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (4 * x), (m[2, 1] - m[1, 2]) / (4 * x)]
        )
    elif i == 2:
        y = torch.sqrt(1 - m[0, 0] + m[1, 1] - m[2, 2]) / 2
        q = torch.stack(
            [(m[0, 1] + m[1, 0]) / (4 * y), y, (m[1, 2] + m[2, 1]) / (4 * y), (m[0, 2] - m[2, 0]) / (4 * y)]
        )
    else:
        z = torch.sqrt(1 - m[0, 0] - m[1, 1] + m[2, 2]) / 2
        q = torch.stack(
            [(m[0, 2] + m[2, 0]) / (4 * z), (m[1, 2] + m[2, 1]) / (4 * z), z, (m[1, 0] - m[0, 1]) / (4 * z)]
        )
    return q if q[3] >= 0 else -q


def pose_from_quaternion(quaternion: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """4×4 transform [R(q) t; 0 1] from a quaternion (x, y, z, w), …×4, and a translation, …×3."""
    pose = torch.zeros(*quaternion.shape[:-1], 4, 4, dtype=quaternion.dtype, device=quaternion.device)
    pose[..., :3, :3] = rotation_from_quaternion(quaternion)
    pose[..., :3, 3] = translation
    pose[..., 3, 3] = 1.0
    return pose


def _read_calibration(calib) -> tuple[Mapping, str]:
    """The calibration as a mapping, and how messages name it (the file's path, or 'calibration dict')."""
    if isinstance(calib, Mapping):
        return calib, "calibration dict"
    if isinstance(calib, (str, Path)):
        path = Path(calib)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such calibration file")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
        return data, str(path)
    raise ValueError(
        f"calib: expected a dict or the path of a WoodScape JSON file, got {type(calib).__name__}"
    )


def _lookup(data: Mapping, key: str, source: str):
    """``data["a"]["b"]`` for key ``"a.b"``, or a ValueError naming the source and the missing key."""
    value = data
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise ValueError(f"{source}: missing key '{key}'")
        value = value[part]
    return value


def _number(data: Mapping, key: str, source: str) -> float:
    value = _lookup(data, key, source)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{source}: {key}: expected a number, got {value!r}")
    check_finite(f"{source}: {key}", float(value))
    return float(value)


def _numbers(data: Mapping, key: str, count: int, source: str) -> list[float]:
    value = _lookup(data, key, source)
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != count:
        raise ValueError(f"{source}: {key}: expected a list of {count} numbers, got {value!r}")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ValueError(f"{source}: {key}[{i}]: expected a number, got {v!r}")
        check_finite(f"{source}: {key}[{i}]", float(v))
    return [float(v) for v in value]


# %% [markdown]
# Read back, a calibration is the camera it came from: the FV dict of chapter 01 through
# `FisheyeCamera.from_woodscape` and `to_woodscape`, and a broken file named with its key:

# %%
from syndist.camera import FisheyeCamera, rotation_from_quaternion

fv = FisheyeCamera.from_woodscape(FV)
again = fv.to_woodscape()
for key in ("k1", "k2", "k3", "k4", "cx_offset", "cy_offset"):
    compare(f"intrinsic.{key} read back", again["intrinsic"][key], FV["intrinsic"][key], atol=1e-4, rtol=1e-6)
q_read, q_file = (torch.tensor(q["extrinsic"]["quaternion"], dtype=torch.float64) for q in (again, FV))
compare("|q_read · q_file| (q and −q are one rotation)", (q_read @ q_file).abs(), torch.tensor(1.0, dtype=torch.float64), atol=1e-6, rtol=0)


def hamilton(p, q):  # quaternion product, (x, y, z, w) order: an independent way to rotate a vector
    (x1, y1, z1, w1), (x2, y2, z2, w2) = p, q
    return (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)


q = FV["extrinsic"]["quaternion"]
q = [c / math.sqrt(sum(c * c for c in q)) for c in q]
axes_rotated = [hamilton(hamilton(q, (*e, 0.0)), (-q[0], -q[1], -q[2], q[3]))[:3] for e in torch.eye(3).tolist()]
R = rotation_from_quaternion(torch.tensor(FV["extrinsic"]["quaternion"], dtype=torch.float64))
compare("R(q) against q·v·q̄", R, torch.tensor(axes_rotated, dtype=torch.float64).T, atol=1e-12, rtol=0)
broken = {**FV, "intrinsic": {**FV["intrinsic"], "k1": float("nan")}}
try:
    FisheyeCamera.from_woodscape(broken)
except ValueError as error:
    message = str(error)
print(message)
check(message == "calibration dict: intrinsic.k1: expected finite values, got nan", "a NaN coefficient is named")


# %% [markdown]
# ## B.2 · Writing: WoodScape and KITTI layouts
#
# `syndist generate` writes drives in **WoodScape's layout** (described in `CONTRIBUTING.md`): per sample and camera
# `rgb_images/{N}_{CAM}.png`, `previous_images/{N}_{CAM}_prev.png`, `semantic_annotations/gtLabels/`,
# `calibration_data/calibration/{N}_{CAM}.json` (at the size written: intrinsics scaled from 1280×966),
# `vehicle_data/{rgb_images,previous_images}/{N}_{CAM}.json` (strings: `timestamp` in µs, `ego_speed` in
# km/h), and what the public release lacks: `distance_gt/` (uint16 PNG, metres × 256, 0 = none, KITTI's
# depth encoding), `pose_gt/{N}_{CAM}.json` (`T_prev_from_current`), `motion_annotations/gtLabels/`
# (1 = moving), and split files `train.txt`, `val.txt`, `test.txt` (whole drives, never frames of one
# drive in two splits). The same arguments write the same bytes. Drives start on a straight stretch; to
# put frames in a turn, as a pose network must also learn, pass `--first-turn 10 --start-time 1.3` (at
# 30 km/h the turn's arc begins 1.2 s in).

# %%
#| export writers
"""The writers behind ``syndist generate``: synthetic drives in WoodScape's layout and in KITTI raw's
(appendix B).

Besides what the real datasets have, they write what the public WoodScape release lacks: distance (or depth)
ground truth, poses and motion masks. The same configuration writes the same bytes (seeded worlds, fixed PNG
settings, JSON with sorted keys). :mod:`syndist.data` reads what they write.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from syndist.scenes import relative_pose, with_lead_vehicle
from syndist.woodscape import CLASS_NAMES, WOODSCAPE_CAMERAS, woodscape_camera
from syndist.world.renderer import View, World, render
from syndist.world.rig import FRAME_INTERVAL, FRAME_INTERVAL_US, kitti_camera


@dataclass(frozen=True)
class GenerateConfig:
    """What ``syndist generate`` renders; every field is a command-line option (``--kebab-case``)."""

    out: Path = field(metadata={"help": "output folder (created; existing files of the same names are replaced)"})
    layout: Literal["woodscape", "kitti"] = field(
        default="woodscape",
        metadata={"help": "on-disk layout: WoodScape (fisheye cameras) or KITTI raw (one pinhole camera)"})
    sequences: int = field(default=2, metadata={"help": "drives, each in its own world (seed + i)"})
    frames: int = field(default=3, metadata={"help": "samples per drive and camera, each with its previous frame "
                                                      "(KITTI: also its next one)"})
    width: int = field(default=320, metadata={"help": "image width (pixels)"})
    height: int = field(default=240, metadata={"help": "image height (pixels)"})
    seed: int = field(default=0, metadata={"help": "seed of the first drive's world"})
    cameras: tuple[str, ...] = field(default=WOODSCAPE_CAMERAS, metadata={"help": "WoodScape cameras to render"})
    speed_kmh: float = field(default=30.0, metadata={"help": "mean ego speed (km/h)"})
    speed_variation: float = field(default=0.1, metadata={"help": "relative amplitude of the speed's variation"})
    start_time: float = field(default=0.5, metadata={"help": "seconds into each drive of its first frame"})
    supersample: int = field(default=2, metadata={"help": "sub-pixel rays per pixel side (anti-aliasing)"})
    moving_objects: bool = field(default=True, metadata={"help": "place moving cars, pedestrians and riders"})
    first_turn: float | None = field(default=None, metadata={
        "help": "metres (10 to 30): every drive turns at its first crossing, its arc beginning this far in; "
                "at 30 km/h --first-turn 10 --start-time 1.3 puts the frames in the turn"})
    turn_share: float = field(default=0.0, metadata={
        "help": "fraction of the drives (drawn per drive from its seed) that turn at their first crossing, "
                "every frame on the arc"})
    lead_share: float = field(default=0.0, metadata={
        "help": "fraction of the drives with a car ahead in the ego lane at the ego speed (the "
                "infinite-distance case of chapter 07)"})
    val_sequences: int = field(default=1, metadata={
        "help": "drives of the val split (the ones before the test drives)"})
    test_sequences: int = field(default=1, metadata={"help": "drives of the test split (the last ones)"})

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field that is out of range."""
        if self.layout not in ("woodscape", "kitti"):
            raise ValueError(f"layout: expected 'woodscape' or 'kitti', got {self.layout!r}")
        for name in ("sequences", "frames", "supersample"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer ≥ 1, got {value!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 16:
                raise ValueError(f"{name}: expected an integer ≥ 16 (pixels), got {value!r}")
        unknown = [c for c in self.cameras if c not in WOODSCAPE_CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"cameras: expected some of {', '.join(WOODSCAPE_CAMERAS)}, got {list(self.cameras)}")
        if not self.speed_kmh > 0:
            raise ValueError(f"speed_kmh: expected > 0, got {self.speed_kmh}")
        if not 0 <= self.speed_variation < 1:
            raise ValueError(f"speed_variation: expected 0 ≤ value < 1, got {self.speed_variation}")
        if not self.start_time > 0:
            raise ValueError(f"start_time: expected > 0 seconds, got {self.start_time}")
        if self.first_turn is not None and not 10.0 <= self.first_turn <= 30.0:
            raise ValueError(f"first_turn: expected 10 ≤ metres ≤ 30 or None, got {self.first_turn}")
        for name in ("turn_share", "lead_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}: expected a fraction in [0, 1], got {getattr(self, name)}")
        if self.turn_share + self.lead_share > 1:
            raise ValueError(f"turn_share + lead_share: expected at most 1, got {self.turn_share + self.lead_share}")
        for name in ("val_sequences", "test_sequences"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: expected an integer ≥ 0, got {value!r}")


def write_png(path: Path, array: np.ndarray, bgr: bool = False, compression: int = 6) -> None:
    """Write a PNG with fixed settings (the same array writes the same bytes), creating its folder.

    Args:
        path: the file.
        array: uint8 H×W×3 RGB (written as BGR, OpenCV's order on disk), or uint8/uint16 H×W.
        bgr: the H×W×3 array is BGR already, as OpenCV decodes frames (``syndist import``).
        compression: zlib's level, 0 (none) to 9: 6 for the datasets ``syndist generate`` writes, 3 where
            speed matters more than size (``syndist import`` and ``predict``).

    Raises:
        OSError: ``"PATH: could not write the image"`` (``cv2.imwrite`` only returns False).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3 and not bgr:
        array = np.ascontiguousarray(array[..., ::-1])
    if not cv2.imwrite(str(path), array, [cv2.IMWRITE_PNG_COMPRESSION, compression]):
        raise OSError(f"{path}: could not write the image")


def write_json(path: Path, data) -> None:
    """Write ``data`` as JSON (indented by two, keys sorted, a final newline: the same data, the same bytes),
    creating its folder; through a temporary file and a rename, so that a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def to_uint8(image: torch.Tensor) -> np.ndarray:
    """3×H×W float in [0, 1] → H×W×3 uint8 (round to nearest)."""
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()


def encode_range(range_map: torch.Tensor) -> np.ndarray:
    """1×H×W metres → H×W uint16 metres × 256 (KITTI's depth encoding); 0 = no value, and values that do
    not fit (≥ 256 m) become 0 too."""
    code = torch.round(range_map[0].double() * 256)
    code = torch.where((code > 0) & (code < 65536), code, 0)
    return code.to(torch.int32).numpy().astype(np.uint16)


def _splits(sequences: int, val: int = 1, test: int = 1) -> dict[str, list[int]]:
    """Sequences of each split: the last ``test`` are test, the ``val`` before them val, the rest train. With
    too few drives for that: two drives are train and val, one is train."""
    order = list(range(sequences))
    if sequences > val + test:
        first_val, first_test = sequences - val - test, sequences - test
        splits = {"train": order[:first_val], "val": order[first_val:first_test], "test": order[first_test:]}
        return {name: drives for name, drives in splits.items() if drives or name == "train"}
    if sequences == 2:
        return {"train": [0], "val": [1]}
    return {"train": order}


def _frame_times(config: GenerateConfig, count: int, start: float | None = None) -> tuple[list[int], list[float]]:
    """Microsecond offsets (integers, as written) and the matching times (s) of ``count`` frames from
    ``start`` (default ``config.start_time``)."""
    start = config.start_time if start is None else start
    offsets = [round(start * 1e6) + k * FRAME_INTERVAL_US for k in range(count)]
    return offsets, [o * 1e-6 for o in offsets]


def drive_kind(config: GenerateConfig, sequence: int) -> str:
    """``"turn"``, ``"lead"`` or ``"straight"``: drive ``sequence``'s kind, drawn from its seed with
    probabilities ``turn_share``, ``lead_share`` and the rest (the same drive is the same kind in any run)."""
    u = float(np.random.default_rng([config.seed + sequence, 29]).random())
    if u < config.turn_share:
        return "turn"
    return "lead" if u < config.turn_share + config.lead_share else "straight"


def drive_world(config: GenerateConfig, sequence: int, count: int) -> tuple[World, list[int], list[float]]:
    """The world of drive ``sequence`` and its ``count`` frame offsets (µs) and times (s).

    A ``"turn"`` drive turns 10 m in and its frames start 0.5 m into the arc (found on the world's own
    arc length); a ``"lead"`` drive gets a car 12 m ahead at the ego speed at its middle frame
    (``with_lead_vehicle``).
    """
    kind = drive_kind(config, sequence)
    first_turn = 10.0 if kind == "turn" else config.first_turn
    span = (count - 1) * FRAME_INTERVAL
    speed = config.speed_kmh / 3.6
    latest_start = config.start_time if kind != "turn" else (first_turn + 0.5) / (speed * (1 - config.speed_variation))
    world = World.generate(config.seed + sequence, duration=latest_start + span + 0.5, speed_kmh=config.speed_kmh,
                           speed_variation=config.speed_variation, moving_objects=config.moving_objects,
                           agents=18, first_turn=first_turn)
    start = None
    if kind == "turn":
        grid = np.linspace(0.0, latest_start, 20001)
        start = float(np.interp(first_turn + 0.5, world.arc_length(grid), grid))
    offsets, times = _frame_times(config, count, start)
    if kind == "lead":
        world = with_lead_vehicle(world, times[count // 2], seed=sequence)
    return world, offsets, times


def generate_dataset(config: GenerateConfig) -> Path:
    """Render ``config.sequences`` drives and write them in the WoodScape or the KITTI raw layout.

    Deterministic: the same configuration writes the same bytes (seeded worlds, fixed PNG settings, JSON
    with sorted keys). Appendix B of the book describes the layouts; ``README`` files are not written.

    Returns:
        The output folder.
    """
    from tqdm import tqdm

    config.validate()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    per_sequence = (config.frames + 1) * len(config.cameras) if config.layout == "woodscape" else config.frames + 2
    with tqdm(total=config.sequences * per_sequence, desc=f"syndist generate ({config.layout})", unit="image") as bar:
        writer = _write_woodscape_sequence if config.layout == "woodscape" else _write_kitti_sequence
        records = [writer(config, out, sequence, bar) for sequence in range(config.sequences)]
    splits = _splits(config.sequences, config.val_sequences, config.test_sequences)
    for split, sequences in splits.items():
        lines = [line for s in sequences for line in records[s]]
        (out / f"{split}.txt").write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    summary = {"config": {k: (list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Path) else v)
                          for k, v in dataclasses.asdict(config).items() if k != "out"},
               "generator": "syndist.writers.generate_dataset", "frame_interval_us": FRAME_INTERVAL_US,
               "splits": splits,
               "drives": [drive_kind(config, s) for s in range(config.sequences)],
               "cameras": "FV is WoodScape's real front calibration; MVL, MVR and RV are synthetic",
               "classes": list(CLASS_NAMES)}
    write_json(out / "synthetic.json", summary)
    return out


def _write_woodscape_sequence(config: GenerateConfig, out: Path, sequence: int, bar) -> list[str]:
    """One drive in the WoodScape layout; returns its split-file lines ``NNNNN_CAM.png``."""
    world, offsets, times = drive_world(config, sequence, config.frames + 1)
    base_us = 1_600_000_000_000_000 + sequence * 3_600_000_000  # an hour apart, in µs since the epoch
    lines = []
    for name in config.cameras:
        camera = woodscape_camera(name, config.width, config.height)
        view = View.of(camera, config.supersample)
        calibration = camera.to_woodscape(name=name)
        previous = None
        for k, (offset, instant) in enumerate(zip(offsets, times)):
            frame = render(world, view, instant)
            vehicle = {"timestamp": str(base_us + offset), "ego_speed": f"{float(world.ego_speed(instant)) * 3.6:.6f}"}
            if previous is not None:
                stem = f"{sequence * config.frames + k - 1:05d}_{name}"
                write_png(out / "rgb_images" / f"{stem}.png", to_uint8(frame.image[0]))
                write_png(out / "previous_images" / f"{stem}_prev.png", to_uint8(previous[0].image[0]))
                write_png(out / "semantic_annotations" / "gtLabels" / f"{stem}.png",
                           frame.semantic[0].to(torch.uint8).numpy())
                write_png(out / "motion_annotations" / "gtLabels" / f"{stem}.png",
                           frame.moving[0].to(torch.uint8).numpy())
                write_png(out / "distance_gt" / f"{stem}.png", encode_range(frame.range_map[0]))
                write_json(out / "calibration_data" / "calibration" / f"{stem}.json", calibration)
                write_json(out / "vehicle_data" / "rgb_images" / f"{stem}.json", vehicle)
                write_json(out / "vehicle_data" / "previous_images" / f"{stem}.json", previous[1])
                pose = relative_pose(world, camera, instant, previous[2])[0]
                write_json(out / "pose_gt" / f"{stem}.json", {"T_prev_from_current": pose.tolist()})
                lines.append(f"{stem}.png")
            previous = (frame, vehicle, instant)
            bar.update(1)
    return sorted(lines)

# %% [markdown]
# The pinhole path writes **KITTI raw**: `DATE/DATE_drive_NNNN_sync/image_02/data/*.png`, `oxts/data/*.txt`
# (the 30 OXTS values, forward speed `vf` in m/s, position as latitude/longitude through KITTI's Mercator
# projection), `oxts/timestamps.txt`, `DATE/calib_cam_to_cam.txt` with `P_rect_02` and `S_rect_02`, and
# depth in the KITTI depth-annotation encoding under `proj_depth/groundtruth/image_02/`. Split lines read
# `DATE/DRIVE FRAME l`, as in the Eigen split files.

# %%
#| export writers
KITTI_DATE = "2011_09_26"
"""The date folder of synthetic KITTI drives (KITTI's own first recording day)."""
KITTI_ORIGIN = (49.011, 8.4236)
"""Latitude and longitude (degrees) of the world origin in the OXTS files (Karlsruhe)."""
_EARTH_RADIUS = 6378137.0


def latlon_of(x: float, y: float) -> tuple[float, float]:
    """OXTS latitude, longitude (degrees) of world point (x east, y north), the inverse of KITTI's
    ``latlonToMercator`` with scale s = cos(lat₀): mx = s·R·lon·π/180, my = s·R·log tan(π(90 + lat)/360)."""
    lat0, lon0 = KITTI_ORIGIN
    scale = math.cos(math.radians(lat0))
    mx = scale * _EARTH_RADIUS * math.radians(lon0) + x
    my = scale * _EARTH_RADIUS * math.log(math.tan(math.pi * (90 + lat0) / 360)) + y
    lon = math.degrees(mx / (scale * _EARTH_RADIUS))
    lat = 360 / math.pi * math.atan(math.exp(my / (scale * _EARTH_RADIUS))) - 90
    return lat, lon


def _kitti_timestamp(nanoseconds: int) -> str:
    """``2011-09-26 HH:MM:SS.nnnnnnnnn`` for nanoseconds since that day's midnight."""
    seconds, fraction = divmod(nanoseconds, 1_000_000_000)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{KITTI_DATE.replace('_', '-')} {hours:02d}:{minutes:02d}:{secs:02d}.{fraction:09d}"


def _write_kitti_sequence(config: GenerateConfig, out: Path, sequence: int, bar) -> list[str]:
    """One drive in the KITTI raw layout; returns its split-file lines ``DATE/DRIVE NNNNNNNNNN l``."""
    count = config.frames + 2  # every sample has a previous and a next frame
    world, offsets, times = drive_world(config, sequence, count)
    camera = kitti_camera(config.width, config.height)
    view = View.of(camera, config.supersample)
    drive = f"{KITTI_DATE}_drive_{sequence + 1:04d}_sync"
    root = out / KITTI_DATE / drive
    P = camera.K[0].double()
    P_rect = [float(P[0, 0]), 0.0, float(P[0, 2]), 0.0, 0.0, float(P[1, 1]), float(P[1, 2]), 0.0, 0.0, 0.0, 1.0, 0.0]
    calib = [
        "calib_time: 01-Jan-2026 00:00:00 (synthetic: syndist.world.rig.kitti_camera)",
        "corner_dist: 9.950000e-02",
        f"S_rect_02: {config.width:.6e} {config.height:.6e}",
        "R_rect_02: " + " ".join(f"{v:.6e}" for v in (1, 0, 0, 0, 1, 0, 0, 0, 1)),
        "P_rect_02: " + " ".join(f"{v:.6e}" for v in P_rect),
    ]
    (out / KITTI_DATE).mkdir(parents=True, exist_ok=True)
    (out / KITTI_DATE / "calib_cam_to_cam.txt").write_text("\n".join(calib) + "\n", encoding="utf-8")
    base_ns = (12 * 3600 + sequence * 600) * 1_000_000_000  # noon, drives ten minutes apart
    stamps = []
    for k, (offset, instant) in enumerate(zip(offsets, times)):
        frame = render(world, view, instant)
        write_png(root / "image_02" / "data" / f"{k:010d}.png", to_uint8(frame.image[0]))
        write_png(root / "proj_depth" / "groundtruth" / "image_02" / f"{k:010d}.png", encode_range(frame.range_map[0]))
        s = float(world.arc_length(instant))
        x, y, psi = (float(v) for v in world.route.pose(s))
        speed = float(world.ego_speed(instant))
        yaw_rate = speed * float(world.route.kappa[world.route.piece(np.array([s]))[0]])
        acceleration = float(world.ego_speed(instant + 1e-3) - world.ego_speed(instant - 1e-3)) / 2e-3
        lat, lon = latlon_of(x, y)
        oxts = [lat, lon, 115.0, 0.0, 0.0, psi, speed * math.sin(psi), speed * math.cos(psi), speed, 0.0, 0.0,
                acceleration, speed * yaw_rate, 9.81, acceleration, speed * yaw_rate, 9.81, 0.0, 0.0, yaw_rate,
                0.0, 0.0, yaw_rate, 0.05, 0.02]
        line = " ".join(repr(float(v)) for v in oxts) + " 4 10 5 5 6"
        (root / "oxts" / "data").mkdir(parents=True, exist_ok=True)
        (root / "oxts" / "data" / f"{k:010d}.txt").write_text(line + "\n", encoding="utf-8")
        if k > 0:
            pose = relative_pose(world, camera, instant, times[k - 1])[0]
            write_json(root / "pose_gt" / f"{k:010d}.json", {"T_prev_from_current": pose.tolist()})
        stamps.append(_kitti_timestamp(base_ns + offset * 1000))
        bar.update(1)
    for folder in ("oxts", "image_02"):
        (root / folder / "timestamps.txt").write_text("".join(s + "\n" for s in stamps), encoding="utf-8")
    return [f"{KITTI_DATE}/{drive} {k:010d} l" for k in range(1, count - 1)]

# %% [markdown]
# ## B.3 · Reading: `syndist.data`
#
# The readers work on the real datasets and on ours alike. They are strict: a missing calibration or
# vehicle file, a truncated PNG, an image whose size disagrees with its calibration, a vehicle file without
# `ego_speed`, an empty split, each raises an error that names the file. Skipping is only on request.
#
# WoodScape images are cropped before use to remove the ego vehicle's bumper and body (the paper, Sec. 5:
# *"we crop it to 1024×512 to remove the vehicle's bumper, shadow, and other artifacts"*). We use the
# per-camera boxes of WoodScape's own OmniDet loader (defined on 1280×966, scaled to the image), and crop
# the *camera* with the image (`FisheyeCamera.crop`, then `.resize`), so intrinsics and pixels stay
# together (chapter 01 compares these boxes with the paper's 1024×512 crop). Odometry is the speed times the
# time between the frames, as the paper's scale recovery uses.
#
# WoodScape was recorded with **two cars**, and their bodies sit in different places of the images. The
# loader takes the first car's boxes below frame id 6054 and the second car's from it on, about a quarter
# of the frames: the second car's rear-camera box ends at row 572 where the first car's ends at row 630, so
# the first car's box would leave some 58 rows of the second car's body in the image, pixels that never move
# and that the photometric loss would try to explain with a distance; its front box starts at row 272
# instead of 110. `crop=True` crops as the loader does (`WOODSCAPE_CAR_CROPS`, keyed `CAM` from frame 0 and
# `CAM@6054` from frame 6054 on); other boxes are given in the same form (`data.crop` in a run's
# configuration). The synthetic world's cameras are the first car's, so a `syndist generate` folder is
# cropped with the first car's boxes whatever its frame ids.
#
# Two more facts of the public release: it has **no distance ground truth** (the LiDAR was not published),
# so a real WoodScape item has no `distance_gt`; and its split files `train.txt`, `val.txt` and `test.txt`
# ship with the authors' code (`omnidet/data/` in github.com/valeoai/WoodScape), not in the dataset folder:
# `split` takes their path. Pairs recorded standing still give the photometric loss no parallax;
# `min_speed_kmh` leaves them out (the loader keeps them).

# %% [markdown]
# The boxes are facts of the dataset, so they live beside its classes and cameras, in `syndist.woodscape`:

# %%
#| export woodscape
WOODSCAPE_SIZE = (1280, 966)
WOODSCAPE_CROPS = {"FV": (114, 110, 1176, 610), "MVL": (343, 5, 1088, 411), "MVR": (185, 5, 915, 425),
                   "RV": (186, 203, 1105, 630)}
"""Per-camera crop boxes (left, top, right, bottom) on the 1280×966 originals that remove the ego
vehicle's bumper and body: OmniDet's values for WoodScape's first car (``woodscape_loader.py`` in
github.com/valeoai/WoodScape, ``cropped_coords["Car1"]``). They are scaled with the image size. The
synthetic world's rig is this car's (:func:`woodscape_camera`)."""
WOODSCAPE_SECOND_CAR_CROPS = {"FV": (160, 272, 1030, 677), "MVL": (327, 7, 1096, 410),
                              "MVR": (175, 4, 935, 404), "RV": (285, 187, 1000, 572)}
"""The same boxes for WoodScape's second car (``cropped_coords["Car2"]`` of the same loader)."""
WOODSCAPE_SECOND_CAR_FIRST_FRAME = 6054
"""The first frame id recorded with the second car: the authors' loader takes ``Car1``'s boxes below it
(``total_car1_images``), ``Car2``'s from it on."""
WOODSCAPE_CAR_CROPS = {**WOODSCAPE_CROPS, **{f"{camera}@{WOODSCAPE_SECOND_CAR_FIRST_FRAME}": box
                                             for camera, box in WOODSCAPE_SECOND_CAR_CROPS.items()}}
"""Both cars' boxes by frame id, in the form ``data.crop`` takes: key ``CAM`` from frame 0, ``CAM@N`` from
frame ``N`` on. What ``crop=True`` means for the real dataset."""

# %% [markdown]
# The readers crop with them:

# %%
#| default_exp data
#| export data
"""Readers for the WoodScape and KITTI raw layouts (real or synthetic), and a collate for mixed cameras
(appendix B of the book).

Every problem with the files raises an error that names the path: a missing calibration or vehicle file,
an unreadable or truncated PNG, an image whose size disagrees with its calibration, a vehicle JSON with a
missing field, an empty split. Nothing is skipped unless ``skip_missing=True`` is asked for.

Non-finite values are rejected where they can enter: a NaN or infinite calibration value, vehicle field
(``timestamp``, ``ego_speed``) or ``pose_gt`` entry raises :class:`DatasetError` naming the file. Images,
labels and range maps are decoded from integer PNGs and are finite by construction (a range of 0 means
"no value", never NaN).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.woodscape import (  # WoodScape's facts: chapter 02's classes and cameras, and the crops
    NUM_CLASSES,
    WOODSCAPE_CAMERAS,
    WOODSCAPE_CAR_CROPS,
    WOODSCAPE_CROPS,
    WOODSCAPE_SIZE,
)


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or inconsistent; the message names the path."""


def read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """A PNG as a numpy array (H×W×3 RGB, or H×W), or a :class:`DatasetError` naming the path when it is
    missing, unreadable or truncated (OpenCV returns None and prints a warning: both are caught)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such image")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None or data.size < 8 or not data[-12:].tobytes().endswith(b"IEND\xaeB`\x82"):
        raise DatasetError(f"{path}: unreadable or truncated PNG")
    if image.ndim == 3:
        image = np.ascontiguousarray(image[..., ::-1])  # BGR on disk → RGB
    return image


def read_image(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """A PNG or, by its suffix ``.jpg`` or ``.jpeg``, a JPEG as a numpy array (H×W×3 RGB, or H×W), or a
    :class:`DatasetError` naming the path when it is missing, unreadable or truncated (a JPEG must start with
    its SOI marker ``FF D8`` and carry its EOI marker ``FF D9`` within its last 64 bytes)."""
    path = Path(path)
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        return read_png(path, flags)
    if not path.is_file():
        raise DatasetError(f"{path}: no such image")
    data = np.fromfile(str(path), dtype=np.uint8)
    whole = data[:2].tobytes() == b"\xff\xd8" and b"\xff\xd9" in data[-64:].tobytes()
    image = cv2.imdecode(data, flags) if whole else None
    if image is None:
        raise DatasetError(f"{path}: unreadable or truncated JPEG")
    if image.ndim == 3:
        image = np.ascontiguousarray(image[..., ::-1])  # BGR on disk → RGB
    return image


def read_json(path: Path, kind: str) -> dict:
    """A JSON object, or a :class:`DatasetError` naming the path (``kind``: what the file is for)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing {kind} file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: {kind} file is not valid JSON ({error})") from None
    if not isinstance(data, Mapping):
        raise DatasetError(f"{path}: {kind} file: expected a JSON object, got {type(data).__name__}")
    return dict(data)


def _field(data: Mapping, key: str, path: Path) -> float:
    if key not in data:
        raise DatasetError(f"{path}: vehicle data: missing field {key!r}")
    try:
        value = float(data[key])
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: vehicle data: field {key!r} is not a number: {data[key]!r}") from None
    if not math.isfinite(value):
        raise DatasetError(f"{path}: vehicle data: field {key!r} is not finite: {data[key]!r}")
    return value


def image_tensor(array: np.ndarray) -> torch.Tensor:
    """H×W×3 uint8 → 3×H×W float32 in [0, 1]."""
    return torch.from_numpy(array).permute(2, 0, 1).float() / 255.0


def decode_range(array: np.ndarray) -> torch.Tensor:
    """H×W uint16 metres × 256 → 1×H×W float32 metres (0 stays 0: no value)."""
    return torch.from_numpy(array.astype(np.float32) / 256.0)[None]


def crop_box(box: tuple[int, int, int, int], width: int, height: int) -> tuple[int, int, int, int]:
    """A crop ``box`` = (left, top, right, bottom) on a 1280×966 original, scaled to a width×height image
    and rounded to whole pixels: (left, top, width, height), as ``FisheyeCamera.crop`` takes it."""
    left, top, right, bottom = box
    sx, sy = width / WOODSCAPE_SIZE[0], height / WOODSCAPE_SIZE[1]
    l, t = round(left * sx), round(top * sy)
    return l, t, round(right * sx) - l, round(bottom * sy) - t


def _resize(array: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    if (array.shape[1], array.shape[0]) == tuple(size):
        return array
    return cv2.resize(array, tuple(size), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


_WOODSCAPE_NAME = re.compile(r"^(\d+)_(FV|MVL|MVR|RV)(?:\.png)?$")
_CROP_KEY = re.compile(r"^(FV|MVL|MVR|RV)(?:@(\d+))?$")


def crop_boxes(crop: bool | Mapping, synthetic: bool = False, what: str = "crop") -> dict[str, tuple[int, ...]]:
    """The crop boxes that a crop setting means, checked: ``{key: (left, top, right, bottom)}`` on the
    1280×966 originals, keys ``CAM`` (from frame 0) or ``CAM@N`` (from frame id ``N`` on).

    Args:
        crop: ``True`` for WoodScape's boxes (:data:`WOODSCAPE_CAR_CROPS`: the first car's before frame
            6054, the second car's from it, as the authors' loader crops; with ``synthetic``, the first car's
            everywhere, :data:`WOODSCAPE_CROPS`), ``False`` for none, or a mapping of boxes.
        synthetic: the data is the synthetic world's, whose cameras are the first car's.
        what: the setting's name, for the errors (``data.crop``).

    Raises:
        ValueError: naming ``what`` and the key: a key that is not ``CAM`` or ``CAM@N``, or a box that is not
            four whole numbers with ``0 ≤ left < right ≤ 1280`` and ``0 ≤ top < bottom ≤ 966``.
    """
    if crop is True:
        return dict(WOODSCAPE_CROPS if synthetic else WOODSCAPE_CAR_CROPS)
    if crop is False or crop is None:
        return {}
    if not isinstance(crop, Mapping):
        raise ValueError(f"{what}: expected true, false or a mapping CAM → [left, top, right, bottom], got {crop!r}")
    boxes = {}
    W, H = WOODSCAPE_SIZE
    for key, box in crop.items():
        if not isinstance(key, str) or _CROP_KEY.match(key) is None:
            raise ValueError(f"{what}: expected keys CAM or CAM@FIRST_FRAME with CAM one of "
                             f"{', '.join(WOODSCAPE_CAMERAS)} (e.g. RV@6054), got {key!r}")
        numbers = tuple(box) if isinstance(box, (list, tuple)) else ()
        whole = len(numbers) == 4 and all(isinstance(v, int) and not isinstance(v, bool) for v in numbers)
        if not whole or not (0 <= numbers[0] < numbers[2] <= W and 0 <= numbers[1] < numbers[3] <= H):
            raise ValueError(f"{what}.{key}: expected [left, top, right, bottom] inside the {W}×{H} image "
                             f"(0 ≤ left < right ≤ {W}, 0 ≤ top < bottom ≤ {H}), got {box!r}")
        boxes[key] = numbers
    return boxes


def sample_crop(boxes: Mapping[str, tuple[int, ...]], name: str) -> tuple[int, ...] | None:
    """The box of a sample ``name`` (``"06054_RV"``, ``"06054_RV.png"``) among :func:`crop_boxes`: the
    entry of its camera whose first frame is the largest at or below its frame id (``CAM`` is frame 0), or
    ``None`` (not cropped). A name without a frame id (``"garage_FV"``) counts as frame 0."""
    stem = Path(name).stem if name.endswith(".png") else name
    camera = stem.split("_")[-1]
    match = _WOODSCAPE_NAME.match(stem)
    frame = int(match[1]) if match else 0
    best, chosen = -1, None
    for key, box in boxes.items():
        found = _CROP_KEY.match(key)
        first = int(found[2]) if found[2] is not None else 0
        if found[1] == camera and best < first <= frame:
            best, chosen = first, box
    return chosen


def image_crop(name: str, width: int, height: int, crop: bool | Mapping,
               source: str) -> tuple[int, int, int, int] | None:
    """The crop that a run reads an image called ``name`` with: its box among :func:`crop_boxes` (see
    :func:`sample_crop`), scaled to the image's ``width``×``height`` by :func:`crop_box`, as
    ``(left, top, width, height)`` in pixels, or ``None`` (no box; KITTI is never cropped).

    Args:
        name: the image's name (``"06054_RV"``, ``"06054_RV.png"``).
        width, height: the image's size in pixels.
        crop: the run's ``data.crop`` (``True``, ``False`` or a mapping of boxes).
        source: the run's ``data.source``: ``"woodscape"``, ``"synthetic"`` (the first car's boxes
            throughout) or ``"kitti"``.
    """
    if source == "kitti":
        return None
    box = sample_crop(crop_boxes(crop, synthetic=source == "synthetic"), name)
    return None if box is None else crop_box(box, width, height)

# %%
#| export data
class WoodScapeDataset(torch.utils.data.Dataset):
    """Samples of a WoodScape-layout folder (the real dataset, or ``syndist generate --layout woodscape``).

    Reads ``rgb_images/{N}_{CAM}.png``, ``previous_images/{N}_{CAM}_prev.png``,
    ``semantic_annotations/gtLabels/{N}_{CAM}.png``, ``calibration_data/calibration/{N}_{CAM}.json``,
    ``vehicle_data/{rgb_images,previous_images}/{N}_{CAM}.json``, and when present ``distance_gt/``
    (uint16, metres × 256), ``pose_gt/`` (``T_prev_from_current``) and ``motion_annotations/gtLabels/``.

    Each item is a dict: ``image``, ``image_prev`` (3×H×W float in [0, 1]), ``semantic`` (H×W int64, labels
    above 9 become 0 = void), ``camera`` (a :class:`FisheyeCamera` batch of one, cropped and resized like the
    images), ``displacement`` (metres, ½(v_prev + v)·Δt from the two vehicle files, speeds in km/h and
    timestamps in µs), ``name`` (``"00012_FV"``), and ``distance_gt`` (1×H×W metres, 0 = none), ``pose_gt``
    (4×4) and ``moving`` (H×W bool) when their files exist. Batch items with :func:`collate`.

    The public WoodScape release has no ``distance_gt`` (its LiDAR was not published): its items have no
    such key, and a batch of them none either.

    Args:
        root: the dataset folder.
        split: None (every image in ``rgb_images``), a split name (``root/{split}.txt``) or the path of a
            split file anywhere (a name ending in ``.txt``, or an existing file: the authors' ``train.txt``,
            ``val.txt`` and ``test.txt`` beside their code, ``omnidet/data/``), with lines like
            ``00012_FV.png``. A line whose image ``rgb_images/{N}_{CAM}.png`` is missing is an error naming
            the split file, the line and the image (unless ``skip_missing``).
        cameras: which cameras to keep.
        size: (W, H) to resize to after cropping, or None to keep the cropped size.
        crop: True for WoodScape's per-camera boxes by frame id (:data:`WOODSCAPE_CAR_CROPS`: the first car's
            before frame 6054, the second car's from it, as the authors' loader crops; for a folder written by
            ``syndist generate``, which has a ``synthetic.json``, the first car's everywhere), False for none,
            or a mapping ``CAM`` or ``CAM@FIRST_FRAME`` → (left, top, right, bottom) on the 1280×966 originals
            (:func:`crop_boxes`), scaled to the image.
        skip_missing: drop, at construction, samples whose required files are missing (otherwise an error).
        min_speed_kmh: drop, at construction, the pairs whose mean ego speed ½(v_prev + v) is below this
            (km/h; the vehicle files are read then): a car standing still gives no parallax. The names
            dropped are in ``stationary``. 0 keeps every pair (the authors' loader).
    """

    def __init__(self, root, split: str | Path | None = None, cameras: Sequence[str] = WOODSCAPE_CAMERAS,
                 size: tuple[int, int] | None = (512, 256), crop: bool | Mapping = True,
                 skip_missing: bool = False, min_speed_kmh: float = 0.0) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset folder")
        unknown = [c for c in cameras if c not in WOODSCAPE_CAMERAS]
        if unknown:
            raise ValueError(f"cameras: expected some of {', '.join(WOODSCAPE_CAMERAS)}, got {list(cameras)}")
        if size is not None and (len(size) != 2 or any(int(s) <= 0 for s in size)):
            raise ValueError(f"size: expected (width, height) > 0, got {size!r}")
        if not (isinstance(min_speed_kmh, (int, float)) and math.isfinite(min_speed_kmh) and min_speed_kmh >= 0):
            raise ValueError(f"min_speed_kmh: expected a number ≥ 0, got {min_speed_kmh!r}")
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.crops = crop_boxes(crop, synthetic=(self.root / "synthetic.json").is_file())
        lines = [(n, line) for n, line in self._names(split) if n.split("_")[1] in cameras]
        if skip_missing:
            lines = [(n, line) for n, line in lines if all(p.is_file() for p in self._required(n))]
        elif split is not None:
            for name, line in lines:
                image = self._required(name)[0]
                if not image.is_file():
                    raise DatasetError(f"{self._split_path(split)}:{line}: {name}.png: no such image {image}")
        names = [n for n, _ in lines]
        if not names:
            where = self.root / "rgb_images" if split is None else self._split_path(split)
            raise DatasetError(f"{where}: no samples (cameras {', '.join(cameras)})")
        self.min_speed_kmh = float(min_speed_kmh)
        self.stationary = [n for n in names if min_speed_kmh > 0 and self.speed(n) < min_speed_kmh]
        if len(self.stationary) == len(names):
            where = self.root / "rgb_images" if split is None else self._split_path(split)
            raise DatasetError(f"{where}: every one of its {len(names)} pairs is slower than {min_speed_kmh:g} "
                               "km/h (min_speed_kmh): no parallax to learn from")
        dropped = set(self.stationary)
        self.names = [n for n in names if n not in dropped]

    def _split_path(self, split) -> Path:
        path = Path(split)
        return path if path.suffix == ".txt" or path.is_file() else self.root / f"{split}.txt"

    def _names(self, split) -> list[tuple[str, int]]:
        """The samples of ``split``, each with its line in the split file (0 without one)."""
        if split is None:
            folder = self.root / "rgb_images"
            if not folder.is_dir():
                raise DatasetError(f"{folder}: no such folder")
            stems = sorted(p.stem for p in folder.glob("*.png"))
            return [(s, 0) for s in stems if _WOODSCAPE_NAME.match(s)]
        path = self._split_path(split)
        if not path.is_file():
            raise DatasetError(f"{path}: no such split file")
        names = []
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            line = line.strip()
            if not line:
                continue
            match = _WOODSCAPE_NAME.match(line)
            if match is None:
                raise DatasetError(f"{path}:{number}: expected a name like 00012_FV.png, got {line!r}")
            names.append((f"{match[1]}_{match[2]}", number))
        return names

    def _required(self, name: str) -> list[Path]:
        r = self.root
        return [r / "rgb_images" / f"{name}.png", r / "previous_images" / f"{name}_prev.png",
                r / "semantic_annotations" / "gtLabels" / f"{name}.png",
                r / "calibration_data" / "calibration" / f"{name}.json",
                r / "vehicle_data" / "rgb_images" / f"{name}.json",
                r / "vehicle_data" / "previous_images" / f"{name}.json"]

    def __len__(self) -> int:
        return len(self.names)

    def _vehicle(self, name: str) -> tuple[float, float, float, float]:
        """(t₀, t₁) in µs and (v₀, v₁) in km/h of the previous and the current frame of ``name``."""
        current_path = self.root / "vehicle_data" / "rgb_images" / f"{name}.json"
        previous_path = self.root / "vehicle_data" / "previous_images" / f"{name}.json"
        current, previous = read_json(current_path, "vehicle data"), read_json(previous_path, "vehicle data")
        t1, t0 = _field(current, "timestamp", current_path), _field(previous, "timestamp", previous_path)
        v1, v0 = _field(current, "ego_speed", current_path), _field(previous, "ego_speed", previous_path)
        return t0, t1, v0, v1

    def speed(self, name: str) -> float:
        """The mean ego speed ½(v₀ + v₁) of the pair ``name``, km/h."""
        _, _, v0, v1 = self._vehicle(name)
        return 0.5 * (v0 + v1)

    def displacement(self, name: str) -> float:
        """Metres driven between the previous and the current frame of ``name``: ½(v₀ + v₁)·(t₁ − t₀)."""
        t0, t1, v0, v1 = self._vehicle(name)
        return 0.5 * (v0 + v1) / 3.6 * (t1 - t0) * 1e-6

    def __getitem__(self, index: int) -> dict:
        name = self.names[index]
        image_path, prev_path, label_path, calib_path = self._required(name)[:4]
        calibration_file = read_json(calib_path, "calibration")
        try:
            camera = FisheyeCamera.from_woodscape(calibration_file)
        except ValueError as error:
            raise DatasetError(f"{calib_path}: {error}") from None
        image, image_prev = read_png(image_path, cv2.IMREAD_COLOR), read_png(prev_path, cv2.IMREAD_COLOR)
        semantic = read_png(label_path, cv2.IMREAD_UNCHANGED)
        expected = (camera.height, camera.width)
        for path, array in ((image_path, image), (prev_path, image_prev), (label_path, semantic)):
            if array.shape[:2] != expected:
                raise DatasetError(f"{path}: image is {array.shape[1]}×{array.shape[0]}, but its calibration "
                                   f"{calib_path} says {camera.width}×{camera.height}")
        if semantic.ndim != 2:
            raise DatasetError(f"{label_path}: expected a single-channel label image, got {semantic.shape[2]} channels")
        extras = {}
        distance_path = self.root / "distance_gt" / f"{name}.png"
        if distance_path.is_file():
            extras["distance_gt"] = read_png(distance_path)
        motion_path = self.root / "motion_annotations" / "gtLabels" / f"{name}.png"
        if motion_path.is_file():
            extras["moving"] = read_png(motion_path)
        for key, array in extras.items():
            path = distance_path if key == "distance_gt" else motion_path
            if array.shape[:2] != expected or array.ndim != 2:
                raise DatasetError(f"{path}: expected a {camera.width}×{camera.height} single-channel image, "
                                   f"got {array.shape[1]}×{array.shape[0]}")
        box = sample_crop(self.crops, name)
        if box is not None:
            l, t, w, h = crop_box(box, camera.width, camera.height)
            camera = camera.crop(l, t, w, h)
            image, image_prev, semantic = (a[t:t + h, l:l + w] for a in (image, image_prev, semantic))
            extras = {k: a[t:t + h, l:l + w] for k, a in extras.items()}
        if self.size is not None:
            camera = camera.resize(*self.size)
            image, image_prev = _resize(image, self.size, False), _resize(image_prev, self.size, False)
            semantic = _resize(semantic, self.size, True)
            extras = {k: _resize(a, self.size, True) for k, a in extras.items()}
        semantic = torch.from_numpy(semantic.astype(np.int64))
        item = {
            "image": image_tensor(image), "image_prev": image_tensor(image_prev),
            "semantic": torch.where(semantic < NUM_CLASSES, semantic, 0), "camera": camera,
            "displacement": torch.tensor(self.displacement(name), dtype=torch.float32), "name": name,
        }
        if "distance_gt" in extras:
            item["distance_gt"] = decode_range(extras["distance_gt"])
        if "moving" in extras:
            item["moving"] = torch.from_numpy(extras["moving"] > 0)
        pose_path = self.root / "pose_gt" / f"{name}.json"
        if pose_path.is_file():
            item["pose_gt"] = _pose(pose_path)
        return item


def _pose(path: Path) -> torch.Tensor:
    data = read_json(path, "pose")
    value = data.get("T_prev_from_current")
    try:
        pose = torch.tensor(value, dtype=torch.float32)
    except (TypeError, ValueError):
        pose = None
    if pose is None or pose.shape != (4, 4) or not bool(torch.isfinite(pose).all()):
        raise DatasetError(f"{path}: T_prev_from_current: expected a 4×4 list of numbers, got {value!r}")
    return pose


FULL_RESOLUTION_KEYS = ("depth_gt_full",)
"""Item keys that :func:`collate` lists instead of stacking: ground truth at each frame's own resolution
(``1×Hᵢ×Wᵢ``), which differs between KITTI's recording days, or ``None`` where a frame has none."""


def collate(items: Sequence[dict]) -> dict:
    """Batch dataset items: tensors are stacked, cameras joined with ``FisheyeCamera.cat`` /
    ``PinholeCamera.cat`` (a batch may mix intrinsics, not image sizes), other values listed.

    Keys missing from some items (``distance_gt`` of a real sample) are dropped from the batch, except those of
    :data:`FULL_RESOLUTION_KEYS`: they are listed, one entry per item, ``None`` where an item has none.
    """
    if not items:
        raise ValueError("items: expected at least one item, got an empty list")
    keys = [k for k in items[0] if all(k in item for item in items) and k not in FULL_RESOLUTION_KEYS]
    batch = {key: [item.get(key) for item in items] for key in FULL_RESOLUTION_KEYS
             if any(key in item for item in items)}
    for key in keys:
        values = [item[key] for item in items]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                first = {}  # the first sample of each shape, by its name where items have one
                for i, (item, value) in enumerate(zip(items, values)):
                    first.setdefault(tuple(value.shape), item.get("name", f"item {i}"))
                samples = ", ".join(f"{first[s]} is {s}" for s in sorted(shapes))
                raise ValueError(f"{key}: expected one shape in the batch, got {sorted(shapes)} ({samples})")
            batch[key] = torch.stack(values)
        elif isinstance(values[0], (FisheyeCamera, PinholeCamera)):
            batch[key] = type(values[0]).cat(values)
        else:
            batch[key] = values
    return batch

# %% [markdown]
# KITTI comes as two downloads that unpack side by side. **KITTI raw** holds the drives,
# `DATE/DATE_drive_NNNN_sync/image_02/data/` (the left colour camera) and `image_03/data/` (the right one),
# `oxts/` and the date's calibration `DATE/calib_cam_to_cam.txt`; monodepth2's instructions convert its
# PNGs to JPEG to save space, and the reader takes either. The **annotated depth** of Uhrig et al. (2017),
# `data_depth_annotated.zip`, unpacks to `train/` and `val/`, each holding drives
# `DATE_drive_NNNN_sync/proj_depth/groundtruth/image_02/` (and `image_03/`) of uint16 PNGs, metres × 256,
# 0 = no value, at the image's own size; it starts at frame 5 and ends five frames before a drive does,
# since each map accumulates eleven laser sweeps. The reader finds a frame's map in the drive itself
# (`DATE/DRIVE/proj_depth/...`, where `syndist generate` writes it), else under `train/` or `val/` of
# `depth_root` (by default `root/data_depth_annotated`, then `root`). A split line `DATE/DRIVE FRAME l|r`
# names the camera: `l` is camera 2, `r` camera 3, each with its own `P_rect_0N`, `S_rect_0N` and ground
# truth. Besides the depth resized with the images (`distance_gt`, the key of every reader's range ground
# truth: a pinhole camera's range is depth), an item carries the map at its own resolution (`depth_gt_full`), which [chapter 09](09_training.py)'s KITTI protocol measures against.
# `split="eigen_benchmark"` is the 652 frames of Eigen et al.'s test split that have annotated depth.

# %%
#| export data
_OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af",
                "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat",
                "numsats", "posmode", "velmode", "orimode")
"""The 30 values of a KITTI OXTS line, in order (``vf``: forward velocity, m/s)."""
KITTI_SIDES = {"l": 2, "r": 3, "2": 2, "3": 3}
"""The camera of a split line's side letter: ``l`` (or ``2``) the left colour camera ``image_02``, ``r`` (or
``3``) the right one ``image_03``."""
KITTI_IMAGE_SUFFIXES = (".png", ".jpg")
"""KITTI raw's PNGs, or the JPEG copies that monodepth2's instructions make of them (tried in this order)."""


def read_kitti_calibration(path: Path) -> dict[str, list[float]]:
    """``key: v1 v2 …`` lines of a KITTI calibration file as lists of floats (non-numeric lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing calibration file")
    values = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = [float(v) for v in rest.split()]
        except ValueError:
            continue
    return values


def _kitti_time(stamp: str, path: Path, number: int) -> float:
    """Seconds since midnight of ``HH:MM:SS.fffffffff`` in a KITTI timestamp line."""
    try:
        clock = stamp.split()[1]
        hours, minutes, seconds = clock.split(":")
        return int(hours) * 3600 + int(minutes) * 60 + float(seconds)
    except (IndexError, ValueError):
        raise DatasetError(f"{path}:{number}: expected a timestamp like '2011-09-26 13:02:25.964389445', "
                           f"got {stamp!r}") from None


def kitti_split_lines(name: str) -> list[str]:
    """The lines ``DATE/DRIVE FRAME l`` of a split that comes with the package (:data:`KITTI_SPLITS`)."""
    if name not in KITTI_SPLITS:
        raise ValueError(f"name: expected one of the built-in KITTI splits {', '.join(KITTI_SPLITS)}, got {name!r}")
    return [f"{drive} {frame} l" for drive, frames in KITTI_SPLITS[name].items() for frame in frames.split()]


class KittiRawDataset(torch.utils.data.Dataset):
    """Samples of a KITTI raw folder (the real one, or ``syndist generate --layout kitti``): camera 2 or 3.

    Reads ``DATE/calib_cam_to_cam.txt`` (``P_rect_0N``, ``S_rect_0N``), ``DATE/DRIVE/image_0N/data/*.png``
    (or ``*.jpg``), ``DATE/DRIVE/oxts/data/*.txt`` (forward speed ``vf``, m/s) and ``oxts/timestamps.txt``,
    and when present the annotated depth of the frame (uint16, metres × 256): in the drive,
    ``DATE/DRIVE/proj_depth/groundtruth/image_0N/*.png``, else as ``data_depth_annotated.zip`` unpacks,
    ``DEPTH_ROOT/{train,val}/DRIVE/proj_depth/groundtruth/image_0N/*.png``; and ``DATE/DRIVE/pose_gt/*.json``
    for camera 2.

    Each item: ``image``, ``image_prev``, ``image_next`` (3×H×W float), ``camera`` (a :class:`PinholeCamera`
    batch of one, resized like the images), ``displacement`` and ``displacement_next`` (metres driven from
    the previous frame and to the next one, ½(v₀ + v₁)·Δt), ``name`` (the split line,
    ``"DATE/DRIVE 0000000005 l"``), ``depth_gt_full`` (1×H₀×W₀ metres at the annotation's own resolution,
    the image's before resizing, or ``None`` for a frame without annotated depth), and when the frame is
    annotated ``distance_gt`` (1×H×W metres, 0 = none, resized with the images, nearest: the depth, under
    the key of every reader's range ground truth), and ``pose_gt`` (4×4,
    previous ← current) when present. With ``neighbours=False`` only ``image``, ``camera``, ``name`` and the
    depth (what evaluation reads). :func:`collate` lists ``depth_gt_full`` instead of stacking it.

    Args:
        root: the folder holding the date folders.
        split: None (every frame of camera 2, with both neighbours unless ``neighbours=False``), a split file
            (``root/{split}.txt`` or a path) with lines ``DATE/DRIVE FRAME [l|r]`` (``#`` starts a comment
            line), or a built-in split of :data:`KITTI_SPLITS` (``"eigen_benchmark"``) when ``root`` has no file
            of that name.
        size: (W, H) to resize to, or None.
        skip_missing: drop samples whose files are missing instead of raising.
        depth_root: the folder ``data_depth_annotated.zip`` was unpacked to (holding ``train/`` and
            ``val/``); None looks in ``root/data_depth_annotated``, then in ``root``.
        neighbours: read the previous and the next frame (training); False reads frame t alone.

    Attributes:
        samples: ``(DATE/DRIVE, frame)`` of each sample; ``sides``: its side letter, ``"l"`` or ``"r"``.
    """

    def __init__(self, root, split: str | Path | None = None, size: tuple[int, int] | None = None,
                 skip_missing: bool = False, depth_root: str | Path | None = None,
                 neighbours: bool = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset folder")
        if depth_root is not None and not Path(depth_root).is_dir():
            raise DatasetError(f"{depth_root}: no such annotated-depth folder (where data_depth_annotated.zip "
                               "was unpacked, holding train/ and val/)")
        bases = [Path(depth_root)] if depth_root is not None else [self.root / "data_depth_annotated", self.root]
        self.depth_folders = [b / part for b in bases for part in ("train", "val") if (b / part).is_dir()]
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.neighbours = neighbours
        samples, sides = [], []
        if split is None:
            for image_folder in sorted(self.root.glob("*/*_sync/image_02/data")):
                drive = image_folder.parent.parent
                frames = sorted({int(p.stem) for p in image_folder.iterdir()
                                 if p.stem.isdigit() and p.suffix.lower() in KITTI_IMAGE_SUFFIXES})
                present = set(frames)
                samples += [(f"{drive.parent.name}/{drive.name}", f) for f in frames
                            if not neighbours or (f - 1 in present and f + 1 in present)]
            sides = ["l"] * len(samples)
            where = self.root
        else:
            lines, where = self._split_lines(split)
            for number, line in lines:
                parts = line.split()
                if not parts or parts[0].startswith("#"):
                    continue
                if len(parts) not in (2, 3) or not parts[1].isdigit() or (len(parts) == 3 and
                                                                          parts[2] not in KITTI_SIDES):
                    raise DatasetError(f"{where}:{number}: expected 'DATE/DRIVE FRAME [l|r]', got {line!r}")
                samples.append((parts[0], int(parts[1])))
                sides.append("r" if len(parts) == 3 and KITTI_SIDES[parts[2]] == 3 else "l")
        if skip_missing:
            kept = [i for i, (drive, frame) in enumerate(samples)
                    if all(p.is_file() for p in self._required(drive, frame, sides[i]))]
            samples, sides = [samples[i] for i in kept], [sides[i] for i in kept]
        if not samples:
            raise DatasetError(f"{where}: no samples (frames with a previous and a next image)")
        self.samples, self.sides = samples, sides

    def _split_lines(self, split) -> tuple[list[tuple[int, str]], Path | str]:
        """The numbered lines of ``split`` and where they come from (a file, or a built-in split)."""
        path = Path(split)
        if not (path.suffix == ".txt" or path.is_file()):
            path = self.root / f"{split}.txt"
            if not path.is_file() and str(split) in KITTI_SPLITS:
                return list(enumerate(kitti_split_lines(str(split)), start=1)), f"built-in split {split}"
        if not path.is_file():
            raise DatasetError(f"{path}: no such split file (built-in splits: {', '.join(KITTI_SPLITS)})")
        return list(enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)), path

    def _frames(self, frame: int) -> tuple[int, ...]:
        return (frame - 1, frame, frame + 1) if self.neighbours else (frame,)

    def image_path(self, drive: str, frame: int, side: str = "l") -> Path:
        """The image of ``frame``: its PNG, else its JPEG copy (the PNG's path when neither exists)."""
        folder = self.root / drive / f"image_0{KITTI_SIDES[side]}" / "data"
        paths = [folder / f"{frame:010d}{suffix}" for suffix in KITTI_IMAGE_SUFFIXES]
        return next((p for p in paths if p.is_file()), paths[0])

    def depth_path(self, drive: str, frame: int, side: str = "l") -> Path | None:
        """The annotated depth of ``frame``: in the drive, else in ``train/`` or ``val/`` of the depth root;
        None when it has none."""
        relative = Path("proj_depth") / "groundtruth" / f"image_0{KITTI_SIDES[side]}" / f"{frame:010d}.png"
        candidates = [self.root / drive / relative]
        candidates += [folder / drive.split("/")[-1] / relative for folder in self.depth_folders]
        return next((p for p in candidates if p.is_file()), None)

    def _required(self, drive: str, frame: int, side: str = "l") -> list[Path]:
        folder = self.root / drive
        paths = [self.image_path(drive, f, side) for f in self._frames(frame)]
        if self.neighbours:
            paths += [folder / "oxts" / "data" / f"{f:010d}.txt" for f in self._frames(frame)]
            paths.append(folder / "oxts" / "timestamps.txt")
        return paths + [folder.parent / "calib_cam_to_cam.txt"]

    def __len__(self) -> int:
        return len(self.samples)

    def _speed(self, drive: str, frame: int) -> float:
        path = self.root / drive / "oxts" / "data" / f"{frame:010d}.txt"
        if not path.is_file():
            raise DatasetError(f"{path}: missing OXTS (vehicle) file")
        values = path.read_text(encoding="utf-8").split()
        if len(values) < len(_OXTS_FIELDS):
            raise DatasetError(f"{path}: expected {len(_OXTS_FIELDS)} OXTS values, got {len(values)} "
                               f"(missing field {_OXTS_FIELDS[len(values)]!r})")
        try:
            return float(values[_OXTS_FIELDS.index("vf")])
        except ValueError:
            raise DatasetError(f"{path}: field 'vf' is not a number: {values[8]!r}") from None

    def _times(self, drive: str) -> list[str]:
        path = self.root / drive / "oxts" / "timestamps.txt"
        if not path.is_file():
            raise DatasetError(f"{path}: missing OXTS timestamps file")
        return path.read_text(encoding="utf-8").splitlines()

    def camera(self, drive: str, side: str = "l") -> PinholeCamera:
        """Camera 2 (``side="l"``) or 3 (``"r"``) of ``drive`` from ``P_rect_0N`` (at the size ``S_rect_0N``
        says)."""
        path = self.root / drive.split("/")[0] / "calib_cam_to_cam.txt"
        calib = read_kitti_calibration(path)
        n = KITTI_SIDES[side]
        if len(calib.get(f"P_rect_0{n}", [])) != 12:
            raise DatasetError(f"{path}: missing or malformed P_rect_0{n} (expected 12 numbers)")
        if len(calib.get(f"S_rect_0{n}", [])) != 2:
            raise DatasetError(f"{path}: missing or malformed S_rect_0{n} (expected width and height)")
        P = calib[f"P_rect_0{n}"]
        width, height = (int(round(v)) for v in calib[f"S_rect_0{n}"])
        return PinholeCamera(P[0], P[5], P[2], P[6], width, height)

    def __getitem__(self, index: int) -> dict:
        (drive, frame), side = self.samples[index], self.sides[index]
        camera = self.camera(drive, side)
        calib_path = self.root / drive.split("/")[0] / "calib_cam_to_cam.txt"
        images = []
        for f in self._frames(frame):
            path = self.image_path(drive, f, side)
            array = read_image(path, cv2.IMREAD_COLOR)
            if array.shape[:2] != (camera.height, camera.width):
                raise DatasetError(f"{path}: image is {array.shape[1]}×{array.shape[0]}, but {calib_path} "
                                   f"(S_rect_0{KITTI_SIDES[side]}) says {camera.width}×{camera.height}")
            images.append(array)
        extras = {}
        depth_path = self.depth_path(drive, frame, side)
        if depth_path is not None:
            depth = read_png(depth_path)
            if depth.shape != (camera.height, camera.width):
                raise DatasetError(f"{depth_path}: expected a {camera.width}×{camera.height} depth map, "
                                   f"got {depth.shape[1]}×{depth.shape[0]}")
            extras["depth_gt"] = depth
        full = {k: decode_range(a) for k, a in extras.items()}
        if self.size is not None:
            camera = camera.resize(*self.size)
            images = [_resize(a, self.size, False) for a in images]
            extras = {k: _resize(a, self.size, True) for k, a in extras.items()}
        item = {"image": image_tensor(images[len(images) // 2]), "camera": camera,
                "name": f"{drive} {frame:010d} {side}", "depth_gt_full": full.get("depth_gt")}
        if self.neighbours:
            stamps = self._times(drive)
            stamps_path = self.root / drive / "oxts" / "timestamps.txt"
            if len(stamps) <= frame + 1:
                raise DatasetError(f"{stamps_path}: {len(stamps)} timestamps, frame {frame + 1} needs one")
            times = [_kitti_time(stamps[f], stamps_path, f + 1) for f in self._frames(frame)]
            speeds = [self._speed(drive, f) for f in self._frames(frame)]
            item.update({
                "image_prev": image_tensor(images[0]), "image_next": image_tensor(images[2]),
                "displacement": torch.tensor(0.5 * (speeds[0] + speeds[1]) * (times[1] - times[0])),
                "displacement_next": torch.tensor(0.5 * (speeds[1] + speeds[2]) * (times[2] - times[1])),
            })
        if "depth_gt" in extras:  # a pinhole camera's range is depth: the range ground truth, distance_gt
            item["distance_gt"] = decode_range(extras["depth_gt"]) if self.size is not None else full["depth_gt"]
        pose_path = self.root / drive / "pose_gt" / f"{frame:010d}.json"
        if side == "l" and pose_path.is_file():
            item["pose_gt"] = _pose(pose_path)
        return item

# %%
#| export data
#| hide
EIGEN_BENCHMARK: dict[str, str] = {
    "2011_09_26/2011_09_26_drive_0002_sync": "69 54 42 57 30 27 12 36 33 15 39 9 51 60 21 24 45 18 48 6 63",
    "2011_09_26/2011_09_26_drive_0009_sync": (
        "16 32 48 64 80 96 112 128 144 160 176 196 212 228 244 260 276 292 308 324 340 356 372 388"),
    "2011_09_26/2011_09_26_drive_0013_sync": (
        "90 50 110 115 60 105 125 20 85 70 80 65 95 130 100 10 30 135 40 5 120 45 35"),
    "2011_09_26/2011_09_26_drive_0020_sync": "69 57 12 72 18 63 15 66 6 48 60 9 33 21 75 27 45 78 36 51 54 42",
    "2011_09_26/2011_09_26_drive_0023_sync": (
        "18 90 126 378 36 288 198 450 144 72 252 180 432 396 54 468 306 108 162 342 270 414 216 360 324"),
    "2011_09_26/2011_09_26_drive_0027_sync": (
        "77 35 91 112 7 175 42 98 133 161 14 126 168 70 84 140 49 182 147 56 63 21 119 28"),
    "2011_09_26/2011_09_26_drive_0029_sync": (
        "380 394 324 268 366 296 14 28 182 168 196 140 84 56 112 352 126 70 310 154 98 408 42 338"),
    "2011_09_26/2011_09_26_drive_0036_sync": (
        "128 192 32 352 608 224 576 672 64 448 704 640 512 768 160 416 480 288 544 96 384 256 320"),
    "2011_09_26/2011_09_26_drive_0046_sync": "5 10 15 20 25 30 35 40 45 50 55 60 65 70 75 80 85 90 95 100 105 110 115",
    "2011_09_26/2011_09_26_drive_0048_sync": "5 6 7 8 9 10 11 12 13 14 15 16",
    "2011_09_26/2011_09_26_drive_0052_sync": "46 14 36 28 26 50 40 8 16 44 18 32 42 10 20 48 52 6 30 12 38 22",
    "2011_09_26/2011_09_26_drive_0056_sync": (
        "11 33 242 253 286 154 99 220 22 77 187 143 66 176 110 275 264 198 55 88 121 209 165 231 44"),
    "2011_09_26/2011_09_26_drive_0059_sync": (
        "56 344 358 316 238 98 112 28 14 330 154 42 302 182 288 140 274 224 196 126 84 210 70"),
    "2011_09_26/2011_09_26_drive_0064_sync": (
        "528 308 44 352 66 506 176 22 242 462 418 110 440 396 154 374 88 286 550 264 220 330 484 198"),
    "2011_09_26/2011_09_26_drive_0084_sync": (
        "283 361 270 127 205 218 153 335 192 348 101 49 179 140 374 322 309 244 62 257 88 114 75 296 231"),
    "2011_09_26/2011_09_26_drive_0086_sync": (
        "7 196 439 169 115 34 304 331 277 520 682 628 88 601 574 223 655 358 412 142 385 61 493 466 250"),
    "2011_09_26/2011_09_26_drive_0093_sync": (
        "16 32 48 64 80 96 112 128 144 160 176 192 208 224 240 256 305 321 337 353 369 385 401 417"),
    "2011_09_26/2011_09_26_drive_0096_sync": (
        "19 38 57 76 95 114 133 152 171 190 209 228 247 266 285 304 323 342 361 380 399 418 437 456"),
    "2011_09_26/2011_09_26_drive_0101_sync": (
        "692 930 760 896 284 148 522 794 624 726 216 318 488 590 454 862 386 352 420 658 828 556 114 182 80"),
    "2011_09_26/2011_09_26_drive_0106_sync": (
        "15 35 43 51 59 67 75 83 91 99 107 115 123 131 139 147 155 163 171 179 187 195 203 211 219"),
    "2011_09_26/2011_09_26_drive_0117_sync": (
        "312 494 104 130 156 182 598 416 364 26 78 572 468 260 624 234 442 390 546 286 338 208 650 52"),
    "2011_09_28/2011_09_28_drive_0002_sync": "24 21 36 51 18 33 90 45 54 12 39 9 30 78 60 48 84 81 6 57 72 87 63",
    "2011_09_29/2011_09_29_drive_0071_sync": (
        "252 540 36 360 807 879 288 771 216 951 324 432 504 576 108 180 72 612 915 735 144 396 468"),
    "2011_09_30/2011_09_30_drive_0016_sync": (
        "132 11 154 22 242 198 176 231 220 88 143 55 33 187 110 44 77 66 165 264 253 209 121"),
    "2011_09_30/2011_09_30_drive_0018_sync": (
        "107 2247 1391 535 1819 1177 428 1926 749 1284 2140 1605 1498 642 2740 2419 856 2526 1712 1070 2033 214 963 "
        "2633"),
    "2011_09_30/2011_09_30_drive_0027_sync": (
        "533 1040 82 205 835 451 164 794 328 615 917 369 287 123 876 410 492 958 656 753 574 1081 41 246"),
    "2011_10_03/2011_10_03_drive_0027_sync": (
        "2906 2544 362 4535 734 1096 4173 543 1277 4354 1458 1820 3449 3268 915 2363 2725 181 1639 3992 3087 2001 "
        "3811 3630"),
    "2011_10_03/2011_10_03_drive_0047_sync": (
        "96 800 320 576 480 640 32 384 160 704 736 672 64 288 352 512 544 608 128 224 416 192 448 768"),
}
"""monodepth2's ``eigen_benchmark`` split (github.com/nianticlabs/monodepth2, ``splits/eigen_benchmark``): the
652 frames of Eigen et al.'s 697-frame KITTI test split that have annotated depth (Uhrig et al. 2017), camera
2, in the split's order: ``DATE/DRIVE`` → its frame numbers."""
KITTI_SPLITS = {"eigen_benchmark": EIGEN_BENCHMARK}
"""The KITTI splits that come with the package: name → ``{DATE/DRIVE: "frame frame …"}``
(:func:`kitti_split_lines`)."""

# %% [markdown]
# Earlier versions of the package kept WoodScape's crop boxes in `syndist.data`; the names that moved to
# `syndist.woodscape` still answer there for one release, with a `DeprecationWarning` (appendix F, §8).

# %%
#| export data
from syndist.moved import moved_names

__getattr__ = moved_names("syndist.data", dict.fromkeys(
    ("WOODSCAPE_SECOND_CAR_CROPS", "WOODSCAPE_SECOND_CAR_FIRST_FRAME"), "syndist.woodscape"))

# %% [markdown]
# Write a tiny dataset in both layouts to a temporary folder, read it back, and batch two cameras with
# different intrinsics:

# %%
from syndist.data import KittiRawDataset, WoodScapeDataset, collate, crop_box, crop_boxes, sample_crop
from syndist.woodscape import WOODSCAPE_CROPS
from syndist.writers import GenerateConfig, generate_dataset

scratch_folder = tempfile.TemporaryDirectory(prefix="syndist_02_")  # removed when the kernel stops
scratch = Path(scratch_folder.name)
woodscape_root = generate_dataset(GenerateConfig(out=scratch / "woodscape", sequences=2, frames=1, width=320,
                                                 height=240, cameras=("FV", "MVL"), seed=3))
kitti_root = generate_dataset(GenerateConfig(out=scratch / "kitti", layout="kitti", sequences=1, frames=1,
                                             width=416, height=128, seed=3))
for root in (woodscape_root, kitti_root):
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    print(f"{root.name}: {len(files)} files, e.g.", *[str(f) for f in files[::max(1, len(files) // 6)]], sep="\n  ")

# %%
dataset = WoodScapeDataset(woodscape_root)  # defaults: every camera, WoodScape's crops, resized to 512×256
item = dataset[0]
batch = collate([dataset[i] for i in range(len(dataset))])
print(len(dataset), "samples:", dataset.names)
print("batched camera:", batch["camera"], "k1 per sample:", batch["camera"].k[:, 0].tolist())
print("displacement from speed × Δt:", [f"{d:.4f}" for d in batch["displacement"].tolist()])
print("|translation| of pose_gt:     ", [f"{d:.4f}" for d in batch["pose_gt"][:, :3, 3].norm(dim=1).tolist()])
kitti = KittiRawDataset(kitti_root)
print("KITTI:", len(kitti), "samples;", kitti[0]["camera"], f"displacement {float(kitti[0]['displacement']):.4f} m")
compare("displacement from speed × Δt against |pose_gt translation| (m)", batch["displacement"],
        batch["pose_gt"][:, :3, 3].norm(dim=1), atol=0, rtol=0.01)

# %%
#| echo: false
full = WoodScapeDataset(woodscape_root, crop=False, size=None)[0]
left, top, width, height = crop_box(WOODSCAPE_CROPS["FV"], full["camera"].width, full["camera"].height)
fig, axes = plt.subplots(1, 3, figsize=(15, 3.6))
axes[0].imshow(full["image"].permute(1, 2, 0).numpy())
axes[0].add_patch(Rectangle((left - 0.5, top - 0.5), width, height, fill=False, ec="yellow", lw=2))
axes[0].set_title("FV as written, with WoodScape's crop box")
axes[1].imshow(item["image"].permute(1, 2, 0).numpy())
axes[1].set_title("as read: cropped, resized to 512×256")
distance = item["distance_gt"][0].numpy()
axes[2].imshow(np.where(distance > 0, distance, np.nan), cmap="turbo", vmin=0, vmax=40)
axes[2].set_title("its distance_gt (m)")
for ax in axes:
    ax.axis("off")
plt.show()

# %% [markdown]
# The real dataset's boxes come by frame id, the first car's up to frame 6053 and the second car's from 6054
# on, and a box given by hand is checked against the 1280×966 original before anything is read:

# %%
real_boxes = crop_boxes(True)
for name in ("06053_RV", "06054_RV", "06053_FV", "06054_FV"):
    print(f"{name}: (left, top, right, bottom) = {sample_crop(real_boxes, name)}")
check(sample_crop(real_boxes, "06053_RV")[3] - sample_crop(real_boxes, "06054_RV")[3] == 58,
      "from frame 6054 on, the rear camera's box ends 58 rows higher: the second car's body starts there")
check(sample_crop(crop_boxes(True, synthetic=True), "06054_RV") == WOODSCAPE_CROPS["RV"],
      "the synthetic world's rig is the first car's, at any frame id")
try:
    crop_boxes({"RV": [186, 203, 1105, 1030]}, what="data.crop")
    refused = ""
except ValueError as error:
    refused = str(error)
print(refused)
check(refused.startswith("data.crop.RV: "), "a box below the image's last row is refused, naming its key")

# %% [markdown]
# A KITTI frame read at half its size keeps its annotated depth twice: resized with the image, for training,
# and at the map's own 416×128, for evaluation; and the benchmark split is there by name:

# %%
from syndist.data import kitti_split_lines, read_png

kitti_half = KittiRawDataset(kitti_root, size=(208, 64))
kitti_item = kitti_half[0]
print(kitti_item["name"], "· distance_gt", tuple(kitti_item["distance_gt"].shape), "· depth_gt_full",
      tuple(kitti_item["depth_gt_full"].shape))
drive, frame = kitti_half.samples[0]
on_disk = read_png(kitti_root / drive / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png") / 256.0
check(np.array_equal(kitti_item["depth_gt_full"][0].numpy(), on_disk.astype(np.float32)),
      "depth_gt_full is the annotation as written, at its own resolution")
benchmark = kitti_split_lines("eigen_benchmark")
print(len(benchmark), "eigen_benchmark frames, e.g.", benchmark[0])

# %% [markdown]
# ## Summary
#
# - A WoodScape calibration file is a JSON object; `FisheyeCamera.from_woodscape` reads it, checks every key
#   and names the file and the key when one is wrong, and `to_woodscape` writes it back.
# - `syndist generate` writes WoodScape and KITTI layouts byte-for-byte reproducibly, with distance (or depth)
#   ground truth, poses and motion masks beside what the real datasets have.
# - `syndist.data` reads them and the real datasets, crops WoodScape's body-free boxes (each car's, by frame
#   id) together with the cameras, recovers the displacement from speed × time, leaves out pairs recorded
#   standing still when asked, and batches mixed intrinsics.
# - On KITTI it reads PNG or JPEG images, either camera by the split line's `l` or `r`, and the annotated
#   depth where `data_depth_annotated.zip` unpacks, at its own resolution too (`depth_gt_full`); a frame
#   without annotation has none, and `eigen_benchmark` is the 652 test frames that all have one.
#
# ## References
#
# - S. Yogamani et al. *WoodScape*, ICCV 2019; the OmniDet loader's crop boxes, github.com/valeoai/WoodScape.
# - A. Geiger, P. Lenz, C. Stiller, R. Urtasun. *Vision meets robotics: the KITTI dataset.* IJRR 2013.
# - J. Uhrig, N. Schneider, L. Schneider, U. Franke, T. Brox, A. Geiger. *Sparsity invariant CNNs*, 3DV 2017
#   (KITTI's annotated depth).
# - D. Eigen, C. Puhrsch, R. Fergus. *Depth map prediction from a single image using a multi-scale deep
#   network*, NeurIPS 2014 (the test split); C. Godard et al., *Digging into self-supervised monocular depth
#   estimation*, ICCV 2019 (monodepth2, its `eigen_benchmark` list), github.com/nianticlabs/monodepth2.
