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
# FisheyeDistanceNet", and the scale comes from "speed and time data captured from the vehicle odometry",
# Sec. 5). Nothing in it is tied to WoodScape's cameras — but everything in this course so far has been:
# the lens model of chapter 01 is WoodScape's fourth-order polynomial, and the readers of chapter 02 read
# WoodScape's folders. Whoever brings a fisheye camera of their own brings something else: an **OpenCV
# calibration** (`cv2.fisheye.calibrate`, the Kannala–Brandt model), an **mp4** and, if they are lucky, a
# log of the car's speed.
#
# This chapter closes that gap and opens the other end, the use of the distance the network predicts:
#
# 1. **The lens.** OpenCV's model has no exact WoodScape form; we fit one by least squares over the pixels
#    the lens sees, say how far it misses in pixels, and refuse a lens it cannot follow.
# 2. **The recording.** `syndist import` turns a video (or a folder of frames), a calibration file and a speed
#    log into a WoodScape-layout dataset that `syndist.data.WoodScapeDataset` reads unchanged.
# 3. **Point clouds.** Distance × ray is a point; through the extrinsic, a point in the car's frame.
# 4. **ONNX.** The network exported in standard operators and run by `onnxruntime`.
#
# A synthetic street (chapter 02) stands in for the reader's recording throughout, because it comes with the
# ground truth that lets every step be checked.
#
# The file formats, the import's validation and the ONNX export's plumbing are
# {doc}`appendix I <i_your_own_data>`.

# %%
#| default_exp recording
#| export
"""Your own recording (chapter 11, appendix I): a video or a folder of frames in the WoodScape layout.

* :func:`import_recording` (``syndist import``): the frames, an OpenCV fisheye calibration file and an optional
  speed log or GPS track → a WoodScape-layout folder that :class:`syndist.data.WoodScapeDataset` reads.
* :func:`read_speed_log`, :func:`read_gps_track`: the car's speed at the frames' times (appendix I).

The calibration is read by ``FisheyeCamera.from_opencv_file`` (``syndist.camera_opencv``).
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from syndist.camera import FisheyeCamera
from syndist.validation import check_positive, check_size
from syndist.writers import write_json, write_png  # appendix B's: an error naming the path, fixed bytes

NOMINAL_SPEED_KMH = 36.0
"""The constant speed written when a recording has no speed log (10 m/s): a scale, not a measurement."""

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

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
# $$\begin{aligned}
#   \theta_d &= \theta\,(1 + d_1\theta^2 + d_2\theta^4 + d_3\theta^6 + d_4\theta^8), \\
#   u &= c_x + f_x\,\theta_d \cos\varphi, \qquad v = c_y + f_y\,\theta_d \sin\varphi.
# \end{aligned}$$
#
# WoodScape's model (chapter 01) is
#
# $$\begin{aligned}
#   \rho(\theta) &= k_1\theta + k_2\theta^2 + k_3\theta^3 + k_4\theta^4, \\
#   u &= c_x + \rho(\theta)\cos\varphi, \qquad v = c_y + a\,\rho(\theta)\sin\varphi.
# \end{aligned}$$
#
# Both are radial: the same azimuth, a radius that depends on $\theta$ alone. Matching them term by term
# gives the aspect ratio $a = f_y / f_x$, the same principal point (both put pixel $(0, 0)$ at the centre of
# the top-left pixel), and a radius to match, $\rho(\theta) \approx f_x\,\theta_d(\theta)$. That last one has
# no exact solution: $f_x\theta_d$ has the odd powers $\theta, \theta^3, \ldots, \theta^9$, $\rho$ every
# power up to $\theta^4$. But $\rho$ is *linear* in $k$, so the best $k$ is a least-squares problem. Over
# which pixels, weighted how?
#
# **Which pixels: the lens's field of view.** A fisheye lens does not light the whole sensor. It takes rays
# up to a largest angle of incidence $\theta_{\text{lens}}$ (95° for a 190° lens, such as WoodScape's), and
# they land inside its *image circle*: with the normalised offsets
# $m = \big((u - c_x)/f_x,\ (v - c_y)/f_y\big)$, the disc $\lVert m \rVert \le \theta_d(\theta_{\text{lens}})$
# (an ellipse in pixels when $f_x \ne f_y$). On a sensor wider than that circle the corners get no light at all. The calibration cannot tell: $\theta_d$
# is a polynomial, and inverting it at a corner gives an angle all the same (115° for the typical lens
# below, 112° for the wide one after it) that no ray through the lens comes from. Nor did
# `cv2.fisheye.calibrate` measure anything there: a checkerboard in front of the camera shows it angles below
# 90°, and beyond those the polynomial, with its $\theta^9$ term, is an extrapolation that grows fast. A fit
# over the whole rectangle spends its four coefficients on that extrapolation and misses most where it is
# wildest, at the corners, the pixels that see nothing. So the fit covers the field of view
#
# $$\Omega = \{\, p : \theta_p \le \theta_{\text{fov}} \,\}, \qquad
#   \theta_{\text{fov}} = \min(\theta_{\text{turn}},\ \theta_{\text{lens}},\ 135^\circ),$$
#
# where $\theta_{\text{turn}}$ is the first angle at which $\theta_d$ stops increasing (beyond it two angles
# would share one radius; it plays the part of chapter 01's $\theta_{\max}$, and 135° is that chapter's cap),
# and $\theta_{\text{lens}}$ is 95° unless you know your lens sees more (`max_angle=`, in radians: a 220° lens
# passes `math.radians(110)`). Since $\theta_d$ increases on $[0, \theta_{\text{fov}}]$, a pixel is in
# $\Omega$ when $\lVert m_p \rVert \le \theta_d(\theta_{\text{fov}})$: a test of its radius. The pixels outside
# are not part of the lens, and the fitted camera says so the way every `FisheyeCamera` marks what lies
# beyond its field of view: its $\theta_{\max}$ is $\theta_{\text{fov}}$, so `fov_mask()` leaves those pixels
# out and `project` returns `valid = False` for points beyond $\theta_{\text{fov}}$; the report counts them.
#
# **Weighted how: in pixels.** Every pixel centre $p \in \Omega$ gives its angle $\theta_p$ (inverting
# $\theta_d$ on $[0, \theta_{\text{fov}}]$), and a radial miss $\Delta\rho$ moves the pixel by
# $\Delta\rho\sqrt{\cos^2\varphi + a^2\sin^2\varphi}$. Hence
#
# $$k^\star = \arg\min_k \sum_{p \in \Omega} w_p \left(\sum_{i=1}^4 k_i\theta_p^i - f_x\theta_d(\theta_p)\right)^2,
#   \qquad w_p = \cos^2\varphi_p + a^2\sin^2\varphi_p,$$
#
# the smallest sum of squared reprojection differences over the field of view, and the report gives the
# largest one, $\max_{p \in \Omega} \sqrt{w_p}\,|\rho(\theta_p) - f_x\theta_d(\theta_p)|$ in pixels. A camera
# whose largest difference exceeds a bound (1 px by default) is refused with an error that says where and by
# how much. The reverse, $f(\theta + d_1\theta^3 + \cdots + d_4\theta^9) \approx \rho(\theta)$, is linear in
# $(f, f d_1, \ldots, f d_4)$: the same least squares over the camera's field of view, for readers who take a
# WoodScape camera back to OpenCV.
#
# These functions make the module `syndist.camera_opencv`, exported from this chapter and appendix I, and
# `FisheyeCamera` (appendix C) calls them from its methods `from_opencv_fisheye`, `from_opencv_file` and
# `to_opencv_fisheye`, so the class stays defined in one place and its conversions are explained here,
# where they are needed.
# %%
#| export camera_opencv
"""OpenCV's fisheye calibrations: Kannala–Brandt, fitted by WoodScape's polynomial and back, and the
``cv2.FileStorage`` calibration files (chapter 11, appendix I).

``FisheyeCamera.from_opencv_fisheye``, ``FisheyeCamera.from_opencv_file`` and
``FisheyeCamera.to_opencv_fisheye`` call the functions of this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from syndist.camera import THETA_CAP, FisheyeCamera, rho, theta_max_of
from syndist.validation import check_finite, check_positive, check_size, format_shape

