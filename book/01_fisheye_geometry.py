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
# # 01 · Fisheye geometry: the WoodScape camera
#
# Everything SynDistNet learns, it learns by moving pixels between frames: a pixel of the current image is
# sent out along its ray, placed at the predicted distance, moved by the car's motion and projected into the
# previous image. The paper says it in one sentence (Sec. 3.1):
#
# > *View synthesis is performed by incorporating the projection functions from FisheyeDistanceNet, and the
# > same protocols are used to train the distance and pose estimation networks simultaneously.*
#
# Those projection functions are the subject of this chapter: WoodScape's radial-polynomial fisheye model,
# its projection (3D point → pixel) and its unprojection (pixel → ray), which has no closed form. We build,
# test and export `syndist.lens` (the lens polynomial and its inverse) and `syndist.camera`:
#
# - `FisheyeCamera`, with `project`, `unproject`, `rays()` (one ray per pixel), `crop`, `resize` and
#   `from_woodscape`;
# - `PinholeCamera`, the classic model (KITTI), behind the same interface, so that the rest of the course
#   never asks which lens it is looking through.
#
# The engineering that makes these fast enough to train with, a hand-written backward pass for the
# projection and a per-camera table for the unprojection, is in [appendix C](c_fast_camera); reading and
# writing WoodScape's calibration files is in [appendix B](b_dataset_formats).

# %% [markdown]
# ## The lens model
#
# A pinhole camera maps a point at angle $\theta$ from the optical axis to the image radius
# $r = f \tan\theta$: at $\theta \to 90°$ the radius goes to infinity, so no pinhole image can show half
# the world. A fisheye lens bends rays so that the image radius grows slowly with the angle. WoodScape
# (Yogamani et al., ICCV 2019) calibrates each of its cameras with a fourth-order polynomial in the
# **angle of incidence** $\theta$:
#
# $$\rho(\theta) = k_1\theta + k_2\theta^2 + k_3\theta^3 + k_4\theta^4 \quad \text{(pixels)},$$
#
# and projects a point $\mathbf{X} = (x, y, z)$ in the camera frame (OpenCV axes: x right, y down,
# z forward) by
#
# $$\begin{aligned}
# \chi &= \sqrt{x^2 + y^2}, & \theta &= \operatorname{atan2}(\chi, z), \\
# u &= \rho(\theta)\,\frac{x}{\chi} + c_x, & v &= a\,\rho(\theta)\,\frac{y}{\chi} + c_y,
# \end{aligned}$$
#
# with $a$ the aspect ratio and $(c_x, c_y)$ the principal point. Note $\operatorname{atan2}$, not
# $\arctan(\chi / z)$: a fisheye sees points with $z \le 0$, and $\theta$ runs up to 180°.
#
# The WoodScape calibration files give the principal point as an offset $(\Delta c_x, \Delta c_y)$ from the
# image centre (the keys `cx_offset` and `cy_offset`). With the convention that the *centre* of the top-left
# pixel is $(0, 0)$ (see `CONTRIBUTING.md` for the course's conventions), the image centre is at
# $(W/2 - 0.5,\; H/2 - 0.5)$, so $c_x = W/2 - 0.5 + \Delta c_x$ and $c_y = H/2 - 0.5 + \Delta c_y$.
#
# The course's examples use the real front camera (FV) of WoodScape: 1280×966 pixels,
# $k_1..k_4 = 339.749, -31.988, 48.275, -7.201$, $\Delta c_x = 3.942$, $\Delta c_y = -3.093$, $a = 1$.
# Its $\rho$ against the equidistant and the pinhole lens with the same focal length at the centre:

# %%
#| hide
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.grading import check, compare

torch.manual_seed(0)
np.random.seed(0)

FV = {
    "name": "FV",
    "intrinsic": {
        "model": "radial_poly",
        "poly_order": 4,
        "k1": 339.749,
        "k2": -31.988,
        "k3": 48.275,
        "k4": -7.201,
        "cx_offset": 3.942,
        "cy_offset": -3.093,
        "aspect_ratio": 1.0,
        "width": 1280,
        "height": 966,
    },
    "extrinsic": {
        "quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
        "translation": [3.7484, 0.0, 0.66017],
    },
}
k_fv = [FV["intrinsic"][f"k{i}"] for i in range(1, 5)]


cx_fv, cy_fv = 1280 / 2 - 0.5 + 3.942, 966 / 2 - 0.5 - 3.093


def rho_of(theta, k):
    """ρ(θ) for a numpy array of angles (teaching version; the exported one is below)."""
    return sum(k[i] * theta ** (i + 1) for i in range(4))


# %%
#| echo: false
theta = np.radians(np.linspace(0, 120, 400))
f = k_fv[0]  # the same focal length at the centre for all three lenses
half_width = 1280 / 2
half_diagonal = math.hypot(1280 / 2, 966 / 2)

fig, ax = plt.subplots(figsize=(8, 4.5))
ax.plot(
    np.degrees(theta), rho_of(theta, k_fv), lw=2.5, label=r"WoodScape FV: $\rho(\theta)=\sum k_i\theta^i$"
)
ax.plot(np.degrees(theta), f * theta, "--", label=r"equidistant: $f\,\theta$")
pinhole = np.where(theta < np.radians(89), f * np.tan(np.minimum(theta, np.radians(89))), np.nan)
ax.plot(np.degrees(theta), pinhole, ":", lw=2, label=r"pinhole: $f\,\tan\theta$")
ax.axhline(half_width, color="0.5", lw=0.8)
ax.text(2, half_width + 12, "half image width (640 px)", fontsize=8, color="0.35")
ax.axhline(half_diagonal, color="0.5", lw=0.8)
ax.text(2, half_diagonal + 12, "half image diagonal (802 px)", fontsize=8, color="0.35")
ax.axvline(90, color="0.7", lw=0.8)
ax.set(
    xlabel="angle of incidence θ (degrees)",
    ylabel="image radius ρ (pixels)",
    ylim=(0, 1000),
    title=f"Image radius against angle, f = k1 = {f:.1f} px",
)
ax.legend(loc="lower right")
plt.show()


