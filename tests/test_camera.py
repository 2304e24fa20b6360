"""syndist.camera and syndist.validation (chapter 01, appendices B and C), against independent references.

References: closed forms (the equidistant lens, a cubic's root), OpenCV's Kannala-Brandt fisheye model
(``cv2.fisheye``), kornia's pinhole projection, ``numpy.roots``, ``cv2.Rodrigues``, image resampling by
OpenCV (for the pixel-centre mapping of crop and resize), torch.autograd.gradcheck (finite differences), and
autograd's own derivative of the formula for the hand-written Jacobian of the fused projection.
"""

from __future__ import annotations

import json
import math

import cv2
import kornia
import numpy as np
import pytest
import torch

from syndist import camera as camera_module
from syndist import camera_opencv
from syndist.camera import (
    THETA_CAP,
    FisheyeCamera,
    PinholeCamera,
    fisheye_project,
    pose_from_quaternion,
    quaternion_from_rotation,
    rho,
    rotation_from_quaternion,
    theta_max_of,
)
from syndist.lens import fisheye_project_autograd, invert_rho
from syndist.validation import check_finite, check_floating, check_positive, check_shape, check_size

PIXEL_ATOL = 1e-2  # the course's bar: the camera matches the formulas to 1e-2 px

FV = {
    "extrinsic": {
        "quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
        "translation": [3.7484, 0.0, 0.66017],
    },
    "intrinsic": {
        "aspect_ratio": 1.0,
        "cx_offset": 3.942,
        "cy_offset": -3.093,
        "height": 966.0,
        "k1": 339.749,
        "k2": -31.988,
        "k3": 48.275,
        "k4": -7.201,
        "model": "radial_poly",
        "poly_order": 4,
        "width": 1280.0,
    },
    "name": "FV",
}
K_FV = [339.749, -31.988, 48.275, -7.201]


def fv_camera(dtype=torch.float64) -> FisheyeCamera:
    return FisheyeCamera.from_woodscape(FV, dtype=dtype)


def mixed_batch(dtype=torch.float64) -> FisheyeCamera:
    """Three cameras with different intrinsics, one image size (like WoodScape's twenty calibrations)."""
    return FisheyeCamera(
        torch.tensor([K_FV, [330.0, -20.0, 40.0, -6.0], [300.0, 0.0, 0.0, -20.0]], dtype=dtype),
        cx=torch.tensor([643.442, 640.1, 630.0], dtype=dtype),
        cy=torch.tensor([479.407, 485.0, 470.5], dtype=dtype),
        aspect_ratio=torch.tensor([1.0, 1.02, 0.97], dtype=dtype),
        width=1280,
        height=966,
    )


