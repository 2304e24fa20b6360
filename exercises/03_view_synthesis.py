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

# Generated from exercises/solutions/03_view_synthesis.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 03 · a pinhole warp from scratch, and which way the pose points
#
# **Part 1.** Write `pinhole_warp(source, depth, T, K)`, the view synthesis of chapter 03 for a pinhole
# camera given by its matrix $K$, without `syndist.geometry`:
#
# 1. back-project every target pixel $p = (u, v)$ (pixel centres at integers, $(0,0)$ top-left) with its
#    depth: $\mathbf{X} = z\,K^{-1}(u, v, 1)^\top$;
# 2. move it into the source camera: $\mathbf{X}' = R\mathbf{X} + \mathbf{t}$ with $T = [R\;\mathbf{t}]$;
# 3. project: $(u', v') = (K\mathbf{X}')_{1,2} / (K\mathbf{X}')_3$;
# 4. normalise for `grid_sample` with `align_corners=True`: $x = 2u'/(W-1) - 1$, $y = 2v'/(H-1) - 1$;
# 5. sample the source bilinearly (`padding_mode="border"`).
#
# Shapes: `source` B×C×H×W, `depth` B×1×H×W (metres), `T` B×4×4 ($T_{t\to s}$), `K` B×3×3; return
# B×C×H×W.
#
# **Part 2.** A pose network sees the frames in temporal order and predicts the motion from the earlier
# camera to the later one, $T_{\text{earlier}\to\text{later}}$, as a 6-vector. Write
# `pose_for_previous_frame(axis_angle, translation)`: from the network's output for the pair
# $(I_{t-1}, I_t)$, the pose that `view_synthesis` needs to reconstruct $I_t$ from $I_{t-1}$. You may use
# `pose_from_axis_angle` and `invert_pose`.
#
# While the check runs your functions, the rest of `syndist.geometry` (`view_synthesis`, `reproject`,
# `pose_to_neighbour`, …) and the package cameras' `project` and `unproject` refuse to be called.

# %%
import math

import torch
import torch.nn.functional as F

from syndist.geometry import invert_pose, pose_from_axis_angle
from syndist.grading import check, compare, forbid


