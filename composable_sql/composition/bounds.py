"""Composition bounds for continuous actions: importance-sampled per-state terms and fitted C*, D*.

The tabular theory is in ``composable_sql.maxent.divergence`` (module docstring; docs/bounds.md). With
constituent soft Q-functions Q_i, weights w_i and Q_Sigma = sum_i w_i Q_i, the per-step terms are

  gap:    g(s)      = sum_i w_i V_i(s) - V_Sigma(s)                 (ours; any n)
  lemma1: alpha D(s) = sum_i V_i(s) - n V_mean(s)                   (the paper's alpha * D_1/2 at n = 2;
                                                                     the n-policy D_n for n > 2)

with every V an importance-sampled soft value on the *same* M uniform actions on [-1, 1]^A
(``maxent.soft_value.soft_value_importance``; common random numbers, as in ``maxent.divergence.renyi_half_importance``).
Both are in **reward units** (alpha * nats). Lemma 1 and the gap bound give
  Q_Sigma(s, a) - C(s, a) <= Q*_C(s, a) <= Q_Sigma(s, a),   C = gamma E_{s'}[(1 - term)(step(s') + max_a' C(s', a'))],
and Theorem 1 gives Q^{pi_Sigma}_C >= Q*_C - D with D = gamma E_{s'}[(1 - term) E_{a' ~ pi_Sigma}(C + D)(s', a')]
(soft return). In continuous actions both need weights summing to 1 (bounds.py: densities can
exceed 1); the lower bound Q*_C >= Q_Sigma - C_gap holds for any weights.

C and D are estimated by **fitted iteration** of a small "bound network" (four outputs: C_gap,
C_lemma1, D_gap, D_lemma1) on the constituents' stored transitions (s, a, s', terminated),
the max over a' taken over sampled actions (uniform and pi_Sigma's sampler; this under-estimates
the true max). Next to it, the crude global bound gamma / (1 - gamma) * max_s step(s) over stored
states, and the D analogue gamma / (1 - gamma) * max C. These assume each Q_i is the optimal soft Q
of its reward: with learned Q_i the figures are estimates, not certificates.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from composable_sql.maxent.soft_value import sample_uniform_actions, soft_value_importance, uniform_log_prob
from composable_sql.models.networks import PairMLP, states_per_chunk
from composable_sql.seeding import random_rows

PartsFn = Callable[[Tensor, Tensor], Tensor]
"""obs [B, S], actions [B, M, A] -> the constituents' Q_i, [n, B, M] (reward units)."""

BOUND_OUTPUTS = ("c_gap", "c_lemma1", "d_gap", "d_lemma1")
MAX_BOUND_TRANSITIONS = 8000
"""The bound figures use at most this many stored transitions (and states): a seeded random subset beyond."""


def composition_steps_importance(
    q_parts: PartsFn,
    weights: list[float],
    obs: Tensor,
    alpha: float,
    action_dim: int,
    generator: torch.Generator,
    n_samples: int = 1024,
) -> tuple[Tensor, Tensor]:
    """Per-state gap g(s) and Lemma-1 term alpha * D(s), by importance sampling; obs [B, S] -> ([B], [B]).

    g = sum_i w_i V_i - V_Sigma and alpha * D = sum_i V_i - n V_mean (module docstring), all soft values
    from the same ``n_samples`` uniform actions per state (reward units). At n = 2,
    alpha * D / alpha equals :func:`composable_sql.maxent.divergence.renyi_half_importance` on the same samples.
    Each V is biased low by O(1/M), so either term can come out slightly negative when the
    constituents agree. States are processed a few at a time (``models.networks.states_per_chunk``); the actions
    are drawn chunk after chunk from ``generator``, the same numbers as one draw for all states.
    """
    if not (math.isfinite(alpha) and alpha > 0):
        raise ValueError(f"continuous bounds need alpha > 0 (got {alpha})")
    w = torch.tensor(weights, dtype=torch.float32, device=obs.device)
    log_q = uniform_log_prob(action_dim)
    gaps, spreads = [], []
    with torch.no_grad():
        for o in obs.split(states_per_chunk(n_samples)):
            acts = sample_uniform_actions(o.shape[0], n_samples, action_dim, generator, o.device)
            vals = q_parts(o, acts)  # [n, b, M]
            n = vals.shape[0]
            assert vals.shape == (len(weights), o.shape[0], n_samples), vals.shape
            v_i = torch.stack([soft_value_importance(v, alpha, log_q) for v in vals])  # [n, b]
            v_sigma = soft_value_importance(torch.einsum("n,nbm->bm", w, vals), alpha, log_q)
            v_mean = soft_value_importance(vals.mean(0), alpha, log_q)
            gaps.append((w[:, None] * v_i).sum(0) - v_sigma)
            spreads.append(v_i.sum(0) - n * v_mean)
    return torch.cat(gaps), torch.cat(spreads)


