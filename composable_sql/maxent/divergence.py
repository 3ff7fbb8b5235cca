"""Divergences between energy-based policies and bounds on composed policies (docs/design.md).

Composition (Haarnoja et al. 2018, "Composable Deep RL for Robotic Manipulation"):
constituents with optimal soft Q*_i for rewards r_i, weights w_i >= 0,
  r_C = sum_i w_i r_i,   Q_Sigma = sum_i w_i Q*_i,   pi_Sigma ∝ exp(Q_Sigma / alpha).
Q*_C is the optimal soft Q of r_C at the same alpha and gamma. Units: every C, D
and gap below is in **reward units**; divergences named ``renyi_*`` are in **nats**.

**Identity** (docs/bounds.md). For EBMs pi_i = exp((Q_i - V_i)/alpha), V_i = alpha log sum_a exp(Q_i/alpha),
  sqrt(pi_1 pi_2) = exp(((Q_1 + Q_2)/2 - (V_1 + V_2)/2) / alpha), so
  sum_a sqrt(pi_1 pi_2) = exp((V_half - (V_1 + V_2)/2) / alpha),  V_half = soft value of (Q_1 + Q_2)/2,
  D_1/2(pi_1 || pi_2) = -2 log sum_a sqrt(pi_1 pi_2) = (V_1 + V_2 - 2 V_half) / alpha      [nats].
The same holds with integrals for continuous actions.

**How alpha enters Lemma 1.** The paper states Lemma 1 at alpha = 1. The soft
Bellman equation at temperature alpha for reward r is the alpha = 1 equation for
r / alpha with Q / alpha (and the policies, hence D_1/2, are unchanged). So
C / alpha solves the alpha = 1 recursion, and in reward units
  C_lemma1(s, a) = gamma E_{s'}[ alpha * D_1/2(pi_1 || pi_2)(s') + max_a' C_lemma1(s', a') ].
Since alpha * D_1/2 = V_1 + V_2 - 2 V_half, this stays finite as alpha -> 0
(hard maxima), and we compute it that way.

**Our per-step gap** (any n, any weights w_i >= 0):
  g(s) = sum_i w_i V_i(s) - V_Sigma(s),   V_Sigma = alpha logsumexp_a(Q_Sigma / alpha)
       = -alpha log sum_a prod_i pi_i(a|s)^{w_i}.
Since Q*_i = r_i + gamma P V_i:  Q_Sigma = r_C + gamma P (V_Sigma + g) = T_C Q_Sigma + gamma P g,
with T_C the soft Bellman operator of r_C (monotone, a gamma-contraction, fixed point Q*_C).

*Lower bound.* Let C solve C = gamma P (g + max_a C). With sv(Q) = alpha logsumexp_a(Q / alpha),
sv(Q - C) >= sv(Q) - max_a C for any Q and C, hence
  T_C(Q_Sigma - C) >= r_C + gamma P (V_Sigma - max_a C) = Q_Sigma - gamma P (g + max_a C) = Q_Sigma - C,
and iterating the monotone T_C gives Q*_C = lim T_C^k (Q_Sigma - C) >= Q_Sigma - C.  This needs no
condition on the weights or on alpha.
*Upper bound.* If g >= 0 then Q_Sigma >= T_C Q_Sigma, and iterating gives Q_Sigma >= Q*_C. In discrete
actions g >= 0 whenever sum_i w_i >= 1 (pi_i <= 1 and Hölder: sum_a prod_i pi_i^{w_i / W} <= 1) or
alpha == 0; with sum_i w_i < 1 it can fail (identical uniform constituents, w = (1/4, 1/4):
g = -alpha/2 log |A| < 0). In general (any weights), with L = gamma P (g + min_a L),
sv(Q - L) <= sv(Q) - min_a L gives Q*_C <= Q_Sigma - L (``gap_floor``; L >= 0 when g >= 0).

**Relation to the paper.** With w = (1/2, 1/2), g = (V_1 + V_2)/2 - V_half = (alpha / 2) D_1/2, so the
paper's forcing alpha * D_1/2 is exactly 2 g and, the recursion being positively homogeneous,
**C_lemma1 = 2 C_gap exactly**: Lemma 1 is correct as stated but a factor 2 loose in the paper's
own setting. Other cases (the paper covers only n = 2, weights 1/2 each):

- n = 2, w_1 + w_2 = 1 (unequal weights): the literal alpha * D_1/2 is still valid. g/alpha = f(w_1) with
  f(t) = -log sum_a pi_1^t pi_2^{1-t} concave, f(0) = f(1) = 0; the chords bound f'(1/2) by +-2 f(1/2),
  so f(t) <= 2 f(1/2) = D_1/2 on [0, 1].
- n > 2: pairwise D_1/2 cannot bound g (three policies can overlap pairwise yet have a vanishing triple
  product), so we use the n-policy analogue that reduces to D_1/2 at n = 2,
  D_n = -n log sum_a prod_i pi_i^{1/n} = (sum_i V_i - n V_mean) / alpha,  V_mean = soft value of mean_i Q_i.
  The same concavity argument on the simplex (tangent plane at the centroid, chords from each vertex
  through the centroid to the opposite face) gives g / alpha <= D_n for any weights summing to 1.
- W = sum_i w_i != 1 (e.g. the reference code's plain sum): with rho = prod_i pi_i^{w_i / W},
  g = -alpha log sum_a rho^W, and the power-mean inequality gives g <= alpha (W D_n + (W - 1) log |A|)
  for W >= 1, g <= alpha D_n for W < 1. So we use the per-step term
  alpha * (max(W, 1) D_n + max(W - 1, 0) log |A|), which is the paper's alpha * D_1/2 when n = 2, W = 1.

Continuous actions: the same arguments hold with integrals, but only for weights summing to 1
(densities can exceed 1, so neither g >= 0 nor the W != 1 step above carries over).

**Theorem 1** (return of pi_Sigma, max-entropy objective, as in the paper): with D solving
D = gamma P E_{a' ~ pi_Sigma}[C + D] for a valid C (either of the two above),
  Q^{pi_Sigma}_C >= Q*_C - D,
where Q^{pi_Sigma}_C is the *soft* return of pi_Sigma on r_C (entropy bonus at the same alpha;
:func:`composable_sql.maxent.soft_vi.policy_evaluation` with ``alpha``). Proof: with T^pi the soft
evaluation operator, T^pi(Q*_C - D) >= r_C + gamma P E_pi[Q_Sigma - C - alpha log pi_Sigma] - gamma P E_pi D
= r_C + gamma P V_Sigma - D >= Q*_C - D, using Q*_C >= Q_Sigma - C and V_Sigma >= V*_C (which needs the
upper bound, i.e. g >= 0). The hard (entropy-free) return of pi_Sigma is *not* bounded this way:
Q*_C contains entropy bonuses.

**Measured tightness** (200 random MDPs per row, S in [2, 10], A in [2, 5], alpha in [0.01, 3.2],
gamma in [0.5, 0.95]; the command is in docs/bounds.md). Over entries with c_lemma1 > 0, c_gap < c_lemma1
in 100% of them; mean c_gap / c_lemma1 = 0.500 exactly for n = 2 halves, 0.323 for n = 2 with Dirichlet
weights, 0.240 for n = 3 with Dirichlet weights, 0.544 for the plain sum w = (1, 1). The true error
Q_Sigma - Q*_C is on average 0.77-0.82 of c_gap but only 0.20-0.46 of c_lemma1; d_gap / d_theorem1
matches c_gap / c_lemma1. With the hard return of pi_Sigma, Theorem 1 fails in 27-42 of 200 MDPs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from composable_sql.maxent.soft_value import sample_uniform_actions, soft_value_importance, uniform_log_prob
from composable_sql.maxent.soft_vi import (
    MDPError,
    energy_policy,
    policy_evaluation,
    soft_value,
    soft_value_iteration,
    validate_mdp,
)

QFunction = Callable[[Tensor, Tensor], Tensor]
"""A soft Q callable: obs [B, S], actions [B, M, A] -> Q [B, M] (reward units)."""


# ----------------------------------------------------------------------------- per-state divergences


def renyi_half_direct(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """D_1/2(p || q) = -2 log sum_a sqrt(p(a) q(a)) over the last axis, in nats.

    p, q: [..., A] probability vectors; returns [...] (>= 0, +inf for disjoint supports).
    The definition, used to test :func:`renyi_half_discrete`.
    """
    with np.errstate(divide="ignore"):
        return -2.0 * np.log(np.sum(np.sqrt(np.asarray(p, np.float64) * np.asarray(q, np.float64)), axis=-1))


def renyi_half_from_values(v1, v2, v_half, alpha: float):
    """D_1/2(pi_1 || pi_2) = (V_1 + V_2 - 2 V_half) / alpha, in nats (the identity; module docstring).

    v1, v2: soft values of Q_1, Q_2; v_half: soft value of (Q_1 + Q_2) / 2; all [...] in reward units,
    numpy arrays or torch tensors. alpha > 0.
    """
    return (v1 + v2 - 2.0 * v_half) / alpha


def renyi_half_discrete(q1: np.ndarray, q2: np.ndarray, alpha: float) -> np.ndarray:
    """Exact per-state D_1/2 between the EBMs of two discrete-action Qs, from three soft values.

    q1, q2: [S, A] reward units; alpha > 0; returns [S] nats.
    """
    _require_positive_alpha(alpha)
    v1, v2 = soft_value(q1, alpha), soft_value(q2, alpha)
    v_half = soft_value(0.5 * (np.asarray(q1, np.float64) + np.asarray(q2, np.float64)), alpha)
    return renyi_half_from_values(v1, v2, v_half, alpha)


def renyi_multi_discrete(qs: Sequence[np.ndarray], alpha: float) -> np.ndarray:
    """D_n(pi_1..pi_n) = -n log sum_a prod_i pi_i^{1/n} = (sum_i V_i - n V_mean) / alpha, nats.

    The n-policy analogue of D_1/2 used by :func:`lemma1_step` for n > 2 (equal to
    :func:`renyi_half_discrete` at n = 2). qs: n arrays [S, A]; V_mean is the soft value
    of mean_i Q_i. alpha > 0; returns [S].
    """
    _require_positive_alpha(alpha)
    return _multi_value_spread(qs, alpha) / alpha


def composition_gap(qs: Sequence[np.ndarray], weights: Sequence[float], alpha: float) -> np.ndarray:
    """Per-state gap g(s) = sum_i w_i V_i(s) - V_Sigma(s), V_Sigma = soft value of sum_i w_i Q_i.

    Equals -alpha log sum_a prod_i pi_i(a|s)^{w_i}; >= 0 if sum_i w_i >= 1 or alpha == 0
    (module docstring). qs: n arrays [S, A]; alpha >= 0; returns [S] reward units.
    """
    qs = [np.asarray(q, np.float64) for q in qs]
    q_sigma = sum(w * q for w, q in zip(weights, qs, strict=True))
    return sum(w * soft_value(q, alpha) for w, q in zip(weights, qs, strict=True)) - soft_value(q_sigma, alpha)


def lemma1_step(qs: Sequence[np.ndarray], weights: Sequence[float], alpha: float) -> np.ndarray:
    """Per-step term of the paper's Lemma 1 in reward units, alpha * D_1/2, generalised.

    n = 2 and sum w = 1: alpha * D_1/2(pi_1 || pi_2) = V_1 + V_2 - 2 V_half (the paper).
    Otherwise alpha * (max(W, 1) D_n + max(W - 1, 0) log |A|), W = sum_i w_i, D_n from
    :func:`renyi_multi_discrete`; always >= :func:`composition_gap` (proof in the module
    docstring). Computed from soft values, so alpha == 0 is the hard-max limit.
    qs: n arrays [S, A]; returns [S] reward units.
    """
    total = float(np.sum(weights))
    spread = _multi_value_spread(qs, alpha)  # alpha * D_n
    n_actions = np.asarray(qs[0]).shape[-1]
    return max(total, 1.0) * spread + max(total - 1.0, 0.0) * alpha * np.log(n_actions)


def _multi_value_spread(qs: Sequence[np.ndarray], alpha: float) -> np.ndarray:
    """sum_i V_i - n V_mean = alpha * D_n, [S] reward units (finite at alpha == 0)."""
    qs = [np.asarray(q, np.float64) for q in qs]
    mean_q = sum(qs) / len(qs)
    return sum(soft_value(q, alpha) for q in qs) - len(qs) * soft_value(mean_q, alpha)


def _require_positive_alpha(alpha: float) -> None:
    if not (np.isfinite(alpha) and alpha > 0):
        raise MDPError(f"a divergence in nats needs alpha > 0, got {alpha}; use the reward-unit forms at alpha = 0.")


# ----------------------------------------------------------------------------- continuous actions


def renyi_half_importance(
    q1: QFunction,
    q2: QFunction,
    obs: Tensor,
    alpha: float,
    action_dim: int,
    generator: torch.Generator,
    n_samples: int = 1024,
) -> Tensor:
    """Importance-sampled D_1/2(pi_1 || pi_2)(s) for continuous actions on [-1, 1]^A, in nats.

    D_1/2 = (V_1 + V_2 - 2 V_half) / alpha with each V from
    :func:`composable_sql.maxent.soft_value.soft_value_importance` on the *same* M uniform samples
    (common random numbers: the three errors are correlated and partly cancel), V_half being
    the soft value of (Q_1 + Q_2) / 2. Consistent as M grows; each V is biased low by O(1/M),
    so the estimate can be slightly negative when pi_1 ≈ pi_2 (not clamped).

    q1, q2: obs [B, S], actions [B, M, A] -> [B, M]; obs: [B, S]; returns [B].
    """
    _require_positive_alpha(alpha)
    batch = obs.shape[0]
    actions = sample_uniform_actions(batch, n_samples, action_dim, generator, obs.device)  # [B, M, A]
    val1, val2 = q1(obs, actions), q2(obs, actions)
    if val1.shape != (batch, n_samples) or val2.shape != (batch, n_samples):
        raise ValueError(f"q1 and q2 must return [B, M] = {(batch, n_samples)}; got {tuple(val1.shape)} and "
                         f"{tuple(val2.shape)}")
    log_q = uniform_log_prob(action_dim)
    v1 = soft_value_importance(val1, alpha, log_q)
    v2 = soft_value_importance(val2, alpha, log_q)
    v_half = soft_value_importance(0.5 * (val1 + val2), alpha, log_q)
    return renyi_half_from_values(v1, v2, v_half, alpha)


# ----------------------------------------------------------------------------- fixed points


def divergence_fixed_point(
    P: np.ndarray, step: np.ndarray, gamma: float, tol: float = 1e-10, max_iter: int = 100_000
) -> np.ndarray:
    """C(s, a) = gamma * sum_s' P(s, a, s') [step(s') + max_a' C(s', a')]  (Lemma 1's recursion).

    A hard Bellman optimality equation with reward gamma P step, solved exactly by
    :func:`composable_sql.maxent.soft_vi.soft_value_iteration` at alpha = 0.
    P: [S, A, S]; step: [S] reward units; returns [S, A] reward units.
    """
    return soft_value_iteration(P, gamma * (P @ step), 0.0, gamma, tol, max_iter).q


def divergence_floor_fixed_point(
    P: np.ndarray, step: np.ndarray, gamma: float, tol: float = 1e-10, max_iter: int = 100_000
) -> np.ndarray:
    """L(s, a) = gamma * sum_s' P(s, a, s') [step(s') + min_a' L(s', a')]; [S, A, S], [S] -> [S, A]."""
    return -divergence_fixed_point(P, -step, gamma, tol, max_iter)


def policy_divergence_fixed_point(P: np.ndarray, c: np.ndarray, pi: np.ndarray, gamma: float) -> np.ndarray:
    """D(s, a) = gamma * sum_s' P(s, a, s') sum_a' pi(a'|s') [C(s', a') + D(s', a')]  (Theorem 1).

    Linear: the hard evaluation of pi with reward gamma P E_pi[C], solved exactly by
    :func:`composable_sql.maxent.soft_vi.policy_evaluation`. P: [S, A, S]; c, pi: [S, A]; returns [S, A].
    """
    c_pi = np.sum(pi * c, axis=1)  # [S]
    return policy_evaluation(P, gamma * (P @ c_pi), pi, gamma, alpha=0.0)


def global_bound(step: np.ndarray, gamma: float) -> float:
    """Crude state-independent bound gamma / (1 - gamma) * max_s step(s) on a Lemma-1 fixed point.

    From C = gamma P (step + max C): max C <= gamma (max step + max C). step: [S] reward units.
    """
    return float(gamma / (1.0 - gamma) * np.max(step))


# ----------------------------------------------------------------------------- the tabular report


@dataclass(frozen=True)
class TabularBounds:
    """Exact composition quantities of a tabular MDP (:func:`tabular_bounds`). [S, A] arrays unless noted.

    q_constituents: n arrays Q*_i; weights: [n]; q_sigma: sum_i w_i Q*_i; q_star: Q*_C of r_C;
    pi_sigma: exp((Q_Sigma - V_Sigma)/alpha) (greedy at alpha == 0); q_pi_sigma: soft return of
    pi_Sigma on r_C (alpha-entropy bonus), Q^{pi_Sigma}_C.
    lemma1_step, gap_step: [S] per-step terms alpha*D_1/2 (generalised) and g = sum w V_i - V_Sigma.
    c_lemma1, c_gap: fixed points of C = gamma P (step + max C); Q_Sigma - C <= Q*_C.
    gap_floor: fixed point of L = gamma P (g + min L); Q*_C <= Q_Sigma - L (always).
    d_theorem1, d_gap: D = gamma P E_{pi_Sigma}[C + D] with C = c_lemma1 / c_gap; Q^{pi_Sigma}_C >= Q*_C - D.
    *_global: floats gamma/(1-gamma) max_s step (for C) and gamma/(1-gamma) max C (for D).
    All in reward units.
    """

    q_constituents: tuple[np.ndarray, ...]
    weights: np.ndarray
    alpha: float
    gamma: float
    q_sigma: np.ndarray
    q_star: np.ndarray
    pi_sigma: np.ndarray
    q_pi_sigma: np.ndarray
    lemma1_step: np.ndarray
    gap_step: np.ndarray
    c_lemma1: np.ndarray
    c_gap: np.ndarray
    gap_floor: np.ndarray
    d_theorem1: np.ndarray
    d_gap: np.ndarray
    c_lemma1_global: float
    c_gap_global: float
    d_theorem1_global: float
    d_gap_global: float

    @property
    def composition_error(self) -> np.ndarray:
        """Q_Sigma - Q*_C, [S, A]: the quantity C bounds from above (and gap_floor from below)."""
        return self.q_sigma - self.q_star

    @property
    def suboptimality(self) -> np.ndarray:
        """Q*_C - Q^{pi_Sigma}_C >= 0, [S, A]: the quantity D bounds."""
        return self.q_star - self.q_pi_sigma


def tabular_bounds(
    P: np.ndarray,
    rewards: Sequence[np.ndarray],
    weights: Sequence[float] | None,
    alpha: float,
    gamma: float,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> TabularBounds:
    """Solve every constituent and the combined task exactly and compute both bounds.

    P: [S, A, S] shared transitions; rewards: n >= 1 arrays R_i [S, A] (reward units);
    weights: n non-negative floats (None means the mean, 1/n each, as in the paper; their sum
    need not be 1); alpha >= 0 the shared temperature; 0 <= gamma < 1.

    Guarantees (proofs in the module docstring; slack of order tol / (1 - gamma) from the solvers):
      Q_Sigma - c_lemma1 <= Q_Sigma - c_gap <= Q*_C <= Q_Sigma - gap_floor     (always)
      Q*_C <= Q_Sigma  and  Q^{pi_Sigma}_C >= Q*_C - d_gap >= Q*_C - d_theorem1   (if sum w >= 1 or alpha == 0)
    where Q^{pi_Sigma}_C is the soft (max-entropy) return; the hard return is not covered.
    With two constituents weighted 1/2 each, c_lemma1 = 2 c_gap exactly (Lemma 1 is loose by 2).
    Cost: n + 1 soft value iterations, 3 hard ones and 3 dense linear solves of size S.
    """
    q_parts, w = _solve_constituents(P, rewards, weights, alpha, gamma, tol, max_iter)
    P, r_c = validate_mdp(P, sum(wi * np.asarray(r, np.float64) for wi, r in zip(w, rewards, strict=True)), gamma)
    q_sigma = sum(wi * q for wi, q in zip(w, q_parts, strict=True))
    q_star = soft_value_iteration(P, r_c, alpha, gamma, tol, max_iter).q
    pi_sigma = energy_policy(q_sigma, alpha, atol=2.0 * tol / (1.0 - gamma))
    q_pi_sigma = policy_evaluation(P, r_c, pi_sigma, gamma, alpha=alpha, tol=tol, max_iter=max_iter)

    lemma1 = lemma1_step(q_parts, w, alpha)
    gap = composition_gap(q_parts, w, alpha)
    c_lemma1 = divergence_fixed_point(P, lemma1, gamma, tol, max_iter)
    c_gap = divergence_fixed_point(P, gap, gamma, tol, max_iter)
    d_theorem1 = policy_divergence_fixed_point(P, c_lemma1, pi_sigma, gamma)
    d_gap = policy_divergence_fixed_point(P, c_gap, pi_sigma, gamma)
    horizon = gamma / (1.0 - gamma)
    return TabularBounds(
        q_constituents=tuple(q_parts),
        weights=w,
        alpha=float(alpha),
        gamma=float(gamma),
        q_sigma=q_sigma,
        q_star=q_star,
        pi_sigma=pi_sigma,
        q_pi_sigma=q_pi_sigma,
        lemma1_step=lemma1,
        gap_step=gap,
        c_lemma1=c_lemma1,
        c_gap=c_gap,
        gap_floor=divergence_floor_fixed_point(P, gap, gamma, tol, max_iter),
        d_theorem1=d_theorem1,
        d_gap=d_gap,
        c_lemma1_global=global_bound(lemma1, gamma),
        c_gap_global=global_bound(gap, gamma),
        d_theorem1_global=float(horizon * np.max(c_lemma1)),
        d_gap_global=float(horizon * np.max(c_gap)),
    )


def _solve_constituents(
    P: np.ndarray,
    rewards: Sequence[np.ndarray],
    weights: Sequence[float] | None,
    alpha: float,
    gamma: float,
    tol: float,
    max_iter: int,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Validate the composition and return ([Q*_i [S, A]], weights [n])."""
    n = len(rewards)
    if n == 0:
        raise MDPError("tabular_bounds needs at least one constituent reward.")
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (n,):
        raise MDPError(f"got {w.size} weights for {n} constituent rewards.")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise MDPError(f"weights must be finite and non-negative, got {w.tolist()}.")
    return [soft_value_iteration(P, r, alpha, gamma, tol, max_iter).q for r in rewards], w