def directions(theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Unit vectors at angle θ from +z and azimuth φ, N → 3×N."""
    return torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()])


def error_message(function, *args, **kwargs) -> str:
    with pytest.raises(ValueError) as error:
        function(*args, **kwargs)
    return str(error.value)


# -- validation ----------------------------------------------------------------------------------------------


def test_check_shape_messages():
    assert error_message(check_shape, "points", torch.zeros(2, 4, 10), "B×3×N") == (
        "points: expected B×3×N, got 2×4×10"
    )
    assert (
        error_message(check_shape, "points", torch.zeros(3, 10), "B×3×N")
        == "points: expected B×3×N, got 3×10"
    )
    assert error_message(check_shape, "x", torch.tensor(1.0), "B") == "x: expected B, got a scalar"
    assert error_message(check_shape, "points", [1, 2], "B×3×N") == "points: expected a tensor, got list"
    sizes = check_shape("points", torch.zeros(2, 3, 10), "B×3×N")
    assert sizes == {"B": 2, "N": 10}
    assert check_shape("valid", torch.zeros(2, 10, dtype=torch.bool), "B×N", sizes) == sizes
    assert error_message(check_shape, "valid", torch.zeros(3, 10), "B×N", sizes) == (
        "valid: expected B×N with B=2, N=10, got 3×10"
    )
    # The same letter twice in one pattern must be one size; '*' is any size.
    assert error_message(check_shape, "K", torch.zeros(1, 3, 4), "B×N×N") == "K: expected B×N×N, got 1×3×4"
    assert check_shape("x", torch.zeros(5, 7), "*×7") == {}
    with pytest.raises(ValueError, match="pattern: expected sizes joined by '×'"):
        check_shape("x", torch.zeros(1, 2), "B x 2")


def test_value_checks_messages():
    assert error_message(check_positive, "width", -3) == "width: expected > 0, got -3"
    assert error_message(check_positive, "aspect_ratio", torch.tensor([1.0, -1.0])) == (
        "aspect_ratio: expected > 0, got -1 at index (1,)"
    )
    assert error_message(check_positive, "f", float("nan")) == "f: expected > 0, got nan"
    assert error_message(check_finite, "k", torch.tensor([[1.0, 2.0, float("nan"), 4.0]])) == (
        "k: expected finite values, got nan at index (0, 2)"
    )
    assert error_message(check_finite, "t", float("inf")) == "t: expected finite values, got inf"
    assert error_message(check_floating, "points", torch.zeros(1, 3, 2, dtype=torch.int64)) == (
        "points: expected a floating-point tensor, got torch.int64"
    )
    assert check_size("width", 1280.0) == 1280 and check_size("width", torch.tensor(7)) == 7
    for bad in (0, -1, 12.5, "12", True, float("nan")):
        assert error_message(check_size, "width", bad) == f"width: expected an integer > 0, got {bad!r}"
    check_positive("ok", torch.tensor([1e-9, 3.0]))
    check_finite("ok", torch.tensor([0.0, -1e30]))


def test_validation_is_reexported_from_camera():
    assert camera_module.check_shape is check_shape and camera_module.check_positive is check_positive


# -- the lens model ------------------------------------------------------------------------------------------


def test_projection_matches_the_woodscape_formula():
    camera = fv_camera()
    points = torch.randn(1, 3, 500, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 5
    pixels, _ = camera.project(points)
    x, y, z = points[0].numpy()
    chi = np.hypot(x, y)
    theta = np.arctan2(chi, z)
    radius = sum(K_FV[i] * theta ** (i + 1) for i in range(4))
    cx, cy = 1280 / 2 - 0.5 + 3.942, 966 / 2 - 0.5 - 3.093  # CONTRIBUTING.md: pixel (0, 0) is a pixel centre
    np.testing.assert_allclose(pixels[0, 0].numpy(), radius * x / chi + cx, atol=PIXEL_ATOL, rtol=0)
    np.testing.assert_allclose(pixels[0, 1].numpy(), radius * y / chi + cy, atol=PIXEL_ATOL, rtol=0)


def test_equidistant_lens_closed_form_both_ways():
    f, cx, cy = 250.0, 255.5, 127.5
    camera = FisheyeCamera(torch.tensor([[f, 0.0, 0.0, 0.0]]), cx, cy, 1.0, 512, 256)
    theta = torch.linspace(0.0, math.radians(120), 50)
    phi = torch.linspace(-math.pi, math.pi, 50)
    pixels, valid = camera.project(directions(theta, phi)[None] * 3.0)
    assert valid.all()
    expected_u = cx + f * theta * torch.cos(phi)
    expected_v = cy + f * theta * torch.sin(phi)
    torch.testing.assert_close(pixels[0, 0], expected_u, atol=PIXEL_ATOL, rtol=0)
    torch.testing.assert_close(pixels[0, 1], expected_v, atol=PIXEL_ATOL, rtol=0)
    rays = camera.unproject(torch.stack([expected_u, expected_v])[None])
    angle = torch.atan2(rays[0, :2].norm(dim=0), rays[0, 2])
    torch.testing.assert_close(angle, theta, atol=1e-6, rtol=0)


@pytest.mark.parametrize("k3", [0.0, 48.275, -25.0])
def test_agrees_with_opencv_kannala_brandt(k3: float):
    """With k2 = k4 = 0, ρ = k1(θ + (k3/k1)θ³): OpenCV's fisheye model with f = k1, D = (k3/k1, 0, 0, 0).

    OpenCV, like this course, puts pixel (0, 0) at the centre of the top-left pixel, so cx and cy are passed
    unchanged. cv2.fisheye uses θ = atan(r) on z-normalised points, so only z > 0 (θ < 90°) is compared.
    """
    k1, aspect, cx, cy = 339.749, 1.1, 643.442, 479.407
    camera = FisheyeCamera(torch.tensor([[k1, 0.0, k3, 0.0]], dtype=torch.float64), cx, cy, aspect, 1280, 966)
    generator = torch.Generator().manual_seed(2)
    theta = torch.rand(400, generator=generator, dtype=torch.float64) * math.radians(85)
    phi = torch.rand(400, generator=generator, dtype=torch.float64) * 2 * math.pi
    points = directions(theta, phi) * (1 + 9 * torch.rand(400, generator=generator, dtype=torch.float64))
    pixels, _ = camera.project(points[None])
    K = np.array([[k1, 0, cx], [0, k1 * aspect, cy], [0, 0, 1]])
    D = np.array([k3 / k1, 0.0, 0.0, 0.0])
    reference, _ = cv2.fisheye.projectPoints(points.T.numpy()[:, None, :], np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(pixels[0].T.numpy(), reference[:, 0, :], atol=PIXEL_ATOL, rtol=0)
    # And back: OpenCV's undistortPoints gives z-normalised coordinates tan θ·(cos φ, sin φ). It clamps the
    # distorted angle θ_d = ρ/f to π/2, so only pixels with θ_d < π/2 − 0.05 are compared.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    undistorted = cv2.fisheye.undistortPoints(reference, K, D, criteria=criteria)[:, 0, :]
    rays = camera.unproject(torch.from_numpy(reference[:, 0, :].T.copy())[None])[0]
    theta_d = (rho(theta[None], camera.k) / k1)[0].numpy()
    compared = theta_d < math.pi / 2 - 0.05
    assert compared.sum() > 200
    np.testing.assert_allclose(
        (rays[:2] / rays[2]).T.numpy()[compared], undistorted[compared], atol=1e-6, rtol=1e-6
    )


def test_theta_max_is_the_first_root_of_the_derivative_or_the_cap():
    # ρ' = 300 − 80θ³ vanishes at θ = (300/80)^(1/3) = 1.554 rad; FV's ρ' stays positive beyond the cap.
    k = torch.tensor([[300.0, 0.0, 0.0, -20.0], K_FV, [300.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    theta_max = theta_max_of(k)
    torch.testing.assert_close(
        theta_max[0], torch.tensor((300 / 80) ** (1 / 3), dtype=torch.float64), atol=1e-9, rtol=0
    )
    assert theta_max[1] == theta_max[2] == THETA_CAP
    # Independent: numpy's roots of ρ' for the first camera.
    roots = np.roots([-80.0, 0.0, 0.0, 300.0])
    real = min(r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0)
    assert abs(theta_max[0].item() - real) < 1e-9


def test_invert_rho_against_numpy_roots():
    k = torch.tensor([K_FV], dtype=torch.float64)
    theta_max = theta_max_of(k)
    radii = torch.linspace(0.5, 1000.0, 60, dtype=torch.float64)
    theta = invert_rho(radii[None], k, theta_max)[0]
    for r, t in zip(radii.tolist(), theta.tolist()):
        roots = np.roots([K_FV[3], K_FV[2], K_FV[1], K_FV[0], -r])
        expected = min(x.real for x in roots if abs(x.imag) < 1e-9 and x.real >= 0)
        assert abs(t - expected) < 1e-10, (r, t, expected)
    # float32 meets the 1e-6 rad requirement
    theta32 = invert_rho(radii[None].float(), k.float(), theta_max.float())[0]
    assert (theta32.double() - theta).abs().max() < 1e-6


@pytest.mark.parametrize(
    "k", [K_FV, [330.0, -20.0, 40.0, -6.0], [300.0, 0.0, 0.0, -20.0], [200.0, 30.0, -5.0, 0.0]]
)
def test_round_trip_over_the_whole_field_of_view(k):
    camera = FisheyeCamera(torch.tensor([k], dtype=torch.float64), 640.3, 480.7, 1.05, 1280, 966)
    theta_max = camera.theta_max.item()
    generator = torch.Generator().manual_seed(3)
    theta = torch.cat(
        [
            torch.rand(2000, generator=generator, dtype=torch.float64) * theta_max,
            torch.tensor([0.0, 1e-9, theta_max * (1 - 1e-9)], dtype=torch.float64),
        ]
    )
    phi = torch.rand(theta.shape[0], generator=generator, dtype=torch.float64) * 2 * math.pi
    rays = directions(theta, phi)[None]
    distance = 0.5 + 20 * torch.rand(theta.shape[0], generator=generator, dtype=torch.float64)
    pixels, valid = camera.project(rays * distance)
    assert valid.all()
    back = camera.unproject(pixels)
    torch.testing.assert_close(back.norm(dim=1), torch.ones_like(distance)[None], atol=1e-12, rtol=0)
    assert (back - rays).norm(dim=1).max() < 1e-6  # radians, the accuracy the course asks of rays()
    # pixels → rays → pixels over the whole image, in float32 as used in training
    camera32 = camera.to(dtype=torch.float32)
    grid = camera32.pixel_grid()[:, :, ::97]
    again, _ = camera32.project(camera32.unproject(grid) * 7.0)
    inside = camera32.fov_mask().reshape(1, -1)[:, ::97]
    assert (again - grid).abs().amax(dim=1)[inside].max() < PIXEL_ATOL


def test_float32_unprojection_accuracy():
    camera32 = fv_camera(torch.float32)
    rays32 = camera32.rays().double()
    rays64 = fv_camera(torch.float64).rays()
    assert (rays32 - rays64).norm(dim=1).max() < 1e-6


def test_points_outside_the_field_of_view_are_invalid():
    camera = FisheyeCamera(torch.tensor([[300.0, 0.0, 0.0, -20.0]]), 320.0, 240.0, 1.0, 640, 480)
    theta_max = camera.theta_max.item()
    theta = torch.tensor([0.0, theta_max - 1e-3, theta_max + 1e-3, math.pi])
    points = directions(theta, torch.zeros(4))[None]
    points = torch.cat([points, torch.zeros(1, 3, 1)], dim=2)  # and the origin, which has no direction
    _, valid = camera.project(points)
    assert valid.tolist() == [[True, True, False, False, False]]


def test_fov_mask_marks_pixels_beyond_the_lens():
    camera = FisheyeCamera(torch.tensor([[100.0, 0.0, 0.0, 0.0]]), 255.5, 127.5, 1.0, 512, 256)
    mask = camera.fov_mask()[0, 0]
    v, u = torch.meshgrid(torch.arange(256.0), torch.arange(512.0), indexing="ij")
    expected = torch.hypot(u - 255.5, v - 127.5) <= 100.0 * THETA_CAP
    assert torch.equal(mask, expected)


def test_max_angle_limits_the_field_of_view():
    """An equidistant lens (ρ = 100·θ) told it sees 95° at most: the pixels beyond 100 px × 95° are outside
    the mask and unproject to the ray at 95°, the points beyond 95° are invalid; the default is the cap."""
    k = torch.tensor([[100.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    limit = math.radians(95.0)
    camera = FisheyeCamera(k, 255.5, 127.5, 1.0, 512, 256, max_angle=limit)
    assert camera.theta_max.item() == pytest.approx(limit, abs=1e-15)
    assert FisheyeCamera(k, 255.5, 127.5, 1.0, 512, 256).theta_max.item() == pytest.approx(THETA_CAP, abs=1e-12)
    v, u = torch.meshgrid(torch.arange(256.0, dtype=torch.float64), torch.arange(512.0, dtype=torch.float64),
                          indexing="ij")
    radius = torch.hypot(u - 255.5, v - 127.5)
    assert torch.equal(camera.fov_mask()[0, 0], radius <= 100.0 * limit)
    theta = torch.atan2(camera.rays()[0, :2].norm(dim=0), camera.rays()[0, 2])
    torch.testing.assert_close(theta, (radius / 100.0).clamp(max=limit), atol=1e-9, rtol=0)
    angles = torch.tensor([0.3, limit - 1e-6, limit + 1e-6, 2.0], dtype=torch.float64)
    _, valid = camera.project(directions(angles, torch.full((4,), 0.4, dtype=torch.float64))[None])
    assert valid.tolist() == [[True, True, False, False]]
    # a limit beyond the polynomial's own (the first root of ρ', or the cap) changes nothing
    wide = FisheyeCamera(torch.tensor([K_FV, [300.0, 0.0, 0.0, -20.0]]), 640.0, 480.0, 1.0, 1280, 966,
                         max_angle=torch.tensor([3.0, 3.0]))
    torch.testing.assert_close(wide.theta_max, theta_max_of(wide.k))
    assert error_message(FisheyeCamera, k, 1.0, 1.0, 1.0, 64, 64, None, 0.0) == (
        "max_angle: expected > 0, got 0 at index (0,)"
    )
    assert error_message(FisheyeCamera, k, 1.0, 1.0, 1.0, 64, 64, None, torch.ones(2)) == (
        "max_angle: expected B with B=1, got 2"
    )


def test_max_angle_survives_select_cat_to_crop_resize_and_woodscape_files(tmp_path):
    expected = torch.tensor([math.radians(95.0), math.radians(100.0)], dtype=torch.float64)
    limited = FisheyeCamera(torch.tensor([K_FV, [330.0, -20.0, 40.0, -6.0]], dtype=torch.float64), 640.0, 480.0,
                            1.0, 1280, 966, max_angle=expected)
    both = FisheyeCamera.cat([limited, fv_camera()])
    torch.testing.assert_close(both.max_angle, torch.cat([expected, torch.tensor([THETA_CAP], dtype=torch.float64)]))
    torch.testing.assert_close(both.theta_max[:2], expected)
    torch.testing.assert_close(limited[1].theta_max, expected[1:])
    torch.testing.assert_close(limited.to(dtype=torch.float32).theta_max, expected.float())
    for transformed in (limited.resize(320, 240), limited.crop(100, 50, 640, 480)):
        torch.testing.assert_close(transformed.theta_max, expected)
    # the mask of a resized camera is the resized mask: the same image circle, in the new pixels
    small = limited.resize(640, 483)
    assert abs(int(small.fov_mask().sum()) - int(limited.fov_mask().sum()) / 4) < 0.01 * int(small.fov_mask().sum())
    # a WoodScape file carries a limited field of view (and only a limited one) back
    calibration = limited.to_woodscape(1)
    assert calibration["intrinsic"]["max_angle"] == pytest.approx(math.radians(100.0), abs=1e-15)
    path = tmp_path / "00000_FV.json"
    path.write_text(json.dumps(calibration))
    again = FisheyeCamera.from_woodscape(path, dtype=torch.float64)
    torch.testing.assert_close(again.theta_max, expected[1:])
    assert torch.equal(again.fov_mask(), limited[1].fov_mask())
    assert "max_angle" not in fv_camera().to_woodscape()["intrinsic"]
    assert "max_angle" not in fv_camera(torch.float32).to_woodscape()["intrinsic"]
    calibration["intrinsic"]["max_angle"] = -1.0
    path.write_text(json.dumps(calibration))
    assert error_message(FisheyeCamera.from_woodscape, path) == f"{path}: intrinsic.max_angle: expected > 0, got -1"


# -- differentiability ---------------------------------------------------------------------------------------


def awkward_points(camera: FisheyeCamera, n: int = 12, seed: int = 4) -> torch.Tensor:
    """B×3×(n + 7) float64 points: random ones, and for every camera the places where a projection breaks:
    exactly on the optical axis, a hair off it (1e-9 and 1e-30 m), at z = 0 (θ = 90°), behind the camera, and
    1e-6 rad inside and outside the edge of its field of view."""
    generator = torch.Generator().manual_seed(seed)
    B = camera.batch_size
    points = torch.randn(B, 3, n, dtype=torch.float64, generator=generator) * 3
    points[:, 2] += 1.5
    special = torch.tensor(
        [[0.0, 0.0, 2.0], [1e-9, 0.0, 2.0], [0.0, -1e-30, 3.0], [1.0, 0.5, 0.0], [-2.0, 1.0, -0.3]],
        dtype=torch.float64,
    ).T.expand(B, 3, 5)
    edges = [
        directions(camera.theta_max.double() + delta, torch.full((B,), 0.7, dtype=torch.float64)).T[..., None]
        for delta in (-1e-6, 1e-6)
    ]
    return torch.cat([points, special, 2.0 * edges[0], 2.0 * edges[1]], dim=2)


def test_gradcheck_project_in_points_and_intrinsics():
    # A mixed batch whose third lens has θ_max = 89° (a root of ρ'), so its field-of-view edge is a real edge.
    camera = mixed_batch()
    points = awkward_points(camera).requires_grad_(True)
    pixels, valid = camera.project(points)
    assert valid[:, 12:15].all() and valid[:, 17].all() and not valid[:, 18].any()  # axis, near it; the edge
    assert valid[:2, 15].all() and not valid[2, 15]  # θ = 90°: inside two lenses, outside the third
    assert torch.autograd.gradcheck(lambda p: camera.project(p)[0], (points,))

    def project_with(k, cx, cy, aspect_ratio):
        return FisheyeCamera(k, cx, cy, aspect_ratio, 1280, 966).project(points.detach())[0]

    intrinsics = [
        t.clone().requires_grad_(True) for t in (camera.k, camera.cx, camera.cy, camera.aspect_ratio)
    ]
    assert torch.autograd.gradcheck(project_with, intrinsics)


def test_fused_projection_agrees_with_autograd_through_the_formula():
    """The hand-derived Jacobian of FisheyeProjection against autograd's derivative of the same formula."""
    camera = mixed_batch()
    points = awkward_points(camera, n=200, seed=11)
    upstream = torch.randn(
        3, 2, points.shape[2], dtype=torch.float64, generator=torch.Generator().manual_seed(12)
    )
    results = []
    for project in (fisheye_project, fisheye_project_autograd):
        leaves = [t.clone().requires_grad_(True) for t in (points, camera.k, camera.cx, camera.cy)]
        aspect_ratio = camera.aspect_ratio.clone().requires_grad_(True)
        pixels, valid = project(*leaves, aspect_ratio, camera.theta_max)
        (pixels * upstream).sum().backward()
        results.append((pixels.detach(), valid, [t.grad for t in (*leaves, aspect_ratio)]))
    (fused, fused_valid, fused_grads), (reference, reference_valid, reference_grads) = results
    torch.testing.assert_close(fused, reference, atol=1e-9, rtol=0)
    assert torch.equal(fused_valid, reference_valid)
    for name, got, expected in zip(["points", "k", "cx", "cy", "aspect_ratio"], fused_grads, reference_grads):
        assert torch.isfinite(got).all(), name
        torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-9, msg=name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_is_finite_where_it_has_no_limit(dtype):
    # The origin and the axis behind the camera (θ = 180°) have no pixel: invalid, but never NaN or Inf, in
    # the values or in the gradients of the points and the intrinsics.
    camera = mixed_batch(dtype)
    for point in ([0.0, 0.0, 0.0], [0.0, 0.0, -2.0], [1e-9, 0.0, -2.0], [0.0, -1e-30, -5.0]):
        points = (
            torch.tensor(point, dtype=dtype).reshape(1, 3, 1).expand(3, 3, 1).clone().requires_grad_(True)
        )
        k = camera.k.clone().requires_grad_(True)
        pixels, valid = FisheyeCamera(k, camera.cx, camera.cy, camera.aspect_ratio, 1280, 966).project(points)
        (pixels * torch.tensor([0.3, -0.7], dtype=dtype)[None, :, None]).sum().backward()
        assert not valid.any(), point
        assert torch.isfinite(pixels).all() and torch.isfinite(points.grad).all(), point
        assert torch.isfinite(k.grad).all(), point


def test_gradients_are_finite_on_the_optical_axis():
    camera = fv_camera()
    points = torch.tensor([[[0.0, 1e-30], [0.0, 0.0], [3.0, 3.0]]], dtype=torch.float64, requires_grad=True)
    pixels, _ = camera.project(points)
    pixels.sum().backward()
    assert torch.isfinite(pixels).all() and torch.isfinite(points.grad).all()
    # ∂u/∂x = k1/z on the axis (ρ ≈ k1 θ, θ ≈ χ/z)
    assert abs(points.grad[0, 0, 0].item() - K_FV[0] / 3.0) < 1e-6
    centre = torch.stack([camera.cx, camera.cy], dim=1)[..., None].clone().requires_grad_(True)  # 1×2×1
    ray = camera.unproject(centre)
    ray.sum().backward()
    assert torch.isfinite(centre.grad).all()
    torch.testing.assert_close(ray[0, :, 0], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_gradcheck_unproject_in_pixels():
    camera = mixed_batch()
    pixels = torch.tensor([[[100.0, 640.0, 1000.0], [50.0, 480.0, 900.0]]] * 3, dtype=torch.float64)
    pixels.requires_grad_(True)
    assert torch.autograd.gradcheck(camera.unproject, (pixels,))


# -- batches -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_mixed_batch_equals_each_camera_alone(batch: int):
    cameras = mixed_batch().select(slice(0, batch))
    points = torch.randn(batch, 3, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(5)) * 4
    pixels, valid = cameras.project(points)
    rays = cameras.rays()
    assert rays.shape == (batch, 3, 966, 1280)
    for i in range(batch):
        alone = FisheyeCamera(cameras.k[i], cameras.cx[i], cameras.cy[i], cameras.aspect_ratio[i], 1280, 966)
        p, m = alone.project(points[i : i + 1])
        torch.testing.assert_close(pixels[i : i + 1], p, atol=1e-9, rtol=0)
        assert torch.equal(valid[i : i + 1], m)
        torch.testing.assert_close(
            rays[i : i + 1, :, ::61, ::61], alone.rays()[:, :, ::61, ::61], atol=1e-12, rtol=0
        )


def test_rays_equal_unproject_of_the_pixel_grid_and_are_cached():
    camera = mixed_batch(torch.float32)
    rays = camera.rays()
    assert camera.rays() is rays
    expected = camera.unproject(camera.pixel_grid()).reshape(3, 3, 966, 1280)
    torch.testing.assert_close(rays, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(rays.norm(dim=1), torch.ones(3, 966, 1280), atol=1e-6, rtol=0)
    # pixel_grid is row-major: (u, v) of pixel (row 1, column 0) is (0, 1)
    assert camera.pixel_grid()[0, :, 1280].tolist() == [0.0, 1.0]


def test_broadcasting_one_camera_over_several_point_sets():
    camera = fv_camera()
    points = torch.randn(3, 3, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    pixels, _ = camera.project(points)
    assert pixels.shape == (3, 2, 10)
    torch.testing.assert_close(pixels[2:], camera.project(points[2:])[0])
    assert camera.unproject(pixels).shape == (3, 3, 10)


def test_cat_select_and_to():
    a, b = fv_camera(), mixed_batch()
    both = FisheyeCamera.cat([a, b])
    assert both.batch_size == len(both) == 4 and both.range_kind == "distance"
    torch.testing.assert_close(both[1].k, b[0].k)
    torch.testing.assert_close(both.select([3, 0]).cx, torch.stack([b.cx[2], a.cx[0]]))
    torch.testing.assert_close(both[-1].k, b.k[2:])
    torch.testing.assert_close(both.extrinsic[0], a.extrinsic[0])
    torch.testing.assert_close(both.extrinsic[1], torch.eye(4, dtype=torch.float64))
    single = both.to(dtype=torch.float32)
    assert single.dtype == torch.float32 and single.k.dtype == torch.float32 and single.device.type == "cpu"
    assert single.extrinsic.dtype == torch.float32 and both.dtype == torch.float64


# -- crop and resize -----------------------------------------------------------------------------------------


def blob_image(u0: float, v0: float, width: int, height: int, sigma: float = 3.0) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))


def centroid(image: np.ndarray) -> tuple[float, float]:
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return float((image * u).sum() / image.sum()), float((image * v).sum() / image.sum())


def test_pixel_centre_mapping_agrees_with_image_resampling():
    """u' = (u − left + 0.5)·sx − 0.5 is where a feature lands when the image itself is cropped and resized.

    Independent of the camera code: a Gaussian blob drawn at a sub-pixel position, cropped by slicing and
    resized by OpenCV (area averaging), has its centroid at the mapped position.
    """
    u0, v0, left, top = 101.3, 77.6, 40, 30
    image = blob_image(u0, v0, 256, 192)
    crop = image[top : top + 128, left : left + 160]
    small = cv2.resize(crop, (40, 32), interpolation=cv2.INTER_AREA)  # sx = 40/160, sy = 32/128
    sx, sy = 40 / 160, 32 / 128
    expected = ((u0 - left + 0.5) * sx - 0.5, (v0 - top + 0.5) * sy - 0.5)
    assert np.allclose(centroid(small), expected, atol=2e-3)
    pinhole = PinholeCamera(200.0, 200.0, u0, v0, 256, 192).crop(left, top, 160, 128).resize(40, 32)
    pixel, _ = pinhole.project(torch.tensor([[[0.0], [0.0], [1.0]]]))  # the principal point
    assert np.allclose(pixel[0, :, 0].numpy(), expected, atol=1e-9)


@pytest.mark.parametrize("model", ["fisheye", "pinhole"])
def test_crop_and_resize_against_projecting_in_the_original(model: str):
    if model == "fisheye":
        camera = mixed_batch()
    else:
        camera = PinholeCamera(
            torch.tensor([500.0, 520.0], dtype=torch.float64),
            torch.tensor([480.0, 510.0]),
            torch.tensor([639.5, 645.0]),
            torch.tensor([483.0, 470.0]),
            1280,
            966,
        )
    generator = torch.Generator().manual_seed(7)
    points = torch.randn(camera.batch_size, 3, 200, dtype=torch.float64, generator=generator)
    points[:, 2] = points[:, 2].abs() + 0.5
    pixels, valid = camera.project(points)
    left, top, width, height = 128, 64, 1024, 768
    cropped = camera.crop(left, top, width, height)
    expected = pixels - torch.tensor([left, top], dtype=torch.float64)[None, :, None]
    got, got_valid = cropped.project(points)
    torch.testing.assert_close(got, expected, atol=PIXEL_ATOL, rtol=0)
    assert torch.equal(got_valid, valid)
    # Anisotropic resize: sx = 512/1024, sy = 256/768; the aspect goes into the intrinsics.
    resized = cropped.resize(512, 256)
    sx, sy = 512 / 1024, 256 / 768
    scale = torch.tensor([sx, sy], dtype=torch.float64)[None, :, None]
    torch.testing.assert_close(
        resized.project(points)[0], (expected + 0.5) * scale - 0.5, atol=PIXEL_ATOL, rtol=0
    )
    assert (resized.width, resized.height) == (512, 256) and resized.rays().shape[-2:] == (256, 512)
    # And back: the resized camera's rays are the original camera's rays at the mapped pixels.
    grid = resized.pixel_grid()[:, :, ::37]
    original_pixels = (
        (grid + 0.5) / scale - 0.5 + torch.tensor([left, top], dtype=torch.float64)[None, :, None]
    )
    torch.testing.assert_close(resized.unproject(grid), camera.unproject(original_pixels), atol=1e-9, rtol=0)
    if model == "fisheye":
        torch.testing.assert_close(resized.k, camera.k * sx)
        torch.testing.assert_close(resized.aspect_ratio, camera.aspect_ratio * sy / sx)


# -- pinhole -------------------------------------------------------------------------------------------------


def test_pinhole_agrees_with_kornia():
    fx, fy, cx, cy = (
        torch.tensor([720.0, 700.0]),
        torch.tensor([710.0, 705.0]),
        torch.tensor([620.5, 600.0]),
        torch.tensor([187.0, 180.0]),
    )
    camera = PinholeCamera(fx, fy, cx, cy, 1242, 375)
    assert camera.range_kind == "depth"
    points = torch.randn(2, 3, 50, generator=torch.Generator().manual_seed(8))
    points[:, 2] = points[:, 2].abs() + 1.0
    pixels, valid = camera.project(points)
    assert valid.all()
    K = camera.K
    reference = kornia.geometry.camera.project_points(points.transpose(1, 2), K[:, None])  # B×N×2
    torch.testing.assert_close(pixels.transpose(1, 2), reference, atol=PIXEL_ATOL, rtol=0)
    depth = points[:, 2:3].transpose(1, 2)  # B×N×1
    back = kornia.geometry.camera.unproject_points(reference, depth, K[:, None])  # B×N×3
    rays = camera.unproject(pixels)
    torch.testing.assert_close(rays[:, 2], torch.ones(2, 50))
    torch.testing.assert_close((rays * points[:, 2:3]).transpose(1, 2), back, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(PinholeCamera.from_matrix(K, 1242, 375).K, K)


def test_pinhole_points_behind_are_invalid_and_finite():
    camera = PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480)
    points = torch.tensor(
        [[[1.0, 1.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0], [2.0, -2.0, 0.0, 1e-9]]], requires_grad=True
    )
    pixels, valid = camera.project(points)
    assert valid.tolist() == [[True, False, False, False]]
    pixels.sum().backward()
    assert torch.isfinite(pixels).all() and torch.isfinite(points.grad).all()
    rays = camera.rays()
    assert rays.shape == (1, 3, 480, 640) and torch.all(rays[:, 2] == 1)
    torch.testing.assert_close(rays[0, :2, 240, 320], torch.zeros(2))


# -- WoodScape files -----------------------------------------------------------------------------------------


def test_from_woodscape_reads_intrinsics_and_extrinsic(tmp_path):
    path = tmp_path / "00000_FV.json"
    path.write_text(json.dumps(FV))
    camera = FisheyeCamera.from_woodscape(path)
    assert camera.batch_size == 1 and (camera.width, camera.height) == (1280, 966)
    assert camera.dtype == torch.float32
    torch.testing.assert_close(camera.cx, torch.tensor([1280 / 2 - 0.5 + 3.942]))
    torch.testing.assert_close(camera.cy, torch.tensor([966 / 2 - 0.5 - 3.093]))
    torch.testing.assert_close(FisheyeCamera.from_woodscape(str(path)).k, camera.k)
    # Extrinsic: rotation of the quaternion (x, y, z, w), checked against OpenCV's Rodrigues formula.
    x, y, z, w = FV["extrinsic"]["quaternion"]
    angle = 2 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    axis = np.array([x, y, z]) / math.sqrt(x * x + y * y + z * z)
    rotation, _ = cv2.Rodrigues(axis * angle)
    np.testing.assert_allclose(camera.extrinsic[0, :3, :3].numpy(), rotation, atol=1e-6)
    np.testing.assert_allclose(camera.extrinsic[0, :3, 3].numpy(), FV["extrinsic"]["translation"], atol=1e-6)
    # Camera → vehicle: the optical axis points forward (+x) and down (−z) in the ISO 8855 vehicle frame.
    forward = camera.extrinsic[0, :3, 2]
    assert forward[0] > 0.9 and forward[2] < -0.3


def test_to_woodscape_round_trip():
    camera = fv_camera()
    again = FisheyeCamera.from_woodscape(camera.to_woodscape(name="FV"), dtype=torch.float64)
    for name in ("k", "cx", "cy", "aspect_ratio", "extrinsic"):
        torch.testing.assert_close(getattr(again, name), getattr(camera, name), atol=1e-12, rtol=0)
    q = torch.tensor(FV["extrinsic"]["quaternion"], dtype=torch.float64)
    torch.testing.assert_close(quaternion_from_rotation(rotation_from_quaternion(q)), q * torch.sign(q[3]))
    for seed in range(5):  # every branch of Shepperd's method
        q = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        q = q / q.norm() * torch.sign(q[3])
        torch.testing.assert_close(quaternion_from_rotation(rotation_from_quaternion(q)), q)
    for axis in range(3):  # rotations by 180° have w = 0
        q = torch.zeros(4, dtype=torch.float64)
        q[axis] = 1.0
        torch.testing.assert_close(
            rotation_from_quaternion(quaternion_from_rotation(rotation_from_quaternion(q))),
            rotation_from_quaternion(q),
        )
    pose = pose_from_quaternion(q, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert pose[3].tolist() == [0.0, 0.0, 0.0, 1.0]


def calibration_with(change) -> dict:
    data = json.loads(json.dumps(FV))
    change(data)
    return data


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["intrinsic"].pop("k3"), "missing key 'intrinsic.k3'"),
        (lambda d: d.pop("intrinsic"), "missing key 'intrinsic'"),
        (lambda d: d["extrinsic"].pop("quaternion"), "missing key 'extrinsic.quaternion'"),
        (
            lambda d: d["intrinsic"].update(model="kannala"),
            "intrinsic.model: expected 'radial_poly', got 'kannala'",
        ),
        (lambda d: d["intrinsic"].update(poly_order=5), "intrinsic.poly_order: expected 4, got 5"),
        (lambda d: d["intrinsic"].update(width=0), "intrinsic.width: expected an integer > 0, got 0"),
        (lambda d: d["intrinsic"].update(height=-966), "intrinsic.height: expected an integer > 0, got -966"),
        (
            lambda d: d["intrinsic"].update(width=1280.5),
            "intrinsic.width: expected an integer > 0, got 1280.5",
        ),
        (lambda d: d["intrinsic"].update(k2=float("nan")), "intrinsic.k2: expected finite values, got nan"),
        (lambda d: d["intrinsic"].update(k1=-1.0), "intrinsic.k1: expected > 0, got -1"),
        (lambda d: d["intrinsic"].update(aspect_ratio=0.0), "intrinsic.aspect_ratio: expected > 0, got 0"),
        (lambda d: d["intrinsic"].update(k4="7"), "intrinsic.k4: expected a number, got '7'"),
        (
            lambda d: d["extrinsic"].update(quaternion=[0, 0, 0, 0]),
            "extrinsic.quaternion: expected a non-zero",
        ),
        (
            lambda d: d["extrinsic"].update(translation=[1.0, 2.0]),
            "extrinsic.translation: expected a list of 3 numbers, got [1.0, 2.0]",
        ),
        (
            lambda d: d["extrinsic"].update(translation=[1.0, float("inf"), 0.0]),
            "extrinsic.translation[1]: expected finite values, got inf",
        ),
    ],
)
def test_from_woodscape_errors_name_the_file_and_the_key(tmp_path, change, message):
    path = tmp_path / "00042_MVL.json"
    path.write_text(
        json.dumps(calibration_with(change))
    )  # json writes NaN/Infinity literals, as Python reads
    text = error_message(FisheyeCamera.from_woodscape, path)
    assert text.startswith(f"{path}: ") and message in text, text
    assert error_message(FisheyeCamera.from_woodscape, calibration_with(change)).startswith(
        "calibration dict: "
    )