# %% [markdown]
# The pinhole lens leaves the image at 62° and never reaches 90°. The equidistant lens ($\rho = f\theta$,
# the textbook "ideal fisheye") reaches the image edge at 108°. WoodScape's polynomial starts like the
# equidistant lens (the slope at 0 is $k_1$ for both) and bends upward: its image edge is at 95°, so the
# camera sees a **190° horizontal field of view**, and the corners of the image look 112° away from the
# optical axis, slightly *backwards*.

# %% [markdown]
# ## Projection, the obvious way and the careful way
#
# The formula translates into a loop over points in a few lines:


# %%
def project_point_naive(point, k, cx, cy, aspect_ratio=1.0):
    """One point (x, y, z) → (u, v), straight from the formula. Teaching code: slow, and wrong at χ = 0."""
    x, y, z = point
    chi = math.sqrt(x * x + y * y)
    theta = math.atan2(chi, z)
    rho = sum(k[i] * theta ** (i + 1) for i in range(4))
    return rho * x / chi + cx, rho * y / chi * aspect_ratio + cy


print("a point 45° to the right:", project_point_naive((1.0, 0.0, 1.0), k_fv, cx_fv, cy_fv))
try:
    print("the optical axis:", project_point_naive((0.0, 0.0, 1.0), k_fv, cx_fv, cy_fv))
except ZeroDivisionError as error:
    print("the optical axis: ZeroDivisionError:", error)

# %% [markdown]
# Two things are wrong with it. It is a Python loop: a 1280×966 image has 1.2 million pixels, and training
# projects every one of them at every step. And it divides by $\chi = 0$ at the optical axis. With
# tensors that division does not raise: it silently writes NaN into the image, and, worse, NaN into the
# *gradients*, because $\partial\sqrt{\chi^2}/\partial x$ is infinite at 0.
#
# The limit exists: near the axis $\theta \approx \chi/z$ and $\rho \approx k_1\theta$, so
# $\rho/\chi \to k_1/z$. The careful version computes both branches with safe inputs and picks one with
# `torch.where` (the same device kornia uses in its Kannala-Brandt distortion): the square root never sees
# 0, so neither branch produces a NaN that the backward pass would multiply by zero and still propagate.
# *Both* branches need safe inputs everywhere, including where they are not picked: the backward pass of
# `where` sends a zero gradient into the unused branch, and if that branch's derivative is infinite there,
# $0\cdot\infty$ is NaN. So the axis branch $k_1/z$ is fed $z = 1$ off the axis; fed the real $z$, every
# point with $z = 0$, exactly 90° off the axis and well inside a fisheye's view, would get a NaN gradient.
#
# The polynomial is evaluated with Horner's rule,
# $\rho = \theta(k_1 + \theta(k_2 + \theta(k_3 + \theta k_4)))$: four multiplications and no powers.

# %%
#| default_exp camera
#| export lens
"""WoodScape's fisheye lens model: the radial polynomial ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ (pixels), its
largest usable angle θ_max, its inverse θ(r), and the projection u = ρ·x/χ + cx, v = ρ·y/χ·aspect + cy
(χ = √(x² + y²), θ = atan2(χ, z)) with its analytic backward pass.

Functions of tensors, one camera per batch row (``k`` is B×4); :class:`syndist.camera.FisheyeCamera` holds a
batch of such lenses and calls them. Chapter 01 derives them, appendix C makes them fast.
"""

import math
from dataclasses import dataclass

import torch
from torch.autograd.function import once_differentiable

THETA_CAP = math.radians(135.0)
"""Largest angle of incidence (rad) any fisheye camera accepts as inside its field of view.

θ_max of a camera is the first positive root of ρ'(θ) (beyond it ρ decreases and two angles would share
an image radius), capped here. WoodScape lenses see about 95° off-axis at the image edge and 112° at the
corners; 135° keeps every pixel of such an image inside the model, while points further behind the camera,
where the calibrated polynomial is only an extrapolation, are reported as not visible.
"""


