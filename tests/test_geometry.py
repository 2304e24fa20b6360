"""Tests of syndist.geometry (chapter 03) against independent references.

References: OpenCV's Rodrigues for the rotations, ``torch.linalg.inv`` for inversion, a textured box room
rendered in closed form (ray-box intersection, a solid texture) for the whole warp on both camera models,
the plane-induced homography ``K (R + t nᵀ/d) K⁻¹`` and kornia's ``warp_frame_depth`` for the pinhole path,
and chapter 02's rendered street (``sample_pair``) with its own ground truth.
"""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry import warp_frame_depth
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.geometry import (
    back_project,
    compose,
    invert_pose,
    pose_from_axis_angle,
    pose_to_neighbour,
    range_in_camera,
    reproject,
    transform_points,
    view_synthesis,
    visible_in_source,
)
from syndist.scenes import FramePair, sample_pair
from syndist.woodscape import woodscape_camera
from syndist.world.rig import kitti_camera

# WoodScape's front camera (chapter 01), its intrinsics scaled to a small image.
WOODSCAPE_K = (339.749, -31.988, 48.275, -7.201)
W, H = 96, 64


def fisheye(batch: int = 1, width: int = W, height: int = H, dtype=torch.float32) -> FisheyeCamera:
    """A batch of fisheye cameras with different intrinsics per element (±5 % focal, shifted centres)."""
    scale = width / 1280
    k = torch.tensor(WOODSCAPE_K, dtype=torch.float64) * scale
    k = torch.stack([k * (1 + 0.05 * i) for i in range(batch)])
    cx = torch.tensor([width / 2 - 0.5 + 1.5 * i for i in range(batch)], dtype=torch.float64)
    cy = torch.tensor([height / 2 - 0.5 - 1.0 * i for i in range(batch)], dtype=torch.float64)
    aspect = torch.ones(batch, dtype=torch.float64)
    return FisheyeCamera(k, cx, cy, aspect, width, height).to(dtype=dtype)


def pinhole(batch: int = 1, width: int = W, height: int = H, dtype=torch.float32) -> PinholeCamera:
    """A batch of pinhole cameras with different intrinsics per element."""
    fx = torch.tensor([0.8 * width * (1 + 0.1 * i) for i in range(batch)], dtype=torch.float64)
    fy = fx * 1.02
    cx = torch.tensor([width / 2 - 0.5 + i for i in range(batch)], dtype=torch.float64)
    cy = torch.tensor([height / 2 - 0.5 - i for i in range(batch)], dtype=torch.float64)
    return PinholeCamera(fx, fy, cx, cy, width, height).to(dtype=dtype)


def random_pose(
    batch: int, generator: torch.Generator, angle: float = 0.05, shift: float = 0.5, dtype=torch.float32
) -> torch.Tensor:
    """Poses with rotation vectors and translations uniform in ``±angle`` rad and ``±shift`` m per axis."""
    axis_angle = (torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 2 - 1) * angle
    translation = (torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 2 - 1) * shift
    return pose_from_axis_angle(axis_angle, translation).to(dtype)


# --- a closed-form scene: the inside of a textured box ------------------------------------------------------
# Every ray from inside a convex box hits exactly one wall and nothing hides anything, so the range and the
# colour of every pixel of every view are known exactly.
BOX_LOW = torch.tensor([-4.0, -2.0, -3.0])
BOX_HIGH = torch.tensor([4.0, 1.5, 12.0])
TEXTURE_FREQUENCY = torch.tensor([[1.3, 0.4, 0.7], [0.5, 1.7, -0.6], [-0.9, 0.8, 1.1]])  # rad/m per channel
TEXTURE_PHASE = torch.tensor([0.3, 1.1, 2.0])