def test_from_woodscape_accepts_a_file_without_model_key():
    data = calibration_with(lambda d: (d["intrinsic"].pop("model"), d["intrinsic"].pop("poly_order")))
    torch.testing.assert_close(FisheyeCamera.from_woodscape(data).k, fv_camera(torch.float32).k)


def test_from_woodscape_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such.json: no such calibration file"):
        FisheyeCamera.from_woodscape(tmp_path / "no_such.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{ not json")
    assert error_message(FisheyeCamera.from_woodscape, broken).startswith(f"{broken}: not valid JSON")
    assert error_message(FisheyeCamera.from_woodscape, 42) == (
        "calib: expected a dict or the path of a WoodScape JSON file, got int"
    )


# -- bad input at the boundary -------------------------------------------------------------------------------


def test_bad_points_and_pixels():
    camera = mixed_batch()
    assert error_message(camera.project, torch.zeros(2, 4, 10)) == "points: expected B×3×N, got 2×4×10"
    assert error_message(camera.project, torch.zeros(3, 10)) == "points: expected B×3×N, got 3×10"
    assert error_message(camera.project, torch.zeros(2, 3, 10, dtype=torch.float64)) == (
        "points: expected B×3×N with B=3 (one per camera) or B=1, got 2×3×10"
    )
    assert error_message(camera.unproject, torch.zeros(3, 3, 10)) == "pixels: expected B×2×N, got 3×3×10"
    assert error_message(camera.project, torch.zeros(3, 3, 4, dtype=torch.int64)) == (
        "points: expected a floating-point tensor, got torch.int64"
    )
    assert error_message(camera.project, np.zeros((3, 3, 4))) == "points: expected a tensor, got ndarray"
    pinhole = PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480)
    assert error_message(pinhole.project, torch.zeros(1, 2, 5)) == "points: expected B×3×N, got 1×2×5"


