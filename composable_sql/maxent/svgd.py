"""RBF kernel with the median bandwidth heuristic and the SVGD direction (docs/design.md).

Shapes: B states, Kf fixed particles, Ku updated particles, D action dims.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor


def rbf_kernel(
    xs: Tensor, ys: Tensor, h_floor: float = 1e-3
) -> tuple[Tensor, Tensor, Tensor]:
    """k(x, y) = exp(-||x - y||^2 / h), h = median_{j,i} ||x_j - y_i||^2 / log(Kx), per state.

    The median of an even count is the lower middle value (``torch.median``; sorting
    for the mean of the two middles cost 3x more on CPU and changes h negligibly).

    xs: [B, Kx, D], ys: [B, Ky, D]. Returns
      kappa [B, Kx, Ky],
      grad_x kappa [B, Kx, Ky, D] = -2 (x_j - y_i) / h * kappa,
      h [B] (floored at h_floor; treated as a constant, not differentiated).
    """
    diff = xs.unsqueeze(2) - ys.unsqueeze(1)  # [B, Kx, Ky, D]
    dist_sq = diff.pow(2).sum(-1)  # [B, Kx, Ky]
    kx = xs.shape[1]
    med = dist_sq.detach().flatten(1).median(dim=1).values  # [B]
    h = (med / math.log(kx)).clamp_min(h_floor)
    kappa = torch.exp(-dist_sq / h[:, None, None])
    grad_x = -2.0 * diff / h[:, None, None, None] * kappa.unsqueeze(-1)
    return kappa, grad_x, h


def svgd_direction(
    fixed: Tensor, grad_log_p: Tensor, updated: Tensor, h_floor: float = 1e-3
) -> Tensor:
    """Stein variational direction for each updated particle a_i:

      phi(a_i) = mean_j [ k(a_j, a_i) grad_{a_j} log p(a_j) + grad_{a_j} k(a_j, a_i) ]

    fixed: [B, Kf, D] particles a_j; grad_log_p: [B, Kf, D] score at a_j;
    updated: [B, Ku, D] particles a_i. Returns [B, Ku, D].
    The first term pulls particles to high density, the second repels them.
    """
    kappa, grad_k, _ = rbf_kernel(fixed, updated, h_floor)
    drive = torch.einsum("bji,bjd->bid", kappa, grad_log_p)
    repulse = grad_k.sum(1)
    return (drive + repulse) / fixed.shape[1]


def svgd_surrogate_loss(direction: Tensor, updated: Tensor) -> Tensor:
    """Loss whose gradient w.r.t. sampler parameters phi is -E[phi(a_i) * d a_i / d phi].

    Minimising it moves each sampled particle a_i = f_phi(xi; s) along the SVGD
    direction (amortized SVGD, Liu & Wang; Haarnoja et al. 2017 eq. 13).
    direction and updated: [B, Ku, D]; mean over states and particles.
    """
    return -(direction.detach() * updated).sum(-1).mean()


def split_particles(particles: Tensor, update_ratio: float) -> tuple[Tensor, Tensor]:
    """Split [B, K, D] particles into (fixed [B, Kf, D], updated [B, Ku, D]).

    Ku = round(K * update_ratio), at least 1, and Kf = K - Ku at least 1
    (reference: half and half).
    """
    k = particles.shape[1]
    ku = min(max(1, int(round(k * update_ratio))), k - 1)
    return particles[:, : k - ku], particles[:, k - ku :]


def amortized_svgd_loss(
    sample: Callable[[Tensor], Tensor],
    xi: Tensor,
    log_p: Callable[[Tensor], Tensor],
    update_ratio: float = 0.5,
    h_floor: float = 1e-3,
) -> tuple[Tensor, Tensor]:
    """The sampler's amortized SVGD step, as a loss (docs/design.md).

    sample maps noise [B, k, D] to particles f_phi(xi; s) [B, k, D]; xi: [B, K, D].
    log_p maps fixed particles [B, Kf, D] to log p [B, Kf] (unnormalised, e.g. Q/alpha).
    The fixed set only supplies scores, so it is sampled without an autograd graph; the
    updated set carries the gradient to phi. Returns (loss, direction [B, Ku, D]).
    """
    xi_fixed, xi_updated = split_particles(xi, update_ratio)
    with torch.no_grad():
        fixed = sample(xi_fixed)
    updated = sample(xi_updated)
    fixed.requires_grad_(True)
    (grad_log_p,) = torch.autograd.grad(log_p(fixed).sum(), fixed)
    direction = svgd_direction(fixed.detach(), grad_log_p, updated.detach(), h_floor)
    assert direction.shape == updated.shape, (direction.shape, updated.shape)
    return svgd_surrogate_loss(direction, updated), direction


def energy_sampler_loss(
    policy,
    obs: Tensor,
    n_particles: int,
    generator: torch.Generator | None,
    update_ratio: float = 0.5,
    h_floor: float = 1e-3,
    squash_correction: bool = True,
) -> tuple[Tensor, Tensor]:
    """Amortized SVGD of ``policy.sampler`` toward pi ∝ exp(policy.q_value / policy.alpha).

    log p(a) = Q(s, a) / alpha (+ sum_d log(1 - a_d^2), the tanh log-Jacobian the
    reference adds; ``squash_correction``). obs: [B, S]; K = n_particles per state.
    Used by soft Q-learning and by the composed-policy sampler fit alike.
    """
    xi = policy.noise((obs.shape[0], n_particles), generator)

    def log_p(a: Tensor) -> Tensor:
        out = policy.q_value(obs, a) / policy.alpha  # a composed policy's Q_Sigma (- C if corrected)
        if squash_correction:
            out = out + torch.log1p(-a.pow(2) + 1e-6).sum(-1)
        return out

    return amortized_svgd_loss(lambda z: policy.sampler(obs, z), xi, log_p, update_ratio, h_floor)
