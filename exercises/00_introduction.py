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

# Generated from exercises/solutions/00_introduction.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 00 · distance and depth
#
# A fisheye network predicts the **distance** $D = \lVert \mathbf{X} \rVert$ of the point seen along a ray
# that makes an angle $\theta$ with the optical axis. Write `depth_from_distance(distance, theta)`, which
# returns the pinhole **depth** $z$ of that point, for tensors of any shape (angles in radians).
#
# Then answer: for which angles is the depth zero or negative, although the distance is perfectly fine?
# Set `depth_breaks_down_from_degrees` to the smallest such angle in degrees.

# %%
import torch

from syndist.grading import check, compare


def depth_from_distance(distance: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Depth z (metres) of the point at ``distance`` (metres) along a ray at angle ``theta`` (rad)."""
    raise NotImplementedError  # your code here


raise NotImplementedError  # your code here

# %% [markdown]
# ## Check
#
# Run this cell. It builds points in 3D, measures their distance and angle itself, and compares your depth
# with their z coordinate.

# %%
generator = torch.Generator().manual_seed(0)
points = torch.randn(1000, 3, generator=generator) * 10
distance = points.norm(dim=1)
theta = torch.atan2(points[:, :2].norm(dim=1), points[:, 2])
compare("depth from distance", depth_from_distance(distance, theta), points[:, 2], atol=1e-4, rtol=1e-5)
# Unit rays every 0.01° from the optical axis to straight backwards: the first whose z is zero (to rounding) or less.
degrees = torch.arange(0, 18001, dtype=torch.float64) / 100
rays = torch.stack([torch.sin(torch.deg2rad(degrees)), torch.zeros_like(degrees), torch.cos(torch.deg2rad(degrees))])
first = float(degrees[(rays[2] <= 1e-12).nonzero()[0, 0]])
check(abs(depth_breaks_down_from_degrees - first) <= 0.01,
      f"depth_breaks_down_from_degrees = {depth_breaks_down_from_degrees}: the first angle (in degrees) at which "
      "the depth is no longer positive")
print("Well done: this is why a 190° fisheye network predicts distance, not depth.")
