"""Exact tabular soft value iteration and (soft) policy evaluation (composable_sql.maxent.soft_vi)."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from composable_sql.maxent import soft_vi
from composable_sql.maxent.soft_vi import (
    ConvergenceWarning,
    SoftSolution,
    policy_evaluation,
    soft_value,
    soft_value_iteration,
)


def random_mdp(seed: int, n_states: int, n_actions: int, reward_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """P [S, A, S] (sparse-ish Dirichlet rows) and R [S, A] ~ N(0, reward_scale^2)."""
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    return P, reward_scale * rng.normal(size=(n_states, n_actions))


def reference_backup(P: np.ndarray, R: np.ndarray, q: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """Soft Bellman backup through torch.logsumexp: an implementation independent of soft_vi."""
    v = alpha * torch.logsumexp(torch.from_numpy(q) / alpha, dim=1).numpy() if alpha > 0 else q.max(axis=1)
    return R + gamma * np.einsum("sat,t->sa", P, v)


mdp_args = st.tuples(
    st.integers(0, 2**31 - 1),  # seed
    st.integers(1, 8),  # S
    st.integers(1, 5),  # A
    st.sampled_from([0.01, 1.0, 20.0]),  # reward scale
)


# ----------------------------------------------------------------------------- hand-computed answers


def test_single_state_bandit_matches_closed_form() -> None:
    # One state, self-loop: Q(a) = r_a + gamma V with V = alpha logsumexp(Q / alpha),
    # so V = alpha logsumexp(r / alpha) / (1 - gamma).
    r = np.array([[1.0, 0.0, -2.0]])
    P = np.ones((1, 3, 1))
    alpha, gamma = 0.7, 0.8
    v = alpha * math.log(sum(math.exp(x / alpha) for x in r[0])) / (1 - gamma)
    sol = soft_value_iteration(P, r, alpha, gamma)
    assert sol.v[0] == pytest.approx(v, abs=1e-8)
    np.testing.assert_allclose(sol.q[0], r[0] + gamma * v, atol=1e-8)
    np.testing.assert_allclose(sol.pi[0], np.exp(r[0] / alpha) / np.exp(r[0] / alpha).sum(), atol=1e-12)


def test_two_state_mdp_matches_hand_computed_answer() -> None:
    # State 1 absorbing, reward 0 for both actions: V1 = alpha log 2 / (1 - gamma).
    # State 0: action 0 -> state 1 with reward 1; action 1 -> stay, reward 0.
    # alpha = 1, gamma = 1/2: Q00 = 1 + V1/2 = 1 + log 2, Q01 = V0 / 2, and e^{V0} = e^{Q00} + e^{V0/2}:
    # with y = e^{V0/2}, y^2 - y - 2e = 0, so V0 = 2 log((1 + sqrt(1 + 8e)) / 2).
    P = np.zeros((2, 2, 2))
    P[0, 0, 1] = P[0, 1, 0] = P[1, :, 1] = 1.0
    R = np.array([[1.0, 0.0], [0.0, 0.0]])
    sol = soft_value_iteration(P, R, alpha=1.0, gamma=0.5)
    v1 = 2 * math.log(2)
    v0 = 2 * math.log((1 + math.sqrt(1 + 8 * math.e)) / 2)
    np.testing.assert_allclose(sol.v, [v0, v1], atol=1e-9)
    np.testing.assert_allclose(sol.q, [[1 + math.log(2), v0 / 2], [v1 / 2, v1 / 2]], atol=1e-9)
    np.testing.assert_allclose(sol.pi[1], [0.5, 0.5], atol=1e-12)
    assert isinstance(sol, SoftSolution) and sol.residual <= 1e-10


def test_hard_limit_matches_brute_force_over_deterministic_policies() -> None:
    # alpha = 0 must be the hard Bellman optimum: the elementwise max of Q^pi over all A^S policies.
    P, R = random_mdp(3, n_states=4, n_actions=3)
    gamma = 0.9
    best = np.full(R.shape, -np.inf)
    for actions in itertools.product(range(3), repeat=4):
        pi = np.eye(3)[list(actions)]
        best = np.maximum(best, policy_evaluation(P, R, pi, gamma))
    sol = soft_value_iteration(P, R, alpha=0.0, gamma=gamma)
    np.testing.assert_allclose(sol.q, best, atol=1e-8)
    np.testing.assert_allclose(sol.v, best.max(axis=1), atol=1e-8)
    assert np.all(np.isin(sol.pi, [0.0, 1.0]))  # a random MDP has no ties


def test_hard_limit_splits_ties_evenly() -> None:
    P = np.ones((1, 4, 1))
    R = np.array([[1.0, 1.0, 1.0 - 1e-5, 0.0]])  # a near-tie far above solver precision is not a tie
    sol = soft_value_iteration(P, R, alpha=0.0, gamma=0.5)
    np.testing.assert_allclose(sol.pi, [[0.5, 0.5, 0.0, 0.0]])


def test_soft_q_approaches_hard_optimum_from_above_as_alpha_shrinks() -> None:
    # 0 <= Q*_alpha - Q*_0 <= gamma alpha log A / (1 - gamma): the entropy bonus is at most alpha log A a step.
    P, R = random_mdp(7, n_states=6, n_actions=4)
    gamma = 0.9
    hard = soft_value_iteration(P, R, 0.0, gamma).q
    errors = []
    for alpha in [1.0, 0.1, 1e-2, 1e-3, 1e-5]:
        diff = soft_value_iteration(P, R, alpha, gamma).q - hard
        assert diff.min() >= -1e-8
        assert diff.max() <= gamma * alpha * math.log(4) / (1 - gamma) + 1e-8
        errors.append(diff.max())
    assert all(b <= a + 1e-8 for a, b in itertools.pairwise(errors))
    assert errors[0] > errors[1] > errors[2]  # strictly, while the entropy bonus is above solver precision
    assert errors[-1] < 1e-7


def test_tiny_alpha_with_large_rewards_is_finite() -> None:
    # exp(1000 / 1e-4) would overflow if Q were exponentiated directly.
    P, R = random_mdp(11, n_states=5, n_actions=3, reward_scale=1000.0)
    sol = soft_value_iteration(P, R, 1e-4, 0.9)
    hard = soft_value_iteration(P, R, 0.0, 0.9)
    assert np.all(np.isfinite(sol.q)) and np.all(np.isfinite(sol.pi))
    np.testing.assert_allclose(sol.q, hard.q, atol=1e-2)
    np.testing.assert_allclose(sol.pi.sum(axis=1), 1.0)


def test_soft_value_is_a_stable_logsumexp() -> None:
    q = np.array([[1000.0, 999.0], [-1000.0, -1e6]])
    np.testing.assert_allclose(soft_value(q, 2.0), 2.0 * torch.logsumexp(torch.tensor(q) / 2.0, 1).numpy())
    np.testing.assert_allclose(soft_value(q, 0.0), [1000.0, -1000.0])


# ----------------------------------------------------------------------------- random MDPs


@settings(max_examples=60, deadline=None)
@given(mdp_args, st.sampled_from([0.0, 1e-3, 0.1, 1.0, 10.0]), st.floats(0.0, 0.97))
def test_soft_bellman_residual_is_below_tolerance_on_random_mdps(args, alpha: float, gamma: float) -> None:
    P, R = random_mdp(*args)
    tol = 1e-9
    sol = soft_value_iteration(P, R, alpha, gamma, tol=tol)
    residual = np.abs(reference_backup(P, R, sol.q, alpha, gamma) - sol.q).max()
    assert residual <= tol * (1 + 1e-6) + 1e-12 * np.abs(sol.q).max()
    assert sol.residual == pytest.approx(residual, rel=1e-6, abs=1e-12)
    backup = soft_vi.soft_bellman_backup(P, R, sol.q, alpha, gamma)
    scale = 1 + np.abs(sol.q).max()
    np.testing.assert_allclose(backup, reference_backup(P, R, sol.q, alpha, gamma), atol=1e-12 * scale)
    np.testing.assert_allclose(sol.pi.sum(axis=1), 1.0, atol=1e-12)
    if alpha > 0:  # pi = exp((Q - V) / alpha), with V the soft value of Q
        np.testing.assert_allclose(sol.v, alpha * torch.logsumexp(torch.from_numpy(sol.q) / alpha, 1).numpy())
        np.testing.assert_allclose(sol.pi, np.exp((sol.q - sol.v[:, None]) / alpha), rtol=1e-6, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(mdp_args, st.sampled_from([0.0, 0.05, 1.0, 5.0]), st.floats(0.0, 0.95))
def test_soft_evaluation_of_the_optimal_policy_returns_q_star(args, alpha: float, gamma: float) -> None:
    # Q^{pi*} = Q* for the max-entropy objective (alpha > 0) and the ordinary one (alpha = 0).
    P, R = random_mdp(*args)
    sol = soft_value_iteration(P, R, alpha, gamma)
    q_pi = policy_evaluation(P, R, sol.pi, gamma, alpha=alpha)
    np.testing.assert_allclose(q_pi, sol.q, atol=1e-7 * (1 + np.abs(sol.q).max()))


@settings(max_examples=30, deadline=None)
@given(mdp_args, st.floats(0.0, 0.95), st.floats(0.0, 3.0))
def test_policy_evaluation_satisfies_its_bellman_equation(args, gamma: float, alpha: float) -> None:
    P, R = random_mdp(*args)
    rng = np.random.default_rng(args[0])
    pi = rng.dirichlet(np.ones(R.shape[1]), size=R.shape[0])
    q = policy_evaluation(P, R, pi, gamma, alpha=alpha)
    v = np.sum(pi * (q - alpha * np.log(pi)), axis=1)
    np.testing.assert_allclose(q, R + gamma * np.einsum("sat,t->sa", P, v), atol=1e-9 * (1 + np.abs(q).max()))
    # any policy is beaten by the optimum of the same objective
    assert np.all(q <= soft_value_iteration(P, R, alpha, gamma).q + 1e-7 * (1 + np.abs(q).max()))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(12, 40), st.sampled_from([0.0, 0.1, 1.0]))
def test_sparse_transitions_give_the_same_solution(seed: int, n_states: int, alpha: float) -> None:
    # A grid-world-like P (2 successors per (s, a)) takes the sparse path; check it against the dense product.
    rng = np.random.default_rng(seed)
    P = np.zeros((n_states, 3, n_states))
    for k, p in enumerate([0.7, 0.3]):
        nxt = (np.arange(n_states)[:, None] + rng.integers(-2, 3, size=(n_states, 3)) + k) % n_states
        np.add.at(P, (np.arange(n_states)[:, None], np.arange(3)[None, :], nxt), p)
    v = rng.normal(size=n_states)
    np.testing.assert_allclose(soft_vi.expectation_operator(P)(v), P @ v, atol=1e-12)
    np.testing.assert_allclose(soft_vi.expectation_operator(P, max_density=0.0)(v), P @ v, atol=1e-12)
    R = rng.normal(size=(n_states, 3))
    sol = soft_value_iteration(P, R, alpha, 0.9)
    assert np.abs(reference_backup(P, R, sol.q, alpha, 0.9) - sol.q).max() <= 1e-10 + 1e-12 * np.abs(sol.q).max()


def test_iterative_policy_evaluation_matches_direct_solve(monkeypatch: pytest.MonkeyPatch) -> None:
    P, R = random_mdp(5, n_states=7, n_actions=3)
    pi = np.random.default_rng(5).dirichlet(np.ones(3), size=7)
    direct = policy_evaluation(P, R, pi, 0.9, alpha=0.5)
    monkeypatch.setattr(soft_vi, "_DIRECT_SOLVE_MAX_STATES", 0)
    iterative = policy_evaluation(P, R, pi, 0.9, alpha=0.5, tol=1e-12)
    np.testing.assert_allclose(iterative, direct, atol=1e-10)


def test_evaluation_counts_entropy_only_when_alpha_positive() -> None:
    # One state, uniform policy over 2 equal-reward actions: the soft return adds gamma alpha log 2 / (1 - gamma).
    P, R, pi = np.ones((1, 2, 1)), np.zeros((1, 2)), np.full((1, 2), 0.5)
    np.testing.assert_allclose(policy_evaluation(P, R, pi, 0.5, alpha=0.0), 0.0)
    np.testing.assert_allclose(policy_evaluation(P, R, pi, 0.5, alpha=2.0), 0.5 * 2.0 * math.log(2) / 0.5)


# ----------------------------------------------------------------------------- errors


def test_max_iter_without_convergence_warns_and_reports_residual() -> None:
    P, R = random_mdp(2, n_states=4, n_actions=2)
    with pytest.warns(ConvergenceWarning, match="max_iter=3"):
        sol = soft_value_iteration(P, R, 1.0, 0.99, max_iter=3)
    assert sol.iterations == 3
    assert sol.residual == pytest.approx(np.abs(reference_backup(P, R, sol.q, 1.0, 0.99) - sol.q).max())
    assert sol.residual > 1e-3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        soft_value_iteration(P, R, 1.0, 0.99)  # converges: no warning


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda P, R, a, g: (P[:, :, :-1], R, a, g), "shape"),
        (lambda P, R, a, g: (P, R[:, :-1], a, g), "R must have shape"),
        (lambda P, R, a, g: (P * 1.01, R, a, g), "sum to 1"),
        (lambda P, R, a, g: (P - P.max(), R, a, g), "non-negative"),
        (lambda P, R, a, g: (P, R * np.nan, a, g), "finite"),
        (lambda P, R, a, g: (P, R, -0.1, g), "alpha"),
        (lambda P, R, a, g: (P, R, a, 1.0), "gamma"),
        (lambda P, R, a, g: (P, R, a, -0.1), "gamma"),
    ],
)
def test_invalid_inputs_raise_value_error_with_message(change, message: str) -> None:
    P, R = random_mdp(0, n_states=3, n_actions=2)
    with pytest.raises(ValueError, match=message) as info:
        soft_value_iteration(*change(P, R, 1.0, 0.9))
    assert "\n" not in str(info.value)


def test_policy_evaluation_rejects_a_non_distribution() -> None:
    P, R = random_mdp(0, n_states=3, n_actions=2)
    with pytest.raises(ValueError, match="pi"):
        policy_evaluation(P, R, np.ones((3, 2)), 0.9)
