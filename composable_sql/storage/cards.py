"""What a trained policy's card says about it (docs/design.md, docs/registry.md)."""

from __future__ import annotations

from dataclasses import asdict

from composable_sql.storage.spaces import space_to_json


def trained_card(spec, env, out, algo: str, command: str, kind: str = "trained") -> dict:
    """Card fields for a policy trained by ``train_on_task`` (hashes are added on save)."""
    pol_spec = out.policy.spec()
    return {
        "kind": kind,
        "action": spec.action,
        "algo": algo,
        "task": spec.name,
        "reward_terms": list(spec.reward_terms),
        "alpha": pol_spec.get("alpha"),
        "gamma": pol_spec.get("gamma"),
        "observation_space": space_to_json(env.observation_space),
        "action_space": space_to_json(env.action_space),
        "networks": {k: v for k, v in pol_spec.items() if "hidden" in k or k.endswith("_dim")},
        "command": command,
        "config": {"learner": asdict(out.learner_config), "train": asdict(out.train_config)},
        "seed": out.train_config.seed,
        "metrics": out.result.final,
        "curve": out.result.curve,
        "train_steps": out.result.steps,
        "train_wall_s": round(out.result.wall_s, 3),
        "parents": [],
        **({} if out.reward_mean is None else {"reward_mean": out.reward_mean}),
    }
