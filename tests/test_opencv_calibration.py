"""OpenCV fisheye calibrations: the WoodScape fit against cv2.fisheye's own projection, and the file readers."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from syndist.camera import THETA_CAP, FisheyeCamera
from syndist.camera_opencv import (
    OPENCV_MAX_ANGLE,
    LensFitError,
    kannala_brandt_field_of_view,
    kannala_brandt_radius,
    read_opencv_fisheye,
    write_opencv_fisheye,
)
from syndist.woodscape import woodscape_camera

# A typical 512×512 fisheye calibration (mild distortion), as cv2.fisheye.calibrate returns for such a lens:
# its image circle of 190° is 2 × 312 px wide, its corners would be 115° off the axis.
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


def _angle_of_pixels(pixels: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """OpenCV's angle of incidence of pixels (N×2 → N, rad) by bisection on θ_d (increasing on [0, 0.8π]
    for the lenses here): an inverse that shares no code with the package's."""
    r = np.hypot((pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1])
    lo, hi = np.zeros_like(r), np.full_like(r, 0.8 * np.pi)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        below = kannala_brandt_radius(mid, D) < r
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _errors_within_the_field(camera: FisheyeCamera, K: np.ndarray, D: np.ndarray) -> tuple[float, float]:
    """The largest distance (px) between each pixel in the camera's field of view (its fov_mask) and OpenCV's
    projection of the pixel's ray: by ``cv2.fisheye.projectPoints`` for the rays in front of the image plane,
    and by the formula written out for all of them (it agrees with cv2 where both apply)."""
    rays, pixels = _rays_and_pixels(camera)
    inside = camera.fov_mask().reshape(-1).numpy()
    rays, pixels = rays[inside], pixels[inside]
    by_hand = _kannala_brandt_project(rays, K, D)
    front = rays[:, 2] > 0.02  # cv2.fisheye.projectPoints uses atan(χ/z): points in front of the image plane
    projected, _ = cv2.fisheye.projectPoints(rays[front][None], np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(by_hand[front], projected[0], atol=1e-6, rtol=0)
    return (float(np.linalg.norm(projected[0] - pixels[front], axis=1).max()),
            float(np.linalg.norm(by_hand - pixels, axis=1).max()))


def test_typical_lens_within_half_a_pixel_of_opencv_projection():
    camera = FisheyeCamera.from_opencv_fisheye(K_TYPICAL, D_TYPICAL, 512, 512)
    in_front, everywhere = _errors_within_the_field(camera, K_TYPICAL, D_TYPICAL)
    assert in_front < 0.5 and everywhere < 0.5
    # the report's figure is the largest over the field of view: 95°, the corners are beyond it
    assert camera.fit_report.max_error == pytest.approx(everywhere, abs=0.01)
    assert camera.fit_report.ok and camera.fit_report.max_angle == pytest.approx(math.radians(95.0), abs=1e-12)
    corners = np.array([[0.0, 0.0], [511.0, 0.0], [0.0, 511.0], [511.0, 511.0]])
    assert (_angle_of_pixels(corners, K_TYPICAL, D_TYPICAL) > math.radians(110)).all()
    assert not camera.fov_mask()[0, 0, [0, 0, -1, -1], [0, -1, 0, -1]].any()
    assert camera.fit_report.outside > 0 and "beyond it left out" in str(camera.fit_report)


# Wide lenses whose image circle of 190° lies inside the frame at the corners: several focal lengths and
# distortions (an equisolid lens, r = 2f·sin(θ/2), in the Kannala–Brandt terms of its Taylor series), at two
# sensor sizes. Fitted over the whole rectangle instead (up to 135°), the first four miss by 1.7 to 6.4 px at a
# corner and are refused; the measured errors of both fits are in the comments.
D_REAL = [0.0343, -0.0040, -0.0036, 0.0005]
D_BARREL = [-0.02, 0.004, -0.001, 0.0001]
D_MILD = [0.01, 0.002, -0.001, 0.0001]
D_EQUISOLID = [-1 / 24, 1 / 1920, -1 / 322560, 1 / 92897280]
WIDE_LENSES = [  # (f, width, height, D): measured error over the field of view, and over the rectangle
    (420.0, 1280, 960, D_REAL),  # 0.35 px (1.69 px at the corner (0, 959), θ = 112°)
    (380.0, 1280, 960, D_TYPICAL),  # 0.24 px (4.99 px)
    (330.0, 1280, 960, D_BARREL),  # 0.04 px (2.02 px)
    (520.0, 1920, 1080, D_TYPICAL),  # 0.34 px (6.42 px)
    (600.0, 1920, 1080, D_MILD),  # 0.18 px (0.40 px)
    (560.0, 1920, 1080, D_EQUISOLID),  # 0.01 px (0.14 px)
]


def _wide_K(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0.0, width / 2 - 0.5 + 4.2], [0.0, 1.003 * f, height / 2 - 0.5 - 3.1], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("f, width, height, D", WIDE_LENSES)
def test_wide_lens_is_fitted_over_its_field_of_view(f, width, height, D):
    K, D = _wide_K(f, width, height), np.array(D)
    corners = np.array([[0.0, 0.0], [width - 1.0, 0.0], [0.0, height - 1.0], [width - 1.0, height - 1.0]])
    assert (_angle_of_pixels(corners, K, D) > math.radians(95.0)).all()  # beyond a 190° field
    camera = FisheyeCamera.from_opencv_fisheye(K, D, width, height)
    report = camera.fit_report
    assert report.ok and report.max_angle == pytest.approx(OPENCV_MAX_ANGLE, abs=1e-12)
    in_front, everywhere = _errors_within_the_field(camera, K, D)
    assert in_front < 0.5 and everywhere < 0.5
    assert report.max_error == pytest.approx(everywhere, abs=0.01)
    # the pixels left out are those OpenCV's model puts beyond 95°, up to a rim as wide as the fit's error
    theta = _angle_of_pixels(camera.pixel_grid()[0].T.double().numpy(), K, D)
    inside = camera.fov_mask().reshape(-1).numpy()
    assert (theta[inside] <= math.radians(95.0) + 2e-3).all() and (theta[~inside] >= math.radians(95.0) - 2e-3).all()
    assert report.outside == int((theta > math.radians(95.0)).sum())
    assert report.pixels + report.outside == width * height
    assert not camera.fov_mask()[0, 0, [0, 0, -1, -1], [0, -1, 0, -1]].any()
    # points beyond the field of view are invalid, those within valid
    phi = torch.linspace(0, 2 * math.pi, 16, dtype=torch.float64)
    for angle, expected in ((94.0, True), (96.0, False)):
        points = torch.stack([math.sin(math.radians(angle)) * phi.cos(), math.sin(math.radians(angle)) * phi.sin(),
                              torch.full_like(phi, math.cos(math.radians(angle)))])[None]
        assert bool((camera.project(points)[1] == expected).all())


def test_fitting_the_whole_rectangle_refuses_the_wide_lens_its_field_of_view_accepts():
    f, width, height, D = WIDE_LENSES[0]
    K = _wide_K(f, width, height)
    with pytest.raises(LensFitError, match=r"at pixel \(0, 959\).*θ = 112\.\d°") as caught:
        FisheyeCamera.from_opencv_fisheye(K, D, width, height, max_angle=THETA_CAP)
    assert caught.value.report.max_error > 1.5 and caught.value.report.outside == 0
    assert FisheyeCamera.from_opencv_fisheye(K, D, width, height).fit_report.max_error < 0.4


def test_field_of_view_argument_and_the_turning_point_of_kannala_brandt():
    K, D = _wide_K(420.0, 1280, 960), np.array(D_REAL)
    default = FisheyeCamera.from_opencv_fisheye(K, D, 1280, 960)
    wider = FisheyeCamera.from_opencv_fisheye(K, D, 1280, 960, max_angle=math.radians(100.0))
    assert wider.fit_report.max_angle == pytest.approx(math.radians(100.0), abs=1e-12)
    assert int(wider.fov_mask().sum()) > int(default.fov_mask().sum())
    assert wider.fit_report.outside < default.fit_report.outside
    assert float(wider.theta_max[0]) == pytest.approx(math.radians(100.0), abs=1e-6)
    # θ_d = θ(1 − 0.15·θ²) turns back at θ = 1/√0.45 (85.4°), before 95°: the field of view ends there
    turning = 1 / math.sqrt(0.45)
    assert kannala_brandt_field_of_view([-0.15, 0.0, 0.0, 0.0]) == pytest.approx(turning, abs=1e-6)
    assert kannala_brandt_field_of_view([0.0, 0.0, 0.0, 0.0]) == OPENCV_MAX_ANGLE
    assert kannala_brandt_field_of_view([0.0, 0.0, 0.0, 0.0], max_angle=3.0) == THETA_CAP
    with pytest.raises(ValueError, match="max_angle"):
        FisheyeCamera.from_opencv_fisheye(K, D, 1280, 960, max_angle=0.0)


def test_wide_lens_round_trips_through_to_opencv_fisheye():
    """from_opencv_fisheye, then to_opencv_fisheye: the K, D that come back project the rays of the field of
    view where the original calibration does (cv2.fisheye.projectPoints in front of the image plane)."""
    f, width, height, D = WIDE_LENSES[0]
    K = _wide_K(f, width, height)
    camera = FisheyeCamera.from_opencv_fisheye(K, D, width, height, dtype=torch.float64)
    K_back, D_back, report = camera.to_opencv_fisheye(step=2)
    assert report.ok and report.max_angle == pytest.approx(OPENCV_MAX_ANGLE, abs=1e-6) and report.outside > 0
    rays, _ = _rays_and_pixels(camera)
    rays = rays[camera.fov_mask().reshape(-1).numpy() & (rays[:, 2] > 0.02)]
    original, _ = cv2.fisheye.projectPoints(rays[None], np.zeros(3), np.zeros(3), K, np.array(D))
    again, _ = cv2.fisheye.projectPoints(rays[None], np.zeros(3), np.zeros(3), K_back, D_back)
    assert np.linalg.norm(again[0] - original[0], axis=1).max() < 0.8  # two fits of 0.35 px and 0.3 px
    back = FisheyeCamera.from_opencv_fisheye(K_back, D_back, width, height)
    assert back.fit_report.ok and back.fit_report.max_angle == pytest.approx(OPENCV_MAX_ANGLE, abs=1e-12)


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


@pytest.mark.parametrize("f, width, height", [(165.0, 640, 483), (330.0, 1280, 960), (400.0, 1920, 1080)])
def test_lens_the_polynomial_cannot_follow_is_refused_with_its_report(f, width, height):
    """A strong θ⁹ term, which no fourth-order polynomial follows, even within the field of view."""
    K = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2], [0, 0, 1]])
    with pytest.raises(LensFitError, match=r"cannot follow.*field of view θ ≤ 95\.0°") as caught:
        FisheyeCamera.from_opencv_fisheye(K, [0.0, 0.0, 0.0, 0.03], width, height)
    assert caught.value.report.max_error > 5
    accepted = FisheyeCamera.from_opencv_fisheye(K, [0.0, 0.0, 0.0, 0.03], width, height, max_error=math.inf)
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


