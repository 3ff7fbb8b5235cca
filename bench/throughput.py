"""bench/throughput: gradient updates per second of SoftQLearner vs SB3 SAC (issue 2).

Reference configuration: 2x128 ReLU MLPs, batch 128, 16 kernel particles (8 fixed /
8 updated), 16 value particles, on Meta-World reach-v3 shapes (39-d observation, 4-d
action; a random-dynamics stand-in env with those spaces, so simulator cost is not in
the number). Measured in the same process, interleaved, on the same machine:

- ``updates_per_s``: learner.update(replay.sample(128)) in a loop (SQL), and
  ``model.train(gradient_steps=1, batch_size=128)`` in a loop (SB3 SAC, 2x128 actor
  and twin critics, automatic entropy) -- the per-step work of each algorithm;
- ``loop_steps_per_s``: the full training loop with one gradient step per env step
  (csql's ``training.loop.train`` vs SB3's ``model.learn``) on the stand-in env;
- at the defaults a user gets: SQL with ``csql train --task mw/reach-v3``'s learner settings (Polyak target every
  update, reward centering) against SB3 SAC with none given (2x256 networks, batch 256).

    python bench/throughput.py --updates 1500 --threads 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

OBS, ACT, HORIZON = 39, 4, 500


class StandIn(gym.Env):
    """Meta-World reach-v3 shapes (39-d obs in [-1,1], 4-d action) with random dynamics."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (OBS,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, OBS).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.uniform(-1, 1, OBS).astype(np.float32)
        return obs, float(-np.sum(np.square(action))), False, self.t >= HORIZON, {"success": False}


def naive_pair_forward(self, state, other):
    """The unbatched alternative: copy the state to every particle and concatenate.

    Mathematically the same function as PairMLP.forward (W [s; a] = W_s s + W_a a), but
    the state half of the first layer is computed once per particle instead of once per state.
    """
    if other.dim() == state.dim() + 1:
        state = state.unsqueeze(-2).expand(*other.shape[:-1], state.shape[-1])
    h = torch.relu(self.state_in(state) + self.other_in(other))
    return self.head(self.body(h))


def sql_learner(variant: str = "default"):
    """variant: default | naive (per-particle concatenation) | unfused (for-loop Adam)."""
    from composable_sql.learners.sql import SoftQLearner, SQLConfig
    from composable_sql.models.networks import PairMLP

    cfg = SQLConfig(alpha=0.1, hidden=(128, 128), batch_size=128, kernel_particles=16, value_particles=16)
    learner = SoftQLearner(OBS, ACT, cfg, "cpu", 0)
    nets = (learner.policy.q.net, learner.policy.sampler.net, learner.q_target.net)
    if variant == "naive":
        for net in nets:
            net.forward = naive_pair_forward.__get__(net, PairMLP)
    if variant == "unfused":
        learner.q_opt = torch.optim.Adam(learner.policy.q.parameters(), lr=cfg.qf_lr, fused=False)
        learner.s_opt = torch.optim.Adam(learner.policy.sampler.parameters(), lr=cfg.sampler_lr, fused=False)
    return learner, cfg


def mw_default_learner():
    """SoftQLearner with the learner settings ``csql train --task mw/reach-v3`` uses (``build_configs``)."""
    from composable_sql.learners.sql import SoftQLearner
    from composable_sql.tasks import get_task
    from composable_sql.training.algos import build_configs, get_algo

    cfg, _ = build_configs(get_task("mw/reach-v3"), get_algo("sql"))
    return SoftQLearner(OBS, ACT, cfg, "cpu", 0), cfg


