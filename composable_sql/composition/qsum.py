"""Composition by Q-addition (Haarnoja et al. 2018, "Composable Deep RL for Robotic Manipulation"; docs/compose.md).

For constituents with soft Q-functions Q_i (rewards r_i) and weights w_i,
  Q_Sigma(s, a) = sum_i w_i Q_i(s, a),   pi_Sigma(a|s) ∝ exp(Q_Sigma(s, a) / alpha),
which is the policy of the combined reward r_C = sum_i w_i r_i up to the bound of
``composition.bounds`` / ``maxent.divergence``. Weights default to the mean 1/n (the paper); (1, 1) is
the reference code's plain sum (the same policy as the mean at alpha / 2).

- continuous: :class:`ComposedPolicy` holds the frozen constituent Q-networks and its own
  amortized sampler, fitted by :func:`fit_composed_sampler` to exp(Q_Sigma / alpha) on stored
  replay states, with no environment interaction;
- discrete: :class:`ComposedTabularPolicy` is exact, pi_Sigma = softmax(Q_Sigma / alpha) from the
  constituents' tables.

Both are registered with ``policy_io`` so a composed entry loads from its own folder alone.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from composable_sql.composition.correction import CorrectionNetwork, fit_correction
from composable_sql.errors import CsqlError
from composable_sql.maxent.svgd import energy_sampler_loss
from composable_sql.models.discrete_policies import DiscreteEnergyPolicy, TabularPolicy
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.models.networks import QNetwork, Sampler
from composable_sql.models.networks import fused_adam_ok as _fused
from composable_sql.storage.policy_folder import register_policy_class


# --------------------------------------------------------------------------- weights and compatibility
def resolve_weights(n: int, weights: Sequence[float] | None) -> list[float]:
    """The composition weights: None -> the mean [1/n] * n (paper); else n finite, non-negative floats."""
    if n < 2:
        raise CsqlError(f"composition needs at least two constituents (got {n})")
    if weights is None:
        return [1.0 / n] * n
    w = [float(x) for x in weights]
    if len(w) != n:
        raise CsqlError(f"got {len(w)} weights for {n} constituents; give one weight per constituent")
    if not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) == 0:
        raise CsqlError(f"weights must be finite, non-negative and not all zero (got {w})")
    if max(w) > MAX_WEIGHT:
        raise CsqlError(f"weights must be at most {MAX_WEIGHT:g} (got {max(w):g}): w * Q overflows float32 long "
                        "before that matters (only the ratios and alpha / sum(w) shape the policy)")
    return w


MAX_WEIGHT = 1e6


def parse_weights(text: str | None) -> list[float] | None:
    """``"0.5,0.5"`` -> [0.5, 0.5]; None -> None (the mean); a clear error for anything else."""
    if text is None or text == "":
        return None
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise CsqlError(f"must be comma-separated numbers, e.g. 0.5,0.5 (got {text!r})", field="weights") from None


COMPATIBLE_FIELDS = ("action", "observation_space", "action_space", "alpha", "gamma")
"""Card fields that must agree between constituents (docs/compose.md: shared spaces, alpha, gamma, kind)."""


def check_compatible(cards: Sequence[dict], names: Sequence[str] | None = None) -> None:
    """Refuse a composition whose constituents differ in kind, spaces, alpha or gamma.

    cards: the constituents' registry cards; names: how to call them in the message (default
    the card's ``name`` or its position). Raises a CsqlError naming the field, both values and
    both entries; also refuses DDPG and hard Q-learning entries (alpha 0: a hard Q, not a soft one).
    """
    names = list(names) if names is not None else [str(c.get("name", f"#{i + 1}")) for i, c in enumerate(cards)]
    for name, card in zip(names, cards, strict=True):
        if card.get("algo") in ("ddpg", "q-learning") or not float(card.get("alpha") or 0.0) > 0:
            raise CsqlError(
                f"cannot compose {name}: it was trained with {card.get('algo')} (alpha {card.get('alpha')}), "
                "whose Q is not a soft Q-function"
            )
        for key in COMPATIBLE_FIELDS:
            if card.get(key) is None:
                raise CsqlError(f"cannot compose {name}: its card has no {key}")
    first, ref = cards[0], names[0]
    for name, card in zip(names[1:], cards[1:], strict=True):
        for key in COMPATIBLE_FIELDS:
            a, b = first[key], card[key]
            same = math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=0.0) if key in ("alpha", "gamma") else a == b
            if not same:
                label = {"action": "kind (continuous/discrete actions)"}.get(key, key.replace("_", " "))
                raise CsqlError(
                    f"cannot compose {ref} and {name}: {label} differs ({_short(a)} in {ref}, {_short(b)} in {name}); "
                    "constituents must share observation and action spaces, alpha, gamma and kind"
                )


def _short(v) -> str:
    s = str(v)
    return s if len(s) <= 80 else s[:77] + "..."


# --------------------------------------------------------------------------- continuous
class WeightedQSum(nn.Module):
    """Q_Sigma(s, a) = sum_i w_i Q_i(s, a) over frozen constituent Q-networks (reward units).

    forward(obs [B, S], act [B, A] or [B, K, A]) -> [B] or [B, K]; parts(...) -> [n, B(, K)].
    """

    def __init__(self, qs: Sequence[nn.Module], weights: Sequence[float]):
        super().__init__()
        if len(qs) != len(weights):
            raise ValueError(f"{len(qs)} Q-networks but {len(weights)} weights")
        self.parts_q = nn.ModuleList(qs).requires_grad_(False)
        self.weights = tuple(float(w) for w in weights)

    def parts(self, obs: Tensor, act: Tensor) -> Tensor:
        return torch.stack([q(obs, act) for q in self.parts_q])

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        out = self.weights[0] * self.parts_q[0](obs, act)
        for w, q in zip(self.weights[1:], self.parts_q[1:], strict=True):
            out = out + w * q(obs, act)
        return out


class ComposedPolicy(EnergyPolicy):
    """pi_Sigma ∝ exp(Q_Sigma / alpha): frozen constituent Qs (``q`` is a :class:`WeightedQSum`) + a sampler.

    Same interface as :class:`EnergyPolicy` (act, sample, q_value, soft_value, spec, device);
    ``q_parts`` gives the constituents' Q_i, for the bounds. ``proposals`` are frozen copies of
    the constituents' own samplers (hidden sizes ``proposal_hidden``): greedy acting
    (``act(..., greedy=N)``) ranks N particles of the composed sampler and N of each proposal by
    Q_Sigma, i.e. it picks, among actions some constituent (or the composed sampler) would take,
    the one the sum of Q-functions values most (zero env steps; no fitting needed for them).
    ``correction`` (optional, hidden sizes ``correction_hidden``): a fitted divergence correction C
    (``composable_sql.composition.correction``, :func:`add_correction`); when present the energy is
    Q_Sigma - C (``q_value``: acting, greedy ranking, sampler fit, soft value), while ``q_parts``
    and the bounds keep the constituents' Q_i.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        q_hidden: Sequence[Sequence[int]],
        weights: Sequence[float],
        alpha: float,
        gamma: float,
        sampler_hidden: Sequence[int],
        noise_scale: float = 1.0,
        proposal_hidden: Sequence[Sequence[int]] = (),
        correction_hidden: Sequence[int] = (),
    ):
        super().__init__(obs_dim, act_dim, tuple(q_hidden[0]), alpha, gamma, noise_scale, tuple(sampler_hidden))
        self.q_hidden = [list(h) for h in q_hidden]
        self.weights = [float(w) for w in weights]
        self.q = WeightedQSum([QNetwork(obs_dim, act_dim, h) for h in self.q_hidden], self.weights)
        self.proposal_hidden = [list(h) for h in proposal_hidden]
        self.proposals = nn.ModuleList(Sampler(obs_dim, act_dim, h) for h in self.proposal_hidden)
        self.proposals.requires_grad_(False)
        self.correction_hidden = [int(h) for h in correction_hidden]
        self.correction = (
            CorrectionNetwork(obs_dim, act_dim, tuple(self.correction_hidden)).requires_grad_(False)
            if self.correction_hidden else None
        )

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        """The energy: Q_Sigma(s, a), minus the divergence correction C(s, a) when one is fitted."""
        q = self.q(obs, act)
        return q if self.correction is None else q - self.correction(obs, act)

    def candidates(self, obs: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """n particles of the composed sampler and n of each constituent's sampler: [B, S] -> [B, n (1 + P), A].

        The proposals draw xi ~ N(0, I) (a parent's noise bank or noise scale is not kept with its sampler).
        """
        own = self.sample(obs, n, generator)
        xi = [torch.randn(obs.shape[0], n, self.act_dim, generator=generator, device=self.device)
              for _ in self.proposals]
        return torch.cat([own, *(s(obs, x) for s, x in zip(self.proposals, xi, strict=True))], dim=1)

    @property
    def n_parts(self) -> int:
        return len(self.weights)

    def q_parts(self, obs: Tensor, act: Tensor) -> Tensor:
        """Constituent Q_i(s, a): obs [B, S], act [B, K, A] -> [n, B, K] (reward units)."""
        return self.q.parts(obs, act)

    def spec(self) -> dict:
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "q_hidden": self.q_hidden,
            "weights": self.weights,
            "alpha": self.alpha,
            "gamma": self.gamma,
            "sampler_hidden": list(self.sampler_hidden),
            "noise_scale": self.noise_scale,
            "proposal_hidden": self.proposal_hidden,
            "correction_hidden": self.correction_hidden,
        }


