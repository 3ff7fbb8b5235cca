"""Divergence correction of a soft composition: fit C with Q*_C = Q_Sigma - C, from stored transitions.

With constituent optimal soft Q-functions Q_i (same alpha, gamma and dynamics), weights w_i summing
to 1 and the combined reward r_C = sum_i w_i r_i, subtracting the soft Bellman equations
  Q_i(s, a)   = r_i(s, a) + gamma E_{s'}[V_i(s')],        V_i = alpha log INT exp(Q_i / alpha) da
  Q*_C(s, a)  = r_C(s, a) + gamma E_{s'}[V*_C(s')]
gives the exact correction C = Q_Sigma - Q*_C as the fixed point of (Hunt et al. 2019, "Composing
entropic policies using divergence correction", for the max-ent case):

  C(s, a) = gamma E_{s'}[(1 - term) (sum_i w_i V_i(s') - alpha log INT exp((Q_Sigma - C)(s', a') / alpha) da')]

No reward and no env step is needed: only (s, a, s', terminated) and the frozen Q_i. C >= 0 (by
Hoelder, sum_i w_i V_i >= V_Sigma, and the recursion keeps it so), so the network's output is a
softplus. Both soft values use the same M uniform actions per s' (common random numbers: the
proposal's log-density cancels since the weights sum to 1). Acting greedily on Q_Sigma - C prefers
actions that lead where the constituents agree, which Q_Sigma alone ignores (the bound's gap,
``bounds_continuous``, measures what it costs). With learned Q_i and a bounded transition sample,
C is an estimate: it is only as good as the data covers the states the composed policy visits.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import Tensor, nn

from composable_sql.errors import CsqlError
from composable_sql.maxent.soft_value import sample_uniform_actions, soft_value_importance
from composable_sql.models.networks import PairMLP, states_per_chunk

CORRECTION_HIDDEN = (64, 64)


def correction_targets(
    q_parts_next: Tensor, weights: Tensor, c_next: Tensor, alpha: float, gamma: float, terminated: Tensor
) -> Tensor:
    """y = gamma (1 - term) (sum_i w_i V_i(s') - V_{Sigma - C}(s')) on shared action samples.

    q_parts_next [n, B, M]: Q_i(s', a'_m); weights [n] (sum 1); c_next [B, M]: C(s', a'_m);
    terminated [B] -> [B]. Each V is ``soft_value_importance`` over the same M actions with log q = 0:
    the uniform proposal's log-density cancels in the difference (module docstring).
    """
    v_parts = soft_value_importance(q_parts_next, alpha, 0.0)  # [n, B]
    q_sigma = torch.einsum("n,nbm->bm", weights, q_parts_next)
    v_corrected = soft_value_importance(q_sigma - c_next, alpha, 0.0)  # [B]
    return gamma * (1.0 - terminated) * ((weights[:, None] * v_parts).sum(0) - v_corrected)


class CorrectionNetwork(nn.Module):
    """C(s, a) >= 0 in reward units: softplus(g(s, a)) * scale; obs [B, S], act [B(, K), A] -> [B(, K)]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = CORRECTION_HIDDEN, scale: float = 1.0):
        super().__init__()
        self.net = PairMLP(obs_dim, act_dim, hidden, 1)
        self.register_buffer("scale", torch.tensor(float(scale)))

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return nn.functional.softplus(self.net(obs, act).squeeze(-1)) * self.scale


def fit_correction(
    policy,
    transitions: dict[str, np.ndarray],
    samples: int = 128,
    iterations: int = 40,
    steps_per_iteration: int = 100,
    batch: int = 256,
    hidden: tuple[int, ...] = CORRECTION_HIDDEN,
    lr: float = 1e-3,
    seed: int = 0,
    progress=None,
) -> tuple[CorrectionNetwork, dict]:
    """Fitted iteration of C (module docstring) on the constituents' stored transitions.

    policy: a composed policy (``q_parts``, ``weights`` summing to 1, ``alpha``, ``gamma``);
    transitions: obs [N, S], act [N, A], next_obs [N, S], terminated [N]. The M = ``samples``
    uniform actions per s' and the Q_i there are drawn once; each iteration freezes C at those
    actions, computes the targets and regresses C(s, a) on them for ``steps_per_iteration`` steps.
    ``progress(i, loss)`` is called after each iteration. Returns (network, diagnostics).
    Starting from C ~ 0, k iterations reach about 1 - gamma^k of the fixed point's size (40 at
    gamma = 0.99: ~33%), plus the regression error; ``final_target_mean`` shows where it got.
    """
    for key, value in (("samples", samples), ("iterations", iterations),
                       ("steps_per_iteration", steps_per_iteration), ("batch", batch)):
        if int(value) < 1:
            raise CsqlError(f"the divergence correction needs {key} >= 1 (got {value})")
    w = [float(x) for x in policy.weights]
    if not math.isclose(sum(w), 1.0, rel_tol=1e-6):
        raise CsqlError(f"a divergence correction needs weights summing to 1 (got {sum(w):g}): "
                        "the combined reward is then sum_i w_i r_i")
    dev, alpha, gamma = policy.device, float(policy.alpha), float(policy.gamma)
    gen = torch.Generator(device=dev).manual_seed(seed)
    torch.manual_seed(seed)
    t = {k: torch.as_tensor(np.asarray(transitions[k], np.float32), device=dev) for k in ("obs", "act", "next_obs")}
    term = torch.as_tensor(np.asarray(transitions["terminated"], np.float32), device=dev).reshape(-1)
    n = t["obs"].shape[0]
    weights = torch.tensor(w, dtype=torch.float32, device=dev)
    with torch.no_grad():
        acts_next = sample_uniform_actions(n, samples, policy.act_dim, gen, dev)  # [N, M, A]
        per = states_per_chunk(samples)
        chunks = list(zip(t["next_obs"].split(per), acts_next.split(per), strict=True))
        q_next = torch.cat([policy.q_parts(o, a) for o, a in chunks], 1)
        y0 = correction_targets(q_next, weights, torch.zeros(n, samples, device=dev), alpha, gamma, term)
    scale = float(y0.abs().mean().clamp_min(1e-6))  # fit in units of the first targets' size
    net = CorrectionNetwork(policy.obs_dim, policy.act_dim, hidden, scale).to(dev)
    opt = torch.optim.Adam(net.net.parameters(), lr=lr)
    loss = y = torch.zeros(())
    for i in range(iterations):
        frozen = copy.deepcopy(net).requires_grad_(False)
        with torch.no_grad():
            c_next = torch.cat([frozen(o, a) for o, a in chunks])
            y = correction_targets(q_next, weights, c_next, alpha, gamma, term)
        for _ in range(steps_per_iteration):
            idx = torch.randint(0, n, (batch,), generator=gen, device=dev)
            loss = 0.5 * ((net(t["obs"][idx], t["act"][idx]) - y[idx]) / scale).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if progress is not None:
            progress(i + 1, float(loss.detach()) * scale**2)
    diag = {"transitions": n, "action_samples": samples, "iterations": iterations,
            "steps_per_iteration": steps_per_iteration, "first_target_mean": float(y0.mean()),
            "final_target_mean": float(y.mean()), "final_regression_loss": float(loss.detach()) * scale**2}
    return net.eval(), diag
