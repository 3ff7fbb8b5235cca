"""Divergences and composition bounds (composable_sql.maxent.divergence), checked exactly on tabular MDPs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from composable_sql.maxent.divergence import (
    composition_gap,
    lemma1_step,
    renyi_half_direct,
    renyi_half_discrete,
    renyi_half_importance,
    renyi_multi_discrete,
    tabular_bounds,
)
from composable_sql.maxent.soft_vi import energy_policy


def random_composition(seed: int, n_states: int, n_actions: int, n_parts: int, reward_scale: float):
    """P [S, A, S] and n_parts rewards [S, A]."""
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(n_states, rng.choice([0.2, 1.0])), size=(n_states, n_actions))
    return P, [reward_scale * rng.normal(size=(n_states, n_actions)) for _ in range(n_parts)]


def slack(b) -> float:
    """Numerical slack: the solvers are exact to about tol / (1 - gamma); allow 1e-6 relative."""
    return 1e-6 * (1.0 + float(np.abs(b.q_star).max()))


composition_args = st.tuples(
    st.integers(0, 2**31 - 1),  # seed
    st.integers(1, 7),  # S
    st.integers(2, 4),  # A
    st.integers(2, 3),  # n constituents
    st.sampled_from([0.1, 1.0, 5.0]),  # reward scale
)
alphas = st.sampled_from([0.0, 0.01, 0.2, 1.0, 4.0])
gammas = st.floats(0.0, 0.95)


def weights_for(kind: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1)
    if kind == "mean":
        return np.full(n, 1.0 / n)
    if kind == "simplex":
        return rng.dirichlet(np.ones(n))
    return rng.uniform(0.0, 1.5, size=n) + 1.0 / n  # any sum >= 1 (e.g. the plain sum)


# ----------------------------------------------------------------------------- discrete divergences


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.sampled_from([0.05, 1.0, 10.0]), st.sampled_from([1.0, 50.0]))
def test_renyi_half_identity_equals_direct_formula(seed: int, n_actions: int, alpha: float, scale: float) -> None:
    rng = np.random.default_rng(seed)
    q1, q2 = scale * rng.normal(size=(2, 5, n_actions)) + rng.normal(size=(2, 5, 1)) * 100.0  # offsets cancel
    d = renyi_half_discrete(q1, q2, alpha)
    direct = renyi_half_direct(energy_policy(q1, alpha), energy_policy(q2, alpha))
    # sqrt(p q) may underflow for huge Q / alpha; the identity stays finite. Past D = 700 the largest term's
    # p_i q_i = e^-D can hold a subnormal p_i (< e^-708), which keeps only a few digits: compare below that
    finite = np.isfinite(direct) & (direct < 700.0)
    np.testing.assert_allclose(d[finite], direct[finite], rtol=1e-6, atol=1e-9)
    assert np.all(d >= -1e-9)


def test_renyi_half_is_zero_for_equal_policies_and_matches_a_worked_example() -> None:
    q = np.array([[0.0, 1.0, 2.0]])
    assert renyi_half_discrete(q, q + 5.0, 0.5)[0] == pytest.approx(0.0, abs=1e-12)
    # p = (1, 0) vs q = (1/2, 1/2) in the limit: -2 log sqrt(1/2) = log 2.
    q1, q2 = np.array([[0.0, -1e3]]), np.array([[0.0, 0.0]])
    assert renyi_half_discrete(q1, q2, 1.0)[0] == pytest.approx(math.log(2), abs=1e-9)


def test_multi_divergence_reduces_to_renyi_half_for_two_policies() -> None:
    rng = np.random.default_rng(0)
    q1, q2 = rng.normal(size=(2, 4, 3))
    np.testing.assert_allclose(renyi_multi_discrete([q1, q2], 0.3), renyi_half_discrete(q1, q2, 0.3), rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(2, 3),
    st.sampled_from([0.0, 0.05, 1.0, 10.0]),
    st.sampled_from(["mean", "simplex", "heavy", "light"]),
)
def test_composition_gap_is_below_the_lemma1_step(seed: int, n: int, alpha: float, kind: str) -> None:
    # g = sum w V_i - V_Sigma = -alpha log sum_a prod pi_i^{w_i} <= alpha * D (generalised), for any weights.
    rng = np.random.default_rng(seed)
    qs = list(rng.normal(size=(n, 6, 4)) * rng.choice([0.1, 1.0, 10.0]))
    w = {
        "mean": np.full(n, 1 / n),
        "simplex": rng.dirichlet(np.ones(n)),
        "heavy": rng.uniform(0.5, 2.0, n),
        "light": rng.uniform(0.0, 0.4, n),
    }[kind]
    gap = composition_gap(qs, w, alpha)
    step = lemma1_step(qs, w, alpha)
    assert np.all(gap <= step + 1e-9 * (1 + np.abs(qs).max()))
    if alpha > 0:
        # -alpha log sum_a prod_i pi_i^{w_i}, in log space (pi_i underflows for small alpha), through torch
        log_pis = [torch.log_softmax(torch.from_numpy(q) / alpha, dim=-1) for q in qs]
        log_prod = sum(wi * lp for wi, lp in zip(w, log_pis, strict=True))
        direct = -alpha * torch.logsumexp(log_prod, dim=-1).numpy()
        np.testing.assert_allclose(gap, direct, rtol=1e-7, atol=1e-9 * (1 + np.abs(qs).max()))
    if w.sum() >= 1 or alpha == 0:
        assert np.all(gap >= -1e-9 * (1 + np.abs(qs).max()))
    if n == 2 and kind == "mean" and alpha > 0:  # the paper's case: g = (alpha / 2) D_1/2 exactly
        np.testing.assert_allclose(gap, 0.5 * alpha * renyi_half_discrete(qs[0], qs[1], alpha), rtol=1e-7, atol=1e-12)


# ----------------------------------------------------------------------------- independent oracles
# Written here from the definitions, with numpy only: no call into composable_sql.maxent.divergence or soft_vi.


def soft_values(q: np.ndarray, alpha: float) -> np.ndarray:
    """V(s) = alpha log sum_a exp(Q(s, a) / alpha), or max_a Q at alpha = 0; [S, A] -> [S]."""
    if alpha == 0:
        return q.max(axis=1)
    top = q.max(axis=1)
    return top + alpha * np.log(np.exp((q - top[:, None]) / alpha).sum(axis=1))


def soft_return_by_solve(P: np.ndarray, r: np.ndarray, pi: np.ndarray, gamma: float, alpha: float) -> np.ndarray:
    """Q^pi with the alpha-entropy bonus, by one dense solve: (I - gamma P_pi) V = r_pi, Q = r + gamma P V."""
    n = P.shape[0]
    plogp = np.where(pi > 0, pi * np.log(np.where(pi > 0, pi, 1.0)), 0.0)
    r_pi = (pi * r).sum(axis=1) - alpha * plogp.sum(axis=1)
    p_pi = (pi[:, :, None] * P).sum(axis=1)  # [S, S]
    v = np.linalg.solve(np.eye(n) - gamma * p_pi, r_pi)
    return r + gamma * P @ v


def lemma1_fixed_point_by_enumeration(P: np.ndarray, step: np.ndarray, gamma: float, best=np.max) -> np.ndarray:
    """C = gamma P (step + best_a C) (best = max: Lemma 1's C; min: the floor L) by linear solves alone.

    With m(s) = best_a C(s, a): for each deterministic policy a(s), m_a = (I - gamma P_a)^-1 gamma P_a step solves
    the linear equation; the optimum over policies is attained at every state at once, so m = best_a m_a
    elementwise, and C = gamma P (step + m). Every one of the A^S policies is solved (small MDPs only).
    """
    n, n_actions, _ = P.shape
    rows = np.arange(n)
    ms = []
    for acts in itertools.product(range(n_actions), repeat=n):
        p_a = P[rows, list(acts)]  # [S, S]
        ms.append(np.linalg.solve(np.eye(n) - gamma * p_a, gamma * p_a @ step))
    m = best(np.stack(ms), axis=0)
    return gamma * P @ (step + m)


def theorem1_fixed_point_by_solve(P: np.ndarray, c: np.ndarray, pi: np.ndarray, gamma: float) -> np.ndarray:
    """D = gamma P E_pi[C + D], linear: with u(s) = sum_a pi (C + D), (I - gamma P_pi) u = sum_a pi C; D = gamma P u."""
    n = P.shape[0]
    p_pi = (pi[:, :, None] * P).sum(axis=1)
    u = np.linalg.solve(np.eye(n) - gamma * p_pi, (pi * c).sum(axis=1))
    return gamma * P @ u


small_compositions = st.tuples(
    st.integers(0, 2**31 - 1),  # seed
    st.integers(1, 4),  # S: A^S deterministic policies are enumerated
    st.integers(2, 3),  # A
    st.integers(2, 3),  # n constituents
    st.sampled_from([0.1, 1.0, 5.0]),  # reward scale
)


@settings(max_examples=40, deadline=None)
@given(small_compositions, alphas, gammas, st.sampled_from(["mean", "simplex", "sum>=1"]))
def test_every_tabular_quantity_matches_an_independent_oracle(args, alpha: float, gamma: float, kind: str) -> None:
    """Q*_i and Q*_C solve their soft Bellman equations; g and the Lemma-1 step follow their formulas; the C and L
    fixed points equal the best linear solve over all deterministic policies; D and Q^{pi_Sigma} equal dense
    linear solves; pi_Sigma is the Boltzmann policy of Q_Sigma."""
    P, rewards = random_composition(*args)
    w = weights_for(kind, len(rewards), args[0])
    b = tabular_bounds(P, rewards, w, alpha, gamma)
    eps = slack(b)
    r_c = sum(wi * r for wi, r in zip(w, rewards, strict=True))
    for q, r in [*zip(b.q_constituents, rewards, strict=True), (b.q_star, r_c)]:
        np.testing.assert_allclose(q, r + gamma * P @ soft_values(q, alpha), atol=eps)  # the Bellman residual
    q_sigma = sum(wi * q for wi, q in zip(w, b.q_constituents, strict=True))
    np.testing.assert_allclose(b.q_sigma, q_sigma, atol=eps)
    values = [soft_values(q, alpha) for q in b.q_constituents]
    gap = sum(wi * v for wi, v in zip(w, values, strict=True)) - soft_values(q_sigma, alpha)
    np.testing.assert_allclose(b.gap_step, gap, atol=eps)
    n, total = len(w), float(np.sum(w))
    alpha_dn = sum(values) - n * soft_values(sum(b.q_constituents) / n, alpha)  # alpha * D_n, reward units
    step = max(total, 1.0) * alpha_dn + max(total - 1.0, 0.0) * alpha * math.log(P.shape[1])
    np.testing.assert_allclose(b.lemma1_step, step, atol=eps)
    np.testing.assert_allclose(b.c_lemma1, lemma1_fixed_point_by_enumeration(P, step, gamma), atol=eps)
    np.testing.assert_allclose(b.c_gap, lemma1_fixed_point_by_enumeration(P, gap, gamma), atol=eps)
    np.testing.assert_allclose(b.gap_floor, lemma1_fixed_point_by_enumeration(P, gap, gamma, np.min), atol=eps)
    if alpha > 0:  # at alpha = 0 the greedy policy splits ties within the solver's tolerance
        boltzmann = np.exp((q_sigma - soft_values(q_sigma, alpha)[:, None]) / alpha)
        np.testing.assert_allclose(b.pi_sigma, boltzmann / boltzmann.sum(axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(b.d_theorem1, theorem1_fixed_point_by_solve(P, b.c_lemma1, b.pi_sigma, gamma),
                               atol=eps)
    np.testing.assert_allclose(b.d_gap, theorem1_fixed_point_by_solve(P, b.c_gap, b.pi_sigma, gamma), atol=eps)
    np.testing.assert_allclose(b.q_pi_sigma, soft_return_by_solve(P, r_c, b.pi_sigma, gamma, alpha), atol=eps)


def test_the_oracles_on_a_two_state_chain_worked_by_hand() -> None:
    """s0 -a0-> s1, s0 -a1-> s0, s1 -> s1 (both actions); step = (0, 1), gamma = 1/2.
    m(s1) = gamma (1 + m(s1)) = 1, so C(s1, .) = 1; a0 at s0: gamma (step(s1) + m(s1)) = 1; a1 at s0:
    gamma (0 + m(s0)); m(s0) = max(1, m(s0) / 2) = 1, so C(s0) = (1, 1/2). The floor takes a1 at s0: L(s0, a1) = 0."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 1] = P[0, 1, 0] = P[1, 0, 1] = P[1, 1, 1] = 1.0
    step = np.array([0.0, 1.0])
    np.testing.assert_allclose(lemma1_fixed_point_by_enumeration(P, step, 0.5), [[1.0, 0.5], [1.0, 1.0]])
    np.testing.assert_allclose(lemma1_fixed_point_by_enumeration(P, step, 0.5, np.min), [[1.0, 0.0], [1.0, 1.0]])
    pi = np.array([[0.0, 1.0], [0.5, 0.5]])  # stays at s0 forever: D(s0, a1) = sum_t gamma^t * gamma * C(s0, a1)
    c = np.array([[1.0, 0.5], [1.0, 1.0]])
    np.testing.assert_allclose(theorem1_fixed_point_by_solve(P, c, pi, 0.5)[0, 1], 0.5 * 0.5 / (1 - 0.5))


# ----------------------------------------------------------------------------- Lemma 1, our gap bound, Theorem 1


@settings(max_examples=60, deadline=None)
@given(composition_args, alphas, gammas, st.sampled_from(["mean", "simplex", "sum>=1"]))
def test_composed_q_brackets_the_optimum_with_both_bounds(args, alpha: float, gamma: float, kind: str) -> None:
    # Q_Sigma >= Q*_C >= Q_Sigma - C, for the paper's C* (Lemma 1) and our gap C; ours is never looser.
    P, rewards = random_composition(*args)
    w = weights_for(kind, len(rewards), args[0])
    b = tabular_bounds(P, rewards, w, alpha, gamma)
    eps = slack(b)
    assert np.all(b.q_sigma >= b.q_star - eps)
    assert np.all(b.q_star >= b.q_sigma - b.c_gap - eps)
    assert np.all(b.q_star >= b.q_sigma - b.c_lemma1 - eps)
    assert np.all(b.c_gap <= b.c_lemma1 + eps)
    assert np.all(b.q_star <= b.q_sigma - b.gap_floor + eps)
    assert np.all(b.c_gap >= -eps) and np.all(b.gap_floor >= -eps)
    assert np.max(b.c_lemma1) <= b.c_lemma1_global + eps and np.max(b.c_gap) <= b.c_gap_global + eps


@settings(max_examples=60, deadline=None)
@given(composition_args, alphas, gammas, st.sampled_from(["mean", "simplex", "sum>=1"]))
def test_theorem1_bounds_the_soft_return_of_the_composed_policy(args, alpha: float, gamma: float, kind: str) -> None:
    # Q^{pi_Sigma}_C >= Q*_C - D* (exact policy evaluation), with D from either C; Q*_C is an upper bound.
    P, rewards = random_composition(*args)
    w = weights_for(kind, len(rewards), args[0])
    b = tabular_bounds(P, rewards, w, alpha, gamma)
    eps = slack(b)
    r_c = sum(wi * r for wi, r in zip(w, rewards, strict=True))
    q_pi = soft_return_by_solve(P, r_c, b.pi_sigma, gamma, alpha)  # independent of policy_evaluation
    np.testing.assert_allclose(b.q_pi_sigma, q_pi, atol=eps)
    assert np.all(b.suboptimality >= -eps)
    assert np.all(q_pi >= b.q_star - b.d_gap - eps)
    assert np.all(q_pi >= b.q_star - b.d_theorem1 - eps)
    assert np.all(b.d_gap <= b.d_theorem1 + eps)
    assert np.max(b.d_theorem1) <= b.d_theorem1_global + eps


@settings(max_examples=30, deadline=None)
@given(composition_args, st.sampled_from([0.01, 0.5, 3.0]), gammas)
def test_lemma1_is_exactly_twice_the_gap_bound_for_two_halves(args, alpha: float, gamma: float) -> None:
    P, rewards = random_composition(*args)
    rewards = rewards[:2]
    b = tabular_bounds(P, rewards, None, alpha, gamma)
    np.testing.assert_allclose(b.weights, [0.5, 0.5])
    np.testing.assert_allclose(b.lemma1_step, alpha * renyi_half_discrete(*b.q_constituents, alpha), rtol=1e-9)
    np.testing.assert_allclose(b.c_lemma1, 2.0 * b.c_gap, rtol=1e-6, atol=slack(b))


def test_gap_bound_is_exact_when_one_step_is_all_that_matters() -> None:
    # gamma = 0: Q*_C = r_C = Q_Sigma and C = 0. A single absorbing state with gamma > 0: g is constant,
    # so C = gamma g / (1 - gamma) and Q_Sigma - Q*_C equals it exactly (the bound is tight).
    P = np.ones((1, 3, 1))
    rewards = [np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])]
    b0 = tabular_bounds(P, rewards, None, 1.0, 0.0)
    np.testing.assert_allclose(b0.c_gap, 0.0, atol=1e-12)
    np.testing.assert_allclose(b0.q_sigma, b0.q_star, atol=1e-12)
    b = tabular_bounds(P, rewards, None, 1.0, 0.8)
    g = b.gap_step[0]
    assert g > 0.01
    np.testing.assert_allclose(b.c_gap, 0.8 * g / 0.2, rtol=1e-8)
    np.testing.assert_allclose(b.composition_error, b.c_gap, rtol=1e-8)