def _continuous_parts(policy: nn.Module) -> list[tuple[nn.Module, float]]:
    """(Q-network, weight) leaves of a constituent: an EnergyPolicy is one leaf, a composed one its parts."""
    if isinstance(policy, ComposedPolicy):
        return list(zip(policy.q.parts_q, policy.weights, strict=True))
    if isinstance(policy, EnergyPolicy):
        return [(policy.q, 1.0)]
    raise CsqlError(f"cannot compose a {type(policy).__name__} with continuous policies")


def compose_continuous(
    policies: Sequence[nn.Module],
    weights: Sequence[float] | None = None,
    sampler_hidden: Sequence[int] | None = None,
    warm_start: int | None = None,
    seed: int = 0,
) -> ComposedPolicy:
    """A ComposedPolicy from loaded constituents (their Q-networks copied and frozen).

    A composed constituent is flattened into its own parts (weights multiplied), so the result
    is always a weighted sum of trained leaves (a constituent's divergence correction C is not carried
    over). The sampler is fresh (seeded), or a copy of
    constituent ``warm_start``'s sampler (index into ``policies``; its layer sizes are used).
    """
    w = resolve_weights(len(policies), weights)
    leaves = [(q, wi * wq) for p, wi in zip(policies, w, strict=True) for q, wq in _continuous_parts(p)]
    if max(wq for _, wq in leaves) > MAX_WEIGHT:  # nested compositions multiply their weights
        raise CsqlError(f"the flattened leaf weights reach {max(wq for _, wq in leaves):g} > {MAX_WEIGHT:g} "
                        "(weights of composed parents multiply); use smaller weights")
    proposals = [s for p in policies for s in _proposal_samplers(p)]
    first = policies[0]
    if warm_start is not None:
        sampler_hidden = policies[warm_start].sampler_hidden
    torch.manual_seed(seed)
    composed = ComposedPolicy(
        first.obs_dim,
        first.act_dim,
        [_hidden_of(q) for q, _ in leaves],
        [wq for _, wq in leaves],
        first.alpha,
        first.gamma,
        tuple(sampler_hidden or first.sampler_hidden),
        proposal_hidden=[_hidden_of(sm) for sm in proposals],
    ).to(first.device)
    for target, (q, _) in zip(composed.q.parts_q, leaves, strict=True):
        target.load_state_dict(q.state_dict())
    for target, sm in zip(composed.proposals, proposals, strict=True):
        target.load_state_dict(sm.state_dict())
    if warm_start is not None:
        composed.sampler.load_state_dict(policies[warm_start].sampler.state_dict())
    return composed


