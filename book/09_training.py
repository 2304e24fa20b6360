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
#
# and trains SynDistNet on the synthetic world, first for a minute here, then for ten in `make demo`. What
# makes it a tool (configuration files, checkpoints that resume exactly, the `syndist train`, `evaluate`
# and `predict` commands, several processes with `torchrun`) is in appendix F, *The training machinery*.
#
# It exports `syndist.optim`, `syndist.metrics`, `syndist.objective` (the training step's loss) and
# `syndist.train` (the loop, with appendix F, which writes `syndist.config`, `.evaluation` and `.predict`).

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
# $$\begin{aligned}
#   \theta_t &= \theta_{t-1} - \eta\,\hat m_t \cdot \begin{cases} r_t\,\sqrt{1-\beta_2^t}\,/\,(\sqrt{v_t}+\epsilon)
#   & \rho_t > 5,\\ 1 & \text{otherwise,}\end{cases}\\
#   r_t &= \sqrt{\frac{(\rho_t-4)(\rho_t-2)\,\rho_\infty}{(\rho_\infty-4)(\rho_\infty-2)\,\rho_t}}.
# \end{aligned}$$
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
#| default_exp train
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
# $$\begin{aligned}
#   \text{Abs Rel} &= \tfrac1N\sum \tfrac{|\hat d - d|}{d}, &
#   \text{Sq Rel} &= \tfrac1N\sum \tfrac{(\hat d - d)^2}{d}, \\
#   \text{RMSE} &= \sqrt{\tfrac1N\sum(\hat d - d)^2}, &
#   \text{RMSE}_{\log} &= \sqrt{\tfrac1N\sum(\log\hat d - \log d)^2},
# \end{aligned}$$
#
# and the fractions of pixels with $\max(\hat d/d, d/\hat d) < 1.25^n$, $n = 1, 2, 3$ ($\delta_1, \delta_2, \delta_3$).
# Valid pixels have a ground truth in $(10^{-3}, d_{\max}]$ with $d_{\max}$ = 40 m on WoodScape (Tables 1–3) and
# 80 m on KITTI (Table 4); the prediction is clamped to the same range. Each image gets its measures, and
# the dataset's are their mean over images (as monodepth2 reports KITTI). The paper's own models are
# *scale-aware* (speed × time): they are evaluated without the per-image median scaling that scale-less
# methods need, which is an option (`median_scaling=True`). A `mask` restricts the measures to a subset of
# pixels: Abs Rel on the pixels of moving objects is chapter 07's measure. Segmentation is measured by the
# intersection over union per class, from a confusion matrix summed over the dataset, and its mean mIoU.

# %%
#| hide
from syndist.metrics import PROTOCOLS, per_image_monodepth2_metrics  # appendix F: KITTI's protocol

# %%
#| export metrics
"""Evaluation measures (chapter 09): Eigen et al.'s distance errors with the paper's caps, mIoU, and
accumulators that sum them over a dataset (and across processes).
"""

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.distributed as dist

from syndist.validation import check_positive, check_shape