def _coefficients(k: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """k (B×4) as four tensors shaped B×1×…×1, broadcastable against ``like`` (B×…)."""
    shape = (k.shape[0],) + (1,) * (like.dim() - 1)
    return tuple(k[:, i].reshape(shape) for i in range(4))


def rho(theta: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Image radius ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴, by Horner's rule θ(k1 + θ(k2 + θ(k3 + θk4))).

    Args:
        theta: angles of incidence, B×… (rad).
        k: coefficients k1..k4, B×4 (pixels per rad^i).

    Returns:
        ρ, B×… (pixels).
    """
    k1, k2, k3, k4 = _coefficients(k, theta)
    # addcmul(a, b, c) = a + b·c in one pass over memory: four passes in all.
    return theta * torch.addcmul(k1, theta, torch.addcmul(k2, theta, torch.addcmul(k3, theta, k4)))


def rho_derivative(theta: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """dρ/dθ = k1 + 2·k2·θ + 3·k3·θ² + 4·k4·θ³, B×… (pixels per rad); shapes as :func:`rho`."""
    k1, k2, k3, k4 = _coefficients(k, theta)
    return torch.addcmul(k1, theta, torch.addcmul(2 * k2, theta, torch.addcmul(3 * k3, theta, 4 * k4)))


def fisheye_project_autograd(
    points: torch.Tensor,
    k: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    aspect_ratio: torch.Tensor,
    theta_max: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points through the radial polynomial, differentiated by autograd.

    The reference version: :func:`fisheye_project` computes the same values with a hand-written backward
    pass, several times faster. No validation: see ``FisheyeCamera.project``.

    u = ρ(θ)·x/χ + cx, v = ρ(θ)·y/χ·aspect + cy, χ = √(x² + y²), θ = atan2(χ, z). On the optical axis
    (χ = 0) the limit ρ/χ → k1/z is used through ``torch.where``, every branch fed inputs on which it is
    finite (a safe square root; z = 1 for the k1/z branch off the axis), so neither the pixels nor the
    gradients hold NaN.

    Args:
        points: B×3×N (metres, or any unit: the projection is scale-free).
        k: B×4; cx, cy, aspect_ratio, theta_max: (B,).

    Returns:
        pixels B×2×N, and valid B×N bool: θ ≤ θ_max, not the origin, every coordinate finite (a NaN or
        infinite coordinate is not rejected: its pixel may be NaN, and valid is False).
    """
    x, y, z = points.unbind(dim=1)  # each B×N
    finite = (x + y + z) * 0 == 0  # NaN where a coordinate is NaN or ±inf, 0 elsewhere
    chi2 = x * x + y * y
    off_axis = chi2 > 0
    chi_safe = torch.sqrt(torch.where(off_axis, chi2, torch.ones_like(chi2)))  # never sqrt(0): finite grads
    chi = torch.where(off_axis, chi_safe, torch.zeros_like(chi2))
    # The origin itself has no direction; give atan2 a harmless z there (it is reported invalid).
    not_origin = off_axis | (z != 0)
    z_safe = torch.where(not_origin, z, torch.ones_like(z))
    theta = torch.atan2(chi, z_safe)
    z_axis = torch.where(off_axis, torch.ones_like(z), z_safe)  # the k1/z branch only ever sees z ≠ 0
    scale = torch.where(off_axis, rho(theta, k) / chi_safe, k[:, :1] / z_axis)  # ρ/χ, its limit k1/z at χ=0
    u = scale * x + cx[:, None]
    v = scale * y * aspect_ratio[:, None] + cy[:, None]
    return torch.stack([u, v], dim=1), (theta <= theta_max[:, None]) & not_origin & finite


# %% [markdown]
# This careful version is the course's reference: the tests and the checks below compare against it.
# Training projects a million points per step forward and backward, and there autograd's replay of every
# line costs as much as the rest of the warp; `fisheye_project`, which `FisheyeCamera.project` calls, gives
# the same values with a hand-written backward pass, several times faster
# ([appendix C](c_fast_camera), "the backward pass by hand").

# %% [markdown]
# ## Where the lens stops: $\theta_{\max}$
#
# Unprojection must invert $\rho$, so $\rho$ must be one-to-one: strictly increasing. A polynomial fitted
# to a lens is increasing over the calibrated range and may turn down beyond it, where two angles would
# land on the same image radius. So each camera gets a **maximum angle** $\theta_{\max}$: the first
# positive root of $\rho'(\theta) = k_1 + 2k_2\theta + 3k_3\theta^2 + 4k_4\theta^3$, capped at
# `THETA_CAP` = 135°. A point with $\theta > \theta_{\max}$ is outside the lens's field of view, and
# `project` returns it with `valid = False`.
#
# The root of the cubic is found by scanning $\rho'$ on a fine grid for its first sign change and bisecting
# inside that cell (vectorised over the batch; a cubic with two roots closer than the 2.3 mrad grid step
# would be missed, a case no lens produces). For the real FV camera $\rho'$ stays positive up to
# 289°, far beyond the cap, so $\theta_{\max} = 135°$.


# %%
#| export lens
def theta_max_of(
    k: torch.Tensor, cap: float = THETA_CAP, samples: int = 1024, bisections: int = 40
) -> torch.Tensor:
    """θ_max: the first positive root of ρ'(θ), capped at ``cap``; ρ is strictly increasing on [0, θ_max].

    Scans ρ' on ``samples`` + 1 angles in [0, cap] for the first value ≤ 0, then bisects in that cell.

    Args:
        k: B×4 coefficients (pixels); a camera with k1 ≤ 0 gets θ_max = 0.
        cap: the largest θ_max returned (rad).

    Returns:
        θ_max, (B,) (rad), in k's dtype.
    """
    with torch.no_grad():
        grid = torch.linspace(0.0, cap, samples + 1, dtype=k.dtype, device=k.device)
        slope = rho_derivative(grid.expand(k.shape[0], -1), k)  # B×(samples+1)
        turning = slope <= 0
        has_root = turning.any(dim=1)
        first = turning.to(torch.uint8).argmax(dim=1)  # index of the first angle where ρ stops increasing
        lo, hi = grid[(first - 1).clamp_min(0)], grid[first]  # ρ'(lo) > 0 ≥ ρ'(hi) when has_root
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            rising = rho_derivative(mid[:, None], k)[:, 0] > 0
            lo, hi = torch.where(rising, mid, lo), torch.where(rising, hi, mid)
        return torch.where(has_root, lo, torch.full_like(lo, cap))


# %% [markdown]
# ## Unprojection: inverting $\rho$
#
# Going back from a pixel to its ray is the step that has no closed form. From $(u, v)$ we get the
# image-plane offset $m = (u - c_x,\; (v - c_y)/a)$ and its radius $r = \lVert m \rVert$; we need the
# angle with $\rho(\theta) = r$, then the ray is
#
# $$\mathbf{r} = \left(\sin\theta\,\frac{m_x}{r},\; \sin\theta\,\frac{m_y}{r},\; \cos\theta\right),$$
#
# unit-norm by construction (and $\sin\theta / r \to 1/k_1$ on the axis). Solving a quartic per pixel in
# closed form is possible but numerically poor; the obvious robust method is **bisection** on
# $[0, \theta_{\max}]$, one bit per iteration, 41 iterations for $10^{-12}$ rad ($\theta_{\max}/2^{42}$):


# %%
def invert_rho_bisection(r, k, theta_max, iterations=41):
    """θ with ρ(θ) = r on [0, θ_max] by bisection (teaching code and test reference). r: B×N, float64."""
    lo = torch.zeros_like(r)
    hi = theta_max[:, None].expand_as(r).clone()
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = rho(mid, k) < r
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


# %% [markdown]
# **Newton's method** converges far faster: $\theta_{n+1} = \theta_n - (\rho(\theta_n) - r)/\rho'(\theta_n)$.
# Why is it safe here? On $[0, \theta_{\max}]$ we have $\rho' > 0$, so $f(\theta) = \rho(\theta) - r$ is
# strictly increasing. Three consequences:
#
# 1. $f$ has exactly one root $\theta^*$ in the interval (for $0 \le r \le \rho(\theta_{\max})$), and the
#    sign of $f(\theta_n)$ says on which side of it $\theta_n$ lies, so every iterate shrinks a
#    **bracket** $[\mathrm{lo}, \mathrm{hi}]$ known to contain $\theta^*$.
# 2. The Newton step never divides by zero inside the interval, and near $\theta^*$ the error squares at
#    every step: Taylor's theorem gives
#    $e_{n+1} = \frac{\rho''(\xi)}{2\rho'(\theta_n)}\, e_n^2$, and $\rho'$ is bounded away from 0.
# 3. Far from the root, a step may still overshoot where $\rho''$ changes sign; then it leaves the bracket,
#    and we take the bisection point instead (a **safeguarded** Newton, Numerical Recipes' `rtsafe`). The
#    bracket halves at worst, so the method cannot diverge.
#
# Beyond $\theta_{\max}$ none of this holds: $\rho'$ crosses 0, the step explodes, and $f$ can have a
# second root. That is why pixels with $r \ge \rho(\theta_{\max})$ are clamped to $\theta_{\max}$.


# %%
#| export lens
def solve_rho(
    r: torch.Tensor,
    k: torch.Tensor,
    theta_max: torch.Tensor,
    bracket: tuple[torch.Tensor, torch.Tensor] | None = None,
    tolerance: float = 1e-12,
    max_iterations: int = 100,
) -> torch.Tensor:
    """θ in [0, θ_max] with ρ(θ) = r by safeguarded Newton (no autograd).

    Starts at the equidistant guess r/k1 (clipped to the bracket, by default [0, θ_max]); each step
    θ ← θ − (ρ(θ) − r)/ρ'(θ) that would leave the bracket is replaced by the bracket's midpoint, and the
    bracket shrinks with the sign of ρ(θ) − r. Stops when no angle moves by more than ``tolerance`` (rad).
    Radii beyond ρ(θ_max) give θ_max, negative radii 0.

    Args:
        r: radii, B×N (pixels); k: B×4 with ρ increasing on [0, θ_max]; theta_max: (B,) (rad).
        bracket: (lo, hi), B×N each, known to contain the root; optional.

    Returns:
        θ, B×N (rad), r's dtype. Use float64 to reach ``tolerance`` (float32 dithers at ~1e-7 rad).
    """
    with torch.no_grad():
        top = theta_max[:, None].expand_as(r)
        lo, hi = (
            (torch.zeros_like(r), top.clone())
            if bracket is None
            else (bracket[0].clone(), bracket[1].clone())
        )
        target = torch.minimum(r.clamp_min(0), rho(top, k))
        theta = torch.minimum(torch.maximum(target / k[:, :1], lo), hi)
        for _ in range(max_iterations):
            residual = rho(theta, k) - target
            lo = torch.where(residual < 0, theta, lo)
            hi = torch.where(residual > 0, theta, hi)
            candidate = theta - residual / rho_derivative(theta, k)
            inside = (candidate >= lo) & (candidate <= hi)  # False for NaN and ±inf too
            updated = torch.where(inside, candidate, 0.5 * (lo + hi))
            moved = float((updated - theta).abs().max()) if updated.numel() else 0.0
            theta = updated
            if moved <= tolerance:
                break
        return theta


# %% [markdown]
# Per pixel, Newton still costs a few passes over 1.2 million pixels, as many as the worst pixel needs. All
# pixels of one camera share one function $\theta(r) = \rho^{-1}(r)$, though, so `FisheyeCamera` solves it
# **once per camera** on a table of radii and only interpolates per pixel: `invert_rho`, derived and timed in
# [appendix C](c_fast_camera). On every fourth pixel of the FV image, in float64, the three agree:

# %%
from syndist.lens import invert_rho, solve_rho
from syndist.camera import rho, theta_max_of

k64 = torch.tensor([k_fv], dtype=torch.float64)
tmax = theta_max_of(k64)
u, v = torch.meshgrid(torch.arange(0, 1280.0, 4), torch.arange(0, 966.0, 4), indexing="xy")
radius = torch.hypot(u - cx_fv, v - cy_fv).reshape(1, -1).double()  # 1×N image radii
theta_bisect = invert_rho_bisection(radius, k64, tmax, iterations=41)  # θ_max/2⁴² < 1e-12 rad
print(f"{radius.shape[1]} pixels, θ_max = {math.degrees(tmax.item()):.1f}°")
compare("safeguarded Newton against bisection (rad)", solve_rho(radius, k64, tmax), theta_bisect, atol=1e-11, rtol=0)
compare("interpolated table against bisection (rad)", invert_rho(radius, k64, tmax), theta_bisect, atol=1e-11, rtol=0)
compare("ρ(θ) against the radius (px)", rho(invert_rho(radius, k64, tmax), k64), radius, atol=1e-8, rtol=0)


# %% [markdown]
# ## The camera classes
#
# The functions above work on raw tensors. The package wraps them in two classes that hold a **batch** of
# cameras, `FisheyeCamera(k, cx, cy, aspect_ratio, width, height, extrinsic)` and
# `PinholeCamera(fx, fy, cx, cy, width, height, extrinsic)`: `k` is B×4 and `cx`, `cy`, `aspect_ratio` are
# (B,), because WoodScape has about twenty distinct calibrations and a batch mixes them, while the image size
# is a pair of Python ints shared by the batch (the images are stacked into one tensor). Both offer
#
# - `project(points B×3×N) → (pixels B×2×N, valid B×N)`, where `valid` means inside the lens's field of view
#   ($\theta \le \theta_{\max}$; for the pinhole, in front of the camera);
# - `unproject(pixels B×2×N) → rays B×3×N` and `rays() → B×3×H×W`, one ray per pixel, cached;
# - `crop`, `resize`, `to(device, dtype)`, `cat`, `select` and `extrinsic` (B×4×4, camera → vehicle).
#
# Each method validates its input at the boundary with `syndist.validation`'s helpers (one style for the
# whole package: the message names the argument and gives expected against actual, as in
# `points: expected B×3×N, got 2×4×10`), broadcasts a batch of one against a batch of B (one camera for many
# point clouds, or one point cloud for many cameras), and hands over to the functions of this chapter and
# their fast versions. `project` computes in the *points'* dtype, so float64 points give float64 pixels even
# through a float32 camera (that is what `gradcheck` needs). Points with a NaN or infinite coordinate are not
# rejected (that would be a scan of a million points, and on a GPU a synchronisation, at every call):
# `project` reports them `valid = False`, and `unproject` lets NaN propagate into their rays. The classes'
# code, batching plumbing for the most part, is in [appendix C](c_fast_camera).

# %% [markdown]
# ## The real front camera
#
# A WoodScape calibration file is a JSON object with the intrinsics above and the **extrinsic** pose of the
# camera on the car: a unit quaternion and a translation in metres, mapping camera coordinates into the
# vehicle frame (ISO 8855: x forward, y left, z up, origin on the ground below the rear axle).
# `FisheyeCamera.from_woodscape` reads a file or a dict and checks every key, with the file and the key in
# the message ([appendix B](b_dataset_formats) has the reader and the quaternion). The FV camera, read and
# checked against the formula written out by hand:

# %%
from syndist.camera import FisheyeCamera, PinholeCamera  # appendix C

fv = FisheyeCamera.from_woodscape(FV)
print(fv, "θ_max =", f"{math.degrees(fv.theta_max.item()):.1f}°")
points = torch.tensor([[[1.0, 0.0, 1.0], [-2.0, 0.5, 3.0], [0.0, 0.0, 1.0], [3.0, 1.0, -1.0]]]).transpose(
    1, 2
)
pixels, valid = fv.project(points)
print("pixels:\n", pixels[0].T)
off_axis = [0, 1, 3]  # the naive formula divides by χ = 0 on the axis (point 2)
naive = torch.tensor([project_point_naive(points[0, :, n].tolist(), k_fv, cx_fv, cy_fv) for n in off_axis])
compare("project against the formula by hand (px)", pixels[0, :, off_axis].T, naive, atol=1e-2, rtol=0)
compare("the optical axis lands on the principal point (px)", pixels[0, :, 2], torch.tensor([cx_fv, cy_fv]), atol=1e-4, rtol=0)
check(valid.all(), "all four points seen, the last one 107.5° off the axis, behind the camera")
forward = fv.extrinsic[0, :3, 2]
print("optical axis in the vehicle frame:", forward.tolist())
check(forward[0] > 0.9 and forward[2] < 0, "FV looks forward and slightly down")


# %% [markdown]
# ## Distance and depth: one back-projection for both models
#
# The two models differ in what their network predicts: a **distance** $D = \lVert\mathbf{X}\rVert$ for the
# fisheye (depth is meaningless beyond 90°), a **depth** $z$ for the pinhole (KITTI's ground truth). Each
# camera's `unproject` returns rays scaled to its range, unit-norm for the fisheye and $z = 1$ for the
# pinhole, and says which range it expects in `range_kind`, so that chapter 03 back-projects with one
# line, `points = rays * range`, for both.

# %%
pinhole = PinholeCamera(fx=339.749, fy=339.749, cx=cx_fv, cy=cy_fv, width=1280, height=966)
scene = torch.tensor([[[2.0, -1.0, 0.5], [0.3, 1.2, 0.8], [8.0, 6.0, 4.0]]])  # 1×3×3, all with z > 0
for camera in (fv, pinhole):
    pixels, valid = camera.project(scene)
    range_ = scene.norm(dim=1, keepdim=True) if camera.range_kind == "distance" else scene[:, 2:3]
    back = camera.unproject(pixels) * range_
    print(
        f"{type(camera).__name__:14s} range_kind={camera.range_kind!r:11s} "
        f"max error {(back - scene).abs().max():.1e} m"
    )
    check(valid.all() and torch.allclose(back, scene, atol=1e-4, rtol=0), f"{camera.range_kind}: rays × range = points")
compare("|rays()| of the fisheye", fv.rays().norm(dim=1), torch.ones(1, 966, 1280), atol=1e-6, rtol=0)
check(torch.all(pinhole.rays()[:, 2] == 1.0), "the pinhole's rays have z = 1")

# %% [markdown]
# ## Crop and resize
#
# SynDistNet does not train on the full image. Its implementation details say: *"The original input
# resolution of the fisheye image is 1280×800 pixels; we crop it to 1024×512 to remove the vehicle's
# bumper, shadow, and other artifacts of the vehicle. Finally, the cropped image is downscaled to 512×256
# before feeding to the network."* WoodScape's images are 1280×**966**, not 1280×800, and the paper gives
# no crop offsets, so the course makes the choices the paper leaves open. The 1024×512 window is centred
# where WoodScape's own loader (OmniDet's) centres its FV crop box, (114, 110)–(1176, 610): at column 645,
# which is the principal point to two pixels, and at row 360, above the principal point, because the
# camera looks 23° down and the lower rows show the bumper. That keeps columns 133 to 1156 and rows 104 to
# 615, inside the top 800 rows. The downscale halves both sides, so the camera's aspect ratio $a$ stays 1
# and the network sees the paper's **2:1 image aspect** (512/256). (`syndist.data.WoodScapeDataset` crops
# OmniDet's box itself by default, 1062×500, and resizes it to 512×256: an aspect ratio of
# $(256/500)/(512/1062) = 1.06$, printed below.)
#
# Both operations change the intrinsics, and an off-by-half-a-pixel mistake here shifts every
# reprojection. With pixel centres at integer coordinates, the pixel whose centre is at $u$ covers
# $[u - 0.5, u + 0.5]$. Cropping at `left` shifts coordinates by `left`; scaling the image by
# $s_x = W'/W$ scales *pixel edges*, not centres, so the centre maps as
#
# $$u' = (u - \text{left} + 0.5)\, s_x - 0.5, \qquad v' = (v - \text{top} + 0.5)\, s_y - 0.5,$$
#
# the mapping of `torch.nn.functional.interpolate(..., align_corners=False)` and OpenCV's `resize`.
# For the fisheye, $u' - c_x' = s_x(u - c_x)$, so $c_x$ maps like a pixel and $k$ scales by $s_x$; in $v$ the
# image radius is scaled by $s_y$, which the model writes as $s_x\rho$ times the aspect ratio $a\,s_y/s_x$:
# an **anisotropic resize goes into the aspect ratio**. The paper's 1024×512 → 512×256 is isotropic
# ($s_x = s_y = 1/2$); resizing the whole 1280×966 image to 512×256 instead would squash it vertically,
# $a = 1 \cdot (256/966)/(512/1280) = 0.66$.

# %%
crop_w, crop_h, net_w, net_h = 1024, 512, 512, 256  # the paper's crop and network input
left, top = 645 - crop_w // 2, 360 - crop_h // 2  # centred on OmniDet's FV box: (133, 104)
small = fv.crop(left, top, crop_w, crop_h).resize(net_w, net_h)
sx, sy = net_w / crop_w, net_h / crop_h
print(f"crop window: columns {left}..{left + crop_w - 1}, rows {top}..{top + crop_h - 1} of 1280×966")
print(f"k: {fv.k[0].tolist()} → {[round(x, 3) for x in small.k[0].tolist()]}")
print(
    f"image aspect {net_w / net_h:.1f}:1; camera aspect ratio {fv.aspect_ratio.item():.3f} → "
    f"{small.aspect_ratio.item():.3f}; cx, cy: ({fv.cx.item():.2f}, {fv.cy.item():.2f}) → "
    f"({small.cx.item():.2f}, {small.cy.item():.2f})"
)
omnidet = fv.crop(114, 110, 1062, 500).resize(512, 256)  # what syndist.data does by default
squashed = fv.resize(512, 256)
print(
    f"aspect ratio of other choices at 512×256: OmniDet's 1062×500 box {omnidet.aspect_ratio.item():.3f}, "
    f"the whole 1280×966 image {squashed.aspect_ratio.item():.3f}"
)
generator = torch.Generator().manual_seed(0)
cloud = torch.randn(1, 3, 1000, generator=generator) * 4 + torch.tensor([0.0, 0.0, 2.0])[None, :, None]
original, _ = fv.project(cloud)
offset, scale = torch.tensor([left, top])[None, :, None], torch.tensor([sx, sy])[None, :, None]
mapped = (original - offset + 0.5) * scale - 0.5  # the pixel-centre mapping, written out
compare("small camera against the mapped pixels of the big one (px)", small.project(cloud)[0], mapped, atol=1e-2, rtol=0)
check(small.aspect_ratio.item() == 1.0 and (small.width, small.height) == (512, 256), "512×256, aspect ratio 1")
check(top + crop_h <= 800 and abs(small.cx.item() - 255.5) < 2, "inside the top 800 rows, the axis centred left-right")

# %% [markdown]
# ## The FV lens, seen through its own model
#
# A grid of lines on the road and a box standing on it, placed in the vehicle frame and seen by the FV
# camera at its real mounting position (the extrinsic maps camera to vehicle, so a vehicle point is brought
# into the camera by the inverse, $\mathbf{X}_c = R^\top(\mathbf{X}_v - \mathbf{t})$). On the left through
# the fisheye model, on the right through a pinhole camera with the same focal length at the centre and
# the same image size: the straight lines bend, and the fisheye shows the road from the bumper to the
# horizon and both kerbs; the pinhole loses everything beyond ±62°.


# %%
#| echo: false
def polyline(start, end, samples=200):
    t = torch.linspace(0, 1, samples)[:, None]
    return (1 - t) * torch.tensor(start) + t * torch.tensor(end)  # samples×3


lines = [polyline((x, -12.0, 0.0), (x, 12.0, 0.0)) for x in torch.arange(4.0, 30.0, 2.0).tolist()]
lines += [polyline((3.9, y, 0.0), (40.0, y, 0.0)) for y in torch.arange(-12.0, 12.5, 2.0).tolist()]
box = [
    ((8, -3, 0), (8, -1, 0)),
    ((8, -1, 0), (10, -1, 0)),
    ((8, -3, 2), (8, -1, 2)),
    ((8, -1, 2), (10, -1, 2)),
    ((8, -3, 0), (8, -3, 2)),
    ((8, -1, 0), (8, -1, 2)),
    ((10, -1, 0), (10, -1, 2)),
    ((8, -3, 2), (10, -3, 2)),
    ((10, -3, 2), (10, -1, 2)),
    ((10, -3, 0), (10, -1, 0)),
    ((8, -3, 0), (10, -3, 0)),
    ((10, -3, 0), (10, -3, 2)),
]
box_lines = [polyline(tuple(map(float, a)), tuple(map(float, b)), 50) for a, b in box]

R, t = fv.extrinsic[0, :3, :3], fv.extrinsic[0, :3, 3]


def to_camera(vehicle_points):  # N×3 in the vehicle frame → 1×3×N in the camera frame
    return (R.T @ (vehicle_points - t).T)[None]


fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
for ax, camera, title in (
    (axes[0], fv, "FV fisheye (radial polynomial)"),
    (axes[1], pinhole, "pinhole, same f"),
):
    for group, color in ((lines, "tab:blue"), (box_lines, "tab:red")):
        for line in group:
            pixels, valid = camera.project(to_camera(line))
            u, v = pixels[0].numpy()
            inside = valid[0].numpy() & (u >= 0) & (u < 1280) & (v >= 0) & (v < 966)
            u, v = np.where(inside, u, np.nan), np.where(inside, v, np.nan)
            ax.plot(u, v, color=color, lw=0.9)
    ax.set(xlim=(0, 1280), ylim=(966, 0), title=title, aspect="equal")
    ax.set_xticks([0, 640, 1280])
    ax.set_yticks([0, 483, 966])
if True:  # the FV image circle: pixels whose ray is inside θ ≤ 95° (the 190° of the horizontal FOV)
    phi = np.linspace(0, 2 * np.pi, 400)
    radius95 = rho_of(np.radians(95), k_fv)
    axes[0].plot(
        cx_fv + radius95 * np.cos(phi), cy_fv + radius95 * np.sin(phi), "k--", lw=0.8, label="θ = 95°"
    )
    axes[0].legend(loc="lower right", fontsize=8)
plt.suptitle("A road grid (2 m spacing) and a 2 m box, 8 m ahead and 1 m to the right")
plt.tight_layout()
plt.show()


# %% [markdown]
# ## Four cameras on the car
#
# WoodScape's car carries four fisheye cameras: front (FV, in the grille), mirror left and right (MVL,
# MVR, under the wing mirrors, looking sideways and steeply down) and rear (RV). The FV calibration is the
# real one; **the MVL, MVR and RV mounts are synthetic** (plausible positions and angles, not WoodScape's
# published values). They are defined once, here, as `SYNTHETIC_MOUNTS` in `syndist.camera`: a yaw (the
# azimuth of the optical axis, 0 = forward, 90° = left), a downward pitch and a position in the vehicle
# frame. Chapter 02 mounts its synthetic cameras with the very same numbers (it also perturbs their lenses
# a little); here all four carry the FV lens. The top view shows, for each camera, the ground within 12 m
# that it sees (`valid`, inside the image): the outline of each camera's coverage, and, shaded, the camera
# that sees a spot of road closest to its optical axis (where a surround-view system would take its pixels
# from). The fan of rays through each image's centre row shows the 190° horizontal field of view.


# %%
#| export
"""Fisheye and pinhole cameras behind one batched, differentiable interface.

* :class:`FisheyeCamera`: WoodScape's radial polynomial ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ (pixels),
  u = ρ·x/χ + cx, v = ρ·y/χ·aspect + cy with χ = √(x² + y²), θ = atan2(χ, z) (the lens functions of
  :mod:`syndist.lens`). Range is *distance*.
* :class:`PinholeCamera`: u = fx·x/z + cx, v = fy·y/z + cy. Range is *depth*.

Both are batches (one camera per sample, intrinsics may differ, the image size is shared), with
``project(points B×3×N) -> (pixels B×2×N, valid B×N)``, ``unproject(pixels B×2×N) -> rays B×3×N``,
``rays() -> B×3×H×W`` (cached), ``crop``, ``resize``, ``to``, ``cat``, ``select``. Pixel (0, 0) is the centre
of the top-left pixel; camera axes are OpenCV's (x right, y down, z forward); ``extrinsic`` is the
B×4×4 camera → vehicle transform (ISO 8855 vehicle frame).

The validation helpers of :mod:`syndist.validation` are re-exported here (``syndist.camera.check_shape``).
"""

import json
import math
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from syndist.lens import (
    THETA_CAP,
    InverseRhoTable,
    fisheye_project,
    fisheye_rays,
    fisheye_unproject,
    inverse_rho_table,
    rho,
    shared_inverse_rho_table,
    theta_max_of,
)
from syndist.validation import (
    check_finite,
    check_floating,
    check_positive,
    check_shape,
    check_size,
    format_shape,
)


def mount_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> torch.Tensor:
    """Camera → vehicle rotation, 3×3 float64, of a camera whose optical axis has azimuth ``yaw_deg``
    (0 = forward, 90 = left) and looks ``pitch_deg`` below the horizon, its x axis level, then rolled by
    ``roll_deg`` about the optical axis.

    The columns are the camera's axes in the ISO 8855 vehicle frame: z = (cos p·cos y, cos p·sin y, −sin p),
    x = z × up / ‖z × up‖ (level, to the camera's right), y = z × x (down in the image).

    Example:
        >>> mount_rotation(90.0, 0.0)[:, 2]   # a camera looking left: its z axis is the vehicle's +y
        tensor([6.1232e-17, 1.0000e+00, -0.0000e+00], dtype=torch.float64)
    """
    yaw, pitch, roll = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    z = torch.tensor(
        [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)], dtype=torch.float64
    )
    x = torch.linalg.cross(z, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    x, y = math.cos(roll) * x + math.sin(roll) * y, -math.sin(roll) * x + math.cos(roll) * y
    return torch.stack([x, y, z], dim=1)


SYNTHETIC_MOUNTS: dict[str, tuple[float, float, tuple[float, float, float]]] = {
    "MVL": (90.0, 40.0, (2.1, 1.02, 1.03)),  # under the left mirror, looking left and steeply down
    "MVR": (-90.0, 40.0, (2.1, -1.02, 1.03)),  # the mirror image on the right
    "RV": (180.0, 22.0, (-1.05, 0.0, 0.93)),  # above the rear number plate, looking back
}
"""The synthetic mounts of WoodScape's MVL, MVR and RV cameras: (yaw°, pitch° below the horizon, position
(x, y, z) in metres in the vehicle frame). Not WoodScape's published values; the FV mount is the real one.
Used by ``syndist.woodscape.WOODSCAPE_CALIBRATIONS``, so that every synthetic rig is this one."""


# %%
from syndist.camera import SYNTHETIC_MOUNTS, mount_rotation, quaternion_from_rotation

rig = {"FV": fv}
for name, (yaw, pitch, position) in SYNTHETIC_MOUNTS.items():
    calib = fv.to_woodscape(name=name)
    calib["extrinsic"] = {
        "quaternion": quaternion_from_rotation(mount_rotation(yaw, pitch)).tolist(),
        "translation": list(position),
    }
    rig[name] = FisheyeCamera.from_woodscape(calib)
# mount_rotation reproduces the real FV orientation with yaw 0 and a 23.4° downward tilt, to 0.01:
check(
    torch.allclose(mount_rotation(0, 23.4).float(), fv.extrinsic[0, :3, :3], atol=0.01, rtol=0),
    "the real FV mount is yaw 0, pitch 23.4°",
)


# %%
#| echo: false
cameras = FisheyeCamera.cat(list(rig.values()))  # one batch of four: B = 4
xs, ys = torch.meshgrid(torch.linspace(-10, 14, 241), torch.linspace(-12, 12, 241), indexing="xy")
ground = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.zeros(xs.numel())])  # 3×N on the road
R_all, t_all = cameras.extrinsic[:, :3, :3], cameras.extrinsic[:, :3, 3:]
in_camera = R_all.transpose(1, 2) @ (ground[None] - t_all)  # B×3×N
pixels, valid = cameras.project(in_camera)
u, v = pixels[:, 0], pixels[:, 1]
in_image = valid & (u > -0.5) & (u < 1279.5) & (v > -0.5) & (v < 965.5)  # B×N
theta_ground = torch.atan2(in_camera[:, :2].norm(dim=1), in_camera[:, 2])  # B×N
best = torch.where(in_image, theta_ground, torch.full_like(theta_ground, 9.0)).argmin(dim=0)  # N
names = list(rig)
colors = ["tab:blue", "tab:green", "tab:orange", "tab:purple"]

