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
# # 04 · The self-supervised objective: SSIM, the adaptive robust loss and the rest
#
# Chapter 03 warped the previous frame into the current one. This chapter turns the difference between the
# warp and the real frame into a number that a network can minimise, and adds the terms that keep that
# number honest. SynDistNet's objective (Ravi Kumar et al., WACV 2021, Eq. 1) is
#
# $$\mathcal{L}_{tot} = \mathcal{L}_r(I_t,\hat{I}_{t'\to t}) + \beta\,\mathcal{L}_s(\hat{D}_t)
#   + \gamma\,\mathcal{L}_{dc}(\hat{D}_t,\hat{D}_{t'}),$$
#
# "averaged per pixel, scale and image batch" (on scales, see section 7): a **reconstruction** term
# $\mathcal{L}_r$ (SSIM plus a robust per-pixel penalty, minimum over the source frames, auto-masked and
# clipped), an edge-aware **smoothness** term $\mathcal{L}_s$ on the inverse distance, and a **cross-sequence
# distance consistency** term $\mathcal{L}_{dc}$. Metric scale comes from the vehicle's odometry. The paper's
# one new ingredient here is the robust penalty: it replaces the L1 norm of monodepth2 and FisheyeDistanceNet
# by Barron's general and adaptive loss, whose shape parameter $\alpha$ is *learnt* — and learning it needs a
# partition function, whose numerics are in [appendix D](d_log_partition). The configuration, the module that
# assembles the photometric term, input validation and the options the paper does not use are in
# [appendix G](g_loss_machinery).
#
# Sections: 1 SSIM · 2 Barron's general loss · 3 why $\rho$ alone cannot learn $\alpha$ · 4 the partition
# function · 5 the adaptive loss · 6 the photometric term · 7 smoothness · 8 cross-sequence consistency ·
# 9 scale from speed × time · 10 the whole loss on a synthetic pair.

# %%
#| hide
import math
import time

import kornia
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from syndist.grading import check, compare
from syndist.losses import (  # appendix G: validation, the Gaussian window, the configuration, the containers
    LossConfig, ReprojectionChoice, _check_identity_errors, _check_mask, _check_source_errors, _check_ssim_arguments,
    _gaussian_kernel,
)

torch.manual_seed(0)
torch.set_num_threads(1)  # small tensors: a second thread only adds overhead

# %% [markdown]
# ## 1 · SSIM, and its dissimilarity
#
# The structural similarity of Wang et al. (2004) compares two images window by window through their local
# means $\mu$, variances $\sigma^2$ and covariance $\sigma_{xy}$:
#
# $$\text{SSIM}(x, y) = \frac{(2\mu_x\mu_y + C_1)(2\sigma_{xy} + C_2)}{(\mu_x^2 + \mu_y^2 + C_1)(\sigma_x^2 + \sigma_y^2 + C_2)},$$
#
# with the constants $C_1 = 0.01^2$ and $C_2 = 0.03^2$ for images in $[0, 1]$. It is 1 for identical windows and insensitive to a uniform change of brightness far more than an L1 norm
# is. The loss uses the dissimilarity $\mathrm{DSSIM} = \mathrm{clamp}\big((1 - \text{SSIM})/2, 0, 1\big)$, computed
# per pixel and per channel. Monodepth2, FisheyeDistanceNet and SynDistNet use a **3×3 box** window (a plain
# average) on an image padded by **reflection**, so that the border pixels are compared with their mirror
# image rather than with zeros. The obvious implementation gathers every 3×3 window explicitly:

