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
# # 09 · Training SynDistNet
#
# Chapters 01 to 08 built the parts: the fisheye camera, the synthetic world, view synthesis, the
# photometric objective, the encoder, the semantically guided decoder, the dynamic-object mask and the
# multi-task weighting. This chapter makes them **learn**. It builds
#
# 1. the optimiser the paper uses, *Ranger* (RAdam inside Lookahead), written out and checked against a
#    plain-numpy reference;
# 2. the evaluation metrics of Eigen et al. with the paper's caps (40 m fisheye, 80 m KITTI) and mIoU;
# 3. the **training step**, one function to read from a batch of frames to an update, every ablation of
#    the paper a field of one typed configuration;
# 4. what makes it a tool: complete checkpoints that resume exactly, the `syndist train`, `evaluate` and
#    `predict` commands, several processes with `torchrun`;
#
# and trains SynDistNet on the synthetic world, first for a minute here, then for ten in `make demo`.
#
# It exports `syndist.optim`, `syndist.metrics` and `syndist.train`.

# %%
#| hide
import math
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.grading import check, compare

torch.manual_seed(0)

# %% [markdown]
# ## 1 · Ranger: RAdam inside Lookahead
#
# The paper replaces FisheyeDistanceNet's Adam by *Ranger* (§ Implementation details): RAdam (Liu et al.,
# 2020) inside Lookahead (Zhang et al., 2019), with a learning rate of $10^{-4}$ for 12 epochs and
# $10^{-5}$ for the last 5 of 17.
#
# **RAdam.** Adam divides the first moment $\hat m_t$ by the root of the second, $\sqrt{\hat v_t}$. In the
# first steps $\hat v_t$ is an average over a handful of gradients, and its variance is large: a few
# unlucky steps are huge. Warm-up (a small learning rate at first) is the usual cure. RAdam computes how
# many gradients the exponential average effectively holds, $\rho_t = \rho_\infty - 2t\beta_2^t/(1-\beta_2^t)$
# with $\rho_\infty = 2/(1-\beta_2) - 1$, and
#
# $$\theta_t = \theta_{t-1} - \eta\,\hat m_t \cdot \begin{cases} r_t\,\sqrt{1-\beta_2^t}\,/\,(\sqrt{v_t}+\epsilon)
#   & \rho_t > 5,\\ 1 & \text{otherwise,}\end{cases}\qquad
#   r_t = \sqrt{\frac{(\rho_t-4)(\rho_t-2)\,\rho_\infty}{(\rho_\infty-4)(\rho_\infty-2)\,\rho_t}}.$$
#
# While the variance of the adaptive term is not defined ($\rho_t \le 5$: the first five steps at
# $\beta_2 = 0.999$), RAdam is plain **momentum SGD**; then the rectifier $r_t$ grows from about 0 to 1: an
# automatic warm-up. We use torch's `RAdam`; the test below checks it against the formula.
#
# **Lookahead.** Keep a second, *slow* copy $\phi$ of the weights, starting at $\theta_0$. Let the inner
# optimiser take $k$ *fast* steps from $\phi$; then move the slow weights a fraction $\alpha$ of the way to the
# fast ones and restart the fast ones there:
#
# $$\phi \leftarrow \phi + \alpha\,(\theta - \phi), \qquad \theta \leftarrow \phi \qquad \text{every } k \text{ steps.}$$
#
# The fast steps explore; the slow average keeps what they agree on. Ranger's usual $k = 6$, $\alpha = 0.5$, and
# RAdam's $\beta = (0.95, 0.999)$, $\epsilon = 10^{-5}$ are the defaults here. Lookahead is twenty lines, and
# its slow weights are part of its `state_dict`: a resumed run continues on the same slow weights.

# %%
#| export optim
"""Ranger (chapter 09): RAdam (Liu et al., ICLR 2020) inside Lookahead (Zhang et al., NeurIPS 2019), the
optimiser SynDistNet is trained with.

``Lookahead`` wraps any ``torch.optim.Optimizer``; ``Ranger`` is torch's ``RAdam`` with Ranger's
β = (0.95, 0.999) and ε = 1e-5 inside it.
"""

from collections.abc import Iterable

import torch


class Lookahead:
    """Lookahead: ``k`` fast steps of an inner optimiser, then ``φ ← φ + α(θ − φ)``, ``θ ← φ``.

    The slow weights ``φ`` start at the parameters' values when the ``Lookahead`` is built (``θ₀``) and
    are synchronised every ``k`` calls of :meth:`step`. The learning rate and every other setting live in
    the inner optimiser's ``param_groups``, which ``Lookahead.param_groups`` is (the same list).

    Args:
        optimizer: the inner ("fast") optimiser, e.g. ``torch.optim.RAdam``.
        k: fast steps per synchronisation (≥ 1).
        alpha: slow step size, in (0, 1].

    Example:
        >>> w = torch.nn.Parameter(torch.tensor([1.0]))
        >>> opt = Lookahead(torch.optim.SGD([w], lr=0.1), k=2, alpha=0.5)
        >>> for _ in range(2):
        ...     opt.zero_grad(); (w ** 2 / 2).sum().backward(); opt.step()
        >>> round(float(w), 4)  # fast: 1 → 0.9 → 0.81; slow: 1 + 0.5·(0.81 − 1)
        0.905
    """

    def __init__(self, optimizer: torch.optim.Optimizer, k: int = 6, alpha: float = 0.5) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k: expected an integer ≥ 1, got {k!r}")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha: expected 0 < alpha ≤ 1, got {alpha!r}")
        self.optimizer = optimizer
        self.k = k
        self.alpha = alpha
        self.fast_steps = 0
        self.slow = [[p.detach().clone() for p in group["params"]] for group in optimizer.param_groups]

    @property
    def param_groups(self) -> list[dict]:
        return self.optimizer.param_groups

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.optimizer.zero_grad(set_to_none=set_to_none)

    @torch.no_grad()
    def synchronise(self) -> None:
        """``φ ← φ + α(θ − φ)``, then ``θ ← φ``, for every parameter."""
        for group, slow in zip(self.optimizer.param_groups, self.slow):
            for p, phi in zip(group["params"], slow):
                phi.add_(p.detach() - phi, alpha=self.alpha)
                p.copy_(phi)

    def step(self, closure=None):
        """One fast step of the inner optimiser; every ``k``-th also synchronises the slow weights."""
        loss = self.optimizer.step(closure)
        self.fast_steps += 1
        if self.fast_steps % self.k == 0:
            self.synchronise()
        return loss

    def state_dict(self) -> dict:
        """The inner optimiser's state, the slow weights and the step count (tensors and numbers only)."""
        return {"inner": self.optimizer.state_dict(), "slow": [[phi.clone() for phi in s] for s in self.slow],
                "fast_steps": self.fast_steps, "k": self.k, "alpha": self.alpha}

    def load_state_dict(self, state: dict) -> None:
        shapes = [[tuple(phi.shape) for phi in s] for s in self.slow]
        given = [[tuple(phi.shape) for phi in s] for s in state["slow"]]
        if shapes != given:
            raise ValueError(f"state['slow']: expected slow weights of shapes {shapes}, got {given}")
        self.optimizer.load_state_dict(state["inner"])
        with torch.no_grad():
            for slow, saved in zip(self.slow, state["slow"]):
                for phi, value in zip(slow, saved):
                    phi.copy_(value)
        self.fast_steps, self.k, self.alpha = int(state["fast_steps"]), int(state["k"]), float(state["alpha"])


class Ranger(Lookahead):
    """Ranger: ``torch.optim.RAdam`` (β = (0.95, 0.999), ε = 1e-5) inside :class:`Lookahead` (k = 6, α = 0.5).

    Args:
        params: parameters or parameter groups, as for any torch optimiser.
        lr: learning rate η (the paper's 1e-4).
        betas: RAdam's (β₁, β₂).
        eps: RAdam's ε, added to ``√v``.
        weight_decay: L2 penalty added to the gradient (RAdam's, not decoupled).
        k, alpha: Lookahead's synchronisation period and slow step size.
    """

    def __init__(self, params: Iterable, lr: float = 1e-4, betas: tuple[float, float] = (0.95, 0.999),
                 eps: float = 1e-5, weight_decay: float = 0.0, k: int = 6, alpha: float = 0.5) -> None:
        if not lr > 0:
            raise ValueError(f"lr: expected > 0, got {lr!r}")
        radam = torch.optim.RAdam(params, lr=lr, betas=tuple(betas), eps=eps, weight_decay=weight_decay)
        super().__init__(radam, k=k, alpha=alpha)


# %% [markdown]
# The check: a quadratic $f(\theta) = \tfrac12(\theta - c)^\top A(\theta - c)$, RAdam and Lookahead written
# again in plain numpy from the formulas above, 20 steps, the same trajectory.

# %%
from syndist.optim import Lookahead, Ranger


def numpy_ranger(theta, grad, steps, lr, betas=(0.95, 0.999), eps=1e-5, k=6, alpha=0.5):
    """RAdam + Lookahead from the formulas, in numpy: the independent reference."""
    b1, b2 = betas
    m, v, slow = np.zeros_like(theta), np.zeros_like(theta), theta.copy()
    rho_inf = 2 / (1 - b2) - 1
    for t in range(1, steps + 1):
        g = grad(theta)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1**t)
        rho = rho_inf - 2 * t * b2**t / (1 - b2**t)
        if rho > 5:
            r = math.sqrt((rho - 4) * (rho - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho))
            theta = theta - lr * m_hat * r * math.sqrt(1 - b2**t) / (np.sqrt(v) + eps)
        else:
            theta = theta - lr * m_hat  # the first steps: momentum SGD
        if t % k == 0:
            slow = slow + alpha * (theta - slow)
            theta = slow.copy()
    return theta