def test_bad_constructor_arguments():
    k = torch.tensor([K_FV])
    assert (
        error_message(FisheyeCamera, torch.zeros(2, 3), 1.0, 1.0, 1.0, 64, 64) == "k: expected B×4, got 2×3"
    )
    assert error_message(FisheyeCamera, torch.tensor([[0.0, 1, 1, 1]]), 1.0, 1.0, 1.0, 64, 64) == (
        "k1: expected > 0, got 0 at index (0,)"
    )
    assert error_message(FisheyeCamera, torch.tensor([[1.0, float("nan"), 1, 1]]), 1.0, 1.0, 1.0, 64, 64) == (
        "k: expected finite values, got nan at index (0, 1)"
    )
    assert (
        error_message(FisheyeCamera, k, 1.0, 1.0, -1.0, 64, 64)
        == "aspect_ratio: expected > 0, got -1 at index (0,)"
    )
    assert (
        error_message(FisheyeCamera, k, torch.zeros(2), 1.0, 1.0, 64, 64) == "cx: expected B with B=1, got 2"
    )
    assert error_message(FisheyeCamera, k, 1.0, 1.0, 1.0, 0, 64) == "width: expected an integer > 0, got 0"
    assert error_message(FisheyeCamera, k, 1.0, 1.0, 1.0, 64, 64, torch.eye(3)) == (
        "extrinsic: expected B×4×4 with B=1, got 3×3"
    )
    assert (
        error_message(PinholeCamera, 0.0, 500.0, 320.0, 240.0, 640, 480)
        == "fx: expected > 0, got 0 at index (0,)"
    )
    camera = fv_camera()
    assert error_message(camera.crop, 1.5, 0, 10, 10) == "left: expected an integer (pixels), got 1.5"
    assert error_message(camera.crop, 0, 0, 0, 10) == "width: expected an integer > 0, got 0"
    assert error_message(camera.resize, 640, -1) == "height: expected an integer > 0, got -1"
    assert error_message(FisheyeCamera.cat, [camera, camera.resize(640, 483)]) == (
        "cameras: expected one image size, 1280×966, got 640×483"
    )
    assert error_message(FisheyeCamera.cat, [camera, PinholeCamera(1.0, 1.0, 1.0, 1.0, 1280, 966)]) == (
        "cameras: expected FisheyeCamera objects, got PinholeCamera"
    )
    assert error_message(camera.select, 1) == "index: expected -1 ≤ index < 1, got 1"
    assert (
        error_message(camera.to, dtype=torch.int32)
        == "dtype: expected a floating-point dtype, got torch.int32"
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda_matches_cpu():
    camera = mixed_batch(torch.float32)
    gpu = camera.to("cuda")
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.rays().cpu(), camera.rays(), atol=1e-6, rtol=0)
    points = torch.randn(3, 3, 100, generator=torch.Generator().manual_seed(9))
    torch.testing.assert_close(
        gpu.project(points.cuda())[0].cpu(), camera.project(points)[0], atol=1e-3, rtol=0
    )


