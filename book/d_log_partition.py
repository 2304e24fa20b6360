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
# # D · Computing log Z(α), and the adaptive loss as a module
#
# Chapter 04 turns Barron's general robust loss $\rho(x, \alpha, c)$ into a negative log-likelihood,
#
# $$\begin{aligned}
#   \mathrm{NLL}(x, \alpha, c) &= \rho(x, \alpha, c) + \log c + \log Z(\alpha), \\
#   Z(\alpha) &= \int_{-\infty}^{\infty} \exp\big(-\rho(x, \alpha, 1)\big)\,dx,
# \end{aligned}$$
#
# so that the shape $\alpha$ can be learnt (SynDistNet, Sec. 3.3; Barron, CVPR 2019, Sec. 2). It uses two
# functions whose numerics this appendix holds: `general_loss`, $\rho$ itself, which must be accurate in value
# *and* in its gradient in $\alpha$ everywhere, including arbitrarily close to the special values $\alpha = 0$
# and $\alpha = 2$ where the printed formula is $0/0$; and `log_partition`, $\log Z(\alpha)$, which has no closed
# form and is read from a table computed here, once, by quadrature and stored in the package. The last
# section is the module `AdaptiveRobustLoss` that puts the two together with a learnt $\alpha$.
#
# Sections: 1 $\rho$ without cancellation · 2 the integral and the spline · 3 the stored table and its
# evaluation · 4 checks and the error of the spline · 5 the adaptive loss as a module.

# %%
#| hide
import math
import time
from collections.abc import Sequence

import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from torch import nn

from syndist.grading import check, compare
from syndist.validation import check_floating, check_positive, check_shape

torch.manual_seed(0)


def general_loss_naive(x: torch.Tensor, alpha: float, scale: float) -> torch.Tensor:
    """Barron's formula as printed (chapter 04): 0/0 at α = 0 and α = 2, and cancellation near them."""
    alpha = torch.tensor(alpha, dtype=x.dtype)
    b = (alpha - 2).abs()
    return b / alpha * (((x / scale) ** 2 / b + 1) ** (alpha / 2) - 1)


# %% [markdown]
# ## 1 · ρ without cancellation
#
# With $z = (x/c)^2$ and $b = |\alpha - 2|$, Barron's loss is
# $\rho = \tfrac{b}{\alpha}\big((1 + z/b)^{\alpha/2} - 1\big)$. Chapter 04 shows the printed formula returning NaN at
# $\alpha = 0$ and $\alpha = 2$ and wrong digits in float32 near them: the bracket subtracts two numbers that agree
# to seven digits, and the division by $\alpha$ blows the rounding error up; gradients in $\alpha$ divide by
# $\alpha^2$ and are worse.
#
# **The rewrite, twice, so that nothing cancels.** With $z = (x/c)^2$,
# $b = |\alpha - 2|$ and $L = \log(1 + z/b)$ (`log1p`), the bracket is $\exp(\tfrac{\alpha}{2}L) - 1$:
#
# - for $\alpha \le 1$: $\rho = \tfrac{b}{2}\,L\,\varphi\!\left(\tfrac{\alpha}{2} L\right)$ with $\varphi(u) = (e^u - 1)/u$,
#   which has no division by $\alpha$ at all. $\varphi$ is evaluated as `expm1(u) / u`, or by its Taylor series
#   $\sum_k u^k/(k+1)!$ when $|u|$ is small (0.5 in float32, 0.1 in float64), where autograd's derivative of
#   the quotient would cancel. At $\alpha = 0$ this is exactly $\log(1 + z/2)$: the Cauchy loss, with
#   continuous values *and* gradients in $\alpha$ across 0;
# - for $\alpha > 1$: writing $(1 + z/b)^{\alpha/2} = (1 + z/b)\,e^{\,s\,bL/2}$ with $s = \mathrm{sign}(\alpha - 2)$
#   gives $\rho = \big(z\,e^{v} + b\,(e^{v} - 1)\big)/\alpha$, $v = s\,bL/2$. Near $\alpha = 2$, $b L \to 0$, so
#   $v$ is small and `exp`/`expm1` are exact; no term is large, and nothing cancels. $b$ is clamped to the
#   machine epsilon.
#
# $\alpha = 2$ is selected with `torch.where`; $\alpha = \pm\infty$ are evaluated as $\pm 10^{20}$, where the two forms
# give Welsch's $1 - e^{-z/2}$ and $e^{z/2} - 1$ to a relative $10^{-20} z$. Each form is fed a harmless stand-in
# $\alpha$ where it is not selected, so that no overflow there turns the zero gradient `torch.where` sends it into
# $0 \cdot \infty = $ NaN. This careful path is for a *tensor* $\alpha$, which is differentiated; a fixed $\alpha$ given as a
# Python number needs no gradient in $\alpha$ and takes the direct form
# $\tfrac{b}{\alpha}\,\mathrm{expm1}\big(\tfrac{\alpha}{2}\log(1 + z/b)\big)$, accurate in value and in $\partial/\partial x$, in six
# operations instead of some forty.

# %%
#| default_exp robust_loss
#| export
"""Barron's general and adaptive robust loss (appendix D, for chapter 04's photometric term).

* :func:`general_loss`: ``ρ(x, α, c)``, accurate in value and in its gradient in ``α`` for every ``α``,
  including near 0 and 2; :func:`general_loss_derivative`: ``∂ρ/∂x``.
* :func:`log_partition`: ``log Z(α)`` for ``α ∈ [0, 2]``, a spline through a table computed once by quadrature
  (:func:`make_partition_table`) and stored here.
* :class:`AdaptiveRobustLoss`: the negative log-likelihood ``ρ + log c + log Z(α)`` with a learnt ``α``.

``syndist.losses`` imports ``general_loss``, ``log_partition`` and ``AdaptiveRobustLoss`` from here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from syndist.validation import check_floating, check_positive, check_shape

# φ(u) = (e^u − 1)/u = Σ_k u^k / (k+1)!, k = 0..8: 1/1!, 1/2!, …, 1/9!.
_EXPM1_RATIO_SERIES = tuple(1.0 / math.factorial(k + 1) for k in range(9))


def _expm1_ratio(u: torch.Tensor) -> torch.Tensor:
    """``φ(u) = (e^u − 1)/u`` (``φ(0) = 1``) with accurate values *and* derivatives near ``u = 0``.

    ``expm1(u)/u`` is accurate in value everywhere but ``u = 0``; its autograd derivative, a difference of two
    terms of size ``1/u``, loses ``eps/u²``. Below ``|u| < 0.5`` (float32, half) or ``0.1`` (float64) the
    Taylor series to ``u⁸/9!`` is used instead: truncation error below ``6e-10`` and ``3e-16`` relative there.
    """
    threshold = 0.1 if u.dtype == torch.float64 else 0.5
    small = u.abs() < threshold
    u_small = torch.where(small, u, torch.zeros_like(u))
    u_large = torch.where(small, torch.ones_like(u), u)
    series = torch.full_like(u, _EXPM1_RATIO_SERIES[-1])
    for coefficient in reversed(_EXPM1_RATIO_SERIES[:-1]):  # Horner
        series = series * u_small + coefficient
    return torch.where(small, series, torch.expm1(u_large) / u_large)


def _as_like(name: str, value, like: torch.Tensor) -> torch.Tensor:
    """A number or tensor as a tensor of ``like``'s dtype and device (differentiable for tensors)."""
    if isinstance(value, torch.Tensor):
        check_floating(name, value)
        return value.to(dtype=like.dtype, device=like.device)
    return torch.tensor(float(value), dtype=like.dtype, device=like.device)