def test_upper_bound_needs_weights_summing_to_at_least_one() -> None:
    # Identical uniform constituents with w = (1/4, 1/4): g = -(alpha / 2) log |A| < 0 and Q_Sigma < Q*_C.
    P = np.ones((1, 4, 1))
    rewards = [np.zeros((1, 4)), np.zeros((1, 4))]
    b = tabular_bounds(P, rewards, [0.25, 0.25], 1.0, 0.5)
    np.testing.assert_allclose(b.gap_step, -0.5 * math.log(4))
    assert np.all(b.q_sigma < b.q_star - 0.1)
    assert np.all(b.q_star <= b.q_sigma - b.gap_floor + 1e-9)  # the general two-sided form still holds
    assert np.all(b.q_star >= b.q_sigma - b.c_gap - 1e-9)


def test_theorem1_does_not_cover_the_hard_return() -> None:
    # Equal constituents: C = D = 0 and pi_Sigma = pi*_C, but its entropy-free return is below Q*_C.
    P = np.ones((1, 2, 1))
    rewards = [np.zeros((1, 2)), np.zeros((1, 2))]
    b = tabular_bounds(P, rewards, None, 1.0, 0.5)
    np.testing.assert_allclose(b.d_theorem1, 0.0, atol=1e-12)
    np.testing.assert_allclose(b.q_pi_sigma, b.q_star, atol=1e-9)
    hard = soft_return_by_solve(P, np.zeros((1, 2)), b.pi_sigma, 0.5, alpha=0.0)
    assert np.all(hard < b.q_star - b.d_theorem1 - 0.5)


