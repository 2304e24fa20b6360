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
# # G · The objective's machinery
#
# [Chapter 04](04_photometric_losses) builds SynDistNet's self-supervised objective idea by idea: SSIM,
# Barron's adaptive robust loss, the per-pixel minimum over the source frames, auto-masking, clipping,
# smoothness, consistency and the metric scale from speed × time. What turns those ideas into a module a
# training loop can call lives here, in the same module `syndist.losses`: the validation helpers and the
# Gaussian SSIM window, the frozen configuration `LossConfig`, the module `PhotometricLoss` that chains the
# stages and the containers it returns, what the choice of robust term costs, several scales (the
# FisheyeDistanceNet baseline's setting), the consistency term's two directions, and PackNet-SfM's velocity
# loss with the switch between the ways of recovering scale. The numerics of $\rho$ and $\log Z(\alpha)$, and
# the module `AdaptiveRobustLoss`, are in [appendix D](d_log_partition).
#
# Sections: 1 validation and the Gaussian window · 2 the configuration · 3 the photometric module and what it
# returns · 4 what the robust term costs · 5 several scales · 6 the consistency term, both ways · 7 the
# velocity loss and the scale switch.

# %%
#| hide
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import kornia
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from torch import nn

from syndist.geometry import invert_pose
from syndist.grading import check, compare
from syndist.losses import (  # chapter 04
    _one_way_consistency,
    automask,
    clip_loss,
    dssim,
    minimum_reprojection,
    rescale_translation,
    smoothness_loss,
)
from syndist.robust_loss import PARTITION_ALPHA_MAX, AdaptiveRobustLoss, general_loss  # appendix D
from syndist.validation import check_finite, check_floating, check_positive, check_shape, check_size, check_tensor

torch.manual_seed(0)

# %% [markdown]
# ## 1 · Validation and the Gaussian window
#
# Every public function of the module validates its inputs at the boundary with `syndist.validation`'s
# helpers, so that a wrong argument is named with what was expected against what came. One check the
# general helpers lack is a bool mask: a float 0/1 map passed as a mask is refused with its name rather than
# failing deep inside `torch.where`. The other helpers hold the checks that would otherwise fill the first
# lines of chapter 04's `ssim`, `minimum_reprojection` and `automask`, in the order those functions make
# them. SSIM's optional Gaussian window ($\sigma = 1.5$, Wang et al.'s choice and kornia's), for comparison
# with `kornia.metrics.ssim`, is a normalised 1-D kernel applied along rows, then columns.

# %%
#| default_exp losses
#| export
def _check_mask(name: str, mask) -> torch.Tensor:
    """Require a bool tensor: ``"valid[0]: expected a bool tensor, got torch.float32"`` (syndist.validation style)."""
    check_tensor(name, mask)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name}: expected a bool tensor, got {mask.dtype}")
    return mask


def _check_ssim_arguments(x: torch.Tensor, y: torch.Tensor, window: str, window_size: int) -> int:
    """``ssim``'s arguments: finite floating ``B×C×H×W`` images of one shape, a known window, an odd size (returned)."""
    sizes = check_shape("x", x, "B×C×H×W")
    check_shape("y", y, "B×C×H×W", sizes)
    check_floating("x", x)
    check_floating("y", y)
    check_finite("x", x)
    check_finite("y", y)
    if window not in ("box", "gaussian"):
        raise ValueError(f"window: expected 'box' or 'gaussian', got {window!r}")
    window_size = check_size("window_size", window_size)
    if window_size % 2 == 0:
        raise ValueError(f"window_size: expected an odd integer, got {window_size}")
    return window_size


def _check_source_errors(errors: Sequence[torch.Tensor], valid: Sequence[torch.Tensor] | None) -> None:
    """``minimum_reprojection``'s arguments: ``S ≥ 1`` errors ``B×1×H×W``, and ``None`` or ``S`` bool masks alike."""
    if len(errors) == 0:
        raise ValueError("errors: expected at least one source, got 0")
    sizes = check_shape("errors[0]", errors[0], "B×1×H×W")
    for i, error in enumerate(errors):
        check_shape(f"errors[{i}]", error, "B×1×H×W", sizes)
    if valid is not None:
        if len(valid) != len(errors):
            raise ValueError(f"valid: expected {len(errors)} masks, one per source, got {len(valid)}")
        for i, mask in enumerate(valid):
            check_shape(f"valid[{i}]", mask, "B×1×H×W", sizes)
            _check_mask(f"valid[{i}]", mask)


