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
# # Exercise 11 · an OpenCV lens in WoodScape's polynomial
#
# OpenCV's fisheye model puts a ray at angle of incidence $\theta$ at the normalised radius
# $\theta_d(\theta) = \theta(1 + d_1\theta^2 + d_2\theta^4 + d_3\theta^6 + d_4\theta^8)$ (pixels: $f\,\theta_d$);
# WoodScape's at $\rho(\theta) = k_1\theta + k_2\theta^2 + k_3\theta^3 + k_4\theta^4$ pixels (chapter 11).
#
# 1. Write `theta_of_radius(r, D)`: the angle $\theta \ge 0$ with $\theta_d(\theta) = r$ for each entry of the
#    float64 array `r` (all of them on the increasing part of $\theta_d$, below 2 rad), **by Newton's
#    method**, vectorised, to float64 precision. Start from $\theta = r$ (exact for an undistorted lens) and
#    iterate a fixed number of times (20 is plenty here).
# 2. Write `fit_rho(theta, target, weight)`: the coefficients $k = (k_1, k_2, k_3, k_4)$ that minimise
#    $\sum_p w_p\,(\rho(\theta_p) - t_p)^2$ — a weighted linear least-squares problem (no constant term:
#    $\rho(0) = 0$). Return a float64 array of four numbers. `numpy.linalg.lstsq` is allowed, the library's
#    `syndist.camera_opencv.fit_woodscape_to_opencv` is not.
#
# While the check runs your functions, the package's fit (`fit_woodscape_to_opencv`, and the
# `fisheye_from_opencv` built on it) and its inverse of $\theta_d$ refuse to be called.

# %%
import numpy as np

from syndist.grading import check, compare, forbid


def theta_of_radius(r: np.ndarray, D) -> np.ndarray:
    """θ with θ(1 + d1θ² + d2θ⁴ + d3θ⁶ + d4θ⁸) = r, elementwise, by Newton's method from θ = r."""
    ### BEGIN SOLUTION
    d1, d2, d3, d4 = D
    theta = r.copy()
    for _ in range(20):
        t2 = theta * theta
        value = theta * (1 + d1 * t2 + d2 * t2**2 + d3 * t2**3 + d4 * t2**4) - r
        slope = 1 + 3 * d1 * t2 + 5 * d2 * t2**2 + 7 * d3 * t2**3 + 9 * d4 * t2**4
        theta = theta - value / slope
    return theta
    ### END SOLUTION


# %%
def fit_rho(theta: np.ndarray, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """k1..k4 minimising Σ w (k1θ + k2θ² + k3θ³ + k4θ⁴ − target)²."""
    ### BEGIN SOLUTION
    A = np.stack([theta, theta**2, theta**3, theta**4], axis=1)
    root = np.sqrt(weight)
    k, *_ = np.linalg.lstsq(A * root[:, None], target * root, rcond=None)
    return k
    ### END SOLUTION


# %% [markdown]
# ## Check
#
# Run this cell. It checks your angles by putting them back into OpenCV's polynomial, and your coefficients
# by the condition every weighted least-squares solution meets (the weighted residual is orthogonal to each
# of $\theta, \ldots, \theta^4$) and by comparing their weighted error with that of perturbed coefficients.

# %%
D = (0.0034824, 0.00071503, -0.0020532, 0.00020294)
rng = np.random.default_rng(0)
r = np.sort(rng.uniform(0.0, 1.9, 2000))
no_shortcuts = forbid("syndist.camera_opencv.fit_woodscape_to_opencv", "syndist.camera_opencv.fisheye_from_opencv",
                      "syndist.camera_opencv._invert_increasing")  # refused while your functions run
with no_shortcuts:
    theta = theta_of_radius(r.copy(), D)
check(theta.shape == r.shape and theta.dtype == np.float64, "one float64 angle per radius")
back = theta * (1 + D[0] * theta**2 + D[1] * theta**4 + D[2] * theta**6 + D[3] * theta**8)
compare("θ_d(your θ) − r", back - r, np.zeros_like(r), atol=1e-12, rtol=0)

f = 190.978
phi = rng.uniform(0, 2 * np.pi, r.size)
weight = np.cos(phi) ** 2 + (1.02 * np.sin(phi)) ** 2
target = f * r
with no_shortcuts:
    k = np.asarray(fit_rho(theta, target, weight), dtype=np.float64)
check(k.shape == (4,), "four coefficients k1..k4 (ρ has no constant term)")
residual = k[0] * theta + k[1] * theta**2 + k[2] * theta**3 + k[3] * theta**4 - target
powers = np.stack([theta**i for i in range(1, 5)])
compare("Σ w·residual·θ^i (i = 1..4), relative", powers @ (weight * residual) / (powers**2 @ weight) ** 0.5 / f,
        np.zeros(4), atol=1e-9, rtol=0)
cost = float(weight @ residual**2)
for i in range(4):
    step = np.zeros(4)
    step[i] = 1e-3 * max(abs(k[i]), 1.0)
    nudged = (k + step)[0] * theta + (k + step)[1] * theta**2 + (k + step)[2] * theta**3 + (k + step)[3] * theta**4
    check(float(weight @ (nudged - target) ** 2) >= cost, f"nudging k{i + 1} does not lower the weighted error")
print(f"largest radial miss of your fit: {np.abs(residual).max():.3f} px")
