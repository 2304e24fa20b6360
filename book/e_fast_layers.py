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
# # E · Fast layers: attention and pixel-adaptive convolution
#
# Chapters 05 and 06 write SynDistNet's two unusual layers, the local self-attention of the encoder
# (SynDistNet eq. 10) and the pixel-adaptive convolution of the distance decoder (eqs. 11–12), first the
# obvious way, with `F.unfold`, which copies every pixel's $k\times k$ neighbourhood. This appendix holds the
# engineering behind their fast versions:
#
# 1. attention **offset by offset**: a loop over the $k^2$ offsets with shifted views and a hand-written
#    backward pass, the most frugal in memory;
# 2. the pixel-adaptive convolution offset by offset, on a flattened padded layout where every shifted
#    image is a plain slice, with its own backward pass;
# 3. the pixel-adaptive convolution the layer uses: every matrix product a 1×1 convolution, on
#    channels-last bands of rows shared among the threads;
# 4. why a loop over offsets, fast on a quiet CPU, collapses when the CPU is also busy with other work, and
#    what the package uses instead: fewer, larger operators.
#
# The fast versions export into the modules of their chapters (`syndist.models.attention`,
# `syndist.models.pac`) and are tested against the unfold versions and against brute-force loops.

# %%
#| hide
import math
import time

import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable
from torch.profiler import profile

from syndist.grading import check, compare
from syndist.models.attention import (
    LocalSelfAttention,
    _check_attention_inputs,
    local_attention,
    local_attention_unfold,
    relative_embeddings,
)
from syndist.models.pac import check_pac_inputs, pixel_adaptive_conv2d_reference
from syndist.models.resnet import AttentionPlacement, ResNetEncoder

torch.manual_seed(0)

# ## 1 · Attention, offset by offset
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
# $$\begin{aligned}
#   \frac{\partial L}{\partial w_{\delta}} &= g_{ij}\cdot v_{ij+\delta}, &
#   \frac{\partial L}{\partial \ell_\delta} &= w_\delta\Big(\frac{\partial L}{\partial w_\delta} -
#   \sum_{\delta'} w_{\delta'}\frac{\partial L}{\partial w_{\delta'}}\Big), \\
#   \frac{\partial L}{\partial q_{ij}} &= \sum_\delta \frac{\partial L}{\partial \ell_\delta}\,(k_{ij+\delta} + r_\delta), &
#   \frac{\partial L}{\partial k_{ij+\delta}} &\mathrel{+}= \frac{\partial L}{\partial \ell_\delta}\, q_{ij}, \\
#   \frac{\partial L}{\partial v_{ij+\delta}} &\mathrel{+}= w_\delta\, g_{ij}, &
#   \frac{\partial L}{\partial r_\delta} &= \sum_{ij} \frac{\partial L}{\partial \ell_\delta}\, q_{ij}.
# \end{aligned}$$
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


class _OffsetAttention(torch.autograd.Function):
    """Local self-attention with a hand-written backward; see ``local_attention_offsets``.

    Under autocast (mixed-precision training, on any device) ``local_attention_offsets`` calls it in float32
    with autocast off, so the softmax never sees half-precision logits; the backward pass runs with
    autocast off too (its ``out=`` operators need one dtype).
    """

    @staticmethod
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
    def backward(ctx, grad_out):
        with torch.autocast(grad_out.device.type, enabled=False):
            return _OffsetAttention._backward(ctx, grad_out.to(ctx.saved_tensors[0].dtype))

    @staticmethod
    def _backward(ctx, grad_out):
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


