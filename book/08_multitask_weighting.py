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
# # 08 · Balancing two tasks: the semantic loss and homoscedastic uncertainty
#
# SynDistNet trains its two decoders in **one stage**: every step computes a distance loss $\mathcal{L}_{tot}$
# (the self-supervised objective of chapter 04) and a segmentation loss $\mathcal{L}_{ce}$, and one backward
# pass of their combination updates the shared encoder. How much of each? The two numbers are in different
# units (a photometric error of intensities in $[0, 1]$; nats per pixel), start at different sizes and fall
# at different speeds, and a plain sum lets whichever is larger steer the shared weights. The paper does not
# tune a weight. It adopts Kendall, Gal and Cipolla's (CVPR 2018) **homoscedastic uncertainty** weighting
# (Ravi Kumar et al., WACV 2021, Sec. 3.5, Eq. 8):
#
# $$\frac{1}{2 \sigma_1^2} \mathcal{L}_{tot} + \frac{1}{2 \sigma_2^2} \mathcal{L}_{ce} + \log (1 + \sigma_1)
#   + \log (1+ \sigma_2), \tag{8}$$
#
# with one learnt "noise" $\sigma$ per task: a larger $\sigma$ turns its task down, and the regulariser keeps
# $\sigma$ from growing without end. The paper adds one observation: "the noise parameter $\sigma_1$ tied to
# distance estimation is quite low compared to $\sigma_2$ of semantic segmentation".
#
# Three regularisers are in circulation for the same idea, with **different optima**: the paper's
# $\log(1 + \sigma)$, the authors' public code's $\log(1 + \sigma^2)$ (OmniDet, in github.com/valeoai/WoodScape)
# and Kendall's $\log \sigma$. This chapter writes the semantic loss (the paper's Eq. 4), derives where each
# form puts $\sigma$, shows why $\sigma$ is best learnt as $\log \sigma^2$, and trains a small two-task network
# with each weighting and with fixed weights — where the paper's observation about $\sigma_1$ and $\sigma_2$
# comes back, for a reason that has to do with units more than with uncertainty.
#
# Sections: 1 the semantic loss · 2 the scale problem · 3 homoscedastic uncertainty · 4 where σ settles ·
# 5 learning log σ² · 6 the module · 7 two tasks, four weightings.

# %%
#| default_exp mtl
#| export
"""Multi-task weighting for SynDistNet (chapter 08): the semantic loss and homoscedastic uncertainty.

SynDistNet trains distance and segmentation in one stage and balances the two losses by a learnt
homoscedastic (task) uncertainty σ per task (Ravi Kumar et al., WACV 2021, Sec. 3.5, Eq. 8, after Kendall,
Gal and Cipolla, CVPR 2018)::

    L = 1/(2σ₁²)·L_tot + 1/(2σ₂²)·L_ce + log(1 + σ₁) + log(1 + σ₂)

:class:`UncertaintyWeighting` learns ``s = log σ²`` per task, with the paper's regulariser ``log(1 + σ)``,
the authors' public code's ``log(1 + σ²)`` (OmniDet) or Kendall's ``log σ``; :class:`FixedWeighting` is the
fixed-weight baseline with the same interface; :func:`semantic_loss` is the cross-entropy of the paper's
Eq. 4.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from syndist.validation import (
    check_finite,
    check_floating,
    check_positive,
    check_shape,
    check_tensor,
    format_shape,
    value_checks_enabled,
)

FORMS = ("paper", "omnidet", "kendall")
"""The regularisers of the uncertainty weighting: ``log(1 + σ)``, ``log(1 + σ²)``, ``log σ``."""


# %%
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from syndist.data import crop_box
from syndist.grading import check, compare
from syndist.losses import dssim
from syndist.woodscape import CLASS_NAMES, WOODSCAPE_CAMERAS, WOODSCAPE_CROPS, woodscape_camera
from syndist.world.renderer import View, World, render
from syndist.world.rig import FRAME_INTERVAL

chapter_start = time.perf_counter()
torch.manual_seed(0)
torch.set_num_threads(1)  # small tensors: a second thread only waits for the scheduler

# %% [markdown]
# ## 1 · The semantic loss
#
# Each pixel gets a class $s \in \mathcal{S} = \{1, \dots, S\}$ (WoodScape's ten: void, road, lanemarks, curb,
# person, rider, vehicles, bicycle, motorcycle, traffic sign); the semantic decoder of chapter 06 outputs
# logits $z$, their softmax is the posterior $Y_t$, and the paper compares it with the one-hot labels
# $\overline{Y}_t$ by the cross-entropy (Sec. 3.2, Eq. 4)
#
# $$\mathcal{L}_{ce} = -\sum_{s \in\mathcal{S}} \overline{Y}_{t,s} \cdot \log\left(Y_{t,s}\right), \tag{4}$$
#
# averaged over the pixels. The obvious implementation is the equation: a softmax, its log, a one-hot mask.

# %%
def cross_entropy_as_printed(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. 4 literally: −Σ_s Ȳ_s · log Y_s per pixel (one-hot Ȳ, softmax Y), then the mean over pixels."""
    one_hot = F.one_hot(labels, logits.shape[1]).permute(0, 3, 1, 2).to(logits)  # B×S×H×W: Ȳ
    posterior = torch.softmax(logits, dim=1)  # B×S×H×W: Y
    return -(one_hot * torch.log(posterior)).sum(1).mean()


logits = torch.randn(2, 10, 6, 8)
labels = torch.randint(0, 10, (2, 6, 8))
print(f"moderate logits: {float(cross_entropy_as_printed(logits, labels)):.4f}   "
      f"F.cross_entropy: {float(F.cross_entropy(logits, labels)):.4f}")
print(f"confident logits (×100): {float(cross_entropy_as_printed(100 * logits, labels))}")

# %% [markdown]
# It agrees with PyTorch until the network becomes confident: a softmax entry below about $10^{-45}$ is 0 in
# float32, its log is $-\infty$, and the one-hot's zero times $-\infty$ is NaN — one such pixel and the whole
# batch's gradient is NaN. The careful version never takes the log of a probability: `log_softmax` subtracts
# the log-sum-exp from the logits, and a `gather` picks the label's entry instead of multiplying by an
# $S$-fold one-hot. Two practical options join it. **Class weights** $w_s$ (a rare class counts more) make it
# the weighted mean $\sum_p w_{y_p} \ell_p / \sum_p w_{y_p}$, as `torch.nn.functional.cross_entropy` defines it;
# an **ignored label** (unlabelled pixels) removes pixels from both sums. When no pixel counts, the result is
# 0 rather than $0/0$.

