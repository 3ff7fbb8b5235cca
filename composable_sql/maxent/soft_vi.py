"""Exact tabular solvers for maximum-entropy MDPs (docs/design.md), in numpy float64.

Everything here is the ground truth the learners and the bounds are checked
against: no environment, no sampling, vectorised over states and actions.

Conventions (shared with :mod:`composable_sql.maxent.divergence`):

- ``P[s, a, s']`` transition probabilities, each ``P[s, a, :]`` sums to 1;
  there is no terminal flag: an absorbing state is a self-loop with zero reward.
- ``R[s, a]`` reward (reward units); ``alpha >= 0`` temperature (reward units
  per nat); ``0 <= gamma < 1``.
- Soft value ``V(s) = alpha * logsumexp_a(Q(s, a) / alpha)`` (a hard max at
  ``alpha == 0``), energy-based policy ``pi(a|s) = exp((Q(s, a) - V(s)) / alpha)``.
- Soft Q of a policy counts the entropy bonus of *later* actions only:
  ``Q^pi(s, a) = R(s, a) + gamma * E_{s'}[V^pi(s')]`` with
  ``V^pi(s) = E_{a~pi}[Q^pi(s, a) - alpha * log pi(a|s)]``; this is the
  max-entropy objective of Haarnoja et al. (2017, 2018), for which
  ``Q^{pi*} = Q*`` is the soft-Bellman fixed point below.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from composable_sql.errors import CsqlError

_ROW_SUM_ATOL = 1e-6
_DIRECT_SOLVE_MAX_STATES = 4096


class MDPError(CsqlError, ValueError):
    """An invalid tabular MDP or solver argument (a ``ValueError`` with a one-line message)."""


class ConvergenceWarning(RuntimeWarning):
    """An iterative solver hit ``max_iter`` before reaching ``tol``; see the returned residual."""


@dataclass(frozen=True)
class SoftSolution:
    """Result of :func:`soft_value_iteration`.

    q: [S, A] optimal soft Q (reward units); v: [S] soft value of ``q``;
    pi: [S, A] energy-based policy of ``q`` (rows sum to 1);
    iterations: backups performed; residual: ``max |T q - q|`` of the returned ``q``
    (T the soft Bellman operator), so ``max |q - Q*| <= residual / (1 - gamma)``.
    """

    q: np.ndarray
    v: np.ndarray
    pi: np.ndarray
    iterations: int
    residual: float


# ----------------------------------------------------------------------------- validation


def _fail(message: str) -> None:
    raise MDPError(message)


def validate_mdp(P: np.ndarray, R: np.ndarray, gamma: float, alpha: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Check shapes and ranges of a tabular MDP; return (P, R) as float64 arrays.

    P: [S, A, S] with non-negative rows summing to 1 within 1e-6; R: [S, A] finite;
    alpha >= 0 finite; 0 <= gamma < 1. Raises :class:`MDPError` (a ``ValueError``).
    """
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    if P.ndim != 3 or P.shape[0] != P.shape[2] or P.shape[0] == 0 or P.shape[1] == 0:
        _fail(f"P must have shape [S, A, S] with S, A >= 1, got {P.shape}.")
    if R.shape != P.shape[:2]:
        _fail(f"R must have shape [S, A] = {P.shape[:2]} to match P, got {R.shape}.")
    if not np.all(np.isfinite(P)) or np.any(P < 0):
        _fail("P must be finite and non-negative.")
    worst = float(np.max(np.abs(P.sum(axis=2) - 1.0)))
    if worst > _ROW_SUM_ATOL:
        _fail(f"every row P[s, a, :] must sum to 1 (within {_ROW_SUM_ATOL:g}); worst deviation {worst:.3g}.")
    if not np.all(np.isfinite(R)):
        _fail("R must be finite.")
    if not (np.isfinite(alpha) and alpha >= 0):
        _fail(f"alpha must be a finite number >= 0, got {alpha}.")
    if not (np.isfinite(gamma) and 0 <= gamma < 1):
        _fail(f"gamma must satisfy 0 <= gamma < 1, got {gamma}.")
    return P, R


def _validate_iteration(tol: float, max_iter: int) -> None:
    if not (np.isfinite(tol) and tol > 0):
        _fail(f"tol must be a finite number > 0, got {tol}.")
    if int(max_iter) < 1:
        _fail(f"max_iter must be >= 1, got {max_iter}.")