@settings(max_examples=20, deadline=None)
@given(composition_args, gammas)
def test_hard_limit_bounds_hold_at_alpha_zero(args, gamma: float) -> None:
    # alpha = 0: hard maxima everywhere; the reward-unit terms stay finite and the bounds still hold.
    P, rewards = random_composition(*args)
    b = tabular_bounds(P, rewards, None, 0.0, gamma)
    eps = slack(b)
    assert np.all(np.isfinite(b.c_lemma1)) and np.all(np.isfinite(b.d_theorem1))
    assert np.all(b.q_sigma >= b.q_star - eps) and np.all(b.q_star >= b.q_sigma - b.c_gap - eps)
    assert np.all(b.q_pi_sigma >= b.q_star - b.d_gap - eps)
    near = tabular_bounds(P, rewards, None, 1e-4, gamma)
    np.testing.assert_allclose(near.q_star, b.q_star, atol=1e-3 * (1 + np.abs(b.q_star).max()))


@pytest.mark.parametrize(
    ("weights", "rewards_shape", "message"),
    [
        ([0.5], (3, 2), "2 constituent"),
        ([0.5, -0.5], (3, 2), "non-negative"),
        ([0.5, 0.5], (3, 3), "R must have shape"),
    ],
)
def test_tabular_bounds_rejects_bad_compositions(weights, rewards_shape, message: str) -> None:
    P, rewards = random_composition(0, 3, 2, 2, 1.0)
    rewards[1] = np.zeros(rewards_shape)
    with pytest.raises(ValueError, match=message):
        tabular_bounds(P, rewards, weights, 1.0, 0.9)


