"""syndist.mtl: the semantic loss, the uncertainty weighting in its three forms, the fixed-weight baseline."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from syndist.mtl import (
    FORMS,
    FixedWeighting,
    UncertaintyWeighting,
    enet_class_weights,
    optimal_sigma,
    regulariser,
    semantic_loss,
)

pytestmark = pytest.mark.usefixtures("one_thread")
LOSSES = (0.01, 0.2, 1.0, 3.5, 6.75, 10.0, 80.0)


def polynomial_root(loss: float, form: str) -> float:
    """The positive root of the stationarity polynomial of L/(2σ²) + r(σ), by numpy.roots, then one Newton
    step in float64: an independent reference for the closed forms.

    paper: d/dσ = −L/σ³ + 1/(1 + σ) = 0 ⇔ σ³ − Lσ − L = 0;
    omnidet: −L/σ³ + 2σ/(1 + σ²) = 0 ⇔ 2σ⁴ − Lσ² − L = 0;
    kendall: −L/σ³ + 1/σ = 0 ⇔ σ² − L = 0.
    """
    coefficients = {"paper": [1, 0, -loss, -loss], "omnidet": [2, 0, -loss, 0, -loss], "kendall": [1, 0, -loss]}
    p = np.poly1d(coefficients[form])
    roots = [r.real for r in p.roots if abs(r.imag) < 1e-9 and r.real > 0]
    assert len(roots) == 1, roots  # Descartes: one sign change, one positive root
    sigma = roots[0]
    return sigma - p(sigma) / p.deriv()(sigma)


def total_by_hand(loss: float, sigma: float, form: str) -> float:
    r = {"paper": math.log(1 + sigma), "omnidet": math.log(1 + sigma**2), "kendall": math.log(sigma)}[form]
    return loss / (2 * sigma**2) + r


@pytest.mark.parametrize("form", FORMS)
def test_closed_form_optimum_is_the_root_of_the_stationarity_polynomial(form):
    got = optimal_sigma(torch.tensor(LOSSES, dtype=torch.float64), form)
    expected = [polynomial_root(L, form) for L in LOSSES]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=0)


def test_named_optima_at_one():
    assert float(optimal_sigma(1.0, "paper")) == pytest.approx(1.324717957244746, abs=1e-12)  # plastic number
    assert float(optimal_sigma(1.0, "omnidet")) == pytest.approx(1.0, abs=1e-12)
    assert float(optimal_sigma(4.0, "kendall")) == pytest.approx(2.0, abs=1e-12)
    assert float(optimal_sigma(27 / 4, "paper")) == pytest.approx(3.0, abs=1e-9)  # σ³/(1 + σ) = 27/4


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("loss", (0.05, 0.3, 1.0, 4.0, 20.0))
def test_optimising_sigma_alone_on_a_constant_loss_reaches_the_closed_form(form, loss):
    weighting = UncertaintyWeighting(("task",), form=form, init_sigma=0.7).double()
    constant = {"task": torch.tensor(loss, dtype=torch.float64)}
    optimiser = torch.optim.LBFGS(weighting.parameters(), lr=1.0, max_iter=200, tolerance_grad=1e-14,
                                  tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        total = weighting(constant)
        total.backward()
        return total

    optimiser.step(closure)
    sigma = float(weighting.sigmas()["task"])
    assert sigma == pytest.approx(polynomial_root(loss, form), abs=1e-6)
    # and it is a minimum: the total is larger on either side
    assert total_by_hand(loss, sigma, form) < total_by_hand(loss, sigma * 1.01, form)
    assert total_by_hand(loss, sigma, form) < total_by_hand(loss, sigma * 0.99, form)


@pytest.mark.parametrize("form", FORMS)
def test_total_and_gradients_match_the_formula(form):
    sigmas = {"distance": 0.3, "semantic": 2.5}
    weighting = UncertaintyWeighting(("distance", "semantic"), form=form, init_sigma=sigmas).double()
    losses = {"distance": torch.tensor(0.12, dtype=torch.float64, requires_grad=True),
              "semantic": torch.tensor(1.7, dtype=torch.float64, requires_grad=True)}
    total = weighting(losses)
    sigmas = {t: float(s) for t, s in weighting.sigmas().items()}  # as held: 0.3 and 2.5 rounded to float32 s
    assert sigmas["distance"] == pytest.approx(0.3, rel=1e-6)
    expected = sum(total_by_hand(float(losses[t].detach()), sigmas[t], form) for t in sigmas)
    assert total.item() == pytest.approx(expected, rel=1e-12)
    total.backward()
    for task, sigma in sigmas.items():
        assert float(losses[task].grad) == pytest.approx(1 / (2 * sigma**2), rel=1e-12)  # ∂L/∂L_i = 1/(2σ_i²)
    # ∂/∂s by central differences of the formula in σ = exp(s/2)
    h = 1e-6
    for i, (task, sigma) in enumerate(sigmas.items()):
        s = 2 * math.log(sigma)
        L = float(losses[task].detach())
        above, below = total_by_hand(L, math.exp((s + h) / 2), form), total_by_hand(L, math.exp((s - h) / 2), form)
        numeric = (above - below) / (2 * h)
        assert float(weighting.log_variance.grad[i]) == pytest.approx(numeric, rel=1e-6, abs=1e-9)


def test_sigmas_and_weights():
    weighting = UncertaintyWeighting(init_sigma={"distance": 0.5, "semantic": 2.0})
    assert set(weighting.sigmas()) == {"distance", "semantic"}
    assert float(weighting.sigmas()["distance"]) == pytest.approx(0.5, rel=1e-6)
    assert float(weighting.weights()["semantic"]) == pytest.approx(1 / 8, rel=1e-6)
    assert not weighting.sigmas()["distance"].requires_grad


def test_regulariser_is_exact_at_extreme_log_variances():
    s = torch.tensor([-80.0, -5.0, 0.0, 5.0, 200.0], dtype=torch.float64)
    sigma = [math.exp(v / 2) for v in s.tolist()]
    np.testing.assert_allclose(regulariser(s, "paper").numpy(), [math.log1p(x) for x in sigma], rtol=1e-12, atol=0)
    omnidet = [math.log1p(x * x) if x < 1e10 else 2 * math.log(x) for x in sigma]
    np.testing.assert_allclose(regulariser(s, "omnidet").numpy(), omnidet, rtol=1e-12, atol=0)
    np.testing.assert_allclose(regulariser(s, "kendall").numpy(), [math.log(x) for x in sigma], rtol=1e-12, atol=0)


# --- the semantic loss ---

def _random_batch(seed: int, B: int = 2, S: int = 10, H: int = 5, W: int = 7):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(B, S, H, W, generator=g, dtype=torch.float64) * 3
    labels = torch.randint(0, S, (B, H, W), generator=g)
    return logits, labels


@pytest.mark.parametrize("B", (1, 2, 3))
def test_semantic_loss_matches_cross_entropy(B):
    logits, labels = _random_batch(B, B=B)
    logits.requires_grad_(True)
    ours = semantic_loss(logits, labels)
    (g_ours,) = torch.autograd.grad(ours, logits)
    reference = F.cross_entropy(logits, labels)
    (g_ref,) = torch.autograd.grad(reference, logits)
    assert ours.item() == pytest.approx(reference.item(), rel=1e-12)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("ignore_index", (None, 255, -100, 3))
def test_semantic_loss_with_class_weights_and_ignore_index(ignore_index):
    logits, labels = _random_batch(7)
    weights = torch.rand(10, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 5
    if ignore_index is not None:
        labels[:, :2] = ignore_index
    logits.requires_grad_(True)
    ours = semantic_loss(logits, labels, class_weights=weights, ignore_index=ignore_index)
    (g_ours,) = torch.autograd.grad(ours, logits)
    reference = F.cross_entropy(logits, labels, weight=weights,
                                ignore_index=-100 if ignore_index is None else ignore_index)
    (g_ref,) = torch.autograd.grad(reference, logits)
    assert ours.item() == pytest.approx(reference.item(), rel=1e-12)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-10, atol=1e-14)


def test_semantic_loss_by_a_loop_over_pixels():
    logits, labels = _random_batch(3, B=1, S=4, H=2, W=3)
    weights = torch.tensor([0.5, 2.0, 1.0, 3.0], dtype=torch.float64)
    z, y = logits.numpy(), labels.numpy()
    numerator = denominator = 0.0
    for i in range(2):
        for j in range(3):
            log_p = z[0, :, i, j] - math.log(sum(math.exp(v) for v in z[0, :, i, j]))
            numerator -= weights[y[0, i, j]].item() * log_p[y[0, i, j]]
            denominator += weights[y[0, i, j]].item()
    assert float(semantic_loss(logits, labels, weights)) == pytest.approx(numerator / denominator, rel=1e-12)


def test_semantic_loss_is_zero_not_nan_when_nothing_counts():
    logits, labels = _random_batch(4)
    logits.requires_grad_(True)
    loss = semantic_loss(logits, torch.full_like(labels, 255), ignore_index=255)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(logits.grad).all() and float(logits.grad.abs().max()) == 0.0


def test_semantic_loss_rejects_bad_input():
    logits, labels = _random_batch(5)
    with pytest.raises(ValueError, match=r"labels: expected B×H×W with B=2, H=5, W=7, got 2×5×6"):
        semantic_loss(logits, labels[..., :6])
    with pytest.raises(ValueError, match="labels: expected int64"):
        semantic_loss(logits, labels.to(torch.int32))
    with pytest.raises(ValueError, match=r"labels: expected class ids in \[0, 10\)"):
        semantic_loss(logits, torch.full_like(labels, 10))
    with pytest.raises(ValueError, match="class_weights: expected S with S=10, got 9"):
        semantic_loss(logits, labels, class_weights=torch.ones(9))
    with pytest.raises(ValueError, match="class_weights: expected ≥ 0"):
        semantic_loss(logits, labels, class_weights=-torch.ones(10))
    with pytest.raises(ValueError, match="logits: expected B×S×H×W"):
        semantic_loss(logits[0], labels)


def test_enet_class_weights_by_counting():
    labels = torch.tensor([[0, 0, 0, 1], [1, 2, 255, 255]])
    got = enet_class_weights(labels, num_classes=4, ignore_index=255)
    counted = [v for v in labels.flatten().tolist() if v != 255]
    expected = [1 / math.log(1.02 + counted.count(s) / len(counted)) for s in range(4)]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=0)
    assert float(got[3]) == pytest.approx(1 / math.log(1.02), rel=1e-6)  # an absent class: the largest weight
    with pytest.raises(ValueError, match=r"labels: expected class ids in \[0, 4\)"):
        enet_class_weights(labels, num_classes=4)


# --- the two weightings, interchangeable ---

def _train_steps(weighting, steps: int = 5) -> list[float]:
    """A little training loop that knows nothing about which weighting it is given."""
    torch.manual_seed(0)
    head = torch.nn.Linear(3, 2)
    optimiser = torch.optim.Adam(list(head.parameters()) + list(weighting.parameters()), lr=0.1)
    x = torch.randn(16, 3)
    totals = []
    for _ in range(steps):
        out = head(x)
        losses = {"distance": out[:, 0].abs().mean(), "semantic": (out[:, 1] - 1).pow(2).mean()}
        total = weighting(losses)
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        totals.append(total.item())
        assert set(weighting.sigmas()) == set(weighting.weights()) == {"distance", "semantic"}
    return totals


def test_fixed_and_uncertainty_weightings_are_interchangeable():
    for weighting in (FixedWeighting(), UncertaintyWeighting(form="paper")):
        totals = _train_steps(weighting)
        assert all(math.isfinite(t) for t in totals)
    fixed = FixedWeighting({"distance": 2.0, "semantic": 0.125})
    uncertain = UncertaintyWeighting(form="kendall", init_sigma={t: float(s) for t, s in fixed.sigmas().items()})
    losses = {"distance": torch.tensor(0.3), "semantic": torch.tensor(1.1)}
    regularisers = sum(math.log(float(s)) for s in uncertain.sigmas().values())
    assert uncertain(losses).item() - regularisers == pytest.approx(fixed(losses).item(), rel=1e-6)
    assert fixed(losses).item() == pytest.approx(2.0 * 0.3 + 0.125 * 1.1, rel=1e-6)


def test_fixed_weighting_default_and_zero_weights():
    assert {t: float(w) for t, w in FixedWeighting().weights().items()} == {"distance": 1.0, "semantic": 1.0}
    segmentation_only = FixedWeighting({"distance": 0.0, "semantic": 1.0})
    assert float(segmentation_only({"distance": torch.tensor(5.0), "semantic": torch.tensor(0.5)})) == 0.5
    assert math.isinf(float(segmentation_only.sigmas()["distance"]))
    assert list(segmentation_only.parameters()) == []


@pytest.mark.parametrize("make", [lambda: UncertaintyWeighting(form="omnidet"),
                                  lambda: FixedWeighting({"distance": 0.5, "semantic": 3.0})])
def test_state_dict_round_trip(make):
    trained = make()
    _train_steps(trained, steps=3)
    buffer = io.BytesIO()
    torch.save(trained.state_dict(), buffer)
    buffer.seek(0)
    restored = make()
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    losses = {"distance": torch.tensor(0.4), "semantic": torch.tensor(1.3)}
    assert restored(losses).item() == trained(losses).item()
    for task, sigma in trained.sigmas().items():
        assert float(restored.sigmas()[task]) == float(sigma)


def test_uncertainty_weighting_learns_with_the_network_optimiser():
    weighting = UncertaintyWeighting(("distance", "semantic"), form="kendall")
    optimiser = torch.optim.SGD(weighting.parameters(), lr=0.5)
    for _ in range(200):  # constant losses 0.04 and 4: σ → 0.2 and 2
        total = weighting({"distance": torch.tensor(0.04), "semantic": torch.tensor(4.0)})
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
    assert float(weighting.sigmas()["distance"]) == pytest.approx(0.2, rel=1e-4)
    assert float(weighting.sigmas()["semantic"]) == pytest.approx(2.0, rel=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda():
    weighting = UncertaintyWeighting().cuda()
    losses = {"distance": torch.tensor(0.1, device="cuda"), "semantic": torch.tensor(2.0, device="cuda")}
    total = weighting(losses)
    total.backward()
    assert total.device.type == "cuda" and weighting.log_variance.grad is not None
    logits, labels = _random_batch(0)
    on_gpu = semantic_loss(logits.cuda(), labels.cuda(), class_weights=torch.ones(10, device="cuda"))
    assert float(on_gpu) == pytest.approx(float(semantic_loss(logits, labels)), rel=1e-10)


# --- bad input, each a clear error ---

def test_bad_input_is_refused_with_clear_messages():
    weighting = UncertaintyWeighting()
    good = {"distance": torch.tensor(0.1), "semantic": torch.tensor(1.0)}
    with pytest.raises(ValueError, match="losses: unknown task 'depth', expected the tasks 'distance', 'semantic'"):
        weighting({**good, "depth": torch.tensor(1.0)})
    with pytest.raises(ValueError, match="^losses: missing task 'semantic', expected the tasks 'distance', "
                                         "'semantic'$"):
        weighting({"distance": torch.tensor(0.1)})
    with pytest.raises(ValueError, match=r"losses\['distance'\]: expected a scalar \(0-dim\) loss, got 2×3"):
        weighting({"distance": torch.ones(2, 3), "semantic": torch.tensor(1.0)})
    with pytest.raises(ValueError, match=r"losses\['semantic'\]: expected a tensor, got float"):
        weighting({"distance": torch.tensor(0.1), "semantic": 1.0})
    with pytest.raises(ValueError, match=r"losses\['distance'\]: expected a floating-point tensor"):
        FixedWeighting()({"distance": torch.tensor(1), "semantic": torch.tensor(1.0)})
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match=f"init_sigma: expected > 0, got {bad:g}"):
            UncertaintyWeighting(init_sigma=bad)
    with pytest.raises(ValueError, match=r"init_sigma\['semantic'\]: expected > 0"):
        UncertaintyWeighting(init_sigma={"distance": 1.0, "semantic": 0.0})
    with pytest.raises(ValueError, match="init_sigma: expected a σ for each of the tasks"):
        UncertaintyWeighting(init_sigma={"distance": 1.0})
    with pytest.raises(ValueError, match="form: expected one of 'paper', 'omnidet', 'kendall', got 'log'"):
        UncertaintyWeighting(form="log")
    with pytest.raises(ValueError, match="tasks: expected a non-empty sequence of task names, got 'distance'"):
        UncertaintyWeighting(tasks="distance")
    with pytest.raises(ValueError, match="tasks: expected distinct names"):
        UncertaintyWeighting(tasks=("a", "a"))
    with pytest.raises(ValueError, match=r"weights\['semantic'\]: expected ≥ 0, got -1"):
        FixedWeighting({"distance": 1.0, "semantic": -1.0})
    with pytest.raises(ValueError, match="loss: expected > 0, got 0"):
        optimal_sigma(0.0, "paper")
    with pytest.raises(ValueError, match="form: expected one of"):
        optimal_sigma(1.0, "Paper")


def test_bad_arguments_are_named():
    from syndist.mtl import FixedWeighting, UncertaintyWeighting, enet_class_weights

    labels = torch.zeros(1, 4, 4, dtype=torch.int64)
    with pytest.raises(ValueError, match="^c: expected a number > 1, got 1.0$"):
        enet_class_weights(labels, 3, c=1.0)
    with pytest.raises(ValueError, match=r"^tasks: expected task names \(non-empty strings\), got \['distance', ''\]$"):
        UncertaintyWeighting(["distance", ""])
    with pytest.raises(ValueError, match="^losses: expected a mapping task → scalar loss, got list$"):
        UncertaintyWeighting(["distance"])([torch.tensor(1.0)])
    with pytest.raises(ValueError, match="^weights: expected a mapping task → weight, got list$"):
        FixedWeighting([1.0, 2.0])