def _check_identity_errors(reprojection: torch.Tensor, identity_errors: Sequence[torch.Tensor]) -> None:
    """``automask``'s arguments: a ``B×1×H×W`` reprojection error and ``S ≥ 1`` identity errors of its shape."""
    sizes = check_shape("reprojection", reprojection, "B×1×H×W")
    if len(identity_errors) == 0:
        raise ValueError("identity_errors: expected at least one source, got 0")
    for i, error in enumerate(identity_errors):
        check_shape(f"identity_errors[{i}]", error, "B×1×H×W", sizes)


GAUSSIAN_SIGMA = 1.5
"""Standard deviation (pixels) of the Gaussian SSIM window: Wang et al. 2004, and kornia's choice."""


def _gaussian_kernel(window_size: int, dtype: torch.dtype, device) -> torch.Tensor:
    """The normalised 1-D Gaussian window of ``window_size`` taps, ``σ = 1.5`` pixels."""
    offsets = torch.arange(window_size, dtype=dtype, device=device) - (window_size - 1) / 2
    weights = torch.exp(-(offsets**2) / (2 * GAUSSIAN_SIGMA**2))
    return weights / weights.sum()


# %% [markdown]
# Checks: the mask's message, and the Gaussian kernel against kornia's.

# %%
from syndist.losses import GAUSSIAN_SIGMA, _check_mask, _gaussian_kernel

try:
    _check_mask("valid[0]", torch.ones(1, 1, 2, 2))
    message = ""
except ValueError as error:
    message = str(error)
check(message == "valid[0]: expected a bool tensor, got torch.float32", f"the mask's message: {message!r}")
compare("Gaussian kernel vs kornia", _gaussian_kernel(11, torch.float64, "cpu"),
        kornia.filters.get_gaussian_kernel1d(11, GAUSSIAN_SIGMA, dtype=torch.float64)[0], atol=1e-12, rtol=0)

# %% [markdown]
# ## 2 · The configuration
#
# The weights and switches of the objective are one frozen dataclass, never mutated during a run, saved
# beside a checkpoint; every field carries its reason in `metadata["help"]`, from which the command line is
# built. Names are positive (`automask: bool = True`, not `no_automask`); the defaults are the paper's
# where it gives them ($\omega = 0.85$, $c = 0.01$, an adaptive $\alpha$, scale by rescaling) and monodepth2's,
# PackNet-SfM's or our own where it does not, each marked as such in its help text.

# %%
#| export
ROBUST_LOSSES = ("l1", "fixed", "adaptive")
SCALE_RECOVERY = ("rescale", "velocity", "none")


@dataclass(frozen=True)
class LossConfig:
    """Weights and switches of SynDistNet's self-supervised objective (chapter 04); never mutated.

    Every field carries its reason in ``metadata["help"]`` (the command line is built from them).
    """

    ssim_weight: float = field(default=0.85, metadata={
        "help": "ω: weight of DSSIM against the robust term (paper Eq. 2)"})
    robust: str = field(default="adaptive", metadata={
        "help": "per-pixel penalty: 'l1' (monodepth2), 'fixed' (Barron's ρ at --alpha) or 'adaptive' (α learnt)"})
    alpha: float = field(default=1.0, metadata={"help": "shape α of the fixed robust loss (robust='fixed')"})
    alpha_lo: float = field(default=0.001, metadata={"help": "lower bound of the adaptive α (Barron's default)"})
    alpha_hi: float = field(default=1.999, metadata={
        "help": "upper bound of the adaptive α (below 2: ∂ρ/∂α = ∞ there)"})
    alpha_init: float = field(default=1.0, metadata={"help": "initial adaptive α (the middle of the range)"})
    scale: float = field(default=0.01, metadata={"help": "scale c of the robust loss (the paper fixes 0.01)"})
    learn_scale: bool = field(default=False, metadata={"help": "learn c through a softplus (the paper keeps it fixed)"})
    automask: bool = field(default=True, metadata={"help": "let unwarped sources compete (monodepth2's auto-masking)"})
    tie_break: float = field(default=1e-5, metadata={"help": "std of the noise added to the identity errors (ties)"})
    clip: bool = field(default=True, metadata={"help": "clip the photometric loss at mean + λ·std per image"})
    clip_lambda: float = field(default=0.5, metadata={"help": "λ of the clipping threshold mean + λ·std"})
    smoothness_weight: float = field(default=1e-3, metadata={
        "help": "β, weight of the edge-aware smoothness (not given in the paper; monodepth2's 1e-3)"})
    smoothness_decay: float = field(default=2.0, metadata={"help": "smoothness divided by this per scale (paper: 2)"})
    consistency_weight: float = field(default=1e-3, metadata={
        "help": "γ, weight of the cross-sequence distance consistency, in 1/m (not given in the paper; ours)"})
    scale_recovery: str = field(default="rescale", metadata={
        "help": "metric scale: 'rescale' t to v·Δt (FisheyeDistanceNet, the paper's), "
                "'velocity' loss |‖t‖ − v·Δt| (PackNet-SfM's), or 'none'"})
    velocity_weight: float = field(default=0.05, metadata={
        "help": "weight of the velocity loss, in 1/m (not given in the paper; PackNet-SfM's 0.05)"})

    def __post_init__(self) -> None:
        if not 0 <= self.ssim_weight <= 1:
            raise ValueError(f"ssim_weight: expected in [0, 1], got {self.ssim_weight}")
        if self.robust not in ROBUST_LOSSES:
            raise ValueError(f"robust: expected one of {', '.join(ROBUST_LOSSES)}, got {self.robust!r}")
        if self.scale_recovery not in SCALE_RECOVERY:
            raise ValueError(f"scale_recovery: expected one of {', '.join(SCALE_RECOVERY)}, "
                             f"got {self.scale_recovery!r}")
        check_positive("scale", self.scale)
        if not 0 <= self.alpha_lo < self.alpha_init < self.alpha_hi <= PARTITION_ALPHA_MAX:
            raise ValueError("alpha_lo, alpha_init, alpha_hi: expected 0 ≤ alpha_lo < alpha_init < alpha_hi ≤ 2, "
                             f"got {self.alpha_lo}, {self.alpha_init}, {self.alpha_hi}")
        for name in ("tie_break", "clip_lambda", "smoothness_weight", "consistency_weight", "velocity_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected ≥ 0, got {getattr(self, name)}")
        check_positive("smoothness_decay", self.smoothness_decay)


