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
# # 02 · A synthetic fisheye world with exact ground truth
#
# SynDistNet learns distance without distance labels. It predicts a distance map $\hat D_t$ for the target
# frame and a motion $T_{t\to t'}$ to a neighbouring frame, warps the neighbour into the target's view and
# compares (the paper's Eq. 2, with $t' \in \{t-1, t+1\}$):
#
# $$\tilde{\mathcal L}_r(I_t, \hat I_{t'\to t}) = \omega\,\frac{1 - \mathrm{SSIM}(I_t, \hat I_{t'\to t})}{2}
#   + (1-\omega)\,\big\lVert I_t - \hat I_{t'\to t}\big\rVert, \qquad \omega = 0.85 .$$
#
# That loss rests on the **photometric assumption**: a static point of the world has the same colour in both
# frames, so a perfect distance and a perfect motion give $\hat I_{t'\to t} = I_t$. It fails where things
# move. The paper says it plainly (Sec. 3.4): *"the assumed static world model for projections between
# image frames is violated by the appearance of dynamic objects"*, and a car driving at the ego speed is the
# worst case: it does not move in the image at all, so the loss is happiest with an *infinite* distance.
#
# To see both, the assumption holding and failing, we need fisheye video with the **true** distance of
# every pixel and the true motion between frames. The public WoodScape release has no distance ground truth,
# and the course downloads nothing. So the course renders its own world: seeded streets with WoodScape's ten
# semantic classes, textures fixed to the surfaces and a fixed sun (so the photometric assumption holds
# *exactly* wherever nothing moves), moving cars, pedestrians and cyclists, an ego vehicle with WoodScape's
# four fisheye cameras, and a ray caster that renders colour, distance, semantics and motion masks through
# any `syndist.camera` camera.
#
# This chapter uses that world for what the paper needs: **pairs of consecutive frames** with their true
# distance and pose, the **pose convention** $T_{t\to t-1}$, a **check** that the ground truth agrees with
# itself (warping frame $t-1$ into frame $t$ with the true distance and motion reproduces frame $t$ on every
# static pixel), and the **failure** on moving objects that chapter 07 repairs. How the world is built
# (textures and mip maps, ray–primitive intersections, culling, the drive, the agents, supersampling) is
# [appendix A](a_synthetic_world); how it is written to disk in WoodScape's and KITTI's layouts and read
# back by `syndist.data` is [appendix B](b_dataset_formats).
#
# Everything below marked `#| export` becomes `syndist.scenes` (the frame pairs), `syndist.woodscape`
# (WoodScape's classes and cameras) or `syndist.world.rig` (how a camera sits on the car), as each cell
# says.

# %%
#| default_exp scenes
#| export
"""Frame pairs of a procedural street world, with exact ground truth (chapters 02 and 07).

:func:`sample_pair` renders consecutive frames t−1, t (and t+1) of a seeded drive through any
:mod:`syndist.camera` camera: per pixel the colour, the range along the pixel-centre ray (distance for a
fisheye camera, depth for a pinhole one), the WoodScape semantic id and whether a moving object was hit, and
the poses between the frames (:class:`FramePair`). :func:`with_lead_vehicle` adds a car ahead of the ego
vehicle at its speed (chapter 07), and :func:`render_pair` renders such a world built by hand the same way.

The world and its ray caster are :mod:`syndist.world` (appendix A), WoodScape's classes and cameras
:mod:`syndist.woodscape`, the writers of the WoodScape and KITTI layouts :mod:`syndist.writers` (appendix B).

Conventions (the repository's ``CONTRIBUTING.md``): world frame z up, ground at z = 0; vehicle frame
ISO 8855 (x forward, y left, z up, origin on the ground under the rear axle); camera frames OpenCV's; a
range of 0 means "no value" (sky, or beyond ``max_range``).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import torch

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.world.city import CAR_COLOURS, Agents, StreetLayout, _add_car
from syndist.world.raycast import PrimitiveBuilder, Primitives
from syndist.world.renderer import View, World, render
from syndist.world.rig import FRAME_INTERVAL

# %%
#| export woodscape
"""WoodScape's facts, in one place: its ten semantic classes, its four cameras and the crop boxes that cut
the ego vehicle out of its images (chapter 02, appendix B).

The class table (names, ids, the dynamic classes, colours) is the one the renderer labels pixels with, the
readers check labels against and the dynamic-object masks use. The calibrations are the rig the synthetic
world renders through: FV WoodScape's real front camera, MVL, MVR and RV synthetic.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from syndist.camera import SYNTHETIC_MOUNTS, FisheyeCamera, mount_rotation, quaternion_from_rotation

CLASS_NAMES = ("void", "road", "lanemarks", "curb", "person", "rider", "vehicles", "bicycle", "motorcycle",
               "traffic_sign")
