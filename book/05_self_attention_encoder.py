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
# # 05 · The self-attention encoder
#
# SynDistNet's distance and semantic decoders both read one encoder: a ResNet (He et al., 2016) whose
# features at strides 2, 4, 8, 16 and 32 feed the decoders' skip connections. The paper's change to that
# encoder is to let some of its layers **attend** to their neighbourhood instead of convolving it
# (SynDistNet §4.1, after Ramachandran et al.'s *stand-alone self-attention*, 2019). This chapter builds:
#
# 1. ResNet-18 and ResNet-50, written out, with the parameter names torchvision uses, so that ImageNet
#    weights load from a file with `strict=True`, and a stem that takes $k$ stacked frames;
# 2. the local self-attention layer with relative position embeddings, first the obvious way (unfold the
#    $k\times k$ neighbourhoods), then a way that never copies them, which is several times faster and
#    needs a tenth of the memory;
# 3. the encoder with attention in its later stages, and the pose network that chapter 03's view synthesis
#    needs.
#
# It exports `syndist.models.resnet`, `syndist.models.attention` and `syndist.models.pose`.

# %%
#| hide
import math
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

torch.manual_seed(0)
torch.set_num_threads(1)  # steadier than 2 on a busy 2-core machine (chapter 04 says why)

# %% [markdown]
# ## 1 · Local self-attention, as the paper writes it
#
# A convolution mixes the $k\times k$ neighbourhood $\mathcal N_k(ij)$ of pixel $ij$ with weights that are the
# same everywhere in the image. Self-attention mixes it with weights computed from the content: from the
# pixel's *query* $q_{ij} = W_Q x_{ij}$ and its neighbours' *keys* $k_{ab} = W_K x_{ab}$, it forms a softmax
# over the neighbourhood and averages the neighbours' *values* $v_{ab} = W_V x_{ab}$ (SynDistNet, eq. 9):
#
# $$z_{ij} = \sum_{ab\,\in\,\mathcal N_k(ij)} \operatorname{softmax}_{ab}\!\left(q_{ij}^\top k_{ab}\right) v_{ab}.$$
#
# This alone is blind to *where* a neighbour is: permute the neighbourhood and $z_{ij}$ does not change. The
# paper follows Ramachandran et al. and adds **relative position embeddings**: a learned vector
# $r_{a-i}$ for each row offset and $r_{b-j}$ for each column offset, concatenated into $r_{a-i,b-j}$
# (SynDistNet, eq. 10):
#
# $$z_{ij} = \sum_{ab\,\in\,\mathcal N_k(ij)} \operatorname{softmax}_{ab}\!\left(q_{ij}^\top k_{ab} +
#   q_{ij}^\top r_{a-i,\,b-j}\right) v_{ab}.$$
#
# With $N_h$ heads, the $d_{out}$ channels of $q$, $k$ and $v$ are split into $N_h$ groups of
# $d = d_{out}/N_h$, and each head computes the single-headed attention above on its own group (Ramachandran
# et al., §3.1: "multiple attention heads", each "as above"); the heads' outputs are concatenated. So each
# head has its *own* row half and column half of the embedding. The layer stores two tables, $R^{row}$
# (`rel_rows`) and $R^{col}$ (`rel_cols`), each $d_{out}/2 \times k$; head $h$ owns rows
# $h\tfrac d2, \dots, (h+1)\tfrac d2 - 1$ of both (written $R_h$ below), so that
#
# $$r^{(h)}_{a-i,\,b-j} = \big[\,R^{row}_h[a-i]\ ;\ R^{col}_h[b-j]\,\big] \in \mathbb R^{d},\qquad
#   z^{(h)}_{ij} = \sum_{ab} \operatorname{softmax}_{ab}\!\big(q^{(h)\top}_{ij}(k^{(h)}_{ab} +
#   r^{(h)}_{a-i,\,b-j})\big)\, v^{(h)}_{ab}.$$
#
# (Cutting one $d_{out}$-long concatenation $[r_{a-i}; r_{b-j}]$ into heads instead would give the first half
# of the heads row offsets only and the other half column offsets only: no head would know both.)
#
# Two decisions the equations leave open, made here on purpose:
#
# * **Borders.** Near the image border part of $\mathcal N_k(ij)$ lies outside the image. We leave those
#   neighbours *out of the softmax* (their weight is exactly 0) rather than padding keys with zeros: a zero
#   key still has logit $q^\top r$ and would steal weight for a value of 0, darkening every border.
# * **No $1/\sqrt d$.** The paper's logits are not scaled; we keep them so, and instead initialise the query
#   weights $\sqrt d$ times smaller, so that logits start with unit variance.
#
# ### The obvious implementation
#
# `F.unfold` copies each pixel's $k\times k$ neighbourhood of keys and of values into a column: the keys
# become a $B\times d_{out}\,k^2\times HW$ tensor, $k^2 = 49$ times the size of the keys themselves. `F.unfold`
# pads with zeros; a mask (`neighbour_mask`) says which neighbours are really inside the image, and the
# others get the logit $-\infty$, hence the weight 0. The positional term needs no copy: $r$ depends on the
# offset only, so $q_{ij}^\top r_{a-i,b-j}$ for all offsets is one $(HW\times d)\cdot(d\times k^2)$ product per
# head, added to the content term $q_{ij}^\top k_{ab}$ (writing $q^\top(k + r)$ literally would copy the
# unfolded keys once more).
#
# Inputs are checked at the public boundary with `syndist.validation.check_shape` (chapter 01), whose
# errors name the argument and give the expected shape against the actual one.

# %%
#| export models.attention
"""Stand-alone local self-attention with relative position embeddings (chapter 05).

SynDistNet §4.1, eq. 10, after Ramachandran et al., *Stand-Alone Self-Attention in Vision Models*, 2019:

    z_ij = Σ_{ab ∈ N_k(ij)} softmax_ab( q_ij·k_ab + q_ij·r_{a−i, b−j} ) v_ab,

per head, with ``q = W_Q x``, ``k = W_K x``, ``v = W_V x`` (1×1 bias-free convolutions) and
per head ``h`` (of ``d = C/heads`` channels) ``r^(h)_{a−i,b−j} = concat(rel_rows[h·d/2:(h+1)·d/2, a−i],
rel_cols[h·d/2:(h+1)·d/2, b−j])``: every head has its own row and column halves. Neighbours outside the
image are left out of the softmax. ``local_attention`` is the exported, memory-frugal implementation;
``local_attention_unfold`` is the obvious one, kept as the reference it is tested against.
"""

import torch
import torch.nn.functional as F
from torch import nn

from syndist.validation import check_shape, check_size


def relative_embeddings(rel_rows: torch.Tensor, rel_cols: torch.Tensor, heads: int) -> torch.Tensor:
    """The relative position embedding of every offset of a k×k window, head by head.

    Head ``h`` owns the ``d = C/heads`` channels ``[h·d, (h+1)·d)`` of the result, and its embedding is its own
    row half followed by its own column half:
    ``r[h·d : (h+1)·d, a, b] = concat(rel_rows[h·d/2 : (h+1)·d/2, a], rel_cols[h·d/2 : (h+1)·d/2, b])``,
    where index ``a`` is the row offset ``a − k//2`` (from −k//2 to k//2) and ``b`` the column offset.

    Args:
        rel_rows: ``C/2×k`` row-offset embeddings.
        rel_cols: ``C/2×k`` column-offset embeddings.
        heads: number of heads; ``C/2`` must be a multiple of it (each head's ``d`` is even).

    Returns:
        ``C×k×k`` embeddings, channels grouped by head like the queries'.

    Example:
        With ``heads=1`` it is ``concat(rel_rows[:, a], rel_cols[:, b])``; with ``heads=2`` and ``C=4``,
        channel 0 is ``rel_rows[0]``, 1 is ``rel_cols[0]``, 2 is ``rel_rows[1]``, 3 is ``rel_cols[1]``.
    """
    half, k = rel_rows.shape
    check_shape("rel_cols", rel_cols, f"{half}×{k}")
    if half % heads != 0:
        raise ValueError(f"heads: expected a divisor of the {half} embedding rows (each head owns an even "
                         f"number of channels), got {heads}")
    share = half // heads  # d/2: each head's rows of each table
    rows = rel_rows.view(heads, share, k, 1).expand(heads, share, k, k)  # varies with the row offset a
    cols = rel_cols.view(heads, share, 1, k).expand(heads, share, k, k)  # varies with the column offset b
    return torch.cat([rows, cols], dim=1).reshape(2 * half, k, k)  # heads×d×k×k → C×k×k