# -- the synthetic rig -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw, pitch", [(0.0, 0.0), (90.0, 40.0), (-90.0, 40.0), (180.0, 22.0), (33.0, -10.0)])
def test_mount_rotation_points_the_optical_axis_where_yaw_and_pitch_say(yaw, pitch):
    R = camera_module.mount_rotation(yaw, pitch)
    # independent: the optical axis from spherical angles, the x axis level (no vehicle-z component)
    a, p = math.radians(yaw), math.radians(pitch)
    axis = torch.tensor([math.cos(p) * math.cos(a), math.cos(p) * math.sin(a), -math.sin(p)], dtype=torch.float64)
    assert torch.allclose(R[:, 2], axis, atol=1e-12, rtol=0)
    assert abs(float(R[2, 0])) < 1e-12  # camera x is level
    assert float(R[2, 1]) <= 1e-12  # camera y (image down) points down, never up
    assert torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert math.isclose(float(torch.linalg.det(R)), 1.0, abs_tol=1e-12)


def test_mount_rotation_reproduces_the_real_front_camera():
    """The real FV mount, from WoodScape's quaternion, is yaw ≈ 0 and 23.4° down (to 0.6°)."""
    real = rotation_from_quaternion(torch.tensor(FV["extrinsic"]["quaternion"], dtype=torch.float64))
    angle = torch.acos(((real.T @ camera_module.mount_rotation(0.0, 23.4)).trace() - 1) / 2)
    assert math.degrees(float(angle)) < 0.6