def _general_loss_fixed(x: torch.Tensor, alpha: float, scale) -> torch.Tensor:
    """``general_loss`` for a Python-number ``α``: one branch chosen in Python, about 6 operations.

    No gradient in ``α`` is needed, so the direct form ``(b/α)·expm1((α/2)·log1p(z/b))`` is enough: ``expm1``
    keeps the value accurate to a few ulps for any ``α ≠ 0``, and its derivative in ``x``,
    ``(x/c²)·(1 + z/b)^(α/2 − 1)``, has no cancellation. ``α = 0, 2, ±∞`` are the closed forms.
    """
    z = (x / scale) ** 2
    if math.isnan(alpha):
        return torch.full_like(z, math.nan)
    if alpha == 2:
        return 0.5 * z
    if alpha == 0:
        return torch.log1p(0.5 * z)
    if alpha == -math.inf:
        return -torch.expm1(-0.5 * z)
    if alpha == math.inf:
        return torch.expm1(0.5 * z)
    b = max(abs(alpha - 2), torch.finfo(z.dtype).eps)
    return b / alpha * torch.expm1(0.5 * alpha * torch.log1p(z / b))


def general_loss(x: torch.Tensor, alpha, scale) -> torch.Tensor:
    """Barron's general robust loss ``ρ(x, α, c)``, every special case of ``α`` handled (CVPR 2019, Eq. 1).

    ``ρ = |α−2|/α · (((x/c)²/|α−2| + 1)^(α/2) − 1)``, with its limits: ``α = 2`` L2 ``½(x/c)²``, ``α = 0``
    Cauchy ``log(½(x/c)² + 1)``, ``α = −∞`` Welsch ``1 − exp(−½(x/c)²)``, ``α = +∞`` ``exp(½(x/c)²) − 1``;
    ``α = 1`` is Charbonnier ``√((x/c)² + 1) − 1`` and ``α = −2`` Geman-McClure.

    For a tensor ``α`` (learnt, hence differentiated) it is computed without cancellation in values or in
    gradients (appendix D, section 1): for ``α ≤ 1`` as ``(b/2)·L·φ(αL/2)`` with
    ``b = 2 − α``, ``L = log1p(z/b)``, ``z = (x/c)²`` and ``φ(u) = expm1(u)/u``; for ``α > 1`` as
    ``(z·e^v + b·expm1(v))/α`` with ``v = sign(α−2)·b·L/2``, ``b = |α−2|`` clamped to the dtype's machine
    epsilon; ``α = ±∞`` are evaluated as ``±1e20`` (relative error ``1e-20·z``), ``α = 2`` is selected
    exactly. Values and gradients in ``x`` and ``α`` are finite and continuous arbitrarily close to 0 and 2,
    in float32 and float64. The derivative in ``α`` tends to ``+∞`` like ``−(z/4)·log|α−2|`` as ``α → 2``
    (``ρ ≈ z/2 + ((α−2)/4)·z·log(z/|α−2|)``): it is not differentiable in ``α`` at 2, and the gradient
    returned at ``α = 2`` exactly is that of the ``½(x/c)²`` branch, 0.

    Args:
        x: residuals, any shape, floating point.
        alpha: shape ``α`` in ``[−∞, +∞]``: a number (a fixed shape: the cheap direct formula is used, no
            gradient in ``α``) or a tensor broadcastable with ``x`` (the two-form evaluation, differentiable
            in ``α``; forward + backward about ten times the cost of a number ``α``, ``bench/losses.py``).
        scale: scale ``c > 0`` (same units as ``x``): a number or a tensor broadcastable with ``x``. A tensor
            is not checked for positivity (that would synchronise with the GPU on every call).

    Returns:
        ``ρ`` with the broadcast shape of ``x``, ``alpha`` and ``scale``, in ``x``'s dtype; ``≥ 0``, 0 at
        ``x = 0``. NaN propagates: NaN where ``x``, ``alpha`` or a tensor ``scale`` is NaN (an elementwise
        building block; the losses that call it reject non-finite images).
    """
    check_floating("x", x)
    if not isinstance(scale, torch.Tensor):
        check_positive("scale", scale)
    if not isinstance(alpha, torch.Tensor):
        return _general_loss_fixed(x, float(alpha), scale)
    alpha = _as_like("alpha", alpha, x)
    scale = _as_like("scale", scale, x)
    z = (x / scale) ** 2
    # ±∞ → ±1e20: the α ≤ 1 form then gives 1 − e^(−z/2) and the α > 1 form e^(z/2) − 1, both to a relative
    # 1e-20·z, without two more branches. NaN stays NaN.
    alpha = alpha.clamp(-1e20, 1e20)
    low = alpha <= 1

    # α ≤ 1: ρ = (b/2)·L·φ(αL/2), no division by α. Stand-in α = 0 where not selected (finite for any z).
    alpha_low = torch.where(low, alpha, torch.zeros_like(alpha))
    b_low = 2 - alpha_low
    log_low = torch.log1p(z / b_low)
    rho_low = 0.5 * b_low * log_low * _expm1_ratio(0.5 * alpha_low * log_low)

    # α > 1: ρ = (z·e^v + b·expm1(v))/α, v = sign(α−2)·b·L/2, small near α = 2. Stand-in α = 1.5 where not
    # selected: there ρ grows like z^(3/4) and cannot overflow, which would turn the zero gradient that
    # torch.where sends into this branch into 0·∞ = NaN.
    alpha_high = torch.where(low, torch.full_like(alpha, 1.5), alpha)
    b_high = (alpha_high - 2).abs().clamp_min(torch.finfo(z.dtype).eps)
    sign = torch.where(alpha_high >= 2, 1.0, -1.0).to(z.dtype)
    v = 0.5 * sign * b_high * torch.log1p(z / b_high)
    rho_high = (z * torch.exp(v) + b_high * torch.expm1(v)) / alpha_high

    rho = torch.where(low, rho_low, rho_high)
    return torch.where(alpha == 2, 0.5 * z, rho)


