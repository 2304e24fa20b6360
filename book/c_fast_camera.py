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
# # C · A fast camera: the backward pass by hand
#
# Chapter 01 builds WoodScape's fisheye camera the careful way: a projection that autograd differentiates,
# and an unprojection by safeguarded Newton per pixel. Both are right, and both are slow where training needs
# them: the warp of chapter 03 projects a million points per step, forward and backward, and `rays()` of a
# 1280×966 camera inverts $\rho$ at 1.2 million pixels. This appendix makes them fast without changing what
# they compute, and checks every step against the careful versions:
#
# 1. **the backward pass by hand**: the projection's closed-form Jacobian in a `torch.autograd.Function`
#    (`fisheye_project`, what `FisheyeCamera.project` calls);
# 2. **an inverse table**: $\theta(r) = \rho^{-1}(r)$ solved once per camera and interpolated per pixel
#    (`invert_rho`, what `unproject` and `rays()` use), with the implicit function theorem for its gradient;
# 3. the camera classes, which hold a batch of cameras and call the fast paths;
# 4. how accurate the result is, pixel by pixel;
# 5. the validation helpers (`syndist.validation`) that every public function of the package uses to reject
#    bad input.
#
# Timings below are medians of interleaved repeats after a warm-up, printed by the cells that measured
# them; `bench/camera.py` measures the same on the full image.

# %%
#| hide
import dataclasses
import math
import numbers
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch.autograd.function import once_differentiable

from syndist.camera import (
    THETA_CAP, _lookup, _number, _numbers, _read_calibration, pose_from_quaternion, quaternion_from_rotation,
    rho, theta_max_of,
)
from syndist.lens import _coefficients, rho_derivative, solve_rho
from syndist.grading import check, compare
from syndist.validation import check_finite, check_floating, check_positive, check_shape, check_size, format_shape

torch.manual_seed(0)
FV = {
    "name": "FV",
    "intrinsic": {"model": "radial_poly", "poly_order": 4, "k1": 339.749, "k2": -31.988, "k3": 48.275,
                  "k4": -7.201, "cx_offset": 3.942, "cy_offset": -3.093, "aspect_ratio": 1.0, "width": 1280,
                  "height": 966},
    "extrinsic": {"quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
                  "translation": [3.7484, 0.0, 0.66017]},
}
k_fv = [FV["intrinsic"][f"k{i}"] for i in range(1, 5)]
cx_fv, cy_fv = 1280 / 2 - 0.5 + 3.942, 966 / 2 - 0.5 - 3.093


def race(functions, repeats=5):
    """Median seconds of each function: a warm-up call each, then ``repeats`` interleaved rounds."""
    for function in functions.values():
        function()
    seconds = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            seconds[name].append(time.perf_counter() - start)
    return {name: statistics.median(s) for name, s in seconds.items()}


def invert_rho_bisection(r, k, theta_max, iterations):
    """θ with ρ(θ) = r on [0, θ_max] by bisection: the obvious method, and the reference."""
    lo, hi = torch.zeros_like(r), theta_max[:, None].expand_as(r).clone()
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = rho(mid, k) < r
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


# %% [markdown]
# ## C.1 · Projection at training speed: the backward pass by hand
#
# Chapter 01's `fisheye_project_autograd` is correct, and slow where it matters. Every line of it is a pass
# over all the points, and autograd keeps most of the intermediate tensors and replays the chain backwards, one
# operation (often two or three) per line. For the warp of chapter 03, a batch of eight 512×256 images,
# that is a million points: `fisheye_project_autograd` forward and backward costs about as much as the whole
# plain pinhole warp it is meant to stand beside (`bench/warp.py`). Yet the derivative of a projection is
# small: each pixel depends on one point, through a 2×3 Jacobian with a closed form. Writing it out, and
# handing it to PyTorch as a `torch.autograd.Function`, replaces the replayed chain with a handful of
# passes.
#
# Write $s = \rho(\theta)/\chi$, so that $u - c_x = s\,x$ and $v - c_y = a\,s\,y$, and
# $R^2 = \chi^2 + z^2$. From $\theta = \operatorname{atan2}(\chi, z)$,
# $\partial\theta/\partial\chi = z/R^2$ and $\partial\theta/\partial z = -\chi/R^2$, hence
#
# $$\begin{aligned}
# \frac{\partial s}{\partial x} &= q\,x, \quad \frac{\partial s}{\partial y} = q\,y, \quad
# \frac{\partial s}{\partial z} = -\frac{\rho'(\theta)}{R^2}, \\
# q &= \frac{1}{\chi^2}\Big(\rho'(\theta)\,\frac{z}{R^2} - s\Big),
# \end{aligned}$$
#
# and the Jacobian of the pixel with respect to the point is
#
# $$J = \frac{\partial(u, v)}{\partial(x, y, z)} = \begin{pmatrix}
# s + q x^2 & q x y & -x\rho'/R^2 \\
# a\,q x y & a(s + q y^2) & -a\,y\rho'/R^2
# \end{pmatrix}.$$
#
# The backward pass never builds $J$: it receives the gradient $(g_u, g_v)$ of the loss with respect to
# the pixel and returns $J^\top g$. With $w = g_u x + a g_v y$ that is
#
# $$\begin{aligned}
# \frac{\partial L}{\partial x} &= g_u s + q\,w\,x, \\
# \frac{\partial L}{\partial y} &= a g_v s + q\,w\,y, \\
# \frac{\partial L}{\partial z} &= -\rho'(\theta)\,\frac{w}{R^2}.
# \end{aligned}$$
#
# The intrinsics get theirs from the same quantities: $\partial L/\partial k_i = \sum \theta^i w/\chi$,
# $\partial L/\partial c_x = \sum g_u$, $\partial L/\partial c_y = \sum g_v$,
# $\partial L/\partial a = \sum g_v\,s\,y$ (sums over the points).
# Counted with the profiler, forward and backward together make 44 passes over the points, more than half
# of them in place (no new tensor), against 88 for the autograd version: every pass is a trip through
# memory, and every new tensor also costs the page faults of freshly zeroed memory.
#
# The optical axis needs no `torch.where` any more. $\chi$ is floored at $\varepsilon = \text{tiny}^{1/4}$
# ($3\cdot10^{-10}$ in float32, $10^{-77}$ in float64; tiny is the smallest normal number), and *the floored
# χ is used everywhere*, in $\operatorname{atan2}$ too. On the axis in front of the camera that gives
# $\theta = \varepsilon/z$ and $s = \rho(\varepsilon/z)/\varepsilon$, which is the limit $k_1/z$ to rounding
# (for $z$ above a millimetre), while $u = s \cdot 0 + c_x$ is exact; for points closer to the axis than
# $\varepsilon$ the floored function differs from the true one by at most $k_2\varepsilon^2/z^2$ pixels. The
# value of $\varepsilon$ keeps every intermediate finite: $1/\chi^2$ and $1/R^2$ stay below
# $\varepsilon^{-2} = \text{tiny}^{-1/2}$ ($10^{19}$ in float32), and the backward's largest term,
# $q\,w \approx s\,w/\chi^2$ with $s \le \rho/\varepsilon$ and $|w| \lesssim |g|\,\chi$, stays below
# $|g|\,\rho/\varepsilon^2$, far from overflow (with $\varepsilon = \sqrt{\text{tiny}}$ it would not). At
# the two places where the projection has no limit at all, the origin and the axis *behind* the camera
# ($\theta = 180°$, which the polynomial would image as a whole circle of radius $\rho(180°)$), the values
# and gradients are large but finite, and the point is reported invalid. And the mask of unusable points
# reuses $\chi$ and $z$, which are at hand: $m = \chi + |z|$ is 0 at the origin only, and NaN or infinite as
# soon as one coordinate is, so `0 < m < inf` rejects the origin and every non-finite point in two passes,
# with no scan of the three coordinates (`torch.isfinite` would cost several times more on a CPU).


# %%
#| default_exp camera
#| export lens
def _chi_floor(dtype: torch.dtype) -> float:
    """ε = tiny^(1/4), the floor of χ in :class:`FisheyeProjection` (3e-10 in float32, 1e-77 in float64)."""
    return torch.finfo(dtype).tiny ** 0.25