def config_help(config_class=LossConfig) -> dict[str, str]:
    """``{field name: help text}`` of a configuration dataclass (for the command line and the docs)."""
    return {f.name: f.metadata.get("help", "") for f in fields(config_class)}


# %% [markdown]
# A configuration rejects what it cannot mean, with the field's name, and every field has its help text:

# %%
from syndist.losses import LossConfig, config_help

for bad in [dict(robust="l2"), dict(ssim_weight=1.5), dict(alpha_init=2.0), dict(scale=0.0), dict(scale_recovery="lidar")]:
    try:
        LossConfig(**bad)
        message = ""
    except ValueError as error:
        message = str(error)
    check(next(iter(bad)) in message, f"LossConfig({bad}) is rejected, naming the field: {message!r}")
check(all(config_help().values()) and set(config_help()) == {f.name for f in fields(LossConfig)},
      "every field of LossConfig has a help text")
check(LossConfig().ssim_weight == 0.85 and LossConfig().scale == 0.01 and LossConfig().robust == "adaptive",
      "the defaults are the paper's ω = 0.85, c = 0.01 and an adaptive α")

# %% [markdown]
# ## 3 · The photometric module, and what it returns
#
# `PhotometricLoss` owns the parameters of the adaptive loss (the optimiser must see them) and chains chapter
# 04's stages: the per-pixel error $\omega\,\mathrm{DSSIM} + (1 - \omega)\,c\rho$ of each reconstruction, the
# minimum over the sources (`minimum_reprojection`), the auto-mask against the unwarped sources, computed
# without gradient (`automask`), the caller's mask (chapter 07's dynamic mask μ, the field of view), and the
# clipping at $\mu + \lambda\sigma$ (`clip_loss`). Every intermediate mask is returned, in small named
# containers rather than a dictionary keyed by tuples.

# %%
#| export
@dataclass(frozen=True)
class ReprojectionChoice:
    """The per-pixel minimum over source frames.

    Attributes:
        error: ``B×1×H×W`` the lowest reprojection error (``+∞`` where no source is valid).
        choice: ``B×1×H×W`` int64, the index of the source that gave it.
        valid: ``B×1×H×W`` bool, at least one source's warp lands inside its image.
    """

    error: torch.Tensor
    choice: torch.Tensor
    valid: torch.Tensor


@dataclass(frozen=True)
class PhotometricMasks:
    """Every mask of the photometric loss, ``B×1×H×W`` each, for training and for plots.

    Attributes:
        valid: bool, at least one source's warp lands inside its image.
        choice: int64, the source that gave the lowest reprojection error.
        reprojection_wins: bool, the warp beats every unwarped source (all true without auto-masking).
        clipped: bool, counted pixels whose loss was clipped.
        counted: bool, the pixels averaged: valid (or won by the identity) and inside the caller's mask.
    """

    valid: torch.Tensor
    choice: torch.Tensor
    reprojection_wins: torch.Tensor
    clipped: torch.Tensor
    counted: torch.Tensor