"""WoodScape's ten semantic classes, by id; buildings, sidewalks, poles and sky are void. The one table of
the classes: the dataset readers and the dynamic-object masks import it from here."""
NUM_CLASSES = len(CLASS_NAMES)
VOID, ROAD, LANEMARKS, CURB, PERSON, RIDER, VEHICLES, BICYCLE, MOTORCYCLE, TRAFFIC_SIGN = range(NUM_CLASSES)
DYNAMIC_CLASSES = (PERSON, RIDER, VEHICLES, BICYCLE, MOTORCYCLE)
"""The classes that can move: the set ``S_DC`` of the paper's Eq. 7 (chapter 07's dynamic-object mask)."""
CLASS_COLOURS = np.array([[0, 0, 0], [128, 64, 128], [255, 255, 255], [244, 35, 232], [220, 20, 60],
                          [255, 0, 0], [0, 0, 142], [119, 11, 32], [0, 0, 230], [220, 220, 0]], dtype=np.uint8)
"""RGB colours of the classes, by id (``NUM_CLASSES×3`` uint8), Cityscapes' where the classes match: the
book's figures colour segmentations with them, and ``syndist predict`` its predicted ones."""

# %%
#| hide
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.patches import Polygon, Rectangle

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.grading import check, compare
from syndist.world.city import StreetLayout  # appendix A
from syndist.world.raycast import BOX, trace
from syndist.world.renderer import View, World, render

torch.manual_seed(0)


# %% [markdown]
# ## The cameras
#
# WoodScape's car carries four fisheye cameras: front (FV, in the bumper), mirror left and right (MVL, MVR,
# looking sideways and down) and rear (RV). **FV is the real calibration** (WoodScape's `front.json`, the
# camera of chapter 01). WoodScape's other calibrations are not in this repository, so **MVL, MVR and RV are
# synthetic**: FV's polynomial perturbed by about 1 %, principal-point offsets of a few pixels, and the
# mounts of chapter 01's `SYNTHETIC_MOUNTS` (the one synthetic rig of the course). Any other camera works
# too: a camera built without an extrinsic is mounted like FV (fisheye) or like KITTI's camera 2 (pinhole).

# %%
#| export woodscape
def _calibration(name: str, k: Sequence[float], offset: Sequence[float], rotation: torch.Tensor | None,
                 quaternion: Sequence[float] | None, translation: Sequence[float]) -> dict:
    if quaternion is None:
        quaternion = quaternion_from_rotation(rotation).tolist()
    return {
        "extrinsic": {"quaternion": [float(q) for q in quaternion], "translation": [float(t) for t in translation]},
        "intrinsic": {"aspect_ratio": 1.0, "cx_offset": float(offset[0]), "cy_offset": float(offset[1]),
                      "height": 966.0, "k1": float(k[0]), "k2": float(k[1]), "k3": float(k[2]), "k4": float(k[3]),
                      "model": "radial_poly", "poly_order": 4, "width": 1280.0},
        "name": name,
    }


WOODSCAPE_CAMERAS = ("FV", "MVL", "MVR", "RV")
WOODSCAPE_CALIBRATIONS = {
    # FV: WoodScape's real front camera (WoodScape's scripts/calibration/front.json).
    "FV": _calibration("FV", (339.749, -31.988, 48.275, -7.201), (3.942, -3.093), None,
                       (0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926),
                       (3.7484, 0.0, 0.66017)),
    # MVL, MVR, RV: SYNTHETIC. Plausible lenses (FV's polynomial, perturbed) on the synthetic mounts of
    # syndist.camera.SYNTHETIC_MOUNTS (chapter 01): one rig for the whole course; not real values.
    "MVL": _calibration("MVL", (338.10, -29.47, 46.90, -6.95), (-2.13, 1.87),
                        mount_rotation(*SYNTHETIC_MOUNTS["MVL"][:2]), None, SYNTHETIC_MOUNTS["MVL"][2]),
    "MVR": _calibration("MVR", (341.20, -33.05, 49.62, -7.48), (1.55, -2.41),
                        mount_rotation(*SYNTHETIC_MOUNTS["MVR"][:2]), None, SYNTHETIC_MOUNTS["MVR"][2]),
    "RV": _calibration("RV", (337.35, -30.62, 47.11, -7.03), (-3.05, 2.66),
                       mount_rotation(*SYNTHETIC_MOUNTS["RV"][:2]), None, SYNTHETIC_MOUNTS["RV"][2]),
}
"""WoodScape calibration dicts (at 1280×966) of the four cameras, FV real, the others synthetic."""

def woodscape_camera(name: str, width: int = 1280, height: int = 966) -> FisheyeCamera:
    """One of :data:`WOODSCAPE_CAMERAS` as a :class:`FisheyeCamera` resized to ``width``×``height``."""
    if name not in WOODSCAPE_CALIBRATIONS:
        raise ValueError(f"name: expected one of {', '.join(WOODSCAPE_CAMERAS)}, got {name!r}")
    camera = FisheyeCamera.from_woodscape(WOODSCAPE_CALIBRATIONS[name])
    return camera if (width, height) == (1280, 966) else camera.resize(width, height)

# %% [markdown]
# The renderer mounts each camera on the ego vehicle by its extrinsic; a camera without one (the identity)
# sits where FV does, or where KITTI's camera 2 does for a pinhole lens. The cameras take a frame every
# 1/30 s:

# %%
#| export world.rig
"""How the synthetic ego vehicle carries its cameras (chapter 02): the mounts a camera is rendered with,
KITTI's camera 2 for the pinhole path, and the time between frames.
"""

from __future__ import annotations

import torch

from syndist.camera import PinholeCamera, mount_rotation, pose_from_quaternion
from syndist.woodscape import WOODSCAPE_CALIBRATIONS

