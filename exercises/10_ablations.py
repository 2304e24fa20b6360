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

# Generated from exercises/solutions/10_ablations.py by `syndist export`: edit the solution, not this file.

# %% [markdown]
# # Exercise 10 · Is a contribution bigger than the seed noise?
#
# Chapter 10 writes every row of the ablation tables as a mean ± standard deviation over seeds. Two rows
# whose ± ranges overlap can still differ clearly, and two rows a few hundredths apart can differ by
# nothing but luck. The question "does this contribution help?" is a question about **differences**,
# and `syndist ablate` is built so that differences can be measured well: every row is trained with the
# same seeds, and **seed k is the same experiment in every row** — the same order of training batches,
# the same colour jitter, the same tie-break noise, and, for two rows of the same network, the same initial
# weights. Much of what makes seed 0 a lucky run and seed 1 an unlucky one is therefore shared by both rows.
#
# Subtract the two rows seed by seed and the shared part cancels: what is left is the contribution and a
# smaller noise. Compare the rows' own spreads instead and that shared noise is counted twice, once in each
# row, and hides a real effect.
#
# ## Part 1 · A new row
#
# Table 3 of the paper sets the adaptive robust loss against fixed shapes α ∈ {0, 1, 2}. Add the row
# **SynDistNet with Barron's loss fixed at α = 1.5**: the full network of chapter 06 (`"syndistnet"` in
# `ablation_configs()`), the robust loss fixed at α = 1.5, the dynamic-object mask on, listed in the table
# `"robust"`. A row holds only switches (`AblationRow(label, network, settings, tables)`, settings as
# dotted `TrainConfig` keys), and `row_config` lays them over a base configuration: a row must set every
# switch it depends on, because the base may have any value there.
#
# Before you run it, write down your prediction: where in Table 3 (RMSE 2.601 m at α = 0, 2.615 m at α = 1,
# 2.532 m at α = 2, 2.316 m adaptive) should α = 1.5 land, and why?

# %%
import math

import numpy as np

from syndist.ablation import AblationRow, row_config
from syndist.config import TrainConfig, load_config
from syndist.grading import check, compare

raise NotImplementedError  # your code here

# %% [markdown]
# With a benchmark rendered (`syndist benchmark --out data/benchmark`), the row runs beside the paper's:
#
# ```python
# from syndist.ablation import ABLATION_ROWS, AblationConfig, run_ablation
#
# rows = {**ABLATION_ROWS, "alpha_15": ALPHA_15}
# run_ablation(AblationConfig(config="configs/ablation_laptop.yaml", out="runs/alpha_15",
#                             rows=("alpha_2", "syndistnet", "alpha_15"), seeds=(0, 1, 2)), rows=rows)
# ```
#
# ## Check of part 1
#
# Run this cell. It lays your row over two different bases and reads the resulting configurations.

# %%
bases = {
    "the defaults": TrainConfig(),
    "a base with other switches": load_config(None, ["masking.use_masking=false", "loss.robust=l1", "loss.alpha=0.5",
                                                     "model.use_attention=false", "model.num_scales=4"]),
}
for where, base in bases.items():
    config = row_config(base, "alpha_15", ALPHA_15, seed=3, out="runs/alpha_15")
    m = config.model
    check(m.use_attention and m.use_semantic_head and m.use_semantic_guidance and m.use_distance_head
          and m.num_scales == 1, f"over {where}: the network is the full one, at one scale")
    check(config.loss.robust == "fixed", f"over {where}: the robust loss has a fixed shape")
    compare(f"α over {where}", config.loss.alpha, 1.5, atol=0, rtol=0)
    check(config.masking.use_masking, f"over {where}: the dynamic objects are masked")
    check(config.run.seed == 3, f"over {where}: the seed is the one asked for")
check("robust" in ALPHA_15.tables, "the row belongs to the robust-loss table")
print("Part 1 done.")

# %% [markdown]
# ## Part 2 · Paired by seed
#
# A row's runs, as `results.json` stores them under `"runs"`, map a seed (a string) to that run's metrics:
# `{"0": {"rmse": 2.9, "a1": 0.81, …}, "1": {…}}`. Write
#
# - `paired_difference(a, b, metric)`: the **improvement of row b over row a** on each seed that both rows
#   have (seeds only one row has are left out), ordered by seed number; improvement means lower for the
#   errors (`abs_rel`, `sq_rel`, `rmse`, `rmse_log`, `moving_abs_rel`) and higher for the accuracies
#   (`a1`, `a2`, `a3`, `miou`). Return the improvements as a 1-D numpy array, their mean, and their sample
#   standard deviation $s = \sqrt{\sum_k (d_k - \bar d)^2 / (n - 1)}$ (at least two common seeds).
# - `clearly_better(a, b, metric)`: `True` when the mean improvement exceeds two standard errors of the
#   mean, $\bar d > 2\, s / \sqrt n$.