rng = np.random.default_rng(0)
A = np.diag([1.0, 4.0, 0.25])
c = np.array([1.0, -2.0, 0.5])
theta0 = rng.normal(size=3)
param = torch.nn.Parameter(torch.tensor(theta0))
ranger = Ranger([param], lr=0.05)
for _ in range(20):
    ranger.zero_grad()
    (0.5 * (param - torch.tensor(c)) @ torch.tensor(A) @ (param - torch.tensor(c))).backward()
    ranger.step()
compare("Ranger, 20 steps on a quadratic", param.detach(), numpy_ranger(theta0, lambda t: A @ (t - c), 20, 0.05),
        atol=1e-10, rtol=1e-8)

# %% [markdown]
# ## 2 · The metrics, with the paper's caps
#
# The paper reports the measures of Eigen et al. (2014) for distance: with $d$ the ground truth and
# $\hat d$ the prediction over the valid pixels of an image,
#
# $$\text{Abs Rel} = \tfrac1N\sum \tfrac{|\hat d - d|}{d},\quad \text{Sq Rel} = \tfrac1N\sum \tfrac{(\hat d - d)^2}{d},\quad
# \text{RMSE} = \sqrt{\tfrac1N\sum(\hat d - d)^2},\quad \text{RMSE}_{\log} = \sqrt{\tfrac1N\sum(\log\hat d - \log d)^2},$$
#
# and the fractions of pixels with $\max(\hat d/d, d/\hat d) < 1.25^n$, $n = 1, 2, 3$ ($\delta_1, \delta_2, \delta_3$).
# Valid pixels have a ground truth in $(10^{-3}, d_{\max}]$ with $d_{\max}$ = 40 m on WoodScape (Tables 2–4) and
# 80 m on KITTI (Table 5); the prediction is clamped to the same range. Each image gets its measures, and
# the dataset's are their mean over images (as monodepth2 reports KITTI). The paper's own models are
# *scale-aware* (speed × time): they are evaluated without the per-image median scaling that scale-less
# methods need, which is an option (`median_scaling=True`). A `mask` restricts the measures to a subset of
# pixels: Abs Rel on the pixels of moving objects is chapter 07's measure. Segmentation is measured by the
# intersection over union per class, from a confusion matrix summed over the dataset, and its mean mIoU.

# %%
#| export metrics
"""Evaluation measures (chapter 09): Eigen et al.'s distance errors with the paper's caps, mIoU, and
accumulators that sum them over a dataset (and across processes).
"""

from typing import NamedTuple

import torch
import torch.distributed as dist

from syndist.validation import check_positive, check_shape

DISTANCE_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Names of :func:`distance_metrics`' entries, in the paper's table order (``a1`` is δ < 1.25)."""
MIN_DISTANCE = 1e-3
"""Ground truth at or below this (metres) is "no value"; predictions are clamped to at least this."""
FISHEYE_CAP = 40.0
"""Metres: WoodScape distances are capped at 40 m for evaluation (paper, Tables 2–4)."""
KITTI_CAP = 80.0
"""Metres: KITTI depths are capped at 80 m (paper, Table 5)."""


def per_image_distance_metrics(pred: torch.Tensor, gt: torch.Tensor, max_distance: float,
                               mask: torch.Tensor | None = None,
                               median_scaling: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigen et al.'s seven measures for each image of a batch.

    Args:
        pred: ``B×1×H×W`` predicted distance (or depth), metres.
        gt: ``B×1×H×W`` ground truth, metres; ``≤ 1e-3`` means no value.
        max_distance: the cap, metres: pixels with ``gt > max_distance`` are not counted and ``pred`` is
            clamped to ``[1e-3, max_distance]``.
        mask: optional ``B×1×H×W`` bool, the pixels to measure (e.g. moving objects).
        median_scaling: multiply each prediction by ``median(gt) / median(pred)`` over its valid pixels
            (for scale-less methods), before clamping.

    Returns:
        ``(values, counted)``: ``B×7`` float64 measures in :data:`DISTANCE_METRICS` order (NaN for an image
        without a valid pixel) and ``B`` bool, the images that had one.
    """
    sizes = check_shape("pred", pred, "B×1×H×W")
    check_shape("gt", gt, "B×1×H×W", sizes)
    check_positive("max_distance", max_distance)
    valid = (gt > MIN_DISTANCE) & (gt <= max_distance)
    if mask is not None:
        check_shape("mask", mask, "B×1×H×W", sizes)
        valid = valid & mask.bool()
    rows = []
    for b in range(sizes["B"]):
        d, p = gt[b][valid[b]].double(), pred[b][valid[b]].double()
        if d.numel() == 0:
            rows.append(torch.full((7,), float("nan"), dtype=torch.float64))
            continue
        if median_scaling:
            p = p * (d.median() / p.median())
        p = p.clamp(MIN_DISTANCE, max_distance)
        ratio = torch.maximum(p / d, d / p)
        rows.append(torch.stack([
            ((p - d).abs() / d).mean(), ((p - d) ** 2 / d).mean(), ((p - d) ** 2).mean().sqrt(),
            ((p.log() - d.log()) ** 2).mean().sqrt(), (ratio < 1.25).double().mean(),
            (ratio < 1.25**2).double().mean(), (ratio < 1.25**3).double().mean()]))
    values = torch.stack(rows)
    return values, ~values[:, 0].isnan()


def distance_metrics(pred: torch.Tensor, gt: torch.Tensor, max_distance: float, mask: torch.Tensor | None = None,
                     median_scaling: bool = False) -> dict[str, float]:
    """``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` of a batch: each image's, averaged over the images
    that have a valid pixel (see :func:`per_image_distance_metrics` for the arguments).

    Returns:
        A dict of floats (NaN when no image has a valid pixel), and ``"images"``, how many were averaged.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 10.0)
        >>> distance_metrics(gt * 1.1, gt, 40.0)["abs_rel"]  # 10 % too far everywhere
        0.1...
    """
    values, counted = per_image_distance_metrics(pred, gt, max_distance, mask, median_scaling)
    mean = values[counted].mean(dim=0) if counted.any() else values[0]
    out = {name: float(v) for name, v in zip(DISTANCE_METRICS, mean)}
    out["images"] = int(counted.sum())
    return out


class IoU(NamedTuple):
    """What :func:`mean_iou` returns: ``miou`` (a float, the mean over classes present in prediction or
    ground truth) and ``per_class`` (``num_classes`` float64, NaN for a class absent from both)."""

    miou: float
    per_class: torch.Tensor