DISTANCE_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Names of :func:`distance_metrics`' entries, in the paper's table order (``a1`` is δ < 1.25)."""
MIN_DISTANCE = 1e-3
"""Ground truth at or below this (metres) is "no value"; predictions are clamped to at least this."""
FISHEYE_CAP = 40.0
"""Metres: WoodScape distances are capped at 40 m for evaluation (paper, Tables 1–3; Table 2 states the cap)."""
KITTI_CAP = 80.0
"""Metres: KITTI depths are capped at 80 m (paper, Table 4)."""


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
            (for scale-less methods), before clamping; in float64, the medians those of the pixels measured
            (the ``mask``'s, with one). ``syndist.evaluation.median_scale`` is the evaluation's other median
            scaling: one factor per image, from all its valid pixels, applied to the whole map first.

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
        rows.append(_measures(p.clamp(MIN_DISTANCE, max_distance), d))
    values = torch.stack(rows)
    return values, ~values[:, 0].isnan()


def _measures(p: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """The seven measures (float64, :data:`DISTANCE_METRICS` order) of predictions ``p`` against truths ``d``
    (1-D, the valid pixels of one image, ``p`` already scaled and clamped)."""
    ratio = torch.maximum(p / d, d / p)
    return torch.stack([
        ((p - d).abs() / d).mean(), ((p - d) ** 2 / d).mean(), ((p - d) ** 2).mean().sqrt(),
        ((p.log() - d.log()) ** 2).mean().sqrt(), (ratio < 1.25).double().mean(),
        (ratio < 1.25**2).double().mean(), (ratio < 1.25**3).double().mean()])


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


# %% [markdown]
# ### KITTI: monodepth2's protocol
#
# Table 4's KITTI numbers compare with other methods' only when measured as theirs are: by monodepth2's
# protocol (Godard et al. 2019) on the 652 annotated frames of Eigen's test split (`eigen_benchmark`), the
# prediction upsampled to the ground truth's resolution, only pixels in Garg's crop with $10^{-3} < d < 80$ m
# counted, averaged per image. [Appendix F](f_training_machinery.py) writes it out and checks it.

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
# optimiser, the schedule and the run itself. Each field carries its reason in its `help`, and the defaults
# are the paper's. Appendix F writes the dataclasses out and reads them from YAML, with `--set` overrides.

# %% [markdown]
# The paper's run and the laptop's differ in a handful of fields; `configs/` holds both (and KITTI's). The
# differences, read from the files:

# %%
from syndist.literate import find_root
from syndist.config import config_to_dict
from syndist.config import load_config

ROOT = find_root()


def flat(d, prefix=""):
    return {k2: v2 for k, v in d.items()
            for k2, v2 in (flat(v, f"{prefix}{k}.").items() if isinstance(v, dict) else [(prefix + k, v)])}


paper = flat(config_to_dict(load_config(ROOT / "configs" / "woodscape.yaml", ["data.root=WOODSCAPE"])))
laptop = flat(config_to_dict(load_config(ROOT / "configs" / "laptop.yaml")))
for key in paper:
    if paper[key] != laptop[key] and not key.startswith(("run.", "data.root", "data.source", "data.cameras")):
        print(f"{key:28s} paper {str(paper[key]):22s} laptop {laptop[key]}")
check(paper["optim.name"] == "ranger" and paper["optim.lr"] == 1e-4 and paper["data.batch_size"] == 20,
      "the paper's configuration: Ranger, lr 1e-4, batch 20")

# %% [markdown]
# Why each change: 128×64 images and batch 4 make a step about a second on two cores instead of a minute.
# PyTorch's default bias puts the distance sigmoid at σ ≈ 0.5, every pixel at about 50 m (the paper's
# $D = a\sigma + b$ from 0.1 to 100 m), far from a street's few metres, where the loss gives little signal:
# `init_distance` starts the output at 2 m through the last layer's bias. Clipping the loss at mean + λ·std
# removes, early on, most of the pixels there is something to learn from. RAdam's automatic warm-up and
# Lookahead's averaging are the subject of the next figure. The demo trains a front and a rear camera with one
# pose network, which learns their motion once as the car's, a car's on a flat road (`pose_frame`,
# `pose_prior`, section 4). The paper's
# configuration stays as it is for GPUs.
#
# ## 4 · The training step
#
# One function, read top to bottom, turns a batch into a loss; the numbers are those of its comments.
#
# 1. Frames $t-1$ and $t$ (their colour-jittered copies) go through SynDistNet at once: distance $\hat D$
#    and semantic logits for both.
# 2. The pose network sees each pair in temporal order and predicts $T_{t-1\to t}$ (and $T_{t\to t+1}$
#    when frame $t+1$ exists); its translation is rescaled to the distance driven, speed × time
#    (`rescale_translation`, chapter 04): the metric scale of the paper, with no other supervision. With
#    `pose_frame: vehicle` the prediction is the car's motion, turned into the camera's, and with
#    `pose_prior: planar` a car's on a flat road (both below).
# 3. For the images `MovingObjectMasking` selects as moving (chapter 07), the dynamic mask $\mu$ removes
#    predicted dynamic objects of frame $t$ and of frame $t-1$ warped into $t$.
# 4. View synthesis reconstructs frame $t$ from its neighbours (chapter 03), and the photometric loss
#    (chapter 04: $\omega$·DSSIM + $(1-\omega)$·Barron's adaptive loss, minimum over sources, auto-masking,
#    clipping, $\mu$) compares; with **backward-sequence training** (FisheyeDistanceNet) frame $t-1$ is
#    also reconstructed from frame $t$ with the inverse pose.
# 5. Edge-aware smoothness of each predicted distance, and the cross-sequence distance consistency between
#    $\hat D_t$ and $\hat D_{t-1}$: $\mathcal L_{tot} = \mathcal L_r + \beta\mathcal L_s + \gamma\mathcal L_{dc}$
#    (paper Eq. 1).
# 6. The semantic cross-entropy of frame $t$ (Eq. 4), and the two tasks weighted by their learnt
#    uncertainty (chapter 08, Eq. 8).
#
# Then `backward()` and the optimiser's step, in `Trainer.train_step` (appendix F). Every learnt part,
# including the robust loss's α and the tasks' σ, lives in one module, `SynDistObjective`, so that one
# optimiser, one `DistributedDataParallel` wrapper and one checkpoint cover them all. Every ablation of the
# paper is a field of the configuration, not a branch of copied code.
#
# **Whose motion does the pose network predict?** Read as each camera's own motion (`pose_frame: camera`,
# the paper's setting), a pose network shared by a rig must tell from the image which way that camera
# moves: forward along its optical axis for the front camera, backward along its own for the rear one. On
# the demo's front and rear cameras it did not learn to: after a ten-minute run its translations for the
# rear camera pointed the wrong way on every held-out image (cosine +1 against the true $T_{t\to t-1}$, where
# the front camera's gave −1, the convention's sign). With the length fixed to speed × time, no positive
# distance explains the rear camera's warp but a very far one; the auto-mask then drops those pixels, and
# the pose gets no gradient to turn round: a local minimum. Reading the prediction as the **vehicle's**
# motion $T^{v}$ (`pose_frame: vehicle`) gives every camera of the rig one motion to learn, "the car drove
# forward", and the known extrinsic $C$ (camera → vehicle) turns it into each camera's:
#
# $$
# T^{c}_{t\to s} = C^{-1}\, T^{v}_{t\to s}\, C .
# $$
#
# The translation is rescaled before the conjugation, to the vehicle's own travel, which the odometry
# measures. A camera without an extrinsic (the KITTI reader's) is its own vehicle frame, and there the two
# settings are one.
#
# **A car does not slide sideways.** Even in the vehicle frame, six free numbers per pair leave the pose
# network room for motions no car makes: sideways, upwards, pitching. On a flat road without side-slip the
# motion between two frames has one unknown, the yaw $\theta$ about the vehicle's up axis: the car drives an
# arc of constant curvature, whose chord leaves the heading at half the turn, and the odometry measures the
# arc's length $d$ (speed × time). In the convention of `pose_to_neighbour` ($T_{t-1\to t}$, the vehicle
# frame of ISO 8855, x forward and z up):
#
# $$
# R = R_z(\theta), \qquad
# \mathbf t = -L \begin{pmatrix} \cos\frac{\theta}{2} & \sin\frac{\theta}{2} & 0 \end{pmatrix}^{\top}, \qquad
# L = d\,\frac{\sin(\theta/2)}{\theta/2} .
# $$
#
# `pose_prior: planar` (`planar_vehicle_motion`) keeps $\theta$ from the network's rotation and builds the
# rest from it and $d$, in place of `rescale_translation`: the translation's direction is no longer
# learnt, so no camera of the rig can learn it wrong. It is a prior, and wrong where its assumptions are: on
# ramps and speed bumps (pitch), when the car reverses, and for a camera with no extrinsic (the KITTI
# reader's), which the configuration and `SynDistObjective` refuse; keep `free` there. It is this course's
# addition, not the paper's: SynDistNet, like FisheyeDistanceNet, lets the pose network predict each
# camera's six numbers and rescales the translation to speed × time. The synthetic world suits the prior
# exactly — its roads are flat and its cars never slip — so what it gains here is an upper bound of what it
# would gain on real drives. The check below compares the prior with the synthetic world's own trajectory
# in a turn, carried into the rear camera by its extrinsic.

# %%
#| export objective
"""The training step's loss (chapter 09): ``SynDistObjective``, which holds every trainable part of
SynDistNet's training, and the pose priors (the vehicle's frame, its planar motion).
"""

import math
from collections.abc import Mapping

import torch
import torch.nn as nn

from syndist.config import FRAME_KEYS, TrainConfig
from syndist.geometry import invert_pose, pose_from_axis_angle, pose_to_neighbour, view_synthesis
from syndist.losses import (
    PhotometricLoss,
    distance_consistency_loss,
    multiscale_smoothness_loss,
    recover_scale,
    total_loss,
)
from syndist.masking import (
    dynamic_mask,
    moving_iou,
    moving_object_mask,
    segmentation_labels,
    warp_labels,
)
from syndist.models.decoders import range_from_sigmoid
from syndist.models.pose import PoseNet
from syndist.models.syndistnet import SynDistNet, shared_initialisation
from syndist.mtl import FixedWeighting, UncertaintyWeighting, semantic_loss
from syndist.validation import check_shape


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


def camera_pose_from_vehicle(T_vehicle: torch.Tensor, extrinsic: torch.Tensor) -> torch.Tensor:
    """A camera's relative pose from the vehicle's: ``T^c = C⁻¹ · T^v · C``.

    A point ``X`` in camera ``t``'s frame is ``C·X`` in vehicle ``t``'s, ``T^v·C·X`` in vehicle ``s``'s and
    ``C⁻¹·T^v·C·X`` in camera ``s``'s: the camera rides on the vehicle with a fixed extrinsic ``C``.

    Args:
        T_vehicle: ``B×4×4`` ``T^v_t→s``, points in the vehicle frame at ``t`` into the vehicle frame at ``s``.
        extrinsic: ``B×4×4`` (or ``1×4×4``, shared) ``C``, camera → vehicle (``camera.extrinsic``).

    Returns:
        ``B×4×4`` ``T^c_t→s``, points in camera ``t``'s frame into camera ``s``'s. For a rear camera
        (``C`` turned 180° about the vertical) a vehicle moving forward gives a camera moving backward.
    """
    sizes = check_shape("T_vehicle", T_vehicle, "B×4×4")
    shared = extrinsic.ndim == 3 and extrinsic.shape[0] == 1  # one camera for the whole batch
    check_shape("extrinsic", extrinsic, "1×4×4" if shared else "B×4×4", sizes)
    C = extrinsic.to(T_vehicle.dtype)
    return invert_pose(C) @ T_vehicle @ C


def planar_vehicle_motion(axis_angle: torch.Tensor, translation: torch.Tensor,
                          displacement: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The vehicle's motion ``T^v_earlier→later`` of a car on a flat road without side-slip, from a pose
    network's six numbers: a yaw ``θ`` about the vehicle's up axis and a translation along the chord.

    The vehicle frame is ISO 8855's (x forward, y left, z up). Between two frames a car drives an arc of
    constant curvature; its chord leaves the heading at half the turn. Written as ``T_earlier→later``
    (points of the earlier frame into the later one) the rotation is ``R_z(θ)`` and the translation is
    ``−L·(cos θ/2, sin θ/2, 0)`` for a chord of length ``L`` driven forward. An arc of length ``d`` has the
    chord ``L = d·sin(θ/2)/(θ/2)``.

    Args:
        axis_angle: ``B×3`` predicted rotation vectors (radians); only the z component ``θ`` is kept.
        translation: ``B×3`` predicted translations (metres); with ``displacement`` only ignored.
        displacement: ``B`` distances driven forward along the arc (metres, speed × time); ``None`` keeps
            the prediction's component along the chord instead (its sign and length).

    Returns:
        ``(axis_angle, translation)``, ``B×3`` each: ``(0, 0, θ)`` and the chord.
    """
    sizes = check_shape("axis_angle", axis_angle, "B×3")
    check_shape("translation", translation, "B×3", sizes)
    theta = axis_angle[:, 2]
    zero = torch.zeros_like(theta)
    chord = torch.stack([torch.cos(theta / 2), torch.sin(theta / 2), zero], dim=1)  # B×3, unit
    if displacement is None:
        length = -(translation * chord).sum(dim=1)  # forward is a positive length
    else:
        check_shape("displacement", displacement, "B", sizes)
        length = displacement.to(chord.dtype) * torch.sinc(theta / (2 * math.pi))  # d·sin(θ/2)/(θ/2)
    return torch.stack([zero, zero, theta], dim=1), -length[:, None] * chord