def test_every_synthetic_rig_is_the_one_of_the_camera_module():
    """The scenes' calibrations mount MVL, MVR and RV exactly where ``SYNTHETIC_MOUNTS`` says (one rig)."""
    from syndist.woodscape import WOODSCAPE_CALIBRATIONS, woodscape_camera

    assert set(camera_module.SYNTHETIC_MOUNTS) == set(WOODSCAPE_CALIBRATIONS) - {"FV"}
    for name, (yaw, pitch, position) in camera_module.SYNTHETIC_MOUNTS.items():
        extrinsic = woodscape_camera(name).extrinsic[0].double()
        a, p = math.radians(yaw), math.radians(pitch)
        axis = torch.tensor([math.cos(p) * math.cos(a), math.cos(p) * math.sin(a), -math.sin(p)], dtype=torch.float64)
        assert torch.allclose(extrinsic[:3, 2], axis, atol=1e-6, rtol=0), name
        assert torch.allclose(extrinsic[:3, 3], torch.tensor(position, dtype=torch.float64), atol=1e-6, rtol=0), name
        assert WOODSCAPE_CALIBRATIONS[name]["extrinsic"]["translation"] == list(position), name


# -- non-finite input: not rejected, masked (project) or propagated (unproject) --------------------------------
NAN, INF = float("nan"), float("inf")
NON_FINITE_POINTS = [(NAN, 0.0, 1.0), (1.0, NAN, 1.0), (0.0, 0.0, NAN), (INF, 0.0, 1.0), (0.0, 0.0, INF),
                     (INF, 0.0, INF), (-INF, 0.0, 1.0), (1.0, 1.0, -INF)]


