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

# Generated from exercises/solutions/01_fisheye_geometry.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 01 · the equidistant lens and the Newton step
#
# **Part 1.** The *equidistant* fisheye ("f-theta") lens maps the angle of incidence θ to the image radius
# ρ = f·θ. Write `equidistant_project(points, f, cx, cy)`: points B×3×N in the camera frame (x right, y down,
# z forward) to pixels B×2×N, with u = ρ·x/χ + cx, v = ρ·y/χ + cy, χ = √(x² + y²), θ = atan2(χ, z). A point
# on the optical axis (χ = 0) must land on (cx, cy), and a point in the plane of the lens (z = 0, θ = 90°:
# a 190° lens sees it) where the formula puts it, both with no NaN in the pixels **or in the gradients**
# (hint: `torch.where`, and never take √0; remember that both branches of a `torch.where` are computed, and
# differentiated, everywhere).
#
# **Part 2.** The WoodScape lens has ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴, with no closed-form inverse. Write
# `rho_derivative(theta, k)` (dρ/dθ) and `newton_inverse(r, k, steps)`: start at θ₀ = r/k1 (the equidistant
# guess) and take `steps` Newton steps θ ← θ − (ρ(θ) − r)/ρ'(θ). Shapes: `r` is (N,) pixels, `k` a list of
# four numbers. (Chapter 01 explains why this converges on the part of ρ that is increasing.)
#
# Write all three yourself: while the check runs your functions, the package's `syndist.camera` projection,
# `rho_derivative` and inverses of ρ refuse to be called.

# %%
import math

import torch

from syndist.grading import check, compare, forbid

K_FV = [339.749, -31.988, 48.275, -7.201]  # the WoodScape front camera


def equidistant_project(points: torch.Tensor, f: float, cx: float, cy: float) -> torch.Tensor:
    """Pixels B×2×N of camera-frame points B×3×N through the lens ρ = f·θ."""
    raise NotImplementedError  # your code here


def rho(theta: torch.Tensor, k) -> torch.Tensor:
    """ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ (given)."""
    return theta * (k[0] + theta * (k[1] + theta * (k[2] + theta * k[3])))


def rho_derivative(theta: torch.Tensor, k) -> torch.Tensor:
    """dρ/dθ (pixels per radian)."""
    raise NotImplementedError  # your code here


def newton_inverse(r: torch.Tensor, k, steps: int = 5) -> torch.Tensor:
    """θ with ρ(θ) = r, by ``steps`` Newton steps from θ₀ = r/k1."""
    raise NotImplementedError  # your code here


# %% [markdown]
# ## Check
#
# Run this cell. It compares your projection with the formula evaluated point by point in plain Python,
# checks the optical axis and a point in the plane of the lens with their gradients (worked out by hand),
# checks your derivative against autograd, and your inverse against a bisection that needs no derivative.

# %%
no_shortcuts = forbid("syndist.lens.fisheye_project", "syndist.lens.fisheye_project_autograd",
                      "syndist.lens.FisheyeProjection.forward", "syndist.lens.rho_derivative",
                      "syndist.lens.solve_rho", "syndist.lens.invert_rho")  # refused while your code runs
generator = torch.Generator().manual_seed(0)
points = torch.randn(2, 3, 200, generator=generator, dtype=torch.float64) * 5
points[0, :, 0] = torch.tensor([0.0, 0.0, 2.0])  # a point on the optical axis
points[1, 2, :10] = 0.0  # points in the plane of the lens, θ = 90°
f, cx, cy = 320.0, 639.5, 479.5
expected = torch.empty(2, 2, 200, dtype=torch.float64)
for b in range(2):
    for n in range(200):
        x, y, z = points[b, :, n].tolist()
        chi = math.hypot(x, y)
        rho_n = f * math.atan2(chi, z)
        expected[b, :, n] = torch.tensor([cx, cy] if chi == 0 else [rho_n * x / chi + cx, rho_n * y / chi + cy],
                                         dtype=torch.float64)
with no_shortcuts:
    projected = equidistant_project(points, f, cx, cy)
compare("equidistant projection", projected, expected, atol=1e-6, rtol=0)

axis = torch.tensor([[[0.0], [0.0], [2.0]]], dtype=torch.float64, requires_grad=True)
with no_shortcuts:
    pixel = equidistant_project(axis, f, cx, cy)
pixel.sum().backward()
finite = torch.isfinite(pixel).all() and torch.isfinite(axis.grad).all()
check(finite, "no NaN on the optical axis, nor in its gradient")
compare("∂u/∂x on the axis (= f/z)", axis.grad[0, 0, 0], f / 2.0, atol=1e-9, rtol=0)

# At z = 0, θ = atan2(χ, z) = π/2 does not change with x or y and ∂θ/∂z = −1/χ, so u − cx = f·(π/2)·x/χ has
# ∂u/∂x = f·(π/2)·y²/χ³, ∂u/∂y = −f·(π/2)·xy/χ³, ∂u/∂z = −f·x/χ² (and v alike, x and y swapped).
x, y = 3.0, 4.0
plane = torch.tensor([[[x], [y], [0.0]]], dtype=torch.float64, requires_grad=True)
with no_shortcuts:
    pixel = equidistant_project(plane, f, cx, cy)
half_pi_f = f * math.pi / 2
by_hand = torch.tensor([cx + half_pi_f * x / 5, cy + half_pi_f * y / 5], dtype=torch.float64)  # χ = 5
compare("pixel of (3, 4, 0)", pixel.flatten(), by_hand, atol=1e-9, rtol=0)
gradients = torch.stack([torch.autograd.grad(pixel[0, c, 0], plane, retain_graph=True)[0].flatten() for c in (0, 1)])
by_hand = torch.tensor([[half_pi_f * y * y / 125, -half_pi_f * x * y / 125, -f * x / 25],
                        [-half_pi_f * x * y / 125, half_pi_f * x * x / 125, -f * y / 25]], dtype=torch.float64)
compare("∂(u, v)/∂(x, y, z) at (3, 4, 0)", gradients, by_hand, atol=1e-9, rtol=1e-9)

theta = torch.linspace(0.0, 1.9, 50, dtype=torch.float64, requires_grad=True)
(autograd,) = torch.autograd.grad(rho(theta, K_FV).sum(), theta)
with no_shortcuts:
    slope = rho_derivative(theta.detach(), K_FV)
compare("dρ/dθ", slope, autograd, atol=1e-9, rtol=0)

radius = torch.linspace(1.0, 800.0, 300, dtype=torch.float64)
lo, hi = torch.zeros_like(radius), torch.full_like(radius, 2.0)
for _ in range(60):  # bisection: slow but sure, on [0, 2] where ρ is increasing
    mid = (lo + hi) / 2
    lo, hi = torch.where(rho(mid, K_FV) < radius, mid, lo), torch.where(rho(mid, K_FV) < radius, hi, mid)
with no_shortcuts:
    inverse = {steps: newton_inverse(radius, K_FV, steps=steps) for steps in (1, 2, 5)}
compare("θ = ρ⁻¹(r), 5 Newton steps", inverse[5], (lo + hi) / 2, atol=1e-9, rtol=0)
one_step_error = (inverse[1] - (lo + hi) / 2).abs().max().item()
two_step_error = (inverse[2] - (lo + hi) / 2).abs().max().item()
check(
    two_step_error < one_step_error**2 * 10,
    "the error is roughly squared at every step (quadratic convergence)",
)
print("Well done: this is the inversion behind FisheyeCamera.unproject and rays().")
