"""The photometric loss of chapter 04 on the CPU: forward + backward, adaptive ρ against the L1 baseline, and
``dssim`` against ``kornia.metrics.ssim``.

Three groups, each timed round-robin (one run of every variant per round, so that a change in the CPU's other
work hits all of them alike) and reported as the median over the rounds, with ratios against the group's
baseline measured in the same run:

1. **the full photometric loss** ``PhotometricLoss`` (ω·DSSIM + (1 − ω)·robust term, minimum over 2 sources,
   auto-masking against the 2 unwarped sources, clipping at μ + 0.5σ, a caller's mask), batch 4 at
   256×128 (W×H), backward into both reconstructions (and α): robust term L1 (the baseline), Barron's ρ at
   a fixed α = 1, and the adaptive NLL with α learnt;
2. **SSIM**, forward + backward into one image: ``syndist.losses.dssim`` (3×3 box window, the loss's) and
   ``ssim(..., "gaussian", 11)`` against ``kornia.metrics.ssim`` with a 3- and an 11-tap Gaussian window
   (kornia has no box window; the 11-tap pair computes the same numbers, which is checked);
3. **ρ alone** on the same number of residuals: ``|x|``, ``general_loss`` with α a Python number (the direct
   formula) and with α a tensor (the cancellation-free two-branch form that α's gradient needs).

Run: ``.venv/bin/python bench/losses.py`` (``--help`` for the options). Timings vary from run to run; the
ratios, measured side by side, vary less.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import kornia
import torch

from syndist.losses import LossConfig, PhotometricLoss, dssim, ssim
from syndist.robust_loss import general_loss

BATCH, HEIGHT, WIDTH = 4, 128, 256


def round_robin(variants: dict[str, Callable[[], None]], rounds: int) -> dict[str, float]:
    """Median seconds of each variant, timed one after the other in each of ``rounds`` rounds (after a warm-up)."""
    for run in variants.values():
        run()
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(rounds):
        for name, run in variants.items():
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def report(title: str, medians: dict[str, float], baseline: str) -> None:
    print(title)
    for name, seconds in medians.items():
        ratio = seconds / medians[baseline]
        note = "baseline" if name == baseline else f"{ratio:.2f}× the baseline"
        print(f"  {name:<44s} {seconds * 1e3:8.2f} ms   {note}")


def photometric_inputs(generator: torch.Generator) -> dict:
    """A target, two reconstructions that need gradients, two unwarped sources, valid masks and a mask."""
    shape = (BATCH, 3, HEIGHT, WIDTH)
    target = torch.rand(shape, generator=generator)

    def near(sigma: float) -> torch.Tensor:
        return (target + sigma * torch.randn(shape, generator=generator)).clamp(0, 1)

    return {
        "target": target,
        "reconstructions": [near(0.03).requires_grad_(), near(0.05).requires_grad_()],
        "sources": [near(0.1), near(0.1)],
        "valid": [torch.rand(BATCH, 1, HEIGHT, WIDTH, generator=generator) > p for p in (0.05, 0.1)],
        "mask": torch.rand(BATCH, 1, HEIGHT, WIDTH, generator=generator) > 0.02,
    }


def photometric_step(module: PhotometricLoss, inputs: dict) -> Callable[[], None]:
    def run() -> None:
        for image in inputs["reconstructions"]:
            image.grad = None
        module.zero_grad(set_to_none=True)
        result = module(inputs["target"], inputs["reconstructions"], inputs["valid"], sources=inputs["sources"],
                        mask=inputs["mask"], generator=torch.Generator().manual_seed(0))
        result.loss.backward()

    return run


def image_step(function: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor,
               y: torch.Tensor) -> Callable[[], None]:
    def run() -> None:
        x.grad = None
        function(x, y).mean().backward()

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=9, help="timed rounds (the median is reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: the steadiest timings)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    print(f"chapter 04 losses, forward + backward, batch {BATCH}, 3×{HEIGHT}×{WIDTH} (H×W), float32, "
          f"{args.threads} thread(s), torch {torch.__version__}, kornia {kornia.__version__}")

    # 1 · the full photometric loss
    inputs = photometric_inputs(generator)
    modules = {
        "L1 (monodepth2, baseline)": PhotometricLoss(LossConfig(robust="l1")),
        "fixed ρ, α = 1 (number)": PhotometricLoss(LossConfig(robust="fixed", alpha=1.0)),
        "adaptive NLL, α learnt (tensor)": PhotometricLoss(LossConfig(robust="adaptive")),
    }
    medians = round_robin({name: photometric_step(m, inputs) for name, m in modules.items()}, args.rounds)
    report(f"1 · PhotometricLoss, 2 sources, auto-masking, clipping (median of {args.rounds}):", medians,
           "L1 (monodepth2, baseline)")
    alpha_grad = modules["adaptive NLL, α learnt (tensor)"].adaptive.alpha_logit.grad
    print(f"  the adaptive step reaches α: ∂L/∂ℓ_α = {float(alpha_grad):.3g}")

    # 2 · SSIM against kornia
    x = torch.rand(BATCH, 3, HEIGHT, WIDTH, generator=generator).requires_grad_()
    y = (x.detach() + 0.05 * torch.randn(BATCH, 3, HEIGHT, WIDTH, generator=generator)).clamp(0, 1)
    variants = {
        "kornia.metrics.ssim, Gaussian 3 (baseline)": lambda a, b: kornia.metrics.ssim(a, b, 3),
        "syndist dssim, box 3×3": dssim,
        "kornia.metrics.ssim, Gaussian 11": lambda a, b: kornia.metrics.ssim(a, b, 11),
        "syndist ssim, Gaussian 11": lambda a, b: ssim(a, b, "gaussian", 11),
    }
    medians = round_robin({name: image_step(f, x, y) for name, f in variants.items()}, args.rounds)
    report(f"2 · SSIM maps, {BATCH}×3×{HEIGHT}×{WIDTH} (median of {args.rounds}):", medians,
           "kornia.metrics.ssim, Gaussian 3 (baseline)")
    print(f"  same window, same numbers: syndist Gaussian 11 / kornia Gaussian 11 = "
          f"{medians['syndist ssim, Gaussian 11'] / medians['kornia.metrics.ssim, Gaussian 11']:.2f}× the time")
    with torch.no_grad():
        difference = (ssim(x, y, "gaussian", 11) - kornia.metrics.ssim(x, y, 11, eps=0.0)).abs().max()
    print(f"  max |syndist Gaussian 11 − kornia (eps = 0)| = {float(difference):.1e}")

    # 3 · ρ alone
    residual = (0.05 * torch.randn(BATCH, 3, HEIGHT, WIDTH, generator=generator)).requires_grad_()
    alpha_tensor = torch.tensor(1.0, requires_grad=True)

    def rho_step(function: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        def run() -> None:
            residual.grad = alpha_tensor.grad = None
            function(residual).mean().backward()

        return run

    medians = round_robin({
        "|x| (baseline)": rho_step(torch.abs),
        "general_loss, α = 1.0 a number": rho_step(lambda r: general_loss(r, 1.0, 0.01)),
        "general_loss, α a tensor (∂/∂α too)": rho_step(lambda r: general_loss(r, alpha_tensor, 0.01)),
    }, args.rounds)
    report(f"3 · the robust term alone on {BATCH * 3 * HEIGHT * WIDTH:,} residuals (median of {args.rounds}):",
           medians, "|x| (baseline)")


if __name__ == "__main__":
    main()
