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
# # A · Building the synthetic world
#
# Chapter 02 uses a synthetic street world for its frame pairs, its ground-truth check and its moving
# objects. This appendix builds it, piece by piece, each piece checked against an independent reference:
#
# 1. the street layout, as numbers in one frozen dataclass;
# 2. appearance that does not depend on the viewer: tileable textures in the surfaces' own coordinates, mip
#    maps against aliasing, Lambertian shading with a fixed sun;
# 3. rays and primitives: closed-form, branch-free intersections with boxes and cylinders (the slab test),
#    checked against ray marching;
# 4. many rays against many primitives: bundles of rays culled against primitives by angle, and one
#    `scatter_reduce` for the nearest hit;
# 5. the drive: an exact route of straights and arcs, the city, and agents placed where the cameras look;
# 6. rendering: surfaces, classes and motion flags, and adaptive supersampling at edges;
# 7. the obvious ray caster against the bundled one, and supersampling every pixel against the adaptive one.
#
# Everything marked `#| export` goes to a module of the sub-package `syndist.world`, the one each cell
# names: the street layout, the drive, the city and its agents to `syndist.world.city`, the textures to
# `syndist.world.textures`, the primitives and the ray caster to `syndist.world.raycast`, the world and
# its rendering to `syndist.world.renderer`.

# %%
#| hide
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.grading import check, compare
from syndist.woodscape import (
    BICYCLE, CLASS_NAMES, CURB, DYNAMIC_CLASSES, LANEMARKS, MOTORCYCLE, PERSON, RIDER, ROAD, TRAFFIC_SIGN,
    VEHICLES, VOID, WOODSCAPE_CAMERAS, woodscape_camera,
)
from syndist.world.rig import FRAME_INTERVAL, vehicle_from_camera

torch.manual_seed(0)


# %% [markdown]
# ## A.1 · The street, in numbers
#
# A street is a centre line with one lane each way (traffic on the right), a parking strip on each side,
# a 12 cm curb and a raised sidewalk up to the facades. Streets form an irregular grid (blocks of 55 to
# 95 m); every number lives in one frozen dataclass, so a world is a pure function of its seed and its
# layout.

# %%
#| export world.city
"""The synthetic world's streets, the ego vehicle's route through them, and the city and the agents built
along it (appendix A).

The world is a seeded grid of streets (:class:`StreetLayout`): asphalt with lane paint, raised sidewalks
whose edges are curbs, building facades, lamp posts and traffic signs, parked cars, and moving cars,
pedestrians, cyclists and motorcyclists (:class:`Agents`). The ego vehicle drives a route of straight
stretches and quarter-circle turns on the right-hand lane (:class:`Route`, :func:`plan_route`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from syndist.woodscape import BICYCLE, CURB, MOTORCYCLE, PERSON, RIDER, TRAFFIC_SIGN, VEHICLES, VOID
from syndist.world.raycast import BOX, CYLINDER_Y, CYLINDER_Z, PrimitiveBuilder, Primitives
from syndist.world.textures import (
    BRICK,
    CAR_PAINT,
    CURB_STONE,
    FABRIC,
    GLASS,
    METAL,
    OFFICE,
    PAVING,
    PLASTER,
    ROOF,
    RUBBER,
    SIGN,
    SKIN,
)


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
# ## A.2 · Appearance that does not depend on the viewer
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
#| export world.textures
"""Albedo textures of the synthetic world's materials, and their mip-mapped atlas (appendix A).

Every surface has an albedo defined in its own (world or object) coordinates: a tileable texture for each
material, drawn from seeded noise (:func:`material_albedo`), sampled trilinearly from one atlas of mip levels
(:class:`TextureAtlas`) so that a texture is never sampled finer than a pixel's footprint on the surface.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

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
    if not 0 <= material < len(MATERIALS):  # before the lookup: -1 would index the last material
        raise ValueError(f"material: expected an id in [0, {len(MATERIALS)}), got {material}")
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
    else:  # CLOUDS
        density = np.clip(1.4 * _fractal(rng, size, (60, 20, 6), gain=0.5) - 0.3, 0, 1.5) / 1.5
        out = np.repeat(density[..., None], 3, axis=-1)
    return np.clip(out * grey[..., None], 0.0, 1.0).astype(np.float32)

# %% [markdown]
# Texels far smaller than a pixel would alias (a distant asphalt patch would sparkle from frame to frame,
# breaking the photometric assumption in its own way). The classic cure is a **mip map**: the texture
# box-averaged 1, 2, 4, … times, sampled at the level whose texel matches the pixel's footprint on the
# surface, interpolated between two levels (trilinear filtering). All materials and levels share one
# atlas image, so texturing every ray is two `grid_sample` calls.

