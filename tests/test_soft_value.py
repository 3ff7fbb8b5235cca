import math

import numpy as np
import pytest
import torch

from composable_sql.maxent.soft_value import (
    sample_uniform_actions,
    soft_bellman_target,
    soft_value_discrete,
    soft_value_importance,
    uniform_log_prob,
)


def quadratic_soft_value(c: float, m: np.ndarray, alpha: float) -> float:
    """V = alpha log INT_{[-1,1]^D} exp(-c ||a - m||^2 / alpha) da, in closed form with erf."""
    k = math.sqrt(c / alpha)
    log_int = 0.0
    for md in m:
        one_d = math.sqrt(math.pi) / (2 * k) * (math.erf(k * (1 - md)) - math.erf(k * (-1 - md)))
        log_int += math.log(one_d)
    return alpha * log_int


@pytest.mark.parametrize("dim", [1, 3])
def test_uniform_importance_soft_value_matches_erf_closed_form(dim):
    alpha, c = 0.5, 1.5
    m = np.linspace(-0.3, 0.4, dim)
    gen = torch.Generator().manual_seed(0)
    n = 200_000
    a = sample_uniform_actions(1, n, dim, gen, torch.device("cpu")).double()
    q = -c * (a - torch.as_tensor(m)).pow(2).sum(-1)  # [1, n]
    v_hat = soft_value_importance(q, alpha, uniform_log_prob(dim)).item()
    exact = quadratic_soft_value(c, m, alpha)
    # Monte-Carlo standard error of alpha * log(mean w) by the delta method
    w = torch.exp(q / alpha + dim * math.log(2.0))
    se = alpha * (w.std() / w.mean()).item() / math.sqrt(n)
    assert abs(v_hat - exact) < 4 * se + 1e-9, (v_hat, exact, se)
    # and it is a real check: a wrong volume term (no D log 2) is far off
    wrong = soft_value_importance(q, alpha, 0.0).item()
    assert abs(wrong - exact) > 20 * se


def test_discrete_soft_value_equals_direct_sum_and_is_stable():
    q = torch.tensor([[1.0, 2.0, -0.5], [0.0, 0.0, 0.0]])
    alpha = 0.7
    direct = alpha * torch.log(torch.exp(q / alpha).sum(-1))
    assert torch.allclose(soft_value_discrete(q, alpha), direct, atol=1e-6)
    big = torch.tensor([[1000.0, 999.0]])
    v = soft_value_discrete(big, 0.01)
    assert torch.isfinite(v).all() and abs(v.item() - 1000.0) < 1e-3


def test_soft_bellman_target_masks_only_termination():
    r = torch.tensor([1.0, 1.0])
    v = torch.tensor([5.0, 5.0])
    y = soft_bellman_target(r, torch.tensor([1.0, 0.0]), v, 0.9)
    assert y.tolist() == [1.0, pytest.approx(5.5)]
