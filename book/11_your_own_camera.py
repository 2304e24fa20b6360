# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 11 · Your own camera: an OpenCV calibration, a recording, point clouds and ONNX
#
# SynDistNet learns distance from nothing but a video, the camera's calibration and the car's speed
# (Ravi Kumar et al., WACV 2021, Sec. 3.1: the view synthesis uses "the projection functions from
# FisheyeDistanceNet", and the scale comes from the vehicle's speed, Sec. 3.3). Nothing in it is tied to
# WoodScape's cameras — but everything in this course so far has been: the lens model of chapter 01 is
# WoodScape's fourth-order polynomial, and the readers of chapter 02 read WoodScape's folders. Whoever brings
# a fisheye camera of their own brings something else: an **OpenCV calibration** (`cv2.fisheye.calibrate`,
# the Kannala–Brandt model), an **mp4** and, if they are lucky, a log of the car's speed.
#
# This chapter closes that gap and opens the other end, the use of the distance the network predicts:
#
# 1. **The lens.** OpenCV's model has no exact WoodScape form; we fit one by least squares over the pixels
#    of the image, say how far it misses in pixels, and refuse a lens it cannot follow.
# 2. **The recording.** `syndist import` turns a video (or a folder of frames), a calibration file and a speed
#    log into a WoodScape-layout dataset that `syndist.data.WoodScapeDataset` reads unchanged.
# 3. **Point clouds.** Distance × ray is a point; through the extrinsic, a point in the car's frame.
# 4. **ONNX.** The network exported in standard operators and run by `onnxruntime`.
#
# A synthetic street (chapter 02) stands in for the reader's recording throughout, because it comes with the
# ground truth that lets every step be checked.

# %%
#| default_exp deploy
#| export
"""Your own camera (chapter 11): a recording imported into the WoodScape layout, point clouds, ONNX export.

* :func:`import_recording` (``syndist import``): a video or a folder of frames, an OpenCV fisheye calibration
  file and an optional speed log → a WoodScape-layout folder that :class:`syndist.data.WoodScapeDataset`
  reads.
* :func:`point_cloud` and :func:`write_ply`: distance maps as 3D points, in the camera or the vehicle frame.
* :func:`export_onnx` (``syndist export-onnx``): the inference network in standard ONNX operators.

The OpenCV calibration itself is handled by ``syndist.camera`` (``FisheyeCamera.from_opencv_fisheye``,
``FisheyeCamera.to_opencv_fisheye``, ``read_opencv_fisheye``), exported from the same chapter.
"""

from __future__ import annotations

# %%
#| hide
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.grading import check, compare

chapter_start = time.perf_counter()
torch.manual_seed(0)
np.random.seed(0)