def confusion_matrix(pred: torch.Tensor, gt: torch.Tensor, num_classes: int,
                     ignore_index: int | None = None) -> torch.Tensor:
    """``num_classes×num_classes`` int64 counts, row = ground-truth class, column = predicted class.

    Args:
        pred, gt: int64 labels of the same shape (``B×H×W``); ``gt == ignore_index`` pixels are not counted.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"pred: expected the shape of gt {tuple(gt.shape)}, got {tuple(pred.shape)}")
    keep = (gt >= 0) & (gt < num_classes)
    if ignore_index is not None:
        keep = keep & (gt != ignore_index)
    index = gt[keep].long() * num_classes + pred[keep].long().clamp(0, num_classes - 1)
    return torch.bincount(index, minlength=num_classes * num_classes).view(num_classes, num_classes).cpu()


def iou_from_confusion(confusion: torch.Tensor) -> IoU:
    """Per-class ``TP / (TP + FP + FN)`` and their mean over the classes that occur."""
    confusion = confusion.double()
    tp = confusion.diagonal()
    union = confusion.sum(0) + confusion.sum(1) - tp
    per_class = torch.where(union > 0, tp / union.clamp_min(1), torch.full_like(tp, float("nan")))
    present = ~per_class.isnan()
    return IoU(float(per_class[present].mean()) if present.any() else float("nan"), per_class)


def mean_iou(pred: torch.Tensor, gt: torch.Tensor, num_classes: int, ignore_index: int | None = None) -> IoU:
    """Intersection over union per class, and their mean, over all the pixels given.

    Args:
        pred: ``B×H×W`` int64 predicted classes (e.g. ``logits.argmax(1)``).
        gt: ``B×H×W`` int64 ground-truth classes.
        num_classes: the number of classes ``S``.
        ignore_index: a ground-truth label not to count (e.g. 0, WoodScape's void), or ``None``.

    Returns:
        An :class:`IoU` ``(miou, per_class)``.
    """
    return iou_from_confusion(confusion_matrix(pred, gt, num_classes, ignore_index))


def _all_reduce(tensor: torch.Tensor) -> torch.Tensor:
    """Sum a CPU tensor over the processes of a ``torch.distributed`` run (itself when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return tensor
    moved = tensor.to("cuda" if dist.get_backend() == "nccl" else "cpu")
    dist.all_reduce(moved)
    return moved.cpu()


class DistanceAccumulator:
    """Sums per-image distance measures over a dataset; :meth:`compute` gives their means.

    Args:
        max_distance, median_scaling: as for :func:`distance_metrics`.
    """

    def __init__(self, max_distance: float, median_scaling: bool = False) -> None:
        self.max_distance, self.median_scaling = max_distance, median_scaling
        self.sums = torch.zeros(7, dtype=torch.float64)
        self.images = 0

    def update(self, pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        values, counted = per_image_distance_metrics(pred.detach().cpu(), gt.detach().cpu(), self.max_distance,
                                                     None if mask is None else mask.cpu(), self.median_scaling)
        self.sums += values[counted].sum(dim=0)
        self.images += int(counted.sum())

    def compute(self) -> dict[str, float]:
        """The means over every image seen (in every process of a distributed run)."""
        total = _all_reduce(torch.cat([self.sums, torch.tensor([float(self.images)], dtype=torch.float64)]))
        images = int(total[-1])
        mean = total[:-1] / images if images else torch.full((7,), float("nan"))
        out = {name: float(v) for name, v in zip(DISTANCE_METRICS, mean)}
        out["images"] = images
        return out


class ConfusionAccumulator:
    """Sums the confusion matrix over a dataset; :meth:`compute` gives the :class:`IoU`."""

    def __init__(self, num_classes: int, ignore_index: int | None = None) -> None:
        self.num_classes, self.ignore_index = num_classes, ignore_index
        self.confusion = torch.zeros(num_classes, num_classes, dtype=torch.int64)

    def update(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        self.confusion += confusion_matrix(pred.detach(), gt.detach(), self.num_classes, self.ignore_index)

    def compute(self) -> IoU:
        return iou_from_confusion(_all_reduce(self.confusion.clone()))


# %% [markdown]
# A check against the definition, pixel by pixel in plain Python for one small image:

# %%
from syndist.metrics import distance_metrics, mean_iou

g = torch.Generator().manual_seed(0)
gt = torch.rand(1, 1, 4, 5, generator=g) * 50  # some beyond the 40 m cap
pred = gt * (0.7 + 0.6 * torch.rand(1, 1, 4, 5, generator=g))
pairs = [(float(p), float(d)) for p, d in zip(pred.flatten(), gt.flatten()) if 1e-3 < d <= 40]
pairs = [(min(max(p, 1e-3), 40.0), d) for p, d in pairs]
abs_rel = sum(abs(p - d) / d for p, d in pairs) / len(pairs)
a1 = sum(max(p / d, d / p) < 1.25 for p, d in pairs) / len(pairs)
got = distance_metrics(pred, gt, 40.0)
compare("Abs Rel against a loop", got["abs_rel"], abs_rel, atol=1e-12, rtol=1e-12)
compare("δ<1.25 against a loop", got["a1"], a1, atol=1e-12, rtol=1e-12)

# %% [markdown]
# ## 3 · One configuration for every run
#
# A run is described by one frozen `TrainConfig`: sections for the data, the network (chapter 06's
# `SynDistNetConfig`), the objective (chapter 04's `LossConfig`), the mask, the multi-task weighting, the
# optimiser, the schedule and the run itself. Each field carries its reason; the defaults are the paper's.

# %%
#| default_exp train
#| export
"""Training SynDistNet (chapter 09): the configuration, the data, the training step, checkpoints, the loop,
evaluation and prediction, on one process or several (``torchrun``).

One process on the CPU::

    syndist train --config configs/laptop.yaml --out runs/laptop

Several GPUs on one machine (``torchrun`` sets ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE``; the global batch
``data.batch_size`` stays the same whatever the number of processes)::

    torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config configs/woodscape.yaml --out runs/ws

The same on CPUs (gloo): ``--set run.device=cpu``.
"""

import dataclasses
import json
import math
import os
import random
import sys
import time
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from syndist.geometry import invert_pose, pose_to_neighbour, view_synthesis
from syndist.losses import (
    LossConfig,
    PhotometricLoss,
    distance_consistency_loss,
    multiscale_smoothness_loss,
    rescale_translation,
    total_loss,
    velocity_loss,
)
from syndist.metrics import FISHEYE_CAP, KITTI_CAP, ConfusionAccumulator, DistanceAccumulator
from syndist.models.decoders import range_from_sigmoid
from syndist.models.pose import PoseNet
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig
from syndist.optim import Ranger


@dataclass(frozen=True)
class DataConfig:
    """Where the frames come from and how they are batched."""

    source: Literal["synthetic", "woodscape", "kitti"] = field(default="synthetic", metadata={
        "help": "'synthetic' (rendered on the fly, or a `syndist generate` folder given as root), "
                "'woodscape' or 'kitti' (a dataset folder, the readers of chapter 02)"})
    root: str | None = field(default=None, metadata={
        "help": "dataset folder (WoodScape or KITTI layout); for 'synthetic', None renders pairs on the fly"})
    train_split: str = field(default="train", metadata={"help": "split file of the training samples (root/NAME.txt)"})
    val_split: str = field(default="val", metadata={"help": "split file of the validation samples"})
    width: int = field(default=512, metadata={"help": "network input width (pixels, divisible by 32)"})
    height: int = field(default=256, metadata={"help": "network input height (pixels, divisible by 32)"})
    batch_size: int = field(default=20, metadata={
        "help": "global batch: images per update, summed over processes and accumulation steps"})
    micro_batch_size: int | None = field(default=None, metadata={
        "help": "images per forward pass and process (None: the global batch over the process count); "
                "the rest is gradient accumulation"})
    workers: int | None = field(default=None, metadata={
        "help": "DataLoader worker processes (None: chosen so that threads and workers fit the cores)"})
    cameras: tuple[str, ...] = field(default=("FV", "MVL", "MVR", "RV"), metadata={
        "help": "WoodScape cameras to train on"})
    crop: bool = field(default=True, metadata={"help": "crop WoodScape's ego-vehicle parts before resizing"})
    synthetic_pairs: int = field(default=2000, metadata={
        "help": "on-the-fly synthetic source: distinct seeded samples per epoch"})
    synthetic_val_pairs: int = field(default=32, metadata={"help": "on-the-fly synthetic source: validation samples"})
    synthetic_seed: int = field(default=0, metadata={"help": "seed of the first on-the-fly synthetic world"})
    use_next_frame: bool = field(default=True, metadata={
        "help": "use frame t+1 as a second source when the data has it (KITTI, on-the-fly synthetic)"})
    color_augmentation: bool = field(default=True, metadata={
        "help": "jitter brightness, contrast, saturation and hue of the network's inputs (losses see the originals)"})
    augmentation_strength: float = field(default=0.2, metadata={
        "help": "jitter range: factors in [1 − s, 1 + s], hue shifts in [−s/4, s/4] turns"})
    max_distance: float | None = field(default=None, metadata={
        "help": "evaluation cap, metres (None: 40 fisheye, 80 KITTI, as in the paper)"})


@dataclass(frozen=True)
class MaskingConfig:
    """The dynamic-object mask of chapter 07 (``syndist.masking``)."""

    enabled: bool = field(default=True, metadata={"help": "mask moving dynamic objects out of the photometric loss"})
    epsilon: float = field(default=0.1, metadata={
        "help": "ε: fraction of the batch masked, the images with most motion"})
    start_epoch: int = field(default=1, metadata={
        "help": "first epoch (from 0) with masking: the segmentation must be learnt first"})


@dataclass(frozen=True)
class MTLConfig:
    """How distance and semantic losses are weighted (chapter 08, ``syndist.mtl``)."""

    form: Literal["paper", "omnidet", "kendall", "fixed"] = field(default="paper", metadata={
        "help": "uncertainty weighting's form (paper Eq. 13), or fixed weights"})
    init_sigma: float = field(default=1.0, metadata={"help": "initial σ of each task"})
    semantic_weight: float = field(default=1.0, metadata={"help": "weight of the semantic loss for form='fixed'"})


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser: Ranger by default (paper, implementation details)."""

    name: Literal["ranger", "adam", "radam"] = field(default="ranger", metadata={
        "help": "'ranger' (RAdam inside Lookahead, the paper's), 'radam' or 'adam'"})
    lr: float = field(default=1e-4, metadata={"help": "initial learning rate (paper: 1e-4)"})
    betas: tuple[float, float] = field(default=(0.95, 0.999), metadata={"help": "(β₁, β₂); Ranger's 0.95, 0.999"})
    eps: float = field(default=1e-5, metadata={"help": "ε of the second moment"})
    weight_decay: float = field(default=0.0, metadata={"help": "L2 weight decay"})
    lookahead_k: int = field(default=6, metadata={"help": "Lookahead: fast steps per synchronisation"})
    lookahead_alpha: float = field(default=0.5, metadata={"help": "Lookahead: slow step size α"})
    grad_clip_norm: float | None = field(default=None, metadata={
        "help": "clip the gradients' global norm to this (None: no clipping, the paper's)"})


@dataclass(frozen=True)
class ScheduleConfig:
    """How long, and the learning rate over time."""

    epochs: int = field(default=17, metadata={"help": "epochs (paper: 17)"})
    decay_epochs: tuple[int, ...] = field(default=(12,), metadata={
        "help": "epochs after which the learning rate is multiplied by decay_factor (paper: 12)"})
    decay_factor: float = field(default=0.1, metadata={"help": "the factor (paper: 1e-4 → 1e-5)"})
    warmup_steps: int = field(default=0, metadata={"help": "linear warm-up steps (RAdam needs none)"})
    max_steps: int | None = field(default=None, metadata={"help": "stop after this many updates"})
    max_minutes: float | None = field(default=None, metadata={"help": "stop after this much wall-clock time"})


@dataclass(frozen=True)
class RunConfig:
    """Where the run writes, on what it runs, and how often it reports."""

    out: str = field(default="runs/syndist", metadata={"help": "run folder: config, log, checkpoints, figures"})
    device: Literal["auto", "cpu", "cuda"] = field(default="auto", metadata={"help": "'auto': CUDA when present"})
    precision: Literal["fp32", "bf16", "fp16"] = field(default="fp32", metadata={
        "help": "autocast precision on the GPU (fp16 with a gradient scaler)"})
    channels_last: bool = field(default=False, metadata={"help": "channels-last memory format (faster on GPUs)"})
    compile: bool = field(default=False, metadata={"help": "torch.compile the networks"})
    seed: int = field(default=0, metadata={"help": "seed of everything (each process adds its rank)"})
    threads: int | None = field(default=None, metadata={
        "help": "intra-op threads per process (None: the cores left over by the DataLoader workers)"})
    log_every: int = field(default=10, metadata={"help": "steps between log lines"})
    eval_every: int | None = field(default=None, metadata={"help": "steps between evaluations (None: each epoch)"})
    checkpoint_every: int | None = field(default=None, metadata={
        "help": "steps between checkpoints (None: each epoch)"})
    keep_checkpoints: int = field(default=2, metadata={"help": "checkpoints kept in the run folder, newest first"})
    nan_policy: Literal["stop", "skip"] = field(default="stop", metadata={
        "help": "a non-finite loss: 'stop' (error naming the step; the last checkpoint stays) or 'skip' the update"})
    max_skipped: int = field(default=10, metadata={"help": "'skip': stop after this many skipped updates in a row"})
    tensorboard: bool = field(default=False, metadata={"help": "also write TensorBoard scalars (needs tensorboard)"})


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved in the run folder and in every checkpoint, never mutated.

    Every switch of the paper's ablations is a field: the robust loss (``loss.robust``), attention
    (``model.use_attention``), semantic guidance (``model.use_semantic_guidance``), masking
    (``masking.enabled``), the MTL form (``mtl.form``), single or multi-scale (``model.num_scales``).
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: SynDistNetConfig = field(default_factory=SynDistNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    mtl: MTLConfig = field(default_factory=MTLConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    run: RunConfig = field(default_factory=RunConfig)
    init_distance: float | None = field(default=None, metadata={
        "help": "start every pixel's prediction at this distance (metres) through the last layers' bias "
                "(None: PyTorch's initialisation, σ ≈ 0.5, about 50 m)"})
    backward_sequence: bool = field(default=True, metadata={
        "help": "also reconstruct frame t−1 from frame t (FisheyeDistanceNet's backward-sequence training)"})

    def __post_init__(self) -> None:
        d = self.data
        for name in ("width", "height"):
            if getattr(d, name) % 32 or getattr(d, name) < 32:
                raise ValueError(f"data.{name}: expected a multiple of 32, got {getattr(d, name)}")
        if d.batch_size < 1:
            raise ValueError(f"data.batch_size: expected ≥ 1, got {d.batch_size}")
        if d.micro_batch_size is not None and not 1 <= d.micro_batch_size <= d.batch_size:
            raise ValueError(f"data.micro_batch_size: expected 1 to data.batch_size = {d.batch_size}, "
                             f"got {d.micro_batch_size}")
        if d.source in ("woodscape", "kitti") and d.root is None:
            raise ValueError(f"data.root: expected the dataset folder for data.source = {d.source!r}, got None")
        if not self.optim.lr > 0:
            raise ValueError(f"optim.lr: expected > 0, got {self.optim.lr}")
        if self.schedule.epochs < 1:
            raise ValueError(f"schedule.epochs: expected ≥ 1, got {self.schedule.epochs}")
        if self.init_distance is not None and not self.model.min_range < self.init_distance < self.model.max_range:
            raise ValueError(f"init_distance: expected between model.min_range and model.max_range "
                             f"({self.model.min_range}, {self.model.max_range}), got {self.init_distance}")
        if not 0 < self.masking.epsilon <= 1:
            raise ValueError(f"masking.epsilon: expected in (0, 1], got {self.masking.epsilon}")


# %% [markdown]
# A configuration is read from YAML or JSON, with `--set section.key=value` overrides; an unknown key or a
# value of the wrong type is an error that names the key.

# %%
#| export
class ConfigError(ValueError):
    """A configuration file or override that does not fit ``TrainConfig``; the message names the key."""


def _type_name(kind) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def _convert(key: str, kind, value):
    """``value`` (from YAML, JSON or ``--set``) as the field type ``kind``, or a ``ConfigError`` naming ``key``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(key, option, value)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0])
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: expected one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)}, got {value!r}")
        return tuple(_convert(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of {kind.__name__}'s fields, got {value!r}")
        return config_from_dict(kind, value, prefix=f"{key}.")
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: cannot read a value of type {_type_name(kind)}")


def config_from_dict(config_type: type = None, data: Mapping | None = None, prefix: str = ""):
    """Build a (nested) configuration dataclass from a mapping; missing keys keep their defaults.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a value the dataclass rejects, the
            message beginning with the dotted key (``optim.lr: expected a number, got 'fast'``).
    """
    config_type = config_type or TrainConfig
    data = data or {}
    hints = typing.get_type_hints(config_type)
    names = [f.name for f in dataclasses.fields(config_type) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown key (expected one of {', '.join(names)})")
    values = {name: _convert(prefix + name, hints[name], data[name]) for name in names if name in data}
    try:
        return config_type(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        message = str(error)
        if prefix and not message.startswith(prefix):
            message = prefix + message
        raise ConfigError(message) from None


def config_to_dict(config) -> dict:
    """The configuration as plain dicts, lists, numbers and strings (for YAML, JSON and checkpoints)."""
    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        return value
    return plain(config)


def _parse_value(text: str):
    """A ``--set`` value: YAML's reading of it (``1e-4``, ``true``, ``null``, ``[1, 2]``), else the string."""
    import yaml

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads "1e-4" as a string
        except ValueError:
            return value
    return value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Apply ``key.sub=value`` overrides to a nested dict (a copy); the value is read as YAML."""
    data = json.loads(json.dumps(data))
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. optim.lr=3e-4")
        *parents, last = key.split(".")
        node = data
        for i, part in enumerate(parents):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{'.'.join(parents[:i + 1])}: not a section, cannot set {key}")
        node[last] = _parse_value(text)
    return data


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a ``TrainConfig`` from a YAML or JSON file (or the defaults), then apply ``--set`` overrides.

    Args:
        path: a ``.yaml``/``.yml`` or ``.json`` file whose sections are ``TrainConfig``'s fields, or ``None``.
        overrides: ``"section.key=value"`` strings, e.g. ``"optim.lr=3e-4"``.

    Raises:
        ConfigError: an unreadable file, an unknown key or a wrong type, naming the key.
    """
    data = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such configuration file")
        text = path.read_text(encoding="utf-8")
        try:
            if path.suffix == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text) or {}
        except Exception as error:  # noqa: BLE001 - any parser error becomes one message naming the file
            raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} ({error})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    return config_from_dict(TrainConfig, apply_overrides(data, overrides))


# %% [markdown]
# ## 4 · Processes, threads and data

# %%
#| export
@dataclass(frozen=True)
class Distributed:
    """This process's place in a ``torchrun`` job (or a job of one).

    Attributes:
        rank, local_rank, world_size: from ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE`` (0, 0, 1 without torchrun).
        local_world_size: processes on this machine (``LOCAL_WORLD_SIZE``), which share its cores.
        device: this process's device.
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes files, logs and prints."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> Distributed:
    """Detect ``torchrun`` and join its process group (NCCL on GPUs, gloo on CPUs); pick the device.

    nanoGPT's way: a process started by ``torchrun`` has ``RANK`` in its environment; each process drives
    the GPU ``LOCAL_RANK`` of its machine.
    """
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("run.device: 'cuda' asked for, but torch.cuda.is_available() is False")
    if "RANK" not in os.environ:
        return Distributed(device=torch.device("cuda" if use_cuda else "cpu"))
    rank, local_rank = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"])
    world_size = int(os.environ["WORLD_SIZE"])
    local_world_size = int(os.environ.get("LOCAL_WORLD_SIZE", world_size))
    if use_cuda:
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return Distributed(rank, local_rank, world_size, local_world_size,
                       torch.device(f"cuda:{local_rank}" if use_cuda else "cpu"))


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, which containers and ``taskset`` restrict)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def choose_threads(threads: int | None = None, workers: int | None = None, local_processes: int = 1,
                   cores: int | None = None, cuda: bool = False, load: float | None = None) -> tuple[int, int]:
    """Intra-op threads and DataLoader workers per process such that they never oversubscribe the cores.

    Each DataLoader worker runs on one thread (``worker_init``), so a process uses ``threads + workers``
    cores; the processes of one machine share its cores equally. Unless given:

    - on a GPU, the CPU only prepares data: ``workers = cores − 1`` (at most 8), ``threads = 1``;
    - on a CPU, the network is the work: workers only when there are cores to spare,
      ``workers = (share − 2) // 4`` (none on 2 to 5 cores), ``threads = share − workers``.

    An explicit ``threads`` or ``workers`` is kept; ``OMP_NUM_THREADS`` in the environment counts as an
    explicit ``threads``. With ``load`` (the machine's load average, e.g. ``os.getloadavg()[0]``, read once
    at the start), cores that other programs keep busy are not counted. Two threads that share a busy core
    with another program can make a training step ten times slower than one thread (chapter 09 measured
    60 s against 6 s per step at 128×64 on two cores beside other jobs), which is why the sum is capped.

    Returns:
        ``(threads, workers)``.
    """
    share = max(1, (cores or available_cores()) // max(1, local_processes))
    if threads is None and os.environ.get("OMP_NUM_THREADS", "").isdigit():
        threads = max(1, int(os.environ["OMP_NUM_THREADS"]))
    if load is not None and threads is None and not cuda:
        # cores other programs keep busy are not ours: a second thread on a busy core waits for it
        share = max(1, min(share, round((cores or available_cores()) - load)))
    if workers is None:
        if cuda:
            workers = min(8, max(0, share - 1))
        else:
            spare = share - (threads if threads is not None else 2)
            workers = max(0, spare // 4) if threads is None else max(0, spare)
            workers = min(workers, 8)
    if threads is None:
        threads = 1 if cuda else max(1, share - workers)
    return threads, workers


# %%
#| export
FRAME_KEYS = ("image_prev", "image", "image_next")
"""The frames of a sample in temporal order (``image_next`` only when the source has it)."""


def synthetic_camera(width: int, height: int, name: str = "FV", crop: bool = True):
    """A WoodScape camera of the synthetic world at the network's size, cropped like the WoodScape reader."""
    from syndist.data import WOODSCAPE_CROPS, crop_box
    from syndist.scenes import woodscape_camera

    camera = woodscape_camera(name)
    if crop:
        camera = camera.crop(*crop_box(WOODSCAPE_CROPS[name], camera.width, camera.height))
    return camera.resize(width, height)


class SyntheticPairs(torch.utils.data.Dataset):
    """Seeded frame triples of the synthetic world, rendered on demand: sample ``i`` is world
    ``seed + i`` (``scenes.sample_pair``), so any process or worker renders the same sample for the same ``i``.

    Items are dicts like the WoodScape reader's (``image``, ``image_prev``, ``semantic``, ``camera``,
    ``displacement``, ``distance_gt``, ``moving``), plus ``image_next`` and ``displacement_next`` with
    ``with_next=True``.
    """

    def __init__(self, count: int, width: int, height: int, seed: int = 0, with_next: bool = True,
                 crop: bool = True) -> None:
        if count < 1:
            raise ValueError(f"count: expected ≥ 1 samples, got {count}")
        self.count, self.seed, self.with_next = count, seed, with_next
        self.camera = synthetic_camera(width, height, crop=crop)

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict:
        from syndist.scenes import sample_pair

        pair = sample_pair(self.camera, seed=self.seed + index, with_next=self.with_next, supersample=1)
        item = {"image": pair.image[0], "image_prev": pair.image_prev[0], "semantic": pair.semantic[0],
                "camera": pair.camera, "displacement": pair.displacement[0].float(),
                "distance_gt": pair.range_map[0], "moving": pair.moving[0], "name": f"synthetic_{self.seed + index}"}
        if self.with_next:
            item.update(image_next=pair.image_next[0], displacement_next=pair.displacement_next[0].float())
        return item


def build_dataset(config: DataConfig, split: str, kind: str = "fisheye"):
    """The dataset of ``split`` (a split name, or ``"val"`` for the on-the-fly source's validation seeds)."""
    from syndist.data import KittiRawDataset, WoodScapeDataset

    size = (config.width, config.height)
    if config.source == "kitti":
        return KittiRawDataset(config.root, split, size=size)
    if config.source == "woodscape" or config.root is not None:
        return WoodScapeDataset(config.root, split, cameras=config.cameras, size=size, crop=config.crop)
    train = split == config.train_split
    count = config.synthetic_pairs if train else config.synthetic_val_pairs
    seed = config.synthetic_seed + (0 if train else 1_000_000)  # validation worlds are never trained on
    return SyntheticPairs(count, config.width, config.height, seed, config.use_next_frame, config.crop)


def color_jitter(images: Sequence[torch.Tensor], strength: float, generator: torch.Generator) -> list[torch.Tensor]:
    """The same random brightness, contrast, saturation and hue change applied to every frame of a sample.

    Factors are drawn uniformly in ``[1 − s, 1 + s]`` and the hue shift in ``[−s/4, s/4]`` of a turn, from
    ``generator``; kornia's ``adjust_*`` functions apply them. One draw for all frames: the photometric loss
    compares the frames, and a change between them would be an error no distance explains.

    Args:
        images: ``3×H×W`` frames in [0, 1]. strength: ``s``. generator: a seeded CPU generator.
    """
    import kornia.enhance as K

    u = torch.rand(4, generator=generator, dtype=torch.float64)
    brightness, contrast, saturation = (1 - strength + 2 * strength * u[:3]).tolist()
    hue = float((u[3] - 0.5) * strength / 2 * 2 * math.pi)  # radians
    out = []
    for image in images:
        x = K.adjust_brightness(image, brightness - 1, clip_output=True)  # additive shift in kornia
        x = K.adjust_contrast(x, contrast, clip_output=True)
        x = K.adjust_saturation(x, saturation)
        x = K.adjust_hue(x, hue).clamp(0, 1)
        out.append(x)
    return out


class TrainingSamples(torch.utils.data.Dataset):
    """A dataset's samples as the training step wants them: only the frames the step uses, and the
    network's inputs ``input_*`` colour-jittered (the losses see the originals).

    The jitter of sample ``i`` in epoch ``e`` is seeded by ``(seed, e, i)``: the same in any worker, any
    process and after a resume.
    """

    def __init__(self, dataset, config: DataConfig, seed: int, train: bool) -> None:
        self.dataset, self.config, self.seed, self.train = dataset, config, seed, train
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        item = dict(self.dataset[index])
        if "depth_gt" in item:  # KITTI's name
            item["distance_gt"] = item.pop("depth_gt")
        if not self.config.use_next_frame:
            item.pop("image_next", None)
            item.pop("displacement_next", None)
        frames = [k for k in FRAME_KEYS if k in item]
        if self.train and self.config.color_augmentation:
            seed = int(np.random.SeedSequence([self.seed, self.epoch, index]).generate_state(1)[0])
            generator = torch.Generator().manual_seed(seed)
            jittered = color_jitter([item[k] for k in frames], self.config.augmentation_strength, generator)
        else:
            jittered = [item[k] for k in frames]
        item.update({f"input_{k}": x for k, x in zip(frames, jittered)})
        return item


class GlobalBatchSampler(torch.utils.data.Sampler):
    """Micro-batches of a seeded shuffle, so that the global batch does not depend on the process count.

    Epoch ``e``'s order is a permutation seeded by ``(seed, e)``; each global batch of ``batch_size``
    indices is cut into ``world_size × accumulation`` micro-batches, and process ``rank`` takes its
    ``accumulation`` consecutive ones. One process with ``accumulation = 2`` therefore sees exactly the
    micro-batches that two processes see with ``accumulation = 1`` (what ``DistributedSampler`` cannot
    promise, and what makes batch norm's statistics, and so the update, the same). The last partial batch
    is dropped; ``start`` skips the batches of an epoch already trained (resuming).
    """

    def __init__(self, size: int, batch_size: int, micro_batch_size: int, rank: int = 0, world_size: int = 1,
                 seed: int = 0, shuffle: bool = True) -> None:
        if batch_size % (micro_batch_size * world_size):
            raise ValueError(f"data.batch_size: expected a multiple of micro_batch_size × processes = "
                             f"{micro_batch_size} × {world_size}, got {batch_size}")
        if size < batch_size:
            raise ValueError(f"data.batch_size: expected at most the {size} samples of the split, got {batch_size}")
        self.size, self.batch_size, self.micro = size, batch_size, micro_batch_size
        self.rank, self.world_size, self.seed, self.shuffle = rank, world_size, seed, shuffle
        self.accumulation = batch_size // (micro_batch_size * world_size)
        self.epoch, self.start = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        return self.size // self.batch_size

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        return (self.batches_per_epoch - self.start) * self.accumulation

    def __iter__(self) -> Iterator[list[int]]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.size, generator=generator)
        else:
            order = torch.arange(self.size)
        for b in range(self.start, self.batches_per_epoch):
            batch = order[b * self.batch_size:(b + 1) * self.batch_size]
            mine = batch.view(self.world_size, self.accumulation, self.micro)[self.rank]  # accumulation×micro
            yield from (m.tolist() for m in mine)


def worker_init(worker_id: int) -> None:
    """Each DataLoader worker computes on one thread (``choose_threads`` counts one core per worker)."""
    torch.set_num_threads(1)


def _collate(items):
    from syndist.data import collate

    return collate(items)


def make_loader(dataset, batch_sampler=None, batch_size: int = 1, workers: int = 0) -> torch.utils.data.DataLoader:
    """A DataLoader over ``dataset`` with ``syndist.data.collate`` (cameras are joined, not stacked)."""
    kwargs = dict(num_workers=workers, collate_fn=_collate, worker_init_fn=worker_init if workers else None,
                  persistent_workers=False, pin_memory=False)
    if batch_sampler is not None:
        return torch.utils.data.DataLoader(dataset, batch_sampler=batch_sampler, **kwargs)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, **kwargs)


