"""OpenCV fisheye calibrations: the WoodScape fit against cv2.fisheye's own projection, and the file readers."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from syndist.camera import FisheyeCamera, LensFitError, kannala_brandt_radius, read_opencv_fisheye, write_opencv_fisheye
from syndist.scenes import woodscape_camera

# A typical 512×512 fisheye calibration (about 195° field of view, mild distortion), as cv2.fisheye.calibrate
# returns for such a lens.
K_TYPICAL = np.array([[190.978, 0.0, 254.932], [0.0, 190.973, 256.897], [0.0, 0.0, 1.0]])
D_TYPICAL = np.array([0.0034824, 0.00071503, -0.0020532, 0.00020294])


def _rays_and_pixels(camera: FisheyeCamera) -> tuple[np.ndarray, np.ndarray]:
    camera = camera.to(dtype=torch.float64)
    return camera.rays().reshape(3, -1).T.numpy(), camera.pixel_grid()[0].T.numpy()


def _kannala_brandt_project(rays: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """OpenCV's fisheye formula written out with atan2, valid behind the image plane too (N×3 → N×2)."""
    chi = np.hypot(rays[:, 0], rays[:, 1])
    theta = np.arctan2(chi, rays[:, 2])
    theta_d = theta * (1 + D[0] * theta**2 + D[1] * theta**4 + D[2] * theta**6 + D[3] * theta**8)
    return np.stack([K[0, 2] + K[0, 0] * theta_d * rays[:, 0] / chi, K[1, 2] + K[1, 1] * theta_d * rays[:, 1] / chi], 1)


def test_typical_lens_within_half_a_pixel_of_opencv_projection():
    camera = FisheyeCamera.from_opencv_fisheye(K_TYPICAL, D_TYPICAL, 512, 512)
    rays, pixels = _rays_and_pixels(camera)
    front = rays[:, 2] > 0.02  # cv2.fisheye.projectPoints uses atan(χ/z): points in front of the image plane
    projected, _ = cv2.fisheye.projectPoints(rays[front][None], np.zeros(3), np.zeros(3), K_TYPICAL, D_TYPICAL)
    assert np.abs(projected[0] - pixels[front]).max() < 0.5
    # beyond 90°, the same formula by hand; the report's figure is the largest over the whole image
    everywhere = np.linalg.norm(_kannala_brandt_project(rays, K_TYPICAL, D_TYPICAL) - pixels, axis=1)
    assert everywhere.max() < 0.5
    assert camera.fit_report.max_error == pytest.approx(everywhere.max(), abs=0.01)
    assert camera.fit_report.ok and camera.fit_report.outside == 0


def test_aspect_ratio_and_principal_point_carry_over():
    K = K_TYPICAL.copy()
    K[1, 1] *= 1.1  # fy ≠ fx
    K[0, 2], K[1, 2] = 250.0, 262.5
    camera = FisheyeCamera.from_opencv_fisheye(K, D_TYPICAL, 512, 512)
    assert float(camera.aspect_ratio[0]) == pytest.approx(1.1 * 190.973 / 190.978, rel=1e-6)
    assert (float(camera.cx[0]), float(camera.cy[0])) == (250.0, 262.5)
    rays, pixels = _rays_and_pixels(camera)
    front = rays[:, 2] > 0.02
    projected, _ = cv2.fisheye.projectPoints(rays[front][None], np.zeros(3), np.zeros(3), K, D_TYPICAL)
    assert np.abs(projected[0] - pixels[front]).max() < 0.6


def test_lens_the_polynomial_cannot_follow_is_refused_with_its_report():
    K = np.array([[165.0, 0, 319.5], [0, 165.0, 241.0], [0, 0, 1]])
    with pytest.raises(LensFitError, match="cannot follow") as caught:
        FisheyeCamera.from_opencv_fisheye(K, [0.0, 0.0, 0.0, 0.03], 640, 483)
    assert caught.value.report.max_error > 5
    accepted = FisheyeCamera.from_opencv_fisheye(K, [0.0, 0.0, 0.0, 0.03], 640, 483, max_error=math.inf)
    assert accepted.fit_report.max_error == pytest.approx(caught.value.report.max_error)