def _with_finite_points(dtype):
    g = torch.Generator().manual_seed(3)
    finite = torch.randn(1, 3, 6, generator=g, dtype=dtype) + torch.tensor([0.0, 0.0, 2.0], dtype=dtype)[None, :, None]
    bad = torch.tensor(NON_FINITE_POINTS, dtype=dtype).T[None]
    return finite, torch.cat([finite, bad], dim=2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("model", ["fisheye", "fisheye autograd", "pinhole"])
def test_points_with_nan_or_inf_are_invalid_and_leave_the_others_alone(model, dtype):
    fisheye = FisheyeCamera.from_woodscape(FV, dtype=dtype)
    pinhole = PinholeCamera(300.0, 300.0, 320.0, 240.0, 640, 480).to(dtype=dtype)
    if model == "fisheye autograd":
        def project(points):
            return fisheye_project_autograd(points, *fisheye._params(1, dtype, points.device))
    else:
        project = (fisheye if model == "fisheye" else pinhole).project
    finite, mixed = _with_finite_points(dtype)
    pixels_alone, valid_alone = project(finite)
    pixels, valid = project(mixed)
    assert not valid[0, 6:].any()  # every point with a NaN or infinite coordinate is reported invalid
    assert torch.equal(valid[0, :6], valid_alone[0]) and valid_alone.all()
    assert torch.equal(pixels[..., :6], pixels_alone)  # no effect on the finite points


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pixels_with_nan_or_inf_give_nan_rays_without_an_error(dtype):
    pixels = torch.tensor([[[NAN, 10.0, INF, -INF, 400.0], [5.0, NAN, 5.0, 5.0, 300.0]]], dtype=dtype)
    for camera in (FisheyeCamera.from_woodscape(FV, dtype=dtype),
                   PinholeCamera(300.0, 300.0, 320.0, 240.0, 640, 480).to(dtype=dtype)):
        rays = camera.unproject(pixels)
        assert torch.isnan(rays[0, :, 0]).any() and torch.isnan(rays[0, :, 1]).any()
        assert (~torch.isfinite(rays[0, :, 2:4])).any(dim=0).all()
        assert torch.equal(rays[..., 4:], camera.unproject(pixels[..., 4:]))  # the finite pixel is untouched


def test_the_papers_crop_and_downscale_keep_the_aspect_ratio():
    """1024×512 cut from WoodScape's 1280×966, then halved to 512×256 (the paper's input): an isotropic scale,
    so a = 1 stays, k halves, and the principal point maps by the pixel-centre rule, written out here."""
    fv = FisheyeCamera.from_woodscape(FV, dtype=torch.float64)
    left, top = 133, 104
    small = fv.crop(left, top, 1024, 512).resize(512, 256)
    assert (small.width, small.height) == (512, 256)
    assert float(small.aspect_ratio) == 1.0
    assert torch.allclose(small.k, fv.k / 2, atol=0, rtol=1e-15)
    cx, cy = 1280 / 2 - 0.5 + 3.942, 966 / 2 - 0.5 - 3.093
    assert math.isclose(float(small.cx), (cx - left + 0.5) / 2 - 0.5, abs_tol=1e-12)
    assert math.isclose(float(small.cy), (cy - top + 0.5) / 2 - 0.5, abs_tol=1e-12)
    squashed = fv.resize(512, 256)  # the whole image instead: anisotropic, into the aspect ratio
    assert math.isclose(float(squashed.aspect_ratio), (256 / 966) / (512 / 1280), rel_tol=1e-12)


# -- the messages of the calibration readers and of select, each triggered -------------------------------------
def test_opencv_matrices_of_the_wrong_shape_are_named():
    for K, shape in ((np.zeros((2, 3)), "2×3"), (np.eye(3)[:, :, None], "3×3×1"), (np.ones(9), "9")):
        assert error_message(FisheyeCamera.from_opencv_fisheye, K, np.zeros(4), 64, 48) == (
            f"K: expected a 3×3 camera matrix, got shape {shape}"
        )


@pytest.mark.parametrize("name, text, reason", [
    ("broken.yaml", "K: [1, 2", "Parsing error"),
    ("empty.yaml", "", "Assertion failed"),
    ("notes.txt", "a calibration, I promise", "Only collections as YAML streams are supported"),
])
def test_a_file_opencv_cannot_read_is_named(tmp_path, name, text, reason):
    from syndist.camera_opencv import read_opencv_fisheye

    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    message = error_message(read_opencv_fisheye, path)
    assert message.startswith(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON): OpenCV("), message
    assert reason in message


def test_a_storage_opencv_does_not_open_is_named(tmp_path, monkeypatch):
    """Older OpenCV versions return an unopened storage instead of raising (5.1 raises for every file tried
    above): the reader says the same."""
    from syndist.camera_opencv import read_opencv_fisheye

    class Unopened:
        def __init__(self, *args):
            pass

        def isOpened(self):  # noqa: N802 - OpenCV's name
            return False

    path = tmp_path / "calibration.yaml"
    path.write_text("%YAML:1.0\n", encoding="utf-8")
    monkeypatch.setattr(camera_opencv.cv2, "FileStorage", Unopened)
    assert error_message(read_opencv_fisheye, path) == f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON)"


def test_woodscape_files_that_are_not_an_object_or_hold_a_non_number_are_named(tmp_path):
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]", encoding="utf-8")
    assert error_message(FisheyeCamera.from_woodscape, listed) == f"{listed}: expected a JSON object, got list"
    data = calibration_with(lambda d: d["extrinsic"].update(quaternion=[0.5, "0.5", 0.5, 0.5]))
    assert error_message(FisheyeCamera.from_woodscape, data) == (
        "calibration dict: extrinsic.quaternion[1]: expected a number, got '0.5'"
    )


