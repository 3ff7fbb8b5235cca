"""Fine-tuning (csql finetune): init loading and conversion, alpha / noise-bank schedules, refusals, CLI."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from composable_sql.composition.qsum import compose_continuous
from composable_sql.errors import CsqlError
from composable_sql.maxent.temperature import LogLinearAlpha
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.models.networks import QNetwork
from composable_sql.storage.registry import Registry
from composable_sql.training.finetune import (
    FINETUNE_LEARNING_STARTS,
    Schedule,
    bank_size_schedule,
    build_learner,
    default_anneal_steps,
    init_arrays_equal,
    merge_weighted_q,
    plan_finetune,
    run_finetune,
)
from tests.helpers import TINY_SQL

runner = CliRunner()
TINY = [f"--set={s}" for s in TINY_SQL if not s.startswith("hidden")]
"""Fine-tuning --set values: the tiny learner settings except hidden (the init's networks are kept)."""
FAST = ["--steps", "300", "--set", "learning_starts=50", "--eval-every", "300", "--eval-episodes", "2", "--quiet",
        *TINY]


def _app():
    from composable_sql.cli.main import app

    return app


def _invoke(args: list[str]):
    return runner.invoke(_app(), args)


@pytest.fixture(scope="module")
def reg(tmp_path_factory) -> Path:
    """A registry with tiny pretrained entries: two soft point reaches, a DDPG one, and their composition."""
    root = tmp_path_factory.mktemp("ftreg")
    tiny = [f"--set={s}" for s in TINY_SQL] + ["--set=learning_starts=50", "--set=warmup_steps=50"]
    common = ["--steps", "300", "--eval-every", "300", "--eval-episodes", "1", "--quiet", "--registry", str(root)]
    for task in ("point-reach-left", "point-reach-up"):
        res = _invoke(["train", "--task", task, *common, *tiny])
        assert res.exit_code == 0, res.output
    ddpg = ["--set=hidden=32,32", "--set=batch_size=32", "--set=learning_starts=50", "--set=warmup_steps=50"]
    res = _invoke(["train", "--task", "point-reach-left", "--algo", "ddpg", "--name", "left-ddpg", *common, *ddpg])
    assert res.exit_code == 0, res.output
    res = _invoke(["compose", "point-reach-left", "point-reach-up", "--fit-steps", "20", "--no-bounds",
                   "--no-correct", "--eval-episodes", "0", "--registry", str(root)])  # a corrected one cannot be merged
    assert res.exit_code == 0, res.output
    return root


def _refs(root: Path) -> list[str]:
    return [e.ref for e in Registry(root).entries()]


# --------------------------------------------------------------------------- schedules (plain functions)
def test_default_anneal_is_half_the_updates_the_run_makes():
    # updates at env steps t = learning_starts .. steps (replay size t), one per step
    assert default_anneal_steps(1000, 256) == (1000 - 256 + 1) // 2
    assert default_anneal_steps(1000, 0, 2) == 1000
    assert default_anneal_steps(10, 256) == 1  # no update at all: a degenerate but valid K


def test_bank_size_is_log_linear_between_its_ends_and_nested():
    size = bank_size_schedule(64, 4, 100)
    assert size(0) == 64 and size(100) == 4 and size(10_000) == 4
    assert size(50) == round(np.exp(0.5 * (np.log(64) + np.log(4))))  # the geometric mean, 16
    sizes = [size(t) for t in range(101)]
    assert all(a >= b for a, b in zip(sizes, sizes[1:], strict=False))


def test_noise_comes_only_from_the_active_rows_of_the_bank():
    pol = EnergyPolicy(2, 3, (8,), 1.0, 0.9)
    bank = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    pol.set_noise_bank(bank, 4)
    gen = torch.Generator().manual_seed(1)
    xi = pol.noise((50, 7), gen).reshape(-1, 3)
    hits = (xi[:, None, :] == bank[None]).all(-1)  # [N, 10]
    assert hits.any(1).all() and not hits[:, 4:].any()
    assert hits[:, :4].any(0).all()  # every active row is used
    # the spec carries the active rows, so a reloaded policy samples the same set
    again = EnergyPolicy(**pol.spec())
    torch.testing.assert_close(again.noise_bank, bank[:4])
    pol.set_noise_bank(None)
    assert "noise_bank" not in pol.spec()


# --------------------------------------------------------------------------- composed inits: exact merge
def test_merged_q_is_exactly_the_weighted_sum_of_the_constituents():
    torch.manual_seed(0)
    qs = [QNetwork(3, 2, (16, 8)), QNetwork(3, 2, (4, 12)), QNetwork(3, 2, (8, 8))]
    w = [0.5, 0.2, 1.3]
    merged = merge_weighted_q(qs, w)
    assert [merged.net.state_in.out_features, merged.net.body[0].out_features] == [28, 28]
    obs, act = torch.randn(5, 3), torch.rand(5, 9, 2) * 2 - 1
    want = sum(wi * q(obs, act) for q, wi in zip(qs, w, strict=True))
    torch.testing.assert_close(merged(obs, act), want, atol=1e-5, rtol=1e-5)
    with pytest.raises(CsqlError, match="different numbers of hidden layers"):
        merge_weighted_q([QNetwork(3, 2, (8, 8)), QNetwork(3, 2, (8,))], [0.5, 0.5])


def test_composed_init_becomes_a_plain_policy_with_the_same_q_and_sampler(reg):
    plan = plan_finetune("point-reach-left+point-reach-up", "point-reach-left+point-reach-up", steps=100,
                         registry=reg)
    composed, _ = Registry(reg).load("point-reach-left+point-reach-up")
    pol = plan.init.policy
    assert type(pol) is EnergyPolicy and pol.hidden == (64, 64)  # 32 + 32 per layer
    obs = torch.randn(16, 2) * 3
    act = torch.rand(16, 5, 2) * 2 - 1
    torch.testing.assert_close(pol.q(obs, act), composed.q(obs, act), atol=1e-5, rtol=1e-5)
    xi = torch.randn(16, 5, 2)
    torch.testing.assert_close(pol.sampler(obs, xi), composed.sampler(obs, xi))
    assert any("merged exactly" in n for n in plan.init.notes)
    # a rebuilt fresh composition of the same parents has the same Q_Sigma
    left, _ = Registry(reg).load("point-reach-left")
    up, _ = Registry(reg).load("point-reach-up")
    fresh = compose_continuous([left, up])
    torch.testing.assert_close(pol.q(obs, act), fresh.q(obs, act), atol=1e-5, rtol=1e-5)


# --------------------------------------------------------------------------- the learner starts from the init
def _batch(n: int = 32, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(n, 2, generator=g) * 3, "act": torch.rand(n, 2, generator=g) * 2 - 1,
            "rew": torch.randn(n, generator=g), "next_obs": torch.randn(n, 2, generator=g) * 3,
            "terminated": torch.zeros(n)}


def test_learner_starts_from_the_init_weights_and_target(reg):
    plan = plan_finetune("point-reach-left", "point-reach-up", steps=300, overrides=TINY_SQL[1:], registry=reg)
    parent, _ = Registry(reg).load("point-reach-left")
    learner = build_learner(plan)
    assert init_arrays_equal(learner.policy, parent)
    assert init_arrays_equal(learner.q_target, parent.q)
    assert plan.tcfg.warmup_steps == 0 and plan.tcfg.learning_starts == FINETUNE_LEARNING_STARTS
    assert plan.cfg.hidden == (32, 32) and plan.cfg.gamma == parent.gamma
    learner.update(_batch())
    assert not init_arrays_equal(learner.policy, parent)  # it does train


def test_alpha_follows_the_log_linear_schedule_in_every_part_of_the_update(reg):
    a0, a1, k = 2.0, 0.01, 6
    plan = plan_finetune("point-reach-left", "point-reach-up", steps=300, alpha_start=a0, alpha_final=a1,
                         anneal_steps=k, overrides=TINY_SQL[1:], registry=reg)
    learner = build_learner(plan)
    schedule = LogLinearAlpha(a0, a1, k)
    seen: dict[str, list[float]] = {"td": [], "svgd": []}
    td, sl = learner.td_target, learner.sampler_loss
    learner.td_target = lambda b: (seen["td"].append(learner.alpha), td(b))[1]
    learner.sampler_loss = lambda o: (seen["svgd"].append(learner.policy.alpha), sl(o))[1]
    assert learner.policy.alpha == schedule(0) == a0
    for t in range(k + 3):
        learner.update(_batch(seed=t))
        assert learner.policy.alpha == pytest.approx(schedule(t + 1), rel=1e-12)
    want = [schedule(t) for t in range(k + 3)]
    assert seen["td"] == pytest.approx(want, rel=1e-12) and seen["svgd"] == pytest.approx(want, rel=1e-12)
    assert learner.policy.alpha == pytest.approx(a1)
    assert want[3] == pytest.approx(np.exp(np.log(a0) + 0.5 * (np.log(a1) - np.log(a0))))


def test_fine_tuning_noise_bank_shrinks_and_every_xi_comes_from_it(reg):
    plan = plan_finetune("point-reach-left", "point-reach-up", steps=300, anneal_steps=4, noise_samples=8,
                         noise_samples_final=2, overrides=TINY_SQL[1:], registry=reg)
    learner = build_learner(plan)
    bank = learner.policy.noise_bank.clone()
    seen: list[tuple[int, torch.Tensor]] = []
    forward = learner.policy.sampler.forward

    def spy(obs, xi):
        seen.append((learner.policy.noise_bank_size, xi.detach().reshape(-1, 2)))
        return forward(obs, xi)

    learner.policy.sampler.forward = spy
    sizes = [8, 6, 4, 3, 2, 2, 2]  # round(8 (2/8)^(t/4)), worked by hand: 8, 5.66, 4, 2.83, then 2 from t = 4
    for t in range(6):
        learner.update(_batch(seed=t))
        assert learner.policy.noise_bank_size == sizes[t + 1]
        learner.act(np.zeros(2, np.float32))
    assert seen and {m for m, _ in seen} == set(sizes)
    for m, xi in seen:
        assert (xi[:, None, :] == bank[None, :m]).all(-1).any(1).all()


# --------------------------------------------------------------------------- CLI end to end
def test_cli_finetune_saves_a_finetuned_entry_naming_its_parent(reg):
    res = _invoke(["finetune", "--init", "point-reach-left", "--task", "point-reach-up", "--registry", str(reg),
                   "--alpha-final", "0.01", "--anneal-steps", "100", *FAST])
    assert res.exit_code == 0, res.output
    assert "point-reach-up-finetuned@1" in res.output and "evaluate: csql eval" in res.output
    parent_card = Registry(reg).show("point-reach-left@1")
    card = Registry(reg).show("point-reach-up-finetuned@1")
    assert card["kind"] == "finetuned" and card["task"] == "point-reach-up" and card["algo"] == "sql"
    (p,) = card["parents"]
    assert p["ref"] == "point-reach-left@1" and p["source"] == "registry"
    assert p["weights_sha256"] == parent_card["files"]["weights.safetensors"]
    ft = card["finetune"]
    assert ft["alpha"] == {**ft["alpha"], "start": 1.0, "final": 0.01, "anneal_steps": 100}
    assert ft["noise_samples"] is None and ft["loop"]["warmup_steps"] == 0
    assert card["alpha"] == pytest.approx(LogLinearAlpha(1.0, 0.01, 100)(300 - 50 + 1))
    assert card["curve"] and card["curve"][-1]["step"] == 300 and card["command"].startswith("csql ")
    res = _invoke(["eval", str(Registry(reg).resolve("point-reach-up-finetuned@1")), "--task", "point-reach-up",
                   "--episodes", "2", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 2


def test_cli_zero_update_finetune_saves_the_init_weights_unchanged(reg):
    res = _invoke(["finetune", "--init", "point-reach-left", "--task", "point-reach-up", "--registry", str(reg),
                   "--name", "zero", "--steps", "30", "--set", "learning_starts=1000", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "no gradient update" in res.output
    parent = load_file(Registry(reg).resolve("point-reach-left@1") / "weights.safetensors")
    saved = load_file(Registry(reg).resolve("zero@1") / "weights.safetensors")
    assert parent.keys() == saved.keys() and all(torch.equal(parent[k], saved[k]) for k in parent)


def test_cli_finetune_from_a_pt_export_records_the_file_and_its_hash(reg, tmp_path):
    pt = tmp_path / "maxent_pretrain.pt"
    assert _invoke(["registry", "export", "point-reach-left", "-o", str(pt), "--registry", str(reg)]).exit_code == 0
    res = _invoke(["finetune", "--init", str(pt), "--task", "point-reach-left+point-reach-up", "--registry", str(reg),
                   "--name", "from-pt", "--noise-samples", "16", "--noise-samples-final", "4", "--anneal-steps",
                   "50", *FAST])
    assert res.exit_code == 0, res.output
    card = Registry(reg).show("from-pt")
    (p,) = card["parents"]
    assert p["source"] == "pt" and p["path"] == str(pt.resolve()) and p["ref"] == "point-reach-left@1"
    assert p["file_sha256"] == hashlib.sha256(pt.read_bytes()).hexdigest()
    assert card["finetune"]["noise_samples"]["final"] == 4 and len(card["policy_spec"]["noise_bank"]) == 4
    policy, _ = Registry(reg).load("from-pt")
    assert policy.noise_bank_size == 4


def test_cli_finetune_from_a_plain_policy_folder_names_the_folder(reg, tmp_path):
    folder = tmp_path / "plain"
    res = _invoke(["train", "--task", "point-reach-left", "--steps", "60", "--out", str(folder), "--eval-every", "60",
                   "--eval-episodes", "1", "--quiet", *[f"--set={s}" for s in TINY_SQL], "--set=learning_starts=30",
                   "--set=warmup_steps=30"])
    assert res.exit_code == 0, res.output
    res = _invoke(["finetune", "--init", str(folder), "--task", "point-reach-up", "--registry", str(reg),
                   "--name", "from-folder", *FAST])
    assert res.exit_code == 0, res.output
    (p,) = Registry(reg).show("from-folder")["parents"]
    assert p["source"] == "folder" and p["ref"] == p["path"] == str(folder.resolve())
    assert "fine-tuned None" not in res.stdout and "fine-tuned " in res.stdout


def test_cli_finetunes_a_ddpg_init_as_a_soft_policy(reg):
    res = _invoke(["finetune", "--init", "left-ddpg", "--task", "point-reach-left", "--registry", str(reg),
                   "--name", "ddpg-ft", *FAST])
    assert res.exit_code == 0, res.output
    card = Registry(reg).show("ddpg-ft")
    assert card["parents"][0]["algo"] == "ddpg" and card["policy_spec"]["noise_scale"] == 1.0
    assert any("noise_scale 0 -> 1" in n for n in card["finetune"]["conversion"])
    parent, _ = Registry(reg).load("left-ddpg")
    assert parent.noise_scale == 0.0


def test_cli_finetunes_a_composed_init_on_the_combined_task(reg):
    res = _invoke(["finetune", "--init", "point-reach-left+point-reach-up", "--task",
                   "point-reach-left+point-reach-up", "--registry", str(reg), *FAST])
    assert res.exit_code == 0, res.output
    card = Registry(reg).show("point-reach-left+point-reach-up-finetuned")
    assert card["parents"][0]["kind"] == "composed" and card["policy_class"] == "EnergyPolicy"
    assert card["networks"]["hidden"] == [64, 64] and card["metrics"]["episodes"] == 2


# --------------------------------------------------------------------------- refusals: one line, nothing written
class _Boom:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):  # unpickling would create the marker file
        return (open, (self.marker, "w"))


def _corrupt_entry(root: Path) -> str:
    """A copy of point-reach-left with its weights file altered: its sha256 no longer matches the card."""
    import shutil

    src = Registry(root).resolve("point-reach-left@1")
    dst = root.parent / f"{root.name}-corrupt"
    shutil.copytree(src, dst, dirs_exist_ok=True)
    w = dst / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 0xFF
    w.write_bytes(bytes(data))
    return str(dst)


@pytest.mark.parametrize(
    "make_init, task, extra, message",
    [
        (lambda r, t: "point-reach-left", "mw/reach-v3", [],
         "observation space shape is [2] in the init but [39] in the task"),
        (lambda r, t: "point-reach-left", "maze-two-routes", [], "discrete actions"),
        (lambda r, t: (t / "junk.pt").write_bytes(b"not a torch file") and str(t / "junk.pt"), "point-reach-up", [],
         "refused"),
        (lambda r, t: _corrupt_entry(r), "point-reach-up", [], "corrupt"),
        (lambda r, t: "no-such-entry", "point-reach-up", [], "no entry named 'no-such-entry'"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--set", "hidden=8,8"], "cannot be resized"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--alpha-final", "0"], "--alpha-final must be"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--set", "alpha=0.5"],
         "--set alpha: use --alpha-start / --alpha-final / --anneal-steps"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--set", "alpha_final=0.5"],
         "--set alpha_final: this option was removed in issue 36"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--noise-samples", "4", "--noise-samples-final", "9"],
         "--noise-samples-final must be in [1, --noise-samples=4]"),
        (lambda r, t: "point-reach-left", "point-reach-up", ["--noise-samples", "1000000000000"],
         "--noise-samples must be between 1 and 1000000"),
    ],
    ids=["other-spaces", "discrete-task", "corrupt-pt", "corrupt-entry", "unknown", "hidden", "alpha", "set-alpha",
         "set-removed-anneal", "bank", "huge-bank"],
)
def test_cli_refuses_bad_inits_in_one_line_and_writes_nothing(reg, tmp_path, make_init, task, extra, message):
    init = make_init(reg, tmp_path)
    before = _refs(reg)
    res = _invoke(["finetune", "--init", init, "--task", task, "--registry", str(reg), "--name", "refused",
                   "--steps", "100", "--quiet", *extra])
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], res.output
    assert _refs(reg) == before and not (reg / "refused").exists()


def test_a_pt_holding_a_pickled_object_is_refused_without_running_it(reg, tmp_path):
    marker = tmp_path / "executed"
    pt = tmp_path / "evil.pt"
    blob = {"csql_export": 1, "card": "{}", "weights": _Boom(str(marker))}
    torch.save(blob, pt)
    before = _refs(reg)
    res = _invoke(["finetune", "--init", str(pt), "--task", "point-reach-up", "--registry", str(reg), "--quiet"])
    assert res.exit_code == 1 and "weights_only=True" in res.output and "refused" in res.output, res.output
    assert not marker.exists() and _refs(reg) == before


def test_a_discrete_init_is_refused(tmp_path):
    from composable_sql.models.discrete_policies import TabularPolicy

    root = tmp_path / "r"
    card = {"kind": "trained", "action": "discrete", "algo": "soft-q", "task": "maze-two-routes", "alpha": 0.1,
            "gamma": 0.9, "observation_space": {"type": "Discrete", "n": 4},
            "action_space": {"type": "Discrete", "n": 2}}
    Registry(root).save("tab", TabularPolicy(4, 2, 0.1, 0.9), card)
    res = _invoke(["finetune", "--init", "tab", "--task", "point-reach-up", "--registry", str(root), "--quiet"])
    assert res.exit_code == 1 and "discrete policy (TabularPolicy)" in res.output, res.output
    assert _refs(root) == ["tab@1"]


def test_schedule_objects_are_the_plain_functions_and_the_card_records_them():
    s = Schedule(0.1, 0.001, 10, 32, 4)
    want = [math.exp(math.log(0.1) + min(t / 10, 1.0) * (math.log(0.001) - math.log(0.1))) for t in (0, 5, 10, 99)]
    assert [s.alpha()(t) for t in (0, 5, 10, 99)] == pytest.approx(want, rel=1e-12)
    assert s.alpha()(5) == pytest.approx(0.01, rel=1e-12)  # half-way in log space
    # round(32 (4/32)^(t/10)): 32, 25.99, 21.11, 17.15, 13.93, 11.31, 9.19, 7.46, 6.06, 4.92, then 4
    assert [s.bank_size()(t) for t in range(12)] == [32, 26, 21, 17, 14, 11, 9, 7, 6, 5, 4, 4]
    assert [s.bank_size()(t) for t in range(12)] == [bank_size_schedule(32, 4, 10)(t) for t in range(12)]
    assert Schedule(0.1, 0.001, 10).bank_size() is None
    card = s.card()
    assert (card["alpha"]["start"], card["alpha"]["final"], card["alpha"]["anneal_steps"]) == (0.1, 0.001, 10)
    assert (card["noise_samples"]["start"], card["noise_samples"]["final"]) == (32, 4)


def test_a_resumed_finetune_equals_one_long_run_and_another_schedule_is_refused(reg, tmp_path):
    """Checkpoint mid-anneal (alpha and the shrinking bank), resume: the same networks as without the stop."""

    def plan(steps: int, final: float = 0.01):
        return plan_finetune("point-reach-left", "point-reach-up", steps=steps, alpha_final=final, anneal_steps=40,
                             noise_samples=8, noise_samples_final=2, overrides=TINY_SQL[1:], registry=reg,
                             train_overrides={"eval_every": 0, "learning_starts": 20})

    def params(policy) -> torch.Tensor:
        return torch.cat([p.detach().flatten() for p in policy.parameters()])

    full = run_finetune(plan(90))
    ck = tmp_path / "ft.ckpt"
    run_finetune(plan(50), checkpoint=ck)  # 31 updates: part-way through the 40-update anneal
    fresh = build_learner(plan(90))
    fresh.load_state_dict(torch.load(ck, weights_only=True)["learner"])
    sch = plan(90).schedule
    assert fresh.updates == 31 and fresh.policy.noise_bank_size == sch.bank_size()(31) == 3  # not 8, not 2
    assert fresh.policy.alpha == pytest.approx(sch.alpha()(31), rel=1e-12)
    resumed = run_finetune(plan(90), resume=ck)
    assert torch.equal(params(full.policy), params(resumed.policy))
    with pytest.raises(CsqlError, match=r"checkpoint was made with schedule\.alpha\.final=0\.01, this run has 0\.1"):
        run_finetune(plan(90, final=0.1), resume=ck)
    other = plan_finetune("point-reach-up", "point-reach-up", steps=90, alpha_final=0.01, anneal_steps=40,
                          noise_samples=8, noise_samples_final=2, overrides=TINY_SQL[1:], registry=reg,
                          train_overrides={"eval_every": 0, "learning_starts": 20})
    with pytest.raises(CsqlError, match="checkpoint was made with init="):
        run_finetune(other, resume=ck)


def test_cli_finetune_checkpoints_and_records(reg, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # --record-every writes under ./recordings
    ck = tmp_path / "ft.ckpt"
    common = ["finetune", "--init", "point-reach-left", "--task", "point-reach-up", "--registry", str(reg),
              "--eval-episodes", "1", "--quiet", "--set=learning_starts=20", "--anneal-steps", "10", *TINY]
    res = _invoke([*common, "--steps", "40", "--eval-every", "40", "--checkpoint", str(ck), "--record-every", "40",
                   "--name", "ck-part"])
    assert res.exit_code == 0 and ck.is_file(), res.output
    assert list((tmp_path / "recordings").glob("ck-part-seed0*.rrd")), res.output
    res = _invoke([*common, "--steps", "60", "--eval-every", "60", "--resume", str(ck), "--name", "ck-rest"])
    assert res.exit_code == 0, res.output
    assert json.loads((Registry(reg).path("ck-rest", 1) / "card.json").read_text())["curve"][-1]["step"] == 60
    res = _invoke([*common, "--resume", str(tmp_path / "none.ckpt")])
    assert res.exit_code == 1 and "no checkpoint at" in res.output
    res = _invoke([*common[:-len(TINY) - 2], *TINY, "--steps", "60", "--resume", str(ck), "--name", "ck-x"])
    assert res.exit_code == 1 and "give the checkpoint's value with --anneal-steps" in res.output, res.output
    for bad, msg in ((["--record-every", "-1"], "--record-every must be >= 0"),
                     (["--checkpoint-every", "10"], "--checkpoint-every needs --checkpoint"),
                     (["--checkpoint", str(tmp_path)], "is a folder")):
        res = _invoke([*common, "--steps", "40", *bad, "--name", "never"])
        assert res.exit_code == 1 and msg in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert "never@1" not in _refs(reg)