def local_attention_offsets(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, rel: torch.Tensor, heads: int
) -> torch.Tensor:
    """Local self-attention offset by offset, without copies of the neighbourhoods, hand-written backward.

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
    device = query.device.type
    if torch.is_autocast_enabled(device):  # mixed precision: this layer computes in float32, autocast off
        with torch.autocast(device, enabled=False):
            return local_attention_offsets(query.float(), key.float(), value.float(), rel.float(), heads)
    key, value, rel = (t.to(query.dtype) for t in (key, value, rel))  # one dtype throughout
    return _OffsetAttention.apply(query.contiguous(), key.contiguous(), value.contiguous(), rel.contiguous(), heads)


# %% [markdown]
# The check: the offset loop against the unfold version and against the tiled version of chapter 05, values
# and the four gradients, on an odd-sized input where the window is larger than the image in one
# direction; and `gradcheck` of the hand-written backward pass against finite differences.

# %%
generator = torch.Generator().manual_seed(0)
q, k, v = (torch.randn(2, 16, 5, 11, dtype=torch.float64, generator=generator, requires_grad=True)
           for _ in range(3))
rel = torch.randn(16, 7, 7, dtype=torch.float64, generator=generator, requires_grad=True)
upstream = torch.randn(2, 16, 5, 11, dtype=torch.float64, generator=generator)
results = {}
for name, function in [("offsets", local_attention_offsets), ("unfold", local_attention_unfold),
                       ("tiles", local_attention)]:
    out = function(q, k, v, rel, 4)
    results[name] = [out, *torch.autograd.grad(out, [q, k, v, rel], upstream)]
for other in ("unfold", "tiles"):
    for what, a, b in zip(["z", "∂/∂q", "∂/∂k", "∂/∂v", "∂/∂r"], results["offsets"], results[other]):
        compare(f"offsets against {other}: {what}", a, b, atol=1e-11, rtol=1e-11)
tiny = [torch.randn(1, 4, 3, 4, dtype=torch.float64, requires_grad=True) for _ in range(3)]
tiny.append(torch.randn(4, 3, 3, dtype=torch.float64, requires_grad=True))
check(torch.autograd.gradcheck(lambda *t: local_attention_offsets(*t, 2), tiny),
      "gradcheck of the hand-written backward pass")

# %% [markdown]
# ### The reference of the references: eq. 10, pixel by pixel
#
# Chapter 05's unfold version is the reference every faster version is tested against, so it must itself be
# right. A third implementation, as slow and literal as possible, loops over query pixels and builds each
# softmax over the neighbours that are inside the image from the equation itself. On a tiny input it must
# agree with the unfold version, borders included.

# %%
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


eq_generator = torch.Generator().manual_seed(1)
eq_channels, eq_heads, eq_size = 8, 2, 5
eq_q, eq_k, eq_v = (torch.randn(2, eq_channels, 4, 6, dtype=torch.float64, generator=eq_generator)
                    for _ in range(3))
eq_rows, eq_cols = (torch.randn(eq_channels // 2, eq_size, dtype=torch.float64, generator=eq_generator)
                    for _ in range(2))
by_equation = attention_by_the_equation(eq_q, eq_k, eq_v, eq_rows, eq_cols, eq_heads)
by_unfold = local_attention_unfold(eq_q, eq_k, eq_v, relative_embeddings(eq_rows, eq_cols, eq_heads), eq_heads)
compare("unfold attention against eq. 10 pixel by pixel", by_unfold, by_equation, atol=1e-12, rtol=1e-12)

# %% [markdown]
# ### Memory
#
# What each version **saves for the backward pass** is deterministic and can be counted right here,
# through autograd's saved-tensor hooks, on one layer of 64 channels at 24×24, $k = 7$, 8 heads. (For the
# offset loop, the hook sees what its `Function` saves: $q$, $k$, $v$, $r$ and the weights.)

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
bench_layer = LocalSelfAttention(64, 64, kernel_size=7, heads=8)
bench_x = torch.randn(1, 64, 24, 24, requires_grad=True)


def offsets_forward(x):
    return local_attention_offsets(*bench_layer._projections(x), bench_layer.heads)


def tiles_forward(x):
    return local_attention(*bench_layer._projections(x), bench_layer.heads)


saved = {"unfold": saved_for_backward_bytes(bench_layer.forward_unfold, bench_x),
         "tiles (chapter 05)": saved_for_backward_bytes(tiles_forward, bench_x),
         "offsets": saved_for_backward_bytes(offsets_forward, bench_x)}
for name, nbytes in saved.items():
    print(f"saved for backward, 1×64×24×24, k=7, 8 heads, {name:<18s} {nbytes / 2**20:6.1f} MB")
check(saved["tiles (chapter 05)"] * 2 < saved["unfold"], "the tiles save less than half of what unfold saves")
check(saved["offsets"] < saved["tiles (chapter 05)"], "the offset loop saves the least")

# %% [markdown]
# ### What attention costs in the encoder
#
# Chapter 05's default placement (attention in stages 3 and 4) swaps four 3×3 convolutions of ResNet-18
# for attention. A 3×3 convolution of $C$ channels has $9C^2$ weights; the attention layer $3C^2 + C\,k$:
# the encoder gets *smaller*. What attention costs is memory and time per pixel, and stage 2 (stride 8) has
# four times the pixels of stage 3, stage 1 sixteen times. The cell counts what each placement saves for
# the backward pass (exact) and times the forward pass (median of three, interleaved, so only roughly
# right), for one 128×256 image.

# %%
image = torch.rand(1, 3, 128, 256)
rows = {"plain ResNet-18": False, "attention in stages 3–4 (default)": True,
        "attention in stages 2–4": AttentionPlacement(stages=(2, 3, 4)),
        "attention in stages 1–4": AttentionPlacement(stages=(1, 2, 3, 4))}
models = {name: ResNetEncoder(18, attention=attention).eval() for name, attention in rows.items()}
times = {name: [] for name in models}
with torch.no_grad():
    for _ in range(4):  # the first round is a warm-up
        for name, model in models.items():
            start = time.perf_counter()
            model(image)
            times[name].append(time.perf_counter() - start)
kept = {name: saved_for_backward_bytes(lambda x, model=model: model(x)[-1], image) for name, model in models.items()}
for name, model in models.items():
    params = sum(p.numel() for p in model.parameters())
    print(f"{name:<36s} {params / 1e6:5.2f} M parameters, saved for backward {kept[name] / 2**20:6.1f} MB, "
          f"forward {sorted(times[name][1:])[1] * 1e3:4.0f} ms")
check(kept["attention in stages 1–4"] > kept["attention in stages 2–4"] > kept["attention in stages 3–4 (default)"],
      "attention in earlier stages keeps more for the backward pass")

# %% [markdown]
# ### What a GPU kernel would change
#
# On a GPU the loop over 49 offsets launches about 150 small kernels per forward and 250 per backward; at
# these sizes each does too little work to hide its launch latency (a few microseconds), so the Python
# loop, not arithmetic, would bound the time. The tiled version of chapter 05 launches a few dozen, most of
# them batched matrix products, which is what a GPU does best. A fused kernel (one CUDA or Triton program
# per $t\times t$ tile of query pixels) would go further: load the tile's queries and the $(t+k-1)^2$ halo
# of keys and values into shared memory once, compute the 49 logits, the softmax and the weighted sum in
# registers, and write only $z$ (and, for the backward, either the weights or just the softmax's
# log-sum-exp, recomputing the rest, as FlashAttention does); neighbourhood-attention libraries (NATTEN) do
# exactly this. The unfold version would not be saved by a GPU: its memory grows as $k^2$. `bench/gpu.py`
# checks the fast layers against the unfold ones under mixed precision on a GPU, and times the network.

# %% [markdown]
# ## 2 · The pixel-adaptive convolution, offset by offset
#
# At the decoder's scale the unfold version is expensive in memory. For a batch of 4, 64 channels at 64×128
# and a 3×3 kernel, the unfolded input alone is $4 \cdot 64 \cdot 9 \cdot 64 \cdot 128$ floats = 75 MB, the
# product with $K$ another 75 MB, the unfolded guide (32 channels) 38 MB and the feature differences another
# 38 MB, and autograd keeps most of them alive until the backward pass.
#
# **Forward.** Nothing forces us to hold all $k^2$ offsets at once. Loop over the $k^2$ offsets
# $r = (a - i, b - j)$; for each, the shifted neighbour image $x^{r}$ (with $x^{r}_{ij} = x_{i+r}$) and the
# kernel $K^r = \exp(-\lVert F - F^{r}\rVert^2 / 2\sigma^2)$, one number per pixel ($B\times1\times H\times W$).
# Because $K^r$ does not depend on the channel, it can be applied *after* the weights:
#
# $$x' = B + \sum_{r} W_{r}\,(K^{r} \odot x^{r}) = B + \sum_r K^r \odot (W_r\, x^r),$$
#
# where $W_r$ is the `O×C` slice of the weights at that offset, so $W_r x^r$ is a 1×1 convolution, one
# matrix product, and the element-wise work is over the $O$ output channels instead of the $C$ input
# channels (the decoder's fusing layers have $C$ up to 3 $O$). At the centre tap $K = 1$ and the kernel is
# skipped. At any moment one offset's temporaries exist, in buffers reused from offset to offset.
#
# One more trick makes $x^r$ free. Pad the image and flatten its rows: with padded row length
# $W_p = W + 2p$, the neighbour at offset $(d_y, d_x)$ of flat position $n = i W_p + j$ is at
# $n + d_y W_p + d_x$, so every $x^r$ is a plain slice of the flat buffer, a `C×(H·W_p)` matrix that the
# matrix product reads in place, with no copy. The $2p$ extra positions per row (whose windows wrap into the
# next row) are computed and thrown away: a cost of $W_p / W$, 1.6 % at $W = 128$.
#
# And $K$ is symmetric, $K(F_{ij}, F_{ab}) = K(F_{ab}, F_{ij})$: the kernel of offset $-r$ at pixel $ij$ is
# the kernel of offset $r$ at pixel $ij - r$. On the flat layout, where offset $r$ is the flat shift
# $\delta = r_y W_p + r_x$ from the centre, one difference image $E_m = F_m - F_{m+\delta}$, computed over
# $N + \delta$ positions instead of the $N = H W_p$ outputs, serves both offsets of a mirrored pair $\pm\delta$:
# half the work on the guide, in both passes.
#
# **Backward.** Left to autograd, the loop would save every $K^r \odot x^r$ or $W_r x^r$ and every
# $F - F^{r}$ for the backward pass, $k^2$ of each: hardly better than unfold. So we write the backward pass
# ourselves. It keeps $x$ and $F$ in the padded flat layout of the forward pass, $W$, $\sigma$ and the squared
# feature distances $d^r = \lVert F - F^r \rVert^2$ of each mirrored pair, one number per pixel and pair
# ($(k^2-1)/2$ of them, 4 for $k = 3$, each about the size of one channel of $x$), from which $K^r$ is one
# exponential again. With $g = \partial L/\partial x'$, for each offset
#
# $$\begin{aligned}
#   \frac{\partial L}{\partial W_r} &= \sum_{\text{batch, pixels}} (K^r \odot g)\, {x^r}^{\!\top}, &
#   \frac{\partial L}{\partial x^r} &= W_r^{\top} (K^r \odot g), \\
#   \kappa^r &= K^r \frac{\partial L}{\partial K^r} = K^r \sum_o g_o\, (W_r x^r)_o,
# \end{aligned}$$
#
# $\kappa^r$ needs no matrix product of its own. $K^r$ is one number per pixel, so it moves inside the
# sum over $o$, and the sum over $o$ of $g_o (W_r x^r)_o = \sum_{o,c} g_o W_{r,oc}\, x^r_c$ can be taken
# first over $o$:
#
# $$\kappa^r = \sum_c x^r_c \sum_o W_{r,oc}\,(K^r \odot g)_o
#   = \sum_c x^r_c \Big(\frac{\partial L}{\partial x^r}\Big)_c ,$$
#
# a product of two `C×N` images summed over the channels, with $\partial L/\partial x^r$ the product the
# input's gradient computes anyway. That saves one matrix product $W_r x^r$ for each of the $k^2 - 1$
# offsets off the centre: the backward pass makes $2k^2$ matrix products instead of $3k^2 - 1$ (18 instead
# of 26 for $k = 3$), the forward pass $k^2$.
#
# and, with $d^r = \lVert F - F^r \rVert^2$ and $K^r = \exp(-d^r/2\sigma^2)$,
#
# $$\begin{aligned}
#   \frac{\partial L}{\partial d^r} &= -\frac{\kappa^r}{2\sigma^2}, &
#   \frac{\partial L}{\partial \sigma} &\mathrel{+}= \sum \frac{\kappa^r d^r}{\sigma^3}, \\
#   \frac{\partial L}{\partial F} &\mathrel{+}= 2 (F - F^r) \frac{\partial L}{\partial d^r}, &
#   \frac{\partial L}{\partial F^r} &\mathrel{-}= 2 (F - F^r) \frac{\partial L}{\partial d^r},
# \end{aligned}$$
#
# and $\partial L/\partial B = \sum g$. Gradients for the shifted views $x^r$ and $F^r$ are added into the
# padded gradient buffers at the shifted place (for $x$, by the matrix product itself, accumulating in
# place), and the padding is cut off at the end. The guide's gradient of a mirrored pair is one update too:
# both offsets add $a_m E_m$ at $m$ and subtract it at $m + \delta$, with $a = 2\,\partial L/\partial d$ (for
# $-\delta$ the difference is $-E$ and the two ends swap), so their coefficients are summed first. And
# $E_m = F_m - F_{m+\delta}$ need not be formed again: the two updates are $a_m F_m$ and $a_m F_{m+\delta}$ at
# both ends, the cross terms $-a_m F_{m+\delta}$ at $m$ and $-a_m F_m$ at $m + \delta$ are one update each, and
# the diagonal ones are gathered for all pairs in one coefficient per position and multiplied by $F$ once at
# the end. Where a neighbour lies
# in the padding, $x^r = 0$, so $W_r x^r$, $\kappa^r$ and every term above vanish: the value of $K$ there
# never matters. On the thrown-away positions $g = 0$, so they contribute nothing either.
#
# The price is one more exponential per pair in the backward pass; the gain is that memory grows with $k^2$
# only by the $(k^2-1)/2$ distance maps, one number per pixel each, where unfold keeps $k^2$ copies of the
# $C$-channel input.

# %%
#| export models.pac
def _flat_padded(t: torch.Tensor, p: int) -> torch.Tensor:
    """Zero-pad ``B×C×H×W`` by ``p`` (and one more row at the bottom) and flatten the rows: ``B×C×L``.

    On this flat layout, with padded row length ``Wp = W + 2p``, the neighbour at offset ``(dy − p, dx − p)``
    of output pixel ``n = i·Wp + j`` sits at ``n + dy·Wp + dx``: every shifted image is the plain slice
    ``[:, :, s : s + H·Wp]`` with ``s = dy·Wp + dx``, a matrix that BLAS reads in place. The extra bottom row
    keeps the last slice inside the buffer.
    """
    return F.pad(t, (p, p, p, p + 1)).flatten(2)


def _mirrored_offsets(k: int, row: int) -> list[tuple[int, int, int, int, int]]:
    """The offsets after the centre tap in flat order, each with its mirror: ``(dy, dx, dy', dx', δ)``.

    On the flat layout (row length ``row``) offset ``(dy, dx)`` is the shift ``s = dy·row + dx`` and the centre
    is ``c = p·row + p``; ``δ = s − c > 0``, and the mirror ``(k−1−dy, k−1−dx)`` is the shift ``c − δ``.
    """
    p = k // 2
    centre = p * row + p
    return [(dy, dx, k - 1 - dy, k - 1 - dx, dy * row + dx - centre)
            for dy in range(k) for dx in range(k) if dy * row + dx > centre]


def _pair_kernel(guide_flat: torch.Tensor, centre: int, delta: int, N: int, scale: torch.Tensor,
                 difference: torch.Tensor, squares: torch.Tensor, distance: torch.Tensor,
                 kernel: torch.Tensor) -> int:
    """The kernels of the offsets ``+δ`` and ``−δ`` at once, from their symmetry ``K(F_ij, F_ab) = K(F_ab, F_ij)``.

    Over the flat positions ``m ∈ [c − δ, c + N)`` (``c`` the centre's shift), writes ``E = F[m] − F[m + δ]``
    into ``difference``, ``‖E‖²`` into ``distance`` (``squares`` is scratch; it may be ``difference``
    itself) and ``exp(scale ‖E‖²)`` into ``kernel``. Output position ``n`` reads offset ``+δ`` at index
    ``n + δ`` and offset ``−δ`` at index ``n`` (where ``F − F^{−δ} = −E``). Returns the length ``N + δ``.
    """
    length, low = N + delta, centre - delta
    torch.sub(guide_flat[:, :, low : low + length], guide_flat[:, :, centre : centre + length],
              out=difference[:, :, :length])
    torch.sum(torch.mul(difference[:, :, :length], difference[:, :, :length], out=squares[:, :, :length]),
              dim=1, out=distance[:, :length])
    torch.mul(distance[:, :length].unsqueeze(1), scale, out=kernel[:, :, :length]).exp_()
    return length


def _on_one_thread(like: torch.Tensor, function, *args):
    """``function(*args)`` with one intra-op thread where ``like`` is on the CPU, the thread count restored after.

    The offset loop is a few hundred operators; on a CPU each one wide enough to go parallel ends at a barrier
    where every thread waits for the slowest, and a thread that another process has displaced waits a whole
    scheduler time slice. On one thread there is no barrier (section 3 measures it).
    """
    threads = torch.get_num_threads()
    if like.device.type != "cpu" or threads == 1:
        return function(*args)
    torch.set_num_threads(1)
    try:
        return function(*args)
    finally:
        torch.set_num_threads(threads)


class PixelAdaptiveConv2dFunction(torch.autograd.Function):
    """``x' = B + Σ_r K^r ⊙ (W_r x^r)``, one offset ``r`` at a time, with a hand-written backward pass.

    Works on the flattened padded layout of ``_flat_padded``: outputs are computed for ``H × (W + 2p)``
    positions and the ``2p`` extra columns of each row (whose windows wrap around) are dropped; in the
    backward pass their upstream gradient is zero, so they contribute nothing. Mirrored offsets ``±r``
    share one kernel computation (``_pair_kernel``). Saves the padded ``x`` and ``guide``, the weights,
    ``sigma`` and the squared feature distance of each pair (one number per pixel and pair); the kernels are
    one exponential of them again in the backward pass, so memory grows with ``k²`` only by those scalar
    maps. The temporaries live in buffers allocated once per call (on the CPU a fresh large tensor costs page
    faults every time).
    Under autocast (any device) ``_apply`` calls it in float32 with autocast off (squared feature distances
    and the exponential are not safe in half precision), and the backward pass runs with autocast off too.
    First-order gradients only.
    """

    @staticmethod
    def forward(ctx, x, guide, weight, bias, sigma):
        return _on_one_thread(x, PixelAdaptiveConv2dFunction._forward, ctx, x, guide, weight, bias, sigma)

    @staticmethod
    def _forward(ctx, x, guide, weight, bias, sigma):
        B, C, H, W = x.shape
        O, _, k, _ = weight.shape
        D, p = guide.shape[1], k // 2
        Wp, N = W + 2 * p, H * (W + 2 * p)  # padded row length; positions computed
        centre = p * Wp + p  # flat shift of the centre tap
        x_flat, guide_flat = _flat_padded(x, p), _flat_padded(guide, p)  # B×C×L, B×D×L
        weights = weight.permute(2, 3, 0, 1).contiguous()  # k×k×O×C: W_r, contiguous for BLAS
        scale = -0.5 / sigma**2
        out = x.new_zeros(B, O, N) if bias is None else bias.view(1, O, 1).expand(B, O, N).contiguous()
        # the centre tap: K = 1, a plain 1×1 convolution
        out.baddbmm_(weights[p, p].expand(B, O, C), x_flat[:, :, centre : centre + N])
        pairs = _mirrored_offsets(k, Wp)
        capacity = N + 2 * centre  # the longest pair range, N + δ_max
        difference = x.new_empty(B, D, capacity)
        distances = x.new_empty(len(pairs), B, capacity)  # ‖E‖² of each pair, kept for the backward pass
        kernel, product = x.new_empty(B, 1, capacity), x.new_empty(B, O, N)
        for (dy, dx, mirror_dy, mirror_dx, delta), distance in zip(pairs, distances):
            _pair_kernel(guide_flat, centre, delta, N, scale, difference, difference, distance, kernel)
            for ty, tx, start in ((dy, dx, delta), (mirror_dy, mirror_dx, 0)):
                shift = ty * Wp + tx
                torch.bmm(weights[ty, tx].expand(B, O, C), x_flat[:, :, shift : shift + N], out=product)  # W_r x^r
                out.addcmul_(product, kernel[:, :, start : start + N])  # += K^r ⊙ (W_r x^r)
        ctx.save_for_backward(x_flat, guide_flat, weights, sigma, distances)
        ctx.shape, ctx.has_bias = (B, C, H, W), bias is not None
        return out.view(B, O, H, Wp)[..., :W].contiguous()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        with torch.autocast(grad_out.device.type, enabled=False):
            grad_out = grad_out.to(ctx.saved_tensors[0].dtype)
            return _on_one_thread(grad_out, PixelAdaptiveConv2dFunction._backward, ctx, grad_out)

    @staticmethod
    def _backward(ctx, grad_out):
        x_flat, guide_flat, weights, sigma, distances = ctx.saved_tensors
        need_x, need_guide, need_weight, need_bias, need_sigma = ctx.needs_input_grad
        B, C, H, W = ctx.shape
        k, _, O, _ = weights.shape
        p = k // 2
        Wp, N = W + 2 * p, H * (W + 2 * p)
        centre = p * Wp + p
        g = F.pad(grad_out, (0, 2 * p)).flatten(2)  # B×O×N: ∂L/∂x', zero on the dropped columns
        scale = -0.5 / sigma**2
        grad_x_flat = torch.zeros_like(x_flat) if need_x else None
        grad_weights = x_flat.new_empty(weights.shape) if need_weight else None  # every tap writes its own
        grad_sigma = torch.zeros_like(sigma) if need_sigma else None
        need_kappa = need_guide or need_sigma
        grad_x_r = x_flat.new_empty(B, C, N)  # ∂L/∂x^r of one offset

        def taps(ty: int, tx: int, g_kernel: torch.Tensor, kappa: torch.Tensor | None = None) -> None:
            """∂L/∂W_r = Σ (K^r ⊙ g) x^rᵀ and ∂L/∂x^r = W_rᵀ (K^r ⊙ g), the latter added at the shifted place;
            with ``kappa``, also κ^r = Σ_c x^r_c (∂L/∂x^r)_c into it."""
            shift = ty * Wp + tx
            x_r = x_flat[:, :, shift : shift + N]
            if need_weight:  # summed over the batch, straight into the tap's O×C slice
                if B == 1:
                    torch.mm(g_kernel[0], x_r[0].t(), out=grad_weights[ty, tx])
                else:
                    torch.sum(torch.bmm(g_kernel, x_r.transpose(1, 2)), dim=0, out=grad_weights[ty, tx])
            if kappa is None and need_x:
                grad_x_flat[:, :, shift : shift + N].baddbmm_(weights[ty, tx].t().expand(B, C, O), g_kernel)
            elif kappa is not None:
                torch.bmm(weights[ty, tx].t().expand(B, C, O), g_kernel, out=grad_x_r)
                if need_x:
                    grad_x_flat[:, :, shift : shift + N] += grad_x_r
                torch.sum(grad_x_r.mul_(x_r), dim=1, out=kappa)

        taps(p, p, g)  # the centre tap: K = 1 and F − F^r = 0, so nothing for the guide or σ
        capacity = distances.shape[-1]
        kernel, gamma = x_flat.new_empty(B, 1, capacity), x_flat.new_empty(B, capacity)
        g_kernel, kappa = x_flat.new_empty(B, O, N), x_flat.new_empty(B, N)
        if need_guide:
            grad_guide_flat = torch.zeros_like(guide_flat)
            diagonal = x_flat.new_zeros(B, 1, guide_flat.shape[-1])  # Σ of the coefficients at each position
        for (dy, dx, mirror_dy, mirror_dx, delta), distance in zip(_mirrored_offsets(k, Wp), distances):
            length = N + delta
            torch.mul(distance[:, :length].unsqueeze(1), scale, out=kernel[:, :, :length]).exp_()  # K, again
            gamma[:, :length].zero_()
            for ty, tx, start in ((dy, dx, delta), (mirror_dy, mirror_dx, 0)):
                kernel_r = kernel[:, :, start : start + N]
                # with K^r ⊙ g; κ^r = K^r Σ_o g_o (W_r x^r)_o = Σ_c x^r_c (W_rᵀ (K^r ⊙ g))_c, from ∂L/∂x^r
                taps(ty, tx, torch.mul(g, kernel_r, out=g_kernel), kappa if need_kappa else None)
                if need_kappa:
                    if need_sigma:  # ∂L/∂σ = Σ κ^r d^r / σ³, divided at the end
                        grad_sigma += (kappa * distance[:, start : start + N]).sum()
                    gamma[:, start : start + N] += kappa
            if need_guide:
                # ∂L/∂d = −κ / 2σ²; ∂L/∂F[m] += a (F[m] − F[m + δ]) and ∂L/∂F[m + δ] −= the same, with
                # a = 2 ∂L/∂d summed over the pair: the F[m] a and F[m + δ] a terms are gathered in
                # `diagonal` (one product at the end), the cross terms are one update each
                coefficient = (gamma[:, :length] * (2.0 * scale)).unsqueeze(1)
                low = centre - delta
                diagonal[:, :, low : low + length] += coefficient
                diagonal[:, :, centre : centre + length] += coefficient
                grad_guide_flat[:, :, low : low + length].addcmul_(guide_flat[:, :, centre : centre + length],
                                                                   coefficient, value=-1.0)
                grad_guide_flat[:, :, centre : centre + length].addcmul_(guide_flat[:, :, low : low + length],
                                                                         coefficient, value=-1.0)

        def crop(flat: torch.Tensor) -> torch.Tensor:  # B×C×L → B×C×H×W, the padding cut off
            return flat.view(flat.shape[0], flat.shape[1], H + 2 * p + 1, Wp)[:, :, p : p + H, p : p + W].contiguous()

        grad_x = crop(grad_x_flat) if need_x else None
        grad_guide = crop(grad_guide_flat.addcmul_(guide_flat, diagonal)) if need_guide else None
        grad_weight = grad_weights.permute(2, 3, 0, 1).contiguous() if need_weight else None
        grad_bias = grad_out.sum((0, 2, 3)) if (need_bias and ctx.has_bias) else None
        grad_sigma = grad_sigma / sigma**3 if need_sigma else None
        return grad_x, grad_guide, grad_weight, grad_bias, grad_sigma


def _apply(function, x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
           sigma) -> torch.Tensor:
    """Validate the arguments, cast them to ``x``'s dtype and call ``function.apply`` (a PAC autograd function).

    Under autocast (mixed precision, any device) the layer computes in float32 with autocast off: squared
    feature distances and the exponential are not safe in half precision.
    """
    sigma = check_pac_inputs(x, guide, weight, bias, sigma)
    device = x.device.type
    if torch.is_autocast_enabled(device):
        with torch.autocast(device, enabled=False):
            return _apply(function, x.float(), guide.float(), weight.float(),
                          None if bias is None else bias.float(), sigma.float())
    guide, weight, sigma = guide.to(x.dtype), weight.to(x.dtype), sigma.to(x.dtype)
    bias = None if bias is None else bias.to(x.dtype)
    return function.apply(x, guide, weight, bias, sigma)


def pixel_adaptive_conv2d_offsets(
    x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, sigma
) -> torch.Tensor:
    """Pixel-adaptive convolution, ``x'_ij = Σ_ab K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B``, offset by offset.

    ``K(F_ij, F_ab) = exp(−½ ‖F_ij − F_ab‖² / σ²)``; zero padding (neighbours outside the image contribute
    nothing); stride 1, output the size of the input. Equal, in values and gradients, to
    ``pixel_adaptive_conv2d_reference``, but loops over the ``k²`` offsets with shifted views and keeps, for
    its own backward pass, one squared feature distance per pixel and pair of offsets instead of ``k²``
    copies of ``x``. The layer uses ``pixel_adaptive_conv2d`` (section 3), which computes the same with
    fewer, larger operators; this one is its second reference in the tests.

    Args:
        x: ``B×C×H×W`` input.
        guide: ``B×D×H×W`` guidance features ``F`` (any ``D``).
        weight: ``O×C×k×k`` weights (``k`` odd).
        bias: ``O`` biases, or ``None``.
        sigma: bandwidth ``σ > 0``: a number or a 0-dim tensor (differentiable).

    Returns:
        ``B×O×H×W``.

    Example:
        With ``guide = torch.zeros(B, 1, H, W)`` every ``K`` is 1 and the result is
        ``F.conv2d(x, weight, bias, padding=k // 2)``.
    """
    return _apply(PixelAdaptiveConv2dFunction, x, guide, weight, bias, sigma)


# %% [markdown]
# ### Check: the fast PAC against the unfold PAC
#
# Chapter 06 compares the two with a 5×5 kernel. Here: a 3×3 kernel (the decoder's) on an image one pixel
# high, where every offset but the centre row reads padding, and `torch.autograd.gradcheck` of the
# hand-written backward pass against finite differences, in float64 on a tiny input.

# %%
generator = torch.Generator().manual_seed(0)
flat = {"x": torch.randn(2, 3, 1, 6, dtype=torch.float64, generator=generator),
        "guide": torch.randn(2, 4, 1, 6, dtype=torch.float64, generator=generator),
        "weight": torch.randn(5, 3, 3, 3, dtype=torch.float64, generator=generator),
        "bias": torch.randn(5, dtype=torch.float64, generator=generator), "sigma": 0.8}
compare("offset-by-offset PAC on a 1-pixel-high image", pixel_adaptive_conv2d_offsets(**flat),
        pixel_adaptive_conv2d_reference(**flat),
        atol=1e-12, rtol=1e-12)
tiny = [torch.randn(shape, dtype=torch.float64, generator=generator).requires_grad_()
        for shape in [(2, 2, 4, 5), (2, 3, 4, 5), (2, 2, 3, 3), (2,)]]
tiny.append(torch.tensor(0.9, dtype=torch.float64, requires_grad=True))
check(torch.autograd.gradcheck(pixel_adaptive_conv2d_offsets, tuple(tiny)), "gradcheck of the hand-written backward pass")

# %% [markdown]
# And the matrix products of the backward pass, counted by `torch.profiler`: $2k^2$ with $\kappa$ taken from
# the input's gradient, where computing $W_r x^r$ again would make $3k^2 - 1$. On the CPU the thread count is
# the caller's again afterwards.

# %%
def backward_matrix_products(*inputs) -> int:
    """Calls of ``mm``, ``bmm`` and ``baddbmm(_)`` in the backward pass of one ``pixel_adaptive_conv2d_offsets``."""
    out = pixel_adaptive_conv2d_offsets(*inputs)
    with profile() as prof:
        out.backward(torch.ones_like(out))
    return sum(e.count for e in prof.key_averages()
               if e.key in ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::baddbmm_"))


threads_before = torch.get_num_threads()
products = backward_matrix_products(*tiny)
print(f"k = 3: {products} matrix products in the backward pass (3k² − 1 = 26 without the saving)")
check(products == 2 * 3**2, "the backward pass makes 2k² matrix products")
check(torch.get_num_threads() == threads_before, "the caller's intra-op thread count is restored")

# %% [markdown]
# ## 3 · At a convolution's cost: every product a 1×1 convolution
#
# The offset loop does a convolution's multiply-adds plus the kernels, yet it takes four to five times as
# long as `F.conv2d` at the same size on one thread (`python bench/pac.py` prints the layers beside
# `F.conv2d`, and the distance decoder with and without guidance; figures at the end of section 4). Three
# things make up the difference:
#
# - **Its matrix products are thin and go to another library.** The loop makes $3k^2$ products of an `O×C`
#   slice of the weights by a `C×N` image ($k^2$ forward, $2k^2$ backward), with $C$ and $O$ as small as 16,
#   through `torch.bmm` and `torch.mm`, that is BLAS (MKL in PyTorch's wheels). `nn.Conv2d` runs on oneDNN,
#   whose convolution kernels block taps, channels and pixels for the registers and the caches. On some
#   CPUs, AMD's for one (MKL's fastest code paths are written for Intel processors), the same multiply-adds
#   take BLAS about twice as long.
# - **Every offset passes over `O×N` planes several times** (the product, the kernel, the accumulation),
#   where a convolution reads its input once.
# - **Its buffers are megabytes, allocated at every call.** On the CPU a fresh buffer is fresh memory, which
#   the operating system maps in page by page when it is first written.
#
# `pixel_adaptive_conv2d`, which the layer calls, makes every matrix product a **1×1 convolution**, run by
# the oneDNN kernels of `nn.Conv2d`, and arranges the rest around them
# (`PixelAdaptiveConv2dPointwise`):
#
# 1. **Channels last.** A band of rows of $x$ is copied, zero-padded, as `rows×W_p×C`: a pixel's channels
#    are contiguous, the $k \times k$ windows of the band are one strided view, and a 1×1 convolution reads
#    the band as a matrix with one row per pixel.
# 2. **Forward: the modulated columns.** For a band of rows, the columns $K^r \odot x^r$ of all $k^2$ taps
#    ($k^2 C$ numbers per pixel, written one tap at a time) times the weights as one `O×k²C` matrix: a 1×1
#    convolution with the multiply-adds of the 3×3 one.
# 3. **Backward: the upstream gradient placed where each tap reads.** With $g = \partial L/\partial x'$, let
#    $G_r[m] = K^r[m - r]\, g[m - r]$ at every padded position $m$ ($k^2 O$ numbers per position). Then
#
#    $$\frac{\partial L}{\partial x} = \sum_r W_r^\top G_r, \qquad
#      \frac{\partial L}{\partial W_r} = \sum_m G_r[m]\, x[m]^\top$$
#
#    are one 1×1 convolution from $k^2 O$ channels to $C$ and its weight gradient, and the kernel's share of
#    section 2,
#
#    $$\kappa^r[n] = \sum_o G_{r,o}[n + r]\,(W_r x)_o[n + r],$$
#
#    needs the products $W_r x$ at every position: one more 1×1 convolution, to $k^2 O$ channels. Four
#    convolutions' multiply-adds where `nn.Conv2d` has three. On the coarse levels, where the products take
#    at most 16 MiB (`_KEEP_PRODUCTS_BYTES`), the forward pass computes the products instead of the columns,
#    sums them tap by tap with the kernels and keeps them for the backward pass: three.
# 4. **Bands of rows.** Every pass works on bands of rows whose temporaries take about 4 MiB each
#    (`_CHUNK_FLOATS`), so that they stay in the CPU's last-level cache, and the temporaries are kept from
#    call to call (`_scratch`, per thread, up to 16 MiB each) rather than allocated again.
# 5. **Threads.** The bands are shared among the caller's intra-op threads, each running its operators on
#    one thread (`_share`): a thread takes the next band when it has finished its last, so one that another
#    program keeps from its core takes fewer, and the threads wait for each other once per pass instead of
#    once per operator (section 4 says why that matters). On several threads a pass is cut into a multiple
#    of the thread count of bands of near-equal size, and a pass that is one band (a coarse level's whole
#    image) runs its few large matrix products on all the threads instead.
#
# The kernels $K$ and the guide's gradient stay on section 2's flat layout, a mirrored pair of taps sharing
# one distance map, cut into pieces that the threads share in the same way. Three details are worth
# knowing. An elementwise product of the overlapping windows by the kernels in one broadcast is slower than
# nine, one per tap, and a reduction into a strided `out=` slower than one into a contiguous buffer
# followed by a copy. The sums of $\kappa$ over a tap's $O$ channels, a last dimension as short as 16, are
# one matrix-vector product with a vector of ones (`torch.mv`), faster than `torch.sum` over so short a
# dimension. And on the CPU PyTorch sends a single-threaded 1×1 convolution of fewer than 16 images to a
# path built on its matrix product (BLAS) and every other convolution to oneDNN; a dilation of 2, which
# changes nothing for a 1×1 kernel, keeps the layer's convolutions on oneDNN whatever the thread count
# (`_pointwise`), and chapter 05's attention computes its three 1×1 projections the same way. The layer's
# output has its input's memory format, which is why `DistanceDecoder` (chapter 06) runs its ladder
# channels last.
#
# For its backward pass the layer keeps $x$ and the guide themselves, the weights, $\sigma$, the
# $(k^2-1)/2$ distance maps and, on the coarse levels, the products.

# %%
#| export models.pac
import os
import threading
from concurrent.futures import ThreadPoolExecutor

_CHUNK_FLOATS = 2**20
"""Floats in one band's largest temporary on the CPU (4 MiB of float32): a band's few temporaries stay in the
CPU's last-level cache, and its matrix products are still large enough to run at full speed."""

_KEEP_PRODUCTS_BYTES = 16 * 2**20
"""The products ``W_r x`` are kept for the backward pass when they take at most this (the coarse levels)."""

_SCRATCH_BYTES = 16 * 2**20
"""A temporary up to this size is reused from call to call (per thread, on the CPU); a larger one is not."""

_scratch_buffers = threading.local()


def _scratch(name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """An uninitialised temporary of ``shape`` (``like``'s dtype and device), reused from call to call.

    On the CPU a fresh large tensor is fresh memory, and the operating system maps it in page by page on its
    first write, every call: the buffer named ``name`` is kept per thread instead (up to ``_SCRATCH_BYTES``;
    a larger request gets a fresh tensor, and so does any other device). Never returned or saved: the next
    call overwrites it.
    """
    numel = math.prod(shape)
    if like.device.type != "cpu" or numel * like.element_size() > _SCRATCH_BYTES:
        return like.new_empty(shape)
    buffers = _scratch_buffers.__dict__.setdefault("buffers", {})
    buffer = buffers.get((name, like.dtype))
    if buffer is None or buffer.numel() < numel:
        buffer = buffers[(name, like.dtype)] = like.new_empty(numel)
    return buffer[:numel].view(shape)


_helpers: dict[str, object] = {"pool": None, "pid": None, "size": 0}
_helpers_lock = threading.Lock()


def _share(work, items, threads: int) -> list:
    """``[work(item) for item in items]``, computed by this thread and ``threads − 1`` helper threads.

    Each thread takes the next item when it has finished its last one, so a thread that another process
    keeps from its core simply takes fewer items; the threads wait for each other once, at the end, where an
    intra-op parallel operator waits at every operator (section 4). Every thread runs with one intra-op
    thread and gradients off (the caller is a ``torch.autograd.Function``, whose passes run without them),
    except a lone item, which this thread computes with ``threads`` intra-op threads: it is a coarse level's
    whole image, a few large matrix products that would otherwise keep the other cores idle.
    """
    items = list(items)
    if len(items) == 1 and threads > 1:  # one item (a coarse level): its operators use the caller's threads
        torch.set_num_threads(threads)
        try:
            return [work(items[0])]
        finally:
            torch.set_num_threads(1)
    threads = min(threads, len(items))
    if threads <= 1:
        return [work(item) for item in items]
    with _helpers_lock:
        if _helpers["pool"] is None or _helpers["pid"] != os.getpid() or _helpers["size"] < threads - 1:
            if _helpers["pool"] is not None and _helpers["pid"] == os.getpid():
                _helpers["pool"].shutdown(wait=False)  # too small: replaced
            _helpers.update(pool=ThreadPoolExecutor(threads - 1, thread_name_prefix="syndist-pac"),
                            pid=os.getpid(), size=threads - 1)  # a fork's child has no threads: a new pool
    order, lock, results = iter(range(len(items))), threading.Lock(), [None] * len(items)

    def take_items() -> None:
        torch.set_num_threads(1)  # a helper keeps the count of its first call; this is that call's
        with torch.no_grad():
            while True:
                with lock:
                    index = next(order, None)
                if index is None:
                    return
                results[index] = work(items[index])

    started = [_helpers["pool"].submit(take_items) for _ in range(threads - 1)]
    take_items()
    for helper in started:
        helper.result()  # re-raises a helper's exception here
    return results


def _pointwise(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """The 1×1 convolution ``weight · x`` of a channels-last image: ``B×K×h×w`` by ``O×K`` → ``B×O×h×w``.

    On the CPU PyTorch sends a single-threaded 1×1 convolution of fewer than 16 images to a path built on
    its matrix product (BLAS), and every other convolution to oneDNN, whose kernels ``nn.Conv2d`` uses: a
    dilation of 2, which changes nothing for a 1×1 kernel, puts it on the oneDNN path whatever the thread
    count.
    """
    dilation = 2 if x.device.type == "cpu" else 1
    return F.conv2d(x, weight[:, :, None, None], bias, dilation=dilation)


def _pointwise_weight_grad(x: torch.Tensor, grad: torch.Tensor, out_channels: int) -> torch.Tensor:
    """``Σ_positions grad xᵀ``, the weight gradient of ``_pointwise``: ``O×K``."""
    dilation = 2 if x.device.type == "cpu" else 1
    return torch.nn.grad.conv2d_weight(x, (out_channels, x.shape[1], 1, 1), grad, dilation=dilation)[:, :, 0, 0]


def _as_image(t: torch.Tensor, rows: int, width: int) -> torch.Tensor:
    """``B×(rows·width)×…`` (or ``B×rows×width×…``), positions then channels, as a channels-last image."""
    return t.reshape(t.shape[0], rows, width, -1).permute(0, 3, 1, 2)


def _padded_band(x_last: torch.Tensor, b0: int, b1: int, top: int, rows: int, p: int, name: str) -> torch.Tensor:
    """Rows ``top … top + rows − 1`` of ``x_last`` (``B×H×W×C``), zero-padded by ``p`` columns on each side
    and zero where a row is outside the image: a ``(b1 − b0)×rows×(W + 2p)×C`` temporary (``_scratch``).

    A band's padded copy instead of a padded copy of the whole image: it stays in the cache, and the large
    buffer is not allocated at every call.
    """
    _, H, W, C = x_last.shape
    band = _scratch(name, (b1 - b0, rows, W + 2 * p, C), x_last)
    lo, hi = max(top, 0), min(top + rows, H)  # the rows inside the image
    band[:, : lo - top].zero_()
    band[:, hi - top :].zero_()
    band[:, lo - top : hi - top, :p].zero_()
    band[:, lo - top : hi - top, p + W :].zero_()
    band[:, lo - top : hi - top, p : p + W] = x_last[b0:b1, lo:hi]
    return band


def _row_chunks(B: int, H: int, row_floats: int, budget: int, threads: int = 1) -> list[tuple[int, int, int, int]]:
    """``(b0, b1, i0, rows)``: images ``b0:b1``, rows ``i0:i0 + rows``, about ``budget`` floats each.

    Whole images are grouped while they fit; a larger image is cut into bands of rows. On several
    ``threads`` a pass of more than one chunk is cut into a multiple of ``threads`` chunks of near-equal
    size instead (at most one image or row each), so that no thread is left alone with the last, larger
    chunk; on one thread the cut is the first one, so one thread's results do not depend on this rule.
    """
    if H * row_floats <= budget:
        per = max(1, budget // (H * row_floats))
        chunks = [(b, min(b + per, B), 0, H) for b in range(0, B, per)]
        if threads <= 1 or len(chunks) == 1:
            return chunks
        n = min(B, -(-len(chunks) // threads) * threads)
        cuts = [round(i * B / n) for i in range(n + 1)]
        return [(cuts[i], cuts[i + 1], 0, H) for i in range(n)]
    rows = max(1, budget // row_floats)
    if threads <= 1:
        return [(b, b + 1, i, min(rows, H - i)) for b in range(B) for i in range(0, H, rows)]
    bands = -(-H // rows)  # bands per image, then more until the pass's count is a multiple of threads
    while (B * bands) % threads and bands < H:
        bands += 1
    cuts = [round(i * H / bands) for i in range(bands + 1)]
    return [(b, b + 1, cuts[i], cuts[i + 1] - cuts[i]) for b in range(B) for i in range(bands)]


def _taps(k: int, row: int) -> dict[tuple[int, int], tuple[int, int]]:
    """Every tap but the centre, ``(dy, dx) → (pair, start)``: its kernel at flat output position ``n`` is
    entry ``start + n`` of its mirrored pair's map (``_pair_distances``)."""
    taps = {}
    for i, (dy, dx, mirror_dy, mirror_dx, delta) in enumerate(_mirrored_offsets(k, row)):
        taps[(dy, dx)], taps[(mirror_dy, mirror_dx)] = (i, delta), (i, 0)
    return taps


def _flat_padded_scratch(guide: torch.Tensor, p: int) -> torch.Tensor:
    """``_flat_padded(guide, p)`` written into a temporary (``_scratch``) instead of a fresh buffer."""
    B, D, H, W = guide.shape
    padded = _scratch("flat guide", (B, D, H + 2 * p + 1, W + 2 * p), guide)
    padded[:, :, :p].zero_()
    padded[:, :, p + H :].zero_()
    padded[:, :, p : p + H, :p].zero_()
    padded[:, :, p : p + H, p + W :].zero_()
    padded[:, :, p : p + H, p : p + W] = guide
    return padded.view(B, D, -1)


def _tap_kernels(kernels: torch.Tensor, out: torch.Tensor, k: int, row: int) -> torch.Tensor:
    """Every tap's kernel into ``out[..., dy, dx]`` (``B×rows×cols×k×k``, output pixel ``(i, j)`` at flat
    position ``i·row + j``, ``cols ≤ row``) from the pair maps ``kernels`` (``P×B×(N + 2c)``); the centre
    tap's is 1."""
    B, rows, cols = out.shape[:3]
    capacity = kernels.shape[-1]
    for (dy, dx), (i, start) in _taps(k, row).items():
        out[..., dy, dx] = kernels[i].as_strided((B, rows, cols), (capacity, row, 1),
                                                 kernels[i].storage_offset() + start)
    out[..., k // 2, k // 2] = 1.0
    return out


def _pair_distances(guide_flat: torch.Tensor, k: int, row: int, N: int, threads: int) -> torch.Tensor:
    """``‖F[m] − F[m + δ]‖²`` of each mirrored pair of offsets (``_pair_kernel``), ``P×B×(N + 2c)``, 0 beyond
    each pair's ``N + δ`` positions; ``guide_flat`` is the ``B×D×L`` flat padded guide (``_flat_padded``)."""
    B, D, _ = guide_flat.shape
    centre = (k // 2) * row + k // 2
    pairs = _mirrored_offsets(k, row)
    distances = guide_flat.new_zeros(len(pairs), B, N + 2 * centre)
    span = max(1, _CHUNK_FLOATS // (B * D))
    pieces = [(i, a, min(a + span, N + pair[4])) for i, pair in enumerate(pairs) for a in range(0, N + pair[4], span)]

    def piece(where: tuple[int, int, int]) -> None:
        i, a, b = where
        low = centre - pairs[i][4]
        difference = torch.sub(guide_flat[:, :, low + a : low + b], guide_flat[:, :, centre + a : centre + b],
                               out=_scratch("difference", (B, D, b - a), guide_flat))
        torch.sum(difference.square_(), 1, out=distances[i, :, a:b])

    _share(piece, pieces, threads)
    return distances


class PixelAdaptiveConv2dPointwise(torch.autograd.Function):
    """``x' = B + Σ_r K^r ⊙ (W_r x^r)`` with every matrix product a 1×1 convolution, channels last.

    Forward: the modulated columns ``K^r ⊙ x^r`` of a band of rows (``k²·C`` numbers per pixel, one tap at
    a time) and one 1×1 convolution by the ``O×k²C`` weights; on coarse levels, where they are small, the
    products ``W_r x`` of every position instead (one 1×1 convolution to ``k²·O`` channels), summed tap by
    tap with the kernels and kept for the backward pass. Backward, on bands of padded positions ``m``: the
    upstream gradient placed where each tap reads, ``G_r[m] = K^r[m − r] g[m − r]`` (``k²·O`` numbers per
    position), from which ``∂L/∂x = Σ_r W_rᵀ G_r`` and ``∂L/∂W`` are one 1×1 convolution and its weight
    gradient, and ``κ^r = Σ_o G_r · (W_r x)`` the guide's and σ's share, with the products recomputed by one
    more 1×1 convolution unless they were kept. The guide's gradient follows from ``κ`` on the flat layout of
    ``_pair_distances``, as in ``PixelAdaptiveConv2dFunction``. Bands of ``_CHUNK_FLOATS`` are shared among
    the caller's intra-op threads (``_share``); temporaries, a band's padded copy of ``x`` among them, are
    reused (``_scratch``). Saves ``x``, the guide, the weights, ``σ``, the pair distances and, when kept,
    the products. First-order gradients only; autocast is handled by ``pixel_adaptive_conv2d``.
    """

    @staticmethod
    def forward(ctx, x, guide, weight, bias, sigma):
        threads = _one_thread_each(x)
        try:
            return PixelAdaptiveConv2dPointwise._forward(ctx, x, guide, weight, bias, sigma, threads)
        finally:
            if x.device.type == "cpu":
                torch.set_num_threads(threads)

    @staticmethod
    def _forward(ctx, x, guide, weight, bias, sigma, threads):
        B, C, H, W = x.shape
        O, _, k, _ = weight.shape
        p, kk = k // 2, k * k
        Wp = W + 2 * p
        N = H * Wp  # flat output positions, row length Wp (the last 2p of each row are dropped)
        budget = max(_CHUNK_FLOATS, 8 * weight.numel()) if x.device.type == "cpu" else 2**62
        x_last = x.permute(0, 2, 3, 1)  # B×H×W×C: a view when x is channels last
        guide_flat = _flat_padded_scratch(guide, p)  # B×D×L
        distances = _pair_distances(guide_flat, k, Wp, N, threads)
        kernels = torch.mul(distances, -0.5 / sigma**2).exp_()
        K = _tap_kernels(kernels, _scratch("kernels", (B, H, W, k, k), x), k, Wp)  # each pixel's k×k kernel
        out = x.new_empty(B, H, W, O)
        keep = (ctx.needs_input_grad[1] or ctx.needs_input_grad[4]) and \
            B * (H + 2 * p) * Wp * kk * O * x.element_size() <= _KEEP_PRODUCTS_BYTES
        products = None
        if keep:  # coarse levels: the products W_r x of every position, taps in reverse order (as in backward)
            products = x.new_zeros(B, H + 2 * p, Wp, k, k, O)
            weight_reversed = weight.flip(2, 3).permute(2, 3, 0, 1).reshape(kk * O, C).contiguous()

            def multiply(chunk):
                b0, b1, i0, rows = chunk
                x_band = _as_image(_padded_band(x_last, b0, b1, i0, rows, p, "x band"), rows, Wp)
                y = _pointwise(x_band, weight_reversed)
                products[b0:b1, p + i0 : p + i0 + rows] = y.permute(0, 2, 3, 1).view(b1 - b0, rows, Wp, k, k, O)

            def modulate(chunk):
                b0, b1, i0, rows = chunk
                band = out[b0:b1, i0 : i0 + rows]
                band.copy_(products[b0:b1, i0 + p : i0 + p + rows, p : p + W, p, p])  # the centre: K = 1
                for ty in range(k):
                    for tx in range(k):
                        if (ty, tx) != (p, p):
                            tap = products[b0:b1, i0 + ty : i0 + ty + rows, tx : tx + W, k - 1 - ty, k - 1 - tx]
                            band.addcmul_(tap, K[b0:b1, i0 : i0 + rows, :, ty, tx, None])
                if bias is not None:
                    band.add_(bias)

            _share(multiply, _row_chunks(B, H, Wp * kk * O, budget, threads), threads)
            _share(modulate, _row_chunks(B, H, W * kk * O, budget, threads), threads)
        else:  # the modulated columns of a band of rows and one 1×1 convolution
            weight_columns = weight.permute(0, 2, 3, 1).reshape(O, kk * C).contiguous()  # o × (dy, dx, c)

            def columns(chunk):
                b0, b1, i0, rows = chunk
                shape = (b1 - b0, rows, W, k, k, C)
                x_band = _padded_band(x_last, b0, b1, i0 - p, rows + 2 * p, p, "x band")
                sb, sh, sw, sc = x_band.stride()
                windows = x_band.as_strided(shape, (sb, sh, sw, sh, sw, sc), x_band.storage_offset())
                cols = _scratch("columns", shape, x)
                for ty in range(k):  # one tap at a time: one broadcast over the overlapping windows is slower
                    for tx in range(k):
                        torch.mul(windows[:, :, :, ty, tx], K[b0:b1, i0 : i0 + rows, :, ty, tx, None],
                                  out=cols[:, :, :, ty, tx])
                y = _pointwise(_as_image(cols, rows, W), weight_columns, bias)
                out[b0:b1, i0 : i0 + rows] = y.permute(0, 2, 3, 1)

            _share(columns, _row_chunks(B, H, W * kk * C, budget, threads), threads)
        ctx.save_for_backward(x, guide, weight, sigma, distances, products)
        ctx.has_bias = bias is not None
        out = out.permute(0, 3, 1, 2)  # B×O×H×W, channels last
        return out if _is_channels_last(x) else out.contiguous()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        with torch.autocast(grad_out.device.type, enabled=False):
            grad_out = grad_out.to(ctx.saved_tensors[0].dtype)
            threads = _one_thread_each(grad_out)
            try:
                return PixelAdaptiveConv2dPointwise._backward(ctx, grad_out, threads)
            finally:
                if grad_out.device.type == "cpu":
                    torch.set_num_threads(threads)

    @staticmethod
    def _backward(ctx, grad_out, threads):
        x, guide, weight, sigma, distances, products = ctx.saved_tensors
        need_x, need_guide, need_weight, need_bias, need_sigma = ctx.needs_input_grad
        need_kappa = need_guide or need_sigma
        B, _, H, W = grad_out.shape
        O, C, k, _ = weight.shape
        p, kk = k // 2, k * k
        Wp = W + 2 * p
        N, reach = H * Wp, 2 * p * Wp + 2 * p
        margin = 2 * p + 1  # rows of zeros before and after the output rows, so that every tap reads inside
        front, extended = margin * Wp, (H + 2 * margin) * Wp
        budget = max(_CHUNK_FLOATS, 8 * weight.numel()) if grad_out.device.type == "cpu" else 2**62
        scale = -0.5 / sigma**2
        g = _scratch("upstream", (B, H + 2 * margin, Wp, O), grad_out)  # ∂L/∂x', flat, zero around
        g[:, :margin].zero_()
        g[:, margin + H :].zero_()
        g[:, margin : margin + H, W:].zero_()
        g[:, margin : margin + H, :W] = grad_out.permute(0, 2, 3, 1)
        g = g.view(B, extended, O)
        kernels = torch.mul(distances, scale, out=_scratch("pair kernels", distances.shape, distances)).exp_()
        K = _scratch("kernels", (B, H + 2 * margin, Wp, k, k), grad_out)  # each tap's K, extended positions
        K[:, :margin].zero_()
        K[:, margin + H :].zero_()
        _tap_kernels(kernels, K[:, margin : margin + H], k, Wp)
        K = K.view(B, extended, kk)
        kappa = _scratch("kappa", (B, extended, kk), grad_out).zero_() if need_kappa else None
        weight_reversed = weight.flip(2, 3).permute(2, 3, 0, 1).reshape(kk * O, C).contiguous()  # (r', o) × c
        weight_reversed_t = weight_reversed.t().contiguous()
        ones = grad_out.new_ones(O)  # sums over the O channels of each tap as one matrix-vector product
        grad_x = x.new_empty(B, H, W, C) if need_x else None
        x_last = x.permute(0, 2, 3, 1)

        def reversed_taps(t: torch.Tensor, b0: int, b1: int, first: int, M: int) -> torch.Tensor:
            """``t`` (``B×extended×k²``, taps in order) at the position each of M positions' taps read, taps in
            reverse order: ``[b, m, ty, tx] = t[b0 + b, first + m + ty·Wp + tx, (k−1−ty)·k + k−1−tx]``."""
            return t.as_strided((b1 - b0, M, k, k), (extended * kk, kk, Wp * kk - k, kk - 1),
                                t.storage_offset() + (b0 * extended + first) * kk + kk - 1)

        def band(chunk):  # padded rows p + i0 … p + i0 + rows − 1 of images b0:b1
            b0, b1, i0, rows = chunk
            nb, m0, M = b1 - b0, (i0 + p) * Wp, rows * Wp
            first = front + m0 - reach  # the extended output position that position m0's last tap reads
            G = _scratch("placed upstream", (nb, M, k, k, O), grad_out)  # taps in reverse order
            for ty in range(k):  # one tap at a time: faster than one broadcast over overlapping views
                for tx in range(k):
                    n0, tap = first + ty * Wp + tx, (k - 1 - ty) * k + k - 1 - tx
                    torch.mul(g[b0:b1, n0 : n0 + M], K[b0:b1, n0 : n0 + M, tap, None], out=G[:, :, ty, tx])
            G_image = _as_image(G, rows, Wp)
            x_image = _as_image(_padded_band(x_last, b0, b1, i0, rows, p, "x band"), rows, Wp)
            if need_kappa:
                if products is None:
                    kept = _pointwise(x_image, weight_reversed).permute(0, 2, 3, 1).reshape(nb, M, k, k, O)
                    kept.mul_(G)
                else:
                    kept = torch.mul(products[b0:b1, p + i0 : p + i0 + rows].reshape(nb, M, k, k, O), G,
                                     out=_scratch("product", (nb, M, k, k, O), grad_out))
                sums = _scratch("kappa band", (nb, M, k, k), grad_out)  # Σ_o over O numbers per tap: a matrix
                torch.mv(kept.view(-1, O), ones, out=sums.view(-1))  # times a vector, faster than torch.sum
                reversed_taps(kappa, b0, b1, first, M).copy_(sums)  # out= strided would make it slow
            if need_x:
                band_grad = _pointwise(G_image, weight_reversed_t).permute(0, 2, 3, 1)  # nb×rows×Wp×C
                grad_x[b0:b1, i0 : i0 + rows] = band_grad[:, :, p : p + W]
            return _pointwise_weight_grad(x_image, G_image, kk * O) if need_weight else None

        partial = _share(band, _row_chunks(B, H, Wp * kk * O, budget, threads), threads)
        grad_guide = grad_sigma = None
        if need_kappa:
            gamma = _scratch("gamma", distances.shape, distances).zero_()  # Σ κ of a pair's two taps, per position
            for (ty, tx), (i, start) in _taps(k, Wp).items():
                gamma[i, :, start : start + N] += kappa[:, front : front + N, ty * k + tx]
            if need_sigma:  # ∂L/∂σ = Σ κ^r d^r / σ³
                grad_sigma = ((gamma * distances).sum() / sigma**3).reshape(sigma.shape)
            if need_guide:
                guide_flat = _flat_padded_scratch(guide, p)
                grad_guide = _guide_gradient(guide_flat, gamma.mul_(2.0 * scale), k, Wp, N, threads)
                grad_guide = grad_guide.view(B, -1, H + 2 * p + 1, Wp)[:, :, p : p + H, p : p + W]
        grad_weight = None
        if need_weight:
            total = partial[0]
            for more in partial[1:]:
                total = total + more
            grad_weight = total.view(k, k, O, C).permute(2, 3, 0, 1).flip(2, 3)
        grad_bias = grad_out.sum((0, 2, 3)) if (need_bias and ctx.has_bias) else None
        grad_x = grad_x.permute(0, 3, 1, 2) if need_x else None
        return grad_x, grad_guide, grad_weight, grad_bias, grad_sigma


def _guide_gradient(guide_flat: torch.Tensor, coefficients: torch.Tensor, k: int, row: int, N: int,
                    threads: int) -> torch.Tensor:
    """``∂L/∂F`` on the flat padded layout from ``a = 2 ∂L/∂d`` of each mirrored pair (``P×B×(N + 2c)``).

    Each pair adds ``a_m (F[m] − F[m + δ])`` at ``m`` and subtracts it at ``m + δ`` (section 2); the flat
    positions are cut into pieces, each computed whole by one thread, so no two threads write one place.
    """
    B, D, L = guide_flat.shape
    centre = (k // 2) * row + k // 2
    pairs = _mirrored_offsets(k, row)
    grad = guide_flat.new_empty(B, D, L)
    span = max(1, _CHUNK_FLOATS // (B * D))

    def piece(a: int) -> None:
        b = min(a + span, L)
        out = grad[:, :, a:b].zero_()
        diagonal = _scratch("diagonal", (B, 1, b - a), guide_flat).zero_()
        for i, (_, _, _, _, delta) in enumerate(pairs):
            length, low = N + delta, centre - delta
            for start, other in ((low, centre), (centre, low)):  # the two ends of each difference
                lo, hi = max(a, start), min(b, start + length)
                if lo < hi:
                    c = coefficients[i, :, lo - start : hi - start].unsqueeze(1)
                    diagonal[:, :, lo - a : hi - a] += c
                    out[:, :, lo - a : hi - a].addcmul_(guide_flat[:, :, lo - start + other : hi - start + other], c,
                                                        value=-1.0)
        out.addcmul_(guide_flat[:, :, a:b], diagonal)

    _share(piece, range(0, L, span), threads)
    return grad


def _is_channels_last(t: torch.Tensor) -> bool:
    return t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous()


def _one_thread_each(like: torch.Tensor) -> int:
    """The caller's intra-op thread count (1 off the CPU); on the CPU the count is set to 1 until restored."""
    if like.device.type != "cpu":
        return 1
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    return threads


def pixel_adaptive_conv2d(
    x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, sigma
) -> torch.Tensor:
    """Pixel-adaptive convolution, ``x'_ij = Σ_ab K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B``, fast.

    ``K(F_ij, F_ab) = exp(−½ ‖F_ij − F_ab‖² / σ²)``; zero padding (neighbours outside the image contribute
    nothing); stride 1, output the size of the input. Equal, in values and gradients, to
    ``pixel_adaptive_conv2d_reference`` and ``pixel_adaptive_conv2d_offsets``; its matrix products are 1×1
    convolutions on channels-last bands of rows (``PixelAdaptiveConv2dPointwise``), shared among the
    caller's intra-op threads. The output has ``x``'s memory format (channels last or contiguous).

    Args:
        x: ``B×C×H×W`` input (contiguous or channels last).
        guide: ``B×D×H×W`` guidance features ``F`` (any ``D``).
        weight: ``O×C×k×k`` weights (``k`` odd).
        bias: ``O`` biases, or ``None``.
        sigma: bandwidth ``σ > 0``: a number or a 0-dim tensor (differentiable).

    Returns:
        ``B×O×H×W``.

    Example:
        With ``guide = torch.zeros(B, 1, H, W)`` every ``K`` is 1 and the result is
        ``F.conv2d(x, weight, bias, padding=k // 2)``.
    """
    return _apply(PixelAdaptiveConv2dPointwise, x, guide, weight, bias, sigma)


# %% [markdown]
# ### Check: the pointwise PAC against the unfold PAC and the offset loop
#
# Values and all five gradients against both references, in float64, on three shapes (a 5×5 kernel; images
# one pixel high, where every tap but the centre row reads padding), each on whole images with one thread,
# in bands of a row or two on two threads, and with the products kept; `torch.autograd.gradcheck` of its
# backward pass; and the memory format.

# %%
generator = torch.Generator().manual_seed(1)
cases = {  # B, C, D, O, H, W, k
    "3×3 kernel, 2 images of 7×9": (2, 5, 4, 6, 7, 9, 3),
    "5×5 kernel, 2 images of 6×7": (2, 3, 2, 4, 6, 7, 5),
    "3×3 kernel, images one pixel high": (2, 3, 4, 5, 1, 6, 3),
}
settings = {  # _CHUNK_FLOATS, _KEEP_PRODUCTS_BYTES, threads
    "whole images, one thread": (2**20, 0, 1),
    "bands of a row or two, two threads": (64, 0, 2),
    "products kept, bands, two threads": (64, 2**30, 2),
}
defaults, threads_before = (_CHUNK_FLOATS, _KEEP_PRODUCTS_BYTES), torch.get_num_threads()
worst = {"unfold": 0.0, "offsets": 0.0}
try:
    for _CHUNK_FLOATS, _KEEP_PRODUCTS_BYTES, threads in settings.values():
        torch.set_num_threads(threads)
        for B, C, D, O, H, W, k in cases.values():
            tensors = {"x": torch.randn(B, C, H, W, dtype=torch.float64, generator=generator),
                       "guide": torch.randn(B, D, H, W, dtype=torch.float64, generator=generator),
                       "weight": torch.randn(O, C, k, k, dtype=torch.float64, generator=generator),
                       "bias": torch.randn(O, dtype=torch.float64, generator=generator),
                       "sigma": torch.tensor(1.3, dtype=torch.float64)}
            upstream = torch.randn(B, O, H, W, dtype=torch.float64, generator=generator)
            results = {}
            for name, function in [("pointwise", pixel_adaptive_conv2d), ("offsets", pixel_adaptive_conv2d_offsets),
                                   ("unfold", pixel_adaptive_conv2d_reference)]:
                leaves = {key: value.clone().requires_grad_() for key, value in tensors.items()}
                out = function(**leaves)
                results[name] = [out.detach(), *torch.autograd.grad(out, list(leaves.values()), upstream)]
            for other in worst:  # the output, then ∂L/∂x, ∂L/∂guide, ∂L/∂weight, ∂L/∂bias, ∂L/∂σ
                worst[other] = max([worst[other]] + [float((a - b).abs().max())
                                                     for a, b in zip(results["pointwise"], results[other])])
finally:
    _CHUNK_FLOATS, _KEEP_PRODUCTS_BYTES = defaults
    torch.set_num_threads(threads_before)
print(f"largest difference over {len(cases)} shapes × {len(settings)} settings, output and five gradients: "
      f"{worst['unfold']:.1e} to unfold, {worst['offsets']:.1e} to the offset loop")
check(max(worst.values()) < 1e-11, "the pointwise PAC equals both, in float64")
check(torch.autograd.gradcheck(pixel_adaptive_conv2d, tuple(tiny)), "gradcheck of its backward pass")
check(torch.get_num_threads() == threads_before, "the caller's intra-op thread count is restored")
x_last = tensors["x"].contiguous(memory_format=torch.channels_last)
check(pixel_adaptive_conv2d(x_last, *list(tensors.values())[1:]).is_contiguous(memory_format=torch.channels_last),
      "a channels-last input gives a channels-last output")

# %% [markdown]
# ## 4 · Fast on a quiet CPU, slow on a busy one
#
# On a quiet 2-core CPU both offset loops beat their unfold versions several times over (`bench/attention.py`
# and `bench/pac.py` print the figures). Run the same benchmarks beside another job that keeps both cores
# busy (they start one of their own: a 2-thread PyTorch matrix-product loop, stopped at the end) and, with
# PyTorch's default of one thread per core, the attention loop falls *behind* unfold, while unfold loses
# only its share of the CPU.
#
# The profiler says why. Loaded, the time of each operator of the loop no longer depends on its size: a
# `fill_` of a zero buffer, microseconds when the CPU is quiet, takes about 8 ms, which is one scheduler
# time slice. Every operator on a tensor of more than a few thousand elements is an OpenMP parallel region;
# it ends when *both* threads have finished their halves, and when the other job holds a core, one of the
# two threads waits for the scheduler to give it back. So a step costs about one time slice per parallel
# operator, whatever the operator does. The attention loop runs some six hundred of them per training step
# (about 150 in the forward pass, 250 in the backward, plus their zero fills), unfold a few dozen, large
# ones. Memory traffic is not the cause, and a second thread does not help a loop of small steps.
#
# The remedy is **fewer, larger operators**. For attention, the tiles of chapter 05 do all 49 offsets of
# a tile at once in two batched matrix products: a few dozen operators per step, each large, and BLAS
# kernels that use the cores well. They do four times the multiply-adds of the equation and keep more for
# the backward pass than the offset loop (the figure below), but stay well ahead of unfold quiet *and*
# loaded. With a single intra-op thread there is no one to wait for, and the offset loop, with the fewest
# multiply-adds, is the faster of the two; so `LocalSelfAttention(implementation="auto")`, the default,
# runs the offset loop on a CPU with one intra-op thread (and no autocast) and the tiles everywhere else
# (`"tiles"` or `"offsets"` force one). A third route, `torch.compile`, can fuse the loop into one kernel,
# but needs a C++ compiler on the CPU and a long first call, which a course should not demand.
#
# The PAC's offset loop has the same weakness: with $k = 3$ it runs about two hundred operators per step,
# and beside a busy job, with two threads, it fell to about the unfold version's speed. Two ways to fewer,
# larger operators did not pay at first. Batching its offsets a row at a time, with strided views and one
# matrix product per row: `einsum` and the strided views brought their own copies, and the operator count
# fell by only a quarter while the work per step doubled. Tiles of rows, each unfolded (`F.unfold`) and
# multiplied by all the weights at once with `torch.matmul`, with `F.fold` for the input's gradient and
# $\kappa$ from it as above: gradients equal to float rounding, but on one thread about 1.8× slower than
# the loop, because unfold, fold and the element-wise work over $C k^2$ channels, in the default memory
# format, cost what the saved operators had, and the products stayed on BLAS. Section 3's layer is that
# idea done differently: channels last, the taps written one at a time into a band's columns, the products
# as oneDNN convolutions, and $\kappa$ from the products $W_r x$ rather than from the input's gradient.
#
# Against the barrier the offset loop simply runs its forward and backward passes with **one intra-op
# thread** on the CPU (`_on_one_thread`, which puts the thread count back afterwards; on a GPU nothing
# changes): it loses the second core's share of its multiply-adds and no longer waits a time slice at each
# of its operators. Section 3's layer keeps the second core: its bands are shared among threads that each
# run one intra-op thread (`_share`), so a pass waits once, at its end, for the last band of the slowest
# thread, and a thread that another job keeps from its core takes fewer bands.
#
# One run of `python bench/pac.py --load both` on a 2-core AMD EPYC CPU (torch 2.13; the layer at batch 4,
# 64 → 64 channels, 64×128, $k = 3$, channels-last, forward + backward) gave, against `F.conv2d` on one
# thread, 5.0× for the offset loop and 2.2× for the pointwise layer (5.3× and 2.6× beside the competing
# job), and on two threads 9.9× and 3.2× (3.0× and 1.3×); unfold took 11–22× throughout. SynDistNet-R18's
# distance decoder at 512×256 with guidance took 1.9× the plain one on one thread and 2.5× on two (1.7×
# and 2.8× beside the competing job). Peak allocations in one step: unfold 337 MiB, the offset loop
# 72 MiB, the pointwise layer 24 MiB (not counting its temporaries kept from call to call). A CPU with many
# idle cores would also run unfold's few large operators on all of them, and the ratios shrink there.
#
# **Level by level.** `python bench/pac.py --levels` times the decoder's five PAC layers alone, each at its
# own shapes against its 3×3 convolution, and on one thread reads from `torch.profiler` the time each
# spends inside its own 1×1 convolutions. One run on the CPU above (`--threads 1 --load quiet`, forward +
# backward):
#
# | level | channels, size | PAC ÷ conv | its 1×1 convolutions ÷ conv | the rest ÷ conv |
# | --- | --- | --- | --- | --- |
# | 0 | 16 → 16, 512×256 | 5.8× | 1.9× | 3.8× |
# | 1 | 96 → 32, 256×128 | 2.2× | 1.4× | 0.8× |
# | 2 | 128 → 64, 128×64 | 1.9× | 1.3× | 0.7× |
# | 3 | 256 → 128, 64×32 | 1.6× | 1.1× | 0.5× |
# | 4 | 512 → 256, 32×16 | 1.5× | 0.9× | 0.6× |
# | all five | | 2.4× | 1.3× | 1.1× |
#
# The matrix products are the smaller part of what separates the layer from a convolution: over the five
# levels they cost 1.3× the convolutions (a fourth 1×1 convolution on the fine levels, for the products
# behind $\kappa$, and thin ones at level 0), and on the coarse levels, where the products are kept, about
# what `nn.Conv2d`'s three passes cost. The rest is the larger part: the kernels, the guide's gradient and,
# above all, the element-wise passes over $k^2$ numbers per pixel (the columns, the placed gradient, the
# products times it). Together they cost about as much again as the convolutions, and at level 0 four
# times a convolution, where with 16 channels each of those operators works on rows of only 16 contiguous
# numbers. A kernel fused with the matrix products would never write them to memory; that is what
# oneDNN's convolution does for `nn.Conv2d`, and what a compiler's or a GPU's kernel would do for the PAC.
#
# On two threads the layer gains less than `nn.Conv2d` does. One reason is that its threads are Python
# threads: a band issues a few dozen PyTorch calls of a fraction of a millisecond each, and every call
# takes Python's interpreter lock to parse its arguments, build its views and return, so the two threads'
# calls need not overlap. `python bench/threads.py` times one band's tap products alone, on two threads at
# once and in two processes at once (each process has a lock of its own); on the machine above the two
# threads took from 1.0× to 2.4× the time alone from run to run, the two processes 1.0× to 1.4×. Fewer,
# longer calls per band, or bands driven from compiled code, would let the second core count for more.
#
# The cell below counts the operators of one forward and backward pass of each version with
# `torch.profiler` (the count does not depend on the machine), and the figure puts them beside the memory
# each saves for the backward pass.

# %%
def operator_count(forward, *inputs) -> int:
    """ATen operator calls of one forward + backward pass (views and metadata included)."""
    with profile() as prof:
        out = forward(*inputs)
        out.backward(torch.ones_like(out))
    return sum(event.count for event in prof.key_averages() if event.key.startswith("aten::"))


counts = {"unfold": operator_count(bench_layer.forward_unfold, bench_x),
          "tiles (chapter 05)": operator_count(tiles_forward, bench_x),
          "offsets": operator_count(offsets_forward, bench_x)}
for name, count in counts.items():
    print(f"attention, {name:<18s} {count:5d} operator calls per forward + backward")
check(counts["tiles (chapter 05)"] * 4 < counts["offsets"], "the tiles make over four times fewer operator calls")

fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
names = list(counts)
colours = ["tab:grey", "tab:blue", "tab:orange"]
axes[0].barh(names, [counts[n] for n in names], color=colours)
axes[0].set_xlabel("ATen operator calls, one forward + backward")
axes[1].barh(names, [saved[n] / 2**20 for n in names], color=colours)
axes[1].set_xlabel("MB saved for the backward pass")
for ax in axes:
    ax.invert_yaxis()
fig.suptitle("Local self-attention, 1×64×24×24, k = 7, 8 heads: operators (time under load) and memory")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Summary
#
# - Attention offset by offset copies nothing and keeps only $q$, $k$, $v$, $r$ and the weights for a
#   hand-written backward pass: the least memory. The tiled attention of chapter 05 does the 49 offsets of
#   a tile in two batched matrix products: a few dozen operators instead of six hundred.
# - The PAC offset by offset works on a flattened padded layout where each shifted image is a slice that
#   BLAS reads in place, shares the kernel of mirrored offsets, keeps one squared feature distance per pixel
#   and pair of offsets for its own backward pass instead of $k^2$ copies of the input, and takes $\kappa^r$
#   from the input's gradient instead of a matrix product of its own. On the CPU it runs on one intra-op
#   thread, which keeps it ahead of unfold when other work shares the cores.
# - The PAC the layer uses makes every matrix product a 1×1 convolution on channels-last bands of rows:
#   the modulated columns of all taps times the weights forward; backward, the upstream gradient placed
#   where each tap reads, one convolution for the input's gradient, its weight gradient, and the products
#   $W_r x$ (recomputed, or kept on the coarse levels) for $\kappa$. Bands stay in the cache, their
#   temporaries are reused, and the threads share them, each on one intra-op thread. Its values and
#   gradients equal the unfold PAC's and the offset loop's. What it still costs over a convolution is
#   mostly the element-wise passes over $k^2$ numbers per pixel, not the matrix products
#   (`bench/pac.py --levels` splits the two, level by level).
# - On a CPU busy with other work each parallel operator costs about a scheduler time slice: count
#   operators, not only multiply-adds. `bench/attention.py`, `bench/pac.py` and `bench/network.py` print
#   quiet and loaded figures side by side.
# - Under mixed precision (autocast) the hand-written layers compute in float32; the tiled attention is
#   made of standard operators, which autocast handles itself.
#
# ## References
#
# - P. Ramachandran et al. *Stand-Alone Self-Attention in Vision Models.* NeurIPS 2019.
# - H. Su et al. *Pixel-Adaptive Convolutional Neural Networks.* CVPR 2019.
# - A. Hassani, S. Walton, J. Li, S. Li, H. Shi. *Neighborhood Attention Transformer.* CVPR 2023 (NATTEN,
#   fused local-attention kernels).
# - T. Dao, D. Fu, S. Ermon, A. Rudra, C. Ré. *FlashAttention.* NeurIPS 2022.
# - OpenMP Architecture Review Board. *OpenMP Application Programming Interface*, the `parallel` construct
#   and its implicit barrier.