def test_an_empty_selection_of_cameras_is_named():
    batch = mixed_batch()
    assert error_message(batch.select, []) == (
        f"index: expected a non-empty selection of {batch.batch_size} cameras, got []"
    )
    none = torch.zeros(batch.batch_size, dtype=torch.bool)
    assert error_message(batch.select, none).startswith(
        f"index: expected a non-empty selection of {batch.batch_size} cameras, got tensor([False"
    )


@pytest.mark.parametrize("change, message", [
    ({"K": "[300.0, 0.0, 63.5, 0.0, 300.0, 47.5, 0.0, 0.0]"},
     "K: expected a 3×3 camera matrix (9 numbers), got 8 numbers"),
    ({"K": "[300.0, zero, 63.5, 0.0, 300.0, 47.5, 0.0, 0.0, 1.0]"},
     "K: expected numbers, got a sequence of something else"),
    ({"K": "three hundred"}, "K: expected a matrix or a list of numbers"),
    ({"K": "{ rows: 3 }"}, "K: expected a matrix or a list of numbers"),
    ({"image_width": "640.5"}, "image_width: expected a positive whole number of pixels, got [640.5]"),
    ({"image_height": "0"}, "image_height: expected a positive whole number of pixels, got [0.0]"),
    ({"K": "[-300.0, 0.0, 63.5, 0.0, 300.0, 47.5, 0.0, 0.0, 1.0]"},
     "K: expected positive focal lengths fx = K[0][0], fy = K[1][1], got -300.0, 300.0"),
])
def test_opencv_calibration_values_are_named_with_file_and_key(tmp_path, change, message):
    from syndist.camera_opencv import read_opencv_fisheye

    values = {"K": "[300.0, 0.0, 63.5, 0.0, 300.0, 47.5, 0.0, 0.0, 1.0]", "D": "[0.0, 0.0, 0.0, 0.0]",
              "image_width": "128", "image_height": "96", **change}
    path = tmp_path / "calibration.yaml"
    path.write_text("%YAML:1.0\n---\n" + "".join(f"{k}: {v}\n" for k, v in values.items()), encoding="utf-8")
    assert error_message(read_opencv_fisheye, path) == f"{path}: {message}"


def test_an_empty_list_of_cameras_is_named():
    assert error_message(FisheyeCamera.cat, []) == "cameras: expected at least one camera, got an empty list"


def test_a_number_that_is_not_one_is_named():
    assert error_message(check_positive, "lr", "fast") == "lr: expected a number, got str 'fast'"
    assert error_message(check_finite, "scale", None) == "scale: expected a number, got NoneType None"


def test_an_opencv_file_without_d_or_with_a_bad_extrinsic_is_named(tmp_path):
    from syndist.camera_opencv import read_opencv_fisheye

    head = ("%YAML:1.0\n---\nK: [300.0, 0.0, 63.5, 0.0, 300.0, 47.5, 0.0, 0.0, 1.0]\n"
            "image_width: 128\nimage_height: 96\n")
    without_d = tmp_path / "without_d.yaml"
    without_d.write_text(head, encoding="utf-8")
    assert error_message(read_opencv_fisheye, without_d) == (
        f"{without_d}: missing key 'D' (or 'distortion_coefficients', 'dist_coeffs')"
    )
    extrinsic = tmp_path / "extrinsic.yaml"
    extrinsic.write_text(head + "D: [0.0, 0.0, 0.0, 0.0]\nextrinsic: [1.0, 0.0, 0.0]\n", encoding="utf-8")
    assert error_message(read_opencv_fisheye, extrinsic) == (
        f"{extrinsic}: extrinsic: expected a 4×4 matrix, got 3 numbers"
    )
