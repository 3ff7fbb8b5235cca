"""Make the arm exploration data that ships with the package (``tasks/data/arm_explore.*``).

Trains ``explore`` (move the end effector fast, inside the workspace box) with soft Q-learning for its default
15 000 env steps at seed 0 and keeps every transition of its replay. Every arm family task pre-fills its replay with
these transitions, relabelled with its own reward (``csql train``'s default on the arm; ``--no-prefill`` turns it
off), so that each Q-function has seen the column from every side before its own first step.

    python bench/arm_explore_data.py            # ~5 minutes on one core; rewrites tasks/data/arm_explore.*
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from bench.common import command, machine
    from composable_sql.tasks import get_task
    from composable_sql.tasks.exploration_data import ARM_EXPLORE, write_exploration_data
    from composable_sql.training.algos import train_on_task

    steps = get_task("explore").default_steps
    t0 = time.perf_counter()
    out = train_on_task("explore", "sql", steps=steps, seed=args.seed, overrides=[f"state_sample={steps}"])
    record = {"task": "explore", "algo": "sql", "seed": args.seed, "env_steps": steps, "command": command(),
              "machine": machine(), "wall_s": round(time.perf_counter() - t0, 1)}
    path = write_exploration_data(ARM_EXPLORE, out.replay_transitions, record)
    print(json.dumps({"wrote": str(path), **record}, indent=1))


if __name__ == "__main__":
    main()
