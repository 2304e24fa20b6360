"""Local self-attention: the fast layer against the unfold one and against the equation pixel by pixel,
gradients (gradcheck), image borders, odd sizes, translation equivariance, the layer's parameters."""

import pytest
import torch

from syndist.models.attention import (
    LocalSelfAttention,
    local_attention,
    local_attention_offsets,
    local_attention_unfold,
    neighbour_mask,
    relative_embeddings,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def by_the_equation(q, k, v, rel_rows, rel_cols, heads):
    """SynDistNet eq. 10 literally: for each query pixel and head h (channels h·d … (h+1)·d − 1), a softmax over
    the neighbours inside the image of q_h·(k_h,ab + concat(rel_rows[h·d/2:(h+1)·d/2, a−i],
    rel_cols[h·d/2:(h+1)·d/2, b−j])), then the weighted sum of values: each head has its own row and column
    halves of the embedding (Ramachandran et al.'s heads each compute single-headed attention)."""
    B, C, H, W = q.shape
    d, size = C // heads, rel_rows.shape[1]
    p = size // 2
    z = torch.zeros(B, C, H, W, dtype=q.dtype)
    for n in range(B):
        for i in range(H):
            for j in range(W):
                inside = [(a, b) for a in range(i - p, i + p + 1) for b in range(j - p, j + p + 1)
                          if 0 <= a < H and 0 <= b < W]
                for h in range(heads):
                    c = slice(h * d, (h + 1) * d)
                    own = slice(h * d // 2, (h + 1) * d // 2)
                    rel = [torch.cat([rel_rows[own, a - i + p], rel_cols[own, b - j + p]]) for a, b in inside]
                    logits = torch.stack([q[n, c, i, j] @ (k[n, c, a, b] + r) for (a, b), r in zip(inside, rel)])
                    w = logits.softmax(0)
                    z[n, c, i, j] = sum(wi * v[n, c, a, b] for wi, (a, b) in zip(w, inside))
    return z


def random_inputs(batch, channels, height, width, size, seed=0, dtype=torch.float64, grad=False):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(batch, channels, height, width, generator=g, dtype=dtype) for _ in range(3))
    rows, cols = (torch.randn(channels // 2, size, generator=g, dtype=dtype) for _ in range(2))
    if grad:
        for t in (q, k, v, rows, cols):
            t.requires_grad_()
    return q, k, v, rows, cols


@pytest.mark.parametrize(
    "batch, channels, heads, height, width, size",
    [(1, 4, 1, 5, 6, 3), (2, 8, 2, 4, 7, 5), (3, 8, 4, 3, 5, 7), (1, 4, 2, 2, 3, 7), (1, 4, 2, 1, 1, 3)],
)
def test_both_implementations_follow_the_equation(batch, channels, heads, height, width, size):
    q, k, v, rows, cols = random_inputs(batch, channels, height, width, size)
    expected = by_the_equation(q, k, v, rows, cols, heads)
    rel = relative_embeddings(rows, cols, heads)
    torch.testing.assert_close(local_attention_unfold(q, k, v, rel, heads), expected, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(local_attention(q, k, v, rel, heads), expected, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(local_attention_offsets(q, k, v, rel, heads), expected, atol=1e-12, rtol=1e-12)
    for tile in (1, 2, 5):  # any tile size, dividing the image or not
        torch.testing.assert_close(local_attention(q, k, v, rel, heads, tile=tile), expected, atol=1e-12, rtol=1e-12)


def test_outside_neighbours_are_not_zero_padded_keys():
    # With zero-padded keys (and no mask) a corner pixel would give weight to nine zero values out of 25;
    # the equation leaves them out. Make the difference large: all values 1, so the output must be exactly 1.
    q, k, _, rows, cols = random_inputs(1, 4, 4, 4, 5)
    v = torch.ones_like(q)
    out = local_attention(q, k, v, relative_embeddings(rows, cols, 2), 2)
    torch.testing.assert_close(out, torch.ones_like(out), atol=1e-12, rtol=0)


@pytest.mark.parametrize("fast_attention", [local_attention, local_attention_offsets], ids=["tiles", "offsets"])
@pytest.mark.parametrize("height, width, size", [(5, 9, 7), (8, 3, 5), (6, 6, 3), (11, 17, 7)])
def test_fast_matches_unfold_values_and_gradients(height, width, size, fast_attention):
    q, k, v, rows, cols = random_inputs(2, 16, height, width, size, grad=True)
    upstream = torch.randn(2, 16, height, width, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    inputs = [q, k, v, rows, cols]
    fast = fast_attention(q, k, v, relative_embeddings(rows, cols, 4), 4)
    slow = local_attention_unfold(q, k, v, relative_embeddings(rows, cols, 4), 4)
    torch.testing.assert_close(fast, slow, atol=1e-12, rtol=1e-12)
    for g_fast, g_slow in zip(torch.autograd.grad(fast, inputs, upstream), torch.autograd.grad(slow, inputs, upstream)):
        torch.testing.assert_close(g_fast, g_slow, atol=1e-11, rtol=1e-11)


def test_float32_agreement_at_a_realistic_size():
    torch.manual_seed(0)
    layer = LocalSelfAttention(32, 64, kernel_size=7, heads=8)
    x = torch.randn(2, 32, 12, 20, requires_grad=True)
    fast, slow = layer(x), layer.forward_unfold(x)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    params = [x, *layer.parameters()]
    for g_fast, g_slow in zip(torch.autograd.grad(fast.sum(), params), torch.autograd.grad(slow.sum(), params)):
        torch.testing.assert_close(g_fast, g_slow, atol=1e-5 * g_slow.abs().max().item(), rtol=1e-5)


@pytest.mark.parametrize("fast_attention", [local_attention, local_attention_offsets], ids=["tiles", "offsets"])
def test_gradcheck_fast(fast_attention):
    q, k, v, rows, cols = random_inputs(1, 4, 3, 3, 3, grad=True)
    rel = relative_embeddings(rows, cols, 2).detach().requires_grad_()
    assert torch.autograd.gradcheck(lambda *t: fast_attention(*t, 2), (q, k, v, rel))


def test_gradcheck_layer():
    torch.manual_seed(0)
    layer = LocalSelfAttention(3, 2, kernel_size=3, heads=1).double()
    names = [n for n, _ in layer.named_parameters()]
    x = torch.randn(1, 3, 3, 4, dtype=torch.float64, requires_grad=True)
    params = [p.detach().clone().requires_grad_() for p in layer.parameters()]
    call = lambda x, *ps: torch.func.functional_call(layer, dict(zip(names, ps)), (x,))
    assert torch.autograd.gradcheck(call, (x, *params))


def test_translation_equivariance_away_from_borders():
    # Relative embeddings: shifting the image shifts the output, wherever the whole window is inside.
    torch.manual_seed(0)
    layer = LocalSelfAttention(6, 8, kernel_size=5, heads=2).double()
    x = torch.randn(1, 6, 14, 15, dtype=torch.float64)
    out, shifted = layer(x), layer(torch.roll(x, shifts=(2, 3), dims=(2, 3)))
    # shifted[i, j] sees x around (i − 2, j − 3); both windows are inside (and clear of the roll's wrap-around)
    # for 4 ≤ i ≤ 11 and 5 ≤ j ≤ 12.
    torch.testing.assert_close(shifted[..., 4:12, 5:13], out[..., 2:10, 2:10], atol=1e-12, rtol=0)


def test_attention_weights_are_a_distribution_over_inside_neighbours():
    torch.manual_seed(0)
    layer = LocalSelfAttention(4, 8, kernel_size=5, heads=4)
    weights = layer.attention_weights(torch.randn(2, 4, 6, 7))
    assert weights.shape == (2, 4, 5, 5, 6, 7)
    torch.testing.assert_close(weights.sum(dim=(2, 3)), torch.ones(2, 4, 6, 7))
    outside = ~neighbour_mask(6, 7, 5).view(5, 5, 6, 7)
    assert (weights[:, :, outside] == 0).all()
    assert (weights[:, :, ~outside] > 0).all()


def test_relative_embeddings_layout():
    rows, cols = torch.arange(6.0).view(2, 3), 10 + torch.arange(6.0).view(2, 3)
    r = relative_embeddings(rows, cols, 1)  # one head: all rows, then all columns
    assert r.shape == (4, 3, 3)
    assert torch.equal(r[:, 0, 2], torch.tensor([0.0, 3.0, 12.0, 15.0]))  # row offset −1, column offset +1
    r = relative_embeddings(rows, cols, 2)  # two heads of d = 2: each its own row, then its own column
    assert torch.equal(r[:, 0, 2], torch.tensor([0.0, 12.0, 3.0, 15.0]))


def test_every_head_sees_row_and_column_offsets():
    # With 8 heads, a change of rel_rows alone must move every head's weights, and so must one of rel_cols.
    torch.manual_seed(0)
    layer = LocalSelfAttention(16, 32, kernel_size=5, heads=8).double()
    x = torch.randn(1, 16, 6, 7, dtype=torch.float64)
    before = layer.attention_weights(x)
    for table in (layer.rel_rows, layer.rel_cols):
        with torch.no_grad():
            table.add_(torch.randn_like(table))
        after = layer.attention_weights(x)
        changed = (after - before).abs().amax(dim=(0, 2, 3, 4, 5))  # per head
        assert (changed > 1e-3).all(), changed
        before = after


def test_relative_embeddings_validation():
    with pytest.raises(ValueError, match="heads: expected a divisor of the 3 embedding rows"):
        relative_embeddings(torch.zeros(3, 5), torch.zeros(3, 5), 2)
    with pytest.raises(ValueError, match=r"rel_cols: expected 2×5, got 2×3"):
        relative_embeddings(torch.zeros(2, 5), torch.zeros(2, 3), 1)


def test_layer_parameters_and_attributes():
    layer = LocalSelfAttention(32, 64, kernel_size=7, heads=8)
    shapes = {n: tuple(p.shape) for n, p in layer.named_parameters()}
    assert shapes == {"query.weight": (64, 32, 1, 1), "key.weight": (64, 32, 1, 1), "value.weight": (64, 32, 1, 1),
                      "rel_rows": (32, 7), "rel_cols": (32, 7)}
    assert layer.heads == 8 and layer.kernel_size == 7
    assert layer.query.bias is None and layer.key.bias is None and layer.value.bias is None
    assert layer(torch.randn(3, 32, 9, 10)).shape == (3, 64, 9, 10)


def test_validation():
    layer = LocalSelfAttention(8, 8, kernel_size=3, heads=2)
    with pytest.raises(ValueError, match=r"x: expected B×8×H×W, got 2×3×5×5"):
        layer(torch.randn(2, 3, 5, 5))
    with pytest.raises(ValueError, match="^kernel_size: expected an odd number, got 4$"):
        LocalSelfAttention(8, 8, kernel_size=4)
    with pytest.raises(ValueError, match="^out_channels: expected a multiple of 2·heads = 16, got 12$"):
        LocalSelfAttention(8, 12, heads=8)
    with pytest.raises(ValueError, match=r"out_channels: expected a multiple of 2·heads = 8, got 12"):
        LocalSelfAttention(8, 12, heads=4)  # d = 3: no even split into a row and a column half
    with pytest.raises(ValueError, match="heads: expected an integer > 0, got 0"):
        LocalSelfAttention(8, 8, heads=0)
    q = torch.randn(1, 8, 4, 4)
    with pytest.raises(ValueError, match=r"key: expected B×C×H×W with B=1, C=8, H=4, W=4, got 1×8×4×5"):
        local_attention(q, torch.randn(1, 8, 4, 5), q, torch.randn(8, 3, 3), 2)
    with pytest.raises(ValueError, match="^rel: expected an odd kernel size, got 4$"):
        local_attention(q, q, q, torch.randn(8, 4, 4), 2)
    with pytest.raises(ValueError, match="^heads: expected a divisor of the 8 channels, got 3$"):
        local_attention(q, q, q, torch.randn(8, 3, 3), 3)


def test_runs_under_autocast():
    # Mixed precision: the projections come out in bfloat16 while rel_rows/rel_cols stay float32.
    torch.manual_seed(0)
    layer = LocalSelfAttention(8, 8, kernel_size=3, heads=2)
    x = torch.randn(2, 8, 5, 6, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast, slow = layer(x), layer.forward_unfold(x)
    torch.testing.assert_close(fast.float(), slow.float(), atol=0.05, rtol=0.05)
    fast.float().sum().backward()
    assert x.grad.dtype == torch.float32 and layer.rel_rows.grad.dtype == torch.float32
    assert torch.isfinite(x.grad).all()


def test_offset_loop_computes_in_float32_under_autocast():
    # Under bfloat16 autocast the offset loop casts its inputs up and computes in float32, so it must equal
    # the float32 computation on the same (bfloat16-rounded) projections, and its gradients must be float32.
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 8, 5, 6).bfloat16().requires_grad_() for _ in range(3))
    rel = torch.randn(8, 3, 3, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = local_attention_offsets(q, k, v, rel, 2)
        out.sum().backward()
    assert out.dtype == torch.float32 and rel.grad.dtype == torch.float32 and q.grad.dtype == torch.bfloat16
    expected = local_attention_unfold(q.float(), k.float(), v.float(), rel, 2)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_tile_must_be_positive():
    q = torch.randn(1, 4, 3, 3)
    with pytest.raises(ValueError, match="tile: expected an integer > 0, got 0"):
        local_attention(q, q, q, torch.randn(4, 3, 3), 2, tile=0)


def test_implementations_of_the_layer_agree_and_auto_chooses_by_threads():
    torch.manual_seed(0)
    layers = {name: LocalSelfAttention(8, 16, kernel_size=5, heads=4, implementation=name).double()
              for name in ("tiles", "offsets")}
    layers["offsets"].load_state_dict(layers["tiles"].state_dict())
    x = torch.randn(2, 8, 7, 9, dtype=torch.float64, requires_grad=True)
    outputs = {name: layer(x) for name, layer in layers.items()}
    torch.testing.assert_close(outputs["tiles"], outputs["offsets"], atol=1e-12, rtol=1e-12)
    grads = {name: torch.autograd.grad(out.square().sum(), [x, *layers[name].parameters()])
             for name, out in outputs.items()}
    for a, b in zip(grads["tiles"], grads["offsets"]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    auto = LocalSelfAttention(8, 16, kernel_size=5, heads=4)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert auto.uses_offsets(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not auto.uses_offsets(x)
        torch.set_num_threads(2)
        assert not auto.uses_offsets(x)
    finally:
        torch.set_num_threads(previous)
    assert layers["offsets"].uses_offsets(x) and not layers["tiles"].uses_offsets(x)
    with pytest.raises(ValueError, match="implementation: expected 'auto', 'tiles' or 'offsets', got 'fast'"):
        LocalSelfAttention(8, 16, implementation="fast")