OPENCV_MAX_ANGLE = math.radians(95.0)
"""The default field of view of a camera fitted to an OpenCV fisheye calibration: rays up to 95° off the
optical axis, a 190° lens (WoodScape's). A ``cv2.fisheye`` calibration does not say where its lens's image
circle ends; the pixels of the image beyond this angle (the corners of a frame wider than the circle) are
left out of the fit and invalid in the camera. Pass ``max_angle`` for a wider lens."""


@dataclass(frozen=True)
class LensFitReport:
    """How well one radial lens model follows another over the pixels of an image within the lens's field of
    view (see :func:`fisheye_from_opencv`, :meth:`FisheyeCamera.to_opencv_fisheye`).

    Attributes:
        max_error: the largest reprojection difference over the pixel centres within the field of view
            (pixels): a pixel's ray through the source model, projected by the fitted one, lands this far
            from the pixel at most.
        rms_error: the root mean square of that difference over the same pixels (pixels).
        worst_pixel: (u, v) of the pixel where ``max_error`` is reached.
        theta_image: the largest angle of incidence that a pixel within the field of view sees (rad).
        pixels: pixel centres the fit used, those whose ray is within ``max_angle`` of the optical axis;
            outside: the others (the corners of an image wider than the lens's image circle), left out of
            the fit and invalid in the fitted camera (outside its ``fov_mask``).
        monotonic: the fitted radius increases over [0, theta_image] (a lens model that turns back inside
            the image would give two angles one radius).
        bound: the largest ``max_error`` accepted (pixels).
        max_angle: the field of view the fit covers (rad): the largest angle of incidence of a pixel in it.
    """

    max_error: float
    rms_error: float
    worst_pixel: tuple[float, float]
    theta_image: float
    pixels: int
    outside: int
    monotonic: bool
    bound: float
    max_angle: float

    @property
    def ok(self) -> bool:
        """The fit is within ``bound`` everywhere in the field of view and monotonic."""
        return self.monotonic and self.max_error <= self.bound

    def __str__(self) -> str:
        u, v = self.worst_pixel
        field = f"θ ≤ {math.degrees(self.max_angle):.1f}°"
        region = (f"the {self.pixels} pixels within the field of view {field}" if self.outside else
                  f"{self.pixels} pixels up to θ = {math.degrees(self.theta_image):.1f}° (field of view {field})")
        return (f"largest reprojection difference {self.max_error:.3f} px at pixel ({u:.0f}, {v:.0f}) "
                f"(RMS {self.rms_error:.3f} px, bound {self.bound:g} px) over {region}"
                + ("" if self.monotonic else "; the fitted radius turns back inside the image")
                + (f"; {self.outside} pixels beyond it left out (invalid)" if self.outside else ""))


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


def kannala_brandt_field_of_view(D, max_angle: float | None = None) -> float:
    """The field of view of an OpenCV fisheye lens, θ_fov = min(θ_turn, max_angle, ``THETA_CAP``) (rad).

    θ_turn is the first angle where θ_d(θ) = θ(1 + d1·θ² + … + d4·θ⁸) stops increasing (beyond it two
    angles would share one image radius); ``max_angle`` the lens's own half field of view,
    :data:`OPENCV_MAX_ANGLE` (95°) if None. A pixel m = ((u − cx)/fx, (v − cy)/fy) is within the field of
    view when ‖m‖ ≤ θ_d(θ_fov).

    Args:
        D: the four coefficients d1..d4; max_angle: rad, > 0.
    """
    max_angle = OPENCV_MAX_ANGLE if max_angle is None else max_angle
    check_positive("max_angle", max_angle)
    return min(_first_turn(lambda t: _kannala_brandt_slope(t, D), math.pi), float(max_angle), THETA_CAP)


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
                bound: float, max_angle: float) -> LensFitReport:
    """The report of a radial fit whose radius misses by ``residual`` (pixels along the radius); ``gain`` is
    √(cos²φ + a²·sin²φ), the pixel length of a unit radial step in direction φ."""
    error = np.abs(residual) * gain
    worst = int(np.argmax(error))
    return LensFitReport(float(error[worst]), float(np.sqrt(np.mean(error**2))),
                         (float(du[worst] + cx), float(dv[worst] + cy)), float(theta.max()), int(error.size),
                         outside, monotonic, float(bound), float(max_angle))


def _opencv_matrices(K, D, names: tuple[str, str] = ("K", "D")) -> tuple[np.ndarray, np.ndarray]:
    """K (3×3) and D (4,) as float64 arrays, or a ValueError whose message starts with the name of the one
    that is wrong: ``names`` (a calibration file's reader passes ``"calib.yaml: K"`` and the like)."""
    k_name, d_name = names
    K = np.asarray(K, dtype=np.float64)
    D = np.asarray(D, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{k_name}: expected a 3×3 camera matrix, got shape {format_shape(K.shape)}")
    if D.size != 4:
        hint = " (5, 8 or more are cv2's pinhole distortion model, not cv2.fisheye)" if D.size >= 5 else ""
        raise ValueError(f"{d_name}: expected the 4 coefficients k1..k4 of cv2.fisheye, got {D.size}{hint}")
    D = D.reshape(4)
    check_finite(k_name, torch.from_numpy(K))
    check_finite(d_name, torch.from_numpy(D))
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{k_name}: expected positive focal lengths fx = K[0][0], fy = K[1][1], got "
                         f"{K[0, 0]}, {K[1, 1]}")
    if K[0, 1] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"{k_name}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew: WoodScape's model "
                         f"has none), got {K.tolist()}")
    return K, D


def fit_woodscape_to_opencv(K, D, width: int, height: int, bound: float = 1.0, step: int = 1,
                            max_angle: float | None = None):
    """WoodScape's ρ(θ) = k1·θ + k2·θ² + k3·θ³ + k4·θ⁴ fitted to an OpenCV fisheye calibration over the pixels
    of an image within the lens's field of view.

    OpenCV maps a ray at angle θ, azimuth φ to u = cx + fx·θ_d(θ)·cos φ, v = cy + fy·θ_d(θ)·sin φ with
    θ_d = θ(1 + d1·θ² + d2·θ⁴ + d3·θ⁶ + d4·θ⁸); WoodScape to u = cx + ρ(θ)·cos φ, v = cy + a·ρ(θ)·sin φ.
    So a = fy/fx and ρ(θ) ≈ fx·θ_d(θ): no exact match (odd powers to θ⁹ against all powers to θ⁴), but a
    linear least-squares problem in k. Each pixel centre within the field of view θ ≤ θ_fov
    (:func:`kannala_brandt_field_of_view`) contributes its θ (from inverting θ_d) with weight
    cos²φ + a²·sin²φ, so that the fit minimises the sum of squared reprojection differences in pixels over
    those pixels; the others (corners beyond the lens's image circle) are left out and counted. Pixel (0, 0)
    is the centre of the top-left pixel in both conventions, so cx, cy carry over unchanged.

    Args:
        K: 3×3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew); D: 4 coefficients d1..d4.
        width, height: the image size the calibration is for (pixels).
        bound: the largest reprojection difference (pixels) the report calls acceptable.
        step: use every ``step``-th pixel row and column (and the image's last ones).
        max_angle: the lens's largest angle of incidence (rad, half its field of view);
            :data:`OPENCV_MAX_ANGLE` (95°) if None.

    Returns:
        (k, aspect_ratio, cx, cy, report): k a tuple of four floats (pixels), and a :class:`LensFitReport`
        whose ``max_angle`` is θ_fov.

    Raises:
        ValueError: K or D malformed (see :meth:`FisheyeCamera.from_opencv_fisheye`), no pixel of the image
            within the field of view.
    """
    K, D = _opencv_matrices(K, D)
    width, height = check_size("width", width), check_size("height", height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    aspect = fy / fx
    du, dv = _image_offsets(width, height, cx, cy, step)
    mx, my = du / fx, dv / fy  # the normalised plane: r_n = θ_d(θ)
    r_n = np.hypot(mx, my)
    slope = lambda t: _kannala_brandt_slope(t, D)
    top = kannala_brandt_field_of_view(D, max_angle)
    inside = r_n <= kannala_brandt_radius(np.array(top), D)
    if not inside.any():
        raise ValueError(f"K, D: no pixel of the {width}×{height} image lies within the field of view "
                         f"θ ≤ {math.degrees(top):.1f}° (cx = {cx:g}, cy = {cy:g})")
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
                         theta_max >= float(theta.max()) and k[0] > 0, bound, top)
    return tuple(float(c) for c in k), float(aspect), float(cx), float(cy), report


