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
#    weights load from a file with `strict=True` ({doc}`appendix H <h_resnet_details>`), and a stem that
#    takes $k$ stacked frames;
# 2. the local self-attention layer with relative position embeddings, first the obvious way (unfold the
#    $k\times k$ neighbourhoods), then by tiles of queries and two matrix products, several times faster
#    in a fraction of the memory (the engineering behind it is {doc}`appendix E <e_fast_layers>`);
# 3. the encoder with attention in its later stages, and the pose network that chapter 03's view synthesis
#    needs.
#
# It exports `syndist.models.resnet`, `syndist.models.attention` and `syndist.models.pose`.

# %%
#| hide
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from syndist.grading import check, compare

torch.manual_seed(0)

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
# $$\begin{aligned}
#   r^{(h)}_{a-i,\,b-j} &= \big[\,R^{row}_h[a-i]\ ;\ R^{col}_h[b-j]\,\big] \in \mathbb R^{d},\\
#   z^{(h)}_{ij} &= \sum_{ab} \operatorname{softmax}_{ab}\!\big(q^{(h)\top}_{ij}(k^{(h)}_{ab} +
#   r^{(h)}_{a-i,\,b-j})\big)\, v^{(h)}_{ab}.
# \end{aligned}$$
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

import functools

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
# {doc}`Appendix E <e_fast_layers>` checks this obvious version against the equation itself, pixel by
# pixel and head by head, borders included; everything faster below is checked against it.

# %% [markdown]
# ## 2 · Without the copies: tiles of queries and two matrix products
#
# The unfold version's trouble is its $k^2$ copies of the keys and of the values: 49 of each at $k = 7$, and
# autograd keeps them for the backward pass. The good version starts from an observation: neighbouring
# pixels share almost all their neighbours. Cut the image into tiles of $t \times t$ query pixels. Every
# query of a tile looks into the same $(t + k - 1) \times (t + k - 1)$ **halo** of keys around it; with
# $t = 8$ and $k = 7$, a $14 \times 14$ block. Per tile and head, then,
#
# 1. the logits of all its $t^2$ queries against all its halo's keys are **one matrix product**,
#    $(t^2 \times d)\cdot(d \times (t+k-1)^2)$;
# 2. the positional term $q_{ij}^\top r_{a-i,b-j}$ is computed for the $k^2$ offsets (one product per head, as
#    in the unfold version) and placed where each query meets each key, by a fixed index;
# 3. a mask sets to $-\infty$ every pair that is not a neighbour: keys outside the query's own $k\times k$
#    window, and keys outside the image (the border rule);
# 4. the softmax, and the output, the weights times the halo's values: **a second matrix product**.
#
# A query scores $(t+k-1)^2 = 196$ keys of which 49 are its neighbours, so four times the multiply-adds of
# the equation; in exchange every step is one large standard operator, batched over all tiles and heads,
# and autograd derives the backward pass. The halos copy the keys and values $(t+k-1)^2/t^2 \approx 3$
# times, not 49. Images whose sides are not multiples of $t$ are padded with query pixels whose outputs are
# cut off.
#
# A loop over the 49 offsets with shifted views copies nothing and has a hand-written backward pass
# ({doc}`appendix E <e_fast_layers>`, which measures all three versions), but runs ten times as many small
# operators, each of which waits for every thread of a busy CPU; the layer uses it only on a CPU running a
# single intra-op thread (`implementation="auto"`), the tiles everywhere else.