def _horner_(theta: torch.Tensor, coefficients: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """c0 + θ(c1 + θ(c2 + θ·c3)) for coefficients shaped B×1, in place after one allocation (no autograd)."""
    c0, c1, c2, c3 = coefficients
    return (theta * c3).add_(c2).mul_(theta).add_(c1).mul_(theta).add_(c0)


class FisheyeProjection(torch.autograd.Function):
    """The fisheye projection with its closed-form Jacobian: forward and backward in a few fused passes.

    Forward: χ = max(√(x² + y²), ε) with ε = tiny^(1/4), θ = atan2(χ, z), s = ρ(θ)/χ, u = s·x + cx,
    v = a·s·y + cy; valid = θ ≤ θ_max, not the origin and every coordinate finite. On the axis in front
    (χ = 0) the floor gives s = k1/z, the limit, to rounding; at the origin and on the axis behind, where
    there is no limit, values and gradients stay finite and the point is invalid.

    Backward, with w = g_u·x + a·g_v·y, R² = χ² + z², q = (ρ'(θ)·z/R² − s)/χ²:
    ∂L/∂x = g_u·s + q·w·x, ∂L/∂y = a·g_v·s + q·w·y, ∂L/∂z = −ρ'(θ)·w/R²; ∂L/∂k_i = Σ θ^i·w/χ,
    ∂L/∂cx = Σ g_u, ∂L/∂cy = Σ g_v, ∂L/∂a = Σ g_v·s·y. Differentiable once (no double backward).

    Every intermediate is a B×N tensor, and each new one costs memory traffic (and, for a fresh allocation,
    the page faults of zeroed memory), so the passes are written in place wherever a value is not reused.
    Use through :func:`fisheye_project`.
    """

    @staticmethod
    def forward(ctx, points, k, cx, cy, aspect_ratio, theta_max):
        x, y, z = points.unbind(dim=1)  # each B×N
        chi = torch.hypot(x, y)  # no underflow of x² + y² for tiny x, y
        # m = χ + |z| is 0 at the origin only, and NaN or inf as soon as a coordinate is: one test for both
        # (two passes more than the origin alone; torch.isfinite would cost several times that on a CPU)
        m = torch.abs(z).add_(chi)
        usable = (m > 0).logical_and_(m < math.inf)  # not the origin, every coordinate finite
        chi.clamp_min_(_chi_floor(points.dtype))
        theta = torch.atan2(chi, z)
        k1, k2, k3, k4 = k[:, 0:1], k[:, 1:2], k[:, 2:3], k[:, 3:4]  # each B×1
        scale = _horner_(theta, (k1, k2, k3, k4)).mul_(theta).div_(chi)  # s = ρ(θ)/χ
        pixels = points.new_empty(points.shape[0], 2, points.shape[2])
        torch.addcmul(cx[:, None], scale, x, out=pixels[:, 0])
        torch.mul(scale, aspect_ratio[:, None], out=pixels[:, 1]).mul_(y).add_(cy[:, None])
        valid = (theta <= theta_max[:, None]).logical_and_(usable)
        ctx.save_for_backward(points, k, aspect_ratio, chi, theta, scale)
        ctx.mark_non_differentiable(valid)
        return pixels, valid

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_pixels, _grad_valid):
        points, k, aspect_ratio, chi, theta, scale = ctx.saved_tensors
        x, y, z = points.unbind(dim=1)
        g_u, g_v = grad_pixels.unbind(dim=1)
        a_g_v = g_v * aspect_ratio[:, None]
        w = (g_u * x).addcmul_(a_g_v, y)  # w = g_u·x + a·g_v·y
        grad_points = grad_k = grad_cx = grad_cy = grad_aspect = None
        if ctx.needs_input_grad[0]:
            k1, k2, k3, k4 = k[:, 0:1], k[:, 1:2], k[:, 2:3], k[:, 3:4]
            slope = _horner_(theta, (k1, 2 * k2, 3 * k3, 4 * k4))  # ρ'(θ)
            chi2 = chi * chi
            inv_r2 = torch.addcmul(chi2, z, z).reciprocal_()  # 1/R², finite: χ² ≥ ε²
            # q·w = (ρ'·z/R² − s)·w/χ², with z/R² formed first so that the origin (w = 0) stays finite.
            qw = (z * inv_r2).mul_(slope).sub_(scale).mul_(w).div_(chi2)
            grad_points = torch.empty_like(points)
            torch.mul(g_u, scale, out=grad_points[:, 0]).addcmul_(qw, x)
            torch.mul(a_g_v, scale, out=grad_points[:, 1]).addcmul_(qw, y)
            torch.mul(w, inv_r2, out=grad_points[:, 2]).mul_(slope).neg_()
        if ctx.needs_input_grad[1]:
            power, sums = w / chi, []
            for _ in range(4):  # Σ θ^i·w/χ, i = 1..4
                power.mul_(theta)
                sums.append(power.sum(dim=1))
            grad_k = torch.stack(sums, dim=1)
        if ctx.needs_input_grad[2]:
            grad_cx = g_u.sum(dim=1)
        if ctx.needs_input_grad[3]:
            grad_cy = g_v.sum(dim=1)
        if ctx.needs_input_grad[4]:
            grad_aspect = (g_v * scale).mul_(y).sum(dim=1)
        return grad_points, grad_k, grad_cx, grad_cy, grad_aspect, None


