"""n-step TD targets: the replay's windows against a brute-force walk, and the learner's target."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from composable_sql.config_fields import apply_overrides, validate_config
from composable_sql.errors import CsqlError
from composable_sql.learners.replay import ReplayBuffer
from composable_sql.learners.sql import SoftQLearner
from composable_sql.storage.cards import trained_card
from composable_sql.tasks import get_task, make_env
from composable_sql.training.algos import train_on_task
from tests.helpers import TINY_SQL, tiny_sql_config


def brute_force(log: list[tuple], start: int, n: int, gamma: float) -> tuple[float, int, int]:
    """Walk the time-ordered transitions from ``start``: (m-step return, index of the last one, m)."""
    ret, k = 0.0, 0
    while k < n and start + k < len(log):
        rew, term, trunc = log[start + k]
        ret += gamma ** k * rew
        k += 1
        if term or trunc:
            break
    return ret, start + k - 1, k


@settings(max_examples=60, deadline=None)
@given(
    steps=st.integers(1, 30),
    capacity=st.integers(1, 12),
    n=st.integers(1, 6),
    ends=st.lists(st.sampled_from(["", "term", "trunc"]), min_size=30, max_size=30),
)
def test_window_matches_a_brute_force_walk_through_the_ring(steps, capacity, n, ends):
    gamma = 0.9
    buf = ReplayBuffer(1, 1, capacity)
    log = []
    for i in range(steps):
        term, trunc = ends[i] == "term", ends[i] == "trunc"
        buf.add([i], [100.0 + i], float(i + 1), [i + 1], term, trunc)
        log.append((float(i + 1), term, trunc))
    oldest = steps - len(buf)  # time index of the oldest stored transition
    slots = np.array([(oldest + j) % capacity for j in range(len(buf))])
    rew, last, m = buf.n_step_window(slots, n, gamma)
    for j in range(len(slots)):
        ret, last_t, k = brute_force(log, oldest + j, n, gamma)
        assert m[j] == k
        assert rew[j] == pytest.approx(ret, rel=1e-6)
        assert last[j] == last_t % capacity
        assert buf.next_obs[last[j], 0] == last_t + 1  # s_{t+m}: the next state of the window's last step


def test_sample_one_step_is_unchanged_and_n_step_carries_the_discount():
    buf = ReplayBuffer(1, 1, 16)
    for i in range(10):
        buf.add([i], [0.0], 1.0, [i + 1], False, i == 4)  # an episode ends (time limit) at i = 4
    one = buf.sample(8, np.random.default_rng(0), torch.device("cpu"))
    assert "discount" not in one  # 1-step batches are exactly the old ones
    b = buf.sample(64, np.random.default_rng(0), torch.device("cpu"), n_step=3, gamma=0.5)
    start = b["obs"][:, 0].long()
    m = torch.log(b["discount"]) / np.log(0.5)
    assert torch.allclose(b["next_obs"][:, 0], start + m)  # the window ends at s_{t+m}
    assert torch.allclose(b["rew"], (1 - 0.5 ** m) / (1 - 0.5))  # sum_{k<m} 0.5^k
    assert bool((m[start == 3] == 2).all()) and bool((m[start == 8] == 2).all())  # cut at i = 4 / the newest
    assert bool((m[start <= 2] == 3).all())
    idx = np.random.default_rng(0).integers(0, 10, 64)  # the same draw as 1-step sampling: same rng use
    np.testing.assert_array_equal(b["obs"].numpy(), buf.obs[idx])


def test_learner_target_uses_gamma_to_the_window_length():
    learner = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5, gamma=0.9, n_step=3), "cpu", 0)
    assert learner.n_step == 3
    b = {"obs": torch.zeros(2, 2), "act": torch.zeros(2, 2), "rew": torch.tensor([2.0, 2.0]),
         "next_obs": torch.ones(2, 2), "terminated": torch.zeros(2), "truncated": torch.zeros(2)}
    learner.gen.manual_seed(5)
    y1 = learner.td_target(b)  # 1-step rows: y = r + 0.9 V
    learner.gen.manual_seed(5)
    y3 = learner.td_target({**b, "discount": torch.tensor([0.9, 0.9 ** 3])})
    v = (y1 - 2.0) / 0.9
    assert y3[0].item() == pytest.approx(y1[0].item())
    assert y3[1].item() == pytest.approx(2.0 + 0.9 ** 3 * v[1].item(), rel=1e-5)
    learner.gen.manual_seed(5)
    assert learner.td_target({**b, "discount": torch.tensor([0.9, 0.729]), "terminated": torch.ones(2)}).tolist() \
        == pytest.approx([2.0, 2.0])  # a terminated window does not bootstrap


def test_n_step_must_be_positive():
    with pytest.raises(CsqlError, match="n_step=0: must be >= 1"):
        validate_config(apply_overrides(tiny_sql_config(), strings=["n_step=0"]))


def test_n_step_training_runs_end_to_end_and_takes_another_path_than_one_step():
    """Wiring only (the loop passes n to the replay and the learner uses the window); the n-step target values
    themselves are checked against hand-computed returns above."""
    loop = {"warmup_steps": 50, "learning_starts": 50, "eval_every": 0, "eval_episodes": 2}
    a = train_on_task("multigoal", "sql", steps=150, seed=0, overrides=TINY_SQL, train_overrides=loop)
    b = train_on_task("multigoal", "sql", steps=150, seed=0, overrides=[*TINY_SQL, "n_step=3"], train_overrides=loop)
    pa = torch.cat([p.detach().flatten() for p in a.policy.parameters()])
    pb = torch.cat([p.detach().flatten() for p in b.policy.parameters()])
    assert torch.isfinite(pb).all() and not torch.equal(pa, pb)


def test_metaworld_tasks_default_to_5_step_targets_and_other_learners_ignore_it():
    pytest.importorskip("metaworld")
    from composable_sql.training.algos import prepare

    cfg = prepare("mw/reach-v3", "sql", steps=10)[2]
    assert (cfg.n_step, cfg.n_step_decay_steps, cfg.gamma) == (5, 30_000, 0.95)
    point = prepare("mw-reach-point-left", "sql", steps=10)[2]  # the single-goal variants keep their measured settings
    assert (point.n_step, point.gamma, point.reward_center) == (5, 0.99, 0.0)
    assert prepare("mw-explore", "sql", steps=10)[2].gamma == 0.99
    ddpg = prepare("mw/reach-v3", "ddpg", steps=10)[2]
    assert not hasattr(ddpg, "n_step")  # DDPG has 1-step targets only
    assert ddpg.gamma == 0.95  # a task default reaches every learner with the field (measured for SQL only)
    assert prepare("multigoal", "sql", steps=10)[2].n_step == 1


def test_n_step_decays_linearly_to_one_and_the_learner_follows_it():
    from composable_sql.learners.sql import n_step_at

    assert [n_step_at(5, 100, t) for t in (0, 12, 13, 50, 99, 100, 10_000)] == [5, 5, 4, 3, 1, 1, 1]
    assert n_step_at(5, 0, 10_000) == 5  # no decay
    learner = SoftQLearner(2, 2, tiny_sql_config(n_step=5, n_step_decay_steps=100), "cpu", 0)
    learner.updates = 50
    assert learner.n_step == 3
    assert n_step_at(1, 100, 0) == 1  # a decay on 1-step targets does nothing (so --set n_step=1 alone works)
    with pytest.raises(CsqlError, match="n_step_decay_steps=-1: must be >= 0"):
        validate_config(apply_overrides(tiny_sql_config(), strings=["n_step_decay_steps=-1"]))


def test_reward_centering_subtracts_the_running_mean_per_step_of_the_window():
    from composable_sql.maxent.soft_value import batch_reward_mean, centered_return

    gamma = 0.9
    rew = torch.tensor([3.0, 3.0 + 0.9 * 3.0, 1.0])  # 1-, 2- and 1-step returns of rewards 3, 3 and 1
    disc = torch.tensor([0.9, 0.81, 0.9])
    assert batch_reward_mean(rew, disc, gamma) == pytest.approx((3 + 3 + 1) / 3)
    assert centered_return(rew, disc, gamma, 2.0).tolist() == pytest.approx([1.0, 1.0 + 0.9, -1.0])
    # the learner: r_bar starts at the first batch's mean, then moves beta of the way to each batch's mean
    learner = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5, gamma=gamma, reward_center=0.5), "cpu", 0)
    plain = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5, gamma=gamma), "cpu", 0)
    b = {"obs": torch.zeros(3, 2), "act": torch.zeros(3, 2), "rew": rew, "discount": disc,
         "next_obs": torch.ones(3, 2), "terminated": torch.zeros(3), "truncated": torch.zeros(3)}
    for lr in (learner, plain):
        lr.gen.manual_seed(5)
    y, y0 = learner.td_target(b), plain.td_target(b)
    r_bar = 7 / 3
    assert learner.reward_mean == pytest.approx(r_bar) and plain.reward_mean is None
    assert (y0 - y).tolist() == pytest.approx((r_bar * torch.tensor([1.0, 1.9, 1.0])).tolist(), rel=1e-5)
    learner.td_target({**b, "rew": rew + 2.0 * torch.tensor([1.0, 1.9, 1.0])})  # batch mean 7/3 + 2
    assert learner.reward_mean == pytest.approx(r_bar + 0.5 * 2.0)
    state = learner.state_dict()
    fresh = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5, gamma=gamma, reward_center=0.5), "cpu", 0)
    fresh.load_state_dict(state)
    assert fresh.reward_mean == pytest.approx(learner.reward_mean)  # a resumed run keeps r_bar


def test_reward_centering_is_validated():
    with pytest.raises(CsqlError, match="reward_center=-0.1: must be in"):
        validate_config(apply_overrides(tiny_sql_config(), None, ["reward_center=-0.1"]))


def test_reward_centered_training_runs_with_n_step_targets_and_reaches_the_card():
    loop = {"warmup_steps": 50, "learning_starts": 50, "eval_every": 0, "eval_episodes": 2}
    a = train_on_task("multigoal", "sql", steps=150, seed=0, overrides=[*TINY_SQL, "n_step=3"], train_overrides=loop)
    b = train_on_task("multigoal", "sql", steps=150, seed=0, overrides=[*TINY_SQL, "n_step=3", "reward_center=0.01"],
                      train_overrides=loop)
    pa = torch.cat([p.detach().flatten() for p in a.policy.parameters()])
    pb = torch.cat([p.detach().flatten() for p in b.policy.parameters()])
    assert torch.isfinite(pb).all() and not torch.equal(pa, pb)
    # r_bar reaches the card of a centered policy (and only of one), so its Q offset r_bar / (1 - gamma) is readable
    spec, env = get_task("multigoal"), make_env("multigoal")
    assert a.reward_mean is None and "reward_mean" not in trained_card(spec, env, a, "sql", "c")
    assert isinstance(b.reward_mean, float) and np.isfinite(b.reward_mean) and b.reward_mean != 0.0
    assert trained_card(spec, env, b, "sql", "c")["reward_mean"] == b.reward_mean