@dataclass(frozen=True)
class PhotometricResult:
    """What ``PhotometricLoss`` returns.

    Attributes:
        loss: the scalar ``L_r``, averaged over the counted pixels of the batch.
        per_pixel: ``B×1×H×W`` the loss per pixel before clipping (reprojection or identity, whichever won).
        reprojection: ``B×1×H×W`` the lowest reprojection error alone (``+∞`` where no source is valid).
        identity: ``B×1×H×W`` the lowest identity error, or ``None`` without auto-masking.
        threshold: ``B`` clipping thresholds (``+∞`` without clipping).
        masks: the ``PhotometricMasks``.
    """

    loss: torch.Tensor
    per_pixel: torch.Tensor
    reprojection: torch.Tensor
    identity: torch.Tensor | None
    threshold: torch.Tensor
    masks: PhotometricMasks


class PhotometricLoss(nn.Module):
    """SynDistNet's reconstruction loss ``L_r``: ``ω·DSSIM + (1−ω)·ρ``, minimum over sources, auto-masking,
    clipping (chapter 04, section 6).

    The robust term ``ρ`` is ``|x|`` (``robust="l1"``), ``c·ρ(x, α, c)`` (``"fixed"``) or ``c·NLL(x)`` with a
    learnt ``α`` (``"adaptive"``: this module then owns an ``AdaptiveRobustLoss``, whose parameters the
    optimiser must see). The factor ``c`` (detached when learnt) keeps the term in the residual's units, so
    that ``ω`` weighs DSSIM against something the size of an L1 norm.

    Args:
        config: a ``LossConfig``.
    """

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else LossConfig()
        c = self.config
        self.adaptive = (AdaptiveRobustLoss(c.alpha_lo, c.alpha_hi, c.alpha_init, c.scale, c.learn_scale)
                         if c.robust == "adaptive" else None)

    def robust(self, residual: torch.Tensor) -> torch.Tensor:
        """The per-element robust term of a residual (any shape), in the residual's units."""
        c = self.config
        if c.robust == "l1":
            return residual.abs()
        if c.robust == "fixed":
            return c.scale * general_loss(residual, c.alpha, c.scale)
        return self.adaptive.scale().detach().to(residual.dtype) * self.adaptive(residual)

    def error(self, target: torch.Tensor, reconstructed: torch.Tensor) -> torch.Tensor:
        """``L̃_r = ω·DSSIM + (1−ω)·ρ(Î − I)`` averaged over channels: ``B×3×H×W`` images → ``B×1×H×W``."""
        omega = self.config.ssim_weight
        per_channel = omega * dssim(target, reconstructed) + (1 - omega) * self.robust(reconstructed - target)
        return per_channel.mean(dim=1, keepdim=True)

    def forward(self, target: torch.Tensor, reconstructions: Sequence[torch.Tensor],
                valid: Sequence[torch.Tensor] | None = None, sources: Sequence[torch.Tensor] | None = None,
                mask: torch.Tensor | None = None, generator: torch.Generator | None = None) -> PhotometricResult:
        """The photometric loss of a target frame against its reconstructions from ``S`` source frames.

        Args:
            target: ``B×3×H×W`` frame ``I_t``.
            reconstructions: ``S`` tensors ``B×3×H×W``, ``Î_t'→t`` from ``view_synthesis``.
            valid: ``S`` bool ``B×1×H×W`` masks from ``view_synthesis`` (``None``: all valid).
            sources: ``S`` tensors ``B×3×H×W``, the unwarped source frames ``I_t'``; required with auto-masking.
            mask: optional ``B×1×H×W`` bool, pixels allowed in the loss (e.g. chapter 07's dynamic mask μ).
            generator: for the tie-break noise.

        Returns:
            A ``PhotometricResult``.

        Raises:
            ValueError: a wrong shape, a mask that is not bool, NaN or ±∞ in an image (named, e.g.
                ``"reconstructions[1]: expected finite values, got nan at index (0, 2, 5, 7)"``).
        """
        c = self.config
        sizes = check_shape("target", target, "B×3×H×W")
        check_finite("target", target)
        for i, image in enumerate(reconstructions):
            check_shape(f"reconstructions[{i}]", image, "B×3×H×W", sizes)
            check_finite(f"reconstructions[{i}]", image)
        best = minimum_reprojection([self.error(target, image) for image in reconstructions], valid)
        per_pixel, counted, identity = best.error, best.valid, None
        wins = torch.ones_like(best.valid)
        if c.automask:
            if sources is None or len(sources) == 0:
                raise ValueError("sources: expected the unwarped source frames for auto-masking, got none")
            for i, image in enumerate(sources):
                check_shape(f"sources[{i}]", image, "B×3×H×W", sizes)
                check_finite(f"sources[{i}]", image)
            # Without gradient: the unwarped frames say nothing about distance or pose, and the learnt α and c
            # must not fit residuals of frames that were never warped. A pixel the identity wins is a constant.
            with torch.no_grad():
                identity_errors = [self.error(target, image) for image in sources]
            identity, wins = automask(best.error, identity_errors, c.tie_break, generator)
            per_pixel = torch.minimum(best.error, identity)  # the identity's pixels: a constant, no gradient
            counted = torch.ones_like(best.valid)  # every pixel has a finite value now
        if mask is not None:
            check_shape("mask", mask, "B×1×H×W", sizes)
            _check_mask("mask", mask)
            counted = counted & mask
        per_pixel = torch.where(counted, per_pixel, torch.zeros_like(per_pixel))  # no +∞ left
        if c.clip:
            clipped, threshold, removed = clip_loss(per_pixel, counted, c.clip_lambda)
        else:
            clipped, removed = per_pixel, torch.zeros_like(counted)
            threshold = torch.full((target.shape[0],), math.inf, dtype=per_pixel.dtype, device=per_pixel.device)
        loss = (clipped * counted).sum() / counted.sum().clamp_min(1)
        masks = PhotometricMasks(best.valid, best.choice, wins, removed, counted)
        return PhotometricResult(loss, per_pixel, best.error, identity, threshold, masks)