def fisheye_project(
    points: torch.Tensor,
    k: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    aspect_ratio: torch.Tensor,
    theta_max: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points through the radial polynomial (no validation: see FisheyeCamera.project).

    Same values as :func:`fisheye_project_autograd` (to rounding), with the hand-written backward pass of
    :class:`FisheyeProjection`: differentiable in the points and the intrinsics, finite everywhere.

    Args:
        points: B×3×N (any length unit: the projection is scale-free).
        k: B×4; cx, cy, aspect_ratio, theta_max: (B,), all in the points' dtype and device.

    Returns:
        pixels B×2×N, and valid B×N bool: θ ≤ θ_max, not the origin, every coordinate finite (NaN
        propagates into the pixels of a point with a NaN coordinate; valid is False there).
    """
    return FisheyeProjection.apply(points, k, cx, cy, aspect_ratio, theta_max)


# %% [markdown]
# Do the two versions agree? On random points, on points a hair off the axis, exactly on it, at $z = 0$
# and at the edge of the field of view, in float64: the values to rounding, the gradients in the points and
# in the intrinsics to rounding, and `gradcheck` (finite differences, independent of both) accepts the
# fused one. Then the race, forward and backward on a million points.

# %%
from syndist.camera import fisheye_project
from syndist.lens import fisheye_project_autograd

generator = torch.Generator().manual_seed(0)
k_pair = torch.tensor([k_fv, [300.0, 0.0, 0.0, -20.0]], dtype=torch.float64)  # FV, a lens with θ_max < 90°
theta_max_pair = theta_max_of(k_pair)
intrinsics = (
    k_pair,
    torch.tensor([cx_fv, 640.0], dtype=torch.float64),
    torch.tensor([cy_fv, 480.0], dtype=torch.float64),
    torch.tensor([1.0, 1.05], dtype=torch.float64),
)


def at_angle(theta):  # (B,) angles → B×3 unit vectors in the x-z plane
    return torch.stack([theta.sin(), torch.zeros_like(theta), theta.cos()], dim=1)


special = torch.tensor(
    [[0.0, 0.0, 2.0], [1e-9, 0.0, 2.0], [0.0, -1e-30, 3.0], [1.0, 0.5, 0.0], [-2.0, 1.0, -0.3]],
    dtype=torch.float64,
).T  # on the axis, a hair off it, θ = 90° (z = 0), behind the camera
test_points = torch.randn(2, 3, 40, generator=generator, dtype=torch.float64) * 3
test_points[:, :, :5] = special
test_points[:, :, 5] = 2.0 * at_angle(theta_max_pair - 1e-6)  # at the edge of the field of view, inside
test_points[:, :, 6] = 2.0 * at_angle(theta_max_pair + 1e-6)  # and just outside
upstream = torch.randn(2, 2, 40, generator=generator, dtype=torch.float64)


def gradients(project, points, intrinsics):
    """Values, validity and the gradients of Σ upstream·pixels in the points and the four intrinsics."""
    leaves = [t.clone().requires_grad_(True) for t in (points, *intrinsics)]
    pixels, valid = project(*leaves, theta_max_pair)
    (pixels * upstream).sum().backward()
    return pixels.detach(), valid, [leaf.grad for leaf in leaves]


pixels_a, valid_a, grads_a = gradients(fisheye_project_autograd, test_points, intrinsics)
pixels_f, valid_f, grads_f = gradients(fisheye_project, test_points, intrinsics)
check(torch.equal(valid_a, valid_f) and valid_f[:, :3].all(), "same valid masks; on and next to the axis valid")
check(valid_f[:, 5].all() and not valid_f[:, 6].any(), "just inside θ_max valid, just outside not")
check(valid_f[0, 3] and not valid_f[1, 3], "θ = 90°: seen by FV (θ_max = 135°), not by the second lens")
compare("fused pixels against autograd's (px)", pixels_f, pixels_a, atol=1e-9, rtol=0)
gradient_difference = 0.0
for name, a, f in zip(["points", "k", "cx", "cy", "aspect"], grads_a, grads_f):
    check(torch.isfinite(a).all() and torch.isfinite(f).all(), f"finite gradients in {name}")
    gradient_difference = max(gradient_difference, ((a - f).abs() / a.abs().clamp_min(1.0)).max().item())
check(gradient_difference < 1e-9, "fused gradients equal autograd's to 1e-9 (relative)")
print(
    f"autograd and fused agree: pixels to {(pixels_a - pixels_f).abs().max():.0e} px, "
    f"gradients to {gradient_difference:.0e} (relative)"
)
leaves = [t.clone().requires_grad_(True) for t in (test_points, *intrinsics)]
check(
    torch.autograd.gradcheck(lambda *t: fisheye_project(*t, theta_max_pair)[0], leaves),
    "gradcheck (finite differences) accepts the fused backward, on and next to the axis and at θ_max",
)


# %%
million = torch.randn(8, 3, 131072, generator=generator) * 5
million_intrinsics = [t.float() for t in intrinsics[1:]]
camera_intrinsics = (torch.tensor([k_fv]).expand(8, 4), *(t[:1].expand(8) for t in million_intrinsics))
theta_max_8 = theta_max_of(torch.tensor([k_fv])).expand(8)


def forward_backward(project):
    points = million.clone().requires_grad_(True)
    pixels, _ = project(points, *camera_intrinsics, theta_max_8)
    pixels.backward(torch.ones_like(pixels))


times = race({name: (lambda f=f: forward_backward(f))
              for name, f in [("autograd", fisheye_project_autograd), ("fused", fisheye_project)]})
print(
    f"forward + backward of 8×131072 points: autograd {times['autograd'] * 1e3:.0f} ms, "
    f"fused {times['fused'] * 1e3:.0f} ms ({times['autograd'] / times['fused']:.1f}× faster)"
)


# %% [markdown]
# ## C.2 · Unprojection at training speed: one table per camera
#
# Chapter 01 inverts $\rho$ per pixel by safeguarded Newton (`solve_rho`). Newton per pixel still costs a
# few passes over 1.2 million pixels, each a dozen tensor operations, and the number of passes depends on
# the worst pixel. The image radius is a single number, though, and all pixels of one camera share one
# function $\theta(r) = \rho^{-1}(r)$. So we solve it **once per camera**, on a table of 16385 evenly spaced
# radii from 0 to $\rho(\theta_{\max})$ (a few milliseconds), and per pixel only **interpolate linearly**,
# plus, in float64, **one Newton step**:
#
# - interpolation with table step $h$ is accurate to $\tfrac{h^2}{8}\max|\theta''(r)|$; for the FV camera
#   ($h = 0.063$ px, $\theta'' = -\rho''/\rho'^3 \approx 3\cdot10^{-6}$ rad/px²) that is $2\cdot10^{-9}$ rad,
#   far below float32's own rounding of $\theta$ ($10^{-7}$);
# - in float64 a Newton step squares that error ($e \mapsto \tfrac{\rho''}{2\rho'} e^2$) to the rounding
#   level; it is clamped to the table cell, which brackets the root.
#
# Each table cell also records whether this fast path is accurate at the cell's midpoint (to $2\cdot10^{-8}$
# rad for interpolation alone, $10^{-12}$ rad with the Newton step). That fails only where $\rho'$ nearly
# vanishes: for a lens whose $\theta_{\max}$ *is* a root of $\rho'$, $\theta(r)$ behaves near it like
# $\theta_{\max} - \sqrt{2(\rho_{\max} - r)/|\rho''|}$, a square root no straight line follows. Pixels in
# such cells are finished by `solve_rho` inside their cell. The WoodScape lenses have none. Whether a table
# has any such cell is read once, when it is built, so that using the table reads nothing back from a GPU.
# A training batch's table is built on the CPU by the DataLoader, once per set of distinct lenses
# (`shared_inverse_rho_table`, which keeps the last few sets), and `FisheyeCamera.to` carries it to the GPU.
#
# Finally, the gradient. The angle is computed without autograd, then corrected by a term that is zero in
# value and carries the implicit function theorem's derivative: with $f(\theta, r, k) = \rho(\theta; k) - r$,
# $\partial\theta/\partial r = 1/\rho'(\theta)$ and $\partial\theta/\partial k_i = -\theta^i/\rho'(\theta)$.
# No loop is back-propagated through.

# %%
#| export lens
INVERSE_TABLE_SIZE = 16384
"""Number of intervals of the per-camera table of θ(r) = ρ⁻¹(r) that :func:`invert_rho` interpolates."""


@dataclass(frozen=True)
class InverseRhoTable:
    """θ(r) = ρ⁻¹(r) of a batch of lenses at evenly spaced radii, for :func:`invert_rho` (all float64).

    Attributes:
        theta: B×(S+1), θ at r_j = j·step, j = 0..S (rad); a last copy of θ_max makes it S+1 cells long.
        delta: B×(S+1), θ_{j+1} − θ_j (0 in the last cell).
        step: (B,), the radius step h = ρ(θ_max)/S (pixels).
        hard_interpolation: B×(S+1) bool, cells where linear interpolation misses by more than 2e-8 rad.
        hard_newton: B×(S+1) bool, cells where interpolation plus one Newton step misses by more than
            1e-12 rad.
        any_hard_interpolation, any_hard_newton: whether any cell of the batch is flagged, read once when the
            table is built, so that :func:`invert_rho` need not read the flags back from the device at every
            call (``True``, the default of a table built by hand: look at the flags).
    """

    theta: torch.Tensor
    delta: torch.Tensor
    step: torch.Tensor
    hard_interpolation: torch.Tensor
    hard_newton: torch.Tensor
    any_hard_interpolation: bool = True
    any_hard_newton: bool = True

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        return self.theta, self.delta, self.step, self.hard_interpolation, self.hard_newton

    def expand(self, batch: int, device=None, non_blocking: bool = False) -> "InverseRhoTable":
        """The table for ``batch`` pixel sets (a single camera is repeated), on ``device`` if given."""
        return InverseRhoTable(*(t.to(device, non_blocking=non_blocking).expand(batch, *t.shape[1:])
                                 for t in self._tensors()), self.any_hard_interpolation, self.any_hard_newton)

    def pin_memory(self) -> "InverseRhoTable":
        """The table in page-locked host memory (for a copy to a GPU that does not wait: see ``_Camera.pin_memory``)."""
        return InverseRhoTable(*(t.pin_memory() for t in self._tensors()), self.any_hard_interpolation,
                               self.any_hard_newton)

    def rows(self, index: torch.Tensor) -> "InverseRhoTable":
        """The table of the lenses ``index`` (a (B,) tensor of row numbers, every row at least once)."""
        return InverseRhoTable(*(t[index] for t in self._tensors()), self.any_hard_interpolation,
                               self.any_hard_newton)


def _fast_inverse(r: torch.Tensor, k: torch.Tensor, table: InverseRhoTable, newton: bool):
    """The fast path of :func:`invert_rho` (no autograd, r's dtype): θ = θ_j + fraction·δ_j, then, if
    ``newton``, one Newton step clamped to the cell [θ_j, θ_j + δ_j]. Returns θ, θ_j, δ_j and j, B×N each."""
    size = table.theta.shape[1] - 1
    position = (r * (1 / table.step.to(r.dtype))[:, None]).clamp_(0, size)  # B×N, in table steps
    # floor, as position ≥ 0; a NaN radius casts to an arbitrary integer, clamped to a real cell, and stays
    # NaN through the fraction
    cell = position.long().clamp_(0, size)
    fraction = position.sub_(cell)
    lo = table.theta.to(r.dtype).gather(1, cell)
    delta = table.delta.to(r.dtype).gather(1, cell)
    theta = torch.addcmul(lo, fraction, delta)
    if newton:  # the floor on ρ' only matters at θ_max, where it may round to 0; the clamp catches the step
        theta = theta - (rho(theta, k) - r) / rho_derivative(theta, k).clamp_min(torch.finfo(r.dtype).tiny)
        theta = torch.minimum(torch.maximum(theta, lo), lo + delta)
    return theta, lo, delta, cell


def inverse_rho_table(
    k: torch.Tensor, theta_max: torch.Tensor, size: int = INVERSE_TABLE_SIZE
) -> "InverseRhoTable":
    """Solve θ(r) = ρ⁻¹(r) by :func:`solve_rho` at ``size`` + 1 evenly spaced radii from 0 to ρ(θ_max), and
    flag the cells where the fast paths are not accurate at the cell's midpoint.

    Args:
        k: B×4; theta_max: (B,).
    """
    work = torch.float32 if k.device.type == "mps" else torch.float64  # MPS has no float64
    with torch.no_grad():
        k64, top = k.detach().to(work), theta_max.detach().to(work)
        step = rho(top[:, None], k64)[:, 0] / size  # (B,)
        radii = step[:, None] * torch.arange(size + 1, dtype=work, device=k.device)  # B×(size+1)
        theta = solve_rho(radii, k64, top)
        delta = torch.cat([theta.diff(dim=1), torch.zeros_like(theta[:, :1])], dim=1)
        table = InverseRhoTable(
            theta,
            delta,
            step,
            torch.zeros_like(theta, dtype=torch.bool),
            torch.zeros_like(theta, dtype=torch.bool),
        )
        midpoints = radii[:, :-1] + 0.5 * step[:, None]  # B×size
        exact = solve_rho(midpoints, k64, top)
        pad = torch.zeros_like(exact[:, :1], dtype=torch.bool)  # the last cell holds only θ_max: exact
        flags = [
            torch.cat(
                [(_fast_inverse(midpoints, k64, table, newton)[0] - exact).abs() > tolerance, pad], dim=1
            )
            for newton, tolerance in ((False, 2e-8), (True, 1e-12))
        ]
        anywhere = [bool(flag.any()) for flag in flags]  # read once here, not at every invert_rho
    return InverseRhoTable(theta, delta, step, *flags, *anywhere)


INVERSE_TABLE_CACHE = 16
"""Tables of distinct lens sets that a cache of :meth:`FisheyeCamera.inverse_table` keeps (the most recent)."""


def shared_inverse_rho_table(k: torch.Tensor, theta_max: torch.Tensor, cache: dict) -> "InverseRhoTable":
    """:func:`inverse_rho_table` of a batch, solved once per distinct lens and kept in ``cache`` for the
    batches of the same lenses that follow.

    The distinct lenses (rows of ``k`` and ``theta_max``) are solved together and their rows gathered for
    the batch. The numbers are those of solving the whole batch: :func:`solve_rho` treats every radius
    alike but for its stopping test, the largest step over the batch, which repeated lenses do not change.
    ``cache`` (a dict the caller keeps, e.g. a DataLoader's collate function) holds the last
    :data:`INVERSE_TABLE_CACHE` lens sets. Its keys read the coefficients back: use it on CPU cameras (in a
    DataLoader worker), not in a GPU's hot path.

    Args:
        k: B×4; theta_max: (B,); cache: a dict, empty at first.
    """
    lenses = torch.cat([k.detach(), theta_max.detach().to(k.dtype)[:, None]], dim=1)  # B×5
    distinct, index = torch.unique(lenses, dim=0, return_inverse=True)
    key = (str(lenses.dtype), str(lenses.device), distinct.cpu().numpy().tobytes())
    table = cache.pop(key, None)
    if table is None:
        table = inverse_rho_table(distinct[:, :4].contiguous(), distinct[:, 4].contiguous())
    cache[key] = table  # the most recently used last
    while len(cache) > INVERSE_TABLE_CACHE:
        cache.pop(next(iter(cache)))
    return table.rows(index)


def invert_rho(
    r: torch.Tensor, k: torch.Tensor, theta_max: torch.Tensor, table: InverseRhoTable | None = None
):
    """θ in [0, θ_max] with ρ(θ) = r: linear interpolation in a per-camera table (plus one Newton step in
    float64), and the safeguarded Newton of :func:`solve_rho` in the rare cells where that is not accurate.

    Radii ≥ ρ(θ_max) give θ_max, negative radii 0. Differentiable in r and k through the implicit function
    theorem: ∂θ/∂r = 1/ρ'(θ), ∂θ/∂k_i = −θ^i/ρ'(θ) (0 beyond θ_max).

    Args:
        r: image radii, B×N (pixels), B equal to k's batch.
        k: B×4 with ρ strictly increasing on [0, θ_max]; theta_max: (B,) (rad).
        table: a precomputed ``inverse_rho_table(k, theta_max)``, or None to compute it.

    Returns:
        θ, B×N (rad), in r's dtype: within ~2e-8 rad of the root in float32 (~3e-7 after rounding of the
        inputs), ~1e-13 in float64. Where ρ' is close to 0 the root itself is ill-conditioned: a change δ
        in r moves it by about √(2δ/|ρ''|).
    """
    table = inverse_rho_table(k, theta_max) if table is None else table
    newton = r.dtype == torch.float64
    with torch.no_grad():
        theta, lo, delta, cell = _fast_inverse(r.detach(), k.detach(), table, newton)
        hard = table.hard_newton if newton else table.hard_interpolation
        flagged = table.any_hard_newton if newton else table.any_hard_interpolation  # read when it was built
        if flagged:  # lenses with ρ' → 0 inside the field of view only
            refine = hard.gather(1, cell)
            if bool(refine.any()):
                work = table.theta.dtype
                batch_index = torch.arange(r.shape[0], device=r.device)[:, None].expand_as(r)[refine]
                lo_refine = lo[refine].to(work)[:, None]
                theta[refine] = solve_rho(
                    r.detach()[refine].to(work)[:, None],
                    k.detach().to(work)[batch_index],
                    theta_max.detach().to(work)[batch_index],
                    bracket=(lo_refine, lo_refine + delta[refine].to(work)[:, None]),
                )[:, 0].to(r.dtype)
    if torch.is_grad_enabled() and (r.requires_grad or k.requires_grad):
        # Zero in value; gradient of the implicit function θ(r, k) where it is inside the field of view.
        residual = rho(theta, k) - r
        inside = r.detach() < rho(theta_max[:, None], k.detach())
        slope = rho_derivative(theta, k.detach()).clamp_min(torch.finfo(r.dtype).tiny)
        theta = theta - torch.where(inside, residual - residual.detach(), torch.zeros_like(residual)) / slope
    return theta


def fisheye_rays(
    mx: torch.Tensor,
    my: torch.Tensor,
    k: torch.Tensor,
    theta_max: torch.Tensor,
    table: InverseRhoTable | None = None,
) -> torch.Tensor:
    """Unit rays of image-plane offsets m = (u − cx, (v − cy)/aspect), B×3×… from mx, my broadcastable to B×….

    r = ‖m‖, θ = ρ⁻¹(r) (:func:`invert_rho`, with ``table`` if given), ray = (sin θ·m/r, cos θ). r² gets a
    floor of the dtype's smallest normal number (r ≈ 1e-19 px in float32): at the principal point θ = r/k1
    holds to full precision there, so sin θ/r is its limit 1/k1, and no gradient is NaN.
    """
    tiny = torch.finfo(mx.dtype).tiny
    differentiable = torch.is_grad_enabled() and (mx.requires_grad or my.requires_grad or k.requires_grad)
    r2 = torch.addcmul(mx * mx, my, my)  # B×…: the first full-size tensor
    r = torch.sqrt(r2.clamp_min(tiny)) if differentiable else r2.clamp_min_(tiny).sqrt_()
    batch = r.shape[0]
    theta = invert_rho(r.reshape(batch, -1), k, theta_max, table).reshape(r.shape)
    if differentiable:
        sin_over_r = torch.sin(theta) / r
        return torch.stack([mx * sin_over_r, my * sin_over_r, torch.cos(theta)], dim=1)
    # Without autograd, write the three components in place: two fewer passes over a 1.2 M-pixel image.
    rays = torch.empty((batch, 3, *r.shape[1:]), dtype=r.dtype, device=r.device)
    sin_over_r = torch.sin(theta, out=rays[:, 0]).div_(r)
    torch.mul(my, sin_over_r, out=rays[:, 1])
    rays[:, 0].mul_(mx)
    torch.cos(theta, out=rays[:, 2])
    return rays


def fisheye_unproject(
    pixels: torch.Tensor,
    k: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    aspect_ratio: torch.Tensor,
    theta_max: torch.Tensor,
    table=None,
) -> torch.Tensor:
    """Unit rays B×3×N of pixels B×2×N (no validation: see FisheyeCamera.unproject).

    m = (u − cx, (v − cy)/aspect), then :func:`fisheye_rays`.
    """
    mx = pixels[:, 0] - cx[:, None]  # B×N
    my = (pixels[:, 1] - cy[:, None]) / aspect_ratio[:, None]
    return fisheye_rays(mx, my, k, theta_max, table)


# %% [markdown]
# The race, on every fourth pixel of the FV image in float64, every method asked for the same accuracy,
# $10^{-12}$ rad: bisection with the 41 halvings that takes ($\theta_{\max}/2^{42} < 10^{-12}$), safeguarded
# Newton stopping at $10^{-12}$, and the table with its Newton step; the float32 table against float32's
# own rounding:

# %%
from syndist.lens import invert_rho, solve_rho

k64 = torch.tensor([k_fv], dtype=torch.float64)
tmax = theta_max_of(k64)
u, v = torch.meshgrid(torch.arange(0, 1280.0, 4), torch.arange(0, 966.0, 4), indexing="xy")
radius = torch.hypot(u - cx_fv, v - cy_fv).reshape(1, -1).double()  # 1×N image radii
methods = {
    "bisection (41 steps)": lambda: invert_rho_bisection(radius, k64, tmax, iterations=41),
    "safeguarded Newton": lambda: solve_rho(radius, k64, tmax, tolerance=1e-12),
    "table + 1 Newton step": lambda: invert_rho(radius, k64, tmax),
}
times = race(methods)
reference = solve_rho(radius, k64, tmax, tolerance=0.0, max_iterations=200)
print(f"{radius.shape[1]} pixels, θ_max = {math.degrees(tmax.item()):.1f}°")
for name, method in methods.items():
    error = (method() - reference).abs().max().item()
    print(f"{name:22s} {times[name] * 1e3:6.1f} ms   max |Δθ| = {error:.1e} rad   "
          f"({times[name] / times['table + 1 Newton step']:.1f}× the table)")
    check(error < 1e-11, f"{name} within 1e-11 rad")
theta_table32 = invert_rho(radius.float(), k64.float(), tmax.float())
compare("float32 table (rad)", theta_table32.double(), reference, atol=1e-6, rtol=0)


# %% [markdown]
# ## C.3 · The camera classes: batches of cameras
#
# The functions of chapter 01 and of this appendix work on raw tensors. The classes hold a **batch** of
# cameras: `k` is B×4 and `cx`, `cy`, `aspect_ratio` are (B,), because WoodScape has about twenty distinct
# calibrations and a batch mixes them. A fisheye camera may also hold `max_angle` (B,), the largest angle of
# incidence its lens sees: its $\theta_{\max}$ is then the smaller of that and chapter 01's limit, so the
# pixels beyond it fall outside `fov_mask()` and the points beyond it are invalid (a camera fitted to an
# OpenCV calibration gets its lens's field of view, [chapter 11](11_your_own_camera.py)); WoodScape's own
# cameras leave it at the cap. The image size is a pair of Python ints shared by the batch (the
# images are stacked into one tensor). A camera never stores a batch of *points*, nor a device of its own
# choosing: it lives where its tensors live, and `to(device, dtype)` returns a moved copy.
#
# Each method validates its input with the helpers of C.5, broadcasts a batch of one against a batch of B
# (one camera for many point clouds, or one point cloud for many cameras), and hands over to the raw
# functions. `project` computes in the *points'* dtype, so float64 points give float64 pixels even through a
# float32 camera (that is what `gradcheck` needs).


# %%
#| export
def _batch_of(name: str, value, batch: int, dtype: torch.dtype, device) -> torch.Tensor:
    """A number, 0-d, (1,) or (B,) tensor as a (B,) tensor of ``dtype`` on ``device``."""
    tensor = torch.as_tensor(value, dtype=dtype, device=device)
    if tensor.dim() == 0 or tensor.shape == (1,):
        tensor = tensor.reshape(1).expand(batch).clone()
    check_shape(name, tensor, "B", {"B": batch})
    check_finite(name, tensor)
    return tensor


def _float_dtype(*values) -> torch.dtype:
    """The floating dtype of the first floating tensor among ``values``, else torch's default."""
    for value in values:
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return value.dtype
    return torch.get_default_dtype()


def _device(*values) -> torch.device:
    for value in values:
        if isinstance(value, torch.Tensor):
            return value.device
    return torch.device("cpu")


def _broadcast_batch(name: str, tensor: torch.Tensor, pattern: str, batch: int) -> tuple[torch.Tensor, int]:
    """Check ``tensor`` against ``pattern`` (first size B) and agree on a batch with the camera's.

    A batch of 1 on either side broadcasts to the other. Returns the tensor and the common batch size.
    """
    sizes = check_shape(name, tensor, pattern)
    check_floating(name, tensor)
    n = sizes["B"]
    if n != batch and n != 1 and batch != 1:
        raise ValueError(
            f"{name}: expected {pattern} with B={batch} (one per camera) or B=1, "
            f"got {format_shape(tensor.shape)}"
        )
    common = max(n, batch)
    return tensor.expand(common, *tensor.shape[1:]), common


def _identity_extrinsic(batch: int, dtype: torch.dtype, device) -> torch.Tensor:
    return torch.eye(4, dtype=dtype, device=device).expand(batch, 4, 4).clone()


class _Camera:
    """What both camera models share: batching, selection, moving, caching rays, crop and resize.

    A subclass lists its batched tensors (first dimension B) in ``_fields`` and implements ``project``,
    ``unproject`` and ``_transform_pixels`` (how crop and resize change its intrinsics).
    """

    _fields: tuple[str, ...] = ()
    range_kind: str = ""

    width: int
    height: int
    extrinsic: torch.Tensor

    def _init_common(self, width, height, extrinsic, batch: int, dtype: torch.dtype, device) -> None:
        self.width = check_size("width", width)
        self.height = check_size("height", height)
        if extrinsic is None:
            extrinsic = _identity_extrinsic(batch, dtype, device)
        extrinsic = torch.as_tensor(extrinsic, dtype=dtype, device=device)
        if extrinsic.shape == (4, 4):
            extrinsic = extrinsic.expand(batch, 4, 4).clone()
        check_shape("extrinsic", extrinsic, "B×4×4", {"B": batch})
        check_finite("extrinsic", extrinsic)
        self.extrinsic = extrinsic
        self._rays_cache: torch.Tensor | None = None

    # -- batch --------------------------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Number of cameras B."""
        return int(getattr(self, self._fields[0]).shape[0])

    @property
    def device(self) -> torch.device:
        return getattr(self, self._fields[0]).device

    @property
    def dtype(self) -> torch.dtype:
        return getattr(self, self._fields[0]).dtype

    def _tensors(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name) for name in self._fields}

    def _rebuild(self, width: int | None = None, height: int | None = None, **tensors: torch.Tensor):
        fields = {**self._tensors(), **tensors}
        return type(self)(
            **fields,
            width=self.width if width is None else width,
            height=self.height if height is None else height,
        )

    def select(self, index):
        """A sub-batch: ``index`` is an int (kept as a batch of 1), a slice, a list, or a tensor of indices
        or a boolean mask."""
        if isinstance(index, numbers.Integral):
            if not -self.batch_size <= int(index) < self.batch_size:
                raise ValueError(
                    f"index: expected -{self.batch_size} ≤ index < {self.batch_size}, got {index}"
                )
            index = slice(int(index), int(index) + 1 if int(index) != -1 else None)
        tensors = {name: tensor[index] for name, tensor in self._tensors().items()}
        if next(iter(tensors.values())).shape[0] == 0:
            raise ValueError(
                f"index: expected a non-empty selection of {self.batch_size} cameras, got {index!r}"
            )
        return self._rebuild(**tensors)

    def __getitem__(self, index):
        return self.select(index)

    @classmethod
    def cat(cls, cameras: Sequence["_Camera"]):
        """Stack a list of cameras (each a batch) into one batch; all must share the model and image size."""
        cameras = list(cameras)
        if not cameras:
            raise ValueError("cameras: expected at least one camera, got an empty list")
        for camera in cameras:
            if not isinstance(camera, cls):
                raise ValueError(f"cameras: expected {cls.__name__} objects, got {type(camera).__name__}")
        first = cameras[0]
        for camera in cameras[1:]:
            if (camera.width, camera.height) != (first.width, first.height):
                raise ValueError(
                    f"cameras: expected one image size, {first.width}×{first.height}, "
                    f"got {camera.width}×{camera.height}"
                )
        tensors = {
            name: torch.cat([getattr(c, name).to(device=first.device, dtype=first.dtype) for c in cameras])
            for name in cls._fields
        }
        return type(first)(**tensors, width=first.width, height=first.height)

    def to(self, device=None, dtype: torch.dtype | None = None, non_blocking: bool = False):
        """A copy on ``device`` and/or in the floating ``dtype`` (``non_blocking``: as ``Tensor.to``'s, for a
        camera in page-locked memory, :meth:`pin_memory`)."""
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype: expected a floating-point dtype, got {dtype}")
        return self._rebuild(**{n: t.to(device=device, dtype=dtype, non_blocking=non_blocking)
                                for n, t in self._tensors().items()})

    def pin_memory(self):
        """A copy whose tensors (and cached tables) are in page-locked host memory, so that
        ``to(device, non_blocking=True)`` copies them to a GPU without waiting for the GPU's queue. A
        ``DataLoader`` with ``pin_memory=True`` calls it on the cameras of its batches (it needs CUDA)."""
        pinned = object.__new__(type(self))
        for name, value in vars(self).items():
            setattr(pinned, name, value.pin_memory() if isinstance(value, (torch.Tensor, InverseRhoTable)) else value)
        return pinned

    # -- rays -----------------------------------------------------------------------------------------------
    def pixel_grid(self) -> torch.Tensor:
        """Every pixel centre, row by row: B×2×(H·W), u = column, v = row (pixel (0, 0) is the centre of the
        top-left pixel)."""
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=self.dtype, device=self.device),
            torch.arange(self.width, dtype=self.dtype, device=self.device),
            indexing="ij",
        )
        grid = torch.stack([u.reshape(-1), v.reshape(-1)])  # 2×(H·W)
        return grid.expand(self.batch_size, 2, self.height * self.width)

    def rays(self) -> torch.Tensor:
        """The ray of every pixel, B×3×H×W (unit-norm for fisheye, z = 1 for pinhole), cached.

        The cache is kept only when no intrinsic requires a gradient (a learned camera recomputes them).
        """
        if self._rays_cache is not None:
            return self._rays_cache
        rays = self._compute_rays()
        if not any(t.requires_grad for t in self._tensors().values()):
            self._rays_cache = rays
        return rays

    def _compute_rays(self) -> torch.Tensor:
        return self.unproject(self.pixel_grid()).reshape(self.batch_size, 3, self.height, self.width)

    # -- crop and resize -------------------------------------------------------------------------------------
    def crop(self, left: int, top: int, width: int, height: int):
        """The camera of the image ``image[..., top:top + height, left:left + width]``.

        Pixel (u, v) of the original becomes (u − left, v − top). The window may extend past the image.
        """
        for name, value in (("left", left), ("top", top)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ValueError(f"{name}: expected an integer (pixels), got {value!r}")
        width, height = check_size("width", width), check_size("height", height)
        return self._transform_pixels(1.0, 1.0, int(left), int(top), width, height)

    def resize(self, width: int, height: int):
        """The camera of the image resized to ``width``×``height`` (aspect changes go into the intrinsics).

        Pixel centres map as u' = (u + 0.5)·sx − 0.5 with sx = width/W (and v with sy = height/H), which
        is what ``torch.nn.functional.interpolate(..., align_corners=False)`` and OpenCV's ``resize`` do.
        """
        width, height = check_size("width", width), check_size("height", height)
        return self._transform_pixels(width / self.width, height / self.height, 0, 0, width, height)

    def _transform_pixels(self, sx: float, sy: float, left: int, top: int, width: int, height: int):
        raise NotImplementedError

    def _remap(self, c: torch.Tensor, offset: int, scale: float) -> torch.Tensor:
        """u' = (u − offset + 0.5)·scale − 0.5 applied to a principal-point coordinate."""
        return (c - offset + 0.5) * scale - 0.5

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(batch_size={self.batch_size}, width={self.width}, height={self.height}, "
            f"dtype={self.dtype}, device={self.device})"
        )


# %%
#| export
class FisheyeCamera(_Camera):
    """A batch of WoodScape radial-polynomial fisheye cameras; range is *distance* along unit rays.

    ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ (pixels), u = ρ·x/χ + cx, v = ρ·y/χ·aspect + cy, with
    χ = √(x² + y²) and θ = atan2(χ, z) (OpenCV camera axes, pixel (0, 0) the centre of the top-left pixel).

    Args:
        k: B×4 (or 4) coefficients k1..k4 (pixels); k1 > 0.
        cx, cy: principal point (pixels), numbers or (B,) tensors.
        aspect_ratio: a number or (B,), > 0 (scales v).
        width, height: image size in pixels, shared by the batch.
        extrinsic: B×4×4 (or 4×4) camera → vehicle transform; identity if omitted.
        max_angle: a number or (B,), the largest angle of incidence the lens sees (rad, half its field of
            view), > 0; ``THETA_CAP`` (135°) if omitted. A camera fitted to an OpenCV calibration gets the
            field of view of the fit (:meth:`from_opencv_fisheye`).

    Attributes:
        theta_max: (B,) largest angle of incidence (rad) inside the field of view: the first root of ρ',
            ``max_angle`` or ``THETA_CAP`` (135°), whichever is smallest. Points beyond it are invalid in
            :meth:`project`, pixels beyond ρ(θ_max) outside :meth:`fov_mask`.

    Example:
        >>> camera = FisheyeCamera.from_woodscape("calibration/00000_FV.json")
        >>> pixels, valid = camera.project(points)   # points B×3×N, metres
        >>> points_again = camera.unproject(pixels) * points.norm(dim=1, keepdim=True)
    """

    _fields = ("k", "cx", "cy", "aspect_ratio", "extrinsic", "max_angle")
    range_kind = "distance"

    def __init__(self, k, cx, cy, aspect_ratio, width: int, height: int, extrinsic=None, max_angle=None):
        dtype, device = _float_dtype(k, cx, cy, aspect_ratio), _device(k, cx, cy, aspect_ratio)
        k = torch.as_tensor(k, dtype=dtype, device=device)
        if k.dim() == 1:
            k = k[None]
        batch = check_shape("k", k, "B×4")["B"]
        check_finite("k", k)
        check_positive("k1", k[:, 0])
        self.k = k
        self.cx = _batch_of("cx", cx, batch, dtype, device)
        self.cy = _batch_of("cy", cy, batch, dtype, device)
        self.aspect_ratio = _batch_of("aspect_ratio", aspect_ratio, batch, dtype, device)
        check_positive("aspect_ratio", self.aspect_ratio)
        self._init_common(width, height, extrinsic, batch, dtype, device)
        max_angle = THETA_CAP if max_angle is None else max_angle
        self.max_angle = _batch_of("max_angle", max_angle, batch, dtype, device)
        check_positive("max_angle", self.max_angle)
        self.theta_max = torch.minimum(theta_max_of(self.k), self.max_angle)
        self._inverse_table: InverseRhoTable | None = None

    # -- OpenCV's fisheye model (chapter 11 writes the fit, next to its explanation) ------------------------
    @classmethod
    def from_opencv_fisheye(cls, K, D, width: int, height: int, extrinsic=None, max_error: float = 1.0,
                            dtype: torch.dtype = torch.float32, device=None,
                            max_angle: float | None = None) -> "FisheyeCamera":
        """One camera fitted to an OpenCV (Kannala–Brandt) calibration ``K``, ``D`` over the lens's field of
        view (``max_angle``, rad; 95° by default): :func:`syndist.camera_opencv.fisheye_from_opencv`."""
        from syndist.camera_opencv import fisheye_from_opencv  # the fit is written in chapter 11

        return fisheye_from_opencv(K, D, width, height, extrinsic, max_error, dtype, device, max_angle=max_angle)

    @classmethod
    def from_opencv_file(cls, path, max_error: float = 1.0, dtype: torch.dtype = torch.float32,
                         device=None, max_angle: float | None = None) -> "FisheyeCamera":
        """One camera from an OpenCV FileStorage calibration file:
        :func:`syndist.camera_opencv.fisheye_from_opencv_file`."""
        from syndist.camera_opencv import fisheye_from_opencv_file  # appendix I

        return fisheye_from_opencv_file(path, max_error, dtype, device, max_angle=max_angle)

    def to_opencv_fisheye(self, index: int = 0, bound: float = 1.0, step: int = 1):
        """Camera ``index`` as an OpenCV fisheye calibration (K, D and the fit's report):
        :func:`syndist.camera_opencv.fisheye_to_opencv`."""
        from syndist.camera_opencv import fisheye_to_opencv  # chapter 11

        return fisheye_to_opencv(self, index, bound, step)

    # -- WoodScape ------------------------------------------------------------------------------------------
    @classmethod
    def from_woodscape(cls, calib, dtype: torch.dtype = torch.float32, device=None) -> "FisheyeCamera":
        """A batch of one camera from a WoodScape calibration (a dict or the path to its JSON file).

        Reads ``intrinsic.{k1,k2,k3,k4,cx_offset,cy_offset,aspect_ratio,width,height}`` with
        cx = W/2 − 0.5 + cx_offset, cy = H/2 − 0.5 + cy_offset, and ``extrinsic.quaternion`` (x, y, z, w),
        ``extrinsic.translation`` (metres) as the camera → vehicle transform. ``intrinsic.model``, when
        present, must be ``"radial_poly"`` (and ``intrinsic.poly_order``, when present, 4).
        ``intrinsic.max_angle`` (rad), when present, is the lens's field of view (``max_angle``): syndist
        writes it for a camera fitted to an OpenCV calibration (:meth:`to_woodscape`); WoodScape's own
        files have none.

        Raises:
            ValueError: naming the file (or ``calibration dict``) and the key: a missing key, another
                model, a non-positive or fractional size, a NaN or infinite coefficient, a zero quaternion.
            FileNotFoundError: no such file.
        """
        data, source = _read_calibration(calib)
        intrinsic = _lookup(data, "intrinsic", source)
        model = intrinsic.get("model", "radial_poly") if isinstance(intrinsic, Mapping) else None
        if model != "radial_poly":
            raise ValueError(f"{source}: intrinsic.model: expected 'radial_poly', got {model!r}")
        if "poly_order" in intrinsic and intrinsic["poly_order"] != 4:
            raise ValueError(f"{source}: intrinsic.poly_order: expected 4, got {intrinsic['poly_order']!r}")
        k = [_number(data, f"intrinsic.k{i}", source) for i in range(1, 5)]
        width = check_size(f"{source}: intrinsic.width", _lookup(data, "intrinsic.width", source))
        height = check_size(f"{source}: intrinsic.height", _lookup(data, "intrinsic.height", source))
        aspect_ratio = _number(data, "intrinsic.aspect_ratio", source)
        check_positive(f"{source}: intrinsic.aspect_ratio", aspect_ratio)
        check_positive(f"{source}: intrinsic.k1", k[0])
        cx = width / 2 - 0.5 + _number(data, "intrinsic.cx_offset", source)
        cy = height / 2 - 0.5 + _number(data, "intrinsic.cy_offset", source)
        max_angle = _number(data, "intrinsic.max_angle", source) if "max_angle" in intrinsic else None
        if max_angle is not None:
            check_positive(f"{source}: intrinsic.max_angle", max_angle)
        quaternion = _numbers(data, "extrinsic.quaternion", 4, source)
        translation = _numbers(data, "extrinsic.translation", 3, source)
        if math.hypot(*quaternion) == 0:
            raise ValueError(
                f"{source}: extrinsic.quaternion: expected a non-zero quaternion, got {quaternion}"
            )
        extrinsic = pose_from_quaternion(
            torch.tensor(quaternion, dtype=torch.float64), torch.tensor(translation, dtype=torch.float64)
        )
        return cls(
            torch.tensor([k], dtype=dtype, device=device),
            torch.tensor([cx], dtype=dtype, device=device),
            torch.tensor([cy], dtype=dtype, device=device),
            torch.tensor([aspect_ratio], dtype=dtype, device=device),
            width,
            height,
            extrinsic.to(dtype=dtype, device=device)[None],
            max_angle,
        )

    def to_woodscape(self, index: int = 0, name: str = "FV") -> dict:
        """Camera ``index`` as a WoodScape calibration dict (what :meth:`from_woodscape` reads back).

        A camera whose ``max_angle`` is below ``THETA_CAP`` (one fitted to an OpenCV calibration) also gets
        ``intrinsic.max_angle`` (rad), so that the pixels beyond its field of view stay outside
        :meth:`fov_mask` when the file is read back.
        """
        one = self.select(index)
        k = one.k[0].double().tolist()
        quaternion = quaternion_from_rotation(one.extrinsic[0, :3, :3].double())
        limited = bool(one.max_angle[0] < torch.tensor(THETA_CAP, dtype=one.dtype))  # the cap in the same dtype
        field = {"max_angle": float(one.max_angle[0])} if limited else {}
        return {
            "extrinsic": {
                "quaternion": quaternion.tolist(),
                "translation": one.extrinsic[0, :3, 3].double().tolist(),
            },
            "intrinsic": {
                "aspect_ratio": float(one.aspect_ratio[0]),
                "cx_offset": float(one.cx[0]) - self.width / 2 + 0.5,
                "cy_offset": float(one.cy[0]) - self.height / 2 + 0.5,
                "height": float(self.height),
                "k1": k[0],
                "k2": k[1],
                "k3": k[2],
                "k4": k[3],
                **field,
                "model": "radial_poly",
                "poly_order": 4,
                "width": float(self.width),
            },
            "name": name,
        }

    # -- geometry -------------------------------------------------------------------------------------------
    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels of camera-frame points, and whether each is inside the lens's field of view.

        Args:
            points: B×3×N (any length unit), B equal to the camera batch or 1 on either side.

        Returns:
            pixels: B×2×N, in the points' dtype (differentiable in the points and the intrinsics).
            valid: B×N bool, θ ≤ θ_max and not the origin. It says nothing about the image bounds: a valid
                pixel may lie outside the W×H image.

        Points with a NaN or infinite coordinate are not rejected (that would cost a scan of the points
        and, on a GPU, a synchronisation): they get ``valid = False``, and their pixels may be NaN.
        """
        points, batch = _broadcast_batch("points", points, "B×3×N", self.batch_size)
        k, cx, cy, aspect, theta_max = self._params(batch, points.dtype, points.device)
        return fisheye_project(points, k, cx, cy, aspect, theta_max)

    def unproject(self, pixels: torch.Tensor) -> torch.Tensor:
        """Unit-norm rays of pixels, B×3×N: ``points = rays * distance``.

        Pixels beyond the image radius ρ(θ_max) get the ray at θ_max in their direction (see
        :meth:`fov_mask`). NaN propagates: a pixel with a NaN or infinite coordinate gets a ray with a NaN
        component (no error, no effect on the other pixels).

        Args:
            pixels: B×2×N (pixels, (0, 0) the centre of the top-left pixel), B as in :meth:`project`.
        """
        pixels, batch = _broadcast_batch("pixels", pixels, "B×2×N", self.batch_size)
        k, cx, cy, aspect, theta_max = self._params(batch, pixels.dtype, pixels.device)
        return fisheye_unproject(
            pixels, k, cx, cy, aspect, theta_max, self.inverse_table().expand(batch, pixels.device)
        )

    def _compute_rays(self) -> torch.Tensor:
        # Same formula as unproject(pixel_grid()), but the offsets of a row (columns) are shared by every
        # row, so they are built as B×1×W and B×H×1 and broadcast: fewer full-size passes over memory.
        u = torch.arange(self.width, dtype=self.dtype, device=self.device)
        v = torch.arange(self.height, dtype=self.dtype, device=self.device)
        mx = u[None, None, :] - self.cx[:, None, None]  # B×1×W
        my = (v[None, :, None] - self.cy[:, None, None]) / self.aspect_ratio[:, None, None]  # B×H×1
        return fisheye_rays(mx, my, self.k, self.theta_max, self.inverse_table())  # B×3×H×W

    def inverse_table(self, cache: dict | None = None) -> "InverseRhoTable":
        """The cached :func:`inverse_rho_table` of the batch (θ at evenly spaced radii), on its device.

        ``cache``: a dict kept from batch to batch, to solve each set of distinct lenses once
        (:func:`shared_inverse_rho_table`; for CPU cameras, e.g. in a DataLoader worker).
        """
        if self._inverse_table is None:
            self._inverse_table = inverse_rho_table(self.k, self.theta_max) if cache is None else \
                shared_inverse_rho_table(self.k, self.theta_max, cache)
        return self._inverse_table

    def to(self, device=None, dtype: torch.dtype | None = None, non_blocking: bool = False) -> "FisheyeCamera":
        """A copy on ``device`` and/or in the floating ``dtype``. In the same dtype, ``theta_max`` and the
        inverse table already computed move along: a camera prepared on the CPU (by a DataLoader worker:
        :meth:`inverse_table`) reaches the GPU with nothing left to solve, and nothing to read back."""
        moved = super().to(device, dtype, non_blocking)
        if dtype is None or dtype == self.dtype:
            moved.theta_max = self.theta_max.to(moved.device, non_blocking=non_blocking)
            if self._inverse_table is not None:
                moved._inverse_table = self._inverse_table.expand(self.batch_size, moved.device, non_blocking)
        return moved

    def fov_mask(self) -> torch.Tensor:
        """B×1×H×W bool: pixels whose image radius is within ρ(θ_max), i.e. whose ray is inside the lens's
        field of view (θ ≤ θ_max); the others are invalid: their :meth:`unproject` ray is clamped to θ_max."""
        mx = self.pixel_grid()[:, 0] - self.cx[:, None]
        my = (self.pixel_grid()[:, 1] - self.cy[:, None]) / self.aspect_ratio[:, None]
        limit = rho(self.theta_max[:, None], self.k)
        return (torch.hypot(mx, my) <= limit).reshape(self.batch_size, 1, self.height, self.width)

    def _params(self, batch: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
        def fit(t: torch.Tensor) -> torch.Tensor:
            t = t.to(dtype=dtype, device=device)
            return t.expand(batch, *t.shape[1:])

        return tuple(fit(t) for t in (self.k, self.cx, self.cy, self.aspect_ratio, self.theta_max))

    def _transform_pixels(self, sx, sy, left, top, width, height) -> "FisheyeCamera":
        # u' − cx' = sx·(u − cx) = (sx·k-polynomial)·x/χ;  v' − cy' = sy·(v − cy) = (sx·ρ)·y/χ·(aspect·sy/sx)
        return self._rebuild(
            k=self.k * sx,
            cx=self._remap(self.cx, left, sx),
            cy=self._remap(self.cy, top, sy),
            aspect_ratio=self.aspect_ratio * (sy / sx),
            width=width,
            height=height,
        )


# %%
#| export
class PinholeCamera(_Camera):
    """A batch of pinhole cameras; range is *depth* (z), rays have z = 1.

    u = fx·x/z + cx, v = fy·y/z + cy (OpenCV axes, pixel (0, 0) the centre of the top-left pixel).

    Args:
        fx, fy: focal lengths (pixels), numbers or (B,) tensors, > 0.
        cx, cy: principal point (pixels), numbers or (B,).
        width, height: image size, shared by the batch.
        extrinsic: B×4×4 (or 4×4) camera → vehicle transform; identity if omitted.
    """

    _fields = ("fx", "fy", "cx", "cy", "extrinsic")
    range_kind = "depth"
    min_depth = 1e-6
    """Depths below this (same unit as the points) are invalid; the division uses it instead of z there."""

    def __init__(self, fx, fy, cx, cy, width: int, height: int, extrinsic=None):
        dtype, device = _float_dtype(fx, fy, cx, cy), _device(fx, fy, cx, cy)
        sizes = [torch.as_tensor(v).reshape(-1).shape[0] for v in (fx, fy, cx, cy)]
        batch = max(sizes)
        self.fx = _batch_of("fx", fx, batch, dtype, device)
        self.fy = _batch_of("fy", fy, batch, dtype, device)
        check_positive("fx", self.fx)
        check_positive("fy", self.fy)
        self.cx = _batch_of("cx", cx, batch, dtype, device)
        self.cy = _batch_of("cy", cy, batch, dtype, device)
        self._init_common(width, height, extrinsic, batch, dtype, device)

    @classmethod
    def from_matrix(cls, K: torch.Tensor, width: int, height: int, extrinsic=None) -> "PinholeCamera":
        """From intrinsic matrices K, B×3×3 (or 3×3), ignoring any skew."""
        K = torch.as_tensor(K)
        if K.dim() == 2:
            K = K[None]
        check_shape("K", K, "B×3×3")
        return cls(K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], width, height, extrinsic)

    @property
    def K(self) -> torch.Tensor:
        """Intrinsic matrices, B×3×3."""
        K = torch.zeros(self.batch_size, 3, 3, dtype=self.dtype, device=self.device)
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = self.fx, self.fy, self.cx, self.cy, 1.0
        return K

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels of camera-frame points, and ``valid`` = in front of the camera (z > ``min_depth``).

        Args:
            points: B×3×N, B equal to the camera batch or 1 on either side.

        Returns:
            pixels B×2×N (finite for finite points: z ≤ min_depth is replaced by min_depth in the division,
            so invalid pixels are meaningless but never NaN) and valid B×N bool. A point with a NaN or
            infinite coordinate is not rejected: valid is False there and its pixel may be NaN or infinite.
        """
        points, batch = _broadcast_batch("points", points, "B×3×N", self.batch_size)
        fx, fy, cx, cy = self._params(batch, points.dtype, points.device)
        x, y, z = points.unbind(dim=1)  # each B×N
        valid = (z > self.min_depth) & ((x + y + z) * 0 == 0)  # (x + y + z)·0 is NaN for NaN or ±inf
        z_safe = torch.where(valid, z, torch.full_like(z, self.min_depth))
        u = fx[:, None] * x / z_safe + cx[:, None]
        v = fy[:, None] * y / z_safe + cy[:, None]
        return torch.stack([u, v], dim=1), valid

    def unproject(self, pixels: torch.Tensor) -> torch.Tensor:
        """Rays with z = 1 of pixels B×2×N, B×3×N: ``points = rays * depth``. NaN or infinite pixels
        propagate into their rays (no error)."""
        pixels, batch = _broadcast_batch("pixels", pixels, "B×2×N", self.batch_size)
        fx, fy, cx, cy = self._params(batch, pixels.dtype, pixels.device)
        x = (pixels[:, 0] - cx[:, None]) / fx[:, None]
        y = (pixels[:, 1] - cy[:, None]) / fy[:, None]
        return torch.stack([x, y, torch.ones_like(x)], dim=1)

    def _params(self, batch: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
        return tuple(
            t.to(dtype=dtype, device=device).expand(batch) for t in (self.fx, self.fy, self.cx, self.cy)
        )

    def _transform_pixels(self, sx, sy, left, top, width, height) -> "PinholeCamera":
        return self._rebuild(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self._remap(self.cx, left, sx),
            cy=self._remap(self.cy, top, sy),
            width=width,
            height=height,
        )


# %% [markdown]
# The lens functions (the cells above that work on ρ and its inverse, and chapter 01's) make the module
# `syndist.lens`, which the classes call. The OpenCV lens fit and the calibration files that the classes'
# `from_opencv_fisheye`, `from_opencv_file` and `to_opencv_fisheye` call live in `syndist.camera_opencv`
# (chapter 11, appendix I). Names of either that `syndist.camera` held in earlier versions still answer
# there, with a `DeprecationWarning` saying where they went (appendix F, §8).

# %%
#| export
from syndist.moved import moved_names

__getattr__ = moved_names("syndist.camera", {
    **dict.fromkeys(("rho_derivative", "fisheye_project_autograd", "solve_rho", "FisheyeProjection",
                     "INVERSE_TABLE_SIZE", "INVERSE_TABLE_CACHE", "invert_rho"), "syndist.lens"),
    **dict.fromkeys(("OPENCV_MAX_ANGLE", "LensFitReport", "LensFitError", "kannala_brandt_radius",
                     "kannala_brandt_field_of_view", "fit_woodscape_to_opencv", "fisheye_from_opencv",
                     "OpenCVFisheye", "fisheye_to_opencv", "read_opencv_fisheye", "write_opencv_fisheye",
                     "fisheye_from_opencv_file"), "syndist.camera_opencv"),
})


# %% [markdown]
# ## C.4 · How accurate is the unprojection?
#
# The map on the left is the angle between `rays()` of the float32 FV camera (what training uses) and a
# float64 bisection reference, for every fourth pixel. On the right, the same error against the angle of
# incidence, for the float32 and the float64 camera, with the 1e-6 rad the course asks for. The error is
# the dtype's rounding, growing with θ like the ulp of the numbers involved, with no structure from the
# method; and `project(unproject(p))` returns to within a small fraction of a pixel.

# %%
from syndist.camera import FisheyeCamera, PinholeCamera  # the classes above, as the package exports them

fv = FisheyeCamera.from_woodscape(FV)
sub = 4
grid = fv.pixel_grid().reshape(1, 2, 966, 1280)[:, :, ::sub, ::sub].reshape(1, 2, -1)
fv64 = fv.to(dtype=torch.float64)
offsets = grid.double() - torch.stack([fv64.cx, fv64.cy], dim=1)[..., None]
radius64 = offsets.norm(dim=1)
theta_ref = invert_rho_bisection(radius64, fv64.k, fv64.theta_max, iterations=52)  # to float64 rounding
ray_ref = torch.cat(
    [offsets / radius64.clamp_min(1e-300)[:, None] * theta_ref.sin()[:, None], theta_ref.cos()[:, None]],
    dim=1,
)
shape = (966 // sub + 1, 1280 // sub)
angle_error = {}
for name, camera in (("float32", fv), ("float64", fv64)):
    rays_sub = camera.rays()[:, :, ::sub, ::sub].reshape(1, 3, -1).double()
    angle_error[name] = torch.linalg.cross(rays_sub, ray_ref, dim=1).norm(dim=1)[0]  # sin of the angle
reprojected, _ = fv.project(fv.unproject(grid))
pixel_error = (reprojected - grid).norm(dim=1).max().item()
print(
    f"max angular error: float32 {angle_error['float32'].max():.1e} rad, "
    f"float64 {angle_error['float64'].max():.1e} rad;"
    f" max reprojection error (float32) {pixel_error:.1e} px"
)
check(angle_error["float32"].max() < 1e-6, "float32 rays within 1e-6 rad")
check(angle_error["float64"].max() < 1e-12, "float64 rays within 1e-12 rad")
check(pixel_error < 1e-2, "project(unproject(p)) within 0.01 px")

fig, axes = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [1.25, 1]})
image = axes[0].imshow(
    np.log10(angle_error["float32"].reshape(shape).numpy() + 1e-12), extent=(0, 1280, 966, 0)
)
axes[0].set(title="float32 rays(): angle to the float64 reference")
plt.colorbar(image, ax=axes[0], label="log10 error (rad)", fraction=0.035)
degrees = np.degrees(theta_ref[0].numpy())
for name, color in (("float32", "tab:blue"), ("float64", "tab:orange")):
    axes[1].scatter(degrees[::7], angle_error[name][::7].numpy() + 1e-18, s=1, color=color, label=name)
axes[1].axhline(1e-6, color="k", ls="--", lw=0.8, label="1e-6 rad")
axes[1].set(
    yscale="log",
    ylim=(1e-18, 1e-5),
    xlabel="angle of incidence θ (degrees)",
    ylabel="error (rad)",
    title="error against the angle",
)
axes[1].legend(loc="center right", markerscale=6)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## C.5 · One way to say no: the validation helper
#
# Every public function of `syndist` checks its inputs at the boundary, in one style: the message names the
# argument, then gives what was expected against what was found, as in
# `points: expected B×3×N, got 2×4×10`. A shape pattern is a string of sizes joined by `×`: digits are
# fixed sizes, letters are free sizes that must agree wherever the same letter appears; `check_shape`
# returns the sizes it bound, so a second call can insist on the same `B`. This module,
# `syndist.validation`, is exported from this appendix and used by every chapter.
#
# A shape is known on the host; a *value* is not. `check_finite` and `check_positive` on a tensor read one
# flag back from the device, and on a GPU that read waits for every queued kernel: a synchronisation. A
# public function called by a person can afford it; the training step, which passes its batch through
# dozens of them, cannot. So `value_checks(False)` turns the value checks off inside a `with` block (numbers,
# which live on the host, are still checked, and so is every shape): the trainer runs its step in one,
# unless `run.debug_checks` asks for them ([appendix F](f_training_machinery.py)).

# %%
#| export validation
"""Input validation at the public boundary of syndist: one helper style, used by every module.

Every check raises ``ValueError`` with a message that names the argument and gives what was expected
against what was found, e.g. ``points: expected B×3×N, got 2×4×10``.

A shape pattern is a string of sizes joined by ``×`` (the multiplication sign): digits are fixed sizes
(``3``), names are free sizes (``B``, ``N``, ``H``) that must be equal wherever the same name appears, and
``*`` is any size. :func:`check_shape` returns the sizes it bound, so that later calls can require the
same ones::

    sizes = check_shape("points", points, "B×3×N")
    check_shape("valid", valid, "B×N", sizes)   # same B and N as points
"""

import contextlib
import contextvars
import math
import numbers
import re
from collections.abc import Iterator, Mapping

import torch

_SIZE_TOKEN = re.compile(r"^(?:\d+|[A-Za-z][A-Za-z0-9_]*|\*)$")

_VALUE_CHECKS = contextvars.ContextVar("syndist_value_checks", default=True)
"""Whether the checks that read a tensor's values run (:func:`value_checks`); on unless a block turns them off."""


@contextlib.contextmanager
def value_checks(enabled: bool = True) -> Iterator[None]:
    """Turn the checks that read a tensor's values on or off inside a ``with`` block (and back after it).

    :func:`check_finite` and :func:`check_positive` on a tensor read a flag back from its device: on a GPU, a
    synchronisation that waits for every queued kernel. A training step, which passes its batch through
    dozens of them, runs them off (``run.debug_checks`` turns them back on); a function called
    directly checks as always. Checks of numbers (on the host) and of shapes and dtypes are never turned off.
    The setting is the calling thread's (a ``contextvars`` variable, like ``torch.no_grad``).

    Example:
        >>> with value_checks(False):
        ...     check_finite("x", torch.tensor(float("nan")))   # not read: no error
    """
    token = _VALUE_CHECKS.set(bool(enabled))
    try:
        yield
    finally:
        _VALUE_CHECKS.reset(token)


def value_checks_enabled() -> bool:
    """Whether the checks that read a tensor's values run here (see :func:`value_checks`)."""
    return _VALUE_CHECKS.get()


def format_shape(shape) -> str:
    """A shape as the messages write it: ``torch.Size([2, 4, 10])`` → ``"2×4×10"``, ``()`` → ``"a scalar"``.
    """
    return "×".join(str(int(size)) for size in shape) if len(shape) else "a scalar"


def _pattern_tokens(pattern: str) -> list[str]:
    tokens = pattern.split("×") if pattern else []
    for token in tokens:
        if not _SIZE_TOKEN.match(token):
            raise ValueError(f"pattern: expected sizes joined by '×' like 'B×3×N', got {pattern!r}")
    return tokens


def check_tensor(name: str, value) -> torch.Tensor:
    """Return ``value`` if it is a ``torch.Tensor``; raise ``ValueError`` naming ``name`` otherwise."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor, got {type(value).__name__}")
    return value


def check_shape(name: str, tensor, pattern: str, sizes: Mapping[str, int] | None = None) -> dict[str, int]:
    """Check that ``tensor`` has the shape ``pattern``, e.g. ``"B×3×N"``.

    Args:
        name: the argument's name, first word of the error message.
        tensor: the tensor to check.
        pattern: sizes joined by ``×``: digits are fixed, names are free but equal wherever they repeat
            (and equal to ``sizes[name]`` when given), ``*`` is any size.
        sizes: sizes already known, e.g. from an earlier call.

    Returns:
        ``sizes`` (a new dict) with the names bound by this call added.

    Raises:
        ValueError: ``"points: expected B×3×N, got 2×4×10"``; when a known size is violated, the message
            says which, e.g. ``"valid: expected B×N with B=2, got 3×10"``.
    """
    check_tensor(name, tensor)
    tokens = _pattern_tokens(pattern)
    known = dict(sizes or {})
    bound = dict(known)
    ok = tensor.dim() == len(tokens)
    if ok:
        for token, size in zip(tokens, tensor.shape):
            if token == "*":
                continue
            if token.isdigit():
                ok = size == int(token)
            elif token in bound:
                ok = size == bound[token]
            else:
                bound[token] = int(size)
            if not ok:
                break
    if not ok:
        constraints = ", ".join(f"{t}={known[t]}" for t in dict.fromkeys(tokens) if t in known)
        where = f" with {constraints}" if constraints else ""
        raise ValueError(f"{name}: expected {pattern}{where}, got {format_shape(tensor.shape)}")
    return bound


def check_floating(name: str, tensor) -> torch.Tensor:
    """Require a floating-point tensor: ``"points: expected a floating-point tensor, got torch.int64"``."""
    check_tensor(name, tensor)
    if not tensor.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {tensor.dtype}")
    return tensor


def _first_failure(values: torch.Tensor, ok: torch.Tensor) -> str:
    """``"-1"`` for a scalar, ``"-1 at index (1,)"`` for the first failing element of a tensor."""
    index = tuple(int(i) for i in torch.nonzero(~ok)[0]) if values.dim() else ()
    value = values[index].item() if index else values.item()
    return f"{value:g}" + (f" at index {index}" if index else "")


def _as_values(name: str, value) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a number, got {type(value).__name__} {value!r}")
    return torch.tensor(float(value), dtype=torch.float64)


def check_finite(name: str, value) -> None:
    """Require finite values (no NaN, no ±inf): ``"k: expected finite values, got nan at index (0, 2)"``.

    ``value`` is a number or a tensor; a tensor is not read inside ``value_checks(False)``.
    """
    values = _as_values(name, value)
    if isinstance(value, torch.Tensor) and not _VALUE_CHECKS.get():
        return
    ok = torch.isfinite(values) if values.is_floating_point() else torch.ones_like(values, dtype=torch.bool)
    if not bool(ok.all()):
        raise ValueError(f"{name}: expected finite values, got {_first_failure(values, ok)}")


def check_positive(name: str, value) -> None:
    """Require values > 0 (NaN fails too): ``"aspect_ratio: expected > 0, got -1 at index (1,)"``.

    ``value`` is a number or a tensor; a tensor is not read inside ``value_checks(False)``.
    """
    values = _as_values(name, value)
    if isinstance(value, torch.Tensor) and not _VALUE_CHECKS.get():
        return
    ok = values > 0
    if not bool(ok.all()):
        raise ValueError(f"{name}: expected > 0, got {_first_failure(values, ok)}")


def check_size(name: str, value) -> int:
    """An image size: an integer > 0 (an integral float such as JSON's ``1280.0`` is accepted).

    Returns:
        The size as a Python ``int``.

    Raises:
        ValueError: ``"width: expected an integer > 0, got 0"`` (or ``got 12.5``, ``got 'abc'``).
    """
    if isinstance(value, torch.Tensor) and value.dim() == 0:
        value = value.item()
    integral = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if isinstance(value, numbers.Real) and not isinstance(value, bool) and not integral:
        integral = math.isfinite(value) and float(value).is_integer()
    if not integral or int(value) <= 0:
        raise ValueError(f"{name}: expected an integer > 0, got {value!r}")
    return int(value)


def weights_mismatch(expected, weights: Mapping, shown: int = 3, optional=frozenset()) -> str:
    """What keeps ``weights`` from loading strictly where ``expected`` is: ``""`` when they fit.

    Args:
        expected: a module, or the state dict it would load (``module.state_dict()``).
        weights: the state dict offered, ``{key: tensor}``.
        shown: how many keys of each kind the text names (the rest are counted).
        optional: keys of ``expected`` that ``weights`` may lack.

    Returns:
        ``"missing keys: a, b; unexpected keys: c; other shapes: d 2×3 (expected 3×3)"``, the parts that
        apply, for the message of an error that names the file the weights came from.
    """
    own = expected.state_dict() if hasattr(expected, "state_dict") else expected
    missing = [k for k in own if k not in weights and k not in optional]
    unexpected = [k for k in weights if k not in own]
    shapes = [f"{k} {format_shape(weights[k].shape)} (expected {format_shape(own[k].shape)})" for k in own
              if k in weights and isinstance(weights[k], torch.Tensor)
              and tuple(weights[k].shape) != tuple(own[k].shape)]
    parts = []
    for what, items in (("missing keys", missing), ("unexpected keys", unexpected), ("other shapes", shapes)):
        if items:
            more = f" and {len(items) - shown} more" if len(items) > shown else ""
            parts.append(f"{what}: {', '.join(items[:shown])}{more}")
    return "; ".join(parts)


# %% [markdown]
# Checks of the checks: the messages are the contract, so they are asserted word for word.

# %%
from syndist.validation import check_finite, check_positive, check_shape, check_size, value_checks


def error_of(function, *args):
    try:
        function(*args)
    except ValueError as error:
        return str(error)
    raise AssertionError("no error raised")


for got, expected in [
    (error_of(check_shape, "points", torch.zeros(2, 4, 10), "B×3×N"), "points: expected B×3×N, got 2×4×10"),
    (error_of(check_shape, "valid", torch.zeros(3, 10), "B×N", {"B": 2, "N": 10}),
     "valid: expected B×N with B=2, N=10, got 3×10"),
    (error_of(check_positive, "width", -3), "width: expected > 0, got -3"),
    (error_of(check_finite, "k", torch.tensor([[1.0, 2.0, float("nan"), 4.0]])),
     "k: expected finite values, got nan at index (0, 2)"),
]:
    check(got == expected, f"message {expected!r}")
check(check_shape("points", torch.zeros(2, 3, 10), "B×3×N") == {"B": 2, "N": 10}, "check_shape returns the sizes")
check(check_size("width", 1280.0) == 1280, "JSON's 1280.0 is a size")
with value_checks(False):
    check_finite("k", torch.tensor(float("nan")))  # not read
    check(error_of(check_positive, "width", -3) == "width: expected > 0, got -3",
          "value_checks(False) skips the tensors' values, not the numbers'")
check(error_of(check_finite, "k", torch.tensor(float("nan"))) == "k: expected finite values, got nan",
      "after the block, tensors are checked again")


# %% [markdown]
# ## Summary
#
# - The fisheye projection's 2×3 Jacobian has a closed form; written by hand in a `torch.autograd.Function`
#   it halves the passes over memory of autograd's replay and gives the same values and gradients (checked
#   against autograd and by `gradcheck`). A floor $\varepsilon = \text{tiny}^{1/4}$ on $\chi$ replaces the
#   `torch.where` on the optical axis.
# - Inverting $\rho$ once per camera on a table, and only interpolating per pixel (plus one Newton step in
#   float64), is faster than per-pixel Newton or bisection asked for the same accuracy, and accurate to the
#   dtype's rounding; the implicit function theorem gives its gradient without back-propagating a loop.
# - `syndist.validation` is the one style in which the package says no.
#
# ## References
#
# - PyTorch documentation, *Extending torch.autograd* (`torch.autograd.Function`, `once_differentiable`).
# - W. H. Press et al. *Numerical Recipes*, 3rd ed., Sec. 9.4 (Newton–Raphson with bracketing, `rtsafe`).
# - E. Riba et al. *Kornia: an open source differentiable computer vision library for PyTorch.* WACV 2020.
