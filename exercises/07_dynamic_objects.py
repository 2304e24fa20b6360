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

# Generated from exercises/solutions/07_dynamic_objects.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 07 · the dynamic-object mask and the IoU of moving objects
#
# **Part 1.** Write `semantic_mask(target, warped)`, SynDistNet's Eq. 7 for one warped source frame:
# $\mu_{ij} = 1$ where neither the target label $M_{t,ij}$ nor the warped source label $M_{t'\to t,ij}$ is a dynamic
# class (WoodScape's 4 person, 5 rider, 6 vehicles, 7 bicycle, 8 motorcycle), 0 elsewhere.
#
# **Part 2.** Write `dynamic_iou(target, warped)`: per image, the intersection over union of the dynamic
# pixels of the target and of the warped source, $|A \cap B| / |A \cup B|$, and NaN for an image where neither has
# a dynamic pixel.
#
# Shapes: `target` and `warped` are B×H×W int64 labels; return a B×1×H×W bool mask and a (B,) float tensor.
# Use torch only (not `syndist.masking`): while the check runs your functions, the package's `dynamic_mask`
# and `moving_iou` refuse to be called.

# %%
import math

import torch

from syndist.grading import check, compare, forbid

DYNAMIC = (4, 5, 6, 7, 8)


def semantic_mask(target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """Eq. 7 for one warped source: B×1×H×W bool, true where neither label is dynamic."""
    raise NotImplementedError  # your code here


def dynamic_iou(target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """(B,) IoU of the dynamic pixels of ``target`` and ``warped``; NaN where neither has any."""
    raise NotImplementedError  # your code here


# %% [markdown]
# ## Check
#
# Run this cell: random labels, with a car and a pedestrian painted in, compared with a count pixel by pixel.

# %%
generator = torch.Generator().manual_seed(7)
B, H, W = 4, 12, 16
target = torch.randint(0, 4, (B, H, W), generator=generator)  # road, lanemarks, curb, void: nothing dynamic
warped = torch.randint(0, 4, (B, H, W), generator=generator)
target[0, 2:6, 3:9] = 6  # a car ...
warped[0, 3:7, 5:11] = 6  # ... that moved
target[1, 5:9, 1:3] = 4  # a pedestrian who stood still
warped[1, 5:9, 1:3] = 4
warped[2, 0:2, 0:5] = 7  # a bicycle only the warped frame shows; image 3 has no dynamic pixel at all
noise = torch.rand(B, H, W, generator=generator) < 0.05  # other classes, dynamic or not, here and there
noise[3] = False  # image 3 keeps no dynamic pixel
target = torch.where(noise, torch.randint(4, 10, (B, H, W), generator=generator), target)

expected_mask = torch.ones(B, 1, H, W, dtype=torch.bool)
expected_iou = []
for b in range(B):
    inside = union = 0
    for i in range(H):
        for j in range(W):
            a, s = int(target[b, i, j]) in DYNAMIC, int(warped[b, i, j]) in DYNAMIC
            expected_mask[b, 0, i, j] = not (a or s)
            inside += a and s
            union += a or s
    expected_iou.append(inside / union if union else math.nan)

with forbid("syndist.masking.dynamic_mask", "syndist.masking.moving_iou"):  # refused while your functions run
    mask, iou = semantic_mask(target, warped), dynamic_iou(target, warped)
check(mask.shape == (B, 1, H, W) and mask.dtype == torch.bool, "the mask is a B×1×H×W bool tensor")
compare("mask (Eq. 7)", mask, expected_mask, atol=0, rtol=0)
check(iou.shape == (B,), "one IoU per image")
compare("IoU of dynamic pixels", iou, torch.tensor(expected_iou, dtype=torch.float64), atol=1e-6, rtol=0)
