"""SynDistNet: outputs, shapes and ranges for every switch combination, the paper's input sizes, the ablation
rows, batch independence and where the gradients go."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from syndist.models.pac import PixelAdaptiveConv2d
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig, ablation_configs

SWITCHES = list(itertools.product([False, True], repeat=4))  # attention, semantic head, guidance, distance head


def switch_id(switches) -> str:
    names = ("attn", "sem", "guide", "dist")
    return "-".join(n for n, on in zip(names, switches) if on) or "none"


@pytest.mark.parametrize("switches", SWITCHES, ids=[switch_id(s) for s in SWITCHES])
def test_every_switch_combination(switches):
    attention, semantic_head, guidance, distance_head = switches
    kwargs = dict(use_attention=attention, use_semantic_head=semantic_head,
                  use_semantic_guidance=guidance, use_distance_head=distance_head)
    valid = (semantic_head or distance_head) and (not guidance or (semantic_head and distance_head))
    if not valid:
        with pytest.raises(ValueError):
            SynDistNetConfig(**kwargs)
        return
    torch.manual_seed(0)
    net = SynDistNet(SynDistNetConfig(**kwargs)).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96))
    expected = ({"semantic"} if semantic_head else set()) | (
        {"distance", "distance_scales", "sigmoid_scales"} if distance_head else set())
    assert set(out) == expected
    if semantic_head:
        assert out["semantic"].shape == (1, 10, 64, 96) and out["semantic"].dtype == torch.float32
    if distance_head:
        assert out["distance"].shape == (1, 1, 64, 96)
        assert len(out["distance_scales"]) == len(out["sigmoid_scales"]) == 1  # SynDistNet: a single scale
        assert out["distance_scales"][0] is out["distance"]
        for s, (d, sig) in enumerate(zip(out["distance_scales"], out["sigmoid_scales"])):
            assert d.shape == (1, 1, 64, 96) and sig.shape == (1, 1, 64 // 2**s, 96 // 2**s)
            assert d.min() >= 0.1 and d.max() <= 100.0
    assert (net.encoder.attention is not None) == attention
    assert any(isinstance(m, PixelAdaptiveConv2d) for m in net.modules()) == guidance


@pytest.fixture(scope="module")
def full_network() -> SynDistNet:
    torch.manual_seed(0)
    return SynDistNet().eval()


@pytest.mark.parametrize("width,height", [(512, 256), (544, 288), (640, 192)])
def test_paper_input_sizes(width, height, full_network):
    with torch.no_grad():
        out = full_network(torch.rand(1, 3, height, width))
    assert out["distance"].shape == (1, 1, height, width)
    assert out["semantic"].shape == (1, 10, height, width)
    assert [s.shape for s in out["sigmoid_scales"]] == [(1, 1, height, width)]


def test_the_paper_predicts_one_scale_and_fisheyedistancenet_four():
    # SynDistNet's implementation details: "a single-scale image depth prediction than the multi-scale in
    # FisheyeDistanceNet".
    assert SynDistNetConfig().num_scales == 1
    rows = ablation_configs()
    assert {name: c.num_scales for name, c in rows.items()} == {
        "fisheyedistancenet": 4, "distance_only": 1, "distance_with_semantic_head": 1, "mtl_baseline": 1,
        "syndistnet": 1, "segmentation_only": 1}
    torch.manual_seed(0)
    net = SynDistNet(rows["fisheyedistancenet"]).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96))
    assert [s.shape for s in out["sigmoid_scales"]] == [(1, 1, 64 // 2**s, 96 // 2**s) for s in range(4)]
    for d, sig in zip(out["distance_scales"], out["sigmoid_scales"]):
        upsampled = torch.nn.functional.interpolate(sig, size=(64, 96), mode="bilinear", align_corners=False)
        torch.testing.assert_close(d, 0.1 + 99.9 * upsampled, atol=1e-5, rtol=1e-6)
    # an override of num_scales applies to every row, FisheyeDistanceNet's included
    assert all(c.num_scales == 2 for c in ablation_configs(num_scales=2).values())


def test_return_guidance():
    net = SynDistNet(SynDistNetConfig(use_attention=False)).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96), return_guidance=True)
    assert [tuple(g.shape) for g in out["guidance"]] == [
        (1, c, 64 // 2**l, 96 // 2**l) for l, c in enumerate(net.config.decoder_channels)]


def test_resnet50_and_stacked_frames():
    config = SynDistNetConfig(encoder_depth=50, use_attention=False, in_frames=2, num_scales=2, num_classes=4)
    net = SynDistNet(config).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 6, 64, 64))
    assert out["semantic"].shape == (1, 4, 64, 64) and len(out["distance_scales"]) == 2


def test_outputs_do_not_depend_on_the_batch(full_network):
    net = full_network
    images = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        together = net(images)
        alone = [net(images[i : i + 1]) for i in range(2)]
    for key in ("distance", "semantic"):
        assert torch.allclose(together[key], torch.cat([a[key] for a in alone]), atol=1e-4, rtol=1e-4)


def test_depth_is_the_inverse_map_of_the_same_sigmoid():
    torch.manual_seed(0)
    distance_net = SynDistNet(SynDistNetConfig(use_attention=False, range_kind="distance")).eval()
    torch.manual_seed(0)
    depth_net = SynDistNet(SynDistNetConfig(use_attention=False, range_kind="depth")).eval()
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        a, b = distance_net(image), depth_net(image)
    sigmoid = a["sigmoid_scales"][0]
    assert torch.allclose(sigmoid, b["sigmoid_scales"][0])
    assert torch.allclose(a["distance"], 0.1 + 99.9 * sigmoid, rtol=1e-5)
    assert torch.allclose(1 / b["distance"], 0.01 + 9.99 * sigmoid, rtol=1e-5)


@pytest.mark.parametrize("gradients", [True, False])
def test_guidance_gradients_reach_the_semantic_decoder_only_when_asked(gradients):
    torch.manual_seed(0)
    net = SynDistNet(SynDistNetConfig(use_attention=False, guidance_gradients=gradients))
    net(torch.rand(1, 3, 64, 64))["distance"].mean().backward()
    grads = [p.grad for p in net.semantic_decoder.fuse.parameters()]
    reached = any(g is not None and g.abs().sum() > 0 for g in grads)
    assert reached == gradients
    assert all(p.grad is None for p in net.semantic_decoder.classifier.parameters())  # not on the guide path


def test_ablation_rows():
    rows = ablation_configs()
    switches = {name: (c.use_attention, c.use_semantic_head, c.use_semantic_guidance, c.use_distance_head)
                for name, c in rows.items()}
    assert switches == {
        "fisheyedistancenet": (False, False, False, True),
        "distance_only": (False, False, False, True),
        "distance_with_semantic_head": (False, True, False, True),
        "mtl_baseline": (True, True, False, True),
        "syndistnet": (True, True, True, True),
        "segmentation_only": (True, True, False, False),
    }
    assert rows["syndistnet"] == SynDistNetConfig()
    overridden = ablation_configs(encoder_depth=50, range_kind="depth").values()
    assert all(c.encoder_depth == 50 and c.range_kind == "depth" for c in overridden)


def test_config_is_frozen_and_validated():
    config = SynDistNetConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.use_attention = False
    assert all("help" in f.metadata for f in dataclasses.fields(SynDistNetConfig))
    for bad, message in ((dict(encoder_depth=34), "^encoder_depth: expected 18 or 50, got 34$"),
                         (dict(range_kind="disparity"),
                          r"^range_kind: expected one of \('distance', 'depth'\), got 'disparity'$"),
                         (dict(min_range=0.0), "^min_range, max_range: expected 0 < min_range < max_range, got 0.0, "),
                         (dict(min_range=5.0, max_range=1.0), "got 5.0, 1.0$"),
                         (dict(num_scales=0), "^num_scales: expected 1 to 5, got 0$"),
                         (dict(use_distance_head=False, use_semantic_head=False, use_semantic_guidance=False),
                          "^use_distance_head, use_semantic_head: expected at least one head, got neither$"),
                         (dict(use_semantic_head=False),
                          r"^use_semantic_guidance: expected both heads \(the semantic decoder guides the distance "
                          r"decoder\), got use_distance_head=True, use_semantic_head=False$")):
        with pytest.raises(ValueError, match=message):
            SynDistNetConfig(**bad)


def test_input_errors():
    net = SynDistNet(SynDistNetConfig(use_attention=False))
    with pytest.raises(ValueError, match=r"image: expected B×3×H×W with H and W divisible by 32, got 1×3×100×96"):
        net(torch.rand(1, 3, 100, 96))
    with pytest.raises(ValueError, match=r"image: expected B×3×H×W, got 1×4×64×64"):
        net(torch.rand(1, 4, 64, 64))
