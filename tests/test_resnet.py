"""ResNet-18/50 encoders: torchvision's parameter names and shapes, strict loading of ImageNet-style files,
the k-frame stem, attention placement and the five output levels."""

import math

import pytest
import torch

from syndist.models.attention import LocalSelfAttention
from syndist.models.resnet import AttentionPlacement, ResNet, ResNetEncoder, stem_for_frames

pytestmark = pytest.mark.usefixtures("one_thread")


# torchvision's state_dict entries, "name shape" (shape "-" for the 0-d num_batches_tracked buffers), in
# torchvision's order. The snippet that produces them, with torchvision installed:
#
#     import torchvision
#     for arch in ("resnet18", "resnet50"):
#         for k, v in getattr(torchvision.models, arch)().state_dict().items():
#             print(k, ",".join(map(str, v.shape)) or "-")
#
# torchvision cannot be installed on the machine these tests were written on, so the lists were written
# out from torchvision/models/resnet.py (ResNet.__init__, _make_layer, BasicBlock, Bottleneck; pytorch/vision)
# by a script that follows that code's construction order, independently of syndist, and checked against
# torchvision's well-known totals: 122 and 320 entries, 11 689 512 and 25 557 032 parameters.

RESNET18 = """
conv1.weight 64,3,7,7
bn1.weight 64
bn1.bias 64
bn1.running_mean 64
bn1.running_var 64
bn1.num_batches_tracked -
layer1.0.conv1.weight 64,64,3,3
layer1.0.bn1.weight 64
layer1.0.bn1.bias 64
layer1.0.bn1.running_mean 64
layer1.0.bn1.running_var 64
layer1.0.bn1.num_batches_tracked -
layer1.0.conv2.weight 64,64,3,3
layer1.0.bn2.weight 64
layer1.0.bn2.bias 64
layer1.0.bn2.running_mean 64
layer1.0.bn2.running_var 64
layer1.0.bn2.num_batches_tracked -
layer1.1.conv1.weight 64,64,3,3
layer1.1.bn1.weight 64
layer1.1.bn1.bias 64
layer1.1.bn1.running_mean 64
layer1.1.bn1.running_var 64
layer1.1.bn1.num_batches_tracked -
layer1.1.conv2.weight 64,64,3,3
layer1.1.bn2.weight 64
layer1.1.bn2.bias 64
layer1.1.bn2.running_mean 64
layer1.1.bn2.running_var 64
layer1.1.bn2.num_batches_tracked -
layer2.0.conv1.weight 128,64,3,3
layer2.0.bn1.weight 128
layer2.0.bn1.bias 128
layer2.0.bn1.running_mean 128
layer2.0.bn1.running_var 128
layer2.0.bn1.num_batches_tracked -
layer2.0.conv2.weight 128,128,3,3
layer2.0.bn2.weight 128
layer2.0.bn2.bias 128
layer2.0.bn2.running_mean 128
layer2.0.bn2.running_var 128
layer2.0.bn2.num_batches_tracked -
layer2.0.downsample.0.weight 128,64,1,1
layer2.0.downsample.1.weight 128
layer2.0.downsample.1.bias 128
layer2.0.downsample.1.running_mean 128
layer2.0.downsample.1.running_var 128
layer2.0.downsample.1.num_batches_tracked -
layer2.1.conv1.weight 128,128,3,3
layer2.1.bn1.weight 128
layer2.1.bn1.bias 128
layer2.1.bn1.running_mean 128
layer2.1.bn1.running_var 128
layer2.1.bn1.num_batches_tracked -
layer2.1.conv2.weight 128,128,3,3
layer2.1.bn2.weight 128
layer2.1.bn2.bias 128
layer2.1.bn2.running_mean 128
layer2.1.bn2.running_var 128
layer2.1.bn2.num_batches_tracked -
layer3.0.conv1.weight 256,128,3,3
layer3.0.bn1.weight 256
layer3.0.bn1.bias 256
layer3.0.bn1.running_mean 256
layer3.0.bn1.running_var 256
layer3.0.bn1.num_batches_tracked -
layer3.0.conv2.weight 256,256,3,3
layer3.0.bn2.weight 256
layer3.0.bn2.bias 256
layer3.0.bn2.running_mean 256
layer3.0.bn2.running_var 256
layer3.0.bn2.num_batches_tracked -
layer3.0.downsample.0.weight 256,128,1,1
layer3.0.downsample.1.weight 256
layer3.0.downsample.1.bias 256
layer3.0.downsample.1.running_mean 256
layer3.0.downsample.1.running_var 256
layer3.0.downsample.1.num_batches_tracked -
layer3.1.conv1.weight 256,256,3,3
layer3.1.bn1.weight 256
layer3.1.bn1.bias 256
layer3.1.bn1.running_mean 256
layer3.1.bn1.running_var 256
layer3.1.bn1.num_batches_tracked -
layer3.1.conv2.weight 256,256,3,3
layer3.1.bn2.weight 256
layer3.1.bn2.bias 256
layer3.1.bn2.running_mean 256
layer3.1.bn2.running_var 256
layer3.1.bn2.num_batches_tracked -
layer4.0.conv1.weight 512,256,3,3
layer4.0.bn1.weight 512
layer4.0.bn1.bias 512
layer4.0.bn1.running_mean 512
layer4.0.bn1.running_var 512
layer4.0.bn1.num_batches_tracked -
layer4.0.conv2.weight 512,512,3,3
layer4.0.bn2.weight 512
layer4.0.bn2.bias 512
layer4.0.bn2.running_mean 512
layer4.0.bn2.running_var 512
layer4.0.bn2.num_batches_tracked -
layer4.0.downsample.0.weight 512,256,1,1
layer4.0.downsample.1.weight 512
layer4.0.downsample.1.bias 512
layer4.0.downsample.1.running_mean 512
layer4.0.downsample.1.running_var 512
layer4.0.downsample.1.num_batches_tracked -
layer4.1.conv1.weight 512,512,3,3
layer4.1.bn1.weight 512
layer4.1.bn1.bias 512
layer4.1.bn1.running_mean 512
layer4.1.bn1.running_var 512
layer4.1.bn1.num_batches_tracked -
layer4.1.conv2.weight 512,512,3,3
layer4.1.bn2.weight 512
layer4.1.bn2.bias 512
layer4.1.bn2.running_mean 512
layer4.1.bn2.running_var 512
layer4.1.bn2.num_batches_tracked -
fc.weight 1000,512
fc.bias 1000
"""
RESNET50 = """
conv1.weight 64,3,7,7
bn1.weight 64
bn1.bias 64
bn1.running_mean 64
bn1.running_var 64
bn1.num_batches_tracked -
layer1.0.conv1.weight 64,64,1,1
layer1.0.bn1.weight 64
layer1.0.bn1.bias 64
layer1.0.bn1.running_mean 64
layer1.0.bn1.running_var 64
layer1.0.bn1.num_batches_tracked -
layer1.0.conv2.weight 64,64,3,3
layer1.0.bn2.weight 64
layer1.0.bn2.bias 64
layer1.0.bn2.running_mean 64
layer1.0.bn2.running_var 64
layer1.0.bn2.num_batches_tracked -
layer1.0.conv3.weight 256,64,1,1
layer1.0.bn3.weight 256
layer1.0.bn3.bias 256
layer1.0.bn3.running_mean 256
layer1.0.bn3.running_var 256
layer1.0.bn3.num_batches_tracked -
layer1.0.downsample.0.weight 256,64,1,1
layer1.0.downsample.1.weight 256
layer1.0.downsample.1.bias 256
layer1.0.downsample.1.running_mean 256
layer1.0.downsample.1.running_var 256
layer1.0.downsample.1.num_batches_tracked -
layer1.1.conv1.weight 64,256,1,1
layer1.1.bn1.weight 64
layer1.1.bn1.bias 64
layer1.1.bn1.running_mean 64
layer1.1.bn1.running_var 64
layer1.1.bn1.num_batches_tracked -
layer1.1.conv2.weight 64,64,3,3
layer1.1.bn2.weight 64
layer1.1.bn2.bias 64
layer1.1.bn2.running_mean 64
layer1.1.bn2.running_var 64
layer1.1.bn2.num_batches_tracked -
layer1.1.conv3.weight 256,64,1,1
layer1.1.bn3.weight 256
layer1.1.bn3.bias 256
layer1.1.bn3.running_mean 256
layer1.1.bn3.running_var 256
layer1.1.bn3.num_batches_tracked -
layer1.2.conv1.weight 64,256,1,1
layer1.2.bn1.weight 64
layer1.2.bn1.bias 64
layer1.2.bn1.running_mean 64
layer1.2.bn1.running_var 64
layer1.2.bn1.num_batches_tracked -
layer1.2.conv2.weight 64,64,3,3
layer1.2.bn2.weight 64
layer1.2.bn2.bias 64
layer1.2.bn2.running_mean 64
layer1.2.bn2.running_var 64
layer1.2.bn2.num_batches_tracked -
layer1.2.conv3.weight 256,64,1,1
layer1.2.bn3.weight 256
layer1.2.bn3.bias 256
layer1.2.bn3.running_mean 256
layer1.2.bn3.running_var 256
layer1.2.bn3.num_batches_tracked -
layer2.0.conv1.weight 128,256,1,1
layer2.0.bn1.weight 128
layer2.0.bn1.bias 128
layer2.0.bn1.running_mean 128
layer2.0.bn1.running_var 128
layer2.0.bn1.num_batches_tracked -
layer2.0.conv2.weight 128,128,3,3
layer2.0.bn2.weight 128
layer2.0.bn2.bias 128
layer2.0.bn2.running_mean 128
layer2.0.bn2.running_var 128
layer2.0.bn2.num_batches_tracked -
layer2.0.conv3.weight 512,128,1,1
layer2.0.bn3.weight 512
layer2.0.bn3.bias 512
layer2.0.bn3.running_mean 512
layer2.0.bn3.running_var 512
layer2.0.bn3.num_batches_tracked -
layer2.0.downsample.0.weight 512,256,1,1
layer2.0.downsample.1.weight 512
layer2.0.downsample.1.bias 512
layer2.0.downsample.1.running_mean 512
layer2.0.downsample.1.running_var 512
layer2.0.downsample.1.num_batches_tracked -
layer2.1.conv1.weight 128,512,1,1
layer2.1.bn1.weight 128
layer2.1.bn1.bias 128
layer2.1.bn1.running_mean 128
layer2.1.bn1.running_var 128
layer2.1.bn1.num_batches_tracked -
layer2.1.conv2.weight 128,128,3,3
layer2.1.bn2.weight 128
layer2.1.bn2.bias 128
layer2.1.bn2.running_mean 128
layer2.1.bn2.running_var 128
layer2.1.bn2.num_batches_tracked -
layer2.1.conv3.weight 512,128,1,1
layer2.1.bn3.weight 512
layer2.1.bn3.bias 512
layer2.1.bn3.running_mean 512
layer2.1.bn3.running_var 512
layer2.1.bn3.num_batches_tracked -
layer2.2.conv1.weight 128,512,1,1
layer2.2.bn1.weight 128
layer2.2.bn1.bias 128
layer2.2.bn1.running_mean 128
layer2.2.bn1.running_var 128
layer2.2.bn1.num_batches_tracked -
layer2.2.conv2.weight 128,128,3,3
layer2.2.bn2.weight 128
layer2.2.bn2.bias 128
layer2.2.bn2.running_mean 128
layer2.2.bn2.running_var 128
layer2.2.bn2.num_batches_tracked -
layer2.2.conv3.weight 512,128,1,1
layer2.2.bn3.weight 512
layer2.2.bn3.bias 512
layer2.2.bn3.running_mean 512
layer2.2.bn3.running_var 512
layer2.2.bn3.num_batches_tracked -
layer2.3.conv1.weight 128,512,1,1
layer2.3.bn1.weight 128
layer2.3.bn1.bias 128
layer2.3.bn1.running_mean 128
layer2.3.bn1.running_var 128
layer2.3.bn1.num_batches_tracked -
layer2.3.conv2.weight 128,128,3,3
layer2.3.bn2.weight 128
layer2.3.bn2.bias 128
layer2.3.bn2.running_mean 128
layer2.3.bn2.running_var 128
layer2.3.bn2.num_batches_tracked -
layer2.3.conv3.weight 512,128,1,1
layer2.3.bn3.weight 512
layer2.3.bn3.bias 512
layer2.3.bn3.running_mean 512
layer2.3.bn3.running_var 512
layer2.3.bn3.num_batches_tracked -
layer3.0.conv1.weight 256,512,1,1
layer3.0.bn1.weight 256
layer3.0.bn1.bias 256
layer3.0.bn1.running_mean 256
layer3.0.bn1.running_var 256
layer3.0.bn1.num_batches_tracked -
layer3.0.conv2.weight 256,256,3,3
layer3.0.bn2.weight 256
layer3.0.bn2.bias 256
layer3.0.bn2.running_mean 256
layer3.0.bn2.running_var 256
layer3.0.bn2.num_batches_tracked -
layer3.0.conv3.weight 1024,256,1,1
layer3.0.bn3.weight 1024
layer3.0.bn3.bias 1024
layer3.0.bn3.running_mean 1024
layer3.0.bn3.running_var 1024
layer3.0.bn3.num_batches_tracked -
layer3.0.downsample.0.weight 1024,512,1,1
layer3.0.downsample.1.weight 1024
layer3.0.downsample.1.bias 1024
layer3.0.downsample.1.running_mean 1024
layer3.0.downsample.1.running_var 1024
layer3.0.downsample.1.num_batches_tracked -
layer3.1.conv1.weight 256,1024,1,1
layer3.1.bn1.weight 256
layer3.1.bn1.bias 256
layer3.1.bn1.running_mean 256
layer3.1.bn1.running_var 256
layer3.1.bn1.num_batches_tracked -
layer3.1.conv2.weight 256,256,3,3
layer3.1.bn2.weight 256
layer3.1.bn2.bias 256
layer3.1.bn2.running_mean 256
layer3.1.bn2.running_var 256
layer3.1.bn2.num_batches_tracked -
layer3.1.conv3.weight 1024,256,1,1
layer3.1.bn3.weight 1024
layer3.1.bn3.bias 1024
layer3.1.bn3.running_mean 1024
layer3.1.bn3.running_var 1024
layer3.1.bn3.num_batches_tracked -
layer3.2.conv1.weight 256,1024,1,1
layer3.2.bn1.weight 256
layer3.2.bn1.bias 256
layer3.2.bn1.running_mean 256
layer3.2.bn1.running_var 256
layer3.2.bn1.num_batches_tracked -
layer3.2.conv2.weight 256,256,3,3
layer3.2.bn2.weight 256
layer3.2.bn2.bias 256
layer3.2.bn2.running_mean 256
layer3.2.bn2.running_var 256
layer3.2.bn2.num_batches_tracked -
layer3.2.conv3.weight 1024,256,1,1
layer3.2.bn3.weight 1024
layer3.2.bn3.bias 1024
layer3.2.bn3.running_mean 1024
layer3.2.bn3.running_var 1024
layer3.2.bn3.num_batches_tracked -
layer3.3.conv1.weight 256,1024,1,1
layer3.3.bn1.weight 256
layer3.3.bn1.bias 256
layer3.3.bn1.running_mean 256
layer3.3.bn1.running_var 256
layer3.3.bn1.num_batches_tracked -
layer3.3.conv2.weight 256,256,3,3
layer3.3.bn2.weight 256
layer3.3.bn2.bias 256
layer3.3.bn2.running_mean 256
layer3.3.bn2.running_var 256
layer3.3.bn2.num_batches_tracked -
layer3.3.conv3.weight 1024,256,1,1
layer3.3.bn3.weight 1024
layer3.3.bn3.bias 1024
layer3.3.bn3.running_mean 1024
layer3.3.bn3.running_var 1024
layer3.3.bn3.num_batches_tracked -
layer3.4.conv1.weight 256,1024,1,1
layer3.4.bn1.weight 256
layer3.4.bn1.bias 256
layer3.4.bn1.running_mean 256
layer3.4.bn1.running_var 256
layer3.4.bn1.num_batches_tracked -
layer3.4.conv2.weight 256,256,3,3
layer3.4.bn2.weight 256
layer3.4.bn2.bias 256
layer3.4.bn2.running_mean 256
layer3.4.bn2.running_var 256
layer3.4.bn2.num_batches_tracked -
layer3.4.conv3.weight 1024,256,1,1
layer3.4.bn3.weight 1024
layer3.4.bn3.bias 1024
layer3.4.bn3.running_mean 1024
layer3.4.bn3.running_var 1024
layer3.4.bn3.num_batches_tracked -
layer3.5.conv1.weight 256,1024,1,1
layer3.5.bn1.weight 256
layer3.5.bn1.bias 256
layer3.5.bn1.running_mean 256
layer3.5.bn1.running_var 256
layer3.5.bn1.num_batches_tracked -
layer3.5.conv2.weight 256,256,3,3
layer3.5.bn2.weight 256
layer3.5.bn2.bias 256
layer3.5.bn2.running_mean 256
layer3.5.bn2.running_var 256
layer3.5.bn2.num_batches_tracked -
layer3.5.conv3.weight 1024,256,1,1
layer3.5.bn3.weight 1024
layer3.5.bn3.bias 1024
layer3.5.bn3.running_mean 1024
layer3.5.bn3.running_var 1024
layer3.5.bn3.num_batches_tracked -
layer4.0.conv1.weight 512,1024,1,1
layer4.0.bn1.weight 512
layer4.0.bn1.bias 512
layer4.0.bn1.running_mean 512
layer4.0.bn1.running_var 512
layer4.0.bn1.num_batches_tracked -
layer4.0.conv2.weight 512,512,3,3
layer4.0.bn2.weight 512
layer4.0.bn2.bias 512
layer4.0.bn2.running_mean 512
layer4.0.bn2.running_var 512
layer4.0.bn2.num_batches_tracked -
layer4.0.conv3.weight 2048,512,1,1
layer4.0.bn3.weight 2048
layer4.0.bn3.bias 2048
layer4.0.bn3.running_mean 2048
layer4.0.bn3.running_var 2048
layer4.0.bn3.num_batches_tracked -
layer4.0.downsample.0.weight 2048,1024,1,1
layer4.0.downsample.1.weight 2048
layer4.0.downsample.1.bias 2048
layer4.0.downsample.1.running_mean 2048
layer4.0.downsample.1.running_var 2048
layer4.0.downsample.1.num_batches_tracked -
layer4.1.conv1.weight 512,2048,1,1
layer4.1.bn1.weight 512
layer4.1.bn1.bias 512
layer4.1.bn1.running_mean 512
layer4.1.bn1.running_var 512
layer4.1.bn1.num_batches_tracked -
layer4.1.conv2.weight 512,512,3,3
layer4.1.bn2.weight 512
layer4.1.bn2.bias 512
layer4.1.bn2.running_mean 512
layer4.1.bn2.running_var 512
layer4.1.bn2.num_batches_tracked -
layer4.1.conv3.weight 2048,512,1,1
layer4.1.bn3.weight 2048
layer4.1.bn3.bias 2048
layer4.1.bn3.running_mean 2048
layer4.1.bn3.running_var 2048
layer4.1.bn3.num_batches_tracked -
layer4.2.conv1.weight 512,2048,1,1
layer4.2.bn1.weight 512
layer4.2.bn1.bias 512
layer4.2.bn1.running_mean 512
layer4.2.bn1.running_var 512
layer4.2.bn1.num_batches_tracked -
layer4.2.conv2.weight 512,512,3,3
layer4.2.bn2.weight 512
layer4.2.bn2.bias 512
layer4.2.bn2.running_mean 512
layer4.2.bn2.running_var 512
layer4.2.bn2.num_batches_tracked -
layer4.2.conv3.weight 2048,512,1,1
layer4.2.bn3.weight 2048
layer4.2.bn3.bias 2048
layer4.2.bn3.running_mean 2048
layer4.2.bn3.running_var 2048
layer4.2.bn3.num_batches_tracked -
fc.weight 1000,2048
fc.bias 1000
"""