# %% [markdown]
# Checks: without auto-masking and clipping, the module's loss is the mean over the pixels of the lower of
# the two sources' errors, computed here by hand from `dssim` and $|x|$; a NaN in an image is named with its
# index; a float mask is refused.

# %%
from syndist.losses import PhotometricLoss

generator = torch.Generator().manual_seed(5)
target, first, second = (torch.rand(2, 3, 12, 16, generator=generator) for _ in range(3))
plain = PhotometricLoss(LossConfig(robust="l1", automask=False, clip=False))
by_hand = torch.minimum(*[(0.85 * dssim(target, image) + 0.15 * (image - target).abs()).mean(1) for image in (first, second)])
compare("L_r without auto-masking and clipping, by hand", plain(target, [first, second]).loss, by_hand.mean(), atol=1e-6, rtol=0)

broken = second.clone()
broken[0, 2, 5, 7] = math.nan
messages = []
for call in (lambda: plain(target, [first, broken]), lambda: plain(target, [first], mask=torch.ones(2, 1, 12, 16))):
    try:
        call()
    except ValueError as error:
        messages.append(str(error))
check(messages == ["reconstructions[1]: expected finite values, got nan at index (0, 2, 5, 7)",
                   "mask: expected a bool tensor, got torch.float32"], f"errors name the argument: {messages}")

# %% [markdown]
# ## 4 · What the robust term costs
#
# `python bench/losses.py` times forward + backward of the whole photometric loss (two sources,
# auto-masking, clipping) at batch 4, 256×128. On a 2-core Intel Xeon CPU, one thread (torch 2.13), the
# fixed-$\alpha$ loss cost 1.04 times the L1 one and the adaptive loss 1.8 times: $\rho$ with a tensor
# $\alpha$ evaluates both forms of appendix D, some forty elementwise operations, where $|x|$ is one (alone,
# forward and backward, it costs about 16 times $|x|$; the SSIM term and the warp dilute that).
#
# ## 5 · Several scales
#
# **One scale or several?** The paper is not consistent here. Eq. 1 is "averaged per pixel, scale and image
# batch" (Sec. 3.1) and the supplement's smoothness is a pyramid, "weighted for each of the image pyramid
# levels and [...] decayed by a factor of 2 on each downsampling"; but its implementation details say
# that the robust loss let them train "a single-scale image depth prediction than the multi-scale in
# FisheyeDistanceNet". The course takes the last, explicit statement as the paper's configuration: SynDistNet
# predicts and computes its loss at **one scale** (`SynDistNetConfig.num_scales=1`, chapter 06), and
# multi-scale training stays as the FisheyeDistanceNet baseline's setting, an ablation switch. The loss
# functions serve both: `PhotometricLoss` is called once per scale (the mean over the calls is the average
# per scale), and `multiscale_smoothness_loss` takes a list of maps, $\sum_s \mathcal L_s^{(s)} / 2^s$, of which a
# single-scale model passes one, so that the decay plays no role.

