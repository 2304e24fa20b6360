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
# # Exercise 09 · Abs Rel and δ < 1.25, the way the paper's tables count them
#
# Two papers can train the same model and publish different errors because they *count* differently. The
# paper's distance tables (SynDistNet, Tables 2–4) follow Eigen et al. and monodepth2:
#
# - a pixel counts when its ground truth $d$ is in $(10^{-3}, d_{\max}]$ ($d_{\max}$ = 40 m on WoodScape);
#   pixels beyond the cap and pixels without a value ($d = 0$) do not;
# - the prediction $\hat d$ is clamped to $[10^{-3}, d_{\max}]$;
# - each **image** gets its own $\text{Abs Rel} = \frac1N\sum |\hat d - d|/d$ and
#   $\delta_1 = \frac1N\sum [\max(\hat d/d, d/\hat d) < 1.25]$, and the dataset's values are the **mean over
#   images** (an image with no counted pixel is left out).
#
# Write `abs_rel_and_delta(pred, gt, max_distance)` for `B×1×H×W` tensors, returning the two floats. Count
# them yourself: while the check runs your function, the package's `syndist.metrics.distance_metrics` and
# its helpers refuse to be called.

# %%
import torch

from syndist.grading import check, compare, forbid


def abs_rel_and_delta(pred: torch.Tensor, gt: torch.Tensor, max_distance: float) -> tuple[float, float]:
    """(Abs Rel, δ < 1.25) of a batch: per image over its counted pixels, then the mean over images."""
    ### BEGIN SOLUTION
    rel, delta = [], []
    for p, d in zip(pred, gt):
        valid = (d > 1e-3) & (d <= max_distance)
        if not valid.any():
            continue
        p, d = p[valid].clamp(1e-3, max_distance), d[valid]
        rel.append(((p - d).abs() / d).mean())
        delta.append((torch.maximum(p / d, d / p) < 1.25).float().mean())
    return float(torch.stack(rel).mean()), float(torch.stack(delta).mean())
    ### END SOLUTION


# %% [markdown]
# ## Check
#
# Run this cell. It builds a batch with holes, distances beyond the cap, a prediction that overshoots the
# cap and images of very different sizes of valid area, and compares with a plain loop over pixels.

# %%
g = torch.Generator().manual_seed(9)
gt = torch.rand(3, 1, 8, 10, generator=g) * 60  # a third beyond 40 m
gt[0, :, :6] = 0  # image 0: only two rows have ground truth
gt[2] = 0  # image 2: none at all
pred = gt.clamp_min(2) * (0.6 + 0.8 * torch.rand(3, 1, 8, 10, generator=g))
pred[1, :, 0] = 90.0  # overshoots the cap


def reference(pred, gt, cap):
    per_image = []
    for b in range(pred.shape[0]):
        pairs = [(float(p), float(d)) for p, d in zip(pred[b].flatten(), gt[b].flatten()) if 1e-3 < float(d) <= cap]
        if pairs:
            pairs = [(min(max(p, 1e-3), cap), d) for p, d in pairs]
            per_image.append((sum(abs(p - d) / d for p, d in pairs) / len(pairs),
                              sum(max(p / d, d / p) < 1.25 for p, d in pairs) / len(pairs)))
    return tuple(sum(v[i] for v in per_image) / len(per_image) for i in (0, 1))


with forbid("syndist.metrics.distance_metrics", "syndist.metrics.per_image_distance_metrics",
            "syndist.metrics.DistanceAccumulator.update"):  # refused while your function runs
    got, got80 = abs_rel_and_delta(pred, gt, 40.0), abs_rel_and_delta(pred, gt, 80.0)
expected = reference(pred, gt, 40.0)
compare("Abs Rel", got[0], expected[0], atol=1e-6, rtol=1e-6)
compare("δ < 1.25", got[1], expected[1], atol=1e-6, rtol=1e-6)
expected80 = reference(pred, gt, 80.0)
compare("Abs Rel with an 80 m cap", got80[0], expected80[0], atol=1e-6, rtol=1e-6)
check(abs(got[0] - got80[0]) > 1e-3, "the cap changes the result, as it should")
print("Well done: these are the counting rules of the paper's Tables 2–4.")