# %% [markdown]
# ## 5 · The training step

# %%
#| export
def _module(name: str, chapter: str):
    """A module of a chapter this one builds on, imported when a configuration needs it."""
    import importlib

    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        if error.name == name:
            raise RuntimeError(f"{name} is needed by this configuration and is exported by {chapter}") from None
        raise


def init_output_distance(model: SynDistNet, distance: float) -> None:
    """Start every pixel's prediction at ``distance`` metres: zero the distance heads' weights' mean effect
    by setting their bias to the sigmoid's pre-image of ``distance``.

    ``D = a·σ + b`` (fisheye) gives ``σ = (D − b)/a``; ``D = 1/(a·σ + b)`` (pinhole) gives ``σ = (1/D − b)/a``;
    the bias is ``logit(σ)``. PyTorch's default bias gives ``σ ≈ 0.5``, about 50 m on the paper's
    0.1–100 m range: far from a street's typical few metres, where the loss gives little signal.
    """
    c = model.config
    if c.range_kind == "distance":
        sigma = (distance - c.min_range) / (c.max_range - c.min_range)
    else:
        sigma = (1 / distance - 1 / c.max_range) / (1 / c.min_range - 1 / c.max_range)
    with torch.no_grad():
        for head in model.distance_decoder.heads:
            head.bias.fill_(math.log(sigma / (1 - sigma)))


