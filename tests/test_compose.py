"""Composition by Q-addition: exact discrete policy, fitted sampler, bounds, registry and CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from composable_sql.composition.bounds import composition_steps_importance, fit_bound_network
from composable_sql.composition.qsum import (
    ComposedPolicy,
    ComposedTabularPolicy,
    WeightedQSum,
    check_compatible,
    compose,
    compose_discrete,
    fit_composed_sampler,
)
from composable_sql.errors import CsqlError
from composable_sql.maxent.divergence import renyi_half_importance, tabular_bounds
from composable_sql.maxent.soft_vi import soft_value_iteration
from composable_sql.models.discrete_policies import TabularPolicy
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.storage.registry import Registry
from composable_sql.tasks import make_env
from tests.helpers import TINY_SQL

runner = CliRunner()


def _card(**kw) -> dict:
    box = {"type": "Box", "shape": [2], "low": [-7.0, -7.0], "high": [7.0, 7.0], "dtype": "float32"}
    act = {"type": "Box", "shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0], "dtype": "float32"}
    base = {"kind": "trained", "action": "continuous", "algo": "sql", "task": "t", "alpha": 1.0, "gamma": 0.9,
            "observation_space": box, "action_space": act, "reward_terms": ["r"]}
    base.update(kw)
    return base


# --------------------------------------------------------------------------- discrete: exact
def test_composed_discrete_policy_is_the_exact_softmax_of_the_summed_q():
    rng = np.random.default_rng(0)
    S, A, alpha, gamma = 6, 3, 0.4, 0.9
    P = rng.dirichlet(np.ones(S), size=(S, A))
    rewards = [rng.normal(size=(S, A)) for _ in range(2)]
    q_star = [soft_value_iteration(P, r, alpha, gamma).q for r in rewards]
    parts = [TabularPolicy(S, A, alpha, gamma, q) for q in q_star]
    w = [0.3, 0.7]
    composed = compose_discrete(parts, w)
    assert isinstance(composed, ComposedTabularPolicy)
    exact = tabular_bounds(P, rewards, w, alpha, gamma)
    np.testing.assert_allclose(composed.q.numpy(), exact.q_sigma, atol=1e-12)
    np.testing.assert_allclose(composed.probs(np.arange(S)).numpy(), exact.pi_sigma, atol=1e-10)
    # and not the policy of one constituent
    assert not np.allclose(composed.probs(np.arange(S)).numpy(), parts[1].probs(np.arange(S)).numpy(), atol=1e-3)


def test_composing_a_composed_discrete_policy_flattens_its_weights():
    rng = np.random.default_rng(1)
    qs = [rng.normal(size=(4, 2)) for _ in range(3)]
    parts = [TabularPolicy(4, 2, 1.0, 0.9, q) for q in qs]
    inner = compose_discrete(parts[:2])  # 0.5 / 0.5
    outer = compose_discrete([inner, parts[2]], [1.0, 1.0])
    assert outer.weights == [0.5, 0.5, 1.0]
    np.testing.assert_allclose(outer.q.numpy(), 0.5 * qs[0] + 0.5 * qs[1] + qs[2], atol=1e-12)


# --------------------------------------------------------------------------- compatibility
@pytest.mark.parametrize(
    "field, other, label",
    [
        ("alpha", 10.0, "alpha differs"),
        ("gamma", 0.99, "gamma differs"),
        ("action", "discrete", "kind (continuous/discrete actions) differs"),
        ("action_space", {"type": "Box", "shape": [3], "low": [-1] * 3, "high": [1] * 3}, "action space differs"),
        ("observation_space", {"type": "Discrete", "n": 9}, "observation space differs"),
    ],
)
def test_incompatible_compositions_are_refused_with_the_mismatch_named(field, other, label):
    with pytest.raises(CsqlError) as e:
        check_compatible([_card(), _card(**{field: other})], ["left@1", "up@2"])
    msg = str(e.value)
    assert label in msg and "left@1" in msg and "up@2" in msg
    check_compatible([_card(), _card()], ["a", "b"])  # the same cards compose


def test_ddpg_entries_are_refused():
    with pytest.raises(CsqlError, match="ddpg"):
        check_compatible([_card(), _card(algo="ddpg")], ["a", "b"])


def test_hard_q_learning_entries_are_refused():
    with pytest.raises(CsqlError, match="b: it was trained with q-learning"):
        check_compatible([_card(), _card(algo="q-learning")], ["a", "b"])
    with pytest.raises(CsqlError, match="not a soft Q-function"):
        check_compatible([_card(alpha=0.0), _card(alpha=0.0)], ["a", "b"])


def test_cli_refuses_an_incompatible_pair_naming_the_entries(tmp_path):
    reg = Registry(tmp_path / "reg")
    for name, alpha in (("left", 1.0), ("hot", 3.0)):
        pol = EnergyPolicy(2, 2, (8,), alpha, 0.9)
        reg.save(name, pol, _card(alpha=alpha, task=name))
    res = runner.invoke(_app(), ["compose", "left", "hot", "--registry", str(tmp_path / "reg")])
    assert res.exit_code == 1
    assert "alpha differs (1.0 in left@1, 3.0 in hot@1)" in res.output


# --------------------------------------------------------------------------- continuous
class QuadraticQ(nn.Module):
    """Q(s, a) = -k (a - c)^2 for 1-D actions (a Gaussian EBM, truncated to [-1, 1])."""

    def __init__(self, center: float, k: float):
        super().__init__()
        self.center, self.k = center, k

    def forward(self, obs, act):
        return -self.k * (act[..., 0] - self.center) ** 2


def _moments_on_grid(q_fn, obs, alpha):
    a = torch.linspace(-1, 1, 4001).reshape(1, -1, 1)
    logp = q_fn(obs[:1], a)[0] / alpha
    p = torch.softmax(logp, 0)
    mean = (p * a[0, :, 0]).sum()
    return float(mean), float(((p * (a[0, :, 0] - mean) ** 2).sum()).sqrt())


def test_fitted_composed_sampler_matches_exp_q_sigma_over_alpha_on_a_toy_case():
    torch.manual_seed(0)
    alpha = 0.5
    policy = ComposedPolicy(1, 1, [[8], [8]], [0.5, 0.5], alpha, 0.9, sampler_hidden=(32, 32))
    policy.q = WeightedQSum([QuadraticQ(0.6, 4.0), QuadraticQ(-0.2, 4.0)], [0.5, 0.5])
    states = np.linspace(-1, 1, 64, dtype=np.float32).reshape(-1, 1)
    fit_composed_sampler(policy, states, steps=1500, batch=32, kernel_particles=16, lr=3e-3, squash_correction=False)
    obs = torch.zeros(1, 1)
    want_mean, want_std = _moments_on_grid(policy.q, obs, alpha)  # Q_Sigma = -4 (a - 0.2)^2 - const
    assert abs(want_mean - 0.2) < 1e-3
    with torch.no_grad():
        a = policy.sample(obs, 8000, torch.Generator().manual_seed(1))[0, :, 0]
    assert abs(float(a.mean()) - want_mean) < 0.05, (float(a.mean()), want_mean)
    assert abs(float(a.std()) - want_std) < 0.25 * want_std, (float(a.std()), want_std)


def test_continuous_lemma1_term_is_alpha_renyi_half_and_twice_the_gap_at_halves():
    torch.manual_seed(0)
    q1, q2 = EnergyPolicy(2, 2, (16,), 1.0, 0.9).q, EnergyPolicy(2, 2, (16,), 1.0, 0.9).q
    with torch.no_grad():
        for p in q2.parameters():
            p.mul_(3.0)
    obs = torch.randn(5, 2)
    alpha = 0.7

    def parts(o, a):
        return torch.stack([q1(o, a), q2(o, a)])

    gap, l1 = composition_steps_importance(parts, [0.5, 0.5], obs, alpha, 2, torch.Generator().manual_seed(3), 256)
    d_half = renyi_half_importance(q1, q2, obs, alpha, 2, torch.Generator().manual_seed(3), 256)
    np.testing.assert_allclose(l1.numpy(), alpha * d_half.detach().numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(l1.numpy(), 2 * gap.numpy(), rtol=1e-4, atol=1e-5)
    assert (gap > 0).all()


@pytest.mark.parametrize("terminated, want_c, want_d", [(0.0, 1.0, 1.0), (1.0, 0.0, 0.0)])
def test_fitted_bound_iteration_reaches_the_known_fixed_point(terminated, want_c, want_d):
    # step = 1 everywhere, gamma = 1/2: C = gamma (1 + C) = 1 and D = gamma (C + D) = 1; terminal: 0.
    policy = ComposedPolicy(2, 2, [[8], [8]], [0.5, 0.5], 1.0, 0.5, sampler_hidden=(8,))
    rng = np.random.default_rng(0)
    n = 512
    trans = {"obs": rng.uniform(-1, 1, (n, 2)), "act": rng.uniform(-1, 1, (n, 2)),
             "next_obs": rng.uniform(-1, 1, (n, 2)), "terminated": np.full(n, terminated)}
    net, diag = fit_bound_network(policy, trans, np.ones(n), 2 * np.ones(n), iterations=25, steps_per_iteration=40)
    with torch.no_grad():
        out = net(torch.as_tensor(trans["obs"][:64], dtype=torch.float32),
                  torch.as_tensor(trans["act"][:64], dtype=torch.float32)).mean(0).numpy()
    np.testing.assert_allclose(out, [want_c, 2 * want_c, want_d, 2 * want_d], atol=0.05)


def test_the_bound_report_uses_a_seeded_random_subset_of_a_large_transition_sample():
    from composable_sql.composition.bounds import bound_report
    from composable_sql.seeding import random_rows

    policy = ComposedPolicy(2, 2, [[8], [8]], [0.5, 0.5], 1.0, 0.5, sampler_hidden=(8,))
    rng = np.random.default_rng(0)
    n = 300
    trans = {"obs": rng.uniform(-1, 1, (n, 2)), "act": rng.uniform(-1, 1, (n, 2)),
             "next_obs": rng.uniform(-1, 1, (n, 2)), "terminated": np.zeros(n)}
    kw = dict(n_samples=16, iterations=1, steps_per_iteration=1)
    small = bound_report(policy, trans, trans["obs"], max_transitions=100, **kw)["method"]
    assert (small["transitions"], small["transitions_offered"], small["states"]) == (100, n, 200)
    assert bound_report(policy, trans, trans["obs"], max_transitions=None, **kw)["method"]["transitions"] == n
    picked = random_rows(trans, 100, seed=0)
    assert len(picked["obs"]) == 100 and all(len(v) == 100 for v in picked.values())
    rows = [int(np.flatnonzero((trans["obs"] == o).all(1))[0]) for o in picked["obs"]]
    assert rows == sorted(set(rows)) and rows[-1] > n / 2  # distinct, in order, not just the first rows
    np.testing.assert_array_equal(picked["next_obs"], trans["next_obs"][rows])  # rows stay whole
    assert random_rows(trans, n, seed=0) is trans


# --------------------------------------------------------------------------- registry round trip
def test_composed_entries_round_trip_through_the_registry_and_load_alone(tmp_path):
    torch.manual_seed(0)
    reg = Registry(tmp_path / "reg")
    a, b = EnergyPolicy(2, 2, (16,), 1.0, 0.9), EnergyPolicy(2, 2, (16, 16), 1.0, 0.9)
    composed = compose([a, b], [0.25, 0.75], warm_start=0)
    entry = reg.save("a+b", composed, _card(kind="composed", parents=[{"ref": "a@1"}, {"ref": "b@1"}]))
    obs = torch.randn(4, 2)
    acts = torch.rand(4, 3, 2) * 2 - 1
    want_q = (0.25 * a.q(obs, acts) + 0.75 * b.q(obs, acts)).detach()
    loaded, card = reg.load("a+b")
    assert isinstance(loaded, ComposedPolicy) and card["kind"] == "composed" and loaded.weights == [0.25, 0.75]
    torch.testing.assert_close(loaded.q_value(obs, acts), want_q)
    torch.testing.assert_close(loaded.sampler(obs, torch.zeros(4, 2)), a.sampler(obs, torch.zeros(4, 2)))
    # a fresh process, which has imported nothing but the registry, loads it from its folder alone
    np.save(tmp_path / "obs.npy", obs.numpy())
    code = (
        "import numpy as np, torch; from composable_sql.storage.policy_folder import load_policy; "
        f"p, _ = load_policy({str(entry.path)!r}); o = np.load({str(tmp_path / 'obs.npy')!r}); "
        "print(p.act(o, deterministic=True).tolist())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    np.testing.assert_allclose(np.array(json.loads(out)), composed.act(obs.numpy(), deterministic=True), atol=1e-6)


def test_composed_discrete_entry_round_trips(tmp_path):
    reg = Registry(tmp_path / "reg")
    rng = np.random.default_rng(2)
    composed = compose_discrete([TabularPolicy(5, 3, 0.5, 0.9, rng.normal(size=(5, 3))) for _ in range(2)])
    reg.save("d", composed, _card(action="discrete"))
    loaded, _ = reg.load("d")
    assert isinstance(loaded, ComposedTabularPolicy)
    torch.testing.assert_close(loaded.q_parts, composed.q_parts)
    torch.testing.assert_close(loaded.probs(np.arange(5)), composed.probs(np.arange(5)))


# --------------------------------------------------------------------------- combined tasks
def test_combined_task_reward_is_the_mean_of_the_declared_terms_and_success_the_conjunction():
    combo = make_env("point-reach-left+point-reach-up")
    left, up = make_env("point-reach-left"), make_env("point-reach-up")
    o, _ = combo.reset(seed=3)
    np.testing.assert_array_equal(o, left.reset(seed=3)[0])
    up.reset(seed=3)
    for a in ([-1.0, 1.0], [-1.0, 0.5], [0.3, -0.2]):
        _, r, *_, info = combo.step(np.array(a, np.float32))
        _, r_l, *_, i_l = left.step(np.array(a, np.float32))
        _, r_u, *_, i_u = up.step(np.array(a, np.float32))
        assert r == pytest.approx(0.5 * (r_l + r_u))
        assert info["success"] == (i_l["success"] and i_u["success"])
        assert set(info["reward_terms"]) == {"point-reach-left/x_distance", "point-reach-up/y_distance"}


@pytest.mark.parametrize("name, message", [
    ("multigoal+point-reach-left", "do not share dynamics"),
    ("maze-two-routes+point-reach-left", "cannot be combined"),
    ("point-reach-left+", "two or more tasks"),
])
def test_combined_tasks_refuse_what_cannot_be_combined(name, message):
    with pytest.raises(CsqlError, match=message):
        env = make_env(name)
        env.reset(seed=0)


# --------------------------------------------------------------------------- CLI end to end
def _app():
    from composable_sql.cli.main import app

    return app


def _assert_same_as_bench_compose_arm(reg, parents: list[str], entry: str, fit_steps: int, iterations: int) -> None:
    """``csql compose --correct`` builds the policy bench/compose_arm scores: its sequence of calls (compose, fit on
    Q_Sigma, clone, add_correction, fit on Q_Sigma - C; seed 0) on the same parents gives the same parameters."""
    from composable_sql.composition.entry import load_parent
    from composable_sql.composition.qsum import add_correction, clone_policy

    loaded = [load_parent(r, reg) for r in parents]
    states = np.concatenate([p.states for p in loaded])
    trans = {k: np.concatenate([p.transitions[k] for p in loaded]) for k in ("obs", "act", "next_obs", "terminated")}
    bench = compose([p.policy for p in loaded], seed=0)
    fit_composed_sampler(bench, states, fit_steps, seed=0)
    bench = clone_policy(bench)
    add_correction(bench, trans, seed=0, iterations=iterations)
    fit_composed_sampler(bench, states, fit_steps, seed=0)
    cli = load_parent(entry, reg).policy
    for part in ("sampler", "correction"):
        want, got = getattr(bench, part).state_dict(), getattr(cli, part).state_dict()
        assert want.keys() == got.keys()
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-6, msg=f"{part}.{k}")


def test_cli_compose_end_to_end_on_tiny_entries(tmp_path, monkeypatch):
    root = tmp_path / "reg"
    monkeypatch.setenv("CSQL_REGISTRY", str(root))
    tiny = [f"--set={s}" for s in TINY_SQL]
    for task in ("point-reach-left", "point-reach-up"):
        res = runner.invoke(_app(), ["train", "--task", task, "--steps", "300", "--eval-every", "300",
                                     "--eval-episodes", "1", "--quiet", *tiny])
        assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up", "--fit-steps", "20",
                                 "--bound-iterations", "2", "--eval-episodes", "2", "--warm-start", "point-reach-up"])
    assert res.exit_code == 0, res.output
    assert "point-reach-left+point-reach-up@1" in res.output and "reward units" in res.output
    card = Registry(root).show("point-reach-left+point-reach-up")
    assert card["kind"] == "composed" and card["weights"] == [0.5, 0.5]
    assert [p["ref"] for p in card["parents"]] == ["point-reach-left@1", "point-reach-up@1"]
    assert [p["weights_sha256"] for p in card["parents"]] == [  # each parent's weights file, as its card has it
        Registry(root).show(t)["files"]["weights.safetensors"] for t in ("point-reach-left", "point-reach-up")]
    assert card["fit"]["steps"] == 20 and card["fit"]["warm_start"] == "point-reach-up@1"
    b = card["bounds"]
    assert b["available"] and b["units"] == "reward units" and b["weights_sum_to_one"]
    assert b["global"]["c_lemma1"] == pytest.approx(2 * b["global"]["c_gap"], rel=1e-4)
    assert card["metrics"]["task"] == "point-reach-left+point-reach-up"
    res = runner.invoke(_app(), ["eval", "point-reach-left+point-reach-up", "--task",
                                 "point-reach-left+point-reach-up", "--episodes", "2", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 2
    # without --task, eval uses the card's task (a point task here, not the multigoal default of old)
    res = runner.invoke(_app(), ["eval", "point-reach-up", "--episodes", "1", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["task"] == "point-reach-up", res.output
    for twice in (["point-reach-up", "point-reach-up@1"], ["point-reach-up", "point-reach-up"]):
        res = runner.invoke(_app(), ["compose", *twice, "--eval-episodes", "0"])
        assert res.exit_code == 1 and f"{twice[0]} and {twice[1]} are the same policy, given twice" in res.output
    res = runner.invoke(_app(), ["compose", "point-reach-up", "point-reach-up", "--weights", "2,1"])
    assert res.exit_code == 1 and "given twice; give it once" in res.stderr and "use --weights" not in res.stderr
    # a composed entry stores its parents' transitions, so composing it again fits C/D and the correction on all
    assert card["fit"]["transitions"] > 0
    res = runner.invoke(_app(), ["compose", "point-reach-left+point-reach-up", "point-reach-up", "--name", "lu-u",
                                 "--correct", "--correction-iterations", "1", "--fit-steps", "5",
                                 "--bound-iterations", "1", "--eval-episodes", "1"])
    assert res.exit_code == 0, res.output
    again = Registry(root).show("lu-u")
    # evaluated on the tasks it adds up, weighted as composed: left 1/2 * 1/2, up 1/2 * 1/2 + 1/2
    assert again["leaf_tasks"] == [{"task": "point-reach-left", "weight": 0.25},
                                   {"task": "point-reach-up", "weight": 0.75}]
    assert again["task"] == "point-reach-left+point-reach-up" and again["metrics"]["reward_weights"] == [0.25, 0.75]
    assert again["bounds"]["available"] and not any("none from" in n for n in again["bounds"].get("notes", []))
    assert again["correction"]["transitions"] == again["fit"]["transitions"] > card["fit"]["transitions"]
    # the plain sum: weights 1,1, stored as such, with the continuous-bound caveat on the card
    res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up", "--weights", "1,1", "--name",
                                 "lu-sum", "--fit-steps", "5", "--bound-iterations", "1", "--eval-episodes", "0"])
    assert res.exit_code == 0, res.output
    card = Registry(root).show("lu-sum")
    assert card["weights"] == [1.0, 1.0] and not card["bounds"]["weights_sum_to_one"]
    # the divergence correction: fitted, on the card, the entry loads and acts; refused for a sum
    res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up", "--correct", "--name", "lu-dc",
                                 "--correction-iterations", "2", "--fit-steps", "5", "--no-bounds",
                                 "--eval-episodes", "1"])
    assert res.exit_code == 0, res.output
    assert "divergence correction" in res.output and "(+ 5 before" in res.output  # the table may wrap
    card = Registry(root).show("lu-dc")
    assert card["correction"]["iterations"] == 2 and card["networks"]["correction_hidden"] == [64, 64]
    assert card["correction"]["transitions"] > 0
    assert card["fit"]["steps_before_correction"] == card["fit"]["steps"] == 5 and card["fit"]["lr"] == 3e-4
    _assert_same_as_bench_compose_arm(Registry(root), ["point-reach-left", "point-reach-up"], "lu-dc", 5, 2)
    res = runner.invoke(_app(), ["eval", "lu-dc", "--task", "point-reach-left+point-reach-up", "--episodes", "1",
                                 "--greedy", "4", "--json"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up", "--correct", "--weights", "1,1",
                                 "--name", "lu-dc-sum", "--fit-steps", "5", "--no-bounds", "--eval-episodes", "0"])
    assert res.exit_code != 0 and "summing to 1" in res.output and "Traceback" not in res.output
    assert "lu-dc-sum" not in [e["name"] for e in Registry(root).list()]
    # a corrected composition composed again adds its Q_i only (flattening drops C): said on the card and printed
    res = runner.invoke(_app(), ["compose", "lu-dc", "point-reach-left", "--name", "dcnest", "--fit-steps", "5",
                                 "--no-bounds", "--eval-episodes", "0", "--no-correct"])
    assert res.exit_code == 0 and "note" in res.output and "carried" in res.output, res.output  # a table row
    assert Registry(root).show("dcnest")["notes"] == [
        "lu-dc@1's divergence correction C is not carried over: this composition adds its Q_i only "
        "(--correct fits a C for this composition)"]
    # a stray folder of an entry's name in the working folder does not silently hide the entry
    monkeypatch.chdir(tmp_path)
    (tmp_path / "lu-dc").mkdir()
    res = runner.invoke(_app(), ["eval", "lu-dc", "--episodes", "1"])
    assert res.exit_code == 1 and "for the registry entry write lu-dc@1" in res.stderr, res.output
    # parents trained with no stored sample (state_sample=0) compose with no bounds and refuse --correct, in one line
    for task in ("point-reach-left", "point-reach-up"):
        res = runner.invoke(_app(), ["train", "--task", task, "--steps", "120", "--eval-every", "0", "--quiet",
                                     "--name", f"{task}-0", "--set", "state_sample=0", *tiny])
        assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["compose", "point-reach-left-0", "point-reach-up-0", "--fit-steps", "0",
                                 "--bound-iterations", "1", "--eval-episodes", "0", "--name", "empty"])
    assert res.exit_code == 0, res.output
    assert Registry(root).show("empty")["fit"].get("transitions") is None
    res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up-0", "--correct", "--fit-steps", "5",
                                 "--no-bounds", "--eval-episodes", "0", "--name", "half"])
    assert res.exit_code == 1 and "point-reach-up-0@1" in res.stderr, res.output
    # .pt exports carry their replay samples: composing exports fits and bounds like entries do
    for name in ("point-reach-left", "point-reach-up"):
        assert runner.invoke(_app(), ["registry", "export", name, "-o", str(tmp_path / f"{name}.pt")]).exit_code == 0
    res = runner.invoke(_app(), ["compose", str(tmp_path / "point-reach-left.pt"), str(tmp_path / "point-reach-up.pt"),
                                 "--name", "from-pt", "--fit-steps", "5", "--bound-iterations", "1",
                                 "--eval-episodes", "0"])
    assert res.exit_code == 0, res.output
    card = Registry(root).show("from-pt")
    assert card["fit"]["states"] > 0 and card["bounds"]["available"]


def test_two_composes_into_one_name_at_once_give_two_valid_versions(tmp_path):
    """Two ``csql compose`` processes of the same parents into the same name, started together: the registry's lock
    gives them versions 1 and 2, both whole (hashes verified), and no temp folder is left."""
    root = tmp_path / "reg"
    tiny = [f"--set={s}" for s in TINY_SQL]
    for task in ("point-reach-left", "point-reach-up"):
        res = runner.invoke(_app(), ["train", "--task", task, "--steps", "120", "--eval-every", "0", "--quiet",
                                     "--registry", str(root), *tiny])
        assert res.exit_code == 0, res.output
    cmd = [sys.executable, "-m", "composable_sql.cli.main", "compose", "point-reach-left", "point-reach-up",
           "--registry", str(root), "--name", "both", "--fit-steps", "3", "--no-bounds", "--eval-episodes", "0",
           "--correction-iterations", "1", "--threads", "1"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    reg = Registry(root)
    assert reg.versions("both") == [1, 2]
    assert all(ok for _, ok, _ in reg.verify("both"))
    assert not [p for p in (root / "both").iterdir() if p.name.startswith(".tmp")]