# %%
#| export
def semantic_loss(logits: torch.Tensor, labels: torch.Tensor, class_weights: torch.Tensor | None = None,
                  ignore_index: int | None = None) -> torch.Tensor:
    """The cross-entropy of SynDistNet's semantic segmentation (paper Eq. 4), averaged over counted pixels.

    ``L_ce = Σ_p w[y_p] · (−log softmax(z_p)[y_p]) / Σ_p w[y_p]`` over the pixels ``p`` whose label is not
    ``ignore_index``, ``w = 1`` without class weights: the weighted mean of
    ``torch.nn.functional.cross_entropy``. Written out (log-softmax, gather, masked sums), not a call to it.

    Args:
        logits: ``B×S×H×W`` unnormalised class scores ``z``.
        labels: ``B×H×W`` int64 class ids in ``[0, S)``, or ``ignore_index``.
        class_weights: ``S`` weights ``w ≥ 0`` (e.g. :func:`enet_class_weights`), or None for 1.
        ignore_index: a label value whose pixels are not counted, or None (every pixel counts).

    Returns:
        A 0-dim tensor (nats per pixel). ``0`` (not NaN, unlike ``cross_entropy``) when no pixel counts, so
        that a batch without labels adds nothing.

    Raises:
        ValueError: wrong shapes or dtypes, negative weights, or (for CPU labels, outside
            ``syndist.validation.value_checks(False)``) a label outside ``[0, S)`` that is not ``ignore_index``.

    Example:
        >>> logits = torch.zeros(1, 10, 4, 4)  # uniform over 10 classes
        >>> round(float(semantic_loss(logits, torch.ones(1, 4, 4, dtype=torch.long))), 4)  # ln 10
        2.3026
    """
    sizes = check_shape("logits", logits, "B×S×H×W")
    check_floating("logits", logits)
    check_shape("labels", labels, "B×H×W", sizes)
    if labels.dtype != torch.int64:
        raise ValueError(f"labels: expected int64 class ids, got {labels.dtype}")
    S = sizes["S"]
    counted = torch.ones_like(labels, dtype=torch.bool) if ignore_index is None else labels != ignore_index
    if labels.device.type == "cpu" and value_checks_enabled():  # on a GPU it would wait: gather reports it
        outside = counted & ((labels < 0) | (labels >= S))
        if bool(outside.any()):
            bad = int(labels[outside][0])
            raise ValueError(f"labels: expected class ids in [0, {S}) or ignore_index={ignore_index}, got {bad}")
    safe = torch.where(counted, labels, 0)  # B×H×W: any valid id where the pixel does not count
    log_p = F.log_softmax(logits, dim=1).gather(1, safe.unsqueeze(1)).squeeze(1)  # B×H×W: log Y_{t, y}
    weight = counted.to(logits.dtype)
    if class_weights is not None:
        check_shape("class_weights", class_weights, "S", {"S": S})
        check_floating("class_weights", class_weights)
        if bool((class_weights < 0).any()):
            raise ValueError(f"class_weights: expected ≥ 0, got {class_weights.min().item():g}")
        weight = weight * class_weights.to(logits)[safe]
    total = -(weight * log_p).sum()
    count = weight.sum()
    return total / torch.where(count > 0, count, torch.ones_like(count))  # 0/1 = 0 when nothing counts


# %%
compare("semantic_loss vs F.cross_entropy", semantic_loss(logits, labels), F.cross_entropy(logits, labels), atol=1e-6)
weights = torch.rand(10) + 0.5
labels_with_void = labels.clone()
labels_with_void[:, :2] = 255
compare("… with class weights and ignore_index",
        semantic_loss(logits, labels_with_void, class_weights=weights, ignore_index=255),
        F.cross_entropy(logits, labels_with_void, weight=weights, ignore_index=255), atol=1e-6)
compare("confident logits: F.cross_entropy", semantic_loss(100 * logits, labels),
        F.cross_entropy(100 * logits, labels), atol=1e-3, rtol=1e-6)
check(math.isnan(float(cross_entropy_as_printed(100 * logits, labels))),
      "Eq. 4 as printed is NaN for confident logits; semantic_loss is not")

# %% [markdown]
# **Class weights.** The paper trains with the plain cross-entropy. Its authors' public code (OmniDet) weighs
# the classes of WoodScape by ENet's rule (Paszke et al., 2016), $w_s = 1/\ln(c + p_s)$ with $p_s$ the share of
# the pixels that belong to class $s$ and $c = 1.02$: a class that covers everything gets $1/\ln 2.02 \approx 1.4$,
# an absent one $1/\ln 1.02 \approx 50$.

# %%
#| export
def enet_class_weights(labels: torch.Tensor, num_classes: int, c: float = 1.02,
                       ignore_index: int | None = None) -> torch.Tensor:
    """ENet's class weights ``w_s = 1 / ln(c + p_s)``, ``p_s`` the fraction of pixels of class ``s``.

    Paszke et al., *ENet* (2016), Sec. 5.2; OmniDet weighs its WoodScape cross-entropy (and focal) loss by
    these (``omnidet/train_utils/compute_class_weights.py`` in github.com/valeoai/WoodScape, ``c = 1.02``).
    A class with no pixel gets the largest weight, ``1 / ln c`` (≈ 50.5 for ``c = 1.02``); a class covering
    every pixel ``1 / ln(1 + c)`` (≈ 1.43).

    Args:
        labels: int64 class ids of any shape (a whole training set, or a sample of it).
        num_classes: ``S``, the number of classes.
        c: the constant that bounds the weights (``c > 1``).
        ignore_index: a label value not counted, or None.

    Returns:
        ``S`` float32 weights.
    """
    check_tensor("labels", labels)
    if labels.dtype != torch.int64:
        raise ValueError(f"labels: expected int64 class ids, got {labels.dtype}")
    if not (isinstance(c, (int, float)) and c > 1):
        raise ValueError(f"c: expected a number > 1, got {c!r}")
    flat = labels.reshape(-1)
    if ignore_index is not None:
        flat = flat[flat != ignore_index]
    if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) >= num_classes):
        raise ValueError(f"labels: expected class ids in [0, {num_classes}), got {int(flat.min())}…{int(flat.max())}")
    counts = torch.bincount(flat, minlength=num_classes).to(torch.float64)
    propensity = counts / max(flat.numel(), 1)
    return (1.0 / torch.log(c + propensity)).to(torch.float32)


# %% [markdown]
# OmniDet publishes its ten WoodScape weights (`omnidet/train_semantic.py`, `woodscape_enet`):
# 3.25, 2.33, 20.42, 30.59, 38.4, 45.73, 10.76, 34.16, 44.3, 49.19. Inverting the rule, $p_s = e^{1/w_s} - c$,
# gives the class shares of WoodScape's training set — and if those numbers really are ENet weights of one
# dataset, the shares sum to one.

# %%
omnidet_enet = torch.tensor([3.25, 2.33, 20.42, 30.59, 38.4, 45.73, 10.76, 34.16, 44.3, 49.19], dtype=torch.float64)
woodscape_shares = torch.exp(1 / omnidet_enet) - 1.02
print("  ".join(f"{n} {100 * p:.1f} %" for n, p in zip(CLASS_NAMES, woodscape_shares)))
check(abs(float(woodscape_shares.sum()) - 1) < 0.01,
      f"OmniDet's WoodScape weights are ENet weights: the shares they imply sum to {float(woodscape_shares.sum()):.3f}")
compare("enet_class_weights recovers them", enet_class_weights(
    torch.multinomial(woodscape_shares / woodscape_shares.sum(), 2_000_000, replacement=True,
                      generator=torch.Generator().manual_seed(0)), 10), omnidet_enet, atol=0.6, rtol=0.02)

# %% [markdown]
# Road and void are half a WoodScape image each time; the dynamic classes are a few per mille. The ENet
# weights are an option of `semantic_loss` (`class_weights=`); the runs below use the paper's unweighted loss.
#
# ## 2 · The scale problem
#
# A small experiment needs two tasks on the same images. The synthetic world of chapter 02 renders them with
# exact labels: 48 frames of one drive through the four cameras (cropped like WoodScape, at 96×48 pixels so
# that a training step takes milliseconds).

# %%
#| hide
def render_frames(seed: int, times: list[float], width: int = 96, height: int = 48) -> dict[str, torch.Tensor]:
    """Frames of one seeded drive through the four cameras: image B×3×H×W, distance B×1×H×W (m), labels B×H×W."""
    world = World.generate(seed, duration=max(times) + 0.5)
    frames = []
    for name in WOODSCAPE_CAMERAS:
        left, top, right, bottom = WOODSCAPE_CROPS[name]
        view = View.of(woodscape_camera(name).crop(left, top, right - left, bottom - top).resize(width, height), 1)
        frames += [render(world, view, t) for t in times]
    return dict(image=torch.cat([f.image for f in frames]), distance=torch.cat([f.range_map for f in frames]),
                labels=torch.cat([f.semantic for f in frames]), world=world)