class SynDistObjective(nn.Module):
    """Every trainable part of SynDistNet's training, and the loss of a batch (:meth:`forward`).

    Holds the network (``network``: ``SynDistNet``), the pose network, the photometric loss (with the
    adaptive robust loss's α) and the multi-task weighting (with its σ), so that one optimiser, one
    ``DistributedDataParallel`` and one checkpoint cover them all.
    """

    def __init__(self, config: TrainConfig) -> None:
        super().__init__()
        self.config = config
        seed = config.run.seed
        with torch.random.fork_rng(devices=[]):  # each part from its own seed: see shared_initialisation
            torch.manual_seed(seed)
            self.network = SynDistNet(config.model)
            if config.model.pretrained is None:
                shared_initialisation(self.network, seed)
            torch.manual_seed(seed + 1)
            # ImageNet weights for the pose network's ResNet-18 when the encoder is a ResNet-18 from the same file
            self.pose = PoseNet(pretrained=config.model.pretrained if config.model.encoder_depth == 18 else None)
        self.photometric = PhotometricLoss(config.loss)
        self.weighting = None
        self._vehicle_frame_checked = False  # pose_prior planar: the first batch's cameras are checked
        if config.model.use_semantic_head and config.model.use_distance_head:
            if config.mtl.form == "fixed":
                self.weighting = FixedWeighting({"distance": 1.0, "semantic": config.mtl.semantic_weight})
            else:
                self.weighting = UncertaintyWeighting(("distance", "semantic"), form=config.mtl.form,
                                                      init_sigma=config.mtl.init_sigma)
        if config.init_distance is not None and self.network.distance_decoder is not None:
            init_output_distance(self.network, config.init_distance)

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
        if not config.model.use_distance_head:  # segmentation only (the paper's Table 1): no geometry at all
            loss = semantic_loss(self.network(batch.get("input_image", batch["image"]))["semantic"], batch["semantic"])
            return loss, {"semantic": loss.detach()}
        # 1. The frames, t−1, t (and t+1), through SynDistNet at once: B×3×H×W each → (F·B)×3×H×W.
        keys = [k for k in FRAME_KEYS if k in batch]
        frames = [batch[k] for k in keys]
        inputs = [batch.get(f"input_{k}", batch[k]) for k in keys]
        B = frames[0].shape[0]
        camera = batch["camera"]
        t = keys.index("image")
        predicted = [t, t - 1] if (config.backward_sequence or lc.consistency_weight > 0) else [t]
        out = self.network(torch.cat([inputs[i] for i in predicted]))
        distances = dict(zip(predicted, out["distance"].split(B)))  # frame index → B×1×H×W metres
        scales = [dict(zip(predicted, d.split(B))) for d in out["distance_scales"]]
        terms: dict[str, torch.Tensor] = {}

        # 2. The pose of each neighbour, frames in temporal order (chapter 03's convention), translation
        #    rescaled to the distance driven (speed × time: metric scale, chapter 04). With pose_frame
        #    "vehicle" the prediction is the vehicle's motion, conjugated into the camera's by its extrinsic;
        #    with pose_prior "planar" only its yaw is kept, and the translation is the arc's chord.
        poses, velocities = {}, []
        for s in (t - 1, t + 1):
            if not 0 <= s < len(frames):
                continue
            earlier, later = min(s, t), max(s, t)
            displacement = batch["displacement" if s < t else "displacement_next"]
            poses[s], velocity = self.camera_motion(inputs[earlier], inputs[later], displacement, camera, s - t)
            if velocity is not None:  # loss.scale_recovery "velocity"
                velocities.append(velocity)

        # 3. The dynamic mask μ (chapter 07): no loss where a predicted dynamic object of frame t, or of a source
        #    frame (t−1, and t+1 where the batch has it) warped into t, is, for the images that
        #    MovingObjectMasking selects (those whose objects move most).
        keep = None
        if masking is not None and masking.collecting and "semantic" in out:
            keep = self._static_pixels(masking, out["semantic"], batch, inputs, distances[t], poses, camera, t, B)
            terms["mask_pixels"] = 1 - keep.float().mean()  # the share of the batch's pixels μ removed
            terms["mask_images"] = (~keep).flatten(1).any(dim=1).float().mean()  # and of its images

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
        smooth = [multiscale_smoothness_loss([_range(self.network, s[i]) for s in sigmoid_scales], frames[i],
                                             lc.smoothness_decay) for i in predicted]
        terms["smoothness"] = torch.stack(smooth).mean()
        consistency = None
        if lc.consistency_weight > 0:
            consistency = distance_consistency_loss(distances[t], distances[t - 1], poses[t - 1], camera)
            terms["consistency"] = consistency
        velocity = None
        if velocities:
            velocity = torch.stack(velocities).mean()
            terms["velocity"] = velocity
        distance_loss = total_loss(terms["photometric"], terms["smoothness"], consistency, velocity, lc)
        terms["distance"] = distance_loss

        # 6. The semantic loss on frame t, and the two tasks weighted by their learnt uncertainty.
        if "semantic" in out and "semantic" in batch:
            terms["semantic"] = semantic_loss(out["semantic"].split(B)[0], batch["semantic"])
            loss = self.weighting({"distance": distance_loss, "semantic": terms["semantic"]})
            terms.update({f"sigma_{task}": sigma for task, sigma in self.weighting.sigmas().items()})
        else:
            loss = distance_loss
        if self.photometric.adaptive is not None:
            terms["alpha"] = self.photometric.adaptive.alpha()
            terms["scale"] = self.photometric.adaptive.scale()
        return loss, {k: v.detach() for k, v in terms.items()}

    def camera_motion(self, earlier: torch.Tensor, later: torch.Tensor, displacement: torch.Tensor,
                      camera, offset: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The pose of a neighbouring frame as the training step warps with it, and its velocity loss.

        The pose network's six numbers for the ordered pair, with ``pose_prior`` applied; the scale recovered
        by ``recover_scale`` (chapter 04's speed × time, in appendix G; ``loss.scale_recovery``; with
        ``pose_prior: planar`` and ``rescale`` the chord already has the length driven); the pose ``T_t→t'``
        by chapter 03's ``pose_to_neighbour``. With ``pose_frame: vehicle`` the vehicle's motion
        ``T^v_earlier→later`` is first turned into the camera's by its extrinsic, ``C⁻¹·T^v·C``, and that pose
        is inverted for the previous frame.

        Args:
            earlier, later: ``B×3×H×W`` the two frames in temporal order.
            displacement: ``B`` metres driven between them (speed × time).
            camera: the batch's camera (its ``extrinsic``, camera → vehicle).
            offset: ``−1`` (``later`` is the target ``t``) or ``+1`` (``earlier`` is).

        Returns:
            ``T_t→t'`` (``B×4×4``), and the velocity loss of the pair (with ``loss.scale_recovery: velocity``,
            on the translation in the frame ``pose_frame`` names) or ``None``.
        """
        config, lc = self.config, self.config.loss
        axis_angle, translation = self.pose.motion(earlier, later)
        displacement = displacement.to(translation.dtype)
        if config.pose_prior == "planar":  # the car's yaw, and a chord driven forward
            if not self._vehicle_frame_checked:  # once: the check reads the extrinsic back from the device
                _check_vehicle_frame(camera)
                self._vehicle_frame_checked = True
            axis_angle, translation = planar_vehicle_motion(
                axis_angle, translation, displacement if lc.scale_recovery == "rescale" else None)
        velocity = None
        if config.pose_prior == "free" or lc.scale_recovery != "rescale":
            translation, velocity = recover_scale(translation, displacement, lc)
        if config.pose_frame == "camera":
            return pose_to_neighbour(axis_angle, translation, offset), velocity
        # Conjugated, then inverted for t−1: the same pose as C⁻¹·(T^v)⁻¹·C, which rounds differently.
        T = camera_pose_from_vehicle(pose_from_axis_angle(axis_angle, translation), camera.extrinsic)
        return (T if offset == 1 else invert_pose(T)), velocity

    def _static_pixels(self, masking, logits, batch, inputs, distance_t, poses, camera, t, B) -> torch.Tensor:
        """``B×1×H×W`` bool for the photometric loss: false on the dynamic objects of the images ``masking``
        selects as moving (chapter 07's ``μ``, from every source frame in ``poses``), true elsewhere."""
        with torch.no_grad():
            labels = segmentation_labels(logits)  # (F·B)×H×W, frames in the order of `predicted`
            predicted = {t: labels[:B]}
            if len(labels) > B:
                predicted[t - 1] = labels[B:2 * B]
            truth = {t: "semantic", t - 1: "semantic_prev", t + 1: "semantic_next"}
            warped, valid = [], []
            for s in sorted(poses):  # t−1, then t+1
                if s not in predicted:  # a source the network did not see in this step: segment it
                    predicted[s] = segmentation_labels(self.network(inputs[s])["semantic"])
                source = predicted[s]
                if self.config.masking.ground_truth_labels and truth[s] in batch:
                    source = batch[truth[s]]
                w, v = warp_labels(source, distance_t.detach(), poses[s].detach(), camera)
                warped.append(w)
                valid.append(v)
            labels_t = predicted[t]
            if self.config.masking.ground_truth_labels and "semantic_prev" in batch:
                labels_t = batch["semantic"]
            mu = dynamic_mask(labels_t, warped, valid)  # B×1×H×W, true where kept
            selected = masking.select(moving_iou(labels_t, warped, valid))  # B
        return moving_object_mask(mu, selected)


def _check_vehicle_frame(camera) -> None:
    """``pose_prior: planar`` reads the motion in ISO 8855's vehicle frame: refuse a camera whose extrinsic
    is the identity (no extrinsic given), whose own frame (y down, z forward) it would then be."""
    eye = torch.eye(4, dtype=camera.extrinsic.dtype, device=camera.extrinsic.device)
    if bool((camera.extrinsic == eye).all(dim=(1, 2)).any()):
        raise ValueError("pose_prior: 'planar' needs each camera's extrinsic (camera → ISO 8855 vehicle frame, "
                         "x forward, z up); the batch's camera.extrinsic is the identity (none was given); "
                         "give the rig's calibration or set pose_prior=free")


def _range(model: SynDistNet, sigmoid: torch.Tensor) -> torch.Tensor:
    c = model.config
    return range_from_sigmoid(sigmoid, c.range_kind, c.min_range, c.max_range)


# %%
from syndist.geometry import pose_from_axis_angle
from syndist.scenes import relative_pose
from syndist.woodscape import woodscape_camera
from syndist.world.renderer import World
from syndist.objective import camera_pose_from_vehicle, planar_vehicle_motion

turning = World.generate(seed=3, duration=4.0, first_turn=15.0, agents=0)  # the arc begins 1.8 s in
rear = woodscape_camera("RV")


def planar_error(t0: float, t1: float, translation=(0.3, -0.2, 0.1)) -> tuple[float, float]:
    """Largest entry of |T − T_world| for the rear camera between instants t0 and t1: the planar prior
    fed the world's yaw and a wrong translation, and the free reading of the same six numbers."""
    x0, y0, psi0 = (float(v) for v in turning.route.pose(turning.arc_length(t0)))
    x1, y1, psi1 = (float(v) for v in turning.route.pose(turning.arc_length(t1)))
    axis_angle = torch.tensor([[0.02, -0.01, psi0 - psi1]], dtype=torch.float64)  # T_t0→t1 turns by −Δψ
    wrong = torch.tensor([translation], dtype=torch.float64)
    driven = torch.tensor([float(turning.arc_length(t1) - turning.arc_length(t0))], dtype=torch.float64)
    expected = relative_pose(turning, rear, t0, t1)
    errors = []
    for aa, tr in (planar_vehicle_motion(axis_angle, wrong, driven), (axis_angle, wrong)):
        T = camera_pose_from_vehicle(pose_from_axis_angle(aa, tr), rear.extrinsic.double())
        errors.append(float((T - expected).abs().max()))
    return errors[0], errors[1]


for t0, t1 in [(2.5, 2.6), (2.2, 2.8), (1.75, 1.85)]:
    planar, free = planar_error(t0, t1)
    print(f"{t0:.2f} s → {t1:.2f} s: planar prior {planar:.1e}, free reading {free:.2f}")
check(planar_error(2.5, 2.6)[0] < 1e-6 and planar_error(2.2, 2.8)[0] < 1e-6,
      "in the arc the planar prior is the world's motion of the rear camera, whatever the translation said")

# %% [markdown]
# Within an arc the prior is exact, for a tenth of a second as for a 41° turn over 0.6 s; the last line,
# across the instant where the straight meets the arc, shows its error where the curvature changes between
# two frames.

# %%
#| export
"""Training SynDistNet (chapter 09 and appendix F): the optimiser and its schedule, the processes, the loop
(``Trainer``), evaluation and prediction, on one process or several (``torchrun``).

One process on the CPU::

    syndist train --config configs/laptop.yaml --out runs/laptop

Several GPUs on one machine (``torchrun`` sets ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE``; the global batch
``data.batch_size`` stays the same whatever the number of processes)::

    torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config configs/woodscape.yaml --out runs/ws

The same on CPUs (gloo): ``--set run.device=cpu``.
"""

import contextlib
import dataclasses
import json
import os
import random
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from syndist.checkpoint import (
    latest_checkpoint,
    load_checkpoint,
    random_states,
    regroup_optimizer_state,
    remove_stale_checkpoints,
    save_checkpoint,
    set_random_states,
    truncate_log,
)
from syndist.config import OptimConfig, ScheduleConfig, TrainConfig, config_to_dict
from syndist.evaluation import evaluate_model, evaluation_cap, photometric_validation
from syndist.masking import MovingObjectMasking
from syndist.objective import SynDistObjective
from syndist.optim import Ranger
from syndist.pipeline import EpochIndices, GlobalBatchSampler, TrainingSamples, build_dataset, make_loader, to_device
from syndist.predict import SEMANTIC_COLOURS, colourise
from syndist.validation import value_checks


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int, base: float | None = None) -> float:
    """The paper's step schedule: ``lr · decay_factor^(number of decay epochs passed)``, after a linear warm-up.

    ``base`` is the rate at step 0 of a parameter group with its own (``optim.weighting_lr``,
    ``optim.robust_lr``); ``None``: ``optim.lr``. Every group follows the same decay and warm-up.
    """
    s = config.schedule
    epoch = step // max(1, steps_per_epoch)
    lr = (config.optim.lr if base is None else base) * s.decay_factor ** sum(epoch >= e for e in s.decay_epochs)
    if s.warmup_steps:
        lr *= min(1.0, (step + 1) / s.warmup_steps)
    return lr