def test_no_pixel_within_the_field_of_view_is_refused():
    K = K_TYPICAL.copy()
    K[0, 2] = 5000.0  # the principal point far outside the image
    with pytest.raises(ValueError, match="no pixel of the 512×512 image lies within the field of view"):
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


def _write_raw(path, K, D, names=("K", "D")):
    """A calibration file written by cv2.FileStorage itself (write_opencv_fisheye refuses bad values)."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 512)
    storage.write("image_height", 512)
    storage.write(names[0], np.asarray(K, dtype=np.float64))
    storage.write(names[1], np.asarray(D, dtype=np.float64).reshape(1, 4))
    storage.release()
    return path


def _with(array, index, value):
    array = np.array(array, dtype=np.float64)
    array[index] = value
    return array


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json"])
@pytest.mark.parametrize("K, D, names, message", [
    (_with(K_TYPICAL, (0, 0), np.nan), D_TYPICAL, ("K", "D"), r"K: expected finite values, got nan at index \(0, 0\)"),
    (_with(K_TYPICAL, (1, 2), np.inf), D_TYPICAL, ("K", "D"), r"K: expected finite values, got inf at index \(1, 2\)"),
    (K_TYPICAL, _with(D_TYPICAL, 2, np.nan), ("K", "D"), r"D: expected finite values, got nan at index \(2,\)"),
    (_with(K_TYPICAL, (0, 1), 0.5), D_TYPICAL, ("K", "D"), r"K: expected \[\[fx, 0, cx\], \[0, fy, cy\], \[0, 0, 1\]\] "
                                                           r"\(no skew"),
    (_with(K_TYPICAL, (1, 1), -190.0), D_TYPICAL, ("K", "D"), r"K: expected positive focal lengths"),
    (_with(K_TYPICAL, (0, 0), np.nan), D_TYPICAL, ("camera_matrix", "distortion_coefficients"),
     r"camera_matrix: expected finite values, got nan at index \(0, 0\)"),
    (K_TYPICAL, _with(D_TYPICAL, 0, np.nan), ("camera_matrix", "distortion_coefficients"),
     r"distortion_coefficients: expected finite values, got nan at index \(0,\)"),
])
def test_bad_values_in_a_calibration_file_name_the_file_and_the_key(tmp_path, suffix, K, D, names, message):
    path = _write_raw(tmp_path / f"calib{suffix}", K, D, names)
    with pytest.raises(ValueError, match=f"calib\\{suffix}: {message}"):
        read_opencv_fisheye(path)
    with pytest.raises(ValueError, match=f"calib\\{suffix}: {message}"):
        FisheyeCamera.from_opencv_file(path)


def test_calibration_file_errors_of_the_fit_name_the_file(tmp_path):
    path = write_opencv_fisheye(tmp_path / "calib.yaml", K_TYPICAL, [0.0, 0.0, 0.0, 0.03], 512, 512)
    with pytest.raises(LensFitError, match=r"calib\.yaml: K, D: WoodScape's 4th-order polynomial cannot follow"):
        FisheyeCamera.from_opencv_file(path)
    path = write_opencv_fisheye(tmp_path / "calib.yaml", K_TYPICAL, D_TYPICAL, 512, 512)
    with pytest.raises(ValueError, match=r"calib\.yaml: max_angle: expected"):
        FisheyeCamera.from_opencv_file(path, max_angle=-1.0)
    camera = FisheyeCamera.from_opencv_file(path, max_angle=math.radians(100.0))
    assert camera.fit_report.max_angle == pytest.approx(math.radians(100.0), abs=1e-12)