def fisheye_from_opencv(K, D, width: int, height: int, extrinsic=None, max_error: float = 1.0,
                        dtype: torch.dtype = torch.float32, device=None,
                        max_angle: float | None = None) -> FisheyeCamera:
    """A batch of one WoodScape camera fitted to an OpenCV fisheye (Kannala–Brandt) calibration.

    ``FisheyeCamera.from_opencv_fisheye(K, D, width, height)``: see :func:`fit_woodscape_to_opencv` for the
    fit. The camera's ``fit_report`` attribute holds the :class:`LensFitReport`; its ``max_angle`` is the
    fit's field of view θ_fov, so that pixels beyond it are outside ``camera.fov_mask()`` and points beyond it
    ``valid = False`` in ``camera.project``.

    Args:
        K: 3×3 camera matrix (no skew); D: cv2.fisheye's four coefficients k1..k4 (any shape of 4 numbers).
        width, height: the calibrated image size (pixels).
        extrinsic: 4×4 camera → vehicle transform (ISO 8855 vehicle frame), or None for the identity.
        max_error: the largest reprojection difference (pixels, over the field of view) accepted;
            ``math.inf`` accepts any fit (then read ``camera.fit_report``).
        max_angle: the lens's largest angle of incidence (rad, half its field of view);
            :data:`OPENCV_MAX_ANGLE` (95°, a 190° lens) if None.

    Raises:
        LensFitError: the polynomial misses OpenCV's projection by more than ``max_error`` somewhere in the
            field of view, or turns back inside it (the message and ``error.report`` say where and by how
            much).
        ValueError: K not 3×3 without skew, D not four numbers, a non-positive size or ``max_angle``.

    Example:
        >>> K = [[190.98, 0, 254.93], [0, 190.97, 256.90], [0, 0, 1]]
        >>> camera = FisheyeCamera.from_opencv_fisheye(K, [0.0035, 0.0007, -0.0021, 0.0002], 512, 512)
        >>> camera.fit_report.max_error < 0.5   # pixels
        True
    """
    k, aspect, cx, cy, report = fit_woodscape_to_opencv(K, D, width, height, bound=max_error, max_angle=max_angle)
    if not report.ok:
        raise LensFitError(f"K, D: WoodScape's 4th-order polynomial cannot follow this calibration: {report}. "
                           "Pass max_error=math.inf to accept it anyway.", report)
    camera = FisheyeCamera(torch.tensor(k, dtype=dtype, device=device), cx, cy, aspect, width, height,
                           None if extrinsic is None else torch.as_tensor(extrinsic, dtype=dtype, device=device),
                           max_angle=report.max_angle)
    camera.fit_report = report
    return camera


class OpenCVFisheye(NamedTuple):
    """An OpenCV fisheye calibration: ``K`` 3×3 and ``D`` (4,) float64 arrays as ``cv2.fisheye`` takes them,
    and the :class:`LensFitReport` of the conversion that produced it (None when read from a file)."""

    K: np.ndarray
    D: np.ndarray
    report: LensFitReport | None = None


def fisheye_to_opencv(camera: FisheyeCamera, index: int = 0, bound: float = 1.0, step: int = 1) -> OpenCVFisheye:
    """Camera ``index`` of ``camera`` as an OpenCV fisheye calibration,
    ``K, D, report = camera.to_opencv_fisheye()``.

    The reverse fit: f·(θ + d1·θ³ + d2·θ⁵ + d3·θ⁷ + d4·θ⁹) ≈ ρ(θ) by linear least squares in
    (f, f·d1, …, f·d4) over the pixel centres inside the lens's field of view, θ ≤ θ_max (weights as in
    :func:`fit_woodscape_to_opencv`), then fx = f, fy = a·f, cx and cy unchanged. Nothing is raised: read
    ``report`` (``report.ok`` against ``bound`` pixels). ``cv2.fisheye.projectPoints`` computes θ with
    atan(χ/z), so it cannot project points at or behind the image plane (θ ≥ 90°) even when the lens sees them.
    """
    one = camera.select(index).to(dtype=torch.float64)
    k = one.k[0].numpy()
    cx, cy, aspect = float(one.cx[0]), float(one.cy[0]), float(one.aspect_ratio[0])
    du, dv = _image_offsets(camera.width, camera.height, cx, cy, step)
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
                         bound, top)
    K = np.array([[f, 0.0, cx], [0.0, aspect * f, cy], [0.0, 0.0, 1.0]])
    return OpenCVFisheye(K, D.astype(np.float64), report)



# %%
#| hide
# FisheyeCamera's methods raise the package's LensFitError: the one the cells below catch
from syndist.camera_opencv import LensFitError  # noqa: F811

# %% [markdown]
# Calibration files, as `cv2.FileStorage` saves them (YAML, XML or JSON), are read by `read_opencv_fisheye`
# and written by `write_opencv_fisheye` ({doc}`appendix I <i_your_own_data>`); `FisheyeCamera.from_opencv_file`
# does both steps.
#
# A typical calibration: a 512×512 fisheye with a focal length of 191 px and mild distortion, the kind of
# numbers `cv2.fisheye.calibrate` returns for such a lens. Its image circle of 190° is a little wider than the
# image, so only the corners lie beyond it, and the report counts them. The check projects the ray of every
# pixel within the field of view (of those in front of the camera: `cv2.fisheye.projectPoints` computes
# $\theta = \operatorname{atan}(\chi/z)$ and so cannot project points at or behind the image plane) with
# **OpenCV's own projection** and compares it with the pixel the ray came from.

# %%
import cv2

K_TYPICAL = np.array([[190.978, 0.0, 254.932], [0.0, 190.973, 256.897], [0.0, 0.0, 1.0]])
D_TYPICAL = np.array([0.0034824, 0.00071503, -0.0020532, 0.00020294])
camera = FisheyeCamera.from_opencv_fisheye(K_TYPICAL, D_TYPICAL, 512, 512)
print(camera.fit_report)

camera64 = camera.to(dtype=torch.float64)
rays = camera64.rays().reshape(3, -1).T.numpy()  # (H·W)×3, unit rays of the fitted camera
pixels = camera64.pixel_grid()[0].T.numpy()  # (H·W)×2
inside = camera.fov_mask().reshape(-1).numpy()  # the pixels within the field of view
front = inside & (rays[:, 2] > 0.02)
projected, _ = cv2.fisheye.projectPoints(rays[front][None], np.zeros(3), np.zeros(3), K_TYPICAL, D_TYPICAL)
difference = np.linalg.norm(projected[0] - pixels[front], axis=1)
print(f"OpenCV's projection of the fitted rays: largest difference {difference.max():.3f} px over "
      f"{front.sum()} pixels ({front.mean():.0%} of the image; {(~inside).sum()} pixels in the corners lie beyond "
      "the field of view, the rest look at or behind the image plane)")
check(difference.max() < 0.5, "the fitted camera is within 0.5 px of OpenCV's projection in front of the lens")
check(camera.fit_report.max_error < 0.5, "and within 0.5 px everywhere in the field of view, by the report")
check(not camera.fov_mask()[0, 0, [0, 0, -1, -1], [0, -1, 0, -1]].any(),
      "the four corner pixels, beyond 95°, are outside the fitted camera's field of view")

# %% [markdown]
# Where does the fit miss? The residual $\rho(\theta) - f_x\theta_d(\theta)$ over the angles of the field of
# view that the image sees: the least squares spends its four coefficients where the pixels are (most of
# them at middle angles) and misses most at the two ends, near the axis and at the edge of the field, where
# few pixels are. Beside it, WoodScape's real FV camera taken to OpenCV
# (`to_opencv_fisheye`) and fitted back, and a made-up lens with a strong $\theta^9$ term, which no
# fourth-order polynomial follows: `from_opencv_fisheye` refuses it.

