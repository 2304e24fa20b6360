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
# # Exercise 08 · where the paper's σ settles, by Newton's method
#
# SynDistNet weighs each task's loss $L$ by a learnt $\sigma$ (chapter 08, the paper's Eq. 8); one task's part
# of the total is
#
# $$T(\sigma) = \frac{L}{2\sigma^2} + \log(1 + \sigma).$$
#
# 1. Write `paper_total(sigma, loss)`: $T(\sigma)$ for tensors `sigma` and `loss` of the same shape
#    (elementwise).
# 2. Write `paper_optimal_sigma(loss)`: the $\sigma > 0$ that minimises $T$ for each entry of the tensor `loss`
#    ($L > 0$), to float64 precision, **by Newton's method** on the condition $T'(\sigma) = 0$ (clear its
#    denominators first: it becomes a polynomial in $\sigma$). Not Cardano's formula, and not
#    `syndist.mtl.optimal_sigma`.
#    Hints: that polynomial is convex for $\sigma > 0$, so Newton's iteration started to the right of the root
#    approaches it from the right, never overshooting; find a starting point where the polynomial is
#    positive, for every $L$. Iterate a fixed number of times (30 is plenty), vectorised over `loss`.
#
# While the check runs your functions, the package's `syndist.mtl.optimal_sigma`, `regulariser` and
# `UncertaintyWeighting` refuse to be called.

# %%
import math

import torch

from syndist.grading import check, compare, forbid


def paper_total(sigma: torch.Tensor, loss: torch.Tensor) -> torch.Tensor:
    """One task's part of Eq. 8: L / (2σ²) + log(1 + σ), elementwise."""
    ### BEGIN SOLUTION
    return loss / (2 * sigma**2) + torch.log1p(sigma)
    ### END SOLUTION


# %%
def paper_optimal_sigma(loss: torch.Tensor) -> torch.Tensor:
    """argmin over σ > 0 of L/(2σ²) + log(1 + σ), for each entry of ``loss`` (float64), by Newton's method."""
    ### BEGIN SOLUTION
    # T'(σ) = −L/σ³ + 1/(1 + σ) = 0  ⇔  p(σ) = σ³ − Lσ − L = 0; p(1 + L) = (1 + L)((1 + L)² − L) − L > 0
    sigma = 1 + loss
    for _ in range(30):
        sigma = sigma - (sigma**3 - loss * sigma - loss) / (3 * sigma**2 - loss)
    return sigma
    ### END SOLUTION


# %% [markdown]
# ## Check
#
# Run this cell. It compares your total with the formula, then tests your σ against the conditions any
# minimiser must meet, computed here independently: the derivative of $T$ vanishes there, and no σ on a fine
# grid gives a smaller total.

# %%
losses = torch.tensor([1e-3, 0.04, 0.5, 1.0, 2.0, 6.75, 10.0, 300.0], dtype=torch.float64)
grid = torch.logspace(-3, 3, 60001, dtype=torch.float64)  # σ from 0.001 to 1000, 0.023 % apart

no_shortcuts = forbid("syndist.mtl.optimal_sigma", "syndist.mtl.regulariser",
                      "syndist.mtl.UncertaintyWeighting.forward")  # refused while your functions run
sigmas = torch.tensor([0.3, 1.0, 2.5], dtype=torch.float64)
with no_shortcuts:
    total = paper_total(sigmas, torch.tensor([0.1, 1.0, 4.0], dtype=torch.float64))
compare("paper_total", total,
        torch.tensor([0.1 / 0.18 + math.log(1.3), 0.5 + math.log(2.0), 4.0 / 12.5 + math.log(3.5)],
                     dtype=torch.float64), atol=1e-12)

with no_shortcuts:
    found = paper_optimal_sigma(losses.clone())
check(found.shape == losses.shape and found.dtype == torch.float64, "one float64 σ per loss")
check(bool((found > 0).all()), "every σ is positive")
s = found.clone().requires_grad_(True)
(derivative,) = torch.autograd.grad((losses / (2 * s**2) + torch.log(1 + s)).sum(), s)
compare("dT/dσ at your σ (relative to L/σ³)", derivative * found**3 / losses, torch.zeros_like(losses), atol=1e-9)
for loss, sigma in zip(losses.tolist(), found.tolist()):
    on_grid = loss / (2 * grid**2) + torch.log(1 + grid)
    best = float(grid[on_grid.argmin()])
    check(loss / (2 * sigma**2) + math.log(1 + sigma) <= float(on_grid.min()) + 1e-12,
          f"L = {loss:g}: no σ on the grid gives a smaller total")
    check(abs(sigma - best) <= 3e-4 * best, f"L = {loss:g}: your σ is where the grid's minimum is")
compare("σ* at L = 1, the plastic number", found[3], torch.tensor(1.324717957244746, dtype=torch.float64),
        atol=1e-12)
print("Well done: at L = 1 the paper's σ settles at the plastic number, ρ³ = ρ + 1.")