class BoundNetwork(nn.Module):
    """(C_gap, C_lemma1, D_gap, D_lemma1)(s, a) in reward units: obs [B, S], act [B(, K), A] -> [B(, K), 4]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.net = PairMLP(obs_dim, act_dim, hidden, len(BOUND_OUTPUTS))

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.net(obs, act)


def fit_bound_network(
    policy,
    transitions: dict[str, np.ndarray],
    step_gap: np.ndarray,
    step_lemma1: np.ndarray,
    iterations: int = 30,
    steps_per_iteration: int = 50,
    batch: int = 128,
    max_actions: int = 8,
    hidden: tuple[int, ...] = (64, 64),
    lr: float = 1e-3,
    seed: int = 0,
) -> tuple[nn.Module, dict]:
    """Fitted iteration of C and D (module docstring) on stored transitions; returns (network, diagnostics).

    transitions: obs [N, S], act [N, A], next_obs [N, S], terminated [N]; step_gap, step_lemma1: [N]
    per-step terms at each next_obs (reward units). Each iteration freezes a copy of the network and
    regresses on y_C = gamma (1 - term)(step(s') + max_a' C_frozen(s', a')) and
    y_D = gamma (1 - term) mean_{a' ~ pi_Sigma}(C_frozen + D_frozen)(s', a'), the max over ``max_actions``
    uniform actions and ``max_actions`` sampler particles. The error of the fixed point after k
    iterations is about gamma^k of its size, plus the regression error. Targets are fitted in units of
    max |step| (the returned network multiplies back into reward units) and clipped to the global
    bounds, which the true fixed points satisfy; the head starts at zero (no max-bias from the init).
    """
    dev = policy.device
    gamma = policy.gamma
    gen = torch.Generator(device=dev).manual_seed(seed)
    torch.manual_seed(seed)
    t = {k: torch.as_tensor(np.asarray(transitions[k], np.float32), device=dev) for k in ("obs", "act", "next_obs")}
    term = torch.as_tensor(np.asarray(transitions["terminated"], np.float32), device=dev).reshape(-1)
    steps = torch.stack([torch.as_tensor(np.asarray(x, np.float32)) for x in (step_gap, step_lemma1)], -1).to(dev)
    n = t["obs"].shape[0]
    # Fit in units of the largest per-step term (targets O(1) whatever the reward scale), and clip the
    # targets to the global bounds, which the true fixed points satisfy: max C <= h max step, max D <= h max C.
    scale = float(steps.abs().max().clamp_min(1e-12))
    steps = steps / scale
    horizon = gamma / (1.0 - gamma)
    c_hi = horizon * steps.max(0).values.clamp_min(0.0)  # [2]
    c_lo = horizon * steps.min(0).values.clamp_max(0.0)
    d_hi, d_lo = horizon * c_hi, horizon * c_lo
    net = BoundNetwork(policy.obs_dim, policy.act_dim, hidden).to(dev)
    nn.init.zeros_(net.net.head.weight)
    nn.init.zeros_(net.net.head.bias)  # C = D = 0 at the start: no max-bias from a random init
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    losses = []
    for _ in range(iterations):
        frozen = copy.deepcopy(net).requires_grad_(False)
        for _ in range(steps_per_iteration):
            idx = torch.randint(0, n, (batch,), generator=gen, device=dev)
            s, a, s2, done, step = t["obs"][idx], t["act"][idx], t["next_obs"][idx], term[idx], steps[idx]
            with torch.no_grad():
                pi_acts = policy.sample(s2, max_actions, gen)  # [B, M, A]
                acts = torch.cat([sample_uniform_actions(batch, max_actions, policy.act_dim, gen, dev), pi_acts], 1)
                out = frozen(s2, acts)  # [B, 2M, 4]
                c_max = out[..., :2].max(1).values  # [B, 2]
                on_pi = out[:, max_actions:]  # [B, M, 4]
                d_next = (on_pi[..., :2] + on_pi[..., 2:]).mean(1)  # E_pi[C + D], [B, 2]
                keep = gamma * (1.0 - done)[:, None]
                y_c = torch.maximum(torch.minimum(keep * (step + c_max), c_hi), c_lo)
                y_d = torch.maximum(torch.minimum(keep * d_next, d_hi), d_lo)
                y = torch.cat([y_c, y_d], -1)  # [B, 4]
            loss = 0.5 * (net(s, a) - y).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        losses.append(float(loss.detach()))
    return ScaledBoundNetwork(net, scale).eval(), {
        "iterations": iterations, "steps_per_iteration": steps_per_iteration, "target_scale": scale,
        "final_regression_loss": losses[-1] * scale**2 if losses else None}


class ScaledBoundNetwork(nn.Module):
    """A fitted :class:`BoundNetwork` whose outputs are multiplied back into reward units."""

    def __init__(self, net: BoundNetwork, scale: float):
        super().__init__()
        self.net, self.scale = net, float(scale)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.net(obs, act) * self.scale


def bound_report(
    policy,
    transitions: dict[str, np.ndarray],
    states: np.ndarray,
    start_states: np.ndarray | None = None,
    n_samples: int = 512,
    iterations: int = 30,
    steps_per_iteration: int = 50,
    seed: int = 0,
    max_transitions: int | None = MAX_BOUND_TRANSITIONS,
) -> dict:
    """The bound figures of a continuous composed policy (reward units), as stored on its card.

    policy: a :class:`composable_sql.composition.qsum.ComposedPolicy` with a fitted sampler; transitions: the
    union of the constituents' transition samples; states: stored states for the per-state terms
    and the global bounds; start_states [N0, S] (optional): where the fitted C and D are reported
    (else the transitions' first states). Keys: per-step term statistics, global bounds, fitted
    C/D at start states (mean over a ~ pi_Sigma, and max over sampled a), method and notes.
    More than ``max_transitions`` transitions (or states): a random subset of that many (this seed) is
    used, so the cost stays bounded when the constituents store their whole replays; the method says so.
    """
    dev = policy.device
    gen = torch.Generator(device=dev).manual_seed(seed)
    offered = int(len(transitions["obs"]))
    transitions = random_rows(transitions, max_transitions, seed)
    states = random_rows({"obs": np.asarray(states)}, max_transitions, seed + 1)["obs"]
    w = list(policy.weights)
    unit_sum = math.isclose(sum(w), 1.0, rel_tol=1e-9)
    alpha, gamma = policy.alpha, policy.gamma

    def steps_at(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = torch.as_tensor(np.asarray(x, np.float32), device=dev).reshape(-1, policy.obs_dim)
        g, d = composition_steps_importance(policy.q_parts, w, o, alpha, policy.act_dim, gen, n_samples)
        return g.cpu().numpy(), d.cpu().numpy()

    all_states = np.concatenate([np.asarray(states, np.float32).reshape(-1, policy.obs_dim),
                                 np.asarray(transitions["next_obs"], np.float32)])
    g_s, l_s = steps_at(all_states)
    n_next = len(transitions["next_obs"])
    step_gap, step_l1 = g_s[-n_next:], l_s[-n_next:]
    net, diag = fit_bound_network(policy, transitions, step_gap, step_l1, iterations, steps_per_iteration, seed=seed)
    s0 = np.asarray(transitions["obs"][:64] if start_states is None else start_states, np.float32)
    o0 = torch.as_tensor(s0, device=dev).reshape(-1, policy.obs_dim)
    with torch.no_grad():
        on_pi = net(o0, policy.sample(o0, 64, gen)).mean((0, 1)).cpu().numpy()  # [4]
        unif = sample_uniform_actions(o0.shape[0], 256, policy.act_dim, gen, dev)
        at_max = net(o0, unif).max(1).values.mean(0).cpu().numpy()  # [4]
    horizon = gamma / (1.0 - gamma)
    glob = {"c_gap": horizon * float(g_s.max()), "c_lemma1": horizon * float(l_s.max())}
    fitted = {k: {"start_mean_over_pi": float(on_pi[i]), "start_max_over_a": float(at_max[i])}
              for i, k in enumerate(BOUND_OUTPUTS)}
    glob["d_gap"] = horizon * max(glob["c_gap"], 0.0)
    glob["d_lemma1"] = horizon * max(glob["c_lemma1"], 0.0)
    notes = [
        "reward units; Q_Sigma - C <= Q*_C <= Q_Sigma and Q^{pi_Sigma}_C >= Q*_C - D (soft return)",
        "assumes each constituent Q is the optimal soft Q of its reward; learned Qs make these estimates",
        "max over a' is over sampled actions (under-estimates the true max)",
    ]
    if not unit_sum:
        notes.append(f"weights sum to {sum(w):g} != 1: only Q*_C >= Q_Sigma - C_gap holds in continuous actions; "
                     "c_lemma1 and the D figures are not valid bounds here")
    return {
        "units": "reward units",
        "alpha": alpha,
        "gamma": gamma,
        "weights": w,
        "weights_sum_to_one": unit_sum,
        "step_gap": _stats(g_s),
        "step_lemma1": _stats(l_s),
        "global": glob,
        "fitted": fitted,
        "method": {"importance_samples": n_samples, "states": int(len(all_states)), "transitions": int(n_next),
                   "transitions_offered": offered, "start_states": int(len(o0)), **diag},
        "notes": notes,
    }


def _stats(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "max": float(np.max(x)), "min": float(np.min(x))}
