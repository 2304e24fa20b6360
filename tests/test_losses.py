"""Tests of syndist.losses (chapter 04) and syndist.robust_loss (appendix D) against independent references:
kornia's robust losses and SSIM, closed forms, Barron's printed formula where it is well conditioned, a second
quadrature, exact scenes."""

import math
import re
import subprocess
import sys
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from syndist import losses, robust_loss
from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.geometry import pose_from_axis_angle
from syndist.losses import (
    LossConfig,
    PhotometricLoss,
    automask,
    clip_loss,
    config_help,
    distance_consistency_loss,
    dssim,
    minimum_reprojection,
    multiscale_smoothness_loss,
    rescale_translation,
    smoothness_loss,
    ssim,
    total_loss,
    velocity_loss,
)
from syndist.robust_loss import AdaptiveRobustLoss, general_loss, general_loss_derivative, log_partition

# scipy.special.k1(1.0) = mpmath.besselk(1, 1) = 0.60190723019723457474 (20 digits)
BESSEL_K1_OF_1 = 0.60190723019723457474
LOG_Z_CLOSED = {0.0: math.log(math.pi * math.sqrt(2)), 1.0: math.log(2 * math.e * BESSEL_K1_OF_1),
                2.0: 0.5 * math.log(2 * math.pi)}

FV_CALIBRATION = {  # WoodScape's real front camera (chapter 01)
    "extrinsic": {"quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
                  "translation": [3.7484, 0.0, 0.66017]},
    "intrinsic": {"aspect_ratio": 1.0, "cx_offset": 3.942, "cy_offset": -3.093, "height": 966.0, "width": 1280.0,
                  "k1": 339.749, "k2": -31.988, "k3": 48.275, "k4": -7.201, "model": "radial_poly", "poly_order": 4},
    "name": "FV",
}


pytestmark = pytest.mark.usefixtures("one_thread")


def naive_rho(x: torch.Tensor, alpha: float, scale: float = 1.0) -> torch.Tensor:
    """Barron's formula exactly as printed, in float64: accurate to ~1e-16/|α| and ~1e-16/|α − 2|."""
    x = x.double()
    b = abs(alpha - 2)
    return b / alpha * (((x / scale) ** 2 / b + 1) ** (alpha / 2) - 1)


RESIDUALS = torch.linspace(-8, 8, 321, dtype=torch.float64)