def neighbour_mask(height: int, width: int, kernel_size: int, device=None) -> torch.Tensor:
    """Which neighbours of each pixel lie inside the image.

    Returns:
        ``k²×H×W`` bool: entry ``(a·k + b, i, j)`` is true when pixel ``(i + a − k//2, j + b − k//2)`` is
        inside the ``H×W`` image. Offsets are ordered row-major, like ``F.unfold``'s columns.
    """
    p = kernel_size // 2
    offsets = torch.arange(kernel_size, device=device) - p
    rows = torch.arange(height, device=device)[None, :] + offsets[:, None]  # k×H
    cols = torch.arange(width, device=device)[None, :] + offsets[:, None]  # k×W
    rows_in = (rows >= 0) & (rows < height)
    cols_in = (cols >= 0) & (cols < width)
    inside = rows_in[:, None, :, None] & cols_in[None, :, None, :]  # k×k×H×W
    return inside.reshape(kernel_size * kernel_size, height, width)


def _check_attention_inputs(query, key, value, rel, heads: int) -> tuple[int, int, int, int, int]:
    sizes = check_shape("query", query, "B×C×H×W")
    check_shape("key", key, "B×C×H×W", sizes)
    check_shape("value", value, "B×C×H×W", sizes)
    check_shape("rel", rel, "C×k×k", sizes)
    B, C, H, W = query.shape
    k = rel.shape[-1]
    if k % 2 != 1:
        raise ValueError(f"rel: expected an odd kernel size, got {k}")
    if C % heads != 0:
        raise ValueError(f"heads: expected a divisor of the {C} channels, got {heads}")
    return B, C, H, W, k


