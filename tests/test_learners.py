import numpy as np
import pytest
import torch

from composable_sql.learners.ddpg import DDPGConfig, DDPGLearner
from composable_sql.learners.replay import ReplayBuffer
from composable_sql.learners.sql import SoftQLearner
from composable_sql.training.algos import train_on_task
from tests.helpers import TINY_SQL, tiny_sql_config


def batch_of(obs_dim=2, act_dim=2, n=2):
    return {
        "obs": torch.zeros(n, obs_dim),
        "act": torch.zeros(n, act_dim),
        "rew": torch.ones(n),
        "next_obs": torch.ones(n, obs_dim),
        "terminated": torch.tensor([1.0, 0.0]),
        "truncated": torch.tensor([0.0, 1.0]),
    }


def test_terminated_stops_bootstrapping_truncated_does_not():
    learner = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5, gamma=0.9), "cpu", 0)
    b = batch_of()
    y = learner.td_target(b)
    assert y[0].item() == pytest.approx(1.0)  # terminated: y = r
    # truncated: y = r + gamma V(s'), with V(s') from the same estimator and noise stream
    learner.gen.manual_seed(123)
    y2 = learner.td_target(b)
    learner.gen.manual_seed(123)
    y_boot = learner.td_target({**b, "terminated": torch.zeros(2)})
    assert y2[1].item() == pytest.approx(y_boot[1].item())
    assert abs(y_boot[1].item() - 1.0) > 1e-3  # it did bootstrap


def test_ddpg_target_masks_termination_too():
    learner = DDPGLearner(2, 2, DDPGConfig(hidden=(16, 16), gamma=0.9), "cpu", 0)
    with torch.no_grad():
        for p in learner.q_target.parameters():
            p.fill_(0.1)
    b = batch_of()
    q_next = learner.q_target(b["next_obs"], learner._mu(learner.actor_target, b["next_obs"]))
    y = learner.td_target(b)  # what update() regresses on
    assert y[0].item() == pytest.approx(1.0)  # terminated: y = r
    assert y[1].item() == pytest.approx(1.0 + 0.9 * q_next[1].item())  # truncated: bootstraps
    assert abs(q_next[1].item()) > 1e-3


def test_replay_keeps_terminated_and_truncated_apart_and_round_trips():
    buf = ReplayBuffer(2, 1, capacity=4)
    for i in range(6):
        buf.add([i, i], [0.1 * i], float(i), [i + 1, i + 1], terminated=(i == 4), truncated=(i == 5))
    assert len(buf) == 4 and buf.ptr == 2
    assert buf.terminated.tolist() == [1.0, 0.0, 0.0, 0.0]  # slot 0 holds i=4
    assert buf.truncated.tolist() == [0.0, 1.0, 0.0, 0.0]  # slot 1 holds i=5
    other = ReplayBuffer(2, 1, capacity=4)
    other.load_state_dict(buf.state_dict())
    for f in ReplayBuffer.FIELDS:
        np.testing.assert_array_equal(getattr(other, f), getattr(buf, f))


def test_replay_state_with_an_impossible_pointer_or_row_count_is_refused():
    buf = ReplayBuffer(2, 1, capacity=4)
    for i in range(3):
        buf.add([i, i], [0.1 * i], float(i), [i + 1, i + 1], terminated=False, truncated=False)
    good = buf.state_dict()
    for change, message in (({"ptr": -1}, "pointer -1 / size 3"), ({"ptr": 1}, "pointer 1 / size 3"),
                            ({"size": 5}, "pointer 3 / size 5"), ({"obs": good["obs"][:2]}, "obs has 2 rows")):
        other = ReplayBuffer(2, 1, capacity=4)
        with pytest.raises(ValueError, match=message):
            other.load_state_dict({**good, **change})
        assert len(other) == 0 and other.ptr == 0  # nothing half-loaded
    other = ReplayBuffer(2, 1, capacity=4)
    other.load_state_dict(good)
    assert len(other) == 3 and other.ptr == 3


def params(policy):
    return torch.cat([p.detach().flatten() for p in policy.parameters()])


LOOP = {"warmup_steps": 50, "learning_starts": 50, "eval_every": 0, "eval_episodes": 2}


@pytest.mark.parametrize("algo", ["sql", "ddpg"])
def test_same_seed_gives_identical_parameters(algo):
    sets = TINY_SQL if algo == "sql" else ["hidden=32,32", "batch_size=32"]
    a = train_on_task("multigoal", algo, steps=200, seed=3, overrides=sets, train_overrides=LOOP)
    b = train_on_task("multigoal", algo, steps=200, seed=3, overrides=sets, train_overrides=LOOP)
    c = train_on_task("multigoal", algo, steps=200, seed=4, overrides=sets, train_overrides=LOOP)
    assert torch.equal(params(a.policy), params(b.policy))
    assert not torch.equal(params(a.policy), params(c.policy))