# %% [markdown]
# ## 1 · An OpenCV fisheye calibration
#
# `cv2.fisheye` (Kannala and Brandt, PAMI 2006, in the form OpenCV implements) projects a point
# $\mathbf{X} = (x, y, z)$ by its angle of incidence $\theta = \operatorname{atan}(\chi / z)$,
# $\chi = \sqrt{x^2 + y^2}$, and its azimuth $\varphi$:
#
# $$\theta_d = \theta\,(1 + d_1\theta^2 + d_2\theta^4 + d_3\theta^6 + d_4\theta^8), \qquad
#   u = c_x + f_x\,\theta_d \cos\varphi, \qquad v = c_y + f_y\,\theta_d \sin\varphi.$$
#
# WoodScape's model (chapter 01) is
#
# $$\rho(\theta) = k_1\theta + k_2\theta^2 + k_3\theta^3 + k_4\theta^4, \qquad
#   u = c_x + \rho(\theta)\cos\varphi, \qquad v = c_y + a\,\rho(\theta)\sin\varphi.$$
#
# Both are radial: the same azimuth, a radius that depends on $\theta$ alone. Matching them term by term
# gives the aspect ratio $a = f_y / f_x$, the same principal point (both put pixel $(0, 0)$ at the centre of
# the top-left pixel), and a radius to match, $\rho(\theta) \approx f_x\,\theta_d(\theta)$. That last one has
# no exact solution: $f_x\theta_d$ has the odd powers $\theta, \theta^3, \ldots, \theta^9$, $\rho$ every
# power up to $\theta^4$. But $\rho$ is *linear* in $k$, so the best $k$ over the image is a least-squares
# problem. Over which angles, weighted how? We care about pixels, so: every pixel centre $p$ of the image
# gives its angle $\theta_p$ (inverting $\theta_d$, which increases over the lens's field of view), and a
# radial miss $\Delta\rho$ moves the pixel by $\Delta\rho\sqrt{\cos^2\varphi + a^2\sin^2\varphi}$. Hence
#
# $$k^\star = \arg\min_k \sum_{p \in \text{image}} w_p \left(\sum_{i=1}^4 k_i\theta_p^i - f_x\theta_d(\theta_p)\right)^2,
#   \qquad w_p = \cos^2\varphi_p + a^2\sin^2\varphi_p,$$
#
# the smallest sum of squared reprojection differences over the image, and the report gives the largest
# one, $\max_p \sqrt{w_p}\,|\rho(\theta_p) - f_x\theta_d(\theta_p)|$ in pixels. A camera whose largest
# difference exceeds a bound (1 px by default) is refused with an error that says where and by how much.
# The reverse, $f(\theta + d_1\theta^3 + \cdots + d_4\theta^9) \approx \rho(\theta)$, is linear in
# $(f, f d_1, \ldots, f d_4)$: the same least squares, for readers who take a WoodScape camera back to
# OpenCV.
#
# These functions extend `syndist.camera`: they are exported into that module from this chapter and
# attached to chapter 01's `FisheyeCamera` as its methods `from_opencv_fisheye`, `from_opencv_file` and
# `to_opencv_fisheye`, so the class stays defined in one place and its conversions are explained here,
# where they are needed.
# %%
#| hide
# what the exported cells below use from syndist.camera (in the package they live in that module)
from dataclasses import dataclass
from pathlib import Path

from syndist.camera import THETA_CAP, FisheyeCamera, rho, theta_max_of
from syndist.validation import check_finite, check_size, format_shape

# %%
#| export camera
# OpenCV's fisheye calibrations (chapter 11): Kannala–Brandt, fitted by the WoodScape polynomial and back.
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class LensFitReport:
    """How well one radial lens model follows another over the pixels of an image (see
    :func:`fisheye_from_opencv`, :meth:`FisheyeCamera.to_opencv_fisheye`).

    Attributes:
        max_error: the largest reprojection difference over the image's pixel centres (pixels): a pixel's ray
            through the source model, projected by the fitted one, lands this far from the pixel at most.
        rms_error: the root mean square of that difference over the same pixels (pixels).
        worst_pixel: (u, v) of the pixel where ``max_error`` is reached.
        theta_image: the largest angle of incidence that a pixel of the image sees (rad).
        pixels: pixel centres the fit used; outside: pixels beyond the source lens's field of view
            (past the turning point of its radius, or past ``THETA_CAP``), left out.
        monotonic: the fitted radius increases over [0, theta_image] (a lens model that turns back inside
            the image would give two angles one radius).
        bound: the largest ``max_error`` accepted (pixels).
    """

    max_error: float
    rms_error: float
    worst_pixel: tuple[float, float]
    theta_image: float
    pixels: int
    outside: int
    monotonic: bool
    bound: float

    @property
    def ok(self) -> bool:
        """The fit is within ``bound`` everywhere in the image and monotonic."""
        return self.monotonic and self.max_error <= self.bound

    def __str__(self) -> str:
        u, v = self.worst_pixel
        return (f"largest reprojection difference {self.max_error:.3f} px at pixel ({u:.0f}, {v:.0f}) "
                f"(RMS {self.rms_error:.3f} px, bound {self.bound:g} px) over {self.pixels} pixels up to "
                f"θ = {math.degrees(self.theta_image):.1f}°"
                + ("" if self.monotonic else "; the fitted radius turns back inside the image")
                + (f"; {self.outside} pixels beyond the lens's field of view left out" if self.outside else ""))