def pinhole_warp(source: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``source`` (B×C×H×W) sampled where each target pixel of ``depth`` (B×1×H×W) lands under ``T_t→s``."""
    B, C, H, W = source.shape
    raise NotImplementedError  # your code here


def pose_for_previous_frame(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``T_t→t−1`` (B×4×4) from the pose network's ``(ω, t)`` (B×3 each) for the ordered pair (I_{t−1}, I_t)."""
    raise NotImplementedError  # your code here


# %% [markdown]
# ## Check
#
# Run this cell. Part 1 warps random images over random depths with random small motions through a batch
# of two different cameras, and compares with the five steps above done pixel by pixel in plain Python
# (bilinear interpolation written out, coordinates clamped to the image as `padding_mode="border"` does).
# Part 2 turns the car while it drives, and compares your pose with the inverse of a rigid motion written
# out by hand, $[R\;\mathbf t]^{-1} = [R^\top\; -R^\top \mathbf t]$, with $R$ from Rodrigues' formula.

# %%
def rodrigues(axis_angle: list[float]) -> torch.Tensor:
    """R = I + sin φ [k]× + (1 − cos φ) [k]×², for the rotation of φ = |ω| about k = ω/|ω| (float64)."""
    angle = math.sqrt(sum(w * w for w in axis_angle))
    kx, ky, kz = (w / angle for w in axis_angle)
    cross = torch.tensor([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def pose(axis_angle: list[float], translation: list[float]) -> torch.Tensor:
    """The 4×4 matrix [R t; 0 1] (float64)."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = rodrigues(axis_angle), torch.tensor(translation, dtype=torch.float64)
    return T


def bilinear_border(image: list, u: float, v: float) -> list[float]:
    """``image`` (C lists of H rows of W numbers) at (u, v), the coordinates first clamped into the image."""
    H, W = len(image[0]), len(image[0][0])
    u, v = min(max(u, 0.0), W - 1.0), min(max(v, 0.0), H - 1.0)
    u0, v0 = min(int(u), W - 2), min(int(v), H - 2)
    a, b = u - u0, v - v0
    return [(1 - a) * (1 - b) * ch[v0][u0] + a * (1 - b) * ch[v0][u0 + 1] + (1 - a) * b * ch[v0 + 1][u0]
            + a * b * ch[v0 + 1][u0 + 1] for ch in image]


generator = torch.Generator().manual_seed(0)
B, H, W = 2, 24, 32
K = torch.tensor([[[25.0, 0.0, 15.5], [0.0, 25.0, 11.5], [0.0, 0.0, 1.0]],
                  [[30.0, 0.0, 15.0], [0.0, 29.0, 12.5], [0.0, 0.0, 1.0]]])
source = torch.rand(B, 3, H, W, generator=generator)
depth = 2.0 + 8.0 * torch.rand(B, 1, H, W, generator=generator)
motions = [(0.05 * torch.randn(3, generator=generator)).tolist() for _ in range(B)]
shifts = [(0.3 * torch.randn(3, generator=generator)).tolist() for _ in range(B)]
T = torch.stack([pose(w, t) for w, t in zip(motions, shifts)]).float()
expected = torch.empty(B, 3, H, W)
outside = 0
for b in range(B):
    (fx, _, cx), (_, fy, cy), _ = K[b].tolist()
    R, t = T[b, :3, :3].tolist(), T[b, :3, 3].tolist()
    image = source[b].tolist()
    for v in range(H):
        for u in range(W):
            z = float(depth[b, 0, v, u])
            X = [z * (u - cx) / fx, z * (v - cy) / fy, z]
            Xs = [sum(R[r][c] * X[c] for c in range(3)) + t[r] for r in range(3)]
            us, vs = fx * Xs[0] / Xs[2] + cx, fy * Xs[1] / Xs[2] + cy
            outside += not (0 <= us <= W - 1 and 0 <= vs <= H - 1)
            expected[b, :, v, u] = torch.tensor(bilinear_border(image, us, vs))
no_shortcuts = forbid(*(f"syndist.geometry.{name}" for name in (
    "back_project", "reproject", "pixels_to_grid", "view_synthesis", "transform_points", "pose_to_neighbour",
    "range_in_camera", "visible_in_source")), "syndist.camera.PinholeCamera.project",
    "syndist.camera.PinholeCamera.unproject", "syndist.camera.FisheyeCamera.project",
    "syndist.camera.FisheyeCamera.unproject")  # refused while your functions run
with no_shortcuts:
    got = pinhole_warp(source, depth, T, K)
check(got.shape == source.shape, f"pinhole_warp returns B×C×H×W, {tuple(source.shape)}")
check(outside > 20, f"{outside} target pixels land outside the source image: the border is checked too")
compare("pinhole_warp, pixel by pixel", got, expected, atol=1e-4, rtol=0)

# The car turns (0.1 rad about the camera's y axis) while it drives about 1 m forward, and a second pair moves
# every way at once: the network outputs T_{t−1→t} for each.
network_axis_angle = torch.tensor([[0.0, -0.1, 0.0], [0.2, -0.3, 0.1]])
network_translation = torch.tensor([[0.05, 0.0, -1.0], [0.4, -0.2, -0.9]])
expected_pose = torch.empty(2, 4, 4, dtype=torch.float64)
for b in range(2):
    T_earlier_to_later = pose(network_axis_angle[b].tolist(), network_translation[b].tolist())
    R, t = T_earlier_to_later[:3, :3], T_earlier_to_later[:3, 3]
    expected_pose[b] = torch.eye(4, dtype=torch.float64)
    expected_pose[b, :3, :3], expected_pose[b, :3, 3] = R.T, -R.T @ t
with no_shortcuts:
    pose_previous = pose_for_previous_frame(network_axis_angle, network_translation)
compare("T_t→t−1", pose_previous, expected_pose, atol=1e-6, rtol=0)
print("Well done: this is the warp that chapter 04's loss trains through.")