# %%
from syndist.woodscape import woodscape_camera
from syndist.camera_opencv import write_opencv_fisheye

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


def radial_residual(K, D, width, height, max_angle=None):
    """θ (degrees) and ρ(θ) − fx·θ_d(θ) (pixels) over the angles of the field of view that the image sees, for
    the figure (the large images fitted on every second pixel row and column, to save time)."""
    step = 1 if width * height < 5e5 else 2
    k, aspect, cx, cy, report = fit_woodscape_to_opencv(K, D, width, height, bound=math.inf, step=step,
                                                        max_angle=max_angle)
    theta = np.linspace(0, report.theta_image, 400)
    rho_fit = sum(k[i] * theta ** (i + 1) for i in range(4))
    return np.degrees(theta), rho_fit - K[0, 0] * kannala_brandt_radius(theta, D), report


fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
lenses = [("typical 512×512 lens", K_TYPICAL, D_TYPICAL, 512, 512),
          ("WoodScape FV, via OpenCV", K_fv, D_fv, 1280, 966),
          ("a strong θ⁹ term: refused", K_fv, D_wild, 1280, 966)]
for (name, K, D, w, h), ax in zip(lenses, axes):
    theta_deg, residual, report = radial_residual(K, D, w, h)
    ax.plot(theta_deg, residual, lw=2, color="tab:red" if report.max_error > 1 else "tab:blue")
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set(xlabel="angle of incidence θ (degrees)", ylabel="ρ(θ) − fx·θ_d(θ) (pixels)",
           title=f"{name}: largest {report.max_error:.2f} px")
fig.tight_layout()
plt.show()

# %% [markdown]
# **A wide lens on a large sensor.** A focal length of 420 px at 1280×960, with stronger distortion: its image
# circle of 190° is wider than the sensor but shorter than its diagonal, and inverting $\theta_d$ at the
# corners gives 112°. Fitted over the whole rectangle (`max_angle=THETA_CAP`: every pixel where $\theta_d$
# still increases, up to the 135° cap), the polynomial follows the extrapolation into the corners, misses by
# more than a pixel there, and the lens is refused; over its field of view it is well within the bound. The
# check compares the fit with OpenCV's projection again, and finds the edge of the field where the model
# puts it: OpenCV's formula takes rays 94.5° off the axis to pixels the camera keeps, and rays at 95.5° to
# pixels it marks invalid.

# %%
K_WIDE = np.array([[420.0, 0.0, 643.7], [0.0, 421.26, 476.4], [0.0, 0.0, 1.0]])
D_WIDE = np.array([0.0343, -0.0040, -0.0036, 0.0005])
circle = 2 * K_WIDE[0, 0] * kannala_brandt_radius(np.array(math.radians(95.0)), D_WIDE)
print(f"image circle of 190°: {circle:.0f} px across; the sensor: 1280×960, its diagonal {math.hypot(1280, 960):.0f} px")
try:
    FisheyeCamera.from_opencv_fisheye(K_WIDE, D_WIDE, 1280, 960, max_angle=THETA_CAP)
    whole = None
except LensFitError as error:
    whole = error.report
    print("over the whole rectangle, refused:", whole)
wide = FisheyeCamera.from_opencv_fisheye(K_WIDE, D_WIDE, 1280, 960)
print("over the field of view:", wide.fit_report)

wide64 = wide.to(dtype=torch.float64)
rays_wide = wide64.rays().reshape(3, -1).T.numpy()
pixels_wide = wide64.pixel_grid()[0].T.numpy()
inside_wide = wide.fov_mask()[0, 0].numpy()  # 960×1280
front_wide = inside_wide.reshape(-1) & (rays_wide[:, 2] > 0.02)
projected, _ = cv2.fisheye.projectPoints(rays_wide[front_wide][None], np.zeros(3), np.zeros(3), K_WIDE, D_WIDE)
difference_wide = np.linalg.norm(projected[0] - pixels_wide[front_wide], axis=1)
print(f"OpenCV's projection of the fitted rays in front of the lens: largest difference "
      f"{difference_wide.max():.3f} px over {front_wide.sum()} pixels; {(~inside_wide).sum()} pixels marked invalid")


def ring(angle):
    """The pixels (rounded, those inside the image) where OpenCV's formula puts rays ``angle`` rad off the
    axis, all around it: u = cx + fx·θ_d·cos φ, v = cy + fy·θ_d·sin φ (``cv2.fisheye.projectPoints`` itself
    stops at 90°)."""
    phi = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
    radius = kannala_brandt_radius(np.array(angle), D_WIDE)
    u = np.rint(K_WIDE[0, 2] + K_WIDE[0, 0] * radius * np.cos(phi)).astype(int)
    v = np.rint(K_WIDE[1, 2] + K_WIDE[1, 1] * radius * np.sin(phi)).astype(int)
    keep = (u >= 0) & (u < 1280) & (v >= 0) & (v < 960)
    return u[keep], v[keep]


(u_in, v_in), (u_out, v_out) = ring(math.radians(94.5)), ring(math.radians(95.5))
check(whole is not None and whole.max_error > 1, "over the whole rectangle, the corners get the lens refused")
check(difference_wide.max() < 0.5, "over its field of view, the fit is within 0.5 px of OpenCV's projection")
check(len(u_out) > 100 and inside_wide[v_in, u_in].all() and not inside_wide[v_out, u_out].any(),
      "rays at 94.5° land on pixels the camera keeps, rays at 95.5° on pixels it marks invalid")

fig, (ax_mask, ax_fit) = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [1.1, 1]})
ax_mask.imshow(inside_wide, cmap="gray", vmin=-0.6, vmax=1.2)
ax_mask.plot(u_out, v_out, ".", ms=1, color="tab:orange")
ax_mask.plot(*whole.worst_pixel, "x", color="tab:red", ms=12, mew=3, clip_on=False,
             label="worst pixel, whole rectangle")
ax_mask.plot(*wide.fit_report.worst_pixel, "o", color="tab:blue", ms=8, label="worst pixel, field of view")
ax_mask.set(title="1280×960: the field of view (light) and rays at 95.5° (orange)", xticks=[], yticks=[])
ax_mask.legend(loc="lower center", fontsize=8)
for max_angle, name, colour in ((THETA_CAP, "whole rectangle", "tab:red"), (None, "field of view", "tab:blue")):
    theta_deg, residual, report = radial_residual(K_WIDE, D_WIDE, 1280, 960, max_angle)
    ax_fit.plot(theta_deg, residual, lw=2, color=colour, label=f"{name}: largest {report.max_error:.2f} px")
ax_fit.axvline(95, color="0.4", ls="--", lw=1)
ax_fit.axhline(0, color="0.6", lw=0.8)
ax_fit.set(xlabel="angle of incidence θ (degrees)", ylabel="ρ(θ) − fx·θ_d(θ) (pixels)",
           title="the fit, over the rectangle or the field of view (dashed: 95°)")
ax_fit.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 2 · Importing a recording
#
# `syndist.data.WoodScapeDataset` (chapter 02) reads a folder of a fixed layout: for sample `00012_FV`, the
# image `rgb_images/00012_FV.png`, the frame before it `previous_images/00012_FV_prev.png`, the calibration
# `calibration_data/calibration/00012_FV.json` and the vehicle data of both frames,
# `vehicle_data/{rgb_images,previous_images}/00012_FV.json` with the `timestamp` in µs and the `ego_speed` in
# km/h, both as strings. From the two it computes the distance driven between the frames,
# $\tfrac12(v_0 + v_1)\,\Delta t$, the number that fixes the metric scale of the self-supervised distance
# (the paper's Sec. 3.1 and 5). `import_recording` writes exactly that from a video:
#
# - frames are decoded with OpenCV's `VideoCapture` (or read from a folder of images, at a stated frame rate);
#   each kept frame becomes a sample whose previous image is the frame just before it; `every=N` keeps every
#   N-th frame;
# - the speed log is a CSV of `time_s` (seconds from the first frame) and `speed_kmh` (or `speed_mps`),
#   interpolated linearly at each frame's time; a car with a GPS receiver and no speed log gives a **GPS track**
#   instead (`--gps`: a CSV of `time_s,latitude,longitude`, or a GPX file), whose speed is the great-circle
#   (haversine) distance between consecutive fixes over their time step;
# - frames where the car stands still (speed below `min_speed_kmh`) have no parallax to learn from, and are
#   skipped and counted;
# - **without a speed log** the scale is unknown. The import says so (a warning, `"metric_scale": false` in
#   `import.json`), writes a nominal constant speed (`"ego_speed_source": "nominal"`) so that the layout stays
#   readable, and lists the pairs whose images hardly differ (`still_looking`: at the floor of the recording's
#   image differences, which a camera's noise sets), which you may drop from `train.txt`: it cannot tell
#   standing frames for sure. A network trained on it gives distances up to an unknown factor, evaluated with
#   **median scaling** (each prediction times median(ground truth) / median(prediction)), which `syndist
#   evaluate` applies by itself to such a folder;
# - the recording has no semantic labels: `semantic_annotations/gtLabels/` gets all-void (0) images, so that
#   the layout is complete. Every error names the file, and where it helps the line or the frame.