# %%
#| export
def multiscale_smoothness_loss(distances: Sequence[torch.Tensor], image: torch.Tensor,
                               decay: float = 2.0) -> torch.Tensor:
    """``Σ_s L_s(D_s, I_s) / decay^s`` over a pyramid of distance maps, finest first.

    Args:
        distances: ``B×1×H_s×W_s`` maps, scale ``s = 0`` at the image's size; each is compared with the image
            resized to its size (area averaging). One map for a single-scale model (SynDistNet's
            configuration), several for multi-scale training (FisheyeDistanceNet's).
        image: ``B×C×H×W`` target image.
        decay: the factor per scale (the paper's 2).

    Returns:
        A scalar.
    """
    if len(distances) == 0:
        raise ValueError("distances: expected at least one scale, got 0")
    sizes = check_shape("image", image, "B×C×H×W")
    total = image.new_zeros(())
    for s, distance in enumerate(distances):
        check_shape(f"distances[{s}]", distance, "B×1×H×W", {"B": sizes["B"]})
        check_finite(f"distances[{s}]", distance)
        check_positive(f"distances[{s}]", distance)
        size = distance.shape[-2:]
        resized = image if size == image.shape[-2:] else F.interpolate(image, size=size, mode="area")
        total = total + smoothness_loss(distance, resized) / decay**s
    return total


# %%
from syndist.losses import multiscale_smoothness_loss

generator = torch.Generator().manual_seed(4)
inverse = 0.5 + torch.rand(3, 1, 20, 30, generator=generator, dtype=torch.float64)
image = torch.rand(3, 3, 20, 30, generator=generator, dtype=torch.float64)
pyramid = [1 / inverse, F.interpolate(1 / inverse, scale_factor=0.5, mode="area")]
compare("two scales, the second halved", multiscale_smoothness_loss(pyramid, image),
        smoothness_loss(pyramid[0], image) + smoothness_loss(pyramid[1], F.interpolate(image, size=(10, 15), mode="area")) / 2,
        atol=1e-12, rtol=0)
compare("one scale is the plain smoothness", multiscale_smoothness_loss(pyramid[:1], image), smoothness_loss(pyramid[0], image),
        atol=0, rtol=0)

# %% [markdown]
# What the decay does, on a distance map with a near box in front of a smooth far plane, its image edged where
# the box is: each coarser level alone is smoother-looking (fewer, blurrier edges), and the halving makes the
# finest level dominate the sum.

# %%
#| echo: false
rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(96.0), indexing="ij")
box = ((rows - 32).abs() < 12) & ((cols - 48).abs() < 18)
scene_distance = torch.where(box, 4.0, 20.0 + 0.05 * cols).view(1, 1, 64, 96)
scene_image = torch.where(box, 0.8, 0.3).expand(1, 3, 64, 96) + 0.02 * torch.rand(1, 3, 64, 96, generator=generator)
levels = [scene_distance] + [F.interpolate(scene_distance, scale_factor=0.5**s, mode="area") for s in (1, 2, 3)]
per_level = [float(smoothness_loss(d, F.interpolate(scene_image, size=d.shape[-2:], mode="area"))) for d in levels]
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
axes[0].imshow(scene_distance[0, 0], cmap="magma_r")
axes[0].set(title="distance (m): a box 4 m away, a plane at 20 m and beyond")
axes[0].axis("off")
axes[1].bar([s - 0.2 for s in range(4)], per_level, width=0.4, label="L_s at scale s")
axes[1].bar([s + 0.2 for s in range(4)], [v / 2**s for s, v in enumerate(per_level)], width=0.4, label="L_s / 2^s")
axes[1].set(title=f"multi-scale smoothness: sum {float(multiscale_smoothness_loss(levels, scene_image)):.4f}", xlabel="scale s",
            xticks=range(4))
axes[1].legend(fontsize=8)
axes[1].grid(alpha=0.3, axis="y")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 6 · The consistency term, both ways
#
# Chapter 04 writes one direction of the cross-sequence distance consistency (`_one_way_consistency`: frame
# t's points, moved into camera s, against frame s's distance map sampled at their projections). The public
# function checks its inputs — a range of 0 is allowed (no value), NaN and ±∞ are not — and adds the
# direction from s back to t, with the inverted pose.

