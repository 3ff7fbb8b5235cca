import math

import numpy as np
import torch

from composable_sql.maxent.svgd import amortized_svgd_loss, rbf_kernel, split_particles, svgd_direction
from composable_sql.models.networks import Sampler


def numpy_svgd(fixed, score, updated):
    """Direct loops over states and particles: kernel, lower-median bandwidth, direction."""
    b, kf, d = fixed.shape
    ku = updated.shape[1]
    out = np.zeros_like(updated)
    hs = []
    for s in range(b):
        d2 = np.array([[np.sum((fixed[s, j] - updated[s, i]) ** 2) for i in range(ku)] for j in range(kf)])
        flat = np.sort(d2.ravel())
        h = max(flat[(flat.size - 1) // 2] / math.log(kf), 1e-3)
        hs.append(h)
        for i in range(ku):
            acc = np.zeros(d)
            for j in range(kf):
                k = math.exp(-d2[j, i] / h)
                acc += k * score[s, j] + (-2.0 * (fixed[s, j] - updated[s, i]) / h * k)
            out[s, i] = acc / kf
    return out, np.array(hs)


def test_kernel_bandwidth_and_direction_equal_numpy_loops():
    rng = np.random.default_rng(0)
    fixed = rng.uniform(-1, 1, (3, 5, 2))
    updated = rng.uniform(-1, 1, (3, 4, 2))
    score = rng.normal(size=(3, 5, 2))
    want, want_h = numpy_svgd(fixed, score, updated)
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    kappa, grad_k, h = rbf_kernel(t(fixed), t(updated))
    np.testing.assert_allclose(h.numpy(), want_h, rtol=1e-10)
    d2 = ((fixed[:, :, None] - updated[:, None]) ** 2).sum(-1)
    np.testing.assert_allclose(kappa.numpy(), np.exp(-d2 / want_h[:, None, None]), rtol=1e-10)
    got = svgd_direction(t(fixed), t(score), t(updated)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_split_particles_half_and_half():
    f, u = split_particles(torch.zeros(2, 16, 3), 0.5)
    assert f.shape == (2, 8, 3) and u.shape == (2, 8, 3)
    f, u = split_particles(torch.zeros(2, 3, 1), 0.9)
    assert f.shape[1] >= 1 and u.shape[1] >= 1


def fit_sampler(log_p, steps=1000, k=32, seed=0):
    torch.manual_seed(seed)
    sampler = Sampler(1, 1, (64, 64))
    opt = torch.optim.Adam(sampler.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(16, 1)
    for _ in range(steps):
        xi = torch.randn(16, k, 1, generator=gen)
        loss, _ = amortized_svgd_loss(lambda z: sampler(obs, z), xi, lambda a: log_p(a[..., 0]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return sampler(torch.zeros(1, 1), torch.randn(1, 4000, 1, generator=gen))[0, :, 0].numpy()


def test_amortized_svgd_sampler_splits_between_two_modes():
    # equal mixture of N(-0.5, 0.25^2) and N(0.5, 0.25^2): bimodal (separation 4 sigma).
    # (Much narrower modes, sigma 0.12, collapse onto one mode for some seeds: the
    # median-bandwidth kernel only repels locally; the multigoal task's modes are broad.)
    def log_p(a):
        return torch.logaddexp(-0.5 * ((a + 0.5) / 0.25) ** 2, -0.5 * ((a - 0.5) / 0.25) ** 2)

    samples = fit_sampler(log_p, steps=1000)
    frac_left = np.mean(samples < 0)
    assert 0.35 <= frac_left <= 0.65, frac_left
    # bimodal, not one broad lump: less mass at the saddle than at a mode (exact: 0.047 vs 0.155)
    assert np.mean(np.abs(samples) < 0.1) < 0.6 * np.mean(np.abs(samples - 0.5) < 0.1)


def test_amortized_svgd_sampler_matches_gaussian_width():
    mu, sigma = 0.2, 0.15
    samples = fit_sampler(lambda a: -0.5 * ((a - mu) / sigma) ** 2)
    assert abs(samples.mean() - mu) < 0.05
    assert 0.7 * sigma < samples.std() < 1.3 * sigma, samples.std()