# %%
#| export
class RecordingError(ValueError):
    """A recording, calibration or speed file that cannot be imported; the message names the file."""


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_recording` wrote: ``samples`` samples from ``frames`` decoded frames,
    ``standing`` pairs skipped because the car stood still, ``metric_scale`` whether a speed log fixed it;
    without one, ``still_looking``: the samples whose two images hardly differ (the car may have stood)."""

    out: Path
    frames: int
    samples: int
    standing: int
    metric_scale: bool
    fit_error: float
    still_looking: tuple[str, ...] = ()


def import_recording(out, calibration, video=None, frames=None, speed=None, every: int = 1,
                     fps: float | None = None, camera_name: str = "FV", min_speed_kmh: float = 1.0,
                     max_gap: float = 0.5, max_error: float = 1.0, progress: bool = True, gps=None,
                     gps_max_gap: float = 2.0) -> ImportSummary:
    """Write a recording as a WoodScape-layout dataset that :class:`syndist.data.WoodScapeDataset` reads.

    Frame ``i`` (time ``i / fps`` s) with ``i ≥ 1`` and ``i`` a multiple of ``every`` becomes sample
    ``{n:05d}_{camera_name}``, its previous image frame ``i − 1``; the vehicle files hold both frames'
    timestamps (µs, from the first frame) and speeds (km/h). Pairs whose mean speed is below
    ``min_speed_kmh`` are skipped (the car stands: no parallax); without a speed log such pairs cannot be
    told for sure, and those whose images hardly differ (:func:`still_looking_pairs`) are listed in
    ``import.json`` and a warning instead, for the user to drop from ``train.txt``. Also written: the
    calibration JSON per sample (``camera.to_woodscape``, with the lens's field of view as
    ``intrinsic.max_angle``, so that the pixels beyond it stay invalid), all-void semantic labels,
    ``train.txt`` and ``import.json``.

    Args:
        out: the output folder (created).
        calibration: an OpenCV fisheye calibration file (:func:`syndist.camera_opencv.read_opencv_fisheye`).
        video: a video file (OpenCV's VideoCapture), or ``frames``: a folder of images (name order).
        speed: a speed CSV (:func:`read_speed_log`), or gps: a GPS track (:func:`read_gps_track`: CSV or
            GPX), or neither: scale-ambiguous (a warning, a nominal speed).
        every: keep every ``every``-th frame as a sample.
        fps: frames per second; required for a folder of frames, and overrides the video's own.
        camera_name: one of WoodScape's FV, MVL, MVR, RV (the name the reader selects cameras by).
        min_speed_kmh: pairs slower than this are skipped (with a speed log).
        max_gap: the longest gap (s) accepted between two rows of the speed log; gps_max_gap: between two
            GPS fixes.
        max_error: the largest reprojection difference (pixels) accepted for the lens fit, over the lens's
            field of view (95° off the axis, see ``FisheyeCamera.from_opencv_fisheye``).
        progress: show a tqdm progress bar.

    Returns:
        An :class:`ImportSummary`.

    Raises:
        RecordingError: naming the file: an unreadable video or image, frames of a size other than the
            calibration's, a bad speed log (with its line), no frame to write.
        LensFitError, ValueError: the calibration file (naming it; see ``FisheyeCamera.from_opencv_file``).
    """
    from tqdm import tqdm

    from syndist.data import WOODSCAPE_CAMERAS

    if (video is None) == (frames is None):
        raise ValueError("video, frames: expected exactly one of a video file and a folder of frames")
    check_size("every", every)
    if camera_name not in WOODSCAPE_CAMERAS:
        raise ValueError(f"camera_name: expected one of {', '.join(WOODSCAPE_CAMERAS)}, got {camera_name!r}")
    calibration_path = Path(calibration)
    camera = FisheyeCamera.from_opencv_file(calibration_path, max_error=max_error, dtype=torch.float64)
    calibration_json = camera.to_woodscape(name=camera_name)
    if speed is not None and gps is not None:
        raise ValueError("speed, gps: expected at most one of a speed log and a GPS track, got both")
    log_path = Path(speed if speed is not None else gps) if speed is not None or gps is not None else None
    log = read_speed_log(speed, max_gap) if speed is not None else None if gps is None else \
        read_gps_track(gps, gps_max_gap)
    if video is not None:
        source = Path(video)
        count, video_fps, decoded = _video_frames(source)
        stream = ((f"{source} (frame {i})", frame) for i, frame in enumerate(decoded))
        fps = video_fps if fps is None else fps
    else:
        source = Path(frames)
        if fps is None:
            raise ValueError("fps: expected the frame rate of the folder of frames, got None")
        count, named = _folder_frames(source)
        stream = ((str(path), frame) for path, frame in named)
    check_positive("fps", fps)
    if log is None:
        warnings.warn("no speed log: the imported dataset has no metric scale (a nominal "
                      f"{NOMINAL_SPEED_KMH:g} km/h is written); distances learnt from it are right up to a factor, "
                      "so evaluate with median scaling", stacklevel=2)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    labels = np.zeros((camera.height, camera.width), dtype=np.uint8)
    names, differences, standing, previous, decoded_frames = [], [], 0, None, 0
    bar = tqdm(stream, total=count, desc="syndist import", unit="frame", disable=not progress)
    for i, (where, frame) in enumerate(bar):
        decoded_frames += 1
        if frame.shape[:2] != (camera.height, camera.width):
            raise RecordingError(f"{where}: frame is {frame.shape[1]}×{frame.shape[0]}, but the calibration "
                                 f"{calibration_path} is for {camera.width}×{camera.height}")
        time_us = round(i * 1e6 / fps)
        speed_kmh = NOMINAL_SPEED_KMH if log is None else float(log.at(np.array([i / fps]), log_path)[0])
        vehicle = {"timestamp": str(time_us), "ego_speed": f"{speed_kmh:.6f}",
                   "ego_speed_source": "nominal" if log is None else "measured"}
        if previous is not None and i % every == 0:
            if log is not None and 0.5 * (speed_kmh + float(previous[1]["ego_speed"])) < min_speed_kmh:
                standing += 1
            else:
                stem = f"{len(names):05d}_{camera_name}"
                write_png(out / "rgb_images" / f"{stem}.png", frame, bgr=True, compression=3)
                write_png(out / "previous_images" / f"{stem}_prev.png", previous[0], bgr=True,
                          compression=3)
                write_png(out / "semantic_annotations" / "gtLabels" / f"{stem}.png", labels, compression=3)
                write_json(out / "calibration_data" / "calibration" / f"{stem}.json", calibration_json)
                write_json(out / "vehicle_data" / "rgb_images" / f"{stem}.json", vehicle)
                write_json(out / "vehicle_data" / "previous_images" / f"{stem}.json", previous[1])
                names.append(stem)
                differences.append(float(np.abs(frame.astype(np.int16) - previous[0].astype(np.int16)).mean()))
        previous = (frame, vehicle)
    if not names:
        raise RecordingError(f"{source}: no sample written ({decoded_frames} frames, {standing} standing pairs "
                             f"skipped, every={every})")
    (out / "train.txt").write_text("".join(f"{n}.png\n" for n in names), encoding="utf-8")
    still = [] if log is not None else still_looking_pairs(names, differences)
    if still:
        warnings.warn(f"{len(still)} of {len(names)} pairs hardly differ (at the floor of the recording's image "
                      f"differences): the car may have stood, and a pair without motion teaches no distance; "
                      f"they are listed in {out / 'import.json'} (still_looking): drop them from train.txt if so",
                      stacklevel=2)
    summary = ImportSummary(out, decoded_frames, len(names), standing, log is not None, camera.fit_report.max_error,
                            tuple(still))
    write_json(out / "import.json", {
        "source": str(source), "calibration": str(calibration_path),
        "speed": None if log_path is None else str(log_path), "speed_from": "gps" if gps is not None else "log",
        "fps": fps, "every": every, "frames": decoded_frames, "samples": len(names), "standing_skipped": standing,
        "metric_scale": log is not None, "lens_fit": {"max_error_px": camera.fit_report.max_error,
                                                      "rms_error_px": camera.fit_report.rms_error,
                                                      "max_angle_deg": math.degrees(camera.fit_report.max_angle),
                                                      "pixels_beyond_field_of_view": camera.fit_report.outside},
        "still_looking": still, "semantic_labels": "none (all void)"})
    return summary

# %%
#| hide
from syndist.recording import (  # appendix I: the speed log, the GPS track, the frame readers, the still pairs
    SpeedLog, _folder_frames, _video_frames, read_gps_track, read_speed_log, still_looking_pairs)

# %% [markdown]
# A recording to import. We drive the synthetic street of chapter 02 with a small front camera, write what it
# sees as an mp4 (OpenCV's `mp4v` codec: lossy, like a real camera's), its calibration in OpenCV's format
# (converted from the synthetic camera with `to_opencv_fisheye`) and a speed log. The car stands for the first
# four frames (the world is rendered at one instant), then drives at 30 km/h.

# %%
from syndist.data import WoodScapeDataset
from syndist.world.renderer import World, render
from syndist.world.rig import FRAME_INTERVAL

import tempfile

scratch = tempfile.TemporaryDirectory(prefix="syndist_chapter11_")  # removed when the kernel stops
recording = Path(scratch.name)  # the reader's recording would be here
synthetic = woodscape_camera("FV", 256, 192)
K_syn, D_syn, report_syn = synthetic.to_opencv_fisheye()
print("synthetic camera → OpenCV:", report_syn)
write_opencv_fisheye(recording / "calibration.yaml", K_syn, D_syn, 256, 192)

world = World.generate(seed=3, duration=2.0, speed_kmh=30.0)
still = 4
world_times = [0.5 + max(0, i - still + 1) * FRAME_INTERVAL for i in range(10)]  # frames 0–3 at one instant
writer = cv2.VideoWriter(str(recording / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (256, 192))
renders = []
for t in world_times:
    renders.append(render(world, synthetic, t, supersample=1))
    image = (renders[-1].image[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    writer.write(np.ascontiguousarray(image[..., ::-1]))  # OpenCV writes BGR
writer.release()
rows = [f"{i / 30:.6f},{0.0 if i < still else 30.0}" for i in range(10)]
(recording / "speed.csv").write_text("time_s,speed_kmh\n" + "\n".join(rows) + "\n", encoding="utf-8")

summary = import_recording(recording / "imported", recording / "calibration.yaml", video=recording / "drive.mp4",
                           speed=recording / "speed.csv", progress=False)
print(f"imported {summary.samples} samples from {summary.frames} frames; {summary.standing} pairs of standing "
      f"frames skipped; metric scale: {summary.metric_scale}; lens fit within {summary.fit_error:.3f} px")
dataset = WoodScapeDataset(recording / "imported", split="train", cameras=("FV",), size=None, crop=False)
item = dataset[-1]
true_step = float(world.arc_length(world_times[-1]) - world.arc_length(world_times[-2]))
print(f"{len(dataset)} samples read back; the last: image {tuple(item['image'].shape)}, displacement "
      f"{float(item['displacement']):.4f} m (the world drove {true_step:.4f} m)")
check(summary.standing == still - 1, "the pairs of standing frames are skipped")
compare("displacement from speed × time", item["displacement"], torch.tensor(true_step), atol=1e-4, rtol=0)
compare("image read back (mp4 is lossy)", (item["image"] - renders[-1].image[0]).abs().mean(),
        torch.tensor(0.0), atol=0.03, rtol=0)

# %% [markdown]
# The import works for any fisheye that OpenCV calibrated. Two things to know when training on it: the reader's
# default crop boxes (`crop=True`) are WoodScape's, cut for the bumper of WoodScape's car; for your own camera
# pass `crop=False` or your own boxes. And the labels are all void: train the distance alone (the
# `distance_only` row of chapter 06's ablations) or bring labels of your own.
#
# ## 3 · Point clouds
#
# A distance map is a point cloud: each pixel's unit ray times its distance is the point the pixel sees,
# $\mathbf{X}_p = D_p\,\mathbf{r}_p$, in the camera frame (chapter 01's convention makes the same line work for
# a pinhole camera, whose rays have $z = 1$ and whose range is depth). Through the extrinsic
# $T_{v \leftarrow c} = [R \mid t]$, the camera → vehicle transform of the calibration, the points move to the
# car's frame (ISO 8855: x forward, y left, z up, the origin on the ground under the rear axle):
# $\mathbf{X}^v = R\,\mathbf{X} + t$. `write_ply` writes them, coloured, in the PLY format that MeshLab,
# CloudCompare or Open3D open.

# %%
#| export deploy
"""Point clouds (chapter 11): the points a distance map sees, in the camera or the vehicle frame, as PLY files.

The recording import, the ONNX export and ``syndist predict``'s point clouds are in ``syndist.recording``,
``syndist.onnx_export`` and ``syndist.predict``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from syndist.validation import check_shape

FRAMES = ("camera", "vehicle")


def point_cloud(distance: torch.Tensor, camera, image: torch.Tensor | None = None, frame: str = "camera"):
    """The points a range map sees: ``X = rays × range`` (unit rays and distance for a fisheye camera, z = 1
    rays and depth for a pinhole one), in the camera frame or, through ``camera.extrinsic`` (camera →
    vehicle), the vehicle frame.

    Args:
        distance: B×1×H×W metres (0 or less: no value), at the camera's image size.
        camera: a ``FisheyeCamera`` or ``PinholeCamera`` batch of B (or 1).
        image: optional B×3×H×W colours in [0, 1].
        frame: ``"camera"`` (OpenCV axes) or ``"vehicle"`` (ISO 8855).

    Returns:
        (points B×3×N, colours B×3×N or None, valid B×N bool) with N = H·W in row-major pixel order; valid:
        a positive, finite range inside the lens's field of view.

    Example:
        >>> points, colours, valid = point_cloud(render.range_map, camera, render.image, frame="vehicle")
        >>> write_ply("frame.ply", points[0][:, valid[0]], colours[0][:, valid[0]])
    """
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {', '.join(FRAMES)}, got {frame!r}")
    sizes = check_shape("distance", distance, "B×1×H×W", {"H": camera.height, "W": camera.width})
    if image is not None:
        check_shape("image", image, "B×3×H×W", sizes)
    B, N = sizes["B"], camera.height * camera.width
    rays = camera.rays().to(distance.dtype).reshape(camera.batch_size, 3, N)  # B×3×N
    points = rays * distance.reshape(B, 1, N)
    valid = (distance.reshape(B, N) > 0) & torch.isfinite(distance.reshape(B, N))
    if hasattr(camera, "fov_mask"):
        valid &= camera.fov_mask().reshape(camera.batch_size, N).to(valid.device)
    if frame == "vehicle":
        extrinsic = camera.extrinsic.to(distance.dtype)  # B×4×4
        points = extrinsic[:, :3, :3] @ points + extrinsic[:, :3, 3:]
    colours = None if image is None else image.reshape(B, 3, N)
    return points, colours, valid


def write_ply(path, points: torch.Tensor, colours: torch.Tensor | None = None) -> Path:
    """Write points (3×N, metres) and optional colours (3×N in [0, 1]) as a binary little-endian PLY file
    (vertices ``x, y, z`` float32 and ``red, green, blue`` uint8)."""
    check_shape("points", points, "3×N")
    n = points.shape[1]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        check_shape("colours", colours, "3×N", {"N": n})
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(n, dtype=fields)
    xyz = points.detach().cpu().double().numpy()
    for i, axis in enumerate("xyz"):
        vertices[axis] = xyz[i]
    if colours is not None:
        rgb = (colours.detach().cpu().double().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        for i, channel in enumerate(("red", "green", "blue")):
            vertices[channel] = rgb[i]
    header = ["ply", "format binary_little_endian 1.0", "comment syndist point cloud (metres)",
              f"element vertex {n}"] + [f"property {'float' if t == '<f4' else 'uchar'} {name}" for name, t in fields]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\n".join(header + ["end_header"]) + "\n").encode("ascii") + vertices.tobytes())
    return path

# %% [markdown]
# The check uses the world's own geometry: the road and its markings are the plane $z = 0$ of the vehicle frame
# (the car drives on a flat street), so the ground-truth distance of the frame we imported, turned into points,
# must put every road pixel on it.

# %%
from syndist.woodscape import LANEMARKS, ROAD

frame_render = renders[-1]
points, colours, valid = point_cloud(frame_render.range_map, synthetic, frame_render.image, frame="vehicle")
on_road = valid[0] & ((frame_render.semantic[0] == ROAD) | (frame_render.semantic[0] == LANEMARKS)).reshape(-1)
height = points[0, 2, on_road]
print(f"{int(valid.sum())} points, {int(on_road.sum())} on the road: height above the road "
      f"{float(height.abs().max()) * 1000:.2f} mm at most")
compare("road points' height in the vehicle frame (m)", height.abs().max(), torch.tensor(0.0), atol=1e-3, rtol=0)
ply = write_ply(recording / "frame.ply", points[0][:, valid[0]], colours[0][:, valid[0]])
print(f"wrote {ply.name}: {ply.stat().st_size / 1e6:.2f} MB")

# %% [markdown]
# What a trained network's point cloud looks like beside the truth: one held-out front-camera frame of `make
# demo` (chapter 09's ten-minute laptop run, on drives it never saw), the network's predicted distance and the
# rendered ground truth at the network's 128×64 input, both through the same camera into the vehicle frame. The
# files are that run's small outputs (`results/demo/point_cloud.npz` and `.json`, written by
# `scripts/demo_point_cloud.py`; the JSON holds the command, the commit and the camera; the run's own provenance
# is `results/demo/provenance.json`). The frame is a typical one: its Abs Rel is close to the front camera's
# over the whole test set. Points within 25 m and above the road, seen from above.