# %%
def ssim_by_windows(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM with an explicit 3×3 window around every pixel (``unfold``): slow and memory-hungry, but plain."""
    B, C, H, W = x.shape
    windows_x = F.unfold(F.pad(x, (1, 1, 1, 1), mode="reflect"), 3).view(B, C, 9, H, W)  # B×C×9×H×W
    windows_y = F.unfold(F.pad(y, (1, 1, 1, 1), mode="reflect"), 3).view(B, C, 9, H, W)
    mu_x, mu_y = windows_x.mean(2), windows_y.mean(2)  # B×C×H×W
    var_x = (windows_x - mu_x.unsqueeze(2)).pow(2).mean(2)
    var_y = (windows_y - mu_y.unsqueeze(2)).pow(2).mean(2)
    cov = ((windows_x - mu_x.unsqueeze(2)) * (windows_y - mu_y.unsqueeze(2))).mean(2)
    c1, c2 = 0.01**2, 0.03**2
    return (2 * mu_x * mu_y + c1) * (2 * cov + c2) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))


# %% [markdown]
# The good one never materialises the windows: a local mean is a 3×3 average (a depthwise convolution with
# weights 1/9), and the variances and the covariance are local means of $x^2$, $y^2$ and $xy$ minus products
# of means. The five moment maps are stacked along the channels so that one convolution computes them all. A Gaussian window ($\sigma = 1.5$,
# Wang et al.'s choice and kornia's) is an option, for comparison with `kornia.metrics.ssim`.
#
# This cell starts the module `syndist.losses`.

# %%
#| default_exp losses
#| export
"""The self-supervised objective of SynDistNet (chapter 04): SSIM, the photometric term with Barron's adaptive
robust loss, per-pixel minimum reprojection, auto-masking and clipping, edge-aware smoothness,
cross-sequence distance consistency, and scale recovery from odometry. Barron's loss itself, ``general_loss``,
``log_partition`` and ``AdaptiveRobustLoss``, lives in ``syndist.robust_loss`` (appendix D) and is imported here.

Conventions (the repository's ``CONTRIBUTING.md``): images float RGB in [0, 1], ``B×3×H×W``; range maps
``B×1×H×W`` metres; poses ``T_t→s`` ``B×4×4``. Every function takes any batch size.

Bad values: the functions that take data (images, distance maps, translations, odometry) reject NaN and ±∞
with an error naming the argument, so that a training step never returns a NaN loss without saying where it
came from (one check per argument: a synchronisation on a GPU); ``log_partition`` rejects ``α`` outside
``[0, 2]``. The elementwise building blocks (``general_loss``, ``AdaptiveRobustLoss``, the stages
``minimum_reprojection``, ``automask``, ``clip_loss``, ``total_loss``) let NaN propagate, as arithmetic does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F
from torch import nn

from syndist.geometry import back_project, invert_pose, range_in_camera, transform_points, view_synthesis
from syndist.robust_loss import (  # noqa: F401 (log_partition: a name of this module too)
    PARTITION_ALPHA_MAX,
    AdaptiveRobustLoss,
    general_loss,
    log_partition,
)
from syndist.validation import check_finite, check_floating, check_positive, check_shape, check_size, check_tensor

SSIM_C1 = 0.01**2
"""SSIM's stabilising constant of the means, ``(0.01 L)²`` for images of range ``L = 1``."""
SSIM_C2 = 0.03**2
"""SSIM's stabilising constant of the variances, ``(0.03 L)²``."""


def _local_mean(x: torch.Tensor, window: str, window_size: int) -> torch.Tensor:
    """Mean of every ``window_size``² neighbourhood of a reflection-padded ``B×C×H×W`` map (same size out)."""
    radius = window_size // 2
    padded = F.pad(x, (radius, radius, radius, radius), mode="reflect")
    C = x.shape[1]
    if window == "box":
        # A depthwise convolution with weights 1/w²: avg_pool2d's numbers, but on the CPU about three times
        # faster forward + backward (measured at 4×15×130×258, one thread: 12 ms against 42 ms).
        return F.conv2d(padded, x.new_full((C, 1, window_size, window_size), 1.0 / window_size**2), groups=C)
    kernel = _gaussian_kernel(window_size, x.dtype, x.device)
    horizontal = F.conv2d(padded, kernel.view(1, 1, 1, -1).expand(C, 1, 1, window_size), groups=C)
    return F.conv2d(horizontal, kernel.view(1, 1, -1, 1).expand(C, 1, window_size, 1), groups=C)


def ssim(x: torch.Tensor, y: torch.Tensor, window: str = "box", window_size: int = 3) -> torch.Tensor:
    """Per-pixel, per-channel structural similarity (Wang et al. 2004).

    ``SSIM = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`` with ``C1 = 0.01²``,
    ``C2 = 0.03²`` and local moments over a window on the reflection-padded images; no other epsilon.

    Args:
        x, y: ``B×C×H×W`` images in [0, 1] (float), the same shape; ``H, W > window_size // 2``.
        window: ``"box"`` (a plain average: monodepth2, FisheyeDistanceNet, SynDistNet) or ``"gaussian"``
            (``σ = 1.5``, normalised: equal to ``kornia.metrics.ssim(x, y, window_size, eps=0)``).
        window_size: odd number of taps per side, 3 by default.

    Returns:
        ``B×C×H×W`` SSIM, 1 where the windows are identical.

    Raises:
        ValueError: a wrong shape or dtype, NaN or ±∞ in ``x`` or ``y``, a bad window.
    """
    window_size = _check_ssim_arguments(x, y, window, window_size)  # appendix G
    C = x.shape[1]
    # One call for the five moments: B×5C×H×W in, B×5C×H×W out.
    moments = _local_mean(torch.cat([x, y, x * x, y * y, x * y], dim=1), window, window_size)
    mu_x, mu_y, mean_xx, mean_yy, mean_xy = moments.split(C, dim=1)
    var_x = mean_xx - mu_x * mu_x
    var_y = mean_yy - mu_y * mu_y
    cov_xy = mean_xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return numerator / denominator


def dssim(x: torch.Tensor, y: torch.Tensor, window: str = "box", window_size: int = 3) -> torch.Tensor:
    """Structural dissimilarity per pixel and channel, ``clamp((1 − SSIM(x, y)) / 2, 0, 1)``.

    The first term of SynDistNet's reconstruction loss (Eq. 2), with a 3×3 box window and reflection padding
    by default (see ``ssim`` for the window options).

    Args:
        x, y: ``B×C×H×W`` images in [0, 1].
        window, window_size: as in ``ssim``.

    Returns:
        ``B×C×H×W`` in [0, 1]: 0 for identical windows, 0.49995 for a black against a white flat image.

    Example:
        ``dssim(image, reconstructed).mean(1, keepdim=True)`` is the ``B×1×H×W`` SSIM part of the loss.
    """
    return ((1 - ssim(x, y, window, window_size)) / 2).clamp(0, 1)


# %% [markdown]
# Both implementations agree, the Gaussian option agrees with kornia (whose `eps` we set to 0: it adds
# $10^{-12}$ to the denominator), and a black flat image against a white one gives
# $\mathrm{DSSIM} = \big(1 - C_1/(1 + C_1)\big)/2 = 0.49995$: with no structure at all, only the means differ.

# %%
generator = torch.Generator().manual_seed(0)
a = torch.rand(2, 3, 24, 32, generator=generator)
b = (a + 0.1 * torch.randn(2, 3, 24, 32, generator=generator)).clamp(0, 1)

from syndist.losses import dssim, ssim

compare("SSIM: windows vs moments", ssim(a, b), ssim_by_windows(a, b), atol=1e-5, rtol=0)
compare("Gaussian SSIM vs kornia", ssim(a, b, "gaussian", 11), kornia.metrics.ssim(a, b, 11, eps=0.0), atol=1e-5, rtol=0)
black, white = torch.zeros(1, 3, 8, 8), torch.ones(1, 3, 8, 8)
compare("DSSIM(black, white)", dssim(black, white), torch.full((1, 3, 8, 8), (1 - 1e-4 / 1.0001) / 2), atol=1e-6, rtol=0)
check(bool((dssim(a, a) < 1e-5).all()), "DSSIM of an image with itself is 0")

a_big, b_big = torch.rand(4, 3, 128, 256), torch.rand(4, 3, 128, 256)
for name, fn in [("windows", ssim_by_windows), ("moments", ssim)]:
    start = time.perf_counter()
    for _ in range(3):
        fn(a_big, b_big)
    print(f"SSIM by {name:8s}: {(time.perf_counter() - start) / 3 * 1e3:6.1f} ms for 4×3×128×256")

# %% [markdown]
# ## 2 · Barron's general robust loss
#
# The second term of the reconstruction loss penalises the per-pixel residual (paper, Eq. 5)
# $\rho(\xi) = \rho(\hat I_{t'\to t} - I_t)$. SynDistNet replaces the L1 norm there by Barron's (CVPR 2019) general
# loss (paper, Eq. 6):
#
# $$\rho_{\mathrm{rob}}(\xi) = \frac{|\alpha - 2|}{\alpha}\left(\left(\frac{(\xi/c)^2}{|\alpha - 2|} + 1\right)^{\alpha/2} - 1\right),$$
#
# "a generalization of many common losses such as the L1, L2, Geman-McClure, Welsch/Leclerc,
# Cauchy/Lorentzian and Charbonnier loss functions" whose "free parameters $\alpha$, and $c$ [...] can be
# automatically adapted to the particular problem via a data-driven optimization" (paper, Sec. 3.3). We write
# $\rho(x, \alpha, c)$ for it, with $x = \xi$, as Barron does.
#
# The scale $c > 0$ sets the width of the quadratic bowl around 0; the shape $\alpha$ sets how fast the penalty
# grows beyond it. One family holds the classical losses, each a limit or a value of $\alpha$:
#
# | $\alpha$ | $\rho(x, \alpha, c)$ | name |
# | --- | --- | --- |
# | $2$ | $\tfrac12 (x/c)^2$ | L2 (the formula is 0/0 there) |
# | $1$ | $\sqrt{(x/c)^2 + 1} - 1$ | Charbonnier / pseudo-Huber, a smooth L1 |
# | $0$ | $\log\big(\tfrac12 (x/c)^2 + 1\big)$ | Cauchy / Lorentzian (0/0 again) |
# | $-2$ | $2 (x/c)^2 / \big((x/c)^2 + 4\big)$ | Geman-McClure |
# | $-\infty$ | $1 - \exp\big(-\tfrac12 (x/c)^2\big)$ | Welsch / Leclerc |
# | $+\infty$ | $\exp\big(\tfrac12 (x/c)^2\big) - 1$ | |
#
# Its derivative, the influence function, is simple: $\psi = \partial\rho/\partial x = \dfrac{x}{c^2}\left(\dfrac{(x/c)^2}{|\alpha-2|} + 1\right)^{\alpha/2 - 1}$.
#
# The obvious implementation is the formula:

# %%
def general_loss_naive(x: torch.Tensor, alpha: float, scale: float) -> torch.Tensor:
    """Barron's formula as printed: 0/0 at α = 0 and α = 2, and cancellation near them."""
    alpha = torch.tensor(alpha, dtype=x.dtype)
    b = (alpha - 2).abs()
    return b / alpha * (((x / scale) ** 2 / b + 1) ** (alpha / 2) - 1)


x = torch.tensor([0.5, 1.0, 3.0])
for alpha in [0.0, 1e-7, 1e-4, 2.0 - 1e-7, 2.0]:
    print(f"α = {alpha:<10.8g} naive float32: {general_loss_naive(x, alpha, 1.0).tolist()}")
print(f"Cauchy (α → 0):        {torch.log1p(0.5 * x**2).tolist()}")
print(f"L2 (α → 2):            {(0.5 * x**2).tolist()}")

# %% [markdown]
# NaN at both special values, and in float32 the values near $\alpha = 0$ are wrong in the first digit: the
# bracket $(\ldots)^{\alpha/2} - 1$ subtracts two numbers that agree to seven digits, then the division by
# $\alpha$ blows the rounding error up. Adding special cases only at the exact values (as most code does) leaves
# the neighbourhood broken, and gradients in $\alpha$ — which we need, because $\alpha$ will be learnt — are
# worse: they divide by $\alpha^2$.
#
# **The good implementation rewrites the formula so that nothing cancels**: for $\alpha \le 1$ as
# $\tfrac{b}{2}\,L\,\varphi(\tfrac{\alpha}{2}L)$ with $L = \log(1 + z/b)$, $z = (x/c)^2$, $b = |\alpha - 2|$ and
# $\varphi(u) = (e^u - 1)/u$, which has no division by $\alpha$; for $\alpha > 1$ as $(z\,e^{v} + b\,(e^{v} - 1))/\alpha$
# with a small $v$ near 2. Values and gradients, in $x$ and in $\alpha$, are then accurate arbitrarily close to 0
# and 2, in float32. The derivation, the code (`general_loss`, `general_loss_derivative`) and its checks are in
# [appendix D](d_log_partition), section 1; this chapter uses the result.

# %%
#| hide
from syndist.robust_loss import general_loss, general_loss_derivative, log_partition  # appendix D: ρ, log Z(α)

# %% [markdown]
# The special values against kornia's robust losses, which are Barron's at $c = 1$ (kornia 0.9 documents
# `charbonnier_loss` as $\sqrt{r^2 + 1} - 1$, `cauchy_loss` as $\log(1 + r^2/2)$, `geman_mcclure_loss` as
# $2r^2/(r^2 + 4)$ and `welsch_loss` as $1 - e^{-r^2/2}$: the same factors):

# %%
r = torch.linspace(-6, 6, 241, dtype=torch.float64)
zeros = torch.zeros_like(r)
compare("α = 1 vs kornia Charbonnier", general_loss(r, 1.0, 1.0), kornia.losses.charbonnier_loss(r, zeros), atol=1e-12, rtol=0)
compare("α = 0 vs kornia Cauchy", general_loss(r, 0.0, 1.0), kornia.losses.cauchy_loss(r, zeros), atol=1e-12, rtol=0)
compare("α = −2 vs kornia Geman-McClure", general_loss(r, -2.0, 1.0), kornia.losses.geman_mcclure_loss(r, zeros), atol=1e-12, rtol=0)
compare("α = −∞ vs kornia Welsch", general_loss(r, -math.inf, 1.0), kornia.losses.welsch_loss(r, zeros), atol=1e-12, rtol=0)
compare("α = 2 is L2", general_loss(r, 2.0, 1.0), 0.5 * r**2, atol=0, rtol=0)

# %% [markdown]
# The loss and its influence function for the five values of $\alpha$ the course uses. Below $\alpha = 2$ the
# influence of a large residual is bounded ($\alpha = 1$) or even goes back to zero ($\alpha \le 0$): an
# occluded or moving pixel whose residual is huge stops pulling on the network.

# %%
#| echo: false
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
grid = torch.linspace(-5, 5, 401, dtype=torch.float64)
for alpha, colour in zip([-math.inf, -2.0, 0.0, 1.0, 2.0], ["C4", "C3", "C2", "C1", "C0"]):
    label = "α = −∞" if alpha == -math.inf else f"α = {alpha:g}"
    axes[0].plot(grid, general_loss(grid, alpha, 1.0), color=colour, label=label)
    axes[1].plot(grid, general_loss_derivative(grid, alpha, 1.0), color=colour, label=label)
axes[0].set(title="ρ(x, α, c = 1)", xlabel="x", ylim=(0, 4))
axes[1].set(title="ψ(x, α, c = 1) = ∂ρ/∂x", xlabel="x", ylim=(-2.2, 2.2))
for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 3 · Why ρ alone cannot be used to learn α
#
# If $\alpha$ is a free parameter, why not simply minimise the mean of $\rho$ over the residuals, with respect
# to the network *and* $\alpha$? Because **ρ is monotonically increasing in α for every x** (Barron, Sec. 2):
# $\partial\rho/\partial\alpha \ge 0$. Whatever the data, the smallest loss is reached by the smallest $\alpha$
# allowed: the optimiser makes the loss as robust as it can, ignores every residual larger than $c$, and the
# network stops learning from its errors. Gradient descent on $\alpha$ shows it on Gaussian data, for which
# the right answer is plainly $\alpha = 2$:

# %%
gaussian = torch.randn(2000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
alpha_logit = torch.zeros((), dtype=torch.float64, requires_grad=True)
optimiser = torch.optim.Adam([alpha_logit], lr=0.1)
for _ in range(150):
    optimiser.zero_grad()
    alpha = 0.001 + 1.998 * torch.sigmoid(alpha_logit)
    general_loss(gaussian, alpha, 1.0).mean().backward()
    optimiser.step()
alpha_from_rho = float(0.001 + 1.998 * torch.sigmoid(alpha_logit.detach()))
print(f"α learnt by minimising mean ρ on Gaussian data: {alpha_from_rho:.4f}")
check(alpha_from_rho < 0.05, "minimising ρ alone drives α to its lower bound, whatever the data")

# %% [markdown]
# Barron's way out is to read $\rho$ as a negative log-likelihood. The density
#
# $$p(x \mid \alpha, c) = \frac{1}{c\,Z(\alpha)} \exp\big(-\rho(x, \alpha, c)\big), \qquad
# Z(\alpha) = \int_{-\infty}^{\infty} \exp\big(-\rho(x, \alpha, 1)\big)\,dx,$$
#
# is a normal distribution at $\alpha = 2$, a Cauchy distribution at $\alpha = 0$, and a smooth Laplace-like
# one at $\alpha = 1$; it exists only for $\alpha \ge 0$ (for $\alpha < 0$, $\rho$ is bounded and the integral
# diverges). Its negative log-likelihood
#
# $$\mathrm{NLL}(x, \alpha, c) = \rho(x, \alpha, c) + \log c + \log Z(\alpha)$$
#
# adds the price of robustness: a heavier-tailed distribution spreads its mass over more of the line, so
# $\log Z(\alpha)$ *falls* as $\alpha$ grows and punishes small values of $\alpha$ exactly as much as the data do
# not need them. The next section computes $\log Z$; its last figure shows what that buys: the mean NLL of three
# samples as a function of $\alpha$, each lowest at the $\alpha$ of its own distribution, beside the mean $\rho$,
# lowest at $\alpha = 0$ for all three.

# %% [markdown]
# ## 4 · The partition function $Z(\alpha)$
#
# $\log Z(\alpha)$ has no closed form but at a few points: $Z(0) = \pi\sqrt2$ (the Cauchy integral
# $\int (1 + x^2/2)^{-1} dx$), $Z(1) = 2e\,K_1(1)$ (a modified Bessel function) and $Z(2) = \sqrt{2\pi}$. Barron
# tabulates it once, by numerical integration, and interpolates with a cubic spline at run time; so does the
# course: `log_partition(alpha)` reads a table of 129 knots stored in the package. [Appendix D](d_log_partition)
# computes the integral, builds the spline and checks it (below $5 \cdot 10^{-8}$ in $\log Z$; the density
# $e^{-\mathrm{NLL}}$ integrates to 1). The check here: the closed forms, with $K_1(1)$ from `mpmath`, frozen.

# %%
BESSEL_K1_OF_1 = 0.60190723019723457474  # mpmath.besselk(1, 1), 20 digits
closed_forms = torch.tensor([math.log(math.pi * math.sqrt(2)), math.log(2 * math.e * BESSEL_K1_OF_1),
                             0.5 * math.log(2 * math.pi)], dtype=torch.float64)
compare("log Z at α = 0, 1, 2 (closed forms)", log_partition(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)),
        closed_forms, atol=1e-10, rtol=0)


# %% [markdown]
# Now the figure promised in section 3: three samples of 20 000 residuals drawn from the adaptive
# distribution's own special cases (normal, i.e. $\alpha = 2$; the $\alpha = 1$ density, by rejection; Cauchy
# with scale $\sqrt2$, i.e. $\alpha = 0$), scored at $c = 1$.

# %%
#| hide
sampler = torch.Generator().manual_seed(2)
normal_sample = torch.randn(20000, generator=sampler, dtype=torch.float64)
cauchy_sample = math.sqrt(2) * torch.tan(math.pi * (torch.rand(20000, generator=sampler, dtype=torch.float64) - 0.5))
# The α = 1 density exp(−(√(x²+1) − 1)) is below e·exp(−|x|): rejection from a Laplace proposal.
laplace = -torch.log(torch.rand(80000, generator=sampler, dtype=torch.float64)) * torch.sign(torch.rand(80000, generator=sampler) - 0.5)
accept = torch.rand(80000, generator=sampler, dtype=torch.float64) < torch.exp(-(torch.sqrt(laplace**2 + 1) - 1) + laplace.abs() - 1)
samples = {"normal (α = 2)": normal_sample, "α = 1 density": laplace[accept][:20000], "Cauchy (α = 0)": cauchy_sample}

# %%
alphas = torch.linspace(0.0, 2.0, 81, dtype=torch.float64)
mean_rho = {name: torch.stack([general_loss(x, float(a), 1.0).mean() for a in alphas]) for name, x in samples.items()}
mean_nll = {name: rho + log_partition(alphas) for name, rho in mean_rho.items()}
best = {name: float(alphas[nll.argmin()]) for name, nll in mean_nll.items()}

# %%
#| echo: false
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
for name, colour in zip(samples, ["C0", "C1", "C2"]):
    axes[0].plot(alphas, mean_rho[name] - mean_rho[name][0], color=colour, label=name)
    axes[1].plot(alphas, mean_nll[name] - mean_nll[name].min(), color=colour, label=f"{name}: lowest at α = {best[name]:.2f}")
    axes[1].plot(best[name], 0.0, "o", color=colour)
axes[0].set(title="mean ρ(x, α, 1) − its value at α = 0: lowest at 0", xlabel="α", ylim=(-0.05, 2.0))
axes[1].set(title="mean NLL − its minimum: lowest at the data's α", xlabel="α", ylim=(-0.02, 0.4))
for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %%
check(best["normal (α = 2)"] >= 1.9 and 0.8 <= best["α = 1 density"] <= 1.2 and best["Cauchy (α = 0)"] <= 0.1,
      f"the NLL recovers each sample's α: {best}")

# %% [markdown]
# ## 5 · The adaptive loss
#
# With $\log Z$ available, $\alpha$ becomes a parameter like any other. It must stay inside $(\alpha_{lo}, \alpha_{hi})$:
# below 0 the distribution does not exist, at 2 the derivative in $\alpha$ is infinite (appendix D). Barron's
# parametrisation, which we keep, is a sigmoid, $\alpha = \alpha_{lo} + (\alpha_{hi} - \alpha_{lo})\,\sigma(\ell)$ with the
# defaults $(0.001, 1.999)$ and $\alpha$ initialised in the middle. SynDistNet fixes the scale at $c = 0.01$ ("which
# also roughly matches the shape of its L1 loss"); a learnt scale goes through a softplus,
# $c = c_{lo} + \mathrm{softplus}(\ell_c)$, to stay positive. The module `AdaptiveRobustLoss` holds $\ell$ (and $\ell_c$)
# and returns $\rho(x, \alpha, c) + \log c + \log Z(\alpha)$ per element, the loss itself being the pure functions
# `general_loss` and `log_partition`; its code, with the spline table kept as a buffer that follows the module to
# its device, is in [appendix D](d_log_partition), section 5.

# %% [markdown]
# Fitting the module to 3 000 residuals of each sample of section 4 (scaled by 0.01, the size of photometric
# residuals, with a learnt scale; 250 Adam steps): each lands near its own $\alpha$ and $c$; the Gaussian's $\alpha$
# creeps towards the upper bound, which a sigmoid approaches only slowly.

# %%
from syndist.robust_loss import AdaptiveRobustLoss

fitted = {}
for name, sample in samples.items():
    module = AdaptiveRobustLoss(scale_init=0.02, learn_scale=True).double()
    optimiser = torch.optim.Adam(module.parameters(), lr=0.1)
    residuals = 0.01 * sample[:3000]
    for _ in range(250):
        optimiser.zero_grad()
        module(residuals).mean().backward()
        optimiser.step()
    fitted[name] = (float(module.alpha().detach()), float(module.scale().detach()))
    print(f"{name:16s} α = {fitted[name][0]:.3f}, c = {fitted[name][1]:.4f}   (sampled with c = 0.01)")
check(fitted["normal (α = 2)"][0] > 1.8 and abs(fitted["α = 1 density"][0] - 1) < 0.15 and fitted["Cauchy (α = 0)"][0] < 0.15,
      "the adaptive loss learns α from the data")

# %% [markdown]
# ## 6 · The photometric term, per-pixel minimum, auto-masking and clipping
#
# **The per-pixel error.** The paper's Eq. 2 is monodepth2's and FisheyeDistanceNet's,
#
# $$\tilde{\mathcal{L}}_{r}(I_t,\hat I_{t' \to t}) = \omega~\frac{1 - \text{SSIM}(I_t,\hat I_{t' \to t})}{2}
#   + (1-\omega)~ \left\| I_t - \hat I_{t' \to t} \right\|, \qquad \omega = 0.85,$$
#
# and Sec. 3.3 replaces its L1 term by $\rho$ of Eq. 6:
#
# $$\tilde{\mathcal L}_r = \omega\,\mathrm{DSSIM}(I_t, \hat I_{t'\to t}) + (1 - \omega)\,\rho(\hat I_{t'\to t} - I_t),$$
#
# per pixel and channel, then averaged over the three colour channels. The robust term is switchable,
# because the paper's robust-loss ablation (its Table 3: L1, fixed $\alpha \in \{0, 1, 2\}$, adaptive
# $\alpha \in (0, 2)$) needs all three:
#
# - `"l1"`: $|x|$, monodepth2's and FisheyeDistanceNet's;
# - `"fixed"`: $c\,\rho(x, \alpha, c)$ with a constant $\alpha$;
# - `"adaptive"`: $c\,\mathrm{NLL}(x) = c\,\big(\rho(x, \alpha, c) + \log c + \log Z(\alpha)\big)$ with $\alpha$ learnt.
#
# The factor $c$ is ours, and deliberate: $\rho$ is measured in units of $c$, and at $c = 0.01$ it is about 100
# times the L1 norm it replaces, which would bury the SSIM term that $\omega = 0.85$ was tuned against. With
# it, $c\,\rho(x, 1, c) = \sqrt{x^2 + c^2} - c \to |x| - c$: the paper's remark that $c = 0.01$ "roughly matches
# the shape of its L1 loss" becomes true in magnitude as well. For a learnt $c$ the factor is detached, a
# constant weight that does not change what the NLL learns. What each choice costs in time is measured in
# [appendix G](g_loss_machinery), section 4.
#
# **The minimum over source frames** (monodepth2; paper Eq. 3): with the previous and the next frame as
# sources, a pixel occluded in one of them is usually visible in the other, and the minimum picks it:
#
# $$\mathcal{L}_{r} = \min_{t^\prime \in \{t+1,t-1\}} \tilde{\mathcal{L}}_r(I_t, \hat I_{t' \to t}).$$
#
# Pixels whose warp leaves a source image (the `valid` mask of chapter 03) do not take part in that
# source's minimum.
#
# **Auto-masking** (monodepth2, whose "insights" the paper "incorporate[s]", Sec. 3.1): the *unwarped*
# sources compete too. Where a source frame, not warped at all, matches the target better than any warp
# — a car driving at our speed, a static camera, a textureless wall — the pixel carries no information
# about distance, or misleading information. The loss becomes
# $\min\big(\min_{t'} \tilde{\mathcal L}_r(I_t, \hat I_{t'\to t}),\; \min_{t'} \tilde{\mathcal L}_r(I_t, I_{t'}) + \epsilon\big)$: where the
# identity wins, the pixel contributes a constant, with no gradient. That holds only if the identity term is
# computed *without* gradient: it passes through the same robust term, and with a learnt $\alpha$ (and $c$) the
# adaptive NLL would otherwise fit $\alpha$ to residuals of frames that were never warped. A tiny random
# $\epsilon$ (standard deviation $10^{-5}$) breaks exact ties, which occur on flat regions. Taking the minimum, rather than dropping the
# pixels from the average, keeps the loss from being lowered by *making* a warp bad.
#
# **Clipping** (FisheyeDistanceNet clips at the 95th percentile; we clip at the mean plus $\lambda$ standard
# deviations of each image's loss, $\lambda = 0.5$, which needs no sort): the loss is replaced by
# $\min(\mathcal L_r, \mu + \lambda\sigma)$, so that the worst pixels — occlusions both sources share, moving
# objects, specular highlights — keep a bounded value and have zero gradient.

# %% [markdown]
# The weights and switches ($\omega$, the robust term, $\alpha$, $c$, auto-masking, clipping, $\beta$, $\gamma$, the scale
# recovery) are one frozen `LossConfig` with the paper's defaults; the module `PhotometricLoss` owns the adaptive
# loss's parameters and chains the stages below: error of each reconstruction → `minimum_reprojection` →
# `automask` (the identity errors without gradient) → the caller's mask → `clip_loss` → the mean over the
# counted pixels, returning every mask in named containers. Both, with the validation helpers, are in
# [appendix G](g_loss_machinery), sections 2 and 3. Each stage is a small pure function:

# %%
#| export
def minimum_reprojection(errors: Sequence[torch.Tensor],
                         valid: Sequence[torch.Tensor] | None = None) -> ReprojectionChoice:
    """``min_t' L̃_r(I_t, Î_t'→t)`` per pixel, ignoring each source where its warp is not valid (monodepth2).

    Args:
        errors: ``S ≥ 1`` tensors ``B×1×H×W``, the photometric error of each source's reconstruction.
        valid: ``S`` bool tensors ``B×1×H×W`` (``view_synthesis``'s), or ``None`` (all valid).

    Returns:
        A ``ReprojectionChoice``.
    """
    _check_source_errors(errors, valid)  # appendix G
    stacked = torch.cat(list(errors), dim=1)  # B×S×H×W
    if valid is not None:
        valid_stacked = torch.cat(list(valid), dim=1)
        stacked = torch.where(valid_stacked, stacked, torch.full_like(stacked, math.inf))
        any_valid = valid_stacked.any(dim=1, keepdim=True)
    else:
        any_valid = torch.ones_like(stacked[:, :1], dtype=torch.bool)
    error, choice = stacked.min(dim=1, keepdim=True)  # B×1×H×W each
    return ReprojectionChoice(error, choice, any_valid)


def automask(reprojection: torch.Tensor, identity_errors: Sequence[torch.Tensor], tie_break: float = 1e-5,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's auto-masking: the lowest error of the *unwarped* sources, and where the warp beats it.

    The identity errors get ``tie_break·N(0, 1)`` noise so that exact ties (flat regions, a static camera)
    are broken at random instead of always one way.

    Args:
        reprojection: ``B×1×H×W`` lowest reprojection error (``minimum_reprojection(...).error``).
        identity_errors: ``S`` tensors ``B×1×H×W``, the error of each source frame against the target, unwarped.
        tie_break: standard deviation of the noise.
        generator: for the noise (on the tensors' device); ``None`` uses torch's global generator.

    Returns:
        ``(identity, reprojection_wins)``: the ``B×1×H×W`` lowest identity error (noise included) and the
        ``B×1×H×W`` bool mask, true where the warp is strictly better.
    """
    _check_identity_errors(reprojection, identity_errors)  # appendix G
    identity = torch.cat(list(identity_errors), dim=1).min(dim=1, keepdim=True).values  # B×1×H×W
    noise = torch.randn(identity.shape, generator=generator, dtype=identity.dtype, device=identity.device)
    identity = identity + tie_break * noise
    return identity, reprojection < identity


def clip_loss(loss: torch.Tensor, counted: torch.Tensor,
              clip_lambda: float = 0.5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clip a per-pixel loss at ``μ + λσ`` of each image (over the counted pixels); zero gradient above.

    Args:
        loss: ``B×1×H×W`` per-pixel loss (finite where ``counted``).
        counted: ``B×1×H×W`` bool, the pixels that enter the statistics and the average.
        clip_lambda: ``λ``.

    Returns:
        ``(clipped, threshold, removed)``: ``min(loss, threshold)`` (``B×1×H×W``), the ``B`` thresholds
        (detached; ``+∞`` for an image with no counted pixel) and the ``B×1×H×W`` bool mask of counted
        pixels above the threshold.
    """
    sizes = check_shape("loss", loss, "B×1×H×W")
    check_shape("counted", counted, "B×1×H×W", sizes)
    _check_mask("counted", counted)
    values = torch.where(counted, loss.detach(), torch.zeros_like(loss))
    count = counted.sum(dim=(1, 2, 3)).to(loss.dtype)  # B
    mean = values.sum(dim=(1, 2, 3)) / count.clamp_min(1)
    variance = (torch.where(counted, values - mean.view(-1, 1, 1, 1), torch.zeros_like(loss)) ** 2).sum(dim=(1, 2, 3))
    std = (variance / count.clamp_min(1)).sqrt()
    threshold = torch.where(count > 0, mean + clip_lambda * std, torch.full_like(mean, math.inf))
    removed = counted & (loss.detach() > threshold.view(-1, 1, 1, 1))
    return torch.minimum(loss, threshold.view(-1, 1, 1, 1)), threshold, removed


# %% [markdown]
# Checks on tiny synthetic cases: the minimum picks the better source, an invalid source is ignored, the
# identity wins on a static scene (the "reconstruction" is a slightly wrong warp of a frame identical to the
# target), clipping removes the pixels above $\mu + \lambda\sigma$ and nothing else, and the three robust terms
# have the magnitudes the text promises.

# %%
from syndist.losses import LossConfig, PhotometricLoss, clip_loss, minimum_reprojection

first, second = torch.full((1, 1, 2, 2), 0.3), torch.tensor([[[[0.1, 0.5], [0.2, 0.9]]]])
best = minimum_reprojection([first, second], [torch.ones(1, 1, 2, 2, dtype=torch.bool), torch.tensor([[[[True, True], [False, True]]]])])
compare("minimum over sources", best.error, torch.tensor([[[[0.1, 0.3], [0.3, 0.3]]]]))
compare("choice (second invalid at (1, 0))", best.choice, torch.tensor([[[[1, 0], [0, 0]]]]))

texture = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(3))
static = PhotometricLoss(LossConfig(robust="l1"))
shifted = torch.roll(texture, shifts=1, dims=3)  # a warp that is off by one pixel
result = static(texture, [shifted], sources=[texture], generator=torch.Generator().manual_seed(0))
check(float(result.masks.reprojection_wins.float().mean()) < 0.01,
      f"static scene: the identity wins on {100 * (1 - result.masks.reprojection_wins.float().mean()):.1f} % of the pixels")

ramp = torch.linspace(0, 1, 100).view(1, 1, 10, 10)
clipped, threshold, removed = clip_loss(ramp, torch.ones_like(ramp, dtype=torch.bool), 0.5)
expected_threshold = ramp.mean() + 0.5 * ramp.std(unbiased=False)
compare("clipping threshold μ + λσ", threshold, expected_threshold.view(1), atol=1e-6, rtol=0)
check(bool(torch.equal(removed, ramp > expected_threshold)) and float(clipped.max()) <= float(expected_threshold) + 1e-7,
      "clipping removes exactly the pixels above the threshold")

residual = torch.tensor([0.001, 0.01, 0.05, 0.2], dtype=torch.float64)
for robust in ("l1", "fixed", "adaptive"):
    terms = PhotometricLoss(LossConfig(robust=robust)).double().robust(residual).detach()
    print(f"{robust:8s} term of {residual.tolist()}: {[round(v, 4) for v in terms.tolist()]}")
compare("fixed α = 1 term is √(x² + c²) − c", PhotometricLoss(LossConfig(robust="fixed")).robust(residual),
        torch.sqrt(residual**2 + 0.01**2) - 0.01, atol=1e-12, rtol=0)

adaptive = PhotometricLoss(LossConfig(learn_scale=True))  # the identity (the target itself) wins every pixel
never_warped = adaptive(texture, [1 - texture], sources=[texture], generator=torch.Generator().manual_seed(0))
gradients = torch.autograd.grad(never_warped.loss, list(adaptive.parameters()), allow_unused=True)
check(all(g is None or bool((g == 0).all()) for g in gradients), "pixels won by the identity teach α and c nothing")

# %% [markdown]
# The adaptive term is the fixed one shifted by $c\,(\log c + \log Z(\alpha)) \approx -0.034$ at $\alpha = 1$, a constant
# for the residuals: it moves no gradient with respect to the image, nor the minimum over sources or the
# clipping; it is what lets $\alpha$ learn.

# %% [markdown]
# ## 7 · Edge-aware smoothness
#
# Where the image has no texture, the photometric loss cannot tell distances apart; a regulariser fills
# those regions in from their surroundings, except across image edges, where distance is allowed to jump.
# SynDistNet's supplement (after monodepth2):
#
# $$\mathcal{L}_{s}(\hat{D}_t) = | \partial_u \hat{D}^*_t |\, e^{-|\partial_u I_t|} + | \partial_v \hat{D}^*_t |\, e^{-|\partial_v I_t|},
# \qquad \hat D^*_t = \frac{\hat D_t^{-1}}{\overline{\hat D_t^{-1}}},$$
#
# on the inverse distance divided by its mean over the image ("to discourage shrinking of distance
# estimates": without the normalisation, the loss falls by merely scaling every distance up). The image
# gradient is averaged over the colour channels; forward differences; each of the two terms is a mean over
# its own differences, as kornia's `inverse_depth_smoothness_loss` computes them, which therefore gives the same
# number on an inverse distance whose mean is 1. "The loss is weighted for each of the image pyramid levels
# and is decayed by a factor of 2 on each downsampling": $\sum_s \mathcal L_s^{(s)} / 2^s$.
#
# **One scale.** SynDistNet trains "a single-scale image depth prediction than the multi-scale in
# FisheyeDistanceNet" (its implementation details), so the decay plays no role in its configuration; how the
# paper's text reads both ways, and `multiscale_smoothness_loss` for the multi-scale baseline, are in
# [appendix G](g_loss_machinery), section 5.

# %%
#| export
def smoothness_loss(distance: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised inverse distance (SynDistNet supplement; monodepth2).

    ``L_s = mean |∂u D*|·e^(−|∂u I|) + mean |∂v D*|·e^(−|∂v I|)`` with ``D* = D⁻¹ / mean(D⁻¹)`` per image,
    forward differences, ``|∂I|`` averaged over channels, each mean over its own differences.

    Args:
        distance: ``B×1×H×W`` predicted distance (or depth), metres, finite and ``> 0``.
        image: ``B×C×H×W`` the target image in [0, 1], same ``H×W``, finite.

    Returns:
        A scalar; equal to ``kornia.losses.inverse_depth_smoothness_loss(1 / distance, image)`` when the
        inverse distance has mean 1.

    Raises:
        ValueError: a wrong shape; a distance that is not finite or not ``> 0`` (its inverse would be ∞ or
            NaN); a non-finite image.
    """
    sizes = check_shape("distance", distance, "B×1×H×W")
    check_shape("image", image, "B×C×H×W", {"B": sizes["B"], "H": sizes["H"], "W": sizes["W"]})
    check_finite("distance", distance)
    check_positive("distance", distance)
    check_finite("image", image)
    inverse = 1.0 / distance
    normalised = inverse / inverse.mean(dim=(2, 3), keepdim=True)  # D*, B×1×H×W
    d_u = (normalised[..., :, :-1] - normalised[..., :, 1:]).abs()  # B×1×H×(W−1)
    d_v = (normalised[..., :-1, :] - normalised[..., 1:, :]).abs()  # B×1×(H−1)×W
    weight_u = torch.exp(-(image[..., :, :-1] - image[..., :, 1:]).abs().mean(dim=1, keepdim=True))
    weight_v = torch.exp(-(image[..., :-1, :] - image[..., 1:, :]).abs().mean(dim=1, keepdim=True))
    return (d_u * weight_u).mean() + (d_v * weight_v).mean()


# %%
from syndist.losses import smoothness_loss

generator = torch.Generator().manual_seed(4)
inverse = 0.5 + torch.rand(3, 1, 20, 30, generator=generator, dtype=torch.float64)
inverse = inverse / inverse.mean(dim=(2, 3), keepdim=True)  # mean 1 per image
image = torch.rand(3, 3, 20, 30, generator=generator, dtype=torch.float64)
compare("smoothness vs kornia (mean-1 inverse distance)", smoothness_loss(1 / inverse, image),
        kornia.losses.inverse_depth_smoothness_loss(inverse, image), atol=1e-12, rtol=0)
compare("invariant to the scale of the distance", smoothness_loss(7.0 / inverse, image), smoothness_loss(1 / inverse, image), atol=1e-12, rtol=0)

# %% [markdown]
# ## 8 · Cross-sequence distance consistency
#
# The network predicts a distance map for every frame; the maps of two frames of the same static scene must
# agree. FisheyeDistanceNet's cross-sequence distance consistency, as SynDistNet's supplement writes it:
#
# $$\mathcal{L}_{dc} = \sum_{t}\sum_{t' > t} \Big( \sum_{p_t} \big| D_{t \to t'}(p_t) - \hat D_{t \to t'}(p_t) \big|
#   + \sum_{p_{t'}} \big| D_{t' \to t}(p_{t'}) - \hat D_{t' \to t}(p_{t'}) \big| \Big),$$
#
# read as: back-project pixel $p_t$ with frame $t$'s predicted distance, move the point into camera $t'$ and
# measure its distance there, $D_{t\to t'}(p_t) = \lVert T_{t\to t'} \hat D_t(p_t)\,\mathbf r(p_t) \rVert$; project it and
# read frame $t'$'s *predicted* distance at that pixel (bilinearly, as view synthesis reads colours),
# $\hat D_{t\to t'}(p_t) = \hat D_{t'}\langle\pi(\cdot)\rangle$. Then the same backwards. For a pinhole camera "distance"
# is depth ($z$), as everywhere in the course (`range_in_camera`). We average over the valid pixels rather than
# sum, like every other term. A pixel with range 0 (no value, in ground-truth maps) takes no part, nor does a
# pixel whose sample blends a 0 in.

# %%
#| export
def _one_way_consistency(range_a: torch.Tensor, range_b: torch.Tensor, T_b_from_a: torch.Tensor,
                         camera) -> torch.Tensor:
    """Mean ``|range of T·D_a(p)r(p) in camera b − D_b⟨π(T·D_a(p)r(p))⟩|`` over the usable pixels of frame a."""
    B, _, H, W = range_a.shape
    points = back_project(range_a, camera).reshape(B, 3, H * W)  # B×3×N in camera a
    own = range_in_camera(transform_points(T_b_from_a, points), camera).reshape(B, 1, H, W)
    known_b = (range_b > 0).to(range_b.dtype)
    sampled, valid = view_synthesis(torch.cat([range_b, known_b], dim=1), range_a, T_b_from_a, camera)
    seen, known = sampled[:, :1], sampled[:, 1:] > 0.999  # B×1×H×W each
    usable = valid & known & (range_a > 0)
    difference = torch.where(usable, (own - seen).abs(), torch.zeros_like(own))
    return difference.sum() / usable.sum().clamp_min(1)


# %% [markdown]
# `distance_consistency_loss(range_t, range_s, T_s_from_t, camera)` validates its inputs and adds the two
# directions, the second with $T_{s \leftarrow t}^{-1}$ ([appendix G](g_loss_machinery), section 6). On an exact scene
# without occlusions — a pinhole camera facing a wall, moving sideways and forwards — it must vanish, and must
# not when one distance map is wrong:

# %%
from syndist.camera import PinholeCamera
from syndist.geometry import pose_from_axis_angle
from syndist.losses import distance_consistency_loss

wall_camera = PinholeCamera(60.0, 60.0, 31.5, 23.5, 64, 48)
T_s_from_t = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[-0.4, 0.0, -0.5]]))  # the camera moves +x, +z
depth_t = torch.full((1, 1, 48, 64), 10.0)  # a wall 10 m ahead, parallel to the image plane
depth_s = torch.full((1, 1, 48, 64), 9.5)  # 0.5 m closer after the move
compare("L_dc on an exact wall", distance_consistency_loss(depth_t, depth_s, T_s_from_t, wall_camera), 0.0, atol=1e-5, rtol=0)
compare("L_dc with frame s 10 % too far", distance_consistency_loss(depth_t, 1.1 * depth_s, T_s_from_t, wall_camera),
        2 * 0.95, atol=1e-4, rtol=0)

# %% [markdown]
# ## 9 · Metric scale from speed × time
#
# A monocular network and a pose network trained together are right only up to one common scale factor:
# doubling every distance and every translation produces the same warps. The vehicle's odometry fixes it:
# between frames the camera moves by about $v\,\Delta t$ (speed from the CAN bus, times the time between the
# frames' timestamps). SynDistNet incorporates "the scale recovery technique from FisheyeDistanceNet"
# (Sec. 3.1 and the supplement) and contrasts itself with PackNet-SfM, which estimates "scale-aware depths
# with their velocity supervision loss using the ground truth poses": "We only rely on speed and time data"
# (Sec. 5, KITTI evaluation). The authors' public code (OmniDet, in valeoai/WoodScape) shows what that
# technique is: the pose network's translation is **rescaled** to the distance driven before the warp,
#
# $$\hat{\mathbf t} \;\leftarrow\; \frac{\hat{\mathbf t}}{\lVert\hat{\mathbf t}\rVert}\; v\,\Delta t,$$
#
# which leaves the pose network only the direction to learn; the warp is then metric, and the distance network
# is pushed to metric distances. This is the course's default (`LossConfig.scale_recovery="rescale"`). OmniDet
# takes $v$ as the mean of the two frames' speeds; `displacement_from_speed` takes whatever speed it is
# given. PackNet-SfM's velocity loss $\big|\,\lVert\hat{\mathbf t}\rVert - v\,\Delta t\,\big|$, an option, and the switch
# `recover_scale` between the two are in [appendix G](g_loss_machinery), section 7.

# %%
#| export
def rescale_translation(translation: torch.Tensor, displacement: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``t̂ / ‖t̂‖ · v·Δt``: keep the predicted direction, impose the odometry's length.

    Args:
        translation: ``B×3`` predicted translations.
        displacement: ``B`` target lengths ``v·Δt`` (metres).
        eps: ``‖t̂‖`` is clamped to at least ``eps`` metres (a zero translation stays zero).

    Returns:
        ``B×3`` translations of length ``displacement`` (differentiable in the direction).

    Raises:
        ValueError: a wrong shape, or NaN or ±∞ in either argument.
    """
    sizes = check_shape("translation", translation, "B×3")
    check_shape("displacement", displacement, "B", sizes)
    check_finite("translation", translation)
    check_finite("displacement", displacement)
    length = translation.norm(dim=1, keepdim=True).clamp_min(eps)
    return translation / length * displacement.to(translation.dtype).unsqueeze(1)


def displacement_from_speed(speed_kmh: torch.Tensor, seconds: torch.Tensor) -> torch.Tensor:
    """``v·Δt`` in metres from WoodScape's ``ego_speed`` (km/h) and the frames' time difference (s).

    Args:
        speed_kmh: ``B`` speeds, km/h (``ego_speed`` of the vehicle data); any shape broadcastable with ``seconds``.
        seconds: ``B`` time differences between the two frames, seconds (WoodScape's ``timestamp`` is in µs:
            divide the difference by ``1e6``).

    Returns:
        ``B`` distances driven, metres: ``speed_kmh / 3.6 · seconds``.

    Raises:
        ValueError: NaN or ±∞ in either argument (a vehicle file with a missing speed, for instance).
    """
    check_finite("speed_kmh", speed_kmh)
    check_finite("seconds", seconds)
    return speed_kmh / 3.6 * seconds


# %% [markdown]
# The objective of Eq. 1 then reads, with the smoothness on the target's distance map and the consistency
# between the target and each source frame:

# %%
#| export
def total_loss(photometric: torch.Tensor, smoothness: torch.Tensor, consistency: torch.Tensor | None = None,
               velocity: torch.Tensor | None = None, config: LossConfig | None = None) -> torch.Tensor:
    """``L_tot = L_r + β·L_s + γ·L_dc`` (paper Eq. 1), plus the velocity loss when scale recovery uses it.

    Args:
        photometric: ``L_r`` (``PhotometricLoss(...).loss``); smoothness: ``L_s`` (already summed over scales);
        consistency: ``L_dc`` or ``None``; velocity: the velocity loss or ``None``; config: the weights.

    Returns:
        A scalar.
    """
    c = config if config is not None else LossConfig()
    total = photometric + c.smoothness_weight * smoothness
    if consistency is not None:
        total = total + c.consistency_weight * consistency
    if velocity is not None and c.scale_recovery == "velocity":
        total = total + c.velocity_weight * velocity
    return total


# %% [markdown]
# Checks: speed × time, the rescale and the weighted sum of Eq. 1 on exact numbers.

# %%
from syndist.losses import displacement_from_speed, rescale_translation, total_loss

translation = torch.tensor([[0.3, 0.0, 0.4], [0.0, 0.0, 0.0], [0.0, -1.2, 0.5]])
displacement = displacement_from_speed(torch.tensor([36.0, 0.0, 46.8]), torch.tensor([0.05, 0.05, 0.1]))
compare("v·Δt from km/h and s", displacement, torch.tensor([0.5, 0.0, 1.3]), atol=1e-6, rtol=0)
compare("rescaled length", rescale_translation(2.0 * translation, displacement).norm(dim=1), displacement, atol=1e-6, rtol=0)
compare("rescaled direction", rescale_translation(2.0 * translation, displacement), translation, atol=1e-6, rtol=0)
terms = torch.tensor(0.2), torch.tensor(3.0), torch.tensor(0.5)  # L_r, L_s, L_dc
compare("L_tot = L_r + β·L_s + γ·L_dc", total_loss(*terms), 0.2 + 1e-3 * 3.0 + 1e-3 * 0.5, atol=1e-7, rtol=0)

# %% [markdown]
# ## 10 · The whole loss on a synthetic pair
#
# Chapter 02's renderer gives frames with exact distance and pose: `sample_pair(..., with_next=True)` renders
# frames $t-1$, $t$ and $t+1$ of one seeded drive. Pixels with no ground truth (the sky, range 0) and outside
# the lens's field of view are left out of every mask.

# %%
from syndist.geometry import view_synthesis
from syndist.losses import velocity_loss
from syndist.scenes import sample_pair
from syndist.woodscape import woodscape_camera

camera = woodscape_camera("FV", 256, 192)
pair = sample_pair(camera, seed=3, with_next=True)
cam = pair.camera
known = pair.range_map > 0
inside = cam.fov_mask() & known  # B×1×H×W

sources = [pair.image_prev, pair.image_next]
poses = [pair.T_prev_from_current, pair.T_next_from_current]


def warps(range_map: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Reconstructions of frame t from t−1 and t+1 with the given distance map, and their valid masks."""
    out = [view_synthesis(source, range_map, T, cam) for source, T in zip(sources, poses)]
    return [image for image, _ in out], [valid & inside for _, valid in out]


reconstructions, valids = warps(pair.range_map)
print(f"camera moved {float(pair.T_prev_from_current[0, :3, 3].norm()):.3f} m between t−1 and t; "
      f"odometry says {float(pair.displacement[0]):.3f} m")
check(float(velocity_loss(pair.T_prev_from_current[:, :3, 3], pair.displacement)) < 2e-3,
      "the true translation is as long as speed × time says (to 2 mm): rescaling to v·Δt is exact here")

# %% [markdown]
# **SSIM of a warped pair.** Warped with the true distance and pose, the previous frame matches the current
# one almost everywhere: DSSIM is near zero but at occlusion borders, on moving objects and where the warp
# leaves the image. Unwarped, the same frame differs wherever there is texture.

# %%
#| echo: false
def show(ax, image, title, **kwargs):
    image = image.detach()
    data = image[0].permute(1, 2, 0).clamp(0, 1).numpy() if image.shape[1] == 3 else image[0, 0].numpy()
    ax.imshow(data, **kwargs)
    ax.set_title(title, fontsize=9)
    ax.axis("off")


dssim_warp = dssim(pair.image, reconstructions[0]).mean(1, keepdim=True)
dssim_raw = dssim(pair.image, pair.image_prev).mean(1, keepdim=True)
masked = lambda m, keep: torch.where(keep, m, torch.full_like(m, math.nan))
fig, axes = plt.subplots(1, 4, figsize=(13, 2.8))
show(axes[0], pair.image, "target I_t")
show(axes[1], torch.where(valids[0], reconstructions[0], torch.zeros_like(reconstructions[0])), "Î(t−1→t), true distance and pose")
show(axes[2], masked(dssim_raw, inside), f"DSSIM(I_t, I_t−1) unwarped: mean {float(dssim_raw[inside].mean()):.3f}", vmin=0, vmax=0.3, cmap="magma")
show(axes[3], masked(dssim_warp, valids[0]), f"DSSIM(I_t, Î(t−1→t)): mean {float(dssim_warp[valids[0]].mean()):.3f}", vmin=0, vmax=0.3, cmap="magma")
plt.tight_layout()
plt.show()

# %%
check(float(dssim_warp[valids[0]].mean()) < 0.5 * float(dssim_raw[inside].mean()),
      "warping with the true distance and pose halves the structural dissimilarity at least")

# %% [markdown]
# **Minimum reprojection, auto-masking and clipping** with the default configuration (adaptive $\alpha$,
# $c = 0.01$, $\omega = 0.85$, $\lambda = 0.5$), the fisheye field of view and the known pixels as the caller's
# mask. The choice map shows which source wins where; the auto-mask, where the identity beats both warps —
# here on moving objects that keep their place in the image, and on flat road; the last panel, what clipping
# takes out of the gradient.

# %%
photometric = PhotometricLoss(LossConfig())
with torch.no_grad():  # a look at the loss, no training step
    result = photometric(pair.image, reconstructions, valids, sources=sources, mask=inside,
                         generator=torch.Generator().manual_seed(0))
m = result.masks
choice_map = torch.where(m.valid & inside, m.choice.float(), torch.full_like(m.choice, -1).float())
share = {name: float((choice_map == k).sum() / inside.sum()) for k, name in enumerate(["t−1", "t+1"])}
print(f"L_r = {result.loss.item():.4f}; source chosen: {share}; identity wins on "
      f"{100 * float((~m.reprojection_wins & inside).sum() / inside.sum()):.1f} % of the pixels, "
      f"clipping threshold {float(result.threshold[0]):.4f}, clipped {100 * float(m.clipped.sum() / m.counted.sum()):.1f} %")

# %%
#| echo: false
from matplotlib.colors import ListedColormap

fig, axes = plt.subplots(1, 4, figsize=(13, 2.8))
show(axes[0], masked(result.per_pixel, inside), "per-pixel loss (min over all)", cmap="viridis",
     vmin=result.per_pixel[inside].min().item(), vmax=1.5 * result.threshold[0].item())
show(axes[1], choice_map.unsqueeze(0)[0], "minimum reprojection: t−1 (blue), t+1 (orange)",
     cmap=ListedColormap(["0.85", "C0", "C1"]), vmin=-1.5, vmax=1.5)
show(axes[2], masked((~m.reprojection_wins).float(), inside), "auto-mask: identity wins (yellow)", cmap="viridis")
show(axes[3], masked(m.clipped.float(), inside), "clipped above μ + 0.5σ (yellow)", cmap="viridis")
plt.tight_layout()
plt.show()

# %%
moving_pixels = pair.moving.unsqueeze(1) & inside
if bool(moving_pixels.any()):
    print(f"identity wins on {100 * float((~m.reprojection_wins & moving_pixels).sum() / moving_pixels.sum()):.0f} % "
          f"of the moving-object pixels, {100 * float((~m.reprojection_wins & inside & ~moving_pixels).sum() / (inside & ~moving_pixels).sum()):.0f} % elsewhere")
check(share["t−1"] > 0.2 and share["t+1"] > 0.2, "both sources win somewhere: the minimum does work")
check(float(m.clipped.sum()) > 0 and float(result.per_pixel[m.clipped].min()) >= float(result.threshold[0]),
      "clipping removes only pixels above the threshold")

# %% [markdown]
# **The loss is lowest at the true distance.** Scaling the true distance map by $k$ (the pose fixed) and
# computing the whole photometric loss for each $k$, with each of the three robust terms, gives curves whose
# minimum is at $k = 1$: the objective does point at the truth. The consistency loss between the true distance
# maps of $t$ and $t-1$ is not zero — occlusions, moving objects and depth edges, where bilinear sampling
# blends a near and a far surface, each add metres — but it grows quickly as one map leaves the truth.

# %%
factors = 2.0 ** torch.linspace(-1, 1, 13)  # 0.5 … 2, with 1 in the middle
configs = {"L1": LossConfig(robust="l1"), "fixed α = 1": LossConfig(robust="fixed"), "adaptive": LossConfig()}
modules = {name: PhotometricLoss(config) for name, config in configs.items()}
curves = {name: [] for name in configs}
with torch.no_grad():
    for k in factors:
        images, valid_k = warps(k * pair.range_map)
        for name, module in modules.items():
            value = module(pair.image, images, valid_k, sources=sources, mask=inside, generator=torch.Generator().manual_seed(0)).loss
            curves[name].append(float(value))

consistency = {k: float(distance_consistency_loss(k * pair.range_map, pair.range_prev, pair.T_prev_from_current, cam))
               for k in [1.0, 1.1, 1.25]}
print("L_dc (metres) with the distance of frame t scaled by k:", {k: round(v, 3) for k, v in consistency.items()})

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(7, 3.4))
for name, values in curves.items():
    values = torch.tensor(values)
    ax.plot(factors, values - values[6], "o-", ms=3, label=name)
ax.axvline(1.0, color="0.5", ls="--", lw=1)
ax.set(xscale="log", xlabel="scale factor k on the true distance", ylabel="L_r(k) − L_r(1)",
       title="The photometric loss is lowest at the true distance")
ax.set_xticks([0.5, 0.7, 1, 1.4, 2], ["0.5", "0.7", "1", "1.4", "2"])
ax.set_xticks([], minor=True)
ax.grid(alpha=0.3)
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %%
for name, values in curves.items():
    check(int(torch.tensor(values).argmin()) == 6, f"{name}: lowest at k = 1 ({min(values):.4f})")
check(consistency[1.0] < consistency[1.1] < consistency[1.25], "L_dc grows as the distance leaves the truth")

# %% [markdown]
# ## Summary
#
# - **DSSIM** per pixel and channel with a 3×3 box window on reflection-padded images: five local means in one
#   depthwise convolution; a Gaussian window agrees with kornia.
# - **Barron's ρ** holds L2, Charbonnier, Cauchy, Geman-McClure and Welsch; rewritten so that nothing cancels
#   (appendix D), it has accurate values and gradients in $x$ and $\alpha$ arbitrarily close to 0 and 2.
# - **ρ alone cannot learn α** ($\partial\rho/\partial\alpha \ge 0$: the optimiser takes the smallest $\alpha$). The negative
#   log-likelihood $\rho + \log c + \log Z(\alpha)$ can; $\log Z$ is a spline through 129 knots computed by
#   quadrature (appendix D); it matches the closed forms at 0, 1, 2.
# - **The photometric loss** $\omega\,\mathrm{DSSIM} + (1 - \omega)\,c\rho$ takes the per-pixel minimum over the sources,
#   lets the unwarped sources compete (auto-masking, their term without gradient, so that $\alpha$ never fits
#   frames that were not warped), clips at $\mu + \lambda\sigma$, and returns every mask; on a rendered pair it is
#   lowest at the true distance, with L1, fixed and adaptive robust terms alike.
# - **One scale**: the course reads the paper as single-scale (its implementation details), multi-scale being
#   FisheyeDistanceNet's; the losses take either ([appendix G](g_loss_machinery)).
# - **Smoothness** on the mean-normalised inverse distance, decayed by 2 per scale; **cross-sequence
#   consistency** both ways, zero on an exact scene; **scale** from speed × time, by rescaling the predicted
#   translation to $v\,\Delta t$ (FisheyeDistanceNet's, the paper's); PackNet-SfM's velocity loss is an option.
# - **The machinery**: `AdaptiveRobustLoss` with the numerics of $\rho$ and $\log Z$ in [appendix D](d_log_partition);
#   `LossConfig`, the module `PhotometricLoss` and what it returns, input validation, several scales and the
#   velocity loss in [appendix G](g_loss_machinery).
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021 (Eqs. 1–3, 5, 6; Sec. 3.3; Table 3; supplementary Sec. 1).
# - J. T. Barron. *A General and Adaptive Robust Loss Function.* CVPR 2019.
# - V. Ravi Kumar et al. *FisheyeDistanceNet: Self-Supervised Scale-Aware Distance Estimation using Monocular
#   Fisheye Camera for Autonomous Driving.* ICRA 2020 (clipping, cross-sequence consistency, scale recovery).
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth Estimation*
#   (monodepth2). ICCV 2019 (per-pixel minimum, auto-masking, edge-aware smoothness).
# - Z. Wang, A. C. Bovik, H. R. Sheikh, E. P. Simoncelli. *Image Quality Assessment: From Error Visibility to
#   Structural Similarity.* IEEE TIP 2004.
# - V. Guizilini, R. Ambrus, S. Pillai, A. Raventos, A. Gaidon. *3D Packing for Self-Supervised Monocular
#   Depth Estimation* (PackNet-SfM, velocity supervision). CVPR 2020.
# - V. Ravi Kumar et al. *OmniDet: Surround View Cameras based Multi-task Visual Perception Network for
#   Autonomous Driving.* IEEE RA-L 2021; code in github.com/valeoai/WoodScape (`omnidet/`: the translation
#   rescaled to speed × time, frames given to the pose network in temporal order).
#
# ## Exercise
#
# `exercises/04_photometric_losses.py`: derive the $\alpha \to 0$ limit of Barron's loss and check it
# numerically, then write the Charbonnier loss at any scale and find the $\alpha$ at which `general_loss`
# reproduces it.