# %%
#| export world.textures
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
# ## A.3 · Rays and primitives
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
#| export world.raycast
"""The synthetic world's primitives, and the ray caster that finds each ray's first hit (appendix A).

Boxes and cylinders, turned about the vertical, in one table (:class:`Primitives`); closed-form, branch-free
intersections (the slab test for boxes); bundles of neighbouring rays culled against the primitives by angle;
and the nearest hit of each ray from one ``scatter_reduce`` over packed (distance, index) keys
(:func:`trace`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from syndist.woodscape import VOID
from syndist.world.textures import ASPHALT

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
#| export world.raycast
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
    print(f"{name:8s}: {int(hit.sum())} hits, {int((~hit).sum())} misses")
    check(bracketed and (larger[hit] < 1e6).all(),
          f"{name}: every hit between the 5 mm smaller and larger solids', no miss through the smaller one")


# %% [markdown]
# ## A.4 · Many rays against many primitives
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
#| export world.raycast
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
#| export world.raycast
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
# ## A.5 · The drive
#
# The ego vehicle's rear axle follows the centre line of its lane: straight pieces, and at crossings a
# quarter circle tangent to both lanes (9 m radius to the left, 7 m to the right, small enough to clear
# the curb corner). On a circle of curvature $\kappa$ the heading is $\psi = \psi_0 + \kappa s$ and the
# position $x = x_0 + (\sin\psi - \sin\psi_0)/\kappa$, $y = y_0 - (\cos\psi - \cos\psi_0)/\kappa$: exact at
# any arc length $s$, with no integration error. The speed profile $v(t) = v\,(1 + a \sin(2\pi t/P))$
# integrates in closed form to $s(t)$.

# %%
#| export world.city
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
#| export world.city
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
#| export world.city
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
#| export world.city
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
# ## A.6 · Rendering
#
# What a ray hits becomes a colour (A.2), a class and a motion flag. Lane paint is not geometry: it is
# decided on the ground, from the hit point's position relative to the nearest streets.

# %%
#| export world.renderer
"""The synthetic world and its rendering through any :mod:`syndist.camera` camera (appendix A).

A :class:`World` is a seeded street world and the ego vehicle's drive through it. Every surface has an
albedo defined in its own (world or object) coordinates, shaded by a Lambertian model with a fixed sun
(:func:`shade`), so a static point looks the same from every frame: the photometric assumption of view
synthesis holds exactly where nothing moves.

:func:`render` is vectorised ray casting in torch: per pixel the colour (mip-mapped textures, and the mean
of ``s×s`` sub-pixel rays wherever the pixel straddles two surfaces), the range along the pixel-centre ray
(distance for a fisheye camera, depth for a pinhole one: the ray parameter along ``camera.rays()``), the
WoodScape semantic id and whether a moving object was hit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.woodscape import CURB, LANEMARKS, ROAD, VOID
from syndist.world.city import Agents, Route, StreetLayout, _build_city, _spawn_agents, _street_grid, plan_route
from syndist.world.raycast import (
    BOX,
    CYLINDER_Y,
    CYLINDER_Z,
    GROUND,
    SKY,
    PrimitiveBuilder,
    Primitives,
    _rotate,
    bundle_side,
    trace,
    trace_bundles,
)
from syndist.world.rig import FRAME_INTERVAL, vehicle_from_camera
from syndist.world.textures import ASPHALT, CLOUDS, CURB_STONE, MATERIALS, PAINT, TINTED, TextureAtlas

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
#| export world.renderer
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
                 moving_objects: bool = True, agents: int = 14, layout: StreetLayout = StreetLayout(),  # noqa: B008 (frozen)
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
#| export world.renderer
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
#| export world.renderer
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
# ## A.7 · The obvious way, and the good one
#
# A world to render, seed 7 (the world of chapter 02's figures), and the four cameras at one instant:

# %%
world = World.generate(seed=7, duration=4.0, speed_kmh=30.0, focus_time=2.0)
print(f"{len(world.static)} static primitives, {len(world.agents)} agents: {', '.join(world.agents.kind)}")
cameras = FisheyeCamera.cat([woodscape_camera(name, 320, 240) for name in WOODSCAPE_CAMERAS])
view = View.of(cameras)
start = time.perf_counter()
frame = render(world, view, 2.0)
print(f"four 320×240 cameras rendered in {time.perf_counter() - start:.2f} s")
check(frame.image.shape == (4, 3, 240, 320) and bool((frame.range_map > 0).any()), "four images with distances")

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
check(torch.equal(index_bundled.reshape(-1), index_all), "the bundled caster hits the same primitives")
compare("hit distances, bundled against every pair (m)", t_bundled.reshape(-1), t_all, atol=1e-5, rtol=1e-5)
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
check(difference.mean() < 0.01, "adaptive supersampling within 0.01 of supersampling every pixel, on average")