# %%
import json

from syndist.literate import find_root

demo = find_root() / "results" / "demo"
frame_meta = json.loads((demo / "point_cloud.json").read_text())
arrays = np.load(demo / "point_cloud.npz")
demo_camera = FisheyeCamera.from_woodscape(frame_meta["camera"])
demo_image = torch.from_numpy(arrays["image"]).float()[None] / 255
clouds = {name: point_cloud(torch.from_numpy(arrays[name].astype(np.float32))[None, None], demo_camera,
                            demo_image, frame="vehicle")
          for name in ("ground_truth", "predicted")}
truth_points, _, truth_valid = clouds["ground_truth"]
predicted_points, _, predicted_valid = clouds["predicted"]
truth_range = truth_points[0].sub(demo_camera.extrinsic[0, :3, 3:]).norm(dim=0)  # metres from the camera
near = truth_valid[0] & predicted_valid[0] & (truth_range < 25) & (truth_points[0, 2] > 0.05)
error = (predicted_points[0] - truth_points[0]).norm(dim=0)[near] / truth_range[near]
front = json.loads((demo / "metrics_by_camera.json").read_text())["FV"]["model"]["abs_rel"]
print(f"{frame_meta['frame']} (step {frame_meta['checkpoint_step']}): Abs Rel {frame_meta['abs_rel']:.3f} "
      f"(the front camera over the test set: {front:.3f}); {int(near.sum())} points shown; median distance "
      "between a predicted point and its true one:")