# %%
#| export
def distance_consistency_loss(range_t: torch.Tensor, range_s: torch.Tensor, T_s_from_t: torch.Tensor,
                              camera) -> torch.Tensor:
    """Cross-sequence distance consistency ``L_dc`` between two frames, both ways (FisheyeDistanceNet).

    Forward: each pixel of frame t is back-projected with ``range_t``, moved into camera s by ``T_s_from_t``;
    its range there (``‖X‖`` fisheye, ``z`` pinhole) is compared with ``range_s`` sampled bilinearly at its
    projection. Backward: the same from s to t with ``T_s_from_t⁻¹``. Each direction is a mean of absolute
    differences (metres) over the pixels whose warp is valid and whose ranges are known (``> 0``).

    Args:
        range_t, range_s: ``B×1×H×W`` range maps of frames t and s (metres; distance or depth as the camera).
        T_s_from_t: ``B×4×4`` pose taking points in camera t's frame into camera s's.
        camera: the camera of both frames (batch ``B`` or 1).

    Returns:
        A scalar (metres), 0 for exact ranges of a static, unoccluded scene.

    Raises:
        ValueError: a wrong shape, or NaN or ±∞ in ``range_t``, ``range_s`` or ``T_s_from_t``.
    """
    sizes = check_shape("range_t", range_t, "B×1×H×W", {"H": camera.height, "W": camera.width})
    check_shape("range_s", range_s, "B×1×H×W", sizes)
    check_shape("T_s_from_t", T_s_from_t, "B×4×4", sizes)
    for name, value in (("range_t", range_t), ("range_s", range_s), ("T_s_from_t", T_s_from_t)):
        check_finite(name, value)  # 0 is allowed (no value); NaN and ±∞ are not
    forward = _one_way_consistency(range_t, range_s, T_s_from_t, camera)
    backward = _one_way_consistency(range_s, range_t, invert_pose(T_s_from_t), camera)
    return forward + backward


# %% [markdown]
# The term is symmetric: exchanging the frames (and inverting the pose) gives the same value; a pixel with
# no value (range 0) takes no part.

# %%
from syndist.camera import PinholeCamera
from syndist.geometry import pose_from_axis_angle
from syndist.losses import distance_consistency_loss

wall_camera = PinholeCamera(60.0, 60.0, 31.5, 23.5, 64, 48)
T_s_from_t = pose_from_axis_angle(torch.tensor([[0.0, 0.02, 0.0]]), torch.tensor([[-0.4, 0.0, -0.5]]))
depth_t = 10.0 + torch.rand(1, 1, 48, 64, generator=torch.Generator().manual_seed(6))
depth_s = 9.5 + torch.rand(1, 1, 48, 64, generator=torch.Generator().manual_seed(7))
compare("L_dc(t, s) = L_dc(s, t)", distance_consistency_loss(depth_t, depth_s, T_s_from_t, wall_camera),
        distance_consistency_loss(depth_s, depth_t, invert_pose(T_s_from_t), wall_camera), atol=1e-5, rtol=1e-5)
holes = depth_t.clone()
holes[..., :, :32] = 0.0  # the left half has no value
exact_s = torch.full((1, 1, 48, 64), 9.5)
compare("pixels without a value take no part", distance_consistency_loss(torch.where(holes > 0, 10.0, 0.0), exact_s,
        pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[-0.4, 0.0, -0.5]])), wall_camera), 0.0, atol=1e-5, rtol=0)

# %% [markdown]
# ## 7 · The velocity loss, and the switch between the ways of recovering scale
#
# Chapter 04 recovers metric scale the paper's way, FisheyeDistanceNet's: the pose network's translation is
# rescaled to the distance driven, $v\,\Delta t$ (`rescale_translation`, `LossConfig.scale_recovery="rescale"`).
# SynDistNet contrasts itself with PackNet-SfM, which estimates "scale-aware depths with their velocity
# supervision loss using the ground truth poses" (Sec. 5). That **velocity loss**,
# $\big|\,\lVert\hat{\mathbf t}\rVert - v\,\Delta t\,\big|$ added to the objective, is kept as an option
# (`scale_recovery="velocity"`), for comparison: it constrains the length softly and lets the pose network
# learn it. `recover_scale` applies the configured choice to a predicted translation; `total_loss` adds the
# velocity term, weighted, only when the configuration asks for it.

# %%
#| export
def velocity_loss(translation: torch.Tensor, displacement: torch.Tensor) -> torch.Tensor:
    """``mean_b |‖t̂_b‖ − v_b·Δt_b|``: the predicted translation's length against the odometry's distance.

    Args:
        translation: ``B×3`` predicted translations (metres).
        displacement: ``B`` distances driven between the two frames, ``v·Δt`` (metres).

    Returns:
        A scalar (metres).

    Raises:
        ValueError: a wrong shape, or NaN or ±∞ in either argument.
    """
    sizes = check_shape("translation", translation, "B×3")
    check_shape("displacement", displacement, "B", sizes)
    check_finite("translation", translation)
    check_finite("displacement", displacement)
    return (translation.norm(dim=1) - displacement.to(translation.dtype)).abs().mean()