TORCHVISION = {18: RESNET18, 50: RESNET50}
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def frozen(depth: int) -> dict[str, tuple[int, ...]]:
    entries = {}
    for line in TORCHVISION[depth].strip().splitlines():
        name, shape = line.split()
        entries[name] = () if shape == "-" else tuple(int(s) for s in shape.split(","))
    return entries


def shapes(module: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def torchvision_like_state_dict(depth: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors under torchvision's names and shapes, built from the frozen list alone."""
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in frozen(depth).items():
        if name.endswith("num_batches_tracked"):
            state[name] = torch.tensor(7, dtype=torch.long)
        elif name.endswith("running_var"):
            state[name] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[name] = torch.randn(shape, generator=generator) * 0.05
    return state


@pytest.fixture(scope="module")
def resnet18_state():
    return torchvision_like_state_dict(18)


@pytest.fixture(scope="module")
def states(resnet18_state):
    return {18: resnet18_state, 50: torchvision_like_state_dict(50)}


@pytest.mark.parametrize("depth, entries, parameters", [(18, 122, 11_689_512), (50, 320, 25_557_032)])
def test_frozen_lists_match_torchvision_totals(depth, entries, parameters):
    listed = frozen(depth)
    assert len(listed) == entries
    assert sum(math.prod(s) for k, s in listed.items() if not k.endswith(BUFFERS)) == parameters


@pytest.mark.parametrize("depth", [18, 50])
def test_classifier_has_torchvisions_names_and_shapes(depth):
    model = ResNet(depth)
    assert shapes(model) == frozen(depth)
    assert list(shapes(model)) == list(frozen(depth))  # the same order, too


@pytest.mark.parametrize("depth", [18, 50])
def test_encoder_has_torchvisions_names_without_fc(depth):
    expected = {k: s for k, s in frozen(depth).items() if not k.startswith("fc.")}
    assert shapes(ResNetEncoder(depth)) == expected


@pytest.mark.parametrize("depth", [18, 50])
def test_strict_loading_from_a_file(depth, tmp_path, states):
    state = states[depth]
    path = tmp_path / f"resnet{depth}.pth"
    torch.save(state, path)
    classifier = ResNet(depth)
    classifier.load_state_dict(torch.load(path, weights_only=True), strict=True)
    encoder = ResNetEncoder(depth, pretrained=path)
    loaded = encoder.state_dict()
    assert set(loaded) == set(state) - {"fc.weight", "fc.bias"}
    for name, value in loaded.items():
        assert torch.equal(value, state[name]), name


def test_loading_a_checkpoint_without_num_batches_tracked(tmp_path, resnet18_state):
    # torchvision's original ImageNet files (resnet18-5c106cde.pth) predate the num_batches_tracked buffers.
    state = {k: v for k, v in resnet18_state.items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "old.pth"
    torch.save(state, path)
    encoder = ResNetEncoder(18, pretrained=path)
    assert torch.equal(encoder.layer2[0].downsample[1].running_var, state["layer2.0.downsample.1.running_var"])


def test_a_wrong_checkpoint_is_refused(tmp_path, resnet18_state, states):
    path = tmp_path / "resnet50.pth"
    torch.save(states[50], path)
    # a ResNet-50 file for a ResNet-18: the file named, and the keys that differ
    expected = (f"pretrained: {path}: not torchvision's ImageNet ResNet-18 (expected resnet18-f37072fd.pth or the "
                "same keys): unexpected keys: layer1.0.conv3.weight, layer1.0.bn3.weight, layer1.0.bn3.bias and ")
    with pytest.raises(ValueError) as error:
        ResNetEncoder(18, pretrained=path)
    assert str(error.value).startswith(expected), str(error.value)
    assert "other shapes: layer1.0.conv1.weight 64×64×1×1 (expected 64×64×3×3)" in str(error.value)
    with pytest.raises(ValueError) as error:
        ResNetEncoder(18, attention=True, pretrained=path)
    assert str(error.value).startswith(expected), str(error.value)
    r18 = tmp_path / "resnet18.pth"
    torch.save(resnet18_state, r18)
    with pytest.raises(ValueError, match=r"^pretrained: .*resnet18.pth: not torchvision's ImageNet ResNet-50 "
                                         r"\(expected resnet50-0676ba61.pth or the same keys\): missing keys: "):
        ResNetEncoder(50, pretrained=r18)
    state = dict(resnet18_state)
    state["layer9.weight"] = torch.zeros(1)
    with pytest.raises(RuntimeError, match=r"^load_imagenet: the checkpoint does not fit this encoder: missing \[\], "
                                           r"unexpected \['layer9.weight'\]$"):
        ResNetEncoder(18, attention=True, pretrained=state)
    tensor = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), tensor)  # a tensor, not a state dict
    with pytest.raises(ValueError, match="^pretrained: expected a file holding a state_dict, got a Tensor$"):
        ResNetEncoder(18, pretrained=tensor)


def test_stem_for_k_frames(resnet18_state):
    frames, state = 3, resnet18_state
    encoder = ResNetEncoder(18, in_frames=frames, pretrained=state).eval()
    w = state["conv1.weight"]
    assert torch.equal(encoder.conv1.weight, torch.cat([w] * frames, dim=1) / frames)
    assert torch.equal(stem_for_frames(w, frames), torch.cat([w] * frames, dim=1) / frames)
    single = ResNetEncoder(18, pretrained=state).eval()
    image = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        stacked, alone = encoder(image.repeat(1, frames, 1, 1)), single(image)
    for a, b in zip(stacked, alone):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_attention_encoder_loads_everything_but_the_attention_layers(resnet18_state):
    state = resnet18_state
    torch.manual_seed(0)
    encoder = ResNetEncoder(18, attention=True, pretrained=state)
    attention = encoder.attention_layers()
    assert sorted(attention) == ["layer3.0.conv2", "layer3.1.conv2", "layer4.0.conv2", "layer4.1.conv2"]
    own = {f"{n}.{p}" for n, m in attention.items() for p, _ in m.named_parameters()}
    for name, value in encoder.state_dict().items():
        if name not in own:
            assert torch.equal(value, state[name]), name
    torch.manual_seed(0)
    fresh = ResNetEncoder(18, attention=True)
    assert torch.equal(encoder.layer3[0].conv2.query.weight, fresh.layer3[0].conv2.query.weight)


def test_attention_placement_in_resnet50():
    encoder = ResNetEncoder(50, attention=AttentionPlacement(stages=(3, 4), kernel_size=5, heads=4))
    layers = encoder.attention_layers()
    assert len(layers) == 6 + 3
    assert "layer3.0.conv2.attention" in layers and "layer4.0.conv2.attention" in layers  # strided: then a pool
    assert "layer3.1.conv2" in layers
    assert all(m.kernel_size == 5 and m.heads == 4 for m in layers.values())
    assert encoder.layer3[1].conv2.out_channels == 256 and encoder.layer4[2].conv2.out_channels == 512
    assert not any(isinstance(m, LocalSelfAttention) for m in encoder.layer2.modules())


@pytest.mark.parametrize("depth, channels", [(18, [64, 64, 128, 256, 512]), (50, [64, 256, 512, 1024, 2048])])
@pytest.mark.parametrize("attention", [False, True])
def test_five_levels_at_strides_2_to_32(depth, channels, attention):
    encoder = ResNetEncoder(depth, attention=attention).eval()
    assert encoder.channels == channels
    for batch, (height, width) in [(1, (64, 96)), (2, (65, 97))][-1 if depth == 50 else 0:]:
        with torch.no_grad():
            features = encoder(torch.rand(batch, 3, height, width))
        assert len(features) == 5
        for level, f in enumerate(features):
            stride = 2 ** (level + 1)
            assert f.shape == (batch, channels[level], math.ceil(height / stride), math.ceil(width / stride))


def test_encoder_trains_end_to_end():
    encoder = ResNetEncoder(18, attention=True)
    features = encoder(torch.rand(2, 3, 64, 64))
    sum(f.mean() for f in features).backward()
    for name, p in encoder.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert encoder.layer4[1].conv2.rel_rows.grad.abs().sum() > 0


def test_input_validation():
    with pytest.raises(ValueError, match=r"x: expected B×6×H×W, got 2×3×32×32"):
        ResNetEncoder(18, in_frames=2)(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"^depth: expected one of \[18, 50\], got 34$"):
        ResNetEncoder(34)
    with pytest.raises(ValueError, match=r"^stages: expected numbers among 1, 2, 3, 4, got \(5,\)$"):
        AttentionPlacement(stages=(5,))
    with pytest.raises(ValueError, match="kernel_size: expected an odd number, got 4"):
        AttentionPlacement(kernel_size=4)
    with pytest.raises(ValueError, match="in_frames: expected an integer > 0, got 0"):
        ResNetEncoder(18, in_frames=0)


def test_normalisation_is_not_in_the_state_dict():
    encoder = ResNetEncoder(18, in_frames=2)
    assert "mean" not in encoder.state_dict() and encoder.mean.shape == (1, 6, 1, 1)
    torch.testing.assert_close(encoder.mean.flatten()[3:], torch.tensor([0.485, 0.456, 0.406]))