# ----------------------------------------------------------------------------- continuous (importance sampling)


def quadratic_q(mean: torch.Tensor, std: torch.Tensor, alpha: float, offset: float):
    """Q(s, a) = offset - alpha * sum_d (a_d - mean[s, d])^2 / (2 std_d^2): the EBM is N(mean[s], std^2) on the box."""

    def q(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        m = mean[obs[:, 0].long()][:, None, :]  # [B, 1, A]
        return offset - alpha * (((actions - m) / std) ** 2 / 2).sum(-1)

    return q


def gaussian_renyi_half(mu1, s1, mu2, s2) -> torch.Tensor:
    """Closed form D_1/2(N(mu1, s1^2) || N(mu2, s2^2)), diagonal, summed over dims: [B] nats."""
    var = s1**2 + s2**2
    return ((mu1 - mu2) ** 2 / (2 * var) - torch.log(2 * s1 * s2 / var)).sum(-1)


def test_importance_sampled_renyi_half_matches_gaussian_closed_form() -> None:
    # Narrow Gaussians well inside [-1, 1]^2 (>= 5 std from the edge: truncation < 1e-6 nats).
    alpha, reps, m = 0.5, 16, 16384
    mu1 = torch.tensor([[0.1, -0.2], [0.0, 0.0], [-0.25, 0.2], [0.2, 0.1]])
    mu2 = torch.tensor([[-0.1, 0.1], [0.0, 0.0], [0.25, -0.2], [0.2, 0.1]])
    s1, s2 = torch.tensor([0.15, 0.12]), torch.tensor([0.12, 0.15])
    obs = torch.arange(4).repeat_interleave(reps)[:, None].float()  # each state `reps` times, independent samples
    gen = torch.Generator().manual_seed(0)
    d_hat = renyi_half_importance(
        quadratic_q(mu1, s1, alpha, 3.0), quadratic_q(mu2, s2, alpha, -1.0), obs, alpha, 2, gen, n_samples=m
    ).view(4, reps)
    d_true = gaussian_renyi_half(mu1, s1, mu2, s2)
    assert d_true.min() > 0.04 and d_true.max() > 5.0
    std_err = d_hat.std(1) / math.sqrt(reps)
    assert torch.all((d_hat.mean(1) - d_true).abs() <= 4 * std_err + 1e-3), (d_hat.mean(1), d_true, std_err)
    assert torch.all(std_err < 0.05 * d_true + 1e-3)  # and MC error is small enough for the check to bite


def test_importance_sampled_renyi_half_matches_one_dimensional_quadrature() -> None:
    # Non-Gaussian, multimodal EBMs on [-1, 1]; reference: -2 log integral sqrt(p q) on a fine grid.
    alpha, reps, m = 0.3, 16, 8192
    shifts = torch.tensor([0.0, 0.7, 1.9])

    def q1(obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.sin(4.0 * a[..., 0] + shifts[obs[:, 0].long()][:, None])

    def q2(obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return -2.0 * (a[..., 0] - 0.3) ** 2 + 0.5 * torch.cos(7.0 * a[..., 0])

    grid = np.linspace(-1.0, 1.0, 200_001)

    def trapezoid(y: np.ndarray) -> float:
        return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(grid)))

    ref = []
    for s in range(3):
        obs1 = torch.full((1, 1), float(s))
        a = torch.from_numpy(grid)[None, :, None]
        lp1 = q1(obs1, a)[0].numpy() / alpha
        lp2 = q2(obs1, a)[0].numpy() / alpha
        p1, p2 = np.exp(lp1 - lp1.max()), np.exp(lp2 - lp2.max())
        p1, p2 = p1 / trapezoid(p1), p2 / trapezoid(p2)
        ref.append(-2.0 * math.log(trapezoid(np.sqrt(p1 * p2))))
    ref = torch.tensor(ref)
    obs = torch.arange(3).repeat_interleave(reps)[:, None].float()
    d_hat = renyi_half_importance(q1, q2, obs, alpha, 1, torch.Generator().manual_seed(1), n_samples=m).view(3, reps)
    std_err = d_hat.double().std(1) / math.sqrt(reps)
    assert ref.min() > 0.1
    assert torch.all((d_hat.double().mean(1) - ref).abs() <= 4 * std_err + 1e-3), (d_hat.mean(1), ref, std_err)


def test_importance_sampled_renyi_half_rejects_zero_alpha() -> None:
    q = quadratic_q(torch.zeros(1, 1), torch.ones(1), 1.0, 0.0)
    with pytest.raises(ValueError, match="alpha"):
        renyi_half_importance(q, q, torch.zeros(1, 1), 0.0, 1, torch.Generator())


def test_importance_sampled_renyi_half_checks_q_output_shape() -> None:
    def bad_q(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return actions.sum(-1).flatten()

    with pytest.raises(ValueError, match=r"q1 and q2 must return \[B, M\] = \(2, 8\); got \(16,\)"):
        renyi_half_importance(bad_q, bad_q, torch.zeros(2, 1), 1.0, 1, torch.Generator(), n_samples=8)

