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
# # 03 · View synthesis on fisheye and pinhole cameras
#
# Chapter 00 promised a training signal without labels: if the network's distance and the pose between two
# frames are right, the previous frame can be **warped** into the current one, and the difference between
# the warped and the real frame tells the network how wrong it is. This chapter builds that warp, once, for
# both camera models, and shows that it really carries the information: from the photometric error alone we
# will recover the car's motion to a centimetre, and a coarse distance map.
#
# SynDistNet states it in one sentence and one loss (Ravi Kumar et al., WACV 2021, Sec. 3.1):
#
# > View synthesis is performed by incorporating the projection functions from FisheyeDistanceNet […].
# > Our self-supervised objective loss consists of a reconstruction matching term $\mathcal{L}_r$ that is
# > calculated between the reconstructed $\hat{I}_{t'\to t}$ and original $I_t$ target images […]
#
# $$\begin{aligned}
#   \tilde{\mathcal{L}}_{r}(I_t,\hat I_{t' \to t}) &= \omega\,\frac{1 - \text{SSIM}(I_t,\hat I_{t' \to t})}{2}
#   + (1-\omega)\,\big\| I_t - \hat I_{t' \to t} \big\|, \\
#   \mathcal{L}_{r} &= \min_{t^\prime \in \{t+1,t-1\}} \tilde{\mathcal{L}}_r(I_t, \hat I_{t' \to t}),
# \end{aligned}$$
#
# with $T_{t \to t'} \in \mathrm{SE}(3)$ "predicting a set of 6 degrees of freedom" and
# $t' \in \{t+1, t-1\}$. The reconstruction $\hat I_{t'\to t}$ is what this chapter computes. Written out
# (FisheyeDistanceNet, Kumar et al., ICRA 2020, and monodepth2 for the pinhole case):
#
# $$\hat I_{t'\to t}(p) = I_{t'}\Big\langle \pi\big(T_{t\to t'}\; \hat D_t(p)\, \mathbf{r}(p)\big)\Big\rangle,$$
#
# read from the inside out: the ray $\mathbf{r}(p)$ of target pixel $p$ (chapter 01: unit-norm for a
# fisheye, $z=1$ for a pinhole), scaled by the range $\hat D_t(p)$ (distance or depth), gives a 3D point in
# camera $t$; the pose $T_{t\to t'}$ moves it into camera $t'$; the lens model $\pi$ projects it to a pixel of
# $I_{t'}$; and $\langle\cdot\rangle$ samples the source image there, **bilinearly**, so that the result is
# differentiable in the pixel position and therefore in $\hat D_t$ and $T_{t\to t'}$ (the spatial
# transformer of Jaderberg et al., 2015). Section by section: poses, back-projection, sampling, the valid
# mask, then the experiments.

# %%
#| hide
import math

import cv2
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry import warp_frame_depth
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from syndist.camera import FisheyeCamera
from syndist.grading import check, compare
from syndist.scenes import sample_pair
from syndist.woodscape import woodscape_camera
from syndist.world.rig import kitti_camera

torch.manual_seed(0)
torch.set_num_threads(1)  # small tensors (≤ 150 k elements) in long loops: a second thread only adds overhead

# %% [markdown]
# ## 1 · Rigid motion from six numbers
#
# A pose network outputs six numbers per pair of frames: a rotation vector $\boldsymbol\omega$ (axis times
# angle, radians) and a translation $\mathbf{t}$ (metres). The rotation matrix is the exponential of the
# skew matrix $[\boldsymbol\omega]_\times$, Rodrigues' formula with $\theta = \lVert\boldsymbol\omega\rVert$
# and $\mathbf{k} = \boldsymbol\omega / \theta$:
#
# $$\begin{aligned}
#   R &= \exp([\boldsymbol\omega]_\times) = I + \sin\theta\,[\mathbf{k}]_\times + (1-\cos\theta)\,[\mathbf{k}]_\times^2, \\
#   T &= \begin{bmatrix} R & \mathbf{t} \\ \mathbf{0}^\top & 1 \end{bmatrix}, \qquad
#   \mathbf{X}' = R\,\mathbf{X} + \mathbf{t}.
# \end{aligned}$$
#
# The formula divides by $\theta$, and the pose network starts near $\boldsymbol\omega = 0$: kornia's
# `axis_angle_to_rotation_matrix` switches to the Taylor series there, so both values and gradients are
# finite at the identity (the experiment of section 7 starts exactly there). Inversion needs no matrix
# inverse, $T^{-1} = [R^\top \;\; -R^\top\mathbf{t}]$, and composition is a product; the names say which
# frame goes where (`T_a_from_b` takes points of frame b into frame a), so a chain reads right to left like
# the maths.
#
# Every public function checks its inputs with chapter 01's `check_shape` (module `syndist.validation`), the
# course's one error style: the argument's name, then expected against actual. The functions that take data
# (range maps, images, the pose of a warp) also reject NaN and ±∞: a NaN distance would otherwise land on no
# pixel, be marked invalid, and vanish from the loss without a word. The pose algebra lets NaN propagate.

# %%
#| default_exp geometry
#| export
"""Rigid motion and view synthesis: poses from axis-angle, back-projection along a camera's rays,
reprojection into a neighbouring frame and sampling it there (chapter 03).

Conventions (the repository's ``CONTRIBUTING.md``): OpenCV camera axes; a pose ``T_t→s`` is ``B×4×4`` and
takes points in camera ``t``'s frame into camera ``s``'s frame (``X_s = R X_t + t``); range maps are
``B×1×H×W`` metres (distance for a fisheye camera, depth for a pinhole one), matched by the camera's rays so
that ``points = rays * range``; pixel ``(0, 0)`` is the centre of the top-left pixel and sampling uses
``align_corners=True`` with ``2u/(W−1) − 1``.

Bad values: the functions that take data — range maps, images, the pose of a warp (``back_project``,
``reproject``, ``view_synthesis``, ``visible_in_source``) — reject NaN and ±∞ with an error naming the argument,
since a non-finite range would otherwise become an invalid pixel without a word (one check per argument, a
synchronisation on a GPU). The pose algebra (``pose_from_axis_angle``, ``invert_pose``, ``compose``,
``transform_points``, ``range_in_camera``, ``pixels_to_grid``) is elementwise and lets NaN propagate; a
non-finite pose is then rejected by the warp that uses it.
"""

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from syndist.validation import check_finite, check_floating, check_shape