class LensFitError(ValueError):
    """A calibration that the other lens model cannot follow within the bound; ``report`` says by how much."""

    def __init__(self, message: str, report: LensFitReport):
        super().__init__(message)
        self.report = report


def kannala_brandt_radius(theta: np.ndarray, D) -> np.ndarray:
    """OpenCV's fisheye (Kannala–Brandt) distorted angle θ_d = θ(1 + d1·θ² + d2·θ⁴ + d3·θ⁶ + d4·θ⁸).

    The image radius is r = f·θ_d (pixels), as in ``cv2.fisheye.projectPoints``.

    Args:
        theta: angles of incidence (rad), any shape; D: the four coefficients d1..d4.
    """
    d1, d2, d3, d4 = (float(d) for d in D)
    t2 = theta * theta
    return theta * (1 + t2 * (d1 + t2 * (d2 + t2 * (d3 + t2 * d4))))


def _kannala_brandt_slope(theta: np.ndarray, D) -> np.ndarray:
    d1, d2, d3, d4 = (float(d) for d in D)
    t2 = theta * theta
    return 1 + t2 * (3 * d1 + t2 * (5 * d2 + t2 * (7 * d3 + t2 * 9 * d4)))


def _first_turn(slope, cap: float, samples: int = 4096) -> float:
    """The first angle in (0, cap] where ``slope`` (a function of θ) is ≤ 0, else ``cap`` (to 1e-6 rad)."""
    grid = np.linspace(0.0, cap, samples + 1)
    down = np.nonzero(slope(grid) <= 0)[0]
    if not len(down):
        return cap
    lo, hi = grid[down[0] - 1], grid[down[0]]
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if slope(np.array(mid)) > 0 else (lo, mid)
    return float(lo)


def _invert_increasing(radius, slope, r: np.ndarray, top: float) -> np.ndarray:
    """θ in [0, top] with radius(θ) = r for an increasing ``radius`` (a table, then three Newton steps)."""
    grid = np.linspace(0.0, top, 8193)
    theta = np.interp(r, radius(grid), grid)
    for _ in range(3):
        theta = np.clip(theta - (radius(theta) - r) / np.maximum(slope(theta), 1e-12), 0.0, top)
    return theta


def _image_offsets(width: int, height: int, cx: float, cy: float, step: int) -> tuple[np.ndarray, np.ndarray]:
    """u − cx and v − cy of every ``step``-th pixel centre (and the last row and column: the corners)."""
    u = np.unique(np.r_[np.arange(0, width, step), width - 1]).astype(np.float64)
    v = np.unique(np.r_[np.arange(0, height, step), height - 1]).astype(np.float64)
    du, dv = np.meshgrid(u - cx, v - cy)
    return du.ravel(), dv.ravel()


def _fit_report(residual: np.ndarray, gain: np.ndarray, du, dv, cx, cy, theta, outside: int, monotonic: bool,
                bound: float) -> LensFitReport:
    """The report of a radial fit whose radius misses by ``residual`` (pixels along the radius); ``gain`` is
    √(cos²φ + a²·sin²φ), the pixel length of a unit radial step in direction φ."""
    error = np.abs(residual) * gain
    worst = int(np.argmax(error))
    return LensFitReport(float(error[worst]), float(np.sqrt(np.mean(error**2))),
                         (float(du[worst] + cx), float(dv[worst] + cy)), float(theta.max()), int(error.size),
                         outside, monotonic, float(bound))


