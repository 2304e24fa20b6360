"""syndist.optim: Ranger and Lookahead against RAdam and Lookahead written again in plain numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from syndist.optim import Lookahead, Ranger


def numpy_radam_lookahead(theta, grad, steps, lr, betas=(0.95, 0.999), eps=1e-5, k=6, alpha=0.5,
                          lookahead=True):
    """RAdam (Liu et al., Algorithm 2) and Lookahead (Zhang et al., Algorithm 1) from the papers, in numpy."""
    b1, b2 = betas
    m, v, slow = np.zeros_like(theta), np.zeros_like(theta), theta.copy()
    rho_inf = 2 / (1 - b2) - 1
    for t in range(1, steps + 1):
        g = grad(theta)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1**t)
        rho = rho_inf - 2 * t * b2**t / (1 - b2**t)
        if rho > 5:
            r = math.sqrt((rho - 4) * (rho - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho))
            theta = theta - lr * m_hat * r * math.sqrt(1 - b2**t) / (np.sqrt(v) + eps)
        else:
            theta = theta - lr * m_hat
        if lookahead and t % k == 0:
            slow = slow + alpha * (theta - slow)
            theta = slow.copy()
    return theta


def _quadratic(seed: int):
    rng = np.random.default_rng(seed)
    Q = rng.normal(size=(4, 4))
    A = Q @ Q.T + np.eye(4)
    c = rng.normal(size=4)
    return A, c, rng.normal(size=4)


def _run(optimizer_factory, A, c, theta0, steps):
    param = torch.nn.Parameter(torch.tensor(theta0))
    optimizer = optimizer_factory([param])
    At, ct = torch.tensor(A), torch.tensor(c)
    for _ in range(steps):
        optimizer.zero_grad()
        (0.5 * (param - ct) @ At @ (param - ct)).backward()
        optimizer.step()
    return param.detach().numpy(), optimizer


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("steps", [3, 6, 25])
def test_ranger_matches_numpy_reference(seed, steps):
    A, c, theta0 = _quadratic(seed)
    got, _ = _run(lambda p: Ranger(p, lr=0.03), A, c, theta0, steps)
    expected = numpy_radam_lookahead(theta0, lambda t: A @ (t - c), steps, 0.03)
    np.testing.assert_allclose(got, expected, atol=1e-10, rtol=1e-9)


def test_lookahead_with_sgd_closed_form():
    # SGD on f = w²/2 multiplies w by (1 − lr) per fast step; after k steps the slow weight moves halfway.
    w = torch.nn.Parameter(torch.tensor([2.0], dtype=torch.float64))
    opt = Lookahead(torch.optim.SGD([w], lr=0.1), k=3, alpha=0.5)
    for _ in range(3):
        opt.zero_grad()
        (w**2 / 2).sum().backward()
        opt.step()
    expected = 2.0 + 0.5 * (2.0 * 0.9**3 - 2.0)
    assert float(w.detach()) == pytest.approx(expected, abs=1e-12, rel=1e-12)
    assert float(opt.slow[0][0]) == pytest.approx(expected, abs=1e-12, rel=1e-12)


def test_slow_weights_start_at_theta0_and_ranger_first_steps_are_momentum_sgd():
    A, c, theta0 = _quadratic(3)
    got, opt = _run(lambda p: Ranger(p, lr=0.01), A, c, theta0, 2)
    np.testing.assert_allclose(opt.slow[0][0].numpy(), theta0, atol=0, rtol=0)
    sgd = numpy_radam_lookahead(theta0, lambda t: A @ (t - c), 2, 0.01, lookahead=False)
    np.testing.assert_allclose(got, sgd, atol=1e-12, rtol=1e-10)


def test_state_dict_resumes_exactly():
    A, c, theta0 = _quadratic(4)
    straight, _ = _run(lambda p: Ranger(p, lr=0.02, k=4), A, c, theta0, 10)
    first, opt = _run(lambda p: Ranger(p, lr=0.02, k=4), A, c, theta0, 7)
    state = opt.state_dict()
    param = torch.nn.Parameter(torch.tensor(first))
    resumed = Ranger([param], lr=0.02, k=4)
    resumed.load_state_dict(state)
    At, ct = torch.tensor(A), torch.tensor(c)
    for _ in range(3):
        resumed.zero_grad()
        (0.5 * (param - ct) @ At @ (param - ct)).backward()
        resumed.step()
    np.testing.assert_array_equal(param.detach().numpy(), straight)


def test_load_state_dict_rejects_other_shapes():
    opt = Ranger([torch.nn.Parameter(torch.zeros(3))])
    other = Ranger([torch.nn.Parameter(torch.zeros(4))])
    with pytest.raises(ValueError, match=r"^state\['slow'\]: expected slow weights of shapes \[\[\(3,\)\]\], "
                                         r"got \[\[\(4,\)\]\]$"):
        opt.load_state_dict(other.state_dict())


@pytest.mark.parametrize("k, alpha", [(0, 0.5), (6, 0.0), (6, 1.5), (2.5, 0.5)])
def test_bad_arguments(k, alpha):
    with pytest.raises(ValueError):
        Lookahead(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1), k=k, alpha=alpha)


def test_bad_arguments_and_a_foreign_state_are_named():
    parameter = torch.nn.Parameter(torch.zeros(3))
    with pytest.raises(ValueError, match="^k: expected an integer ≥ 1, got 0$"):
        Lookahead(torch.optim.SGD([parameter], lr=0.1), k=0)
    with pytest.raises(ValueError, match="^alpha: expected 0 < alpha ≤ 1, got 1.5$"):
        Lookahead(torch.optim.SGD([parameter], lr=0.1), alpha=1.5)
    with pytest.raises(ValueError, match="^lr: expected > 0, got 0.0$"):
        Ranger([parameter], lr=0.0)
    other = Ranger([torch.nn.Parameter(torch.zeros(2, 2))]).state_dict()  # another model's optimiser
    with pytest.raises(ValueError, match=r"^state\['slow'\]: expected slow weights of shapes \[\[\(3,\)\]\], "
                                         r"got \[\[\(2, 2\)\]\]$"):
        Ranger([parameter]).load_state_dict(other)