def general_loss_derivative(x: torch.Tensor, alpha, scale) -> torch.Tensor:
    """The influence function ``ψ = ∂ρ/∂x = (x/c²)·((x/c)²/|α−2| + 1)^(α/2 − 1)`` in closed form.

    Limits: ``x/c²`` at ``α = 2``, ``2x/(x² + 2c²)`` at ``α = 0``, ``(x/c²)·exp(∓½(x/c)²)`` at ``α = ∓∞``.
    ``|α − 2|`` is clamped to the machine epsilon. For plots and tests (autograd of ``general_loss`` gives the
    same values).

    Args:
        x: residuals, any shape; ``alpha``, ``scale`` as in ``general_loss``.

    Returns:
        ``ψ`` with the broadcast shape, in ``x``'s dtype.
    """
    check_floating("x", x)
    alpha = _as_like("alpha", alpha, x)
    scale = _as_like("scale", scale, x)
    z = (x / scale) ** 2
    finite = torch.isfinite(alpha)
    safe_alpha = torch.where(finite, alpha, torch.zeros_like(alpha))
    b = (safe_alpha - 2).abs().clamp_min(torch.finfo(z.dtype).eps)
    psi = x / scale**2 * torch.exp((0.5 * safe_alpha - 1) * torch.log1p(z / b))
    psi = torch.where(alpha == 2, x / scale**2, psi)
    psi = torch.where(alpha == -math.inf, x / scale**2 * torch.exp(-0.5 * z), psi)
    z_inf = torch.where(alpha == math.inf, z, torch.zeros_like(z))
    return torch.where(alpha == math.inf, x / scale**2 * torch.exp(0.5 * z_inf), psi)



# %% [markdown]
# Checks: float32 against the printed formula evaluated in float64 (where its cancellation costs only
# $\sim 10^{-16}/|\delta|$), continuity across 0 and 2, the gradient in $\alpha$ next to 0 in float32 against
# float64, and the closed-form influence function against autograd.

# %%
r = torch.linspace(-6, 6, 241, dtype=torch.float64)
r32 = r.float()
for near in [0.0, 2.0]:
    for delta in [-1e-3, -1e-6, 1e-6, 1e-3]:
        # float32 against the printed formula in float64, where its cancellation costs only ~1e-16/|δ|
        compare(f"float32 vs naive float64, α = {near:g}{delta:+g}", general_loss(r32, near + delta, 1.0),
                general_loss_naive(r, near + delta, 1.0).float(), atol=1e-6, rtol=1e-5)
    jump = max(float((general_loss(r32, near + delta, 1.0) - general_loss(r32, near, 1.0)).abs().max()) for delta in (-1e-6, 1e-6))
    check(jump < 1e-3, f"continuous across α = {near:g}: |ρ(α ± 1e-6) − ρ(α)| ≤ {jump:.1e} for |x| ≤ 6")

alpha_grad = torch.tensor(1e-6, requires_grad=True)
general_loss(r32, alpha_grad, 1.0).sum().backward()
reference = torch.tensor(1e-6, dtype=torch.float64, requires_grad=True)
general_loss(r, reference, 1.0).sum().backward()
compare("∂ρ/∂α at α = 1e-6, float32 vs float64", alpha_grad.grad, reference.grad.float(), rtol=1e-5, atol=1e-4)

xs = r.clone().requires_grad_(True)
for alpha in [-math.inf, -2.0, 0.0, 0.5, 1.0, 1.999, 2.0, 3.0]:
    (grad,) = torch.autograd.grad(general_loss(xs, alpha, 0.7).sum(), xs)
    compare(f"ψ closed form vs autograd, α = {alpha:g}", general_loss_derivative(r, alpha, 0.7), grad, atol=1e-10, rtol=0)

# %% [markdown]
# One property the printed formula hides: **ρ is continuous in α at 2 but has a vertical tangent there.**
# Expanding around $\alpha = 2$ gives
# $\rho \approx \tfrac{z}{2} + \tfrac{\alpha - 2}{4}\, z \log\dfrac{z}{|\alpha - 2|}$, so $\partial\rho/\partial\alpha$ grows like
# $-\tfrac{z}{4}\log|\alpha - 2|$, by $\tfrac{z}{4}\ln 10 \approx 0.576\,z$ per decade of $|\alpha - 2|$, on both
# sides. (A commented-out draft paragraph in the paper's source calls the loss smooth in $\alpha$; it is,
# everywhere but at 2.) The finite differences in float64 confirm it, and show why the adaptive loss keeps
# $\alpha$ inside $(0.001, 1.999)$:

# %%
def slope_in_alpha(alpha: float, x: float = 1.0) -> float:
    h = abs(alpha - 2) / 100
    values = general_loss(torch.tensor([x, x], dtype=torch.float64), torch.tensor([alpha - h, alpha + h], dtype=torch.float64), 1.0)
    return float((values[1] - values[0]) / (2 * h))


slopes = {gap: slope_in_alpha(2 - gap) for gap in [1e-2, 1e-4, 1e-6, 1e-8]}
for gap, slope in slopes.items():
    print(f"|α − 2| = {gap:.0e}:  ∂ρ/∂α at x = 1 ≈ {slope:.4f}")
per_decade = [(slopes[g2] - slopes[g1]) / 2 for g1, g2 in [(1e-4, 1e-6), (1e-6, 1e-8)]]
compare("growth per decade vs ln(10)/4", torch.tensor(per_decade), torch.full((2,), math.log(10) / 4), atol=2e-3, rtol=0)

