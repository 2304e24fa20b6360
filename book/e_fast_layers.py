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
# 3. why a loop over offsets, fast on a quiet CPU, collapses when the CPU is also busy with other work, and
#    what the package uses instead: fewer, larger operators.
#
# Both fast versions export into the modules of their chapters (`syndist.models.attention`,
# `syndist.models.pac`) and are tested against the unfold versions and against brute-force loops.

# %%
#| hide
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
from syndist.models.pac import _check_pac_inputs, pixel_adaptive_conv2d_reference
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
    Under autocast (any device) ``pixel_adaptive_conv2d`` calls it in float32 with autocast off (squared
    feature distances and the exponential are not safe in half precision), and the backward pass runs with
    autocast off too. First-order gradients only.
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


def pixel_adaptive_conv2d(
    x: torch.Tensor, guide: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, sigma
) -> torch.Tensor:
    """Pixel-adaptive convolution, ``x'_ij = Σ_ab K(F_ij, F_ab) · W[a−i, b−j] · x_ab + B``, fast.

    ``K(F_ij, F_ab) = exp(−½ ‖F_ij − F_ab‖² / σ²)``; zero padding (neighbours outside the image contribute
    nothing); stride 1, output the size of the input. Equal, in values and gradients, to
    ``pixel_adaptive_conv2d_reference``, but loops over the ``k²`` offsets with shifted views and keeps, for
    its own backward pass, one squared feature distance per pixel and pair of offsets instead of ``k²``
    copies of ``x``.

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
    sigma = _check_pac_inputs(x, guide, weight, bias, sigma)
    device = x.device.type
    if torch.is_autocast_enabled(device):  # mixed precision: this layer computes in float32, autocast off
        with torch.autocast(device, enabled=False):
            return pixel_adaptive_conv2d(x.float(), guide.float(), weight.float(),
                                         None if bias is None else bias.float(), sigma.float())
    guide, weight, sigma = guide.to(x.dtype), weight.to(x.dtype), sigma.to(x.dtype)
    bias = None if bias is None else bias.to(x.dtype)
    return PixelAdaptiveConv2dFunction.apply(x, guide, weight, bias, sigma)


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
compare("fast PAC on a 1-pixel-high image", pixel_adaptive_conv2d(**flat), pixel_adaptive_conv2d_reference(**flat),
        atol=1e-12, rtol=1e-12)
tiny = [torch.randn(shape, dtype=torch.float64, generator=generator).requires_grad_()
        for shape in [(2, 2, 4, 5), (2, 3, 4, 5), (2, 2, 3, 3), (2,)]]
tiny.append(torch.tensor(0.9, dtype=torch.float64, requires_grad=True))
check(torch.autograd.gradcheck(pixel_adaptive_conv2d, tuple(tiny)), "gradcheck of the hand-written backward pass")

# %% [markdown]
# And the matrix products of the backward pass, counted by `torch.profiler`: $2k^2$ with $\kappa$ taken from
# the input's gradient, where computing $W_r x^r$ again would make $3k^2 - 1$. On the CPU the thread count is
# the caller's again afterwards.

# %%
def backward_matrix_products(*inputs) -> int:
    """Calls of ``mm``, ``bmm`` and ``baddbmm(_)`` in the backward pass of one ``pixel_adaptive_conv2d``."""
    out = pixel_adaptive_conv2d(*inputs)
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
# ## 3 · Fast on a quiet CPU, slow on a busy one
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
# larger operators did not pay. Batching its offsets a row at a time, with strided views and one matrix
# product per row: `einsum` and the strided views brought their own copies, and the operator count fell by
# only a quarter while the work per step doubled. Tiles of rows, each unfolded (`F.unfold`) and multiplied
# by all the weights at once, with `F.fold` for the input's gradient and $\kappa$ from it as above, some
# seventy operators per step: gradients equal to float rounding, but on one thread about 1.8× slower than
# the loop (unfold, fold and the element-wise work over $C k^2$ channels cost what the saved operators had),
# and beside a busy job no faster than the loop.
#
# What did pay is to keep the loop and take away the barrier: `PixelAdaptiveConv2dFunction` runs its forward
# and backward passes with **one intra-op thread** on the CPU (`_on_one_thread`, which puts the thread
# count back afterwards; on a GPU nothing changes). The loop loses the second core's share of its
# multiply-adds and no longer waits a time slice at each of its operators. `python bench/pac.py --load both`
# (batch 4, 64 → 64 channels, 64×128, $k = 3$, forward + backward) on a 2-core x86 CPU gave, in one run,
# the fast PAC against unfold at PyTorch's default of two threads 3.4× faster quiet and 6.1× faster beside
# the competing job, and with one thread 5.6× and 4.7×; unfold's peak allocation was 4.7× the fast PAC's
# (the κ saving needs one `C×N` buffer, which takes the place of the $W_r x^r$ one).
# The choice has a limit: a CPU with many idle cores would run unfold's few large operators on all of them
# and the loop on one, so there the ratio shrinks, and a GPU or a fused kernel through a compiler is the
# better route.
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
# - On a CPU busy with other work each parallel operator costs about a scheduler time slice: count
#   operators, not only multiply-adds. `bench/attention.py`, `bench/pac.py` and `bench/network.py` print
#   quiet and loaded figures side by side.
# - Under mixed precision (autocast) the two hand-written layers compute in float32; the tiled attention is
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