def _proposal_samplers(policy: nn.Module) -> list[nn.Module]:
    """A constituent's samplers for greedy proposals: its own, or a composed one's proposals (flattened)."""
    if isinstance(policy, ComposedPolicy):
        return list(policy.proposals) or [policy.sampler]
    return [policy.sampler]


def _hidden_of(q: QNetwork | Sampler) -> list[int]:
    """Hidden layer sizes of a QNetwork or Sampler (their PairMLP: state_in, body Linear layers)."""
    sizes = [q.net.state_in.out_features]
    sizes += [m.out_features for m in q.net.body if isinstance(m, nn.Linear)]
    return sizes


@dataclass
class FitResult:
    """What :func:`fit_composed_sampler` did: gradient steps, wall time and a loss curve."""

    steps: int
    wall_s: float
    curve: list[dict] = field(default_factory=list)
    """Every ``log_every`` steps: step and the mean SVGD direction norm (-> small as the fit settles)."""


def fit_composed_sampler(
    policy: ComposedPolicy,
    states: np.ndarray | Tensor,
    steps: int,
    batch: int = 128,
    kernel_particles: int = 16,
    update_ratio: float = 0.5,
    lr: float = 3e-4,
    h_floor: float = 1e-3,
    squash_correction: bool = True,
    seed: int = 0,
    log_every: int = 50,
    progress: Callable[[int, dict], None] | None = None,
) -> FitResult:
    """Fit ``policy.sampler`` to pi_Sigma ∝ exp(E / alpha), E = ``policy.q_value`` (Q_Sigma, or Q_Sigma - C when
    corrected), by amortized SVGD (docs/design.md; paper §4).

    No environment interaction: each step draws ``batch`` states uniformly from ``states``
    ([N, S], the union of the constituents' stored replay states), K = ``kernel_particles``
    sampler particles per state, and takes one Adam step on
    :func:`composable_sql.maxent.svgd.amortized_svgd_loss` with log p = E / alpha
    (+ sum_d log(1 - a_d^2) if ``squash_correction``, the reference's choice, also used in training).
    The Q-networks stay frozen. Returns a :class:`FitResult`.
    """
    if steps < 0:
        raise CsqlError(f"must be >= 0 (got {steps})", field="steps")
    dev = policy.device
    obs_all = torch.as_tensor(np.asarray(states, np.float32), device=dev).reshape(-1, policy.obs_dim)
    if obs_all.shape[0] == 0 and steps > 0:
        raise CsqlError("no replay states to fit the composed sampler on (the constituents stored none)")
    gen = torch.Generator(device=dev).manual_seed(seed)
    opt = torch.optim.Adam(policy.sampler.parameters(), lr=lr, fused=_fused(dev))

    result, t0 = FitResult(steps=0, wall_s=0.0), time.perf_counter()
    policy.train()
    for step in range(1, steps + 1):
        idx = torch.randint(0, obs_all.shape[0], (batch,), generator=gen, device=dev)
        obs = obs_all[idx]
        # E / alpha is the energy: policy.q_value is the weighted sum of the frozen constituents (- C if corrected)
        loss, direction = energy_sampler_loss(
            policy, obs, kernel_particles, gen, update_ratio, h_floor, squash_correction
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % log_every == 0 or step == steps:
            row = {"step": step, "direction_norm": float(direction.norm(dim=-1).mean())}
            result.curve.append(row)
            if progress is not None:
                progress(step, row)
    policy.eval()
    result.steps, result.wall_s = steps, time.perf_counter() - t0
    return result


def add_correction(
    policy: ComposedPolicy,
    transitions: dict[str, np.ndarray],
    seed: int = 0,
    hidden: Sequence[int] = (64, 64),
    **kwargs,
) -> dict:
    """Fit the divergence correction C of ``policy`` on stored transitions and attach it (in place).

    After this the policy's energy is Q_Sigma - C (``composable_sql.composition.correction``: the exact optimal
    soft Q of the combined reward when the Q_i are optimal and the data cover the states). Zero env
    steps; refit the sampler afterwards (``fit_composed_sampler``) to act sampled from the corrected
    energy. ``kwargs`` go to :func:`composable_sql.composition.correction.fit_correction`. Returns its diagnostics.
    """
    if not isinstance(policy, ComposedPolicy):
        raise CsqlError(f"a divergence correction needs a continuous composed policy, not {type(policy).__name__}")
    if not transitions or len(transitions.get("obs", ())) == 0:
        raise CsqlError("no stored transitions to fit the divergence correction on (the constituents stored none)")
    net, diag = fit_correction(policy, transitions, hidden=tuple(hidden), seed=seed, **kwargs)
    policy.correction = net.requires_grad_(False).to(policy.device)
    policy.correction_hidden = [int(h) for h in hidden]
    return diag


# --------------------------------------------------------------------------- discrete (exact)
class ComposedTabularPolicy(TabularPolicy):
    """Exact composed discrete policy: q = sum_i w_i q_parts[i], pi = softmax(q / alpha) (greedy at 0).

    Buffers: q_parts [n, S, A] (the constituents' tables, float64) and q [S, A]; reward units.
    """

    may_hold_neg_inf = ("q", "q_parts")

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        alpha: float,
        gamma: float,
        weights: Sequence[float],
        q_parts: np.ndarray | None = None,
    ):
        super().__init__(n_states, n_actions, alpha, gamma)
        self.weights = [float(w) for w in weights]
        parts = torch.zeros(len(self.weights), n_states, n_actions, dtype=torch.float64)
        if q_parts is not None:
            parts = torch.as_tensor(np.asarray(q_parts, np.float64)).clone()
            assert parts.shape == (len(self.weights), n_states, n_actions), parts.shape
        self.register_buffer("q_parts", parts)
        w = torch.tensor(self.weights, dtype=torch.float64)
        self.q.copy_(torch.einsum("n,nsa->sa", w, parts))

    def spec(self) -> dict:
        return {**super().spec(), "weights": self.weights}