class SynDistObjective(nn.Module):
    """Every trainable part of SynDistNet's training, and the loss of a batch (:meth:`forward`).

    Holds the network (``depth``: ``SynDistNet``), the pose network, the photometric loss (with the
    adaptive robust loss's α) and the multi-task weighting (with its σ), so that one optimiser, one
    ``DistributedDataParallel`` and one checkpoint cover them all.
    """

    def __init__(self, config: TrainConfig) -> None:
        super().__init__()
        self.config = config
        self.depth = SynDistNet(config.model)
        self.pose = PoseNet(pretrained=config.model.pretrained)
        self.photometric = PhotometricLoss(config.loss)
        self.weighting = None
        if config.model.use_semantic_head and config.model.use_distance_head:
            mtl = _module("syndist.mtl", "chapter 08")
            if config.mtl.form == "fixed":
                self.weighting = mtl.FixedWeighting({"distance": 1.0, "semantic": config.mtl.semantic_weight})
            else:
                self.weighting = mtl.UncertaintyWeighting(("distance", "semantic"), form=config.mtl.form,
                                                          init_sigma=config.mtl.init_sigma)
        if config.init_distance is not None and self.depth.distance_decoder is not None:
            init_output_distance(self.depth, config.init_distance)

    def forward(self, batch: Mapping, masking=None,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The training loss of one (micro-)batch, and its terms (detached) for the log.

        Args:
            batch: ``image_prev``, ``image`` (and ``image_next``) ``B×3×H×W`` frames in [0, 1], the network's
                inputs ``input_*`` (colour-jittered), ``camera``, ``displacement`` (``B`` metres; and
                ``displacement_next``), ``semantic`` ``B×H×W`` labels of frame t.
            masking: chapter 07's ``MovingObjectMasking`` (which images to mask), or ``None`` for no mask.
            generator: the tie-break noise of the auto-mask.

        Returns:
            ``(loss, terms)``.
        """
        config, lc = self.config, self.config.loss
        # 1. The frames, t−1, t (and t+1), through SynDistNet at once: B×3×H×W each → (F·B)×3×H×W.
        keys = [k for k in FRAME_KEYS if k in batch]
        frames = [batch[k] for k in keys]
        inputs = [batch.get(f"input_{k}", batch[k]) for k in keys]
        B = frames[0].shape[0]
        camera = batch["camera"]
        t = keys.index("image")
        predicted = [t, t - 1] if (config.backward_sequence or lc.consistency_weight > 0) else [t]
        out = self.depth(torch.cat([inputs[i] for i in predicted]))
        distances = dict(zip(predicted, out["distance"].split(B)))  # frame index → B×1×H×W metres
        scales = [dict(zip(predicted, d.split(B))) for d in out["distance_scales"]]
        terms: dict[str, torch.Tensor] = {}

        # 2. The pose of each neighbour, frames in temporal order (chapter 03's convention), translation
        #    rescaled to the distance driven (speed × time: metric scale, chapter 04).
        poses, translations = {}, {}
        for s in (t - 1, t + 1):
            if not 0 <= s < len(frames):
                continue
            earlier, later = min(s, t), max(s, t)
            axis_angle, translation = self.pose.motion(inputs[earlier], inputs[later])
            displacement = batch["displacement" if s < t else "displacement_next"].to(translation.dtype)
            translations[s] = (translation, displacement)
            if lc.scale_recovery == "rescale":
                translation = rescale_translation(translation, displacement)
            poses[s] = pose_to_neighbour(axis_angle, translation, s - t)  # T_t→s, B×4×4

        # 3. The dynamic mask μ (chapter 07): no loss where a predicted dynamic object of frame t, or of frame
        #    t−1 warped into t, is, for the images that MovingObjectMasking selects (those that move most).
        keep = None
        if masking is not None and "semantic" in out:
            keep = self._static_pixels(masking, out["semantic"], inputs, distances[t], poses[t - 1], camera, t, B)

        # 4. The photometric loss, target t from its sources (and target t−1 from t: backward sequence),
        #    at each scale, with the robust loss, per-pixel minimum, auto-mask, clipping and μ.
        photometric = []
        for scale in scales:
            targets = [(t, [s for s in poses], keep)]
            if config.backward_sequence:
                targets.append((t - 1, [t], None))
            for target, sources, mask in targets:
                T = {s: poses[s] for s in sources} if target == t else {t: invert_pose(poses[t - 1])}
                warped = [view_synthesis(frames[s], scale[target], T[s], camera) for s in sources]
                result = self.photometric(frames[target], [w[0] for w in warped], [w[1] for w in warped],
                                          sources=[frames[s] for s in sources], mask=mask, generator=generator)
                photometric.append(result.loss)
        terms["photometric"] = torch.stack(photometric).mean()

        # 5. Smoothness of each predicted frame, and the distance consistency between t and t−1.
        sigmoid_scales = [dict(zip(predicted, s.split(B))) for s in out["sigmoid_scales"]]
        smooth = [multiscale_smoothness_loss([_range(self.depth, s[i]) for s in sigmoid_scales], frames[i],
                                             lc.smoothness_decay) for i in predicted]
        terms["smoothness"] = torch.stack(smooth).mean()
        consistency = None
        if lc.consistency_weight > 0:
            consistency = distance_consistency_loss(distances[t], distances[t - 1], poses[t - 1], camera)
            terms["consistency"] = consistency
        velocity = None
        if lc.scale_recovery == "velocity":
            velocity = torch.stack([velocity_loss(tr, d) for tr, d in translations.values()]).mean()
            terms["velocity"] = velocity
        distance_loss = total_loss(terms["photometric"], terms["smoothness"], consistency, velocity, lc)
        terms["distance"] = distance_loss

        # 6. The semantic loss on frame t, and the two tasks weighted by their learnt uncertainty.
        if "semantic" in out and "semantic" in batch:
            mtl = _module("syndist.mtl", "chapter 08")
            terms["semantic"] = mtl.semantic_loss(out["semantic"].split(B)[0], batch["semantic"])
            loss = self.weighting({"distance": distance_loss, "semantic": terms["semantic"]})
            terms.update({f"sigma_{task}": sigma for task, sigma in self.weighting.sigmas().items()})
        else:
            loss = distance_loss
        if self.photometric.adaptive is not None:
            terms["alpha"] = self.photometric.adaptive.alpha()
        return loss, {k: v.detach() for k, v in terms.items()}

    def _static_pixels(self, masking, logits, inputs, distance_t, T_prev, camera, t, B) -> torch.Tensor:
        """``B×1×H×W`` bool: false on the moving dynamic objects of the images ``masking`` selects."""
        mod = _module("syndist.masking", "chapter 07")
        with torch.no_grad():
            labels = logits.argmax(1)  # (F·B)×H×W, frames in the order of `predicted`
            labels_t = labels[:B]
            labels_prev = labels[B:2 * B] if len(labels) > B else self.depth(inputs[t - 1])["semantic"].argmax(1)
            warped, valid = mod.warp_labels(labels_prev, distance_t.detach(), T_prev.detach(), camera)
            dynamic = mod.dynamic_mask(labels_t, warped, valid)  # B×1×H×W
            selected = masking.select(mod.moving_iou(labels_t, warped, valid))  # B
        return ~(dynamic & selected.view(-1, 1, 1, 1))


def _range(model: SynDistNet, sigmoid: torch.Tensor) -> torch.Tensor:
    c = model.config
    return range_from_sigmoid(sigmoid, c.range_kind, c.min_range, c.max_range)


# %% [markdown]
# ## 6 · Checkpoints that resume exactly

# %%
#| export
CHECKPOINT_FORMAT = "syndist-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file that is missing, truncated, foreign or of another version; the message names it."""


def random_states() -> dict:
    """Python's, numpy's and torch's (CPU and CUDA) random states, as tensors and numbers only."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    states = {"python": random.getstate(), "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)),
                                                    "position": position, "has_gauss": has_gauss, "cached": cached},
              "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_random_states(states: Mapping) -> None:
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    n = states["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["position"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(path: str | Path, state: Mapping) -> Path:
    """Write ``state`` atomically: to a temporary file beside ``path``, flushed, then renamed over it.

    A crash while writing leaves the previous file (and any other checkpoint) as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as file:
            torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)`` (tensors and plain values only: no code runs).

    Raises:
        CheckpointError: the file is missing, truncated or unreadable, not a syndist checkpoint, or of an
            unknown format version.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a truncated zip, a pickle, a text file: one clear message
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, or not written by torch.save): "
                              f"{type(error).__name__}: {str(error)[:200]}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a syndist checkpoint (no format '{CHECKPOINT_FORMAT}')")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('version')}, this syndist reads "
                              f"version {CHECKPOINT_VERSION}")
    return state