for low, high in ((0, 5), (5, 10), (10, 15), (15, 25)):
    band = (truth_range[near] >= low) & (truth_range[near] < high)
    print(f"  {low:2d}–{high:2d} m from the camera: {float(error[band].median()) * 100:5.1f} % of the range "
          f"({int(band.sum())} points)")
check(abs(frame_meta["abs_rel"] - front) < 0.02, "the pictured frame is a typical one of the test set")


def birds_eye(ax, points, keep, **style):
    """Scatter x (forward) against y (left, drawn to the left) of the points where ``keep``."""
    x, y = points[0, 0, keep].numpy(), points[0, 1, keep].numpy()
    ax.scatter(-y, x, s=2, **style)


fig, (ax_image, ax) = plt.subplots(1, 2, figsize=(11, 5.5), gridspec_kw={"width_ratios": [1, 1.2]})
ax_image.imshow(arrays["image"].transpose(1, 2, 0))
ax_image.set(title=f"held-out frame {frame_meta['frame']} (network input)", xticks=[], yticks=[])
birds_eye(ax, truth_points, near, color="0.55")
birds_eye(ax, predicted_points, near, color="tab:orange")
ax.plot([0], [0], "k^", ms=8)
handles = [plt.Line2D([], [], ls="", marker="o", color="0.55", label="ground truth"),
           plt.Line2D([], [], ls="", marker="o", color="tab:orange", label="predicted (make demo's network)"),
           plt.Line2D([], [], ls="", marker="^", color="k", label="rear axle (vehicle origin)")]
ax.set(xlabel="← left   y (m)   right →", ylabel="x forward (m)", aspect="equal",
       title="Bird's-eye view, points above the road (vehicle frame)")
ax.legend(handles=handles, loc="lower right", fontsize=8)
plt.show()

# %% [markdown]
# Read the cloud by range, as the printed bands do. Between 5 and 15 m the median point lies within 4 to 7 % of
# its range of the true one, and the street's layout, the walls and the parked cars, is there, if smeared:
# single points stray by metres. Beyond 15 m the network bends the walls inwards: far surfaces seen edge-on move
# little between frames, so the photometric loss says little about them, and ten minutes at 128×64 leave them
# too close. The nearest points, the side of the van parked at the right of the image, 3 to 5 m away and seen
# through the edge of the lens, are placed worst of all. A self-supervised network trained on a laptop is not a
# LiDAR; chapter 09's longer schedules are how it gets closer.

# %% [markdown]
# ## 4 · The network in ONNX
#
# The paper chose ResNet-18 as its encoder because larger ones improved the distance little, and adds that it
# "would also aid in obtaining real-time performance on low-power embedded systems" (supplementary Sec. 2).
# Those run ONNX models, through `onnxruntime`, TensorRT or a vendor's compiler, not PyTorch. The inference
# network is the encoder and the two decoders, image in, distance and semantic logits out: the pose network and
# the losses only train it.
#
# Two of its layers are this course's own, chapter 05's attention and chapter 06's pixel-adaptive convolution,
# and their fast forms (loops over the $k^2$ offsets writing into preallocated buffers) do not trace into ONNX
# in reasonable time. `export_onnx` (`syndist export-onnx`) therefore swaps in forms made of standard operators
# only, with the same values, and exports with PyTorch's own `torch.onnx.export` (`dynamo=True`; the `onnx`
# extra); how, is {doc}`appendix I <i_your_own_data>`.
#
# The export, and the check that matters: `onnxruntime`, a runtime that shares no code with PyTorch, gives the
# same distance and semantics on an image of the synthetic street. An untrained network does for the check, and
# the same function exports a trained one: `syndist export-onnx --checkpoint RUN/checkpoints/step_0001000.pt
# --out model.onnx` takes a checkpoint of `syndist train` (the network built from the run's configuration, at
# the run's size unless `--size` says otherwise) or a file saved with `torch.save(model.state_dict(), path)`.
# The same cell measures the latency of each on this page's CPU, a few interleaved runs each.

# %%
import statistics
import tempfile

import onnxruntime