# %% [markdown]
# ## 2 · The integral and the spline
#
# $\log Z(\alpha)$ has no closed form but at a few points: $Z(0) = \pi\sqrt2$ (the Cauchy integral
# $\int (1 + x^2/2)^{-1} dx$), $Z(1) = 2e\,K_1(1)$ (a modified Bessel function) and $Z(2) = \sqrt{2\pi}$. Barron
# tabulates it once, by numerical integration, and interpolates with a cubic spline at run time; so do we, and
# the table is produced by the code below (`make_partition_table`) and stored in the package as
# literal numbers, so that importing `syndist.robust_loss` integrates nothing.
#
# **The integral.** The integrand is even, and for small $\alpha$ its tails fall off only like $2/x^2$: a grid in
# $x$ would need to reach $10^{16}$. The substitution $x = \sinh s$ turns those tails into $4e^{-s}$, so that
# $s \in [0, 40]$ holds everything to $10^{-17}$; the new integrand $e^{-\rho(\sinh s)}\cosh s$ is smooth and
# even in $s$, for which the trapezoidal rule converges exponentially fast. A step of 0.02 is exact to
# rounding (the tests compare it with a step half as long).
#
# **Where the spline struggles.** The expansion of $\rho$ around $\alpha = 2$ (section 1) carries over to the
# integral: $\log Z(\alpha) = \log\sqrt{2\pi} + \tfrac{\alpha - 2}{4}\log|\alpha - 2| + O(\alpha - 2)$, since
# $E[x^2] = 1$ under the normal distribution. A cubic cannot follow $(\alpha - 2)\log|\alpha - 2|$, so we
# subtract this singular part $S(\alpha)$ exactly and interpolate $f = \log Z - S$. Near $\alpha = 0$ the
# function is smooth but changes fast (the tails are about to stop being integrable). So the knots are
# uniform not in $\alpha$ but in $t(\alpha) = \alpha - \sqrt{2 - \alpha} - 0.2\,(e^{-10\alpha} - 1)$, whose slope
# $dt/d\alpha = 1 + \tfrac{1}{2\sqrt{2-\alpha}} + 2e^{-10\alpha}$ crowds knots near both ends, and the spline is a
# cubic Hermite spline in $t$ through the value and the derivative of $f$ at 129 knots, both computed by the
# quadrature (the derivative by autograd through it). The error, measured below against direct quadrature, is
# below $5 \cdot 10^{-8}$ in $\log Z$ and $10^{-3}$ in its derivative (largest next to $\alpha = 2$, where the
# derivative itself diverges).

# %%
#| export
PARTITION_ALPHA_MAX = 2.0
"""``log_partition`` is tabulated on ``α ∈ [0, 2]``: ``Z`` diverges for ``α < 0``, and SynDistNet's adaptive
``α`` lives in ``(0, 2)``."""
PARTITION_KNOTS = 128
"""Intervals of the cubic Hermite spline of ``log Z`` (129 knots, uniform in ``t(α)``)."""


def partition_coordinate(alpha: torch.Tensor) -> torch.Tensor:
    """The spline's coordinate ``t(α) = α − √(2 − α) − 0.2·(e^(−10α) − 1)`` on ``α ∈ [0, 2]``.

    Increasing, with ``dt/dα = 1 + 1/(2√(2−α)) + 2e^(−10α)``: knots uniform in ``t`` crowd near ``α = 0``
    (where ``log Z`` changes fastest) and ``α = 2`` (where ``log Z`` has a ``(α−2)·log|α−2|`` term).
    ``2 − α`` is clamped to the smallest normal number, so the derivative is finite at ``α = 2``.
    """
    gap = (2 - alpha).clamp_min(torch.finfo(alpha.dtype).tiny)
    return alpha - gap.sqrt() - 0.2 * torch.expm1(-10 * alpha)


def partition_singular_part(alpha: torch.Tensor) -> torch.Tensor:
    """``S(α) = ((α − 2)/4)·log|α − 2|``, the part of ``log Z(α)`` a cubic cannot follow near ``α = 2``.

    From ``ρ ≈ z/2 + ((α−2)/4)·z·log(z/|α−2|)`` and ``E[x²] = 1`` under the normal distribution. ``2 − α``
    is clamped to the smallest normal number (``S(2) = 0``).
    """
    gap = (2 - alpha).clamp_min(torch.finfo(alpha.dtype).tiny)
    return -0.25 * gap * gap.log()


def integrate_log_partition(alpha: torch.Tensor, step: float = 0.02, upper: float = 40.0):
    """``log Z(α) = log ∫ exp(−ρ(x, α, 1)) dx`` and its derivative in ``α``, by numerical integration.

    Substitutes ``x = sinh s`` (tails ``~2/x²`` become ``~4e^(−s)``) and applies the trapezoidal rule on
    ``s ∈ [0, upper]``, which converges exponentially for this smooth, even integrand:
    ``Z = 2 ∫₀^∞ exp(−ρ(sinh s)) cosh s ds``. The derivative is autograd through the quadrature. For the
    table generator and the tests, not for run time (``log_partition`` reads the table).

    Args:
        alpha: ``K`` values of ``α ≥ 0`` (1-D; float64 recommended).
        step, upper: the trapezoidal step and the end of the ``s`` range.

    Returns:
        ``(log_z, d_log_z)``: two ``K`` tensors of ``alpha``'s dtype.
    """
    check_shape("alpha", alpha, "K")
    s = torch.arange(0.0, upper + step / 2, step, dtype=alpha.dtype, device=alpha.device)  # M
    weights = torch.cosh(s) * step
    weights[0] = weights[0] / 2  # trapezoid: half weight at s = 0 (the integrand is even in s)
    values, slopes = [], []
    for chunk in alpha.detach().split(16):  # 16×M at a time, to bound memory
        chunk = chunk.clone().unsqueeze(1).requires_grad_(True)  # K'×1
        with torch.enable_grad():
            log_z = torch.log(2 * (weights * torch.exp(-general_loss(torch.sinh(s), chunk, 1.0))).sum(1))
            (slope,) = torch.autograd.grad(log_z.sum(), chunk)
        values.append(log_z.detach())
        slopes.append(slope.squeeze(1))
    return torch.cat(values), torch.cat(slopes)


