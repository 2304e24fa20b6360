"""Pixel-adaptive convolution: against a brute-force loop over the paper's equation, against nn.Conv2d for a
constant guide, the fast layer (pointwise) and the offset loop against unfold and against each other (values
and all five gradients, in bands of rows, on several threads, with the products kept or not), gradcheck, and
the layer's contract."""

from __future__ import annotations

import math
import threading

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import syndist.models.pac as pac
from syndist.models.pac import (
    PixelAdaptiveConv2d,
    adaptive_kernel,
    pixel_adaptive_conv2d,
    pixel_adaptive_conv2d_offsets,
    pixel_adaptive_conv2d_reference,
)

FUNCTIONS = {"fast": pixel_adaptive_conv2d, "offsets": pixel_adaptive_conv2d_offsets,
             "unfold": pixel_adaptive_conv2d_reference}
FAST = ("fast", "offsets")


def brute_force(x, guide, weight, bias, sigma):
    """x'_ij = Σ_{ab ∈ N_k(ij), inside the image} exp(−‖F_ij − F_ab‖² / 2σ²) W[a−i, b−j] x_ab + B, by loops."""
    B, C, H, W = x.shape
    O, _, k, _ = weight.shape
    p = k // 2
    out = torch.zeros(B, O, H, W, dtype=x.dtype)
    for n in range(B):
        for i in range(H):
            for j in range(W):
                total = bias.clone() if bias is not None else torch.zeros(O, dtype=x.dtype)
                for a in range(i - p, i + p + 1):
                    for b in range(j - p, j + p + 1):
                        if not (0 <= a < H and 0 <= b < W):
                            continue  # zero padding: the neighbour contributes nothing
                        K = math.exp(-0.5 * float((guide[n, :, i, j] - guide[n, :, a, b]).pow(2).sum()) / sigma**2)
                        total = total + K * weight[:, :, a - i + p, b - j + p] @ x[n, :, a, b]
                out[n, :, i, j] = total
    return out


def random_inputs(batch, in_channels, guide_channels, out_channels, height, width, k, seed=0,
                  dtype=torch.float64):
    generator = torch.Generator().manual_seed(seed)
    return {
        "x": torch.randn(batch, in_channels, height, width, generator=generator, dtype=dtype),
        "guide": torch.randn(batch, guide_channels, height, width, generator=generator, dtype=dtype),
        "weight": torch.randn(out_channels, in_channels, k, k, generator=generator, dtype=dtype),
        "bias": torch.randn(out_channels, generator=generator, dtype=dtype),
        "sigma": torch.tensor(1.3, dtype=dtype),
    }