# ---------------------------------------------------------------------------------------------- general loss
@pytest.mark.parametrize("as_tensor", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("alpha, reference", [
    (1.0, kornia.losses.charbonnier_loss),
    (0.0, kornia.losses.cauchy_loss),
    (-2.0, kornia.losses.geman_mcclure_loss),
    (-math.inf, kornia.losses.welsch_loss),
])
def test_special_alphas_match_kornia(alpha, reference, dtype, as_tensor):
    x = RESIDUALS.to(dtype)
    a = torch.tensor(alpha, dtype=dtype) if as_tensor else alpha
    expected = reference(x, torch.zeros_like(x))
    tolerance = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(general_loss(x, a, 1.0), expected, atol=tolerance, rtol=tolerance)
    # kornia has no scale: ρ(x, α, c) = kornia(x/c)
    torch.testing.assert_close(general_loss(0.3 * x, a, 0.3), expected, atol=tolerance, rtol=tolerance)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_l2_and_plus_infinity_closed_forms(as_tensor):
    x = RESIDUALS[::4]
    two = torch.tensor(2.0, dtype=torch.float64) if as_tensor else 2.0
    inf = torch.tensor(math.inf, dtype=torch.float64) if as_tensor else math.inf
    torch.testing.assert_close(general_loss(x, two, 0.5), 0.5 * (x / 0.5) ** 2, atol=0, rtol=0)
    small = x[x.abs() < 3]
    torch.testing.assert_close(general_loss(small, inf, 1.0), torch.expm1(0.5 * small**2), atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("near", [0.0, 2.0])
def test_continuous_and_accurate_near_zero_and_two(near, dtype):
    x = RESIDUALS.to(dtype)
    at = general_loss(x, torch.tensor(near, dtype=dtype), 1.0)
    for delta in (-1e-3, -1e-5, 1e-5, 1e-3):
        alpha = torch.tensor(near + delta, dtype=dtype)
        got = general_loss(x, alpha, 1.0)
        # against the printed formula in float64, where it is still accurate
        torch.testing.assert_close(got.double(), naive_rho(x, near + delta), atol=1e-6, rtol=3e-5)
    tiny = 1e-7 if dtype == torch.float64 else 3e-7
    for delta in (-tiny, tiny):
        jump = (general_loss(x, torch.tensor(near + delta, dtype=dtype), 1.0) - at).abs().max()
        # |ρ(α) − ρ(near)| ≲ |δ|·z·(log(z/|δ|) + 1)/4 with z ≤ 64
        assert float(jump) < 64 * tiny * 30


def test_naive_formula_fails_where_general_loss_does_not():
    """The reason for the careful implementation: the printed formula is NaN at 0 and wrong next to it."""
    x = torch.tensor([0.5, 1.0, 3.0])

    def printed(alpha: torch.Tensor) -> torch.Tensor:
        return (alpha - 2).abs() / alpha * ((x**2 / (alpha - 2).abs() + 1) ** (alpha / 2) - 1)

    cauchy = torch.log1p(0.5 * x**2)
    assert torch.isnan(printed(torch.tensor(0.0))).all()
    assert float((printed(torch.tensor(1e-7)) - cauchy).abs().max()) > 0.1  # float32 cancellation
    torch.testing.assert_close(general_loss(x, torch.tensor(1e-7), 1.0), cauchy, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(general_loss(x, 1e-7, 1.0), cauchy, atol=1e-6, rtol=1e-6)


ALPHAS_FOR_GRADIENTS = [-1e6, -2.0, -1e-8, 0.0, 1e-8, 1e-4, 0.5, 1.0, 1.5, 1.999, 2 - 1e-6, 2.0, 2 + 1e-6, 3.0, 50.0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_are_finite_for_every_alpha(dtype):
    x = torch.cat([RESIDUALS, torch.tensor([0.0, 1e-20, 1e3, -1e5], dtype=torch.float64)]).to(dtype)
    for value in ALPHAS_FOR_GRADIENTS:
        alpha = torch.tensor(value, dtype=dtype, requires_grad=True)
        scale = torch.tensor(0.7, dtype=dtype, requires_grad=True)
        xs = x.clone().requires_grad_(True)
        rho = general_loss(xs[:-2] if value > 10 else xs, alpha, scale)  # e^(z/2)-like growth overflows at α = 50
        assert torch.isfinite(rho).all(), value
        rho.sum().backward()
        for name, grad in (("alpha", alpha.grad), ("scale", scale.grad), ("x", xs.grad)):
            assert torch.isfinite(grad).all(), (value, name)


def test_alpha_gradient_continuous_across_zero_against_the_printed_formula():
    x = RESIDUALS[::8]
    h = 1e-3  # the printed formula is accurate to ~1e-13 at |α| = h in float64
    finite_difference = (naive_rho(x, h) - naive_rho(x, -h)) / (2 * h)
    for value in (-1e-9, 0.0, 1e-9):
        alpha = torch.tensor(value, dtype=torch.float64, requires_grad=True)
        (grad,) = torch.autograd.grad(general_loss(x, alpha, 1.0).sum(), alpha)
        # the central difference is off by O(h²): ∂³ρ/∂α³ ~ log(z)³
        torch.testing.assert_close(grad, finite_difference.sum(), rtol=2e-4, atol=1e-4)
    alpha32 = torch.tensor(1e-6, requires_grad=True)
    (grad32,) = torch.autograd.grad(general_loss(x.float(), alpha32, 1.0).sum(), alpha32)
    torch.testing.assert_close(grad32.double(), finite_difference.sum(), rtol=1e-4, atol=1e-3)


def test_alpha_gradient_grows_like_log_near_two():
    """ρ ≈ z/2 + ((α−2)/4)·z·log(z/|α−2|): ∂ρ/∂α grows by (z/4)·ln 10 per decade of |α − 2|, both sides."""
    x = torch.tensor([1.0], dtype=torch.float64)
    grads = {}
    for gap in (1e-4, 1e-6, 1e-8):
        for side in (-1, 1):
            alpha = torch.tensor(2 + side * gap, dtype=torch.float64, requires_grad=True)
            (grads[gap, side],) = torch.autograd.grad(general_loss(x, alpha, 1.0).sum(), alpha)
    for side in (-1, 1):
        for g1, g2 in ((1e-4, 1e-6), (1e-6, 1e-8)):
            growth = float(grads[g2, side] - grads[g1, side]) / 2
            assert growth == pytest.approx(math.log(10) / 4, abs=2e-3)


def test_gradcheck_float64():
    x = torch.tensor([-2.5, -0.3, 0.0, 0.4, 1.7, 6.0], dtype=torch.float64, requires_grad=True)
    scale = torch.tensor(0.9, dtype=torch.float64, requires_grad=True)
    for value in (-3.0, -0.5, 0.3, 0.9, 1.2, 1.7, 2.6):
        alpha = torch.tensor(value, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda x, a, c: general_loss(x, a, c), (x, alpha, scale))
    assert torch.autograd.gradcheck(lambda x, c: general_loss(x, 0.7, c), (x, scale))  # the fixed-α path


def test_rho_is_increasing_in_alpha():
    """Why ρ alone cannot learn α (Barron, Sec. 2): ∂ρ/∂α ≥ 0 for every x, so min over α is at α_lo."""
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(200, generator=generator, dtype=torch.float64) * 3
    alphas = torch.linspace(-4, 4, 81, dtype=torch.float64)
    values = torch.stack([general_loss(x, a, 1.0) for a in alphas])  # 81×200
    assert bool((values[1:] - values[:-1] >= -1e-12).all())


def test_derivative_closed_form_matches_autograd():
    x = RESIDUALS.clone().requires_grad_(True)
    for alpha in (-math.inf, -2.0, 0.0, 0.5, 1.0, 1.999, 2.0, 3.0):
        (grad,) = torch.autograd.grad(general_loss(x, torch.tensor(alpha, dtype=torch.float64), 0.7).sum(), x)
        torch.testing.assert_close(general_loss_derivative(RESIDUALS, alpha, 0.7), grad, atol=1e-10, rtol=1e-10)


def test_broadcasting_batches_and_nan():
    x = torch.randn(3, 2, 4, 5, dtype=torch.float64)
    alpha = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64).view(3, 1, 1, 1)
    out = general_loss(x, alpha, 1.0)
    assert out.shape == x.shape
    for i, a in enumerate((0.0, 1.0, 2.0)):
        torch.testing.assert_close(out[i], general_loss(x[i], a, 1.0))
    assert torch.isnan(general_loss(x, torch.tensor(math.nan, dtype=torch.float64), 1.0)).all()
    assert torch.isnan(general_loss(x, math.nan, 1.0)).all()
    with pytest.raises(ValueError, match="scale: expected > 0"):
        general_loss(x, 1.0, 0.0)
    with pytest.raises(ValueError, match="x: expected a floating-point tensor"):
        general_loss(torch.ones(3, dtype=torch.int64), 1.0, 1.0)


# ---------------------------------------------------------------------------------------- partition function
def test_log_partition_closed_forms():
    alpha = torch.tensor(list(LOG_Z_CLOSED), dtype=torch.float64)
    torch.testing.assert_close(log_partition(alpha), torch.tensor(list(LOG_Z_CLOSED.values()), dtype=torch.float64),
                               atol=1e-10, rtol=0)
    torch.testing.assert_close(log_partition(torch.tensor(1.0)), torch.tensor(LOG_Z_CLOSED[1.0], dtype=torch.float32))
    assert log_partition(0.5).dtype == torch.float32


def test_stored_table_is_what_the_generator_computes():
    torch.testing.assert_close(torch.tensor(robust_loss._PARTITION_TABLE),
                               torch.tensor(robust_loss.make_partition_table()), atol=1e-12, rtol=0)


def test_the_regeneration_script_agrees_with_the_stored_table():
    script = Path(__file__).resolve().parents[1] / "scripts" / "make_partition_table.py"
    done = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.startswith("ok: 129 stored knots, 129 fresh")


def test_quadrature_is_converged():
    alpha = torch.tensor([0.0, 0.01, 0.7, 1.9, 1.999, 2.0 - 1e-5], dtype=torch.float64)
    coarse, coarse_slope = robust_loss.integrate_log_partition(alpha, step=0.02)
    fine, fine_slope = robust_loss.integrate_log_partition(alpha, step=0.005, upper=45.0)
    torch.testing.assert_close(coarse, fine, atol=1e-12, rtol=0)
    torch.testing.assert_close(coarse_slope, fine_slope, atol=1e-8, rtol=1e-7)
    closed = torch.tensor([LOG_Z_CLOSED[0.0]], dtype=torch.float64)
    torch.testing.assert_close(coarse[:1], closed, atol=1e-13, rtol=0)


def test_spline_between_knots_and_near_two():
    alpha = torch.cat([torch.linspace(0.0003, 1.9997, 61, dtype=torch.float64),
                       2 - torch.logspace(-9, -2, 8, dtype=torch.float64)]).requires_grad_(True)
    spline = log_partition(alpha)
    (slope,) = torch.autograd.grad(spline.sum(), alpha)
    direct, direct_slope = robust_loss.integrate_log_partition(alpha.detach())
    torch.testing.assert_close(spline.detach(), direct, atol=1e-7, rtol=0)
    torch.testing.assert_close(slope, direct_slope, atol=2e-3, rtol=0)
    assert torch.isfinite(slope).all()
    one = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    (at_two,) = torch.autograd.grad(log_partition(one), one)
    assert torch.isfinite(at_two)


def _mass(alpha: float, scale: float) -> float:
    """∫ exp(−NLL) dx: trapezoids on [0, c] in x and on [c, ∞) in u = log(x/c) (not the table's quadrature)."""
    log_z = float(log_partition(torch.tensor(alpha, dtype=torch.float64)))
    density = lambda x: torch.exp(-(general_loss(x, alpha, scale) + math.log(scale) + log_z))
    inner = torch.linspace(0.0, scale, 20001, dtype=torch.float64)
    u = torch.linspace(0.0, 40.0, 40001, dtype=torch.float64)
    outer = scale * torch.exp(u)
    return 2 * float(torch.trapezoid(density(inner), inner) + torch.trapezoid(density(outer) * outer, u))


@pytest.mark.parametrize("alpha, scale", [(0.001, 0.01), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0), (1.5, 0.03),
                                          (1.999, 0.01), (2.0, 1.0)])
def test_density_integrates_to_one(alpha, scale):
    assert _mass(alpha, scale) == pytest.approx(1.0, abs=2e-6)


def test_log_partition_rejects_alpha_outside_its_table():
    with pytest.raises(ValueError, match=r"alpha: expected values in \[0, 2\], got -0.5"):
        log_partition(torch.tensor([0.5, -0.5]))
    with pytest.raises(ValueError, match="got 2.5"):
        log_partition(2.5)


# ------------------------------------------------------------------------------------------ adaptive loss
def test_adaptive_loss_is_the_negative_log_likelihood():
    module = AdaptiveRobustLoss(alpha_init=0.3, scale_init=0.05).double()
    assert module.alpha().item() == pytest.approx(0.3)
    assert module.scale().item() == pytest.approx(0.05)
    assert [name for name, _ in module.named_parameters()] == ["alpha_logit"]
    assert [name for name, _ in module.named_buffers()] == ["fixed_scale", "partition_table"]
    assert list(module.state_dict()) == ["alpha_logit", "fixed_scale"]  # the table is a constant, not state
    x = torch.randn(50, dtype=torch.float64) * 0.1
    expected = naive_rho(x, 0.3, 0.05) + math.log(0.05) + log_z_by_quadrature(0.3)
    torch.testing.assert_close(module(x), expected, atol=1e-7, rtol=1e-7)


def log_z_by_quadrature(alpha: float) -> float:
    return float(robust_loss.integrate_log_partition(torch.tensor([alpha], dtype=torch.float64))[0][0])


def test_adaptive_bounds_and_learnt_scale():
    module = AdaptiveRobustLoss(learn_scale=True, scale_init=0.02)
    assert {name for name, _ in module.named_parameters()} == {"alpha_logit", "scale_logit"}
    assert module.scale().item() == pytest.approx(0.02, rel=1e-5)
    with torch.no_grad():
        module.alpha_logit.fill_(80.0)
        module.scale_logit.fill_(-80.0)
    assert 0.001 <= module.alpha().item() <= 1.999 + 1e-6  # float32: 1.999 rounds to 1.99900007
    assert module.scale().item() >= 1e-5 * (1 - 1e-6)
    x = torch.randn(10)
    module(x).sum().backward()
    assert torch.isfinite(module.alpha_logit.grad) and torch.isfinite(module.scale_logit.grad)
    for kwargs, message in [
        ({"alpha_lo": -0.1}, "alpha_lo, alpha_hi: expected 0 ≤ alpha_lo < alpha_hi ≤ 2, got -0.1, 1.999"),
        ({"alpha_hi": 2.5}, "alpha_lo, alpha_hi: expected 0 ≤ alpha_lo < alpha_hi ≤ 2, got 0.001, 2.5"),
        ({"alpha_init": 1.999}, r"alpha_init: expected in \(0.001, 1.999\), got 1.999"),
        ({"scale_init": 0.0}, "scale_init: expected > scale_lo = 1e-05 ≥ 0, got 0.0"),
    ]:
        with pytest.raises(ValueError, match=f"^{message}$"):
            AdaptiveRobustLoss(**kwargs)


def test_adaptive_alpha_learns_heavy_tails():
    """Cauchy data (α = 0 at c = 0.01): the NLL drives α down; ρ alone would too, but on Gaussian data the NLL
    drives it up, which ρ alone never does."""
    generator = torch.Generator().manual_seed(5)
    uniform = torch.rand(2000, generator=generator, dtype=torch.float64)
    cauchy = 0.01 * math.sqrt(2) * torch.tan(math.pi * (uniform - 0.5))
    gaussian = 0.01 * torch.randn(2000, generator=generator, dtype=torch.float64)
    learnt = {}
    for name, sample in (("cauchy", cauchy), ("gaussian", gaussian)):
        module = AdaptiveRobustLoss().double()
        optimiser = torch.optim.Adam(module.parameters(), lr=0.1)
        for _ in range(120):
            optimiser.zero_grad()
            module(sample).mean().backward()
            optimiser.step()
        learnt[name] = float(module.alpha().detach())
    assert learnt["cauchy"] < 0.3
    assert learnt["gaussian"] > 1.6


# -------------------------------------------------------------------------------------------------- SSIM
def ssim_reference(x: torch.Tensor, y: torch.Tensor, size: int = 3) -> torch.Tensor:
    """SSIM by explicit windows of a reflection-padded image (brute force, numpy)."""
    r = size // 2
    xp = np.pad(x.double().numpy(), ((0, 0), (0, 0), (r, r), (r, r)), mode="reflect")
    yp = np.pad(y.double().numpy(), ((0, 0), (0, 0), (r, r), (r, r)), mode="reflect")
    B, C, H, W = x.shape
    out = np.empty((B, C, H, W))
    for i in range(H):
        for j in range(W):
            wx, wy = xp[:, :, i:i + size, j:j + size], yp[:, :, i:i + size, j:j + size]
            mx, my = wx.mean((2, 3)), wy.mean((2, 3))
            vx, vy = wx.var((2, 3)), wy.var((2, 3))
            cxy = ((wx - mx[..., None, None]) * (wy - my[..., None, None])).mean((2, 3))
            out[:, :, i, j] = ((2 * mx * my + 1e-4) * (2 * cxy + 9e-4)) / ((mx**2 + my**2 + 1e-4) * (vx + vy + 9e-4))
    return torch.from_numpy(out)


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_box_ssim_against_brute_force(batch):
    generator = torch.Generator().manual_seed(batch)
    x = torch.rand(batch, 3, 9, 11, generator=generator, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(batch, 3, 9, 11, generator=generator, dtype=torch.float64)).clamp(0, 1)
    torch.testing.assert_close(ssim(x, y), ssim_reference(x, y), atol=1e-12, rtol=0)
    torch.testing.assert_close(dssim(x, y), ((1 - ssim_reference(x, y)) / 2).clamp(0, 1), atol=1e-12, rtol=0)


@pytest.mark.parametrize("window_size", [3, 5, 11])
def test_gaussian_ssim_matches_kornia(window_size):
    generator = torch.Generator().manual_seed(window_size)
    x = torch.rand(2, 3, 24, 20, generator=generator)
    y = (x + 0.1 * torch.randn(2, 3, 24, 20, generator=generator)).clamp(0, 1)
    torch.testing.assert_close(ssim(x, y, "gaussian", window_size), kornia.metrics.ssim(x, y, window_size, eps=0.0),
                               atol=2e-6, rtol=1e-5)


def test_dssim_of_flat_black_against_white_and_itself():
    black, white = torch.zeros(2, 3, 6, 7), torch.ones(2, 3, 6, 7)
    torch.testing.assert_close(dssim(black, white), torch.full((2, 3, 6, 7), 0.49995), atol=1e-7, rtol=0)
    image = torch.rand(1, 3, 6, 7)
    assert float(dssim(image, image).max()) < 1e-6
    assert float(dssim(image, 1 - image).min()) >= 0 and float(dssim(image, 1 - image).max()) <= 1


def test_ssim_validates_its_inputs():
    with pytest.raises(ValueError, match="y: expected B×C×H×W with B=1, C=3, H=6, W=7, got 1×3×6×8"):
        dssim(torch.rand(1, 3, 6, 7), torch.rand(1, 3, 6, 8))
    with pytest.raises(ValueError, match="window: expected 'box' or 'gaussian'"):
        ssim(torch.rand(1, 3, 6, 7), torch.rand(1, 3, 6, 7), window="disc")


# ------------------------------------------------------------------------- minimum, auto-masking, clipping
def test_minimum_reprojection_ignores_invalid_sources():
    a = torch.tensor([[[[0.2, 0.8], [0.5, 0.1]]]])
    b = torch.tensor([[[[0.3, 0.1], [0.4, 0.9]]]])
    valid_b = torch.tensor([[[[True, True], [False, True]]]])
    best = minimum_reprojection([a, b], [torch.ones_like(valid_b), valid_b])
    torch.testing.assert_close(best.error, torch.tensor([[[[0.2, 0.1], [0.5, 0.1]]]]))
    torch.testing.assert_close(best.choice, torch.tensor([[[[0, 1], [0, 0]]]]))
    none = minimum_reprojection([a], [torch.zeros_like(valid_b)])
    assert bool(torch.isinf(none.error).all()) and not bool(none.valid.any())


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_automasking_chooses_the_identity_on_a_static_scene(batch):
    """Camera and world static: the frames are identical; any warp that moves pixels loses to the identity."""
    generator = torch.Generator().manual_seed(10 + batch)
    frame = torch.rand(batch, 3, 24, 32, generator=generator)
    off_by_a_pixel = torch.roll(frame, shifts=(1, -1), dims=(2, 3))
    for robust in ("l1", "fixed", "adaptive"):
        result = PhotometricLoss(LossConfig(robust=robust))(frame, [off_by_a_pixel, frame.flip(3)],
                                                            sources=[frame, frame], generator=generator)
        assert float(result.masks.reprojection_wins.float().mean()) < 0.01, robust
        assert result.loss.item() < 1e-3 or robust == "adaptive"  # the identity's loss is ~0 (plus NLL offset)


def test_tie_break_is_random_on_exact_ties():
    error = torch.zeros(1, 1, 64, 64)
    _, wins = automask(error, [error.clone()], tie_break=1e-5, generator=torch.Generator().manual_seed(0))
    assert 0.4 < float(wins.float().mean()) < 0.6
    _, never = automask(error, [error.clone()], tie_break=0.0)
    assert not bool(never.any())


def test_clipping_threshold_is_mean_plus_lambda_std_per_image():
    generator = torch.Generator().manual_seed(2)
    loss = torch.rand(3, 1, 8, 9, generator=generator, dtype=torch.float64) ** 2
    counted = torch.rand(3, 1, 8, 9, generator=generator) > 0.3
    counted[2] = False  # an image with nothing counted
    clipped, threshold, removed = clip_loss(loss, counted, 0.5)
    for b in range(2):
        values = loss[b][counted[b]].numpy()
        expected = values.mean() + 0.5 * values.std()
        assert float(threshold[b]) == pytest.approx(expected, rel=1e-12)
        assert bool(torch.equal(removed[b], counted[b] & (loss[b] > expected)))
    assert math.isinf(float(threshold[2])) and not bool(removed[2].any())
    torch.testing.assert_close(clipped, torch.minimum(loss, threshold.view(3, 1, 1, 1)))
    source = loss.clone().requires_grad_(True)
    clip_loss(source, counted, 0.5)[0].sum().backward()
    assert bool((source.grad[removed] == 0).all()) and bool((source.grad[counted & ~removed] == 1).all())


@pytest.mark.parametrize("robust", ["l1", "fixed", "adaptive"])
def test_photometric_loss_prefers_the_better_reconstruction(robust):
    generator = torch.Generator().manual_seed(3)
    target = torch.rand(2, 3, 16, 20, generator=generator)
    good = (target + 0.01 * torch.randn(2, 3, 16, 20, generator=generator)).clamp(0, 1)
    bad = (target + 0.2 * torch.randn(2, 3, 16, 20, generator=generator)).clamp(0, 1)
    module = PhotometricLoss(LossConfig(robust=robust, automask=False, clip=False))
    good_loss = module(target, [good]).loss
    bad_loss = module(target, [bad]).loss
    assert good_loss.item() < bad_loss.item()
    both = module(target, [bad, good])
    assert bool((both.masks.choice == 1).float().mean() > 0.9)
    reconstruction = bad.clone().requires_grad_(True)
    module(target, [reconstruction]).loss.backward()
    assert torch.isfinite(reconstruction.grad).all() and float(reconstruction.grad.abs().sum()) > 0
    if robust == "adaptive":
        assert list(dict(module.named_parameters())) == ["adaptive.alpha_logit"]


def reference_error(target: torch.Tensor, reconstructed: torch.Tensor, robust: str, alpha: float = 1.0,
                    scale: float = 0.01) -> np.ndarray:
    """Paper Eq. 2 with the robust term of Sec. 3.3, in numpy from the brute-force SSIM and the printed ρ:
    mean over channels of 0.85·clamp((1 − SSIM)/2, 0, 1) + 0.15·term, term = |x|, c·ρ or c·(ρ + log c + log Z)."""
    dssim_ref = np.clip((1 - ssim_reference(target, reconstructed).numpy()) / 2, 0, 1)
    residual = (reconstructed - target).double()
    if robust == "l1":
        term = residual.abs().numpy()
    else:
        term = scale * naive_rho(residual, alpha, scale).numpy()
        if robust == "adaptive":
            term = term + scale * (math.log(scale) + LOG_Z_CLOSED[alpha])
    return (0.85 * dssim_ref + 0.15 * term).mean(axis=1, keepdims=True)


@pytest.mark.parametrize("robust", ["l1", "fixed", "adaptive"])
def test_photometric_error_is_equation_two_with_the_robust_term(robust):
    generator = torch.Generator().manual_seed(11)
    target = torch.rand(2, 3, 7, 9, generator=generator, dtype=torch.float64)
    reconstructed = (target + 0.05 * torch.randn(2, 3, 7, 9, generator=generator, dtype=torch.float64)).clamp(0, 1)
    module = PhotometricLoss(LossConfig(robust=robust, alpha=1.0, alpha_init=1.0)).double()
    expected = torch.from_numpy(reference_error(target, reconstructed, robust))
    torch.testing.assert_close(module.error(target, reconstructed), expected, atol=1e-10, rtol=0)


@pytest.mark.parametrize("robust", ["l1", "adaptive"])
@pytest.mark.parametrize("batch", [1, 3])
def test_full_photometric_loss_against_a_numpy_reference(robust, batch):
    """Two sources with invalid pixels, auto-masking (no tie-break noise), clipping at μ + 0.5σ and a caller's
    mask, all re-done in numpy from the brute-force per-pixel errors."""
    generator = torch.Generator().manual_seed(20 + batch)
    shape = (batch, 3, 8, 10)
    target = torch.rand(*shape, generator=generator, dtype=torch.float64)
    noisy = lambda sigma: (target + sigma * torch.randn(*shape, generator=generator, dtype=torch.float64)).clamp(0, 1)
    reconstructions = [noisy(0.05), noisy(0.08)]
    sources = [noisy(0.1), noisy(0.1)]
    valid = [torch.rand(batch, 1, 8, 10, generator=generator) > p for p in (0.2, 0.4)]
    mask = torch.rand(batch, 1, 8, 10, generator=generator) > 0.1
    config = LossConfig(robust=robust, tie_break=0.0, clip_lambda=0.5, alpha_init=1.0)
    result = PhotometricLoss(config).double()(target, reconstructions, valid, sources=sources, mask=mask)

    errors = np.concatenate([reference_error(target, r, robust) for r in reconstructions], axis=1)  # B×2×H×W
    errors = np.where(np.concatenate([v.numpy() for v in valid], axis=1), errors, np.inf)
    identity = np.concatenate([reference_error(target, s, robust) for s in sources], axis=1).min(axis=1, keepdims=True)
    reprojection = errors.min(axis=1, keepdims=True)
    per_pixel = np.minimum(reprojection, identity)
    counted = mask.numpy()
    loss_sum, count = 0.0, 0
    for b in range(batch):
        values = per_pixel[b][counted[b]]
        threshold = values.mean() + 0.5 * values.std()
        assert float(result.threshold[b]) == pytest.approx(threshold, rel=1e-12)
        np.testing.assert_array_equal(result.masks.clipped[b].numpy(), counted[b] & (per_pixel[b] > threshold))
        loss_sum += np.minimum(values, threshold).sum()
        count += values.size
    assert result.loss.item() == pytest.approx(loss_sum / count, rel=1e-9)
    np.testing.assert_array_equal(result.masks.reprojection_wins.numpy(), reprojection < identity)
    both = np.isfinite(errors).all(axis=1, keepdims=True)
    np.testing.assert_array_equal(result.masks.choice.numpy()[both], errors.argmin(axis=1)[:, None][both])
    np.testing.assert_array_equal(result.masks.counted.numpy(), counted)
    np.testing.assert_allclose(result.per_pixel.detach().numpy(), np.where(counted, per_pixel, 0.0), atol=1e-10, rtol=0)


@pytest.mark.parametrize("robust", ["l1", "fixed", "adaptive"])
def test_pixels_won_by_the_identity_give_no_gradient_to_anything(robust):
    """Where the unwarped source beats every warp, the pixel is a constant: no gradient to the network's
    distance, nor to the learnt α and c (the identity frames were never warped, α must not fit them)."""
    from syndist.geometry import view_synthesis

    generator = torch.Generator().manual_seed(11)
    camera = PinholeCamera(20.0, 20.0, 11.5, 7.5, 24, 16)
    target = torch.rand(2, 3, 16, 24, generator=generator, dtype=torch.float64)
    distance = (2.0 + torch.rand(2, 1, 16, 24, generator=generator, dtype=torch.float64)).requires_grad_(True)
    T = pose_from_axis_angle(torch.zeros(2, 3, dtype=torch.float64),
                             torch.tensor([[0.1, 0.0, 0.2]] * 2, dtype=torch.float64))
    elsewhere = torch.rand(2, 3, 16, 24, generator=generator, dtype=torch.float64)  # another scene entirely
    reconstructed, valid = view_synthesis(elsewhere, distance, T, camera.to(dtype=torch.float64))
    module = PhotometricLoss(LossConfig(robust=robust, learn_scale=robust == "adaptive")).double()
    # The source frame is the target itself: its unwarped error is (1 − ω)·c·(log c + log Z) everywhere.
    result = module(target, [reconstructed], [torch.ones_like(valid)], sources=[target.clone()],
                    generator=torch.Generator().manual_seed(0))
    assert not bool(result.masks.reprojection_wins.any()), "the identity must win every pixel"
    inputs = [distance, *module.parameters()]
    assert len(inputs) == (3 if robust == "adaptive" else 1)  # the distance, and ℓ_α and ℓ_c when adaptive
    gradients = torch.autograd.grad(result.loss, inputs, allow_unused=True)
    for tensor, gradient in zip(inputs, gradients):
        assert gradient is None or bool((gradient == 0).all()), f"gradient of a {tuple(tensor.shape)} tensor"


def test_photometric_masks_must_be_bool():
    target = torch.rand(1, 3, 6, 7)
    with pytest.raises(ValueError, match="valid\\[0\\]: expected a bool tensor, got torch.float32"):
        PhotometricLoss(LossConfig(automask=False))(target, [target], [torch.ones(1, 1, 6, 7)])
    with pytest.raises(ValueError, match="mask: expected a bool tensor, got torch.int64"):
        PhotometricLoss()(target, [target], sources=[target], mask=torch.ones(1, 1, 6, 7, dtype=torch.int64))
    with pytest.raises(ValueError, match="identity_errors: expected at least one source, got 0"):
        automask(torch.zeros(1, 1, 6, 7), [])
    with pytest.raises(ValueError, match="window_size: expected an odd integer, got 4"):
        ssim(target, target, window_size=4)


def test_photometric_magnitudes_and_masks():
    residual = torch.tensor([0.001, 0.01, 0.05, 0.2], dtype=torch.float64)
    fixed = PhotometricLoss(LossConfig(robust="fixed", alpha=1.0)).robust(residual)
    torch.testing.assert_close(fixed, torch.sqrt(residual**2 + 1e-4) - 0.01)  # c·ρ(x, 1, c), L1-sized
    target = torch.rand(1, 3, 10, 12)
    mask = torch.zeros(1, 1, 10, 12, dtype=torch.bool)
    mask[..., :5, :] = True
    result = PhotometricLoss(LossConfig(robust="l1"))(target, [1 - target], sources=[target.flip(2)], mask=mask)
    assert bool(torch.equal(result.masks.counted, mask))
    with pytest.raises(ValueError, match="sources: expected the unwarped source frames"):
        PhotometricLoss()(target, [target])


def test_config_validation_and_help():
    with pytest.raises(ValueError, match="robust: expected one of l1, fixed, adaptive, got 'l2'"):
        LossConfig(robust="l2")
    with pytest.raises(ValueError, match=r"^ssim_weight: expected in \[0, 1\], got 1.5$"):
        LossConfig(ssim_weight=1.5)
    with pytest.raises(ValueError, match="alpha_lo, alpha_init, alpha_hi"):
        LossConfig(alpha_init=2.0)
    help_texts = config_help()
    assert set(help_texts) >= {"ssim_weight", "robust", "clip_lambda", "scale"} and all(help_texts.values())
    config = LossConfig(scale_recovery="velocity")
    terms = [torch.tensor(v) for v in (1.0, 2.0, 3.0, 4.0)]
    expected = 1.0 + config.smoothness_weight * 2 + config.consistency_weight * 3 + config.velocity_weight * 4
    assert float(total_loss(*terms, config=config)) == pytest.approx(expected)
    assert float(total_loss(*terms, config=LossConfig(scale_recovery="rescale"))) == pytest.approx(expected - 0.2)
    with pytest.raises(ValueError, match="scale_recovery: expected one of rescale, velocity, none, got 'lidar'"):
        LossConfig(scale_recovery="lidar")


# ------------------------------------------------------------------------------------------- smoothness
@pytest.mark.parametrize("batch", [1, 2, 3])
def test_smoothness_matches_kornia_on_a_mean_one_map(batch):
    generator = torch.Generator().manual_seed(batch)
    inverse = 0.2 + torch.rand(batch, 1, 12, 17, generator=generator, dtype=torch.float64)
    inverse = inverse / inverse.mean(dim=(2, 3), keepdim=True)
    image = torch.rand(batch, 3, 12, 17, generator=generator, dtype=torch.float64)
    expected = kornia.losses.inverse_depth_smoothness_loss(inverse, image)
    torch.testing.assert_close(smoothness_loss(1 / inverse, image), expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(smoothness_loss(5 / inverse, image), expected, atol=1e-12, rtol=0)  # scale-free


def test_multiscale_smoothness_decays_by_two_against_kornia():
    """Each scale against kornia on its own mean-normalised inverse distance, the image area-averaged to its size
    (2×2 and 4×4 block means here, which is what area interpolation is at these exact factors)."""
    generator = torch.Generator().manual_seed(7)
    distance = 1 + torch.rand(2, 1, 16, 24, generator=generator, dtype=torch.float64)
    image = torch.rand(2, 3, 16, 24, generator=generator, dtype=torch.float64)
    pyramid = [distance, F.avg_pool2d(distance, 2), F.avg_pool2d(distance, 4)]
    expected = 0.0
    for s, d in enumerate(pyramid):
        inverse = 1 / d
        inverse = inverse / inverse.mean(dim=(2, 3), keepdim=True)
        resized = image if s == 0 else F.avg_pool2d(image, 2**s)
        expected = expected + kornia.losses.inverse_depth_smoothness_loss(inverse, resized) / 2**s
    torch.testing.assert_close(multiscale_smoothness_loss(pyramid, image), expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(multiscale_smoothness_loss(pyramid[:1], image),
                               kornia.losses.inverse_depth_smoothness_loss(
                                   (1 / distance) / (1 / distance).mean(dim=(2, 3), keepdim=True), image),
                               atol=1e-12, rtol=0)


def test_multiscale_smoothness_takes_one_scale_or_several_and_names_a_wrong_one():
    generator = torch.Generator().manual_seed(8)
    distance = 1 + torch.rand(3, 1, 16, 24, generator=generator, dtype=torch.float64)
    image = torch.rand(3, 3, 16, 24, generator=generator, dtype=torch.float64)
    single = multiscale_smoothness_loss([distance], image)  # SynDistNet: one scale, the decay plays no role
    torch.testing.assert_close(single, smoothness_loss(distance, image), atol=0, rtol=0)
    # Four maps, each upsampled to the image's size (as SynDistNet's multi-scale outputs are): Σ L_s / 2^s.
    several = [distance * (1 + 0.1 * s) ** 0.5 + 0.01 * s for s in range(4)]
    expected = sum(smoothness_loss(d, image) / 2**s for s, d in enumerate(several))
    torch.testing.assert_close(multiscale_smoothness_loss(several, image), expected, atol=1e-15, rtol=1e-12)
    with pytest.raises(ValueError, match=r"distances\[1\]: expected B×1×H×W with B=3, got 2×1×8×12"):
        multiscale_smoothness_loss([distance, distance[:2, :, ::2, ::2]], image)
    with pytest.raises(ValueError, match="distances: expected at least one scale, got 0"):
        multiscale_smoothness_loss([], image)


def test_gradcheck_of_the_image_terms_float64():
    generator = torch.Generator().manual_seed(8)
    x = torch.rand(1, 2, 4, 5, generator=generator, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 2, 4, 5, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: ssim(a, b), (x, y))
    assert torch.autograd.gradcheck(lambda a, b: ssim(a, b, "gaussian", 3), (x, y))
    distance = (1 + torch.rand(2, 1, 4, 5, generator=generator, dtype=torch.float64)).requires_grad_(True)
    image = torch.rand(2, 3, 4, 5, generator=generator, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda d: smoothness_loss(d, image), (distance,))
    alpha = torch.tensor([0.05, 0.6, 1.3, 1.95], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(log_partition, (alpha,))


# --------------------------------------------------------------------------------- distance consistency
def test_consistency_vanishes_on_an_exact_pinhole_scene():
    camera = PinholeCamera(50.0, 50.0, 23.5, 17.5, 48, 36)
    T = pose_from_axis_angle(torch.zeros(2, 3), torch.tensor([[-0.3, 0.1, -0.5], [0.2, 0.0, 0.4]]))
    depth_t = torch.full((2, 1, 36, 48), 8.0)
    depth_s = depth_t + T[:, 2, 3].view(2, 1, 1, 1)  # the wall z = 8 seen from the moved camera
    assert float(distance_consistency_loss(depth_t, depth_s, T, camera)) < 1e-5
    wrong = float(distance_consistency_loss(depth_t, 1.05 * depth_s, T, camera))
    assert wrong == pytest.approx(2 * 0.05 * float(depth_s.mean()), rel=0.05)


def sphere_distance(camera, centre: torch.Tensor, radius: float) -> torch.Tensor:
    """Distance along each ray of a camera at ``centre`` (its own frame's axes) to a sphere round the origin."""
    rays = camera.rays().double()  # B×3×H×W, unit norm
    c = centre.double().view(1, 3, 1, 1)
    along = (c * rays).sum(1, keepdim=True)
    return (-along + torch.sqrt(along**2 - (c**2).sum(1, keepdim=True) + radius**2)).float()


def test_consistency_vanishes_on_an_exact_fisheye_scene():
    """The camera inside a sphere of radius 20 m: frame t at its centre, frame s moved 0.5 m; both distance
    maps in closed form. Only bilinear interpolation of a smooth map remains."""
    camera = FisheyeCamera.from_woodscape(FV_CALIBRATION).resize(64, 48)
    translation = torch.tensor([[0.3, -0.1, -0.4]])  # T_s←t: X_s = X_t + t, so camera s sits at −t
    T = pose_from_axis_angle(torch.zeros(1, 3), translation)
    range_t = torch.full((1, 1, 48, 64), 20.0)
    range_s = sphere_distance(camera, -translation[0], 20.0)
    exact = float(distance_consistency_loss(range_t, range_s, T, camera))
    assert exact < 1e-3
    assert float(distance_consistency_loss(range_t, 1.02 * range_s, T, camera)) > 0.5


# ----------------------------------------------------------------------------------------------- scale
def test_velocity_loss_and_rescale():
    translation = torch.tensor([[0.3, 0.0, 0.4], [0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    displacement = torch.tensor([0.5, 0.0, 3.0])
    assert float(velocity_loss(translation, displacement)) == pytest.approx(0.0, abs=1e-7)
    assert float(velocity_loss(2 * translation, displacement)) == pytest.approx((0.5 + 0 + 3) / 3, rel=1e-6)
    rescaled = rescale_translation(0.1 * translation, displacement)
    torch.testing.assert_close(rescaled.norm(dim=1), displacement)
    torch.testing.assert_close(rescaled[0] / rescaled[0].norm(), translation[0] / translation[0].norm())
    assert bool((rescaled[1] == 0).all())
    assert float(losses.displacement_from_speed(torch.tensor(36.0), torch.tensor(0.1))) == pytest.approx(1.0)


def test_scale_recovery_rescales_by_default_and_keeps_the_velocity_loss_as_an_option():
    """The paper's scale recovery (FisheyeDistanceNet's, as OmniDet implements it) is a rescale of t̂ to v·Δt."""
    assert LossConfig().scale_recovery == "rescale"
    translation = torch.tensor([[0.3, 0.0, 0.4], [1.0, 2.0, 2.0]], dtype=torch.float64)  # lengths 0.5 and 3
    displacement = torch.tensor([1.0, 1.5], dtype=torch.float64)
    scaled, velocity = losses.recover_scale(translation, displacement)  # the default configuration
    assert velocity is None
    expected = torch.tensor([[0.6, 0.0, 0.8], [0.5, 1.0, 1.0]], dtype=torch.float64)  # by hand: t̂/‖t̂‖·v·Δt
    torch.testing.assert_close(scaled, expected, atol=1e-15, rtol=0)
    kept, velocity = losses.recover_scale(translation, displacement, LossConfig(scale_recovery="velocity"))
    assert kept is translation
    assert float(velocity) == pytest.approx((0.5 + 1.5) / 2, rel=1e-12)  # mean |‖t̂‖ − v·Δt|
    kept, velocity = losses.recover_scale(translation, displacement, LossConfig(scale_recovery="none"))
    assert kept is translation and velocity is None
    # The rescale keeps the gradient of the direction: a pose network still learns where the car went.
    direction = translation.clone().requires_grad_(True)
    (losses.recover_scale(direction, displacement)[0][:, 0].sum()).backward()
    assert bool(direction.grad.abs().sum() > 0)
    # With rescaling, total_loss adds no velocity term even when one is passed.
    terms = [torch.tensor(v) for v in (1.0, 0.0, 0.0, 4.0)]
    assert float(total_loss(*terms)) == pytest.approx(1.0)


def test_rendered_pair_truth_minimises_the_loss_and_satisfies_odometry():
    from syndist.geometry import view_synthesis
    from syndist.scenes import sample_pair
    from syndist.woodscape import woodscape_camera

    pair = sample_pair(woodscape_camera("FV", 128, 96), seed=1)
    assert float(velocity_loss(pair.T_prev_from_current[:, :3, 3], pair.displacement)) < 2e-3
    inside = pair.camera.fov_mask() & (pair.range_map > 0)
    module = PhotometricLoss(LossConfig(robust="l1"))
    values = {}
    for k in (0.7, 1.0, 1.4):
        image, valid = view_synthesis(pair.image_prev, k * pair.range_map, pair.T_prev_from_current, pair.camera)
        values[k] = float(module(pair.image, [image], [valid & inside], sources=[pair.image_prev], mask=inside,
                                 generator=torch.Generator().manual_seed(0)).loss)
    assert values[1.0] < values[0.7] and values[1.0] < values[1.4]


# ------------------------------------------------------------------------------------------- bad input
_WALL = PinholeCamera(60.0, 60.0, 31.5, 23.5, 64, 48)
_LOSS_SHAPE_ERRORS = {
    "velocity translation": (lambda: velocity_loss(torch.zeros(2, 2), torch.zeros(2)),
                             "translation: expected B×3, got 2×2"),
    "velocity displacement": (lambda: velocity_loss(torch.zeros(2, 3), torch.zeros(3)),
                              "displacement: expected B with B=2, got 3"),
    "rescale displacement": (lambda: rescale_translation(torch.zeros(2, 3), torch.zeros(2, 1)),
                             "displacement: expected B with B=2, got 2×1"),
    "consistency range_t": (lambda: distance_consistency_loss(torch.ones(1, 1, 48, 60), torch.ones(1, 1, 48, 64),
                                                              torch.eye(4)[None], _WALL),
                            "range_t: expected B×1×H×W with H=48, W=64, got 1×1×48×60"),
    "consistency range_s": (lambda: distance_consistency_loss(torch.ones(2, 1, 48, 64), torch.ones(1, 1, 48, 64),
                                                              torch.eye(4).expand(2, 4, 4), _WALL),
                            "range_s: expected B×1×H×W with B=2, H=48, W=64, got 1×1×48×64"),
    "consistency pose": (lambda: distance_consistency_loss(torch.ones(1, 1, 48, 64), torch.ones(1, 1, 48, 64),
                                                           torch.eye(4), _WALL),
                         "T_s_from_t: expected B×4×4 with B=1, got 4×4"),
    "smoothness distance": (lambda: smoothness_loss(torch.ones(1, 2, 8, 8), torch.rand(1, 3, 8, 8)),
                            "distance: expected B×1×H×W, got 1×2×8×8"),
    "smoothness image": (lambda: smoothness_loss(torch.ones(2, 1, 8, 8), torch.rand(2, 3, 8, 9)),
                         "image: expected B×C×H×W with B=2, H=8, W=8, got 2×3×8×9"),
}


@pytest.mark.parametrize("case", list(_LOSS_SHAPE_ERRORS))
def test_loss_shape_errors_name_the_argument_and_the_shapes(case):
    call, message = _LOSS_SHAPE_ERRORS[case]
    with pytest.raises(ValueError, match=f"^{message}$"):
        call()


def _with_bad_value(tensor: torch.Tensor, bad: float, index: tuple[int, ...]) -> torch.Tensor:
    tensor = tensor.clone()
    tensor[index] = bad
    return tensor


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_non_finite_data_is_rejected_by_every_loss_that_takes_data(bad):
    """A NaN image, distance or speed raises an error that names it, instead of turning the loss into NaN."""
    generator = torch.Generator().manual_seed(12)
    image = torch.rand(1, 3, 8, 10, generator=generator)
    distance = 1 + torch.rand(1, 1, 8, 10, generator=generator)
    index4, where = (0, 1, 2, 3), f"{bad:g} at index (0, 1, 2, 3)"
    cases = {
        "x": lambda: ssim(_with_bad_value(image, bad, index4), image),
        "y": lambda: dssim(image, _with_bad_value(image, bad, index4)),
        "target": lambda: PhotometricLoss()(_with_bad_value(image, bad, index4), [image], sources=[image]),
        "reconstructions[1]": lambda: PhotometricLoss()(image, [image, _with_bad_value(image, bad, index4)],
                                                        sources=[image, image]),
        "sources[0]": lambda: PhotometricLoss()(image, [image], sources=[_with_bad_value(image, bad, index4)]),
        "image": lambda: smoothness_loss(distance, _with_bad_value(image, bad, index4)),
    }
    index_distance, where_distance = (0, 0, 2, 3), f"{bad:g} at index (0, 0, 2, 3)"
    distance_cases = {
        "distance": lambda: smoothness_loss(_with_bad_value(distance, bad, index_distance), image),
        "distances[1]": lambda: multiscale_smoothness_loss(
            [distance, _with_bad_value(distance, bad, index_distance)], image),
    }
    for name, call in cases.items():
        with pytest.raises(ValueError, match=f"^{re.escape(f'{name}: expected finite values, got {where}')}$"):
            call()
    for name, call in distance_cases.items():
        with pytest.raises(ValueError, match=f"^{re.escape(f'{name}: expected finite values, got {where_distance}')}$"):
            call()
    wall = torch.full((1, 1, 48, 64), 10.0)
    for name in ("range_t", "range_s"):
        ranges = {"range_t": wall, "range_s": wall, name: _with_bad_value(wall, bad, (0, 0, 5, 6))}
        message = f"^{name}: expected finite values, got {bad:g} at index \\(0, 0, 5, 6\\)$"
        with pytest.raises(ValueError, match=message):
            distance_consistency_loss(ranges["range_t"], ranges["range_s"], torch.eye(4)[None], _WALL)
    with pytest.raises(ValueError, match="^T_s_from_t: expected finite values"):
        distance_consistency_loss(wall, wall, _with_bad_value(torch.eye(4)[None], bad, (0, 0, 3)), _WALL)
    translation, displacement = torch.tensor([[0.3, 0.0, 0.4]]), torch.tensor([0.5])
    for call, name in [(lambda: velocity_loss(_with_bad_value(translation, bad, (0, 2)), displacement), "translation"),
                       (lambda: velocity_loss(translation, _with_bad_value(displacement, bad, (0,))), "displacement"),
                       (lambda: rescale_translation(_with_bad_value(translation, bad, (0, 2)), displacement),
                        "translation"),
                       (lambda: losses.recover_scale(translation, _with_bad_value(displacement, bad, (0,))),
                        "displacement"),
                       (lambda: losses.displacement_from_speed(torch.tensor([bad]), torch.tensor([0.1])), "speed_kmh"),
                       (lambda: losses.displacement_from_speed(torch.tensor([30.0]), torch.tensor([bad])), "seconds")]:
        with pytest.raises(ValueError, match=f"^{name}: expected finite values, got {bad:g}"):
            call()


def test_smoothness_rejects_a_distance_that_is_not_positive():
    distance = torch.ones(1, 1, 8, 8)
    distance[0, 0, 1, 2] = 0.0  # its inverse would be ∞, and the loss NaN
    with pytest.raises(ValueError, match=r"^distance: expected > 0, got 0 at index \(0, 0, 1, 2\)$"):
        smoothness_loss(distance, torch.rand(1, 3, 8, 8))


def test_log_partition_rejects_nan_and_general_loss_propagates_it():
    with pytest.raises(ValueError, match="^alpha: expected values in \\[0, 2\\], got nan$"):
        log_partition(torch.tensor([1.0, math.nan]))
    # general_loss is an elementwise building block: NaN in, NaN out, only where it came in (documented).
    x = torch.tensor([0.5, math.nan, 2.0], dtype=torch.float64)
    for alpha in (1.0, torch.tensor(1.0, dtype=torch.float64), torch.tensor(0.3, dtype=torch.float64)):
        rho = general_loss(x, alpha, 1.0)
        assert torch.isnan(rho).tolist() == [False, True, False]
    torch.testing.assert_close(general_loss(x, 1.0, 1.0)[[0, 2]], torch.sqrt(x[[0, 2]] ** 2 + 1) - 1,
                               atol=1e-15, rtol=1e-12)


def test_bad_loss_settings_are_named():
    with pytest.raises(ValueError, match=r"^alpha_init: expected in \(0.001, 1.999\), got 2.5$"):
        AdaptiveRobustLoss(alpha_init=2.5)
    with pytest.raises(ValueError, match="^scale_init: expected > scale_lo = 0.1 ≥ 0, got 0.01$"):
        AdaptiveRobustLoss(scale_init=0.01, scale_lo=0.1)
    with pytest.raises(ValueError, match=r"^ssim_weight: expected in \[0, 1\], got 1.5$"):
        LossConfig(ssim_weight=1.5)
    with pytest.raises(ValueError, match="^smoothness_weight: expected ≥ 0, got -0.001$"):
        LossConfig(smoothness_weight=-1e-3)
    with pytest.raises(ValueError, match="^errors: expected at least one source, got 0$"):
        minimum_reprojection([])
    errors = [torch.rand(1, 1, 4, 4), torch.rand(1, 1, 4, 4)]
    with pytest.raises(ValueError, match="^valid: expected 2 masks, one per source, got 1$"):
        minimum_reprojection(errors, [torch.ones(1, 1, 4, 4, dtype=torch.bool)])
