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

# Generated from exercises/solutions/04_photometric_losses.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 04 · Two members of Barron's family
#
# Barron's general loss (SynDistNet, Eq. 6; Barron, CVPR 2019, Eq. 1) is
#
# $$\rho(x, \alpha, c) = \frac{|\alpha - 2|}{\alpha}
#   \left(\left(\frac{(x/c)^2}{|\alpha - 2|} + 1\right)^{\alpha/2} - 1\right).$$
#
# **1 · The limit α → 0.** At $\alpha = 0$ the formula is $0/0$. Find the limit by hand: as $\alpha \to 0$,
# $|\alpha - 2| \to 2$, and with $u = (x/c)^2/|\alpha - 2|$ the bracket is
# $e^{\frac{\alpha}{2}\log(1 + u)} - 1 \approx \frac{\alpha}{2}\log(1 + u)$.
# Write `rho_alpha_to_zero(x, scale)`, the limit, for tensors of any shape.
#
# **2 · Charbonnier.** The Charbonnier (pseudo-Huber) loss at scale $c$ is $\sqrt{(x/c)^2 + 1} - 1$: quadratic
# for $|x| \ll c$, linear beyond. Write `charbonnier(x, scale)`, then set `charbonnier_alpha` to the value of
# $\alpha$ for which Barron's loss (`syndist.robust_loss.general_loss(x, alpha, scale)` in the course) is the
# Charbonnier loss.
#
# Write both functions with torch operations: while the check runs them, `syndist.robust_loss.general_loss` and
# kornia's `cauchy_loss` and `charbonnier_loss` refuse to be called (outside the check, use `general_loss` as
# you like to find $\alpha$).

# %%
import kornia
import torch

from syndist.grading import check, compare, forbid


def rho_alpha_to_zero(x: torch.Tensor, scale: float) -> torch.Tensor:
    """lim_{α→0} ρ(x, α, c), elementwise (``x`` any shape, ``scale`` = c > 0)."""
    raise NotImplementedError  # your code here


def charbonnier(x: torch.Tensor, scale: float) -> torch.Tensor:
    """The Charbonnier loss √((x/c)² + 1) − 1, elementwise."""
    raise NotImplementedError  # your code here


# %% [markdown]
# Which $\alpha$ makes Barron's loss the Charbonnier loss? (Compare the two formulas, or try a few values with
# `syndist.robust_loss.general_loss` and your `charbonnier`.)

# %%
raise NotImplementedError  # your code here

# %% [markdown]
# ## Check
#
# Run this cell. It compares your limit with kornia's Cauchy loss and with Barron's formula (written out
# below, as in the equation above) at ever smaller $\alpha$, and your Charbonnier loss with kornia's and with
# Barron's formula at your $\alpha$.

# %%
def barron(x: torch.Tensor, alpha: float, scale: float) -> torch.Tensor:
    """ρ(x, α, c) of the equation above, for α ∉ {0, 2}; (·)^(α/2) − 1 as expm1 of a log1p, exact near α = 0."""
    b = abs(alpha - 2)
    return b / alpha * torch.expm1(alpha / 2 * torch.log1p((x / scale) ** 2 / b))


x = torch.linspace(-0.2, 0.2, 401, dtype=torch.float64)
scale = 0.03
with forbid("syndist.robust_loss.general_loss", "syndist.robust_loss._general_loss_fixed", "kornia.losses.cauchy_loss",
            "kornia.losses.charbonnier_loss"):  # refused while your functions run
    limit, yours = rho_alpha_to_zero(x, scale), charbonnier(x, scale)
compare("your α → 0 limit vs kornia's Cauchy loss", limit,
        kornia.losses.cauchy_loss(x / scale, torch.zeros_like(x)), atol=1e-10, rtol=1e-10)
gaps = [float((barron(x, a, scale) - limit).abs().max()) for a in (1e-2, 1e-4, 1e-6)]
check(gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-4, f"ρ(x, α, c) approaches your limit as α → 0: {gaps}")
compare("your Charbonnier vs kornia's", yours,
        kornia.losses.charbonnier_loss(x / scale, torch.zeros_like(x)), atol=1e-10, rtol=1e-10)
check(charbonnier_alpha not in (0, 2),
      f"charbonnier_alpha = {charbonnier_alpha} is neither 0 nor 2 (the formula's 0/0)")
compare("Barron's loss at your α vs Charbonnier", barron(x, charbonnier_alpha, scale),
        kornia.losses.charbonnier_loss(x / scale, torch.zeros_like(x)), atol=1e-10, rtol=1e-10)
print("Well done: α = 0 is the Cauchy loss, α = 1 Charbonnier; the adaptive loss moves between them (and up to L2).")