@pytest.mark.parametrize("name", FUNCTIONS)
@pytest.mark.parametrize("batch,height,width,k", [(1, 4, 5, 3), (2, 3, 7, 5), (3, 5, 4, 1), (2, 1, 1, 3)])
def test_matches_brute_force_loops(name, batch, height, width, k):
    inputs = random_inputs(batch, 3, 4, 2, height, width, k)
    expected = brute_force(**{**inputs, "sigma": 1.3})
    assert torch.allclose(FUNCTIONS[name](**inputs), expected, atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("name", FUNCTIONS)
@pytest.mark.parametrize("batch", [1, 2, 3])
@pytest.mark.parametrize("k", [1, 3, 5])
def test_constant_guide_is_conv2d(name, batch, k):
    inputs = random_inputs(batch, 5, 6, 4, 9, 11, k, seed=batch)
    inputs["guide"] = torch.full_like(inputs["guide"], -2.5)
    expected = F.conv2d(inputs["x"], inputs["weight"], inputs["bias"], padding=k // 2)
    assert torch.allclose(FUNCTIONS[name](**inputs), expected, atol=1e-12, rtol=1e-12)


def test_layer_with_constant_guide_is_nn_conv2d():
    torch.manual_seed(0)
    layer = PixelAdaptiveConv2d(6, 8, kernel_size=3, init_sigma=0.3)
    conv = nn.Conv2d(6, 8, 3, padding=1)
    with torch.no_grad():
        conv.weight.copy_(layer.weight)
        conv.bias.copy_(layer.bias)
    x = torch.randn(2, 6, 13, 10)
    assert torch.allclose(layer(x, torch.ones(2, 3, 13, 10)), conv(x), atol=1e-5, rtol=1e-5)


# more output channels than input channels, and fewer (as in the decoder's fusing layers)
@pytest.mark.parametrize("in_channels,out_channels", [(4, 6), (6, 2)])
@pytest.mark.parametrize("batch,height,width,k", [(1, 7, 9, 3), (2, 5, 6, 5), (3, 2, 3, 3), (2, 6, 1, 3)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_fast_matches_unfold_values_and_gradients(batch, height, width, k, with_bias, in_channels, out_channels):
    inputs = random_inputs(batch, in_channels, 5, out_channels, height, width, k, seed=height * width)
    if not with_bias:
        inputs["bias"] = None
    upstream = torch.randn(batch, out_channels, height, width, dtype=torch.float64)
    leaves = {key: value for key, value in inputs.items() if value is not None}
    results = {}
    for name, function in FUNCTIONS.items():
        copies = {key: value.clone().requires_grad_() for key, value in leaves.items()}
        out = function(**{**inputs, **copies})
        gradients = torch.autograd.grad(out, list(copies.values()), upstream)
        results[name] = (out, dict(zip(copies, gradients)))
    for name in FAST:
        assert torch.allclose(results[name][0], results["unfold"][0], atol=1e-12, rtol=1e-12), name
        for key in leaves:
            assert torch.allclose(results[name][1][key], results["unfold"][1][key], atol=1e-10, rtol=1e-10), (name, key)


def test_fast_pac_on_several_threads_matches_and_restores_the_thread_count():
    """On the CPU the fast PACs run their operators on one intra-op thread each; the caller's count is back
    after both passes."""
    inputs = random_inputs(2, 3, 4, 2, 5, 6, 3)
    upstream = torch.randn(2, 2, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        results = []
        for function in FUNCTIONS.values():
            copies = {key: value.clone().requires_grad_() for key, value in inputs.items()}
            out = function(**copies)
            assert torch.get_num_threads() == 2
            results.append((out, *torch.autograd.grad(out, list(copies.values()), upstream)))
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    for fast, offsets, unfold in zip(*results):
        assert torch.allclose(fast, unfold, atol=1e-10, rtol=1e-10)
        assert torch.allclose(offsets, unfold, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("requires", ["x", "guide", "weight", "sigma", "x+sigma", "weight+guide"])
def test_partial_gradients_match(requires):
    """The backward pass skips what is not needed; what it does compute must not change."""
    inputs = random_inputs(2, 3, 4, 2, 5, 6, 3)
    wanted = requires.split("+")
    results = []
    for function in FUNCTIONS.values():
        copies = {key: value.clone().requires_grad_(key in wanted) for key, value in inputs.items()}
        out = function(**copies)
        results.append(torch.autograd.grad(out.square().sum(), [copies[key] for key in wanted]))
    for fast, offsets, unfold in zip(*results):
        assert torch.allclose(fast, unfold, atol=1e-10, rtol=1e-10)
        assert torch.allclose(offsets, unfold, atol=1e-10, rtol=1e-10)


def test_float32_at_decoder_size():
    inputs = random_inputs(2, 16, 8, 16, 32, 48, 3, dtype=torch.float32)
    inputs["sigma"] = torch.tensor(3.0)
    for function in (pixel_adaptive_conv2d, pixel_adaptive_conv2d_offsets):
        assert torch.allclose(function(**inputs), pixel_adaptive_conv2d_reference(**inputs), atol=1e-4, rtol=1e-5)


def all_results(function, inputs, upstream):
    """The output and the five gradients (x, guide, weight, bias, σ) of one call."""
    copies = {key: value.clone().requires_grad_() for key, value in inputs.items()}
    out = function(**copies)
    return [out.detach(), *torch.autograd.grad(out, list(copies.values()), upstream)]


# bands of one or a few rows (a band smaller than a row is one row), whole images; the products W_r x kept
# for the backward pass or recomputed; one thread and two; x contiguous and channels last
@pytest.mark.parametrize("chunk_floats", [1, 200, 2**20])
@pytest.mark.parametrize("keep_bytes", [0, 2**30])
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("channels_last", [False, True])
def test_pointwise_in_bands_on_threads_equals_the_offset_loop(monkeypatch, chunk_floats, keep_bytes, threads,
                                                               channels_last):
    monkeypatch.setattr(pac, "_CHUNK_FLOATS", chunk_floats)
    monkeypatch.setattr(pac, "_KEEP_PRODUCTS_BYTES", keep_bytes)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        for batch, height, width, k in [(3, 6, 7, 3), (2, 5, 4, 5), (2, 1, 6, 3), (1, 4, 1, 3)]:
            inputs = random_inputs(batch, 5, 3, 4, height, width, k, seed=height + width)
            if channels_last:
                inputs["x"] = inputs["x"].contiguous(memory_format=torch.channels_last)
            upstream = torch.randn(batch, 4, height, width, dtype=torch.float64,
                                   generator=torch.Generator().manual_seed(k))
            fast = all_results(pixel_adaptive_conv2d, inputs, upstream)
            offsets = all_results(pixel_adaptive_conv2d_offsets, inputs, upstream)
            for name, a, b in zip(["out", "x", "guide", "weight", "bias", "sigma"], fast, offsets):
                assert torch.allclose(a, b, atol=1e-11, rtol=1e-11), (name, batch, height, width, k)
        assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)


def test_pointwise_gradcheck_in_bands_with_products_kept(monkeypatch):
    monkeypatch.setattr(pac, "_CHUNK_FLOATS", 30)
    monkeypatch.setattr(pac, "_KEEP_PRODUCTS_BYTES", 2**30)
    inputs = random_inputs(2, 2, 3, 3, 4, 5, 3, seed=11)
    leaves = tuple(v.requires_grad_() for v in inputs.values())
    assert torch.autograd.gradcheck(pixel_adaptive_conv2d, leaves)


def test_pointwise_output_has_the_input_memory_format():
    inputs = random_inputs(2, 3, 2, 4, 5, 6, 3)
    assert pixel_adaptive_conv2d(**inputs).is_contiguous()
    last = {**inputs, "x": inputs["x"].contiguous(memory_format=torch.channels_last)}
    out = pixel_adaptive_conv2d(**last)
    assert out.is_contiguous(memory_format=torch.channels_last) and not out.is_contiguous()
    assert torch.allclose(out, pixel_adaptive_conv2d(**inputs), atol=1e-12, rtol=0)


def test_pointwise_reused_temporaries_across_shapes_and_in_inference():
    """Temporaries kept from call to call: a large call, then smaller and other-shaped ones, must not see them."""
    for batch, channels, height, width in [(2, 6, 12, 15), (1, 3, 4, 5), (3, 6, 7, 2), (2, 6, 12, 15)]:
        inputs = random_inputs(batch, channels, 4, 5, height, width, 3, seed=channels)
        with torch.no_grad():
            got = pixel_adaptive_conv2d(**inputs)
        assert torch.allclose(got, pixel_adaptive_conv2d_reference(**inputs), atol=1e-12, rtol=1e-12)


def test_share_computes_every_item_once_on_the_threads_and_reraises():
    seen, names = [], set()

    def work(item):
        seen.append(item)
        names.add(threading.current_thread().name)
        return item * item

    assert pac._share(work, range(40), 3) == [i * i for i in range(40)]
    assert sorted(seen) == list(range(40)) and names <= {threading.current_thread().name} | {
        t.name for t in threading.enumerate() if t.name.startswith("syndist-pac")}

    def failing(item):
        if item == 5:
            raise RuntimeError("item 5")

    with pytest.raises(RuntimeError, match="^item 5$"):
        pac._share(failing, range(10), 2)


def test_share_runs_a_lone_item_on_the_callers_threads_and_restores_one():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # as a PAC pass sets it
        assert pac._share(lambda item: (item, torch.get_num_threads()), [7], 2) == [(7, 2)]
        assert torch.get_num_threads() == 1
        assert pac._share(lambda item: torch.get_num_threads(), [7], 1) == [1]
    finally:
        torch.set_num_threads(before)


def _covered(chunks):
    """Each (image, row) a chunk covers, with repetition."""
    return sorted((b, i) for b0, b1, i0, rows in chunks for b in range(b0, b1) for i in range(i0, i0 + rows))


@pytest.mark.parametrize(("B", "H", "row_floats", "budget"),
                         [(1, 37, 10, 100), (3, 8, 5, 20), (2, 5, 3, 1), (5, 4, 2, 16), (4, 4, 2, 100), (1, 3, 4, 5),
                          (3, 2, 2, 8)])
def test_row_chunks_cover_every_row_once_in_balanced_chunks_on_threads(B, H, row_floats, budget):
    everything = sorted((b, i) for b in range(B) for i in range(H))
    # one thread: the first cut, by a loop over the rows (whole images grouped while they fit the budget)
    one = pac._row_chunks(B, H, row_floats, budget)
    assert _covered(one) == everything
    if H * row_floats <= budget:
        per = budget // (H * row_floats)
        assert one == [(b, min(b + per, B), 0, H) for b in range(0, B, per)]
    else:
        assert all(b1 == b0 + 1 and rows * row_floats <= max(budget, row_floats) for b0, b1, _, rows in one)
    for threads in (2, 3, 4):  # 4 on three images: more threads than images
        chunks = pac._row_chunks(B, H, row_floats, budget, threads)
        assert _covered(chunks) == everything, threads
        if len(one) == 1:
            assert chunks == one  # a lone chunk stays one: its operators get the threads (_share)
            continue
        whole_images = H * row_floats <= budget
        finest = B if whole_images else B * H  # one image, or one row, a chunk
        assert len(chunks) >= len(one) and (len(chunks) % threads == 0 or len(chunks) == finest), (threads, chunks)
        counts = [b1 - b0 if whole_images else rows for b0, b1, _, rows in chunks]
        assert max(counts) - min(counts) <= 1, (threads, chunks)  # images, or rows, per chunk


@pytest.mark.parametrize("with_bias", [True, False])
@pytest.mark.parametrize("in_channels,out_channels", [(2, 2), (3, 1)])
def test_gradcheck(with_bias, in_channels, out_channels):
    inputs = random_inputs(2, in_channels, 3, out_channels, 4, 5, 3, seed=7)
    inputs["sigma"] = torch.tensor(0.9, dtype=torch.float64)
    if not with_bias:
        inputs["bias"] = None
    leaves = tuple(v.requires_grad_() if v is not None else None for v in inputs.values())
    assert torch.autograd.gradcheck(pixel_adaptive_conv2d, leaves)


def test_gradcheck_through_log_sigma_of_the_layer():
    torch.manual_seed(0)
    layer = PixelAdaptiveConv2d(2, 3, kernel_size=3, init_sigma=1.5).double()
    x = torch.randn(1, 2, 4, 4, dtype=torch.float64, requires_grad=True)
    guide = torch.randn(1, 2, 4, 4, dtype=torch.float64, requires_grad=True)

    def of_log_sigma(log_sigma):
        return pixel_adaptive_conv2d(x, guide, layer.weight, layer.bias, log_sigma.exp())

    assert torch.autograd.gradcheck(of_log_sigma, (layer.log_sigma.detach().clone().requires_grad_(),))


def test_narrow_kernel_cuts_across_an_edge():
    """A guide with two regions and a narrow σ: the left region's output must not depend on x on the right."""
    guide = torch.zeros(1, 2, 6, 8, dtype=torch.float64)
    guide[:, 0, :, 4:] = 10.0  # an edge between columns 3 and 4
    inputs = random_inputs(1, 3, 2, 2, 6, 8, 3)
    x_changed = inputs["x"].clone()
    x_changed[:, :, :, 4:] = torch.randn(1, 3, 6, 4, dtype=torch.float64)
    for function in FUNCTIONS.values():
        before = function(inputs["x"], guide, inputs["weight"], inputs["bias"], 0.5)
        after = function(x_changed, guide, inputs["weight"], inputs["bias"], 0.5)
        # across the edge K = exp(−½ · 100 / 0.25) = exp(−200) ≈ 1e−87: nothing crosses
        assert torch.allclose(before[..., :4], after[..., :4], rtol=0, atol=1e-12)
        assert not torch.allclose(before[..., 4:], after[..., 4:])


def test_adaptive_kernel_properties():
    generator = torch.Generator().manual_seed(3)
    guide = torch.randn(2, 4, 5, 6, generator=generator, dtype=torch.float64)
    k, p = 5, 2
    K = adaptive_kernel(guide, 0.8, kernel_size=k)
    assert K.shape == (2, k, k, 5, 6)
    assert torch.all(K[:, p, p] == 1)  # a pixel is its own neighbour at distance 0
    for i in range(5):
        for j in range(6):
            for a in range(k):
                for b in range(k):
                    ni, nj = i + a - p, j + b - p
                    if not (0 <= ni < 5 and 0 <= nj < 6):
                        assert torch.all(K[:, a, b, i, j] == 0)  # outside the image
                    else:  # symmetric: K(F_ij, F_ab) = K(F_ab, F_ij)
                        assert torch.allclose(K[:, a, b, i, j], K[:, k - 1 - a, k - 1 - b, ni, nj])
    expected = torch.exp(-0.5 * (guide[:, :, 1, 2] - guide[:, :, 2, 4]).pow(2).sum(1) / 0.8**2)
    assert torch.allclose(K[:, p + 1, p + 2, 1, 2], expected)


def test_layer_parameters_and_sigma():
    layer = PixelAdaptiveConv2d(4, 7, kernel_size=5, init_sigma=2.5)
    shapes = {name: tuple(p.shape) for name, p in layer.named_parameters()}
    assert shapes == {"weight": (7, 4, 5, 5), "bias": (7,), "log_sigma": ()}
    assert isinstance(layer.sigma, torch.Tensor) and math.isclose(layer.sigma.item(), 2.5, rel_tol=1e-6)
    with torch.no_grad():
        layer.log_sigma.fill_(-30.0)
    assert layer.sigma.item() > 0  # positive by construction
    out = layer(torch.randn(3, 4, 6, 7), torch.randn(3, 9, 6, 7))
    assert out.shape == (3, 7, 6, 7)


def test_gradient_reaches_sigma_and_is_zero_for_a_constant_guide():
    layer = PixelAdaptiveConv2d(3, 3)
    x = torch.randn(2, 3, 6, 6)
    layer(x, torch.randn(2, 4, 6, 6)).square().sum().backward()
    assert layer.log_sigma.grad is not None and layer.log_sigma.grad.abs() > 0
    layer.zero_grad()
    layer(x, torch.zeros(2, 4, 6, 6)).square().sum().backward()
    assert layer.log_sigma.grad.abs() == 0  # K ≡ 1 whatever σ


def test_errors_name_the_argument():
    layer = PixelAdaptiveConv2d(3, 4)
    with pytest.raises(ValueError, match=r"x: expected B×3×H×W, got 2×5×6×6"):
        layer(torch.randn(2, 5, 6, 6), torch.randn(2, 4, 6, 6))
    with pytest.raises(ValueError, match=r"guide: expected B×D×H×W with B=2, H=6, W=6, got 2×4×6×7"):
        layer(torch.randn(2, 3, 6, 6), torch.randn(2, 4, 6, 7))
    with pytest.raises(ValueError, match="^kernel_size: expected an odd positive integer, got 4$"):
        PixelAdaptiveConv2d(3, 4, kernel_size=4)
    with pytest.raises(ValueError, match="^init_sigma: expected a positive bandwidth, got 0.0$"):
        PixelAdaptiveConv2d(3, 4, init_sigma=0.0)
    with pytest.raises(ValueError, match="^kernel_size: expected an odd positive integer, got 0$"):
        adaptive_kernel(torch.randn(1, 2, 4, 4), 1.0, kernel_size=0)
    with pytest.raises(ValueError, match="^sigma: expected one bandwidth, got a tensor of shape 2$"):
        adaptive_kernel(torch.randn(1, 2, 4, 4), torch.ones(2))
    with pytest.raises(ValueError, match="sigma: expected > 0"):
        pixel_adaptive_conv2d(torch.randn(1, 3, 4, 4), torch.randn(1, 2, 4, 4), torch.randn(4, 3, 3, 3), None, -1.0)
    with pytest.raises(ValueError, match="weight: expected an odd kernel size"):
        pixel_adaptive_conv2d(torch.randn(1, 3, 4, 4), torch.randn(1, 2, 4, 4), torch.randn(4, 3, 2, 2), None, 1.0)


def test_fast_pac_computes_in_float32_under_autocast():
    # Under bfloat16 autocast the fast PAC casts its inputs up and computes in float32 (squared feature
    # distances and exp are not safe in half precision): it must equal the float32 unfold PAC on the same
    # bfloat16-rounded inputs, and give float32 gradients to float32 parameters.
    torch.manual_seed(0)
    layer = PixelAdaptiveConv2d(4, 6, kernel_size=3, init_sigma=1.5)
    x = torch.randn(2, 4, 7, 9).bfloat16().requires_grad_()
    guide = torch.randn(2, 3, 7, 9).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x, guide)
        out.sum().backward()
    assert out.dtype == torch.float32 and layer.weight.grad.dtype == torch.float32
    assert layer.log_sigma.grad.dtype == torch.float32 and x.grad.dtype == torch.bfloat16
    expected = pixel_adaptive_conv2d_reference(x.float(), guide.float(), layer.weight, layer.bias, layer.sigma)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", FUNCTIONS)
def test_a_python_float_sigma_keeps_float64_precision(name):
    # sigma = 1.7 given as a number must mean 1.7 in float64, not float32's 1.70000005 cast up.
    inputs = random_inputs(1, 3, 4, 2, 5, 6, 3, seed=3)
    as_number = FUNCTIONS[name](**{**inputs, "sigma": 1.7})
    as_tensor = FUNCTIONS[name](**{**inputs, "sigma": torch.tensor(1.7, dtype=torch.float64)})
    torch.testing.assert_close(as_number, as_tensor, atol=0, rtol=0)