def render_box(camera, T_world_from_camera: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The box room seen by ``camera`` placed at ``T_world_from_camera``: image ``B×3×H×W`` and range
    ``B×1×H×W`` (the ray parameter, i.e. distance for unit fisheye rays, depth for ``z = 1`` pinhole rays)."""
    rays = camera.rays()
    B, _, height, width = rays.shape
    direction = T_world_from_camera[:, :3, :3] @ rays.reshape(B, 3, -1)  # B×3×N, world frame
    origin = T_world_from_camera[:, :3, 3:]  # B×3×1
    safe = torch.where(direction.abs() < 1e-12, torch.full_like(direction, 1e-12), direction)
    low, high = BOX_LOW.to(direction)[None, :, None], BOX_HIGH.to(direction)[None, :, None]
    exit_along_axis = torch.maximum((low - origin) / safe, (high - origin) / safe)  # B×3×N
    ray_range = exit_along_axis.min(dim=1, keepdim=True).values  # B×1×N: the first wall the ray leaves by
    world = origin + ray_range * direction
    phase = (
        torch.einsum("cj,bjn->bcn", TEXTURE_FREQUENCY.to(world), world)
        + TEXTURE_PHASE.to(world)[None, :, None]
    )
    image = 0.5 + 0.4 * torch.sin(phase)
    return image.reshape(B, 3, height, width), ray_range.reshape(B, 1, height, width)


def pixel_centres(height: int, width: int) -> torch.Tensor:
    """``1×2×(H·W)`` float64 ``(u, v)`` of every pixel centre, row by row."""
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return torch.stack([u, v]).reshape(1, 2, -1).double()


def colour_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean(dim=1, keepdim=True)


# --- poses --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [1, 2, 3])
def test_pose_from_axis_angle_matches_opencv_rodrigues(batch):
    generator = torch.Generator().manual_seed(batch)
    axis_angle = (torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 2 - 1) * 2.5
    axis_angle[0] = torch.tensor([1e-9, 0.0, 0.0])  # the identity's Taylor branch
    translation = torch.randn(batch, 3, generator=generator, dtype=torch.float64)
    T = pose_from_axis_angle(axis_angle, translation)
    for i in range(batch):
        R_opencv, _ = cv2.Rodrigues(axis_angle[i].numpy())
        np.testing.assert_allclose(T[i, :3, :3].numpy(), R_opencv, atol=1e-12, rtol=0)
    torch.testing.assert_close(T[:, :3, 3], translation)
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(batch, 4))


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_invert_compose_transform_against_homogeneous_algebra(batch):
    generator = torch.Generator().manual_seed(10 + batch)
    T_ab = random_pose(batch, generator, angle=2.0, shift=3.0, dtype=torch.float64)
    T_bc = random_pose(batch, generator, angle=2.0, shift=3.0, dtype=torch.float64)
    points = torch.randn(batch, 3, 7, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(invert_pose(T_ab), torch.linalg.inv(T_ab))
    torch.testing.assert_close(compose(T_ab, T_bc), torch.einsum("bij,bjk->bik", T_ab, T_bc))
    homogeneous = torch.cat([points, torch.ones(batch, 1, 7, dtype=torch.float64)], dim=1)
    torch.testing.assert_close(transform_points(T_ab, points), (T_ab @ homogeneous)[:, :3])


def test_pose_to_neighbour_convention():
    # The car drives 1 m forward (camera z) per frame. The pose network sees frames in temporal order and
    # predicts T_earlier→later: a point 5 m ahead of the earlier camera is 4 m ahead of the later one.
    zero = torch.zeros(1, 3)
    forward_motion = torch.tensor([[0.0, 0.0, -1.0]])
    point = torch.tensor([[[0.0], [0.0], [5.0]]])
    T_t_to_next = pose_to_neighbour(zero, forward_motion, offset=+1)
    T_t_to_prev = pose_to_neighbour(zero, forward_motion, offset=-1)
    assert transform_points(T_t_to_next, point)[0, 2, 0].item() == pytest.approx(4.0)  # closer in frame t+1
    assert transform_points(T_t_to_prev, point)[0, 2, 0].item() == pytest.approx(6.0)  # farther in frame t−1
    with pytest.raises(ValueError, match="offset: expected -1 or \\+1, got 2"):
        pose_to_neighbour(zero, forward_motion, offset=2)


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="points: expected B×3×N with B=2, got 2×4×10"):
        transform_points(torch.eye(4).expand(2, 4, 4), torch.zeros(2, 4, 10))
    camera = pinhole()
    with pytest.raises(
        ValueError, match=f"range_map: expected B×1×H×W with B=1, H={H}, W={W}, got 1×1×{H}×{W + 1}"
    ):
        view_synthesis(torch.zeros(1, 3, H, W), torch.ones(1, 1, H, W + 1), torch.eye(4)[None], camera)


# Every shape check of syndist.geometry, each with the message it must give (argument, expected, actual).
_IDENTITY = torch.eye(4)[None]
_SHAPE_ERRORS = {
    "axis_angle": (lambda: pose_from_axis_angle(torch.zeros(2, 4), torch.zeros(2, 3)),
                   "axis_angle: expected B×3, got 2×4"),
    "translation": (lambda: pose_from_axis_angle(torch.zeros(2, 3), torch.zeros(3, 3)),
                    "translation: expected B×3 with B=2, got 3×3"),
    "invert_pose": (lambda: invert_pose(torch.eye(3)[None]), "T: expected B×4×4, got 1×3×3"),
    "compose first": (lambda: compose(torch.eye(4), _IDENTITY), "T_a_from_b: expected B×4×4, got 4×4"),
    "compose second": (lambda: compose(_IDENTITY, torch.eye(4).expand(2, 4, 4)),
                       "T_b_from_c: expected B×4×4 with B=1, got 2×4×4"),
    "transform T": (lambda: transform_points(torch.eye(4), torch.zeros(1, 3, 5)), "T: expected B×4×4, got 4×4"),
    "back_project": (lambda: back_project(torch.ones(1, 2, H, W), pinhole()),
                     f"range_map: expected B×1×H×W with H={H}, W={W}, got 1×2×{H}×{W}"),
    "back_project camera batch": (lambda: back_project(torch.ones(3, 1, H, W), pinhole(2)),
                                  "camera: expected a batch of 3 \\(or 1\\), got 2"),
    "reproject T batch": (lambda: reproject(torch.ones(2, 1, H, W), _IDENTITY, pinhole()),
                          "T: expected B×4×4 with B=2, got 1×4×4"),
    "view_synthesis source": (lambda: view_synthesis(torch.zeros(1, 3, H, W + 2), torch.ones(1, 1, H, W),
                                                     _IDENTITY, pinhole()),
                              f"source: expected B×C×H×W with H={H}, W={W}, got 1×3×{H}×{W + 2}"),
    "view_synthesis dtype": (lambda: view_synthesis(torch.zeros(1, 1, H, W, dtype=torch.int64),
                                                    torch.ones(1, 1, H, W), _IDENTITY, pinhole()),
                             "source: expected a floating-point tensor, got torch.int64"),
    "view_synthesis mode": (lambda: view_synthesis(torch.zeros(1, 3, H, W), torch.ones(1, 1, H, W), _IDENTITY,
                                                   pinhole(), mode="bicubic"),
                            "mode: expected 'bilinear' or 'nearest', got 'bicubic'"),
    "range_in_camera": (lambda: range_in_camera(torch.zeros(1, 2, 5), pinhole()),
                        "points: expected B×3×N, got 1×2×5"),
    "visible_in_source": (lambda: visible_in_source(torch.ones(1, 1, H, W), torch.ones(2, 1, H, W), _IDENTITY,
                                                    pinhole()),
                          f"source_range: expected B×1×H×W with B=1, H={H}, W={W}, got 2×1×{H}×{W}"),
}


@pytest.mark.parametrize("case", list(_SHAPE_ERRORS))
def test_every_shape_check_names_the_argument_and_the_shapes(case):
    call, message = _SHAPE_ERRORS[case]
    with pytest.raises(ValueError, match=f"^{message}$"):
        call()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("argument", ["range_map", "source", "T", "source_range"])
def test_non_finite_data_is_rejected_with_the_argument_named(argument, bad):
    """A NaN range would otherwise project nowhere, be marked invalid and vanish from the loss unnoticed."""
    camera = pinhole()
    values = {"range_map": torch.ones(1, 1, H, W), "source": torch.rand(1, 3, H, W), "T": torch.eye(4)[None].clone(),
              "source_range": torch.ones(1, 1, H, W)}
    index = (0, 0, 2, 3) if argument != "T" else (0, 1, 3)
    values[argument][index] = bad
    expected = f"{argument}: expected finite values, got {bad:g} at index {index}"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        if argument == "source_range":
            visible_in_source(values["range_map"], values["source_range"], values["T"], camera)
        else:
            view_synthesis(values["source"], values["range_map"], values["T"], camera)
    if argument == "range_map":
        with pytest.raises(ValueError, match="^range_map: expected finite values"):
            back_project(values["range_map"], camera)
        with pytest.raises(ValueError, match="^range_map: expected finite values"):
            reproject(values["range_map"], values["T"], camera)


def test_nan_propagates_through_the_pose_algebra():
    """The elementwise pose functions do not check (documented): NaN in, NaN out, and the warp refuses it."""
    axis_angle = torch.tensor([[0.1, math.nan, 0.0]])
    T = pose_from_axis_angle(axis_angle, torch.zeros(1, 3))
    assert bool(torch.isnan(T[0, :3, :3]).all()) and bool(torch.isnan(invert_pose(T)[0, :3]).any())
    assert bool(torch.isnan(transform_points(T, torch.ones(1, 3, 4))).all())
    with pytest.raises(ValueError, match="^T: expected finite values, got nan at index"):
        view_synthesis(torch.rand(1, 3, H, W), torch.ones(1, 1, H, W), T, pinhole())


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_back_project_gives_the_range_the_camera_measures(batch):
    # Fisheye range is distance ‖X‖, pinhole range is depth z; both points project back to their own pixel.
    generator = torch.Generator().manual_seed(20 + batch)
    range_map = 0.1 + 99.9 * torch.rand(batch, 1, H, W, generator=generator, dtype=torch.float64)
    for camera, measure in [
        (fisheye(batch, dtype=torch.float64), lambda X: X.norm(dim=1, keepdim=True)),
        (pinhole(batch, dtype=torch.float64), lambda X: X[:, 2:]),
    ]:
        points = back_project(range_map, camera)
        torch.testing.assert_close(measure(points), range_map)
        pixels, _ = camera.project(points.reshape(batch, 3, -1))
        torch.testing.assert_close(pixels, pixel_centres(H, W).expand(batch, 2, -1), atol=1e-6, rtol=0)


# --- view synthesis -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("make_camera", [fisheye, pinhole], ids=["fisheye", "pinhole"])
@pytest.mark.parametrize("batch", [1, 3])
def test_identity_pose_returns_the_source(make_camera, batch):
    camera = make_camera(batch)
    generator = torch.Generator().manual_seed(batch)
    source = torch.rand(batch, 3, H, W, generator=generator)
    range_map = 0.1 + 99.9 * torch.rand(batch, 1, H, W, generator=generator)  # any range: the rays stay put
    identity = torch.eye(4).expand(batch, 4, 4)
    labels, valid = view_synthesis(source, range_map, identity, camera, mode="nearest")
    assert valid.float().mean() > 0.9
    torch.testing.assert_close(labels.masked_select(valid), source.masked_select(valid), atol=0, rtol=0)
    image, valid = view_synthesis(source, range_map, identity, camera)
    # Bilinear: the project(unproject(p)) round trip is exact up to float32 rounding of the pixel position.
    torch.testing.assert_close(image.masked_select(valid), source.masked_select(valid), atol=2e-4, rtol=0)


@pytest.mark.parametrize("make_camera", [fisheye, pinhole], ids=["fisheye", "pinhole"])
def test_box_room_is_reconstructed_with_the_true_range_and_pose(make_camera):
    # A batch of three different cameras and poses; target at the room's origin, source moved by T.
    camera = make_camera(3, width=160, height=96)
    T_source_from_target = random_pose(3, torch.Generator().manual_seed(0), angle=0.05, shift=0.5)
    target, range_map = render_box(camera, torch.eye(4).expand(3, 4, 4))
    source, _ = render_box(camera, invert_pose(T_source_from_target))
    reconstructed, valid = view_synthesis(source, range_map, T_source_from_target, camera)
    assert valid.float().mean() > 0.6
    assert colour_error(reconstructed, target)[valid].mean() < 0.005
    # The pose's direction matters: the inverse pose (a classic bug) reconstructs badly.
    wrong, valid = view_synthesis(source, range_map, invert_pose(T_source_from_target), camera)
    assert colour_error(wrong, target)[valid].mean() > 0.03


def test_pinhole_reprojection_is_the_plane_homography():
    # Points on the plane nᵀX = d (target frame) map by H = K (R + t nᵀ / d) K⁻¹ (Hartley & Zisserman, 13.1).
    camera = pinhole(2).to(dtype=torch.float64)
    T = random_pose(2, torch.Generator().manual_seed(1), angle=0.1, shift=0.3, dtype=torch.float64)
    normal = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
    normal = normal / normal.norm()
    d = 5.0
    rays = camera.rays().reshape(2, 3, -1)  # z = 1 rays: depth = λ
    depth = d / torch.einsum("j,bjn->bn", normal, rays)  # B×N: λ with nᵀ(λ r) = d
    pixels, valid = reproject(depth.reshape(2, 1, H, W), T, camera)
    K = camera.K
    homography = K @ (T[:, :3, :3] + T[:, :3, 3:] @ normal[None, None] / d) @ torch.linalg.inv(K)
    target = torch.cat([pixel_centres(H, W), torch.ones(1, 1, H * W, dtype=torch.float64)], dim=1)
    mapped = homography @ target
    expected = (mapped[:, :2] / mapped[:, 2:]).reshape(2, 2, H, W)
    torch.testing.assert_close(pixels, expected, atol=1e-9, rtol=0)
    assert valid.any()


def test_pinhole_path_agrees_with_kornia_warp_frame_depth():
    batch = 3
    camera = pinhole(batch)
    generator = torch.Generator().manual_seed(2)
    source = torch.rand(batch, 3, H, W, generator=generator)
    depth = 2.0 + 8.0 * torch.rand(batch, 1, H, W, generator=generator)
    T = random_pose(batch, generator, angle=0.05, shift=0.3)
    K = camera.K
    expected = warp_frame_depth(source, depth, T, K)  # zero padding: equal to ours wherever valid
    reconstructed, valid = view_synthesis(source, depth, T, camera)
    assert valid.float().mean() > 0.5
    valid3 = valid.expand_as(source)
    torch.testing.assert_close(reconstructed[valid3], expected[valid3], atol=1e-4, rtol=0)


def test_valid_mask_excludes_behind_pinhole_outside_fov_and_outside_image():
    half_turn = pose_from_axis_angle(torch.tensor([[0.0, math.pi, 0.0]]), torch.zeros(1, 3))
    source = torch.rand(1, 3, H, W)
    range_map = torch.full((1, 1, H, W), 5.0)
    # Turned around, every point is behind the pinhole camera.
    reconstructed, valid = view_synthesis(source, range_map, half_turn, pinhole())
    assert not valid.any() and torch.isfinite(reconstructed).all()
    # Turned around (180° about y), a ray at angle θ from the axis comes back at 180° − θ: the fisheye sees
    # it again only if 180° − θ ≤ θ_max, i.e. near the edge of its own view.
    camera = fisheye()
    reconstructed, valid = view_synthesis(source, range_map, half_turn, camera)
    rays = camera.rays()
    theta = torch.atan2(rays[:, :2].norm(dim=1, keepdim=True), rays[:, 2:])
    seen_again = math.pi - theta <= camera.theta_max.view(-1, 1, 1, 1) + 1e-4
    assert valid.any() and not valid[~seen_again].any() and (~seen_again).any()
    assert torch.isfinite(reconstructed).all()
    # Moving the camera 2 m to the left makes a plane 5 m ahead move right by fx·2/5 pixels (30.72 here):
    # a target pixel is valid exactly when u + 30.72 ≤ W − 1, the centre of the last column.
    camera = pinhole()
    shift = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[2.0, 0.0, 0.0]]))
    _, valid = reproject(range_map, shift, camera)
    u = torch.arange(W, dtype=torch.float64)
    expected = (u + float(camera.fx[0]) * 2.0 / 5.0 <= W - 1).expand(H, W)
    assert torch.equal(valid[0, 0], expected) and 0 < expected.sum() < H * W


@pytest.mark.parametrize("make_camera", [fisheye, pinhole], ids=["fisheye", "pinhole"])
def test_values_and_gradients_are_finite_for_every_range_and_pose(make_camera):
    # Ranges at both ends of [0.1, 100] m, large motions that throw points behind the camera or past the
    # edge of the field of view, and the whole image (its corners hold the fisheye's widest rays).
    batch = 4
    camera = make_camera(batch)
    generator = torch.Generator().manual_seed(3)
    range_map = torch.where(torch.rand(batch, 1, H, W, generator=generator) < 0.5, 0.1, 100.0)
    range_map = (range_map * (0.5 + torch.rand(batch, 1, H, W, generator=generator))).clamp(0.1, 100.0)
    range_map.requires_grad_(True)
    pose = torch.tensor(
        [
            [0.0, 0, 0, 0, 0, 0],
            [0.3, -1.2, 0.2, 0.1, 0, 2.0],
            [0.0, 3.1, 0.0, 0, 0, 0],
            [0.0, 1.5, 0.0, 5.0, -1.0, 0.0],
        ],
        requires_grad=True,
    )
    source = torch.rand(batch, 3, H, W, generator=generator, requires_grad=True)
    reconstructed, valid = view_synthesis(
        source, range_map, pose_from_axis_angle(pose[:, :3], pose[:, 3:]), camera
    )
    (reconstructed.square().sum() + (reconstructed * valid).sum()).backward()
    assert torch.isfinite(reconstructed).all()
    for name, tensor in [("range", range_map), ("pose", pose), ("source", source)]:
        assert torch.isfinite(tensor.grad).all(), name
    assert range_map.grad.abs().sum() > 0 and pose.grad[1:].abs().sum() > 0


@pytest.mark.parametrize("make_camera", [fisheye, pinhole], ids=["fisheye", "pinhole"])
def test_gradcheck_in_range_and_pose(make_camera):
    height, width = 4, 6
    camera = make_camera(2, width=width, height=height, dtype=torch.float64)
    generator = torch.Generator().manual_seed(4)
    source = torch.rand(2, 1, height, width, generator=generator, dtype=torch.float64)
    range_map = 3.0 + torch.rand(2, 1, height, width, generator=generator, dtype=torch.float64)
    pose = torch.tensor(
        [[0.01, -0.02, 0.015, 0.05, 0.02, -0.1], [-0.02, 0.01, 0.0, -0.03, 0.01, 0.1]], dtype=torch.float64
    )

    def warp(range_map, pose):
        return view_synthesis(source, range_map, pose_from_axis_angle(pose[:, :3], pose[:, 3:]), camera)[0]

    inputs = (range_map.requires_grad_(True), pose.requires_grad_(True))
    assert torch.autograd.gradcheck(warp, inputs, eps=1e-6, atol=1e-6, rtol=1e-3)


def test_gradcheck_of_the_reprojection_on_the_optical_axis_and_at_the_edge_of_the_field_of_view():
    # A 5×3 image whose principal point is the centre of pixel (2, 1), so that pixel's ray is exactly the
    # optical axis, through a lens with θ_max = 89° (a root of ρ') scaled so that the image radius ρ(θ_max)
    # is 2.001 px: pixel (0, 1) at radius 2 looks 1.4° inside the edge, the corners (radius 2.24) beyond it
    # get the rays at θ_max itself.
    scale = 2.001 / (300 * 1.5536 - 20 * 1.5536**4)
    camera = FisheyeCamera(
        torch.tensor([[300.0, 0, 0, -20]], dtype=torch.float64) * scale, 2.0, 1.0, 1.0, 5, 3
    )
    rays = camera.rays()
    assert rays[0, :, 1, 2].tolist() == [0.0, 0.0, 1.0]
    theta = torch.atan2(rays[:, :2].norm(dim=1), rays[:, 2])[0]
    assert 0 < camera.theta_max.item() - theta[1, 0].item() < 0.03
    assert abs(theta[0, 0].item() - camera.theta_max.item()) < 1e-6  # ρ' = 0 there: ill-conditioned
    range_map = 2.0 + torch.rand(1, 1, 3, 5, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    pose = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.1]], dtype=torch.float64)  # the axis stays the axis

    def pixels(range_map, pose):
        return reproject(range_map, pose_from_axis_angle(pose[:, :3], pose[:, 3:]), camera)[0]

    inputs = (range_map.requires_grad_(True), pose.requires_grad_(True))
    assert torch.autograd.gradcheck(pixels, inputs)
    assert torch.isfinite(pixels(*inputs)).all()


def test_the_clamp_of_the_grid_needs_no_gradient():
    # pixels_to_grid clamps to [−2, 2] outside autograd: beyond ±1 the border-padded grid_sample already
    # passes no gradient to the grid. The gradients equal those of a warp whose clamp autograd records.
    camera = fisheye(
        2, dtype=torch.float64
    )  # float64: no sample lands on the other side of a pixel by rounding
    generator = torch.Generator().manual_seed(6)
    source = torch.rand(2, 3, H, W, generator=generator, dtype=torch.float64)
    range_map = 0.5 + 5 * torch.rand(2, 1, H, W, generator=generator, dtype=torch.float64)
    range_map.requires_grad_(True)
    pose = torch.tensor(
        [[0.3, -0.5, 0.1, 1.5, 0.2, 0.5], [0.0, 0.8, 0.0, -2.0, 0.0, 0.0]],
        dtype=torch.float64,
        requires_grad=True,
    )
    weights = torch.rand(2, 3, H, W, generator=generator, dtype=torch.float64)
    gradients = []
    for recorded in (False, True):
        T = pose_from_axis_angle(pose[:, :3], pose[:, 3:])
        if recorded:
            pixels, _ = reproject(range_map, T, camera)
            scale = torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)], dtype=torch.float64).view(1, 2, 1, 1)
            unclamped = (pixels * scale - 1).detach().abs()
            assert (unclamped > 2).any() and ((unclamped > 1) & (unclamped < 2)).any()  # both cases occur
            grid = (pixels * scale - 1).clamp(-2.0, 2.0)
            warped = torch.nn.functional.grid_sample(
                source, grid.permute(0, 2, 3, 1), padding_mode="border", align_corners=True
            )
        else:
            warped, _ = view_synthesis(source, range_map, T, camera)
        gradients.append(torch.autograd.grad((warped * weights).sum(), (range_map, pose)))
    for got, expected in zip(*gradients):
        torch.testing.assert_close(got, expected, atol=1e-10, rtol=1e-10)


def pose_error(T_estimate: torch.Tensor, T_true: torch.Tensor) -> tuple[float, float]:
    """Translation error (cm) and rotation angle of ``T_true⁻¹ T_estimate`` (degrees), for a batch of one."""
    difference = invert_pose(T_true) @ T_estimate
    angle = rotation_matrix_to_axis_angle(difference[:, :3, :3].double()).norm()
    return 100 * (T_estimate - T_true)[0, :3, 3].norm().item(), math.degrees(angle.item())


def recover_pose(source, target, range_map, camera, steps: int = 100, lr: float = 0.01) -> torch.Tensor:
    """Adam on the 6-vector of ``T_t→s`` from zero, on the mean L1 photometric error over the valid pixels
    that have a range (``range_map > 0``; chapter 02 stores the sky as 0)."""
    pose = torch.zeros(1, 6, requires_grad=True)
    optimizer = torch.optim.Adam([pose], lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    for _ in range(steps):
        reconstructed, valid = view_synthesis(
            source, range_map, pose_from_axis_angle(pose[:, :3], pose[:, 3:]), camera
        )
        used = valid & (range_map > 0)
        loss = (colour_error(reconstructed, target) * used).sum() / used.sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    return pose_from_axis_angle(pose[:, :3], pose[:, 3:]).detach()


def test_pose_is_recovered_from_the_photometric_error_in_the_box_room():
    camera = fisheye(1, width=96, height=64)  # a 1.8° rotation and a 50 cm translation
    T_true = pose_from_axis_angle(torch.tensor([[0.01, -0.03, 0.005]]), torch.tensor([[0.05, -0.02, -0.5]]))
    target, range_map = render_box(camera, torch.eye(4)[None])
    source, _ = render_box(camera, invert_pose(T_true))
    translation_cm, rotation_deg = pose_error(recover_pose(source, target, range_map, camera), T_true)
    assert translation_cm < 1.0 and rotation_deg < 0.1, (translation_cm, rotation_deg)


# --- chapter 02's rendered street ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def street_pairs() -> dict[str, FramePair]:
    """Rendered pairs: two fisheye cameras with different intrinsics in one batch (front and rear), and a
    pinhole KITTI camera; small images to keep the rendering short."""
    fisheye_batch = FisheyeCamera.cat([woodscape_camera("FV", 128, 96), woodscape_camera("RV", 128, 96)])
    return {
        "fisheye": sample_pair(fisheye_batch, seed=0),
        "pinhole": sample_pair(kitti_camera(208, 64), seed=0),
        "static fisheye": sample_pair(woodscape_camera("FV", 160, 120), seed=1, moving_objects=False),
    }


def static_and_visible(pair: FramePair) -> torch.Tensor:
    """``B×1×H×W``: pixels with a true range (not sky), not on a moving object, and seen by the source camera
    (the source's own range at the projection equals the moved point's range, within 5 %)."""
    visible = visible_in_source(pair.range_map, pair.range_prev, pair.T_prev_from_current, pair.camera)
    return (pair.range_map > 0) & ~pair.moving.unsqueeze(1) & visible


@pytest.mark.parametrize("kind", ["fisheye", "pinhole"])
def test_true_range_and_pose_reconstruct_the_rendered_street(street_pairs, kind):
    pair = street_pairs[kind]
    judged = static_and_visible(pair)
    reconstructed, valid = view_synthesis(
        pair.image_prev, pair.range_map, pair.T_prev_from_current, pair.camera
    )
    for b in range(pair.image.shape[0]):  # every camera of the batch, each with its own intrinsics
        mask = (judged & valid)[b]
        assert mask.float().mean() > 0.5
        assert colour_error(reconstructed, pair.image)[b][mask].mean() < 0.03
    # The warp is what makes the error small: without motion it is clearly larger on the same pixels.
    still, _ = view_synthesis(
        pair.image_prev, pair.range_map, torch.eye(4).expand_as(pair.T_prev_from_current), pair.camera
    )
    mask = judged & valid
    assert (
        colour_error(still, pair.image)[mask].mean()
        > 2 * colour_error(reconstructed, pair.image)[mask].mean()
    )


def test_moving_objects_are_what_the_static_warp_gets_wrong(street_pairs):
    # The moving masks and the occlusion test are the right exclusions: outside them the error is small,
    # on moving objects (where there are enough of them) it is larger.
    pair = street_pairs["pinhole"]
    reconstructed, valid = view_synthesis(
        pair.image_prev, pair.range_map, pair.T_prev_from_current, pair.camera
    )
    error = colour_error(reconstructed, pair.image)
    moving = pair.moving.unsqueeze(1) & valid & (pair.range_map > 0)
    # The precondition is asserted, not skipped on: a skip would silently turn this test off.
    assert moving.sum() >= 50, f"the seeded pair must show moving objects, got {int(moving.sum())} pixels"
    assert error[moving].mean() > error[static_and_visible(pair) & valid].mean()


def test_pose_is_recovered_from_the_photometric_error_on_the_rendered_street(street_pairs):
    pair = street_pairs["static fisheye"]
    T_recovered = recover_pose(pair.image_prev, pair.image, pair.range_map, pair.camera)
    translation_cm, rotation_deg = pose_error(T_recovered, pair.T_prev_from_current)
    assert translation_cm < 1.0 and rotation_deg < 0.1, (translation_cm, rotation_deg)


def test_bad_camera_batch_and_sampling_mode_are_named():
    from syndist.geometry import back_project, view_synthesis

    camera = PinholeCamera(torch.tensor([50.0, 50.0]), 50.0, 15.5, 11.5, 32, 24)  # a batch of 2
    depth = torch.full((3, 1, 24, 32), 4.0)
    with pytest.raises(ValueError, match=r"^camera: expected a batch of 3 \(or 1\), got 2$"):
        back_project(depth, camera)
    one = PinholeCamera(50.0, 50.0, 15.5, 11.5, 32, 24)
    with pytest.raises(ValueError, match="^mode: expected 'bilinear' or 'nearest', got 'bicubic'$"):
        view_synthesis(torch.rand(1, 3, 24, 32), depth[:1], torch.eye(4)[None], one, mode="bicubic")
