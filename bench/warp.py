"""Forward + backward time of ``syndist.geometry.view_synthesis`` beside a plain pinhole warp of its size.

The baseline is the least a warp can do: depth times precomputed ``K⁻¹`` rays, ``R X + t``, a division by
``z``, ``K``, the ``align_corners=True`` normalisation and ``grid_sample``, as monodepth2's
``BackprojectDepth``/``Project3D`` do it. The figure is the ratio of medians, measured in the same run on the
same inputs: how much the generic camera interface (and the fisheye lens) costs over that. Aim: ≤ 1.5×.

The steps are interleaved (one run of each in turn, repeated), so that a change in the CPU's other work hits
them alike. Further lines say where the fisheye warp's time
goes, and what chapter 01's fused projection saves: the warp with the autograd projection
(``fisheye_project_autograd``), and ``FisheyeCamera.project`` and ``grid_sample`` alone.

Run: ``.venv/bin/python bench/warp.py [--batch 8 --width 512 --height 256 --runs 15 --threads 1,2]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
import torch.nn.functional as F

from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.geometry import pose_from_axis_angle, view_synthesis
from syndist.lens import fisheye_project_autograd

WOODSCAPE_K = (339.749, -31.988, 48.275, -7.201)  # WoodScape's front camera (chapter 01), for 1280 px


class AutogradFisheyeCamera(FisheyeCamera):
    """The same camera, projecting with the autograd version of chapter 01 (the reference)."""

    def project(self, points):
        k, cx, cy, aspect, theta_max = self._params(points.shape[0], points.dtype, points.device)
        return fisheye_project_autograd(points, k, cx, cy, aspect, theta_max)


def plain_pinhole_warp(source, depth, T, K, inv_K_pixels):
    """The baseline: ``B×C×H×W`` source sampled at ``K (R · depth · K⁻¹p + t)``, ``inv_K_pixels`` B×3×N."""
    B, C, H, W = source.shape
    points = depth.reshape(B, 1, H * W) * inv_K_pixels  # B×3×N
    points = torch.baddbmm(T[:, :3, 3:], T[:, :3, :3], points)  # B×3×N
    pixels = K @ points
    pixels = pixels[:, :2] / pixels[:, 2:].clamp(min=1e-3)  # B×2×N
    scale = pixels.new_tensor([2.0 / (W - 1), 2.0 / (H - 1)]).view(1, 2, 1)
    grid = (pixels * scale - 1.0).reshape(B, 2, H, W).permute(0, 2, 3, 1)  # B×H×W×2
    return F.grid_sample(source, grid, padding_mode="border", align_corners=True)


def interleaved_medians(steps: dict, runs: int, device: torch.device) -> dict[str, float]:
    """Median wall time (s) of each step over ``runs`` runs, the steps taking turns; two warm-up rounds."""
    times: dict[str, list[float]] = {name: [] for name in steps}
    for i in range(runs + 2):
        for name, step in steps.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            step()
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= 2:
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(found) for name, found in times.items()}


def build_steps(B: int, H: int, W: int, device: torch.device) -> dict:
    """The timed steps, each one forward + backward on the same inputs (seeded)."""
    torch.manual_seed(0)
    source = torch.rand(B, 3, H, W, device=device, requires_grad=True)
    range_map = (5.0 + 10.0 * torch.rand(B, 1, H, W, device=device)).requires_grad_(True)
    pose = (0.01 * torch.randn(B, 6, device=device)).requires_grad_(True)

    fx = torch.full((B,), 0.6 * W, dtype=torch.float32)
    pinhole = PinholeCamera(fx, fx, torch.full((B,), W / 2 - 0.5), torch.full((B,), H / 2 - 0.5), W, H)
    pinhole = pinhole.to(device=device)
    k = (torch.tensor(WOODSCAPE_K) * (W / 1280)).expand(B, 4).clone()
    intrinsics = (k, torch.full((B,), W / 2 - 0.5), torch.full((B,), H / 2 - 0.5), torch.ones(B), W, H)
    fisheye = FisheyeCamera(*intrinsics).to(device=device)
    fisheye_autograd = AutogradFisheyeCamera(*intrinsics).to(device=device)
    K = torch.zeros(B, 3, 3, device=device)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (
        0.6 * W,
        0.6 * W,
        W / 2 - 0.5,
        H / 2 - 0.5,
        1.0,
    )
    v, u = torch.meshgrid(torch.arange(H, device=device), torch.arange(W, device=device), indexing="ij")
    homogeneous = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, H * W).float()
    inv_K_pixels = torch.linalg.inv(K) @ homogeneous  # a constant, as a module's buffer would hold it

    def baseline_step():
        T = pose_from_axis_angle(pose[:, :3], pose[:, 3:])
        plain_pinhole_warp(source, range_map, T, K, inv_K_pixels).mean().backward()

    def synthesis_step(camera):
        def step():
            T = pose_from_axis_angle(pose[:, :3], pose[:, 3:])
            reconstructed, valid = view_synthesis(source, range_map, T, camera)
            reconstructed.mean().backward()

        return step

    # Where the time goes: the two expensive parts of the fisheye warp, alone, on the same sizes.
    fisheye_points = (fisheye.rays().reshape(B, 3, H * W) * 10.0).requires_grad_(True)
    grid = (torch.rand(B, H, W, 2, device=device) * 2 - 1).requires_grad_(True)

    def projection_step(camera):
        return lambda: camera.project(fisheye_points)[0].mean().backward()

    def sampling_step():
        F.grid_sample(source, grid, padding_mode="border", align_corners=True).mean().backward()

    return {
        "plain pinhole warp": baseline_step,
        "view_synthesis, pinhole": synthesis_step(pinhole),
        "view_synthesis, fisheye": synthesis_step(fisheye),
        "  with the autograd projection": synthesis_step(fisheye_autograd),
        "  FisheyeCamera.project alone": projection_step(fisheye),
        "  the autograd projection alone": projection_step(fisheye_autograd),
        "  grid_sample alone": sampling_step,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts to measure, e.g. 1,2")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    B, H, W = args.batch, args.height, args.width
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, device {device}")
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        steps = build_steps(B, H, W, device)
        medians = interleaved_medians(steps, args.runs, device)
        print(f"forward + backward, batch {B}, {W}×{H}, {threads} thread(s), median of {args.runs} interleaved runs")
        baseline = medians["plain pinhole warp"]
        for name, seconds in medians.items():
            print(
                f"  {name:<34s} {1e3 * seconds:8.1f} ms   {seconds / baseline:5.2f}× the plain pinhole warp"
            )


if __name__ == "__main__":
    main()