def scheduled_steps(schedule: ScheduleConfig, steps_per_epoch: int) -> int:
    """The updates a run trains: ``epochs × steps_per_epoch``, or ``schedule.max_steps`` if that is sooner
    (a wall-clock budget, ``max_minutes``, may end it earlier still)."""
    total = schedule.epochs * steps_per_epoch
    return total if schedule.max_steps is None else min(total, schedule.max_steps)


def parameter_groups(objective: nn.Module, config: OptimConfig) -> list[dict]:
    """The objective's trainable parameters in three optimiser groups, each with its own rate.

    ``"network"`` (SynDistNet and the pose network) at ``optim.lr``; ``"weighting"`` (the task weights'
    ``log σ²``) at ``optim.weighting_lr``; ``"robust"`` (the adaptive loss's ``α`` and a learnt ``c``) at
    ``optim.robust_lr``, neither with weight decay. A group keeps its step-0 rate as ``base_lr``, which the
    schedule scales (:func:`learning_rate`). Empty groups are left out; a rate of ``None`` is ``optim.lr``.

    Why separate rates: Adam's step moves a parameter by about its learning rate at most, whatever the size
    of its gradient. At ``1e-4`` a σ needs ten thousand steps to travel from ``log σ² = 0`` to ``−1``, more
    than the paper's whole schedule; the network's weights need no such travel.
    """
    own = {"weighting": getattr(objective, "weighting", None), "robust": getattr(objective, "photometric", None)}
    taken = {id(p) for module in own.values() if module is not None for p in module.parameters()}
    groups = [{"name": "network", "params": [p for p in objective.parameters()
                                             if p.requires_grad and id(p) not in taken], "base_lr": config.lr}]
    for name, module in own.items():
        params = [p for p in module.parameters() if p.requires_grad] if module is not None else []
        rate = getattr(config, f"{name}_lr")
        rate = config.lr if rate is None else rate
        groups.append({"name": name, "params": params, "lr": rate, "base_lr": rate, "weight_decay": 0.0})
    return [g for g in groups if g["params"]]