def _opencv_matrices(K, D) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    D = np.asarray(D, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected a 3×3 camera matrix, got shape {format_shape(K.shape)}")
    if D.size != 4:
        hint = " (5, 8 or more are cv2's pinhole distortion model, not cv2.fisheye)" if D.size >= 5 else ""
        raise ValueError(f"D: expected the 4 coefficients k1..k4 of cv2.fisheye, got {D.size}{hint}")
    D = D.reshape(4)
    check_finite("K", torch.from_numpy(K))
    check_finite("D", torch.from_numpy(D))
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K: expected positive focal lengths fx = K[0][0], fy = K[1][1], got {K[0, 0]}, {K[1, 1]}")
    if K[0, 1] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew: WoodScape's model has "
                         f"none), got {K.tolist()}")
    return K, D


def fit_woodscape_to_opencv(K, D, width: int, height: int, bound: float = 1.0, step: int = 1):
    """WoodScape's ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ fitted to an OpenCV fisheye calibration over an image.

    OpenCV maps a ray at angle θ, azimuth φ to u = cx + fx·θ_d(θ)·cos φ, v = cy + fy·θ_d(θ)·sin φ with
    θ_d = θ(1 + d1·θ² + d2·θ⁴ + d3·θ⁶ + d4·θ⁸); WoodScape to u = cx + ρ(θ)·cos φ, v = cy + a·ρ(θ)·sin φ.
    So a = fy/fx and ρ(θ) ≈ fx·θ_d(θ): no exact match (odd powers to θ⁹ against all powers to θ⁴), but a
    linear least-squares problem in k. Each pixel centre of the image contributes its θ (from inverting θ_d)
    with weight cos²φ + a²·sin²φ, so that the fit minimises the sum of squared reprojection differences in
    pixels over the image. Pixel (0, 0) is the centre of the top-left pixel in both conventions, so cx, cy
    carry over unchanged.

    Args:
        K: 3×3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew); D: 4 coefficients d1..d4.
        width, height: the image size the calibration is for (pixels).
        bound: the largest reprojection difference (pixels) the report calls acceptable.
        step: use every ``step``-th pixel row and column (and the image's last ones).

    Returns:
        (k, aspect_ratio, cx, cy, report): k a tuple of four floats (pixels), and a :class:`LensFitReport`.
    """
    K, D = _opencv_matrices(K, D)
    width, height = check_size("width", width), check_size("height", height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    aspect = fy / fx
    du, dv = _image_offsets(width, height, cx, cy, step)
    mx, my = du / fx, dv / fy  # the normalised plane: r_n = θ_d(θ)
    r_n = np.hypot(mx, my)
    slope = lambda t: _kannala_brandt_slope(t, D)
    top = min(_first_turn(slope, math.pi), THETA_CAP)
    inside = r_n <= kannala_brandt_radius(np.array(top), D)
    du, dv, r_n, mx, my = du[inside], dv[inside], r_n[inside], mx[inside], my[inside]
    theta = _invert_increasing(lambda t: kannala_brandt_radius(t, D), slope, r_n, top)
    safe = np.maximum(r_n, 1e-300)
    cos_phi, sin_phi = np.where(r_n > 0, mx / safe, 1.0), np.where(r_n > 0, my / safe, 0.0)
    gain = np.sqrt(cos_phi**2 + (aspect * sin_phi) ** 2)
    target = fx * kannala_brandt_radius(theta, D)  # pixels along the radius, in u's scale
    A = np.stack([theta**i for i in range(1, 5)], axis=1)  # N×4
    k, *_ = np.linalg.lstsq(A * gain[:, None], target * gain, rcond=None)
    theta_max = float(theta_max_of(torch.tensor(k[None], dtype=torch.float64))[0])
    report = _fit_report(A @ k - target, gain, du, dv, cx, cy, theta, int((~inside).sum()),
                         theta_max >= float(theta.max()) and k[0] > 0, bound)
    return tuple(float(c) for c in k), float(aspect), float(cx), float(cy), report


def fisheye_from_opencv(cls, K, D, width: int, height: int, extrinsic=None, max_error: float = 1.0,
                        dtype: torch.dtype = torch.float32, device=None) -> FisheyeCamera:
    """A batch of one WoodScape camera fitted to an OpenCV fisheye (Kannala–Brandt) calibration.

    ``FisheyeCamera.from_opencv_fisheye(K, D, width, height)``: see :func:`fit_woodscape_to_opencv` for the
    fit. The camera's ``fit_report`` attribute holds the :class:`LensFitReport`.

    Args:
        K: 3×3 camera matrix (no skew); D: cv2.fisheye's four coefficients k1..k4 (any shape of 4 numbers).
        width, height: the calibrated image size (pixels).
        extrinsic: 4×4 camera → vehicle transform (ISO 8855 vehicle frame), or None for the identity.
        max_error: the largest reprojection difference (pixels, over the image) accepted; ``math.inf``
            accepts any fit (then read ``camera.fit_report``).

    Raises:
        LensFitError: the polynomial misses OpenCV's projection by more than ``max_error`` somewhere in the
            image, or turns back inside it (the message and ``error.report`` say where and by how much).
        ValueError: K not 3×3 without skew, D not four numbers, a non-positive size.

    Example:
        >>> K = [[190.98, 0, 254.93], [0, 190.97, 256.90], [0, 0, 1]]
        >>> camera = FisheyeCamera.from_opencv_fisheye(K, [0.0035, 0.0007, -0.0021, 0.0002], 512, 512)
        >>> camera.fit_report.max_error < 0.5   # pixels
        True
    """
    k, aspect, cx, cy, report = fit_woodscape_to_opencv(K, D, width, height, bound=max_error)
    if not report.ok:
        raise LensFitError(f"K, D: WoodScape's 4th-order polynomial cannot follow this calibration: {report}. "
                           "Pass max_error=math.inf to accept it anyway.", report)
    camera = cls(torch.tensor(k, dtype=dtype, device=device), cx, cy, aspect, width, height,
                 None if extrinsic is None else torch.as_tensor(extrinsic, dtype=dtype, device=device))
    camera.fit_report = report
    return camera


class OpenCVFisheye(NamedTuple):
    """An OpenCV fisheye calibration: ``K`` 3×3 and ``D`` (4,) float64 arrays as ``cv2.fisheye`` takes them,
    and the :class:`LensFitReport` of the conversion that produced it (None when read from a file)."""

    K: np.ndarray
    D: np.ndarray
    report: LensFitReport | None = None


def fisheye_to_opencv(self, index: int = 0, bound: float = 1.0, step: int = 1) -> OpenCVFisheye:
    """Camera ``index`` as an OpenCV fisheye calibration, ``K, D, report = camera.to_opencv_fisheye()``.

    The reverse fit: f·(θ + d1·θ³ + d2·θ⁵ + d3·θ⁷ + d4·θ⁹) ≈ ρ(θ) by linear least squares in
    (f, f·d1, …, f·d4) over the pixel centres inside the lens (weights as in
    :func:`fit_woodscape_to_opencv`), then fx = f, fy = a·f, cx and cy unchanged. Nothing is raised: read
    ``report`` (``report.ok`` against ``bound`` pixels). ``cv2.fisheye.projectPoints`` computes θ with
    atan(χ/z), so it cannot project points at or behind the image plane (θ ≥ 90°) even when the lens sees them.
    """
    one = self.select(index).to(dtype=torch.float64)
    k = one.k[0].numpy()
    cx, cy, aspect = float(one.cx[0]), float(one.cy[0]), float(one.aspect_ratio[0])
    du, dv = _image_offsets(self.width, self.height, cx, cy, step)
    mx, my = du, dv / aspect
    r = np.hypot(mx, my)
    top = float(one.theta_max[0])
    inside = r <= float(rho(one.theta_max[:, None], one.k)[0, 0])
    du, dv, r, mx, my = du[inside], dv[inside], r[inside], mx[inside], my[inside]
    radius = lambda t: ((k[3] * t + k[2]) * t + k[1]) * t * t + k[0] * t
    slope_ws = lambda t: ((4 * k[3] * t + 3 * k[2]) * t + 2 * k[1]) * t + k[0]
    theta = _invert_increasing(radius, slope_ws, r, top)
    safe = np.maximum(r, 1e-300)
    cos_phi, sin_phi = np.where(r > 0, mx / safe, 1.0), np.where(r > 0, my / safe, 0.0)
    gain = np.sqrt(cos_phi**2 + (aspect * sin_phi) ** 2)
    A = np.stack([theta ** (2 * i + 1) for i in range(5)], axis=1)  # θ, θ³, …, θ⁹
    c, *_ = np.linalg.lstsq(A * gain[:, None], radius(theta) * gain, rcond=None)
    f, D = float(c[0]), c[1:] / c[0]
    monotonic = f > 0 and _first_turn(lambda t: _kannala_brandt_slope(t, D), float(theta.max())) >= theta.max()
    report = _fit_report(A @ c - radius(theta), gain, du, dv, cx, cy, theta, int((~inside).sum()), monotonic,
                         bound)
    K = np.array([[f, 0.0, cx], [0.0, aspect * f, cy], [0.0, 0.0, 1.0]])
    return OpenCVFisheye(K, D.astype(np.float64), report)


# Chapter 01 defines FisheyeCamera; its OpenCV conversions are written here, next to their explanation, and
# attached as its methods, so that `FisheyeCamera.from_opencv_fisheye(...)` and `camera.to_opencv_fisheye()`
# work wherever the class is imported.
FisheyeCamera.from_opencv_fisheye = classmethod(fisheye_from_opencv)
FisheyeCamera.to_opencv_fisheye = fisheye_to_opencv


# %% [markdown]
# Calibration files. `cv2.fisheye.calibrate` gives `K` and `D`; they are usually saved with
# `cv2.FileStorage` as YAML, XML or JSON. `read_opencv_fisheye` reads those (and ROS's `camera_matrix` /
# `distortion_coefficients` names), `write_opencv_fisheye` writes them, and `FisheyeCamera.from_opencv_file`
# does both steps; every error names the file and the key.


# %%
#| export camera
import cv2

_OPENCV_KEYS = {"K": ("K", "camera_matrix", "cameraMatrix"), "D": ("D", "distortion_coefficients", "dist_coeffs"),
                "width": ("image_width", "width"), "height": ("image_height", "height")}


def _file_node(storage, names: tuple[str, ...]):
    for name in names:
        node = storage.getNode(name)
        if not node.empty():
            return name, node
    return None, None


def _node_numbers(node, path: Path, key: str) -> np.ndarray:
    """A FileStorage node as float64 numbers: a matrix (``!!opencv-matrix``), a sequence, a ``data`` map
    (ROS's camera_info), or one number."""
    if node.isMap() and not node.getNode("data").empty():
        node = node.getNode("data")
    if node.isSeq():
        values = [node.at(i) for i in range(node.size())]
        if not all(v.isReal() or v.isInt() for v in values):
            raise ValueError(f"{path}: {key}: expected numbers, got a sequence of something else")
        return np.array([v.real() for v in values], dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.array([node.real()], dtype=np.float64)
    matrix = node.mat()
    if matrix is None:
        raise ValueError(f"{path}: {key}: expected a matrix or a list of numbers")
    return np.asarray(matrix, dtype=np.float64)


def read_opencv_fisheye(path) -> dict:
    """An OpenCV fisheye calibration file (``cv2.FileStorage``: YAML, XML or JSON) as a dict.

    Reads ``K`` (or ``camera_matrix``, 3×3: a matrix or 9 numbers), ``D`` (or ``distortion_coefficients``,
    four numbers), ``image_width`` / ``image_height`` (or ``width`` / ``height``) and, optionally,
    ``extrinsic`` (a 4×4 camera → vehicle transform, ISO 8855 vehicle frame). This is what
    ``cv2.FileStorage.write`` produces after ``cv2.fisheye.calibrate`` (see :func:`write_opencv_fisheye`).

    Returns:
        ``{"K": 3×3, "D": (4,), "width": int, "height": int, "extrinsic": 4×4 or None}`` (numpy float64).

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file and the key: unreadable, a key missing,
            a matrix of the wrong size (for D: a count other than 4, which is cv2's pinhole model).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except cv2.error as error:
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON): {error.msg.strip()}") from None
    if not opened:
        raise ValueError(f"{path}: not an OpenCV FileStorage file (YAML, XML or JSON)")
    try:
        found = {}
        for field, names in _OPENCV_KEYS.items():
            key, node = _file_node(storage, names)
            if node is None:
                raise ValueError(f"{path}: missing key '{names[0]}' (or {', '.join(repr(n) for n in names[1:])})")
            found[field] = (key, _node_numbers(node, path, key))
        key, K = found["K"]
        if K.size != 9:
            raise ValueError(f"{path}: {key}: expected a 3×3 camera matrix (9 numbers), got {K.size} numbers")
        key, D = found["D"]
        if D.size != 4:
            raise ValueError(f"{path}: {key}: expected the 4 coefficients k1..k4 of cv2.fisheye, got {D.size}"
                             + (" (that is cv2's pinhole distortion model)" if D.size >= 5 else ""))
        size = {}
        for field in ("width", "height"):
            key, value = found[field]
            if value.size != 1 or value[0] != round(value[0]) or value[0] < 1:
                raise ValueError(f"{path}: {key}: expected a positive whole number of pixels, got {value.tolist()}")
            size[field] = int(value[0])
        extrinsic = None
        node = storage.getNode("extrinsic")
        if not node.empty():
            extrinsic = _node_numbers(node, path, "extrinsic")
            if extrinsic.size != 16:
                raise ValueError(f"{path}: extrinsic: expected a 4×4 matrix, got {extrinsic.size} numbers")
            extrinsic = extrinsic.reshape(4, 4)
    finally:
        storage.release()
    return {"K": K.reshape(3, 3), "D": D.reshape(4), **size, "extrinsic": extrinsic}


def write_opencv_fisheye(path, K, D, width: int, height: int, extrinsic=None) -> Path:
    """Write an OpenCV fisheye calibration with ``cv2.FileStorage`` (format from the suffix: .yaml/.yml,
    .xml or .json), in the keys :func:`read_opencv_fisheye` reads first."""
    K, D = _opencv_matrices(K, D)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", int(width))
    storage.write("image_height", int(height))
    storage.write("K", K)
    storage.write("D", D.reshape(1, 4))
    if extrinsic is not None:
        storage.write("extrinsic", np.asarray(extrinsic, dtype=np.float64).reshape(4, 4))
    storage.release()
    return path


def fisheye_from_opencv_file(cls, path, max_error: float = 1.0, dtype: torch.dtype = torch.float32,
                             device=None) -> FisheyeCamera:
    """``FisheyeCamera.from_opencv_file(path)``: :func:`read_opencv_fisheye`, then
    :meth:`FisheyeCamera.from_opencv_fisheye` (errors name the file)."""
    calibration = read_opencv_fisheye(path)
    try:
        return cls.from_opencv_fisheye(calibration["K"], calibration["D"], calibration["width"],
                                       calibration["height"], calibration["extrinsic"], max_error, dtype, device)
    except LensFitError as error:
        raise LensFitError(f"{path}: {error}", error.report) from None


FisheyeCamera.from_opencv_file = classmethod(fisheye_from_opencv_file)

# %% [markdown]
# A typical calibration: a 512×512 fisheye with a field of view near 195° and mild distortion, the kind of
# numbers `cv2.fisheye.calibrate` returns for such a lens. The check projects every pixel's ray (of those in
# front of the camera: `cv2.fisheye.projectPoints` computes $\theta = \operatorname{atan}(\chi/z)$ and so
# cannot project points at or behind the image plane) with **OpenCV's own projection** and compares it with
# the pixel the ray came from.

# %%
import cv2

K_TYPICAL = np.array([[190.978, 0.0, 254.932], [0.0, 190.973, 256.897], [0.0, 0.0, 1.0]])
D_TYPICAL = np.array([0.0034824, 0.00071503, -0.0020532, 0.00020294])
camera = FisheyeCamera.from_opencv_fisheye(K_TYPICAL, D_TYPICAL, 512, 512)
print(camera.fit_report)

camera64 = camera.to(dtype=torch.float64)
rays = camera64.rays().reshape(3, -1).T.numpy()  # (H·W)×3, unit rays of the fitted camera
pixels = camera64.pixel_grid()[0].T.numpy()  # (H·W)×2
front = rays[:, 2] > 0.02
projected, _ = cv2.fisheye.projectPoints(rays[front][None], np.zeros(3), np.zeros(3), K_TYPICAL, D_TYPICAL)
difference = np.linalg.norm(projected[0] - pixels[front], axis=1)
print(f"OpenCV's projection of the fitted rays: largest difference {difference.max():.3f} px over "
      f"{front.sum()} pixels ({front.mean():.0%} of the image; the rest look at or behind the image plane)")
check(difference.max() < 0.5, "the fitted camera is within 0.5 px of OpenCV's projection in front of the lens")
check(camera.fit_report.max_error < 0.5, "and within 0.5 px everywhere in the image, by the report")

# %% [markdown]
# Where does the fit miss? The residual $\rho(\theta) - f_x\theta_d(\theta)$ over the angles the image sees:
# the least squares spends its four coefficients where the pixels are (most of them at middle angles) and
# misses most at the corners, where few pixels are. Beside it, a WoodScape lens taken to OpenCV
# (`to_opencv_fisheye`: the real FV camera) and a made-up lens with a strong $\theta^9$ term, which no
# fourth-order polynomial follows: `from_opencv_fisheye` refuses it.

# %%
from syndist.scenes import woodscape_camera

fv = woodscape_camera("FV")
K_fv, D_fv, report_fv = fv.to_opencv_fisheye(step=2)
print("WoodScape FV → OpenCV:", report_fv)
D_wild = np.array([0.0, 0.0, 0.0, 0.03])
try:
    FisheyeCamera.from_opencv_fisheye(K_fv, D_wild, 1280, 966)
    refused = None
except LensFitError as error:
    refused = error.report
    print("refused:", error)
check(refused is not None and refused.max_error > 5, "a lens with a strong θ⁹ term is refused, by several pixels")


def radial_residual(K, D, width, height):
    """θ (degrees) and ρ(θ) − fx·θ_d(θ) (pixels) over the angles the image sees, for the figure."""
    k, aspect, cx, cy, report = fit_woodscape_to_opencv(K, D, width, height, bound=math.inf, step=4)
    theta = np.linspace(0, report.theta_image, 400)
    rho_fit = sum(k[i] * theta ** (i + 1) for i in range(4))
    return np.degrees(theta), rho_fit - K[0, 0] * kannala_brandt_radius(theta, D), report


fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
for (name, K, D, w, h), ax in zip([("typical 512×512 lens", K_TYPICAL, D_TYPICAL, 512, 512),
                                    ("WoodScape FV, via OpenCV", K_fv, D_fv, 1280, 966)], axes):
    theta_deg, residual, report = radial_residual(K, D, w, h)
    ax.plot(theta_deg, residual, lw=2)
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set(xlabel="angle of incidence θ (degrees)", ylabel="ρ(θ) − fx·θ_d(θ) (pixels)",
           title=f"{name}: largest {report.max_error:.2f} px")
theta_deg, residual, report = radial_residual(K_fv, D_wild, 1280, 966)
axes[1].plot(theta_deg, residual, "--", label=f"strong θ⁹ term (refused, {report.max_error:.0f} px)")
axes[1].set_ylim(-3, 3)
axes[1].legend(fontsize=8)
fig.tight_layout()
plt.show()
