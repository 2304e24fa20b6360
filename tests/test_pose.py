"""The pose network: rigid output equal to the exponential map of its own axis-angle, small motion at
initialisation, any batch size, the 6-channel stem initialised from ImageNet-style weights, gradients."""

import pytest
import torch

from syndist.models.pose import PoseNet

pytestmark = pytest.mark.usefixtures("one_thread")


def exp_se3(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """[exp([ω]×) t; 0 1] by the matrix exponential of the skew matrix (independent of Rodrigues/kornia)."""
    B = axis_angle.shape[0]
    wx, wy, wz = axis_angle.unbind(1)
    zero = torch.zeros_like(wx)
    skew = torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=1).view(B, 3, 3)
    T = torch.eye(4, dtype=axis_angle.dtype).repeat(B, 1, 1)
    T[:, :3, :3] = torch.linalg.matrix_exp(skew)
    T[:, :3, 3] = translation
    return T


def frames(batch: int, height: int, width: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded pair of random images ``batch×3×height×width`` in [0, 1]: the same inputs on every run."""
    generator = torch.Generator().manual_seed(seed)
    return tuple(torch.rand(batch, 3, height, width, generator=generator) for _ in range(2))


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return PoseNet().eval()


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_output_is_the_rigid_motion_of_the_predicted_parameters(net, batch):
    target, source = frames(batch, 64, 96, seed=batch)
    with torch.no_grad():
        T = net(target, source)
        axis_angle, translation = net.motion(target, source)
    assert T.shape == (batch, 4, 4)
    assert axis_angle.shape == translation.shape == (batch, 3)
    torch.testing.assert_close(T, exp_se3(axis_angle, translation), atol=1e-6, rtol=1e-5)


def test_small_motion_at_initialisation(net):
    with torch.no_grad():
        axis_angle, translation = net.motion(*frames(4, 64, 96, seed=10))
    # ×0.01 on the decoder's outputs: well under 3° and 5 cm for random images.
    assert axis_angle.norm(dim=1).max() < 0.05 and translation.norm(dim=1).max() < 0.05
    assert axis_angle.abs().max() > 0  # but not a constant zero


def test_the_order_of_the_frames_matters(net):
    a, b = frames(1, 64, 64, seed=11)
    with torch.no_grad():
        assert not torch.allclose(net(a, b), net(b, a))


def test_stem_takes_two_frames_and_imagenet_weights(tmp_path):
    torch.manual_seed(1)
    w = torch.randn(64, 3, 7, 7)
    from syndist.models.resnet import ResNet

    state = ResNet(18).state_dict()
    state["conv1.weight"] = w
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    net = PoseNet(pretrained=path)
    assert net.encoder.conv1.weight.shape == (64, 6, 7, 7)
    torch.testing.assert_close(net.encoder.conv1.weight, torch.cat([w, w], dim=1) / 2)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = PoseNet()
    T = net(*frames(2, 64, 32, seed=12))
    (T[:, :3, 3].sum() + T[:, :3, :3].sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert net.decoder[-1].weight.grad.abs().sum() > 0 and net.encoder.conv1.weight.grad.abs().sum() > 0


def test_validation(net):
    with pytest.raises(ValueError, match=r"source: expected B×3×H×W with B=2, H=64, W=64, got 2×3×32×32"):
        net(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"target: expected B×3×H×W, got 2×1×64×64"):
        net(torch.rand(2, 1, 64, 64), torch.rand(2, 1, 64, 64))