def latest_checkpoint(run: str | Path) -> Path | None:
    """The newest ``checkpoints/step_*.pt`` of a run folder (by step), or ``None``."""
    found = sorted((Path(run) / "checkpoints").glob("step_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    return found[-1] if found else None


# %% [markdown]
# ## 7 · The loop

# %%
#| export
class NonFiniteLossError(FloatingPointError):
    """The loss was NaN or infinite; the message names the step and the terms."""


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """The paper's step schedule: ``lr · decay_factor^(number of decay epochs passed)``, after a linear warm-up."""
    s = config.schedule
    epoch = step // max(1, steps_per_epoch)
    lr = config.optim.lr * s.decay_factor ** sum(epoch >= e for e in s.decay_epochs)
    if s.warmup_steps:
        lr *= min(1.0, (step + 1) / s.warmup_steps)
    return lr


def build_optimizer(config: OptimConfig, parameters):
    """Ranger (the paper's), RAdam or Adam over ``parameters``."""
    if config.name == "ranger":
        return Ranger(parameters, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay,
                      k=config.lookahead_k, alpha=config.lookahead_alpha)
    kind = torch.optim.RAdam if config.name == "radam" else torch.optim.Adam
    return kind(parameters, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay)


def to_device(batch: Mapping, device: torch.device, channels_last: bool = False) -> dict:
    """Tensors and cameras of a batch on ``device`` (images channels-last when asked)."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            value = value.to(device, non_blocking=True)
            if channels_last and value.dim() == 4 and value.shape[1] == 3:
                value = value.contiguous(memory_format=torch.channels_last)
        elif hasattr(value, "to") and hasattr(value, "rays"):  # a camera
            value = value.to(device)
        out[key] = value
    return out


def evaluation_cap(config: TrainConfig) -> float:
    """The distance cap of the evaluation: the configuration's, else the paper's (40 m fisheye, 80 m KITTI)."""
    if config.data.max_distance is not None:
        return config.data.max_distance
    return KITTI_CAP if config.data.source == "kitti" else FISHEYE_CAP


@torch.no_grad()
def evaluate_model(model: SynDistNet, loader, max_distance: float, device: torch.device | str = "cpu",
                   predict=None) -> dict:
    """Distance measures (and mIoU, and Abs Rel on moving pixels when the data has them) over ``loader``.

    Args:
        model: a ``SynDistNet`` (put in eval mode here, and back).
        loader: batches with ``image``, ``distance_gt`` and optionally ``semantic`` and ``moving``.
        max_distance: the cap, metres.
        predict: instead of the model, a function ``batch → B×1×H×W`` distance (a baseline).

    Returns:
        A flat dict: ``abs_rel … a3``, ``images``, ``miou`` (with a semantic head), ``moving_abs_rel``.
    """
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    distance = DistanceAccumulator(max_distance)
    moving = DistanceAccumulator(max_distance)
    confusion = ConfusionAccumulator(model.config.num_classes) if model is not None and \
        model.config.use_semantic_head else None
    for batch in loader:
        batch = to_device(batch, torch.device(device))
        if "distance_gt" not in batch:
            raise ValueError("loader: expected batches with distance_gt (ground truth) to evaluate distance")
        if predict is None:
            out = model(batch["image"])
            pred = out["distance"]
            if confusion is not None and "semantic" in batch:
                confusion.update(out["semantic"].argmax(1), batch["semantic"])
        else:
            pred = predict(batch)
        distance.update(pred, batch["distance_gt"])
        if "moving" in batch:
            moving.update(pred, batch["distance_gt"], batch["moving"].unsqueeze(1))
    result = distance.compute()
    if confusion is not None:
        result["miou"] = confusion.compute().miou
    if moving.images:
        result["moving_abs_rel"] = moving.compute()["abs_rel"]
    if model is not None:
        model.train(was_training)
    return result


class Trainer:
    """A training run: the objective, optimiser, data and state, on one process of a ``torchrun`` job.

    ``Trainer(config).fit()`` trains until the schedule, ``schedule.max_steps`` or ``schedule.max_minutes``
    ends it; ``resume(path)`` first continues a checkpoint exactly. The run folder ``run.out`` receives
    ``config.yaml``, ``log.jsonl`` (one JSON object per log line and per evaluation) and
    ``checkpoints/step_NNNNNNN.pt``; only rank 0 writes.
    """

    def __init__(self, config: TrainConfig, distributed: Distributed | None = None) -> None:
        self.config = c = config
        self.dist = d = distributed if distributed is not None else setup_distributed(c.run.device)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        self.threads, self.workers = choose_threads(c.run.threads, c.data.workers, d.local_world_size,
                                                    cuda=d.device.type == "cuda", load=load)
        torch.set_num_threads(self.threads)
        self.out = Path(c.run.out)
        # The data: a seeded global order, micro-batches of it per process.
        micro = c.data.micro_batch_size or c.data.batch_size // d.world_size
        self.train_set = TrainingSamples(build_dataset(c.data, c.data.train_split), c.data, c.run.seed, train=True)
        self.sampler = GlobalBatchSampler(len(self.train_set), c.data.batch_size, micro, d.rank, d.world_size,
                                          seed=c.run.seed)
        self.accumulation = self.sampler.accumulation
        # The networks and every learnt loss parameter, in one module.
        torch.manual_seed(c.run.seed)  # the same initial weights in every process
        self.objective = SynDistObjective(c).to(d.device)
        torch.manual_seed(c.run.seed + d.rank)  # then a seed per process (nanoGPT's seed offset)
        random.seed(c.run.seed + d.rank)
        np.random.seed(c.run.seed + d.rank)
        if c.run.channels_last:
            self.objective = self.objective.to(memory_format=torch.channels_last)
        self.model = self.objective
        if d.enabled:
            self.model = nn.parallel.DistributedDataParallel(self.objective)
        if c.run.compile:
            self.model = torch.compile(self.model)
        self.optimizer = build_optimizer(c.optim, [p for p in self.objective.parameters() if p.requires_grad])
        self.scaler = torch.amp.GradScaler(d.device.type, enabled=c.run.precision == "fp16")
        self.masking = None
        if c.masking.enabled and c.model.use_semantic_head:
            self.masking = _module("syndist.masking", "chapter 07").MovingObjectMasking(
                epsilon=c.masking.epsilon, start_epoch=c.masking.start_epoch)
        self.step, self.epoch, self.batch_in_epoch, self.skipped = 0, 0, 0, 0
        self.history: list[dict] = []

    # -- state -------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything to continue exactly: weights (unwrapped), α and σ, optimiser with Lookahead's slow
        weights, scaler, masking, counters, random states and the configuration."""
        return {"config": config_to_dict(self.config), "objective": self.objective.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scaler": self.scaler.state_dict(),
                "masking": self.masking.state_dict() if self.masking is not None else None,
                "step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "random": random_states(), "world_size": self.dist.world_size}

    def load_state_dict(self, state: Mapping) -> None:
        self.objective.load_state_dict(state["objective"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scaler.load_state_dict(state["scaler"])
        if self.masking is not None and state.get("masking") is not None:
            self.masking.load_state_dict(state["masking"])
        self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])
        set_random_states(state["random"])

    def resume(self, path: str | Path) -> None:
        """Continue from a checkpoint file, or ``"auto"``: the newest in the run folder (none: start afresh)."""
        if str(path) == "auto":
            path = latest_checkpoint(self.out)
            if path is None:
                return
        self.load_state_dict(load_checkpoint(path))
        self._print(f"resumed from {path} at step {self.step} (epoch {self.epoch})")

    def save(self) -> Path | None:
        """Write a checkpoint of this step (rank 0), keeping the newest ``run.keep_checkpoints``."""
        if not self.dist.is_main:
            return None
        path = save_checkpoint(self.out / "checkpoints" / f"step_{self.step:07d}.pt", self.state_dict())
        found = sorted((self.out / "checkpoints").glob("step_*.pt"))
        for old in found[:-self.config.run.keep_checkpoints]:
            old.unlink()
        return path

    # -- one update --------------------------------------------------------------------------------
    def _autocast(self):
        precision = self.config.run.precision
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
        return torch.autocast(self.dist.device.type, dtype=dtype, enabled=dtype is not None)

    def _all_finite(self, loss: torch.Tensor) -> bool:
        """Whether the loss is finite in every process (one tiny all-reduce: a sync point)."""
        flag = torch.isfinite(loss.detach()).float().reshape(1)
        if self.dist.enabled:
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return bool(flag.item())

    def train_step(self, micro_batches: Sequence[Mapping]) -> dict:
        """One update from this process's micro-batches: forward, backward (gradients averaged over
        micro-batches and processes), clipping, the optimiser step at the scheduled learning rate."""
        c = self.config
        lr = learning_rate(c, self.step, self.sampler.batches_per_epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.objective.train()
        totals: dict[str, float] = {}
        for i, batch in enumerate(micro_batches):
            batch = to_device(batch, self.dist.device, c.run.channels_last)
            # The auto-mask's tie-break noise, seeded by (seed, step, micro-batch of the global batch).
            index = self.dist.rank * self.accumulation + i
            generator = torch.Generator(self.dist.device).manual_seed(c.run.seed * 1_000_003 + self.step * 1009 + index)
            last = i == len(micro_batches) - 1
            sync = self.model.no_sync() if (self.dist.enabled and not last) else _nothing()
            with sync:
                with self._autocast():
                    loss, terms = self.model(batch, masking=self.masking, generator=generator)
                if not self._all_finite(loss):
                    return self._non_finite(terms)
                self.scaler.scale(loss / len(micro_batches)).backward()
            for key, value in {"loss": loss.detach(), **terms}.items():
                totals[key] = totals.get(key, 0.0) + float(value) / len(micro_batches)
        if c.optim.grad_clip_norm is not None:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.objective.parameters(), c.optim.grad_clip_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        self.skipped = 0
        return {"lr": lr, **totals}

    def _non_finite(self, terms: Mapping) -> dict:
        """The NaN policy: 'stop' raises (the last checkpoint on disk is the last good state); 'skip'
        drops this update, counts it, and stops after ``run.max_skipped`` in a row."""
        self.optimizer.zero_grad(set_to_none=True)
        described = ", ".join(f"{k} = {float(v):.4g}" for k, v in terms.items())
        message = f"step {self.step}: the loss is not finite ({described})"
        self.skipped += 1
        if self.config.run.nan_policy == "stop" or self.skipped > self.config.run.max_skipped:
            last = latest_checkpoint(self.out)
            raise NonFiniteLossError(f"{message}; the last checkpoint is {last or 'none (none written yet)'}")
        self._print(f"{message}: update skipped ({self.skipped} in a row)")
        self.step += 1
        return {"skipped": 1.0}

    # -- the loop ----------------------------------------------------------------------------------
    def _print(self, text: str) -> None:
        if self.dist.is_main:
            print(f"syndist train: {text}", file=sys.stderr, flush=True)

    def _log(self, record: dict) -> None:
        self.history.append(record)
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            with open(self.out / "log.jsonl", "a", encoding="utf-8") as file:
                file.write(json.dumps(record) + "\n")

    def batches(self) -> Iterator[list[dict]]:
        """This process's micro-batches of each update, epoch after epoch, from the current position."""
        while self.epoch < self.config.schedule.epochs:
            self.sampler.set_epoch(self.epoch, self.batch_in_epoch)
            self.train_set.epoch = self.epoch
            loader = make_loader(self.train_set, self.sampler, workers=self.workers)
            group = []
            for batch in loader:
                group.append(batch)
                if len(group) == self.accumulation:
                    yield group
                    group = []
            if self.masking is not None:
                self.masking.end_epoch()
            self.epoch, self.batch_in_epoch = self.epoch + 1, 0

    def validation_loader(self):
        """This process's share of the validation split (every ``world_size``-th sample; the metrics'
        accumulators sum the shares), or ``None`` when the data has no such split."""
        data = self.config.data
        try:
            dataset = build_dataset(data, data.val_split)
        except Exception as error:  # noqa: BLE001 - no validation split is allowed: say so and go on
            self._print(f"no validation ({error})")
            return None
        share = torch.utils.data.Subset(dataset, range(self.dist.rank, len(dataset), self.dist.world_size))
        return make_loader(share, batch_size=max(1, data.micro_batch_size or data.batch_size), workers=self.workers)

    def fit(self) -> dict:
        """Train until the schedule or the budget ends; checkpoint and evaluate on the way and at the end."""
        from tqdm.auto import tqdm

        c = self.config
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            import yaml

            (self.out / "config.yaml").write_text(yaml.safe_dump(config_to_dict(c), sort_keys=False), encoding="utf-8")
        per_epoch = self.sampler.batches_per_epoch
        total = c.schedule.epochs * per_epoch
        if c.schedule.max_steps is not None:
            total = min(total, c.schedule.max_steps)
        eval_every = c.run.eval_every or per_epoch
        checkpoint_every = c.run.checkpoint_every or per_epoch
        val_loader = self.validation_loader()
        start, images = time.perf_counter(), 0
        bar = tqdm(total=total, initial=self.step, desc="syndist train", unit="step", disable=not self.dist.is_main)
        for micro_batches in self.batches():
            if self.step >= total:
                break
            if c.schedule.max_minutes is not None and time.perf_counter() - start > 60 * c.schedule.max_minutes:
                self._print(f"wall-clock budget of {c.schedule.max_minutes} min reached at step {self.step}")
                break
            record = self.train_step(micro_batches)
            self.batch_in_epoch += 1
            images += c.data.batch_size
            rate = images / (time.perf_counter() - start)
            bar.update(1)
            bar.set_postfix(loss=f"{record.get('loss', float('nan')):.4f}", img_s=f"{rate:.1f}")
            if self.step % c.run.log_every == 0 or self.step == 1:
                self._log({"step": self.step, "epoch": self.epoch, "images_per_s": rate,
                           "seconds": time.perf_counter() - start, **record})
            if self.step % checkpoint_every == 0:
                self.save()
            if val_loader is not None and self.step % eval_every == 0:
                self._log({"step": self.step, "eval": evaluate_model(self.objective.depth, val_loader,
                                                                      evaluation_cap(c), self.dist.device)})
        bar.close()
        self.save()
        result = {"step": self.step, "seconds": time.perf_counter() - start}
        if val_loader is not None:
            result["eval"] = evaluate_model(self.objective.depth, val_loader, evaluation_cap(c), self.dist.device)
            self._log({"step": self.step, "eval": result["eval"]})
        return result


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def train(config: TrainConfig, resume: str | Path | None = None) -> dict:
    """Train with ``config`` (see :class:`Trainer`); ``resume`` a checkpoint path or ``"auto"``.

    Returns:
        ``{"step", "seconds", "eval"}`` on rank 0.
    """
    trainer = Trainer(config)
    if resume is not None:
        trainer.resume(resume)
    try:
        return trainer.fit()
    finally:
        if trainer.dist.enabled and dist.is_initialized():
            dist.destroy_process_group()


# %% [markdown]
# ## 8 · Evaluation and prediction

# %%
#| export
def load_model(checkpoint: str | Path, device: str | torch.device = "cpu") -> tuple[SynDistNet, TrainConfig]:
    """The trained ``SynDistNet`` of a checkpoint (in eval mode), and the run's configuration."""
    state = load_checkpoint(checkpoint)
    config = config_from_dict(TrainConfig, state["config"])
    model = SynDistNet(config.model)
    prefix = "depth."
    model.load_state_dict({k[len(prefix):]: v for k, v in state["objective"].items() if k.startswith(prefix)})
    return model.to(device).eval(), config


def median_baselines(dataset, max_distance: float) -> dict[str, torch.Tensor]:
    """Two predictions that need no network, fitted on ``dataset``'s ground truth (valid pixels ≤ the cap):

    - ``"constant"``: the median training distance, everywhere;
    - ``"row_median"``: the median of each image row over the training images: a ground-plane prior,
      since in a street the distance of a pixel depends mostly on its height in the image.

    Returns:
        ``{name: 1×1×H×W}`` maps, metres.
    """
    values = []
    for i in range(len(dataset)):
        gt = dataset[i].get("distance_gt", dataset[i].get("depth_gt"))
        if gt is None:
            raise ValueError("dataset: expected samples with distance_gt to fit the baselines")
        values.append(gt[0])
    stack = torch.stack(values)  # N×H×W
    valid = (stack > 1e-3) & (stack <= max_distance)
    constant = stack[valid].median()
    H, W = stack.shape[-2:]
    rows = torch.stack([stack[:, r][valid[:, r]].median() if valid[:, r].any() else constant for r in range(H)])
    return {"constant": torch.full((1, 1, H, W), float(constant)),
            "row_median": rows.view(1, 1, H, 1).expand(1, 1, H, W).contiguous()}


def format_table(rows: Mapping[str, Mapping[str, float]]) -> str:
    """A metrics table in the paper's column order, one row per method."""
    columns = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "miou", "moving_abs_rel"]
    columns = [c for c in columns if any(c in r for r in rows.values())]
    width = max(len(name) for name in rows) + 2
    lines = [" " * width + "".join(f"{c:>15s}" for c in columns)]
    for name, r in rows.items():
        lines.append(f"{name:<{width}s}" + "".join(f"{r[c]:15.4f}" if c in r else " " * 15 for c in columns))
    return "\n".join(lines)


def evaluate_checkpoint(checkpoint: str | Path, data: str | Path | None = None, layout: str = "synthetic",
                        split: str | None = "val", baselines_split: str | None = None, batch_size: int = 4,
                        max_distance: float | None = None, device: str = "cpu",
                        baselines_data: str | Path | None = None) -> dict[str, dict]:
    """Evaluate a checkpoint on a dataset (and, with ``baselines_split``, the two median baselines fitted on
    that split of the same folder, on the same pixels).

    Args:
        checkpoint: a checkpoint file. data: the dataset folder (``None`` with ``layout="synthetic"``: the
            run's on-the-fly validation worlds). layout: ``"woodscape"``, ``"kitti"`` or ``"synthetic"`` (a
            `syndist generate` folder in the WoodScape layout, or on the fly). split: a split name, or
            ``None`` for every sample of the folder.
        max_distance: the cap (default: the run's, 40 m fisheye and 80 m KITTI).
        baselines_data: the folder whose ``baselines_split`` fits the baselines (default: ``data``).

    Returns:
        ``{method: metrics}``: ``"model"`` and, with baselines, ``"constant"`` and ``"row_median"``.
    """
    model, config = load_model(checkpoint, device)
    source = {"synthetic": "synthetic", "woodscape": "woodscape", "kitti": "kitti"}[layout]
    data_config = dataclasses.replace(config.data, source=source, root=None if data is None else str(data))
    cap = max_distance if max_distance is not None else evaluation_cap(dataclasses.replace(config, data=data_config))
    dataset = build_dataset(data_config, split if split is not None else None)
    loader = make_loader(dataset, batch_size=batch_size)
    results = {"model": evaluate_model(model, loader, cap, device)}
    if baselines_split is not None:
        fit_config = data_config if baselines_data is None else \
            dataclasses.replace(data_config, root=str(baselines_data))
        fitted = median_baselines(build_dataset(fit_config, baselines_split), cap)
        for name, prediction in fitted.items():
            results[name] = evaluate_model(None, loader, cap, device,
                                           predict=lambda b, p=prediction: p.to(b["image"].device).expand(
                                               len(b["image"]), -1, -1, -1))
    return results


def colourise(values: np.ndarray, cmap: str = "magma_r", vmin: float = 0.0, vmax: float = 40.0) -> np.ndarray:
    """``H×W`` numbers → ``H×W×3`` uint8 RGB through a matplotlib colour map."""
    import matplotlib

    normalised = np.clip((values - vmin) / (vmax - vmin), 0, 1)
    return (matplotlib.colormaps[cmap](normalised)[..., :3] * 255).astype(np.uint8)


SEMANTIC_COLOURS = np.array([[0, 0, 0], [128, 64, 128], [255, 255, 255], [244, 35, 232], [220, 20, 60],
                             [255, 0, 0], [0, 0, 142], [119, 11, 32], [0, 0, 230], [220, 220, 0]], dtype=np.uint8)
"""RGB colours of WoodScape's ten classes (void, road, lanemarks, curb, person, rider, vehicles, bicycle,
motorcycle, traffic sign), Cityscapes' where the classes match."""


@torch.no_grad()
def predict_images(checkpoint: str | Path, inputs: Sequence[str | Path], out: str | Path, device: str = "cpu",
                   max_distance: float = 40.0) -> list[Path]:
    """Distance and segmentation of image files with a trained checkpoint.

    Each image is resized to the run's network size; for ``NAME.png`` the outputs are
    ``NAME_distance.png`` (colourised, 0 to ``max_distance`` m), ``NAME_semantic.png`` (colours of
    :data:`SEMANTIC_COLOURS`) and ``NAME_distance_raw.png`` (uint16, metres × 256, the datasets' encoding).

    Returns:
        The files written.
    """
    import cv2

    from syndist.data import image_tensor, read_png
    from syndist.scenes import encode_range

    model, config = load_model(checkpoint, device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in map(Path, inputs):
        array = read_png(path, cv2.IMREAD_COLOR)
        array = cv2.resize(array, (config.data.width, config.data.height), interpolation=cv2.INTER_AREA)
        result = model(image_tensor(array).unsqueeze(0).to(device))
        files = {}
        if "distance" in result:
            distance = result["distance"][0].cpu()
            files["distance"] = colourise(distance[0].numpy(), vmax=max_distance)
            files["distance_raw"] = encode_range(distance)
        if "semantic" in result:
            files["semantic"] = SEMANTIC_COLOURS[result["semantic"][0].argmax(0).cpu().numpy()]
        for suffix, image in files.items():
            target = out / f"{path.stem}_{suffix}.png"
            cv2.imwrite(str(target), image[..., ::-1] if image.ndim == 3 else image)
            written.append(target)
    return written