def recover_scale(translation: torch.Tensor, displacement: torch.Tensor,
                  config: LossConfig | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The translation the warp uses, and the velocity loss, as ``config.scale_recovery`` says.

    - ``"rescale"`` (the default, FisheyeDistanceNet's and SynDistNet's): ``rescale_translation(t̂, v·Δt)``,
      no loss term;
    - ``"velocity"`` (PackNet-SfM's): ``t̂`` unchanged, and ``velocity_loss(t̂, v·Δt)`` for ``total_loss``;
    - ``"none"``: ``t̂`` unchanged, no term (the scale stays unknown).

    Args:
        translation: ``B×3`` predicted translations (metres, up to scale).
        displacement: ``B`` distances driven between the two frames, ``v·Δt`` (metres).
        config: a ``LossConfig``; ``None`` takes the defaults.

    Returns:
        ``(translation, velocity)``: the ``B×3`` translation for the pose, and the scalar velocity loss or
        ``None``.
    """
    c = config if config is not None else LossConfig()
    if c.scale_recovery == "rescale":
        return rescale_translation(translation, displacement), None
    if c.scale_recovery == "velocity":
        return translation, velocity_loss(translation, displacement)
    return translation, None


# %% [markdown]
# Checks on exact numbers: the velocity loss vanishes on translations of the right length and is the mean
# excess of a 10 % longer one; the default switch rescales and adds no term, the velocity switch keeps the
# translation and returns the term.

# %%
from syndist.losses import recover_scale, velocity_loss

translation = torch.tensor([[0.3, 0.0, 0.4], [0.0, 0.0, 0.0], [0.0, -1.2, 0.5]])
displacement = torch.tensor([0.5, 0.0, 1.3])
compare("velocity loss on exact translations", velocity_loss(translation, displacement), 0.0, atol=1e-7, rtol=0)
compare("velocity loss of a 10 % longer prediction", velocity_loss(1.1 * translation, displacement), 0.06, atol=1e-6, rtol=0)
scaled, velocity_term = recover_scale(2.0 * translation, displacement)  # the default: rescale
check(velocity_term is None and torch.allclose(scaled, translation, atol=1e-6, rtol=0),
      "by default the translation is rescaled to v·Δt, with no velocity term")
kept, velocity_term = recover_scale(2.0 * translation, displacement, LossConfig(scale_recovery="velocity"))
check(torch.equal(kept, 2.0 * translation) and velocity_term is not None, "the velocity switch keeps t̂ and returns the term")
compare("its value", velocity_term, 0.6, atol=1e-6, rtol=0)

# %% [markdown]
# Barron's loss and its partition function, [appendix D](d_log_partition.py), make the module
# `syndist.robust_loss`; `syndist.losses` imports the three names it uses from there (`general_loss`,
# `log_partition`, `AdaptiveRobustLoss`). The other names of appendix D that `syndist.losses` held in earlier
# versions still answer there, with a `DeprecationWarning` saying where they went
# ([appendix F](f_training_machinery.py), §8).

# %%
#| export
from syndist.moved import moved_names

__getattr__ = moved_names("syndist.losses", dict.fromkeys((
    "general_loss_derivative", "PARTITION_KNOTS", "partition_coordinate", "partition_singular_part",
    "integrate_log_partition", "partition_knots", "make_partition_table", "partition_table_source",
    "partition_table"), "syndist.robust_loss"))

# %% [markdown]
# ## Summary
#
# - Inputs are validated at the public boundary, in one style; a mask must be bool.
# - `LossConfig` is frozen, positively named, with a help text per field; the paper's defaults.
# - `PhotometricLoss` chains chapter 04's stages and returns every mask in named containers; without
#   auto-masking and clipping it is the mean of the per-pixel minimum, as computed by hand.
# - The adaptive term costs about 1.8 times the L1 term in the whole loss (`bench/losses.py`).
# - The consistency term adds both directions and is symmetric in the two frames.
# - Several scales: $\sum_s \mathcal L_s^{(s)}/2^s$, for the FisheyeDistanceNet baseline; SynDistNet uses one.
# - PackNet-SfM's velocity loss is an option beside the paper's rescaling, chosen by `scale_recovery`.
#
# ## References
#
# - V. Ravi Kumar et al. *SynDistNet.* WACV 2021 (Eqs. 1–3, Sec. 3.1, 3.3, 5; supplementary Sec. 1).
# - V. Ravi Kumar et al. *FisheyeDistanceNet.* ICRA 2020 (multi-scale training, scale recovery).
# - V. Guizilini et al. *3D Packing for Self-Supervised Monocular Depth Estimation* (PackNet-SfM). CVPR 2020.
# - C. Godard et al. *Digging into Self-Supervised Monocular Depth Estimation* (monodepth2). ICCV 2019.