def build_optimizer(config: OptimConfig, parameters):
    """Ranger (the paper's), RAdam or Adam over ``parameters`` (tensors, or groups: :func:`parameter_groups`)."""
    if config.name == "ranger":
        return Ranger(parameters, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay,
                      k=config.lookahead_k, alpha=config.lookahead_alpha)
    kind = torch.optim.RAdam if config.name == "radam" else torch.optim.Adam
    return kind(parameters, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay)


# %% [markdown]
# The paper's schedule is `learning_rate`: $10^{-4}$ for 12 epochs, $10^{-5}$ for the last 5 of 17. On top of
# it, RAdam's rectifier $r_t$ (right) needs about two thousand steps to approach 1 at $\beta_2 = 0.999$: an
# early part of the paper's ≈7,000 steps (17 epochs of 8,000 images at batch 20), but all of a laptop's ten
# minutes, with steps a fifth of their nominal size, while Lookahead halves what a consistent direction
# gains. That is why the laptop configuration uses Adam at $3\cdot10^{-4}$.

# %%
#| echo: false
steps = np.arange(1, 3001)
fig, (ax_lr, ax_r) = plt.subplots(1, 2, figsize=(10, 3.2))

per_epoch = 400  # a dataset of 8,000 images at batch 20
epochs = np.arange(17 * per_epoch)
ax_lr.plot(epochs / per_epoch, [learning_rate(TrainConfig(), int(e), per_epoch) for e in epochs])
ax_lr.set(yscale="log", xlabel="epoch", ylabel="learning rate", title="the paper's schedule")
for beta2 in (0.999, 0.99):
    rho_inf = 2 / (1 - beta2) - 1
    rho = rho_inf - 2 * steps * beta2**steps / (1 - beta2**steps)
    r = np.where(rho > 5, np.sqrt(np.clip((rho - 4) * (rho - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho), 0, None)), np.nan)
    ax_r.plot(steps, r, label=f"β₂ = {beta2}")