# %%
def paired_difference(a: dict, b: dict, metric: str) -> tuple[np.ndarray, float, float]:
    """(improvements of b over a per common seed, their mean, their sample std)."""
    raise NotImplementedError  # your code here


def clearly_better(a: dict, b: dict, metric: str) -> bool:
    """Whether b's mean improvement over a on ``metric`` exceeds two standard errors."""
    raise NotImplementedError  # your code here


# %% [markdown]
# ## Check of part 2
#
# Run this cell. Two rows of six seeds each (one seed of each row is missing from the other), with a large
# luck of the seed shared by both rows, and a plain loop as the reference.

# %%
luck = {"0": 0.4, "1": -0.3, "2": 0.1, "3": -0.5, "4": 0.9, "7": -0.8, "10": 0.25}  # metres of RMSE, shared
gain = {"rmse": [0.10, 0.14, 0.08, 0.12, 0.11], "abs_rel": [0.006, -0.004, 0.007, -0.001, 0.005],
        "a1": [0.02, 0.015, 0.025, 0.01, 0.02], "a2": [0.01, 0.0, 0.02, 0.015, 0.005]}  # b over a, seeds 0 1 2 3 10
run_a = {s: {"rmse": 3.0 + e, "abs_rel": 0.15 + e / 20, "a1": 0.8 - e / 10, "a2": 0.9 - e / 20}
         for s, e in luck.items() if s != "7"}
run_b = {s: {"rmse": 3.0 + e - 0.1, "abs_rel": 0.15 + e / 20, "a1": 0.8 - e / 10 + 0.02, "a2": 0.9 - e / 20}
         for s, e in luck.items() if s != "4"}
for k, s in enumerate(["0", "1", "2", "3", "10"]):
    run_b[s] = {"rmse": run_a[s]["rmse"] - gain["rmse"][k], "abs_rel": run_a[s]["abs_rel"] - gain["abs_rel"][k],
                "a1": run_a[s]["a1"] + gain["a1"][k], "a2": run_a[s]["a2"] + gain["a2"][k]}


def reference(a, b, metric):
    better_when_higher = metric in {"a1", "a2", "a3", "miou"}
    common = [s for s in sorted(a, key=int) if s in b]
    d = []
    for s in common:
        d.append(b[s][metric] - a[s][metric] if better_when_higher else a[s][metric] - b[s][metric])
    n = len(d)
    mean = sum(d) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    return d, mean, std, mean > 2 * std / math.sqrt(n)


for metric in ("rmse", "abs_rel", "a1", "a2"):
    d, mean, std, better = reference(run_a, run_b, metric)
    got = paired_difference(run_a, run_b, metric)
    compare(f"per-seed improvements ({metric})", got[0], d, atol=1e-12, rtol=1e-9)
    compare(f"mean ({metric})", got[1], mean, atol=1e-12, rtol=1e-9)
    compare(f"std ({metric})", got[2], std, atol=1e-12, rtol=1e-9)
    check(clearly_better(run_a, run_b, metric) == better, f"clearly_better(a, b, {metric!r}) agrees with the reference")
    check(clearly_better(run_b, run_a, metric) == reference(run_b, run_a, metric)[3],
          f"clearly_better(b, a, {metric!r}) agrees with the reference")
values_a = [run_a[s]["rmse"] for s in ["0", "1", "2", "3", "10"]]
values_b = [run_b[s]["rmse"] for s in ["0", "1", "2", "3", "10"]]
print(f"RMSE of a: {np.mean(values_a):.3f} ± {np.std(values_a, ddof=1):.3f} m, of b: {np.mean(values_b):.3f} ± "
      f"{np.std(values_b, ddof=1):.3f} m; paired improvement {reference(run_a, run_b, 'rmse')[1]:.3f} ± "
      f"{reference(run_a, run_b, 'rmse')[2]:.3f} m")
print("Well done: the ranges of the two rows overlap, and yet b is better on every seed.")
