"""Greedy (best-of-N) acting of energy policies, and the constituents' samplers a composition keeps."""

from __future__ import annotations

import numpy as np
import torch

from composable_sql.composition.qsum import ComposedPolicy, compose
from composable_sql.evaluation import rollout
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.storage.policy_folder import load_policy, save_policy


def _policy(seed: int, obs_dim: int = 3, act_dim: int = 2) -> EnergyPolicy:
    torch.manual_seed(seed)
    return EnergyPolicy(obs_dim, act_dim, (16, 16), 0.5, 0.9)


def test_greedy_act_is_the_argmax_of_q_over_the_same_sampler_particles():
    pol = _policy(0)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    got = pol.act(obs, torch.Generator().manual_seed(3), greedy=8)
    o = torch.as_tensor(obs)
    cand = pol.sample(o, 8, torch.Generator().manual_seed(3))  # the same noise draw
    q = pol.q_value(o, cand)
    want = cand[torch.arange(5), q.argmax(dim=1)].detach().numpy()
    np.testing.assert_allclose(got, want, atol=1e-6)
    # the choice is the best of the particles: no particle has a higher Q
    q_got = pol.q_value(o, torch.as_tensor(got)).detach()
    assert torch.all(q_got >= q.max(dim=1).values - 1e-6)
    assert pol.act(obs[0], torch.Generator().manual_seed(3), greedy=8).shape == (2,)


def test_composition_keeps_each_constituents_sampler_as_a_proposal():
    a, b = _policy(1), _policy(2)
    comp = compose([a, b], seed=0)
    assert isinstance(comp, ComposedPolicy) and len(comp.proposals) == 2
    o = torch.randn(4, 3)
    xi = torch.randn(4, 6, 2)
    for src, prop in zip((a, b), comp.proposals, strict=True):
        torch.testing.assert_close(prop(o, xi), src.sampler(o, xi))
    assert comp.candidates(o, 6).shape == (4, 18, 2)  # composed sampler + two proposals
    assert not any(p.requires_grad for p in comp.proposals.parameters())
    # composing a composition flattens the proposals, like its Q parts
    again = compose([comp, _policy(3)], seed=0)
    assert len(again.proposals) == 3 and again.candidates(o, 2).shape == (4, 8, 2)


def test_greedy_composed_acts_from_the_candidates_and_survives_save_and_load(tmp_path):
    comp = compose([_policy(1), _policy(2)], [0.3, 0.7], seed=0)
    obs = np.random.default_rng(1).normal(size=(6, 3)).astype(np.float32)
    got = comp.act(obs, torch.Generator().manual_seed(5), greedy=4)
    o = torch.as_tensor(obs)
    cand = comp.candidates(o, 4, torch.Generator().manual_seed(5))
    want = cand[torch.arange(6), comp.q_value(o, cand).argmax(dim=1)].detach().numpy()
    np.testing.assert_allclose(got, want, atol=1e-6)
    path = save_policy(tmp_path / "c", comp, {"kind": "composed"})
    loaded, _ = load_policy(path)
    np.testing.assert_allclose(loaded.act(obs, torch.Generator().manual_seed(5), greedy=4), got, atol=1e-6)


def test_a_composed_entry_saved_before_proposals_existed_still_loads_and_acts():
    spec = {"obs_dim": 3, "act_dim": 2, "q_hidden": [[16, 16]], "weights": [1.0], "alpha": 0.5, "gamma": 0.9,
            "sampler_hidden": [16, 16], "noise_scale": 1.0}  # no proposal_hidden key
    old = ComposedPolicy(**spec)
    assert len(old.proposals) == 0 and old.candidates(torch.zeros(1, 3), 5).shape == (1, 5, 2)
    assert old.act(np.zeros(3, np.float32), torch.Generator().manual_seed(0), greedy=5).shape == (2,)


def test_rollout_acts_greedily_when_asked():
    import gymnasium as gym

    class Env:  # a 1-step env that keeps the action it got
        observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

        def reset(self, seed=None):
            return np.zeros(3, np.float32), {}

        def step(self, a):
            self.last = np.asarray(a)
            return np.zeros(3, np.float32), 0.0, True, False, {}

    pol, env = _policy(4), Env()
    rollout(pol, env, 1, seed=7, greedy=16)
    want = pol.act(np.zeros(3, np.float32), torch.Generator().manual_seed(7), greedy=16)
    np.testing.assert_allclose(env.last, want, atol=1e-6)
    rollout(pol, env, 1, seed=7)
    np.testing.assert_allclose(env.last, pol.act(np.zeros(3, np.float32), torch.Generator().manual_seed(7)), atol=1e-6)


def test_cli_refuses_a_negative_greedy_and_greedy_on_a_discrete_policy():
    from typer.testing import CliRunner

    from composable_sql.cli.common import check_greedy
    from composable_sql.cli.main import app
    from composable_sql.errors import CsqlError
    from composable_sql.models.discrete_policies import TabularPolicy

    res = CliRunner().invoke(app, ["eval", "no-such-entry", "--greedy", "-1"])
    assert res.exit_code != 0 and "--greedy must be between 0 and 4096" in res.output
    res = CliRunner().invoke(app, ["rollout", "no-such-entry", "--task", "reach-left", "--greedy", "-2"])
    assert res.exit_code != 0 and "--greedy must be between 0 and 4096" in res.output
    for cmd in (["eval", "no-such-entry"], ["rollout", "no-such-entry", "--task", "reach-left"]):
        res = CliRunner().invoke(app, [*cmd, "--greedy", "4", "--deterministic"])
        assert res.exit_code != 0 and "choose one of --greedy and --deterministic" in res.output
    try:
        check_greedy(TabularPolicy(2, 2, 1.0, 0.9, np.zeros((2, 2))), 4)
    except CsqlError as e:
        assert "continuous" in str(e)
    else:
        raise AssertionError("greedy on a tabular policy was not refused")
    check_greedy(_policy(0), 4)  # a continuous policy passes
