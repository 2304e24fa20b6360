"""Benchmark of syndist.camera: building rays() and projecting points (prints medians; asserts nothing).

    .venv/bin/python bench/camera.py

Figures: rays() of the 1280×966 WoodScape FV camera (the target is under 0.5 s on 2 CPU cores), rays() of a
batch of eight 512×256 cameras with different intrinsics, projecting a million points through the fisheye
and the pinhole model, and that projection forward + backward with the fused Jacobian of appendix C against
the autograd version.

Baselines, measured in the same run and timed exactly like the fast path (one warm-up call each, then the
same number of repeats, interleaved: A B C A B C …, medians): the best simple unprojection a reader would
write for float32 rays, each asked for the accuracy the course asks of rays() (1e-6 rad) and no more:
bisection on [0, θ_max] in float32 with just enough steps for that (21 for θ_max = 135°), and per-pixel
Newton in float32 from the equidistant guess r/k1, clamped to [0, θ_max] and stopped once no step exceeds
1e-6 rad (plain Newton: the safeguards of ``solve_rho`` cost more and the FV lens does not need them). The
accuracy each reached is printed, against a float64 Newton solution.
"""

from __future__ import annotations

import math
import statistics

import torch
from _timing import wall_times

from syndist.camera import FisheyeCamera, PinholeCamera, fisheye_project, rho
from syndist.lens import fisheye_project_autograd, rho_derivative, solve_rho

K_FV = [339.749, -31.988, 48.275, -7.201]
ACCURACY = 1e-6
"""Radians: what rays() of a float32 camera is asked for (chapter 01), and what the baselines are given."""
REPEATS = 7


def interleaved_medians(functions: dict[str, object], repeats: int = REPEATS) -> dict[str, float]:
    """Median seconds of each function: one untimed warm-up call each, then ``repeats`` rounds that call every
    function once in turn, so that a slow spell of the machine hits them all alike."""
    for function in functions.values():
        function()
    times = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            times[name] += wall_times(function, 1, warm_up=False)
    return {name: statistics.median(t) for name, t in times.items()}


def fresh_rays(camera: FisheyeCamera):
    """rays() from scratch: a new camera, so neither the rays nor the inverse table are cached."""
    return lambda: FisheyeCamera(
        camera.k, camera.cx, camera.cy, camera.aspect_ratio, camera.width, camera.height
    ).rays()


def _offsets(camera: FisheyeCamera, dtype: torch.dtype):
    grid = camera.pixel_grid().to(dtype)
    mx = grid[:, 0] - camera.cx.to(dtype)[:, None]
    my = (grid[:, 1] - camera.cy.to(dtype)[:, None]) / camera.aspect_ratio.to(dtype)[:, None]
    return mx, my, torch.hypot(mx, my)


def _rays(mx, my, r, theta):
    s = torch.sin(theta) / r.clamp_min(torch.finfo(r.dtype).tiny)
    return torch.stack([mx * s, my * s, torch.cos(theta)], dim=1)


def bisection_steps(theta_max: float, accuracy: float = ACCURACY) -> int:
    """Halvings of [0, θ_max] until the midpoint is within ``accuracy`` of the root: θ_max/2^(n+1) ≤ accuracy."""
    return max(1, math.ceil(math.log2(theta_max / accuracy)) - 1)


def bisection_rays(camera: FisheyeCamera):
    """The obvious vectorised unprojection in float32: bisection on [0, θ_max] for every pixel (baseline)."""
    steps = bisection_steps(float(camera.theta_max.max()))

    def run():
        mx, my, r = _offsets(camera, torch.float32)
        lo, hi = torch.zeros_like(r), camera.theta_max[:, None].expand_as(r).clone()
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            below = rho(mid, camera.k) < r
            lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
        return _rays(mx, my, r, 0.5 * (lo + hi))

    return run, steps


def newton_rays(camera: FisheyeCamera):
    """Per-pixel Newton in float32 from θ = r/k1, clamped to [0, θ_max], until no step exceeds 1e-6 rad."""

    def run():
        mx, my, r = _offsets(camera, torch.float32)
        top = camera.theta_max[:, None]
        theta = torch.minimum(r / camera.k[:, :1], top)
        for _ in range(50):
            step = (rho(theta, camera.k) - r) / rho_derivative(theta, camera.k)
            theta = torch.minimum((theta - step).clamp_min(0), top)
            if float(step.abs().max()) <= ACCURACY:
                break
        return _rays(mx, my, r, theta)

    return run