fig, ax = plt.subplots(figsize=(8, 8))
seen_by_any = in_image.any(dim=0).reshape(xs.shape).numpy()
for b, name in enumerate(names):
    region = ((best == b).reshape(xs.shape).numpy() & seen_by_any).astype(float)
    ax.contourf(xs.numpy(), ys.numpy(), region, levels=[0.5, 1.5], colors=[colors[b]], alpha=0.18)
    ax.contour(
        xs.numpy(),
        ys.numpy(),
        in_image[b].reshape(xs.shape).float().numpy(),
        levels=[0.5],
        colors=[colors[b]],
        linewidths=1.2,
    )
    row = torch.stack([torch.arange(0.0, 1280.0, 16.0), torch.full((80,), cameras.cy[b].item())])[None]
    directions = R_all[b] @ cameras.select(b).unproject(row)[0]  # 3×80 rays of the centre row, vehicle frame
    origin = t_all[b, :, 0]
    for d in directions.T[::3]:
        ax.plot(
            [origin[0], origin[0] + 2.5 * d[0]], [origin[1], origin[1] + 2.5 * d[1]], color=colors[b], lw=0.6
        )
    ax.plot(
        origin[0],
        origin[1],
        "o",
        color=colors[b],
        label=f"{name} ({'real' if name == 'FV' else 'synthetic'})",
    )