def filled_replay(n: int = 5000, obs_dim: int = OBS, act_dim: int = ACT):
    """A replay of ``n`` random transitions of these shapes, and the generator that samples it."""
    from composable_sql.learners.replay import ReplayBuffer

    rng = np.random.default_rng(0)
    buf = ReplayBuffer(obs_dim, act_dim, 100_000)
    for _ in range(n):
        buf.add(rng.uniform(-1, 1, obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(), rng.uniform(-1, 1, obs_dim),
                False, False)
    return buf, rng


def time_sql_updates(learner, cfg, n: int) -> float:
    """Updates per second of ``learner`` on 1-step batches of ``cfg.batch_size`` from a random replay of its shapes
    (an n-step setting changes what the loop samples, not the update's work)."""
    buf, rng = filled_replay(obs_dim=learner.policy.obs_dim, act_dim=learner.policy.act_dim)
    dev = torch.device("cpu")
    for _ in range(30):
        learner.update(buf.sample(cfg.batch_size, rng, dev))
    t = time.perf_counter()
    for _ in range(n):
        learner.update(buf.sample(cfg.batch_size, rng, dev))
    return n / (time.perf_counter() - t)


def sb3_model(defaults: bool = False):
    """SB3 SAC on the stand-in: at the reference shapes (2x128, batch 128), or ``defaults`` (SB3's own: 2x256,
    batch 256); learning_starts 1000 so that ``learn(1000)`` only fills the buffer."""
    from stable_baselines3 import SAC

    from composable_sql.sweep.peers import without_log_folder

    shapes = {} if defaults else {"policy_kwargs": {"net_arch": [128, 128]}, "batch_size": 128}
    return without_log_folder(SAC(
        "MlpPolicy", StandIn(), **shapes, learning_starts=1000, train_freq=1, gradient_steps=1, buffer_size=100_000,
        device="cpu", seed=0, verbose=0,
    ))


def time_sb3_updates(n: int, defaults: bool = False) -> float:
    model = sb3_model(defaults)
    model.learn(total_timesteps=1000)  # fills the buffer; learning_starts=1000 means no update yet
    for _ in range(30):
        model.train(gradient_steps=1, batch_size=model.batch_size)
    t = time.perf_counter()
    for _ in range(n):
        model.train(gradient_steps=1, batch_size=model.batch_size)
    return n / (time.perf_counter() - t)


def time_sql_loop(n: int) -> float:
    from composable_sql.training.loop import TrainConfig, train

    learner, cfg = sql_learner()
    tcfg = TrainConfig(steps=1000 + n, warmup_steps=1000, learning_starts=1000, eval_every=0, eval_episodes=1)
    t_fill = time.perf_counter()
    train(learner, StandIn, TrainConfig(steps=1000, warmup_steps=1000, learning_starts=1001, eval_every=0,
                                        eval_episodes=1), cfg.replay_size, cfg.batch_size)
    fill = time.perf_counter() - t_fill
    t = time.perf_counter()
    train(learner, StandIn, tcfg, cfg.replay_size, cfg.batch_size)
    return n / (time.perf_counter() - t - fill)


def time_sb3_loop(n: int) -> float:
    model = sb3_model()
    t = time.perf_counter()
    model.learn(total_timesteps=1000)
    fill = time.perf_counter() - t
    model2 = sb3_model()
    t = time.perf_counter()
    model2.learn(total_timesteps=1000 + n)
    return n / (time.perf_counter() - t - fill)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats; the median is reported")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--name", default="throughput", help="results file stem (bench/results/<name>.json/.png)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    try:
        import stable_baselines3  # noqa: F401

        have_sb3 = True
    except ImportError:
        have_sb3 = False
        print("stable-baselines3 not installed: pip install -e '.[bench]' to compare")

    variants = ["default", "naive", "unfused"]
    learners = {v: sql_learner(v) for v in variants}
    learners["mw_defaults"] = mw_default_learner()
    runs: dict[str, list[float]] = {f"sql_{v}": [] for v in learners}
    runs.update({"sb3_sac": [], "sb3_sac_defaults": [], "sql_loop": [], "sb3_sac_loop": []})
    for rep in range(args.repeats):
        for v in learners:
            runs[f"sql_{v}"].append(time_sql_updates(*learners[v], args.updates))
        if have_sb3:
            runs["sb3_sac"].append(time_sb3_updates(args.updates))
            runs["sb3_sac_defaults"].append(time_sb3_updates(args.updates, defaults=True))
        runs["sql_loop"].append(time_sql_loop(args.updates // 2))
        if have_sb3:
            runs["sb3_sac_loop"].append(time_sb3_loop(args.updates // 2))
        print(f"repeat {rep}: " + ", ".join(f"{k} {v[-1]:.0f}/s" for k, v in runs.items() if v))
    # headline: the median over interleaved repeats (the best is kept too; both in the JSON)
    best = {k: float(np.median(v)) for k, v in runs.items() if v}
    peak = {k: max(v) for k, v in runs.items() if v}
    sql = best["sql_default"]
    payload = {
        "benchmark": "throughput",
        "command": command(),
        "machine": machine(),
        "threads": args.threads,
        "config": {"obs_dim": OBS, "act_dim": ACT, "hidden": [128, 128], "batch": 128, "kernel_particles": 16,
                   "value_particles": 16, "sb3": "SAC MlpPolicy net_arch [128,128], twin critics, auto entropy"},
        "sql_updates_per_s": round(sql, 1),
        "sb3_sac_updates_per_s": round(best["sb3_sac"], 1) if have_sb3 else None,
        "ratio": round(sql / best["sb3_sac"], 3) if have_sb3 else None,
        "sql_loop_steps_per_s": round(best["sql_loop"], 1),
        "sb3_sac_loop_steps_per_s": round(best["sb3_sac_loop"], 1) if have_sb3 else None,
        "loop_ratio": round(best["sql_loop"] / best["sb3_sac_loop"], 3) if have_sb3 else None,
        "defaults": {"sql": "csql train --task mw/reach-v3's learner settings", "sb3": "SAC('MlpPolicy', env): 2x256, "
                     "batch 256", "sql_updates_per_s": round(best["sql_mw_defaults"], 1),
                     "sb3_sac_updates_per_s": round(best["sb3_sac_defaults"], 1) if have_sb3 else None,
                     "ratio": round(best["sql_mw_defaults"] / best["sb3_sac_defaults"], 3) if have_sb3 else None},
        "ablations_updates_per_s": {
            "default (state once per state, fused Adam)": round(sql, 1),
            "naive per-particle concatenation": round(best["sql_naive"], 1),
            "for-loop Adam instead of fused": round(best["sql_unfused"], 1),
        },
        "statistic": "median over interleaved repeats",
        "best_of_repeats": {k: round(v, 1) for k, v in peak.items()},
        "all_repeats": runs,
    }
    path = write_json(args.name, payload)
    plot(payload, RESULTS / f"{args.name}.png")
    print(f"wrote {path}: SQL {payload['sql_updates_per_s']} updates/s, SB3 SAC {payload['sb3_sac_updates_per_s']}, "
          f"ratio {payload['ratio']}")


def plot(p: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"SQL: {k}" for k in p["ablations_updates_per_s"]]
    vals = list(p["ablations_updates_per_s"].values())
    for label, key in (("SB3 SAC", "sb3_sac_updates_per_s"), ("SQL full loop (env steps/s)", "sql_loop_steps_per_s"),
                       ("SB3 SAC full loop (env steps/s)", "sb3_sac_loop_steps_per_s")):
        if p.get(key):
            names.append(label)
            vals.append(p[key])
    for label, key in (("SQL at mw/reach-v3's defaults", "sql_updates_per_s"),
                       ("SB3 SAC at its defaults (2x256, batch 256)", "sb3_sac_updates_per_s")):
        if p["defaults"].get(key):
            names.append(label)
            vals.append(p["defaults"][key])
    fig, ax = plt.subplots(figsize=(9, 3.8))
    ax.barh(names, vals, color=["tab:blue" if "SQL" in n else "tab:orange" for n in names])
    ax.set_xlabel("updates/s (loop: env steps/s at 1 update per step)")
    ax.set_title(f"throughput, {p['machine']['cores']} cores, {p['threads']} torch threads")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    main()