def test_woodscape_camera_to_opencv_matches_its_own_projection():
    camera = woodscape_camera("FV", 320, 240)
    K, D, report = camera.to_opencv_fisheye()
    rays, pixels = _rays_and_pixels(camera)
    inside = camera.fov_mask().reshape(-1).numpy()
    error = np.linalg.norm(_kannala_brandt_project(rays[inside], K, D) - pixels[inside], axis=1)
    assert report.max_error == pytest.approx(error.max(), abs=0.01)
    assert error.max() < 0.5  # 1.2 px at 1280×966: a quarter of it at a quarter of the size
    assert K[1, 1] / K[0, 0] == pytest.approx(float(camera.aspect_ratio[0]))


def test_kannala_brandt_radius_is_the_opencv_polynomial():
    theta = np.linspace(0, 1.5, 7)
    d = [0.1, -0.02, 0.003, -0.0004]
    expected = theta + d[0] * theta**3 + d[1] * theta**5 + d[2] * theta**7 + d[3] * theta**9
    np.testing.assert_allclose(kannala_brandt_radius(theta, d), expected, rtol=1e-14, atol=0)


@pytest.mark.parametrize("D, message", [([0.1, 0.0, 0.0], "expected the 4 coefficients"),
                                        ([0.1, 0.0, 0.0, 0.0, 0.0], "pinhole")])
def test_wrong_number_of_coefficients(D, message):
    with pytest.raises(ValueError, match=message):
        FisheyeCamera.from_opencv_fisheye(K_TYPICAL, D, 512, 512)


def test_skew_is_refused():
    K = K_TYPICAL.copy()
    K[0, 1] = 0.5
    with pytest.raises(ValueError, match="no skew"):
        FisheyeCamera.from_opencv_fisheye(K, D_TYPICAL, 512, 512)


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json"])
def test_calibration_files_round_trip(tmp_path, suffix):
    path = write_opencv_fisheye(tmp_path / f"calib{suffix}", K_TYPICAL, D_TYPICAL, 512, 512, np.eye(4))
    calibration = read_opencv_fisheye(path)
    np.testing.assert_array_equal(calibration["K"], K_TYPICAL)
    np.testing.assert_array_equal(calibration["D"], D_TYPICAL)
    assert (calibration["width"], calibration["height"]) == (512, 512)
    np.testing.assert_array_equal(calibration["extrinsic"], np.eye(4))
    camera = FisheyeCamera.from_opencv_file(path)
    assert camera.fit_report.max_error < 0.5


def test_ros_style_yaml_is_read(tmp_path):
    path = tmp_path / "ros.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 512\nimage_height: 512\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                    "  data: [" + ", ".join(str(v) for v in K_TYPICAL.ravel()) + "]\n"
                    "distortion_coefficients:\n  rows: 1\n  cols: 4\n  data: ["
                    + ", ".join(str(v) for v in D_TYPICAL) + "]\n", encoding="utf-8")
    calibration = read_opencv_fisheye(path)
    np.testing.assert_array_equal(calibration["K"], K_TYPICAL)
    assert calibration["extrinsic"] is None


def test_file_errors_name_the_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.yaml"):
        read_opencv_fisheye(tmp_path / "nothing.yaml")
    path = tmp_path / "no_d.json"
    path.write_text(json.dumps({"K": K_TYPICAL.ravel().tolist(), "image_width": 512, "image_height": 512}))
    with pytest.raises(ValueError, match=r"no_d.json: missing key 'D'"):
        read_opencv_fisheye(path)
    path = tmp_path / "five.json"
    path.write_text(json.dumps({"K": K_TYPICAL.ravel().tolist(), "D": [0.1, 0, 0, 0, 0], "image_width": 512,
                                "image_height": 512}))
    with pytest.raises(ValueError, match=r"five.json: D: expected the 4 coefficients .* got 5"):
        read_opencv_fisheye(path)
    path = tmp_path / "garbage.yaml"
    path.write_text("this is : not : opencv [")
    with pytest.raises(ValueError, match="garbage.yaml"):
        read_opencv_fisheye(path)
