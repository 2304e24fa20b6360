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
# # 06 · Semantic guidance: pixel-adaptive convolutions and the two decoders
#
# A convolution applies the same weights $W$ at every pixel. That is what makes it cheap and what makes it
# generalise, and it is also why distance maps come out blurred at object boundaries: a 3×3 filter sitting on
# the edge between a car and the road behind it averages features of both, and the decoder has no way to
# tell that the left half of its window is two metres away and the right half twenty. The semantic
# segmentation branch of the network *does* know where the car ends. SynDistNet (Ravi Kumar et al., WACV
# 2021, Sec. 4.2, "Semantically-Guided Distance Decoder") lets it say so, with the **pixel-adaptive convolution** (PAC) of Su et al. (CVPR 2019), as
# Guizilini et al. (ICLR 2020) did for depth. Quoting the paper's Eq. 11, an input signal $x$ is processed as
#
# $$x'_{ij} = \sum_{ab \in \mathcal{N}_k(i, j)} K(F_{ij},F_{ab})\, W [r_{a-i,b-j}]\, x_{ab} + B, \tag{11}$$
#
# where $\mathcal{N}_k(i,j)$ is the $k\times k$ window around pixel $ij$, $W$ the convolution's weights indexed by
# the offset $r_{a-i,b-j}$, $B$ the bias, and $F$ the **guidance features** taken from the semantic decoder.
# The kernel is a Gaussian of the feature difference (Eq. 12),
#
# $$K(F_{ij},F_{ab}) = \exp\left(-\tfrac{1}{2} (F_{ij} - F_{ab})^\top \Sigma_{ijab}^{-1} (F_{ij} - F_{ab})\right),
# \tag{12}$$
#
# with $\Sigma_{ijab} = \sigma^2 \cdot \mathbf{1}^D$, so $K = \exp(-\lVert F_{ij} - F_{ab}\rVert^2 / 2\sigma^2)$ with one learnable bandwidth $\sigma$. Where the
# neighbour $ab$ has the features of the centre pixel, $K = 1$ and the tap acts as an ordinary convolution;
# across a semantic edge the features differ, $K \to 0$, and the neighbour is left out. With a constant guide
# a PAC *is* a convolution.
#
# Two readings of the paper, made explicit here. The paper says $\sigma$ is "a learnable parameter for each
# convolutional filter"; we learn **one $\sigma$ per layer** (one per output channel would make $K$ depend on
# the output channel and multiply the cost of the kernel by the channel count). And $B \in \mathbb{R}^1$ is
# read, as in `nn.Conv2d`, as one bias per output channel.
#
# This chapter writes the obvious PAC with `unfold`, checks it, checks a fast one against it (the fast one's
# derivation and its backward pass are {doc}`appendix E <e_fast_layers>`), and then builds the semantic
# decoder, the PAC-guided distance decoder and the whole network, `SynDistNet`.

