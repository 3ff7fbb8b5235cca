"""evaluation.rollout, the one episode loop: its hooks watch without changing an episode, its success rule is the
training loops' too, and the recorder and bench/compose_point get from it the episodes they got from their own loops."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from composable_sql.evaluation import rollout, step_success
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.seeding import EVAL_EPISODES, episode_seed
from composable_sql.tasks import make_env


def _policy() -> EnergyPolicy:
    torch.manual_seed(0)
    return EnergyPolicy(2, 2, (8, 8), 1.0, 0.9)  # untrained, 2-D obs and actions: multigoal, point-*


def test_step_success_reads_success_then_is_success():
    assert step_success({"success": True}) and step_success({"is_success": 1.0})
    assert not step_success({"success": False, "is_success": True})  # ``success`` decides where it is there
    assert not step_success({}) and not step_success({"success": 0.0})


def test_hooks_see_every_reset_step_and_episode_and_change_nothing():
    policy, seed = _policy(), 3
    resets, steps, ends = [], [], []
    r = rollout(policy, make_env("point-reach-left"), 3, seed, keep_paths=True,
                on_reset=lambda i, s, obs, info: resets.append((i, s, np.copy(obs))),
                on_step=lambda i, obs, a, rew, info: steps.append((i, np.copy(obs), np.copy(a), rew, info)),
                on_episode=lambda i, ok, info: ends.append((i, ok, info)))
    plain = rollout(policy, make_env("point-reach-left"), 3, seed, keep_paths=True)
    assert r.returns == plain.returns and r.lengths == plain.lengths and r.successes == plain.successes
    assert all(np.array_equal(p, q) for p, q in zip(r.paths, plain.paths, strict=True))

    assert [(i, s) for i, s, _ in resets] == [(i, episode_seed(seed, EVAL_EPISODES, i)) for i in range(3)]
    assert [i for i, *_ in ends] == [0, 1, 2] and [ok for _, ok, _ in ends] == r.successes
    assert [info for *_, info in ends] == r.final_infos
    for i in range(3):
        mine = [s for s in steps if s[0] == i]
        assert len(mine) == r.lengths[i] == 30  # the point tasks' horizon
        assert np.array_equal(resets[i][2], r.paths[i][0])
        # obs is the state the action was chosen at: the path without its last point
        assert np.array_equal(np.stack([s[1] for s in mine]), r.paths[i][:-1])
        ret = 0.0
        for *_, rew, _ in mine:
            ret += rew
        assert ret == r.returns[i]
        # the default success rule: step_success at some step
        assert r.successes[i] == any(step_success(s[4]) for s in mine)


def test_success_rule_is_a_parameter():
    policy, env = _policy(), make_env("multigoal")
    base = rollout(policy, env, 2, 0)
    assert rollout(policy, env, 2, 0, success=lambda info: True).successes == [True, True]
    never = rollout(policy, env, 2, 0, success=lambda info: False)
    assert never.successes == [False, False] and never.returns == base.returns  # only the count changes


def test_reset_seed_overrides_the_episode_seeds():
    policy, seeds = _policy(), []
    rollout(policy, make_env("multigoal"), 2, 0, reset_seed=lambda i: 100 + i,
            on_reset=lambda i, s, obs, info: seeds.append(s))
    assert seeds == [100, 101]


def test_the_recorder_rolls_out_the_plain_rollouts_episodes(tmp_path):
    pytest.importorskip("rerun")
    from composable_sql.recording.recorder import record_rollouts

    policy, seed = _policy(), 5
    ref_actions: list[np.ndarray] = []
    ref = rollout(policy, make_env("multigoal"), 2, seed,
                  on_step=lambda i, obs, a, rew, info: ref_actions.append(np.copy(a)))
    taken: list[np.ndarray] = []
    act = policy.act
    policy.act = lambda *a, **k: taken.append(np.copy(out := act(*a, **k))) or out  # the recorder's actions
    summary = record_rollouts(policy, lambda: make_env("multigoal"), 2, seed, tmp_path / "r.rrd")
    assert len(taken) == len(ref_actions) and all(np.array_equal(a, b) for a, b in zip(taken, ref_actions,
                                                                                        strict=True))
    assert [e["length"] for e in summary.episodes] == ref.lengths
    assert [e["success"] for e in summary.episodes] == ref.successes
    assert [e["seed"] for e in summary.episodes] == [episode_seed(seed, EVAL_EPISODES, i) for i in range(2)]
    np.testing.assert_allclose([e["return"] for e in summary.episodes], ref.returns, rtol=1e-12)


def test_compose_point_evaluate_is_the_loop_it_replaced():
    from bench.compose_point import DISC_CENTER, DISC_RADIUS, TARGET, evaluate

    policy, task, episodes, seed, gamma = _policy(), "point-reach-left+point-reach-up", 3, 2, 0.9
    got = evaluate(policy, task, episodes, seed, gamma)
    # the benchmark's own loop before it called evaluation.rollout: its seeds, its discounting
    env = make_env(task)
    gen = torch.Generator().manual_seed(10_000 + seed)
    paths, rets, disc_rets = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=30_000 + 1000 * seed + i)
        path, ret, disc_ret, disc = [obs], 0.0, 0.0, 1.0
        while True:
            obs, rew, term, trunc, _ = env.step(policy.act(obs, gen))
            path.append(obs)
            ret, disc_ret, disc = ret + rew, disc_ret + disc * rew, disc * gamma
            if term or trunc:
                break
        paths.append(np.asarray(path))
        rets.append(ret)
        disc_rets.append(disc_ret)
    final = np.array([p[-1] for p in paths])
    entered = [bool((np.linalg.norm(p[1:] - DISC_CENTER, axis=1) < DISC_RADIUS).any()) for p in paths]
    assert all(np.array_equal(p, q) for p, q in zip(got["paths"], paths, strict=True))
    assert got["final_distance"] == float(np.linalg.norm(final - TARGET, axis=1).mean())
    assert got["disc_entered"] == float(np.mean(entered))
    assert got["mean_return"] == float(np.mean(rets)) and got["discounted_return"] == float(np.mean(disc_rets))