render_start = time.perf_counter()
train_set = render_frames(seed=0, times=[0.5 + 0.5 * k for k in range(12)])
print(f"rendered {len(train_set['image'])} frames in {time.perf_counter() - render_start:.1f} s")

# %%
#| echo: false
fig, axes = plt.subplots(3, 4, figsize=(13, 4.2))
for column, index in enumerate((0, 12, 24, 36)):  # one frame of each camera
    axes[0, column].imshow(train_set["image"][index].permute(1, 2, 0))
    axes[0, column].set_title(WOODSCAPE_CAMERAS[column], fontsize=9)
    distance = train_set["distance"][index, 0]
    axes[1, column].imshow(torch.where(distance > 0, distance, float("nan")), cmap="viridis", vmin=0, vmax=40)
    axes[2, column].imshow(train_set["labels"][index], cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
for ax in axes.flat:
    ax.axis("off")
for row, text in enumerate(("image", "distance (0–40 m)", "labels")):
    axes[row, 0].text(-0.05, 0.5, text, transform=axes[row, 0].transAxes, ha="right", va="center", fontsize=9)
fig.suptitle("The two-task data: synthetic fisheye frames with exact distance and labels (training drive)")
plt.show()

# %% [markdown]
# **The distance task.** A faithful distance loss would be the self-supervised $\mathcal{L}_{tot}$ — a pose
# network, view synthesis, the robust photometric loss — far too slow for a one-minute experiment. Since the
# synthetic world knows the distance, the distance head here is *supervised*, with the quantity the paper's
# decoder outputs: a sigmoid $\hat s$ that becomes metres by $D = a \hat s + b$ ($a = 99.9$ m, $b = 0.1$ m,
# chapter 06), and the loss is the L1 error on that sigmoid, $|\hat s - s|$ — the L1 error in metres divided by
# 99.9. It has the scale of $\mathcal{L}_{tot}$: a photometric error between images in $[0, 1]$, of which
# here is an upper bound, the error between two consecutive frames before any warping:

# %%
cropped = woodscape_camera("FV").crop(*crop_box(WOODSCAPE_CROPS["FV"], 1280, 966))  # the ego vehicle cut off
drive, front = train_set["world"], View.of(cropped.resize(96, 48), 1)
now, before = render(drive, front, 2.0), render(drive, front, 2.0 - FRAME_INTERVAL)
unwarped_error = 0.85 * dssim(now.image, before.image).mean() + 0.15 * (now.image - before.image).abs().mean()
print(f"photometric error (Eq. 2, ω = 0.85, L1) between frames t and t−1, unwarped: {float(unwarped_error):.3f}")

# %% [markdown]
# The network is a tiny encoder–decoder, shared by both tasks up to its last layer: two strided convolutions, a
# dilated one, one skip connection, and a 1×1 head per task.

# %%
A_METRES, B_METRES = 99.9, 0.1  # D = a·ŝ + b, D ∈ [0.1, 100] m (chapter 06)


class TwoTaskNet(nn.Module):
    """A small shared encoder–decoder with a distance head (sigmoid ŝ) and a semantic head (S logits)."""

    def __init__(self, channels: int = 16, classes: int = 10) -> None:
        super().__init__()
        c = channels
        self.down1 = nn.Sequential(nn.Conv2d(3, c, 3, stride=2, padding=1), nn.ReLU())  # 1/2
        self.down2 = nn.Sequential(nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.ReLU(),  # 1/4
                                   nn.Conv2d(2 * c, 2 * c, 3, padding=2, dilation=2), nn.ReLU())
        self.fuse = nn.Sequential(nn.Conv2d(3 * c, c, 3, padding=1), nn.ReLU())  # 1/2, after the skip
        self.distance_head, self.semantic_head = nn.Conv2d(c, 1, 1), nn.Conv2d(c, classes, 1)

    def shared_parameters(self) -> list[nn.Parameter]:
        return [p for m in (self.down1, self.down2, self.fuse) for p in m.parameters()]

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        half = self.down1(image)  # B×c×H/2×W/2
        deep = F.interpolate(self.down2(half), scale_factor=2, mode="bilinear")  # B×2c×H/2×W/2
        features = F.interpolate(self.fuse(torch.cat([deep, half], 1)), scale_factor=2, mode="bilinear")  # B×c×H×W
        return torch.sigmoid(self.distance_head(features)), self.semantic_head(features)


def task_losses(net: TwoTaskNet, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The two task losses of a batch: L1 on the distance sigmoid (pixels with a distance < 100 m), Eq. 4."""
    s_hat, logits = net(batch["image"])
    valid = (batch["distance"] > 0) & (batch["distance"] < 100)
    s_true = (batch["distance"] - B_METRES) / A_METRES
    return {"distance": (s_hat - s_true).abs()[valid].mean(), "semantic": semantic_loss(logits, batch["labels"])}


# %% [markdown]
# The training loop takes any weighting — a module that maps the dictionary of task losses to one total — and
# optimises its parameters (if it has any) with the network's, in their own parameter group. Every ten steps
# it also measures who steers the shared layers — the norms of the two tasks' *weighted* gradients on the
# shared parameters, and the distance task's share of their sum.

# %%
def train_two_tasks(weighting: nn.Module, steps: int = 160, batch_size: int = 4, lr: float = 5e-3,
                    weighting_lr: float = 5e-2, seed: int = 0) -> tuple[TwoTaskNet, dict[str, np.ndarray]]:
    """Train a TwoTaskNet on train_set with Adam; return it and the per-step history (the distance task's
    gradient share every ten steps)."""
    torch.manual_seed(seed)  # the same initial network and the same batches for every weighting
    net = TwoTaskNet()
    optimiser = torch.optim.Adam([{"params": net.parameters()},
                                  {"params": weighting.parameters(), "lr": weighting_lr}], lr=lr)
    order = torch.Generator().manual_seed(seed)
    history = {key: [] for key in ("distance", "semantic", "sigma_distance", "sigma_semantic", "share")}
    for step in range(steps):
        pick = torch.randperm(len(train_set["image"]), generator=order)[:batch_size]
        losses = task_losses(net, {key: train_set[key][pick] for key in ("image", "distance", "labels")})
        if step % 10 == 0:  # who steers the shared layers: ‖w_i ∇_shared L_i‖ (two extra backward passes)
            norms = []
            for task, weight in weighting.weights().items():
                grads = torch.autograd.grad(losses[task], net.shared_parameters(), retain_graph=True)
                norms.append(float(weight) * float(torch.cat([g.flatten() for g in grads]).norm()))
            history["share"].append(norms[0] / sum(norms))
        total = weighting(losses)
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        for task in ("distance", "semantic"):
            history[task].append(float(losses[task].detach()))
            history[f"sigma_{task}"].append(float(weighting.sigmas()[task]))
    return net, {key: np.array(value) for key, value in history.items()}


# %% [markdown]
# First the baseline: the plain sum, both weights 1 (the paper does not say how the "MTL baseline" of its
# Table 1 weighs the tasks; it differs from SynDistNet in the network, chapter 06). The module's
# `FixedWeighting` is that baseline, with the interface of the uncertainty weighting of section 6 (a dictionary task → scalar
# loss in, the total out; `sigmas()` and `weights()` for the log), and a clear error for a dictionary that
# does not name exactly its tasks.

# %%
#| export
def _check_tasks(tasks) -> tuple[str, ...]:
    if isinstance(tasks, str) or not isinstance(tasks, Sequence) or not tasks:
        raise ValueError(f"tasks: expected a non-empty sequence of task names, got {tasks!r}")
    if not all(isinstance(t, str) and t for t in tasks):
        raise ValueError(f"tasks: expected task names (non-empty strings), got {list(tasks)!r}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks: expected distinct names, got {list(tasks)!r}")
    return tuple(tasks)


def _check_losses(losses, tasks: tuple[str, ...]) -> list[torch.Tensor]:
    """The losses of ``tasks``, in order, each checked to be a floating 0-dim tensor."""
    if not isinstance(losses, Mapping):
        raise ValueError(f"losses: expected a mapping task → scalar loss, got {type(losses).__name__}")
    unknown = [name for name in losses if name not in tasks]
    if unknown:
        raise ValueError(f"losses: unknown task {unknown[0]!r}, expected the tasks {', '.join(map(repr, tasks))}")
    missing = [name for name in tasks if name not in losses]
    if missing:
        raise ValueError(f"losses: missing task {missing[0]!r}, expected the tasks {', '.join(map(repr, tasks))}")
    values = []
    for name in tasks:
        value = check_floating(f"losses[{name!r}]", losses[name])
        if value.dim() != 0:
            raise ValueError(f"losses[{name!r}]: expected a scalar (0-dim) loss, got {format_shape(value.shape)}")
        values.append(value)
    return values

# %%
#| export
class FixedWeighting(nn.Module):
    """Fixed task weights, ``Σ_i w_i · L_i``: the baseline a learnt weighting is compared with (a plain sum).

    The interface of :class:`UncertaintyWeighting`, so that a trainer swaps one for the other by
    configuration; it has no parameters (the weights are a buffer, saved in the ``state_dict``). A weight of
    0 switches a task off (the single-task baselines).

    Args:
        weights: task → weight ``w ≥ 0``; None for ``{"distance": 1.0, "semantic": 1.0}``.

    Example:
        >>> weighting = FixedWeighting()
        >>> round(float(weighting({"distance": torch.tensor(0.1), "semantic": torch.tensor(2.3)})), 4)
        2.4
    """

    def __init__(self, weights: Mapping[str, float] | None = None) -> None:
        super().__init__()
        weights = {"distance": 1.0, "semantic": 1.0} if weights is None else weights
        if not isinstance(weights, Mapping):
            raise ValueError(f"weights: expected a mapping task → weight, got {type(weights).__name__}")
        self.tasks = _check_tasks(list(weights))
        for task in self.tasks:
            value = weights[task]
            check_finite(f"weights[{task!r}]", value)
            if not float(value) >= 0:
                raise ValueError(f"weights[{task!r}]: expected ≥ 0, got {float(value):g}")
        self.register_buffer("weight", torch.tensor([float(weights[t]) for t in self.tasks]))

    def forward(self, losses: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum ``Σ_i w_i · L_i`` of ``losses`` (task → 0-dim tensor), a 0-dim tensor."""
        values = torch.stack(_check_losses(losses, self.tasks))  # T
        return (self.weight.to(values) * values).sum()

    def sigmas(self) -> dict[str, torch.Tensor]:
        """The σ of an uncertainty weighting with the same weights, ``σ = 1/√(2w)`` (``inf`` for ``w = 0``)."""
        sigma = torch.rsqrt(2 * self.weight)
        return {task: sigma[i] for i, task in enumerate(self.tasks)}

    def weights(self) -> dict[str, torch.Tensor]:
        """The fixed weight of each task (0-dim tensors)."""
        return {task: self.weight[i].clone() for i, task in enumerate(self.tasks)}

    def extra_repr(self) -> str:
        return ", ".join(f"{t}={float(w):g}" for t, w in zip(self.tasks, self.weight))


# %%
run_start = time.perf_counter()
fixed_net, fixed_history = train_two_tasks(FixedWeighting())
print(f"160 steps in {time.perf_counter() - run_start:.1f} s; last 40 steps: "
      f"distance loss {fixed_history['distance'][-40:].mean():.4f}, "
      f"semantic loss {fixed_history['semantic'][-40:].mean():.3f}")

# %%
#| echo: false
def smooth(values: np.ndarray, window: int = 9) -> np.ndarray:
    return np.convolve(np.pad(values, (window // 2, window // 2), mode="edge"), np.ones(window) / window, "valid")


fig, (ax_loss, ax_share) = plt.subplots(1, 2, figsize=(11, 3.2))
ax_loss.semilogy(smooth(fixed_history["distance"]), label="distance: L1 on the sigmoid")
ax_loss.semilogy(smooth(fixed_history["semantic"]), label="semantic: cross-entropy (nats)")
ax_loss.set(xlabel="step", ylabel="task loss", title="the plain sum: the two losses")
ax_loss.legend(fontsize=8)
ax_share.plot(np.arange(0, 160, 10), fixed_history["share"], "o-")
ax_share.axhline(0.5, color="grey", lw=0.8, ls=":")
ax_share.set(xlabel="step", ylabel="distance's share", ylim=(0, 1),
             title="share of ‖gradient‖ on the shared layers from distance")
fig.tight_layout()
plt.show()

# %%
ratio = fixed_history["semantic"].mean() / fixed_history["distance"].mean()
check(ratio > 5, f"the cross-entropy is {ratio:.0f}× the distance loss on average over the run")
check(np.mean(fixed_history["share"][3:]) < 0.5,
      f"after the first steps, segmentation steers the shared layers: distance's share is "
      f"{np.mean(fixed_history['share'][3:]):.2f}")

# %% [markdown]
# Both losses fall by nearly an order of magnitude, but the cross-entropy stays about ten times larger, and
# once the distance head has learnt the easy part (the mean distance, in the first few steps) segmentation
# supplies most of the gradient that the shared layers receive. Scaling the distance loss by a hand-picked
# factor would fix this run and not the next one (another resolution, another dataset, another loss); a
# weight that follows the losses is the idea of the rest of the chapter.
#
# ## 3 · Homoscedastic uncertainty
#
# Kendall, Gal and Cipolla derive the weights from a likelihood. Say the network's output $f$ for a
# regression target $y$ is corrupted by Gaussian noise of a standard deviation $\sigma_1$ that does not depend on
# the input — *homoscedastic*, one $\sigma$ per task, in contrast to a per-pixel (heteroscedastic) one. Then
#
# $$-\log p(y \mid f, \sigma_1) = \frac{1}{2\sigma_1^2}\lVert y - f \rVert^2 + \log \sigma_1 + \text{const}.$$
#
# For classification they scale the logits by $1/\sigma_2^2$ before the softmax (a Boltzmann distribution with
# temperature $\sigma_2^2$) and, with an approximation that is exact as $\sigma_2 \to 1$, get
# $-\log p \approx \mathcal{L}_{ce}/\sigma_2^2 + \log \sigma_2$. Maximising the joint likelihood of both tasks
# over the network *and* the $\sigma$'s gives the loss
#
# $$\frac{1}{2\sigma_1^2}\mathcal{L}_1 + \frac{1}{\sigma_2^2}\mathcal{L}_2 + \log \sigma_1 + \log \sigma_2
#   \quad\text{(Kendall et al., CVPR 2018, Sec. 3).}$$
#
# The first term of each task is its loss divided by its noise: a task whose loss is large (a noisy task, or
# one in large units) is turned down. The second term is the price of turning down: the normaliser of the
# likelihood, without which every $\sigma$ would grow to infinity. SynDistNet writes $1/(2\sigma^2)$ for both
# tasks, as OmniDet does (with $\log \sigma$ that only rescales $\sigma_2$ by $\sqrt 2$), and replaces
# $\log \sigma$:
#
# | form | regulariser $r(\sigma)$ | where | why |
# | --- | --- | --- | --- |
# | `"kendall"` | $\log \sigma$ | Kendall et al. | the Gaussian likelihood; $< 0$ for $\sigma < 1$, so the total can go negative, and $\to -\infty$ as a loss $\to 0$ |
# | `"paper"` | $\log(1 + \sigma)$ | SynDistNet, Eq. 8 | $\geq 0$ |
# | `"omnidet"` | $\log(1 + \sigma^2)$ | OmniDet's `UncertaintyLoss` | $\geq 0$: "in order to enforce positive regularization values" (its docstring) |
#
# A regulariser that stays positive keeps the total a sum of positive terms, which makes it easier to read in a
# training log. But the three are different functions of $\sigma$, and so they put $\sigma$ in different places.
#
# ## 4 · Where σ settles
#
# Take one task with a constant loss $L$. Its part of the total, $\frac{L}{2\sigma^2} + r(\sigma)$, goes to
# $+\infty$ as $\sigma \to 0$ (the first term) and as $\sigma \to \infty$ (every $r$), so it has a minimum, where
#
# $$\frac{d}{d\sigma}\left(\frac{L}{2\sigma^2} + r(\sigma)\right) = -\frac{L}{\sigma^3} + r'(\sigma) = 0.$$
#
# - **Kendall**, $r' = 1/\sigma$: $\;\sigma^{*2} = L$. The learnt variance *is* the loss.
# - **OmniDet**, $r' = 2\sigma/(1 + \sigma^2)$: $\;2\sigma^4 = L(1 + \sigma^2)$, a quadratic in $\sigma^2$ with one
#   positive root, $\sigma^{*2} = \big(L + \sqrt{L^2 + 8L}\big)/4$; $\sigma^* = 1$ at $L = 1$.
# - **The paper**, $r' = 1/(1 + \sigma)$: $\;L = \sigma^3/(1 + \sigma)$, i.e. the cubic $\sigma^3 - L\sigma - L = 0$.
#   Its coefficients change sign once, so (Descartes) it has exactly one positive root. Cardano's formula gives
#   it while the discriminant $L^2/4 - L^3/27$ is positive ($L < 27/4$), the trigonometric form beyond; at $L = 1$,
#   $\sigma^3 = \sigma + 1$ defines the *plastic number*, $\sigma^* \approx 1.3247$.
#
# Since each $r$ is written most simply in $s = \log \sigma^2$ (section 5 says why that is the parameter), the
# module also writes them so: $\log(1+\sigma) = \operatorname{softplus}(s/2)$,
# $\log(1 + \sigma^2) = \operatorname{softplus}(s)$, $\log \sigma = s/2$ — `softplus` is exact for any $s$.

# %%
#| export
def regulariser(log_variance: torch.Tensor, form: str = "paper") -> torch.Tensor:
    """The uncertainty term ``r(σ)`` of a task, as a function of ``s = log σ²`` (elementwise).

    - ``"paper"``: ``log(1 + σ) = softplus(s/2)`` (SynDistNet, Eq. 8);
    - ``"omnidet"``: ``log(1 + σ²) = softplus(s)`` (the authors' public code, OmniDet's ``UncertaintyLoss``);
    - ``"kendall"``: ``log σ = s/2`` (Kendall et al., CVPR 2018, Sec. 3, with ``s`` as they recommend).

    Written with ``softplus`` of ``s``, each is exact for any ``s`` (no ``exp`` overflow, no ``log(1 + tiny)``
    loss of digits).

    Args:
        log_variance: ``s = log σ²``, any shape.
        form: one of :data:`FORMS`.

    Returns:
        ``r`` with the shape of ``log_variance``.
    """
    check_form(form)
    if form == "paper":
        return F.softplus(0.5 * log_variance)
    if form == "omnidet":
        return F.softplus(log_variance)
    return 0.5 * log_variance


def check_form(form) -> str:
    """Return ``form`` if it is one of :data:`FORMS`; raise ``ValueError`` naming it otherwise."""
    if form not in FORMS:
        raise ValueError(f"form: expected one of {', '.join(map(repr, FORMS))}, got {form!r}")
    return form


# %%
#| export
def optimal_sigma(loss, form: str = "paper") -> torch.Tensor:
    """The σ that minimises ``L/(2σ²) + r(σ)`` for a constant task loss ``L > 0``: the σ a task converges to.

    Setting the derivative in σ to zero, ``L/σ³ = r'(σ)``:

    - ``"paper"``: ``L = σ³/(1 + σ)``, the one positive root of ``σ³ − Lσ − L``, by Cardano's formula
      (trigonometric form where ``L > 27/4``); ``σ* ≈ 1.3247`` (the plastic number) at ``L = 1``;
    - ``"omnidet"``: ``2σ⁴ = L(1 + σ²)``, a quadratic in σ²: ``σ*² = (L + √(L² + 8L)) / 4``; ``σ* = 1`` at
      ``L = 1``;
    - ``"kendall"``: ``σ*² = L``.

    Args:
        loss: ``L > 0``, a number or a tensor (any shape).
        form: one of :data:`FORMS`.

    Returns:
        ``σ*`` (float64 for a number, the tensor's floating dtype otherwise), the shape of ``loss``.
    """
    check_form(form)
    L = loss if isinstance(loss, torch.Tensor) else torch.tensor(float(loss), dtype=torch.float64)
    check_positive("loss", L)
    check_finite("loss", L)
    L = L if L.is_floating_point() else L.to(torch.float64)
    if form == "kendall":
        return L.sqrt()
    if form == "omnidet":
        return ((L + (L * L + 8 * L).sqrt()) / 4).sqrt()
    # σ³ + pσ + q with p = q = −L; one real root while (q/2)² + (p/3)³ = L²/4 − L³/27 > 0, i.e. L < 27/4
    discriminant = L * L / 4 - L**3 / 27
    root = discriminant.clamp_min(0).sqrt()
    cardano = torch.pow(L / 2 + root, 1 / 3) + torch.sign(L / 2 - root) * torch.pow((L / 2 - root).abs(), 1 / 3)
    angle = torch.acos(torch.clamp(1.5 * torch.sqrt(3 / L), -1.0, 1.0)) / 3
    trigonometric = 2 * torch.sqrt(L / 3) * torch.cos(angle)
    return torch.where(discriminant > 0, cardano, trigonometric)


# %% [markdown]
# The check: optimise $\sigma$ alone — nothing else is learnt — on constant losses, for each form, and compare
# the $\sigma$ it finds with the closed form.

# %%
def optimise_sigma_alone(loss: float, form: str) -> float:
    """Minimise L/(2σ²) + r(σ) over s = log σ² by L-BFGS (float64); return σ."""
    s = torch.zeros((), dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([s], max_iter=100, tolerance_grad=1e-14, tolerance_change=1e-16,
                                  line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        total = loss * torch.exp(-s) / 2 + regulariser(s, form)
        total.backward()
        return total

    optimiser.step(closure)
    return float(torch.exp(s.detach() / 2))


for form in FORMS:
    for loss in (0.03, 0.3, 1.0, 3.0, 30.0):
        compare(f"{form}, L = {loss:g}: σ", optimise_sigma_alone(loss, form), optimal_sigma(loss, form), atol=1e-6)
compare("plastic number", optimal_sigma(1.0, "paper"), 1.324717957244746, atol=1e-12)

# %%
#| echo: false
sigma_grid = torch.logspace(-1.5, 1.2, 400, dtype=torch.float64)
fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
colours = dict(paper="C0", omnidet="C1", kendall="C2")
for ax, loss in zip(axes[:2], (1.0, 0.04)):
    for form in FORMS:
        total = loss / (2 * sigma_grid**2) + regulariser(torch.log(sigma_grid**2), form)
        best = float(optimal_sigma(loss, form))
        ax.plot(sigma_grid, total, color=colours[form], label=f"{form}: σ* = {best:.3f}")
        ax.plot(best, loss / (2 * best**2) + float(regulariser(torch.tensor(2 * math.log(best)), form)), "o",
                color=colours[form])
    ax.set(xscale="log", xlabel="σ", ylabel="L/(2σ²) + r(σ)", title=f"one task, constant loss L = {loss:g}",
           ylim=(-2, 4))
    ax.legend(fontsize=8)
loss_grid = torch.logspace(-3, 2, 200, dtype=torch.float64)
for form in FORMS:
    axes[2].loglog(loss_grid, optimal_sigma(loss_grid, form), color=colours[form], label=form)
axes[2].set(xlabel="constant task loss L", ylabel="σ*", title="σ*(L): slope ½ (kendall); for small L ⅓ (paper), ¼ (omnidet)")
axes[2].legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# The three agree on one thing: $\sigma^*$ grows with $L$, so the larger loss gets the smaller weight. They
# disagree on *how much*. What the network feels at the optimum is the weight $w^* = 1/(2\sigma^{*2})$, and the
# task's effective contribution $w^* L$:

# %%
print(f"{'L':>6s} " + "".join(f"{form + ': σ*, w*, w*·L':>30s}" for form in FORMS))
for loss in (0.01, 0.1, 1.0, 10.0):
    row = []
    for form in FORMS:
        sigma = float(optimal_sigma(loss, form))
        row.append(f"{sigma:9.3f} {1 / (2 * sigma**2):9.2f} {loss / (2 * sigma**2):9.3f}")
    print(f"{loss:6g} " + "".join(f"{r:>30s}" for r in row))

# %% [markdown]
# **Kendall's form normalises completely**: $w^* L = 1/2$ whatever $L$, so at the optimum every task
# contributes the same, and the gradient it sends is $\nabla L / (2L) = \tfrac12 \nabla \log L$ — the network
# minimises the sum of the *logs* of the task losses, which no change of units can unbalance. The two positive
# forms normalise only partly for small losses: the paper's $\sigma^* \approx L^{1/3}$ makes $w^* L \approx
# L^{1/3}/2$, OmniDet's $\sigma^* \approx (L/2)^{1/4}$ makes it $\approx \sqrt{L/2}$, so a loss 100 times smaller
# still counts 4.6 (paper) or 10 (OmniDet) times less. For large losses all three tend to $\sigma^{*2} \propto L$.
# With the distance loss of section 2 near 0.04, this is exactly the regime where the forms differ.
#
# ## 5 · Learning log σ², not σ
#
# The paper says "$\sigma$ is a learnable parameter", not how it is parametrised; OmniDet's code learns $\sigma$
# itself (initialised to 1); Kendall et al. learn $s = \log \sigma^2$, for numerical stability.
# Two reasons make the difference real. $\sigma = e^{s/2}$ is positive for every $s$, so no step can carry it
# through zero, where $1/(2\sigma^2)$ explodes (and $\log(1 + \sigma)$ is undefined below $-1$). And the gradient
# of the loss term in $s$ is $-L e^{-s}/2 = -wL$: an optimiser step of fixed size, as Adam's nearly is, changes
# $\sigma$ by a fixed *factor*, the same at $\sigma = 0.03$ as at $\sigma = 3$, while in $\sigma$ itself it moves
# by a fixed *amount* — too slow for a large $\sigma^*$, too coarse for a small one. Adam on one task whose
# loss is 0.001 (Kendall's form, $\sigma^* = 0.032$), from $\sigma = 1$:

# %%
def adam_on_sigma(loss: float, parameter: str, steps: int = 300, lr: float = 0.05) -> np.ndarray:
    """The σ trajectory of Adam on L/(2σ²) + log σ, learning σ itself or s = log σ²."""
    p = torch.tensor(1.0 if parameter == "sigma" else 0.0, requires_grad=True)
    optimiser = torch.optim.Adam([p], lr=lr)
    trajectory = []
    for _ in range(steps):
        sigma = p if parameter == "sigma" else torch.exp(p / 2)
        total = loss / (2 * sigma**2) + torch.log(sigma.abs())
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        trajectory.append(float(sigma.detach()))
    return np.array(trajectory)


direct, logvar = adam_on_sigma(1e-3, "sigma"), adam_on_sigma(1e-3, "log_variance")
target = float(optimal_sigma(1e-3, "kendall"))
print(f"σ* = {target:.4f}; learning σ: lowest σ {direct.min():.4f}, i.e. weight 1/(2σ²) "
      f"{(target / direct.min())**2:.0f}× its equilibrium; learning log σ²: lowest σ {logvar.min():.4f}")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(6.5, 3.2))
ax.semilogy(direct, label="Adam on σ (OmniDet's parameter)")
ax.semilogy(logvar, label="Adam on s = log σ² (this module)")
ax.axhline(target, color="grey", ls=":", label="σ* = √L")
ax.set(xlabel="step", ylabel="σ", title="one task, L = 0.001, Kendall's form, lr = 0.05")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %%
check(direct.min() < target / 2, "learning σ itself, Adam overshoots to below half of σ*")
check(logvar.min() > 0.95 * target, "learning log σ², σ approaches σ* from above without overshooting")

# %% [markdown]
# ### A rate of its own
#
# The parametrisation settles *where* a step takes σ; the learning rate settles *how far* it can go. Adam
# divides the running mean of the gradient by the root of its running square, so each step moves a parameter
# by about its learning rate at most, however large or small the gradient (Kingma and Ba, Sec. 2.1). Added to
# the network's optimiser in the same group, $s = \log\sigma^2$ therefore moves by at most the *sum of the
# learning rates* over training. The cell below adds them up along the paper's schedule (chapter 09's
# `learning_rate`: $10^{-4}$ for 12 epochs, $10^{-5}$ for 5), with WoodScape's roughly 8,000 training images at
# batch 20, and compares that with the distance $s$ must travel from $\sigma = 1$ to the σ* of a distance
# loss of 0.04, section 2's value.

# %%
from syndist.config import TrainConfig
from syndist.train import learning_rate, scheduled_steps

paper = TrainConfig()  # the paper's optimiser and schedule: lr 1e-4, 17 epochs, × 0.1 after 12
per_epoch = 8000 // paper.data.batch_size
total_steps = scheduled_steps(paper.schedule, per_epoch)
reach_shared = sum(learning_rate(paper, k, per_epoch) for k in range(total_steps))
reach_own = sum(learning_rate(paper, k, per_epoch, paper.optim.weighting_lr) for k in range(total_steps))
sigma_star = float(optimal_sigma(0.04, "paper"))
needed = abs(2 * math.log(sigma_star))
print(f"{total_steps} steps; |Δ log σ²| needed from σ = 1 to σ* = {sigma_star:.2f}: {needed:.2f}")
print(f"reachable at the network's rate (one group): {reach_shared:.2f}, i.e. σ down to "
      f"{math.exp(-reach_shared / 2):.2f} at best; at optim.weighting_lr = {paper.optim.weighting_lr:g}: {reach_own:.0f}")
check(reach_shared < needed < reach_own,
      "one shared rate cannot bring σ to σ* within the paper's schedule; σ's own rate can")

# %% [markdown]
# Even if every one of the paper's steps pushed $s$ the same way, one shared rate would leave σ far above its
# optimum when training ends: the weighting would still be nearly the plain sum it started as. That is why
# `syndist.train` gives the weights' $s$ (and the robust loss's α, for the same reason) their own parameter
# groups, at `optim.weighting_lr` and `optim.robust_lr` ($10^{-2}$ by default; `null` is the paper's single
# rate), decayed on the same schedule. The toy of section 2 does the same with its `weighting_lr`. Chapter 10
# plots where σ and α go in the ablation's runs.

# %% [markdown]
# ## 6 · The module
#
# `UncertaintyWeighting(tasks, form, init_sigma)` holds one $s = \log \sigma^2$ per task, initialised to
# $2 \log \sigma_0$, and returns $\sum_i e^{-s_i} L_i / 2 + r(s_i)$. Its interface is `FixedWeighting`'s
# (section 2): a `forward` from a dictionary task → scalar loss to the total, `sigmas()` and `weights()` for the
# log. A trainer therefore swaps the fixed weights for the uncertainty weighting by configuration, and adds
# the weighting's parameters (none for the fixed one) to its optimiser. Every task must be in the dictionary,
# and nothing else: a misspelt key is an error, not a task silently left out.


# %%
#| export
class UncertaintyWeighting(nn.Module):
    """Homoscedastic-uncertainty task weighting: ``Σ_i L_i / (2σ_i²) + r(σ_i)`` with a learnt σ per task.

    SynDistNet's Eq. 8 (``r = log(1 + σ)``, ``form="paper"``), the authors' public code (OmniDet,
    ``r = log(1 + σ²)``, ``form="omnidet"``) or Kendall et al.'s (``r = log σ``, ``form="kendall"``). For a
    constant loss ``L`` a task's σ settles at :func:`optimal_sigma` ``(L, form)``.

    Each task's σ is learnt as ``s = log σ²`` (the parameter ``log_variance``): σ = exp(s/2) is positive for
    every value of the parameter, and the loss term ``L·exp(−s)/2`` has the gradient ``−L·exp(−s)/2`` in
    ``s``, which an optimiser's step of fixed size turns into a *relative* change of σ, the same at σ = 0.01
    as at σ = 10. (OmniDet learns σ itself: its gradient ``−L/σ³`` explodes as σ → 0, and an Adam step of
    ``lr`` can carry a small σ through zero.) Add the module's parameters to the network's optimiser.

    Args:
        tasks: the task names, the keys of the losses passed to :meth:`forward`.
        form: the regulariser, one of :data:`FORMS`.
        init_sigma: the initial σ (> 0), one for every task or a mapping task → σ.

    Example:
        >>> weighting = UncertaintyWeighting(("distance", "semantic"), form="kendall")
        >>> total = weighting({"distance": torch.tensor(0.1), "semantic": torch.tensor(2.3)})
        >>> round(total.item(), 4)  # (0.1 + 2.3) / (2·1²) + 2·log 1
        1.2
        >>> {task: float(s) for task, s in weighting.sigmas().items()}
        {'distance': 1.0, 'semantic': 1.0}
    """

    def __init__(self, tasks: Sequence[str] = ("distance", "semantic"), form: str = "paper",
                 init_sigma: float | Mapping[str, float] = 1.0) -> None:
        super().__init__()
        self.tasks = _check_tasks(tasks)
        self.form = check_form(form)
        if isinstance(init_sigma, Mapping):
            if set(init_sigma) != set(self.tasks):
                raise ValueError(f"init_sigma: expected a σ for each of the tasks {list(self.tasks)}, "
                                 f"got {sorted(init_sigma)}")
            initial = [init_sigma[t] for t in self.tasks]
        else:
            initial = [init_sigma] * len(self.tasks)
        for task, sigma in zip(self.tasks, initial):
            check_positive(f"init_sigma[{task!r}]" if isinstance(init_sigma, Mapping) else "init_sigma", sigma)
            check_finite("init_sigma", sigma)
        self.log_variance = nn.Parameter(torch.tensor([2 * math.log(float(s)) for s in initial]))  # s = log σ²

    def forward(self, losses: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The weighted total ``Σ_i exp(−s_i)/2 · L_i + r(s_i)`` of ``losses`` (task → 0-dim tensor).

        Every task must be there, and no other; the result is a 0-dim tensor, differentiable in the losses
        and in ``log_variance``.
        """
        values = torch.stack(_check_losses(losses, self.tasks))  # T
        s = self.log_variance.to(values.device)
        weights = 0.5 * torch.exp(-s)  # 1/(2σ²)
        return (weights * values).sum() + regulariser(s, self.form).sum()

    def sigmas(self) -> dict[str, torch.Tensor]:
        """The current σ per task, ``exp(s/2)`` (0-dim tensors, detached)."""
        sigma = torch.exp(0.5 * self.log_variance.detach())
        return {task: sigma[i] for i, task in enumerate(self.tasks)}

    def weights(self) -> dict[str, torch.Tensor]:
        """The current weight ``1/(2σ²)`` of each task's loss (0-dim tensors, detached)."""
        weight = 0.5 * torch.exp(-self.log_variance.detach())
        return {task: weight[i] for i, task in enumerate(self.tasks)}

    def extra_repr(self) -> str:
        return f"tasks={self.tasks}, form={self.form!r}"


# %%
weighting = UncertaintyWeighting(("distance", "semantic"), form="paper", init_sigma=1.0)
print(weighting, {task: round(float(s), 4) for task, s in weighting.sigmas().items()})
losses = {"distance": torch.tensor(0.04), "semantic": torch.tensor(0.5)}
compare("Eq. 8 at σ = 1", weighting(losses).detach(), (0.04 + 0.5) / 2 + 2 * math.log(2), atol=1e-6)
try:
    weighting({"distance": torch.tensor(0.04), "semantics": torch.tensor(0.5)})
except ValueError as error:
    print("ValueError:", error)

# %% [markdown]
# ## 7 · Two tasks, four weightings
#
# The same network, the same initial weights and the same batches as the plain sum of section 2, now with
# each form of the uncertainty weighting, all starting from $\sigma = 1$ (the $\sigma$'s learn with a larger
# rate than the network, $5 \cdot 10^{-2}$ against $5 \cdot 10^{-3}$, so that they settle within the 160 steps).

# %%
runs = {"fixed (sum)": (fixed_net, fixed_history)}
for form in FORMS:
    run_start = time.perf_counter()
    runs[form] = train_two_tasks(UncertaintyWeighting(form=form))
    print(f"{form}: 160 steps in {time.perf_counter() - run_start:.1f} s")

# %%
#| echo: false
fig, axes = plt.subplots(2, 2, figsize=(12, 6.4))
tail = slice(-40, None)
for (name, (_, history)), colour in zip(runs.items(), ("grey", "C0", "C1", "C2")):
    for ax, task in zip(axes[0], ("distance", "semantic")):
        ax.plot(history[f"sigma_{task}"], color=colour, label=name)
        if name in FORMS:  # where σ would settle for the run's recent mean loss
            ax.axhline(float(optimal_sigma(history[task][tail].mean(), name)), color=colour, ls=":", lw=1)
    axes[1, 0].semilogy(smooth(history["distance"]), color=colour, label=f"{name}: distance")
    axes[1, 0].semilogy(smooth(history["semantic"]), color=colour, ls="--")
    axes[1, 1].plot(np.arange(0, 160, 10), history["share"], "o-", color=colour, label=name)
axes[0, 0].set(title="σ₁ (distance); dotted: σ* of the last 40 steps' mean loss", xlabel="step", ylabel="σ₁")
axes[0, 1].set(title="σ₂ (semantic); the fixed sum is σ = 1/√2", xlabel="step", ylabel="σ₂")
axes[1, 0].set(title="task losses (solid: distance, dashed: semantic)", xlabel="step", ylabel="loss")
axes[1, 1].set(title="distance's share of the weighted gradient on the shared layers", xlabel="step",
               ylim=(0, 1))
axes[1, 1].axhline(0.5, color="grey", lw=0.8, ls=":")
for ax in axes.flat:
    ax.legend(fontsize=7)
fig.tight_layout()
plt.show()

# %%
results = {}
print(f"{'weighting':>12s} {'L_dist':>8s} {'L_ce':>7s} {'σ₁':>7s} {'σ₂':>7s} {'w₁/w₂ = σ₂²/σ₁²':>16s}")
for name, (_, history) in runs.items():
    r = results[name] = dict(loss_1=history["distance"][tail].mean(), loss_2=history["semantic"][tail].mean(),
                             sigma_1=history["sigma_distance"][-1], sigma_2=history["sigma_semantic"][-1])
    print(f"{name:>12s} {r['loss_1']:8.4f} {r['loss_2']:7.3f} {r['sigma_1']:7.3f} {r['sigma_2']:7.3f} "
          f"{(r['sigma_2'] / r['sigma_1'])**2:16.2f}")
print("(losses: mean of the last 40 steps; σ: after the last step)")

# %%
for form in FORMS:
    r = results[form]
    check(r["sigma_1"] < 0.6 * r["sigma_2"], f"{form}: σ₁ = {r['sigma_1']:.3f} ends far below σ₂ = {r['sigma_2']:.3f}")
    for task, sigma, loss in (("distance", r["sigma_1"], r["loss_1"]), ("semantic", r["sigma_2"], r["loss_2"])):
        compare(f"{form}: {task} σ vs σ*(mean loss)", sigma, float(optimal_sigma(loss, form)), atol=0, rtol=0.05)
    check(r["loss_1"] < 0.9 * results["fixed (sum)"]["loss_1"],
          f"{form}: the distance loss ends {100 * (1 - r['loss_1'] / results['fixed (sum)']['loss_1']):.0f} % "
          f"below the plain sum's")
ratio = {form: (results[form]["sigma_2"] / results[form]["sigma_1"]) ** 2 for form in FORMS}
check(ratio["kendall"] > ratio["paper"] > ratio["omnidet"] > 1,
      "the weight ratio w₁/w₂ grows most with Kendall's form, then the paper's, then OmniDet's")

# %% [markdown]
# **What the run shows.** Within a few dozen steps each $\sigma$ finds the value that section 4 predicts for
# its task's current loss (the dotted lines), and then follows the loss down: $\sigma_2$ first rises, because
# the cross-entropy starts at $\ln 10 \approx 2.3$, then falls with it. The distance task's weight
# grows: $w_1/w_2 = \sigma_2^2/\sigma_1^2$ starts at 1 and ends several times larger, in the order section 4
# predicts — Kendall's form, which normalises completely, furthest, then the paper's, then OmniDet's — and the
# distance task's share of the gradient on the shared layers rises above the plain sum's. (Adam's steps do not
# depend on the overall scale of the total, only on the ratio of the weights: that ratio is what the weighting
# learns.) The distance loss ends lower than with the plain sum and the cross-entropy somewhat higher: this
# small network has little capacity to share, and the weighting moves the balance between the tasks towards
# distance. Whether that balance also gives the better distance on unseen drives is a question for a full
# training run, not for 160 steps on 48 frames.
#
# **The paper's remark, explained.** "$\sigma_1$ tied to distance estimation is quite low compared to
# $\sigma_2$": here too, with each form. Section 4 says why, and the reason is less about which task is the
# more *certain* than about units. $\sigma^*$ is a function of the loss level alone, and the distance loss — an L1 on a sigmoid
# that spans 100 m, or the paper's photometric error of intensities in $[0, 1]$ — is an order of magnitude
# below a cross-entropy in nats. Measure the same distance error in metres and the order flips:

# %%
for form in FORMS:
    r = results[form]
    in_metres = float(optimal_sigma(A_METRES * r["loss_1"], form))
    print(f"{form:>8s}: σ₁* with the distance loss in metres ({A_METRES * r['loss_1']:.2f} m) = {in_metres:.2f}, "
          f"σ₂ = {r['sigma_2']:.2f}")
check(all(float(optimal_sigma(A_METRES * results[f]["loss_1"], f)) > results[f]["sigma_2"] for f in FORMS),
      "with the distance loss in metres, σ₁ would end above σ₂ for every form")
print(f"chapter ran in {time.perf_counter() - chapter_start:.0f} s")

# %% [markdown]
# So a small $\sigma_1$ says "the distance loss is small in its units", and the weighting's job is precisely to
# undo that: it is what makes a photometric error and a cross-entropy commensurable. The form decides how
# thoroughly: Kendall's $\log\sigma$ completely (every task's weighted loss $\to 1/2$), the paper's
# $\log(1 + \sigma)$ and OmniDet's $\log(1 + \sigma^2)$ partly, in exchange for a total that is never negative.
#
# ## Summary
#
# - The semantic loss is the paper's Eq. 4, written with `log_softmax` and `gather` (the printed form is NaN
#   for confident logits), with optional class weights — ENet's $1/\ln(1.02 + p_s)$, as OmniDet uses for
#   WoodScape — and an ignored label; it equals `F.cross_entropy`'s weighted mean.
# - Two losses of different units and speeds, summed, let the larger one steer the shared layers.
# - Homoscedastic uncertainty (Kendall et al.) weighs each task by $1/(2\sigma^2)$ with a learnt $\sigma$ and a
#   regulariser $r(\sigma)$. For a constant loss $L$, $\sigma^*$ solves $L/\sigma^3 = r'(\sigma)$: $\sigma^{*2} = L$
#   (Kendall, $\log\sigma$), $L = \sigma^3/(1 + \sigma)$ (the paper, $\log(1+\sigma)$; the plastic number at
#   $L = 1$), $2\sigma^4 = L(1 + \sigma^2)$ (OmniDet, $\log(1+\sigma^2)$; 1 at $L = 1$). Only Kendall's form
#   makes the weighted loss independent of units.
# - Learn $s = \log\sigma^2$: positive $\sigma$ by construction, steps that are relative changes of $\sigma$.
#   Give it a learning rate of its own: Adam moves it by about the rate per step, and at the network's rate the
#   paper's whole schedule cannot carry σ to its optimum.
# - `UncertaintyWeighting(tasks, form, init_sigma)` and `FixedWeighting(weights)` share one interface; in a
#   two-task run every form ends with $\sigma_1$ (distance) far below $\sigma_2$ (segmentation), as in the
#   paper, because the distance loss is the smaller number, and ends with a lower distance loss than the plain
#   sum (and a somewhat higher cross-entropy): the weighting moves the balance towards the smaller loss.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021. Sec. 3.2 (Eq. 4, the cross-entropy), Sec. 3.5 (Eq. 8, the joint optimisation),
#   Table 1 (the multi-task ablation).
# - A. Kendall, Y. Gal, R. Cipolla. *Multi-Task Learning Using Uncertainty to Weigh Losses for Scene Geometry
#   and Semantics.* CVPR 2018. Sec. 3 (the Gaussian and Boltzmann likelihoods, the joint loss, learning
#   $\log\sigma^2$).
# - V. Ravi Kumar et al. *OmniDet: Surround View Cameras Based Multi-Task Visual Perception Network for
#   Autonomous Driving.* IEEE RA-L 2021; code in github.com/valeoai/WoodScape (`omnidet/losses/mtl_losses.py`:
#   $\log(1 + \sigma^2)$, $\sigma$ learnt directly from 1; `omnidet/train_semantic.py` and
#   `omnidet/train_utils/compute_class_weights.py`: the ENet class weights).
# - A. Paszke, A. Chaurasia, S. Kim, E. Culurciello. *ENet: A Deep Neural Network Architecture for Real-Time
#   Semantic Segmentation.* arXiv:1606.02147, 2016 (the class weights $1/\ln(c + p)$).
# - D. P. Kingma, J. Ba. *Adam: A Method for Stochastic Optimization.* ICLR 2015. Sec. 2.1 (the effective
#   step is bounded by about the learning rate).
#
# ## Exercise
#
# `exercises/08_multitask_weighting.py`: write the paper's one-task total and find its optimal $\sigma$ by
# Newton's method, without Cardano's formula.