@pytest.mark.parametrize("algo", ["sql", "ddpg"])
def test_train_then_resume_equals_one_long_run(algo, tmp_path):
    sets = {"sql": TINY_SQL, "ddpg": ["hidden=32,32", "batch_size=32"]}[algo]
    full = train_on_task("multigoal", algo, steps=260, seed=1, overrides=sets, train_overrides=LOOP)
    ck = tmp_path / "ck.pt"
    # 130 steps is mid-episode (horizon 30), so the resume must rebuild the episode state
    train_on_task("multigoal", algo, steps=130, seed=1, overrides=sets, train_overrides=LOOP, checkpoint=ck)
    resumed = train_on_task("multigoal", algo, steps=260, seed=1, overrides=sets, train_overrides=LOOP, resume=ck)
    assert torch.equal(params(full.policy), params(resumed.policy))
    assert full.result.episodes == resumed.result.episodes


def test_resume_refuses_a_checkpoint_of_another_config(tmp_path):
    from composable_sql.errors import CsqlError

    ck = tmp_path / "ck.pt"
    train_on_task("multigoal", "sql", steps=60, seed=1, overrides=TINY_SQL, train_overrides=LOOP, checkpoint=ck)
    with pytest.raises(CsqlError, match="checkpoint was made with"):
        train_on_task("multigoal", "sql", steps=80, seed=2, overrides=TINY_SQL, train_overrides=LOOP, resume=ck)


def test_alpha_stays_fixed_when_training_from_scratch():
    learner = SoftQLearner(2, 2, tiny_sql_config(alpha=0.5), "cpu", 0)
    for _ in range(3):
        learner.update(batch_of())
    assert learner.policy.alpha == 0.5 and learner.alpha_schedule(10**6) == 0.5


def _edit_checkpoint_config(ck, edit) -> None:
    """Rewrite the learner config recorded in a checkpoint's metadata (as an older version of csql wrote it)."""
    import json

    state = torch.load(ck, weights_only=True)
    meta = json.loads(state["meta"])
    edit(meta["config"])
    state["meta"] = json.dumps(meta)
    torch.save(state, ck)


def test_a_checkpoint_from_before_a_config_field_existed_resumes_at_its_original_value(tmp_path):
    """A checkpoint whose config lacks reward_center (written before the field) resumes a run at 0 only."""
    from composable_sql.errors import CsqlError

    ck = tmp_path / "ck.pt"
    train_on_task("multigoal", "sql", steps=60, seed=1, overrides=TINY_SQL, train_overrides=LOOP, checkpoint=ck)
    _edit_checkpoint_config(ck, lambda c: c.pop("reward_center"))
    out = train_on_task("multigoal", "sql", steps=80, seed=1, overrides=TINY_SQL, train_overrides=LOOP, resume=ck)
    assert out.result.steps == 80
    with pytest.raises(CsqlError, match="config.reward_center=0.0, this run has 0.01"):
        train_on_task("multigoal", "sql", steps=80, seed=1, overrides=[*TINY_SQL, "reward_center=0.01"],
                      train_overrides=LOOP, resume=ck)


def test_a_checkpoint_naming_a_removed_field_resumes_at_its_default_and_is_refused_at_another_value(tmp_path):
    """Fields removed since (config_fields.REMOVED_FIELDS): at the value runs now behave as, the checkpoint resumes;
    at another one it is refused in one line naming the field."""
    from composable_sql.config_fields import REMOVED_FIELDS
    from composable_sql.errors import CsqlError

    ck = tmp_path / "ck.pt"
    train_on_task("multigoal", "sql", steps=60, seed=1, overrides=TINY_SQL, train_overrides=LOOP, checkpoint=ck)
    _edit_checkpoint_config(ck, lambda c: c.update(REMOVED_FIELDS["sql"]))
    out = train_on_task("multigoal", "sql", steps=80, seed=1, overrides=TINY_SQL, train_overrides=LOOP, resume=ck)
    assert out.result.steps == 80
    _edit_checkpoint_config(ck, lambda c: c.update(twin_q=True))
    with pytest.raises(CsqlError) as err:
        train_on_task("multigoal", "sql", steps=90, seed=1, overrides=TINY_SQL, train_overrides=LOOP, resume=ck)
    assert str(err.value) == ("checkpoint config field twin_q=True is no longer supported (removed in issue 36); "
                              "start the run afresh")


def test_setting_a_removed_field_says_it_was_removed():
    from composable_sql.errors import CsqlError
    from composable_sql.training.algos import prepare

    with pytest.raises(CsqlError, match="set twin_q: this option was removed in issue 36"):
        prepare("multigoal", "sql", overrides=["twin_q=true"])
    with pytest.raises(CsqlError, match="set fourier: this option was removed"):
        prepare("maze-two-routes", "soft-dqn", overrides=["fourier=2"])
    with pytest.raises(CsqlError, match="set twin_q: unknown field"):  # DDPG never had it
        prepare("multigoal", "ddpg", overrides=["twin_q=true"])