FRAME_INTERVAL_US = 33_333
"""Time between frames in microseconds (30 Hz), as the vehicle JSON's integer timestamps write it."""
FRAME_INTERVAL = FRAME_INTERVAL_US * 1e-6

KITTI_P_RECT_02 = ((721.5377, 0.0, 609.5593, 44.85728), (0.0, 721.5377, 172.854, 0.2163791),
                   (0.0, 0.0, 1.0, 0.002745884))
"""KITTI's rectified camera 2 projection matrix (2011_09_26, 1242×375), for the pinhole path."""
KITTI_SIZE = (1242, 375)
KITTI_MOUNT = (1.7, 0.06, 1.65)
"""Camera 2 position in the ISO vehicle frame (metres, approximate), looking straight ahead."""


def _mount(calibration: dict) -> torch.Tensor:
    extrinsic = calibration["extrinsic"]
    return pose_from_quaternion(torch.tensor(extrinsic["quaternion"], dtype=torch.float64),
                                torch.tensor(extrinsic["translation"], dtype=torch.float64))


_DEFAULT_FISHEYE_MOUNT = _mount(WOODSCAPE_CALIBRATIONS["FV"])
_DEFAULT_PINHOLE_MOUNT = torch.eye(4, dtype=torch.float64)
_DEFAULT_PINHOLE_MOUNT[:3, :3] = mount_rotation(0.0, 0.0)
_DEFAULT_PINHOLE_MOUNT[:3, 3] = torch.tensor(KITTI_MOUNT, dtype=torch.float64)


def kitti_camera(width: int = 1242, height: int = 375) -> PinholeCamera:
    """KITTI's camera 2 (``KITTI_P_RECT_02``) resized to ``width``×``height``, mounted at ``KITTI_MOUNT``."""
    P = KITTI_P_RECT_02
    camera = PinholeCamera(P[0][0], P[1][1], P[0][2], P[1][2], *KITTI_SIZE, extrinsic=_DEFAULT_PINHOLE_MOUNT.float())
    return camera if (width, height) == KITTI_SIZE else camera.resize(width, height)


def vehicle_from_camera(camera) -> torch.Tensor:
    """The camera → vehicle transforms B×4×4 (float64) used to render ``camera``: its ``extrinsic``, except
    that an identity extrinsic (a camera built without one, which would sit on the ground looking at the
    sky) is replaced by WoodScape's FV mount for a fisheye camera and ``KITTI_MOUNT`` for a pinhole one."""
    extrinsic = camera.extrinsic.detach().to(torch.float64)
    default = _DEFAULT_PINHOLE_MOUNT if isinstance(camera, PinholeCamera) else _DEFAULT_FISHEYE_MOUNT
    identity = (extrinsic - torch.eye(4, dtype=torch.float64)).abs().amax(dim=(1, 2)) < 1e-9
    return torch.where(identity[:, None, None], default, extrinsic)

# %% [markdown]
# ## A street through four fisheye lenses
#
# Generate a world and render all four cameras at one instant (the batch mixes four sets of intrinsics and
# mounts, as a WoodScape batch does):

# %%
world = World.generate(seed=7, duration=4.0, speed_kmh=30.0, focus_time=2.0)
print(f"{len(world.static)} static primitives, {len(world.agents)} agents: {', '.join(world.agents.kind)}")
cameras = FisheyeCamera.cat([woodscape_camera(name, 320, 240) for name in WOODSCAPE_CAMERAS])
view = View.of(cameras)
start = time.perf_counter()
frame = render(world, view, 2.0)
print(f"four 320×240 cameras rendered in {time.perf_counter() - start:.2f} s")

# %%
#| echo: false
fig, axes = plt.subplots(2, 2, figsize=(11, 8.4))
for ax, name, image in zip(axes.flat, WOODSCAPE_CAMERAS, frame.image):
    ax.imshow(image.permute(1, 2, 0).numpy())
    ax.set_title(f"{name}{' (real calibration)' if name == 'FV' else ' (synthetic calibration)'}")
    ax.axis("off")
plt.tight_layout()
plt.show()

# %% [markdown]
# The ground truth that comes with each frame, laid over the image: the distance along every ray (colours
# up to 40 m; sky and the area outside the lens have none and show the bare image) and the WoodScape
# classes.

# %%
#| echo: false
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize

distance_scale = ScalarMappable(Normalize(0, 40), "turbo")
fig, axes = plt.subplots(2, 3, figsize=(14, 7.4), layout="constrained")
for row, b in enumerate((0, 1)):
    image = frame.image[b].permute(1, 2, 0).numpy()
    distance = frame.range_map[b, 0].numpy()
    coloured = distance_scale.to_rgba(distance)[..., :3]
    axes[row, 0].imshow(image)
    axes[row, 1].imshow(np.where((distance > 0)[..., None], 0.3 * image + 0.7 * coloured, image))
    axes[row, 2].imshow(0.4 * image + 0.6 * CLASS_COLOURS[frame.semantic[b].numpy()] / 255)
    for ax, title in zip(axes[row], ("image", "distance overlay", "class overlay")):
        ax.set_title(f"{WOODSCAPE_CAMERAS[b]}: {title}")
        ax.axis("off")
