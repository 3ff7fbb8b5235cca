"""Divergence correction (composable_sql.composition.correction): the recursion checked exactly on tabular MDPs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from composable_sql.composition.correction import CorrectionNetwork, correction_targets, fit_correction
from composable_sql.errors import CsqlError
from composable_sql.maxent.soft_vi import soft_value_iteration


def tabular_correction(P: np.ndarray, qs: list[np.ndarray], w: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """Iterate C <- E_{s'}[correction_targets(...)] with every action as a 'sample' (exact sums)."""
    n_states, n_actions = qs[0].shape
    parts = torch.tensor(np.stack(qs), dtype=torch.float64)  # [n, S, A]
    weights = torch.tensor(w, dtype=torch.float64)
    c = np.zeros((n_states, n_actions))
    for _ in range(3000):
        never = torch.zeros(n_states, dtype=torch.float64)
        y = correction_targets(parts, weights, torch.tensor(c), alpha, gamma, never)
        c_next = P @ y.numpy()  # [S, A]: E_{s' ~ P(.|s, a)} y(s')
        if np.abs(c_next - c).max() < 1e-12:
            break
        c = c_next
    return c_next


@pytest.mark.parametrize("seed, n_parts", [(0, 2), (1, 2), (2, 3)])
def test_q_sigma_minus_correction_is_the_optimal_combined_q(seed: int, n_parts: int) -> None:
    """Q_Sigma - C equals Q*_C from soft value iteration on r_C = sum_i w_i r_i (no rewards used for C)."""
    rng = np.random.default_rng(seed)
    n_states, n_actions, alpha, gamma = 6, 4, 0.7, 0.9
    P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    rewards = [rng.normal(size=(n_states, n_actions)) for _ in range(n_parts)]
    w = rng.dirichlet(np.ones(n_parts))
    qs = [soft_value_iteration(P, r, alpha, gamma).q for r in rewards]
    q_star = soft_value_iteration(P, sum(wi * r for wi, r in zip(w, rewards, strict=True)), alpha, gamma).q
    c = tabular_correction(P, qs, w, alpha, gamma)
    q_sigma = sum(wi * q for wi, q in zip(w, qs, strict=True))
    np.testing.assert_allclose(q_sigma - c, q_star, atol=1e-8)
    assert c.min() >= -1e-10  # C >= 0: sum_i w_i V_i >= V_Sigma (Hoelder)
    assert c.max() > 1e-3  # the constituents differ, so the correction is not trivially zero


def test_targets_vanish_for_identical_constituents_and_at_termination() -> None:
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(1, 5, 16, generator=gen)
    parts, w = torch.cat([q, q]), torch.tensor([0.3, 0.7])
    y = correction_targets(parts, w, torch.zeros(5, 16), 0.5, 0.99, torch.zeros(5))
    torch.testing.assert_close(y, torch.zeros(5), atol=1e-6, rtol=0)
    other = torch.cat([q, torch.randn(1, 5, 16, generator=gen)])
    y_term = correction_targets(other, w, torch.zeros(5, 16), 0.5, 0.99, torch.ones(5))
    assert torch.equal(y_term, torch.zeros(5))


class _FakeComposed:
    """The attributes fit_correction reads; Q_i(s, a) = k_i * a_0 (linear in the action)."""

    def __init__(self, slopes: list[float], weights: list[float]):
        self.slopes, self.weights = slopes, weights
        self.device, self.alpha, self.gamma, self.obs_dim, self.act_dim = torch.device("cpu"), 0.5, 0.9, 2, 1

    def q_parts(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.stack([k * act[..., 0] for k in self.slopes])


def _transitions(n: int = 256) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 2)).astype(np.float32)
    return {"obs": obs, "act": rng.uniform(-1, 1, (n, 1)).astype(np.float32),
            "next_obs": rng.normal(size=(n, 2)).astype(np.float32), "terminated": np.zeros(n, np.float32)}


def _v_linear(k: float, alpha: float = 0.5) -> float:
    """alpha log mean_{a ~ U(-1, 1)} exp(k a / alpha): the soft value of Q = k a (up to log-density)."""
    return 0.0 if k == 0 else alpha * math.log(math.sinh(k / alpha) / (k / alpha))