def angle_error(rays: torch.Tensor, reference: torch.Tensor) -> float:
    """Largest angle (rad) between two ray sets B×3×…: |a × b| for unit vectors."""
    a, b = rays.double().flatten(2), reference.double().flatten(2)
    return float(torch.linalg.cross(a, b, dim=1).norm(dim=1).max())


def main() -> None:
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    fv = FisheyeCamera(torch.tensor([K_FV]), 643.442, 479.407, 1.0, 1280, 966)
    bisection, steps = bisection_rays(fv)
    t = interleaved_medians({"table": fresh_rays(fv), "newton": newton_rays(fv), "bisection": bisection})
    mx, my, r = _offsets(fv, torch.float64)
    reference = _rays(mx, my, r, solve_rho(r, fv.k.double(), fv.theta_max.double(), tolerance=1e-13))
    errors = {name: angle_error(f(), reference)
              for name, f in (("table", fresh_rays(fv)), ("newton", newton_rays(fv)), ("bisection", bisection))}
    print(f"rays() 1280×966 (float32)              {t['table'] * 1e3:8.1f} ms   "
          f"max error {errors['table']:.1e} rad (target < 500 ms)")
    print(f"  baseline: per-pixel Newton, float32   {t['newton'] * 1e3:8.1f} ms   "
          f"max error {errors['newton']:.1e} rad ({t['newton'] / t['table']:.1f}×)")
    print(f"  baseline: bisection, {steps} steps        {t['bisection'] * 1e3:8.1f} ms   "
          f"max error {errors['bisection']:.1e} rad ({t['bisection'] / t['table']:.1f}×)")

    generator = torch.Generator().manual_seed(0)
    k = torch.tensor([K_FV]) * 0.4 * (1 + 0.05 * torch.randn(8, 4, generator=generator))  # 8 distinct lenses
    batch = FisheyeCamera(
        k,
        255.5 + torch.randn(8, generator=generator),
        127.5 + torch.randn(8, generator=generator),
        1.0 + 0.02 * torch.randn(8, generator=generator),
        512,
        256,
    )
    t_batch = interleaved_medians({"batch": fresh_rays(batch)})["batch"]
    print(f"rays() 8 × 512×256, mixed intrinsics    {t_batch * 1e3:8.1f} ms")

    points = torch.randn(1, 3, 1_000_000, generator=generator) * 10
    pinhole = PinholeCamera(339.749, 339.749, 643.442, 479.407, 1280, 966)
    t = interleaved_medians({"fisheye": lambda: fv.project(points), "pinhole": lambda: pinhole.project(points)})
    print(f"project 1e6 points, fisheye             {t['fisheye'] * 1e3:8.1f} ms")
    print(
        f"project 1e6 points, pinhole             {t['pinhole'] * 1e3:8.1f} ms   "
        f"(fisheye/pinhole {t['fisheye'] / t['pinhole']:.1f}×)"
    )
    params = (fv.k, fv.cx, fv.cy, fv.aspect_ratio, fv.theta_max)
    leaf = points.clone().requires_grad_(True)
    upstream = torch.randn(1, 2, 1_000_000, generator=generator)
    t = interleaved_medians({
        "fused": lambda: fisheye_project(leaf, *params)[0].backward(upstream),
        "autograd": lambda: fisheye_project_autograd(leaf, *params)[0].backward(upstream),
    })
    print(f"project + backward 1e6 points, fused    {t['fused'] * 1e3:8.1f} ms")
    print(
        f"project + backward 1e6 points, autograd {t['autograd'] * 1e3:8.1f} ms   "
        f"(the reference; {t['autograd'] / t['fused']:.1f}× the fused one)"
    )
    cached = fv.rays()
    t_cached = interleaved_medians({"cached": lambda: fv.rays()})["cached"]
    assert fv.rays() is cached
    print(f"rays() again (cached)                   {t_cached * 1e6:8.1f} µs")


if __name__ == "__main__":
    main()
