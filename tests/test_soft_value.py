import math

import numpy as np
import pytest
import torch

from composable_sql.soft_value import (
    sample_uniform_actions,
    sampler_proposal,
    soft_bellman_target,
    soft_value_discrete,
    soft_value_importance,
    tanh_gaussian_log_prob,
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


def test_sampler_proposal_soft_value_matches_closed_form_and_density_normalises():
    alpha, c, dim = 0.2, 2.0, 2
    m = np.array([0.3, -0.2])
    gen = torch.Generator().manual_seed(1)
    particles = torch.tanh(torch.as_tensor(np.arctanh(m)) + 0.3 * torch.randn(1, 64, dim, generator=gen))
    acts, log_q = sampler_proposal(particles.float(), 100_000, gen)
    q = -c * (acts.double() - torch.as_tensor(m)).pow(2).sum(-1)
    v_hat = soft_value_importance(q, alpha, log_q.double()).item()
    exact = quadratic_soft_value(c, m, alpha)
    assert abs(v_hat - exact) < 0.01 * alpha * 5, (v_hat, exact)


def test_at_a_fine_tuning_alpha_the_uniform_estimate_with_16_actions_is_far_low_and_the_sampler_one_is_not():
    """What ``--set value_proposal=sampler`` is for when fine-tuning: at alpha = 0.001 (the anneal's end) the
    16-action estimate alpha log mean(exp(Q / alpha) / q) is ~ the best of 16 uniform actions, far below V; a proposal
    fitted to a sampler that has found the mode is not. Q = -c ||a - m||^2 on [-1, 1]^4, 256 states."""
    alpha, c, dim, states = 1e-3, 50.0, 4, 256
    m = np.array([0.3, -0.2, 0.1, 0.0])
    exact = quadratic_soft_value(c, m, alpha)  # -0.019
    gen = torch.Generator().manual_seed(0)

    def q_of(a: torch.Tensor) -> torch.Tensor:
        return -c * (a.double() - torch.as_tensor(m)).pow(2).sum(-1)

    uniform = sample_uniform_actions(states, 16, dim, gen, torch.device("cpu"))
    v_uniform = soft_value_importance(q_of(uniform), alpha, uniform_log_prob(dim))
    particles = (torch.as_tensor(m).float() + 0.02 * torch.randn(states, 32, dim, generator=gen)).clamp(-0.99, 0.99)
    acts, log_q = sampler_proposal(particles, 16, gen)
    v_sampler = soft_value_importance(q_of(acts), alpha, log_q.double())
    assert v_uniform.mean() < exact - 10 and (v_uniform < exact - 0.1).all()  # every state's V under by > 0.1
    assert abs(v_sampler.mean().item() - exact) < 0.15 and (v_sampler > exact - 0.5).all()


def test_tanh_gaussian_density_integrates_to_one_in_1d():
    a = torch.linspace(-0.999999, 0.999999, 400_001).reshape(1, -1, 1).double()
    logp = tanh_gaussian_log_prob(a, torch.tensor([[[0.4]]]).double(), torch.tensor([[[-0.5]]]).double())
    integral = torch.trapezoid(logp.exp()[0], a[0, :, 0]).item()
    assert abs(integral - 1.0) < 1e-3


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