@pytest.mark.parametrize("slopes", [(4.0, -4.0), (1.0, 3.0)])
def test_fit_correction_reaches_the_closed_form_of_a_state_independent_case(slopes) -> None:
    """Q_i = k_i a at every state: C is the constant gamma / (1 - gamma) (sum_i w_i V_i - V_Sigma)."""
    trans = _transitions()
    obs, act = torch.as_tensor(trans["obs"]), torch.as_tensor(trans["act"])
    net, diag = fit_correction(_FakeComposed(list(slopes), [0.5, 0.5]), trans, samples=64, iterations=40,
                               steps_per_iteration=30, seed=0)
    with torch.no_grad():
        c = net(obs, act)
    gap = 0.5 * (_v_linear(slopes[0]) + _v_linear(slopes[1])) - _v_linear(0.5 * (slopes[0] + slopes[1]))
    exact = 0.9 / 0.1 * gap
    assert float(c.mean()) == pytest.approx(exact, rel=0.08)
    assert float(c.std()) < 0.05 * exact  # constant in (s, a), as the closed form
    assert diag["transitions"] == 256 and isinstance(net, CorrectionNetwork)


def test_fit_correction_refuses_weights_not_summing_to_one() -> None:
    with pytest.raises(CsqlError, match="summing to 1"):
        fit_correction(_FakeComposed([1.0, 1.0], [1.0, 1.0]), _transitions(16), iterations=1)
    with pytest.raises(CsqlError, match="steps_per_iteration >= 1"):
        fit_correction(_FakeComposed([1.0, 2.0], [0.5, 0.5]), _transitions(16), steps_per_iteration=0)


def _energy(seed: int):
    from composable_sql.models.energy_policy import EnergyPolicy

    torch.manual_seed(seed)
    return EnergyPolicy(2, 1, (16,), 0.5, 0.9)


def test_a_corrected_composition_acts_on_q_sigma_minus_c_and_survives_save_and_load(tmp_path) -> None:
    from composable_sql.composition.qsum import add_correction, clone_policy, compose
    from composable_sql.storage.policy_folder import load_policy, save_policy

    comp = compose([_energy(1), _energy(2)], seed=0)
    obs, act = torch.randn(5, 2), torch.rand(5, 7, 1) * 2 - 1
    plain = comp.q_value(obs, act).detach()
    diag = add_correction(comp, _transitions(64), seed=0, hidden=(8,), samples=8, iterations=2,
                          steps_per_iteration=3)
    assert diag["transitions"] == 64 and comp.correction_hidden == [8]
    c = comp.correction(obs, act).detach()
    assert float(c.abs().max()) > 0
    torch.testing.assert_close(comp.q_value(obs, act).detach(), plain - c)
    # a clone (what bench/compose_arm acts with) keeps the correction
    torch.testing.assert_close(clone_policy(comp).q_value(obs, act).detach(), plain - c)
    loaded, _ = load_policy(save_policy(tmp_path / "c", comp, {"kind": "composed"}))
    torch.testing.assert_close(loaded.q_value(obs, act).detach(), plain - c)
    # composing a corrected composition again uses its Q_i, not its correction
    again = compose([comp, _energy(3)], seed=0)
    assert again.correction is None and again.correction_hidden == []


def test_add_correction_refuses_a_sum_and_empty_transitions() -> None:
    from composable_sql.composition.qsum import add_correction, compose

    with pytest.raises(CsqlError, match="summing to 1"):
        add_correction(compose([_energy(1), _energy(2)], [1.0, 1.0], seed=0), _transitions(8))
    with pytest.raises(CsqlError, match="no stored transitions"):
        add_correction(compose([_energy(1), _energy(2)], seed=0), {"obs": np.zeros((0, 2))})


def test_finetune_refuses_a_corrected_composition_as_init() -> None:
    from composable_sql.composition.qsum import add_correction, compose
    from composable_sql.training.finetune import as_energy_policy

    comp = compose([_energy(1), _energy(2)], seed=0)
    add_correction(comp, _transitions(32), seed=0, hidden=(8,), samples=4, iterations=1, steps_per_iteration=1)
    with pytest.raises(CsqlError, match="divergence correction"):
        as_energy_policy(comp, {"action": "continuous"}, "lu-dc@1")