def partition_knots(knots: int = PARTITION_KNOTS, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The ``knots + 1`` values of ``α`` whose ``t(α)`` are uniform on ``[t(0), t(2)]``, by bisection."""
    ends = partition_coordinate(torch.tensor([0.0, PARTITION_ALPHA_MAX], dtype=dtype))
    targets = torch.linspace(float(ends[0]), float(ends[1]), knots + 1, dtype=dtype)
    low, high = torch.zeros_like(targets), torch.full_like(targets, PARTITION_ALPHA_MAX)
    for _ in range(60):  # t is increasing: halve [low, high] 60 times, below float64 resolution
        middle = (low + high) / 2
        above = partition_coordinate(middle) > targets
        high, low = torch.where(above, middle, high), torch.where(above, low, middle)
    alpha = (low + high) / 2
    alpha[0], alpha[-1] = 0.0, PARTITION_ALPHA_MAX
    return alpha


def make_partition_table(knots: int = PARTITION_KNOTS, step: float = 0.02) -> tuple[tuple[float, float], ...]:
    """Compute the spline table of ``log Z``: ``(f, df/dt)`` at each knot, ``f = log Z − S``.

    ``df/dt = (d log Z/dα − dS/dα) / (dt/dα)``, with ``dS/dα = (log(2 − α) + 1)/4`` and
    ``dt/dα = 1 + 1/(2√(2 − α)) + 2e^(−10α)``; at ``α = 2``, ``dt/dα = ∞`` and ``df/dt = 0``.
    Runs in about a second; ``scripts/make_partition_table.py`` writes the result into appendix D.

    Returns:
        ``knots + 1`` pairs of Python floats.
    """
    alpha = partition_knots(knots)
    log_z, d_log_z = integrate_log_partition(alpha, step=step)
    gap = (2 - alpha).clamp_min(torch.finfo(alpha.dtype).tiny)
    d_singular = 0.25 * (gap.log() + 1)
    dt_dalpha = 1 + 0.5 / gap.sqrt() + 2 * torch.exp(-10 * alpha)
    values = log_z - partition_singular_part(alpha)
    slopes = (d_log_z - d_singular) / dt_dalpha
    slopes[-1] = 0.0  # α = 2: dα/dt = 0
    return tuple((float(v), float(d)) for v, d in zip(values, slopes))


def partition_table_source(table: Sequence[tuple[float, float]]) -> str:
    """The table as the Python literal stored in appendix D (``repr`` of each float: exact round trip)."""
    rows = "\n".join(f"    ({value!r}, {slope!r})," for value, slope in table)
    return f"_PARTITION_TABLE = (\n{rows}\n)\n"


# %% [markdown]
# ## 3 · The stored table, and its evaluation
#
# The table, produced by `make_partition_table()` and written here by
# `python scripts/make_partition_table.py --write` (then `syndist export`); a cell below and the tests
# recompute it and compare.

# %%
#| export
#| hide
# <partition-table>  generated by make_partition_table(); regenerate: python scripts/make_partition_table.py --write
_PARTITION_TABLE = (
    (1.8378770664093456, -0.38259705824911855),
    (1.8270528426074375, -0.38441449904036934),
    (1.8161526150501932, -0.3879123437434271),
    (1.8051340549964248, -0.3927481968565135),
    (1.7939631356630492, -0.39866571756580566),
    (1.7826124368907943, -0.405447776717599),
    (1.771060428760276, -0.4128911629028929),
    (1.759291301400575, -0.4207921718520436),
    (1.7472950986129208, -0.42893911300862386),
    (1.7350679843467347, -0.4371102512978164),
    (1.7226124979339803, -0.44507658739140626),
    (1.7099376682452283, -0.45260896296555553),
    (1.6970588760749639, -0.4594885912119157),
    (1.6839973877488026, -0.46551951358999366),
    (1.6707795332342166, -0.4705409567733323),
    (1.6574355628009783, -0.4744373901814208),
    (1.6439982747184205, -0.47714443607157125),
    (1.6305015477045546, -0.47864962682017714),
    (1.616978925040127, -0.47898809265409453),
    (1.603462380333042, -0.4782342506690337),
    (1.5899813550765356, -0.47649116657171625),
    (1.5765621083140426, -0.47387936670891573),
    (1.5632273720915326, -0.4705265713333323),
    (1.5499962720220797, -0.4665592925648993),
    (1.536884453554295, -0.4620966904811778),
    (1.5239043499695515, -0.4572466427988679),
    (1.5110655336449865, -0.45210371028190766),
    (1.4983751030960315, -0.44674856095801563),
    (1.4858380709505319, -0.44124840951330124),
    (1.473457729813321, -0.4356580864190511),
    (1.4612359826961214, -0.4300214359354039),
    (1.449173631953134, -0.42437282803098697),
    (1.4372706256502634, -0.4187386433418916),
    (1.4255262634205916, -0.41313864789426374),
    (1.4139393655903216, -0.4075872156773255),
    (1.402508410123866, -0.40209438481328225),
    (1.3912316420760742, -0.396666750220886),
    (1.3801071600071892, -0.3913082053093932),
    (1.3691329833879131, -0.38602054982670414),
    (1.3583071045131339, -0.3808039823701983),
    (1.3476275279241419, -0.37565749556145517),
    (1.3370922998507444, -0.3705791903678543),
    (1.3266995297464148, -0.36556652408932894),
    (1.316447405608932, -0.36061650445975885),
    (1.3063342044557331, -0.3557258403333442),
    (1.2963582990533673, -0.3508910576347948),
    (1.2865181617780141, -0.34610858768732033),
    (1.2768123663025368, -0.3413748336987196),
    (1.2672395876585587, -0.3366862200691451),
    (1.2577986011038482, -0.33203922826133764),
    (1.2484882801306705, -0.3274304222192114),
    (1.2393075938754325, -0.3228564657079229),
    (1.230255604130153, -0.3183141334542765),
    (1.2213314621090572, -0.3138003175696193),
    (1.212534405086389, -0.30931203042031546),
    (1.2038637529923317, -0.3048464048584005),
    (1.1953189050311024, -0.30040069252456236),
    (1.1868993363675093, -0.2959722607769447),
    (1.1786045949144626, -0.29155858867404383),
    (1.170434298243284, -0.2871572623414116),
    (1.1623881306305035, -0.28276596997456777),
    (1.1544658402485628, -0.27838249667007126),
    (1.1466672365031478, -0.2740047192296359),
    (1.1389921875163007, -0.26963060104571895),
    (1.1314406177518175, -0.2652581871489504),
    (1.1240125057774888, -0.2608855994763409),
    (1.1167078821573126, -0.2565110324030562),
    (1.1095268274657732, -0.25213274856853446),
    (1.1024694704155562, -0.24774907501902946),
    (1.0955359860895169, -0.2433583996825912),
    (1.088726594267346, -0.23895916818852514),
    (1.0820415578370597, -0.23454988104111252),
    (1.0754811812811873, -0.23012909115648816),
    (1.0690458092272725, -0.22569540177186873),
    (1.0627358250520325, -0.22124746473760523),
    (1.0565516495281935, -0.2167839792046997),
    (1.0504937395026204, -0.21230369072341806),
    (1.044562586593873, -0.20780539077240595),
    (1.0387587158967029, -0.20328791674228783),
    (1.033082684680258, -0.19875015240314833),
    (1.027535081065847, -0.19419102889161913),
    (1.0221165226689921, -0.1896095262606429),
    (1.0168276551891917, -0.1850046756434938),
    (1.0116691509291902, -0.1803755620934913),
    (1.0066417072236877, -0.17572132817226765),
    (1.0017460447551656, -0.17104117837272417),
    (0.9969829057318667, -0.16633438447828436),
    (0.9923530518998458, -0.16160029197812492),
    (0.9878572623573446, -0.156838327679254),
    (0.983496331135413, -0.1520480086812242),
    (0.9792710645036282, -0.1472289529086574),
    (0.9751822779537609, -0.14238089143153618),
    (0.9712307928071885, -0.13750368284451062),
    (0.9674174323835233, -0.13259733002562127),
    (0.9637430176580565, -0.12766199965357458),
    (0.9602083623239817, -0.12269804493306748),
    (0.9568142671614712, -0.11770603206223727),
    (0.9535615135992451, -0.11268677107829927),
    (0.9504508563345938, -0.10764135184078572),
    (0.9474830148543492, -0.10257118606149675),
    (0.9446586636711303, -0.0974780564724866),
    (0.9419784210553458, -0.09236417444595797),
    (0.939442836002611, -0.08723224765258566),
    (0.9370523731268802, -0.08208555967989092),
    (0.9348073951097045, -0.07692806394542835),
    (0.9327081422631464, -0.07176449475038807),
    (0.9307547086749113, -0.06660049895262489),
    (0.9289470142953189, -0.06144279252541021),
    (0.9272847721919253, -0.05629934724867648),
    (0.9257674500328573, -0.051179614002095086),
    (0.9243942246564851, -0.04609479065409743),
    (0.9231639283335314, -0.041058144439920154),
    (0.9220749850162681, -0.036085401077800984),
    (0.9211253344840244, -0.031195215773210848),
    (0.9203123418182626, -0.026409744782977262),
    (0.919632689055857, -0.02175534038140399),
    (0.9190822451586965, -0.017263396783320357),
    (0.9186559095907879, -0.01297137941661518),
    (0.9183474238205399, -0.008924073788392417),
    (0.9181491440256082, -0.005175090434546925),
    (0.9180517673447373, -0.001788653176937065),
    (0.9180440036252442, 0.0011583340269847248),
    (0.9181121857580686, 0.0035740306014500657),
    (0.9182398166829755, 0.005349507297861518),
    (0.9184070653895898, 0.0063574845816439995),
    (0.9185902609269431, 0.006453957195983975),
    (0.9187615272005514, 0.005487875270502017),
    (0.9188889555586501, 0.0033335491266024172),
    (0.9189385332046728, 0.0),
)
# </partition-table>

# %% [markdown]
# Evaluating the spline: find the interval of $t(\alpha)$, blend the two knots' values and slopes with the
# Hermite basis, add $S(\alpha)$ back. Everything is a differentiable tensor expression, so $\partial\log Z/\partial\alpha$
# comes from autograd.

# %%
#| export
# t(0) = −√2 and t(2) = 2.2 − 0.2·e^(−20): the ends of the spline's coordinate, as Python numbers.
_PARTITION_T_START = -math.sqrt(2.0)
_PARTITION_T_END = PARTITION_ALPHA_MAX - 0.2 * math.expm1(-10 * PARTITION_ALPHA_MAX)


def partition_table(dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """The stored spline table as a ``(K+1)×2`` tensor: ``f = log Z − S`` and ``df/dt`` at each knot."""
    return torch.tensor(_PARTITION_TABLE, dtype=dtype, device=device)


def _log_partition(alpha: torch.Tensor, table: torch.Tensor | None = None) -> torch.Tensor:
    """The spline evaluation of ``log_partition``, without the range check.

    ``table`` is ``partition_table()`` already on ``alpha``'s device (a module keeps it as a buffer, so that
    no host-to-device copy happens per call); ``None`` builds it.
    """
    table = partition_table(alpha.dtype, alpha.device) if table is None else table.to(alpha.dtype)  # (K+1)×2
    knots = table.shape[0] - 1
    step = (_PARTITION_T_END - _PARTITION_T_START) / knots
    position = (partition_coordinate(alpha) - _PARTITION_T_START) / step
    index = position.detach().nan_to_num(0.0).floor().clamp(0, knots - 1).long()  # NaN α stays NaN via u
    u = position - index  # position inside the interval, in [0, 1]
    f0, d0 = table[index, 0], table[index, 1] * step
    f1, d1 = table[index + 1, 0], table[index + 1, 1] * step
    u2, u3 = u * u, u * u * u
    spline = (2 * u3 - 3 * u2 + 1) * f0 + (u3 - 2 * u2 + u) * d0 + (3 * u2 - 2 * u3) * f1 + (u3 - u2) * d1
    return spline + partition_singular_part(alpha)


def log_partition(alpha) -> torch.Tensor:
    """``log Z(α)``, the log partition function of Barron's adaptive loss, ``Z(α) = ∫ exp(−ρ(x, α, 1)) dx``.

    A cubic Hermite spline through 129 knots uniform in ``t(α)`` (``partition_coordinate``) of
    ``log Z − S(α)``, with ``S(α) = ((α−2)/4)·log|α−2|`` added back exactly; the table is computed by
    ``make_partition_table`` (trapezoidal quadrature) and stored in the package: no integration at run time.
    Error below ``5e-8`` in the value and ``1e-3`` in the derivative (measured); differentiable in ``α``.
    ``Z(0) = π√2``, ``Z(1) = 2e·K₁(1)``, ``Z(2) = √(2π)``. The derivative tends to ``−∞`` like
    ``log|α − 2|/4`` as ``α → 2``; at ``α = 2`` exactly the spline's finite one-sided slope is returned.

    Args:
        alpha: ``α ∈ [0, 2]``, a number or a floating-point tensor of any shape.

    Returns:
        ``log Z(α)``, a tensor of ``alpha``'s shape and dtype (float32 for a number).

    Raises:
        ValueError: ``"alpha: expected values in [0, 2], got 2.5"`` (``Z`` is infinite for ``α < 0``; the
            table ends at 2). The check synchronises with the GPU; ``AdaptiveRobustLoss`` skips it, its ``α``
            being in range by construction.
    """
    alpha = alpha if isinstance(alpha, torch.Tensor) else torch.tensor(float(alpha))
    check_floating("alpha", alpha)
    outside = ~((alpha >= 0) & (alpha <= PARTITION_ALPHA_MAX))
    if bool(outside.any()):
        raise ValueError(f"alpha: expected values in [0, 2], got {alpha[outside].flatten()[0].item():g}")
    return _log_partition(alpha)


# %% [markdown]
# ## 4 · Checks, and the error of the spline
#
# The stored table is what the code computes; the closed forms at 0, 1, 2 (with $K_1(1)$ from `mpmath`, frozen
# here); the spline against direct quadrature between the knots, including very close to 2; and the density
# $e^{-\mathrm{NLL}}$ it defines integrates to 1, by another quadrature than the table's.

# %%
from syndist import robust_loss

start = time.perf_counter()
recomputed = robust_loss.make_partition_table()
print(f"make_partition_table: {time.perf_counter() - start:.2f} s for {len(recomputed)} knots")
compare("stored table vs recomputed", torch.tensor(robust_loss._PARTITION_TABLE), torch.tensor(recomputed), atol=1e-12, rtol=0)

BESSEL_K1_OF_1 = 0.60190723019723457474  # mpmath.besselk(1, 1), 20 digits
closed_forms = torch.tensor([math.log(math.pi * math.sqrt(2)), math.log(2 * math.e * BESSEL_K1_OF_1),
                             0.5 * math.log(2 * math.pi)], dtype=torch.float64)
compare("log Z at α = 0, 1, 2 (closed forms)", robust_loss.log_partition(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)),
        closed_forms, atol=1e-10, rtol=0)

between = torch.cat([torch.linspace(0.0005, 1.9995, 97, dtype=torch.float64),
                     2 - torch.logspace(-8, -2, 7, dtype=torch.float64)])
direct, direct_slope = robust_loss.integrate_log_partition(between)
alpha_probe = between.clone().requires_grad_(True)
spline = robust_loss.log_partition(alpha_probe)
(spline_slope,) = torch.autograd.grad(spline.sum(), alpha_probe)
compare("log Z: spline vs quadrature", spline.detach(), direct, atol=1e-7, rtol=0)
compare("d log Z/dα: spline vs quadrature", spline_slope, direct_slope, atol=2e-3, rtol=0)


def density_mass(alpha: float, scale: float) -> float:
    """∫ exp(−NLL) dx by trapezoids on [0, c] in x, then in u = log(x/c) (not the table's quadrature)."""
    log_z = float(log_partition(torch.tensor(alpha, dtype=torch.float64)))
    density = lambda x: torch.exp(-(general_loss(x, alpha, scale) + math.log(scale) + log_z))
    inner = torch.linspace(0.0, scale, 20001, dtype=torch.float64)
    u = torch.linspace(0.0, 40.0, 40001, dtype=torch.float64)
    outer = scale * torch.exp(u)
    return 2 * float(torch.trapezoid(density(inner), inner) + torch.trapezoid(density(outer) * outer, u))


for alpha, scale in [(0.001, 0.01), (0.5, 1.0), (1.7, 0.1), (1.999, 0.01)]:
    compare(f"∫ exp(−NLL) dx, α = {alpha}, c = {scale}", density_mass(alpha, scale), 1.0, atol=2e-6, rtol=0)

# %% [markdown]
# The spline's error along $\alpha$, against direct quadrature at 2,000 points between the knots (the knots
# themselves are marked on $\log Z$): below $5 \cdot 10^{-8}$ everywhere, largest at the two ends, where the
# knots are crowded for a reason: near 0 $\log Z$ changes fastest, near 2 its derivative diverges.

# %%
#| echo: false
dense = torch.linspace(0.0, 2.0, 2001, dtype=torch.float64)[1:-1]
dense_error = (log_partition(dense) - integrate_log_partition(dense)[0]).abs()
knots = partition_knots()
fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
axes[0].plot(dense, log_partition(dense), color="C0", label="log Z(α), spline")
axes[0].plot(knots, log_partition(knots), "|", color="C3", ms=8, label=f"{len(knots)} knots, uniform in t(α)")
axes[0].set(title="log Z(α) and the knots of its spline", xlabel="α")
axes[1].semilogy(dense, dense_error.clamp_min(1e-17), color="C1")
axes[1].axhline(5e-8, color="0.5", ls="--", lw=1)
axes[1].set(title="|spline − quadrature|", xlabel="α", ylim=(1e-17, 1e-6))
for ax in axes:
    ax.grid(alpha=0.3)
axes[0].legend(fontsize=8)
plt.tight_layout()
plt.show()
worst = int(dense_error.argmax())
check(float(dense_error[worst]) < 5e-8,
      f"the spline is within 5e-8 of the quadrature on [0, 2]: at most {float(dense_error[worst]):.1e}, at α = {float(dense[worst]):.3f}")

# %% [markdown]
# ## 5 · The adaptive loss as a module
#
# Chapter 04, section 5, makes $\alpha$ (and optionally $c$) a parameter: $\alpha = \alpha_{lo} + (\alpha_{hi} - \alpha_{lo})\,\sigma(\ell)$,
# $c = c_{lo} + \mathrm{softplus}(\ell_c)$. The module holds $\ell$ and $\ell_c$ and nothing else that learns. Two details
# are numerical: the learnt scale starts from $c_0$ through the inverse softplus, written
# $y + \log(-\mathrm{expm1}(-y))$ so that it neither overflows for a large $c_0$ nor cancels for a small one; and the
# spline table of section 3 is a non-persistent buffer, so that it follows the module to its device (no
# host-to-device copy per call) without entering the state dict. A fixed $c$ is a float64 buffer: a float64 loss
# then uses $c = 0.01$ exactly.

# %%
#| export
def _inverse_softplus(y: float) -> float:
    """``softplus⁻¹(y) = log(e^y − 1)`` for ``y > 0``, written ``y + log(−expm1(−y))`` to avoid overflow."""
    return y + math.log(-math.expm1(-y))


class AdaptiveRobustLoss(nn.Module):
    """Barron's adaptive loss: the negative log-likelihood ``ρ(x, α, c) + log c + log Z(α)``, ``α`` learnt.

    ``α = α_lo + (α_hi − α_lo)·sigmoid(ℓ)`` (a parameter ``ℓ``); the scale is fixed (a buffer, SynDistNet's
    ``c = 0.01``) or learnt as ``c = c_lo + softplus(ℓ_c)``. One ``α`` and one ``c`` are shared by every
    element. Minimising ``ρ`` alone would drive ``α`` to ``α_lo`` (``∂ρ/∂α ≥ 0``); ``log Z(α)`` is what
    makes ``α`` learnable (chapter 04, section 3).

    Args:
        alpha_lo, alpha_hi: the open range of ``α``, ``0 ≤ α_lo < α_hi ≤ 2``.
        alpha_init: initial ``α``, strictly inside the range; the middle by default.
        scale_init: initial (or fixed) ``c > 0``, in the residual's units.
        learn_scale: learn ``c`` through a softplus instead of keeping it fixed.
        scale_lo: the lower bound of a learnt ``c``, ``0 ≤ scale_lo < scale_init``.

    Example:
        ``loss = AdaptiveRobustLoss()(residual).mean()``; ``loss.alpha()`` is the current ``α``.
    """

    def __init__(self, alpha_lo: float = 0.001, alpha_hi: float = 1.999, alpha_init: float | None = None,
                 scale_init: float = 0.01, learn_scale: bool = False, scale_lo: float = 1e-5) -> None:
        super().__init__()
        if not 0 <= alpha_lo < alpha_hi <= PARTITION_ALPHA_MAX:
            raise ValueError(f"alpha_lo, alpha_hi: expected 0 ≤ alpha_lo < alpha_hi ≤ 2, got {alpha_lo}, {alpha_hi}")
        alpha_init = (alpha_lo + alpha_hi) / 2 if alpha_init is None else alpha_init
        if not alpha_lo < alpha_init < alpha_hi:
            raise ValueError(f"alpha_init: expected in ({alpha_lo}, {alpha_hi}), got {alpha_init}")
        if not 0 <= scale_lo < scale_init:
            raise ValueError(f"scale_init: expected > scale_lo = {scale_lo} ≥ 0, got {scale_init}")
        self.alpha_lo, self.alpha_hi, self.scale_lo, self.learn_scale = alpha_lo, alpha_hi, scale_lo, learn_scale
        fraction = (alpha_init - alpha_lo) / (alpha_hi - alpha_lo)
        self.alpha_logit = nn.Parameter(torch.tensor(math.log(fraction / (1 - fraction))))
        if learn_scale:
            self.scale_logit = nn.Parameter(torch.tensor(_inverse_softplus(scale_init - scale_lo)))
        else:
            # float64, like the table: a float64 loss then uses c exactly (a float32 0.01 is 0.0099999998).
            self.register_buffer("fixed_scale", torch.tensor(float(scale_init), dtype=torch.float64))
        # The spline of log Z travels with the module (.to(device)); a constant, so not in the state dict.
        self.register_buffer("partition_table", partition_table(torch.float64), persistent=False)

    def alpha(self) -> torch.Tensor:
        """The current shape ``α`` (a 0-d tensor, differentiable)."""
        return self.alpha_lo + (self.alpha_hi - self.alpha_lo) * torch.sigmoid(self.alpha_logit)

    def scale(self) -> torch.Tensor:
        """The current scale ``c`` (a 0-d tensor; differentiable when learnt)."""
        if self.learn_scale:
            return self.scale_lo + F.softplus(self.scale_logit)
        return self.fixed_scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood of every element of ``x`` (any shape): ``ρ(x, α, c) + log c + log Z(α)``."""
        alpha, scale = self.alpha(), self.scale()
        log_z = _log_partition(alpha, self.partition_table)
        return general_loss(x, alpha, scale) + torch.log(scale).to(x.dtype) + log_z.to(x.dtype)

    def extra_repr(self) -> str:
        return f"alpha ∈ ({self.alpha_lo}, {self.alpha_hi}), learn_scale={self.learn_scale}"


# %% [markdown]
# Checks: the module at its initial $\alpha = 1$ against the closed form of the Charbonnier NLL,
# $\sqrt{(x/c)^2 + 1} - 1 + \log c + \log(2e\,K_1(1))$; the inverse softplus against torch's softplus; what the
# state dict holds.

# %%
from syndist.robust_loss import AdaptiveRobustLoss, _inverse_softplus

residual = torch.linspace(-0.05, 0.05, 11, dtype=torch.float64)
charbonnier_nll = torch.sqrt((residual / 0.01) ** 2 + 1) - 1 + math.log(0.01) + math.log(2 * math.e * BESSEL_K1_OF_1)
compare("NLL at α = 1, c = 0.01 vs closed form", AdaptiveRobustLoss().double()(residual), charbonnier_nll, atol=1e-7, rtol=0)
for y in [1e-4, 0.01, 1.0, 30.0, 800.0]:
    compare(f"softplus(softplus⁻¹({y:g}))", F.softplus(torch.tensor(_inverse_softplus(y), dtype=torch.float64)),
            torch.tensor(y, dtype=torch.float64), atol=0, rtol=1e-12)
check(set(AdaptiveRobustLoss().state_dict()) == {"alpha_logit", "fixed_scale"}
      and set(AdaptiveRobustLoss(learn_scale=True).state_dict()) == {"alpha_logit", "scale_logit"},
      "the state dict holds the learnt logits (and a fixed scale), not the spline table")

# %% [markdown]
# ## Summary
#
# - $\rho$ is evaluated as $\tfrac b2 L\,\varphi(\tfrac\alpha2 L)$ for $\alpha \le 1$ and $(z e^v + b\,(e^v - 1))/\alpha$ above, with
#   $\alpha = 2$ selected exactly and $\pm\infty$ as $\pm 10^{20}$: values and gradients in $x$ and $\alpha$ are accurate
#   arbitrarily close to 0 and 2, in float32. A Python-number $\alpha$ takes a six-operation direct form.
# - $\rho$ has a vertical tangent in $\alpha$ at 2, which is why the adaptive $\alpha$ stays below 1.999.
# - $\log Z(\alpha)$ is a trapezoidal quadrature after $x = \sinh s$, tabulated once at 129 knots uniform in
#   $t(\alpha)$, interpolated by a cubic Hermite spline after subtracting $((\alpha-2)/4)\log|\alpha-2|$ exactly;
#   the table is regenerated and checked by `scripts/make_partition_table.py`.
# - `AdaptiveRobustLoss` learns $\alpha$ through a sigmoid (and $c$ through a softplus) and carries the table as a
#   buffer; at $\alpha = 1$ it is the Charbonnier NLL in closed form.
#
# ## References
#
# - J. T. Barron. *A General and Adaptive Robust Loss Function.* CVPR 2019 (Sec. 2, the partition function and
#   its spline approximation).
# - V. Ravi Kumar et al. *SynDistNet.* WACV 2021 (Sec. 3.3, the adaptive loss in the reconstruction term).
# - L. N. Trefethen, J. A. C. Weideman. *The exponentially convergent trapezoidal rule.* SIAM Review 56(3), 2014.
