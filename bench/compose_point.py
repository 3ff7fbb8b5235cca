"""Benchmark: composed policies vs policies trained from scratch on the combined reward (issue 4).

Continuous part, per seed (``tasks/point.py``, shared 2-D point dynamics, alpha 1, gamma 0.9):
  1. train the constituents ``point-reach-left`` (x = -5), ``point-reach-up`` (y = +5) and
     ``point-avoid-disc`` with soft Q-learning, ``--steps`` env steps each;
  2. compose L+U and L+U+A (mean weights) and fit the composed sampler on the union of the
     constituents' stored replay states, with no env steps, from a fresh sampler ("cold", the
     paper) and from the first constituent's sampler ("warm"); final distance recorded after
     0, 50, 100, 200, 300, 600 fit steps (cumulative);
  3. train from scratch on the combined tasks ``point-reach-left+point-reach-up`` and
     ``point-reach-left+point-reach-up+point-avoid-disc`` with the same budget;
  4. evaluate every policy on its combined task (50 episodes, sampled actions): final distance
     to (-5, 5) and, with the disc, the fraction of episodes entering it;
  5. bounds of L+U (``composition.bounds.bound_report``, reward units) next to the measured gap:
     Q_Sigma - Q_scratch at start states with a ~ pi_Sigma (Q_scratch standing in for Q*_C), and the
     discounted-return difference J_scratch - J_composed.
Goal: composed final distance within 20% of scratch, with <= 10% of scratch's gradient steps.

Tabular part: ``maze-two-routes`` split into its two declared reward terms (step_cost, goal_reward);
constituent i has reward 2 * term_i, so the mean of the two is the maze's own reward; exact
Q*_C, Q_Sigma and both bounds from ``composable_sql.maxent.divergence.tabular_bounds`` at several alphas.

Writes ``bench/results/compose_point.json`` and ``bench/results/compose_point.png``.
  python bench/compose_point.py                    # the full run (5 seeds, ~15 min at 1 thread)
  python bench/compose_point.py --seeds 1 --steps 1500 --out /tmp/cp   # a quick look
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import command, machine  # noqa: E402
from composable_sql.composition.bounds import bound_report  # noqa: E402
from composable_sql.composition.qsum import compose, fit_composed_sampler  # noqa: E402
from composable_sql.evaluation import rollout  # noqa: E402
from composable_sql.maxent.divergence import tabular_bounds  # noqa: E402
from composable_sql.maxent.soft_value import sample_uniform_actions, soft_value_importance, uniform_log_prob  # noqa: E402
from composable_sql.tasks import make_env  # noqa: E402
from composable_sql.tasks.point import DISC_CENTER, DISC_RADIUS, TARGET_X, TARGET_Y  # noqa: E402
from composable_sql.training.algos import train_on_task  # noqa: E402

LEFT, UP, AVOID = "point-reach-left", "point-reach-up", "point-avoid-disc"
PAIRS = {"L+U": (LEFT, UP), "L+U+A": (LEFT, UP, AVOID)}
FIT_CHECKPOINTS = (0, 50, 100, 200, 300, 600)
MAIN_FIT = 300
EVAL_EPISODES = 50
CURVE_EPISODES = 20
TARGET = np.array([TARGET_X, TARGET_Y])


def evaluate(policy, task: str, episodes: int, seed: int, gamma: float) -> dict:
    """Final distance to (-5, 5), disc entries, return and discounted return on ``task`` (sampled actions).

    ``evaluation.rollout`` with this benchmark's own seeds: action noise from ``10_000 + seed``, episode i reset
    with ``30_000 + 1000 * seed + i``; the discounted return is summed step by step in its ``on_step`` hook.
    """
    disc_rets: list[float] = []
    disc = 1.0

    def discount(episode: int, obs, action, reward: float, info: dict) -> None:
        nonlocal disc
        if episode == len(disc_rets):  # the episode's first step
            disc_rets.append(0.0)
            disc = 1.0
        disc_rets[episode] += disc * reward
        disc *= gamma

    r = rollout(policy, make_env(task), episodes, 10_000 + seed, keep_paths=True,
                reset_seed=lambda i: 30_000 + 1000 * seed + i, on_step=discount)
    paths = r.paths
    final = np.array([p[-1] for p in paths])
    entered = [bool((np.linalg.norm(p[1:] - DISC_CENTER, axis=1) < DISC_RADIUS).any()) for p in paths]
    return {"final_distance": float(np.linalg.norm(final - TARGET, axis=1).mean()),
            "disc_entered": float(np.mean(entered)), "mean_return": float(np.mean(r.returns)),
            "discounted_return": float(np.mean(disc_rets)), "paths": paths}


def measured_q_gap(composed, scratch, task: str, seed: int) -> dict:
    """E_{s0, a ~ pi_Sigma}[Q_Sigma - Q_scratch] and V_Sigma - V_scratch at start states (reward units)."""
    env = make_env(task)
    s0 = torch.as_tensor(np.stack([env.reset(seed=40_000 + i)[0] for i in range(64)]), dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        acts = composed.sample(s0, 64, gen)
        q_gap = (composed.q_value(s0, acts) - scratch.q_value(s0, acts)).mean()
        u = sample_uniform_actions(64, 4096, 2, gen, s0.device)
        lq = uniform_log_prob(2)
        v_c = soft_value_importance(composed.q_value(s0, u), composed.alpha, lq)
        v_s = soft_value_importance(scratch.q_value(s0, u), scratch.alpha, lq)
    return {"q_sigma_minus_q_scratch_on_pi": float(q_gap), "v_sigma_minus_v_scratch": float((v_c - v_s).mean())}


def fit_curve(parts, warm: int | None, states, task, seed, gamma) -> tuple[list[dict], object]:
    policy = compose(parts, warm_start=warm, seed=seed)
    rows, done, wall = [], 0, 0.0
    for k in FIT_CHECKPOINTS:
        res = fit_composed_sampler(policy, states, k - done, batch=128, kernel_particles=16, lr=1e-3, seed=seed + k)
        done, wall = k, wall + res.wall_s
        ev = evaluate(policy, task, EVAL_EPISODES if k == MAIN_FIT else CURVE_EPISODES, seed, gamma)
        rows.append({"fit_steps": k, "fit_wall_s": wall, **{a: b for a, b in ev.items() if a != "paths"}})
        if k == MAIN_FIT:
            main_paths = ev["paths"]
    return rows, (policy, main_paths)


def run_seed(seed: int, steps: int, log) -> dict:
    torch.manual_seed(seed)
    trained, t_train = {}, {}
    for task in (LEFT, UP, AVOID, *("+".join(p) for p in PAIRS.values())):
        t0 = time.perf_counter()
        trained[task] = train_on_task(task, steps=steps, seed=seed)
        t_train[task] = time.perf_counter() - t0
        log(f"  seed {seed} trained {task} in {t_train[task]:.0f} s")
    gamma = trained[LEFT].policy.gamma
    grad_steps = {t: int(max(0, o.result.steps - o.train_config.learning_starts + 1) * o.train_config.updates_per_step)
                  for t, o in trained.items()}
    out: dict = {"seed": seed, "train_wall_s": t_train, "scratch_gradient_steps": grad_steps, "pairs": {}}
    paths = {t: evaluate(trained[t].policy, t, 20, seed, gamma)["paths"] for t in (LEFT, UP, AVOID)}
    for label, names in PAIRS.items():
        task = "+".join(names)
        parts = [trained[n].policy for n in names]
        states = np.concatenate([trained[n].replay_states for n in names])
        scratch = trained[task].policy
        ev_s = evaluate(scratch, task, EVAL_EPISODES, seed, gamma)
        row = {"task": task, "scratch": {k: v for k, v in ev_s.items() if k != "paths"}}
        paths[f"{label} scratch"] = ev_s["paths"]
        for variant, warm in (("cold", None), ("warm", 0)):
            curve, (policy, main_paths) = fit_curve(parts, warm, states, task, seed, gamma)
            row[f"composed_{variant}"] = {"curve": curve, **next(r for r in curve if r["fit_steps"] == MAIN_FIT)}
            paths[f"{label} composed ({variant})"] = main_paths
            if variant == "cold":
                cold_policy = policy
        t0 = time.perf_counter()
        trans = {k: np.concatenate([trained[n].replay_transitions[k] for n in names])
                 for k in ("obs", "act", "next_obs", "terminated")}
        s0 = np.stack([make_env(task).reset(seed=40_000 + i)[0] for i in range(64)]).astype(np.float32)
        row["bounds"] = bound_report(cold_policy, trans, states, s0, seed=seed)
        row["bounds_wall_s"] = time.perf_counter() - t0
        row["measured"] = {**measured_q_gap(cold_policy, scratch, task, seed),
                           "discounted_return_scratch_minus_composed":
                               row["scratch"]["discounted_return"] - row["composed_cold"]["discounted_return"]}
        out["pairs"][label] = row
        log(f"  seed {seed} {label}: scratch {row['scratch']['final_distance']:.3f}, composed cold "
            f"{row['composed_cold']['final_distance']:.3f}, warm {row['composed_warm']['final_distance']:.3f}")
    out["_paths"] = paths
    return out


def tabular_part() -> list[dict]:
    """maze-two-routes split into its declared terms: exact Q*_C, Q_Sigma and both bounds."""
    env = make_env("maze-two-routes").unwrapped
    rows = []
    for alpha in (0.01, 0.1, 0.3):
        gamma = 0.95
        P, R = env.mdp(alpha)
        n_s, n_a = R.shape
        absorbing = np.all(np.isclose(P[np.arange(n_s), :, np.arange(n_s)], 1.0), axis=1)[:, None]  # [S, 1]
        stay = -alpha * np.log(n_a)  # absorbing cells' reward: soft value exactly 0 (MazeEnv.mdp)
        r_step = np.where(absorbing, stay, np.full_like(R, -2.0 * env.step_cost))
        r_goal = np.where(absorbing, stay, 2.0 * env.goal_reward * P[:, :, env.goal_cell])
        assert np.allclose(0.5 * (r_step + r_goal), R), "the two terms must average to the maze reward"
        b = tabular_bounds(P, [r_step, r_goal], None, alpha, gamma)
        live = env.live_cells()
        s0 = env.start_cell
        pi0 = b.pi_sigma[s0]
        rows.append({
            "alpha": alpha, "gamma": gamma, "states": int(P.shape[0]), "live_states": int(live.sum()),
            "start": {"q_star_on_pi_sigma": float(pi0 @ b.q_star[s0]),
                      "q_sigma_on_pi_sigma": float(pi0 @ b.q_sigma[s0]),
                      "error_q_sigma_minus_q_star": float(pi0 @ b.composition_error[s0]),
                      "c_gap": float(pi0 @ b.c_gap[s0]), "c_lemma1": float(pi0 @ b.c_lemma1[s0]),
                      "suboptimality_q_star_minus_q_pi_sigma": float(pi0 @ b.suboptimality[s0]),
                      "d_gap": float(pi0 @ b.d_gap[s0]), "d_theorem1": float(pi0 @ b.d_theorem1[s0])},
            "max_over_live": {"error": float(b.composition_error[live].max()), "c_gap": float(b.c_gap[live].max()),
                              "c_lemma1": float(b.c_lemma1[live].max()),
                              "suboptimality": float(b.suboptimality[live].max()), "d_gap": float(b.d_gap[live].max()),
                              "d_theorem1": float(b.d_theorem1[live].max())},
            "global": {"c_gap": b.c_gap_global, "c_lemma1": b.c_lemma1_global, "d_gap": b.d_gap_global,
                       "d_theorem1": b.d_theorem1_global},
            "checks": {
                "q_sigma_ge_q_star": bool(np.all(b.q_sigma >= b.q_star - 1e-8)),
                "q_star_ge_q_sigma_minus_c_gap": bool(np.all(b.q_star >= b.q_sigma - b.c_gap - 1e-8)),
                "c_lemma1_equals_2_c_gap": bool(np.allclose(b.c_lemma1, 2 * b.c_gap, atol=1e-8)),
                "theorem1_gap_holds": bool(np.all(b.q_pi_sigma >= b.q_star - b.d_gap - 1e-8)),
            },
        })
    return rows


def summarize(seeds: list[dict]) -> dict:
    out = {}
    for label in PAIRS:
        rows = [s["pairs"][label] for s in seeds]
        task = rows[0]["task"]
        scratch_steps = [s["scratch_gradient_steps"][task] for s in seeds]

        def ms(key, sub="final_distance", rows=rows):
            x = np.array([r[key][sub] for r in rows])
            return {"mean": float(x.mean()), "std": float(x.std()), "per_seed": x.tolist()}

        row = {"task": task, "scratch": ms("scratch"), "composed_cold": ms("composed_cold"),
               "composed_warm": ms("composed_warm"), "scratch_gradient_steps": int(np.mean(scratch_steps)),
               "fit_gradient_steps": MAIN_FIT, "fit_env_steps": 0,
               "disc_entered": {k: ms(k, "disc_entered") for k in ("scratch", "composed_cold", "composed_warm")}}
        row["fit_steps_fraction_of_scratch"] = MAIN_FIT / row["scratch_gradient_steps"]
        for v in ("cold", "warm"):
            ratio = row[f"composed_{v}"]["mean"] / row["scratch"]["mean"]
            row[f"goal_{v}"] = {"distance_ratio": ratio, "within_20_percent": bool(ratio <= 1.2),
                                "fit_steps_within_10_percent": bool(row["fit_steps_fraction_of_scratch"] <= 0.1)}
        curves = {}
        for v in ("cold", "warm"):
            curves[v] = [{"fit_steps": k, "final_distance_mean": float(np.mean(
                [next(c for c in r[f"composed_{v}"]["curve"] if c["fit_steps"] == k)["final_distance"] for r in rows]))}
                for k in FIT_CHECKPOINTS]
        row["fit_curve"] = curves
        b = [r["bounds"] for r in rows]
        row["bounds_mean"] = {
            "step_gap_mean": float(np.mean([x["step_gap"]["mean"] for x in b])),
            "step_gap_max": float(np.mean([x["step_gap"]["max"] for x in b])),
            "global_c_gap": float(np.mean([x["global"]["c_gap"] for x in b])),
            "global_c_lemma1": float(np.mean([x["global"]["c_lemma1"] for x in b])),
            **{f"fitted_{k}": float(np.mean([x["fitted"][k]["start_mean_over_pi"] for x in b]))
               for k in ("c_gap", "c_lemma1", "d_gap", "d_lemma1")},
        }
        row["measured_mean"] = {k: float(np.mean([r["measured"][k] for r in rows])) for k in rows[0]["measured"]}
        out[label] = row
    return out


def plot(paths: dict, summary: dict, file: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [[LEFT, UP, "L+U composed (cold)", "L+U scratch"],
              [AVOID, "L+U+A composed (cold)", "L+U+A scratch", None]]
    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for r, row in enumerate(panels):
        for c, key in enumerate(row):
            ax = axes[r][c]
            if key is None:
                for v, style in (("cold", "-o"), ("warm", "-s")):
                    for label in PAIRS:
                        cur = summary[label]["fit_curve"][v]
                        ax.plot([x["fit_steps"] for x in cur], [x["final_distance_mean"] for x in cur], style,
                                label=f"{label} composed ({v})")
                    for label in PAIRS:
                        ax.axhline(summary[label]["scratch"]["mean"], ls="--", lw=1)
                ax.set_xlabel("sampler-fit gradient steps (0 env steps)")
                ax.set_ylabel("final distance to (-5, 5)")
                ax.set_title("composed vs fit steps (dashed: scratch)")
                ax.legend(fontsize=7)
                continue
            for p in paths[key][:20]:
                ax.plot(p[:, 0], p[:, 1], lw=0.8, alpha=0.7)
            ax.add_patch(plt.Circle(tuple(DISC_CENTER), DISC_RADIUS, color="red", alpha=0.2))
            ax.plot(*TARGET, "k*", ms=12)
            ax.axvline(TARGET_X, color="gray", lw=0.5)
            ax.axhline(TARGET_Y, color="gray", lw=0.5)
            ax.set_xlim(-7, 7)
            ax.set_ylim(-7, 7)
            ax.set_aspect("equal")
            ax.set_title(key, fontsize=10)
    fig.suptitle("2-D point: constituents, composed (300 fit steps, no env steps) and scratch (seed 0)")
    fig.tight_layout()
    fig.savefig(file, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=4000, help="env steps of every constituent and scratch run")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)

    tab = tabular_part()
    log("tabular part done")
    seeds, paths = [], None
    for seed in range(args.seeds):
        seeds.append(run_seed(seed, args.steps, log))
        paths = paths or seeds[0].pop("_paths")
        seeds[-1].pop("_paths", None)
        summary = summarize(seeds)  # written after every seed, so an interrupted run leaves its numbers
        payload = {
            "benchmark": "compose_point",
            "command": command(),
            "machine": machine(),
            "torch_threads": 1,
            "budget": {"seeds": args.seeds, "seeds_done": len(seeds), "env_steps_per_training": args.steps,
                       "fit_steps_main": MAIN_FIT, "fit_checkpoints": list(FIT_CHECKPOINTS),
                       "eval_episodes": EVAL_EPISODES, "curve_episodes": CURVE_EPISODES},
            "wall_s": time.perf_counter() - t0,
            "units": "final distance in position units; bounds and gaps in reward units",
            "summary": summary,
            "tabular_maze": tab,
            "seeds": seeds,
        }
        (args.out / "compose_point.json").write_text(json.dumps(payload, indent=2, default=float))
        plot(paths, summary, args.out / "compose_point.png")
    log(f"wrote {args.out / 'compose_point.json'} and compose_point.png")
    for label, row in summary.items():
        print(f"{label}: scratch {row['scratch']['mean']:.3f} ± {row['scratch']['std']:.3f}, composed cold "
              f"{row['composed_cold']['mean']:.3f} ± {row['composed_cold']['std']:.3f}, warm "
              f"{row['composed_warm']['mean']:.3f} ± {row['composed_warm']['std']:.3f}; fit {MAIN_FIT} vs "
              f"{row['scratch_gradient_steps']} gradient steps")


if __name__ == "__main__":
    main()