# %%
#| default_exp models.pac
#| export
"""Pixel-adaptive convolution (Su et al., CVPR 2019) as SynDistNet uses it to guide the distance decoder by
semantic features (chapter 06).

``x'_ij = Σ_{ab ∈ N_k(ij)} K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B`` with the Gaussian kernel
``K(F_ij, F_ab) = exp(−½ ‖F_ij − F_ab‖² / σ²)`` (the paper's ``Σ = σ² · 1``) and one learnable ``σ`` per layer.

Padding is zero padding, as ``nn.Conv2d(padding=k // 2)``: a neighbour outside the image contributes nothing,
whatever its ``K`` would be (``adaptive_kernel`` reports ``K = 0`` there). The kernel is not normalised (no
division by ``Σ K``), exactly as in the paper's equation, so a constant guide gives ``nn.Conv2d``.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from syndist.validation import check_positive, check_shape, format_shape


def _as_sigma(sigma, like: torch.Tensor) -> torch.Tensor:
    """``sigma`` (a positive number or a one-element tensor) as a 0-dim tensor of ``like``'s dtype and device.

    A tensor's sign is not checked (that would synchronise with a GPU); the layer keeps it positive by
    construction.
    """
    if not isinstance(sigma, torch.Tensor):
        check_positive("sigma", sigma)
        return torch.tensor(float(sigma), dtype=like.dtype, device=like.device)  # not via float32
    if sigma.numel() != 1:
        raise ValueError(f"sigma: expected one bandwidth, got a tensor of shape {format_shape(sigma.shape)}")
    return sigma.reshape(()).to(dtype=like.dtype, device=like.device)


def check_pac_inputs(
    x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, sigma
) -> torch.Tensor:
    """Validate the arguments of a pixel-adaptive convolution; return ``sigma`` as a 0-dim tensor like ``x``.

    For every implementation of the layer (the reference, the fast one, the exportable one of appendix I):
    ``x`` B×C×H×W, ``guide`` B×D×H×W, ``weight`` O×C×k×k with k odd, ``bias`` O or None, ``sigma`` > 0.
    """
    sizes = check_shape("x", x, "B×C×H×W")
    check_shape("guide", guide, "B×D×H×W", {name: sizes[name] for name in "BHW"})
    sizes = check_shape("weight", weight, "O×C×k×k", {"C": sizes["C"]})
    if weight.shape[-1] % 2 == 0:
        raise ValueError(f"weight: expected an odd kernel size k, got {weight.shape[-1]}")
    if bias is not None:
        check_shape("bias", bias, "O", {"O": sizes["O"]})
    return _as_sigma(sigma, x)




# %% [markdown]
# ## The obvious implementation: unfold everything
#
# `F.unfold` copies, for every pixel, the $k\times k$ window around it into the channel dimension: an
# image `B×C×H×W` becomes `B×(C·k²)×(H·W)`. Unfolding the guide in the same way gives $F_{ab}$ beside $F_{ij}$
# for each of the $k^2$ offsets, hence $K$; multiplying the unfolded input by $K$ and then by the weights
# reshaped to `O×(C·k²)` is the convolution. Zero padding puts zeros in the unfolded input where a window
# leaves the image, so those neighbours vanish from the sum; we set $K = 0$ there too, to say so.

# %%
#| export
def adaptive_kernel(guide: torch.Tensor, sigma: torch.Tensor | float, kernel_size: int = 3) -> torch.Tensor:
    """The pixel-adaptive kernel ``K(F_ij, F_ab) = exp(−½ ‖F_ij − F_ab‖² / σ²)`` of every pixel's window.

    Computed by unfolding the guide (``k²`` copies of it): the reference, and what the figures show.

    Args:
        guide: ``B×D×H×W`` guidance features ``F``.
        sigma: the bandwidth ``σ > 0`` (a number or a 0-dim tensor, in the units of ``F``).
        kernel_size: the odd window size ``k``.

    Returns:
        ``B×k×k×H×W``: entry ``[b, a', b', i, j]`` is ``K`` between pixel ``(i, j)`` and its neighbour
        ``(i + a' − k//2, j + b' − k//2)``; ``0`` for neighbours outside the image.
    """
    check_shape("guide", guide, "B×D×H×W")
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected an odd positive integer, got {kernel_size}")
    sigma = _as_sigma(sigma, guide)
    B, D, H, W = guide.shape
    k, p = kernel_size, kernel_size // 2
    neighbours = F.unfold(guide, k, padding=p).view(B, D, k * k, H, W)  # F_ab for each of the k² offsets
    squared = (neighbours - guide.unsqueeze(2)).pow(2).sum(1)  # B×k²×H×W: ‖F_ij − F_ab‖²
    kernel = torch.exp(-0.5 * squared / sigma**2)
    inside = F.unfold(guide.new_ones(1, 1, H, W), k, padding=p).view(1, k * k, H, W) > 0  # 1×k²×H×W
    return torch.where(inside, kernel, 0.0).view(B, k, k, H, W)


def pixel_adaptive_conv2d_reference(
    x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, sigma
) -> torch.Tensor:
    """Pixel-adaptive convolution written the obvious way, with ``F.unfold`` (the reference).

    ``x'_ij = Σ_ab K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B`` with zero padding. It materialises ``k²`` copies of
    ``x`` and of ``guide`` (and autograd keeps several of them for the backward pass): use
    ``pixel_adaptive_conv2d`` instead, which gives the same values and gradients.

    Args:
        x: ``B×C×H×W`` input.
        guide: ``B×D×H×W`` guidance features.
        weight: ``O×C×k×k`` weights (``k`` odd).
        bias: ``O`` biases, or ``None``.
        sigma: bandwidth ``σ > 0`` (number or 0-dim tensor).

    Returns:
        ``B×O×H×W``.
    """
    sigma = check_pac_inputs(x, guide, weight, bias, sigma)
    B, C, H, W = x.shape
    O, _, k, _ = weight.shape
    columns = F.unfold(x, k, padding=k // 2).view(B, C, k * k, H, W)  # x_ab: k² copies of x
    kernel = adaptive_kernel(guide, sigma, k).view(B, 1, k * k, H, W)  # K broadcast over the channels
    weighted = (columns * kernel).view(B, C * k * k, H * W)  # B×(C·k²)×HW, unfold's channel order
    out = torch.matmul(weight.reshape(O, C * k * k), weighted).view(B, O, H, W)
    return out if bias is None else out + bias.view(1, O, 1, 1)


# %% [markdown]
# ### Check: a constant guide gives `nn.Conv2d`, and one pixel by hand
#
# Two independent checks. With a constant guide every $K$ is 1, and the PAC must be the convolution that
# PyTorch computes with the same weights and zero padding. And one output pixel in a corner, where part of
# the window hangs outside the image, summed by hand from the paper's equation.

# %%
import math

import matplotlib.pyplot as plt
import torch
import torch.nn as nn
import torch.nn.functional as F

from syndist.grading import check, compare
from syndist.models.pac import adaptive_kernel, pixel_adaptive_conv2d_reference

torch.manual_seed(0)
x = torch.randn(2, 5, 9, 11, dtype=torch.float64)
weight = torch.randn(4, 5, 3, 3, dtype=torch.float64)
bias = torch.randn(4, dtype=torch.float64)
constant_guide = torch.full((2, 6, 9, 11), 0.7, dtype=torch.float64)
conv = F.conv2d(x, weight, bias, padding=1)
pac = pixel_adaptive_conv2d_reference(x, constant_guide, weight, bias, sigma=0.5)
compare("PAC with a constant guide against F.conv2d", pac, conv, atol=1e-12, rtol=1e-12)

guide = torch.randn(2, 6, 9, 11, dtype=torch.float64)
sigma = 1.7
i, j, o = 0, 10, 2  # the top-right corner: 5 of the 9 neighbours are outside the image
by_hand = bias[o].clone()
for a in range(i - 1, i + 2):
    for b in range(j - 1, j + 2):
        if 0 <= a < 9 and 0 <= b < 11:
            K = torch.exp(-0.5 * (guide[1, :, i, j] - guide[1, :, a, b]).pow(2).sum() / sigma**2)
            by_hand += K * (weight[o, :, a - i + 1, b - j + 1] * x[1, :, a, b]).sum()
pac = pixel_adaptive_conv2d_reference(x, guide, weight, bias, sigma)
compare("corner pixel: unfold PAC against eq. 11 by hand", pac[1, o, i, j], by_hand, atol=1e-12, rtol=1e-12)

# %% [markdown]
# ### What the kernel sees around a semantic edge
#
# Take a small label map, a car (class 6) standing on the road (1) in front of void (0), and use as guidance
# features a fixed random embedding of each class plus a little noise, which is roughly what a trained
# semantic decoder hands the distance decoder. The figure shows $K$ in 7×7 windows (larger than the
# decoder's 3×3, to be visible) around four pixels: deep inside the car, on its edge, at its corner, on the
# road. Inside a region the window is uniformly bright; on an edge the neighbours across it are switched off,
# more sharply the smaller $\sigma$.

# %%
generator = torch.Generator().manual_seed(1)
labels = torch.ones(40, 64, dtype=torch.long)  # road
labels[:14] = 0  # void above the horizon
labels[10:30, 18:44] = 6  # a car
embedding = torch.randn(10, 8, generator=generator)
edge_guide = embedding[labels].permute(2, 0, 1).unsqueeze(0)  # 1×8×40×64
edge_guide = edge_guide + 0.1 * torch.randn(edge_guide.shape, generator=generator)
queries = {"inside the car": (20, 30), "car's left edge": (20, 18), "car's corner": (29, 43), "road": (35, 10)}
sigmas = (0.5, 1.5, 4.0)

fig, axes = plt.subplots(len(sigmas), len(queries) + 1, figsize=(12, 6.6))
for row, s in enumerate(sigmas):
    kernels = adaptive_kernel(edge_guide, s, kernel_size=7)[0]  # 7×7×40×64
    axes[row, 0].imshow(labels, cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
    axes[row, 0].set_ylabel(f"σ = {s}")
    for col, (name, (qi, qj)) in enumerate(queries.items(), start=1):
        axes[row, 0].add_patch(plt.Rectangle((qj - 3.5, qi - 3.5), 7, 7, fill=False, ec="w", lw=1.5))
        axes[row, 0].text(qj, qi, str(col), color="w", ha="center", va="center", fontsize=8)
        image = axes[row, col].imshow(kernels[:, :, qi, qj], cmap="magma", vmin=0, vmax=1)
        axes[row, col].set_title(f"{col}: {name}" if row == 0 else "", fontsize=9)
for ax in axes.flat:
    ax.set_xticks([])
    ax.set_yticks([])
axes[0, 0].set_title("labels (car on road)", fontsize=9)
fig.colorbar(image, ax=axes[:, 1:], shrink=0.8, label="K(F_ij, F_ab)")
fig.suptitle("PAC kernels in 7×7 windows: neighbours across a semantic edge are switched off")
plt.show()

edges = {s: adaptive_kernel(edge_guide, s, kernel_size=7)[0, :, :, 20, 18] for s in (0.5, 4.0)}  # left edge
for s, edge in edges.items():  # the window's centre column 3 is the car's first column; columns 0–2 are road
    print(f"σ = {s}: K across the edge ≤ {edge[:, :3].max():.3f}, on the car's side ≥ {edge[:, 3:].min():.3f}")
check(edges[0.5][:, :3].max() < 0.01 and edges[0.5][:, 3:].min() > 0.5,
      "σ = 0.5: K < 0.01 across the edge (the road is cut off), > 0.5 on the car's side")
check(edges[4.0].min() > 0.6, "σ = 4: K > 0.6 everywhere in the window (almost a plain convolution)")

# %% [markdown]
# ## A fast PAC
#
# At the decoder's scale the unfold version is expensive in memory. For a batch of 4, 64 channels at 64×128
# and a 3×3 kernel, the unfolded input alone is $4 \cdot 64 \cdot 9 \cdot 64 \cdot 128$ floats = 75 MB, the
# product with $K$ another 75 MB, the unfolded guide (32 channels) 38 MB and the feature differences another
# 38 MB, and autograd keeps most of them alive until the backward pass.
#
# Nothing forces us to hold all $k^2$ offsets at once. Because $K^r$, the kernel at offset $r$, does not
# depend on the channel, it can be applied *after* the weights:
#
# $$x' = B + \sum_{r} W_{r}\,(K^{r} \odot x^{r}) = B + \sum_r K^r \odot (W_r\, x^r),$$
#
# where $x^r$ is the image shifted by $r$ and $W_r$ the `O×C` slice of the weights at that offset, so
# $W_r x^r$ is a 1×1 convolution, one matrix product. {doc}`Appendix E <e_fast_layers>` builds two fast
# PACs on this equation, each with a hand-written backward pass that keeps one squared feature distance per
# pixel and pair of mirrored offsets ($K$ is symmetric), not $k^2$ copies of the input: a loop over the
# offsets, with every shifted image a plain slice of one flattened, padded buffer
# (`pixel_adaptive_conv2d_offsets`), and the one the layer uses, `pixel_adaptive_conv2d`, where every
# matrix product is a 1×1 convolution on channels-last bands of rows, run by the same kernels as
# `nn.Conv2d`. Here we check the latter against the unfold version, values and all five gradients, on an
# odd-sized image with a 5×5 kernel.

# %%
#| hide
from syndist.grading import check, compare
from syndist.models.pac import pixel_adaptive_conv2d  # appendix E

# %%
generator = torch.Generator().manual_seed(0)
tensors = {
    "x": torch.randn(3, 4, 7, 9, dtype=torch.float64, generator=generator),
    "guide": torch.randn(3, 5, 7, 9, dtype=torch.float64, generator=generator),
    "weight": torch.randn(6, 4, 5, 5, dtype=torch.float64, generator=generator),
    "bias": torch.randn(6, dtype=torch.float64, generator=generator),
    "sigma": torch.tensor(1.3, dtype=torch.float64),
}
upstream = torch.randn(3, 6, 7, 9, dtype=torch.float64, generator=generator)
results = {}
for name, function in [("fast", pixel_adaptive_conv2d), ("unfold", pixel_adaptive_conv2d_reference)]:
    leaves = {key: value.clone().requires_grad_() for key, value in tensors.items()}
    out = function(**leaves)
    out.backward(upstream)
    results[name] = (out.detach(), {key: leaf.grad for key, leaf in leaves.items()})
compare("fast PAC against unfold PAC", results["fast"][0], results["unfold"][0], atol=1e-12, rtol=1e-12)
for key in tensors:
    compare(f"∂L/∂{key}", results["fast"][1][key], results["unfold"][1][key], atol=1e-10, rtol=1e-10)

# %% [markdown]
# ## The layer
#
# The module holds the weights and biases of a `k×k` convolution, initialised as `nn.Conv2d` initialises
# them, and the bandwidth. $\sigma$ must stay positive, so the parameter is $\log\sigma$ and the property
# `layer.sigma` returns $\sigma = e^{\log\sigma}$; the optimiser moves $\log \sigma$ freely, and a step
# changes $\sigma$ by a relative, not an absolute, amount, which suits a scale parameter.

# %%
#| export
class PixelAdaptiveConv2d(nn.Module):
    """A ``k×k`` pixel-adaptive convolution guided by features ``F``, with a learnable bandwidth ``σ``.

    ``x'_ij = Σ_ab K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B``, ``K = exp(−½ ‖F_ij − F_ab‖² / σ²)``, zero
    padding, stride 1 (see ``pixel_adaptive_conv2d``). With a constant guide it equals
    ``nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)`` with the same weights.

    Args:
        in_channels: channels ``C`` of the input ``x``.
        out_channels: channels ``O`` of the output.
        kernel_size: odd window size ``k``.
        init_sigma: initial bandwidth ``σ > 0``, in the units of the guide's features.

    Attributes:
        weight: ``O×C×k×k`` parameter.
        bias: ``O`` parameter.
        log_sigma: 0-dim parameter ``log σ``; ``sigma`` is the property ``exp(log_sigma)``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, init_sigma: float = 1.0):
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd positive integer, got {kernel_size}")
        if not init_sigma > 0:
            raise ValueError(f"init_sigma: expected a positive bandwidth, got {init_sigma}")
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels))
        self.log_sigma = nn.Parameter(torch.tensor(math.log(init_sigma)))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.Conv2d``'s initialisation: Kaiming-uniform weights (a = √5), biases uniform in ±1/√fan_in."""
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        bound = 1.0 / math.sqrt(self.in_channels * self.kernel_size**2)
        nn.init.uniform_(self.bias, -bound, bound)

    @property
    def sigma(self) -> torch.Tensor:
        """The bandwidth ``σ = exp(log_sigma) > 0`` (0-dim tensor, differentiable)."""
        return self.log_sigma.exp()

    def forward(self, x: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        """Convolve ``x`` (``B×C×H×W``) guided by ``guide`` (``B×D×H×W``, any ``D``); returns ``B×O×H×W``."""
        check_shape("x", x, f"B×{self.in_channels}×H×W")
        return pixel_adaptive_conv2d(x, guide, self.weight, self.bias, self.sigma)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


# %%
from syndist.models.pac import PixelAdaptiveConv2d

torch.manual_seed(0)
layer = PixelAdaptiveConv2d(8, 16, kernel_size=3, init_sigma=2.0)
reference = nn.Conv2d(8, 16, 3, padding=1)
with torch.no_grad():
    reference.weight.copy_(layer.weight)
    reference.bias.copy_(layer.bias)
image = torch.randn(2, 8, 12, 20)
compare("the layer with a constant guide against nn.Conv2d", layer(image, torch.zeros(2, 3, 12, 20)),
        reference(image), atol=1e-5, rtol=1e-5)
compare("σ = exp(log σ)", layer.sigma, torch.tensor(2.0), atol=0, rtol=1e-6)
print(layer, f"σ = {layer.sigma.item():.3f}", sorted(name for name, _ in layer.named_parameters()))

# %% [markdown]
# ## Two decoders, one forward pass
#
# SynDistNet's encoder (chapter 05) returns five feature maps at strides 2, 4, 8, 16 and 32. Both decoders
# have the shape of monodepth2's depth decoder (Godard et al., ICCV 2019), which FisheyeDistanceNet and
# SynDistNet build on: from the coarsest level down, at each level $l = 4, \dots, 0$
#
# 1. a 3×3 convolution + ELU reduces the channels to $c_l$ (16, 32, 64, 128, 256 for $l = 0..4$),
# 2. nearest-neighbour upsampling doubles the resolution,
# 3. the encoder's features of the same stride are concatenated (the skip connection; none at $l = 0$),
# 4. a second 3×3 convolution + ELU fuses them into the level's features, at stride $2^l$.
#
# The **semantic decoder** ends with a 3×3 convolution to the ten class logits at the input resolution, and
# hands its five levels of features $F^{(l)}$ to the distance decoder. The **distance decoder** is the same
# ladder, but its fusing convolution (step 4) at level $l$ is a `PixelAdaptiveConv2d` guided by $F^{(l)}$,
# the semantic features of the same scale and resolution, as in the paper's Fig. 4. Its finest level ends in
# a 3×3 convolution and a sigmoid: the distance output, at the input resolution. The two decoders run in one
# forward pass and are trained together, the paper's "one-stage" training: the semantic decoder is not
# pre-trained and frozen, as in Guizilini et al., but learns while it guides.
#
# **One scale, not four.** Monodepth2 and FisheyeDistanceNet put such a head on each of the four finest
# levels (strides 1, 2, 4, 8) and compute the photometric loss at every scale. SynDistNet does not: its
# implementation details say that the robust loss let it "reduce training times on ResNet18 by performing a
# single-scale image depth prediction than the multi-scale in FisheyeDistanceNet". The paper is not
# consistent about it elsewhere: Sec. 3.1 averages the objective "per pixel, scale and image batch", and the
# supplement's smoothness term is written over a pyramid. We take the implementation details at their word,
# since they are the one place that describes what was trained: `num_scales=1` is SynDistNet's setting (one
# output; an average "per scale" is then over one scale), and `num_scales=4` is the FisheyeDistanceNet
# baseline's, kept as an ablation switch (`ablation_configs()["fisheyedistancenet"]`).
#
# Padding: every convolution in both decoders pads with zeros, so that the unguided distance decoder (the
# ablation without semantic guidance) is exactly the guided one with a constant guide. (Monodepth2 pads
# with reflection; the difference is one border pixel per layer.)
#
# **From the sigmoid to metres** (paper, implementation details): "the sigmoid output $\sigma$ from the distance decoder is
# converted to distance with $D = a \cdot \sigma + b$. For the pinhole model, depth $D = 1/(a\cdot\sigma + b)$,
# where $a$ and $b$ are chosen to constrain $D$ between 0.1 and 100 units." (This $\sigma$ is the sigmoid's
# output, not PAC's bandwidth.) For $\sigma \in (0, 1)$:
#
# - fisheye distance, linear: $b = D_{\min} = 0.1$, $a = D_{\max} - D_{\min} = 99.9$;
# - pinhole depth, through the disparity $1/D$: $b = 1/D_{\max} = 0.01$, $a = 1/D_{\min} - 1/D_{\max} = 9.99$.
#
# The two differ in where the resolution goes: the linear map spends the sigmoid's range evenly over
# metres, the inverse map spends most of it near the camera, where depth errors matter most in pixels.

# %%
#| export models.decoders
"""SynDistNet's decoders (chapter 06): a semantic decoder, a distance decoder whose fusing convolutions are
pixel-adaptive convolutions guided by the semantic decoder's features at the same scale, and the map from
the distance decoder's sigmoid to metres.

Both decoders follow monodepth2's depth decoder: at each level ``l = 4 … 0`` a 3×3 conv + ELU, ×2
nearest upsampling, concatenation with the encoder's features of the same stride, a 3×3 conv (PAC in the
guided distance decoder) + ELU. Level ``l`` is at stride ``2^l``. All convolutions pad with zeros.
"""

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from syndist.models.pac import PixelAdaptiveConv2d
from syndist.validation import check_shape

DECODER_CHANNELS = (16, 32, 64, 128, 256)
"""Channels ``c_l`` of decoder levels ``l = 0 … 4`` (monodepth2's)."""

RANGE_KINDS = ("distance", "depth")


class ConvBlock(nn.Module):
    """``ELU(conv3×3(x))`` with zero padding: monodepth2's decoder unit."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.elu(self.conv(x))


class GuidedConvBlock(nn.Module):
    """``ELU(PAC3×3(x, guide))``: the decoder unit with its convolution made pixel-adaptive."""

    def __init__(self, in_channels: int, out_channels: int, init_sigma: float = 1.0):
        super().__init__()
        self.conv = PixelAdaptiveConv2d(in_channels, out_channels, 3, init_sigma=init_sigma)

    def forward(self, x: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        return F.elu(self.conv(x, guide))


def upsample(x: torch.Tensor) -> torch.Tensor:
    """×2 nearest-neighbour upsampling, ``B×C×H×W → B×C×2H×2W``."""
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


def _check_channels(name: str, channels: Sequence[int], length: int) -> tuple[int, ...]:
    channels = tuple(int(c) for c in channels)
    if len(channels) != length or min(channels) < 1:
        raise ValueError(f"{name}: expected {length} positive channel counts, got {channels}")
    return channels


def _check_features(features: Sequence[torch.Tensor], channels: tuple[int, ...]) -> None:
    """The encoder's five levels: ``B×channels[l]×H/2^(l+1)×W/2^(l+1)``, ``H`` and ``W`` divisible by 32."""
    if len(features) != 5:
        raise ValueError(f"features: expected the encoder's 5 levels, got {len(features)}")
    sizes = check_shape("features[4]", features[4], f"B×{channels[4]}×h×w")
    B, h, w = sizes["B"], sizes["h"], sizes["w"]
    for level in range(4):
        scale = 2 ** (4 - level)  # level l is at stride 2^(l+1), the last at 32
        check_shape(f"features[{level}]", features[level], f"B×{channels[level]}×{h * scale}×{w * scale}", {"B": B})


def _decoder_widths(
    encoder_channels: tuple[int, ...], channels: tuple[int, ...]
) -> list[tuple[int, int, int]]:
    """Per level ``l``: (input channels of the reducing conv, input channels of the fusing conv, ``c_l``)."""
    widths = []
    for level in range(5):
        reduce_in = encoder_channels[4] if level == 4 else channels[level + 1]
        fuse_in = channels[level] + (encoder_channels[level - 1] if level > 0 else 0)
        widths.append((reduce_in, fuse_in, channels[level]))
    return widths


class SemanticOutput(NamedTuple):
    """What the semantic decoder returns.

    Attributes:
        logits: ``B×S×H×W`` class scores at the input resolution (before softmax).
        features: five ``B×c_l×H/2^l×W/2^l`` maps, level ``l = 0 … 4``: the guidance for the distance decoder.
    """

    logits: torch.Tensor
    features: list[torch.Tensor]


class SemanticDecoder(nn.Module):
    """Monodepth2-style decoder with skip connections to per-pixel class logits at the input resolution.

    Args:
        encoder_channels: channels of the encoder's five levels (``ResNetEncoder.channels``).
        num_classes: number of classes ``S`` (WoodScape's ten).
        channels: ``c_0 … c_4``, the decoder's channels at levels 0 (stride 1) to 4 (stride 16).

    Shape:
        five encoder maps ``B×encoder_channels[l]×H/2^(l+1)×W/2^(l+1)`` → ``SemanticOutput``.
    """

    def __init__(self, encoder_channels: Sequence[int], num_classes: int = 10,
                 channels: Sequence[int] = DECODER_CHANNELS):
        super().__init__()
        self.encoder_channels = _check_channels("encoder_channels", encoder_channels, 5)
        self.channels = _check_channels("channels", channels, 5)
        widths = _decoder_widths(self.encoder_channels, self.channels)
        self.reduce = nn.ModuleList(ConvBlock(r, c) for r, _, c in widths)  # index = level
        self.fuse = nn.ModuleList(ConvBlock(f, c) for _, f, c in widths)
        self.classifier = nn.Conv2d(self.channels[0], num_classes, 3, padding=1)

    def forward(self, features: Sequence[torch.Tensor]) -> SemanticOutput:
        _check_features(features, self.encoder_channels)
        levels: list[torch.Tensor] = [features[0]] * 5  # placeholders, filled from level 4 down
        x = features[4]
        for level in range(4, -1, -1):
            x = upsample(self.reduce[level](x))  # B×c_l×H/2^l×W/2^l
            if level > 0:
                x = torch.cat([x, features[level - 1]], dim=1)  # skip connection, same stride
            x = self.fuse[level](x)
            levels[level] = x
        return SemanticOutput(self.classifier(x), levels)


class DistanceDecoder(nn.Module):
    """Monodepth2-style decoder to sigmoid outputs at ``num_scales`` scales, optionally semantically guided.

    SynDistNet predicts at a single scale (``num_scales=1``, the default); the FisheyeDistanceNet baseline
    (like monodepth2) at four.

    Guided (``guidance_channels`` given), the fusing convolution of level ``l`` is a 3×3
    ``PixelAdaptiveConv2d`` whose guide is the semantic decoder's level-``l`` features ``F^(l)``
    (``B×guidance_channels[l]×H/2^l×W/2^l``); unguided, it is a plain 3×3 convolution, which is what the
    guided decoder computes for a constant guide. Guided or not, the ladder runs in the channels-last memory
    format, in which the PAC layers compute (appendix E); the one-channel outputs are contiguous either way.

    Args:
        encoder_channels: channels of the encoder's five levels.
        channels: ``c_0 … c_4``, the decoder's channels at levels 0 to 4.
        guidance_channels: channels of the five guidance maps (``SemanticDecoder.channels``), or ``None``
            for the unguided decoder.
        num_scales: number of outputs, scales ``s = 0 … num_scales − 1`` at strides ``2^s`` (1 to 5); 1 for
            SynDistNet, 4 for FisheyeDistanceNet.
        init_sigma: initial PAC bandwidth of every level, in units of ``√D_l`` (the root of the guide's
            channel count): ``σ_l = init_sigma · √D_l``, so that ``‖F_ij − F_ab‖² / σ_l²`` is the *mean*
            squared difference per channel over ``init_sigma²``, whatever the level's width.

    Shape:
        five encoder maps (and five guidance maps) → list of ``num_scales`` maps ``B×1×H/2^s×W/2^s`` in (0, 1),
        finest first.
    """

    def __init__(self, encoder_channels: Sequence[int], channels: Sequence[int] = DECODER_CHANNELS,
                 guidance_channels: Sequence[int] | None = None, num_scales: int = 1, init_sigma: float = 1.0):
        super().__init__()
        if not 1 <= num_scales <= 5:
            raise ValueError(f"num_scales: expected 1 to 5, got {num_scales}")
        self.encoder_channels = _check_channels("encoder_channels", encoder_channels, 5)
        self.channels = _check_channels("channels", channels, 5)
        self.guidance_channels = (
            None if guidance_channels is None else _check_channels("guidance_channels", guidance_channels, 5)
        )
        self.num_scales = num_scales
        widths = _decoder_widths(self.encoder_channels, self.channels)
        self.reduce = nn.ModuleList(ConvBlock(r, c) for r, _, c in widths)
        if self.guidance_channels is None:
            self.fuse = nn.ModuleList(ConvBlock(f, c) for _, f, c in widths)
        else:
            self.fuse = nn.ModuleList(
                GuidedConvBlock(f, c, init_sigma * d**0.5) for (_, f, c), d in zip(widths, self.guidance_channels)
            )
        self.heads = nn.ModuleList(nn.Conv2d(self.channels[s], 1, 3, padding=1) for s in range(num_scales))

    @property
    def guided(self) -> bool:
        return self.guidance_channels is not None

    def forward(self, features: Sequence[torch.Tensor],
                guidance: Sequence[torch.Tensor] | None = None) -> list[torch.Tensor]:
        _check_features(features, self.encoder_channels)
        if self.guided != (guidance is not None):
            raise ValueError(f"guidance: expected {'5 maps' if self.guided else 'None'} for this decoder, "
                             f"got {'None' if guidance is None else f'{len(guidance)} maps'}")
        if guidance is not None:
            if len(guidance) != 5:
                raise ValueError(f"guidance: expected 5 maps, got {len(guidance)}")
            B, _, h, w = features[4].shape
            for level, (guide, d) in enumerate(zip(guidance, self.guidance_channels)):
                scale = 2 ** (5 - level)  # level l is at stride 2^l, the coarsest encoder map at 32
                check_shape(f"guidance[{level}]", guide, f"B×{d}×{h * scale}×{w * scale}", {"B": B})
        outputs: list[torch.Tensor] = []
        last = torch.channels_last  # the ladder runs channels last, as the PAC layers compute (appendix E)
        x = features[4].contiguous(memory_format=last)
        for level in range(4, -1, -1):
            x = upsample(self.reduce[level](x))
            if level > 0:
                x = torch.cat([x, features[level - 1].contiguous(memory_format=last)], dim=1)
            x = self.fuse[level](x) if guidance is None else self.fuse[level](x, guidance[level])
            if level < self.num_scales:
                outputs.append(torch.sigmoid(self.heads[level](x)))
        return outputs[::-1]  # finest (scale 0) first


def range_from_sigmoid(sigmoid: torch.Tensor, range_kind: str = "distance", min_range: float = 0.1,
                       max_range: float = 100.0) -> torch.Tensor:
    """Metres from the distance decoder's sigmoid output ``σ ∈ (0, 1)`` (SynDistNet, implementation details).

    - ``"distance"`` (fisheye): ``D = a·σ + b`` with ``b = min_range``, ``a = max_range − min_range``;
    - ``"depth"`` (pinhole): ``D = 1 / (a·σ + b)`` with ``b = 1/max_range``, ``a = 1/min_range − 1/max_range``.

    Either way ``D`` lies in ``[min_range, max_range]`` (0.1 to 100 m in the paper) and grows with ``σ`` for
    distance, shrinks with it for depth (``σ`` is then a scaled disparity).

    Args:
        sigmoid: tensor of any shape with values in [0, 1].
        range_kind: ``"distance"`` or ``"depth"`` (a camera's ``range_kind``).
        min_range: ``D_min > 0``, metres.
        max_range: ``D_max > D_min``, metres.

    Returns:
        ``D``, same shape, metres.
    """
    if range_kind not in RANGE_KINDS:
        raise ValueError(f"range_kind: expected one of {RANGE_KINDS}, got {range_kind!r}")
    if not 0 < min_range < max_range:
        raise ValueError(f"min_range, max_range: expected 0 < min_range < max_range, got {min_range}, {max_range}")
    if range_kind == "distance":
        return (max_range - min_range) * sigmoid + min_range
    return 1.0 / ((1.0 / min_range - 1.0 / max_range) * sigmoid + 1.0 / max_range)

# %% [markdown]
# ### Check: shapes at every scale, and the range of the conversion
#
# On an encoder's five levels for a 64×128 input (random features: we check the plumbing, not the
# learning), the semantic decoder must give 10 logits at 64×128 and guidance at strides 1 to 16, the
# distance decoder one sigmoid map at the input resolution (SynDistNet's setting) or, asked for four (the
# FisheyeDistanceNet baseline's), four at strides 1 to 8; the guided decoder with a constant guide must
# equal the unguided one with the same weights; and the conversion must land in $[0.1, 100]$ m at the
# ends of the sigmoid, linearly for distance and through the disparity for depth.

# %%
from syndist.models.decoders import DistanceDecoder, SemanticDecoder, range_from_sigmoid

torch.manual_seed(0)
encoder_channels = [64, 64, 128, 256, 512]  # ResNet-18's
features = [torch.randn(2, c, 32 // 2**l, 64 // 2**l) for l, c in enumerate(encoder_channels)]
semantic_decoder = SemanticDecoder(encoder_channels)
guided_decoder = DistanceDecoder(encoder_channels, guidance_channels=semantic_decoder.channels)
semantic = semantic_decoder(features)
sigmoids = guided_decoder(features, semantic.features)
check(semantic.logits.shape == (2, 10, 64, 128), "semantic logits: 2×10×64×128")
check([tuple(f.shape[-2:]) for f in semantic.features] == [(64 // 2**l, 128 // 2**l) for l in range(5)],
      "guidance at strides 1, 2, 4, 8, 16")
check([tuple(s.shape) for s in sigmoids] == [(2, 1, 64, 128)], "one distance sigmoid, at the input resolution")
check(all(((s > 0) & (s < 1)).all() for s in sigmoids), "sigmoids inside (0, 1)")
four_scales = DistanceDecoder(encoder_channels, num_scales=4)(features)
check([tuple(s.shape) for s in four_scales] == [(2, 1, 64 // 2**s, 128 // 2**s) for s in range(4)],
      "num_scales=4 (FisheyeDistanceNet): strides 1, 2, 4, 8")

unguided_decoder = DistanceDecoder(encoder_channels)  # plain convolutions, same layout
loaded = unguided_decoder.load_state_dict(guided_decoder.state_dict(), strict=False)  # all but the σ's
check(not loaded.missing_keys and all(key.endswith("log_sigma") for key in loaded.unexpected_keys),
      "the unguided decoder has the guided one's weights but the σ's")
constant = [torch.ones(2, d, 64 // 2**l, 128 // 2**l) for l, d in enumerate(semantic_decoder.channels)]
with torch.no_grad():
    for g, u in zip(guided_decoder(features, constant), unguided_decoder(features)):
        compare("guided decoder with a constant guide against the unguided one", g, u, atol=1e-5, rtol=1e-5)

ends = torch.tensor([0.0, 0.5, 1.0])
compare("distance at σ = 0, ½, 1", range_from_sigmoid(ends, "distance"), torch.tensor([0.1, 50.05, 100.0]),
        atol=1e-6, rtol=1e-6)
compare("depth at σ = 0, ½, 1", range_from_sigmoid(ends, "depth"), torch.tensor([100.0, 1 / (0.01 + 9.99 / 2), 0.1]),
        atol=1e-6, rtol=1e-6)

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(6.5, 3.2))
s_axis = torch.linspace(0, 1, 201)
ax.plot(s_axis, range_from_sigmoid(s_axis, "distance"), label="fisheye distance  D = aσ + b")
ax.plot(s_axis, range_from_sigmoid(s_axis, "depth"), label="pinhole depth  D = 1 / (aσ + b)")
ax.set_yscale("log")
ax.set_xlabel("sigmoid output σ")
ax.set_ylabel("metres (log scale)")
ax.axhline(0.1, color="0.7", lw=0.8)
ax.axhline(100, color="0.7", lw=0.8)
ax.legend()
ax.set_title("From the distance decoder's sigmoid to metres, D ∈ [0.1, 100]")
plt.show()

# %% [markdown]
# ## SynDistNet assembled
#
# One encoder, the semantic decoder, the distance decoder guided by it. A frozen configuration names every
# switch of the paper's ablations:
#
# | paper's row | `use_attention` | `use_semantic_head` | `use_semantic_guidance` | `use_distance_head` | `num_scales` |
# | --- | --- | --- | --- | --- | --- |
# | FisheyeDistanceNet (Table 2, first row) | ✗ | ✗ | ✗ | ✓ | 4 |
# | distance-only baseline (Table 2 "RL", Table 1) | ✗ | ✗ | ✗ | ✓ | 1 |
# | RL + Mask (Table 2: the mask needs predicted semantics) | ✗ | ✓ | ✗ | ✓ | 1 |
# | RL + Self-Attn + Mask = the MTL baseline (Tables 1 and 2) | ✓ | ✓ | ✗ | ✓ | 1 |
# | RL + Self-Attn + SEM (± Mask) = SynDistNet (Tables 1 and 2) | ✓ | ✓ | ✓ | ✓ | 1 |
# | segmentation-only baseline (Table 1) | ✓ | ✓ | ✗ | ✗ | — |
#
# "RL" (the robust loss) and "Mask" (dynamic-object masking) are switches of the losses (chapters 04 and
# 07), not of the network. (Table 1 is the paper's multi-task ablation, Table 2 its ablative analysis, in the
# order of the paper's source.) The mapping of Table 1's baselines to Table 2's rows comes from their numbers:
# the distance-only baseline's RMSE, 2.316, is Table 2's "RL" row, and the MTL baseline's, 2.128, is its
# "RL + Self-Attn + Mask" row. The paper does not say whether the segmentation-only baseline has
# attention; we give it the MTL baseline's encoder, so that the comparison isolates the sharing.
# `ablation_configs()` returns these rows by name.
#
# The network returns a dictionary:
#
# - `"distance"`: `B×1×H×W` metres: distance along the ray for `range_kind="distance"` (fisheye), depth
#   for `range_kind="depth"` (pinhole);
# - `"distance_scales"`: the `num_scales` outputs (one for SynDistNet), each upsampled to `H×W` before
#   conversion to metres (so that with several scales every scale's photometric loss is computed at the
#   input resolution, monodepth2's remedy against texture copying); entry 0 is `"distance"`;
# - `"sigmoid_scales"`: the raw sigmoids at their own resolutions, `B×1×H/2^s×W/2^s` (for the smoothness
#   term);
# - `"semantic"`: `B×10×H×W` logits;
# - `"guidance"`, only when asked for (`net(image, return_guidance=True)`): the semantic decoder's five
#   feature maps, for figures.
#
# A network without a distance head has no distance entries, one without a semantic head no `"semantic"`.
# Upsampling is bilinear with `align_corners=False`: the half-pixel convention under which a stride-$2^s$
# map's pixel covers $2^s \times 2^s$ input pixels, which is how the decoder's maps relate to the input.

# %%
#| export models.syndistnet
"""SynDistNet (Ravi Kumar et al., WACV 2021), assembled (chapter 06): a ResNet encoder with optional local
self-attention, a semantic decoder, and a distance decoder guided by the semantic features through
pixel-adaptive convolutions; configured by ``SynDistNetConfig``, with a switch for every ablation row.
"""

import warnings
from dataclasses import dataclass, field, replace
from typing import ClassVar

import torch
import torch.nn as nn
import torch.nn.functional as F

from syndist.models.decoders import DECODER_CHANNELS, RANGE_KINDS, DistanceDecoder, SemanticDecoder, range_from_sigmoid
from syndist.models.resnet import ResNetEncoder
from syndist.validation import check_shape, format_shape


@dataclass(frozen=True)
class SynDistNetConfig:
    """The network's configuration; every field is a switch of the paper's ablations or a size.

    ``encoder_depth`` was called ``depth``: configuration files and checkpoints that say ``model.depth``
    are read with a ``DeprecationWarning`` (``RENAMED_FIELDS``), and ``config.depth`` still answers.
    """

    RENAMED_FIELDS: ClassVar[dict[str, str]] = {"depth": "encoder_depth"}
    """Old field names that a configuration file or checkpoint may still use, ``{old: new}``."""

    encoder_depth: int = field(default=18, metadata={"help": "ResNet encoder depth, 18 or 50"})
    use_attention: bool = field(default=True, metadata={
        "help": "local self-attention in the encoder (chapter 05's default placement: stages 3 and 4)"})
    use_distance_head: bool = field(default=True, metadata={"help": "predict distance (or depth)"})
    use_semantic_head: bool = field(default=True, metadata={"help": "predict semantic segmentation"})
    use_semantic_guidance: bool = field(default=True, metadata={
        "help": "guide the distance decoder by the semantic features through pixel-adaptive convolutions "
                "(needs both heads)"})
    guidance_gradients: bool = field(default=True, metadata={
        "help": "let the distance loss's gradients flow through the guide into the semantic decoder and the "
                "encoder (False: the guide is detached)"})
    num_classes: int = field(default=10, metadata={"help": "semantic classes (WoodScape's ten)"})
    range_kind: str = field(default="distance", metadata={
        "help": "'distance' (fisheye, D = a·σ + b) or 'depth' (pinhole, D = 1/(a·σ + b))"})
    min_range: float = field(default=0.1, metadata={"help": "smallest predictable range, metres"})
    max_range: float = field(default=100.0, metadata={"help": "largest predictable range, metres"})
    num_scales: int = field(default=1, metadata={
        "help": "distance outputs at strides 1, 2, …, 2^(num_scales−1): 1 for SynDistNet (single-scale "
                "prediction, the paper's implementation details), 4 for the FisheyeDistanceNet baseline"})
    in_frames: int = field(default=1, metadata={"help": "RGB frames stacked at the input"})
    pretrained: str | None = field(default=None, metadata={
        "help": "path of a torchvision ImageNet ResNet state_dict for the encoder"})
    decoder_channels: tuple[int, ...] = field(default=DECODER_CHANNELS, metadata={
        "help": "channels of decoder levels 0 (stride 1) to 4 (stride 16), both decoders"})
    init_sigma: float = field(default=1.0, metadata={
        "help": "initial PAC bandwidth, in units of the root of the guide's channel count"})

    @property
    def depth(self) -> int:
        """The old name of :attr:`encoder_depth`, answered for one release with a ``DeprecationWarning``."""
        warnings.warn("SynDistNetConfig.depth is now SynDistNetConfig.encoder_depth; the old name is kept for one "
                      "release", DeprecationWarning, stacklevel=2)
        return self.encoder_depth

    def __post_init__(self):
        if self.encoder_depth not in (18, 50):
            raise ValueError(f"encoder_depth: expected 18 or 50, got {self.encoder_depth}")
        if not (self.use_distance_head or self.use_semantic_head):
            raise ValueError("use_distance_head, use_semantic_head: expected at least one head, got neither")
        if self.use_semantic_guidance and not (self.use_distance_head and self.use_semantic_head):
            raise ValueError("use_semantic_guidance: expected both heads (the semantic decoder guides the "
                             f"distance decoder), got use_distance_head={self.use_distance_head}, "
                             f"use_semantic_head={self.use_semantic_head}")
        if self.range_kind not in RANGE_KINDS:
            raise ValueError(f"range_kind: expected one of {RANGE_KINDS}, got {self.range_kind!r}")
        if not 0 < self.min_range < self.max_range:
            raise ValueError(f"min_range, max_range: expected 0 < min_range < max_range, "
                             f"got {self.min_range}, {self.max_range}")
        if not 1 <= self.num_scales <= 5:
            raise ValueError(f"num_scales: expected 1 to 5, got {self.num_scales}")


def ablation_configs(**overrides) -> dict[str, SynDistNetConfig]:
    """The network of each row of the paper's ablations (Tables 1 and 2), by name; ``overrides`` (e.g.
    ``encoder_depth=50``, ``range_kind="depth"``) apply to all of them.

    ``fisheyedistancenet`` (Table 2's first row: FisheyeDistanceNet's network, the distance-only network
    predicting at four scales; its deformable convolutions are not reproduced, and its L1 loss is a switch of
    the losses), ``distance_only`` (Table 2 "RL", Table 1 distance-only baseline), ``distance_with_semantic_head``
    (Table 2 "RL + Mask": the dynamic mask needs predicted semantics), ``mtl_baseline`` (Table 2
    "RL + Self-Attn + Mask", Table 1 MTL baseline), ``syndistnet`` (Table 2 "… + SEM", Table 1 SynDistNet),
    ``segmentation_only`` (Table 1). All but ``fisheyedistancenet`` predict at one scale.
    """
    distance_only = dict(use_attention=False, use_semantic_head=False, use_semantic_guidance=False)
    rows = {
        "fisheyedistancenet": dict(distance_only, num_scales=4),
        "distance_only": distance_only,
        "distance_with_semantic_head": dict(use_attention=False, use_semantic_guidance=False),
        "mtl_baseline": dict(use_semantic_guidance=False),
        "syndistnet": dict(),
        "segmentation_only": dict(use_distance_head=False, use_semantic_guidance=False),
    }
    return {name: replace(SynDistNetConfig(), **{**row, **overrides}) for name, row in rows.items()}


class SynDistNet(nn.Module):
    """SynDistNet: shared ResNet encoder, semantic decoder, and a distance decoder guided by it.

    Args:
        config: the ``SynDistNetConfig`` (default: the full network with a ResNet-18).

    Attributes:
        config: the configuration (frozen).
        encoder: ``ResNetEncoder``.
        semantic_decoder: ``SemanticDecoder`` or ``None``.
        distance_decoder: ``DistanceDecoder`` (guided or not) or ``None``.

    Shape:
        input ``B×3k×H×W`` images in [0, 1] (``k = in_frames``), ``H`` and ``W`` divisible by 32. Output, a
        dict: ``"distance"`` ``B×1×H×W`` metres (distance, or depth for ``range_kind="depth"``);
        ``"distance_scales"`` ``num_scales`` maps ``B×1×H×W`` metres, scale ``s`` upsampled from stride
        ``2^s`` (entry 0 is ``"distance"``); ``"sigmoid_scales"`` the sigmoids ``B×1×H/2^s×W/2^s``;
        ``"semantic"`` ``B×num_classes×H×W`` logits; with ``return_guidance=True`` also ``"guidance"``. Heads
        that are switched off have no entries.
    """

    def __init__(self, config: SynDistNetConfig | None = None):
        super().__init__()
        self.config = config = config or SynDistNetConfig()
        self.encoder = ResNetEncoder(config.encoder_depth, in_frames=config.in_frames, attention=config.use_attention,
                                     pretrained=config.pretrained)
        channels = self.encoder.channels
        self.semantic_decoder = (
            SemanticDecoder(channels, config.num_classes, config.decoder_channels)
            if config.use_semantic_head else None
        )
        self.distance_decoder = (
            DistanceDecoder(channels, config.decoder_channels,
                            guidance_channels=config.decoder_channels if config.use_semantic_guidance else None,
                            num_scales=config.num_scales, init_sigma=config.init_sigma)
            if config.use_distance_head else None
        )

    def forward(self, image: torch.Tensor,
                return_guidance: bool = False) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """Run the encoder and both decoders once; ``return_guidance`` adds ``"guidance"``, the semantic
        decoder's five feature maps ``B×c_l×H/2^l×W/2^l`` (for figures and analysis)."""
        config = self.config
        check_shape("image", image, f"B×{3 * config.in_frames}×H×W")
        H, W = image.shape[-2:]
        if H % 32 or W % 32:
            raise ValueError(f"image: expected B×{3 * config.in_frames}×H×W with H and W divisible by 32, "
                             f"got {format_shape(image.shape)}")
        features = self.encoder(image)
        out: dict[str, torch.Tensor | list[torch.Tensor]] = {}
        guidance = None
        if self.semantic_decoder is not None:
            semantic = self.semantic_decoder(features)
            out["semantic"] = semantic.logits
            if return_guidance:
                out["guidance"] = semantic.features
            if config.use_semantic_guidance:
                guidance = semantic.features if config.guidance_gradients else [f.detach() for f in semantic.features]
        if self.distance_decoder is not None:
            sigmoids = self.distance_decoder(features, guidance)
            full = [s if s.shape[-2:] == (H, W) else
                    F.interpolate(s, size=(H, W), mode="bilinear", align_corners=False) for s in sigmoids]
            distances = [range_from_sigmoid(s, config.range_kind, config.min_range, config.max_range) for s in full]
            out["distance"] = distances[0]
            out["distance_scales"] = distances
            out["sigmoid_scales"] = sigmoids
        return out

# %% [markdown]
# ### Check: every ablation row, both range kinds, and where the gradients go
#
# Each configuration on one small image (64×64: small sizes divisible by 32 keep this quick): the
# entries it must have and no others, their shapes, distances inside $[0.1, 100]$ m. (The tests run every
# combination of the switches, both range kinds, and the paper's input sizes.) Then the one thing
# that distinguishes one-stage training: with `guidance_gradients=True` the distance output depends on the
# semantic decoder's weights through the guide, so a distance loss trains the semantic decoder too; with
# `False` it does not.

# %%
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig, ablation_configs

torch.manual_seed(0)
image = torch.rand(1, 3, 64, 64)
for name, config in ablation_configs().items():
    net = SynDistNet(config).eval()
    with torch.no_grad():
        out = net(image)
    expected = ({"semantic"} if config.use_semantic_head else set()) | (
        {"distance", "distance_scales", "sigmoid_scales"} if config.use_distance_head else set())
    parameters = sum(p.numel() for p in net.parameters()) / 1e6
    check(set(out) == expected, f"{name} ({parameters:.2f} M parameters): outputs {', '.join(sorted(out))}")
    if config.use_semantic_head:
        check(out["semantic"].shape == (1, 10, 64, 64), "  logits 1×10×64×64")
    if config.use_distance_head:
        scales = config.num_scales  # 4 for the FisheyeDistanceNet row, 1 for the others
        check(out["distance"].shape == (1, 1, 64, 64) and len(out["distance_scales"]) == scales
              and all(d.shape == (1, 1, 64, 64) and d.min() >= 0.1 and d.max() <= 100 for d in out["distance_scales"])
              and [s.shape[-1] for s in out["sigmoid_scales"]] == [64, 32, 16, 8][:scales],
              f"  {scales} distance scale{'s' if scales > 1 else ''}, 1×1×64×64 each, inside [0.1, 100] m")

for gradients in (True, False):
    net = SynDistNet(SynDistNetConfig(use_attention=False, guidance_gradients=gradients))  # attention: ch. 05
    net(image)["distance"].mean().backward()
    semantic_gradient = sum(float(p.grad.abs().sum()) if p.grad is not None else 0.0
                            for p in net.semantic_decoder.fuse.parameters())
    sigma_gradient = sum(m.log_sigma.grad.abs() for m in net.distance_decoder.modules() if hasattr(m, "log_sigma"))
    print(f"guidance_gradients={gradients}: |∂D/∂(semantic decoder)| = {semantic_gradient:.2e}, "
          f"|∂D/∂log σ| = {sigma_gradient:.2e}")
    check((semantic_gradient > 0) == gradients and sigma_gradient > 0,
          f"guidance_gradients={gradients}: the semantic decoder {'gets' if gradients else 'gets no'} gradient "
          "through the guide; the σ's get gradient")

# %% [markdown]
# ### What the guidance costs
#
# `python bench/network.py` times SynDistNet-R18 at 512×256 (batch 1, CPU, forward and forward + backward,
# quiet and beside a competing job) against a plain ResNet-18 encoder-decoder of the same widths (the
# `distance_only` row), with the steps in between: the plain network with both decoders (no attention, no
# guidance), the MTL baseline (attention, two decoders, no guidance) and SynDistNet without attention. Its
# ratios tell what each part costs: the second decoder, the pixel-adaptive layers and the attention.
# (Attention replaces 3×3 convolutions in stages 3 and 4, which is why the networks with it have fewer
# parameters.) `python bench/network.py --parts` times the encoder and the decoders alone and prints each
# one's share of SynDistNet-R18's forward + backward: the semantic decoder costs about what the distance
# decoder of the plain network costs, so a network with both decoders is well over the plain one before
# any attention or guidance is added. On a 2-core AMD EPYC CPU (torch 2.13), one run of
# `python bench/network.py --threads 1,2 --load quiet --repeats 9` gave, forward + backward, against the
# plain network:
#
# | network | 1 thread | 2 threads |
# | --- | --- | --- |
# | plain R18, both decoders | 1.46× | 1.40× |
# | MTL baseline (attention, both decoders) | 1.57× | 1.60× |
# | SynDistNet without attention | 1.84× | 2.02× |
# | SynDistNet-R18 | 1.94× | 2.18× |
#
# In that run SynDistNet-R18 took 1.33× the plain network with both decoders on one thread and 1.55× on
# two (the forward pass alone: 1.34× and 1.56×); the two columns are separate measurements, so compare the
# ratios within a column. The distance decoder alone, with guidance against without (`python bench/pac.py`,
# one run on the same CPU), took 1.9× on one thread and 2.5× on two: its pixel-adaptive layers turn every
# matrix product into a 1×1 convolution and share bands of rows among the threads
# ({doc}`appendix E <e_fast_layers>`, which also says, level by level, what separates them from a
# convolution still), and those bands gain less from the second core than `nn.Conv2d` does.
# `python bench/inference.py` gives the forward-only latency, eager and compiled.

# %% [markdown]
# ## The two decoders on a synthetic image
#
# An untrained SynDistNet-R18 at the paper's fisheye resolution on a frame of chapter 02's synthetic
# street, rendered through WoodScape's front camera cropped to 1024×512 and downscaled to 512×256, as the
# paper prepares its input (implementation details). Untrained, the semantic logits are noise and the distance hovers around
# the middle of its range ($D \approx 50$ m at $\sigma \approx \tfrac12$). The PAC layers start as
# near-convolutions: with $\sigma_l = \sqrt{D_l}$ the untrained guidance features are too alike for $K$ to drop
# much below 1 anywhere (the last panel, checked below), so the distance decoder is not disturbed by a guide
# that does not mean anything yet. What the guide is trained towards is in the sixth panel: with the frame's
# labels, one-hot, as the guide, the mean of $K$ over each pixel's 3×3 window is dark exactly along the class
# edges, where a trained PAC refuses to average distance features.

# %%
#| hide
def principal_colours(features: torch.Tensor) -> torch.Tensor:
    """The first three principal components of ``1×C×H×W`` features as an H×W×3 image in [0, 1]."""
    C, H, W = features.shape[1:]
    flat = features[0].reshape(C, -1).T  # HW×C
    flat = flat - flat.mean(0)
    _, _, basis = torch.linalg.svd(flat, full_matrices=False)
    projected = flat @ basis[:3].T  # HW×3
    low, high = projected.quantile(0.01, dim=0), projected.quantile(0.99, dim=0)
    return ((projected - low) / (high - low)).clamp(0, 1).reshape(H, W, 3)


# %%
from syndist.scenes import sample_pair
from syndist.woodscape import woodscape_camera

camera = woodscape_camera("FV").crop(128, 110, 1024, 512).resize(512, 256)  # the paper's crop and scale
frame = sample_pair(camera, seed=0, supersample=1)
torch.manual_seed(0)
net = SynDistNet(SynDistNetConfig()).eval()
with torch.no_grad():
    outputs = net(frame.image, return_guidance=True)
    finest_pac = net.distance_decoder.fuse[0].conv
    untrained_kernel = adaptive_kernel(outputs["guidance"][0], finest_pac.sigma, 3).mean(dim=(1, 2))[0]  # H×W
    one_hot = F.one_hot(frame.semantic[0], 10).permute(2, 0, 1).unsqueeze(0).float()
    ideal_kernel = adaptive_kernel(one_hot, 0.5, 3).mean(dim=(1, 2))[0]

distance = outputs["distance"][0, 0]
check(outputs["semantic"].shape == (1, 10, 256, 512) and distance.shape == (256, 512), "logits and distance at 512×256")
check(distance.min() >= 0.1 and distance.max() <= 100, "distance inside [0.1, 100] m")
inner = (slice(1, -1), slice(1, -1))  # border pixels have neighbours outside the image (K = 0 there)
check(untrained_kernel[inner].min() > 0.9, f"untrained finest PAC layer: mean K over the window in "
      f"[{untrained_kernel[inner].min():.4f}, 1], almost a convolution")
labels = frame.semantic[:1, None].float()
class_edge = (F.max_pool2d(labels, 3, 1, 1) != -F.max_pool2d(-labels, 3, 1, 1))[0, 0]  # a 3×3 window holds 2 classes
check(torch.all(ideal_kernel[inner][~class_edge[inner]] == 1) and ideal_kernel[inner][class_edge[inner]].max() < 0.95,
      "labels as guide: K = 1 inside the classes, below 0.95 on every class edge")

fig, axes = plt.subplots(2, 4, figsize=(16, 4.4))
label_style = dict(cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
true_distance = torch.where(frame.range_map[0, 0] > 0, frame.range_map[0, 0], float("nan"))
panels = [
    (frame.image[0].permute(1, 2, 0), "synthetic frame (chapter 02), 512×256", {}),
    (frame.semantic[0], "its labels (not seen by the network)", label_style),
    (outputs["semantic"][0].argmax(0), "semantic decoder, untrained: argmax", label_style),
    (principal_colours(outputs["guidance"][0]), "guidance F⁽⁰⁾, untrained: 3 principal comp.", {}),
    (true_distance, "true distance (metres)", dict(cmap="viridis", vmin=0, vmax=60)),
    (ideal_kernel, "mean K, labels as guide (σ = 0.5)", dict(cmap="magma", vmin=0, vmax=1)),
    (distance, "distance decoder, untrained (metres)", dict(cmap="viridis")),
    (untrained_kernel[inner], f"mean K, untrained guide (σ = {finest_pac.sigma.item():.0f})", dict(cmap="magma")),
]
for ax, (picture, title, style) in zip(axes.flat, panels):
    shown = ax.imshow(picture, **style)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    colour_bar = fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.02)  # on every panel: all the same size
    colour_bar.ax.set_visible("metres" in title or title.startswith("mean K"))
fig.suptitle("SynDistNet-R18, one forward pass for both decoders (untrained)")
plt.show()

# %% [markdown]
# ## Summary
#
# - A **pixel-adaptive convolution** multiplies each tap of a convolution by a Gaussian kernel of the guidance
#   features, $K = \exp(-\lVert F_{ij} - F_{ab}\rVert^2 / 2\sigma^2)$: across a semantic edge the taps switch
#   off; with a constant guide it is the convolution.
# - The obvious implementation unfolds input and guide, $k^2$ copies of each. The fast one applies $K$
#   after the weights, makes every matrix product a 1×1 convolution on channels-last bands of rows, and has
#   a hand-derived backward pass that recomputes the kernels from one squared feature distance per pixel
#   and pair of offsets: same values and gradients (checked against the unfold version here, by `gradcheck`
#   in {doc}`appendix E <e_fast_layers>`), and none of unfold's $k^2$ copies of the input.
# - `SemanticDecoder` and `DistanceDecoder` are monodepth2-style ladders; the distance decoder's fusing
#   convolutions are PAC layers guided by the semantic decoder's features at the same scale, both decoders
#   in one forward pass (one-stage training). The sigmoid becomes metres by $D = a\sigma + b$ (fisheye
#   distance) or $D = 1/(a\sigma + b)$ (pinhole depth), $D \in [0.1, 100]$.
# - `SynDistNet(SynDistNetConfig(...))` has a switch for each row of the paper's ablations
#   (`ablation_configs()`), returns distance at one scale (four for the FisheyeDistanceNet row, as the paper
#   predicts at a single scale where FisheyeDistanceNet used four) and the logits, and takes any size divisible
#   by 32.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021. Sec. 4.2 (semantically-guided decoder, Eqs. 11 and 12), Sec. 8 (implementation
#   details: sigmoid to distance, input crop and size), Fig. 4 (architecture), Tables 1 (multi-task
#   ablation) and 2 (ablative analysis).
# - H. Su, V. Jampani, D. Sun, O. Gallo, E. Learned-Miller, J. Kautz. *Pixel-Adaptive Convolutional Neural
#   Networks.* CVPR 2019.
# - V. Guizilini, R. Hou, J. Li, R. Ambrus, A. Gaidon. *Semantically-Guided Representation Learning for
#   Self-Supervised Monocular Depth.* ICLR 2020.
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth
#   Estimation* (monodepth2). ICCV 2019.
# - V. Ravi Kumar et al. *FisheyeDistanceNet: Self-Supervised Scale-Aware Distance Estimation using Monocular
#   Fisheye Camera for Autonomous Driving.* ICRA 2020.
#
# ## Exercise
#
# `exercises/06_semantic_guidance.py`: write the PAC kernel at one offset and the offset-by-offset PAC
# forward pass yourself, and find the bandwidth at which a one-hot semantic guide lets 1 % through a class
# edge.