# %%
#| export
def pose_from_axis_angle(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """The rigid motion ``T = [R t; 0 1]`` from a rotation vector and a translation.

    ``R = exp([ω]×)`` by Rodrigues' formula (kornia's ``axis_angle_to_rotation_matrix``, which takes a Taylor
    branch near ``ω = 0``, so values and gradients are finite at the identity); the rotation is applied first,
    then the translation: ``X' = R X + t``.

    Args:
        axis_angle: ``B×3`` rotation vectors ``ω`` (unit axis × angle, radians).
        translation: ``B×3`` translations ``t`` (metres).

    Returns:
        ``B×4×4`` poses.

    Example:
        A quarter turn about the camera's y axis (down) then one metre forward maps the point one metre ahead,
        ``(0, 0, 1)``, to ``(1, 0, 1)``: the rotation swings z onto x, the translation adds one metre to z.
    """
    sizes = check_shape("axis_angle", axis_angle, "B×3")
    check_shape("translation", translation, "B×3", sizes)
    rotation = axis_angle_to_rotation_matrix(axis_angle)  # B×3×3
    top = torch.cat([rotation, translation.unsqueeze(2)], dim=2)  # B×3×4
    bottom = torch.zeros_like(top[:, :1])  # B×1×4
    bottom[:, 0, 3] = 1.0
    return torch.cat([top, bottom], dim=1)  # B×4×4


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """The inverse of a rigid motion, ``T⁻¹ = [Rᵀ  −Rᵀt; 0 1]`` (exact for a rotation, no matrix inverse).

    Args:
        T: ``B×4×4`` poses ``T_a→b``.

    Returns:
        ``B×4×4`` poses ``T_b→a``.
    """
    check_shape("T", T, "B×4×4")
    R_transposed = T[:, :3, :3].transpose(1, 2)  # B×3×3
    top = torch.cat([R_transposed, -R_transposed @ T[:, :3, 3:]], dim=2)  # B×3×4
    return torch.cat([top, T[:, 3:]], dim=1)  # B×4×4, the last row [0 0 0 1] unchanged


def compose(T_a_from_b: torch.Tensor, T_b_from_c: torch.Tensor) -> torch.Tensor:
    """Chain two motions: ``T_c→a = T_b→a · T_c→b`` (points of frame c go to b, then to a).

    Args:
        T_a_from_b: ``B×4×4``, takes points in frame b into frame a.
        T_b_from_c: ``B×4×4``, takes points in frame c into frame b.

    Returns:
        ``B×4×4``, takes points in frame c into frame a.
    """
    sizes = check_shape("T_a_from_b", T_a_from_b, "B×4×4")
    check_shape("T_b_from_c", T_b_from_c, "B×4×4", sizes)
    return T_a_from_b @ T_b_from_c


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid motion to points: ``X' = R X + t``.

    Args:
        T: ``B×4×4`` poses.
        points: ``B×3×N`` points (metres).

    Returns:
        ``B×3×N`` points in the frame ``T`` maps into.
    """
    sizes = check_shape("T", T, "B×4×4")
    check_shape("points", points, "B×3×N", sizes)
    # R @ X, then t added in place: no 4×N homogeneous copy of the points, and no strided copy of the
    # broadcast t into the output either (what baddbmm(t, R, X) does first, a pass twice as slow as the add).
    return torch.bmm(T[:, :3, :3], points).add_(T[:, :3, 3:])


# %% [markdown]
# A check against an independent implementation, OpenCV's `cv2.Rodrigues`, and against the algebra: a pose
# composed with its inverse is the identity, and the example of the docstring holds.

# %%
generator = torch.Generator().manual_seed(0)
axis_angle = (torch.rand(3, 3, generator=generator, dtype=torch.float64) * 2 - 1) * 2.0
translation = torch.randn(3, 3, generator=generator, dtype=torch.float64)
T = pose_from_axis_angle(axis_angle, translation)
R_opencv = np.stack([cv2.Rodrigues(axis_angle[i].numpy())[0] for i in range(3)])
compare("R vs OpenCV's Rodrigues", T[:, :3, :3], R_opencv, atol=1e-12, rtol=0)
compare("T · T⁻¹ = I", compose(T, invert_pose(T)), torch.eye(4, dtype=torch.float64).expand(3, 4, 4), atol=1e-12, rtol=0)
quarter_turn = pose_from_axis_angle(torch.tensor([[0.0, math.pi / 2, 0.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
moved = transform_points(quarter_turn, torch.tensor([[[0.0], [0.0], [1.0]]]))
compare("quarter turn of (0, 0, 1)", moved.flatten(), torch.tensor([1.0, 0.0, 1.0]), atol=1e-6, rtol=0)

# %% [markdown]
# ## 2 · Which way the pose points: the convention for $t-1$ and $t+1$
#
# Every self-supervised depth code has had a bug where the pose was applied the wrong way round, so the
# course writes the convention down **once**, here, and everything else calls this function (the repository's
# `CONTRIBUTING.md` lists it with the other conventions: frames, units, pixel centres).
#
# - View synthesis reconstructs the **target** frame $t$ from a **source** frame $t' = t\pm1$ and needs
#   $T_{t\to t'}$: points of camera $t$ into camera $t'$.
# - The pose network always sees the two frames **in temporal order**, $(I_{t-1}, I_t)$ or $(I_t, I_{t+1})$,
#   and predicts the motion $T_{\text{earlier}\to\text{later}}$; it only ever learns "the car moved forward".
#   Hence $T_{t\to t+1}$ is the prediction, and $T_{t\to t-1}$ is its inverse (monodepth2's rule).
# - This departs from the paper's notation on purpose. SynDistNet writes the pose network as
#   $g_T:(I_t, I_{t'}) \mapsto T_{t\to t'}$, the target frame first, for both $t' = t-1$ and $t' = t+1$. The
#   course orders the two frames in time instead, as monodepth2 does and as the authors' own code (OmniDet)
#   does; for $t' = t+1$ the two readings coincide, and for $t' = t-1$ the course's network sees
#   $(I_{t-1}, I_t)$ and `pose_to_neighbour` inverts its output into the paper's $T_{t\to t-1}$.
# - The synthetic data of chapter 02 stores the ground truth in the same terms: `T_prev_from_current` is
#   $T_{t\to t-1}$, what `view_synthesis` takes with `image_prev` as the source.


# %%
#| export
def pose_to_neighbour(axis_angle: torch.Tensor, translation: torch.Tensor, offset: int) -> torch.Tensor:
    """The pose ``T_t→t'`` that view synthesis needs, from a pose network's output for the pair ``(t, t')``.

    The one convention of the course for neighbouring frames: the pose network always sees the two frames
    **in temporal order**, ``(I_{t−1}, I_t)`` for ``offset = −1`` and ``(I_t, I_{t+1})`` for ``offset = +1``,
    and its 6-vector ``(ω, t)`` is the motion from the earlier camera frame to the later one,
    ``T_earlier→later``. Hence ``T_t→t+1`` is the prediction itself and ``T_t→t−1`` is its inverse. (The
    paper writes ``g_T: (I_t, I_t′) → T_t→t′``, the target first; the course orders the frames in time, as
    monodepth2 does, and this function returns the paper's ``T_t→t′`` either way.)

    Args:
        axis_angle: ``B×3`` rotation vectors (radians) predicted for the ordered pair.
        translation: ``B×3`` translations (metres) predicted for the ordered pair.
        offset: ``−1`` (previous frame) or ``+1`` (next frame).

    Returns:
        ``B×4×4`` ``T_t→t'``: points in the target camera ``t`` into the source camera ``t' = t + offset``.
    """
    if offset not in (-1, 1):
        raise ValueError(f"offset: expected -1 or +1, got {offset}")
    T_earlier_to_later = pose_from_axis_angle(axis_angle, translation)
    return T_earlier_to_later if offset == 1 else invert_pose(T_earlier_to_later)


# %% [markdown]
# Check it with a car driving one metre forward per frame: a point five metres ahead of camera $t$ is six
# metres ahead of camera $t-1$ and four ahead of camera $t+1$. In the earlier camera's frame, the later
# camera sits at $z = +1$, so $T_{\text{earlier}\to\text{later}}$ translates by $-1$.

# %%
forward_one_metre = torch.tensor([[0.0, 0.0, -1.0]])  # T_earlier→later of a car driving 1 m along +z
point_ahead = torch.tensor([[[0.0], [0.0], [5.0]]])
for offset, expected_z in [(-1, 6.0), (+1, 4.0)]:
    z = transform_points(pose_to_neighbour(torch.zeros(1, 3), forward_one_metre, offset), point_ahead)[
        0, 2, 0
    ]
    compare(f"frame t{offset:+d}: metres ahead", z, expected_z, atol=1e-6, rtol=0)

# %% [markdown]
# ## 3 · Back-projection along the camera's rays
#
# The obvious back-projection is the pinhole one that every monocular depth tutorial writes:
# $\mathbf{X} = z\,K^{-1}(u, v, 1)^\top$. It bakes in two assumptions that a fisheye lens breaks: that pixels
# map to rays through a matrix, and that the network's output is a depth $z$. At the edge of a 190° lens a
# ray is perpendicular to the optical axis and $z = 0$ for every point on it.
#
# Chapter 01's cameras hide the lens behind `camera.rays()`, a `B×3×H×W` ray per pixel, scaled to the
# range the camera's network predicts: unit-norm for a fisheye (range = distance), $z=1$ for a pinhole
# (range = depth). Back-projection is then one product for both models, $\mathbf{X}(p) = D(p)\,\mathbf{r}(p)$,
# and reprojection is the camera's own `project`. A batch may mix cameras with different intrinsics (the
# four WoodScape cameras, or crops of one), as long as they share the image size.


# %%
#| export
def back_project(range_map: torch.Tensor, camera) -> torch.Tensor:
    """Lift every pixel of a range map to a 3D point: ``X(p) = D(p) · r(p)``.

    ``camera.rays()`` are unit-norm for a fisheye camera (``range_map`` is distance along the ray) and have
    ``z = 1`` for a pinhole camera (``range_map`` is depth), so one product serves both models.

    Args:
        range_map: ``B×1×H×W`` distance or depth (metres), as ``camera.range_kind`` says.
        camera: a ``FisheyeCamera`` or ``PinholeCamera`` of batch ``B`` (or 1, shared by the batch) and
            size ``W×H``.

    Returns:
        ``B×3×H×W`` points in the camera's frame (metres).

    Raises:
        ValueError: a wrong shape, or a NaN or infinite range (``"range_map: expected finite values, got nan
            at index (0, 0, 3, 5)"``).
    """
    check_shape("range_map", range_map, "B×1×H×W", {"H": camera.height, "W": camera.width})
    check_finite("range_map", range_map)
    if camera.batch_size not in (1, range_map.shape[0]):
        raise ValueError(f"camera: expected a batch of {range_map.shape[0]} (or 1), got {camera.batch_size}")
    return camera.rays() * range_map


# %%
#| export
MIN_DEPTH = 1e-3
"""Metres: a point closer than this to a pinhole camera's image plane, or behind it, does not project."""


def _source_points(range_map: torch.Tensor, T: torch.Tensor, camera) -> torch.Tensor:
    """``B×3×N`` points of the target's pixels in the source camera's frame, ``T_t→s · D(p) r(p)``."""
    points = back_project(range_map, camera)  # B×3×H×W
    B = points.shape[0]
    check_shape("T", T, "B×4×4", {"B": B})
    check_finite("T", T)
    return transform_points(T, points.reshape(B, 3, camera.height * camera.width))  # B×3×N


def reproject(range_map: torch.Tensor, T: torch.Tensor, camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel lands in the source image: ``p' = π(T_t→s · D(p) · r(p))``.

    Args:
        range_map: ``B×1×H×W`` range of the target frame (metres; distance or depth, as the camera's rays).
        T: ``B×4×4`` pose ``T_t→s`` (target camera frame into source camera frame).
        camera: the camera of both frames, batch ``B`` or 1 (a batch may mix intrinsics).

    Returns:
        ``pixels``: ``B×2×H×W`` source pixel coordinates ``(u, v)``, pixel centres at integers;
        ``valid``: ``B×1×H×W`` bool, true where the point is inside the lens's field of view, in front of a
        pinhole camera by more than ``MIN_DEPTH``, and lands inside the image (``0 ≤ u ≤ W−1``,
        ``0 ≤ v ≤ H−1``).

    A point behind a pinhole camera is replaced by a harmless one, ``(1, 1, 1)``, *before* the projection
    (``torch.where`` on the input, not on the output), so that neither the values nor the gradients ever
    see a division by ``z ≤ 0``; its pixel is marked invalid.
    """
    H, W = camera.height, camera.width
    points = _source_points(range_map, T, camera)  # B×3×N
    B = points.shape[0]
    in_front = None  # a fisheye sees behind z = 0: its field of view is the camera's to judge
    if camera.range_kind == "depth":  # a pinhole camera sees only z > 0
        in_front = points[:, 2] > MIN_DEPTH  # B×N
        points = torch.where(in_front.unsqueeze(1), points, 1.0)
    pixels, in_fov = camera.project(points)  # B×2×N, B×N
    u, v = pixels[:, 0], pixels[:, 1]
    # In place: the masks are B×N bytes, and each new one would be another pass over memory.
    valid = (u >= 0).logical_and_(u <= W - 1).logical_and_(v >= 0).logical_and_(v <= H - 1)
    valid.logical_and_(in_fov)
    if in_front is not None:
        valid.logical_and_(in_front)
    return pixels.reshape(B, 2, H, W), valid.reshape(B, 1, H, W)


# %% [markdown]
# The first check a warp must pass: with the identity pose every pixel lands on itself, **whatever** the
# range, because scaling a ray does not move its projection. Here with a batch of two different lenses,
# WoodScape's front and left-mirror cameras (chapter 02's `woodscape_camera`), resized to the chapter's
# working size, and random ranges over $[0.1, 100]$ m.

# %%
WIDTH, HEIGHT = 256, 192  # the size of the chapter's experiments (WoodScape's 1280×966 is 5× larger)
camera = woodscape_camera("FV", WIDTH, HEIGHT)
two_lenses = FisheyeCamera.cat([camera, woodscape_camera("MVL", WIDTH, HEIGHT)])  # a batch mixing intrinsics

range_map = 0.1 + 99.9 * torch.rand(2, 1, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(0))
pixels, valid = reproject(range_map, torch.eye(4).expand(2, 4, 4), two_lenses)
v, u = torch.meshgrid(
    torch.arange(HEIGHT, dtype=torch.float32), torch.arange(WIDTH, dtype=torch.float32), indexing="ij"
)
round_trip_error = (pixels - torch.stack([u, v])[None]).norm(dim=1, keepdim=True)
check(round_trip_error[valid].max() < 1e-2 and valid.float().mean() > 0.9,
      f"identity pose: {valid.float().mean():.1%} of the pixels valid, largest round-trip error "
      f"{round_trip_error[valid].max():.1e} px")

# %% [markdown]
# ## 4 · Sampling: the obvious way, and the one that learns
#
# Having the source pixel $p'$ of every target pixel, the obvious thing is to round it and index:
# `source[..., v.round().long(), u.round().long()]`. The picture is fine. But rounding is a staircase whose
# derivative is zero, and integer indices cut the autograd graph altogether: the loss does not depend on the
# pose or the distance at all, so nothing can learn from it.

# %%
pose = torch.zeros(1, 6, requires_grad=True)
pixels, valid = reproject(range_map[:1], pose_from_axis_angle(pose[:, :3], pose[:, 3:]), camera)
image = torch.rand(1, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(1))
u_index = pixels[:, 0].round().long().clamp(0, WIDTH - 1)  # B×H×W
v_index = pixels[:, 1].round().long().clamp(0, HEIGHT - 1)
rounded = image[0][:, v_index[0], u_index[0]][None]  # 1×3×H×W
check(not rounded.requires_grad, "the rounded warp does not depend on the pose: nothing to learn from")

# %% [markdown]
# Bilinear interpolation is piecewise linear in $p'$: its derivative is the local image gradient, exactly
# the signal that says "move the pixel this way and the colours match better". PyTorch's `grid_sample` does
# it, with coordinates normalised to $[-1, 1]$. Which normalisation is a real trap. With
# `align_corners=True`, $-1$ and $+1$ are the **centres** of the first and last pixels, so the map from our
# pixel coordinates (centre of the top-left pixel at 0) is
#
# $$x = \frac{2u}{W-1} - 1, \qquad y = \frac{2v}{H-1} - 1 .$$
#
# With `align_corners=False`, $\pm 1$ are the outer **edges** of the image, and the same formula samples a
# fraction of a pixel off: the identity warp no longer returns the image (below). The course uses
# `align_corners=True` and the formula above everywhere.


# %%
#| export
def pixels_to_grid(pixels: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Pixel coordinates to ``grid_sample``'s grid for ``align_corners=True``: ``x = 2u/(W−1) − 1``.

    Pixel centre 0 maps to −1 and pixel centre ``W−1`` to +1, in one fused multiply-add. The grid is then
    clamped to ``[−2, 2]`` in place and *without autograd*: a point far outside the image (already marked
    invalid) samples the border (``padding_mode="border"``), and an infinite coordinate never reaches the
    sampler, nor a NaN one (it becomes 2: the CPU backward pass of the border-padded bilinear
    ``grid_sample`` crashes on a NaN coordinate, which a training step whose value checks are off,
    ``syndist.validation.value_checks``, may meet). The clamp needs no gradient of its own, because outside
    ``[−1, 1]`` the border-padded ``grid_sample`` already gives the grid a zero gradient; recorded by autograd
    it would cost a backward pass over the whole grid that changes nothing.

    Args:
        pixels: ``B×2×H×W`` coordinates ``(u, v)`` in pixels.
        width, height: size of the image to sample.

    Returns:
        ``B×H×W×2`` normalised grid ``(x, y)``.
    """
    # The constants are filled on the pixels' device: new_tensor would copy them from the host, and a GPU
    # would wait for the copy.
    scale = pixels.new_full((1, 2, 1, 1), 2.0 / (width - 1))
    scale[:, 1] = 2.0 / (height - 1)
    grid = torch.addcmul(pixels.new_full((), -1.0), pixels, scale)  # 2u/(W−1) − 1, B×2×H×W
    with torch.no_grad():
        grid.clamp_(-2.0, 2.0).nan_to_num_(nan=2.0)
    return grid.permute(0, 2, 3, 1)  # B×H×W×2


# %%
identity_grid = pixels_to_grid(torch.stack([u, v])[None], WIDTH, HEIGHT)
right = F.grid_sample(image, identity_grid, align_corners=True)
wrong = F.grid_sample(image, identity_grid, align_corners=False)
compare("identity warp, align_corners=True", right, image, atol=1e-4, rtol=0)
check((wrong - image).abs().max() > 0.1,
      f"identity warp, align_corners=False: off by up to {(wrong - image).abs().max():.2f} in colour")

# %% [markdown]
# ## 5 · View synthesis, and where it is valid
#
# Not every target pixel has a source: it may land outside the source image (the border that the car has
# driven past), outside the lens's field of view (a fisheye's $\theta > \theta_{\max}$), or behind a
# pinhole camera. `valid` marks the pixels that have one; chapter 04's loss averages over them only. The
# function takes `mode="nearest"` for labels: chapter 07 warps segmentation masks, and a label must never be
# blended with its neighbour.


# %%
#| export
def view_synthesis(
    source: torch.Tensor, range_map: torch.Tensor, T: torch.Tensor, camera, mode: str = "bilinear"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reconstruct the target frame from a source frame: ``Î_{s→t}(p) = I_s⟨π(T_t→s · D_t(p) · r(p))⟩``.

    Back-projects the target's range along ``camera.rays()``, moves the points into the source camera with
    ``T``, projects them with the same camera model and samples the source there (``grid_sample``,
    ``align_corners=True`` with ``2u/(W−1) − 1``, border padding). Differentiable in ``source``,
    ``range_map`` and ``T``; finite values and gradients for any range and pose (see ``reproject``).

    Args:
        source: ``B×C×H×W`` source frame ``I_s`` (floating point: RGB, features, or labels as float with
            ``mode="nearest"``).
        range_map: ``B×1×H×W`` range ``D_t`` of the target frame (metres; distance for fisheye, depth for
            pinhole).
        T: ``B×4×4`` pose ``T_t→s``, target camera frame into source camera frame (for the previous frame
            ``T_t→t−1``; see ``pose_to_neighbour``).
        camera: ``FisheyeCamera`` or ``PinholeCamera`` of batch ``B`` (or 1) and size ``W×H``; a batch may mix
            intrinsics.
        mode: ``"bilinear"`` for images, ``"nearest"`` for labels (never blended).

    Returns:
        ``reconstructed``: ``B×C×H×W`` ``Î_{s→t}``; where not ``valid`` it holds border samples, to be masked.
        ``valid``: ``B×1×H×W`` bool, false where the point projects outside the source image, outside the
        lens's field of view, or behind a pinhole camera.

    Raises:
        ValueError: a shape that does not match the camera's, or NaN or ±∞ in ``source``, ``range_map`` or
            ``T`` (the message names the argument).

    Example:
        ``view_synthesis(pair.image_prev, pair.range_map, pair.T_prev_from_current, camera)`` reconstructs
        frame t from frame t−1 (chapter 02's ``sample_pair``).
    """
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"mode: expected 'bilinear' or 'nearest', got {mode!r}")
    sizes = check_shape("source", source, "B×C×H×W", {"H": camera.height, "W": camera.width})
    check_shape("range_map", range_map, "B×1×H×W", sizes)
    check_floating("source", source)  # labels: warp labels.float() with mode="nearest"
    check_finite("source", source)
    pixels, valid = reproject(range_map, T, camera)
    grid = pixels_to_grid(pixels, camera.width, camera.height).to(source.dtype)  # B×H×W×2
    reconstructed = F.grid_sample(source, grid, mode=mode, padding_mode="border", align_corners=True)
    return reconstructed, valid


# %% [markdown]
# To judge a reconstruction we need to know which pixels *can* be reconstructed. With ground truth that is
# exact: a target point is seen by the source camera if the source's own range map, read where the point
# projects, is the point's range there (and not something nearer, in front of it). This is a tool for data
# with ground truth (tests, this chapter); a network never has it, which is why chapter 04 takes a per-pixel
# minimum over two source frames instead.


# %%
#| export
def range_in_camera(points: torch.Tensor, camera) -> torch.Tensor:
    """The range a camera measures for points in its frame: ``‖X‖`` for a fisheye (distance), ``z`` for a
    pinhole (depth).

    Args:
        points: ``B×3×N`` points (metres) in the camera's frame.
        camera: a camera whose ``range_kind`` is ``"distance"`` or ``"depth"``.

    Returns:
        ``B×1×N`` range (metres).
    """
    check_shape("points", points, "B×3×N")
    if camera.range_kind == "depth":
        return points[:, 2:3]
    return points.norm(dim=1, keepdim=True)


def visible_in_source(
    range_map: torch.Tensor, source_range: torch.Tensor, T: torch.Tensor, camera, tolerance: float = 0.05
) -> torch.Tensor:
    """Where the target's point is what the source camera sees: valid and not hidden behind something.

    With ``X_s = T_t→s D_t(p) r(p)`` and ``p'`` its projection, the pixel is visible when
    ``|D_s(p') − range(X_s)| ≤ tolerance · range(X_s)``, ``D_s`` read at ``p'`` by nearest sampling (a range
    map must not be blended across an occluding edge).

    Args:
        range_map: ``B×1×H×W`` ground-truth range of the target frame (metres).
        source_range: ``B×1×H×W`` ground-truth range of the source frame (metres).
        T: ``B×4×4`` pose ``T_t→s``.
        camera: the camera of both frames.
        tolerance: relative range difference still counted as the same surface.

    Returns:
        ``B×1×H×W`` bool.
    """
    sizes = check_shape("range_map", range_map, "B×1×H×W", {"H": camera.height, "W": camera.width})
    check_shape("source_range", source_range, "B×1×H×W", sizes)
    check_finite("source_range", source_range)
    seen_range, valid = view_synthesis(source_range, range_map, T, camera, mode="nearest")
    B = range_map.shape[0]
    own_range = range_in_camera(_source_points(range_map, T, camera), camera)
    own_range = own_range.reshape(B, 1, camera.height, camera.width)
    return valid & ((seen_range - own_range).abs() <= tolerance * own_range)


# %% [markdown]
# ## 6 · The warp on a synthetic pair
#
# Chapter 02 renders consecutive fisheye frames of a street (1/30 s apart, 30 km/h) with exact distance and
# odometry. With the ground-truth distance of frame $t$ and the ground-truth pose $T_{t\to t-1}$, warping
# frame $t-1$ should rebuild frame $t$ everywhere except where the world is not static (moving objects,
# marked by `moving`), where frame $t-1$ did not see the point (occlusions, the valid mask), and where there
# is no distance (the sky, stored as 0).

# %%
pair = sample_pair(camera, seed=0)
target, source = pair.image, pair.image_prev  # I_t and I_{t−1}, 1×3×H×W
T_true = pair.T_prev_from_current  # T_t→t−1


def photometric_error(reconstructed: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``B×1×H×W`` mean absolute colour difference over the channels (chapter 04 adds SSIM)."""
    return (reconstructed - target).abs().mean(dim=1, keepdim=True)


has_range = pair.range_map > 0  # B×1×H×W: not sky
static = ~pair.moving.unsqueeze(1)  # B×1×H×W: not a moving object in frame t
visible = visible_in_source(pair.range_map, pair.range_prev, T_true, camera)
judged = has_range & static & visible  # where a perfect warp must agree
cases = {
    "true distance, true pose": (pair.range_map, T_true),
    "distance × 1.5": (1.5 * pair.range_map, T_true),
    "constant 10 m": (torch.where(has_range, 10.0, pair.range_map), T_true),
    "no motion (identity)": (pair.range_map, torch.eye(4)[None]),
    "pose inverted (a classic bug)": (pair.range_map, invert_pose(T_true)),
}
errors = {}
for name, (range_guess, T_guess) in cases.items():
    reconstructed, valid = view_synthesis(source, range_guess, T_guess, camera)
    error = photometric_error(reconstructed, target)
    errors[name] = (reconstructed, error, valid, error[judged & valid].mean().item())
    print(
        f"{name:<32s} mean colour error {errors[name][3]:.4f} "
        f"on {(judged & valid).float().mean():.0%} of pixels"
    )


# %%
#| echo: false
def show(ax, picture, title, **style):
    ax.imshow(picture, **style)
    ax.set_title(title, fontsize=9)
    ax.axis("off")


def as_rgb(image: torch.Tensor) -> np.ndarray:
    return image[0].permute(1, 2, 0).clamp(0, 1).numpy()


fig, axes = plt.subplots(3, 3, figsize=(12, 7.2))
reconstructed, error, valid, _ = errors["true distance, true pose"]
show(axes[0, 0], as_rgb(target), "target $I_t$")
show(axes[0, 1], as_rgb(source), "source $I_{t-1}$")
show(
    axes[0, 2],
    torch.where(has_range, pair.range_map, torch.nan)[0, 0].numpy(),
    "true distance $D_t$ (m; sky: none)",
    cmap="magma_r",
    vmin=0,
    vmax=30,
)
show(axes[1, 0], as_rgb(reconstructed * (valid & has_range)), r"$\hat I_{t-1\to t}$ (true distance and pose)")
show(
    axes[1, 1],
    torch.where(has_range, error, torch.nan)[0, 0].numpy(),
    "its error $|I_t - \\hat I|$ (sky: none)",
    cmap="inferno",
    vmin=0,
    vmax=0.3,
)
show(
    axes[1, 2],
    (valid & judged)[0, 0].float().numpy() + (valid & has_range)[0, 0].float().numpy(),
    "invalid or sky (black), valid (grey),\nvalid, static and visible (white)",
    cmap="gray",
    vmin=0,
    vmax=2,
)
for ax, name in zip(axes[2], ["distance × 1.5", "no motion (identity)", "pose inverted (a classic bug)"]):
    show(
        ax,
        torch.where(has_range, errors[name][1], torch.nan)[0, 0].numpy(),
        f"error with {name}",
        cmap="inferno",
        vmin=0,
        vmax=0.3,
    )
fig.suptitle("Warping frame t−1 into frame t: the error is near zero only when distance and pose are right")
plt.tight_layout()
plt.show()

# %% [markdown]
# What the loss will see: with the truth, the error is small everywhere but at moving objects, at the
# sky and at the edges the source never saw. A distance that is 1.5 times too far is wrong in a way the warp
# reveals only where the car's motion creates **parallax**, near objects towards the sides; around the image
# centre, the focus of expansion of a forward motion, every distance reconstructs about equally well. That is
# a property of the geometry, not of the code, and it comes back in the distance experiment below. Motion
# errors show everywhere, and the inverted pose (the sign bug) is worse than assuming no motion at all: it
# moves every pixel twice as far from where it belongs.

# %%
check(errors["true distance, true pose"][3] < 0.03, "the true distance and pose: under 0.03 mean colour error")
check(all(errors[name][3] > 1.2 * errors["true distance, true pose"][3] for name in cases
          if name != "true distance, true pose"), "every wrong distance or pose reconstructs worse")

# %% [markdown]
# ## 7 · The point of the course: motion from pixels alone
#
# If the photometric error carries the information, minimising it must find the truth. Keep the true
# distance, start from **no motion** ($\boldsymbol\omega = \mathbf{t} = 0$), and run gradient descent (Adam)
# on the six pose numbers, using nothing but the mean photometric error over the valid pixels that have a
# distance (not the sky). A street without moving objects keeps the world static, as the loss assumes
# (chapter 07 handles the moving ones).


# %%
def pose_errors(T_estimate: torch.Tensor, T_reference: torch.Tensor) -> tuple[float, float]:
    """Translation error (cm) and rotation error (degrees) of ``T_estimate`` against ``T_reference``."""
    difference = compose(invert_pose(T_reference), T_estimate)[0]
    angle = rotation_matrix_to_axis_angle(difference[None, :3, :3]).norm()
    return 100 * (T_estimate[0, :3, 3] - T_reference[0, :3, 3]).norm().item(), math.degrees(angle.item())


def recover_pose(pair, steps: int = 100, lr: float = 0.02) -> tuple[torch.Tensor, list[tuple[float, float]]]:
    """Adam on the 6-vector of ``T_t→t−1`` from zero, minimising the mean L1 photometric error."""
    pose = torch.zeros(1, 6, requires_grad=True)
    optimizer = torch.optim.Adam([pose], lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    history = []
    for _ in range(steps):
        T = pose_from_axis_angle(pose[:, :3], pose[:, 3:])
        reconstructed, valid = view_synthesis(pair.image_prev, pair.range_map, T, pair.camera)
        used = valid & (pair.range_map > 0)
        loss = (photometric_error(reconstructed, pair.image) * used).sum() / used.sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        history.append(pose_errors(T.detach(), pair.T_prev_from_current))
    return pose_from_axis_angle(pose[:, :3], pose[:, 3:]).detach(), history


static_pair = sample_pair(camera, seed=1, moving_objects=False, curve=True)  # in a turn: a rotation to find
true_rotation_deg = pose_errors(torch.eye(4)[None], static_pair.T_prev_from_current)[1]
T_recovered, history = recover_pose(static_pair)
translation_cm, rotation_deg = pose_errors(T_recovered, static_pair.T_prev_from_current)
print(
    f"true motion {static_pair.displacement.item():.3f} m and {true_rotation_deg:.2f}°; "
    f"recovered to {translation_cm:.2f} cm and {rotation_deg:.3f}°"
)
check(true_rotation_deg > 1.0, "the pair is in a turn: a rotation to find")
check(translation_cm < 1.0 and rotation_deg < 0.1, "the motion is recovered to a centimetre and a tenth of a degree")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(8, 3.2))
steps = np.arange(1, len(history) + 1)
ax.semilogy(steps, [h[0] for h in history], label="translation error (cm)")
ax.semilogy(steps, [h[1] for h in history], label="rotation error (°)")
ax.axhline(1.0, color="C0", ls=":", lw=1)
ax.axhline(0.1, color="C1", ls=":", lw=1)
ax.set_ylim(1e-3, 100)
ax.set_xlabel("Adam step")
ax.set_title("Pose from the photometric error alone (true distance, start at zero)", fontsize=10)
ax.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# The pair is taken in a turn (`sample_pair(..., curve=True)`), so between the two frames the car rotates by
# almost 2° about its vertical axis as well as moving forward. Early on a small rotation and a sideways
# translation explain the image motion about equally well, so the two errors fall together: the six numbers
# are learned jointly. A centimetre at a few metres moves the image by a fraction of a pixel, and the
# photometric error still sees it. The tests repeat the experiment in a closed-form scene with a 1.8°
# rotation.

# %% [markdown]
# ## 8 · The converse: distance from pixels, with the pose known
#
# Now fix the true pose and learn the distance. A free value per pixel would fit noise, so the unknown is a
# coarse grid of log-distances, upsampled bilinearly to the image (a log keeps the distance positive and
# makes near and far equally easy to move). It starts at a constant 10 m.
#
# The obvious way, a 12×16 grid optimised directly, stalls: a cell of the near road starts ~8 m wrong, its
# pixels are then warped several pixels off, and beyond a pixel or two the photometric error of a textured
# image is no longer convex: the gradient points to whatever wrong match is nearby. The good way goes
# **coarse to fine**: a 3×4 grid first, whose cells average so many pixels that their error is smooth, then
# 6×8 and 12×16, each started from the previous one. The same difficulty is why monodepth2 and
# FisheyeDistanceNet compute their loss on several scales of the predicted distance. SynDistNet does not: its
# robust loss (chapter 04) let the authors train "a single-scale image depth prediction than the multi-scale
# in FisheyeDistanceNet" (supplement, implementation details); chapter 04 says how the course reads that.


# %%
def recover_distance(pair, grids=((12, 16),), steps_per_grid: int = 40, lr: float = 0.1) -> torch.Tensor:
    """Adam on coarse log-distance grids (each started from the previous one, upsampled) with the true pose,
    minimising the mean L1 photometric error; returns the ``1×1×H×W`` distance (metres)."""
    size = (pair.camera.height, pair.camera.width)
    log_distance = torch.full((1, 1, *grids[0]), math.log(10.0))
    for grid in grids:
        log_distance = F.interpolate(log_distance, size=grid, mode="bilinear", align_corners=True)
        log_distance.requires_grad_(True)
        optimizer = torch.optim.Adam([log_distance], lr=lr)
        for _ in range(steps_per_grid):
            distance = F.interpolate(log_distance, size=size, mode="bilinear", align_corners=True).exp()
            reconstructed, valid = view_synthesis(
                pair.image_prev, distance, pair.T_prev_from_current, pair.camera
            )
            used = valid & (pair.range_map > 0)  # the sky has no distance to find
            loss = (photometric_error(reconstructed, pair.image) * used).sum() / used.sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        log_distance = log_distance.detach()
    return F.interpolate(log_distance, size=size, mode="bilinear", align_corners=True).exp()


def relative_error(distance: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """``|D − D*| / D*`` where the truth has a value (``D* > 0``), NaN elsewhere."""
    return torch.where(truth > 0, (distance - truth).abs() / truth.clamp_min(1e-6), torch.nan)


truth = static_pair.range_map
fine_only = recover_distance(static_pair, grids=((12, 16),), steps_per_grid=100)
coarse_to_fine = recover_distance(static_pair, grids=((3, 4), (6, 8), (12, 16)), steps_per_grid=40)
start_error = relative_error(torch.full_like(truth, 10.0), truth).nanmedian().item()
fine_error = relative_error(fine_only, truth).nanmedian().item()
recovered_error = relative_error(coarse_to_fine, truth).nanmedian().item()
within = (relative_error(coarse_to_fine, truth)[truth > 0] < 0.25).float().mean().item()
print(
    f"median relative distance error: {start_error:.2f} at the start (10 m), "
    f"{fine_error:.3f} with the 12×16 grid alone, "
    f"{recovered_error:.3f} coarse to fine ({within:.0%} of the pixels within 25 %)"
)
check(recovered_error < 0.05 and recovered_error < fine_error, "coarse to fine: under 5 % median error, and better")


# %%
#| echo: false
def sky_masked(range_map: torch.Tensor) -> np.ndarray:
    return torch.where(range_map > 0, range_map, torch.nan)[0, 0].numpy()


fig, axes = plt.subplots(1, 4, figsize=(14, 2.9))
show(axes[0], sky_masked(truth), "true distance (m)", cmap="magma_r", vmin=0, vmax=30)
show(
    axes[1],
    sky_masked(torch.where(truth > 0, fine_only, 0)),
    "12×16 grid alone (m)",
    cmap="magma_r",
    vmin=0,
    vmax=30,
)
show(
    axes[2],
    sky_masked(torch.where(truth > 0, coarse_to_fine, 0)),
    "coarse to fine (m)",
    cmap="magma_r",
    vmin=0,
    vmax=30,
)
show(
    axes[3],
    relative_error(coarse_to_fine, truth)[0, 0].numpy(),
    "relative error, coarse to fine",
    cmap="inferno",
    vmin=0,
    vmax=0.5,
)
fig.suptitle(
    "Distance recovered from the photometric error alone, with the true pose (the sky has no distance)"
)
plt.tight_layout()
plt.show()

# %% [markdown]
# The recovered map has the right layout: the near road at the bottom, the façades on both sides, the far
# street in the middle. It is worst near the focus of expansion at the centre of the image, where forward
# motion gives no parallax and the photometric error hardly depends on the distance, and on uniform
# surfaces, where any distance matches equally well. A network meets the same blind spots; what it adds is a
# prior learned over many images, and chapter 04 adds a smoothness term.
#
# ## 9 · The same function on a pinhole camera
#
# Nothing above is specific to the fisheye: a `PinholeCamera` has $z=1$ rays and a depth range map, and the
# same `view_synthesis` warps it. A check against kornia's own pinhole warp, `warp_frame_depth` (depth to 3D
# with $K^{-1}$, `transform_points`, `project_points`, `grid_sample` with `align_corners=True`): the two
# agree wherever ours is valid, since kornia pads with zeros and we mark those pixels invalid.

# %%
pinhole = kitti_camera(416, 128)  # KITTI's camera 2 (chapter 02), at a third of its size
pinhole_pair = sample_pair(pinhole, seed=0)
T_pinhole = pinhole_pair.T_prev_from_current
ours, valid = view_synthesis(pinhole_pair.image_prev, pinhole_pair.range_map, T_pinhole, pinhole)
kornia_warp = warp_frame_depth(pinhole_pair.image_prev, pinhole_pair.range_map, T_pinhole, pinhole.K)
difference = (ours - kornia_warp).abs().amax(dim=1, keepdim=True)[valid].max()
pinhole_judged = (
    (pinhole_pair.range_map > 0)
    & ~pinhole_pair.moving.unsqueeze(1)
    & visible_in_source(pinhole_pair.range_map, pinhole_pair.range_prev, T_pinhole, pinhole)
)
pinhole_error = photometric_error(ours, pinhole_pair.image)[valid & pinhole_judged].mean()
print(f"pinhole: max difference to kornia {difference:.1e}; mean colour error {pinhole_error:.4f}")
check(difference < 1e-4 and pinhole_error < 0.03, "the pinhole warp agrees with kornia and reconstructs the frame")

# %% [markdown]
# ## 10 · What the warp costs
#
# Training runs this warp on every pixel of every pair of frames at every step, forward and backward, so
# its cost is worth a benchmark: `bench/warp.py` times `view_synthesis` on a batch of eight 512×256 images
# beside the least a pinhole warp can do (monodepth2's back-projection and projection: `K⁻¹` rays times depth,
# `baddbmm`, a division by $z$, `grid_sample`). Most of either is `grid_sample`, whose backward scatters
# gradients into the source image. What a fisheye camera adds is its projection. `python bench/warp.py`
# prints the ratios; on a 2-core Intel Xeon CPU (medians over repeated runs, one or two threads) the fisheye
# warp with chapter 01's autograd projection cost 1.6–2.7× the plain one, and with its hand-written Jacobian
# 1.0–1.2×. Two details of this chapter's code help as well, and both say something general:
#
# - `transform_points` computes $R\mathbf{X}$ with `bmm` and adds $\mathbf{t}$ in place. `baddbmm(t, R, X)`
#   looks like one fused kernel, but it first copies the broadcast $\mathbf{t}$ into a full-size output, a
#   strided copy slower than the addition it saves.
# - `pixels_to_grid` clamps the grid outside autograd. Recorded, the clamp would cost a backward pass over
#   the whole grid (a mask and a `where`) that changes nothing, since border-padded `grid_sample` already
#   gives coordinates beyond $\pm 1$ a zero gradient; the tests check that the gradients are the same.

# %% [markdown]
# ## Summary
#
# - View synthesis is $\hat I_{t'\to t}(p) = I_{t'}\langle\pi(T_{t\to t'}\,D_t(p)\,\mathbf{r}(p))\rangle$: back-project
#   along the camera's rays, move, project with the lens model, sample bilinearly. Rays scaled to the range
#   (unit for distance, $z=1$ for depth) make one function serve fisheye and pinhole cameras.
# - The pose is six numbers through Rodrigues' formula; the convention is written once
#   (`pose_to_neighbour`): the network sees frames in time order, $T_{t\to t-1}$ is the inverse of its output.
# - Rounding to the nearest pixel has no gradient; bilinear `grid_sample` does, with `align_corners=True` and
#   $2u/(W-1)-1$, or every warp is off by a fraction of a pixel.
# - `valid` removes pixels that leave the image, the field of view, or go behind a pinhole camera; values and
#   gradients stay finite for every range and pose: points behind a pinhole camera are replaced *before* the
#   division, and chapter 01's fisheye projection is safe on the optical axis by itself.
# - The photometric error alone recovers the motion to under a centimetre and a tenth of a degree, and a
#   coarse distance map wherever there is parallax: the self-supervised signal is real.
# - With chapter 01's fused projection the fisheye warp, forward and backward, costs about what a plain
#   pinhole warp does (`bench/warp.py`); most of it is `grid_sample`.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021 (Sec. 3.1, Eqs. 1–3).
# - V. Ravi Kumar, S. A. Hiremath, M. Bach, S. Milz, C. Witt, C. Pinard, S. Yogamani, P. Mäder.
#   *FisheyeDistanceNet: Self-Supervised Scale-Aware Distance Estimation using Monocular Fisheye Camera for
#   Autonomous Driving.* ICRA 2020.
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth
#   Estimation* (monodepth2). ICCV 2019.
# - T. Zhou, M. Brown, N. Snavely, D. Lowe. *Unsupervised Learning of Depth and Ego-Motion from Video.* CVPR 2017.
# - M. Jaderberg, K. Simonyan, A. Zisserman, K. Kavukcuoglu. *Spatial Transformer Networks.* NeurIPS 2015.
# - R. Hartley, A. Zisserman. *Multiple View Geometry in Computer Vision*, 2nd ed., 2004 (Sec. 13.1, the
#   plane-induced homography used in the tests).
#
# ## Exercise
#
# `exercises/03_view_synthesis.py`: write the pinhole warp from scratch with a matrix $K$ (back-project,
# move, project, normalise, sample), check it against `view_synthesis`, and turn a pose network's output
# into the pose that reconstructs frame $t$ from frame $t-1$.