ax_r.set(xlabel="step", ylabel="rectifier $r_t$", title="RAdam's automatic warm-up", ylim=(0, 1.05))
ax_r.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 5 · A minute of training
#
# The real thing, small: SynDistNet with the laptop's settings on the four training samples of the
# repository's `data_samples/woodscape` (a `syndist generate` folder), batch 2, for at most 30 steps or
# a minute and a half. The semantic loss falls fast, the photometric loss slowly; the prediction of one
# sample before and after shows the distance leaving its initial 2 m. (Four samples are not a dataset: this
# shows the machinery learning, not a model that generalises.)

# %%
import tempfile

from syndist.data import WoodScapeDataset
from syndist.train import Trainer

samples = WoodScapeDataset(ROOT / "data_samples" / "woodscape", "train", size=(128, 64))
scratch = tempfile.TemporaryDirectory(prefix="syndist_run_")  # removed when the kernel stops
run = Path(scratch.name)
config = load_config(ROOT / "configs" / "laptop.yaml", [
    f"run.out={run}", "data.batch_size=2", "schedule.max_steps=30", "schedule.max_minutes=1.5",
    "run.log_every=1", "run.checkpoint_every=1000", "run.eval_every=1000", "run.seed=0"])
trainer = Trainer(config, train_dataset=samples, val_dataset=samples)


