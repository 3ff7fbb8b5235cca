"""Figures: the multigoal picture of the Soft Q-Learning paper (Fig. 1)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from composable_sql.evaluation import rollout  # noqa: E402

Q_STATES = ((-2.5, 0.0), (0.0, 0.0), (2.5, 2.5))


def plot_multigoal(policy, env, output: str | Path, episodes: int = 100, seed: int = 0) -> Path:
    """Left: ``episodes`` stochastic trajectories from the origin over the goal map.
    Right: Q(s, .) over the action box at (-2.5, 0), (0, 0), (2.5, 2.5), with 100
    sampler particles on top (the paper expects unimodal, spread, bimodal).
    """
    base = env.unwrapped
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.6), gridspec_kw={"width_ratios": [1.25, 1, 1, 1]})
    ax = axes[0]
    xs = np.linspace(-base.bound, base.bound, 200)
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx, gy], -1)
    cost = np.min(((pts[:, :, None, :] - base.goals) ** 2).sum(-1), axis=-1)
    ax.contourf(gx, gy, -cost, levels=30, cmap="Greys_r", alpha=0.7)
    roll = rollout(policy, env, episodes, seed, keep_paths=True)
    for path in roll.paths:
        ax.plot(path[:, 0], path[:, 1], "b-", lw=0.7, alpha=0.6)
    for g in base.goals:
        ax.add_patch(plt.Circle(g, base.goal_radius, color="red", fill=False, lw=1.5))
    counts = {}
    for info in roll.final_infos:
        counts[info.get("goal", -1)] = counts.get(info.get("goal", -1), 0) + 1
    reached = sum(1 for g in counts if g >= 0)
    ax.set_title(f"{episodes} rollouts: {reached} goals reached")
    ax.set_xlim(-base.bound, base.bound)
    ax.set_ylim(-base.bound, base.bound)
    ax.set_aspect("equal")
    for s in Q_STATES:
        ax.plot(*s, "k*", ms=10)

    grid = np.linspace(-1, 1, 81, dtype=np.float32)
    dev = policy.device
    ax_grid = torch.as_tensor(np.stack(np.meshgrid(grid, grid), -1).reshape(1, -1, 2), device=dev)
    gen = torch.Generator(device=dev).manual_seed(seed)
    with torch.no_grad():
        for ax, s in zip(axes[1:], Q_STATES, strict=True):
            obs = torch.tensor([s], dtype=torch.float32, device=dev)
            q = policy.q_value(obs, ax_grid).reshape(len(grid), len(grid)).cpu().numpy()
            parts = policy.sample(obs, 100, gen)[0].cpu().numpy()
            cs = ax.contourf(grid, grid, q, levels=30, cmap="viridis")
            fig.colorbar(cs, ax=ax, fraction=0.046)
            ax.scatter(parts[:, 0], parts[:, 1], s=6, c="red", alpha=0.8)
            ax.set_title(f"Q(s={s}, a) and sampler particles")
            ax.set_xlabel("a_x")
            ax.set_ylabel("a_y")
            ax.set_aspect("equal")
    return save_figure(fig, output, dpi=90)


def save_figure(fig, output: str | Path, dpi: int = 90) -> Path:
    """Lay out, write a PNG (creating its folder) and close the figure."""
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=dpi)
    plt.close(fig)
    return output
