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

from syndist.validation import check_finite, check_floating, check_positive, check_shape, check_tensor, format_shape

FORMS = ("paper", "omnidet", "kendall")
"""The regularisers of the uncertainty weighting: ``log(1 + σ)``, ``log(1 + σ²)``, ``log σ``."""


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
        ValueError: wrong shapes or dtypes, negative weights, or (for CPU labels) a label outside
            ``[0, S)`` that is not ``ignore_index``.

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
    if labels.device.type == "cpu":  # a range check on a GPU would wait for it: there gather reports it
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


# %%
#| export
def regulariser(log_variance: torch.Tensor, form: str = "paper") -> torch.Tensor:
    """The uncertainty term ``r(σ)`` of a task, as a function of ``s = log σ²`` (elementwise).

    - ``"paper"``: ``log(1 + σ) = softplus(s/2)`` (SynDistNet, Eq. 8);
    - ``"omnidet"``: ``log(1 + σ²) = softplus(s)`` (the authors' public code, OmniDet's ``UncertaintyLoss``);
    - ``"kendall"``: ``log σ = s/2`` (Kendall et al., CVPR 2018, Eq. 7, with ``s`` as they recommend).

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
# ## The module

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
#| export
class FixedWeighting(nn.Module):
    """Fixed task weights, ``Σ_i w_i · L_i``: the "MTL baseline" of the paper's Table 1 (a plain sum).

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
