"""The decoders: shapes at every level and scale, guided = unguided for a constant guide, the guide actually
guiding, and the sigmoid-to-metres map against its closed form."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from syndist.models.decoders import (
    DECODER_CHANNELS,
    DistanceDecoder,
    SemanticDecoder,
    range_from_sigmoid,
)
from syndist.models.pac import PixelAdaptiveConv2d

R18 = (64, 64, 128, 256, 512)
R50 = (64, 256, 512, 1024, 2048)


def encoder_features(channels, batch, height, width, seed=0):
    """Five maps at strides 2…32 of an H×W input, as ResNetEncoder returns them."""
    generator = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, c, height // 2 ** (l + 1), width // 2 ** (l + 1), generator=generator)
            for l, c in enumerate(channels)]


@pytest.mark.parametrize("channels", [R18, R50], ids=["R18", "R50"])
@pytest.mark.parametrize("batch", [1, 2, 3])
def test_semantic_decoder_shapes(channels, batch):
    features = encoder_features(channels, batch, 64, 96)
    out = SemanticDecoder(channels, num_classes=10)(features)
    assert out.logits.shape == (batch, 10, 64, 96)
    assert [tuple(f.shape) for f in out.features] == [
        (batch, DECODER_CHANNELS[l], 64 // 2**l, 96 // 2**l) for l in range(5)]


@pytest.mark.parametrize("num_scales", [1, 4, 5])
@pytest.mark.parametrize("guided", [True, False])
def test_distance_decoder_scales_and_range(num_scales, guided):
    features = encoder_features(R18, 1, 64, 96)
    semantic = SemanticDecoder(R18)(features)
    decoder = DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS if guided else None, num_scales=num_scales)
    outputs = decoder(features, semantic.features if guided else None)
    assert [tuple(o.shape) for o in outputs] == [(1, 1, 64 // 2**s, 96 // 2**s) for s in range(num_scales)]
    assert all(((o > 0) & (o < 1)).all() for o in outputs)


def test_distance_decoder_predicts_one_scale_by_default():
    decoder = DistanceDecoder(R18)
    assert decoder.num_scales == 1 and len(decoder.heads) == 1
    assert [tuple(o.shape) for o in decoder(encoder_features(R18, 1, 64, 96))] == [(1, 1, 64, 96)]


def test_guided_layers_are_pac_and_unguided_are_conv():
    guided = DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS)
    unguided = DistanceDecoder(R18)
    assert sum(isinstance(m, PixelAdaptiveConv2d) for m in guided.modules()) == 5
    assert not any(isinstance(m, PixelAdaptiveConv2d) for m in unguided.modules())
    assert sum(isinstance(m, nn.Conv2d) for m in unguided.modules()) == 5 + 5 + 1  # reduce, fuse, one head


def test_guided_with_a_constant_guide_equals_unguided():
    torch.manual_seed(0)
    features = encoder_features(R18, 2, 64, 64)
    guided = DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS)
    unguided = DistanceDecoder(R18)
    result = unguided.load_state_dict(guided.state_dict(), strict=False)
    assert not result.missing_keys and sorted(result.unexpected_keys) == [
        f"fuse.{l}.conv.log_sigma" for l in range(5)]
    constant = [torch.full((2, c, 64 // 2**l, 64 // 2**l), 0.3) for l, c in enumerate(DECODER_CHANNELS)]
    with torch.no_grad():
        for a, b in zip(guided(features, constant), unguided(features)):
            assert torch.allclose(a, b, atol=1e-6, rtol=1e-6)


def test_the_guide_changes_the_distance_and_gradients_reach_it():
    torch.manual_seed(0)
    features = encoder_features(R18, 1, 64, 64)
    semantic = SemanticDecoder(R18)(features)
    decoder = DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS, init_sigma=0.2)
    guides = [f.detach().requires_grad_() for f in semantic.features]
    out = decoder(features, guides)
    constant = decoder(features, [torch.zeros_like(g) for g in guides])
    assert not torch.allclose(out[0], constant[0])
    out[0].sum().backward()
    assert all(g.grad is not None and g.grad.abs().sum() > 0 for g in guides)


def test_initial_sigma_scales_with_the_guide_width():
    decoder = DistanceDecoder(R18, guidance_channels=(16, 32, 64, 128, 256), init_sigma=0.5)
    sigmas = [block.conv.sigma.item() for block in decoder.fuse]
    assert sigmas == pytest.approx([0.5 * d**0.5 for d in (16, 32, 64, 128, 256)], rel=1e-6)


def test_decoder_errors():
    features = encoder_features(R18, 2, 64, 64)
    with pytest.raises(ValueError, match="features: expected the encoder's 5 levels, got 4"):
        SemanticDecoder(R18)(features[:4])
    wrong = list(features)
    wrong[1] = torch.randn(2, 64, 15, 16)
    with pytest.raises(ValueError, match=r"features\[1\]: expected B×64×16×16 with B=2, got 2×64×15×16"):
        SemanticDecoder(R18)(wrong)
    with pytest.raises(ValueError, match="guidance: expected 5 maps for this decoder, got None"):
        DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS)(features)
    with pytest.raises(ValueError, match="guidance: expected None"):
        DistanceDecoder(R18)(features, [torch.zeros(1)] * 5)
    bad_guides = [torch.zeros(2, c, 64 // 2**l, 64 // 2**l) for l, c in enumerate(DECODER_CHANNELS)]
    bad_guides[2] = torch.zeros(2, 64, 8, 8)
    with pytest.raises(ValueError, match=r"guidance\[2\]: expected B×64×16×16 with B=2, got 2×64×8×8"):
        DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS)(features, bad_guides)
    with pytest.raises(ValueError, match="^num_scales: expected 1 to 5, got 6$"):
        DistanceDecoder(R18, num_scales=6)
    with pytest.raises(ValueError, match=r"^guidance: expected 5 maps, got 4$"):
        DistanceDecoder(R18, guidance_channels=DECODER_CHANNELS)(features, bad_guides[:4])
    with pytest.raises(ValueError, match=r"^encoder_channels: expected 5 positive channel counts, got \(64, 64\)$"):
        DistanceDecoder((64, 64))
    with pytest.raises(ValueError, match=r"^channels: expected 5 positive channel counts, got \(16, 0, 64, 128, "
                                         r"256\)$"):
        SemanticDecoder(R18, channels=(16, 0, 64, 128, 256))


def test_range_from_sigmoid_closed_forms():
    s = torch.linspace(0, 1, 11, dtype=torch.float64)
    distance = range_from_sigmoid(s, "distance", 0.1, 100.0)
    assert torch.allclose(distance, 0.1 + 99.9 * s)  # D = a σ + b
    depth = range_from_sigmoid(s, "depth", 0.1, 100.0)
    assert torch.allclose(1 / depth, 0.01 + 9.99 * s)  # 1/D = a σ + b: a disparity
    assert distance[0] == pytest.approx(0.1) and distance[-1] == pytest.approx(100.0)
    assert depth[0] == pytest.approx(100.0) and depth[-1] == pytest.approx(0.1)
    assert torch.all(distance.diff() > 0) and torch.all(depth.diff() < 0)
    other = range_from_sigmoid(s, "distance", 1.0, 40.0)
    assert other.min() == pytest.approx(1.0) and other.max() == pytest.approx(40.0)


def test_range_from_sigmoid_errors():
    with pytest.raises(ValueError, match=r"^range_kind: expected one of \('distance', 'depth'\), got 'disparity'$"):
        range_from_sigmoid(torch.rand(3), "disparity")
    with pytest.raises(ValueError, match="min_range, max_range"):
        range_from_sigmoid(torch.rand(3), "depth", 0.0, 10.0)
    with pytest.raises(ValueError, match="min_range, max_range"):
        range_from_sigmoid(torch.rand(3), "distance", 10.0, 1.0)