from syndist.onnx_export import export_onnx
from syndist.models.syndistnet import SynDistNet

torch.manual_seed(0)
network = SynDistNet().eval()
onnx_path = export_onnx(network, recording / "syndistnet.onnx", width=256, height=128)
runtime = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
street = torch.nn.functional.interpolate(frame_render.image, size=(128, 256), mode="area")
with torch.no_grad():
    expected = network(street)
distance_onnx, semantic_onnx = runtime.run(None, {"image": street.numpy()})
max_distance = float(np.abs(distance_onnx - expected["distance"].numpy()).max())
max_logit = float(np.abs(semantic_onnx - expected["semantic"].numpy()).max())
print(f"{onnx_path.name}: {onnx_path.stat().st_size / 1e6:.1f} MB; onnxruntime − PyTorch: distance "
      f"{max_distance:.1e} m, logits {max_logit:.1e}")
compare("ONNX distance (m)", torch.from_numpy(distance_onnx), expected["distance"], atol=1e-4, rtol=1e-5)
compare("ONNX semantic logits", torch.from_numpy(semantic_onnx), expected["semantic"], atol=1e-4, rtol=1e-5)

timings = {"PyTorch eager": [], "onnxruntime": []}
for _ in range(3):
    for name, run in (("PyTorch eager", lambda: network(street)),
                      ("onnxruntime", lambda: runtime.run(None, {"image": street.numpy()}))):
        with torch.no_grad():
            start = time.perf_counter()
            run()
            timings[name].append(time.perf_counter() - start)
eager_ms, onnx_ms = (statistics.median(timings[n]) * 1000 for n in timings)
print(f"256×128, batch 1, {torch.get_num_threads()} thread(s): PyTorch eager {eager_ms:.0f} ms, onnxruntime "
      f"{onnx_ms:.0f} ms (median of 3): ratio {eager_ms / onnx_ms:.2f}")

# %% [markdown]
# Read the ratio before celebrating: what onnxruntime runs is not quite the network PyTorch runs, but the one
# with the exportable layers. `bench/onnx.py` separates the two effects by timing a third variant, PyTorch
# running the exportable layers (the exported graph, run eagerly), at the paper's 512×256, and prints the ratios
# measured in one run: `python bench/onnx.py --size 512x256 --threads 1`.
#
# ## 5 · Your recording, end to end
#
# The whole path for a recording of one's own, in four commands (a car with a GPS receiver and no speed log
# passes `--gps track.csv` or `--gps track.gpx` instead of `--speed`):
#
# ```bash
# syndist import --video drive.mp4 --calibration opencv.yaml --speed speed.csv --out data/mine
# syndist train --config configs/laptop.yaml --set data.source=woodscape data.root=data/mine \
#     data.crop=false data.cameras=[FV] model.use_semantic_head=false model.use_semantic_guidance=false \
#     pose_prior=free --out runs/mine
# CKPT=$(ls runs/mine/checkpoints/step_*.pt | tail -n 1)   # the newest checkpoint
# syndist predict --checkpoint $CKPT --input drive.mp4 --calibration opencv.yaml \
#     --point-clouds --out predictions/
# syndist export-onnx --checkpoint $CKPT --out mine.onnx
# ```
#
# The imported folder has no semantic labels, hence a distance-only network, and no ego-vehicle crop of
# WoodScape's. A calibration from `cv2.fisheye.calibrate` says how the lens projects, not where the camera sits
# on the car, so the pose network predicts the camera's own motion in six free numbers (`pose_prior=free`):
# chapter 09's planar prior reads the motion in the car's frame and needs the camera's mounting. Where the
# calibration file has it (an `extrinsic`, the 4×4 camera → vehicle transform, x forward and z up, as
# WoodScape's files give it), leave `pose_prior=free` out, and `--frame vehicle` puts the point clouds in the
# car's frame. Without a speed log (or a GPS track) the distance comes out in an unknown unit: `syndist
# evaluate` on such a folder median-scales every prediction (it reads `import.json`; `--no-median-scaling` turns
# that off), which is all a scale-less network can be measured by.
#
# `syndist predict` on a video writes `drive_predictions.mp4` (the network's input beside its distance) and,
# with `--point-clouds`, one coloured `drive_00012.ply` per frame (`point_cloud` above, the calibration resized
# to the network's input; appendix I); given the imported `rgb_images/`, it finds each image's calibration in
# the folder. `tests/test_own_camera_roundtrip.py` runs the four steps on a small synthetic recording, with and
# without the extrinsic, and checks the clouds against the camera's rays and the world's ray-traced geometry.

# %%
#| hide
print(f"chapter ran in {time.perf_counter() - chapter_start:.0f} s")

# %% [markdown]
# ## Summary
#
# - OpenCV's fisheye model (Kannala–Brandt, $r = f\theta(1 + d_1\theta^2 + \cdots + d_4\theta^8)$) and
#   WoodScape's ($\rho = k_1\theta + \cdots + k_4\theta^4$) are both radial; $a = f_y/f_x$ and the principal
#   point carry over exactly, and the radius is a least-squares fit over the pixels within the lens's field of
#   view (95° off the axis by default, `max_angle=`), weighted by $\cos^2\varphi + a^2\sin^2\varphi$ to sum
#   squared reprojection differences; the corners beyond it are invalid in the camera (`fov_mask`, `project`'s
#   `valid`). `FisheyeCamera.from_opencv_fisheye` reports the largest difference in pixels (under 0.5 px for a
#   typical lens and a wide one, against `cv2.fisheye.projectPoints`) and refuses a lens beyond the bound (1 px
#   by default); `to_opencv_fisheye` goes back; `read_opencv_fisheye` reads `cv2.FileStorage` files.
# - `syndist import --video drive.mp4 --calibration calib.yaml --speed speed.csv --out DIR` writes the
#   WoodScape layout that `WoodScapeDataset` reads: frames decoded by OpenCV, speeds interpolated at the frame
#   times (or computed from a GPS track, `--gps`), pairs where the car stands skipped; without either, a
#   warning: the scale is unknown, and `syndist evaluate` median-scales the predictions on that folder.
# - `point_cloud(distance, camera, image, frame)` is rays × range, in the camera frame or, through the
#   extrinsic, the vehicle's; `write_ply` writes it. The ground truth's road points lie on $z = 0$ within the
#   millimetre the check allows. `syndist predict --point-clouds` writes one per frame, and a video of a video's
#   predictions.
# - `export_onnx` (`syndist export-onnx`) exports the inference network with the attention and PAC layers in
#   standard operators (attention by `unfold`, PAC as $k^2$ shifted 1×1 convolutions), which the fast loops are
#   not; `onnxruntime` gives the same outputs to float32 rounding.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021. Sec. 3.1 (view synthesis through the fisheye projection, FisheyeDistanceNet's
#   scale recovery), Sec. 5 (scale from the vehicle's speed and time), supplementary Sec. 2 (real-time
#   performance on low-power embedded systems).
# - J. Kannala, S. S. Brandt. *A Generic Camera Model and Calibration Method for Conventional, Wide-Angle, and
#   Fish-Eye Lenses.* IEEE TPAMI 28(8), 2006 (the odd polynomial in θ).
# - OpenCV, `cv2.fisheye` module documentation: the projection
#   $\theta_d = \theta(1 + k_1\theta^2 + k_2\theta^4 + k_3\theta^6 + k_4\theta^8)$, `projectPoints`, `calibrate`;
#   `cv2.FileStorage` for YAML, XML and JSON.
# - S. Yogamani et al. *WoodScape: A Multi-Task, Multi-Camera Fisheye Dataset for Autonomous Driving.* ICCV
#   2019 (the fourth-order radial polynomial and the dataset layout).
# - P. Bourke, *PLY — Polygon File Format* (the vertex format written by `write_ply`).
# - ONNX and ONNX Runtime documentation (onnx.ai, onnxruntime.ai); PyTorch's `torch.onnx.export` with
#   `dynamo=True`.
#
# ## Exercise
#
# `exercises/11_your_own_camera.py`: invert OpenCV's distorted angle by Newton's method and fit WoodScape's
# polynomial to it by weighted least squares, graded against the conditions a solution must meet.