fig.colorbar(distance_scale, ax=axes[:, 1], shrink=0.7, label="distance along the ray (m)", location="bottom")
handles = [Rectangle((0, 0), 1, 1, fc=CLASS_COLOURS[i] / 255, ec="0.5") for i in range(NUM_CLASSES)]
axes[1, 2].legend(handles, CLASS_NAMES, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=5, fontsize=8)
plt.show()

# %% [markdown]
# ## The drive from above
#
# A bird's-eye view of the world around one drive: buildings, sidewalks, parked cars, the ego vehicle's
# path and the path of every agent over the same four seconds (an arrow per moving agent, in its direction
# of travel; standing pedestrians are dots). This drive turns: `World.generate(..., first_turn=10.0)`
# makes the route take its first crossing as a turn whose arc begins 10 m into the drive. It is the world
# that `sample_pair(..., seed=7, curve=True)` renders below (at 30 km/h the turn begins 1.2 s in).

# %%
#| echo: false
drive = World.generate(seed=7, duration=3.0, speed_kmh=30.0, focus_time=1.2, first_turn=10.0)
drive_times = np.arange(0.0, 4.0, FRAME_INTERVAL)
ego_x, ego_y, ego_psi = drive.route.pose(drive.arc_length(drive_times))
in_turn = drive.yaw_rate(drive_times) != 0
fig, ax = plt.subplots(figsize=(10, 9), layout="constrained")
static = drive.static
for i in range(len(static)):
    if static.kind[i] != BOX:
        continue
    cx, cy, _ = static.centre[i].tolist()
    hx, hy, hz = static.half[i].tolist()
    c, s = math.cos(float(static.yaw[i])), math.sin(float(static.yaw[i]))
    corners = [(cx + c * a - s * b, cy + s * a + c * b) for a, b in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    semantic = int(static.semantic[i, 0])
    colour = {CURB: "#b9b4ad", VEHICLES: "#0a2a6e", TRAFFIC_SIGN: "#d9a441"}.get(semantic, "#8d8d8d")
    ax.add_patch(Polygon(corners, closed=True, fc=colour, ec="none", alpha=0.35 if semantic == CURB else 0.9))
ax.plot(ego_x, ego_y, color="crimson", lw=3, label="ego vehicle (rear axle)")
ax.plot(np.where(in_turn, ego_x, np.nan), np.where(in_turn, ego_y, np.nan), color="orange", lw=5,
        label=f"ego in the turn (yaw rate {abs(float(drive.yaw_rate(drive_times[in_turn][0]))):.2f} rad/s)")
for k in range(0, len(drive_times), 30):  # the ego's footprint once a second
    c, s = math.cos(ego_psi[k]), math.sin(ego_psi[k])
    corners = [(ego_x[k] + c * a - s * b, ego_y[k] + s * a + c * b)
               for a, b in ((3.9, 1.0), (-1.0, 1.0), (-1.0, -1.0), (3.9, -1.0))]
    ax.add_patch(Polygon(corners, closed=True, fc="none", ec="crimson", lw=1.2))
for a in range(len(drive.agents)):
    path = (drive.agents.origin[a, :2][None]
            + drive.agents.velocity[a, :2][None] * torch.tensor(drive_times)[:, None]).numpy()
    if bool(drive.agents.velocity[a].norm() > 0):
        ax.plot(path[:, 0], path[:, 1], lw=1.5, color="tab:green")
        ax.annotate("", path[-1], path[-2] - 2 * (path[-1] - path[-2]), arrowprops=dict(arrowstyle="->", color="tab:green"),
                    annotation_clip=True)
        ax.text(*path[len(path) // 2], drive.agents.kind[a], fontsize=8, color="darkgreen", clip_on=True)
    else:
        ax.plot(*path[0], "ko", ms=4)
ax.plot([], [], color="tab:green", label="moving agents, 4 s each")
ax.plot([], [], "ko", ms=4, label="standing pedestrians")
ax.set_xlim(ego_x.min() - 50, ego_x.max() + 50)
ax.set_ylim(ego_y.min() - 50, ego_y.max() + 50)
ax.set_aspect("equal")
ax.set_xlabel("x (m, east)")
ax.set_ylabel("y (m, north)")
ax.set_title("Seed 7 from above: buildings (grey), sidewalks, parked cars (blue), 4 s of every trajectory")
ax.legend(loc="upper left", fontsize=9, framealpha=0.95)
plt.show()

# %% [markdown]
# ## Frame pairs, and a check that the ground truth agrees with itself
#
# Chapters 03 and 04 need pairs of consecutive frames with everything known. `sample_pair` renders one.
# The pose convention is the course's: $T_{t\to t-1}$ takes points in the current camera's frame into the
# previous camera's frame, $T_{t\to t-1} = (T^{w}_{c,t-1})^{-1}\,T^{w}_{c,t}$ with $T^w_c$ the camera's
# pose in the world.
#
# By default frame $t$ is a seeded instant 1 to 2.5 s into the drive, which is nearly always on a straight
# stretch: the pose is then a pure translation. Two options widen that. `curve=True` builds a world whose
# drive turns at its first crossing and picks an instant in the middle of the turn, so that frames
# $t-1$, $t$ (and $t+1$) all lie on the arc: the camera turns by the yaw rate times the frame interval,
# $\Delta\psi = v\,\kappa\,\Delta t$ (1.8° a frame in a 9 m left turn at 30 km/h), which is what a pose
# network has to find. `time=` picks the instant yourself. `with_next=True` renders frame $t+1$ too, for
# the losses over $t' \in \{t-1, t+1\}$ of chapter 04, with $T_{t\to t+1}$ in the same convention.

# %%
#| export
@dataclass(frozen=True)
class FramePair:
    """Two consecutive frames of a drive, t−1 (the source) and t (the target), with exact ground truth;
    optionally frame t+1 too (``sample_pair(..., with_next=True)``).

    Attributes:
        image, image_prev: B×3×H×W RGB in [0, 1], frames t and t−1.
        range_map, range_prev: B×1×H×W metres (distance for a fisheye camera, depth for a pinhole one),
            0 where there is no value (sky, outside the lens, beyond 200 m).
        semantic, semantic_prev: B×H×W int64 WoodScape classes.
        moving, moving_prev: B×H×W bool, pixels of moving objects.
        T_prev_from_current: B×4×4 pose T_t→t−1: points in camera t's frame → camera t−1's frame (metres).
        displacement: (B,) metres driven between the two frames (the integral of the speed).
        camera: the camera batch both frames were rendered with.
        time: the instant of frame t (seconds since the start of the drive).
        image_next, range_next, semantic_next, moving_next: frame t+1 (1/30 s after t), as above; None
            unless asked for.
        T_next_from_current: B×4×4 pose T_t→t+1 (points in camera t's frame → camera t+1's frame), or None.
        displacement_next: (B,) metres driven from frame t to frame t+1, or None.
        world: the :class:`World` the frames were rendered from (to render more frames of the drive).
    """

    image: torch.Tensor
    image_prev: torch.Tensor
    range_map: torch.Tensor
    range_prev: torch.Tensor
    semantic: torch.Tensor
    semantic_prev: torch.Tensor
    moving: torch.Tensor
    moving_prev: torch.Tensor
    T_prev_from_current: torch.Tensor
    displacement: torch.Tensor
    camera: FisheyeCamera | PinholeCamera
    time: float
    image_next: torch.Tensor | None = None
    range_next: torch.Tensor | None = None
    semantic_next: torch.Tensor | None = None
    moving_next: torch.Tensor | None = None
    T_next_from_current: torch.Tensor | None = None
    displacement_next: torch.Tensor | None = None
    world: World | None = field(default=None, repr=False, compare=False)


def relative_pose(world: World, camera, time: float, other: float) -> torch.Tensor:
    """B×4×4 float64 T_t→t' taking camera-frame points at ``time`` into the camera frame at ``other``
    (earlier for T_t→t−1, later for T_t→t+1): (T^w_c(other))⁻¹ · T^w_c(time)."""
    return torch.linalg.inv(world.world_from_camera(camera, other)) @ world.world_from_camera(camera, time)


_PAIR_DURATION = 3.0
"""Seconds of drive a :func:`sample_pair` world covers at least (its agents never collide with the ego
vehicle within them)."""


def _curve_instant(seed: int, speed: float, layout: StreetLayout) -> tuple[float, float]:
    """(first_turn metres, time of frame t) for ``sample_pair(curve=True)``: the turn's arc begins about a
    second into the drive, and frame t is a seeded frame with t−1 and t+1 on the arc as well.

    The shorter (right-turn) arc, π/2·R_right, bounds the window, so the instant is on the arc whichever
    way the world turns; the route is at constant speed, so s = v·t.
    """
    first_turn = float(np.clip(speed * 1.0, 10.0, 30.0))
    step = speed * FRAME_INTERVAL  # metres a frame
    arc = 0.5 * math.pi * min(layout.left_turn_radius, layout.right_turn_radius)
    first = math.ceil((first_turn + 1e-3) / step) + 1  # frame t−1 at or after the arc's start
    last = math.floor((first_turn + arc - 1e-3) / step) - 1  # frame t+1 before its end
    if last < first:
        raise ValueError(f"speed_kmh: expected at most {arc / (3 * FRAME_INTERVAL) * 3.6:.0f} for curve=True "
                         f"(three frames on a {arc:.1f} m arc), got {speed * 3.6:g}")
    centre, spread = 0.5 * (first + last), 0.25 * (last - first)  # the middle half of the possible frames
    frame = int(np.random.default_rng([seed, 3]).integers(round(centre - spread), round(centre + spread) + 1))
    return first_turn, frame * FRAME_INTERVAL


def sample_pair(camera, seed: int = 0, speed_kmh: float = 30.0, moving_objects: bool = True,
                supersample: int = 2, *, time: float | None = None, curve: bool = False,
                with_next: bool = False) -> FramePair:
    """A consecutive pair of frames of a seeded street, rendered through ``camera`` (any batch).

    The world is ``World.generate(seed, ...)``; by default frame t is at a seeded instant between 1 and
    2.5 s into the drive (nearly always a straight stretch: no rotation), frame t−1 one frame (1/30 s)
    earlier. A camera whose extrinsic is the identity is mounted like WoodScape's FV (fisheye) or KITTI's
    camera 2 (pinhole): see :func:`vehicle_from_camera`.

    Args:
        camera: a ``FisheyeCamera`` or ``PinholeCamera`` batch.
        seed: the world's seed; speed_kmh: the ego speed (constant); moving_objects: place moving agents.
        supersample: sub-pixel rays per pixel side for the colour.
        time: the instant of frame t (seconds, ≥ 1/30 so that frame t−1 is at ≥ 0), instead of the seeded
            one. Up to 2.5 s the streets are the default world's (its agents are placed around ``time``:
            ``time=pair.time`` renders the default pair again); later, the world covers the drive up to
            ``time`` + 0.5 s.
        curve: the drive turns at its first crossing, about a second into the drive (the world of
            ``World.generate(..., first_turn=...)``, its agents placed around the start of the turn: the
            same world for any ``time`` up to 2.5 s), and frame t (unless ``time`` says otherwise) is a
            seeded instant in the middle of the turn, with t−1 and t+1 on the arc too:
            T_prev_from_current then rotates by ``world.yaw_rate(time) · FRAME_INTERVAL`` about the
            vehicle's vertical axis.
        with_next: also render frame t+1 (``image_next``, ``range_next``, ``semantic_next``, ``moving_next``,
            ``T_next_from_current``, ``displacement_next``); otherwise those are None.

    Returns:
        A :class:`FramePair`, its ``world`` the world it was rendered from.

    Example:
        >>> pair = sample_pair(woodscape_camera("FV", 320, 240), seed=3)
        >>> pair.image.shape, pair.range_map.shape, pair.T_prev_from_current.shape
        (torch.Size([1, 3, 240, 320]), torch.Size([1, 1, 240, 320]), torch.Size([1, 4, 4]))
        >>> turning = sample_pair(woodscape_camera("FV", 320, 240), seed=3, curve=True, with_next=True)
        >>> abs(float(turning.world.yaw_rate(turning.time))) > 0.5, turning.image_next.shape  # rad/s
        (True, torch.Size([1, 3, 240, 320]))
    """
    if not speed_kmh > 0:
        raise ValueError(f"speed_kmh: expected > 0, got {speed_kmh}")
    speed = speed_kmh / 3.6
    first_turn = None
    if curve:
        first_turn, instant = _curve_instant(seed, speed, StreetLayout())
    else:
        instant = int(np.random.default_rng([seed, 2]).integers(30, 75)) * FRAME_INTERVAL
    if time is not None:
        if isinstance(time, bool) or not isinstance(time, numbers.Real) or not math.isfinite(time) \
                or time < FRAME_INTERVAL:
            raise ValueError(f"time: expected a number of seconds ≥ {FRAME_INTERVAL:.6f} (frame t−1 at ≥ 0), "
                             f"got {time!r}")
        instant = float(time)
    frame = round(instant / FRAME_INTERVAL)
    if abs(instant - frame * FRAME_INTERVAL) < 1e-9:  # on the frame grid: the neighbours exactly on it too
        instant, earlier, later = (k * FRAME_INTERVAL for k in (frame, frame - 1, frame + 1))
    else:
        earlier, later = instant - FRAME_INTERVAL, instant + FRAME_INTERVAL
    duration = max(_PAIR_DURATION, instant + 0.5)
    # agents are placed relative to straight driving only: in a curve world, around the start of the turn
    focus = instant if first_turn is None else first_turn / speed
    world = World.generate(seed, duration=duration, speed_kmh=speed_kmh, moving_objects=moving_objects,
                           focus_time=focus, first_turn=first_turn)
    view = View.of(camera, supersample)
    now, before = render(world, view, instant), render(world, view, earlier)
    B = view.camera.batch_size
    displacement = float(world.arc_length(instant) - world.arc_length(earlier))
    following = {}
    if with_next:
        after = render(world, view, later)
        following = dict(
            image_next=after.image, range_next=after.range_map, semantic_next=after.semantic,
            moving_next=after.moving,
            T_next_from_current=relative_pose(world, view.camera, instant, later).to(torch.float32),
            displacement_next=torch.full((B,), float(world.arc_length(later) - world.arc_length(instant))))
    return FramePair(
        image=now.image, image_prev=before.image, range_map=now.range_map, range_prev=before.range_map,
        semantic=now.semantic, semantic_prev=before.semantic, moving=now.moving, moving_prev=before.moving,
        T_prev_from_current=relative_pose(world, view.camera, instant, earlier).to(torch.float32),
        displacement=torch.full((B,), displacement), camera=view.camera, time=instant, world=world,
        **following,
    )

# %% [markdown]
# **The check.** If distance, pose and images are right, then for every static pixel of frame $t$ that
# frame $t-1$ also sees,
#
# $$\begin{aligned}
#   \mathbf X &= D_t(p)\,\mathbf r(p), & p' &= \pi\big(T_{t\to t-1}\mathbf X\big), \\
#   I_{t-1}(p') &\approx I_t(p), & D_{t-1}(p') &\approx \lVert T_{t\to t-1}\mathbf X\rVert .
# \end{aligned}$$
#
# We do it with the camera model alone (`unproject`, `project`; chapter 03 packages it as view synthesis).
# "Frame $t-1$ also sees it" is decided independently of the distance maps: a ray is cast from the
# previous camera towards the point, and the point is unoccluded when that ray hits it first. The same
# check runs on frame $t+1$ with $T_{t\to t+1}$.

# %%
def check_pair(pair: FramePair, source: str = "prev") -> dict[str, float]:
    """Warp frame t−1 (``source="prev"``) or t+1 (``"next"``) into frame t with the true distance and pose;
    errors on static, unoccluded pixels."""
    camera, world = pair.camera, pair.world
    B, H, W = camera.batch_size, camera.height, camera.width
    if source == "prev":
        image_s, range_s, T, when = pair.image_prev, pair.range_prev, pair.T_prev_from_current, pair.time - FRAME_INTERVAL
    else:
        image_s, range_s, T, when = pair.image_next, pair.range_next, pair.T_next_from_current, pair.time + FRAME_INTERVAL
    points = camera.rays().reshape(B, 3, -1) * pair.range_map.reshape(B, 1, -1)  # X = D(p)·r(p), B×3×N
    moved = T[:, :3, :3] @ points + T[:, :3, 3:]  # in the source camera's frame
    pixels, valid = camera.project(moved)
    in_image = (pixels[:, 0] >= 0) & (pixels[:, 0] <= W - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= H - 1)
    distance = moved.norm(dim=1) if camera.range_kind == "distance" else moved[:, 2]
    # unoccluded: a ray from the source camera towards the point hits it first
    pose = world.world_from_camera(camera, when).float()
    towards = pose[:, :3, :3] @ (moved / distance[:, None].clamp_min(1e-6))
    t_seen, _ = trace(world.primitives_at(when), pose[:, :3, 3], towards.reshape(B, 3, H, W))
    unoccluded = (t_seen.reshape(B, -1) - distance).abs() < 1e-3 * distance + 1e-3
    has_range = pair.range_map.reshape(B, -1) > 0
    static = ~pair.moving.reshape(B, -1) & has_range
    judged = static & valid & in_image & unoccluded
    grid = torch.stack([2 * pixels[:, 0] / (W - 1) - 1, 2 * pixels[:, 1] / (H - 1) - 1], -1).reshape(B, H, W, 2)
    warped = F.grid_sample(image_s, grid, align_corners=True)
    colour_error = (warped - pair.image).abs().mean(1).reshape(B, -1)
    seen_distance = F.grid_sample(range_s, grid, mode="nearest", align_corners=True).reshape(B, -1)
    on_surface = judged & ((seen_distance - distance).abs() < 0.05 * distance)  # away from depth edges
    blended = F.grid_sample(range_s, grid, align_corners=True).reshape(B, -1)  # bilinear there
    relative = (blended - distance).abs() / distance
    consistent = (colour_error < 0.05) & (relative < 0.01)  # this pixel's warp is right in colour and distance
    seen = valid & in_image & unoccluded
    moving = pair.moving.reshape(B, -1) & seen
    return {"judged": judged.float().mean().item(), "colour": colour_error[judged].mean().item(),
            "consistent static": consistent[judged].float().mean().item(),
            "consistent moving": consistent[moving].float().mean().item(),
            "distance": relative[on_surface].mean().item(),
            "edge share": 1 - on_surface.sum().item() / judged.sum().item(),
            "moving colour": colour_error[moving].mean().item(),
            "warped": warped, "error": (warped - pair.image).abs().mean(1),
            "in view": (valid & in_image & has_range).reshape(B, H, W)}


four = FisheyeCamera.cat([woodscape_camera(name, 256, 192) for name in WOODSCAPE_CAMERAS])
pair = sample_pair(four, seed=7)
result = check_pair(pair)
print(f"judged {result['judged']:.0%} of the pixels (static, unoccluded, in view)")
print(f"mean colour error {result['colour']:.4f}; mean relative distance error {result['distance']:.2e} "
      f"(pixels at depth edges, {result['edge share']:.1%}, left out: interpolation across them is meaningless)")
print(f"displacement {pair.displacement[0]:.4f} m = |translation of the FV pose| "
      f"{pair.T_prev_from_current[0, :3, 3].norm():.4f} m")
check(result["judged"] > 0.6, "more than 60 % of the pixels are judged")
check(result["colour"] < 0.03, "mean colour error below 0.03")
check(result["distance"] < 0.01, "mean relative distance error below 1 %")

# %% [markdown]
# **In a turn.** The same check on a pair in the middle of seed 7's turn, towards frame $t-1$ and frame
# $t+1$. The rotation of $T_{t\to t-1}$, read off its matrix ($\cos\Delta\psi = (\operatorname{tr}R - 1)/2$),
# is the yaw rate times the frame interval, about the car's vertical axis; on an arc at constant speed the
# motion to $t+1$ is the inverse of the motion to $t-1$, $T_{t\to t+1}\,T_{t\to t-1} = I$.

# %%
fv = woodscape_camera("FV", 256, 192)
turning = sample_pair(fv, seed=7, curve=True, with_next=True)
R = turning.T_prev_from_current[0, :3, :3].double()
angle = float(torch.acos(((R.trace() - 1) / 2).clamp(-1, 1)))
axis = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
up = turning.camera.extrinsic[0, 2, :3].double()  # the vehicle's z axis in camera coordinates
yaw_step = float(turning.world.yaw_rate(turning.time)) * FRAME_INTERVAL
print(f"t = {turning.time:.3f} s; rotation {math.degrees(angle):.3f}° about the vertical (axis · up = "
      f"{float(axis @ up):+.4f}); yaw rate × Δt = {math.degrees(yaw_step):+.3f}°")
closure = (turning.T_next_from_current @ turning.T_prev_from_current)[0] - torch.eye(4)
for source in ("prev", "next"):
    checked = check_pair(turning, source)
    print(f"frame t{'−' if source == 'prev' else '+'}1 → t: judged {checked['judged']:.0%}, mean colour error "
          f"{checked['colour']:.4f}, mean relative distance error {checked['distance']:.2e}")
    check(checked["judged"] > 0.6 and checked["colour"] < 0.03 and checked["distance"] < 0.01,
          f"frame t{'−' if source == 'prev' else '+'}1 warps onto frame t")
check(abs(angle - abs(yaw_step)) < 1e-5 and angle > math.radians(1.5), "the rotation is the yaw rate × Δt")
compare("rotation axis · vehicle up", float(axis @ up), math.copysign(1.0, yaw_step), atol=1e-4, rtol=0)
compare("T_t→t+1 · T_t→t−1 − I", closure, torch.zeros(4, 4), atol=1e-5, rtol=0)

# %% [markdown]
# Where the check fails is the point of chapter 07: on a moving object the warp with the ego motion alone
# puts the previous frame's colour, and distance, in the wrong place. How wrong depends on the object: a
# car driving ahead at the ego speed barely moves in the image, and a uniformly painted one hides even
# that, which is exactly why it fools the photometric loss into an infinite distance. The error map below
# is $|I_t - I_{t-1}(p')|$ with the moving objects outlined:

# %%
#| echo: false
cam = int(pair.moving.reshape(4, -1).sum(1).argmax())  # the camera that sees the most moving pixels
error_map = np.where(result["in view"][cam].numpy(), result["error"][cam].numpy(), np.nan)
fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
axes[0].imshow(pair.image[cam].permute(1, 2, 0).numpy())
axes[0].set_title(f"{WOODSCAPE_CAMERAS[cam]}: frame t")
axes[1].imshow(result["warped"][cam].permute(1, 2, 0).numpy())
axes[1].set_title("frame t−1 warped (true distance, ego motion)")
shown = axes[2].imshow(error_map, cmap="inferno", vmin=0, vmax=0.15)
axes[2].contour(pair.moving[cam].numpy(), levels=[0.5], colors="cyan", linewidths=1.0)
axes[2].set_title("|difference| (sky blank); moving objects outlined")
for ax in axes:
    ax.axis("off")
fig.colorbar(shown, ax=axes[2], shrink=0.8)
plt.show()

# %%
print(f"{int(pair.moving.sum())} moving pixels. Warp right in colour (< 0.05) and distance (< 1 %): "
      f"{result['consistent static']:.1%} of the static pixels, {result['consistent moving']:.1%} of the moving ones")
check(pair.moving.any() and result["consistent static"] > 0.95, "the warp is right on 95 % of the static pixels")
check(result["consistent moving"] < 0.5, "and wrong on most moving ones: the photometric assumption fails there")

# %% [markdown]
# ## On disk
#
# `syndist generate` writes such drives in **WoodScape's layout** (images, previous images, semantic labels,
# calibration and vehicle files, plus what the public release lacks: `distance_gt/`, `pose_gt/` and motion
# masks) or in **KITTI raw**'s, and `syndist.data` reads the real datasets and these alike, cropping
# WoodScape's images and cameras together as chapter 01 explains. The layouts, the writers and the readers
# are [appendix B](b_dataset_formats); the command is
#
# ```bash
# syndist generate --out data/synthetic --layout woodscape --sequences 2 --frames 8
# ```

# %% [markdown]
# ## Summary
#
# - The photometric assumption holds when colour belongs to the surface: textures in world (or object)
#   coordinates, Lambertian shading, a fixed sun. On static, unoccluded pixels the warped previous frame
#   matches the current one to a few thousandths, towards frame $t-1$ and $t+1$, on straights and in turns;
#   on moving objects it does not, which is chapter 07's problem.
# - `sample_pair` renders a pair with everything known: images, distance (fisheye) or depth (pinhole),
#   semantics, motion masks and $T_{t\to t-1}$, which takes points from camera $t$'s frame into camera
#   $t-1$'s; `curve=True` gives pairs in a turn, `with_next=True` adds frame $t+1$ with $T_{t\to t+1}$.
# - The rig is WoodScape's: the real FV camera and three synthetic ones on the mounts of chapter 01.
# - How the world is built: [appendix A](a_synthetic_world). How it is written and read:
#   [appendix B](b_dataset_formats).
#
# ## References
#
# - V. Ravi Kumar et al. *SynDistNet*, WACV 2021 (Eq. 2; Sec. 3.4 on dynamic objects).
# - S. Yogamani et al. *WoodScape*, ICCV 2019.
# - A. Geiger, P. Lenz, C. Stiller, R. Urtasun. *Vision meets robotics: the KITTI dataset.* IJRR 2013.
#
# ## Exercise
#
# `exercises/02_synthetic_world.py`: write the ray–sphere intersection in the same branch-free style and
# check it against ray marching (the ray casting of [appendix A](a_synthetic_world)); then recover a sample's
# displacement from its two vehicle files and compare it with the ground-truth pose.