def local_attention_unfold(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, rel: torch.Tensor, heads: int
) -> torch.Tensor:
    """Local self-attention, the obvious way: unfold every k×k neighbourhood of keys and values.

    ``z_ij = Σ_ab softmax_ab(q_ij·k_ab + q_ij·r_{a−i,b−j}) v_ab`` per head, neighbours outside the image left
    out of the softmax. Materialises ``B×C·k²×H·W`` copies of the keys and of the values: k² times their size.
    The positional term ``q·r`` needs no copy (``r`` depends on the offset only): one matrix product per head.

    Args:
        query, key, value: ``B×C×H×W``.
        rel: ``C×k×k`` relative embeddings (``relative_embeddings``), k odd.
        heads: number of heads ``N_h``, a divisor of ``C``.

    Returns:
        ``B×C×H×W``.
    """
    B, C, H, W, k = _check_attention_inputs(query, key, value, rel, heads)
    d, kk = C // heads, k * k
    keys = F.unfold(key, k, padding=k // 2).view(B, heads, d, kk, H * W)  # zero-padded, masked below
    values = F.unfold(value, k, padding=k // 2).view(B, heads, d, kk, H * W)
    q = query.reshape(B, heads, d, H * W)
    content = (q.unsqueeze(3) * keys).sum(dim=2)  # B×heads×k²×HW: q_ij·k_ab
    positional = torch.einsum("bhdn,hdo->bhon", q, rel.reshape(heads, d, kk))  # q_ij·r_{a−i,b−j}
    logits = content + positional
    inside = neighbour_mask(H, W, k, query.device).view(kk, H * W)
    logits = logits.masked_fill(~inside, float("-inf"))
    weights = logits.softmax(dim=2)  # B×heads×k²×HW; the centre is always inside, so no row is all −∞
    out = (weights.unsqueeze(2) * values).sum(dim=3)  # B×heads×d×HW
    return out.reshape(B, C, H, W)


# %% [markdown]
# Before anything faster, the obvious version must be right. A third implementation, as slow and literal as
# possible, loops over query pixels and builds each softmax over the neighbours that are inside the image
# from the equation itself. On a tiny input it must agree with the unfold version, borders included.

# %%
from syndist.models.attention import local_attention_unfold, neighbour_mask, relative_embeddings


def attention_by_the_equation(q, k, v, rel_rows, rel_cols, heads):
    """Eq. 10 pixel by pixel, head by head: z_ij = Σ_ab softmax(q·(k_ab + r_{a-i,b-j})) v_ab (float64),
    head h with its own rows h·d/2 … (h+1)·d/2 − 1 of ``rel_rows`` and ``rel_cols``."""
    B, C, H, W = q.shape
    d, size, p = C // heads, rel_rows.shape[1], rel_rows.shape[1] // 2
    z = torch.zeros(B, C, H, W, dtype=torch.float64)
    for n in range(B):
        for i in range(H):
            for j in range(W):
                neighbours = [(a, b) for a in range(i - p, i + p + 1) for b in range(j - p, j + p + 1)
                              if 0 <= a < H and 0 <= b < W]
                for h in range(heads):
                    c = slice(h * d, (h + 1) * d)  # head h's channels of q, k, v
                    own = slice(h * d // 2, (h + 1) * d // 2)  # and its rows of each embedding table
                    logits = []
                    for a, b in neighbours:
                        r = torch.cat([rel_rows[own, a - i + p], rel_cols[own, b - j + p]])  # d numbers
                        logits.append(q[n, c, i, j] @ (k[n, c, a, b] + r))
                    weights = torch.stack(logits).softmax(0)
                    z[n, c, i, j] = sum(w * v[n, c, a, b] for w, (a, b) in zip(weights, neighbours))
    return z


generator = torch.Generator().manual_seed(1)
C, heads, size = 8, 2, 5
q, k, v = (torch.randn(2, C, 4, 6, dtype=torch.float64, generator=generator) for _ in range(3))
rel_rows, rel_cols = (torch.randn(C // 2, size, dtype=torch.float64, generator=generator) for _ in range(2))
by_equation = attention_by_the_equation(q, k, v, rel_rows, rel_cols, heads)
by_unfold = local_attention_unfold(q, k, v, relative_embeddings(rel_rows, rel_cols, heads), heads)
print("max |unfold − equation| =", (by_unfold - by_equation).abs().max().item())
assert torch.allclose(by_unfold, by_equation, atol=1e-12)

# %% [markdown]
# ## 2 · Without the copies
#
# Count what the unfold version stores at the size the benchmark uses (batch 4, 128 channels, 32×64, $k=7$,
# 8 heads): keys and values unfolded, $2 \times 4\cdot128\cdot49\cdot2048$ floats, 400 MB, and the same
# again for `keys + r` and for the products, all kept for the backward pass. Yet the *result* of the
# logit computation is small: one number per head and per offset, $B\,N_h\,k^2\,HW$, which is $d = 16$
# times smaller than the unfolded keys.
#
# So loop over the $k^2$ offsets $(\delta_a, \delta_b)$ instead of copying. For one offset, the neighbour of
# every pixel is the same image shifted by $(\delta_a, \delta_b)$: a **view** of the key tensor, no copy. The
# logit of that offset is an elementwise product summed over each head's $d$ channels, restricted to the
# rectangle of pixels whose neighbour is inside the image; everywhere else the logit is $-\infty$, which is
# the border rule for free. Then:
#
# 1. *positional term*: $q_{ij}^\top r_{\delta}$ for all offsets at once is one small matmul per head,
#    $(HW \times d)\cdot(d \times k^2)$;
# 2. *content term*: for each offset, $\sum_{c\in h} q_{c,ij}\,k_{c,i+\delta_a,j+\delta_b}$ on the valid
#    rectangle;
# 3. a softmax over the $k^2$ offsets (two passes over a small tensor: its max, then the exponentials);
# 4. *output*: for each offset, accumulate $w_\delta \cdot v$ shifted, in place (`addcmul_`).
#
# Autograd through that loop would work but is wasteful: every slice's backward allocates a zero tensor the
# size of the whole key map. The backward is short enough to write by hand. With $w = \operatorname{softmax}(\ell)$
# and $g = \partial L/\partial z$:
#
# $$\frac{\partial L}{\partial w_{\delta}} = g_{ij}\cdot v_{ij+\delta},\qquad
#   \frac{\partial L}{\partial \ell_\delta} = w_\delta\Big(\frac{\partial L}{\partial w_\delta} -
#   \sum_{\delta'} w_{\delta'}\frac{\partial L}{\partial w_{\delta'}}\Big),$$
# $$\frac{\partial L}{\partial q_{ij}} = \sum_\delta \frac{\partial L}{\partial \ell_\delta}\,(k_{ij+\delta} + r_\delta),\quad
#   \frac{\partial L}{\partial k_{ij+\delta}} \mathrel{+}= \frac{\partial L}{\partial \ell_\delta}\, q_{ij},\quad
#   \frac{\partial L}{\partial v_{ij+\delta}} \mathrel{+}= w_\delta\, g_{ij},\quad
#   \frac{\partial L}{\partial r_\delta} = \sum_{ij} \frac{\partial L}{\partial \ell_\delta}\, q_{ij}.$$
#
# Each is again a loop over offsets with shifted views, accumulated in place. The backward keeps only $q$,
# $k$, $v$, $r$ and the weights $w$ (size $B\,N_h\,k^2\,HW$).

# %%
#| export models.attention
def _window(shift: int, size: int) -> tuple[int, int]:
    """Query indices ``[lo, hi)`` whose neighbour ``index + shift`` lies in ``[0, size)``."""
    return max(0, -shift), min(size, size - shift)


def _offsets(kernel_size: int, height: int, width: int):
    """Each offset of a k×k window, row-major: ``(index, query rows, query cols, key rows, key cols)``."""
    p = kernel_size // 2
    for a in range(kernel_size):
        r0, r1 = _window(a - p, height)
        for b in range(kernel_size):
            c0, c1 = _window(b - p, width)
            if r0 < r1 and c0 < c1:  # an offset larger than the image has no valid pixel at all
                yield (a * kernel_size + b, slice(r0, r1), slice(c0, c1),
                       slice(r0 + a - p, r1 + a - p), slice(c0 + b - p, c1 + b - p))


def attention_logits(query: torch.Tensor, key: torch.Tensor, rel: torch.Tensor, heads: int) -> torch.Tensor:
    """Logits ``q_ij·(k_{ij+δ} + r_δ)`` of every head and offset, ``−∞`` where the neighbour is outside.

    Loops over the k² offsets with shifted views of ``key``; nothing of size ``k²·C·H·W`` is made.

    Args:
        query, key: ``B×C×H×W``.
        rel: ``C×k×k`` relative embeddings.
        heads: number of heads, a divisor of C.

    Returns:
        ``B×heads×k²×H×W``, offsets row-major.
    """
    B, C, H, W = query.shape
    k = rel.shape[-1]
    d = C // heads
    q = query.reshape(B, heads, d, H, W)
    keys = key.reshape(B, heads, d, H, W)
    # Content term q·k, offset by offset, on the rectangle of pixels whose neighbour is inside; −∞ elsewhere.
    content = query.new_full((B, heads, k * k, H, W), float("-inf"))
    for o, qr, qc, kr, kc in _offsets(k, H, W):
        torch.sum(q[..., qr, qc] * keys[..., kr, kc], dim=2, out=content[:, :, o, qr, qc])
    # Positional term q·r for all offsets at once: per head, (HW×d)·(d×k²).
    positional = torch.einsum("bhdn,hdo->bhon", q.reshape(B, heads, d, H * W), rel.reshape(heads, d, k * k))
    return content + positional.reshape(B, heads, k * k, H, W)


class _LocalAttention(torch.autograd.Function):
    """Local self-attention with a hand-written backward; see ``local_attention``.

    Under CUDA autocast (mixed-precision training) it runs in float32: the inputs are cast up and autocast is
    off inside, so the softmax never sees half-precision logits.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, query, key, value, rel, heads):
        B, C, H, W = query.shape
        k = rel.shape[-1]
        d = C // heads
        weights = attention_logits(query, key, rel, heads).softmax(dim=2)  # B×heads×k²×H×W, 0 outside
        values = value.reshape(B, heads, d, H, W)
        out = torch.zeros_like(values)
        for o, qr, qc, kr, kc in _offsets(k, H, W):
            out[..., qr, qc].addcmul_(weights[:, :, o, None, qr, qc], values[..., kr, kc])
        ctx.save_for_backward(query, key, value, rel, weights)
        ctx.heads = heads
        return out.reshape(B, C, H, W)

    @staticmethod
    @torch.autograd.function.once_differentiable
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad_out):
        query, key, value, rel, weights = ctx.saved_tensors
        heads = ctx.heads
        B, C, H, W = query.shape
        k = rel.shape[-1]
        d = C // heads
        q, keys, values = (t.reshape(B, heads, d, H, W) for t in (query, key, value))
        g = grad_out.reshape(B, heads, d, H, W)
        grad_weights = torch.zeros_like(weights)
        grad_value = torch.zeros_like(values)
        for o, qr, qc, kr, kc in _offsets(k, H, W):
            torch.sum(g[..., qr, qc] * values[..., kr, kc], dim=2, out=grad_weights[:, :, o, qr, qc])
            grad_value[..., kr, kc].addcmul_(weights[:, :, o, None, qr, qc], g[..., qr, qc])
        # Softmax backward: dℓ = w ⊙ (dw − Σ_δ w dw); zero where the neighbour is outside (w = 0 there).
        grad_logits = weights * (grad_weights - (weights * grad_weights).sum(dim=2, keepdim=True))
        grad_query = torch.zeros_like(q)
        grad_key = torch.zeros_like(keys)
        for o, qr, qc, kr, kc in _offsets(k, H, W):
            dl = grad_logits[:, :, o, None, qr, qc]
            grad_query[..., qr, qc].addcmul_(dl, keys[..., kr, kc])
            grad_key[..., kr, kc].addcmul_(dl, q[..., qr, qc])
        flat_grad_logits = grad_logits.reshape(B, heads, k * k, H * W)
        grad_query += torch.einsum(
            "bhon,hdo->bhdn", flat_grad_logits, rel.reshape(heads, d, k * k)
        ).reshape(B, heads, d, H, W)
        grad_rel = torch.einsum("bhon,bhdn->hdo", flat_grad_logits, q.reshape(B, heads, d, H * W))
        return (grad_query.reshape(B, C, H, W), grad_key.reshape(B, C, H, W), grad_value.reshape(B, C, H, W),
                grad_rel.reshape(C, k, k), None)


def local_attention(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, rel: torch.Tensor, heads: int
) -> torch.Tensor:
    """Local self-attention without copies of the neighbourhoods (the exported implementation).

    Same result as ``local_attention_unfold``: ``z_ij = Σ_ab softmax_ab(q_ij·(k_ab + r_{a−i,b−j})) v_ab`` per
    head, neighbours outside the image left out of the softmax. It loops over the k² offsets with shifted
    views; forward and backward (hand-written, first order only) keep ``q, k, v, r`` and the
    ``B×heads×k²×H×W`` attention weights, ``C/heads`` times less than one unfolded copy of the keys.

    Args:
        query, key, value: ``B×C×H×W``.
        rel: ``C×k×k`` relative embeddings (``relative_embeddings``), k odd.
        heads: number of heads ``N_h``, a divisor of ``C``.

    Returns:
        ``B×C×H×W``.
    """
    _check_attention_inputs(query, key, value, rel, heads)
    # One dtype throughout (under autocast the projections may be half precision while rel is float32).
    key, value, rel = (t.to(query.dtype) for t in (key, value, rel))
    return _LocalAttention.apply(query.contiguous(), key.contiguous(), value.contiguous(), rel.contiguous(), heads)


# %% [markdown]
# The layer is then thin: three 1×1 convolutions and the two embedding tables. Its parameter names are the
# ones the issue fixes (`query`, `key`, `value`, `rel_rows`, `rel_cols`) and it exposes `heads`,
# `kernel_size` and, for the figures below, the attention weights.

# %%
#| export models.attention
class LocalSelfAttention(nn.Module):
    """A stand-alone local self-attention layer with relative position embeddings (SynDistNet eq. 10).

    ``z_ij = Σ_{ab ∈ N_k(ij)} softmax_ab(q_ij·k_ab + q_ij·r_{a−i,b−j}) v_ab``, per head, with ``q, k, v``
    from 1×1 bias-free convolutions and, for head ``h`` of ``d = C_out/heads`` channels,
    ``r^(h) = concat(rel_rows[h·d/2:(h+1)·d/2, a−i], rel_cols[h·d/2:(h+1)·d/2, b−j])``: each head has its
    own row and column halves. Neighbours outside the image are left out of the softmax. A drop-in for a
    stride-1 ``k×k`` convolution: same input and output shapes.

    Initialisation: keys and values ``N(0, 1/C_in)``, queries ``N(0, 1/(C_in·d))`` with ``d = C_out/heads``,
    embeddings ``N(0, 1)``, so that for unit-variance inputs the logits start with unit variance (the paper
    does not divide them by √d, so the scale lives in the query's initialisation).

    Args:
        in_channels: ``C_in``.
        out_channels: ``C_out``; a multiple of ``2·heads`` (each head's ``d`` is even).
        kernel_size: the window ``k``, odd.
        heads: number of heads ``N_h``.

    Shape:
        ``B×C_in×H×W`` → ``B×C_out×H×W``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 7, heads: int = 8):
        super().__init__()
        for name, value in (("in_channels", in_channels), ("out_channels", out_channels),
                            ("kernel_size", kernel_size), ("heads", heads)):
            check_size(name, value)
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size: expected an odd number, got {kernel_size}")
        if out_channels % (2 * heads) != 0:  # each head: an even d, half row and half column embedding
            raise ValueError(f"out_channels: expected a multiple of 2·heads = {2 * heads}, got {out_channels}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.heads = kernel_size, heads
        self.query = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.key = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.value = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.rel_rows = nn.Parameter(torch.empty(out_channels // 2, kernel_size))
        self.rel_cols = nn.Parameter(torch.empty(out_channels // 2, kernel_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        d = self.out_channels // self.heads
        nn.init.normal_(self.query.weight, std=(self.in_channels * d) ** -0.5)
        nn.init.normal_(self.key.weight, std=self.in_channels**-0.5)
        nn.init.normal_(self.value.weight, std=self.in_channels**-0.5)
        nn.init.normal_(self.rel_rows)
        nn.init.normal_(self.rel_cols)

    def _projections(self, x: torch.Tensor):
        check_shape("x", x, f"B×{self.in_channels}×H×W")
        rel = relative_embeddings(self.rel_rows, self.rel_cols, self.heads)
        return self.query(x), self.key(x), self.value(x), rel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return local_attention(*self._projections(x), self.heads)

    def forward_unfold(self, x: torch.Tensor) -> torch.Tensor:
        """The same layer through the obvious implementation (the reference for tests and benchmarks)."""
        return local_attention_unfold(*self._projections(x), self.heads)

    @torch.no_grad()
    def attention_weights(self, x: torch.Tensor) -> torch.Tensor:
        """The softmax weights: ``B×heads×k×k×H×W``, entry ``[n, h, a, b, i, j]`` the weight that pixel ``ij``
        gives its neighbour ``(i + a − k//2, j + b − k//2)`` (0 outside the image)."""
        q, key, _, rel = self._projections(x)
        B, _, H, W = x.shape
        weights = attention_logits(q, key, rel, self.heads).softmax(dim=2)
        return weights.reshape(B, self.heads, self.kernel_size, self.kernel_size, H, W)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, heads={self.heads}"


# %% [markdown]
# The check: the fast layer against the unfold one, values and all four gradients, on an odd-sized input
# where the window is larger than the image in one direction (the hardest border case).

# %%
from syndist.models.attention import LocalSelfAttention, attention_logits, local_attention

torch.manual_seed(0)
layer = LocalSelfAttention(16, 32, kernel_size=7, heads=8).double()
x = torch.randn(3, 16, 5, 11, dtype=torch.float64, requires_grad=True)
fast, obvious = layer(x), layer.forward_unfold(x)
upstream = torch.randn_like(fast)
grads_fast = torch.autograd.grad(fast, [x, *layer.parameters()], upstream)
grads_obvious = torch.autograd.grad(obvious, [x, *layer.parameters()], upstream)
print("max |fast − unfold|:", (fast - obvious).abs().max().item())
assert torch.allclose(fast, obvious, atol=1e-12)
for (name, _), g_fast, g_obvious in zip([("x", None), *layer.named_parameters()], grads_fast, grads_obvious):
    print(f"  ∂/∂{name:<14s} max |diff| = {(g_fast - g_obvious).abs().max().item():.2e}")
    assert torch.allclose(g_fast, g_obvious, atol=1e-10)
assert torch.autograd.gradcheck(
    lambda *t: local_attention(*t, 2), [torch.randn(1, 4, 3, 4, dtype=torch.float64, requires_grad=True)
                                        for _ in range(3)] + [torch.randn(4, 3, 3, dtype=torch.float64,
                                                                          requires_grad=True)])

# %% [markdown]
# ### How much faster, how much smaller
#
# `bench/attention.py` measures both at the size (batch 4, 128 channels, 32×64, $k = 7$, 8 heads),
# forward + backward, on the CPU. Its peak memory is an accounting of tensors: a `TorchDispatchMode` sees
# every operator of the step, forward and backward, registers the storage of each tensor an operator
# returns, and a weak reference on that storage subtracts its bytes when it is freed; the peak of the
# running sum is the most memory the step's tensors (activations, saved tensors, temporaries, gradients)
# held at once. It also reports each implementation's peak resident memory in a fresh process, as a
# check that needs no trust in the accounting. Measured on this course's 2-core machine while other jobs
# kept it busy (load average about 4.5; the numbers the bench prints on yours are the ones to trust):
#
# | implementation | forward + backward, 1 thread | 2 threads | peak tensor memory | peak RSS increase |
# | --- | --- | --- | --- | --- |
# | unfold | 1.8 s | 3.3 s | 825 MB | 868 MB |
# | offsets, hand-written backward | 0.48 s (3.8× faster) | 1.25 s (2.7×) | 85 MB (0.10×) | 136 MB (0.16×) |
#
# When the machine was quiet, one step with two threads took 0.8–0.9 s (unfold) against 0.14–0.19 s
# (offsets); when it was busiest, the two-thread speed-up fell to about 1×, while one thread kept 4–6×.
# Both agree to float rounding: in float32 the largest difference of the output or of any gradient is
# $6\cdot10^{-7}$ of that quantity's size (a weight's gradient sums 8192 pixels and is in the hundreds), in
# float64 $5\cdot10^{-13}$ absolutely.
#
# Timings on a shared 2-core machine vary from run to run; when another process keeps a core busy, the two
# OpenMP threads wait for each other at every operator, which hurts the offset loop's ~400 small operators
# more than unfold's few large ones. The memory is deterministic, and the heart of it can be counted right
# here: what each implementation **saves for the backward pass**, seen through autograd's
# saved-tensor hooks.

# %%
def saved_for_backward_bytes(forward, x):
    """Bytes of the distinct storages autograd keeps for the backward pass of ``forward(x)``."""
    storages = {}

    def pack(tensor):
        storages[tensor.untyped_storage().data_ptr()] = tensor.untyped_storage().nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        forward(x)
    return sum(storages.values())


torch.manual_seed(0)
bench_layer = LocalSelfAttention(128, 128, kernel_size=7, heads=8)
bench_x = torch.randn(2, 128, 32, 32, requires_grad=True)
saved_fast = saved_for_backward_bytes(bench_layer, bench_x)
saved_unfold = saved_for_backward_bytes(bench_layer.forward_unfold, bench_x)
print(f"saved for backward, 2×128×32×32, k=7, 8 heads: offsets {saved_fast / 2**20:.0f} MB, "
      f"unfold {saved_unfold / 2**20:.0f} MB ({saved_unfold / saved_fast:.1f}×)")
assert saved_fast * 5 < saved_unfold

# %% [markdown]
# ### What a GPU kernel would change
#
# On a GPU the picture changes in two ways. First, the loop over 49 offsets launches about 150 small
# kernels per forward and 250 per backward; at these sizes each does too little work to hide its launch
# latency (a few microseconds), so the Python loop, not arithmetic, would bound the time. Second, memory
# bandwidth rules: each offset reads $q$ and a shifted $k$ from memory again. A fused kernel (one CUDA or
# Triton program per $t\times t$ tile of query pixels) would load the tile's queries and the $(t+k-1)^2$
# halo of keys and values into shared memory once, compute the 49 logits, the softmax and the weighted sum
# in registers, and write only $z$ (and, for the backward, either the weights or just the softmax's
# log-sum-exp, recomputing the rest, as FlashAttention does). That reads each key and value about once
# instead of 49 times; neighbourhood-attention libraries (NATTEN) do exactly this. The unfold version
# would not be saved by a GPU either: its memory grows as $k^2$, 825 MB for this one small layer, which
# at training resolution and batch size is what rules it out. No GPU is lent to this chapter's author, so
# none of this is measured here; the code above uses only standard tensor operations and runs on a GPU
# unchanged.

# %% [markdown]
# ## 3 · ResNet, written out
#
# ResNet-18 stacks **basic blocks** (two 3×3 convolutions and a shortcut), ResNet-50 **bottleneck
# blocks** (1×1 down to a width, 3×3, 1×1 up four times), four stages of each after a 7×7 stride-2 stem
# and a max-pool (He et al., 2016). The first block of stages 2–4 halves the resolution; its shortcut is
# then a strided 1×1 convolution and a batch norm, which torchvision calls `downsample`. Where the 3×3
# convolution of a bottleneck carries the stride, as here, torchvision's ResNet-50 is "ResNet v1.5".
#
# We write them with exactly torchvision's attribute names (`conv1`, `bn1`, `layer1.0.conv1`,
# `layer2.0.downsample.0`, `fc`, …), so that `torch.load` of a torchvision ImageNet checkpoint fits
# parameter for parameter. The test suite compares every name and shape against torchvision's, frozen from
# `torchvision.models.resnet18().state_dict()`.
#
# **Where attention goes is the course's choice.** The SynDistNet paper says that it "incorporate[s]
# self-attention layers in the encoder" of its ResNet-18 (§4.1 and the implementation details), and no more:
# not which stages, which blocks, nor the window or the number of heads. We follow Ramachandran et al., who
# keep convolutions in the stem and the early stages and use attention in the later ones, and make the
# placement a configuration, `AttentionPlacement` (default: stages 3 and 4, $k = 7$, 8 heads).
#
# Where attention goes is then a block-level choice: a block built with an `AttentionPlacement` replaces its 3×3
# convolution `conv2` (in a basic block the second one, which has stride 1; in a bottleneck the only one)
# with a `LocalSelfAttention` layer of the same width. Where that convolution had stride 2 (the first
# bottleneck of a stage), attention is followed by a stride-2 average pool, as in Ramachandran et al. (who
# pool 2×2; we pool 3×3 with padding 1, so that odd sizes round up exactly like the strided convolution and
# the shortcut do). The layer keeps the name `conv2`, so the rest of the block, `bn2` included, keeps its
# ImageNet weights.

# %%
#| default_exp models.resnet
#| export
"""ResNet-18 and ResNet-50 encoders with torchvision's parameter names, optional local self-attention in
chosen stages, ImageNet weights from a local file and a stem for k stacked frames (chapter 05).

He, Zhang, Ren, Sun, *Deep Residual Learning for Image Recognition*, CVPR 2016; attention placement after
Ramachandran et al., *Stand-Alone Self-Attention in Vision Models*, NeurIPS 2019, as SynDistNet §4.1 uses it.
"""

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from syndist.models.attention import LocalSelfAttention
from syndist.validation import check_shape, check_size

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class AttentionPlacement:
    """Where the encoder uses local self-attention instead of 3×3 convolutions.

    In every block of the listed stages, the 3×3 convolution ``conv2`` becomes a ``LocalSelfAttention``
    of the same width (followed by a 3×3, stride-2, padding-1 average pool where that convolution had
    stride 2, so that odd sizes round up like the convolution's). The SynDistNet paper does not say where
    its encoder's attention layers are; this placement is the course's choice. The
    default, stages 3 and 4 (strides 16 and 32), follows Ramachandran et al.: convolutions in the stem and
    early stages, where they found convolutions work better (they capture low-level features such as
    edges), attention in the later ones; and it keeps the cost affordable, as those stages have 16–64×
    fewer pixels than the first.

    Attributes:
        stages: which of ``layer1`` … ``layer4`` (numbered 1 to 4) use attention.
        kernel_size: the attention window k (odd); 7 in Ramachandran et al.
        heads: attention heads; ``2·heads`` must divide the widths of the chosen stages.
    """

    stages: tuple[int, ...] = (3, 4)
    kernel_size: int = 7
    heads: int = 8

    def __post_init__(self):
        if not set(self.stages) <= {1, 2, 3, 4}:
            raise ValueError(f"stages: expected numbers among 1, 2, 3, 4, got {self.stages}")
        if check_size("kernel_size", self.kernel_size) % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd number, got {self.kernel_size}")
        check_size("heads", self.heads)


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """3×3 convolution, padding 1, no bias (a batch norm follows)."""
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """1×1 convolution, no bias."""
    return nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)


def spatial_layer(channels: int, stride: int, attention: AttentionPlacement | None) -> nn.Module:
    """A block's 3×3 convolution, or local self-attention (then a stride-2 average pool if strided)."""
    if attention is None:
        return conv3x3(channels, channels, stride)
    layer = LocalSelfAttention(channels, channels, attention.kernel_size, attention.heads)
    if stride == 1:
        return layer
    # Keep the name conv2.* for the attention's parameters (conv2.query.weight, …), pool without parameters.
    return _AttentionThenPool(layer, stride)


class _AttentionThenPool(nn.Module):
    def __init__(self, attention: LocalSelfAttention, stride: int):
        super().__init__()
        self.attention = attention
        self.pool = nn.AvgPool2d(3, stride=stride, padding=1, count_include_pad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.attention(x))


def _shortcut(in_channels: int, out_channels: int, stride: int) -> nn.Module | None:
    """torchvision's ``downsample``: strided 1×1 convolution and batch norm, when the shape changes."""
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(conv1x1(in_channels, out_channels, stride), nn.BatchNorm2d(out_channels))


class BasicBlock(nn.Module):
    """ResNet-18's block: ``relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))``.

    ``conv1`` carries the stride; ``conv2`` (stride 1) is the one attention replaces.
    """

    expansion = 1

    def __init__(self, in_channels: int, planes: int, stride: int = 1,
                 attention: AttentionPlacement | None = None):
        super().__init__()
        self.conv1 = conv3x3(in_channels, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = spatial_layer(planes, 1, attention)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _shortcut(in_channels, planes, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """ResNet-50's block: 1×1 to ``planes``, 3×3 (carrying the stride, "v1.5"), 1×1 up to ``4·planes``."""

    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int = 1,
                 attention: AttentionPlacement | None = None):
        super().__init__()
        self.conv1 = conv1x1(in_channels, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = spatial_layer(planes, stride, attention)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_channels, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


# depth → (block, blocks per stage)
ARCHITECTURES = {18: (BasicBlock, (2, 2, 2, 2)), 50: (Bottleneck, (3, 4, 6, 3))}


# %% [markdown]
# The encoder assembles the stem and the four stages and returns five feature maps, at strides 2 (after
# the stem, before the max-pool), 4, 8, 16 and 32: the skip connections the decoders of chapter 06 read.
#
# Two details a practitioner needs:
#
# * **Input normalisation** lives inside the encoder: it takes images in $[0, 1]$, as everything in this
#   course, and subtracts ImageNet's mean and divides by its standard deviation, which is what the ImageNet
#   weights were trained on. The statistics are non-persistent buffers, so they are not in the
#   `state_dict` and do not disturb strict loading.
# * **k stacked frames.** With `in_frames = k` the stem takes $3k$ channels. Loading ImageNet weights, its
#   $64\times3\times7\times7$ kernel is repeated $k$ times along the input channels and divided by $k$, so
#   that $k$ copies of the same image give exactly the ImageNet response; the pose network uses $k = 2$.
#
# **The `fc` question.** A torchvision checkpoint holds the classifier `fc.weight` (1000×512 for R18) and
# `fc.bias`. The encoder has no classifier, and pretending otherwise (an unused `fc` inside the encoder)
# would put 0.5–2 M dead parameters in every optimiser. So `ResNet` (the classifier, torchvision's shape)
# loads a full checkpoint with `strict=True`, and `ResNetEncoder.load_imagenet` **strips exactly
# `fc.weight` and `fc.bias`** (and nothing else) before loading the rest with `strict=True`. When the
# encoder has attention layers, the 3×3 kernels they replace are dropped too, by name, and the load is
# checked to have left out exactly the attention layers' own parameters, nothing more, nothing less.

# %%
#| export
def _load_state_dict(source: str | Path | dict) -> dict[str, torch.Tensor]:
    if isinstance(source, dict):
        return dict(source)
    state = torch.load(Path(source), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"pretrained: expected a file holding a state_dict, got a {type(state).__name__}")
    return dict(state)


def stem_for_frames(weight: torch.Tensor, in_frames: int) -> torch.Tensor:
    """ImageNet's stem kernel for ``in_frames`` stacked RGB frames: repeated along the inputs, divided by k.

    Args:
        weight: ``64×3×7×7`` kernel.
        in_frames: k.

    Returns:
        ``64×3k×7×7``; convolving k identical frames with it equals convolving one with ``weight``.
    """
    check_shape("weight", weight, "O×3×S×S")
    return weight.repeat(1, in_frames, 1, 1) / in_frames


class ResNetEncoder(nn.Module):
    """A ResNet-18 or ResNet-50 that returns its five feature levels, with torchvision's parameter names.

    Args:
        depth: 18 or 50.
        in_frames: number k of RGB frames stacked along the channels (the stem takes 3k channels).
        attention: ``False`` (plain ResNet), ``True`` (``AttentionPlacement()``: attention in stages 3–4),
            or an ``AttentionPlacement``.
        pretrained: path of a torchvision ImageNet ``state_dict`` (``resnet18-*.pth``, ``resnet50-*.pth``)
            loaded with ``load_imagenet``, or ``None`` for torchvision's random initialisation.

    Attributes:
        channels: channels of the five levels: ``[64, 64, 128, 256, 512]`` (R18) or
            ``[64, 256, 512, 1024, 2048]`` (R50).
        attention: the ``AttentionPlacement`` in use, or ``None``.

    Shape:
        input ``B×3k×H×W`` images in [0, 1] (frame after frame, each RGB); output a list of five maps
        ``B×channels[i]×H/2^(i+1)×W/2^(i+1)`` (rounded up at odd sizes), strides 2, 4, 8, 16, 32.
    """

    def __init__(self, depth: int = 18, in_frames: int = 1, attention: bool | AttentionPlacement = False,
                 pretrained: str | Path | None = None):
        super().__init__()
        if depth not in ARCHITECTURES:
            raise ValueError(f"depth: expected one of {sorted(ARCHITECTURES)}, got {depth}")
        in_frames = check_size("in_frames", in_frames)
        block, blocks = ARCHITECTURES[depth]
        placement = AttentionPlacement() if attention is True else attention or None
        self.depth, self.in_frames, self.attention = depth, in_frames, placement
        self.channels = [64] + [64 * 2**i * block.expansion for i in range(4)]
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN * in_frames).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD * in_frames).view(1, -1, 1, 1), persistent=False)
        self.conv1 = nn.Conv2d(3 * in_frames, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_channels = 64
        for stage, count in enumerate(blocks, start=1):
            planes = 64 * 2 ** (stage - 1)
            use = placement if placement is not None and stage in placement.stages else None
            stride = 1 if stage == 1 else 2
            layers = []
            for i in range(count):
                layers.append(block(in_channels, planes, stride if i == 0 else 1, use))
                in_channels = planes * block.expansion
            setattr(self, f"layer{stage}", nn.Sequential(*layers))
        self._init_weights()
        if pretrained is not None:
            self.load_imagenet(pretrained)

    def _init_weights(self) -> None:
        """torchvision's initialisation: Kaiming-normal (fan-out) convolutions, BN weight 1 and bias 0;
        attention layers keep their own (``LocalSelfAttention.reset_parameters``)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():
            if isinstance(m, LocalSelfAttention):
                m.reset_parameters()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        check_shape("x", x, f"B×{3 * self.in_frames}×H×W")
        x = (x - self.mean) / self.std
        stem = self.relu(self.bn1(self.conv1(x)))  # stride 2
        f1 = self.layer1(self.maxpool(stem))  # stride 4
        f2 = self.layer2(f1)  # stride 8
        f3 = self.layer3(f2)  # stride 16
        f4 = self.layer4(f3)  # stride 32
        return [stem, f1, f2, f3, f4]

    def attention_layers(self) -> dict[str, LocalSelfAttention]:
        """The attention layers by module name (``layer3.0.conv2``, or ``layer3.0.conv2.attention`` when
        strided)."""
        return {name: m for name, m in self.named_modules() if isinstance(m, LocalSelfAttention)}

    def load_imagenet(self, source: str | Path | dict) -> None:
        """Load torchvision ImageNet weights (a ``.pth`` path or a ``state_dict``), strictly.

        ``fc.weight`` and ``fc.bias`` (the classifier, which an encoder does not have) are stripped, and
        ``conv1.weight`` is adapted to ``in_frames`` (``stem_for_frames``). Without attention, the rest
        loads with ``strict=True``. With attention, the 3×3 kernels ``…conv2.weight`` that attention layers
        replace are dropped too, and the load must leave out exactly the attention layers' own parameters
        (they keep their initialisation); any other missing or unexpected key raises.

        Checkpoints older than PyTorch 0.4 have no ``num_batches_tracked`` buffers; batch norm fills them in.

        Raises:
            RuntimeError: a key that is neither the encoder's nor ``fc.*``, or a missing one.
        """
        state = _load_state_dict(source)
        for name in ("fc.weight", "fc.bias"):
            state.pop(name, None)
        if self.in_frames != 1 and "conv1.weight" in state:
            state["conv1.weight"] = stem_for_frames(state["conv1.weight"], self.in_frames)
        attention = self.attention_layers()
        if not attention:
            self.load_state_dict(state, strict=True)
            return
        replaced = {name.removesuffix(".attention") + ".weight" for name in attention}
        for name in replaced:
            state.pop(name, None)
        own = {f"{name}.{p}" for name, m in attention.items() for p, _ in m.named_parameters()}
        result = self.load_state_dict(state, strict=False)
        if set(result.missing_keys) != own or result.unexpected_keys:
            raise RuntimeError(
                "load_imagenet: the checkpoint does not fit this encoder: "
                f"missing {sorted(set(result.missing_keys) - own)}, unexpected {sorted(result.unexpected_keys)}"
            )


class ResNet(ResNetEncoder):
    """torchvision's ImageNet classifier shape: the encoder plus global average pooling and ``fc``.

    Its ``state_dict`` has exactly the keys (and shapes) of ``torchvision.models.resnet18()`` /
    ``resnet50()``, so a torchvision checkpoint loads with ``load_state_dict(..., strict=True)``.

    Shape:
        ``B×3k×H×W`` images in [0, 1] → ``B×num_classes`` logits.
    """

    def __init__(self, depth: int = 18, in_frames: int = 1, num_classes: int = 1000,
                 attention: bool | AttentionPlacement = False):
        super().__init__(depth, in_frames, attention)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(self.channels[-1], num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = super().forward(x)[-1]
        return self.fc(self.avgpool(features).flatten(1))


# %% [markdown]
# Two checks that do not need torchvision. The parameter counts of torchvision's ResNet-18 and ResNet-50
# are famous numbers, 11 689 512 and 25 557 032; ours must have exactly those. And the five levels must
# have the strides and channels the contract promises.

# %%
from syndist.models.resnet import AttentionPlacement, ResNet, ResNetEncoder, stem_for_frames

for depth, expected in [(18, 11_689_512), (50, 25_557_032)]:
    count = sum(p.numel() for p in ResNet(depth).parameters())
    print(f"ResNet-{depth}: {count:,} parameters, {len(ResNet(depth).state_dict())} state_dict entries")
    assert count == expected

encoder = ResNetEncoder(18).eval()
with torch.no_grad():
    features = encoder(torch.rand(2, 3, 256, 512))
for level, f in enumerate(features):
    print(f"level {level}: stride {256 // f.shape[2]:2d}, {tuple(f.shape)}")
assert [f.shape[1] for f in features] == encoder.channels == [64, 64, 128, 256, 512]
assert [256 // f.shape[2] for f in features] == [2, 4, 8, 16, 32]

# %% [markdown]
# ### Loading ImageNet weights, and the k-frame stem
#
# No download happens at run time: `pretrained` is a path to a file you downloaded once (torchvision's
# `resnet18-f37072fd.pth`, for instance). Here a classifier with random weights stands in for it, saved
# to a temporary file. The classifier loads it strictly; the encoder strips `fc`; and a two-frame encoder
# fed the same frame twice must give exactly the one-frame encoder's features.

# %%
torch.manual_seed(0)
imagenet_like = ResNet(18)
with tempfile.TemporaryDirectory() as folder:
    path = Path(folder) / "resnet18-imagenet.pth"
    torch.save(imagenet_like.state_dict(), path)
    classifier = ResNet(18)
    classifier.load_state_dict(torch.load(path, weights_only=True), strict=True)
    one_frame = ResNetEncoder(18, pretrained=path).eval()
    two_frames = ResNetEncoder(18, in_frames=2, pretrained=path).eval()
    with_attention = ResNetEncoder(18, attention=True, pretrained=path).eval()

image = torch.rand(1, 3, 64, 96)
with torch.no_grad():
    f_one, f_two = one_frame(image), two_frames(torch.cat([image, image], dim=1))
print("max |two frames of the same image − one frame| at stride 32:", (f_two[-1] - f_one[-1]).abs().max().item())
assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(f_one, f_two))
assert torch.equal(with_attention.layer3[0].conv1.weight, imagenet_like.layer3[0].conv1.weight)
print("attention layers (randomly initialised, the rest ImageNet's):", list(with_attention.attention_layers()))

# %% [markdown]
# ### What attention costs in the encoder
#
# The default placement (attention in stages 3 and 4) swaps four 3×3 convolutions of ResNet-18 for
# attention. A 3×3 convolution of $C$ channels has $9C^2$ weights; the attention layer $3C^2 + C\,k$: the
# encoder gets *smaller*. What attention costs is memory and time per pixel: each layer keeps the
# $N_h k^2 HW$ attention weights for the backward pass and loops over the $k^2$ offsets, and stage 2
# (stride 8) has four times the pixels of stage 3, stage 1 sixteen times. The cell counts the weights kept
# (exact) and times the forward pass (median of three, interleaved; on a shared machine only roughly right),
# for one 128×256 image.

# %%
image = torch.rand(1, 3, 128, 256)
rows = {"plain ResNet-18": False, "attention in stages 3–4 (default)": True,
        "attention in stages 2–4": AttentionPlacement(stages=(2, 3, 4)),
        "attention in stages 1–4": AttentionPlacement(stages=(1, 2, 3, 4))}
models = {name: ResNetEncoder(18, attention=attention).eval() for name, attention in rows.items()}


def attention_weight_bytes(model) -> int:
    """Bytes of the B×heads×k²×H×W attention weights all attention layers keep, for ``image``."""
    sizes = []
    hooks = [m.register_forward_hook(lambda m, inputs, out: sizes.append(m.heads * m.kernel_size**2
                                                                         * out[0, 0].numel() * 4))
             for m in model.attention_layers().values()]
    with torch.no_grad():
        model(image)
    for hook in hooks:
        hook.remove()
    return sum(sizes)


times = {name: [] for name in models}
with torch.no_grad():
    for _ in range(4):  # the first round is a warm-up
        for name, model in models.items():
            start = time.perf_counter()
            model(image)
            times[name].append(time.perf_counter() - start)
for name, model in models.items():
    params = sum(p.numel() for p in model.parameters())
    print(f"{name:<36s} {params / 1e6:5.2f} M parameters, attention weights kept "
          f"{attention_weight_bytes(model) / 2**20:5.1f} MB, forward {np.median(times[name][1:]) * 1e3:4.0f} ms")

# %% [markdown]
# ## 4 · What attention looks at
#
# An untrained layer's weights are noise, so to *see* the mechanism we set one by hand. The input is a
# synthetic fisheye frame from chapter 02 (`syndist.scenes.sample_pair`), its colours $\tilde x$ centred,
# with two more channels, a constant and half the squared colour norm:
# $x = (\tilde r, \tilde g, \tilde b, 1, -\tfrac12\lVert\tilde x\rVert^2)$. Queries and keys are the centred colour
# scaled by $s$; the query also copies the constant channel into the two channels that meet the first row
# embedding and the first column embedding, which we set to $-\beta\,\delta^2$ for offset $\delta$, and into
# a sixth channel where the key holds $-\tfrac{s^2}{2}\lVert\tilde x_{ab}\rVert^2$. The logit is then
#
# $$q_{ij}^\top k_{ab} + q_{ij}^\top r_{a-i,b-j} = s^2\, \tilde x_{ij}\cdot\tilde x_{ab} - \tfrac{s^2}{2}\lVert\tilde x_{ab}\rVert^2
#   - \beta\big((a-i)^2 + (b-j)^2\big) = -\tfrac{s^2}{2}\lVert\tilde x_{ij} - \tilde x_{ab}\rVert^2
#   - \beta\big((a-i)^2 + (b-j)^2\big) + \tfrac{s^2}{2}\lVert\tilde x_{ij}\rVert^2,$$
#
# and the last term, the same for every neighbour, drops out of the softmax: the layer has become a
# *bilateral filter* (Gaussian in colour difference and in distance), weighing neighbours by colour
# agreement and by distance. (Without the sixth channel the logit would be a dot product, which favours
# the neighbour whose colour points furthest in the query's direction, not the one most like it.) A
# query pixel spreads its weight over the part of its 7×7 window that belongs to its own surface, most of
# it near the centre, and little across an edge. A convolution cannot do that: its weights are the same on
# both sides of every edge. Training finds its own uses for the same freedom.

# %%
from syndist.camera import FisheyeCamera
from syndist.scenes import sample_pair

# WoodScape's front camera (shared/DESIGN.md), resized to 192×144 for speed.
front = FisheyeCamera(k=torch.tensor([[339.749, -31.988, 48.275, -7.201]]), cx=torch.tensor([640 - 0.5 + 3.942]),
                      cy=torch.tensor([483 - 0.5 - 3.093]), aspect_ratio=torch.tensor([1.0]), width=1280,
                      height=966).resize(192, 144)
pair = sample_pair(front, seed=0, supersample=1)
frame, labels = pair.image, pair.semantic[0]
H, W = labels.shape

s, beta = 10.0, 0.15
demo = LocalSelfAttention(5, 8, kernel_size=7, heads=1)
with torch.no_grad():
    wq, wk = torch.zeros(8, 5), torch.zeros(8, 5)
    wq[:3, :3] = wk[:3, :3] = s * torch.eye(3)  # colour · colour
    wq[3, 3] = wq[4, 3] = 1.0  # the constant channel meets r's channel 3 (row half) and 4 (column half)
    wq[5, 3], wk[5, 4] = 1.0, s * s  # constant · (−s²/2)‖x̃_ab‖²: channel 5, whose embedding stays 0
    demo.query.weight.copy_(wq[:, :, None, None])
    demo.key.weight.copy_(wk[:, :, None, None])
    offsets = torch.arange(7.0) - 3
    demo.rel_rows.zero_()
    demo.rel_cols.zero_()
    demo.rel_rows[3] = -beta * offsets**2
    demo.rel_cols[0] = -beta * offsets**2
in_lens = frame.amax(dim=1, keepdim=True) > 0
centred = frame - (frame * in_lens).sum(dim=(2, 3), keepdim=True) / in_lens.sum()
demo_input = torch.cat([centred, torch.ones_like(frame[:, :1]), -0.5 * (centred**2).sum(1, keepdim=True)], dim=1)
weights = demo.attention_weights(demo_input)[0, 0]  # 7×7×H×W

# Which neighbours belong to the query's own class (outside the image counts as another class).
padded = F.pad(labels[None, None].float(), (3, 3, 3, 3), value=-1)[0, 0]
same_class = torch.stack([torch.stack([padded[a:a + H, b:b + W] == labels for b in range(7)]) for a in range(7)])
share_of_window = same_class.float().mean(dim=(0, 1))  # H×W
share_of_weight = (weights * same_class).sum(dim=(0, 1))  # H×W
interior = torch.zeros(H, W, dtype=torch.bool)
interior[3:-3, 3:-3] = True
names = {2: "lane mark", 6: "vehicle", 3: "curb", 4: "person"}
queries = []
for c, name in names.items():  # one pixel per class whose window is 25–60 % its own class: an edge pixel
    candidates = torch.nonzero((labels == c) & interior & (share_of_window >= 0.25) & (share_of_window <= 0.6))
    if len(candidates):
        queries.append((*candidates[len(candidates) // 2].tolist(), name))

fig, axes = plt.subplots(1, len(queries) + 1, figsize=(15, 3.6),
                         gridspec_kw={"width_ratios": [2.2] + [1] * len(queries)})
axes[0].imshow(frame[0].permute(1, 2, 0))
for number, (i, j, _) in enumerate(queries, start=1):
    axes[0].add_patch(plt.Rectangle((j - 3.5, i - 3.5), 7, 7, fill=False, ec="yellow", lw=1.5))
    axes[0].text(j + 5, i, str(number), color="yellow", fontsize=10, va="center")
axes[0].set_title("synthetic fisheye frame; 7×7 windows of the query pixels", fontsize=9)
axes[0].axis("off")
for number, (ax, (i, j, name)) in enumerate(zip(axes[1:], queries), start=1):
    ax.imshow(weights[:, :, i, j], cmap="magma", extent=(-3.5, 3.5, 3.5, -3.5), vmin=0)
    ax.contour(np.arange(-3, 4), np.arange(-3, 4), same_class[:, :, i, j].float(), levels=[0.5], colors="cyan",
               linewidths=1)
    ax.plot(0, 0, "+", color="cyan", ms=10, mew=2)
    ax.set_title(f"{number}: {name}\nown class: {share_of_window[i, j]:.0%} of the window,\n"
                 f"{share_of_weight[i, j]:.0%} of the weight", fontsize=9)
    ax.set_xticks(range(-3, 4))
    ax.set_yticks(range(-3, 4))
fig.suptitle("attention weights over the window (a bilateral filter set by hand; cyan: the query's class)",
             fontsize=10)
plt.tight_layout()
plt.show()

# Over every pixel near a class boundary, the query's own class must get a larger share of the weight than
# of the window.
edge = interior & (share_of_window < 0.6) & (labels != 0)
print(f"{int(edge.sum())} edge pixels: own class is {share_of_window[edge].mean():.0%} of the window on "
      f"average and gets {share_of_weight[edge].mean():.0%} of the attention")
assert share_of_weight[edge].mean() > 1.5 * share_of_window[edge].mean()
assert torch.allclose(weights.sum(dim=(0, 1)), torch.ones(H, W), atol=1e-5)
# A bilateral filter's largest weight is the query pixel's own (colour difference 0, distance 0), everywhere.
assert (weights.flatten(0, 1).argmax(dim=0) == 3 * 7 + 3).all()

# %% [markdown]
# ### Receptive field: 3×3 convolution against 7×7 attention
#
# Which input pixels can change one output pixel? The gradient of output pixel $z_{ij}$ with respect to the
# input answers it. A 3×3 convolution reaches a 3×3 square; two of them 5×5. One 7×7 attention layer
# reaches 7×7, with a content-dependent profile, for about a third of a 3×3 convolution's parameters at
# equal width. The figure shows $|\partial z_{ij} / \partial x|$ (summed over channels) for random
# layers on a random 32-channel input.

# %%
torch.manual_seed(0)
features_in = torch.randn(1, 32, 21, 21, requires_grad=True)
layers = {
    "one 3×3 convolution": nn.Conv2d(32, 32, 3, padding=1, bias=False),
    "two 3×3 convolutions": nn.Sequential(nn.Conv2d(32, 32, 3, padding=1, bias=False), nn.ReLU(),
                                          nn.Conv2d(32, 32, 3, padding=1, bias=False)),
    "one 7×7 attention layer": LocalSelfAttention(32, 32, kernel_size=7, heads=8),
}
fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
for ax, (name, module) in zip(axes, layers.items()):
    out = module(features_in)
    (gradient,) = torch.autograd.grad(out[0, :, 10, 10].sum(), features_in)
    field = gradient[0].abs().sum(0)
    reach = (field > 0).nonzero()
    extent = (reach.max(0).values - reach.min(0).values + 1).tolist()
    params = sum(p.numel() for p in module.parameters())
    ax.imshow(field, cmap="viridis")
    ax.set_title(f"{name}\nreaches {extent[0]}×{extent[1]}, {params:,} parameters", fontsize=9)
    ax.axis("off")
    if "attention" in name:
        assert extent == [7, 7]
    elif name.startswith("one"):
        assert extent == [3, 3]
fig.suptitle("|∂z(10, 10)/∂x|: which inputs one output pixel depends on")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 5 · The pose network
#
# View synthesis (chapter 03) needs the motion $T_{t\to t'}$ between the target frame and a source frame.
# As in monodepth2 (Godard et al., 2019), which SynDistNet's baseline FisheyeDistanceNet follows, a
# ResNet-18 reads the two frames stacked along the channels (the 6-channel stem of §3, initialised from
# ImageNet by repetition when weights are given), and a small decoder turns its stride-32 features into six
# numbers: 1×1 convolution down to 256 channels, two 3×3 convolutions, a 1×1 convolution to 6 channels,
# and a mean over the image. They are an axis-angle rotation and a translation, multiplied by 0.01: an
# untrained network must predict *almost no motion*, or the first warps sample far outside the image and
# the photometric loss has no useful gradient. `syndist.geometry.pose_from_axis_angle` turns them into a
# $4\times4$ pose.

# %%
#| export models.pose
"""The pose network: a ResNet-18 on a pair of frames and a small decoder to a rigid motion (chapter 05).

After monodepth2's pose network (Godard et al., ICCV 2019), as used by FisheyeDistanceNet and SynDistNet.
"""

from pathlib import Path

import torch
from torch import nn

from syndist.geometry import pose_from_axis_angle
from syndist.models.resnet import ResNetEncoder
from syndist.validation import check_shape


class PoseNet(nn.Module):
    """Predict the pose ``T_t→s`` of a source frame relative to a target frame.

    A ResNet-18 (``ResNetEncoder(18, in_frames=2)``) reads ``concat(target, source)``; its stride-32
    features go through ``1×1 conv → 256, ReLU, 3×3 conv, ReLU, 3×3 conv, ReLU, 1×1 conv → 6`` and a mean
    over the image. The six numbers times ``output_scale`` (0.01: almost no motion at initialisation) are an
    axis-angle ``ω`` (radians) and a translation ``t`` (metres), and ``T = [exp([ω]×) t; 0 1]``.

    Args:
        pretrained: path of a torchvision ResNet-18 ImageNet ``state_dict`` for the encoder, or ``None``.
        output_scale: factor applied to the decoder's six outputs.

    Shape:
        ``target``, ``source``: ``B×3×H×W`` images in [0, 1] → ``T``: ``B×4×4``, taking points in the
        target camera's frame into the source camera's (the ``T`` that ``view_synthesis`` takes).
    """

    def __init__(self, pretrained: str | Path | None = None, output_scale: float = 0.01):
        super().__init__()
        self.encoder = ResNetEncoder(18, in_frames=2, pretrained=pretrained)
        self.output_scale = output_scale
        width = self.encoder.channels[-1]
        self.decoder = nn.Sequential(
            nn.Conv2d(width, 256, 1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 6, 1),
        )

    def motion(self, target: torch.Tensor, source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The predicted axis-angle ``B×3`` (radians) and translation ``B×3`` (metres)."""
        sizes = check_shape("target", target, "B×3×H×W")
        check_shape("source", source, "B×3×H×W", sizes)
        features = self.encoder(torch.cat([target, source], dim=1))[-1]
        out = self.decoder(features).mean(dim=(2, 3)) * self.output_scale  # B×6
        return out[:, :3], out[:, 3:]

    def forward(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return pose_from_axis_angle(*self.motion(target, source))


# %% [markdown]
# Check: the output is a rigid motion (a rotation block with $R^\top R = I$, $\det R = 1$, last row
# $0\,0\,0\,1$), and at initialisation it is close to the identity.

# %%
from syndist.models.pose import PoseNet

torch.manual_seed(0)
pose_net = PoseNet().eval()
frames = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
with torch.no_grad():
    T = pose_net(*frames)
    axis_angle, translation = pose_net.motion(*frames)
R = T[:, :3, :3]
print("T shape", tuple(T.shape), "| rotation angle (deg):", axis_angle.norm(dim=1).rad2deg().tolist(),
      "| translation (m):", translation.norm(dim=1).tolist())
assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3).expand(2, 3, 3), atol=1e-5)
assert torch.allclose(torch.linalg.det(R), torch.ones(2), atol=1e-5)
assert torch.equal(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(2, 4))
assert (axis_angle.norm(dim=1) < 0.05).all() and (translation.norm(dim=1) < 0.05).all()

# %% [markdown]
# ## Summary
#
# - ResNet-18/50 are a few dozen lines once written out; with torchvision's names their ImageNet weights
#   load strictly from a file (the classifier as is; the encoder with `fc` stripped, by name). A stem for
#   $k$ frames repeats the stem kernel and divides it by $k$.
# - Local self-attention (SynDistNet eq. 10) weighs each $k\times k$ neighbourhood by
#   $\operatorname{softmax}(q^\top(k + r))$, with relative row and column embeddings; neighbours outside the
#   image are left out of the softmax, not zero-padded.
# - The obvious implementation copies every neighbourhood ($k^2$ times the keys and values). Looping over
#   the $k^2$ offsets with shifted views, with a hand-written backward, computes the same thing (to float
#   rounding) several times faster in a small fraction of the memory; a fused GPU kernel would go further
#   by reading each key once.
# - By default attention replaces the 3×3 convolutions of stages 3–4, where it is cheap; the
#   `AttentionPlacement` dataclass makes that a configuration, and the pose network is a plain ResNet-18
#   on two frames.
#
# ## References
#
# - V. Ravi Kumar et al. *SynDistNet: Self-Supervised Monocular Fisheye Camera Distance Estimation
#   Synergized with Semantic Segmentation for Autonomous Driving.* WACV 2021 (§4.1, eqs. 9–10).
# - P. Ramachandran, N. Parmar, A. Vaswani, I. Bello, A. Levskaya, J. Shlens. *Stand-Alone Self-Attention
#   in Vision Models.* NeurIPS 2019.
# - K. He, X. Zhang, S. Ren, J. Sun. *Deep Residual Learning for Image Recognition.* CVPR 2016.
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth
#   Estimation.* ICCV 2019.
# - T. Dao, D. Fu, S. Ermon, A. Rudra, C. Ré. *FlashAttention.* NeurIPS 2022; A. Hassani et al.
#   *Neighborhood Attention Transformer.* CVPR 2023 (fused local-attention kernels).
#
# ## Exercise
#
# `exercises/05_self_attention_encoder.py`: compute one pixel's attention output by hand, from the layer's
# own `query`, `key`, `value`, `rel_rows` and `rel_cols`, at a pixel near the border, and match the layer.