ax.add_patch(plt.Rectangle((-1.05, -0.9), 4.85, 1.8, fc="0.85", ec="0.3", zorder=3))
ax.text(1.4, 0, "car\n(rear axle at 0)", ha="center", va="center", fontsize=8, zorder=4)
ax.set(
    xlim=(-10, 14),
    ylim=(-12, 12),
    aspect="equal",
    xlabel="x, forward (m)",
    ylabel="y, left (m)",
    title="Road seen by each camera (outline), the best camera (shaded), ray fans (top view)",
)
ax.legend(loc="upper left")
plt.show()


# %%
check(in_image.any(dim=1).all(), "every camera sees some road")
at = in_image[0].reshape(xs.shape)
check(at[120, 200] and not at[120, 20], "FV sees the road 10 m ahead on the centre line, not 8 m behind the car")
check(best.reshape(xs.shape)[120, 200] == 0 and best.reshape(xs.shape)[120, 20] == 3, "front: FV, back: RV")


# %% [markdown]
# ## Summary
#
# - WoodScape's fisheye model maps the angle of incidence to an image radius with a quartic,
#   $\rho(\theta) = k_1\theta + k_2\theta^2 + k_3\theta^3 + k_4\theta^4$; with
#   $\theta = \operatorname{atan2}(\chi, z)$ it sees beyond 90°, which no pinhole can.
# - Projection is a formula; its only trap is the optical axis, handled by evaluating the limit
#   $\rho/\chi \to k_1/z$ with `torch.where` and a safe square root, so no NaN reaches values or gradients.
# - Unprojection inverts $\rho$ on its monotone part $[0, \theta_{\max}]$; safeguarded Newton converges there
#   for every pixel. The camera solves it once per camera on a table and interpolates per pixel, and projects
#   with a hand-written backward pass: both in [appendix C](c_fast_camera), checked against this chapter's
#   careful versions.
# - Cameras are batches: intrinsics may differ per sample, the image size does not. `crop` and `resize`
#   follow the pixel-centre mapping $u' = (u - \text{left} + 0.5)s_x - 0.5$, anisotropic scaling going into
#   the aspect ratio. The paper's 1024×512 crop, resized to 512×256, keeps the aspect ratio at 1 and gives
#   the network a 2:1 image.
# - `FisheyeCamera` and `PinholeCamera` share one interface; `range_kind` says whether the network should
#   predict distance or depth, and `points = rays * range` holds for both.
# - One synthetic rig, `SYNTHETIC_MOUNTS`, places the MVL, MVR and RV cameras for the whole course.
#
# Exported: `syndist.lens` (`rho`, `rho_derivative`, `fisheye_project_autograd`, `theta_max_of`,
# `solve_rho`; appendix C adds `fisheye_project` and `invert_rho`) and `syndist.camera` (`FisheyeCamera`,
# `PinholeCamera`, `mount_rotation`, `SYNTHETIC_MOUNTS`, …; appendix C adds `syndist.validation`,
# appendix B the calibration reader).
# Chapter 02 renders synthetic fisheye streets through these cameras; chapter 03 uses `rays()` and `project`
# for view synthesis.
#
# **Exercise.** `exercises/01_fisheye_geometry.py`: write the Newton step that inverts $\rho$ and the
# equidistant lens, and let the check cell tell you whether they are right.

# %% [markdown]
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021 (Sec. 3.1, view synthesis with the projection functions of FisheyeDistanceNet).
# - V. Ravi Kumar, S. A. Hiremath, M. Bach, S. Milz, C. Witt, C. Pinard, S. Yogamani, P. Mäder.
#   *FisheyeDistanceNet: Self-Supervised Scale-Aware Distance Estimation using Monocular Fisheye Camera for
#   Autonomous Driving.* ICRA 2020.
# - S. Yogamani et al. *WoodScape: A multi-task, multi-camera fisheye dataset for autonomous driving.*
#   ICCV 2019 (the radial-polynomial calibration and its JSON files).
# - J. Kannala, S. S. Brandt. *A generic camera model and calibration method for conventional, wide-angle,
#   and fish-eye lenses.* IEEE TPAMI 28(8), 2006 (the model OpenCV's `cv2.fisheye` implements).
# - W. H. Press et al. *Numerical Recipes*, 3rd ed., Sec. 9.4 (Newton–Raphson with bracketing, `rtsafe`).
# - E. Riba et al. *Kornia: an open source differentiable computer vision library for PyTorch.* WACV 2020.