# %% [markdown]
# The parts above are the modules of `syndist.world`: `city` (the street layout, the route, the city and
# its agents), `textures`, `raycast` (the primitives and the ray caster) and `renderer` (the world, its
# shading and `render`); chapter 02 adds `rig`, how the cameras sit on the car. Earlier versions of the
# package kept all of them, with WoodScape's tables (now `syndist.woodscape`) and the dataset writers (now
# `syndist.writers`, appendix B), in `syndist.scenes`. Their old names still answer there for one release,
# with a `DeprecationWarning` saying where each went (appendix F, §8).

# %%
#| export scenes
from syndist.moved import moved_names

__getattr__ = moved_names("syndist.scenes", {
    **dict.fromkeys(("CLASS_NAMES", "NUM_CLASSES", "VOID", "ROAD", "LANEMARKS", "CURB", "PERSON", "RIDER",
                     "VEHICLES", "BICYCLE", "MOTORCYCLE", "TRAFFIC_SIGN", "DYNAMIC_CLASSES", "CLASS_COLOURS",
                     "WOODSCAPE_CAMERAS", "WOODSCAPE_CALIBRATIONS", "woodscape_camera"), "syndist.woodscape"),
    **dict.fromkeys(("FRAME_INTERVAL_US", "KITTI_P_RECT_02", "KITTI_SIZE", "KITTI_MOUNT", "kitti_camera",
                     "vehicle_from_camera"), "syndist.world.rig"),
    **dict.fromkeys(("MATERIALS", "ASPHALT", "PAINT", "PAVING", "CURB_STONE", "BRICK", "PLASTER", "OFFICE",
                     "ROOF", "CAR_PAINT", "GLASS", "RUBBER", "FABRIC", "SKIN", "METAL", "SIGN", "CLOUDS",
                     "TINTED", "TILE_METRES", "material_albedo", "TextureAtlas"), "syndist.world.textures"),
    **dict.fromkeys(("BOX", "CYLINDER_Z", "CYLINDER_Y", "MISS", "box_hits", "cylinder_hits", "primitive_hits",
                     "tile_bounds", "primitive_bounds", "candidate_pairs", "GROUND", "SKY", "trace_bundles",
                     "bundle_side", "trace"), "syndist.world.raycast"),
    **dict.fromkeys(("Route", "plan_route", "FACADES", "CLOTHES"), "syndist.world.city"),
    **dict.fromkeys(("SUN", "AMBIENT", "Render", "street_paint", "surface", "shade", "edge_pixels"),
                    "syndist.world.renderer"),
    **dict.fromkeys(("GenerateConfig", "write_png", "write_json", "to_uint8", "encode_range", "drive_kind",
                     "drive_world", "generate_dataset", "KITTI_DATE", "KITTI_ORIGIN", "latlon_of"),
                    "syndist.writers"),
})

# %% [markdown]
# ## Summary
#
# - Colour that belongs to the surface (textures in world or object coordinates, Lambertian shading, a fixed
#   sun) makes the photometric assumption hold exactly where nothing moves; mip-mapped textures and
#   supersampling at edges keep aliasing from breaking it again.
# - A ray cast along `camera.rays()` without normalising returns the range each model needs: distance for
#   unit fisheye rays, depth for $z = 1$ pinhole rays.
# - Vectorised ray casting is closed-form intersections written branch-free, plus culling: bundles of
#   neighbouring rays are tested only against primitives in their angular range, and one `scatter_reduce`
#   over packed (distance, index) keys finds each ray's nearest hit.
# - The drive is exact: arcs and lines in closed form, speed integrated in closed form, so `pose_gt` and
#   speed × Δt agree to float precision on straight driving, and in a turn the pose rotates by exactly the
#   yaw rate × Δt.
#
# ## References
#
# - T. L. Kay, J. T. Kajiya. *Ray tracing complex scenes.* SIGGRAPH 1986 (the slab test).
# - L. Williams. *Pyramidal parametrics.* SIGGRAPH 1983 (mip maps).
# - T. Whitted. *An improved illumination model for shaded display.* CACM 1980 (adaptive supersampling).