def _validate_policy(pi: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    pi = np.asarray(pi, dtype=np.float64)
    if pi.shape != shape:
        _fail(f"pi must have shape [S, A] = {shape}, got {pi.shape}.")
    if not np.all(np.isfinite(pi)) or np.any(pi < 0):
        _fail("pi must be finite and non-negative.")
    worst = float(np.max(np.abs(pi.sum(axis=1) - 1.0)))
    if worst > _ROW_SUM_ATOL:
        _fail(f"every row pi[s, :] must sum to 1 (within {_ROW_SUM_ATOL:g}); worst deviation {worst:.3g}.")
    return pi


# ----------------------------------------------------------------------------- soft values


def soft_value(q: np.ndarray, alpha: float) -> np.ndarray:
    """V = alpha * logsumexp_a(Q / alpha) over the last axis; the hard max when alpha == 0.

    Stable: V = m + alpha * log sum_a exp((Q - m) / alpha), m = max_a Q, so Q is
    never exponentiated directly, and V -> max_a Q from above as alpha -> 0
    (max Q <= V <= max Q + alpha log A). q: [..., A] reward units; returns [...].
    """
    q = np.asarray(q, dtype=np.float64)
    m = q.max(axis=-1)
    if alpha == 0:
        return m
    with np.errstate(over="ignore"):  # (Q - m) / alpha -> -inf for tiny alpha: exp gives the exact limit 0
        return m + alpha * np.log(np.exp((q - m[..., None]) / alpha).sum(axis=-1))


def greedy_policy(q: np.ndarray, atol: float = 0.0) -> np.ndarray:
    """Argmax one-hot policy over the last axis, ties (within ``atol``) split evenly.

    q: [..., A]; returns [..., A] with rows summing to 1. The ``alpha -> 0`` limit
    of the energy-based policy.
    """
    q = np.asarray(q, dtype=np.float64)
    m = q.max(axis=-1, keepdims=True)
    best = (q >= m - atol).astype(np.float64)
    return best / best.sum(axis=-1, keepdims=True)


def energy_policy(q: np.ndarray, alpha: float, atol: float = 0.0) -> np.ndarray:
    """pi(a|s) = exp((Q(s, a) - V(s)) / alpha); greedy (ties within ``atol`` split) at alpha == 0.

    q: [..., A] reward units; returns [..., A] rows summing to 1.
    """
    if alpha == 0:
        return greedy_policy(q, atol)
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(over="ignore"):  # see soft_value
        pi = np.exp((q - soft_value(q, alpha)[..., None]) / alpha)
    return pi / pi.sum(axis=-1, keepdims=True)  # renormalise away rounding only


def soft_bellman_backup(P: np.ndarray, R: np.ndarray, q: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """(T Q)(s, a) = R(s, a) + gamma * sum_s' P(s, a, s') V(s'), V = alpha logsumexp(Q / alpha).

    P: [S, A, S]; R, q: [S, A]; returns [S, A]. No validation (inner loop).
    """
    return R + gamma * (P @ soft_value(q, alpha))


def expectation_operator(P: np.ndarray, max_density: float = 0.1) -> Callable[[np.ndarray], np.ndarray]:
    """V [S] -> (P @ V) [S, A] = sum_s' P(s, a, s') V(s'), sparse when P is.

    Grid worlds have a few successors per (s, a): if at most ``max_density`` of P's entries
    are non-zero the product is a weighted bincount over the non-zeros (O(nnz) instead of
    O(S^2 A) per backup); otherwise a dense matrix product. P: [S, A, S].
    """
    n_states, n_actions, _ = P.shape
    flat = P.reshape(n_states * n_actions, n_states)
    if np.count_nonzero(flat) > max_density * flat.size:
        return lambda v: P @ v
    rows, cols = np.nonzero(flat)
    vals = flat[rows, cols]
    size = n_states * n_actions
    return lambda v: np.bincount(rows, weights=vals * v[cols], minlength=size).reshape(n_states, n_actions)


# ----------------------------------------------------------------------------- solvers


def soft_value_iteration(
    P: np.ndarray,
    R: np.ndarray,
    alpha: float,
    gamma: float,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> SoftSolution:
    """Optimal soft Q by value iteration on the soft Bellman equation.

    Q = R + gamma * P @ V,  V(s) = alpha * logsumexp_a(Q(s, a) / alpha)   (docs/design.md)

    alpha == 0 is the hard Bellman optimality equation (V = max_a Q); small alpha
    approaches it (|Q*_alpha - Q*_0| <= gamma * alpha * log A / (1 - gamma)).
    Iterates from Q = R until ``max |T Q - Q| <= tol`` (T a gamma-contraction in
    the sup norm), so the returned q is within ``tol / (1 - gamma)`` of the fixed
    point. If ``max_iter`` backups do not reach ``tol`` it warns with
    :class:`ConvergenceWarning` and returns the last iterate with its residual.

    P: [S, A, S] (a P with at most 10% non-zeros, e.g. a grid world, is applied sparsely,
    see :func:`expectation_operator`); R: [S, A] reward units. pi is exp((Q - V) / alpha), or at
    alpha == 0 the argmax with ties split, where entries within
    ``2 * tol / (1 - gamma)`` of the row max count as tied (the solver cannot
    resolve differences below that). Raises :class:`MDPError` on bad input.
    """
    P, R = validate_mdp(P, R, gamma, alpha)
    _validate_iteration(tol, max_iter)
    expect = expectation_operator(P)
    q = R.copy()
    residual = np.inf
    iterations = 0
    for iterations in range(1, int(max_iter) + 1):  # noqa: B007 (used after the loop)
        q_next = R + gamma * expect(soft_value(q, alpha))  # the soft Bellman backup
        residual = float(np.max(np.abs(q_next - q)))
        if residual <= tol:
            break
        q = q_next
    else:  # not converged: report the residual of the iterate we return
        residual = float(np.max(np.abs(R + gamma * expect(soft_value(q, alpha)) - q)))
    if residual > tol:
        warnings.warn(
            f"soft_value_iteration: max_iter={max_iter} reached with residual {residual:.3g} > tol={tol:g}; "
            "the returned Q is not converged (raise max_iter or tol).",
            ConvergenceWarning,
            stacklevel=2,
        )
    tie_atol = 2.0 * tol / (1.0 - gamma)
    return SoftSolution(
        q=q,
        v=soft_value(q, alpha),
        pi=energy_policy(q, alpha, atol=tie_atol),
        iterations=iterations,
        residual=residual,
    )


def policy_state_reward(R: np.ndarray, pi: np.ndarray, alpha: float) -> np.ndarray:
    """r_pi(s) = sum_a pi(a|s) * (R(s, a) - alpha * log pi(a|s)), with 0 log 0 = 0.

    R, pi: [S, A]; returns [S] reward units: expected reward plus alpha times the entropy.
    """
    log_pi = np.log(np.where(pi > 0, pi, 1.0))
    return np.sum(pi * (R - alpha * log_pi), axis=1)


def policy_evaluation(
    P: np.ndarray,
    R: np.ndarray,
    pi: np.ndarray,
    gamma: float,
    alpha: float = 0.0,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> np.ndarray:
    """Exact (soft) Q of a fixed policy: Q^pi = R + gamma * P @ V^pi.

    V^pi(s) = sum_a pi(a|s) * (Q^pi(s, a) - alpha * log pi(a|s))

    alpha == 0 is the ordinary (hard) return; alpha > 0 adds the entropy bonus of
    every *later* action (the max-entropy objective; its optimum over pi is
    :func:`soft_value_iteration`'s Q*). Theorem 1 of Haarnoja et al. (2018,
    "Composable Deep RL for Robotic Manipulation") bounds the return of pi_Sigma
    in this max-entropy sense, i.e. this function with the composition's alpha on
    the combined reward (see :func:`composable_sql.maxent.divergence.tabular_bounds`).

    Solved directly, (I - gamma P_pi) V = r_pi, for S <= 4096 (a dense linear
    solve); larger S uses fixed-point iteration to ``max |T^pi Q - Q| <= tol``
    (warning with :class:`ConvergenceWarning` after ``max_iter`` sweeps).
    P: [S, A, S]; R, pi: [S, A]; returns [S, A] reward units.
    """
    P, R = validate_mdp(P, R, gamma, alpha)
    pi = _validate_policy(pi, R.shape)
    _validate_iteration(tol, max_iter)
    r_pi = policy_state_reward(R, pi, alpha)  # [S]
    p_pi = np.einsum("sa,sat->st", pi, P)  # [S, S]
    n_states = R.shape[0]
    if n_states <= _DIRECT_SOLVE_MAX_STATES:
        v = np.linalg.solve(np.eye(n_states) - gamma * p_pi, r_pi)
    else:
        v = _iterate_policy_value(p_pi, r_pi, gamma, tol, max_iter)
    return R + gamma * (P @ v)


def _iterate_policy_value(p_pi: np.ndarray, r_pi: np.ndarray, gamma: float, tol: float, max_iter: int) -> np.ndarray:
    """Fixed point of V = r_pi + gamma P_pi V by iteration; [S, S], [S] -> [S]."""
    v = r_pi.copy()
    residual = np.inf
    for _ in range(int(max_iter)):
        v_next = r_pi + gamma * (p_pi @ v)
        residual = float(np.max(np.abs(v_next - v)))
        v = v_next
        if residual <= tol:
            return v
    warnings.warn(
        f"policy_evaluation: max_iter={max_iter} reached with residual {residual:.3g} > tol={tol:g}.",
        ConvergenceWarning,
        stacklevel=3,
    )
    return v
