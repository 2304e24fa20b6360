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
# # Exercise 06 · a pixel-adaptive convolution, offset by offset
#
# A pixel-adaptive convolution (chapter 06) weighs each tap of a $k \times k$ convolution by a kernel of the
# guidance features,
#
# $$x'_{ij} = \sum_{ab} K(F_{ij}, F_{ab})\, W[a-i, b-j]\, x_{ab} + B, \qquad
# K(F_{ij}, F_{ab}) = \exp\!\left(-\frac{\lVert F_{ij} - F_{ab}\rVert^2}{2\sigma^2}\right),$$
#
# with zero padding (neighbours outside the image contribute nothing).
#
# 1. Write `kernel_at_offset(guide, sigma, dy, dx)`: for every pixel $ij$, $K$ between it and its neighbour
#    $(i + dy, j + dx)$, as a `B×1×H×W` tensor, and **0** where that neighbour is outside the image.
#    Hint: pad the guide with `F.pad`, and take the shifted `H×W` window of the padded map: a view, no copy.
# 2. Write `pac_by_offsets(x, guide, weight, bias, sigma)` for a 3×3 kernel without `unfold`: loop over the
#    nine offsets, and add for each the 1×1 convolution `W[:, :, dy+1, dx+1]` of $K \odot x_{\text{shifted}}$.
# 3. The guide is a one-hot encoding of the semantic labels (ten channels). Two neighbours of different
#    classes then have $\lVert F_{ij} - F_{ab} \rVert^2 = 2$. Set `sigma_for_one_percent` to the bandwidth
#    at which such a neighbour gets exactly $K = 0.01$ (below it, a class edge lets less than 1 % through).
#
# While the check runs your functions, the package's `adaptive_kernel`, `pixel_adaptive_conv2d` (and its
# two references, and the layer built on it) and `F.unfold` refuse to be called.

# %%
import math

import torch
import torch.nn.functional as F

from syndist.grading import compare, forbid


def kernel_at_offset(guide: torch.Tensor, sigma: float, dy: int, dx: int) -> torch.Tensor:
    """K between each pixel of ``guide`` (``B×D×H×W``) and its neighbour at ``(dy, dx)`` ∈ {−1, 0, 1}²;
    ``B×1×H×W``, zero where the neighbour is outside the image."""
    ### BEGIN SOLUTION
    B, D, H, W = guide.shape
    padded = F.pad(guide, (1, 1, 1, 1))
    neighbour = padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
    kernel = torch.exp(-0.5 * (guide - neighbour).pow(2).sum(1, keepdim=True) / sigma**2)
    inside = F.pad(torch.ones(1, 1, H, W), (1, 1, 1, 1))[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
    return kernel * inside
    ### END SOLUTION


# %%
def pac_by_offsets(x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                   sigma: float) -> torch.Tensor:
    """3×3 pixel-adaptive convolution of ``x`` (``B×C×H×W``) with ``weight`` (``O×C×3×3``), ``bias`` (``O``),
    guided by ``guide`` (``B×D×H×W``); returns ``B×O×H×W``."""
    ### BEGIN SOLUTION
    B, C, H, W = x.shape
    padded = F.pad(x, (1, 1, 1, 1))
    out = bias.view(1, -1, 1, 1).expand(B, -1, H, W).clone()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            shifted = padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
            kernel = kernel_at_offset(guide, sigma, dy, dx)
            out = out + F.conv2d(kernel * shifted, weight[:, :, 1 + dy : 2 + dy, 1 + dx : 2 + dx])
    return out
    ### END SOLUTION


# %%
### BEGIN SOLUTION
sigma_for_one_percent = 1 / math.sqrt(math.log(100))  # exp(−2 / 2σ²) = 0.01
### END SOLUTION

# %% [markdown]
# ## Check
#
# Run this cell. It compares your kernels and your convolution with the two formulas above evaluated pixel by
# pixel, in double precision, on a random guide; your convolution with `F.conv2d` on a constant guide; and
# the kernel across a class edge of a one-hot guide at your $\sigma$ with the 1 % it should let through.

# %%
def kernel_by_brute_force(guide: torch.Tensor, sigma: float) -> torch.Tensor:
    """K(F_ij, F_(i+dy, j+dx)) for every pixel and offset, B×3×3×H×W (float64), 0 outside the image."""
    B, _, H, W = guide.shape
    guide = guide.double()
    kernels = torch.zeros(B, 3, 3, H, W, dtype=torch.float64)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        if 0 <= i + dy < H and 0 <= j + dx < W:
                            distance2 = float(((guide[b, :, i, j] - guide[b, :, i + dy, j + dx]) ** 2).sum())
                            kernels[b, 1 + dy, 1 + dx, i, j] = math.exp(-distance2 / (2 * sigma**2))
    return kernels


def pac_by_brute_force(x, guide, weight, bias, sigma):
    """x'_ij = Σ_ab K(F_ij, F_ab) W[a − i, b − j] x_ab + B, pixel by pixel (float64)."""
    B, C, H, W = x.shape
    kernels, x, weight = kernel_by_brute_force(guide, sigma), x.double(), weight.double()
    out = torch.zeros(B, weight.shape[0], H, W, dtype=torch.float64)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                out[b, :, i, j] = bias.double()
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        if 0 <= i + dy < H and 0 <= j + dx < W:
                            tap = weight[:, :, 1 + dy, 1 + dx] @ x[b, :, i + dy, j + dx]
                            out[b, :, i, j] += kernels[b, 1 + dy, 1 + dx, i, j] * tap
    return out


no_shortcuts = forbid(*(f"syndist.models.pac.{name}" for name in (
    "adaptive_kernel", "pixel_adaptive_conv2d", "pixel_adaptive_conv2d_reference", "pixel_adaptive_conv2d_offsets",
    "PixelAdaptiveConv2dFunction.forward", "PixelAdaptiveConv2dPointwise.forward")),
    "torch.nn.functional.unfold")  # refused while your functions run
torch.manual_seed(0)
guide = torch.randn(2, 5, 7, 9)
reference_kernels = kernel_by_brute_force(guide, 1.3)  # B×3×3×H×W
for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
        with no_shortcuts:
            kernel = kernel_at_offset(guide, 1.3, dy, dx)
        compare(f"K at offset ({dy:+d}, {dx:+d})", kernel, reference_kernels[:, 1 + dy, 1 + dx].unsqueeze(1),
                atol=1e-6, rtol=1e-5)

x = torch.randn(2, 4, 7, 9)
weight, bias = torch.randn(6, 4, 3, 3), torch.randn(6)
constant = torch.ones(2, 5, 7, 9)
with no_shortcuts:
    out, out_constant = pac_by_offsets(x, guide, weight, bias, 1.3), pac_by_offsets(x, constant, weight, bias, 1.3)
compare("PAC, random guide", out, pac_by_brute_force(x, guide, weight, bias, 1.3), atol=1e-5, rtol=1e-5)
compare("PAC, constant guide = conv", out_constant, F.conv2d(x, weight, bias, padding=1), atol=1e-5, rtol=1e-5)

# Two one-hot vectors of different classes are √2 apart, two of the same class 0 apart.
compare("K across a class edge", math.exp(-2 / (2 * sigma_for_one_percent**2)), 0.01, atol=1e-9, rtol=0)
print("Well done: this is the loop that the course's fast PAC runs, forward.")