def predicted_distance(item):
    model = trainer.objective.network.eval()
    with torch.no_grad():
        return model(item["image"][None])["distance"][0, 0]


sample = samples[0]
before = predicted_distance(sample)
start = time.perf_counter()
result = trainer.fit()
print(f"{result['step']} steps in {time.perf_counter() - start:.0f} s")
after = predicted_distance(sample)
history = [r for r in trainer.history if "loss" in r]
first, last = history[0], history[-1]
print(f"photometric {first['photometric']:.4f} → {last['photometric']:.4f}, "
      f"semantic {first['semantic']:.3f} → {last['semantic']:.3f}")
check(np.mean([r["loss"] for r in history[-3:]]) < history[0]["loss"], "the training loss falls")

# %%
#| echo: false
fig, axes = plt.subplots(1, 5, figsize=(15, 2.3))
gt = sample["distance_gt"][0]
gt = torch.where(gt > 0, gt, torch.nan)  # no value (sky): blank
panels = [(sample["image"].permute(1, 2, 0), "frame t", None), (gt, "ground truth (m)", "magma_r"),
          (before, "before training", "magma_r"), (after, f"after {result['step']} steps", "magma_r")]
for ax, (image, title, cmap) in zip(axes, panels):
    shown = ax.imshow(image, cmap=cmap, vmin=0 if cmap else None, vmax=30 if cmap else None)
    ax.set(title=title, xticks=[], yticks=[])
axes[4].plot([r["step"] for r in history], [r["photometric"] for r in history], label="photometric")
axes[4].plot([r["step"] for r in history], [r["semantic"] / 40 for r in history], label="semantic / 40")
axes[4].set(xlabel="step", title="training losses")
axes[4].legend(fontsize=7)
fig.colorbar(shown, ax=axes[3], fraction=0.05, label="m")
plt.show()

# %% [markdown]
# ## 6 · Ten minutes: `make demo`
#
# `make demo` renders 28 drives (front and rear cameras) at the laptop's scale, trains with
# `configs/laptop.yaml` for ten minutes of wall-clock time, and evaluates the last checkpoint on six
# *other* drives (other worlds than any trained on) beside the two baselines of appendix F, fitted on the
# training split's ground truth and measured on the same pixels: the median training distance everywhere,
# and the median of each image row (a ground-plane prior). Its small outputs are in `results/demo/`
# (`provenance.json` gives the command, the commit and the steps reached); the figure is
# `scripts/learning_curve.py`'s (`python scripts/learning_curve.py runs/demo --metrics runs/demo/metrics.json`).

# %%
import json

from syndist.evaluation import format_table

demo = ROOT / "results" / "demo"
metrics = json.loads((demo / "metrics.json").read_text())
provenance = json.loads((demo / "provenance.json").read_text())
print(f"{provenance['command']} at {provenance['commit'][:10]}: {provenance['steps']} steps in "
      f"{provenance['seconds'] / 60:.1f} min")
rate = np.genfromtxt(demo / "learning_curve.csv", delimiter=",", names=True)["images_per_s"]  # since the start
print(f"throughput: {rate[np.isfinite(rate)][-1]:.2f} training samples (frame and neighbours) a second at 128×64")
print(format_table({"SynDistNet": metrics["model"], "constant median": metrics["constant"],
                    "per-row median": metrics["row_median"]}))
check(metrics["model"]["images"] == metrics["row_median"]["images"], "all three measured on the same images")

