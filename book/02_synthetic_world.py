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
# To study any of this we need three things no downloadable dataset gives us here: fisheye video, the
# **true** distance of every pixel, and the true motion. The public WoodScape release has no distance
# ground truth, and nothing can be downloaded on this machine anyway. So this chapter builds a world:
#
# - procedural streets from a seed, with WoodScape's ten semantic classes;
# - textures defined **in world coordinates** (asphalt grain, bricks, paint), shaded by a fixed sun, so the
#   photometric assumption holds *exactly* wherever nothing moves, and moving objects carry their texture;
# - an ego vehicle driving straight stretches and turns at 30 Hz, with WoodScape's four fisheye cameras;
# - a vectorised ray caster in torch that renders colour, distance, semantics and motion masks through any
#   `syndist.camera` camera, fisheye or pinhole;
# - writers for the WoodScape and KITTI layouts, and readers (`syndist.data`) for the real datasets too.
#
# Every later chapter, the tests and the README's training job run on this world; this chapter's check
# cell verifies that its ground truth agrees with itself to within a few thousandths.
#
# ## The module
#
# Everything below marked `#| export` becomes `syndist.scenes`; the readers at the end become
# `syndist.data`.

# %%
#| default_exp scenes
#| export
"""A procedural street world, ray-cast through any :mod:`syndist.camera` camera (chapter 02).

The world is a seeded grid of streets: asphalt with lane paint, raised sidewalks whose edges are curbs,
building facades, lamp posts and traffic signs, parked cars, and moving cars, pedestrians, cyclists and
motorcyclists. Every surface has an albedo defined in its own (world or object) coordinates, shaded by a
Lambertian model with a fixed sun, so a static point looks the same from every frame: the photometric
assumption of view synthesis holds exactly where nothing moves. The ego vehicle drives a route of straight
stretches and quarter-circle turns at ~30 Hz with four WoodScape-like fisheye cameras.

Rendering is vectorised ray casting in torch: per pixel the colour (mip-mapped textures, and the mean of
``s×s`` sub-pixel rays wherever the pixel straddles two surfaces), the range along the pixel-centre ray
(distance for a fisheye camera, depth for a pinhole one: the ray parameter along ``camera.rays()``), the
WoodScape semantic id and whether a moving object was hit.

Conventions (``shared/DESIGN.md``): world frame z up, ground at z = 0; vehicle frame ISO 8855 (x forward,
y left, z up, origin on the ground under the rear axle); camera frames OpenCV's; a range of 0 means "no
value" (sky, or beyond ``max_range``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from syndist.camera import (
    SYNTHETIC_MOUNTS,
    FisheyeCamera,
    PinholeCamera,
    mount_rotation,
    pose_from_quaternion,
    quaternion_from_rotation,
)

CLASS_NAMES = ("void", "road", "lanemarks", "curb", "person", "rider", "vehicles", "bicycle", "motorcycle",
               "traffic_sign")
"""WoodScape's ten semantic classes, by id; buildings, sidewalks, poles and sky are void."""
VOID, ROAD, LANEMARKS, CURB, PERSON, RIDER, VEHICLES, BICYCLE, MOTORCYCLE, TRAFFIC_SIGN = range(10)
DYNAMIC_CLASSES = (PERSON, RIDER, VEHICLES, BICYCLE, MOTORCYCLE)
FRAME_INTERVAL_US = 33_333
"""Time between frames in microseconds (30 Hz), as the vehicle JSON's integer timestamps write it."""
FRAME_INTERVAL = FRAME_INTERVAL_US * 1e-6

# %%
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.patches import Polygon, Rectangle

from syndist.camera import FisheyeCamera, PinholeCamera

torch.manual_seed(0)

# %% [markdown]
# ## 1 · The street, in numbers
#
# A street is a centre line with one lane each way (traffic on the right), a parking strip on each side,
# a 12 cm curb and a raised sidewalk up to the facades. Streets form an irregular grid (blocks of 55 to
# 95 m); every number lives in one frozen dataclass, so a world is a pure function of its seed and its
# layout.

# %%
#| export
@dataclass(frozen=True)
class StreetLayout:
    """Dimensions of the street grid (metres). Traffic drives on the right.

    Across a street, from its centre line: one lane each way (``lane_width``), a parking strip
    (``parking_width``), the curb, then a raised sidewalk (``sidewalk_width``) up to the facades.
    """

    lane_width: float = 3.25
    parking_width: float = 2.0
    sidewalk_width: float = 3.0
    curb_height: float = 0.12
    curb_stone_width: float = 0.25
    block_size: tuple[float, float] = (55.0, 95.0)
    building_depth: float = 12.0
    building_height: tuple[float, float] = (6.0, 24.0)
    building_width: tuple[float, float] = (9.0, 26.0)
    margin: float = 150.0
    right_turn_radius: float = 7.0
    left_turn_radius: float = 9.0

    @property
    def road_half_width(self) -> float:
        """Distance from a street's centre line to its curb."""
        return self.lane_width + self.parking_width

    @property
    def facade_offset(self) -> float:
        """Distance from a street's centre line to the facades."""
        return self.road_half_width + self.sidewalk_width

# %% [markdown]
# ## 2 · Appearance that does not depend on the viewer
#
# A colour that belongs to the *surface* (a texture in the surface's own coordinates), lit by a light that
# does not move, is what makes the photometric assumption hold. We use the Lambertian model with a fixed
# sun direction $\mathbf s$ and a share $a$ of ambient sky light:
#
# $$I(p) = \rho\big(u(p), v(p)\big)\;\big(a + (1-a)\max(0, \mathbf n\cdot\mathbf s)\big),$$
#
# where $\rho$ is the albedo texture at the surface coordinates $(u, v)$ of the point seen through pixel
# $p$ and $\mathbf n$ its normal. No term depends on the camera, so two cameras at different places see the
# same colour at the same point (no specular highlights, no cast shadows: those are view- or
# scene-dependent refinements this course does not need).
#
# The textures need **real high-frequency content**: self-supervised distance learns from how texture
# moves between frames, and a smooth colour gives it nothing to hold on to. Each material is a tileable
# texture, generated from band-limited noise (white noise low-passed in the Fourier domain, so it wraps
# around for free) plus patterns: bricks with mortar, paving joints, windows, lane paint wear.

# %%
#| export
MATERIALS = ("asphalt", "paint", "paving", "curb", "brick", "plaster", "office", "roof", "car_paint", "glass",
             "rubber", "fabric", "skin", "metal", "sign", "clouds")
"""Material names; a material's id is its index. Each is a tileable albedo texture (RGB in [0, 1])."""
(ASPHALT, PAINT, PAVING, CURB_STONE, BRICK, PLASTER, OFFICE, ROOF, CAR_PAINT, GLASS, RUBBER, FABRIC, SKIN,
 METAL, SIGN, CLOUDS) = range(len(MATERIALS))
TINTED = (BRICK, PLASTER, OFFICE, CAR_PAINT, FABRIC, METAL)
"""Materials whose albedo a primitive's tint multiplies (paint colour, clothes, facade colour)."""
TILE_METRES = (4.0, 2.0, 2.0, 1.0, 3.0, 3.0, 3.0, 6.0, 2.0, 2.0, 1.0, 0.5, 0.5, 1.0, 0.6, 2000.0)
"""How many metres one repetition of each material's texture covers (the sign: one plate)."""


def _periodic_noise(rng: np.random.Generator, size: int, wavelength: float, anisotropy: float = 1.0) -> np.ndarray:
    """Tileable Gaussian noise, size×size, unit standard deviation, features about ``wavelength`` texels.

    White noise low-passed in the Fourier domain by exp(−|f|²/(2σ²)), σ = 1/wavelength: the FFT makes it
    periodic for free. ``anisotropy`` > 1 stretches the features along the first (u) axis.
    """
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fv, fu = np.meshgrid(f, f * anisotropy, indexing="ij")
    sigma = 1.0 / wavelength
    noise = np.fft.ifft2(np.fft.fft2(white) * np.exp(-(fu**2 + fv**2) / (2 * sigma**2))).real
    return noise / (noise.std() + 1e-12)


def _fractal(rng: np.random.Generator, size: int, wavelengths: Sequence[float], gain: float = 0.6) -> np.ndarray:
    """Sum of :func:`_periodic_noise` octaves with amplitudes gain⁰, gain¹, … (unit std overall)."""
    total = sum(gain**i * _periodic_noise(rng, size, w) for i, w in enumerate(wavelengths))
    return total / total.std()


def _window(u: np.ndarray, v: np.ndarray, box: tuple[float, float, float, float], frame: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Masks (frame, glass) of a window ``box`` = (u0, u1, v0, v1) metres with a ``frame``-wide border."""
    u0, u1, v0, v1 = box
    outer = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
    inner = (u >= u0 + frame) & (u < u1 - frame) & (v >= v0 + frame) & (v < v1 - frame)
    mullion = np.abs(u - 0.5 * (u0 + u1)) < 0.5 * frame
    glass = inner & ~mullion
    return outer & ~glass, glass


def material_albedo(material: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """The albedo texture of one material, size×size×3 float32 in [0, 1], row index = v (up), column = u.

    Texel (i, j) covers v ∈ [i, i+1)·tile/size, u ∈ [j, j+1)·tile/size metres (``TILE_METRES``).
    """
    tile = TILE_METRES[material]
    coords = (np.arange(size) + 0.5) / size * tile
    v, u = np.meshgrid(coords, coords, indexing="ij")
    grey = np.ones((size, size))

    def rgb(base, modulation):
        return np.asarray(base)[None, None, :] * modulation[..., None]

    if material == ASPHALT:  # aggregate stones in bitumen: speckle at 1–5 cm, wear at 10–50 cm, tar patches
        speckle = _periodic_noise(rng, size, 0.8)
        stones = np.clip(speckle - 1.2, 0, None) * 0.35 - np.clip(-speckle - 1.4, 0, None) * 0.25
        grain = 1 + 0.14 * _fractal(rng, size, (40, 14, 5, 2)) + 0.08 * np.clip(speckle, -2.5, 2.5) + stones
        patches = _periodic_noise(rng, size, 28) > 1.3
        out = rgb((0.31, 0.31, 0.32), grain * np.where(patches, 0.78, 1.0))
    elif material == PAINT:
        wear = _fractal(rng, size, (20, 4))
        out = rgb((0.86, 0.86, 0.82), 1 + 0.05 * wear - 0.25 * (wear > 1.6))
    elif material == PAVING:
        paver = 0.5  # metres
        iu, iv = np.floor(u / paver).astype(int), np.floor(v / paver).astype(int)
        tone = rng.uniform(0.85, 1.15, (int(tile / paver),) * 2)[iv % int(tile / paver), iu % int(tile / paver)]
        joint = (np.minimum(u % paver, paver - u % paver) < 0.012) | (np.minimum(v % paver, paver - v % paver) < 0.012)
        detail = 1 + 0.06 * _fractal(rng, size, (16, 4, 1.5))
        out = rgb((0.62, 0.60, 0.56), tone * detail * np.where(joint, 0.55, 1.0))
    elif material == CURB_STONE:
        out = rgb((0.66, 0.66, 0.64), 1 + 0.08 * _fractal(rng, size, (10, 3, 1)))
    elif material in (BRICK, PLASTER, OFFICE):
        if material == BRICK:
            row_h, brick_w, mortar = 0.075, 0.25, 0.012
            row = np.floor(v / row_h).astype(int)
            shifted = u + 0.5 * brick_w * (row % 2)
            col = np.floor(shifted / brick_w).astype(int)
            rows, cols = int(round(tile / row_h)), int(round(tile / brick_w))
            tone = rng.uniform(0.75, 1.2, (rows, cols + 1))[row % rows, col % (cols + 1)]
            is_mortar = (v % row_h < mortar) | (shifted % brick_w < mortar)
            wall = np.where(is_mortar[..., None], np.array([0.70, 0.68, 0.64]),
                            np.array([0.58, 0.30, 0.22]) * tone[..., None])
            wall = wall * (1 + 0.05 * _fractal(rng, size, (6, 1.5)))[..., None]
            frame_mask, glass_mask = _window(u, v, (0.85, 2.15, 0.9, 2.5), 0.07, rng)
        elif material == PLASTER:
            wall = rgb((0.85, 0.80, 0.70), 1 + 0.04 * _fractal(rng, size, (40, 8, 2)))
            band = np.abs(v - 0.15) < 0.08  # a cornice at each floor
            wall = np.where(band[..., None], wall * 0.85, wall)
            frame_mask, glass_mask = _window(u, v, (0.95, 2.05, 0.95, 2.45), 0.09, rng)
        else:
            wall = rgb((0.55, 0.56, 0.58), 1 + 0.05 * _fractal(rng, size, (30, 6, 1.5)))
            seam = (np.abs(u - 1.5) < 0.015) | (v < 0.02)
            wall = np.where(seam[..., None], wall * 0.6, wall)
            frame_mask, glass_mask = _window(u, v, (0.08, 2.92, 0.75, 2.65), 0.05, rng)
        reflection = 0.5 + 0.5 * np.tanh(_periodic_noise(rng, size, 24, anisotropy=0.3))
        glass = np.stack([0.10 + 0.12 * reflection, 0.13 + 0.13 * reflection, 0.18 + 0.15 * reflection], -1)
        out = np.where(glass_mask[..., None], glass, np.where(frame_mask[..., None], 0.82, wall))
    elif material == ROOF:
        out = rgb((0.35, 0.33, 0.32), 1 + 0.1 * _fractal(rng, size, (30, 5)))
    elif material == CAR_PAINT:  # paint with flakes and road dirt, panel gaps every metre, door handles
        dirt = np.clip(_fractal(rng, size, (24, 6)), -1, 3)
        flakes = 0.05 * np.clip(_periodic_noise(rng, size, 0.8), -2, 2)
        out = rgb((0.80, 0.80, 0.80), 1 + flakes - 0.07 * dirt - 0.12 * np.clip(0.6 - v, 0, 0.6))
        seam = (np.abs(u % 1.0 - 0.5) < 0.008) | (np.abs(v % 1.0 - 0.62) < 0.006)
        handle = (np.abs(u % 1.0 - 0.72) < 0.06) & (np.abs(v % 1.0 - 0.72) < 0.012)
        out = np.where((seam | handle)[..., None], out * 0.35, out)
    elif material == GLASS:  # dark glass with (view-independent) streaks of reflected sky
        streak = 0.5 + 0.5 * np.tanh(1.5 * _periodic_noise(rng, size, 10, anisotropy=0.25))
        out = np.stack([0.05 + 0.22 * streak, 0.06 + 0.24 * streak, 0.08 + 0.27 * streak], -1)
    elif material == RUBBER:
        rings = 0.5 + 0.5 * np.cos(2 * np.pi * u / 0.1)
        out = rgb((0.07, 0.07, 0.075), 1 + 0.25 * rings + 0.15 * _periodic_noise(rng, size, 2))
    elif material == FABRIC:
        weave = ((np.floor(u / 0.004) + np.floor(v / 0.004)) % 2) * 0.1
        out = rgb((0.8, 0.8, 0.8), 0.85 + weave + 0.08 * _fractal(rng, size, (30, 6)))
        stripe = (v % 0.12) < 0.02
        out = np.where(stripe[..., None], out * 0.75, out)
    elif material == SKIN:
        out = rgb((0.86, 0.66, 0.54), 1 + 0.03 * _fractal(rng, size, (20, 4)))
    elif material == METAL:
        brushed = 0.06 * _periodic_noise(rng, size, 3, anisotropy=8)
        out = rgb((0.56, 0.57, 0.58), 1 + brushed + 0.04 * _fractal(rng, size, (40,)))
    elif material == SIGN:
        radius = np.hypot(u / tile - 0.5, v / tile - 0.5)
        su, sv = u / tile, v / tile  # the plate's own coordinates, [0, 1]
        bars = ((np.abs(su - 0.38) < 0.07) | (np.abs(su - 0.62) < 0.07)) & (np.abs(sv - 0.5) < 0.17)
        holes = ((np.abs(su - 0.38) < 0.03) | (np.abs(su - 0.62) < 0.03)) & (np.abs(sv - 0.5) < 0.12)
        digits = bars & ~holes  # a "00"-like speed limit
        out = np.where((radius < 0.34)[..., None], np.array([0.93, 0.93, 0.90]), np.array([0.80, 0.08, 0.07]))
        out = np.where(digits[..., None], np.array([0.05, 0.05, 0.05]), out)
        out = np.where((radius > 0.48)[..., None], np.array([0.5, 0.5, 0.52]), out)
    elif material == CLOUDS:
        density = np.clip(1.4 * _fractal(rng, size, (60, 20, 6), gain=0.5) - 0.3, 0, 1.5) / 1.5
        out = np.repeat(density[..., None], 3, axis=-1)
    else:
        raise ValueError(f"material: expected an id in [0, {len(MATERIALS)}), got {material}")
    return np.clip(out * grey[..., None], 0.0, 1.0).astype(np.float32)

# %% [markdown]
# Texels far smaller than a pixel would alias (a distant asphalt patch would sparkle from frame to frame,
# breaking the photometric assumption in its own way). The classic cure is a **mip map**: the texture
# box-averaged 1, 2, 4, … times, sampled at the level whose texel matches the pixel's footprint on the
# surface, interpolated between two levels (trilinear filtering). All materials and levels share one
# atlas image, so texturing every ray is two `grid_sample` calls.

# %%
#| export
@dataclass(frozen=True)
class TextureAtlas:
    """Every material's texture and its mip levels in one image, for a single ``grid_sample`` per level.

    Material m, level l (the texture box-averaged l times, ``size >> l`` texels wide) sits at rows
    ``m·(size+2) …`` and columns ``column[l] …``, with a one-texel border copied from the opposite edge, so
    bilinear sampling wraps around the tile without ever reading a neighbour's texels.

    Attributes:
        image: 1×3×H×W albedo atlas (float32).
        size: texels per tile at level 0.
        levels: number of mip levels.
        column: (levels,) first column of each level's block.
        tile_metres: (materials,) metres per tile.
    """

    image: torch.Tensor
    size: int
    levels: int
    column: torch.Tensor
    tile_metres: torch.Tensor

    @staticmethod
    @functools.lru_cache(maxsize=2)
    def build(seed: int = 0, size: int = 256, levels: int = 7) -> TextureAtlas:
        """Render every material of ``MATERIALS`` with a generator seeded by ``seed`` and pack the atlas.

        A pure function of its arguments, memoised (the last two atlases are kept: 26 MB each): every world
        of a dataset shares one set of textures, and varies them by per-object tint and texture offset.
        """
        rng = np.random.default_rng(seed)
        widths = [(size >> level) + 2 for level in range(levels)]
        column = np.concatenate([[0], np.cumsum(widths)[:-1]])
        atlas = np.zeros((len(MATERIALS) * (size + 2), int(sum(widths)), 3), np.float32)
        for m in range(len(MATERIALS)):
            level_image = material_albedo(m, size, rng)
            for level in range(levels):
                s = size >> level
                padded = np.pad(level_image, ((1, 1), (1, 1), (0, 0)), mode="wrap")
                atlas[m * (size + 2): m * (size + 2) + s + 2, column[level]: column[level] + s + 2] = padded
                level_image = level_image.reshape(s // 2, 2, s // 2, 2, 3).mean(axis=(1, 3))
        return TextureAtlas(
            image=torch.from_numpy(atlas).permute(2, 0, 1)[None].contiguous(), size=size, levels=levels,
            column=torch.tensor(column, dtype=torch.float32), tile_metres=torch.tensor(TILE_METRES),
        )

    def sample(self, material: torch.Tensor, u: torch.Tensor, v: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
        """Trilinearly filtered albedo at surface coordinates (u, v) metres, N points → 3×N.

        The level is log2(footprint / texel), the footprint being the width (metres) one sample covers on
        the surface, so a texture is never sampled finer than its own mip level can represent (Williams,
        *Pyramidal parametrics*, SIGGRAPH 1983): the anti-aliasing that supersampling alone cannot give to
        texels far smaller than a pixel.

        Args:
            material: N ids (int64); u, v: N coordinates (metres); footprint: N widths (metres).
        """
        tile = self.tile_metres[material]
        fu, fv = u / tile, v / tile
        fu, fv = fu - fu.floor(), fv - fv.floor()  # position inside the tile, [0, 1)
        level = torch.log2(footprint * self.size / tile).clamp(0, self.levels - 1)
        low = level.floor().clamp(max=self.levels - 2)
        H, W = self.image.shape[-2:]
        row0 = material.to(u.dtype) * (self.size + 2) + 0.5
        colours = []
        for lv in (low, low + 1):
            s = self.size * torch.exp2(-lv)  # texels per tile at this level
            x = torch.addcmul(self.column[lv.long()] + 0.5, fu, s)  # atlas column (texel centres at +1)
            y = torch.addcmul(row0, fv, s)
            grid = torch.stack([x * (2 / (W - 1)) - 1, y * (2 / (H - 1)) - 1], dim=-1)[None, None]  # 1×1×N×2
            colours.append(F.grid_sample(self.image, grid, mode="bilinear", align_corners=True)[0, :, 0])
        return torch.lerp(colours[0], colours[1], level - low)

# %% [markdown]
# Here are the materials (one tile each, with its size in metres):

# %%
#| echo: false
atlas = TextureAtlas.build(0)
shown = [ASPHALT, PAINT, PAVING, CURB_STONE, BRICK, PLASTER, OFFICE, CAR_PAINT, GLASS, FABRIC, METAL, SIGN]
fig, axes = plt.subplots(2, 6, figsize=(13, 4.6))
for ax, m in zip(axes.flat, shown):
    tile = atlas.image[0, :, m * (atlas.size + 2) + 1: m * (atlas.size + 2) + 1 + atlas.size, 1: 1 + atlas.size]
    ax.imshow(tile.permute(1, 2, 0).numpy(), origin="lower")
    ax.set_title(f"{MATERIALS[m]} ({TILE_METRES[m]:g} m)", fontsize=9)
    ax.axis("off")
fig.suptitle("One tile of each material (texel rows = height up); car paint, fabric and facades are tinted per object")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 3 · Rays and primitives
#
# The world is a table of simple solids: boxes turned about the vertical (buildings, sidewalk slabs, car
# bodies, sign plates), vertical cylinders (poles, legs, torsos) and cylinders along their own y axis
# (wheels). Keeping them in tensors, one row each, lets one set of tensor operations test many of them at
# once.
#
# A camera ray is $\mathbf x(t) = \mathbf o + t\,\mathbf d$, with $\mathbf d$ the camera's ray
# (`camera.rays()`) turned into the world. We do **not** normalise $\mathbf d$: fisheye rays are unit-norm,
# so the hit parameter $t$ is the *distance*; pinhole rays have $z = 1$, so $t$ is the *depth*. The range
# the course's networks predict is, in both cases, exactly the ray parameter of the first hit.

# %%
#| export
BOX, CYLINDER_Z, CYLINDER_Y = 0, 1, 2
"""Primitive kinds: an oriented box, a cylinder with a vertical axis, a cylinder with its axis along the
primitive's own y (a wheel). All are turned about the vertical by a yaw."""


@dataclass(frozen=True)
class Primitives:
    """A table of N primitives, in world coordinates (or in an agent's own frame before it is placed).

    Attributes:
        kind: N int64, ``BOX``, ``CYLINDER_Z`` or ``CYLINDER_Y``.
        centre: N×3 metres.
        half: N×3 half extents along the primitive's own axes (a cylinder: its radius on the two axes
            across it, half its length on its axis).
        yaw: N radians, rotation about the vertical (the primitive's x axis is (cos yaw, sin yaw, 0)).
        material: N×3 int64, material of the faces across x, across y, across z (cylinder: side, ·, caps).
        semantic: N×3 int64, class of the same faces.
        tint: N×3 RGB multiplier of the albedo.
        anchor: N×3 offset added to the local coordinates before texturing (a static primitive's centre, so
            its texture is in world coordinates; a random offset for a moving one, carried with it).
        curb_strip: N metres; a top face within this of the edge is class curb (the sidewalk's curb stones).
        moving: N bool.
        instance: N int64, the agent an object belongs to, −1 for the static world.
    """

    kind: torch.Tensor
    centre: torch.Tensor
    half: torch.Tensor
    yaw: torch.Tensor
    material: torch.Tensor
    semantic: torch.Tensor
    tint: torch.Tensor
    anchor: torch.Tensor
    curb_strip: torch.Tensor
    moving: torch.Tensor
    instance: torch.Tensor

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def cat(tables: Sequence[Primitives]) -> Primitives:
        """One table from several."""
        return Primitives(**{f.name: torch.cat([getattr(t, f.name) for t in tables])
                             for f in dataclasses.fields(Primitives)})

    def select(self, index: torch.Tensor) -> Primitives:
        return Primitives(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(Primitives)})