def _discrete_parts(policy: nn.Module) -> list[tuple[np.ndarray, float]]:
    if isinstance(policy, ComposedTabularPolicy):
        return [(q.cpu().numpy(), w) for q, w in zip(policy.q_parts, policy.weights, strict=True)]
    if isinstance(policy, DiscreteEnergyPolicy):
        with torch.no_grad():
            table = policy.q_values(torch.arange(policy.n_states, device=policy.device))
        return [(table.double().cpu().numpy(), 1.0)]
    raise CsqlError(f"cannot compose a {type(policy).__name__} with discrete policies")


def compose_discrete(policies: Sequence[nn.Module], weights: Sequence[float] | None = None) -> ComposedTabularPolicy:
    """The exact composed policy of discrete constituents (tables evaluated on every cell; composed ones flattened)."""
    w = resolve_weights(len(policies), weights)
    leaves = [(q, wi * wq) for p, wi in zip(policies, w, strict=True) for q, wq in _discrete_parts(p)]
    first = policies[0]
    return ComposedTabularPolicy(
        first.n_states, first.n_actions, first.alpha, first.gamma,
        [wq for _, wq in leaves], np.stack([q for q, _ in leaves]),
    )


def compose(policies: Sequence[nn.Module], weights: Sequence[float] | None = None, **kwargs) -> nn.Module:
    """Compose loaded constituents: discrete ones exactly, continuous ones with a fresh (or warm) sampler."""
    if all(isinstance(p, DiscreteEnergyPolicy) for p in policies):
        return compose_discrete(policies, weights)
    if all(isinstance(p, EnergyPolicy) for p in policies):
        return compose_continuous(policies, weights, **kwargs)
    raise CsqlError("cannot compose continuous and discrete policies together")


def clone_policy(policy: nn.Module) -> nn.Module:
    """A deep copy (to fit samplers from the same start several times)."""
    return copy.deepcopy(policy)


register_policy_class("ComposedPolicy", lambda spec: ComposedPolicy(**spec))
register_policy_class("ComposedTabularPolicy", lambda spec: ComposedTabularPolicy(**spec))