# %%
#| export models.attention
@functools.lru_cache(maxsize=64)  # constants of the image size: made once, not in every forward pass
def _tile_masks(height: int, width: int, kernel_size: int, tile: int, device=None):
    """Which (query, halo key) pairs of each tile are neighbours, and which offset each pair is.

    Tiles of ``t×t`` queries cover the image padded to multiples of ``t``, row-major; the halo of a tile is
    the ``h×h`` block (``h = t + k − 1``) starting ``k//2`` rows and columns before the tile.

    Returns:
        ``offset``: ``t²×h²`` int64, the row-major offset index ``a·k + b`` of halo key ``j`` seen from tile
        pixel ``s`` (0 where the pair is not in the window); ``blocked``: ``T×t²×h²`` bool, false only where
        the key is in the query's window and inside the image (padding queries, cut off later, may also see
        keys outside, so that no softmax row is empty).
    """
    k, t, p, h = kernel_size, tile, kernel_size // 2, tile + kernel_size - 1
    s, j = torch.arange(t * t, device=device), torch.arange(h * h, device=device)
    a = j[None, :] // h - s[:, None] // t  # t²×h²: row offset + p of key j from query s
    b = j[None, :] % h - s[:, None] % t
    in_window = (a >= 0) & (a < k) & (b >= 0) & (b < k)
    offset = torch.where(in_window, a * k + b, 0)
    rows, cols = -(-height // t), -(-width // t)
    tile_row = torch.arange(rows, device=device).repeat_interleave(cols)[:, None] * t  # T×1
    tile_col = torch.arange(cols, device=device).repeat(rows)[:, None] * t
    query_inside = (tile_row + s // t < height) & (tile_col + s % t < width)  # T×t²
    key_row, key_col = tile_row - p + j // h, tile_col - p + j % h  # T×h²
    key_inside = (key_row >= 0) & (key_row < height) & (key_col >= 0) & (key_col < width)
    allowed = in_window[None] & (key_inside[:, None, :] | ~query_inside[:, :, None])
    return offset, ~allowed


def local_attention(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, rel: torch.Tensor, heads: int, tile: int = 8
) -> torch.Tensor:
    """Local self-attention by tiles of queries: two batched matrix products (the exported implementation).

    Same result as ``local_attention_unfold``, ``z_ij = Σ_ab softmax_ab(q_ij·k_ab + q_ij·r_{a−i,b−j}) v_ab``
    per head, neighbours outside the image left out of the softmax. Each ``t×t`` tile of queries scores the
    ``(t+k−1)²`` keys of its halo in one product, a mask keeps the k² neighbours of each query, and the
    weights multiply the halo's values in a second product; autograd gives the backward pass. Memory: the
    halos copy keys and values ``(t+k−1)²/t²`` times (3× for ``t = 8, k = 7``), the weights are
    ``(t+k−1)²/k²`` times the ``B×heads×k²×H×W`` of the equation (4×).

    Args:
        query, key, value: ``B×C×H×W``.
        rel: ``C×k×k`` relative embeddings (``relative_embeddings``), k odd.
        heads: number of heads ``N_h``, a divisor of ``C``.
        tile: the tile side ``t`` (a speed and memory trade-off; any ``t ≥ 1`` gives the same result).

    Returns:
        ``B×C×H×W``.
    """
    B, C, H, W, k = _check_attention_inputs(query, key, value, rel, heads)
    check_size("tile", tile)
    d, p, t, h = C // heads, k // 2, tile, tile + k - 1
    rows, cols = -(-H // t), -(-W // t)
    T, Hp, Wp = rows * cols, rows * t, cols * t
    # Queries by tile: B×heads×T×t²×d (the image padded to Hp×Wp).
    q = F.pad(query, (0, Wp - W, 0, Hp - H)).view(B, heads, d, rows, t, cols, t)
    q = q.permute(0, 1, 3, 5, 4, 6, 2).reshape(B, heads, T, t * t, d)

    def halos(x: torch.Tensor) -> torch.Tensor:  # B×C×H×W → B×heads×T×h²×d, zero outside the image
        blocks = F.unfold(F.pad(x, (p, p + Wp - W, p, p + Hp - H)), h, stride=t)  # B×(C·h²)×T
        return blocks.view(B, heads, d, h * h, T).permute(0, 1, 4, 3, 2)

    offset, blocked = _tile_masks(H, W, k, t, query.device)
    logits = q @ halos(key.to(query.dtype)).transpose(-1, -2)  # B×heads×T×t²×h²: q·k for every halo key
    positional = torch.einsum("bhtsd,hdo->bhtso", q, rel.to(query.dtype).reshape(heads, d, k * k))  # q·r_δ
    logits = logits + positional.gather(-1, offset.expand(B, heads, T, t * t, h * h))
    weights = logits.masked_fill(blocked, float("-inf")).softmax(dim=-1)  # 0 for non-neighbours
    out = weights.to(value.dtype) @ halos(value)  # B×heads×T×t²×d
    out = out.view(B, heads, rows, cols, t, t, d).permute(0, 1, 6, 2, 4, 3, 5).reshape(B, C, Hp, Wp)
    return out[:, :, :H, :W]


# %%
#| hide
from syndist.models.attention import attention_logits, local_attention_offsets  # appendix E

# %% [markdown]
# The layer is then thin: three 1×1 convolutions and the two embedding tables, named `query`, `key`,
# `value`, `rel_rows` and `rel_cols`; it exposes `heads`, `kernel_size` and, for the figures below, the
# attention weights.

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

    Which implementation runs (the results agree to float rounding): ``"tiles"`` (``local_attention``, a few
    dozen large operators), ``"offsets"`` (``local_attention_offsets``, appendix E: the fewest multiply-adds
    and the least memory, but some six hundred operators per step, each of which waits for every intra-op
    thread), or ``"auto"``: offsets on a CPU running one intra-op thread without autocast, where operators
    cost no waiting, tiles everywhere else.

    Args:
        in_channels: ``C_in``.
        out_channels: ``C_out``; a multiple of ``2·heads`` (each head's ``d`` is even).
        kernel_size: the window ``k``, odd.
        heads: number of heads ``N_h``.
        implementation: ``"auto"``, ``"tiles"`` or ``"offsets"``.

    Shape:
        ``B×C_in×H×W`` → ``B×C_out×H×W``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 7, heads: int = 8,
                 implementation: str = "auto"):
        super().__init__()
        if implementation not in ("auto", "tiles", "offsets"):
            raise ValueError(f"implementation: expected 'auto', 'tiles' or 'offsets', got {implementation!r}")
        self.implementation = implementation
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
        return self._project(x, self.query), self._project(x, self.key), self._project(x, self.value), rel

    @staticmethod
    def _project(x: torch.Tensor, projection: nn.Conv2d) -> torch.Tensor:
        """``projection(x)``, the 1×1 convolution; on the CPU with a dilation of 2, which changes nothing for a
        1×1 kernel but keeps a single-threaded convolution of a few images on oneDNN's kernels instead of a
        slower path built on PyTorch's matrix product (appendix E)."""
        dilation = 2 if x.device.type == "cpu" else 1
        return F.conv2d(x, projection.weight, projection.bias, dilation=dilation)

    def uses_offsets(self, x: torch.Tensor) -> bool:
        """Whether ``forward(x)`` runs the offset loop (see ``implementation``)."""
        if self.implementation != "auto":
            return self.implementation == "offsets"
        cpu = x.device.type == "cpu"
        return cpu and torch.get_num_threads() == 1 and not torch.is_autocast_enabled("cpu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.uses_offsets(x):
            return local_attention_offsets(*self._projections(x), self.heads)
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
# The check: the tiled layer against the unfold one, values and all five gradients, on an odd-sized input
# where the window is larger than the image in one direction (the hardest border case), with tiles that
# do not divide the image; and every tile size must give the same result.

# %%
from syndist.models.attention import LocalSelfAttention, local_attention

torch.manual_seed(0)
layer = LocalSelfAttention(16, 32, kernel_size=7, heads=8, implementation="tiles").double()
x = torch.randn(3, 16, 5, 11, dtype=torch.float64, requires_grad=True)
fast, obvious = layer(x), layer.forward_unfold(x)
upstream = torch.randn_like(fast)
grads_fast = torch.autograd.grad(fast, [x, *layer.parameters()], upstream)
grads_obvious = torch.autograd.grad(obvious, [x, *layer.parameters()], upstream)
compare("tiled attention against unfold", fast, obvious, atol=1e-12, rtol=1e-12)
for (name, _), g_fast, g_obvious in zip([("x", None), *layer.named_parameters()], grads_fast, grads_obvious):
    compare(f"∂/∂{name}", g_fast, g_obvious, atol=1e-10, rtol=1e-10)
q, k, v = (torch.randn(1, 8, 9, 13, dtype=torch.float64) for _ in range(3))
rel = torch.randn(8, 5, 5, dtype=torch.float64)
for tile in (1, 3, 16):
    compare(f"tile {tile} against tile 8", local_attention(q, k, v, rel, 2, tile=tile),
            local_attention(q, k, v, rel, 2), atol=1e-12, rtol=1e-12)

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
# `layer2.0.downsample.0`, …), so that a torchvision ImageNet checkpoint fits parameter for parameter
# ({doc}`appendix H <h_resnet_details>`).
#
# **Where attention goes is the course's choice.** The SynDistNet paper says that it "incorporate[s]
# self-attention layers in the encoder" of its ResNet-18 (§4.1 and the implementation details), and no more.
# We follow Ramachandran et al., who keep convolutions in the stem and the early stages and attention in the
# later ones, and make the placement a configuration, `AttentionPlacement` (default: stages 3 and 4,
# $k = 7$, 8 heads). In those stages every block's 3×3 convolution `conv2` becomes a `LocalSelfAttention`
# of the same width, followed by a 3×3 stride-2 average pool where the convolution had stride 2 (odd sizes
# then round up like the shortcut's). The layer keeps the name `conv2`, so `bn2` keeps its ImageNet weights.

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
from syndist.validation import check_shape, check_size, weights_mismatch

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
# How a torchvision checkpoint, classifier and all, loads into an encoder that has no classifier and may
# have attention layers, is {doc}`appendix H <h_resnet_details>`.

# %%
#| export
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
        """Load torchvision ImageNet weights (a ``.pth`` path or a ``state_dict``), strictly:
        ``load_imagenet_into`` (appendix H) strips the classifier ``fc.*``, adapts the stem to ``in_frames``
        and leaves out exactly the attention layers' own parameters.

        Raises:
            RuntimeError: a key that is neither the encoder's nor ``fc.*``, or a missing one.
        """
        load_imagenet_into(self, source)


# %%
#| hide
from syndist.models.resnet import load_imagenet_into  # appendix H

# %% [markdown]
# The check: the five levels have the strides and channels the contract promises. (That ResNet-18 and
# ResNet-50 have exactly torchvision's parameters, and that ImageNet weights load strictly, is checked in
# {doc}`appendix H <h_resnet_details>`.)

# %%
from syndist.models.resnet import AttentionPlacement, ResNetEncoder

encoder = ResNetEncoder(18).eval()
with torch.no_grad():
    features = encoder(torch.rand(2, 3, 256, 512))
for level, f in enumerate(features):
    print(f"level {level}: stride {256 // f.shape[2]:2d}, {tuple(f.shape)}")
check([f.shape[1] for f in features] == encoder.channels == [64, 64, 128, 256, 512],
      "channels of the five levels: 64, 64, 128, 256, 512")
check([256 // f.shape[2] for f in features] == [2, 4, 8, 16, 32], "strides of the five levels: 2, 4, 8, 16, 32")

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
# $$\begin{aligned}
#   q_{ij}^\top k_{ab} + q_{ij}^\top r_{a-i,b-j}
#   &= s^2\, \tilde x_{ij}\cdot\tilde x_{ab} - \tfrac{s^2}{2}\lVert\tilde x_{ab}\rVert^2
#      - \beta\big((a-i)^2 + (b-j)^2\big) \\
#   &= -\tfrac{s^2}{2}\lVert\tilde x_{ij} - \tilde x_{ab}\rVert^2
#      - \beta\big((a-i)^2 + (b-j)^2\big) + \tfrac{s^2}{2}\lVert\tilde x_{ij}\rVert^2,
# \end{aligned}$$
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

# A WoodScape front camera (its public calibration, 1280×966), resized to 192×144 for speed.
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
check(share_of_weight[edge].mean() > 1.5 * share_of_window[edge].mean(),
      "near class boundaries, the own class gets over 1.5 times its share of the window")
compare("weights summed over each window", weights.sum(dim=(0, 1)), torch.ones(H, W), atol=1e-5, rtol=1e-5)
# A bilateral filter's largest weight is the query pixel's own (colour difference 0, distance 0), everywhere.
check((weights.flatten(0, 1).argmax(dim=0) == 3 * 7 + 3).all(), "every pixel gives itself the largest weight")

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
    expected_reach = {"one 3×3 convolution": [3, 3], "two 3×3 convolutions": [5, 5], "one 7×7 attention layer": [7, 7]}
    check(extent == expected_reach[name], f"{name} reaches {expected_reach[name][0]}×{expected_reach[name][1]}")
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
compare("RᵀR", R.transpose(1, 2) @ R, torch.eye(3).expand(2, 3, 3), atol=1e-5, rtol=1e-5)
compare("det R", torch.linalg.det(R), torch.ones(2), atol=1e-5, rtol=1e-5)
check(torch.equal(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(2, 4)), "last row 0 0 0 1")
check((axis_angle.norm(dim=1) < 0.05).all() and (translation.norm(dim=1) < 0.05).all(),
      "almost no motion at initialisation (under 0.05 rad and 0.05 m)")

# %% [markdown]
# ## Summary
#
# - ResNet-18/50 are a few dozen lines once written out; with torchvision's names their ImageNet weights
#   load strictly from a file (the classifier as is; the encoder with `fc` stripped, by name:
#   {doc}`appendix H <h_resnet_details>`). A stem for
#   $k$ frames repeats the stem kernel and divides it by $k$.
# - Local self-attention (SynDistNet eq. 10) weighs each $k\times k$ neighbourhood by
#   $\operatorname{softmax}(q^\top(k + r))$, with relative row and column embeddings; neighbours outside the
#   image are left out of the softmax, not zero-padded.
# - The obvious implementation copies every neighbourhood ($k^2$ times the keys and values). Tiles of
#   queries that share one halo of keys turn the layer into two batched matrix products: the same result
#   (to float rounding), several times faster, in a fraction of the memory, and fast also on a busy CPU
#   ({doc}`appendix E <e_fast_layers>` compares it with a loop over the offsets and a hand-written backward).
# - By default attention replaces the 3×3 convolutions of stages 3–4, where it is cheap (appendix E
#   measures the other placements); the paper does not say where its attention layers are, so the
#   `AttentionPlacement` dataclass makes that a configuration. The pose network is a plain ResNet-18 on two
#   frames.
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