class PrimitiveBuilder:
    """Collects primitives one by one (python lists), then makes a :class:`Primitives` table."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, kind: int, centre, half, yaw: float = 0.0, material=(ASPHALT,) * 3, semantic=(VOID,) * 3,
            tint=(1.0, 1.0, 1.0), anchor=None, curb_strip: float = 0.0, moving: bool = False,
            instance: int = -1) -> None:
        if isinstance(material, int):
            material = (material,) * 3
        if isinstance(semantic, int):
            semantic = (semantic,) * 3
        anchor = tuple(centre) if anchor is None else tuple(anchor)
        self.rows.append((kind, tuple(centre), tuple(half), yaw, tuple(material), tuple(semantic), tuple(tint),
                          anchor, curb_strip, moving, instance))

    def build(self) -> Primitives:
        if not self.rows:
            return Primitives(torch.zeros(0, dtype=torch.long), torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0),
                              torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, 3, dtype=torch.long),
                              torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.bool),
                              torch.zeros(0, dtype=torch.long))
        cols = list(zip(*self.rows))
        return Primitives(
            kind=torch.tensor(cols[0], dtype=torch.long), centre=torch.tensor(cols[1], dtype=torch.float32),
            half=torch.tensor(cols[2], dtype=torch.float32), yaw=torch.tensor(cols[3], dtype=torch.float32),
            material=torch.tensor(cols[4], dtype=torch.long), semantic=torch.tensor(cols[5], dtype=torch.long),
            tint=torch.tensor(cols[6], dtype=torch.float32), anchor=torch.tensor(cols[7], dtype=torch.float32),
            curb_strip=torch.tensor(cols[8], dtype=torch.float32), moving=torch.tensor(cols[9], dtype=torch.bool),
            instance=torch.tensor(cols[10], dtype=torch.long),
        )

# %% [markdown]
# A box in its own frame is the intersection of three slabs $|x_k| \le h_k$. Along the ray, slab $k$ is
# crossed between $a_k = (-h_k - q_k)/d_k$ and $b_k = (h_k - q_k)/d_k$; the ray is inside the box on
# $[t_{near}, t_{far}] = [\max_k \min(a_k, b_k),\; \min_k \max(a_k, b_k)]$ (Kay and Kajiya, 1986). A capped
# cylinder is a quadratic for the side, $|\mathbf q_\perp + t\,\mathbf d_\perp|^2 = r^2$, plus two planes.
#
# The obvious code branches per ray (`if t_near > t_far: miss`). Tensors do not branch: a miss is written
# as a huge $t$ through `clamp` and `add`, which keeps every ray in one vectorised expression.

# %%
#| export
MISS = 1e30
"""Ray parameter standing for "no hit" (finite, so that arithmetic on it never makes NaN)."""
_TINY = 1e-20  # added to direction components so that an exactly axis-parallel ray never divides by zero
_MIN_T = 1e-4  # hits closer than this (metres along the ray) are ignored: the camera is never inside a solid


def _miss_unless(t: torch.Tensor, *margins: torch.Tensor) -> torch.Tensor:
    """``t`` where every margin is ≤ 0, ``≥ MISS``-ish elsewhere: t + Σ clamp(margin, 0)·MISS.

    A branch-free select: on a CPU ``clamp`` and ``add`` are several times faster than ``torch.where`` with
    a boolean mask, and these run on every (ray, primitive) pair.
    """
    penalty = margins[0].clamp_min(0)
    for margin in margins[1:]:
        penalty = penalty + margin.clamp_min(0)
    return torch.addcmul(t, penalty, torch.tensor(MISS, dtype=t.dtype))


def box_hits(q: torch.Tensor, d: tuple[torch.Tensor, ...], half: torch.Tensor) -> torch.Tensor:
    """First ray parameter at which rays enter axis-aligned boxes centred at the origin (slab method).

    With the ray x(t) = q + t·d (already in the box's own frame), each axis k gives the interval
    [min(a_k, b_k), max(a_k, b_k)] with a_k = (−h_k − q_k)/d_k, b_k = (h_k − q_k)/d_k; the ray is inside the
    box on the intersection of the three intervals, [t_near, t_far] (Kay & Kajiya, SIGGRAPH 1986).

    Args:
        q: P×3 ray origins (box frame), one per pair; d: (dx, dy, dz), each P×n, the directions of the n rays
            of each pair; half: P×3 half extents.

    Returns:
        P×n ray parameters, ``≥ MISS`` where the box is missed, behind, or the origin is inside it.
    """
    near = far = None
    for k in range(3):
        inv = torch.reciprocal(d[k] + _TINY)
        lo = (-half[:, k:k + 1] - q[:, k:k + 1]) * inv  # P×n
        hi = (half[:, k:k + 1] - q[:, k:k + 1]) * inv
        enter, leave = torch.minimum(lo, hi), torch.maximum(lo, hi)
        near = enter if near is None else torch.maximum(near, enter)
        far = leave if far is None else torch.minimum(far, leave)
    return _miss_unless(near, near - far, _MIN_T - near)


def cylinder_hits(q: torch.Tensor, d: tuple[torch.Tensor, ...], radius: torch.Tensor,
                  half_length: torch.Tensor) -> torch.Tensor:
    """First ray parameter at which rays enter capped cylinders along their own third axis.

    Side: |q_⊥ + t·d_⊥|² = r², i.e. a·t² + 2b·t + c = 0 with a = |d_⊥|², b = q_⊥·d_⊥,
    c = |q_⊥|² − r²; the entry is t = (−b − √(b² − ac))/a where |q₃ + t·d₃| ≤ h. Caps: the plane
    q₃ + t·d₃ = ±h facing the origin, hit where the radial distance is ≤ r.

    Args:
        q: P×3 origins in the cylinder's frame, axis last; d: (d1, d2, d3), each P×n, directions in the same
            frame; radius, half_length: (P,).

    Returns:
        P×n ray parameters, ``≥ MISS`` where missed.
    """
    qx, qy, qz = q[:, 0:1], q[:, 1:2], q[:, 2:3]  # P×1 each
    dx, dy, dz = d
    r, h = radius[:, None], half_length[:, None]
    a = torch.addcmul(dx * dx + _TINY, dy, dy)
    b = torch.addcmul(qx * dx, qy, dy)
    c = qx * qx + qy * qy - r * r  # P×1
    disc = b * b - a * c
    side = (-b - disc.clamp_min(1e-30).sqrt()) / a  # never sqrt(0): CPUs take a slow path on 0 and denormals
    z_side = torch.addcmul(qz, side, dz)
    side = _miss_unless(side, -disc, z_side.abs() - h, _MIN_T - side)
    cap_plane = torch.sign(qz) * h  # the cap facing the origin (none if the origin is level with the side)
    cap = (cap_plane - qz) / (dz + _TINY)
    cx, cy = torch.addcmul(qx, cap, dx), torch.addcmul(qy, cap, dy)
    cap = _miss_unless(cap, torch.addcmul(cx * cx - r * r, cy, cy), h - qz.abs(), _MIN_T - cap)
    return torch.minimum(side, cap)


def _rotate(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(c·x + s·y, c·y − s·x): a rotation by −yaw, with c = cos yaw, s = sin yaw."""
    return torch.addcmul(c * x, s, y), torch.addcmul(c * y, -s, x)


def primitive_hits(kind: int, q: torch.Tensor, d: tuple[torch.Tensor, ...], prims: Primitives,
                   index: torch.Tensor) -> torch.Tensor:
    """Ray parameters of P pairs of (ray bundle, primitive) for primitives all of one ``kind``.

    Args:
        kind: ``BOX``, ``CYLINDER_Z`` or ``CYLINDER_Y``.
        q: P×3 ray origins minus the primitive centres (world axes); d: (dx, dy, dz), each P×n (world).
        prims: the table; index: (P,) rows of the table.
    """
    half = prims.half[index]
    if kind == CYLINDER_Z:  # round about z: the yaw changes nothing
        return cylinder_hits(q, d, half[:, 0], half[:, 2])
    yaw = prims.yaw[index]
    c, s = torch.cos(yaw), torch.sin(yaw)
    qx, qy = _rotate(q[:, 0], q[:, 1], c, s)
    local_q = torch.stack([qx, qy, q[:, 2]], 1)
    dx, dy = _rotate(d[0], d[1], c[:, None], s[:, None])
    if kind == BOX:
        return box_hits(local_q, (dx, dy, d[2]), half)
    # CYLINDER_Y: axis along local y, circle in the local (x, z) plane
    return cylinder_hits(local_q[:, [0, 2, 1]], (dx, d[2], dy), half[:, 0], half[:, 1])

# %% [markdown]
# Check the closed forms against brute force: march along each ray in 1 mm steps and take the first
# sample inside the solid.

# %%
generator = torch.Generator().manual_seed(0)
starts = (torch.rand(400, 3, generator=generator) - 0.5) * 10
half_box, radius, half_length = torch.tensor([1.0, 0.6, 1.5]), 0.7, 1.5
starts = starts[(starts.abs() > half_box + 0.01).any(1) & ((starts[:, :2].norm(dim=1) > radius + 0.01)
                                                         | (starts[:, 2].abs() > half_length + 0.01))]
aims = -starts + 2.5 * torch.randn(starts.shape[0], 3, generator=generator)  # roughly towards the solids
aims = aims / aims.norm(dim=1, keepdim=True)  # unit rays: t in metres
P = starts.shape[0]
d = tuple(aims[:, None, k] for k in range(3))
closed = {"box": box_hits(starts, d, half_box.expand(P, 3))[:, 0],
          "cylinder": cylinder_hits(starts, d, torch.full((P,), radius), torch.full((P,), half_length))[:, 0]}
inside = {"box": lambda p, grow: (p.abs() <= half_box + grow).all(-1),
          "cylinder": lambda p, grow: ((p[..., :2].norm(dim=-1) <= radius + grow)
                                       & (p[..., 2].abs() <= half_length + grow))}
steps = torch.arange(0, 12.0, 1e-3)  # 1 mm
samples = starts[:, None] + steps[None, :, None] * aims[:, None]  # P×S×3


def first_inside(name: str, grow: float) -> torch.Tensor:
    marched = inside[name](samples, grow)
    return torch.where(marched.any(1), steps[marched.float().argmax(1)], torch.tensor(MISS))


for name, t in closed.items():
    smaller, larger = first_inside(name, -0.005), first_inside(name, 0.005)  # the solid 5 mm smaller, larger
    hit = t < 1e6
    bracketed = ((larger <= t + 1e-3) & (t <= smaller + 1e-3))[hit].all() and (smaller[~hit] >= 1e6).all()
    print(f"{name:8s}: {int(hit.sum())} hits, {int((~hit).sum())} misses; every hit between the 5 mm smaller "
          f"and larger solids' and no miss through the smaller one: {bool(bracketed)}")
    assert bracketed and (larger[hit] < 1e6).all()


# %% [markdown]
# ## 4 · Many rays against many primitives
#
# A street has a couple of thousand primitives and a 1280×966 image a million rays. The obvious
# vectorisation, every ray against every primitive, is a billion tests. Most are pointless: a ray looking
# up a street cannot hit a parked car behind the camera. So rays go in small square **bundles** of
# neighbouring pixels (about 256 bundles per image: 8×8 rays at 256×128, 32×32 at 1280×966), and each
# bundle gets an angular box: the range of azimuths and elevations its rays
# point to. Each primitive gets the same from its bounding box seen from the camera. A (bundle, primitive)
# pair is tested only when the two overlap; the overlap test itself is one small matrix product over all
# pairs. This is the idea of a bounding-volume hierarchy with one level, in directions rather than space.

# %%
#| export
def _wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [−π, π)."""
    return a - 2 * math.pi * torch.floor((a + math.pi) / (2 * math.pi))


def tile_bounds(dx: torch.Tensor, dy: torch.Tensor, dz: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Angular bounds of ray bundles: azimuth centre and half-width, elevation min and max (rad).

    The half-width is the largest angle between a ray's horizontal direction and the bundle's mean one
    (from the smallest cosine, so no per-ray ``atan2``); elevations come from the extreme slopes dz/|d_xy|.

    Args:
        dx, dy, dz: T×n world direction components (any norm) of T bundles of n rays.

    Returns:
        (azimuth T, half_width T, elevation_min T, elevation_max T). A bundle with a ray within 1e-6 rad of
        vertical gets half-width π (every azimuth).
    """
    horizontal = torch.sqrt((dx * dx + dy * dy).clamp_min(1e-30))
    ux, uy = dx / horizontal, dy / horizontal
    cx, cy = ux.sum(1, keepdim=True), uy.sum(1, keepdim=True)
    length = torch.sqrt((cx * cx + cy * cy).clamp_min(1e-30))
    cosine = ((ux * cx + uy * cy) / length).amin(1).clamp(-1, 1)
    half_width = torch.acos(cosine) + 1e-5  # a little more: acos is ill-conditioned near 0
    slope = dz / horizontal
    near_vertical = (horizontal < 1e-6 * dz.abs()).any(1) | (length[:, 0] < 1e-6)
    half_width = torch.where(near_vertical, torch.full_like(half_width, math.pi), half_width)
    azimuth = torch.atan2(cy[:, 0], cx[:, 0])
    return azimuth, half_width, torch.atan(slope.amin(1)), torch.atan(slope.amax(1))


def primitive_bounds(prims: Primitives, origin: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Angular bounds of every primitive's bounding box seen from ``origin`` (3,), as :func:`tile_bounds`.

    The azimuth range of a convex footprint seen from outside is spanned by its corners; the elevation
    range uses the nearest and farthest horizontal distances to the footprint, so it is conservative.
    A footprint containing the origin spans every azimuth.
    """
    c, s = torch.cos(prims.yaw), torch.sin(prims.yaw)
    hx, hy, hz = prims.half.unbind(1)
    q = prims.centre[:, :2] - origin[:2]  # N×2, origin → centre
    signs = torch.tensor([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=q.dtype)
    lx, ly = signs[:, 0] * hx[:, None], signs[:, 1] * hy[:, None]  # N×4 corner offsets, local
    corner_x = q[:, :1] + c[:, None] * lx - s[:, None] * ly
    corner_y = q[:, 1:] + s[:, None] * lx + c[:, None] * ly
    azimuth = torch.atan2(q[:, 1], q[:, 0])
    relative = torch.atan2(q[:, :1] * corner_y - q[:, 1:] * corner_x, q[:, :1] * corner_x + q[:, 1:] * corner_y)
    half_width = relative.abs().amax(1)
    local_x, local_y = -(c * q[:, 0] + s * q[:, 1]), -(c * q[:, 1] - s * q[:, 0])  # origin in the box frame
    gap_x, gap_y = (local_x.abs() - hx).clamp_min(0), (local_y.abs() - hy).clamp_min(0)
    nearest = torch.hypot(gap_x, gap_y)
    farthest = torch.hypot(corner_x, corner_y).amax(1)
    inside = (gap_x == 0) & (gap_y == 0)
    half_width = torch.where(inside, torch.full_like(half_width, math.pi), half_width)
    top = prims.centre[:, 2] + hz - origin[2]
    bottom = prims.centre[:, 2] - hz - origin[2]
    elevation_max = torch.atan2(top, torch.where(top > 0, nearest, farthest))
    elevation_min = torch.atan2(bottom, torch.where(bottom < 0, nearest, farthest))
    return azimuth, half_width, elevation_min, elevation_max


def candidate_pairs(tiles: tuple[torch.Tensor, ...], prims: tuple[torch.Tensor, ...],
                    tol: float = 1e-3) -> torch.Tensor:
    """(tile, primitive) pairs whose angular bounds overlap: P×2 int64, sorted by tile.

    Azimuths overlap when the angle between the two centres is at most the sum of the half-widths,
    cos Δ ≥ cos(min(w_t + w_p, π)), with cos Δ for every pair from one matrix product of unit vectors.
    """
    t_az, t_hw, t_lo, t_hi = tiles
    p_az, p_hw, p_lo, p_hi = prims
    t_unit = torch.stack([torch.cos(t_az), torch.sin(t_az)], 1)  # T×2
    p_unit = torch.stack([torch.cos(p_az), torch.sin(p_az)], 0)  # 2×N
    cos_delta = t_unit @ p_unit  # T×N
    limit = torch.cos((t_hw[:, None] + p_hw[None, :] + tol).clamp(max=math.pi))
    overlap = (cos_delta >= limit) & (t_lo[:, None] <= p_hi[None, :] + tol) & (t_hi[:, None] >= p_lo[None, :] - tol)
    return overlap.nonzero()

# %% [markdown]
# The nearest hit of each ray over all its pairs is a minimum with an argument: which primitive. One
# `scatter_reduce` does both when the key is the float's bits (for $t \ge 0$ their order as integers is
# the order of the floats) shifted above the primitive's index. The ground plane $z = 0$ is tested for
# every ray; what hits nothing is sky.

# %%
#| export
GROUND = -2
SKY = -1
"""Hit codes beside primitive indices: the ground plane z = 0, and nothing (the sky)."""


def trace_bundles(prims: Primitives, origins: torch.Tensor, camera_index: torch.Tensor, dx: torch.Tensor,
                  dy: torch.Tensor, dz: torch.Tensor, chunk: int = 1 << 16) -> tuple[torch.Tensor, torch.Tensor]:
    """First hit of T bundles of n rays: the ray parameter and what was hit.

    A bundle is tested only against the primitives whose angular bounds overlap its own
    (:func:`candidate_pairs`). The nearest hit per ray is a ``scatter_reduce`` minimum, over the bundle's
    pairs, of a 64-bit key: the float's bits (monotone for t ≥ 0) above the primitive index, so that the
    parameter and the winner come out of one reduction. The ground plane z = 0 is tested for every ray.

    Args:
        prims: the world's primitives at this instant.
        origins: B×3 ray origins (world, metres), one per camera; camera_index: (T,) camera of each bundle.
        dx, dy, dz: T×n world direction components; their norm sets the unit of t (t·|d| metres).
        chunk: most (pair, ray) tests evaluated at once (small enough to stay in the CPU's cache).

    Returns:
        t: T×n ray parameters (``MISS`` for the sky); index: T×n int64 primitive index, ``GROUND`` or ``SKY``.
    """
    T, n = dx.shape
    best = torch.full((T, n), torch.iinfo(torch.int64).max, dtype=torch.int64)
    if len(prims) and T:
        bounds = tile_bounds(dx, dy, dz)
        pairs = []
        for b in camera_index.unique().tolist():
            rows = (camera_index == b).nonzero()[:, 0]
            found = candidate_pairs(tuple(x[rows] for x in bounds), primitive_bounds(prims, origins[b]))
            pairs.append(torch.stack([rows[found[:, 0]], found[:, 1]], 1))
        pairs = torch.cat(pairs)
        bundle_origin = origins[camera_index]  # T×3
        pair_kind = prims.kind[pairs[:, 1]]
        step = max(1, chunk // n)
        for kind in (BOX, CYLINDER_Z, CYLINDER_Y):
            selected = pairs[pair_kind == kind]
            for start in range(0, selected.shape[0], step):
                tile_index, prim_index = selected[start:start + step].unbind(1)
                q = bundle_origin[tile_index] - prims.centre[prim_index]
                d = (dx[tile_index], dy[tile_index], dz[tile_index])  # P×n each
                t = primitive_hits(kind, q, d, prims, prim_index)
                key = (t.clamp(max=MISS).view(torch.int32).to(torch.int64) << 32) | prim_index[:, None]
                best.scatter_reduce_(0, tile_index[:, None].expand_as(key), key, reduce="amin")
    # the ground plane z = 0, for rays going down
    oz = origins[camera_index, 2][:, None]  # T×1
    t_ground = _miss_unless(-oz / (dz - _TINY), dz)
    ground_key = (t_ground.clamp(max=MISS).view(torch.int32).to(torch.int64) << 32) | len(prims)
    best = torch.minimum(best, ground_key)
    t = (best >> 32).to(torch.int32).view(torch.float32)
    index = best & 0xFFFFFFFF
    index = torch.where(index == len(prims), GROUND, index)
    index = torch.where(t >= 1e6, SKY, index)
    return torch.where(t >= 1e6, MISS, t), index


def bundle_side(height: int, width: int) -> int:
    """Bundle side for a height×width image: about 256 bundles per image, a power of two in [4, 32].

    Small bundles cull better (a narrow cone meets few primitives) but cost more bookkeeping; the best
    trade-off keeps a bundle's angular size roughly constant, whatever the resolution.
    """
    side = math.sqrt(height * width / 256)
    return int(min(32, max(4, 2 ** math.floor(math.log2(max(side, 1.0))))))


def trace(prims: Primitives, origins: torch.Tensor, directions: torch.Tensor,
          tile: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """First hit of every ray of B images of rays, in tile×tile bundles (:func:`trace_bundles`).

    Args:
        prims: the primitives; origins: B×3 (world); directions: B×3×H×W (world).

    Returns:
        t: B×H×W ray parameter (``MISS`` for the sky), index: B×H×W (primitive, ``GROUND`` or ``SKY``).
    """
    B, _, H, W = directions.shape
    Hp, Wp = -(-H // tile) * tile, -(-W // tile) * tile
    padded = F.pad(directions, (0, Wp - W, 0, Hp - H), mode="replicate")
    # B×3×Hp×Wp → 3 × (B·Ht·Wt)×n: the rays of each tile contiguous, one tensor per component
    dx, dy, dz = padded.reshape(B, 3, Hp // tile, tile, Wp // tile, tile).permute(1, 0, 2, 4, 3, 5).reshape(
        3, -1, tile * tile).contiguous().unbind(0)
    camera_index = torch.arange(B).repeat_interleave((Hp // tile) * (Wp // tile))
    t, index = trace_bundles(prims, origins, camera_index, dx, dy, dz)

    def untile(x: torch.Tensor) -> torch.Tensor:  # T×n → B×H×W
        x = x.reshape(B, Hp // tile, Wp // tile, tile, tile).permute(0, 1, 3, 2, 4).reshape(B, Hp, Wp)
        return x[:, :H, :W]

    return untile(t), untile(index)

# %% [markdown]
# ## 5 · The drive
#
# The ego vehicle's rear axle follows the centre line of its lane: straight pieces, and at crossings a
# quarter circle tangent to both lanes (9 m radius to the left, 7 m to the right, small enough to clear
# the curb corner). On a circle of curvature $\kappa$ the heading is $\psi = \psi_0 + \kappa s$ and the
# position $x = x_0 + (\sin\psi - \sin\psi_0)/\kappa$, $y = y_0 - (\cos\psi - \cos\psi_0)/\kappa$: exact at
# any arc length $s$, with no integration error. The speed profile $v(t) = v\,(1 + a \sin(2\pi t/P))$
# integrates in closed form to $s(t)$.

# %%
#| export
@dataclass(frozen=True)
class Route:
    """The ego vehicle's path: straight pieces and circular arcs, continuous in position and heading.

    Piece k starts at arc length ``start[k]`` at (x0, y0) with heading psi0 and has curvature ``kappa[k]``
    (0 for a straight piece, ±1/R for a left/right turn). All arrays float64, metres and radians.
    """

    start: np.ndarray
    length: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    psi0: np.ndarray
    kappa: np.ndarray

    @property
    def total_length(self) -> float:
        return float(self.start[-1] + self.length[-1])

    def piece(self, s: np.ndarray) -> np.ndarray:
        """Index of the piece containing each arc length ``s``."""
        return np.clip(np.searchsorted(self.start, s, side="right") - 1, 0, len(self.start) - 1)

    def pose(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, ψ) of the rear axle at arc lengths ``s`` (any shape).

        On an arc of curvature κ: ψ = ψ0 + κ·Δs, x = x0 + (sin ψ − sin ψ0)/κ,
        y = y0 − (cos ψ − cos ψ0)/κ.
        """
        s = np.asarray(s, dtype=np.float64)
        k = self.piece(s)
        ds = s - self.start[k]
        psi0, kappa = self.psi0[k], self.kappa[k]
        psi = psi0 + kappa * ds
        straight = kappa == 0
        safe = np.where(straight, 1.0, kappa)
        x = np.where(straight, self.x0[k] + ds * np.cos(psi0), self.x0[k] + (np.sin(psi) - np.sin(psi0)) / safe)
        y = np.where(straight, self.y0[k] + ds * np.sin(psi0), self.y0[k] - (np.cos(psi) - np.cos(psi0)) / safe)
        return x, y, psi


def plan_route(rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray, length: float, layout: StreetLayout,
               start: tuple[int, int], first_turn: float | None = None) -> Route:
    """A route of at least ``length`` metres on the street grid, driving on the right-hand lane.

    Starts heading east (+x) in the middle of the block east of street crossing ``start`` = (i, j) (indices
    into the north–south streets ``xs`` and east–west streets ``ys``); at each crossing goes straight
    (probability ½) or turns left or right (¼ each) on a quarter circle tangent to both lanes' centre lines.

    With ``first_turn`` (metres, 10 to 30) the route turns at the first crossing (left or right, ½ each) and
    starts where that turn's arc begins ``first_turn`` metres into the drive; the route is otherwise drawn
    as without it (a different route: the generator draws the turn first).
    """
    half_lane = 0.5 * layout.lane_width
    i, j = start
    block = xs[i + 1] - xs[i]
    x = xs[i] + layout.road_half_width + 8.0 + rng.uniform(0.2, 0.6) * (block - 2 * layout.road_half_width - 16.0)
    forced = None
    if first_turn is not None:
        if not 10.0 <= first_turn <= 30.0:  # ≥ 10: the crossing is then far enough ahead to be taken
            raise ValueError(f"first_turn: expected 10 ≤ metres ≤ 30, got {first_turn}")
        forced = 1 + int(rng.integers(2))  # 1: left, 2: right (the choice codes below)
        # the arc begins one radius before the corner, which is half a lane past (left turn) or before
        # (right turn) the centre line of the street crossed
        radius = layout.left_turn_radius if forced == 1 else layout.right_turn_radius
        x = xs[i + 1] + (half_lane if forced == 1 else -half_lane) - radius - first_turn
    position = np.array([x, ys[j] - half_lane])
    heading = np.array([1.0, 0.0])
    pieces: list[tuple] = []
    covered = 0.0

    def add_line(end: np.ndarray) -> None:
        nonlocal covered
        run = float(np.dot(end - position, heading))
        if run > 1e-9:
            pieces.append((covered, run, position[0], position[1], math.atan2(heading[1], heading[0]), 0.0))
            covered += run

    while covered < length:
        along_x = abs(heading[0]) > 0.5
        lines = xs if along_x else ys
        coordinate = position[0] if along_x else position[1]
        sign = heading[0] if along_x else heading[1]
        ahead = lines[(lines - coordinate) * sign > layout.road_half_width + 10.0]
        if ahead.size == 0:
            raise ValueError("route: the street grid is too small for the requested length")
        crossing = ahead.min() if sign > 0 else ahead.max()
        choice = rng.choice(3, p=[0.5, 0.25, 0.25])
        if forced is not None:  # the first crossing of a route asked to turn there
            choice, forced = forced, None
        if choice == 0:  # straight on, to just past the crossing
            end = position + heading * (abs(crossing - coordinate) + layout.road_half_width + 1.0)
            add_line(end)
            position = end
            continue
        left = np.array([-heading[1], heading[0]])
        new_heading = left if choice == 1 else -left
        radius = layout.left_turn_radius if choice == 1 else layout.right_turn_radius
        right_new = np.array([new_heading[1], -new_heading[0]])
        if along_x:
            corner = np.array([crossing + right_new[0] * half_lane, position[1]])
        else:
            corner = np.array([position[0], crossing + right_new[1] * half_lane])
        tangent_in, tangent_out = corner - radius * heading, corner + radius * new_heading
        add_line(tangent_in)
        kappa = (1.0 if choice == 1 else -1.0) / radius
        pieces.append((covered, 0.5 * math.pi * radius, tangent_in[0], tangent_in[1],
                       math.atan2(heading[1], heading[0]), kappa))
        covered += 0.5 * math.pi * radius
        position, heading = tangent_out, new_heading
    # a last straight piece, so that the route never ends inside a turn
    pieces.append((covered, 1e4, position[0], position[1], math.atan2(heading[1], heading[0]), 0.0))
    columns = [np.array(c, dtype=np.float64) for c in zip(*pieces)]
    return Route(*columns)

# %% [markdown]
# Objects are small assemblies of primitives: a car is a body, a cabin and four wheels; a pedestrian two
# legs, a torso and a head; a rider sits on a bicycle or a motorcycle. Moving objects are built in their
# own frame and textured there (`anchor`), so their texture moves with them.

# %%
#| export
FACADES = (BRICK, PLASTER, OFFICE)
CAR_COLOURS = ((0.75, 0.05, 0.05), (0.05, 0.15, 0.55), (0.9, 0.9, 0.9), (0.12, 0.12, 0.13), (0.55, 0.57, 0.6),
               (0.85, 0.75, 0.2), (0.1, 0.4, 0.2), (0.6, 0.3, 0.1))
CLOTHES = ((0.15, 0.2, 0.45), (0.6, 0.1, 0.1), (0.2, 0.2, 0.2), (0.8, 0.8, 0.75), (0.25, 0.45, 0.25),
           (0.75, 0.55, 0.2), (0.45, 0.3, 0.5))


def _street_grid(rng: np.random.Generator, extent: float, layout: StreetLayout) -> tuple[np.ndarray, np.ndarray]:
    """Centre lines of the north–south streets (x positions) and east–west streets (y positions), sorted,
    spanning [−extent, extent] with random block sizes; street 0 of each passes near the origin."""
    def lines() -> np.ndarray:
        lo, hi = layout.block_size
        right = np.cumsum(rng.uniform(lo, hi, int(extent / lo) + 2))
        left = -np.cumsum(rng.uniform(lo, hi, int(extent / lo) + 2))
        return np.concatenate([left[::-1], [0.0], right])

    return lines(), lines()


def _add_car(builder: PrimitiveBuilder, x: float, y: float, yaw: float, colour, scale: float, moving: bool,
             instance: int, rng: np.random.Generator, z: float = 0.0, local: bool = False) -> None:
    """A car: body and cabin boxes and four wheels, footprint centred at (x, y), heading ``yaw``.

    With ``local`` the pieces are in the agent's own frame (placed at run time) and textured there.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    anchor = rng.uniform(0, 100, 3)
    length, width = 2.2 * scale, 0.9
    parts = [  # (kind, local centre, half, material, class)
        (BOX, (0.0, 0.0, 0.62), (length, width, 0.34), (CAR_PAINT, CAR_PAINT, CAR_PAINT)),
        (BOX, (-0.15 * scale, 0.0, 1.23), (1.15 * scale, 0.8, 0.27), (GLASS, GLASS, CAR_PAINT)),
    ]
    for wx in (-0.62 * length, 0.62 * length):
        for wy in (-0.79, 0.79):
            parts.append((CYLINDER_Y, (wx, wy, 0.32), (0.32, 0.11, 0.32), (RUBBER, RUBBER, RUBBER)))
    for kind, (lx, ly, lz), half, material in parts:
        centre = (lx, ly, lz + z) if local else (x + c * lx - s * ly, y + s * lx + c * ly, lz + z)
        builder.add(kind, centre, half, 0.0 if local else yaw, material, VEHICLES, tuple(colour),
                    anchor=tuple(anchor + np.array([lx, ly, lz])), moving=moving, instance=instance)


def _add_person(builder: PrimitiveBuilder, rng: np.random.Generator, moving: bool, instance: int,
                semantic: int = PERSON, z: float = 0.0, x: float = 0.0, sitting: bool = False) -> None:
    """A pedestrian (or a rider: ``semantic=RIDER``, ``sitting``) as cylinders, in the agent's frame."""
    scale = rng.uniform(0.9, 1.08)
    shirt, trousers = CLOTHES[rng.integers(len(CLOTHES))], CLOTHES[rng.integers(len(CLOTHES))]
    anchor = rng.uniform(0, 100, 3)
    hip = (0.45 if sitting else 0.86) * scale
    if not sitting:
        for side in (-0.1, 0.1):
            builder.add(CYLINDER_Z, (x, side * scale, z + 0.5 * hip), (0.075, 0.075, 0.5 * hip), 0.0, FABRIC,
                        semantic, trousers, anchor=tuple(anchor), moving=moving, instance=instance)
    else:
        builder.add(BOX, (x + 0.1, 0.0, z + hip), (0.25, 0.17, 0.08), 0.0, FABRIC, semantic, trousers,
                    anchor=tuple(anchor), moving=moving, instance=instance)
    torso = 0.6 * scale
    builder.add(CYLINDER_Z, (x, 0.0, z + hip + 0.5 * torso), (0.19 * scale, 0.19 * scale, 0.5 * torso), 0.0, FABRIC,
                semantic, shirt, anchor=tuple(anchor + 7), moving=moving, instance=instance)
    builder.add(CYLINDER_Z, (x, 0.0, z + hip + torso + 0.14 * scale), (0.1, 0.1, 0.12 * scale), 0.0,
                (SKIN, SKIN, SKIN), semantic, (1.0, 1.0, 1.0), anchor=tuple(anchor), moving=moving,
                instance=instance)


def _add_two_wheeler(builder: PrimitiveBuilder, rng: np.random.Generator, motor: bool, moving: bool,
                     instance: int) -> None:
    """A bicycle or a motorcycle with its rider, in the agent's frame (x forward)."""
    semantic = MOTORCYCLE if motor else BICYCLE
    radius, width, base = (0.31, 0.06, 0.65) if motor else (0.34, 0.025, 0.55)
    anchor = tuple(rng.uniform(0, 100, 3))
    colour = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
    for wx in (-base, base):
        builder.add(CYLINDER_Y, (wx, 0.0, radius), (radius, width, radius), 0.0, RUBBER, semantic,
                    anchor=anchor, moving=moving, instance=instance)
    if motor:
        builder.add(BOX, (0.0, 0.0, 0.62), (0.55, 0.17, 0.2), 0.0, (CAR_PAINT, CAR_PAINT, CAR_PAINT), semantic,
                    colour, anchor=anchor, moving=moving, instance=instance)
    else:
        builder.add(BOX, (0.0, 0.0, 0.58), (0.45, 0.025, 0.025), 0.0, METAL, semantic, colour, anchor=anchor,
                    moving=moving, instance=instance)
        builder.add(BOX, (-0.15, 0.0, 0.72), (0.03, 0.025, 0.15), 0.0, METAL, semantic, colour, anchor=anchor,
                    moving=moving, instance=instance)
    _add_person(builder, rng, moving, instance, semantic=RIDER, z=0.35 if motor else 0.42, x=-0.12, sitting=True)

# %% [markdown]
# The static city: sidewalk slabs (their sides and the top edge are the curb), rows of buildings with
# random widths, heights and facades, lamp posts and traffic signs, parked cars near the route, and a wall
# of tall buildings round the edge so that every horizontal ray ends on something within the 256 m the
# distance encoding can hold.

# %%
#| export
def _build_city(rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray, bounds: tuple[float, float, float, float],
                route_points: np.ndarray, layout: StreetLayout, detail_radius: float) -> Primitives:
    """The static world inside ``bounds`` = (x0, x1, y0, y1): sidewalk slabs, buildings, street furniture,
    parked cars (the last two only within ``detail_radius`` of ``route_points``, K×2), and a wall of tall
    buildings round the edge, so that every horizontal ray ends on something."""
    builder = PrimitiveBuilder()
    rhw, sw, ch = layout.road_half_width, layout.sidewalk_width, layout.curb_height
    x0, x1, y0, y1 = bounds
    gx = xs[(xs >= x0) & (xs <= x1)]
    gy = ys[(ys >= y0) & (ys <= y1)]

    def near_route(x: float, y: float, radius: float) -> bool:
        return bool(np.min(np.hypot(route_points[:, 0] - x, route_points[:, 1] - y)) < radius)

    def slab(xa: float, xb: float, ya: float, yb: float) -> None:
        builder.add(BOX, (0.5 * (xa + xb), 0.5 * (ya + yb), 0.5 * ch), (0.5 * (xb - xa), 0.5 * (yb - ya), 0.5 * ch),
                    0.0, (CURB_STONE, CURB_STONE, PAVING), (CURB, CURB, VOID), curb_strip=layout.curb_stone_width)

    def building(xa: float, xb: float, ya: float, yb: float, height: float) -> None:
        facade = FACADES[rng.integers(len(FACADES))]
        tint = tuple(np.clip(rng.normal(1.0, 0.12, 3), 0.7, 1.25)) if facade != PLASTER else \
            tuple(rng.uniform(0.75, 1.15, 3))
        centre = (0.5 * (xa + xb), 0.5 * (ya + yb), 0.5 * height)
        half = (0.5 * (xb - xa), 0.5 * (yb - ya), 0.5 * height)
        builder.add(BOX, centre, half, 0.0, (facade, facade, ROOF), VOID, tint)

    def row(a: float, b: float, fixed: tuple[float, float], along_x: bool) -> None:
        """Buildings side by side along [a, b] (x or y), spanning ``fixed`` across."""
        position = a
        while b - position > 4.0:
            width = min(rng.uniform(*layout.building_width), b - position)
            if b - (position + width) < layout.building_width[0] * 0.5:
                width = b - position
            height = rng.uniform(*layout.building_height)
            if along_x:
                building(position, position + width, fixed[0], fixed[1], height)
            else:
                building(fixed[0], fixed[1], position, position + width, height)
            position += width

    depth = layout.building_depth
    for i in range(len(gx) - 1):
        for j in range(len(gy) - 1):
            bx0, bx1, by0, by1 = gx[i] + rhw, gx[i + 1] - rhw, gy[j] + rhw, gy[j + 1] - rhw
            slab(bx0, bx1, by0, by1)
            ix0, ix1, iy0, iy1 = bx0 + sw, bx1 - sw, by0 + sw, by1 - sw
            d = min(depth, 0.5 * (iy1 - iy0) - 0.5)
            row(ix0, ix1, (iy0, iy0 + d), along_x=True)
            row(ix0, ix1, (iy1 - d, iy1), along_x=True)
            if iy1 - iy0 - 2 * d > 6.0:
                dx = min(depth, 0.5 * (ix1 - ix0) - 0.5)
                row(iy0 + d, iy1 - d, (ix0, ix0 + dx), along_x=False)
                row(iy0 + d, iy1 - d, (ix1 - dx, ix1), along_x=False)
    # the perimeter: a sidewalk and a wall of tall facades on the outer side of the outermost streets
    ex0, ex1, ey0, ey1 = gx[0] - rhw, gx[-1] + rhw, gy[0] - rhw, gy[-1] + rhw
    for xa, xb, ya, yb in ((ex0 - sw, ex0, ey0 - sw, ey1 + sw), (ex1, ex1 + sw, ey0 - sw, ey1 + sw),
                           (ex0, ex1, ey0 - sw, ey0), (ex0, ex1, ey1, ey1 + sw)):
        slab(xa, xb, ya, yb)
    wall = 20.0
    for xa, xb, ya, yb in ((ex0 - sw - wall, ex0 - sw, ey0 - sw - wall, ey1 + sw + wall),
                           (ex1 + sw, ex1 + sw + wall, ey0 - sw - wall, ey1 + sw + wall),
                           (ex0 - sw, ex1 + sw, ey0 - sw - wall, ey0 - sw),
                           (ex0 - sw, ex1 + sw, ey1 + sw, ey1 + sw + wall)):
        building(xa, xb, ya, yb, 30.0)
    # street furniture and parked cars along every street near the route
    for along_x, lines, crossings in ((True, gy, gx), (False, gx, gy)):
        for centre in lines:
            for k in range(len(crossings) - 1):
                a, b = crossings[k] + rhw, crossings[k + 1] - rhw
                for side in (-1.0, 1.0):
                    mid = 0.5 * (a + b)
                    point = (mid, centre + side * rhw) if along_x else (centre + side * rhw, mid)
                    if not near_route(*point, detail_radius + 0.5 * (b - a)):
                        continue
                    _furnish_side(builder, rng, along_x, centre, side, a, b, layout)
    return builder.build()


def _furnish_side(builder: PrimitiveBuilder, rng: np.random.Generator, along_x: bool, centre: float, side: float,
                  a: float, b: float, layout: StreetLayout) -> None:
    """Lamp posts, traffic signs and parked cars along one side of one street between crossings at a, b."""
    rhw, ch = layout.road_half_width, layout.curb_height

    def place(along: float, lateral: float) -> tuple[float, float]:
        return (along, centre + side * lateral) if along_x else (centre + side * lateral, along)

    position = a + rng.uniform(3.0, 12.0)
    while position < b - 3.0:
        x, y = place(position, rhw + 0.45)
        if rng.random() < 0.55:
            builder.add(CYLINDER_Z, (x, y, ch + 3.0), (0.07, 0.07, 3.0), 0.0, METAL, VOID, (0.6, 0.62, 0.65))
        else:
            builder.add(CYLINDER_Z, (x, y, ch + 1.3), (0.035, 0.035, 1.3), 0.0, METAL, VOID, (0.8, 0.8, 0.8))
            yaw = 0.0 if along_x else 0.5 * math.pi
            builder.add(BOX, (x, y, ch + 2.3), (0.015, 0.3, 0.3), yaw, (SIGN, METAL, METAL), TRAFFIC_SIGN,
                        anchor=(0.015, 0.3, 0.3))
        position += rng.uniform(18.0, 34.0)
    # parked cars: heading with the traffic of that side (right-hand traffic)
    heading = (0.0 if side < 0 else math.pi) if along_x else (0.5 * math.pi if side > 0 else -0.5 * math.pi)
    position = a + 8.0
    while position < b - 8.0:
        scale = rng.uniform(0.85, 1.1)
        slot = 4.4 * scale + rng.uniform(0.8, 3.0)
        if position + slot > b - 8.0:
            break
        if rng.random() < 0.6:
            x, y = place(position + 0.5 * slot, layout.lane_width + 0.5 * layout.parking_width)
            _add_car(builder, x, y, heading, CAR_COLOURS[rng.integers(len(CAR_COLOURS))], scale, False, -1, rng)
        position += slot

# %% [markdown]
# Moving agents are placed *relative to the ego vehicle* at a random instant, so that they are where the
# cameras look: a car ahead in the ego lane at the ego speed (the infinite-distance case), slower cars,
# oncoming cars, cars on a crossing street, pedestrians walking or standing, cyclists, motorcyclists. Each
# goes in a straight line at constant speed; any that would touch the ego vehicle or another agent at any
# instant of the drive is rejected.

# %%
#| export
@dataclass(frozen=True)
class Agents:
    """Objects that may move: their primitives in their own frames and their straight-line motion.

    Agent a is at ``origin[a] + velocity[a]·t`` (world metres, t in seconds) with heading ``yaw[a]``;
    ``prims.instance`` says which agent a primitive belongs to.
    """

    prims: Primitives
    origin: torch.Tensor  # A×3
    velocity: torch.Tensor  # A×3
    yaw: torch.Tensor  # A
    kind: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.origin.shape[0])

    def place(self, time: float) -> Primitives:
        """The agents' primitives in world coordinates at ``time`` (seconds)."""
        if len(self.prims) == 0:
            return self.prims
        a = self.prims.instance
        position = (self.origin + self.velocity * time)[a]  # N×3
        yaw = self.yaw[a]
        c, s = torch.cos(yaw), torch.sin(yaw)
        lx, ly, lz = self.prims.centre.unbind(1)
        centre = torch.stack([position[:, 0] + c * lx - s * ly, position[:, 1] + s * lx + c * ly,
                              position[:, 2] + lz], 1)
        return dataclasses.replace(self.prims, centre=centre, yaw=self.prims.yaw + yaw)


_AGENT_HALF = {"car": (2.3, 0.95), "person": (0.35, 0.35), "bicycle": (1.0, 0.4), "motorcycle": (1.0, 0.45)}


def _spawn_agents(rng: np.random.Generator, route: Route, arc_length, times: np.ndarray, speed: float,
                  xs: np.ndarray, ys: np.ndarray, layout: StreetLayout, count: int, moving: bool,
                  near_time: float | None = None) -> Agents:
    """Place up to ``count`` agents around the ego vehicle's path, rejecting any that would collide.

    Each agent is placed relative to the ego vehicle at a random instant τ of ``times`` (or of
    ``near_time`` ± 1 s): a car ahead in the ego lane at the ego's speed, slower cars, oncoming cars,
    cars on a crossing street ahead (``xs``, ``ys``: the grid), pedestrians walking or standing on a
    sidewalk, cyclists and motorcyclists. Agents go in straight lines at constant speed. With ``moving``
    False only standing pedestrians are placed. Collisions are checked at every instant of ``times`` on
    axis-aligned footprints (the ego's rotated with its heading), with 0.3 m to spare.
    """
    builder = PrimitiveBuilder()
    half_lane, rhw = 0.5 * layout.lane_width, layout.road_half_width
    ex, ey, epsi = route.pose(arc_length(times))
    cx_ego, cy_ego = ex + 1.4 * np.cos(epsi), ey + 1.4 * np.sin(epsi)  # centre of the ego's footprint
    ego_hx = 2.45 * np.abs(np.cos(epsi)) + 1.0 * np.abs(np.sin(epsi))
    ego_hy = 2.45 * np.abs(np.sin(epsi)) + 1.0 * np.abs(np.cos(epsi))
    accepted: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (x(t), y(t), half (2,)) of each agent
    origins, velocities, yaws, kinds = [], [], [], []
    weights = {"lead": 2, "slower": 1, "oncoming": 3, "crossing": 2, "walker": 3, "stander": 1, "cyclist": 2,
               "motorcycle": 1} if moving else {"stander": 1}
    names, p = list(weights), np.array(list(weights.values()), dtype=float)
    for _ in range(count * 4):
        if len(origins) >= count:
            break
        tau = float(rng.choice(times)) if near_time is None else near_time + rng.uniform(-1.0, 1.0)
        s_tau = float(arc_length(np.array([tau]))[0])
        if route.kappa[route.piece(np.array([s_tau]))[0]] != 0:
            continue
        px, py, psi = (float(v[0]) for v in route.pose(np.array([s_tau])))
        h = np.array([round(math.cos(psi)), round(math.sin(psi))], dtype=float)
        left, right = np.array([-h[1], h[0]]), np.array([h[1], -h[0]])
        street = np.array([px, py]) - right * half_lane  # a point on the street's centre line
        kind = names[rng.choice(len(names), p=p / p.sum())]
        direction, lateral, along, velocity, shape = h, right * half_lane, 0.0, 0.0, "car"
        if kind == "lead":
            along, velocity = rng.uniform(10.0, 22.0), speed
        elif kind == "slower":
            along, velocity = rng.uniform(30.0, 70.0), speed * rng.uniform(0.5, 0.9)
        elif kind == "oncoming":
            direction, lateral, along, velocity = -h, left * half_lane, rng.uniform(15.0, 100.0), rng.uniform(6.0, 14.0)
        elif kind == "crossing":
            direction = left if rng.random() < 0.5 else right
            d_right = np.array([direction[1], -direction[0]])
            lines, coordinate = (xs, px) if abs(h[0]) > 0.5 else (ys, py)
            ahead = (lines - coordinate) * (h[0] + h[1])
            ahead = ahead[(ahead > 15.0) & (ahead < 90.0)]
            if ahead.size == 0:
                continue
            velocity = rng.uniform(6.0, 12.0)
            lead_time = rng.uniform(-1.0, 3.0)  # it crosses the ego's street at τ + lead_time
            lateral, along = d_right * half_lane - direction * velocity * lead_time, float(ahead.min())
        elif kind in ("walker", "stander"):
            side = left if rng.random() < 0.5 else right
            lateral, along, shape = side * (rhw + rng.uniform(1.0, 2.5)), rng.uniform(-5.0, 35.0), "person"
            if kind == "walker":
                direction, velocity = (h if rng.random() < 0.5 else -h), rng.uniform(1.0, 1.6)
            else:
                turns = rng.integers(4)
                angle = turns * math.pi / 2
                direction = np.array([round(math.cos(angle)), round(math.sin(angle))], float)
        elif kind == "cyclist":
            shape = "bicycle"
            if rng.random() < 0.6:
                lateral, along = right * (layout.lane_width - 0.55), rng.uniform(5.0, 40.0)
                velocity = rng.uniform(3.5, 6.5)
            else:
                direction, lateral = -h, left * (layout.lane_width - 0.55)
                along, velocity = rng.uniform(10.0, 60.0), rng.uniform(3.5, 6.5)
        else:  # motorcycle
            shape = "motorcycle"
            direction, lateral, along, velocity = -h, left * half_lane, rng.uniform(15.0, 90.0), rng.uniform(8.0, 14.0)
        start = street + h * along + lateral
        origin = start - direction * velocity * tau
        half = np.array(_AGENT_HALF[shape])
        half_xy = half if abs(direction[0]) > 0.5 else half[::-1]
        ax = origin[0] + direction[0] * velocity * times
        ay = origin[1] + direction[1] * velocity * times
        gap = 0.3
        near_x = np.abs(ax - cx_ego) < half_xy[0] + ego_hx + gap
        if np.any(near_x & (np.abs(ay - cy_ego) < half_xy[1] + ego_hy + gap)):
            continue
        if any(np.any((np.abs(ax - bx) < half_xy[0] + bh[0] + gap) & (np.abs(ay - by) < half_xy[1] + bh[1] + gap))
               for bx, by, bh in accepted):
            continue
        accepted.append((ax, ay, half_xy))
        agent = len(origins)
        is_moving = bool(velocity > 0)
        z = layout.curb_height if shape == "person" else 0.0
        if shape == "car":
            scale = rng.uniform(0.85, 1.1)
            _add_car(builder, 0.0, 0.0, 0.0, CAR_COLOURS[rng.integers(len(CAR_COLOURS))], scale, is_moving, agent,
                     rng, local=True)
        elif shape == "person":
            _add_person(builder, rng, is_moving, agent)
        else:
            _add_two_wheeler(builder, rng, shape == "motorcycle", is_moving, agent)
        origins.append((origin[0], origin[1], z))
        velocities.append((direction[0] * velocity, direction[1] * velocity, 0.0))
        yaws.append(math.atan2(direction[1], direction[0]))
        kinds.append(kind)
    return Agents(builder.build(), torch.tensor(origins, dtype=torch.float32).reshape(-1, 3),
                  torch.tensor(velocities, dtype=torch.float32).reshape(-1, 3),
                  torch.tensor(yaws, dtype=torch.float32), tuple(kinds))

# %% [markdown]
# ## 6 · The cameras
#
# WoodScape's car carries four fisheye cameras: front (FV, in the bumper), mirror left and right (MVL,
# MVR, looking sideways and down) and rear (RV). **FV is the real calibration** from `DESIGN.md`
# (WoodScape's `front.json`). WoodScape's other calibrations are not in this repository, so **MVL, MVR and
# RV are synthetic**: FV's polynomial perturbed by about 1 %, principal-point offsets of a few pixels, and
# mounts where WoodScape's cameras sit. Any other camera works too: a camera built without an extrinsic is
# mounted like FV (fisheye) or like KITTI's camera 2 (pinhole).

# %%
#| export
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
    # FV: WoodScape's real front camera (shared/DESIGN.md, WoodScape's scripts/calibration/front.json).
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

KITTI_P_RECT_02 = ((721.5377, 0.0, 609.5593, 44.85728), (0.0, 721.5377, 172.854, 0.2163791),
                   (0.0, 0.0, 1.0, 0.002745884))
"""KITTI's rectified camera 2 projection matrix (2011_09_26, 1242×375), for the pinhole path."""
KITTI_SIZE = (1242, 375)
KITTI_MOUNT = (1.7, 0.06, 1.65)
"""Camera 2 position in the ISO vehicle frame (metres, approximate), looking straight ahead."""


def woodscape_camera(name: str, width: int = 1280, height: int = 966) -> FisheyeCamera:
    """One of :data:`WOODSCAPE_CAMERAS` as a :class:`FisheyeCamera` resized to ``width``×``height``."""
    if name not in WOODSCAPE_CALIBRATIONS:
        raise ValueError(f"name: expected one of {', '.join(WOODSCAPE_CAMERAS)}, got {name!r}")
    camera = FisheyeCamera.from_woodscape(WOODSCAPE_CALIBRATIONS[name])
    return camera if (width, height) == (1280, 966) else camera.resize(width, height)


def kitti_camera(width: int = 1242, height: int = 375) -> PinholeCamera:
    """KITTI's camera 2 (``KITTI_P_RECT_02``) resized to ``width``×``height``, mounted at ``KITTI_MOUNT``."""
    P = KITTI_P_RECT_02
    camera = PinholeCamera(P[0][0], P[1][1], P[0][2], P[1][2], *KITTI_SIZE, extrinsic=_DEFAULT_PINHOLE_MOUNT.float())
    return camera if (width, height) == KITTI_SIZE else camera.resize(width, height)


def _mount(calibration: dict) -> torch.Tensor:
    extrinsic = calibration["extrinsic"]
    return pose_from_quaternion(torch.tensor(extrinsic["quaternion"], dtype=torch.float64),
                                torch.tensor(extrinsic["translation"], dtype=torch.float64))


_DEFAULT_FISHEYE_MOUNT = _mount(WOODSCAPE_CALIBRATIONS["FV"])
_DEFAULT_PINHOLE_MOUNT = torch.eye(4, dtype=torch.float64)
_DEFAULT_PINHOLE_MOUNT[:3, :3] = mount_rotation(0.0, 0.0)
_DEFAULT_PINHOLE_MOUNT[:3, 3] = torch.tensor(KITTI_MOUNT, dtype=torch.float64)


def vehicle_from_camera(camera) -> torch.Tensor:
    """The camera → vehicle transforms B×4×4 (float64) used to render ``camera``: its ``extrinsic``, except
    that an identity extrinsic (a camera built without one, which would sit on the ground looking at the
    sky) is replaced by WoodScape's FV mount for a fisheye camera and ``KITTI_MOUNT`` for a pinhole one."""
    extrinsic = camera.extrinsic.detach().to(torch.float64)
    default = _DEFAULT_PINHOLE_MOUNT if isinstance(camera, PinholeCamera) else _DEFAULT_FISHEYE_MOUNT
    identity = (extrinsic - torch.eye(4, dtype=torch.float64)).abs().amax(dim=(1, 2)) < 1e-9
    return torch.where(identity[:, None, None], default, extrinsic)

# %% [markdown]
# ## 7 · Rendering
#
# What a ray hits becomes a colour (§2), a class and a motion flag. Lane paint is not geometry: it is
# decided on the ground, from the hit point's position relative to the nearest streets.

# %%
#| export
SUN = (0.45, 0.3, 0.84)
"""Direction towards the sun (world, normalised when used): high in the south-east."""
AMBIENT = 0.38
"""Share of the light that comes from the whole sky (it reaches faces turned away from the sun)."""


@dataclass(frozen=True)
class Render:
    """What a camera sees at one instant.

    Attributes:
        image: B×3×H×W RGB in [0, 1], the mean of the s×s sub-pixel rays.
        range_map: B×1×H×W metres along the pixel-centre ray (distance for a fisheye camera, depth for a
            pinhole one); 0 where there is no value (sky, outside the lens, beyond ``max_range``).
        semantic: B×H×W int64 WoodScape class of the pixel-centre ray.
        moving: B×H×W bool, the pixel-centre ray hit a moving object.
        instance: B×H×W int64, the agent hit (−1: the static world or the sky).
    """

    image: torch.Tensor
    range_map: torch.Tensor
    semantic: torch.Tensor
    moving: torch.Tensor
    instance: torch.Tensor


def street_paint(x: torch.Tensor, y: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor,
                 layout: StreetLayout) -> torch.Tensor:
    """Whether ground points (x, y) are lane paint: a dashed centre line (3 m on, 3 m off), solid lines
    between the lanes and the parking strips, and zebra crossings before every crossing (bool, x's shape)."""
    rhw, lw = layout.road_half_width, layout.lane_width

    def nearest(lines: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        k = torch.searchsorted(lines, value.contiguous()).clamp(1, len(lines) - 1)
        below, above = lines[k - 1], lines[k]
        return torch.where(value - below < above - value, value - below, value - above)

    def paint_along(along: torch.Tensor, lateral: torch.Tensor, to_crossing: torch.Tensor) -> torch.Tensor:
        a, c = lateral.abs(), to_crossing.abs()
        on_road = (a <= rhw) & (c > rhw)
        dash = (a < 0.06) & (along - 6.0 * torch.floor(along / 6.0) < 3.0)
        line = (a - lw).abs() < 0.06
        zebra = (c > rhw + 1.0) & (c < rhw + 4.0) & (a < lw - 0.2) & (lateral - torch.floor(lateral) < 0.5)
        return on_road & (dash | line | zebra)

    to_x, to_y = nearest(xs, x), nearest(ys, y)  # offsets from the nearest north–south / east–west street
    return paint_along(x, to_y, to_x) | paint_along(y, to_x, to_y)


def _angular_spacing(rays: torch.Tensor) -> torch.Tensor:
    """B×H×W angle (rad, for small angles the chord) between each pixel's ray and its neighbours' (the
    larger of the two image axes)."""
    x, y, z = rays.unbind(1)
    norm = torch.sqrt(x * x + y * y + z * z)
    x, y, z = x / norm, y / norm, z / norm

    def step(a: torch.Tensor, dim: int) -> torch.Tensor:
        d = a.diff(dim=dim)
        return torch.cat([d, d.narrow(dim, d.shape[dim] - 1, 1)], dim=dim)

    du = torch.sqrt(step(x, 2) ** 2 + step(y, 2) ** 2 + step(z, 2) ** 2)
    dv = torch.sqrt(step(x, 1) ** 2 + step(y, 1) ** 2 + step(z, 1) ** 2)
    return torch.maximum(du, dv)

# %% [markdown]
# A `World` ties it together: the grid, the route, the static primitives, the agents and the textures, all
# from one seed.

# %%
#| export
@dataclass(frozen=True)
class World:
    """A seeded street world and the ego vehicle's drive through it.

    Build one with :meth:`generate`; :meth:`render` shows it through any camera at any instant.

    Attributes:
        seed: the seed it was generated from.
        layout: street dimensions.
        xs, ys: centre lines of the north–south and east–west streets (float32 tensors, metres).
        route: the ego path; speed (m/s), speed_variation and speed_period (s) give the speed profile
            v(t) = speed·(1 + variation·sin(2πt/period)).
        static: the primitives that never move; agents: those that may.
        atlas: the textures.
    """

    seed: int
    layout: StreetLayout
    xs: torch.Tensor
    ys: torch.Tensor
    route: Route
    speed: float
    speed_variation: float
    speed_period: float
    static: Primitives
    agents: Agents
    atlas: TextureAtlas = field(repr=False)

    @staticmethod
    def generate(seed: int = 0, duration: float = 4.0, speed_kmh: float = 30.0, speed_variation: float = 0.0,
                 moving_objects: bool = True, agents: int = 14, layout: StreetLayout = StreetLayout(),
                 focus_time: float | None = None, texture_seed: int = 0, first_turn: float | None = None) -> World:
        """A world for a drive of ``duration`` seconds at ``speed_kmh`` (mean), everything from ``seed``.

        Args:
            seed: seeds the streets, the route, the objects and their colours.
            duration: seconds of driving the world must cover (the city extends ``layout.margin`` beyond).
            speed_kmh: the ego vehicle's mean speed; speed_variation: relative amplitude of its sinusoidal
                variation (period 12 s).
            moving_objects: place moving agents; without, only parked cars and standing pedestrians.
            agents: how many agents to try to place; focus_time: place them around this instant.
            texture_seed: seed of the texture atlas (shared by worlds, see :meth:`TextureAtlas.build`).
            first_turn: if given (metres, 10 to 30), the drive turns at its first crossing, the arc
                beginning this far into the drive (see :func:`plan_route`); None: wherever the seed says.
        """
        if not speed_kmh > 0:
            raise ValueError(f"speed_kmh: expected > 0, got {speed_kmh}")
        if not duration > 0:
            raise ValueError(f"duration: expected > 0 seconds, got {duration}")
        rng = np.random.default_rng(seed)
        speed = speed_kmh / 3.6
        length = speed * (1 + abs(speed_variation)) * duration + 40.0
        xs, ys = _street_grid(rng, length + layout.margin + 120.0, layout)
        start = (int(np.searchsorted(xs, 0.0)), int(np.searchsorted(ys, 0.0)))
        route = plan_route(rng, xs, ys, length, layout, start, first_turn)
        world = World(seed, layout, torch.tensor(xs, dtype=torch.float32), torch.tensor(ys, dtype=torch.float32),
                      route, speed, speed_variation, 12.0, PrimitiveBuilder().build(),
                      Agents(PrimitiveBuilder().build(), torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0), ()),
                      TextureAtlas.build(texture_seed))
        times = np.arange(0.0, duration + 1e-9, FRAME_INTERVAL)
        points = np.stack(route.pose(world.arc_length(np.linspace(0.0, duration, 64)))[:2], axis=1)
        bounds = (points[:, 0].min() - layout.margin, points[:, 0].max() + layout.margin,
                  points[:, 1].min() - layout.margin, points[:, 1].max() + layout.margin)
        static = _build_city(rng, xs, ys, bounds, points, layout, detail_radius=110.0)
        spawned = _spawn_agents(rng, route, world.arc_length, times, speed, xs, ys, layout, agents,
                                moving_objects, near_time=focus_time)
        return dataclasses.replace(world, static=static, agents=spawned)

    # -- the drive ----------------------------------------------------------------------------------------
    def arc_length(self, time) -> np.ndarray:
        """Distance driven at ``time`` (s): s(t) = v·(t + a·P/(2π)·(1 − cos(2πt/P))), the integral of v(t)."""
        t = np.asarray(time, dtype=np.float64)
        w = 2 * math.pi / self.speed_period
        return self.speed * (t + self.speed_variation / w * (1 - np.cos(w * t)))

    def ego_speed(self, time) -> np.ndarray:
        """The ego vehicle's speed (m/s) at ``time`` (s)."""
        t = np.asarray(time, dtype=np.float64)
        return self.speed * (1 + self.speed_variation * np.sin(2 * math.pi * t / self.speed_period))

    def yaw_rate(self, time) -> np.ndarray:
        """The ego vehicle's yaw rate dψ/dt = v·κ (rad/s, positive turning left) at ``time`` (s)."""
        return self.ego_speed(time) * self.route.kappa[self.route.piece(self.arc_length(time))]

    def world_from_vehicle(self, time: float) -> torch.Tensor:
        """4×4 float64 pose of the vehicle frame (rear axle on the ground, x forward) at ``time``."""
        x, y, psi = (float(v) for v in self.route.pose(self.arc_length(time)))
        T = torch.eye(4, dtype=torch.float64)
        c, s = math.cos(psi), math.sin(psi)
        T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
        T[0, 3], T[1, 3] = x, y
        return T

    def world_from_camera(self, camera, time: float) -> torch.Tensor:
        """B×4×4 float64 camera → world transforms at ``time`` (see :func:`vehicle_from_camera`)."""
        return self.world_from_vehicle(time) @ vehicle_from_camera(camera)

    def primitives_at(self, time: float) -> Primitives:
        """Every primitive in world coordinates at ``time`` (static first, then the agents')."""
        return Primitives.cat([self.static, self.agents.place(time)])

    def render(self, camera, time: float, supersample: int = 2, max_range: float = 200.0) -> Render:
        """What ``camera`` (a batch, mounted by :func:`vehicle_from_camera`) sees at ``time``: see :func:`render`."""
        return render(self, camera, time, supersample, max_range)

# %% [markdown]
# The first hit gives the point; the primitive's frame gives the face, its normal, the texture coordinates
# and the material and class of that face. Each kind of surface is handled on the rays that hit it only.

# %%
#| export
def surface(world: World, prims: Primitives, t: torch.Tensor, index: torch.Tensor, origin: torch.Tensor,
            direction: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> dict[str, torch.Tensor]:
    """What R rays hit: normal, texture coordinates, material, tint, class, motion.

    Each kind of surface (boxes, the two kinds of cylinder, the ground, the sky) is handled on the rays
    that hit it, gathered by index, so that no ray pays for the others' formulas.

    Args:
        t: (R,) ray parameters and index: (R,) hit codes, from :func:`trace`; origin: R×3 (world);
        direction: (dx, dy, dz), each (R,) (world).

    Returns:
        A dict: ``normal`` 3×R (unit, world), ``u``, ``v`` (R,) texture coordinates (metres), ``material``,
        ``semantic``, ``instance`` (R,) int64, ``tint`` 3×R, ``moving``, ``sky`` (R,) bool.
    """
    R = t.shape[0]
    N = len(prims)
    dx, dy, dz = direction
    sky = index == SKY
    reach = torch.where(sky, 1.0, t)
    px, py, pz = (origin[:, k] + reach * d for k, d in enumerate(direction))
    # defaults: the ground (asphalt or paint, normal up, world coordinates)
    normal = torch.zeros(3, R)
    normal[2] = 1.0
    u, v = px.clone(), py.clone()
    material = torch.full((R,), ASPHALT, dtype=torch.long)
    semantic = torch.full((R,), ROAD, dtype=torch.long)
    sel = (index == GROUND).nonzero()[:, 0]
    paint = street_paint(px[sel], py[sel], world.xs, world.ys, world.layout)
    material[sel] = torch.where(paint, PAINT, ASPHALT)
    semantic[sel] = torch.where(paint, LANEMARKS, ROAD)
    tint = torch.ones(3, R)
    moving = torch.zeros(R, dtype=torch.bool)
    instance = torch.full((R,), -1, dtype=torch.long)
    tinted = torch.zeros(len(MATERIALS))
    tinted[list(TINTED)] = 1.0
    kind = torch.where(index >= 0, prims.kind[index.clamp(0, max(N - 1, 0))] if N else 0, -1)
    # one gather per ray for every float attribute: rows of a 15×N table (contiguous rows, fast arithmetic)
    table = torch.cat([prims.centre.T, prims.half.T, torch.cos(prims.yaw)[None], torch.sin(prims.yaw)[None],
                       prims.anchor.T, prims.curb_strip[None], prims.tint.T]) if N else None
    for k in (BOX, CYLINDER_Z, CYLINDER_Y):
        sel = (kind == k).nonzero()[:, 0]
        if sel.numel() == 0:
            continue
        i = index[sel]
        cx, cy, cz, hx, hy, hz, c, s, ax, ay, az, strip, *rgb = table.index_select(1, i)
        lx, ly = _rotate(px[sel] - cx, py[sel] - cy, c, s)
        lz = pz[sel] - cz
        zero = torch.zeros_like(lx)
        if k == BOX:
            qx, qy, qz = lx.abs() / hx, ly.abs() / hy, lz.abs() / hz
            on_x, on_y = (qx >= qy) & (qx >= qz), (qy > qx) & (qy >= qz)
            axis = torch.where(on_x, 0, torch.where(on_y, 1, 2))
            nlx = torch.where(on_x, torch.sign(lx), zero)
            nly = torch.where(on_y, torch.sign(ly), zero)
            nlz = torch.where(on_x | on_y, zero, torch.sign(lz))
            fu = torch.where(on_x, ly + ay, lx + ax)
            fv = torch.where(on_x | on_y, lz + az, ly + ay)
        elif k == CYLINDER_Z:
            radial = torch.sqrt(lx * lx + ly * ly).clamp_min(1e-9)
            side = radial / hx >= lz.abs() / hz
            axis = torch.where(side, 0, 2)
            nlx, nly = torch.where(side, lx / radial, zero), torch.where(side, ly / radial, zero)
            nlz = torch.where(side, zero, torch.sign(lz))
            fu = torch.where(side, torch.atan2(ly, lx) * hx, lx) + ax
            fv = torch.where(side, lz + az, ly + ay)
        else:
            radial = torch.sqrt(lx * lx + lz * lz).clamp_min(1e-9)
            side = radial / hx >= ly.abs() / hy
            axis = torch.where(side, 0, 1)
            nlx, nlz = torch.where(side, lx / radial, zero), torch.where(side, lz / radial, zero)
            nly = torch.where(side, zero, torch.sign(ly))
            fu = torch.where(side, torch.atan2(lz, lx) * hx, lx) + ax
            fv = torch.where(side, ly + ay, lz + az)
        normal[0, sel] = c * nlx - s * nly
        normal[1, sel] = s * nlx + c * nly
        normal[2, sel] = nlz
        slot = i * 3 + axis
        mat = prims.material.reshape(-1)[slot]
        sem = prims.semantic.reshape(-1)[slot]
        if k == BOX:  # the curb stones along the edge of a sidewalk slab's top
            curb = (axis == 2) & (lz > 0) & (torch.minimum(hx - lx.abs(), hy - ly.abs()) < strip)
            mat, sem = torch.where(curb, CURB_STONE, mat), torch.where(curb, CURB, sem)
        u[sel], v[sel], material[sel], semantic[sel] = fu, fv, mat, sem
        weight = tinted[mat]
        tint[:, sel] = 1 + weight * (torch.stack(rgb) - 1)
        moving[sel], instance[sel] = prims.moving[i], prims.instance[i]
    # the sky: clouds on a plane 1 km up, in the direction of the ray only (at infinity)
    sel = sky.nonzero()[:, 0]
    if sel.numel():
        norm = torch.sqrt(dx[sel] ** 2 + dy[sel] ** 2 + dz[sel] ** 2)
        up = (dz[sel] / norm).clamp_min(0.02)
        u[sel], v[sel] = 1000.0 * dx[sel] / (norm * up), 1000.0 * dy[sel] / (norm * up)
        material[sel], semantic[sel] = CLOUDS, VOID
    return {"normal": normal, "u": u, "v": v, "material": material, "tint": tint, "semantic": semantic,
            "moving": moving, "instance": instance, "sky": sky}


def shade(world: World, hit: dict[str, torch.Tensor], t: torch.Tensor,
          direction: tuple[torch.Tensor, torch.Tensor, torch.Tensor], spacing: torch.Tensor) -> torch.Tensor:
    """Colour 3×R of R rays: albedo × tint × (ambient + (1 − ambient)·max(0, n·sun)) (Lambert, a fixed sun);
    the sky's gradient and clouds where nothing was hit.

    The texture is filtered to the ray's footprint t·|d|·spacing / max(|n·d̂|, 0.2) metres (``spacing``: the
    angle between neighbouring rays, (R,)), so that distant and grazing surfaces do not alias.
    """
    dx, dy, dz = direction
    norm = torch.sqrt(dx * dx + dy * dy + dz * dz)
    sky = hit["sky"]
    n = hit["normal"]
    cosine = ((n[0] * dx + n[1] * dy + n[2] * dz) / norm).abs().clamp_min(0.2)
    footprint = torch.where(sky, 200.0 * spacing, t * norm * spacing / cosine)
    albedo = world.atlas.sample(hit["material"], hit["u"], hit["v"], footprint.clamp_min(1e-6))  # 3×R
    sun = torch.tensor(SUN) / torch.tensor(SUN).norm()
    light = AMBIENT + (1 - AMBIENT) * (sun[0] * n[0] + sun[1] * n[1] + sun[2] * n[2]).clamp_min(0)
    colour = albedo * hit["tint"] * light
    elevation = (dz / norm).clamp(0, 1)
    horizon, zenith = torch.tensor([0.80, 0.86, 0.93])[:, None], torch.tensor([0.33, 0.52, 0.84])[:, None]
    sky_colour = torch.lerp(horizon, zenith, elevation.pow(0.6))
    cloud = albedo[:1] * (elevation / 0.12).clamp(0, 1)
    sky_colour = torch.lerp(sky_colour, torch.tensor([0.95, 0.95, 0.97])[:, None], cloud)
    return torch.where(sky, sky_colour, colour).clamp(0, 1)

# %% [markdown]
# **Two rays per purpose.** The range and the labels must belong to the ray through the pixel *centre*:
# that is the ray `camera.rays()` gives and the one back-projection uses, so `rays * range` lands exactly
# on the surface. The colour must be the *mean over the pixel's area*, or edges alias. Supersampling every
# pixel with s×s sub-pixel rays costs s² times the rays; but inside a surface the mip-mapped texture is
# already filtered to the pixel, and only where a pixel straddles two surfaces does it need more rays. So:
# trace the centres, find the pixels whose neighbours hit something else (another primitive, material or
# face), and supersample those (adaptive supersampling, Whitted 1980).

# %%
#| export
@dataclass(frozen=True)
class View:
    """A camera prepared for rendering: its pixel-centre rays, its sub-pixel rays and their spacing.

    Computing rays inverts the lens polynomial for every pixel; a :class:`View` does it once for all the
    frames a camera renders.

    Attributes:
        camera: the camera batch (CPU, float32); supersample: sub-pixel rays per pixel side, s.
        adaptive: supersample only the pixels at an edge between surfaces (see :func:`render`).
        rays: B×3×H×W pixel-centre rays; spacing: B×H×W angle between neighbouring ones (rad).
        fine_rays: B×3×(sH)×(sW) sub-pixel rays, the rays of ``camera.resize(s·W, s·H)`` (sub-pixel j of
            pixel u is at u + (j + ½)/s − ½); fine_spacing: their spacing.
        inside: B×H×W bool, pixels inside the lens's field of view.
    """

    camera: FisheyeCamera | PinholeCamera
    supersample: int
    adaptive: bool
    rays: torch.Tensor
    spacing: torch.Tensor
    fine_rays: torch.Tensor
    fine_spacing: torch.Tensor
    inside: torch.Tensor

    @staticmethod
    def of(camera, supersample: int = 2, adaptive: bool = True) -> View:
        if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
            raise ValueError(f"supersample: expected an integer ≥ 1, got {supersample!r}")
        if not isinstance(camera, (FisheyeCamera, PinholeCamera)):
            raise ValueError(f"camera: expected a FisheyeCamera or PinholeCamera, got {type(camera).__name__}")
        if camera.device.type != "cpu" or camera.dtype != torch.float32:
            camera = camera.to(device="cpu", dtype=torch.float32)
        B, H, W = camera.batch_size, camera.height, camera.width
        fine = camera if supersample == 1 else camera.resize(W * supersample, H * supersample)
        inside = camera.fov_mask()[:, 0] if isinstance(camera, FisheyeCamera) else torch.ones(B, H, W, dtype=torch.bool)
        rays, fine_rays = camera.rays().detach(), fine.rays().detach()
        return View(camera, supersample, adaptive, rays, _angular_spacing(rays), fine_rays,
                    _angular_spacing(fine_rays), inside)


def _shade_rays(world: World, prims: Primitives, t: torch.Tensor, index: torch.Tensor, origins: torch.Tensor,
                directions: tuple[torch.Tensor, ...], spacing: torch.Tensor,
                chunk: int = 1 << 15) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Colour 3×R and labels (``semantic``, ``moving``, ``instance``, ``key``: what the ray hit, to find
    edges) of R rays, in chunks small enough to stay in the cache."""
    colours, labels = [], {"semantic": [], "moving": [], "instance": [], "key": []}
    for start in range(0, t.shape[0], chunk):
        part = slice(start, start + chunk)
        d = tuple(c[part] for c in directions)
        hit = surface(world, prims, t[part], index[part], origins[part], d)
        colours.append(shade(world, hit, t[part], d, spacing[part]))
        n = hit["normal"]
        face = (n[0] > 0.5).long() + 2 * (n[0] < -0.5) + 4 * (n[1] > 0.5) + 8 * (n[1] < -0.5) + 16 * (n[2] > 0.5)
        labels["key"].append(((index[part] + 3) << 12) | (hit["material"] << 6) | face)
        for name in ("semantic", "moving", "instance"):
            labels[name].append(hit[name])
    return torch.cat(colours, 1), {k: torch.cat(v) for k, v in labels.items()}


def edge_pixels(key: torch.Tensor) -> torch.Tensor:
    """B×H×W bool: pixels whose key (what the centre ray hit: primitive, material, face) differs from one of
    their four neighbours', i.e. whose area may cover more than one surface."""
    edge = torch.zeros_like(key, dtype=torch.bool)
    horizontal = key[:, :, 1:] != key[:, :, :-1]
    vertical = key[:, 1:, :] != key[:, :-1, :]
    edge[:, :, 1:] |= horizontal
    edge[:, :, :-1] |= horizontal
    edge[:, 1:, :] |= vertical
    edge[:, :-1, :] |= vertical
    return edge


def _edge_bundles(edge: torch.Tensor, tile: int = 8, per_bundle: int = 16) -> tuple[torch.Tensor, ...]:
    """Group the edge pixels of B×H×W ``edge`` into bundles of ``per_bundle`` pixels from one tile×tile
    tile each (so that a bundle's rays are close in angle and cull well).

    Returns:
        (b, v, u) of the E edge pixels, and slots: K×per_bundle indices into them (a bundle's unused slots
        repeat its first pixel).
    """
    B, H, W = edge.shape
    b, v, u = edge.nonzero(as_tuple=True)
    tile_id = (b * (H // tile + 1) + v // tile) * (W // tile + 1) + u // tile
    order = torch.argsort(tile_id, stable=True)
    b, v, u, tile_id = b[order], v[order], u[order], tile_id[order]
    _, counts = torch.unique_consecutive(tile_id, return_counts=True)
    rank = torch.arange(len(tile_id)) - (torch.cumsum(counts, 0) - counts).repeat_interleave(counts)
    bundles = (counts + per_bundle - 1) // per_bundle
    bundle = (torch.cumsum(bundles, 0) - bundles).repeat_interleave(counts) + rank // per_bundle
    slots = torch.full((int(bundles.sum()), per_bundle), -1, dtype=torch.long)
    slots[bundle, rank % per_bundle] = torch.arange(len(tile_id))
    slots = torch.where(slots < 0, slots[:, :1], slots)
    return b, v, u, slots


def render(world: World, camera, time: float, supersample: int = 2, max_range: float = 200.0) -> Render:
    """Ray-cast ``world`` at ``time`` through every camera of the batch ``camera`` (or a prepared :class:`View`).

    Labels and range come from one ray through each pixel centre (``camera.rays()``), so that
    ``back_project(range_map, camera)`` gives the exact surface points. The range is the ray parameter
    along the camera's own rays: distance for unit-norm fisheye rays, depth for z = 1 pinhole rays.

    Colour is anti-aliased twice. Inside a surface, textures are mip-filtered to the pixel's footprint.
    Where a pixel may see more than one surface (an edge: its centre ray hit another primitive, material or
    face than a neighbour's, :func:`edge_pixels`), it is the mean of s×s sub-pixel rays (s = supersample),
    a box filter over the pixel: adaptive supersampling (Whitted, CACM 1980), the same image as
    supersampling every pixel wherever one surface covers the pixel, at a fraction of the rays.
    ``View.of(camera, s, adaptive=False)`` supersamples every pixel.

    Args:
        world: the world; camera: a ``FisheyeCamera`` or ``PinholeCamera`` batch, or a :class:`View` (then
            ``supersample`` is the view's); time: seconds.
        supersample: sub-pixel rays per pixel side (≥ 1); max_range: ranges beyond it are written 0.

    Returns:
        A :class:`Render` (its tensors on the CPU, float32).
    """
    view = camera if isinstance(camera, View) else View.of(camera, supersample)
    camera = view.camera
    B, H, W = camera.batch_size, camera.height, camera.width
    s = view.supersample
    pose = world.world_from_camera(camera, time).to(torch.float32)  # B×4×4
    R, origin = pose[:, :3, :3], pose[:, :3, 3]
    prims = world.primitives_at(time)

    def cast(rays: torch.Tensor, spacing: torch.Tensor) -> tuple[torch.Tensor, dict]:
        directions = torch.einsum("bij,bjhw->bihw", R, rays)
        t, index = trace(prims, origin, directions, tile=bundle_side(rays.shape[2], rays.shape[3]))
        flat = tuple(directions[:, k].reshape(-1) for k in range(3))
        origins = origin.repeat_interleave(rays.shape[2] * rays.shape[3], dim=0)
        colour, labels = _shade_rays(world, prims, t.reshape(-1), index.reshape(-1), origins, flat, spacing.reshape(-1))
        return t.reshape(-1), index.reshape(-1), colour, labels

    t, index, colour, labels = cast(view.rays, view.spacing)
    inside = view.inside
    range_map = torch.where((index != SKY) & (t <= max_range), t, 0.0).reshape(B, H, W) * inside
    semantic = labels["semantic"].reshape(B, H, W) * inside
    moving = labels["moving"].reshape(B, H, W) & inside
    instance = torch.where(inside, labels["instance"].reshape(B, H, W), -1)
    image = colour.reshape(3, B, H, W).transpose(0, 1).contiguous()
    if s > 1 and not view.adaptive:
        _, _, fine, _ = cast(view.fine_rays, view.fine_spacing)
        image = F.avg_pool2d(fine.reshape(3, B, H * s, W * s).transpose(0, 1), s)
    elif s > 1:
        b, v, u, slots = _edge_bundles(edge_pixels(labels["key"].reshape(B, H, W)) & inside)
        if slots.numel():
            K, per = slots.shape
            i, j = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
            rows = (s * v[slots])[..., None] + i.reshape(-1)  # K×per×s²: the sub-pixel rays of each pixel
            cols = (s * u[slots])[..., None] + j.reshape(-1)
            cams = b[slots][..., None].expand_as(rows)
            rays = view.fine_rays.permute(0, 2, 3, 1)[cams, rows, cols]  # K×per×s²×3, camera frame
            directions = torch.einsum("kij,kpsj->ikps", R[cams[:, 0, 0]], rays).reshape(3, K, per * s * s)
            t_fine, index_fine = trace_bundles(prims, origin, cams[:, 0, 0], *directions)
            flat = tuple(d.reshape(-1) for d in directions)
            origins = origin[cams.reshape(-1)]
            spacing = view.fine_spacing[cams, rows, cols].reshape(-1)
            fine, _ = _shade_rays(world, prims, t_fine.reshape(-1), index_fine.reshape(-1), origins, flat, spacing)
            mean = fine.reshape(3, K * per, s * s).mean(2)  # 3×(K·per)
            image[b[slots].reshape(-1), :, v[slots].reshape(-1), u[slots].reshape(-1)] = mean.T
    image = image * inside[:, None]
    return Render(image.contiguous(), range_map[:, None].contiguous(), semantic.long(), moving, instance)

# %% [markdown]
# ## 8 · A street through four fisheye lenses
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

CLASS_COLOURS = np.array([[0, 0, 0], [128, 64, 128], [255, 255, 255], [250, 170, 30], [220, 20, 60],
                          [255, 0, 0], [0, 0, 142], [119, 11, 32], [0, 60, 100], [220, 220, 0]]) / 255
distance_scale = ScalarMappable(Normalize(0, 40), "turbo")
fig, axes = plt.subplots(2, 3, figsize=(14, 7.4), layout="constrained")
for row, b in enumerate((0, 1)):
    image = frame.image[b].permute(1, 2, 0).numpy()
    distance = frame.range_map[b, 0].numpy()
    coloured = distance_scale.to_rgba(distance)[..., :3]
    axes[row, 0].imshow(image)
    axes[row, 1].imshow(np.where((distance > 0)[..., None], 0.3 * image + 0.7 * coloured, image))
    axes[row, 2].imshow(0.4 * image + 0.6 * CLASS_COLOURS[frame.semantic[b].numpy()])
    for ax, title in zip(axes[row], ("image", "distance overlay", "class overlay")):
        ax.set_title(f"{WOODSCAPE_CAMERAS[b]}: {title}")
        ax.axis("off")
fig.colorbar(distance_scale, ax=axes[:, 1], shrink=0.7, label="distance along the ray (m)", location="bottom")
handles = [Rectangle((0, 0), 1, 1, fc=CLASS_COLOURS[i], ec="0.5") for i in range(10)]
axes[1, 2].legend(handles, CLASS_NAMES, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=5, fontsize=8)
plt.show()

# %% [markdown]
# **The obvious way, and the good one.** The obvious vectorised ray caster tests every ray against every
# primitive; the bundled one only the overlapping pairs. Both must give the same image:

# %%
def trace_everything(prims: Primitives, origin: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The obvious vectorised ray caster: every ray of one image (3×H×W) against every primitive."""
    flat = directions.reshape(3, 1, -1)
    best, best_index = torch.full((flat.shape[2],), MISS), torch.full((flat.shape[2],), SKY)
    for kind in (BOX, CYLINDER_Z, CYLINDER_Y):
        rows = (prims.kind == kind).nonzero()[:, 0]
        d = tuple(flat[k].expand(len(rows), -1) for k in range(3))
        t = primitive_hits(kind, origin - prims.centre[rows], d, prims, rows)  # N_kind × rays
        t_min, which = t.min(dim=0)
        closer = t_min < best
        best, best_index = torch.where(closer, t_min, best), torch.where(closer, rows[which], best_index)
    ground = torch.where(flat[2, 0] < 0, -origin[2] / flat[2, 0], MISS)
    best_index = torch.where(ground < best, GROUND, best_index)
    best = torch.minimum(best, ground)
    return torch.where(best >= 1e6, MISS, best), torch.where(best >= 1e6, SKY, best_index)


small = woodscape_camera("FV", 64, 48)
pose = world.world_from_camera(small, 2.0).float()
directions = torch.einsum("ij,jhw->ihw", pose[0, :3, :3], small.rays()[0])
prims = world.primitives_at(2.0)
start = time.perf_counter()
t_all, index_all = trace_everything(prims, pose[0, :3, 3], directions)
obvious = time.perf_counter() - start
start = time.perf_counter()
t_bundled, index_bundled = trace(prims, pose[:, :3, 3], directions[None])
bundled = time.perf_counter() - start
assert torch.equal(index_bundled.reshape(-1), index_all)
assert torch.allclose(t_bundled.reshape(-1), t_all)
print(f"64×48 rays, {len(prims)} primitives: every pair {obvious * 1000:.0f} ms, bundled {bundled * 1000:.0f} ms "
      f"({obvious / bundled:.0f}× faster), identical hits")

# %% [markdown]
# And adaptive supersampling against supersampling every pixel: the images agree (the differences are a
# texture filtered once to the pixel instead of four times to a quarter pixel, and sub-pixel poles), at a
# fraction of the rays.

# %%
fv = woodscape_camera("FV", 320, 240)
adaptive_view, full_view = View.of(fv, 2), View.of(fv, 2, adaptive=False)
start = time.perf_counter()
adaptive_frame = render(world, adaptive_view, 2.0)
adaptive_time = time.perf_counter() - start
start = time.perf_counter()
full_frame = render(world, full_view, 2.0)
full_time = time.perf_counter() - start
difference = (adaptive_frame.image - full_frame.image).abs()
print(f"adaptive {adaptive_time:.2f} s, every pixel {full_time:.2f} s; mean |difference| {difference.mean():.4f}, "
      f"99th percentile {difference.flatten().quantile(0.99):.3f}")
assert difference.mean() < 0.01

# %% [markdown]
# ## 9 · The drive from above
#
# A bird's-eye view of the world around one drive: buildings, sidewalks, parked cars, the ego vehicle's
# path and the path of every agent over the same four seconds (an arrow per moving agent, in its direction
# of travel; standing pedestrians are dots). This drive turns: `World.generate(..., first_turn=10.0)`
# makes the route take its first crossing as a turn whose arc begins 10 m into the drive. It is the world
# that `sample_pair(..., seed=7, curve=True)` renders in §10 (at 30 km/h the turn begins 1.2 s in).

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
# ## 10 · Frame pairs, and a check that the ground truth agrees with itself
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
# $$\mathbf X = D_t(p)\,\mathbf r(p), \qquad p' = \pi\big(T_{t\to t-1}\mathbf X\big), \qquad
#   I_{t-1}(p') \approx I_t(p), \qquad D_{t-1}(p') \approx \lVert T_{t\to t-1}\mathbf X\rVert .$$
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
assert result["judged"] > 0.6
assert result["colour"] < 0.03
assert result["distance"] < 0.01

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
    assert checked["judged"] > 0.6 and checked["colour"] < 0.03 and checked["distance"] < 0.01
print(f"|T_t→t+1 · T_t→t−1 − I| ≤ {float(closure.abs().max()):.1e}")
assert abs(angle - abs(yaw_step)) < 1e-5 and angle > math.radians(1.5)
assert abs(float(axis @ up) - math.copysign(1.0, yaw_step)) < 1e-4
assert float(closure.abs().max()) < 1e-5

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
assert pair.moving.any() and result["consistent static"] > 0.95 and result["consistent moving"] < 0.5

# %% [markdown]
# ## 11 · On disk: WoodScape and KITTI layouts
#
# `syndist generate` writes drives in **WoodScape's layout** (`DESIGN.md`): per sample and camera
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
#| export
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


def _write_png(path: Path, array: np.ndarray) -> None:
    """Write a PNG (uint8 H×W×3 RGB → BGR on disk, or uint8/uint16 H×W) with fixed settings: same bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3:
        array = np.ascontiguousarray(array[..., ::-1])
    if not cv2.imwrite(str(path), array, [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise OSError(f"{path}: could not write the image")


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def to_uint8(image: torch.Tensor) -> np.ndarray:
    """3×H×W float in [0, 1] → H×W×3 uint8 (round to nearest)."""
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()


def encode_range(range_map: torch.Tensor) -> np.ndarray:
    """1×H×W metres → H×W uint16 metres × 256 (KITTI's depth encoding); 0 = no value, and values that do
    not fit (≥ 256 m) become 0 too."""
    code = torch.round(range_map[0].double() * 256)
    code = torch.where((code > 0) & (code < 65536), code, 0)
    return code.to(torch.int32).numpy().astype(np.uint16)


def _splits(sequences: int) -> dict[str, list[int]]:
    """Sequences of each split: the last is test, the one before val, the rest train (as many as exist)."""
    order = list(range(sequences))
    if sequences >= 3:
        return {"train": order[:-2], "val": [order[-2]], "test": [order[-1]]}
    if sequences == 2:
        return {"train": [0], "val": [1]}
    return {"train": [0]}


def _frame_times(config: GenerateConfig, count: int) -> tuple[list[int], list[float]]:
    """Microsecond offsets (integers, as written) and the matching times (s) of ``count`` frames."""
    offsets = [round(config.start_time * 1e6) + k * FRAME_INTERVAL_US for k in range(count)]
    return offsets, [o * 1e-6 for o in offsets]


def generate_dataset(config: GenerateConfig) -> Path:
    """Render ``config.sequences`` drives and write them in the WoodScape or the KITTI raw layout.

    Deterministic: the same configuration writes the same bytes (seeded worlds, fixed PNG settings, JSON
    with sorted keys). See the chapter for the layouts; ``README`` files are not written.

    Returns:
        The output folder.
    """
    from tqdm.auto import tqdm

    config.validate()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    per_sequence = (config.frames + 1) * len(config.cameras) if config.layout == "woodscape" else config.frames + 2
    with tqdm(total=config.sequences * per_sequence, desc=f"syndist generate ({config.layout})", unit="image") as bar:
        writer = _write_woodscape_sequence if config.layout == "woodscape" else _write_kitti_sequence
        records = [writer(config, out, sequence, bar) for sequence in range(config.sequences)]
    for split, sequences in _splits(config.sequences).items():
        lines = [line for s in sequences for line in records[s]]
        (out / f"{split}.txt").write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    summary = {"config": {k: (list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Path) else v)
                          for k, v in dataclasses.asdict(config).items() if k != "out"},
               "generator": "syndist.scenes.generate_dataset", "frame_interval_us": FRAME_INTERVAL_US,
               "splits": _splits(config.sequences),
               "cameras": "FV is WoodScape's real front calibration; MVL, MVR and RV are synthetic",
               "classes": list(CLASS_NAMES)}
    _write_json(out / "synthetic.json", summary)
    return out


def _write_woodscape_sequence(config: GenerateConfig, out: Path, sequence: int, bar) -> list[str]:
    """One drive in the WoodScape layout; returns its split-file lines ``NNNNN_CAM.png``."""
    offsets, times = _frame_times(config, config.frames + 1)
    world = World.generate(config.seed + sequence, duration=times[-1] + 0.5, speed_kmh=config.speed_kmh,
                           speed_variation=config.speed_variation, moving_objects=config.moving_objects,
                           agents=18, first_turn=config.first_turn)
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
                _write_png(out / "rgb_images" / f"{stem}.png", to_uint8(frame.image[0]))
                _write_png(out / "previous_images" / f"{stem}_prev.png", to_uint8(previous[0].image[0]))
                _write_png(out / "semantic_annotations" / "gtLabels" / f"{stem}.png",
                           frame.semantic[0].to(torch.uint8).numpy())
                _write_png(out / "motion_annotations" / "gtLabels" / f"{stem}.png",
                           frame.moving[0].to(torch.uint8).numpy())
                _write_png(out / "distance_gt" / f"{stem}.png", encode_range(frame.range_map[0]))
                _write_json(out / "calibration_data" / "calibration" / f"{stem}.json", calibration)
                _write_json(out / "vehicle_data" / "rgb_images" / f"{stem}.json", vehicle)
                _write_json(out / "vehicle_data" / "previous_images" / f"{stem}.json", previous[1])
                pose = relative_pose(world, camera, instant, previous[2])[0]
                _write_json(out / "pose_gt" / f"{stem}.json", {"T_prev_from_current": pose.tolist()})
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
#| export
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
    offsets, times = _frame_times(config, count)
    world = World.generate(config.seed + sequence, duration=times[-1] + 0.5, speed_kmh=config.speed_kmh,
                           speed_variation=config.speed_variation, moving_objects=config.moving_objects,
                           agents=18, first_turn=config.first_turn)
    camera = kitti_camera(config.width, config.height)
    view = View.of(camera, config.supersample)
    drive = f"{KITTI_DATE}_drive_{sequence + 1:04d}_sync"
    root = out / KITTI_DATE / drive
    P = camera.K[0].double()
    P_rect = [float(P[0, 0]), 0.0, float(P[0, 2]), 0.0, 0.0, float(P[1, 1]), float(P[1, 2]), 0.0, 0.0, 0.0, 1.0, 0.0]
    calib = [
        "calib_time: 01-Jan-2026 00:00:00 (synthetic: syndist.scenes.kitti_camera)",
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
        _write_png(root / "image_02" / "data" / f"{k:010d}.png", to_uint8(frame.image[0]))
        _write_png(root / "proj_depth" / "groundtruth" / "image_02" / f"{k:010d}.png", encode_range(frame.range_map[0]))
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
            _write_json(root / "pose_gt" / f"{k:010d}.json", {"T_prev_from_current": pose.tolist()})
        stamps.append(_kitti_timestamp(base_ns + offset * 1000))
        bar.update(1)
    for folder in ("oxts", "image_02"):
        (root / folder / "timestamps.txt").write_text("".join(s + "\n" for s in stamps), encoding="utf-8")
    return [f"{KITTI_DATE}/{drive} {k:010d} l" for k in range(1, count - 1)]

# %% [markdown]
# ## 12 · Reading: `syndist.data`
#
# The readers work on the real datasets and on ours alike. They are strict: a missing calibration or
# vehicle file, a truncated PNG, an image whose size disagrees with its calibration, a vehicle file without
# `ego_speed`, an empty split, each raises an error that names the file. Skipping is only on request.
#
# WoodScape images are cropped before use to remove the ego vehicle's bumper and body (the paper, Sec. 5:
# *"we crop it to 1024×512 to remove the vehicle's bumper, shadow, and other artifacts"*). We use the
# per-camera boxes of WoodScape's own OmniDet loader (defined on 1280×966, scaled to the image), and crop
# the *camera* with the image (`FisheyeCamera.crop`, then `.resize`), so intrinsics and pixels stay
# together. Odometry is the speed times the time between the frames, as the paper's scale recovery uses.

# %%
#| export data
"""Readers for the WoodScape and KITTI raw layouts (real or synthetic), and a collate for mixed cameras
(chapter 02).

Every problem with the files raises an error that names the path: a missing calibration or vehicle file,
an unreadable or truncated PNG, an image whose size disagrees with its calibration, a vehicle JSON with a
missing field, an empty split. Nothing is skipped unless ``skip_missing=True`` is asked for.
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

WOODSCAPE_CAMERAS = ("FV", "MVL", "MVR", "RV")
WOODSCAPE_SIZE = (1280, 966)
WOODSCAPE_CROPS = {"FV": (114, 110, 1176, 610), "MVL": (343, 5, 1088, 411), "MVR": (185, 5, 915, 425),
                   "RV": (186, 203, 1105, 630)}
"""Per-camera crop boxes (left, top, right, bottom) on the 1280×966 originals that remove the ego
vehicle's bumper and body: OmniDet's values for WoodScape's first car (``woodscape_loader.py`` in
github.com/valeoai/WoodScape, ``cropped_coords["Car1"]``). They are scaled with the image size."""
NUM_CLASSES = 10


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

# %%
#| export data
_WOODSCAPE_NAME = re.compile(r"^(\d+)_(FV|MVL|MVR|RV)(?:\.png)?$")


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

    Args:
        root: the dataset folder.
        split: None (every image in ``rgb_images``), a split name (``root/{split}.txt``) or a path to a
            split file with lines like ``00012_FV.png``.
        cameras: which cameras to keep.
        size: (W, H) to resize to after cropping, or None to keep the cropped size.
        crop: True for WoodScape's per-camera boxes (:data:`WOODSCAPE_CROPS`, scaled to the image), False for
            none, or a dict camera → (left, top, right, bottom) on the 1280×966 originals.
        skip_missing: drop, at construction, samples whose required files are missing (otherwise an error).
    """

    def __init__(self, root, split: str | Path | None = None, cameras: Sequence[str] = WOODSCAPE_CAMERAS,
                 size: tuple[int, int] | None = (512, 256), crop: bool | Mapping = True,
                 skip_missing: bool = False) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset folder")
        unknown = [c for c in cameras if c not in WOODSCAPE_CAMERAS]
        if unknown:
            raise ValueError(f"cameras: expected some of {', '.join(WOODSCAPE_CAMERAS)}, got {list(cameras)}")
        if size is not None and (len(size) != 2 or any(int(s) <= 0 for s in size)):
            raise ValueError(f"size: expected (width, height) > 0, got {size!r}")
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.crops = dict(WOODSCAPE_CROPS) if crop is True else {} if crop is False else dict(crop)
        names = self._names(split)
        names = [n for n in names if n.split("_")[1] in cameras]
        if skip_missing:
            names = [n for n in names if all(p.is_file() for p in self._required(n))]
        if not names:
            where = self.root / "rgb_images" if split is None else self._split_path(split)
            raise DatasetError(f"{where}: no samples (cameras {', '.join(cameras)})")
        self.names = names

    def _split_path(self, split) -> Path:
        path = Path(split)
        return path if path.suffix == ".txt" or path.is_file() else self.root / f"{split}.txt"

    def _names(self, split) -> list[str]:
        if split is None:
            folder = self.root / "rgb_images"
            if not folder.is_dir():
                raise DatasetError(f"{folder}: no such folder")
            stems = sorted(p.stem for p in folder.glob("*.png"))
            return [s for s in stems if _WOODSCAPE_NAME.match(s)]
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
            names.append(f"{match[1]}_{match[2]}")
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

    def displacement(self, name: str) -> float:
        """Metres driven between the previous and the current frame of ``name``: ½(v₀ + v₁)·(t₁ − t₀)."""
        current_path = self.root / "vehicle_data" / "rgb_images" / f"{name}.json"
        previous_path = self.root / "vehicle_data" / "previous_images" / f"{name}.json"
        current, previous = read_json(current_path, "vehicle data"), read_json(previous_path, "vehicle data")
        t1, t0 = _field(current, "timestamp", current_path), _field(previous, "timestamp", previous_path)
        v1, v0 = _field(current, "ego_speed", current_path), _field(previous, "ego_speed", previous_path)
        return 0.5 * (v0 + v1) / 3.6 * (t1 - t0) * 1e-6

    def __getitem__(self, index: int) -> dict:
        name = self.names[index]
        camera_name = name.split("_")[1]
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
        if camera_name in self.crops:
            l, t, w, h = crop_box(self.crops[camera_name], camera.width, camera.height)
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


def collate(items: Sequence[dict]) -> dict:
    """Batch dataset items: tensors are stacked, cameras joined with ``FisheyeCamera.cat`` /
    ``PinholeCamera.cat`` (a batch may mix intrinsics, not image sizes), other values listed.

    Keys missing from some items (``distance_gt`` of a real sample) are dropped from the batch.
    """
    if not items:
        raise ValueError("items: expected at least one item, got an empty list")
    keys = [k for k in items[0] if all(k in item for item in items)]
    batch = {}
    for key in keys:
        values = [item[key] for item in items]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"{key}: expected one shape in the batch, got {sorted(shapes)}")
            batch[key] = torch.stack(values)
        elif isinstance(values[0], (FisheyeCamera, PinholeCamera)):
            batch[key] = type(values[0]).cat(values)
        else:
            batch[key] = values
    return batch

# %%
#| export data
_OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af",
                "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat",
                "numsats", "posmode", "velmode", "orimode")
"""The 30 values of a KITTI OXTS line, in order (``vf``: forward velocity, m/s)."""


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


class KittiRawDataset(torch.utils.data.Dataset):
    """Samples of a KITTI raw folder (the real one, or ``syndist generate --layout kitti``): camera 2.

    Reads ``DATE/calib_cam_to_cam.txt`` (``P_rect_02``, ``S_rect_02``), ``DATE/DRIVE/image_02/data/*.png``,
    ``DATE/DRIVE/oxts/data/*.txt`` (forward speed ``vf``, m/s) and ``oxts/timestamps.txt``, and when present
    the depth annotation ``DATE/DRIVE/proj_depth/groundtruth/image_02/*.png`` (uint16, metres × 256) and
    ``DATE/DRIVE/pose_gt/*.json``.

    Each item: ``image``, ``image_prev``, ``image_next`` (3×H×W float), ``camera`` (a :class:`PinholeCamera`
    batch of one, resized like the images), ``displacement`` and ``displacement_next`` (metres driven from
    the previous frame and to the next one, ½(v₀ + v₁)·Δt), ``name`` (``"DATE/DRIVE 0000000005"``), and
    ``depth_gt`` (1×H×W metres, 0 = none) and ``pose_gt`` (4×4, previous ← current) when present.

    Args:
        root: the folder holding the date folders.
        split: None (every frame that has both neighbours) or a split file (name ``root/{split}.txt`` or a
            path) with lines ``DATE/DRIVE FRAME [l|r]``.
        size: (W, H) to resize to, or None.
        skip_missing: drop samples whose files are missing instead of raising.
    """

    def __init__(self, root, split: str | Path | None = None, size: tuple[int, int] | None = None,
                 skip_missing: bool = False) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset folder")
        self.size = None if size is None else (int(size[0]), int(size[1]))
        if split is None:
            samples = []
            for image_folder in sorted(self.root.glob("*/*_sync/image_02/data")):
                drive = image_folder.parent.parent
                frames = sorted(int(p.stem) for p in image_folder.glob("*.png") if p.stem.isdigit())
                present = set(frames)
                samples += [(f"{drive.parent.name}/{drive.name}", f) for f in frames
                            if f - 1 in present and f + 1 in present]
            where = self.root
        else:
            path = Path(split)
            path = path if path.suffix == ".txt" or path.is_file() else self.root / f"{split}.txt"
            if not path.is_file():
                raise DatasetError(f"{path}: no such split file")
            samples = []
            for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
                parts = line.split()
                if not parts:
                    continue
                if len(parts) < 2 or not parts[1].isdigit():
                    raise DatasetError(f"{path}:{number}: expected 'DATE/DRIVE FRAME [l|r]', got {line!r}")
                samples.append((parts[0], int(parts[1])))
            where = path
        if skip_missing:
            samples = [s for s in samples if all(p.is_file() for p in self._required(*s))]
        if not samples:
            raise DatasetError(f"{where}: no samples (frames with a previous and a next image)")
        self.samples = samples

    def _required(self, drive: str, frame: int) -> list[Path]:
        folder = self.root / drive
        paths = [folder / "image_02" / "data" / f"{f:010d}.png" for f in (frame - 1, frame, frame + 1)]
        paths += [folder / "oxts" / "data" / f"{f:010d}.txt" for f in (frame - 1, frame, frame + 1)]
        return paths + [folder / "oxts" / "timestamps.txt", folder.parent / "calib_cam_to_cam.txt"]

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

    def camera(self, drive: str) -> PinholeCamera:
        """Camera 2 of ``drive`` from ``P_rect_02`` (at the size ``S_rect_02`` says)."""
        path = self.root / drive.split("/")[0] / "calib_cam_to_cam.txt"
        calib = read_kitti_calibration(path)
        if len(calib.get("P_rect_02", [])) != 12:
            raise DatasetError(f"{path}: missing or malformed P_rect_02 (expected 12 numbers)")
        if len(calib.get("S_rect_02", [])) != 2:
            raise DatasetError(f"{path}: missing or malformed S_rect_02 (expected width and height)")
        P = calib["P_rect_02"]
        width, height = (int(round(v)) for v in calib["S_rect_02"])
        return PinholeCamera(P[0], P[5], P[2], P[6], width, height)

    def __getitem__(self, index: int) -> dict:
        drive, frame = self.samples[index]
        camera = self.camera(drive)
        calib_path = self.root / drive.split("/")[0] / "calib_cam_to_cam.txt"
        images = []
        for f in (frame - 1, frame, frame + 1):
            path = self.root / drive / "image_02" / "data" / f"{f:010d}.png"
            array = read_png(path, cv2.IMREAD_COLOR)
            if array.shape[:2] != (camera.height, camera.width):
                raise DatasetError(f"{path}: image is {array.shape[1]}×{array.shape[0]}, but {calib_path} "
                                   f"(S_rect_02) says {camera.width}×{camera.height}")
            images.append(array)
        stamps = self._times(drive)
        stamps_path = self.root / drive / "oxts" / "timestamps.txt"
        if len(stamps) <= frame + 1:
            raise DatasetError(f"{stamps_path}: {len(stamps)} timestamps, frame {frame + 1} needs one")
        times = [_kitti_time(stamps[f], stamps_path, f + 1) for f in (frame - 1, frame, frame + 1)]
        speeds = [self._speed(drive, f) for f in (frame - 1, frame, frame + 1)]
        extras = {}
        depth_path = self.root / drive / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png"
        if depth_path.is_file():
            depth = read_png(depth_path)
            if depth.shape != (camera.height, camera.width):
                raise DatasetError(f"{depth_path}: expected a {camera.width}×{camera.height} depth map, "
                                   f"got {depth.shape[1]}×{depth.shape[0]}")
            extras["depth_gt"] = depth
        if self.size is not None:
            camera = camera.resize(*self.size)
            images = [_resize(a, self.size, False) for a in images]
            extras = {k: _resize(a, self.size, True) for k, a in extras.items()}
        item = {
            "image_prev": image_tensor(images[0]), "image": image_tensor(images[1]),
            "image_next": image_tensor(images[2]),
            "camera": camera, "name": f"{drive} {frame:010d}",
            "displacement": torch.tensor(0.5 * (speeds[0] + speeds[1]) * (times[1] - times[0])),
            "displacement_next": torch.tensor(0.5 * (speeds[1] + speeds[2]) * (times[2] - times[1])),
        }
        if "depth_gt" in extras:
            item["depth_gt"] = decode_range(extras["depth_gt"])
        pose_path = self.root / drive / "pose_gt" / f"{frame:010d}.json"
        if pose_path.is_file():
            item["pose_gt"] = _pose(pose_path)
        return item

# %% [markdown]
# Write a tiny dataset in both layouts to a temporary folder, read it back, and batch two cameras with
# different intrinsics:

# %%
from syndist.data import WOODSCAPE_CROPS, KittiRawDataset, WoodScapeDataset, collate, crop_box

scratch = Path(tempfile.mkdtemp(prefix="syndist_02_"))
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
assert torch.allclose(batch["displacement"], batch["pose_gt"][:, :3, 3].norm(dim=1), rtol=0.01)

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
# ## Summary
#
# - The photometric assumption holds when colour belongs to the surface: textures in world (or object)
#   coordinates, Lambertian shading, a fixed sun. Mip-mapped textures and supersampling at edges keep
#   aliasing from breaking it again. On static, unoccluded pixels the warped previous frame matches the
#   current one to a few thousandths; on moving objects it does not, which is chapter 07's problem.
# - A ray cast along `camera.rays()` without normalising returns the range each model needs: distance for
#   unit fisheye rays, depth for $z=1$ pinhole rays.
# - Vectorised ray casting is closed-form intersections written branch-free, plus culling: bundles of
#   neighbouring rays are tested only against primitives in their angular range, and one `scatter_reduce`
#   over packed (distance, index) keys finds each ray's nearest hit.
# - The drive is exact: arcs and lines in closed form, speed integrated in closed form, so `pose_gt` and
#   speed × Δt agree to float precision on straight driving, and in a turn the pose rotates by exactly the
#   yaw rate × Δt. `sample_pair(..., curve=True)` gives pairs in a turn, `with_next=True` adds frame
#   $t+1$ with $T_{t\to t+1}$, and the warp check holds towards both neighbours.
# - `syndist generate` writes WoodScape and KITTI layouts byte-for-byte reproducibly; `syndist.data` reads
#   them (and the real datasets), crops WoodScape's body-free boxes together with the cameras, and
#   batches mixed intrinsics.
#
# ## References
#
# - V. Ravi Kumar et al. *SynDistNet*, WACV 2021 (Eq. 2; Sec. 3.4 on dynamic objects; Sec. 5 on cropping).
# - S. Yogamani et al. *WoodScape*, ICCV 2019; the OmniDet loader's crop boxes, github.com/valeoai/WoodScape.
# - T. L. Kay, J. T. Kajiya. *Ray tracing complex scenes.* SIGGRAPH 1986 (the slab test).
# - L. Williams. *Pyramidal parametrics.* SIGGRAPH 1983 (mip maps).
# - T. Whitted. *An improved illumination model for shaded display.* CACM 1980 (adaptive supersampling).
# - A. Geiger, P. Lenz, C. Stiller, R. Urtasun. *Vision meets robotics: the KITTI dataset.* IJRR 2013.
#
# ## Exercise
#
# `exercises/02_synthetic_world.py`: write the ray–sphere intersection in the same branch-free style and
# check it against ray marching; then recover a sample's displacement from its two vehicle files and
# compare it with the ground-truth pose.
