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
