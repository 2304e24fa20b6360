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
# # Exercise 05 · one pixel of local self-attention, by hand
#
# `syndist.models.attention.LocalSelfAttention` computes, for every pixel $ij$ and every head $h$
# (SynDistNet, eq. 10):
#
# $$z_{h,ij} = \sum_{ab\,\in\,\mathcal N_k(ij)}
#   \operatorname{softmax}_{ab}\!\big(q_{h,ij}^\top (k_{h,ab} + r_{h,a-i,b-j})\big)\, v_{h,ab},$$
#
# with $q = W_Q x$, $k = W_K x$, $v = W_V x$ (the layer's 1×1 convolutions `query`, `key`, `value`, no
# bias), channels split into `heads` equal groups of $d$ = `out_channels // heads`, and the softmax taken
# **only over neighbours inside the image**. Every head has its own half of each embedding table: head $h$
# uses $r_{h,a-i,b-j} = \operatorname{concat}(\texttt{rel\_rows}[hd/2 : (h+1)d/2,\ a-i+k/\!/2],\
# \texttt{rel\_cols}[hd/2 : (h+1)d/2,\ b-j+k/\!/2])$, a vector of $d$ numbers.
#
# 1. Write `attend_one_pixel(layer, x, i, j)`, which returns $z_{ij}$ (all heads, a vector of
#    `layer.out_channels` numbers) for the first image of the batch `x`, using only the layer's weights and
#    plain tensor operations (no call to the layer, no `F.unfold`): while the check runs your function, the
#    layer's `forward` and the functions of `syndist.models.attention` that compute it refuse to be called.
# 2. How many neighbours does the corner pixel $(0, 0)$ attend to with a 5×5 window? Set
#    `corner_neighbours`.

# %%
import torch

from syndist.grading import check, compare, forbid
from syndist.models.attention import LocalSelfAttention


def attend_one_pixel(layer: LocalSelfAttention, x: torch.Tensor, i: int, j: int) -> torch.Tensor:
    """The layer's output at pixel (i, j) of ``x[0]`` (``x``: B×C_in×H×W), computed from eq. 10."""
    ### BEGIN SOLUTION
    _, _, H, W = x.shape
    p, heads = layer.kernel_size // 2, layer.heads
    d = layer.out_channels // heads
    W_q, W_k, W_v = (conv.weight[:, :, 0, 0] for conv in (layer.query, layer.key, layer.value))
    q = W_q @ x[0, :, i, j]
    neighbours = [(a, b) for a in range(i - p, i + p + 1) for b in range(j - p, j + p + 1)
                  if 0 <= a < H and 0 <= b < W]
    keys = torch.stack([W_k @ x[0, :, a, b] for a, b in neighbours])  # N×C_out
    values = torch.stack([W_v @ x[0, :, a, b] for a, b in neighbours])
    z = torch.empty(layer.out_channels)
    for h in range(heads):
        c, half = slice(h * d, (h + 1) * d), slice(h * d // 2, (h + 1) * d // 2)
        rel = torch.stack([torch.cat([layer.rel_rows[half, a - i + p], layer.rel_cols[half, b - j + p]])
                           for a, b in neighbours])  # N×d, this head's embedding
        weights = ((keys[:, c] + rel) @ q[c]).softmax(dim=0)  # N
        z[c] = weights @ values[:, c]
    return z
    ### END SOLUTION


### BEGIN SOLUTION
corner_neighbours = 9
### END SOLUTION

# %% [markdown]
# ## Check
#
# Run this cell. It compares your pixel with eq. 10 evaluated in double precision by a loop over every pixel
# of the image (keeping those within the window), at a pixel in the middle of the image and at three on its
# border, where part of the window lies outside.

# %%
def eq10_by_brute_force(layer: LocalSelfAttention, image: torch.Tensor, i: int, j: int) -> torch.Tensor:
    """z_ij of eq. 10 for ``image`` (C_in×H×W), every head, from the layer's weights, in float64."""
    p, d = layer.kernel_size // 2, layer.out_channels // layer.heads
    W_q, W_k, W_v = (conv.weight[:, :, 0, 0].double() for conv in (layer.query, layer.key, layer.value))
    rows, cols, image = layer.rel_rows.double(), layer.rel_cols.double(), image.double()
    z = []
    for h in range(layer.heads):
        c, half = slice(h * d, (h + 1) * d), slice(h * d // 2, (h + 1) * d // 2)
        q = W_q[c] @ image[:, i, j]
        logits, values = [], []
        for a in range(image.shape[1]):
            for b in range(image.shape[2]):
                if abs(a - i) <= p and abs(b - j) <= p:
                    r = torch.cat([rows[half, a - i + p], cols[half, b - j + p]])
                    logits.append(q @ (W_k[c] @ image[:, a, b] + r))
                    values.append(W_v[c] @ image[:, a, b])
        weights = torch.stack(logits).exp()
        z.append((weights / weights.sum()) @ torch.stack(values))
    return torch.cat(z)


torch.manual_seed(0)
layer = LocalSelfAttention(6, 8, kernel_size=5, heads=2)
x = torch.randn(2, 6, 7, 9)
no_shortcuts = forbid(*(f"syndist.models.attention.{name}" for name in (
    "LocalSelfAttention.forward", "LocalSelfAttention.forward_unfold", "LocalSelfAttention.attention_weights",
    "local_attention", "local_attention_unfold", "local_attention_offsets", "attention_logits",
    "relative_embeddings", "neighbour_mask")), "torch.nn.functional.unfold")  # refused while your function runs
with torch.no_grad():
    for i, j in [(3, 4), (0, 1), (6, 8), (0, 0)]:
        with no_shortcuts:
            z = attend_one_pixel(layer, x, i, j)
        compare(f"z at pixel ({i}, {j})", z, eq10_by_brute_force(layer, x[0], i, j), atol=1e-5, rtol=1e-5)
inside_at_corner = sum(1 for a in range(-2, 3) for b in range(-2, 3) if 0 <= a < 7 and 0 <= b < 9)
check(corner_neighbours == inside_at_corner,
      f"corner_neighbours = {corner_neighbours}: the in-image neighbours of pixel (0, 0) in a 5×5 window")
print("Well done: that is all a local self-attention layer computes, at every pixel at once.")