# the same checkpoint, camera by camera (scripts/metrics_by_camera.py, the command in its docstring)
for camera, table in json.loads((demo / "metrics_by_camera.json").read_text()).items():
    print(f"\n{camera} only")
    print(format_table({"SynDistNet": table["model"], "constant median": table["constant"],
                        "per-row median": table["row_median"]}))

# %%
#| echo: false
for name, size in (("learning_curve.png", (10, 3.6)), ("predictions.png", (9, 4.8))):
    plt.figure(figsize=size)
    plt.imshow(plt.imread(demo / name))
    plt.axis("off")
    plt.show()

# %% [markdown]
# How far ten minutes go depends on how many steps the machine makes in them: the log's `images_per_s` says it
# (printed above). `python bench/train_step.py` times the step on the machine at hand against its FLOP limit
# there, and says how much of it is spent outside the networks. SynDistNet beats both baselines on every
# distance measure, over both cameras and on each camera alone, the per-row median included, which already knows
# that the road's distance grows towards the horizon. One entry does not: on the front camera, Abs Rel on moving
# objects is no better than the constant baseline's; a car driving ahead at the ego speed shows no parallax
# (chapter 07), and the demo trains without the dynamic mask.
#
# The rear camera learns because of the two choices of section 4: read as each camera's own motion, or as
# the vehicle's with six free numbers, a ten-minute run left the rear camera's translations wrong (reversed,
# or almost perpendicular to the true ones) and its distance worse than the constant baseline's.
# `scripts/pose_direction.py` (the command in its docstring) measures both directions and the rotation's
# error; `TRAIN_SET=pose_prior=free make demo` repeats the run without the prior.
#
# ## 7 · On a GPU, and on several
#
# The same command with the paper's configuration:
#
# ```bash
# syndist train --config configs/woodscape.yaml --set data.root=/data/woodscape --out runs/woodscape
# syndist train --config configs/woodscape.yaml --set data.root=/data/woodscape run.precision=bf16 \
#     run.channels_last=true --out runs/woodscape-bf16     # measure first: bench/gpu.py
# torchrun --standalone --nproc_per_node 4 -m syndist.cli train --config configs/woodscape.yaml \
#     --set data.root=/data/woodscape --out runs/woodscape-4gpu
# syndist evaluate --checkpoint runs/woodscape/checkpoints/step_0007000.pt --data /data/woodscape \
#     --layout woodscape --split val
# syndist predict --checkpoint runs/woodscape/checkpoints/step_0007000.pt --input my_images/ --out predictions/
# ```
#
# `data.batch_size` is the *global* batch, whatever the number of processes; `--resume auto` continues the
# newest checkpoint of the run folder exactly; `bench/gpu.py` measures what to choose `run.precision` and
# `run.channels_last` by. Appendix F explains each, with gradient accumulation (and what it changes for
# BatchNorm), the run folder, TensorBoard's panels and the reads that make a GPU wait.
#
# ## Summary
#
# - Ranger is torch's RAdam (β = 0.95, 0.999, ε = 1e-5) inside a twenty-line Lookahead (k = 6, α = 0.5)
#   whose slow weights are in its `state_dict`; the paper's schedule is 1e-4 for 12 epochs, 1e-5 for 5.
# - RAdam's rectifier is a warm-up of about $2/(1-\beta_2)$ steps: negligible in the paper's run, all of a
#   ten-minute one.
# - The metrics are Eigen et al.'s, per image and averaged, the ground truth capped at 40 m (fisheye) or
#   80 m (KITTI) and the prediction clamped to the same range, without median scaling for a scale-aware model.
# - On KITTI they follow monodepth2's protocol: each prediction upsampled to its ground truth's own
#   resolution, Garg's crop, $10^{-3} < d < 80$ m, frames without annotated depth skipped and counted.
# - One configuration holds every switch of the paper's ablations; the laptop's differs in resolution,
#   output initialisation, optimiser, clipping and the frames through the network, and says why.
# - The task weights' σ and the robust loss's α learn at rates of their own (`optim.weighting_lr`,
#   `optim.robust_lr`; chapter 08 shows why the network's rate cannot move them far enough).
# - `make demo` reads the pose as the car's motion on a flat road (`pose_prior: planar`): the course's
#   addition, not the paper's, which fits the flat, no-slip synthetic drives exactly and real ones only
#   approximately; with it the rear camera learns as well as the front.
# - The training step goes from frames to update in six numbered parts; the tool around it is appendix F's.
#
# ## References
#
# - V. Ravi Kumar et al., *SynDistNet*, WACV 2021: implementation details, Eq. 1, 4, 8, Tables 1–4.
# - L. Liu et al., *On the Variance of the Adaptive Learning Rate and Beyond* (RAdam), ICLR 2020.
# - M. Zhang et al., *Lookahead Optimizer: k steps forward, 1 step back*, NeurIPS 2019.
# - D. Eigen, C. Puhrsch, R. Fergus, *Depth Map Prediction from a Single Image using a Multi-Scale Deep
#   Network*, NeurIPS 2014 (the error measures).
# - V. Ravi Kumar et al., *FisheyeDistanceNet*, ICRA 2020 (backward-sequence training, scale from speed).
# - C. Godard et al., *Digging into Self-Supervised Monocular Depth Estimation* (monodepth2), ICCV 2019; its
#   KITTI evaluation, `evaluate_depth.py` and `splits/eigen_benchmark` in github.com/nianticlabs/monodepth2.
# - R. Garg et al., *Unsupervised CNN for Single View Depth Estimation*, ECCV 2016 (the crop); J. Uhrig et al.,
#   *Sparsity Invariant CNNs*, 3DV 2017 (KITTI's annotated depth).
#
# ## Exercise
#
# `exercises/09_training.py`: write Abs Rel and δ < 1.25 with the paper's cap, per image and averaged, and
# meet the mistakes that make published numbers disagree.
